"""The roughly tuned PID attitude controller that drives the data-generating runs (§3.1.2, §4.2) and, in
`auv-runtime --controller pid`, the data-collection flights (the sysid mission); numpy only.

Heading by rudder; depth by elevator through a pitch reference (mode DEPTH) or pitch directly (mode PITCH);
thrust by a schedule. Updated at 1 Hz and held between updates; fin commands obey the vehicle's slew limit on
their rate of change (Table 4's 10°/s on the micro-AUV: each update moves a fin command by at most 10°).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from runtime.core.actuators import ActuatorLimits
from runtime.core.kinematics import wrap_pi


class PidMode(enum.Enum):
    """What the second reference channel holds."""

    DEPTH = "depth"  # reference[:, 1] is a depth in m (simulation profile)
    PITCH = "pitch"  # reference[:, 1] is a pitch angle in rad (field profile)


@dataclass(frozen=True)
class PidGains:
    """Gains (SI, per rad of error) and the update period."""

    kp_heading: float = 0.8
    ki_heading: float = 0.01
    kd_heading: float = 0.6
    kp_depth_rad_m: float = 0.2
    max_pitch_ref_rad: float = math.radians(20.0)
    kp_pitch: float = 0.6
    ki_pitch: float = 0.02
    kd_pitch: float = 1.0
    integral_limit: float = 5.0
    period_s: float = 1.0

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"PidGains.{name}={value!r}: must be finite and >= 0")
        if self.period_s <= 0:
            raise ValueError(f"PidGains.period_s={self.period_s!r}: must be > 0")


@dataclass(frozen=True)
class PidState:
    """Integrators (B, 2) of heading and pitch error, and the last (B, 3) command."""

    integral: np.ndarray
    last_cmd: np.ndarray


class AttitudePid:
    """Batched PID: (B, 6) η, (B, 6) ν, (B, 3) reference (ψ, depth or θ, thrust) -> (B, 3) command."""

    def __init__(self, limits: ActuatorLimits, mode: PidMode, gains: PidGains = PidGains()) -> None:
        self.limits = limits
        self.mode = mode
        self.gains = gains

    def reset(self, batch: int, thrust_n: np.ndarray | float = 0.0) -> PidState:
        last = np.zeros((batch, 3))
        last[:, 0] = thrust_n
        return PidState(integral=np.zeros((batch, 2)), last_cmd=last)

    def command(self, state: PidState, eta: np.ndarray, nu: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, PidState]:
        g = self.gains
        e_psi = wrap_pi(ref[:, 0] - eta[:, 5])
        if self.mode is PidMode.DEPTH:
            # Deeper (z_ref > z, z down) needs the nose down (θ < 0).
            theta_ref = np.clip(-g.kp_depth_rad_m * (ref[:, 1] - eta[:, 2]), -g.max_pitch_ref_rad, g.max_pitch_ref_rad)
        else:
            theta_ref = ref[:, 1]
        e_theta = theta_ref - eta[:, 4]
        integral = np.clip(
            state.integral + g.period_s * np.stack([e_psi, e_theta], -1), -g.integral_limit, g.integral_limit
        )
        rudder = g.kp_heading * e_psi + g.ki_heading * integral[:, 0] - g.kd_heading * nu[:, 5]
        elevator = g.kp_pitch * e_theta + g.ki_pitch * integral[:, 1] - g.kd_pitch * nu[:, 4]
        raw = np.stack([ref[:, 2], elevator, rudder], -1)
        step = self.limits.fin_slew_rad_s * g.period_s
        cmd = raw.copy()
        cmd[:, 1:] = np.clip(raw[:, 1:], state.last_cmd[:, 1:] - step, state.last_cmd[:, 1:] + step)
        cmd = self.limits.clamp_physical(cmd)
        return cmd, PidState(integral=integral, last_cmd=cmd)


class PidController:
    """The PID as the daemon's controller, for one vehicle: the same interface as `runtime.mppi.Mppi`
    (reset, applied, hold_thrust, command), the reference being the current tick's (lead_steps = 0, horizon 1).

    Args:
        limits: the vehicle's actuators (ranges, slew limits).
        variant: "attitude" (state φ, θ, ψ, p, q, r: heading and pitch, PidMode.PITCH) or "6dof" ([η, ν]: heading
            and depth, PidMode.DEPTH).
        gains: PidGains.
    """

    horizon = 1
    lead_steps = 0

    def __init__(self, limits: ActuatorLimits, variant: str, gains: PidGains = PidGains()) -> None:
        if variant not in ("attitude", "6dof"):
            raise ValueError(f"variant={variant!r}: expected 'attitude' or '6dof'")
        self.variant = variant
        self.pid = AttitudePid(limits, PidMode.PITCH if variant == "attitude" else PidMode.DEPTH, gains)
        self.limits = limits
        self.reset()

    def reset(self, a_prev: np.ndarray | None = None) -> None:
        a = np.zeros(3) if a_prev is None else np.asarray(a_prev, dtype=float)
        self.a_prev = self.limits.clamp_physical(a)
        self.state = PidState(integral=np.zeros((1, 2)), last_cmd=self.a_prev[None].copy())
        self.thrust = float(self.a_prev[0])

    def applied(self, action: np.ndarray) -> None:
        self.a_prev = self.limits.clamp_physical(np.asarray(action, dtype=float))
        self.state = PidState(integral=self.state.integral, last_cmd=self.a_prev[None].copy())

    def hold_thrust(self, thrust: np.ndarray) -> None:
        self.thrust = float(np.asarray(thrust).reshape(-1)[0])

    def command(self, x0: np.ndarray, reference: np.ndarray, elapsed_steps: int = 1) -> PidStep:
        """One PID update from state x0 (n,) towards reference (1, n) (the state wanted now)."""
        x, ref = np.asarray(x0, dtype=float), np.asarray(reference, dtype=float)[0]
        eta, nu = np.zeros((1, 6)), np.zeros((1, 6))
        if self.variant == "attitude":
            eta[0, 3:6], nu[0, 3:6] = x[0:3], x[3:6]
            r = np.array([[ref[2], ref[1], self.thrust]])
        else:
            eta[0], nu[0] = x[0:6], x[6:12]
            r = np.array([[ref[5], ref[2], self.thrust]])
        cmd, self.state = self.pid.command(self.state, eta, nu, r)
        self.a_prev = cmd[0].copy()
        return PidStep(self.a_prev.copy())


@dataclass(frozen=True)
class PidStep:
    """One PID update: the command (the fields MPPI reports too, without an optimisation behind them)."""

    action: np.ndarray
    ok: bool = True
    cost_min: float = float("nan")
    effective_samples: float = float("nan")
