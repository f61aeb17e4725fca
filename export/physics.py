"""Physics residual of eq (12)-(18), normalised as eq (22).

    f1 = m (u̇ − v r + w q) − X                       (13)
    f2 = m (v̇ − w p + u r) − Y                       (14), written as eq (8) has it (see below)
    f3 = m (ẇ − u q + v p) − Z                       (15)
    f4 = I_xx ṗ + (I_zz − I_yy) q r − K              (16)
    f5 = I_yy q̇ + (I_xx − I_zz) r p − M              (17)
    f6 = I_zz ṙ + (I_yy − I_xx) p q − N              (18)

Eq (22) makes m, I, ν and ν̇ non-dimensional with ρ, L and V: m̃ = m/(½ρL³), Ĩ = I/(½ρL⁵), ν̃₁ = ν₁/V,
ν̃₂ = ν₂ L/V, ν̇̃₁ = ν̇₁ L/V², ν̇̃₂ = ν̇₂ L²/V². Substituted into (13)-(18), each translational residual is the
dimensional one divided by ½ρL²V² and each rotational one by ½ρL³V², which is how it is computed here (the
paper does not say how τ is scaled; this is the scaling that keeps the residual consistent).

References:
    [paper] eq (8)-(9), (12)-(18), (22).
"""

from __future__ import annotations

import torch
from torch import Tensor

from runtime.core.vehicle import VehicleConstants


def residual(nu: Tensor, nu_dot: Tensor, tau: Tensor, vehicle: VehicleConstants) -> Tensor:
    """Eq (13)-(18) in physical units: (B, 6) ν, ν̇, τ -> (B, 6) residual (N, N m); or (B, 3) rotational only."""
    i_xx, i_yy, i_zz = vehicle.inertia_kg_m2
    if nu.shape[-1] == 6:
        m = vehicle.mass_kg
        u, v, w, p, q, r = (nu[:, i] for i in range(6))
        trans = [
            m * (nu_dot[:, 0] - v * r + w * q) - tau[:, 0],
            # eq (14) as printed reads "− w q"; eq (8) has "− w p", which is the rigid-body equation: follow eq (8).
            m * (nu_dot[:, 1] - w * p + u * r) - tau[:, 1],
            m * (nu_dot[:, 2] - u * q + v * p) - tau[:, 2],
        ]
        rot_dot, rot_tau = nu_dot[:, 3:6], tau[:, 3:6]
    else:
        p, q, r = (nu[:, i] for i in range(3))
        trans = []
        rot_dot, rot_tau = nu_dot, tau
    rot = [
        i_xx * rot_dot[:, 0] + (i_zz - i_yy) * q * r - rot_tau[:, 0],
        i_yy * rot_dot[:, 1] + (i_xx - i_zz) * r * p - rot_tau[:, 1],
        i_zz * rot_dot[:, 2] + (i_yy - i_xx) * p * q - rot_tau[:, 2],
    ]
    return torch.stack(trans + rot, -1)


def residual_scale(n_dof: int, vehicle: VehicleConstants) -> Tensor:
    """(n_dof,) eq (22) scales: ½ρL²V² (N) for forces, ½ρL³V² (N m) for moments."""
    half_rho_v2 = 0.5 * vehicle.rho_kg_m3 * vehicle.speed_ref_m_s**2
    force, moment = half_rho_v2 * vehicle.length_m**2, half_rho_v2 * vehicle.length_m**3
    return torch.tensor(([force] * 3 if n_dof == 6 else []) + [moment] * 3)


def physics_loss(nu: Tensor, nu_dot: Tensor, tau: Tensor, vehicle: VehicleConstants) -> Tensor:
    """Eq (12) on the eq (22)-normalised residual: mean over the batch of the sum over the DOFs of f̃_j²."""
    f = residual(nu, nu_dot, tau, vehicle) / residual_scale(nu.shape[-1], vehicle).to(nu.dtype)
    return (f**2).sum(-1).mean()


def implied_tau(nu: Tensor, nu_dot: Tensor, vehicle: VehicleConstants) -> Tensor:
    """τ that makes eq (8)-(9) hold for ν, ν̇: their left-hand sides, the residual with τ = 0 ((B, 6) or (B, 3))."""
    return residual(nu, nu_dot, torch.zeros_like(nu), vehicle)
