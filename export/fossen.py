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
    τ = diag(σ_τ) (G₀ ã + ℓ(s) G_F ã_F          control forces, linear in the normalised commands ã (held and
                   + P G_P(u, ·) T̃)              previous): G₀ (n × n_act), a part of the commands alone; the fins'
                                                 lift, which grows with the speed as u|u| (G_F: Prestero's
                                                 Y_uuδr u|u| δr); 6dof: the propeller's thrust and torque reaction
                                                 (G_P, 2 × n_T on the thrust commands T̃, placed by P in the surge and
                                                 roll rows). ℓ(s) = s / √(1 + (s / LIFT_CAP)²): 6dof s = u|u| / u_ref²
                                                 (u_ref the training data's RMS surge speed), G_F (5 × n_F) on
                                                 the fin commands ã_F into the rows but the surge; attitude (the
                                                 thrust command stands in for the speed, the steady u|u| being ∝ T)
                                                 s = T / T_ref, G_F = G₁ (n × n_act) on all of ã. ℓ follows s
                                                 within 10 % up to s ≈ 7.7 (u ≈ 2.8 u_ref) and is bounded by 16.
                                                 τ = 0 at zero command, and bounded for bounded commands (G_P of
                                                 the speed is bounded with a bounded activation: tanh, the default)

The damping network (the paper's tanh MLP) outputs (A, B[, A', B']). In attitude it reads the normalised commands;
in 6dof it reads none: evaluated once at zero input, its outputs (D's constant and |u| parts) are constants.
The speed the thrust gives enters D through |u| (the lift-like pair), and a network of the commands extrapolates
past the trained speeds as the gains' did. Measured on 6dof seed 0, micro_auv-p0 out of envelope, pooled: damping
of all the commands −1.50 (8 of 10 ran away), of the fin commands −0.35 (5 of 10: its yaw damping depended on the
rudder's sign, and a turn past the trained speeds reversed), of none 0.871 (0 of 10); the micro-AUV as generated
0.945, 0.971, 0.973 (docs/robustness.md, the variants table).

G₀ and G_F come from a network (2 layers of half the width) of the fin commands only: the speed enters the fin force
only through ℓ, the fin lift's known law, so that a run faster than the training data's gets the lift the physics
gives it, not a tanh network's saturated extrapolation (gains of a network of the surge speed held the micro-AUV's
elevator moment at its trained value on faster runs: their pitch trim settled at 6-25° where the plant's holds ±3°,
4 of 10 forecasts out of bound). In 6dof the lift acts on every row but the surge (fin drag is left to the damping):
a surge force that grew with u|u| fed the speed it grows with (measured: forecasts past 10 m/s). The propeller's G_P
comes from a second such network, of the surge speed and the commands (the speed a proxy of the propeller's lagged
state and its advance ratio; bounded, tanh), and only in the surge and roll rows: a thrust that also gave pitch
moments of the speed drifted the pitch trim on faster runs the same way. A gain that read the rates or the attitude
would be a learned state feedback, free to destabilise the forecast. Nor does the damping read the velocities or the
attitude: a D(ν) keeps νᵀ D(ν) ν >= 0, but its Jacobian D + (∂D/∂ν) ν is not bounded by it. Trained so (a perturbed
micro-AUV, 6dof, epochs 1-5), the field's Jacobian reached eigenvalues of +64 1/s at states of the data, an RK4
step's Jacobian 10⁴, and one window's gradient norm 3·10¹¹ with the forecast still bounded; and a D read from the
attitude let RK4's step raise the energy by up to 3 % in 3 of 10 random attitude models. Here D depends on ν only
through the fixed structure (|ν| on the diagonal, |u| times a learned matrix for the lift-like terms), whose
size the stiffness bound below limits.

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
unobserved (the thrust command stands in for it, in the fin lift's ℓ(T / T_ref), as the paper's reduced model
has it stand in among the network's inputs).

References:
    [Fossen] T. I. Fossen, Handbook of Marine Craft Hydrodynamics and Motion Control, 2nd ed., 2021: eq (3.46),
        (4.6), (6.1), (6.43); §8 (passivity of the rigid body and the hydrodynamic terms).
    [paper] eq (8)-(9), (25).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any, NamedTuple

import torch
from torch import Tensor, nn

from runtime.core.restoring import potential, restoring_rows
from runtime.core.vehicle import VehicleConstants

STIFFNESS_LIMIT = 2.5
# the bound of the fin lift's ℓ(s), s = u|u| / u_ref² (or T / T_ref): ℓ ≈ s to 10 % up to s ≈ 7.7, and |ℓ| < 16
LIFT_CAP = 16.0


class CommandTerms(NamedTuple):
    """What a step's RK4 evaluations share (`FossenField.command_terms`): everything the field reads from the
    commands alone, which the step holds. Per command (B rows; the export form's 6dof damping entries, the same for
    every command, one row, `export_form`): the learned damping's matrices, stacked
    (B, n_pairs·n, n) [S (A Aᵀ / n + B − Bᵀ) S; the |u| pair's]; the squared norms of their M^-½ · M^-½ weighting,
    (B, 3) (‖W₀‖², 2⟨W₀, W₁⟩, ‖W₁‖²; (B, 1) in attitude) and its diagonals (B, n_pairs, n); the control force:
    in 6dof, whose thrust gains read the surge speed, the thrust network's first layer on the commands (B, w),
    its head contracted with the normalised thrust commands (B, n, w) and (B, n), and the fin force σ_τ G_F δ̃
    (B, n) that ℓ(s) scales per evaluation; in attitude the force itself ((B, 0), (B, n, 0), (B, n), (B, 0)).
    Constants of the structure: M (n,), d_lin, d_quad (n,), the weights of ‖M^-½ D M^-½‖'s diagonal (n,) and of
    ‖M^-½ C M^-½‖ (n,)."""

    damping: Tensor
    norms: Tensor
    diagonals: Tensor
    gain_in: Tensor
    gain_out: Tensor
    force: Tensor
    lift_force: Tensor
    mass: Tensor
    d_lin: Tensor
    d_quad: Tensor
    w_diag: Tensor
    c_weights: Tensor


# how many of CommandTerms' fields are per command (the rest are the structure's constants)
_PER_COMMAND = 7
# The smallest diagonal linear damping, as a share of its initial value: keeps D positive definite, so that a
# bounded command gives a bounded velocity.
DAMPING_FLOOR = 1e-3


_P1, _P2 = [1, 2, 0], [2, 0, 1]
# the pairs (i, j) of 1 / (M_i M_j) in ‖M^-½ C(ν) M^-½‖_F²: three pairs of two for a = M11 ν1, three for b = M22 ν2
_PAIRS_I, _PAIRS_J = [1, 2, 0, 2, 0, 1, 4, 3, 3], [5, 4, 5, 3, 4, 3, 5, 5, 4]


def _coriolis_tensor(n: int) -> Tensor:
    """(n, n·n) T with C(ν) ν = Σ_ij T_kij ν_i (Mν)_j for the diagonal M, as a matrix: (ν T).view(n, n) (Mν)
    (a product of two small matrices and a sum: fewer operations than the cross products' column gathers).
    Attitude ν × Mν; 6dof [ν₂ × M₁₁ν₁, ν₁ × M₁₁ν₁ + ν₂ × M₂₂ν₂] ((p × q)_k = Σ ε_kij p_i q_j)."""
    t = torch.zeros(n, n, n)  # (i, k, j)
    blocks = [(0, 0, 0)] if n == 3 else [(0, 3, 0), (3, 0, 0), (3, 3, 3)]  # (k offset, i offset, j offset)
    for ok, oi, oj in blocks:
        for k in range(3):
            t[oi + (k + 1) % 3, ok + k, oj + (k + 2) % 3] += 1.0
            t[oi + (k + 2) % 3, ok + k, oj + (k + 1) % 3] -= 1.0
    return t.reshape(n, n * n)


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


def lift_factor(s: Tensor) -> Tensor:
    """ℓ(s) = s / √(1 + (s / LIFT_CAP)²): s (u|u| / u_ref², or T / T_ref) where it is small, bounded by LIFT_CAP."""
    return s * torch.rsqrt(1.0 + (s / LIFT_CAP) ** 2)


def _inverse_softplus(y: Tensor) -> Tensor:
    return y + torch.log(-torch.expm1(-y))


class FossenField(nn.Module):
    """ν̇ and the rigid-body force of eq (8)-(9) from physical features, with Fossen's structure.

    Args:
        n_nu: 6 (6dof, ν = (u, v, w, p, q, r)) or 3 (attitude, ν = (p, q, r)).
        n_act: 3 (held command) or 6 (held and previous command).
        body: the vehicle's rigid body (mass, inertia, CG, CB, weight, buoyancy).
        hidden_layers, width, activation: the damping network (the paper's 8 x 64 tanh by default); the fin
            gains' network (and in 6dof the propeller's) has 2 hidden layers of width / 2.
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
        # the exported graphs' form (`export_form`): training keeps the per-row form its rows were measured with
        self.constant_damping = False
        m_rb = torch.tensor([body.mass_kg] * 3 + list(body.inertia_kg_m2), dtype=torch.float32)[6 - n_nu:]
        self.register_buffer("m_rb", m_rb)
        # the restoring moments' stiffness (N m/rad, at most B |r_b|_1) and the mass below which their oscillation
        # would be faster than RK4 at h_s can follow: ω = √(k/M) <= STIFFNESS_LIMIT / h_s
        k_rot = body.buoyancy * sum(abs(c) for c in body.r_bg_m)
        need = torch.tensor([0.0] * 3 + [k_rot * (h_s / STIFFNESS_LIMIT) ** 2] * 3)[6 - n_nu:]
        self.register_buffer("mass_floor", torch.clamp(need - m_rb, min=0.0))
        # g(η) = (sin θ, cos θ sin φ, cos θ cos φ) @ restoring_map: Fossen's rows (`restoring_rows`) at the basis
        self.register_buffer("restoring_map", _restoring_map(body)[:, 6 - n_nu:], persistent=False)
        self.register_buffer("coriolis_tensor", _coriolis_tensor(n_nu), persistent=False)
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
        # the damping network reads the commands only (attitude; in 6dof none, `command_terms`): hydrodynamic damping
        # does not depend on the attitude, and its dependence on ν is the fixed structure's (|ν| on the diagonal, |u|
        # for the lift-like terms)
        self.n_pairs = 2 if n_nu == 6 else 1  # (A, B), and (A', B') of the |u| term in 6dof
        head = nn.Linear(n, 2 * self.n_pairs * n_nu * n_nu)
        # the gains G₀ and G_F read the fin commands only (held and previous elevator and rudder): the speed enters
        # the fin force through the lift's ℓ(s) alone (fin lift is k u|u| δ; the cross-flow terms are damping, in
        # D); the propeller's G_P (6dof) reads the surge speed and the commands. A gain that read the rates or the
        # attitude would be a learned state feedback, free to destabilise whatever the passivity of the rest.
        self.thrust_index = [0] if n_act == 3 else [0, 3]
        self.fin_index = [1, 2] if n_act == 3 else [1, 2, 4, 5]
        n_t, n_f = len(self.thrust_index), len(self.fin_index)
        gain_width = max(width // 2, 1)

        def gains(n_inputs: int, n_outputs: int) -> nn.Sequential:
            return nn.Sequential(nn.Linear(n_inputs, gain_width), activation(), nn.Linear(gain_width, gain_width),
                                 activation(), nn.Linear(gain_width, n_outputs))  # fmt: skip

        # G₀ (n × n_act) and G_F (6dof: the rows but the surge's × the fin commands; attitude: G₁, n × n_act) from
        # the fin commands; 6dof: the propeller's G_P (its surge and roll rows × the thrust commands) of (u, commands)
        self.gain_net = gains(n_f, n_nu * n_act + ((n_nu - 1) * n_f if n_nu == 6 else n_nu * n_act))
        self.thrust_net = gains(1 + n_act, 2 * n_t) if n_nu == 6 else None
        self.register_buffer("propeller_rows", torch.eye(n_nu)[:, [0, 3]] if n_nu == 6 else torch.zeros(n_nu, 2),
                             persistent=False)  # fmt: skip
        with torch.no_grad():  # start near a linear, diagonal model: small gains and couplings
            for lin in (head, self.gain_net[-1]) + ((self.thrust_net[-1],) if self.thrust_net is not None else ()):
                lin.weight.mul_(0.1)
                lin.bias.zero_()
        self.trunk = nn.Sequential(*layers, head)
        # u_ref (m/s, 6dof) or T_ref (in ã's unit, attitude) of the lift's s, set by `init_scales`
        self.register_buffer("speed_unit", torch.ones(()))

    def init_scales(self, sigma_nu: Tensor, sigma_tau: Tensor, speed_unit: Tensor) -> None:
        """Set the damping's units from the training data's scales: d_lin starts at σ_τ / σ_ν (the damping that
        would explain the force scale by the velocity scale), or at the prior's values where one was given; and
        the lift's reference speed (u_ref, m/s, in 6dof) or thrust (T_ref in ã's unit, attitude)."""
        unit = (sigma_tau / sigma_nu).detach()
        with torch.no_grad():
            self.speed_unit.copy_(speed_unit.detach().clamp(min=1e-6))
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
        """C(ν) ν, (B, n), for the diagonal M (m (n,)): skew-symmetric, does no work. Attitude ν × Mν; 6dof
        [ν₂ × M₁₁ν₁, ν₁ × M₁₁ν₁ + ν₂ × M₂₂ν₂] (as a bilinear form of ν and Mν: a few large operations,
        not a dozen column ones: `_coriolis_tensor`)."""
        n = self.n
        return ((nu @ self.coriolis_tensor).view(-1, n, n) * (m * nu)[:, None, :]).sum(-1)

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

    def command_terms(self, z_cmd: Tensor, a_cmd: Tensor, sigma_nu: Tensor, sigma_tau: Tensor) -> CommandTerms:
        """What the evaluations of one step share (`CommandTerms`), from its (B, n_act) commands, normalised
        (z_cmd, the networks' input) and in the control force's unit (a_cmd = ã)."""
        n, b = self.n, z_cmd.shape[0]
        if self.n_pairs == 2:  # 6dof: the damping reads no command, one evaluation of its network for every row
            rows = 1 if self.constant_damping else b  # the export form keeps the one row (`export_form`)
            pairs = self.trunk(z_cmd.new_zeros(1, self.n_act)).expand(rows, -1).reshape(rows, self.n_pairs, 2, n, n)
        else:
            rows = b
            pairs = self.trunk(z_cmd).reshape(b, self.n_pairs, 2, n, n)
        fac, skew = pairs[:, :, 0], pairs[:, :, 1]
        s = torch.sqrt(sigma_tau / sigma_nu)
        parts = (fac @ fac.transpose(-1, -2) / n + skew - skew.transpose(-1, -2)) * (s[:, None] * s[None, :])
        m = self.mass()
        inv_sqrt_m = torch.rsqrt(m)
        weight = inv_sqrt_m[:, None] * inv_sqrt_m[None, :]
        w = parts * weight  # M^-½ D_L M^-½ of each pair
        if self.n_pairs == 2:  # ‖W₀ + l W₁‖² = ‖W₀‖² + l 2⟨W₀, W₁⟩ + l² ‖W₁‖²
            norms = torch.stack([(w[:, 0] ** 2).sum((1, 2)), 2.0 * (w[:, 0] * w[:, 1]).sum((1, 2)),
                                 (w[:, 1] ** 2).sum((1, 2))], -1)  # fmt: skip
        else:
            norms = (w[:, 0] ** 2).sum((1, 2))[:, None]
        a_t, a_f = a_cmd[:, self.thrust_index], a_cmd[:, self.fin_index]
        n_g1 = n * self.n_act if self.thrust_net is None else (n - 1) * len(self.fin_index)
        g0, g1 = self.gain_net(z_cmd[:, self.fin_index]).split([n * self.n_act, n_g1], -1)
        force = sigma_tau * (g0.reshape(b, n, self.n_act) @ a_cmd[:, :, None])[:, :, 0]  # σ_τ G₀ ã
        if self.thrust_net is not None:  # 6dof: G_P reads (u, commands): its first layer's command part, its head
            # contracted with T̃ and placed in the surge and roll rows; G_F δ̃ on the rows but the surge's, which
            # ℓ(u|u| / u_ref²) scales
            first, _, _, _, head = self.thrust_net
            n_t = len(self.thrust_index)
            place = self.propeller_rows * sigma_tau[:, None]  # (n, 2): σ_τ into the surge and roll rows
            gain_in = nn.functional.linear(z_cmd, first.weight[:, 1:], first.bias)
            gain_out = torch.einsum("ri,bj,ijk->brk", place, a_t, head.weight.reshape(2, n_t, -1))
            force = force + (a_t @ head.bias.reshape(2, n_t).T) @ place.T
            lift = (g1.reshape(b, n - 1, -1) @ a_f[:, :, None])[:, :, 0]
            lift_force = sigma_tau * torch.cat([lift.new_zeros(b, 1), lift], -1)
        else:  # attitude: ℓ(T / T_ref) of the held thrust: the force is the step's
            lift = (g1.reshape(b, n, self.n_act) @ a_cmd[:, :, None])[:, :, 0]
            force = force + sigma_tau * lift_factor(a_cmd[:, 0:1] / self.speed_unit) * lift
            gain_in, gain_out, lift_force = z_cmd.new_zeros(b, 0), z_cmd.new_zeros(b, n, 0), z_cmd.new_zeros(b, 0)
        d_lin, d_quad = self.damping_coefficients()
        return CommandTerms(parts.reshape(rows, self.n_pairs * n, n), norms, w.diagonal(0, 2, 3), gain_in, gain_out,
                            force, lift_force, m, d_lin, d_quad, weight.diagonal(),
                            self._coriolis_weights(m))  # fmt: skip

    @staticmethod
    def repeat_terms(terms: CommandTerms, k: int) -> CommandTerms:
        """`command_terms` of B commands for B·k evaluations, each command's k in a row (the per-command entries
        repeated, the constants and an entry of one row for every command, the export form's damping, as they
        are: they broadcast)."""
        return CommandTerms(*(t.repeat_interleave(k, 0) if i < _PER_COMMAND and t.shape[0] > 1 else t
                              for i, t in enumerate(terms)))  # fmt: skip

    @staticmethod
    def split_terms(terms: CommandTerms, steps: int) -> list[CommandTerms]:
        """`command_terms` of B·steps commands, each window's steps in a row, as each step's terms (B rows each;
        an entry of one row for every command as it is): training computes a window batch's terms in one call."""
        per = [t.reshape(t.shape[0] // steps, steps, *t.shape[1:]) if t.shape[0] > 1 else t[:, None]
               for t in terms[:_PER_COMMAND]]  # fmt: skip
        return [CommandTerms(*(t[:, j if t.shape[1] > 1 else 0] for t in per), *terms[_PER_COMMAND:])
                for j in range(steps)]  # fmt: skip

    def terms_of(self, f: Tensor, z: Tensor, sigma_nu: Tensor, sigma_tau: Tensor, sigma_a: Tensor) -> CommandTerms:
        """`command_terms` of the commands in (B, n_in) feature rows (physical f and normalised z)."""
        return self.command_terms(self._commands(z), self._commands(f) / sigma_a, sigma_nu, sigma_tau)

    def forward(self, f: Tensor, z: Tensor, sigma_nu: Tensor, sigma_tau: Tensor, sigma_a: Tensor,
                held: CommandTerms | None = None) -> Tensor:  # fmt: skip
        n = self.n
        if held is None:
            held = self.terms_of(f, z, sigma_nu, sigma_tau, sigma_a)
        nu_dot = self.acceleration(f[:, 0:n], f[:, n + 3:n + 7], z[:, 0:1], sigma_nu, held)
        tau_rb = self.m_rb * nu_dot + self.coriolis_rigid_body(f[:, 0:n])
        return torch.cat([nu_dot, tau_rb], -1)

    def acceleration(self, nu: Tensor, trig: Tensor, z_u: Tensor, sigma_nu: Tensor, held: CommandTerms) -> Tensor:
        """ν̇ (B, n) at velocities ν (B, n) and attitude (B, 4) (sin φ, cos φ, sin θ, cos θ) under a step's
        commands (held); z_u (B, 1), the normalised surge speed the 6dof thrust gains read (unused in attitude)."""
        n = self.n
        m = held.mass
        # the learned damping D_L = S (A Aᵀ / n + B − Bᵀ [+ |u| / σ_u (A' A'ᵀ / n + B' − B'ᵀ)]) S times ν, and the
        # diagonal of M^-½ D_L M^-½
        if self.constant_damping and self.n_pairs == 2:  # the export form: one constant matrix, one matmul
            dl_nu = nu @ held.damping[0].T
        else:
            dl_nu = (held.damping * nu[:, None, :]).sum(-1)  # a batched matrix-vector product (faster than bmm here)
        if self.n_pairs == 2:
            lift = nu[:, 0:1].abs() / sigma_nu[0]
            dl_nu = dl_nu[:, :n] + lift * dl_nu[:, n:]
            diag = held.diagonals[:, 0] + lift * held.diagonals[:, 1]
            w_norm2 = held.norms[:, 0] + lift[:, 0] * (held.norms[:, 1] + lift[:, 0] * held.norms[:, 2])
        else:
            diag, w_norm2 = held.diagonals[:, 0], held.norms[:, 0]
        d_diag = held.d_lin + held.d_quad * nu.abs()
        # stiffness: h (‖M^-½ D M^-½‖_F + 2 ‖M^-½ C(ν) M^-½‖_F), the damping's and the Coriolis terms' fastest rates
        # (the Jacobian of C(ν)ν is C(ν) plus a term of the same size); the diagonal part enters through
        # ‖X + diag(e)‖² = ‖X‖² + 2 Σ X_ii e_i + Σ e_i²
        e = d_diag * held.w_diag
        d_norm = torch.sqrt(w_norm2 + (e * (2.0 * diag + e)).sum(-1) + 1e-12)
        c_norm = torch.sqrt(self.coriolis_norm2(nu, m, held.c_weights) + 1e-12)
        kappa = self.h_s * (d_norm + 2.0 * c_norm)
        # a smooth min(1, limit/κ): ≈ 1 below the limit; a positive factor keeps D dissipative and C skew
        shrink = (1.0 + (kappa / STIFFNESS_LIMIT) ** 4) ** -0.25
        passive = shrink[:, None] * (dl_nu + d_diag * nu + self.coriolis(nu, m))
        tau = held.force  # σ_τ G₀ ã
        if self.thrust_net is not None:  # + σ_τ P G_P(u, commands) T̃ + ℓ(u|u| / u_ref²) σ_τ G_F ã_F
            first, act, second, act2, _ = self.thrust_net
            hidden = act2(second(act(held.gain_in + z_u * first.weight[:, 0])))
            u = nu[:, 0:1]
            tau = tau + (held.gain_out * hidden[:, None, :]).sum(-1)
            tau = tau + lift_factor(u * u.abs() / self.speed_unit**2) * held.lift_force
        return (tau - passive - self.restoring(trig)) / m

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


def export_form(model: nn.Module) -> nn.Module:
    """A copy of model for the exported graphs: a 6dof structured field's damping matrices (constant: its network
    reads no command) kept as one row, not one per sample, and D ν as one matmul. The same values in another fp32
    order: export verifies the graph against the model as trained (and float64). Training keeps the per-row form,
    whose rounding its benchmark rows were measured with."""
    out = copy.deepcopy(model)
    for m in out.modules():
        if isinstance(m, FossenField) and m.n_pairs == 2:
            m.constant_damping = True
    return out
