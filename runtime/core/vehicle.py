"""The vehicle, described once in a TOML file (`runtime/core/vehicles/*.toml`) and carried through every stage.

Frames (used everywhere): NED world frame (x north, y east, z down); body frame with origin at the
centre of mass, x forward, y starboard, z down, axes principal (eq 8-9 assume both).

References:
    [paper] Research on Modeling Method of AUV Based on a PINN, §2.1 (eq 8-9), §4.1 (1.43 m, 22.5 kg), eq 22.
    [Fossen] T. I. Fossen, Handbook of Marine Craft Hydrodynamics and Motion Control, 2011, §7.5 (restoring forces).
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import re
import sys
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

from runtime.core.actuators import ActuatorConfigError, ActuatorLimits

if sys.version_info >= (3, 11):
    import tomllib
else:  # JetPack 6 ships Python 3.10
    import tomli as tomllib

RHO_SEAWATER_KG_M3 = 1025.0
GRAVITY_M_S2 = 9.81


class VehicleFileError(ValueError):
    """A vehicle file that cannot be read or holds a missing, unknown or out-of-range key (the message names it)."""


@dataclass(frozen=True)
class VehicleConstants:
    """Rigid-body constants used by the simulator, the physics loss (eq 12-18, 22) and the model metadata.

    Attributes:
        mass_kg: m of eq 8.
        length_m: L of eq 22.
        diameter_m: hull diameter (the surface model's draught, the vehicle's envelope).
        inertia_kg_m2: (I_xx, I_yy, I_zz) about the centre of gravity, principal axes (eq 9).
        cg_m, cb_m: centres of gravity and buoyancy in the body frame, from any reference point (m). The body
            frame's origin is the CG (eq 8-9), so only cb − cg enters the restoring forces.
        buoyancy_n: B; None means neutrally buoyant (B = W = m g).
        rho_kg_m3: fluid density ρ.
        speed_ref_m_s: characteristic speed V of eq 22, also the reference speed of Table 2's linear terms.
    """

    mass_kg: float
    length_m: float
    diameter_m: float
    inertia_kg_m2: tuple[float, float, float]
    cg_m: tuple[float, float, float]
    cb_m: tuple[float, float, float]
    speed_ref_m_s: float
    buoyancy_n: float | None = None
    rho_kg_m3: float = RHO_SEAWATER_KG_M3
    gravity_m_s2: float = GRAVITY_M_S2

    def __post_init__(self) -> None:
        for name in ("mass_kg", "length_m", "diameter_m", "rho_kg_m3", "speed_ref_m_s", "gravity_m_s2"):
            value = getattr(self, name)
            if not (_number(value) and value > 0):
                raise VehicleFileError(f"rigid_body.{name}={value!r}: expected a finite number > 0")
        for name, (lo, hi) in PLAUSIBLE_RIGID_BODY.items():
            value = getattr(self, name)
            if not lo <= value <= hi:
                raise VehicleFileError(f"rigid_body.{name}={value!r}: outside the plausible range [{lo:g}, {hi:g}] "
                                       f"{_UNITS[name]}")  # fmt: skip
        if self.diameter_m > self.length_m:
            raise VehicleFileError(f"rigid_body.diameter_m={self.diameter_m!r}: more than length_m="
                                   f"{self.length_m!r}")  # fmt: skip
        displaced = self.rho_kg_m3 * math.pi * (self.diameter_m / 2) ** 2 * self.length_m
        if not 0.2 * displaced <= self.mass_kg <= 5.0 * displaced:
            raise VehicleFileError(f"rigid_body.mass_kg={self.mass_kg!r}: implausible for a hull of {self.length_m:g} "
                                   f"x {self.diameter_m:g} m (a cylinder of it displaces {displaced:.3g} kg; "
                                   f"expected 0.2 to 5 times that)")  # fmt: skip
        if len(self.inertia_kg_m2) != 3 or not all(_number(i) and i > 0 for i in self.inertia_kg_m2):
            raise VehicleFileError(f"rigid_body.inertia_kg_m2={list(self.inertia_kg_m2)!r}: "
                                   "expected three finite numbers > 0")  # fmt: skip
        r2, l2 = (self.diameter_m / 2) ** 2, self.length_m**2  # a solid cylinder: I_xx = m r²/2, I_yy = m L²/12
        for axis, value, ref, (lo, hi), what in (("x", self.inertia_kg_m2[0], r2, (0.01, 2.0), "m (d/2)²"),
                                                 ("y", self.inertia_kg_m2[1], l2, (0.005, 0.5), "m L²"),
                                                 ("z", self.inertia_kg_m2[2], l2, (0.005, 0.5), "m L²")):  # fmt: skip
            bound = (lo * self.mass_kg * ref, hi * self.mass_kg * ref)
            if not bound[0] <= value <= bound[1]:
                raise VehicleFileError(f"rigid_body.inertia_kg_m2: I_{axis}{axis}={value!r} implausible for the mass "
                                       f"and hull: expected {lo:g} to {hi:g} {what} = [{bound[0]:.3g}, {bound[1]:.3g}] "
                                       "kg m²")  # fmt: skip
        for name in ("cg_m", "cb_m"):
            value = getattr(self, name)
            if len(value) != 3 or not all(_number(v) and abs(v) <= self.length_m for v in value):
                raise VehicleFileError(f"rigid_body.{name}={list(value)!r}: expected three finite numbers, m, "
                                       "within the vehicle's length")  # fmt: skip
        if self.bg_m < 0:
            raise VehicleFileError(f"rigid_body.cg_m={list(self.cg_m)!r}, cb_m={list(self.cb_m)!r}: the centre of "
                                   "gravity must not sit above the centre of buoyancy (unstable in roll and pitch)")
        b = self.buoyancy_n
        if b is not None and not (_number(b) and 0.5 * self.weight_n <= b <= 1.5 * self.weight_n):
            raise VehicleFileError(f"rigid_body.buoyancy_n={b!r}: expected a number within ±50 % of the weight "
                                   f"{self.weight_n:.1f} N")  # fmt: skip

    @property
    def weight_n(self) -> float:
        """W = m g."""
        return self.mass_kg * self.gravity_m_s2

    @property
    def buoyancy(self) -> float:
        """B, N (W when the vehicle is neutrally buoyant)."""
        return self.weight_n if self.buoyancy_n is None else self.buoyancy_n

    @property
    def r_bg_m(self) -> tuple[float, float, float]:
        """The centre of buoyancy relative to the centre of gravity (body frame, m)."""
        return (self.cb_m[0] - self.cg_m[0], self.cb_m[1] - self.cg_m[1], self.cb_m[2] - self.cg_m[2])

    @property
    def bg_m(self) -> float:
        """Vertical distance from the centre of gravity up to the centre of buoyancy (> 0: CG below CB)."""
        return self.cg_m[2] - self.cb_m[2]

    def as_dict(self) -> dict[str, Any]:
        """Plain-JSON form, for dataset headers, checkpoints and ONNX metadata (`from_dict` reads it back)."""
        return {
            "mass_kg": self.mass_kg,
            "length_m": self.length_m,
            "diameter_m": self.diameter_m,
            "inertia_kg_m2": list(self.inertia_kg_m2),
            "cg_m": list(self.cg_m),
            "cb_m": list(self.cb_m),
            "buoyancy_n": self.buoyancy_n,
            "rho_kg_m3": self.rho_kg_m3,
            "speed_ref_m_s": self.speed_ref_m_s,
            "gravity_m_s2": self.gravity_m_s2,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> VehicleConstants:
        """From `as_dict()` or a vehicle file's `[rigid_body]` table (where `weight_n`, if given, must be m g)."""
        known = {f.name for f in fields(cls)} | {"weight_n"}
        unknown = sorted(set(d) - known)
        if unknown:
            raise VehicleFileError(f"rigid_body.{unknown[0]}: unknown key (known: {', '.join(sorted(known))})")
        for key in ("mass_kg", "length_m", "diameter_m", "inertia_kg_m2", "cg_m", "cb_m", "speed_ref_m_s"):
            if key not in d:
                raise VehicleFileError(f"rigid_body.{key}: missing")
        values: dict[str, Any] = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k != "weight_n"}
        for key, value in values.items():
            if isinstance(value, tuple) and not all(_number(v) for v in value):
                raise VehicleFileError(f"rigid_body.{key}={list(value)!r}: expected numbers")
        body = cls(**values)
        w = d.get("weight_n")
        if w is not None and not (_number(w) and abs(w - body.weight_n) <= 0.005 * body.weight_n):
            raise VehicleFileError(f"rigid_body.weight_n={w!r}: differs from m g = {body.weight_n:.2f} N by more "
                                   "than 0.5 %")  # fmt: skip
        return body


