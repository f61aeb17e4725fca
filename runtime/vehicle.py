"""Vehicle constants of the micro-AUV, defined once for the whole project.

Frames (used everywhere): NED world frame (x north, y east, z down); body frame with origin at the
centre of mass, x forward, y starboard, z down, axes principal (eq 8-9 assume both).

References:
    [paper] Research on Modeling Method of AUV Based on a PINN, §2.1 (eq 8-9), §4.1 (1.43 m, 22.5 kg), eq 22.
    [Fossen] T. I. Fossen, Handbook of Marine Craft Hydrodynamics and Motion Control, 2011, §7.5 (restoring forces).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

RHO_SEAWATER_KG_M3 = 1025.0
GRAVITY_M_S2 = 9.81


@dataclass(frozen=True)
class VehicleConstants:
    """Rigid-body constants used by the simulator, the physics loss (eq 12-18, 22) and the model metadata.

    Attributes:
        mass_kg: m of eq 8 (the micro-AUV of §4.1 weighs 22.5 kg).
        length_m: L of eq 22 (1.43 m, §4.1).
        diameter_m: hull diameter of the neutrally buoyant cylinder of that mass and length.
        inertia_kg_m2: (I_xx, I_yy, I_zz) about the centre of mass, principal axes (eq 9).
        bg_m: vertical distance from the centre of gravity up to the centre of buoyancy (CG below CB).
        rho_kg_m3: fluid density ρ.
        speed_ref_m_s: characteristic speed V of eq 22, also the reference speed of Table 2's linear terms.
    """

    mass_kg: float = 22.5
    length_m: float = 1.43
    diameter_m: float = 0.1398
    inertia_kg_m2: tuple[float, float, float] = (0.055, 3.86, 3.86)
    bg_m: float = 0.02
    rho_kg_m3: float = RHO_SEAWATER_KG_M3
    speed_ref_m_s: float = 1.5
    gravity_m_s2: float = GRAVITY_M_S2

    def __post_init__(self) -> None:
        for name in ("mass_kg", "length_m", "diameter_m", "rho_kg_m3", "speed_ref_m_s", "gravity_m_s2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"VehicleConstants.{name}={value!r}: must be finite and > 0")
        if len(self.inertia_kg_m2) != 3 or not all(math.isfinite(i) and i > 0 for i in self.inertia_kg_m2):
            raise ValueError(f"VehicleConstants.inertia_kg_m2={self.inertia_kg_m2!r}: need three finite values > 0")
        if not (math.isfinite(self.bg_m) and self.bg_m >= 0):
            raise ValueError(f"VehicleConstants.bg_m={self.bg_m!r}: must be finite and >= 0 (CG below CB)")

    @property
    def weight_n(self) -> float:
        """W = m g; the vehicle is neutrally buoyant, so buoyancy B = W."""
        return self.mass_kg * self.gravity_m_s2

    def as_dict(self) -> dict[str, float | list[float]]:
        """Plain-JSON form, for dataset headers and ONNX metadata."""
        return {
            "mass_kg": self.mass_kg,
            "length_m": self.length_m,
            "diameter_m": self.diameter_m,
            "inertia_kg_m2": list(self.inertia_kg_m2),
            "bg_m": self.bg_m,
            "rho_kg_m3": self.rho_kg_m3,
            "speed_ref_m_s": self.speed_ref_m_s,
            "gravity_m_s2": self.gravity_m_s2,
        }


# Diameter: a neutrally buoyant cylinder of 22.5 kg and 1.43 m has volume m/ρ = 0.02195 m³, hence D = 0.1398 m.
# Inertia: I_xx = m r²/2, I_yy = I_zz = m (3 r² + L²)/12 for that cylinder.
# BG = 2 cm, the order of REMUS 100's 1.96 cm (Prestero 2001, Table 4.1).
MICRO_AUV = VehicleConstants()
