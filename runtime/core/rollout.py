"""Numpy rollout of a PINN dynamics model: features by name, the vector field, RK4 (eq 23), and MPPI scoring.

This is the reference the exported fused rollout graph is tested against, and the fallback a controller can use
with the plain dynamics graph. The network itself is any callable (B, n_in) features -> (B, n_out) outputs, e.g.
`runtime.onnx_model.OnnxModel.evaluate`; the features are built from the names recorded in the model's metadata,
so the runtime holds no copy of the training code's feature list.

Feature names (PinnConfig.input_names): the velocity components "u" … "r" of the layout, the held action
"thrust", "elevator", "rudder", the previous action "thrust_prev" …, and "sin_phi", "cos_phi", "sin_theta",
"cos_theta" of the rollout state's attitude.

References:
    [paper] eq (1), (3), (11), (23), (24).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from runtime.core.cost import angle_mask, rollout_cost
from runtime.core.integrators import rk4_step
from runtime.core.kinematics import attitude_rate, eta_rate
from runtime.core.state import ACTION_NAMES, N_ACTION, N_ATT_STATE, N_STATE, NU_NAMES

Network = Callable[[np.ndarray], np.ndarray]
FloatArray = npt.NDArray[np.float64]

_TRIG = {"sin_phi": (np.sin, 0), "cos_phi": (np.cos, 0), "sin_theta": (np.sin, 1), "cos_theta": (np.cos, 1)}


class RolloutError(ValueError):
    """Rollout inputs of the wrong shape, or a feature name the rollout cannot build."""


@dataclass(frozen=True)
class RolloutSpec:
    """What a rollout needs to know about the model, read from its metadata.

    Attributes:
        variant: "6dof" (state [η, ν], 12) or "attitude" (state [φ, θ, ψ, p, q, r], 6).
        input_names: the network's feature names, in order.
        dt_s: the model step (s); substeps: RK4 sub-steps per dt_s (h = dt_s / substeps).
    """

    variant: str
    input_names: tuple[str, ...]
    dt_s: float
    substeps: int = 1

    def __post_init__(self) -> None:
        if self.variant not in ("6dof", "attitude"):
            raise RolloutError(f"variant={self.variant!r}: expected '6dof' or 'attitude'")
        if not (self.dt_s > 0 and np.isfinite(self.dt_s)):
            raise RolloutError(f"dt_s={self.dt_s!r}: expected a finite number > 0")
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise RolloutError(f"substeps={self.substeps!r}: expected an integer >= 1")
        known = set(self._nu_names) | set(ACTION_NAMES) | {f"{n}_prev" for n in ACTION_NAMES} | set(_TRIG)
        unknown = [n for n in self.input_names if n not in known]
        if unknown:
            raise RolloutError(f"input name {unknown[0]!r} is not one this rollout can build (known: {sorted(known)})")

    @property
    def n_state(self) -> int:
        return N_STATE if self.variant == "6dof" else N_ATT_STATE

    @property
    def _nu_names(self) -> tuple[str, ...]:
        return NU_NAMES if self.variant == "6dof" else NU_NAMES[3:]

    def split_state(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(B, n_state) -> attitude (B, 3) rad and velocities ν (B, 6) or (B, 3)."""
        return (x[:, 3:6], x[:, 6:12]) if self.variant == "6dof" else (x[:, 0:3], x[:, 3:6])

    def features(self, x: np.ndarray, a: np.ndarray, a_prev: np.ndarray) -> np.ndarray:
        """(B, n_state) state, (B, 3) held action, (B, 3) previous action -> (B, n_in) features, physical units."""
        att, nu = self.split_state(x)
        cols = []
        for name in self.input_names:
            if name in self._nu_names:
                cols.append(nu[:, self._nu_names.index(name)])
            elif name in ACTION_NAMES:
                cols.append(a[:, ACTION_NAMES.index(name)])
            elif name.endswith("_prev"):
                cols.append(a_prev[:, ACTION_NAMES.index(name[: -len("_prev")])])
            else:
                fn, i = _TRIG[name]
                cols.append(fn(att[:, i]))
        return np.stack(cols, -1)

    def rate(self, net: Network, x: np.ndarray, a: np.ndarray, a_prev: np.ndarray,
             disturbance: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
        """ẋ (B, n_state): kinematics eq (1)+(3) (6dof) or (3) (attitude) and the network's ν̇ block, plus the
        disturbance estimate (n_nu,) of offset-free control on ν̇ when given (`runtime.disturbance`)."""
        out = np.asarray(net(self.features(x, a, a_prev).astype(np.float32)), dtype=np.float64)
        att, nu = self.split_state(x)
        n_nu = nu.shape[1]
        nu_dot = out[:, :n_nu] if disturbance is None else out[:, :n_nu] + disturbance
        if self.variant == "6dof":
            return np.concatenate([eta_rate(x[:, 0:6], nu), nu_dot], -1)
        return np.concatenate([attitude_rate(att, nu), nu_dot], -1)

    def step(self, net: Network, x: np.ndarray, a: np.ndarray, a_prev: np.ndarray,
             disturbance: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
        """Eq (23): (B, n_state) state after dt_s, RK4 with `substeps` sub-steps, actions held."""
        h = self.dt_s / self.substeps
        both = np.concatenate([a, a_prev], -1)

        def f(xx: np.ndarray, aa: np.ndarray) -> np.ndarray:
            return self.rate(net, xx, aa[:, :N_ACTION], aa[:, N_ACTION:], disturbance)

        for _ in range(self.substeps):
            x = rk4_step(f, x, both, h)
        return x


def rollout(spec: RolloutSpec, net: Network, x0: npt.ArrayLike, actions: npt.ArrayLike, a_prev: npt.ArrayLike,
            disturbance: npt.ArrayLike | None = None) -> FloatArray:  # fmt: skip
    """Predicted states of K action sequences from one start state (float64 integration).

    Args:
        x0: (n_state,) current state.
        actions: (K, H, 3) sampled action sequences (N, rad, rad).
        a_prev: (3,) the action applied before step 0 (the first step's "previous" action).
        disturbance: (n_nu,) added to ν̇ at every stage, held over the horizon (None: zero).
    Returns:
        (K, H, n_state) states S_1 … S_H.
    """
    x0 = np.asarray(x0, dtype=np.float64)
    u = np.asarray(actions, dtype=np.float64)
    ap = np.asarray(a_prev, dtype=np.float64)
    if x0.shape != (spec.n_state,):
        raise RolloutError(f"x0 has shape {x0.shape}, expected ({spec.n_state},)")
    if u.ndim != 3 or u.shape[2] != N_ACTION or u.shape[1] < 1:
        raise RolloutError(f"actions have shape {u.shape}, expected (K, H >= 1, {N_ACTION})")
    if ap.shape != (N_ACTION,):
        raise RolloutError(f"a_prev has shape {ap.shape}, expected ({N_ACTION},)")
    d = None if disturbance is None else np.asarray(disturbance, dtype=np.float64)
    n_nu = spec.n_state // 2
    if d is not None and d.shape != (n_nu,):
        raise RolloutError(f"disturbance has shape {d.shape}, expected ({n_nu},)")
    k, horizon = u.shape[:2]
    x = np.broadcast_to(x0, (k, spec.n_state)).copy()
    prev = np.broadcast_to(ap, (k, N_ACTION))
    out = np.empty((k, horizon, spec.n_state))
    for t in range(horizon):
        x = spec.step(net, x, u[:, t], prev, d)
        out[:, t] = x
        prev = u[:, t]
    return out


def score(spec: RolloutSpec, net: Network, x0: npt.ArrayLike, actions: npt.ArrayLike, reference: npt.ArrayLike,
          a_prev: npt.ArrayLike, q_s: npt.ArrayLike, q_a: npt.ArrayLike, q_v: npt.ArrayLike,
          disturbance: npt.ArrayLike | None = None,
          a_ref: npt.ArrayLike | None = None) -> tuple[FloatArray, FloatArray]:  # fmt: skip
    """Eq (24) costs of K rollouts: returns ((K,) costs, (K, H, n_state) states). Shapes as `rollout`; reference
    (H, n_state); q_s (n_state,), q_a and q_v (3,) the weight diagonals; a_ref (3,) the action reference of the
    Q_A term (None: zero)."""
    states = rollout(spec, net, x0, actions, a_prev, disturbance)
    ref = np.asarray(reference, dtype=np.float64)
    if ref.shape != states.shape[1:]:
        raise RolloutError(f"reference has shape {ref.shape}, expected {states.shape[1:]}")
    cost = rollout_cost(states, np.asarray(actions, dtype=np.float64), ref, np.asarray(a_prev, dtype=np.float64),
                        np.asarray(q_s, dtype=np.float64), np.asarray(q_a, dtype=np.float64),
                        np.asarray(q_v, dtype=np.float64), angle_mask(spec.n_state),
                        None if a_ref is None else np.asarray(a_ref, dtype=np.float64))  # fmt: skip
    return cost, states
