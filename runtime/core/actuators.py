"""Actuators of a vehicle: units, ranges, slew limits, lags, PWM mapping, MAVLink channels and signs.

A vehicle file (`runtime.core.vehicle`, section `[actuators.*]`) describes them; `ActuatorLimits.from_dict` reads that
section, so the link, the board, the simulator, MPPI and the export all take one `ActuatorLimits` and assume none.

Signs (the project's convention, body frame x forward, y starboard, z down):
    thrust   > 0 pushes the vehicle forward (+x).
    elevator > 0 gives a nose-up pitching moment (+M, θ increases, the vehicle climbs when moving ahead).
    rudder   > 0 gives a nose-to-starboard yawing moment (+N, r > 0, the vehicle turns to starboard).
Commands, models and logs always use this convention. An actuator whose hardware runs the other way has
`sign = -1`: only its PWM (and SERVO_OUTPUT_RAW) is mirrored about neutral.

Normalised commands in [-1, 1] (SET_ACTUATOR_CONTROL_TARGET) map linearly onto [-max, max] of each actuator, in
its unit (thrust in N or propeller speed in rpm, fins in rad). PWM maps [-1, 0, 1] (times the sign) onto the
actuator's three pulse widths `pwm_us` (by default 1100, 1500, 1900 µs), linearly on each side of neutral.

References:
    [paper] Table 4: elevator and rudder −40°…40°, 10°/s maximum rate of change of the command.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import numpy.typing as npt

ACTUATOR_NAMES = ("thrust", "elevator", "rudder")
THRUST_UNITS = ("N", "rpm")
N_CONTROLS = 8  # SET_ACTUATOR_CONTROL_TARGET carries eight controls


class ActuatorConfigError(ValueError):
    """An actuator description with a missing, unknown or out-of-range entry; the message names the key."""


@dataclass(frozen=True)
class Actuator:
    """One actuator.

    Attributes:
        name: "thrust", "elevator" or "rudder".
        unit: "N" or "rpm" for thrust, "rad" for the fins.
        max: the range is [-max, max], in `unit`.
        slew_per_s: protective limit on how fast the command may change, unit/s (inf: none).
        time_constant_s: first-order lag of the actuator behind its command (simulator).
        rate_max_per_s: the actuator's own speed limit, unit/s (simulator; inf: none).
        pwm_us: pulse widths at -max, 0 and +max, µs.
        channel: index into SET_ACTUATOR_CONTROL_TARGET's controls and SERVO_OUTPUT_RAW's servo<channel+1>_raw.
        sign: +1, or -1 where the hardware's positive direction opposes the project's convention.
    """

    name: str
    unit: str
    max: float
    channel: int
    slew_per_s: float = math.inf
    time_constant_s: float = 0.1
    rate_max_per_s: float = math.inf
    pwm_us: tuple[float, float, float] = (1100.0, 1500.0, 1900.0)
    sign: int = 1

    def __post_init__(self) -> None:
        where = f"actuators.{self.name}"
        if self.name not in ACTUATOR_NAMES:
            raise ActuatorConfigError(f"actuators.{self.name}: unknown actuator, expected one of {ACTUATOR_NAMES}")
        allowed = THRUST_UNITS if self.name == "thrust" else ("rad",)
        if self.unit not in allowed:
            raise ActuatorConfigError(f"{where}.unit={self.unit!r}: expected one of {allowed}")
        for key in ("max", "time_constant_s"):
            value = getattr(self, key)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ActuatorConfigError(f"{where}.{key}={value!r}: expected a finite number > 0")
        for key in ("slew_per_s", "rate_max_per_s"):
            value = getattr(self, key)
            if not (isinstance(value, int | float) and not math.isnan(value) and value > 0):
                raise ActuatorConfigError(f"{where}.{key}={value!r}: expected a number > 0 (inf: no limit)")
        if self.unit == "rad" and self.max > math.pi / 2:
            raise ActuatorConfigError(f"{where}.max={self.max!r}: a fin deflects at most pi/2 rad")
        lo, mid, hi = (float(v) for v in self.pwm_us)
        if len(self.pwm_us) != 3 or not (500.0 <= lo < mid < hi <= 2500.0):
            raise ActuatorConfigError(f"{where}.pwm_us={list(self.pwm_us)!r}: expected [low, neutral, high] µs, "
                                      "increasing, within 500..2500")  # fmt: skip
        if isinstance(self.channel, bool) or not (isinstance(self.channel, int) and 0 <= self.channel < N_CONTROLS):
            raise ActuatorConfigError(f"{where}.channel={self.channel!r}: expected an integer in 0..{N_CONTROLS - 1}")
        if self.sign not in (1, -1):
            raise ActuatorConfigError(f"{where}.sign={self.sign!r}: expected 1 or -1")

    @classmethod
    def from_dict(cls, name: str, d: Mapping[str, Any]) -> Actuator:
        known = {f for f in cls.__dataclass_fields__ if f != "name"}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ActuatorConfigError(f"actuators.{name}.{unknown[0]}: unknown key (known: {', '.join(sorted(known))})")
        for key in ("unit", "max", "channel"):
            if key not in d:
                raise ActuatorConfigError(f"actuators.{name}.{key}: missing")
        values = dict(d)
        if "pwm_us" in values:
            pwm = values["pwm_us"]
            if not (isinstance(pwm, list | tuple) and len(pwm) == 3 and all(isinstance(v, int | float) for v in pwm)):
                raise ActuatorConfigError(f"actuators.{name}.pwm_us={pwm!r}: expected three numbers")
            values["pwm_us"] = tuple(float(v) for v in pwm)
        return cls(name=name, **values)

    def as_dict(self) -> dict[str, Any]:
        """Plain-JSON form (inf written as the string "inf", which `from_dict` reads back)."""
        d: dict[str, Any] = {"unit": self.unit, "max": self.max, "channel": self.channel, "sign": self.sign,
                             "slew_per_s": self.slew_per_s, "time_constant_s": self.time_constant_s,
                             "rate_max_per_s": self.rate_max_per_s, "pwm_us": list(self.pwm_us)}  # fmt: skip
        return {k: ("inf" if isinstance(v, float) and math.isinf(v) else v) for k, v in d.items()}


def _inf(d: Mapping[str, Any]) -> dict[str, Any]:
    return {k: (math.inf if v == "inf" else v) for k, v in d.items()}


@dataclass(frozen=True)
class ActuatorLimits:
    """The three actuators (thrust, elevator, rudder) of one vehicle, in the project's action order.

    Attributes:
        thrust, elevator, rudder: each `Actuator`.
        name: the vehicle it belongs to (a board or runtime set for one vehicle refuses another's).
    """

    thrust: Actuator
    elevator: Actuator
    rudder: Actuator
    name: str = "vehicle"

    def __post_init__(self) -> None:
        channels = [a.channel for a in self.actuators]
        if len(set(channels)) != 3:
            raise ActuatorConfigError(f"actuators: channels {channels} (thrust, elevator, rudder) must differ")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], name: str = "vehicle") -> ActuatorLimits:
        """From a vehicle file's `[actuators]` table (or `as_dict()`): one table per actuator."""
        unknown = sorted(set(d) - set(ACTUATOR_NAMES))
        if unknown:
            raise ActuatorConfigError(f"actuators.{unknown[0]}: unknown actuator, expected {ACTUATOR_NAMES}")
        parts = {}
        for key in ACTUATOR_NAMES:
            if not isinstance(d.get(key), Mapping):
                raise ActuatorConfigError(f"actuators.{key}: missing (a table with unit, max, channel, …)")
            parts[key] = Actuator.from_dict(key, _inf(d[key]))
        return cls(**parts, name=name)

    def as_dict(self) -> dict[str, Any]:
        return {a.name: a.as_dict() for a in self.actuators}

    @property
    def actuators(self) -> tuple[Actuator, Actuator, Actuator]:
        return (self.thrust, self.elevator, self.rudder)

    @property
    def scale(self) -> npt.NDArray[np.float64]:
        """(3,) physical value of a normalised command of 1: (thrust in its unit, elevator rad, rudder rad)."""
        return np.array([a.max for a in self.actuators])

    @property
    def slew(self) -> npt.NDArray[np.float64]:
        """(3,) protective limit on command change per second (inf where none)."""
        return np.array([a.slew_per_s for a in self.actuators])

    @property
    def channels(self) -> tuple[int, int, int]:
        return (self.thrust.channel, self.elevator.channel, self.rudder.channel)

    @property
    def thrust_max(self) -> float:
        """The thrust command's range is [-thrust_max, thrust_max] in `thrust.unit` (N or rpm)."""
        return self.thrust.max

    @property
    def fin_max_rad(self) -> npt.NDArray[np.float64]:
        """(2,) elevator and rudder ranges, rad."""
        return self.scale[1:3]

    @property
    def fin_slew_rad_s(self) -> npt.NDArray[np.float64]:
        """(2,) elevator and rudder command slew limits, rad/s."""
        return self.slew[1:3]

    def with_fin_slew(self, slew_rad_s: float) -> ActuatorLimits:
        """The same actuators with both fins' command slew limit set to slew_rad_s."""
        return replace(self, elevator=replace(self.elevator, slew_per_s=slew_rad_s),
                       rudder=replace(self.rudder, slew_per_s=slew_rad_s))  # fmt: skip

    def to_physical(self, normalised: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """(..., 3) normalised [-1, 1] -> (..., 3) physical. No clamping."""
        return np.asarray(normalised, dtype=float) * self.scale

    def to_normalised(self, physical: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """(..., 3) physical -> (..., 3) normalised. No clamping."""
        return np.asarray(physical, dtype=float) / self.scale

    def clamp_physical(self, physical: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """(..., 3) physical command clamped to the ranges."""
        return np.clip(np.asarray(physical, dtype=float), -self.scale, self.scale)

    def _pwm(self) -> tuple[npt.NDArray[np.float64], ...]:
        pwm = np.array([a.pwm_us for a in self.actuators])
        sign = np.array([float(a.sign) for a in self.actuators])
        return pwm[:, 0], pwm[:, 1], pwm[:, 2], sign

    def to_pwm_us(self, physical: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """(..., 3) physical -> (..., 3) PWM pulse width in µs (clamped to the range), through each sign."""
        lo, mid, hi, sign = self._pwm()
        n = sign * np.clip(self.to_normalised(physical), -1.0, 1.0)
        return np.where(n >= 0, mid + n * (hi - mid), mid + n * (mid - lo))

    def from_pwm_us(self, pwm_us: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """(..., 3) PWM pulse width in µs -> (..., 3) physical, in the project's sign convention."""
        lo, mid, hi, sign = self._pwm()
        p = np.asarray(pwm_us, dtype=float)
        n = np.where(p >= mid, (p - mid) / (hi - mid), (p - mid) / (mid - lo))
        return self.to_physical(sign * n)