# Physically plausible ranges of the rigid body's values (checked after "finite and > 0"): a vehicle file outside
# them is a typo or a unit mistake, refused naming the key, the value and the range.
PLAUSIBLE_RIGID_BODY = {"mass_kg": (0.1, 1e5), "length_m": (0.1, 100.0), "diameter_m": (0.01, 20.0),
                        "rho_kg_m3": (950.0, 1100.0), "speed_ref_m_s": (0.01, 20.0),
                        "gravity_m_s2": (9.7, 9.9)}  # fmt: skip
_UNITS = {"mass_kg": "kg", "length_m": "m", "diameter_m": "m", "rho_kg_m3": "kg/m³", "speed_ref_m_s": "m/s",
          "gravity_m_s2": "m/s²"}  # fmt: skip


def _number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


@dataclass(frozen=True)
class Vehicle:
    """One vehicle, as its file describes it: rigid body, actuators, and (for the simulator) hydrodynamics.

    Attributes:
        name: short identifier (a model trained for one vehicle is refused by a runtime or board set for another).
        description: one line for people.
        body: the rigid body.
        actuators: units, ranges, slew, lags, PWM and channels (`runtime.core.actuators`).
        hydrodynamics: the `[hydrodynamics]` table as written (the simulator validates it), or None.
        source: the file it came from.
    """

    name: str
    description: str
    body: VehicleConstants
    actuators: ActuatorLimits
    hydrodynamics: dict[str, Any] | None = None
    source: str = ""

    def __post_init__(self) -> None:
        if not (isinstance(self.name, str) and re.fullmatch(r"[A-Za-z0-9_.-]{1,64}", self.name)):
            raise VehicleFileError(f"name={self.name!r}: expected 1-64 letters, digits, '_', '-' or '.'")
        if self.actuators.name != self.name:
            object.__setattr__(self, "actuators", replace(self.actuators, name=self.name))

    def as_dict(self) -> dict[str, Any]:
        """Plain-JSON form: what dataset headers, checkpoints and ONNX metadata carry."""
        return {"name": self.name, "description": self.description, "rigid_body": self.body.as_dict(),
                "actuators": self.actuators.as_dict(), "hydrodynamics": self.hydrodynamics}  # fmt: skip

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str = "") -> Vehicle:
        """From `as_dict()` or a parsed vehicle file; VehicleFileError names the first bad key."""
        for key in ("name", "rigid_body", "actuators"):
            if key not in d:
                raise VehicleFileError(f"{source or 'vehicle'}: {key}: missing")
        if not isinstance(d["rigid_body"], Mapping) or not isinstance(d["actuators"], Mapping):
            raise VehicleFileError(f"{source or 'vehicle'}: rigid_body and actuators must be tables")
        hydro = d.get("hydrodynamics")
        if hydro is not None and not isinstance(hydro, Mapping):
            raise VehicleFileError(f"{source or 'vehicle'}: hydrodynamics must be a table")
        try:
            return cls(name=d["name"], description=str(d.get("description", "")),
                       body=VehicleConstants.from_dict(d["rigid_body"]),
                       actuators=ActuatorLimits.from_dict(d["actuators"], name=str(d["name"])),
                       hydrodynamics=dict(hydro) if hydro is not None else None, source=source)  # fmt: skip
        except (VehicleFileError, ActuatorConfigError, TypeError) as exc:
            raise VehicleFileError(f"{source}: {exc}" if source else str(exc)) from None

    def fingerprint(self) -> str:
        """SHA-256 (16 hex digits) of the rigid body and actuators: equal for the same vehicle, whatever file."""
        blob = json.dumps({"rigid_body": self.body.as_dict(), "actuators": self.actuators.as_dict()},
                          sort_keys=True)  # fmt: skip
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def check_same(self, other: Vehicle, what: str) -> None:
        """VehicleFileError when `other` (e.g. a model's vehicle) is not this vehicle."""
        if other.name != self.name or other.fingerprint() != self.fingerprint():
            raise VehicleFileError(f"{what} is for vehicle {other.name!r} ({other.fingerprint()}), this is set for "
                                   f"{self.name!r} ({self.fingerprint()})")  # fmt: skip


