"""MPPI (§2.3): model predictive path integral control of eq (24) with the PINN rollout of eq (23).

Each control step samples K action sequences around the nominal one (the last solution shifted by a step),
makes each feasible (actuator ranges and the fins' slew rate: the constraint g(S, A) ≤ 0 of eq 24), scores all K
in one call of the rollout model (`runtime.onnx_model.OnnxModel.score`, or any function of the same signature such
as the numpy reference `runtime.core.rollout.score`), and returns the cost-weighted mean of the sequences' first action:

    w_k = exp(−(J_k − min J) / λ),   U ← Σ w_k A_k / Σ w_k,   command = U_0.

A convex combination of feasible sequences is feasible, so the command keeps the limits and the slew without a
second clip. A sample whose cost is not finite gets weight 0; if no sample is finite the step fails and the
controller holds its last command (never NaN).

Offset-free (`runtime.disturbance`): with an observer, each step first updates the disturbance estimate d from the
last step's prediction error and scores the samples with d added to the model's ν̇ over the horizon; with a trim
estimate, the action cost is centred on it (the graph's a_ref) instead of on zero. The score function then takes
the keywords `disturbance` and `a_ref`.

References:
    [paper] §2.3, eq (23)-(24); Williams et al., "Information theoretic MPC for model-based reinforcement
    learning", ICRA 2017 (the update rule).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from runtime.core.actuators import ActuatorLimits
from runtime.core.cost import CostWeights
from runtime.disturbance import DisturbanceObserver, TrimEstimate

# (x0 (n,), actions (K, H, 3), reference (H, n), a_prev (3,), weights[, disturbance=(n_nu,), a_ref=(3,)]) -> (K,)
ScoreFn = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray, CostWeights], np.ndarray]


class MppiError(ValueError):
    """An MPPI setting out of range, or an input of the wrong shape or not finite."""


FIN_NOISE_SHARE = 0.15  # the fins' sampling σ by default: this share of each fin's range


def default_noise_std(limits: ActuatorLimits) -> tuple[float, float, float]:
    """MPPI's sampling σ when none is set: none on the thrust (the missions hold it), FIN_NOISE_SHARE of each
    fin's range (6° on ±40° fins)."""
    fin = limits.fin_max_rad
    return (0.0, FIN_NOISE_SHARE * float(fin[0]), FIN_NOISE_SHARE * float(fin[1]))


@dataclass(frozen=True)
class MppiConfig:
    """MPPI settings (the paper's: K = 1000 samples, horizon 10 fixed by the rollout model).

    Attributes:
        samples: K, sequences scored per step (one of them is the nominal sequence itself).
        temperature: λ of the update, in cost units; smaller follows the best sample more closely.
        noise_std: σ of the Gaussian perturbation per step of (thrust in its unit, elevator rad, rudder rad); None:
            `default_noise_std` of the vehicle's actuators (no thrust noise, FIN_NOISE_SHARE of each fin's range).
        noise_smoothing: β in [0, 1) of the perturbation's correlation in time, an AR(1) over the horizon:
            ε_i ← β ε_{i−1} + √(1 − β²) ε_i, the same σ at every step; 0: white noise, each step drawn on its own.
            Correlated samples are smoother sequences (a turn held over several steps rather than a new
            direction each step); measured in closed loop, they help K = 1000 and hurt K = 100
            (docs/closed_loop.md).
        noise_scales: multipliers of σ, given to the samples in turn (1, 2, … of K, the pairs of antithetic
            sampling sharing one): (1, 0.25) draws every second sample at σ/4, corrections of the size a hold
            needs (measured: no better hold at K = 100 than one σ); (1,) draws every sample at σ.
        antithetic: draw the perturbations in pairs, ε and −ε (the nominal sequence stays sample 0), so that
            their plain mean is exactly zero: where the weights are nearly even (a temperature λ large against the
            spread of the costs) the update then moves by the costs' preference only, not by the sampling error of
            the mean (σ/√K per step, which is what makes a small K's command jitter).
        seed: seed of the sampling noise.
    """

    samples: int = 1000
    temperature: float = 0.5
    noise_std: tuple[float, float, float] | None = None
    noise_smoothing: float = 0.0
    noise_scales: tuple[float, ...] = (1.0,)
    antithetic: bool = True
    seed: int = 0

    def __post_init__(self) -> None:
        if not (isinstance(self.samples, int) and 2 <= self.samples <= 1_000_000):
            raise MppiError(f"samples={self.samples!r}: expected an integer in 2..1000000")
        if not (math.isfinite(self.temperature) and self.temperature > 0):
            raise MppiError(f"temperature={self.temperature!r}: expected a finite value > 0")
        sigma = self.noise_std
        if sigma is not None and (len(sigma) != 3 or not all(math.isfinite(s) and s >= 0 for s in sigma)):
            raise MppiError(f"noise_std={self.noise_std!r}: expected three finite values >= 0")
        if not (math.isfinite(self.noise_smoothing) and 0.0 <= self.noise_smoothing < 1.0):
            raise MppiError(f"noise_smoothing={self.noise_smoothing!r}: expected a value in [0, 1)")
        if not (1 <= len(self.noise_scales) <= 16 and all(math.isfinite(v) and 0 < v <= 10 for v in self.noise_scales)):
            raise MppiError(f"noise_scales={self.noise_scales!r}: expected 1 to 16 values in (0, 10]")


