"""Actuator ranges, signs and PWM mapping of the micro-AUV, defined once for link, board and simulator.

Signs (body frame x forward, y starboard, z down):
    thrust   > 0 pushes the vehicle forward (+x).
    elevator > 0 gives a nose-up pitching moment (+M, θ increases, the vehicle climbs when moving ahead).
    rudder   > 0 gives a nose-to-starboard yawing moment (+N, r > 0, the vehicle turns to starboard).

Normalised commands in [-1, 1] (SET_ACTUATOR_CONTROL_TARGET) map linearly onto the physical ranges below, and
PWM 1100–1900 µs (1500 neutral) maps linearly onto the same [-1, 1].

References:
    [paper] Table 4: elevator and rudder −40°…40°, 10°/s maximum rate of change of the command.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

PWM_NEUTRAL_US = 1500.0
PWM_HALF_RANGE_US = 400.0


@dataclass(frozen=True)
class ActuatorLimits:
    """Physical ranges of the three actuators and the protective limit on command slew.

    Attributes:
        thrust_max_n: thrust range is [-thrust_max_n, thrust_max_n] (bidirectional ESC).
        fin_max_rad: elevator and rudder range is [-fin_max_rad, fin_max_rad] (Table 4: 40°).
        fin_slew_rad_s: maximum rate of change of a fin command (Table 4: 10°/s).
    """

    thrust_max_n: float = 30.0
    fin_max_rad: float = math.radians(40.0)
    fin_slew_rad_s: float = math.radians(10.0)

    def __post_init__(self) -> None:
        for name in ("thrust_max_n", "fin_max_rad", "fin_slew_rad_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"ActuatorLimits.{name}={value!r}: must be finite and > 0")
        if self.fin_max_rad > math.radians(90.0):
            raise ValueError(f"ActuatorLimits.fin_max_rad={self.fin_max_rad!r}: at most pi/2")

    @property
    def scale(self) -> npt.NDArray[np.float64]:
        """(3,) physical value of a normalised command of 1: (thrust N, elevator rad, rudder rad)."""
        return np.array([self.thrust_max_n, self.fin_max_rad, self.fin_max_rad])

    def to_physical(self, normalised: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """(..., 3) normalised [-1, 1] -> (..., 3) physical (N, rad, rad). No clamping."""
        return np.asarray(normalised, dtype=float) * self.scale

    def to_normalised(self, physical: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """(..., 3) physical (N, rad, rad) -> (..., 3) normalised. No clamping."""
        return np.asarray(physical, dtype=float) / self.scale

    def clamp_physical(self, physical: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """(..., 3) physical command clamped to the ranges."""
        return np.clip(np.asarray(physical, dtype=float), -self.scale, self.scale)

    def to_pwm_us(self, physical: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """(..., 3) physical -> (..., 3) PWM pulse width in µs, 1100–1900 over the range, 1500 neutral."""
        normalised = np.clip(self.to_normalised(physical), -1.0, 1.0)
        return PWM_NEUTRAL_US + PWM_HALF_RANGE_US * normalised

    def from_pwm_us(self, pwm_us: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """(..., 3) PWM pulse width in µs -> (..., 3) physical."""
        return self.to_physical((np.asarray(pwm_us, dtype=float) - PWM_NEUTRAL_US) / PWM_HALF_RANGE_US)


MICRO_AUV_ACTUATORS = ActuatorLimits()
