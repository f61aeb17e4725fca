"""Reference signals drawn from a seeded generator, shared by the simulator's training references
(`tools.sim.references`) and the sysid mission (`runtime.missions`), so both draw the same way."""

from __future__ import annotations

import math

import numpy as np


def composite_sine(rng: np.random.Generator, t: np.ndarray, amp: tuple[float, float], n: int,
                   f_hz: tuple[float, float]) -> np.ndarray:  # fmt: skip
    """(T,) sum of n sines over t (s), each with amplitude, frequency (Hz) and phase drawn uniformly from rng."""
    out = np.zeros_like(t)
    for _ in range(n):
        out += rng.uniform(*amp) * np.sin(2 * math.pi * rng.uniform(*f_hz) * t + rng.uniform(0, 2 * math.pi))
    return out
