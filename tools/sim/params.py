"""Hydrodynamic, propeller, fin and actuator parameters of the simulated micro-AUV, in SI units.

Table 2 of the paper gives non-dimensional coefficients (primes). They are made dimensional with the SNAME
(1950) convention, with ρ, L and the reference speed V of `runtime.vehicle.MICRO_AUV` (V = 1.5 m/s):

    added mass, translation   X_u̇ = X_u̇' · ½ρL³              [kg]
    added mass, rotation      K_ṗ = K_ṗ' · ½ρL⁵              [kg m²]
    linear damping, transl.   X_u = X_u' · ½ρL²V             [kg/s]
    linear damping, rotation  K_p = K_p' · ½ρL⁴V             [kg m²/s]
    quadratic damping, tr.    X_uu = X_uu' · ½ρL²            [kg/m]
    quadratic damping, rot.   K_pp = K_pp' · ½ρL⁵            [kg m²]

With this scaling, K_ṗ' = −0.00584 gives a roll added inertia of 17.9 kg m², 300 times the hull's rigid-body
I_xx (a slender body of revolution has almost none); Table 2 is followed as printed, so roll is slow and
heavily damped here. The other entries land near REMUS 100's dimensional values (Prestero 2001, Table 4.x).

Coefficients Table 2 lacks come from REMUS 100 (Prestero 2001, "Verification of a six-degree of freedom
simulation model for the REMUS AUV", MIT MS thesis, Tables 4.1-4.8), scaled to L = 1.43 m from REMUS's
1.33 m: lengths by L ratio, fin lift (∝ fin area) by its square.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from runtime.vehicle import MICRO_AUV, VehicleConstants

# Table 2, non-dimensional (primes).
TABLE2 = {
    "X_udot": -0.000418, "X_u": -0.00574, "X_uu": -0.00188,
    "Y_vdot": -0.004584, "Y_v": -0.01648, "Y_vv": -0.02683,
    "Z_wdot": -0.004339, "Z_w": -0.016897, "Z_ww": -0.09094,
    "K_pdot": -0.00584, "K_p": -0.001914, "K_pp": -0.01241,
    "M_qdot": -0.002042, "M_q": -0.005209, "M_qq": -0.00251,
    "N_rdot": -0.002061, "N_r": -0.001832, "N_rr": -0.00281,
}  # fmt: skip

REMUS_LENGTH_M = 1.33


@dataclass(frozen=True)
class HydroParams:
    """Dimensional coefficients of eq (25)-(27) for one vehicle.

    Attributes (each tuple is (surge, sway, heave, roll, pitch, yaw)):
        added_mass: −(X_u̇, Y_v̇, Z_ẇ, K_ṗ, M_q̇, N_ṙ), > 0 (kg, kg m²).
        linear_damping: −(X_u, Y_v, Z_w, K_p, M_q, N_r), > 0.
        quadratic_damping: −(X_uu, Y_vv, Z_ww, K_pp, M_qq, N_rr), > 0.
        fin_lift_kg_m: ρ c_Lα S_fin of one fin pair (Prestero's Y_uuδr = 9.64 kg/(m rad), area-scaled).
        fin_x_m: fin pair position aft of the centre of mass (Prestero's x_fin = −0.638 m, length-scaled).
        prop_diameter_m, k_t, k_q: eq (26)-(27) (REMUS-class 3-bladed propeller at bollard conditions).
        prop_time_constant_s: first-order lag of the propeller speed behind its command.
        servo_time_constant_s, servo_rate_rad_s: fin servo, first-order lag saturated at a maximum speed
            (a sealed geared servo: 0.15 s, 30°/s).
    """

    vehicle: VehicleConstants = MICRO_AUV
    added_mass: tuple[float, ...] = field(default=())
    linear_damping: tuple[float, ...] = field(default=())
    quadratic_damping: tuple[float, ...] = field(default=())
    fin_lift_kg_m: float = 9.64 * (MICRO_AUV.length_m / REMUS_LENGTH_M) ** 2
    fin_x_m: float = -0.638 * MICRO_AUV.length_m / REMUS_LENGTH_M
    prop_diameter_m: float = 0.12
    k_t: float = 0.30
    k_q: float = 0.05
    prop_time_constant_s: float = 0.2
    servo_time_constant_s: float = 0.15
    servo_rate_rad_s: float = math.radians(30.0)

    def __post_init__(self) -> None:
        if not self.added_mass:
            object.__setattr__(self, "added_mass", _scaled(self.vehicle, "dot"))
            object.__setattr__(self, "linear_damping", _scaled(self.vehicle, "lin"))
            object.__setattr__(self, "quadratic_damping", _scaled(self.vehicle, "quad"))
        for name in ("added_mass", "linear_damping", "quadratic_damping"):
            values = getattr(self, name)
            if len(values) != 6 or not all(math.isfinite(v) and v >= 0 for v in values):
                raise ValueError(f"HydroParams.{name}={values!r}: need six finite values >= 0")
        for name in ("fin_lift_kg_m", "prop_diameter_m", "k_t", "prop_time_constant_s",
                     "servo_time_constant_s", "servo_rate_rad_s"):  # fmt: skip
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"HydroParams.{name}={value!r}: must be finite and > 0")
        if not (math.isfinite(self.fin_x_m) and self.fin_x_m < 0):
            raise ValueError(f"HydroParams.fin_x_m={self.fin_x_m!r}: the fins sit aft of the centre of mass (< 0)")

    @property
    def thrust_coefficient(self) -> float:
        """K_T ρ D⁴ of eq (26): T = thrust_coefficient · n|n| (N per (rev/s)²)."""
        return self.k_t * self.vehicle.rho_kg_m3 * self.prop_diameter_m**4

    @property
    def torque_coefficient(self) -> float:
        """K_Q ρ D⁵ of eq (27): Q = torque_coefficient · n|n| (N m per (rev/s)²)."""
        return self.k_q * self.vehicle.rho_kg_m3 * self.prop_diameter_m**5

    def as_dict(self) -> dict[str, object]:
        """Plain-JSON form for dataset headers."""
        return {
            "table2_nondimensional": TABLE2,
            "added_mass": list(self.added_mass),
            "linear_damping": list(self.linear_damping),
            "quadratic_damping": list(self.quadratic_damping),
            "fin_lift_kg_m": self.fin_lift_kg_m,
            "fin_x_m": self.fin_x_m,
            "prop_diameter_m": self.prop_diameter_m,
            "k_t": self.k_t,
            "k_q": self.k_q,
            "prop_time_constant_s": self.prop_time_constant_s,
            "servo_time_constant_s": self.servo_time_constant_s,
            "servo_rate_rad_s": self.servo_rate_rad_s,
        }


def _scaled(vehicle: VehicleConstants, kind: str) -> tuple[float, ...]:
    half_rho = 0.5 * vehicle.rho_kg_m3
    length, speed = vehicle.length_m, vehicle.speed_ref_m_s
    names = {
        "dot": ("X_udot", "Y_vdot", "Z_wdot", "K_pdot", "M_qdot", "N_rdot"),
        "lin": ("X_u", "Y_v", "Z_w", "K_p", "M_q", "N_r"),
        "quad": ("X_uu", "Y_vv", "Z_ww", "K_pp", "M_qq", "N_rr"),
    }[kind]
    scale_translation, scale_rotation = {
        "dot": (half_rho * length**3, half_rho * length**5),
        "lin": (half_rho * length**2 * speed, half_rho * length**4 * speed),
        "quad": (half_rho * length**2, half_rho * length**5),
    }[kind]
    return tuple(-TABLE2[n] * (scale_translation if i < 3 else scale_rotation) for i, n in enumerate(names))


MICRO_AUV_HYDRO = HydroParams()
