"""Hydrodynamic, propeller, fin and actuator parameters of a simulated vehicle, in SI units, from its vehicle file.

A vehicle file's `[hydrodynamics]` table holds the coefficients in one of two conventions:

- `sname_nondimensional`: Table 2 style primes, made dimensional with the SNAME (1950) convention and the file's
  ρ, L and reference speed V (the built-in micro-AUV, whose Table 2 this is):

    added mass, translation   X_u̇ = X_u̇' · ½ρL³              [kg]
    added mass, rotation      K_ṗ = K_ṗ' · ½ρL⁵              [kg m²]
    linear damping, transl.   X_u = X_u' · ½ρL²V             [kg/s]
    linear damping, rotation  K_p = K_p' · ½ρL⁴V             [kg m²/s]
    quadratic damping, tr.    X_uu = X_uu' · ½ρL²            [kg/m]
    quadratic damping, rot.   K_pp = K_pp' · ½ρL⁵            [kg m²]

  With this scaling, the micro-AUV's K_ṗ' = −0.00584 gives a roll added inertia of 17.9 kg m², 300 times the
  hull's rigid-body I_xx (a slender body of revolution has almost none); Table 2 is followed as printed, so roll is
  slow and heavily damped there. The other entries land near REMUS 100's dimensional values (Prestero 2001).
- `dimensional`: `added_mass`, `linear_damping`, `quadratic_damping` as six magnitudes each (surge … yaw).

Both give `fin_lift_kg_m`, `fin_x_m`, `prop_diameter_m`, `k_t`, `k_q`. The actuators' lags and speed limits come
from the file's `[actuators]` tables, so the plant and the board use the same numbers.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from runtime.core.vehicle import Vehicle, VehicleConstants, VehicleFileError

# The primes of the sname_nondimensional convention (Table 2's rows); their values are the vehicle file's.
PRIMES = ("X_udot", "X_u", "X_uu", "Y_vdot", "Y_v", "Y_vv", "Z_wdot", "Z_w", "Z_ww",
          "K_pdot", "K_p", "K_pp", "M_qdot", "M_q", "M_qq", "N_rdot", "N_r", "N_rr")  # fmt: skip


@dataclass(frozen=True)
class HydroParams:
    """Dimensional coefficients of eq (25)-(27) for one vehicle.

    Attributes (each tuple is (surge, sway, heave, roll, pitch, yaw)):
        added_mass: −(X_u̇, Y_v̇, Z_ẇ, K_ṗ, M_q̇, N_ṙ), > 0 (kg, kg m²).
        linear_damping: −(X_u, Y_v, Z_w, K_p, M_q, N_r), > 0.
        quadratic_damping: −(X_uu, Y_vv, Z_ww, K_pp, M_qq, N_rr), > 0.
        fin_lift_kg_m: ρ c_Lα S_fin of one fin pair, kg/(m rad) (Prestero's Y_uuδr).
        fin_x_m: fin pair position aft of the centre of mass, m (< 0; Prestero's x_fin).
        prop_diameter_m, k_t, k_q: eq (26)-(27) (REMUS-class 3-bladed propeller at bollard conditions).
        prop_time_constant_s: first-order lag of the propeller speed behind its command.
        servo_time_constant_s, servo_rate_rad_s: (elevator, rudder) servos, first-order lag saturated at a
            maximum speed (the file's [actuators] time_constant_s and rate_max_per_s).
        thrust_unit: what the thrust command is: "N" (a thrust, turned into a propeller speed by eq 26) or
            "rpm" (the propeller speed itself).
        name: the vehicle's name.
    """

    vehicle: VehicleConstants
    added_mass: tuple[float, ...]
    linear_damping: tuple[float, ...]
    quadratic_damping: tuple[float, ...]
    fin_lift_kg_m: float
    fin_x_m: float
    prop_diameter_m: float
    k_t: float
    k_q: float
    prop_time_constant_s: float
    servo_time_constant_s: tuple[float, float]
    servo_rate_rad_s: tuple[float, float]
    thrust_unit: str
    name: str

    def __post_init__(self) -> None:
        for name in ("added_mass", "linear_damping", "quadratic_damping"):
            values = getattr(self, name)
            if len(values) != 6 or not all(math.isfinite(v) and v >= 0 for v in values):
                raise VehicleFileError(f"hydrodynamics.{name}={list(values)!r}: expected six finite numbers >= 0")
        for name in ("fin_lift_kg_m", "prop_diameter_m", "k_t", "prop_time_constant_s"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise VehicleFileError(f"hydrodynamics.{name}={value!r}: expected a finite number > 0")
        if not (isinstance(self.k_q, int | float) and math.isfinite(self.k_q) and self.k_q >= 0):
            raise VehicleFileError(f"hydrodynamics.k_q={self.k_q!r}: expected a finite number >= 0")
        for name in ("servo_time_constant_s", "servo_rate_rad_s"):
            values = getattr(self, name)
            if len(values) != 2 or not all(v > 0 for v in values):
                raise ValueError(f"HydroParams.{name}={values!r}: need (elevator, rudder) values > 0")
        if self.thrust_unit not in ("N", "rpm"):
            raise ValueError(f"HydroParams.thrust_unit={self.thrust_unit!r}: expected 'N' or 'rpm'")
        if not (math.isfinite(self.fin_x_m) and self.fin_x_m < 0):
            raise VehicleFileError(f"hydrodynamics.fin_x_m={self.fin_x_m!r}: the fins sit aft of the centre of mass "
                                   "(< 0)")  # fmt: skip

    @classmethod
    def from_vehicle(cls, vehicle: Vehicle) -> HydroParams:
        """The simulator's parameters of a vehicle file; VehicleFileError names a missing or bad key."""
        where = vehicle.source or vehicle.name
        h = dict(vehicle.hydrodynamics or {})
        if not h:
            raise VehicleFileError(f"{where}: no [hydrodynamics] table: the simulator needs the vehicle's coefficients")
        convention = h.pop("convention", None)
        common = ("fin_lift_kg_m", "fin_x_m", "prop_diameter_m", "k_t", "k_q")
        values: dict[str, object] = {}
        for key in common:
            if key not in h:
                raise VehicleFileError(f"{where}: hydrodynamics.{key}: missing")
            values[key] = h.pop(key)
        primes: dict[str, float] = {}
        if convention == "sname_nondimensional":
            for key in PRIMES:
                if not isinstance(h.get(key), int | float):
                    raise VehicleFileError(f"{where}: hydrodynamics.{key}={h.get(key)!r}: expected a number")
                primes[key] = float(h.pop(key))
            for kind, name in (("dot", "added_mass"), ("lin", "linear_damping"), ("quad", "quadratic_damping")):
                values[name] = _scaled(vehicle.body, kind, primes)
        elif convention == "dimensional":
            for name in ("added_mass", "linear_damping", "quadratic_damping"):
                v = h.pop(name, None)
                if not (isinstance(v, list) and all(isinstance(x, int | float) for x in v)):
                    raise VehicleFileError(f"{where}: hydrodynamics.{name}={v!r}: expected six numbers")
                values[name] = tuple(float(x) for x in v)
        else:
            raise VehicleFileError(f"{where}: hydrodynamics.convention={convention!r}: expected "
                                   "'sname_nondimensional' or 'dimensional'")  # fmt: skip
        if h:
            raise VehicleFileError(f"{where}: hydrodynamics.{sorted(h)[0]}: unknown key")
        _check_plausible(where, vehicle, values, primes if convention == "sname_nondimensional" else {})
        act = vehicle.actuators
        try:
            return cls(vehicle=vehicle.body, prop_time_constant_s=act.thrust.time_constant_s,
                       servo_time_constant_s=(act.elevator.time_constant_s, act.rudder.time_constant_s),
                       servo_rate_rad_s=(act.elevator.rate_max_per_s, act.rudder.rate_max_per_s),
                       thrust_unit=act.thrust.unit, name=vehicle.name, **values)  # type: ignore[arg-type]
        except VehicleFileError as exc:
            raise VehicleFileError(f"{where}: {exc}") from None

    def thrust_force_max_n(self, thrust_max: float) -> float:
        """The largest thrust (N) of a thrust command range [-thrust_max, thrust_max] in this vehicle's unit."""
        if self.thrust_unit == "N":
            return thrust_max
        return self.thrust_coefficient * (thrust_max / 60.0) ** 2

    def command_for_thrust(self, thrust_n: np.ndarray) -> np.ndarray:
        """The thrust command (in `thrust_unit`) that produces the thrust (N) in steady state."""
        if self.thrust_unit == "N":
            return np.asarray(thrust_n, dtype=float)
        return 60.0 * np.sign(thrust_n) * np.sqrt(np.abs(thrust_n) / self.thrust_coefficient)

    def propeller_speed_command(self, command: np.ndarray) -> np.ndarray:
        """The propeller speed (rev/s) a thrust command (in `thrust_unit`) asks for."""
        if self.thrust_unit == "rpm":
            return np.asarray(command, dtype=float) / 60.0
        return np.sign(command) * np.sqrt(np.abs(command) / self.thrust_coefficient)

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
            "added_mass": list(self.added_mass),
            "linear_damping": list(self.linear_damping),
            "quadratic_damping": list(self.quadratic_damping),
            "fin_lift_kg_m": self.fin_lift_kg_m,
            "fin_x_m": self.fin_x_m,
            "prop_diameter_m": self.prop_diameter_m,
            "k_t": self.k_t,
            "k_q": self.k_q,
            "prop_time_constant_s": self.prop_time_constant_s,
            "servo_time_constant_s": list(self.servo_time_constant_s),
            "servo_rate_rad_s": list(self.servo_rate_rad_s),
            "thrust_unit": self.thrust_unit,
        }


# Physically plausible ranges of [hydrodynamics] (a file beyond them is a typo or a unit slip, not a vehicle):
# SNAME primes of AUVs are of order 1e-3 to 1e-1; added mass at most ten times the water the hull displaces (a
# slender hull's sway and heave added mass is about its mass; rotations at the hull's length squared); a fin
# pair's ρ c_Lα S below ρ L² of the hull; a propeller no wider than twice the hull; thrust and torque
# coefficients of real propellers (K_T ≲ 0.7, K_Q ≲ 0.1 at bollard pull).
PLAUSIBLE_PRIME = 1.0
PLAUSIBLE_ADDED_MASS_RATIO = 10.0
PLAUSIBLE_HYDRO = {"k_t": (1e-4, 2.0), "k_q": (0.0, 0.5)}


def _check_plausible(where: str, vehicle: Vehicle, values: dict[str, object], primes: dict[str, float]) -> None:
    """VehicleFileError naming the key, its value and its plausible range (see the constants above)."""
    for key, v in primes.items():
        if abs(v) > PLAUSIBLE_PRIME:
            raise VehicleFileError(f"{where}: hydrodynamics.{key}={v!r}: outside the plausible range "
                                   f"[-{PLAUSIBLE_PRIME:g}, {PLAUSIBLE_PRIME:g}] of a SNAME non-dimensional "
                                   "coefficient (AUVs: 1e-3 to 1e-1)")  # fmt: skip
    body = vehicle.body
    displaced = body.rho_kg_m3 * math.pi * (body.diameter_m / 2) ** 2 * body.length_m  # the hull's water, kg
    scale = [displaced] * 3 + [displaced * body.length_m**2] * 3  # kg, kg m²
    added = values.get("added_mass")
    if isinstance(added, tuple) and len(added) == 6:
        for i, (a, m) in enumerate(zip(added, scale, strict=True)):
            if a > PLAUSIBLE_ADDED_MASS_RATIO * m:
                raise VehicleFileError(f"{where}: hydrodynamics.added_mass[{i}]={a:.4g}: more than "
                                       f"{PLAUSIBLE_ADDED_MASS_RATIO:g} times the hull's displaced water "
                                       f"({m:.4g} {'kg' if i < 3 else 'kg m² at its length'})")  # fmt: skip
    checks = [("fin_lift_kg_m", 0.0, body.rho_kg_m3 * body.length_m**2, "kg/m (ρ L² of the hull)"),
              ("prop_diameter_m", 0.0, 2.0 * body.diameter_m, "m (twice the hull's diameter)")]  # fmt: skip
    checks += [(k, lo, hi, "") for k, (lo, hi) in PLAUSIBLE_HYDRO.items()]
    for key, lo, hi, unit in checks:
        v = values.get(key)
        if isinstance(v, int | float) and not lo <= v <= hi:
            raise VehicleFileError(f"{where}: hydrodynamics.{key}={v!r}: outside the plausible range "
                                   f"[{lo:g}, {hi:.4g}]{' ' + unit if unit else ''}")  # fmt: skip


def _scaled(vehicle: VehicleConstants, kind: str, table: dict[str, float]) -> tuple[float, ...]:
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
    return tuple(-table[n] * (scale_translation if i < 3 else scale_rotation) for i, n in enumerate(names))


# Entries of [hydrodynamics] that are geometry, not coefficients: left as they are.
GEOMETRY = frozenset({"convention", "fin_x_m", "prop_diameter_m"})


def perturbed_vehicle(base: Vehicle, seed: int, spread: float = 0.3) -> Vehicle:
    """base with every hydrodynamic coefficient (every number of [hydrodynamics] but GEOMETRY, each element of a
    list) multiplied by its own factor from U[1 − spread, 1 + spread] drawn with seed; named <base>-p<seed>."""
    if not base.hydrodynamics:
        raise ValueError(f"vehicle {base.name!r} has no [hydrodynamics] to perturb")
    rng = np.random.default_rng(seed)
    hydro: dict[str, Any] = {}
    for key, value in base.hydrodynamics.items():
        if key in GEOMETRY or isinstance(value, str):
            hydro[key] = value
        elif isinstance(value, list):
            hydro[key] = [float(v * rng.uniform(1 - spread, 1 + spread)) for v in value]
        else:
            hydro[key] = float(value * rng.uniform(1 - spread, 1 + spread))
    return dataclasses.replace(base, name=f"{base.name}-p{seed}", hydrodynamics=hydro, source="")
