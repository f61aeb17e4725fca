"""Restoring forces g(η) and their potential, generic over numpy arrays and torch tensors (no torch import here).

Origin at the centre of gravity (runtime.core.vehicle), so r_g = 0 and r_b = cb − cg; W = m g, B the file's buoyancy
(times the submerged share f, 1 under water). The simulator's plant and the structured model both use these.

References:
    [Fossen] T. I. Fossen, Handbook of Marine Craft Hydrodynamics and Motion Control, 2011, eq (4.6).
"""

from __future__ import annotations

from typing import Any

from runtime.core.kinematics import array_namespace
from runtime.core.vehicle import VehicleConstants


def restoring_rows(s_phi: Any, c_phi: Any, s_theta: Any, c_theta: Any, body: VehicleConstants,
                   submerged: Any = 1.0) -> list[Any]:  # fmt: skip
    """g(η) of Fossen (4.6): the (X, Y, Z, K, M, N) rows, each shaped like the (...) sin/cos of φ and θ."""
    buoyancy = body.buoyancy * submerged
    heavy = body.weight_n - buoyancy  # W − B
    x_b, y_b, z_b = body.r_bg_m
    wbg = buoyancy * -z_b  # z_g W − z_b B with z_g = 0
    zero = array_namespace(s_phi).zeros_like(s_phi)
    # zero + …: where W = B the force rows are +0.0, never −0.0, so deep-water datasets keep their content hash.
    k_row = wbg * c_theta * s_phi
    m_row = wbg * s_theta
    n_row = zero
    if x_b or y_b:  # a CB off the CG's vertical (not on the built-in vehicle, whose rows stay bit for bit)
        k_row = k_row + y_b * buoyancy * c_theta * c_phi
        m_row = m_row - x_b * buoyancy * c_theta * c_phi
        n_row = n_row + x_b * buoyancy * c_theta * s_phi + y_b * buoyancy * s_theta
    return [zero + heavy * s_theta, zero - heavy * c_theta * s_phi, zero - heavy * c_theta * c_phi, k_row, m_row,
            n_row]  # fmt: skip


def potential(eta: Any, body: VehicleConstants) -> Any:
    """V(η) (J), (...): the potential whose gradient through the kinematics (eq 1, 3) is g(η) under water.
    (..., 6) η = (x, y, z, φ, θ, ψ), or (..., 3) attitude (φ, θ, ψ) with the depth term left out.

    V = −(W − B) z + B e_zᵀ R(Θ) r_b (NED, z down): the weight pulls the CG down, the buoyancy at r_b up.
    """
    xp = array_namespace(eta)
    att = eta[..., 3:6] if eta.shape[-1] == 6 else eta
    phi, theta = att[..., 0], att[..., 1]
    x_b, y_b, z_b = body.r_bg_m
    b = body.buoyancy
    v = b * (-xp.sin(theta) * x_b + xp.cos(theta) * xp.sin(phi) * y_b + xp.cos(theta) * xp.cos(phi) * z_b)
    if eta.shape[-1] == 6:
        v = v - (body.weight_n - b) * eta[..., 2]
    return v
