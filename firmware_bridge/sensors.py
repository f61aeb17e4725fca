"""The board's sensors: what each profile measures of the plant's true state.

- `simulation`: the full true state (the paper's simulation platform, §3), including position and body velocities.
- `field`: the micro-AUV of §4: INS attitude and rates, a depth gauge, an IMU's specific force; no linear velocity
  (no DVL). White noise per sample on every channel and a constant gyro bias per run, seeded.
- `dvl`: the field profile's sensors plus a Doppler velocity log (`Dvl`): body velocities at the DVL's own rate
  with white noise, an optional constant bias per run, seeded dropouts and none near the surface, and the
  position dead-reckoned from them. `auv-datagen --profile dvl` draws its DVL readings from the same class.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from firmware_bridge.messages import SensorProfile, TelemetryRecord, body_to_ned_rotation, wrap_two_pi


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


@dataclass(frozen=True)
class DvlConfig:
    """A Doppler velocity log (bottom track) of the `dvl` profile, seeded.

    Attributes:
        rate_hz: velocity readings per second (a 5 Hz ping rate is typical of a survey AUV's DVL).
        noise_m_s: σ of the white noise on each body axis per reading.
        bias_m_s: σ of a constant per-run bias on each axis (drawn once; 0: none).
        dropouts_per_min: mean number of dropouts (lost bottom lock) a minute, each starting at a reading drawn
            at that rate; 0: none.
        dropout_mean_s: mean length of a dropout (exponentially distributed).
        surface_blank_m: no reading while the vehicle is shallower than this (aerated water and a hull awash:
            no bottom lock near the surface).
        seed: seed of the noise, bias and dropouts (a stream of its own: the other sensors' draws do not move).
    """

    rate_hz: float = 5.0
    noise_m_s: float = 0.01
    bias_m_s: float = 0.0
    dropouts_per_min: float = 0.0
    dropout_mean_s: float = 3.0
    surface_blank_m: float = 0.5
    seed: int = 0

    def __post_init__(self) -> None:
        for name, lo, hi in (("rate_hz", 0.1, 100.0), ("noise_m_s", 0.0, 1.0), ("bias_m_s", 0.0, 1.0),
                             ("dropouts_per_min", 0.0, 60.0), ("dropout_mean_s", 0.01, 3600.0),
                             ("surface_blank_m", 0.0, 100.0)):  # fmt: skip
            value = getattr(self, name)
            if not (math.isfinite(value) and lo <= value <= hi):
                raise ValueError(f"DvlConfig.{name}={value!r}: must be in [{lo:g}, {hi:g}]")

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


DVL_SEED_SALT = 0xD71  # the DVL's random stream: SeedSequence([seed, salt])


class Dvl:
    """The DVL of n vehicles at once (the board has one, auv-datagen a batch), read every `config.period_s`.

    Each `read` draws the same random numbers whatever the readings' validity (a dropout does not shift the
    stream): a seed gives the same readings for the same vehicles read at the same times (one model, the same
    statistics on the board and offline; the draws themselves differ between a batch of n and a single vehicle).
    The dead-reckoned position integrates the last valid velocity, rotated to NED with the attitude the INS gave
    at its reading, over the time to the next reading (held through a dropout: there the drift grows).
    """

    def __init__(self, config: DvlConfig, n: int = 1) -> None:
        self.config = config
        self._rng = np.random.default_rng([config.seed, DVL_SEED_SALT])
        self.bias = self._rng.normal(0.0, config.bias_m_s, size=(n, 3))
        self._dropout_left = np.zeros(n)
        self.position = np.zeros((n, 2))  # dead-reckoned north, east, m (from where the first reading was)
        self._v_ned = np.zeros((n, 3))
        self._t: float | None = None

    def read(self, t_s: float, v_body: np.ndarray, depth_m: np.ndarray,
             att_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
        """One reading at t_s of the true body velocities v_body (n, 3) at depths (n,), with the INS attitude
        att_rad (n, 3) φ θ ψ: returns the measured body velocities (n, 3), their validity (n,) and the
        dead-reckoned north, east (n, 2) at t_s (from the readings before it)."""
        c, rng = self.config, self._rng
        v_body, depth_m, att_rad = (np.asarray(a, dtype=float) for a in (v_body, depth_m, att_rad))
        if self._t is not None:
            self.position = self.position + self._v_ned[:, :2] * (t_s - self._t)
            self._dropout_left = self._dropout_left - (t_s - self._t)
        self._t = t_s
        noise = rng.normal(0.0, c.noise_m_s, size=v_body.shape)
        start = rng.random(v_body.shape[0]) < c.dropouts_per_min / 60.0 * c.period_s
        length = rng.exponential(c.dropout_mean_s, size=v_body.shape[0])
        self._dropout_left = np.where(start & (self._dropout_left <= 0), length, self._dropout_left)
        valid = (self._dropout_left <= 0) & (depth_m >= c.surface_blank_m)
        measured = v_body + self.bias + noise
        v_ned = np.einsum("nij,nj->ni", body_to_ned_rotation(att_rad), measured)
        self._v_ned = np.where(valid[:, None], v_ned, self._v_ned)
        return measured, valid, self.position.copy()


class SensorModel:
    """Maps the plant's true record onto what the board's sensors report for the profile."""

    def __init__(self, profile: SensorProfile, noise: NoiseConfig = NoiseConfig(),
                 dvl: DvlConfig = DvlConfig()) -> None:  # fmt: skip
        self.profile = profile
        self.noise = noise
        self._rng = np.random.default_rng(noise.seed)
        self.gyro_bias_rad_s = self._rng.normal(0.0, noise.gyro_bias_rad_s, size=3)
        self.dvl = Dvl(dvl) if profile is SensorProfile.DVL else None
        self._next_dvl_ms = 0.0

    def measure(self, truth: TelemetryRecord) -> TelemetryRecord:
        if self.profile is SensorProfile.SIMULATION:
            return truth
        n, rng = self.noise, self._rng
        att = rng.normal(0.0, [n.attitude_noise_rad, n.attitude_noise_rad, n.heading_noise_rad])
        gyro = self.gyro_bias_rad_s + rng.normal(0.0, n.gyro_noise_rad_s, size=3)
        acc = rng.normal(0.0, n.accel_noise_m_s2, size=3)
        measured = replace(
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
        if self.dvl is None or truth.time_boot_ms < self._next_dvl_ms - 1e-6:
            return measured
        # a DVL reading in this set (the first set at or after each of its instants)
        self._next_dvl_ms = max(self._next_dvl_ms + 1000.0 * self.dvl.config.period_s, truth.time_boot_ms)
        if truth.u_m_s is None or truth.v_m_s is None or truth.w_m_s is None:
            raise ValueError("the dvl profile needs the plant's true u, v, w")
        att = np.array([[measured.roll_rad, measured.pitch_rad, measured.yaw_rad]])
        v_true = np.array([[truth.u_m_s, truth.v_m_s, truth.w_m_s]])
        v, valid, pos = self.dvl.read(truth.time_boot_ms / 1000.0, v_true, np.array([truth.depth_m]), att)
        if not valid[0]:
            return measured  # a dropout: no reading, no message
        return replace(measured, north_m=float(pos[0, 0]), east_m=float(pos[0, 1]), down_m=measured.depth_m,
                       u_m_s=float(v[0, 0]), v_m_s=float(v[0, 1]), w_m_s=float(v[0, 2]))
