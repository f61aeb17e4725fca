"""The torch modules traced into ONNX: the dynamics graph F_PINN and the fused MPPI rollout-cost graph.

Layouts of the network inside the rollout graph (chosen at export, recorded in the metadata as `layout`):
    batch     `RolloutGraph`: the Pinn as trained, (B, C) activations, MatMul/Gemm nodes; it unrolls `Pinn.step`
              (`Pinn.features`, `Pinn.rate`, eq 1, 3, 23) itself, so the graph holds the training code's own rollout.
    channels  `ChannelRollout`: the same weights as 1x1 convolutions over activations laid out (1, C, 1, K), the
              scaling factors folded into the first and last layer, the ν̇ output rows padded with zero rows to a
              multiple of 16 channels, and ψ and the position integrated after the loop (see the class). onnxruntime's
              CPU provider then runs its blocked (NCHWc) convolution kernels with tanh fused; Conv 1x1 is a standard
              op that the CUDA and TensorRT providers run too. Same fp32 arithmetic up to rounding. Needs a network
              that predicts ν̇ (not `nu_dot_from_tau`).
Both score with `runtime.core.cost.rollout_cost` (eq 24), the runtime's own objective. An ensemble's graphs also
take `spread_weight` (1,): the cost of each sample grows by spread_weight × its mean spread over the horizon, the
variance over the members of their ν̇ (each component over the training data's ν̇ std, summed over components) at
the state and action of every step (`member_spread`): MPPI then prefers where the members agree. 0: eq 24 alone.

References:
    [paper] eq (11), (23), (24).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from export.model import Pinn, PinnEnsemble
from runtime.core.cost import angle_mask, rollout_cost
from runtime.core.integrators import rk4_step
from runtime.core.state import ACTION_NAMES

LAYOUTS = ("batch", "channels")
CHANNEL_PAD = 16


class LayoutError(ValueError):
    """An unknown network layout, or a network the channel layout cannot fold."""


def member_spread(outputs: list[Tensor], out_std: Tensor, axis: int = -1) -> Tensor:
    """The members' ν̇ variance summed over components (the `axis` of each output), each in units of the training
    data's ν̇ std (out_std, broadcast against an output), from the members' physical ν̇ at the same inputs."""
    stacked = torch.stack(outputs) / out_std
    return stacked.var(0, unbiased=False).sum(axis)


class DynamicsGraph(nn.Module):
    """F_PINN of eq (11): (B, n_in) physical features -> (B, n_out) physical outputs (ν̇ block, τ block)."""

    def __init__(self, pinn: Pinn) -> None:
        super().__init__()
        self.pinn = pinn

    def forward(self, features: Tensor) -> Tensor:
        return self.pinn(features)


def _pad_rows(w: Tensor, b: Tensor, multiple: int) -> tuple[Tensor, Tensor]:
    n = -(-w.shape[0] // multiple) * multiple
    wp = torch.zeros(n, w.shape[1], dtype=w.dtype)
    bp = torch.zeros(n, dtype=b.dtype)
    wp[: w.shape[0]] = w
    bp[: b.shape[0]] = b
    return wp, bp


class FoldedNet(nn.Module):
    """The Pinn's MLP as 1x1 convolutions over (1, C, 1, B), scaling folded in, inputs in a chosen channel order.

    forward((1, n_in, 1, B) physical features, channel j holding input_names[order[j]])
        -> (1, P, 1, B) physical ν̇ in channels 0..n_nu-1 (P = n_nu padded to a multiple of CHANNEL_PAD).
    The folding is done in float64 and rounded once to float32. Only the factors are folded: 1/σ into the first
    layer's weights, the output std and mean into the last layer. The input mean stays a subtraction before the first
    layer: folded into its bias as b − W μ/σ, it cancels against W f/σ in float32 where σ is small against μ (cos φ,
    cos θ, the cruise speed) and cost a trained model a tenfold larger rollout error than torch's own.
    """

    def __init__(self, pinn: Pinn, order: list[int]) -> None:
        super().__init__()
        c = pinn.config
        if pinn.net is None:
            raise LayoutError(f"the channels layout folds an MLP; a {c.model!r} model exports with layout 'batch'")
        if c.nu_dot_from_tau:
            raise LayoutError("the channels layout needs a network that predicts nu_dot (nu_dot_from_tau=False); "
                              "export this model with layout 'batch'")  # fmt: skip
        if sorted(order) != list(range(c.n_in)):
            raise LayoutError(f"channel order {order} is not a permutation of the {c.n_in} inputs")
        linears = [m for m in pinn.net if isinstance(m, nn.Linear)]
        self.acts = nn.ModuleList([m for m in pinn.net if not isinstance(m, nn.Linear)])
        if len(linears) != c.hidden_layers + 1 or len(self.acts) != c.hidden_layers:
            raise LayoutError(f"network of {len(linears)} linear layers: expected {c.hidden_layers + 1}")
        n_nu = len(c.nu_names)
        with torch.no_grad():
            ws = [m.weight.double().clone() for m in linears]
            bs = [m.bias.double().clone() for m in linears]
            in_mean, in_std = pinn.in_mean.double()[order], pinn.in_std.double()[order]
            out_mean, out_std = pinn.out_mean.double()[:n_nu], pinn.out_std.double()[:n_nu]
            ws[0] = ws[0][:, order]
            # 1/σ into layer 1 (μ is subtracted in forward); y·s + m into the last layer, ν̇ rows only (τ is not
            # integrated)
            ws[0] = ws[0] / in_std
            ws[-1], bs[-1] = ws[-1][:n_nu] * out_std[:, None], bs[-1][:n_nu] * out_std + out_mean
            ws[-1], bs[-1] = _pad_rows(ws[-1], bs[-1], CHANNEL_PAD)
        self.register_buffer("in_mean", in_mean.float()[None, :, None, None].contiguous())
        for i, (w, b) in enumerate(zip(ws, bs, strict=True)):
            self.register_buffer(f"w{i}", w.float()[:, :, None, None].contiguous())
            self.register_buffer(f"b{i}", b.float().contiguous())
        self.n_layers = len(ws)

    def forward(self, z: Tensor) -> Tensor:
        z = z - self.in_mean
        for i in range(self.n_layers):
            z = nn.functional.conv2d(z, getattr(self, f"w{i}"), getattr(self, f"b{i}"))
            if i < self.n_layers - 1:
                z = self.acts[i](z)
        return z


def rk4_stage_matrices(horizon: int, substeps: int, h: float) -> tuple[Tensor, Tensor]:
    """Weights that give a quantity with no feedback into its own rate (ψ, position) from the rates at the stages.

    With G = 4·horizon·substeps stages in order (substep j, stage s at index 4j + s) and RK4 (eq 23) for y' = r:
    y at every stage = y_0 + M_stage @ r (M_stage (G, G)), y after each step = y_0 + M_step @ r (M_step (H, G)).
    """
    n_sub = horizon * substeps
    g = 4 * n_sub
    m_stage = torch.zeros(g, g, dtype=torch.float64)
    m_step = torch.zeros(horizon, g, dtype=torch.float64)
    base = torch.zeros(g, dtype=torch.float64)
    b = torch.tensor([1.0, 2.0, 2.0, 1.0], dtype=torch.float64) * (h / 6.0)
    for j in range(n_sub):
        for s, c in enumerate((0.0, 0.5, 0.5, 1.0)):
            m_stage[4 * j + s] = base
            if s:
                m_stage[4 * j + s, 4 * j + s - 1] += c * h
        base = base.clone()
        base[4 * j : 4 * j + 4] += b
        if (j + 1) % substeps == 0:
            m_step[(j + 1) // substeps - 1] = base
    return m_stage.float(), m_step.float()


class ChannelRollout(nn.Module):
    """The rollout of `RolloutGraph` restructured for few, wide graph nodes (same equations, same outputs).

    Only the attitude angles φ, θ and the velocities ν feed back into the rates (features and eq 3's φ̇, θ̇);
    ψ and the position do not. So the RK4 loop (eq 23) carries Z = [φ, θ, ν] in the channel layout (1, C, 1, K)
    through the folded network, and ψ and the position are integrated after the loop, for all stages at once: their
    rates at every stage (eq 3's ψ̇, eq 1) in one batch, then the RK4 sums as two constant matrices
    (`rk4_stage_matrices`). Eq (1) and (3) are written here a second time, channel-first (component slices are
    contiguous there; the last-axis indexing of `runtime.core.kinematics` becomes slow strided Gathers in onnxruntime);
    the tests hold the whole rollout equal to the numpy one built on `runtime.core.kinematics`.
    """

    def __init__(self, pinn: Pinn | PinnEnsemble, horizon: int, with_states: bool = True) -> None:
        super().__init__()
        c = pinn.config
        if not (isinstance(horizon, int) and 1 <= horizon <= 1000):
            raise LayoutError(f"horizon={horizon!r}: expected an integer in 1..1000")
        self.config, self.horizon, self.with_states = c, horizon, with_states
        self.six = c.variant == "6dof"
        self.n_nu = len(c.nu_names)
        self.prev = c.fin_inputs == "held+previous"
        # channel order of the features: ν, (sin φ, sin θ, cos φ, cos θ), held action, (previous action)
        names = list(c.nu_names)
        if c.attitude_inputs:
            names += ["sin_phi", "sin_theta", "cos_phi", "cos_theta"]
        names += list(ACTION_NAMES) + ([f"{n}_prev" for n in ACTION_NAMES] if self.prev else [])
        self.attitude_inputs = c.attitude_inputs
        order = [c.input_names.index(n) for n in names]
        members = list(pinn.members) if isinstance(pinn, PinnEnsemble) else [pinn]
        self.nets = nn.ModuleList([FoldedNet(m, order) for m in members])  # an ensemble: one per member
        self.register_buffer("nu_dot_std", members[0].out_std[: self.n_nu].reshape(1, self.n_nu, 1, 1).clone())
        # Z = [φ, θ, ν]: indices into the rollout state x
        self.z_index = [3, 4, *range(6, 12)] if self.six else [0, 1, 3, 4, 5]
        self.h = c.dt_s / c.substeps
        m_stage, m_step = rk4_stage_matrices(horizon, c.substeps, self.h)
        self.register_buffer("m_stage", m_stage)
        self.register_buffer("m_step", m_step)
        self.register_buffer("mask", torch.as_tensor(angle_mask(c.n_state), dtype=torch.float32))

    def _rate(self, z: Tensor, act: Tensor, d: Tensor, members: list[list[Tensor]] | None = None) -> Tensor:
        """(1, n_z, 1, K) Z, (1, 3 or 6, 1, K) actions and (1, n_nu, 1, 1) disturbance -> (1, n_z, 1, K) Ż: eq (3)
        for φ, θ and the network's ν̇ plus the disturbance. An ensemble's members' ν̇ go to `members` when given."""
        trig_s, trig_c = torch.sin(z[:, 0:2]), torch.cos(z[:, 0:2])
        nu = z[:, 2:]
        parts = [nu, trig_s, trig_c, act] if self.attitude_inputs else [nu, act]
        z_in = torch.cat(parts, 1)
        if len(self.nets) == 1:
            out = self.nets[0](z_in)
        else:
            outs = [n(z_in) for n in self.nets]
            out = torch.stack(outs).mean(0)
            if members is not None:
                members.append([o[:, : self.n_nu] for o in outs])
        nu_dot = out[:, : self.n_nu] + d
        s_phi, s_theta, c_phi, c_theta = trig_s[:, 0:1], trig_s[:, 1:2], trig_c[:, 0:1], trig_c[:, 1:2]
        p, q, r = nu[:, -3:-2], nu[:, -2:-1], nu[:, -1:]
        # eq (3): φ̇ = p + (sφ q + cφ r) tθ,  θ̇ = cφ q − sφ r
        phi_dot = p + (s_phi * q + c_phi * r) * (s_theta / c_theta)
        theta_dot = c_phi * q - s_phi * r
        return torch.cat([phi_dot, theta_dot, nu_dot], 1)

    def _spread(self, step_starts: list[list[Tensor]]) -> Tensor:
        """(K,) the members' mean spread over the horizon (`member_spread`) at each step's start state and action:
        the members' ν̇ of each step's first RK4 stage, which the rollout computed already."""
        return torch.stack([member_spread(outs, self.nu_dot_std, axis=1)[0, 0] for outs in step_starts]).mean(0)

    def forward(self, x0: Tensor, actions: Tensor, reference: Tensor, a_prev: Tensor, q_s: Tensor, q_a: Tensor,
                q_v: Tensor, disturbance: Tensor, a_ref: Tensor,
                *spread_weight: Tensor) -> tuple[Tensor, ...]:  # fmt: skip
        k, n_z = actions.shape[0], len(self.z_index)
        d = disturbance.reshape(1, self.n_nu, 1, 1)
        a_rows = actions.permute(1, 2, 0)  # (H, 3, K)
        if self.prev:
            prev = torch.cat([a_prev.reshape(1, 3, 1).expand(1, 3, k), a_rows[:-1]], 0)
            a_rows = torch.cat([a_rows, prev], 1)
        a_rows = a_rows.unsqueeze(2)  # (H, 3 or 6, 1, K)
        z = x0[self.z_index].reshape(1, n_z, 1, 1).expand(1, n_z, 1, k)
        stages: list[Tensor] = []

        per_step = 4 * self.config.substeps
        step_starts: list[list[Tensor]] = []  # an ensemble's members' ν̇ at each step's first stage (the spread)

        def f(zz: Tensor, aa: Tensor) -> Tensor:
            first = len(stages) % per_step == 0 and bool(spread_weight)
            stages.append(zz)
            return self._rate(zz, aa, d, step_starts if first else None)

        ends = []
        for t in range(self.horizon):
            act = a_rows[t : t + 1]
            for _ in range(self.config.substeps):
                z = rk4_step(f, z, act, self.h)
            ends.append(z)
        # ψ and position: rates at all G stages at once, (G, K) per component, then the RK4 sums as matrices
        zs = torch.cat(stages, 0).reshape(len(stages), n_z, k)  # (G, n_z, K)
        s_phi, c_phi = torch.sin(zs[:, 0]), torch.cos(zs[:, 0])
        s_theta, c_theta = torch.sin(zs[:, 1]), torch.cos(zs[:, 1])
        psi_dot = (s_phi * zs[:, -2] + c_phi * zs[:, -1]) / c_theta  # eq (3): ψ̇ = (sφ q + cφ r) / cθ
        psi0 = x0[5] if self.six else x0[2]
        z_end = torch.cat(ends, 0).reshape(self.horizon, n_z, k)  # (H, n_z, K)
        psi_end = (psi0 + self.m_step @ psi_dot).unsqueeze(1)  # (H, 1, K)
        if self.six:
            psi = psi0 + self.m_stage @ psi_dot
            s_psi, c_psi = torch.sin(psi), torch.cos(psi)
            u, v, w = zs[:, 2], zs[:, 3], zs[:, 4]
            # eq (1), T1 of eq (5) in Fossen's zyx form (runtime.core.kinematics.position_rate, channel-first here)
            pos_dot = torch.stack([
                c_psi * c_theta * u + (c_psi * s_theta * s_phi - s_psi * c_phi) * v
                + (c_psi * s_theta * c_phi + s_psi * s_phi) * w,
                s_psi * c_theta * u + (s_psi * s_theta * s_phi + c_psi * c_phi) * v
                + (s_psi * s_theta * c_phi - c_psi * s_phi) * w,
                -s_theta * u + c_theta * s_phi * v + c_theta * c_phi * w,
            ], 1)  # (G, 3, K)  # fmt: skip
            pos_end = x0[0:3, None] + (self.m_step @ pos_dot.reshape(len(stages), -1)).reshape(self.horizon, 3, k)
            traj = torch.cat([pos_end, z_end[:, 0:2], psi_end, z_end[:, 2:]], 1)
        else:
            traj = torch.cat([z_end[:, 0:2], psi_end, z_end[:, 2:]], 1)
        traj = traj.permute(2, 0, 1)  # (H, n, K) -> (K, H, n)
        costs = rollout_cost(traj, actions, reference, a_prev, q_s, q_a, q_v, self.mask, a_ref)
        if spread_weight:
            costs = costs + spread_weight[0][0] * self._spread(step_starts)
        return (costs, traj) if self.with_states else (costs,)


class RolloutGraph(nn.Module):
    """MPPI rollout and eq (24) scoring of K action sequences over a horizon of H steps fixed at export.

    forward(x0 (n,), actions (K, H, 3), reference (H, n), a_prev (3,), q_s (n,), q_a (3,), q_v (3,),
            disturbance (n_nu,), a_ref (3,)) -> costs (K,), states (K, H, n) [states only when built with_states].
    Step i integrates eq (23) from S_i under A_i with A_{i-1} as the previous action (a_prev for i = 0), the
    disturbance added to ν̇ at every stage and held over the horizon (offset-free control; zero: the model alone);
    a_ref centres the action cost (`runtime.core.cost.rollout_cost`).
    """

    def __init__(self, model: Pinn, horizon: int, with_states: bool = True) -> None:
        super().__init__()
        if not (isinstance(horizon, int) and 1 <= horizon <= 1000):
            raise LayoutError(f"horizon={horizon!r}: expected an integer in 1..1000")
        self.model = model
        self.horizon = horizon
        self.with_states = with_states
        self.register_buffer("mask", torch.as_tensor(angle_mask(model.config.n_state), dtype=torch.float32))

    def forward(self, x0: Tensor, actions: Tensor, reference: Tensor, a_prev: Tensor, q_s: Tensor, q_a: Tensor,
                q_v: Tensor, disturbance: Tensor, a_ref: Tensor,
                *spread_weight: Tensor) -> tuple[Tensor, ...]:  # fmt: skip
        k = actions.shape[0]
        x = x0.unsqueeze(0).expand(k, -1)
        prev = a_prev.unsqueeze(0).expand(k, -1)
        states, starts, prevs = [], [], []
        for t in range(self.horizon):
            a = actions[:, t]
            starts.append(x)
            prevs.append(prev)
            x = self.model.step(x, a, prev, disturbance=disturbance)
            states.append(x)
            prev = a
        traj = torch.stack(states, 1)
        costs = rollout_cost(traj, actions, reference, a_prev, q_s, q_a, q_v, self.mask, a_ref)
        if spread_weight:
            costs = costs + spread_weight[0][0] * self.spread(torch.cat(starts), actions.transpose(0, 1).reshape(-1, 3),
                                                            torch.cat(prevs)).reshape(self.horizon, k).mean(0)
        return (costs, traj) if self.with_states else (costs,)

    def spread(self, x: Tensor, a: Tensor, a_prev: Tensor) -> Tensor:
        """(B,) the members' spread (`member_spread`) at states x (B, n) under actions a after a_prev (B, 3)."""
        model = self.model
        assert isinstance(model, PinnEnsemble)
        f = model.features(x, a, a_prev)
        n_nu = len(model.config.nu_names)
        return member_spread([m(f)[:, :n_nu] for m in model.members], model.out_std[:n_nu])


def rollout_graph(pinn: Pinn, layout: str, horizon: int, with_states: bool = True) -> nn.Module:
    """The rollout-cost module for `layout` ("batch": `RolloutGraph`, "channels": `ChannelRollout`), eval mode."""
    if layout not in LAYOUTS:
        raise LayoutError(f"layout={layout!r}: expected one of {LAYOUTS}")
    g = RolloutGraph(pinn, horizon, with_states) if layout == "batch" else ChannelRollout(pinn, horizon, with_states)
    return g.eval()
