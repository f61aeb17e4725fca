"""The board's sensors: what each profile measures of the plant's true state.

- `simulation`: the full true state (the paper's simulation platform, §3), including position and body velocities.
- `field`: the micro-AUV of §4: INS attitude and rates, a depth gauge, an IMU's specific force; no linear velocity
  (no DVL). White noise per sample on every channel and a constant gyro bias per run, seeded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from firmware_bridge.messages import SensorProfile, TelemetryRecord, wrap_two_pi


@dataclass(frozen=True)
class NoiseConfig:
    """Sensor noise of the field profile (σ of white noise per sample; gyro bias σ per run), seeded.

    The defaults are those of the field dataset generator (tools/datagen.py).
    """

    gyro_noise_rad_s: float = 0.005
    gyro_bias_rad_s: float = 0.002
    attitude_noise_rad: float = math.radians(0.2)
    heading_noise_rad: float = math.radians(0.5)
    depth_noise_m: float = 0.02
    accel_noise_m_s2: float = 0.05
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("gyro_noise_rad_s", "gyro_bias_rad_s", "attitude_noise_rad", "heading_noise_rad",
                     "depth_noise_m", "accel_noise_m_s2"):  # fmt: skip
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value <= 1.0):
                raise ValueError(f"NoiseConfig.{name}={value!r}: must be in [0, 1]")


class SensorModel:
    """Maps the plant's true record onto what the board's sensors report for the profile."""

    def __init__(self, profile: SensorProfile, noise: NoiseConfig = NoiseConfig()) -> None:
        self.profile = profile
        self.noise = noise
        self._rng = np.random.default_rng(noise.seed)
        self.gyro_bias_rad_s = self._rng.normal(0.0, noise.gyro_bias_rad_s, size=3)

    def measure(self, truth: TelemetryRecord) -> TelemetryRecord:
        if self.profile is SensorProfile.SIMULATION:
            return truth
        n, rng = self.noise, self._rng
        att = rng.normal(0.0, [n.attitude_noise_rad, n.attitude_noise_rad, n.heading_noise_rad])
        gyro = self.gyro_bias_rad_s + rng.normal(0.0, n.gyro_noise_rad_s, size=3)
        acc = rng.normal(0.0, n.accel_noise_m_s2, size=3)
        return replace(
            truth,
            roll_rad=truth.roll_rad + float(att[0]),
            pitch_rad=truth.pitch_rad + float(att[1]),
            yaw_rad=wrap_two_pi(truth.yaw_rad + float(att[2])),
            roll_rate_rad_s=truth.roll_rate_rad_s + float(gyro[0]),
            pitch_rate_rad_s=truth.pitch_rate_rad_s + float(gyro[1]),
            yaw_rate_rad_s=truth.yaw_rate_rad_s + float(gyro[2]),
            depth_m=truth.depth_m + float(rng.normal(0.0, n.depth_noise_m)),
            accel_x_m_s2=truth.accel_x_m_s2 + float(acc[0]),
            accel_y_m_s2=truth.accel_y_m_s2 + float(acc[1]),
            accel_z_m_s2=truth.accel_z_m_s2 + float(acc[2]),
            north_m=None,
            east_m=None,
            down_m=None,
            u_m_s=None,
            v_m_s=None,
            w_m_s=None,
        )
