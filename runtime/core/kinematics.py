"""Kinematics of eq (1)-(7), generic over numpy arrays and torch tensors (no torch import here).

References:
    [paper] eq (1)-(7).
    [Fossen] T. I. Fossen, Handbook of Marine Craft Hydrodynamics and Motion Control, 2011, eq (2.18), (2.28-2.29).

Eq (5) as printed has row 2 "sψ sθ sφ − cψ cφ, sψ sθ cφ − cψ sφ", which is not orthogonal; the code uses
Fossen's zyx rotation (row 2: sψ sθ sφ + cψ cφ, sψ sθ cφ − cψ sφ), which is, and which eq (2)'s use of the
transpose as the inverse requires.
"""

from __future__ import annotations

import math
import sys
from types import ModuleType
from typing import Any

import numpy as np


def array_namespace(x: Any) -> ModuleType:
    """numpy for numpy input, torch for torch tensors (taken from sys.modules: never imported here)."""
    if type(x).__module__.startswith("torch"):
        return sys.modules["torch"]
    return np


def _rows(xp: ModuleType, rows: list[list[Any]]) -> Any:
    """Stack a 3x3 nested list of (...) arrays into (..., 3, 3)."""
    return xp.stack([xp.stack(row, -1) for row in rows], -2)


def rotation_body_to_ned(att: Any) -> Any:
    """T1 of eq (5): (..., 3) Euler angles (φ, θ, ψ) rad -> (..., 3, 3) rotation, NED = T1 @ body."""
    xp = array_namespace(att)
    phi, theta, psi = att[..., 0], att[..., 1], att[..., 2]
    cf, sf, ct, st, cp, sp = xp.cos(phi), xp.sin(phi), xp.cos(theta), xp.sin(theta), xp.cos(psi), xp.sin(psi)
    return _rows(
        xp,
        [
            [cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf],
            [sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf],
            [-st, ct * sf, ct * cf],
        ],
    )


def euler_rate_matrix(att: Any) -> Any:
    """T2 of eq (6): (..., 3) Euler angles -> (..., 3, 3), η̇2 = T2 @ ν2. Singular at θ = ±π/2."""
    xp = array_namespace(att)
    phi, theta = att[..., 0], att[..., 1]
    cf, sf, ct, tt = xp.cos(phi), xp.sin(phi), xp.cos(theta), xp.tan(theta)
    zero, one = xp.zeros_like(phi), xp.ones_like(phi)
    return _rows(xp, [[one, sf * tt, cf * tt], [zero, cf, -sf], [zero, sf / ct, cf / ct]])


def position_rate(att: Any, nu1: Any) -> Any:
    """Eq (1): (..., 3) attitude, (..., 3) body velocity (u, v, w) -> (..., 3) NED velocity."""
    xp = array_namespace(att)
    phi, theta, psi = att[..., 0], att[..., 1], att[..., 2]
    cf, sf, ct, st, cp, sp = xp.cos(phi), xp.sin(phi), xp.cos(theta), xp.sin(theta), xp.cos(psi), xp.sin(psi)
    u, v, w = nu1[..., 0], nu1[..., 1], nu1[..., 2]
    return xp.stack(
        [
            cp * ct * u + (cp * st * sf - sp * cf) * v + (cp * st * cf + sp * sf) * w,
            sp * ct * u + (sp * st * sf + cp * cf) * v + (sp * st * cf - cp * sf) * w,
            -st * u + ct * sf * v + ct * cf * w,
        ],
        -1,
    )


def attitude_rate(att: Any, nu2: Any) -> Any:
    """Eq (3): (..., 3) attitude, (..., 3) body rates (p, q, r) -> (..., 3) Euler-angle rates."""
    xp = array_namespace(att)
    phi, theta = att[..., 0], att[..., 1]
    return attitude_rate_trig(xp.sin(phi), xp.cos(phi), xp.tan(theta), xp.cos(theta), nu2)


def attitude_rate_trig(sf: Any, cf: Any, tt: Any, ct: Any, nu2: Any) -> Any:
    """Eq (3) from sin φ, cos φ, tan θ, cos θ (each (...)) and (..., 3) body rates: for a caller that has them."""
    xp = array_namespace(nu2)
    p, q, r = nu2[..., 0], nu2[..., 1], nu2[..., 2]
    return xp.stack([p + (sf * q + cf * r) * tt, cf * q - sf * r, (sf * q + cf * r) / ct], -1)


def eta_rate(eta: Any, nu: Any) -> Any:
    """Eq (1) and (3): (..., 6) η, (..., 6) ν -> (..., 6) η̇."""
    xp = array_namespace(eta)
    att = eta[..., 3:6]
    return xp.concatenate([position_rate(att, nu[..., 0:3]), attitude_rate(att, nu[..., 3:6])], -1)


def wrap_pi(angle: Any) -> Any:
    """Angle wrapped to [-π, π) (numpy arrays or floats)."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


def wrap_angles(eta: np.ndarray) -> np.ndarray:
    """Return η with φ wrapped to [-π, π) and ψ to [0, 2π) as §2.1 bounds them; θ is left as is (see below)."""
    out = np.array(eta, dtype=float, copy=True)
    out[..., 3] = wrap_pi(out[..., 3])
    out[..., 5] = out[..., 5] % (2 * math.pi)
    return out


def pitch_out_of_bounds(eta: np.ndarray, margin_rad: float = math.radians(5.0)) -> np.ndarray:
    """(...,) True where |θ| is within margin of ±π/2, the singularity of eq (6): such a state is flagged."""
    return np.abs(np.asarray(eta)[..., 4]) >= (math.pi / 2 - margin_rad)
