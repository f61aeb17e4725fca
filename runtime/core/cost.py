"""The MPPI objective of eq (24), batched over K sampled rollouts; generic over numpy arrays and torch tensors.

    J_k = ½ Σ_{i=1..H} S̃_iᵀ Q_s S̃_i + ½ Σ_{i=0..H-1} Ãᵢᵀ Q_A Ãᵢ + ½ Σ_{i=0..H-1} V_iᵀ Q_V V_i

with S̃_i = S_des,i − S_i (Euler-angle components wrapped to [−π, π)), A_i the action held over step i,
Ã_i = A_i − A_ref its distance from the action reference (zero in eq 24; the trim the vehicle needs to hold the
reference in offset-free control, `runtime.disturbance.TrimEstimate`: a cost centred on zero fights the elevator
a buoyant vehicle needs, and leaves a steady offset) and V_i = A_i − A_{i−1} its change (A_{−1} = the action
applied before the rollout starts). Eq (24) also sums the
i = 0 term, the current state's error: it is the same for every sample, so it changes no MPPI weight and is left out.

The same function runs in the numpy reference rollout (`runtime.core.rollout`) and inside the exported ONNX rollout
graph (traced from torch), so the objective exists once. No torch import here.

References:
    [paper] eq (24), §2.3.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from runtime.core.kinematics import array_namespace
from runtime.core.state import ATT, ATT_STATE_ATT, N_ACTION, N_ATT_STATE, N_STATE


class CostWeightsError(ValueError):
    """Cost weights of the wrong length, negative or not finite."""


def angle_mask(n_state: int) -> np.ndarray:
    """(n_state,) 1.0 where the rollout state holds an Euler angle (wrapped errors), else 0.0.

    n_state 12 is the 6dof layout [η, ν] (angles at 3..5), 6 the attitude layout [φ, θ, ψ, p, q, r] (0..2).
    """
    if n_state not in (N_STATE, N_ATT_STATE):
        raise CostWeightsError(f"n_state={n_state}: expected {N_STATE} (6dof) or {N_ATT_STATE} (attitude)")
    mask = np.zeros(n_state)
    mask[ATT if n_state == N_STATE else ATT_STATE_ATT] = 1.0
    return mask


@dataclass(frozen=True)
class CostWeights:
    """Diagonals of the positive (semi-)definite weight matrices of eq (24).

    Attributes:
        q_s: (n_state,) state-error weights, in 1/unit² of each state component (m, rad, m/s, rad/s).
        q_a: (3,) action weights, 1/N² and 1/rad².
        q_v: (3,) action-change weights, per step, 1/N² and 1/rad².
    """

    q_s: tuple[float, ...]
    q_a: tuple[float, ...]
    q_v: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.q_s) not in (N_STATE, N_ATT_STATE):
            raise CostWeightsError(f"q_s has {len(self.q_s)} entries: expected {N_STATE} or {N_ATT_STATE}")
        for name in ("q_s", "q_a", "q_v"):
            values = getattr(self, name)
            if name != "q_s" and len(values) != N_ACTION:
                raise CostWeightsError(f"{name} has {len(values)} entries: expected {N_ACTION}")
            bad = [v for v in values if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0)]
            if bad:
                raise CostWeightsError(f"{name}={values!r}: entries must be finite and >= 0 (bad: {bad[0]!r})")

    def arrays(self, dtype: Any = np.float32) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q_s, q_a, q_v) as 1-D arrays of dtype."""
        return (np.asarray(self.q_s, dtype=dtype), np.asarray(self.q_a, dtype=dtype),
                np.asarray(self.q_v, dtype=dtype))  # fmt: skip


def wrap_errors(err: Any, mask: Any) -> Any:
    """(..., n) errors with the components where mask (n,) is 1 wrapped to [−π, π); others unchanged.

    Floor rather than atan2: ONNX has no Atan2, and Floor runs on every execution provider.
    """
    xp = array_namespace(err)
    two_pi = 2.0 * math.pi
    return err - mask * (two_pi * xp.floor((err + math.pi) / two_pi))


def rollout_cost(
    states: Any, actions: Any, reference: Any, a_prev: Any, q_s: Any, q_a: Any, q_v: Any, mask: Any,
    a_ref: Any = None,
) -> Any:
    """Eq (24) for K rollouts.

    Args:
        states: (K, H, n) predicted states S_1 … S_H (SI units of the rollout layout).
        actions: (K, H, 3) actions A_0 … A_{H−1} (N, rad, rad).
        reference: (H, n) desired states S_des,1 … S_des,H.
        a_prev: (3,) the action applied before the rollout (for V_0).
        q_s, q_a, q_v: (n,), (3,), (3,) diagonals of Q_s, Q_A, Q_V.
        mask: (n,) angle mask of `angle_mask` (1 where the error is wrapped).
        a_ref: (3,) the action reference A_ref of the Q_A term (None: zero, as eq 24).
    Returns:
        (K,) costs.
    """
    xp = array_namespace(states)
    err = wrap_errors(reference - states, mask)
    prev = xp.concatenate([xp.broadcast_to(a_prev, actions[:, :1].shape), actions[:, :-1]], 1)
    dv = actions - prev
    da = actions if a_ref is None else actions - a_ref
    # elementwise products and one sum rather than (K, H, n) @ (n,): a matrix-vector MatMul is slow in onnxruntime
    per_step = (err * err * q_s).sum(-1) + (da * da * q_a + dv * dv * q_v).sum(-1)
    return 0.5 * per_step.sum(-1)