@dataclass(frozen=True)
class MppiStep:
    """What one control step decided: the command and what the optimisation saw."""

    action: np.ndarray  # (3,) the command to send (N, rad, rad)
    ok: bool  # False: no sample had a finite cost; action is the last command held
    cost_min: float
    cost_nominal: float  # cost of the nominal (warm-start) sequence
    finite_samples: int
    effective_samples: float  # 1 / Σ w², w normalised: how many samples the update really averaged
    nominal: np.ndarray  # (H, 3) the updated sequence (its first row is `action`)
    disturbance: np.ndarray | None = None  # (n_nu,) the estimate the samples were scored with (offset-free)
    a_ref: np.ndarray | None = None  # (3,) the action cost's centre (the trim estimate)


class Mppi:
    """The controller: `command(x0, reference)` once per control period of the model's dt.

    Args:
        score: the rollout model's scoring function (see ScoreFn).
        horizon: H of the rollout model (fixed at export).
        weights: Q_s, Q_A, Q_V of eq (24).
        dt_s: the control period (the model's dt), for the slew limit per step.
        limits: the vehicle's actuator ranges and slew limits (the model's metadata carries them).
        config: MppiConfig.
        observer: the disturbance observer of offset-free control (None: the model alone).
        trim: the action cost's centre (None: zero, eq 24).
    """

    def __init__(self, score: ScoreFn, horizon: int, weights: CostWeights, dt_s: float,
                 limits: ActuatorLimits, config: MppiConfig | None = None,
                 observer: DisturbanceObserver | None = None, trim: TrimEstimate | None = None) -> None:  # fmt: skip
        if not (isinstance(horizon, int) and horizon >= 1):
            raise MppiError(f"horizon={horizon!r}: expected an integer >= 1")
        if not (math.isfinite(dt_s) and dt_s > 0):
            raise MppiError(f"dt_s={dt_s!r}: expected a finite value > 0")
        self.score, self.horizon, self.weights, self.limits = score, horizon, weights, limits
        self.config = config or MppiConfig()
        self.n_state = len(weights.q_s)
        self.max = limits.scale
        # per step: each actuator's command slew limit × dt (thrust has none on the built-in vehicle: its range
        # bounds it)
        self.max_step = np.minimum(limits.slew * dt_s, 2.0 * self.max)
        sigma = self.config.noise_std if self.config.noise_std is not None else default_noise_std(limits)
        self.sigma = np.asarray(sigma, dtype=float)
        self.rng = np.random.default_rng(self.config.seed)
        self.observer, self.trim = observer, trim
        self.reset()

    def reset(self, a_prev: np.ndarray | None = None) -> None:
        """Forget the warm start (the nominal sequence holds a_prev, default neutral), the disturbance estimate and
        the trim (a_prev)."""
        a = np.zeros(3) if a_prev is None else self._checked(a_prev, (3,), "a_prev")
        self.a_prev = np.clip(a, -self.max, self.max)
        self.nominal = np.repeat(self.a_prev[None], self.horizon, 0)
        if self.observer is not None:
            self.observer.reset()
        if self.trim is not None:
            self.trim.reset(self.a_prev)

    def _checked(self, value: np.ndarray, shape: tuple[int, ...], name: str) -> np.ndarray:
        arr = np.asarray(value, dtype=float)
        if arr.shape != shape:
            raise MppiError(f"{name} has shape {arr.shape}, expected {shape}")
        if not np.isfinite(arr).all():
            bad = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
            raise MppiError(f"{name} holds a non-finite value at index {bad}")
        return arr

    def feasible(self, actions: np.ndarray, a_prev: np.ndarray) -> np.ndarray:
        """(K, H, 3) sequences clipped to the actuator ranges and, step by step from a_prev, to the slew limit."""
        out = np.empty_like(actions)
        prev = np.broadcast_to(a_prev, actions[:, 0].shape)
        for i in range(actions.shape[1]):
            step = np.clip(actions[:, i], prev - self.max_step, prev + self.max_step)
            out[:, i] = prev = np.clip(step, -self.max, self.max)
        return out

    def applied(self, action: np.ndarray) -> None:
        """Tell the controller which command the actuators actually hold (e.g. the last one sent, when the newest
        could not be): the next step's slew limit starts from it."""
        self.a_prev = np.clip(self._checked(action, (3,), "action"), -self.max, self.max)
        if self.observer is not None:
            self.observer.applied(self.a_prev)

    lead_steps = 1  # the reference starts one step ahead: S_1 … S_H

    def hold_thrust(self, thrust: np.ndarray) -> None:
        """Hold the thrust command over the horizon at these (H,) values (the mission's thrust schedule; with no
        thrust noise MPPI optimises the fins only)."""
        self.nominal[:, 0] = np.clip(np.asarray(thrust, dtype=float), -self.max[0], self.max[0])

    def sample_noise(self, k: int, h: int) -> np.ndarray:
        """(k, h, 3) perturbations: N(0, σ²) at every step, correlated in time by noise_smoothing; with antithetic,
        row 0 is zero (the nominal's place) and rows 1 … are pairs ε, −ε."""
        if self.config.antithetic:
            pairs = (k - 1) // 2
            eps = self._white(pairs + (k - 1) % 2, h)  # one unpaired draw when k − 1 is odd
            return np.concatenate([np.zeros((1, h, 3)), eps[:pairs], -eps[:pairs], eps[pairs:]])
        return self._white(k, h)

    def _white(self, k: int, h: int) -> np.ndarray:
        eps = self.rng.standard_normal((k, h, 3))
        beta = self.config.noise_smoothing
        if beta > 0.0:
            keep = math.sqrt(1.0 - beta * beta)
            for i in range(1, h):
                eps[:, i] = beta * eps[:, i - 1] + keep * eps[:, i]
        if self.config.noise_scales != (1.0,):
            eps *= np.resize(np.asarray(self.config.noise_scales, dtype=float), k)[:, None, None]
        return eps * self.sigma

    def command(self, x0: np.ndarray, reference: np.ndarray, elapsed_steps: int = 1) -> MppiStep:
        """One MPPI step from state x0 (n,) towards reference (H, n) (the desired S_1 … S_H).

        elapsed_steps: control steps since the last call (more than 1 after missed ticks): the warm start is the
        last solution shifted by that many steps.
        """
        x0 = self._checked(x0, (self.n_state,), "state")
        reference = self._checked(reference, (self.horizon, self.n_state), "reference")
        if not (isinstance(elapsed_steps, int) and elapsed_steps >= 1):
            raise MppiError(f"elapsed_steps={elapsed_steps!r}: expected an integer >= 1")
        k, h = self.config.samples, self.horizon
        extra: dict[str, np.ndarray] = {}
        if self.observer is not None:
            extra["disturbance"] = self.observer.update(x0, elapsed_steps).astype(np.float32)
        if self.trim is not None:
            extra["a_ref"] = self.trim.update(self.a_prev).astype(np.float32)
        a_before = self.a_prev.copy()
        # warm start: last solution shifted by the elapsed steps, its last action repeated
        shift = min(elapsed_steps, h)
        base = np.concatenate([self.nominal[shift:], np.repeat(self.nominal[-1:], shift, 0)], 0)
        noise = self.sample_noise(k, h)
        noise[0] = 0.0  # the nominal sequence itself is one of the samples
        actions = self.feasible(base[None] + noise, self.a_prev)
        costs = np.asarray(
            self.score(x0.astype(np.float32), actions.astype(np.float32), reference.astype(np.float32),
                       self.a_prev.astype(np.float32), self.weights, **extra),
            dtype=float,
        ).reshape(-1)  # fmt: skip
        if costs.shape != (k,):
            raise MppiError(f"the score function returned {costs.shape[0]} costs for {k} samples")
        finite = np.isfinite(costs)
        d, a_ref = extra.get("disturbance"), extra.get("a_ref")
        if not finite.any():
            self.nominal = np.repeat(self.a_prev[None], h, 0)
            if self.observer is not None:
                self.observer.remember(x0, self.a_prev, a_before)
            return MppiStep(self.a_prev.copy(), False, math.inf, math.inf, 0, 0.0, self.nominal.copy(), d, a_ref)
        j = np.where(finite, costs, np.inf)
        w = np.exp(-(j - j.min()) / self.config.temperature)
        w /= w.sum()
        self.nominal = np.tensordot(w, actions, axes=(0, 0))
        self.a_prev = self.nominal[0].copy()
        if self.observer is not None:
            self.observer.remember(x0, self.a_prev, a_before)
        return MppiStep(self.a_prev.copy(), True, float(j.min()), float(costs[0]), int(finite.sum()),
                        float(1.0 / np.sum(w * w)), self.nominal.copy(), d, a_ref)  # fmt: skip
