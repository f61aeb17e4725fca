"""Explicit integrators, kept apart from the vector fields they integrate; generic over numpy and torch.

References:
    [paper] eq (23): S_{t+1} = RK(F(S_t, A_t)), the classical 4th-order Runge–Kutta method.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

VectorField = Callable[[Any, Any], Any]


def rk4_step(f: VectorField, x: Any, a: Any, h: float) -> Any:
    """One classical RK4 step of ẋ = f(x, a) with the action a held (zero-order hold) over the step.

    Args:
        f: vector field, (B, n) state and (B, m) action -> (B, n) state derivative; must not modify inputs.
        x: (B, n) state.
        a: (B, m) action.
        h: step in seconds.
    Returns:
        (B, n) state after h.
    """
    k1 = f(x, a)
    k2 = f(x + (0.5 * h) * k1, a)
    k3 = f(x + (0.5 * h) * k2, a)
    k4 = f(x + h * k3, a)
    return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
