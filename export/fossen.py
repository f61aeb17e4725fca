"""The structured vector field: Fossen's equations of motion with learned, passive hydrodynamics.

    M ν̇ + C(ν) ν + D(ν, ·) ν + g(η) = τ(ν, action, previous action)          (Fossen 2021 eq 6.1; paper eq 8-9)

Known, from the vehicle file (exact):
    M_RB = diag(m, m, m, I_xx, I_yy, I_zz)      origin at the centre of gravity, principal axes (runtime.core.vehicle)
    g(η)                                         weight, buoyancy, CG and CB (`runtime.core.restoring`, Fossen 4.6)
Learned, constrained to be physical:
    M_A = diag(softplus(·)) > 0                  added mass, constant (diagonal: a slender body of revolution with
                                                 fore-aft symmetry; the off-diagonal terms are left to D and τ), in
                                                 rotation at least what keeps the restoring oscillation √(k/M)
                                                 resolvable by RK4 at the sub-step
    C(ν) ν from M = M_RB + M_A                   [ν2 × M11 ν1, ν1 × M11 ν1 + ν2 × M22 ν2]: νᵀ C(ν) ν = 0 (Fossen
                                                 eq 3.46 / 6.43, the Munk moment included)
    D(ν, ·) = diag(d_lin + d_quad |ν|)           dissipative: νᵀ D ν >= 0 for every input
              + S (A Aᵀ / n + B − Bᵀ) S          A, B (n × n) from the network; S = diag(√(σ_τ / σ_ν)) keeps the
                                                 congruence (PSD stays PSD, skew stays skew)
              + |u| / σ_u S (A' A'ᵀ / n + B' − B'ᵀ) S   6dof: the lift-like terms that grow with the surge speed
                                                 (Y_uv u v, M_uq u q, …), from a second pair A', B'
    τ = diag(σ_τ) G(·) ã                         control forces, linear in the normalised actions ã (held and
                                                 previous command) with gains G (n × n_act) from the network:
                                                 τ = 0 at zero command, and bounded for bounded commands (tanh
                                                 network: G is bounded whatever the state)

The damping network (the paper's tanh MLP) reads the normalised commands only and outputs (A, B[, A', B']); the
gain network (2 layers of half the width) reads the surge speed (6dof) and the commands, and outputs G: a gain
that read the rates or the attitude would be a learned state feedback, free to destabilise the forecast. Nor does
the damping read the velocities or the attitude: a D(ν) keeps νᵀ D(ν) ν >= 0, but its Jacobian D + (∂D/∂ν) ν is
not bounded by it. Trained so (a perturbed micro-AUV, 6dof, epochs 1-5), the field's Jacobian reached eigenvalues
of +64 1/s at states of the data, an RK4 step's Jacobian 10⁴, and one window's gradient norm 3·10¹¹ with the
forecast still bounded; and a D read from the attitude let RK4's step raise the energy by up to 3 % in 3 of 10
random attitude models. Here D depends on ν only through the fixed structure (|ν| on the diagonal, |u| times a
matrix of the commands for the lift-like terms), whose size the stiffness bound below limits.

Passivity: with E = ½ νᵀ M ν + V(η), V the restoring potential (`potential`), dE/dt = νᵀ τ − νᵀ D ν, so with
zero command the energy can only fall, and under a bounded command ν stays bounded (D >= d_lin > 0, τ bounded).
In discrete time RK4 keeps this where h·|λ| stays inside its stability region (it reaches −2.78 on the real
axis and ±2.83 on the imaginary one). Three things keep it there: the rotational mass is at least what keeps the
restoring oscillation's h ω <= `STIFFNESS_LIMIT` (2.5); and the damping and Coriolis terms together are scaled
down by one positive factor where h (‖M^-½ D M^-½‖_F + 2 ‖M^-½ C(ν) M^-½‖_F) would exceed it (a positive factor
keeps D dissipative and C skew). Dynamics faster than the sub-step can follow are slowed to what it can, so no
learned part can make the forecast explode; the sub-step rule (`auv-train --substeps auto`) keeps the plant's
real modes below the limit.

The attitude variant (§4.2, no DVL): ν = (p, q, r), M_RB = diag(I), the restoring moments exact, the surge speed
unobserved (the thrust command stands in for it inside the network, as in the paper's reduced model).

References:
    [Fossen] T. I. Fossen, Handbook of Marine Craft Hydrodynamics and Motion Control, 2nd ed., 2021: eq (3.46),
        (4.6), (6.1), (6.43); §8 (passivity of the rigid body and the hydrodynamic terms).
    [paper] eq (8)-(9), (25).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from runtime.core.restoring import potential, restoring_rows
from runtime.core.vehicle import VehicleConstants

STIFFNESS_LIMIT = 2.5
# what a step's RK4 evaluations share (`FossenField.command_terms`): the damping network's matrices and, in
# attitude, the gains (they read the commands only), the normalised commands, and the constants of the structure
CommandTerms = tuple[Tensor, ...]
# The smallest diagonal linear damping, as a share of its initial value: keeps D positive definite, so that a
# bounded command gives a bounded velocity.
DAMPING_FLOOR = 1e-3


_P1, _P2 = [1, 2, 0], [2, 0, 1]
# the pairs (i, j) of 1 / (M_i M_j) in ‖M^-½ C(ν) M^-½‖_F²: three pairs of two for a = M11 ν1, three for b = M22 ν2
_PAIRS_I, _PAIRS_J = [1, 2, 0, 2, 0, 1, 4, 3, 3], [5, 4, 5, 3, 4, 3, 5, 5, 4]


def _cross(a: Tensor, b: Tensor) -> Tensor:
    """(B, 3) a × b, from the cyclic shifts (a_{i+1} b_{i+2} − a_{i+2} b_{i+1}; fewer graph nodes than six products
    of components, and no index tensors built at each call)."""
    return torch.roll(a, -1, 1) * torch.roll(b, 1, 1) - torch.roll(a, 1, 1) * torch.roll(b, -1, 1)


def _skew(a: Tensor) -> Tensor:
    """S(a), (B, 3, 3): S(a) b = a × b."""
    zero = torch.zeros_like(a[:, 0])
    return torch.stack([torch.stack([zero, -a[:, 2], a[:, 1]], -1), torch.stack([a[:, 2], zero, -a[:, 0]], -1),
                        torch.stack([-a[:, 1], a[:, 0], zero], -1)], -2)  # fmt: skip


def _restoring_map(body: VehicleConstants) -> Tensor:
    """(3, 6) R with g(η) = (sin θ, cos θ sin φ, cos θ cos φ) R: `restoring_rows` (Fossen 4.6), each of whose rows
    is a combination of these three products, evaluated where one of them is 1 and the others 0."""
    #            sin φ  cos φ  sin θ  cos θ
    points = [(0.0, 1.0, 1.0, 0.0), (1.0, 0.0, 0.0, 1.0), (0.0, 1.0, 0.0, 1.0)]
    return torch.tensor([[float(r) for r in restoring_rows(*p, body)] for p in points], dtype=torch.float32)


def _inverse_softplus(y: Tensor) -> Tensor:
    return y + torch.log(-torch.expm1(-y))


class FossenField(nn.Module):
    """ν̇ and the rigid-body force of eq (8)-(9) from physical features, with Fossen's structure.

    Args:
        n_nu: 6 (6dof, ν = (u, v, w, p, q, r)) or 3 (attitude, ν = (p, q, r)).
        n_act: 3 (held command) or 6 (held and previous command).
        body: the vehicle's rigid body (mass, inertia, CG, CB, weight, buoyancy).
        hidden_layers, width, activation: the damping network (the paper's 8 x 64 tanh by default); the gain
            network has 2 hidden layers of width / 2.
        h_s: the RK4 sub-step the model is integrated with (STIFFNESS_LIMIT is set against it).
        prior: optional initial hydrodynamics, each a sequence of six (surge … yaw) magnitudes > 0:
            "added_mass" (kg, kg m²), "linear_damping", "quadratic_damping"; without it M_A starts at 10 % of
            M_RB and the linear damping at the scale the data imply.
    forward(features (B, n_in) physical (ν, action, sin φ, cos φ, sin θ, cos θ[, previous action]), z (B, n_in)
        normalised, σ_ν (n,), σ_τ (n,), σ_a (n_act,), held: `command_terms` of the commands, optional)
        -> (B, 2n): ν̇ and the rigid-body force τ_RB = M_RB ν̇ + C_RB(ν) ν (eq 8-9's left-hand side).
    """

    def __init__(self, n_nu: int, n_act: int, body: VehicleConstants, hidden_layers: int, width: int,
                 activation: type[nn.Module], h_s: float, prior: dict[str, Sequence[float]] | None = None) -> None:
        super().__init__()
        self.n, self.n_act, self.h_s = n_nu, n_act, h_s
        self.body = body
        m_rb = torch.tensor([body.mass_kg] * 3 + list(body.inertia_kg_m2), dtype=torch.float32)[6 - n_nu:]
        self.register_buffer("m_rb", m_rb)
        # the restoring moments' stiffness (N m/rad, at most B |r_b|_1) and the mass below which their oscillation
        # would be faster than RK4 at h_s can follow: ω = √(k/M) <= STIFFNESS_LIMIT / h_s
        k_rot = body.buoyancy * sum(abs(c) for c in body.r_bg_m)
        need = torch.tensor([0.0] * 3 + [k_rot * (h_s / STIFFNESS_LIMIT) ** 2] * 3)[6 - n_nu:]
        self.register_buffer("mass_floor", torch.clamp(need - m_rb, min=0.0))
        # g(η) = (sin θ, cos θ sin φ, cos θ cos φ) @ restoring_map: Fossen's rows (`restoring_rows`) at the basis
        self.register_buffer("restoring_map", _restoring_map(body)[:, 6 - n_nu:], persistent=False)
        ma0 = 0.1 * m_rb
        self._prior_damping: tuple[Tensor, Tensor] | None = None
        if prior:
            ma0 = torch.tensor(prior["added_mass"], dtype=torch.float32)[6 - n_nu:].clamp(min=1e-3 * float(m_rb.min()))
            self._prior_damping = (torch.tensor(prior["linear_damping"], dtype=torch.float32)[6 - n_nu:],
                                   torch.tensor(prior["quadratic_damping"], dtype=torch.float32)[6 - n_nu:])
        self.added_mass_raw = nn.Parameter(_inverse_softplus(ma0 / m_rb))
        # set by `init_scales` from the data before training (placeholders here so a checkpoint loads)
        self.linear_damping_raw = nn.Parameter(torch.zeros(n_nu))
        self.quadratic_damping_raw = nn.Parameter(torch.full((n_nu,), -4.0))
        self.register_buffer("damping_unit", torch.ones(n_nu))  # N s/m or N m s: the scale of d_lin
        self.register_buffer("quadratic_unit", torch.ones(n_nu))
        self.register_buffer("floor", torch.full((n_nu,), DAMPING_FLOOR))
        layers: list[nn.Module] = []
        n = n_act
        for _ in range(hidden_layers):
            layers += [nn.Linear(n, width), activation()]
            n = width
        # the damping network reads the commands only (`_commands`): hydrodynamic damping does not depend on the
        # attitude, and its dependence on ν is the fixed structure's (|ν| on the diagonal, |u| for the lift-like terms)
        self.n_pairs = 2 if n_nu == 6 else 1  # (A, B), and (A', B') of the |u| term in 6dof
        head = nn.Linear(n, 2 * self.n_pairs * n_nu * n_nu)
        # the control gains read the surge speed (6dof; the attitude model has none) and the commands only: a gain
        # that read the rates or the attitude would be a learned state feedback, free to destabilise whatever the
        # passivity of the rest (fin lift is k u|u| δ; the cross-flow terms are damping, in D)
        gain_width = max(width // 2, 1)
        gain_head = nn.Linear(gain_width, n_nu * n_act)
        with torch.no_grad():  # start near a linear, diagonal model: small gains and couplings
            for lin in (head, gain_head):
                lin.weight.mul_(0.1)
                lin.bias.zero_()
        self.trunk = nn.Sequential(*layers, head)
        n_gain_inputs = (1 if n_nu == 6 else 0) + n_act  # (u,) and the commands
        self.gain_net = nn.Sequential(nn.Linear(n_gain_inputs, gain_width), activation(),
                                      nn.Linear(gain_width, gain_width), activation(), gain_head)  # fmt: skip

    def init_scales(self, sigma_nu: Tensor, sigma_tau: Tensor) -> None:
        """Set the damping's units from the training data's scales: d_lin starts at σ_τ / σ_ν (the damping that
        would explain the force scale by the velocity scale), or at the prior's values where one was given."""
        unit = (sigma_tau / sigma_nu).detach()
        with torch.no_grad():
            self.damping_unit.copy_(unit)
            self.quadratic_unit.copy_(unit / sigma_nu)
            if self._prior_damping is not None:
                lin, quad = self._prior_damping
                self.linear_damping_raw.copy_(_inverse_softplus((lin / unit).clamp(min=1e-3)))
                self.quadratic_damping_raw.copy_(_inverse_softplus((quad / (unit / sigma_nu)).clamp(min=1e-3)))
            else:
                self.linear_damping_raw.copy_(_inverse_softplus(torch.full_like(unit, 0.5)))

    # -- the parts -----------------------------------------------------------------------------------------------
    def mass(self) -> Tensor:
        """(n,) diagonal of M = M_RB + M_A (M_A > 0, and at least what keeps the restoring oscillation inside RK4's
        stability region at h_s)."""
        return self.m_rb * (1.0 + nn.functional.softplus(self.added_mass_raw)) + self.mass_floor

    def damping_coefficients(self) -> tuple[Tensor, Tensor]:
        """(n,) d_lin (> 0) and (n,) d_quad (> 0) of D's fixed-structure diagonal d_lin + d_quad |ν|."""
        d_lin = self.damping_unit * (nn.functional.softplus(self.linear_damping_raw) + self.floor)
        return d_lin, self.quadratic_unit * nn.functional.softplus(self.quadratic_damping_raw)

    def diagonal_damping(self, nu: Tensor) -> Tensor:
        """(B, n) diagonal of D's fixed-structure part at ν: d_lin + d_quad |ν| (> 0)."""
        d_lin, d_quad = self.damping_coefficients()
        return d_lin + d_quad * nu.abs()

    def coriolis(self, nu: Tensor, m: Tensor) -> Tensor:
        """C(ν) ν, (B, n), for the diagonal M (m (n,)): skew-symmetric, does no work."""
        if self.n == 3:
            return _cross(nu, m * nu)
        nu1, nu2 = nu[:, 0:3], nu[:, 3:6]
        a, b = m[0:3] * nu1, m[3:6] * nu2
        return torch.cat([_cross(nu2, a), _cross(nu1, a) + _cross(nu2, b)], -1)

    def coriolis_matrix(self, nu: Tensor, m: Tensor) -> Tensor:
        """C(ν), (B, n, n), for the diagonal M (m (n,)): C(ν) ν = `coriolis`; skew-symmetric."""
        if self.n == 3:
            return -_skew(m * nu)
        s_a, s_b = _skew(m[0:3] * nu[:, 0:3]), _skew(m[3:6] * nu[:, 3:6])
        zero = torch.zeros_like(s_a)
        return torch.cat([torch.cat([zero, -s_a], 2), torch.cat([-s_a, -s_b], 2)], 1)

    def _coriolis_weights(self, m: Tensor) -> Tensor:
        """(n,) w with ‖M^-½ C(ν) M^-½‖_F² = 2 Σ_k w_k (M ν)_k² (each entry of S(·) is one component of M ν)."""
        if self.n == 3:
            return 1.0 / (m[_P1] * m[_P2])  # b_k enters S(b) at (i, j) and (j, i), {i, j} the other two axes
        inv = 1.0 / (m[_PAIRS_I] * m[_PAIRS_J])
        return torch.cat([inv[:6].reshape(3, 2).sum(-1), inv[6:]])

    def coriolis_norm2(self, nu: Tensor, m: Tensor, weights: Tensor | None = None) -> Tensor:
        """‖M^-½ C(ν) M^-½‖_F², (B,), in closed form; weights: `_coriolis_weights(m)` when the caller has them."""
        w = self._coriolis_weights(m) if weights is None else weights
        return 2.0 * ((m * nu) ** 2 * w).sum(-1)

    def coriolis_rigid_body(self, nu: Tensor) -> Tensor:
        """C_RB(ν) ν, (B, n) (eq 8-9's rigid-body terms)."""
        return self.coriolis(nu, self.m_rb)

    def restoring(self, trig: Tensor) -> Tensor:
        """g(η), (B, n), from the (B, 4) features (sin φ, cos φ, sin θ, cos θ): Fossen's rows are linear in
        (sin θ, cos θ sin φ, cos θ cos φ), so g(η) is that basis times the (3, n) `restoring_map`."""
        s_phi, c_phi, s_theta, c_theta = trig[:, 0:1], trig[:, 1:2], trig[:, 2:3], trig[:, 3:4]
        basis = torch.cat([s_theta, c_theta * s_phi, c_theta * c_phi], -1)
        return basis @ self.restoring_map

    def _commands(self, features: Tensor) -> Tensor:
        """(B, n_act) the held (and previous) commands of a (B, n_in) feature row (ν, action, trig[, previous])."""
        n = self.n
        return torch.cat([features[:, n:n + 3], features[:, n + 7:n + 7 + self.n_act - 3]], -1)

    def command_terms(self, z_cmd: Tensor, sigma_nu: Tensor, sigma_tau: Tensor) -> CommandTerms:
        """What the evaluations of one step share, from its (B, n_act) normalised commands: the learned damping's
        (B, n_pairs, n, n) matrices S (A Aᵀ / n + B − Bᵀ) S [and S (A' A'ᵀ / n + B' − B'ᵀ) S], the same weighted
        by M^-½ on both sides, the (B, n, n_act) gains in attitude (they read the commands only there; a (0,)
        placeholder in 6dof, whose gains read the surge speed), the commands, and the structure's constants (M,
        the diagonal damping's d_lin and d_quad, the weights of ‖M^-½ D M^-½‖ and ‖M^-½ C M^-½‖)."""
        n = self.n
        b = z_cmd.shape[0]
        pairs = self.trunk(z_cmd).reshape(b, self.n_pairs, 2, n, n)
        fac, skew = pairs[:, :, 0], pairs[:, :, 1]
        s = torch.sqrt(sigma_tau / sigma_nu)
        parts = (fac @ fac.transpose(-1, -2) / n + skew - skew.transpose(-1, -2)) * (s[:, None] * s[None, :])
        m = self.mass()
        inv_sqrt_m = torch.rsqrt(m)
        weight = inv_sqrt_m[:, None] * inv_sqrt_m[None, :]
        gains = self.gain_net(z_cmd).reshape(b, n, self.n_act) if n == 3 else z_cmd.new_zeros(0)
        d_lin, d_quad = self.damping_coefficients()
        return (parts, parts * weight, gains, z_cmd, m, d_lin, d_quad, weight.diagonal(), self._coriolis_weights(m))

    @staticmethod
    def repeat_terms(terms: CommandTerms, k: int) -> CommandTerms:
        """`command_terms` of B commands for B·k evaluations, each command's k in a row (the per-command entries
        repeated, the constants as they are)."""
        per_command = 4  # parts, weighted parts, gains (or the empty placeholder), commands
        return tuple(t.repeat_interleave(k, 0) if i < per_command and t.numel() else t for i, t in enumerate(terms))

    def forward(self, f: Tensor, z: Tensor, sigma_nu: Tensor, sigma_tau: Tensor, sigma_a: Tensor,
                held: CommandTerms | None = None) -> Tensor:  # fmt: skip
        n, n_act = self.n, self.n_act
        nu = f[:, 0:n]
        actions = self._commands(f) / sigma_a
        trig = f[:, n + 3:n + 7]
        if held is None:
            held = self.command_terms(self._commands(z), sigma_nu, sigma_tau)
        parts, parts_w, gains, z_cmd, m, d_lin, d_quad, w_diag, c_weights = held
        if n == 6:
            gains = self.gain_net(torch.cat([z[:, 0:1], z_cmd], -1)).reshape(nu.shape[0], n, n_act)
        # the learned damping D_L = S (A Aᵀ / n + B − Bᵀ [+ |u| / σ_u (A' A'ᵀ / n + B' − B'ᵀ)]) S, and M^-½ D_L M^-½
        d_l, d_w = parts[:, 0], parts_w[:, 0]
        if self.n_pairs == 2:
            lift = (nu[:, 0:1].abs() / sigma_nu[0])[:, :, None]
            d_l, d_w = d_l + lift * parts[:, 1], d_w + lift * parts_w[:, 1]
        d_diag = d_lin + d_quad * nu.abs()
        # stiffness: h (‖M^-½ D M^-½‖_F + 2 ‖M^-½ C(ν) M^-½‖_F), the damping's and the Coriolis terms' fastest rates
        # (the Jacobian of C(ν)ν is C(ν) plus a term of the same size); the diagonal part enters through
        # ‖X + diag(e)‖² = ‖X‖² + 2 Σ X_ii e_i + Σ e_i²
        e = d_diag * w_diag
        d_norm2 = (d_w**2).sum((1, 2)) + (2.0 * d_w.diagonal(0, 1, 2) * e + e * e).sum(-1)
        d_norm = torch.sqrt(d_norm2 + 1e-12)
        c_norm = torch.sqrt(self.coriolis_norm2(nu, m, c_weights) + 1e-12)
        kappa = self.h_s * (d_norm + 2.0 * c_norm)
        # a smooth min(1, limit/κ): ≈ 1 below the limit; a positive factor keeps D dissipative and C skew
        shrink = (1.0 + (kappa / STIFFNESS_LIMIT) ** 4) ** -0.25
        damping = (d_l @ nu[:, :, None])[:, :, 0] + d_diag * nu
        passive = shrink[:, None] * (damping + self.coriolis(nu, m))
        tau = sigma_tau * (gains @ actions[:, :, None])[:, :, 0]
        nu_dot = (tau - passive - self.restoring(trig)) / m
        tau_rb = self.m_rb * nu_dot + self.coriolis_rigid_body(nu)
        return torch.cat([nu_dot, tau_rb], -1)

    def energy(self, x: Tensor) -> Tensor:
        """E = ½ νᵀ M ν + V(η) (J), (B,), for the (B, 12) or (B, 6) rollout state."""
        n = self.n
        nu = x[:, -n:]
        return 0.5 * (self.mass() * nu * nu).sum(-1) + potential(x[:, :-n], self.body)

    def describe(self) -> dict[str, Any]:
        """The learned constants in physical units (added mass, diagonal damping), for reports and tests."""
        with torch.no_grad():
            m = self.mass()
            zero = torch.zeros(1, self.n)
            return {"added_mass": (m - self.m_rb).tolist(),
                    "linear_damping": self.diagonal_damping(zero)[0].tolist(),
                    "quadratic_damping": (self.quadratic_unit
                                          * nn.functional.softplus(self.quadratic_damping_raw)).tolist()}  # fmt: skip