def check_pair(model_vehicle: Vehicle, model: str, data_vehicle: Vehicle, data: str) -> None:
    """VehicleFileError (one line, both named) when a model and the data it is paired with are of two vehicles."""
    if model_vehicle.name != data_vehicle.name or model_vehicle.fingerprint() != data_vehicle.fingerprint():
        raise VehicleFileError(f"{data} is of vehicle {data_vehicle.name!r} ({data_vehicle.fingerprint()}), the model "
                               f"{model} of {model_vehicle.name!r} ({model_vehicle.fingerprint()}): pair a model with "
                               "its own vehicle's data")  # fmt: skip


FILE_FORMAT = "auv-pinn-vehicle"
FILE_VERSION = 1
BUILTIN_DIR = Path(__file__).with_name("vehicles")


def builtin_vehicles() -> list[str]:
    """Names of the vehicle files shipped with the package (`runtime/core/vehicles/*.toml`)."""
    return sorted(p.stem for p in BUILTIN_DIR.glob("*.toml"))


def load_vehicle(path_or_name: str | Path) -> Vehicle:
    """Read and validate a vehicle file; a bare name (`micro_auv`, `remus100`) picks a built-in one."""
    p = Path(path_or_name)
    if not p.suffix and not p.exists() and str(path_or_name) in builtin_vehicles():
        p = BUILTIN_DIR / f"{path_or_name}.toml"
    try:
        text = p.read_bytes()
    except FileNotFoundError:
        raise VehicleFileError(f"{p}: no such vehicle file (built-in: {', '.join(builtin_vehicles())})") from None
    except OSError as exc:
        raise VehicleFileError(f"{p}: cannot read ({exc.strerror or exc})") from None
    try:
        d = tomllib.loads(text.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise VehicleFileError(f"{p}: not a TOML vehicle file ({' '.join(str(exc).split())})") from None
    if d.get("format") != FILE_FORMAT:
        raise VehicleFileError(f"{p}: format={d.get('format')!r}, expected {FILE_FORMAT!r}")
    if d.get("format_version") != FILE_VERSION:
        raise VehicleFileError(f"{p}: format_version={d.get('format_version')!r}, expected {FILE_VERSION}")
    unknown = sorted(set(d) - {"format", "format_version", "name", "description", "rigid_body", "actuators",
                                "hydrodynamics"})  # fmt: skip
    if unknown:
        raise VehicleFileError(f"{p}: {unknown[0]}: unknown key")
    return Vehicle.from_dict(d, source=str(p))


def builtin(name: str) -> Vehicle:
    """A vehicle shipped with the package."""
    return load_vehicle(BUILTIN_DIR / f"{name}.toml")


TUNED_ON = "micro_auv"  # the paper's vehicle: the package's defaults were tuned on it (see tuned_on)


@functools.cache
def tuned_on() -> Vehicle:
    """The built-in vehicle the package's defaults were tuned on, from its file: MPPI's fin weights and noise, the
    sysid mission's amplitudes and auv-datagen's references scale from its fin range and largest thrust to
    another vehicle's."""
    return builtin(TUNED_ON)


def tuned_fin_max_rad() -> float:
    """The fin range (the smaller of the two fins') the tuned defaults were tuned for, rad (`tuned_on`'s)."""
    return float(tuned_on().actuators.fin_max_rad.min())

