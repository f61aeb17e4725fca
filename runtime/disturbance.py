"""Offset-free MPPI: a disturbance observer and a trim estimate, so that a hold has no steady offset whatever the
model's bias. numpy only.

    observer = DisturbanceObserver(model.predict, ObserverConfig.for_model(model.metadata.fields, tau_s, bound))
    mppi = Mppi(model.score, H, weights, dt, limits, config, observer=observer, trim=TrimEstimate(tau_trim, dt))

The model is augmented with a disturbance d (n_nu,) on ν̇, held constant over the horizon:

    ν̇ = F_PINN(ν, A, …) + d        (the rollout graph's `disturbance` input, export.onnx_graphs)

On ν̇ rather than on the state increment: the kinematics (eq 1, 3) are exact and what a model gets wrong are the
forces of eq (8)-(9); a constant force error is a constant ν̇ error, and added there it moves the rates, and through
the exact kinematics the angles and the position, over the horizon as the real force does. An additive error on
the state increment would also shift the angles by a fixed amount per step that no action can change.

Each control step, the one-step prediction made at the last step, from the state then with the command actually
applied (and the one before it) and the d of then, x̂_k = F(x_{k−1}, A_{k−1}, A_{k−2}; d_{k−1}), is compared with
the state measured now. Its velocity error e = ν_k − ν̂_k, divided by the model's sensitivity s_i = ∂ν̂_i/∂d_i
(dt for an undamped axis, less for a damped one; measured through the model by a finite difference after each
reset), is the innovation in ν̇ units, and

    d_k = clip(d_{k−1} + L ⊙ clip(e / s, ±b), ±b)

an integrator of the prediction error: at a constant disturbance and setpoint it settles where the model's
prediction is the measurement, so the hold has no offset (Pannocchia & Rawlings 2003, AIChE J. 49(2); Maeder,
Borrelli & Morari 2009, Automatica 45(10)). The gain L per component is the steady-state Kalman gain of a random
walk d that may drift by its bound b in τ seconds (Q = b² dt / τ), seen through the innovation's measurement noise
(R = 2 σ² / s², σ the sensor noise of that velocity: the field profile's gyro noise the model's metadata carries, 0
for the simulation profile's exact state), and at most 1 − exp(−dt/τ): the filter's time constant is τ, or longer
where the noise asks for it. Bounded twice (the innovation and d itself at ±b, b a share of the training data's ν̇
spread), so that a telemetry glitch moves d by at most L b. Reset (d = 0) on `reset()`: at a mission start, a
failsafe, a ground-station STOP and after a telemetry gap of more than GAP_RESET_STEPS control steps; a step that
follows missed ticks makes no update (the prediction was for one step).

With a cost centred on zero, MPPI trades the state error against the command the vehicle needs to hold it (the
REMUS 100's elevator holds its buoyancy with +6° to +9°) and settles short of the reference. `TrimEstimate` is the
running mean of the applied commands (time constant τ_trim), the graph's `a_ref`: at a steady hold it is the trim,
and eq (24)'s Q_A term then penalises only the distance from it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from firmware_bridge.sensors import DvlConfig, NoiseConfig

# (x (n,), action (3,), a_prev (3,), disturbance (n_nu,)) -> (n,) the state one control step later
PredictFn = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]

GAP_RESET_STEPS = 3  # a telemetry gap of more control steps than this forgets d
SENSITIVITY_RANGE = (0.05, 1.5)  # s_i / dt is held to this range (a finite difference through a stiff model)


class DisturbanceError(ValueError):
    """An observer or trim setting out of range, or a state of the wrong shape."""


@dataclass(frozen=True)
class ObserverConfig:
    """The observer's settings.

    Attributes:
        dt_s: the control period (the model's step), s.
        bound: (n_nu,) the largest |d| per ν component (m/s², rad/s²), > 0.
        noise_std: (n_nu,) the sensor noise σ of each velocity (m/s, rad/s), >= 0.
        time_constant_s: τ, the filter's shortest time constant, s.
    """

    dt_s: float
    bound: tuple[float, ...]
    noise_std: tuple[float, ...]
    time_constant_s: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.dt_s) and self.dt_s > 0):
            raise DisturbanceError(f"dt_s={self.dt_s!r}: expected a finite value > 0")
        if len(self.bound) not in (3, 6) or not all(math.isfinite(b) and b > 0 for b in self.bound):
            raise DisturbanceError(f"bound={self.bound!r}: expected 3 or 6 finite values > 0")
        if len(self.noise_std) != len(self.bound) or not all(math.isfinite(s) and s >= 0 for s in self.noise_std):
            raise DisturbanceError(f"noise_std={self.noise_std!r}: expected {len(self.bound)} finite values >= 0")
        if not (math.isfinite(self.time_constant_s) and self.time_constant_s > 0):
            raise DisturbanceError(f"time_constant_s={self.time_constant_s!r}: expected a finite value > 0")

    @classmethod
    def for_model(cls, fields: dict[str, Any], time_constant_s: float, bound_share: float) -> ObserverConfig:
        """The settings for an exported model from its metadata (`runtime.onnx_model.ModelMetadata.fields`): dt,
        the bound as `bound_share` of the training data's ν̇ spread (scaling out_std), the sensor noise of the
        dataset's profile (`sensor_noise`)."""
        n_nu = 6 if fields["variant"] == "6dof" else 3
        spread = np.asarray(fields["scaling"]["out_std"][:n_nu], dtype=float)
        return cls(dt_s=float(fields["dt_s"]), bound=tuple(float(v) for v in bound_share * spread),
                   noise_std=sensor_noise(fields.get("dataset") or {}, fields["variant"]),
                   time_constant_s=time_constant_s)  # fmt: skip

    def gain(self, sensitivity: np.ndarray) -> np.ndarray:
        """(n_nu,) the gain L for the model's sensitivities s (n_nu,) (see the module docstring)."""
        b, sigma = np.asarray(self.bound), np.asarray(self.noise_std)
        l_max = 1.0 - math.exp(-self.dt_s / self.time_constant_s)
        q = b * b * self.dt_s / self.time_constant_s
        r = 2.0 * sigma * sigma / (sensitivity * sensitivity)
        kalman = np.ones_like(b)  # noise-free: the measurement is exact, the gain is τ's alone
        noisy = r > 0
        rho = q[noisy] / r[noisy]
        kalman[noisy] = (-rho + np.sqrt(rho * rho + 4.0 * rho)) / 2.0
        return np.minimum(kalman, l_max)


def sensor_noise(dataset: dict[str, Any], variant: str) -> tuple[float, ...]:
    """(n_nu,) σ of the measured velocities on the profile the model was trained for: the field and dvl profiles'
    gyro noise (the generator's, or the board's default for imported logs) on p, q, r and the dvl profile's DVL
    noise on u, v, w; 0 on the simulation profile (its telemetry is the exact state)."""
    n_nu = 6 if variant == "6dof" else 3
    profile = dataset.get("profile")
    if profile not in ("field", "dvl"):
        return (0.0,) * n_nu
    generator = dataset.get("generator") or {}
    gyro = float(generator.get("gyro_noise_rad_s", NoiseConfig().gyro_noise_rad_s))
    dvl = float(generator.get("dvl_noise_m_s", DvlConfig().noise_m_s))  # the runtime acts on single readings
    return (dvl,) * (n_nu - 3) + (gyro,) * 3


class DisturbanceObserver:
    """The disturbance estimate of offset-free MPPI (see the module docstring).

    Args:
        predict: the model's one-step prediction (PredictFn), e.g. `runtime.onnx_model.OnnxModel.predict`.
        config: ObserverConfig.
    Attributes:
        d: (n_nu,) the estimate; gain: (n_nu,) L (None until the first update after a reset); updates, skipped:
        counts of updates made and of steps that made none (missed ticks, a non-finite prediction).
    """

    def __init__(self, predict: PredictFn, config: ObserverConfig) -> None:
        self.predict, self.config = predict, config
        self.n_nu = len(config.bound)
        self.bound = np.asarray(config.bound, dtype=float)
        self.updates = self.skipped = 0
        self.reset()

    def reset(self) -> None:
        """Forget d (zero) and the pending prediction; the sensitivity is measured again at the next update."""
        self.d = np.zeros(self.n_nu)
        self.gain: np.ndarray | None = None
        self._pending: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None

    def update(self, x: np.ndarray, elapsed_steps: int = 1) -> np.ndarray:
        """The estimate for this control step, from the state measured now (n,); returns d (n_nu,)."""
        x = np.asarray(x, dtype=float)
        if x.shape[-1:] != (2 * self.n_nu,) or x.ndim != 1:
            raise DisturbanceError(f"state has shape {x.shape}, expected ({2 * self.n_nu},)")
        pending, self._pending = self._pending, None
        if elapsed_steps > GAP_RESET_STEPS:
            self.reset()
            return self.d.copy()
        if pending is None or elapsed_steps != 1 or not np.isfinite(x).all():
            self.skipped += int(pending is not None)
            return self.d.copy()
        x_prev, a, a_prev, d_then = pending
        predicted = np.asarray(self.predict(x_prev, a, a_prev, d_then), dtype=float)
        if predicted.shape != x.shape or not np.isfinite(predicted).all():
            self.skipped += 1
            return self.d.copy()
        if self.gain is None:
            self.gain = self.config.gain(self._sensitivity(x_prev, a, a_prev, d_then, predicted))
        innovation = (x[-self.n_nu:] - predicted[-self.n_nu:]) / self._s
        step = self.gain * np.clip(innovation, -self.bound, self.bound)
        self.d = np.clip(d_then + step, -self.bound, self.bound)
        self.updates += 1
        return self.d.copy()

    def _sensitivity(self, x: np.ndarray, a: np.ndarray, a_prev: np.ndarray, d: np.ndarray,
                     base: np.ndarray) -> np.ndarray:  # fmt: skip
        """(n_nu,) ∂ν̂_i/∂d_i at this state, by a finite difference of 10 % of the bound; held to SENSITIVITY_RANGE
        of dt."""
        dt = self.config.dt_s
        s = np.empty(self.n_nu)
        for i in range(self.n_nu):
            delta = np.zeros(self.n_nu)
            delta[i] = 0.1 * self.bound[i]
            moved = np.asarray(self.predict(x, a, a_prev, d + delta), dtype=float)
            s[i] = (moved[self.n_nu + i] - base[self.n_nu + i]) / delta[i] if np.isfinite(moved).all() else dt
        self._s = np.clip(np.nan_to_num(s, nan=dt), SENSITIVITY_RANGE[0] * dt, SENSITIVITY_RANGE[1] * dt)
        return self._s

    def remember(self, x: np.ndarray, action: np.ndarray, a_prev: np.ndarray) -> None:
        """The state this step started from and the command sent in it (a_prev: the one before it): the next
        update compares their prediction with what is measured then."""
        self._pending = (np.asarray(x, dtype=float).copy(), np.asarray(action, dtype=float).copy(),
                         np.asarray(a_prev, dtype=float).copy(), self.d.copy())  # fmt: skip

    def applied(self, action: np.ndarray) -> None:
        """The command the actuators hold is another than the one remembered (it could not be sent)."""
        if self._pending is not None:
            x, _, a_prev, d = self._pending
            self._pending = (x, np.asarray(action, dtype=float).copy(), a_prev, d)


class TrimEstimate:
    """The running mean of the applied commands, the action cost's centre a_ref (see the module docstring).

    Args:
        time_constant_s: τ_trim, s; dt_s: the control period.
    """

    def __init__(self, time_constant_s: float, dt_s: float) -> None:
        if not (math.isfinite(time_constant_s) and time_constant_s > 0):
            raise DisturbanceError(f"time_constant_s={time_constant_s!r}: expected a finite value > 0")
        self.alpha = 1.0 - math.exp(-dt_s / time_constant_s)
        self.value = np.zeros(3)

    def reset(self, a: np.ndarray) -> None:
        self.value = np.asarray(a, dtype=float).copy()

    def update(self, a: np.ndarray) -> np.ndarray:
        """Move towards the command applied over the last step; returns the estimate."""
        self.value = self.value + self.alpha * (np.asarray(a, dtype=float) - self.value)
        return self.value.copy()
