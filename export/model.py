"""The PINN of §2.2: a tanh MLP from (state, action) to (ν̇, τ), integrated with RK4 as eq (23).

Two variants (DESIGN.md):
    6dof      rollout state x = [η, ν] (12); network input (u, v, w, p, q, r, thrust, elevator, rudder) [+ options];
              output (u̇, v̇, ẇ, ṗ, q̇, ṙ, X, Y, Z, K, M, N).
    attitude  rollout state x = [φ, θ, ψ, p, q, r] (6) (§4.2, no DVL); input (p, q, r, thrust, elevator, rudder)
              [+ options]; output (ṗ, q̇, ṙ, K, M, N).

Options beyond the paper's input (its exact input is `attitude_inputs=False, fin_inputs="held"`):
    attitude_inputs  sin/cos of φ and θ, which the INS measures and the righting moments of eq (25) depend on.
    fin_inputs       "held": the command held over the step only (the paper);
                     "held+previous": also the previous step's command, which the fins are still leaving when
                     the step starts (servo lag and the 10°/s command slew of Table 4).
    nu_dot_from_tau  the physics constrains the prediction: the network predicts τ only, and ν̇ follows from τ
                     through eq (8)-(9) with the known m and I (the residual of eq 12-18 is then zero by
                     construction). False is the paper's form: ν̇ and τ are both free outputs.

Two models (`model`):
    mlp     the paper's: the MLP's outputs are ν̇ and τ (scaled).
    fossen  the structured vector field of `export.fossen`: M ν̇ + C(ν) ν + D ν + g(η) = τ with the rigid body and
            g(η) exact from the vehicle file, added mass, damping and control forces learned and passive (with zero
            command the energy cannot grow); the same network (8 x 64 tanh) outputs D's and τ's factors. Outputs
            as mlp's: ν̇ and the rigid-body force of eq (8)-(9). Needs attitude_inputs (g depends on φ, θ).

The module takes and returns physical units: the input/output scaling fitted on the training set (§3.1.2, every
data component given equal weight) is held in buffers.

References:
    [paper] eq (8)-(11), (23), §2.2, §3.3 (8 hidden layers of 64, tanh), §4.2.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from typing import Any

import torch
from torch import Tensor, nn

from export.fossen import CommandTerms, FossenField
from runtime.core.integrators import rk4_step
from runtime.core.kinematics import attitude_rate_trig, position_rate
from runtime.core.state import ACTION_NAMES, NU_NAMES, TAU_NAMES
from runtime.core.vehicle import Vehicle

VARIANTS = ("6dof", "attitude")
ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU, "gelu": nn.GELU, "silu": nn.SiLU, "softplus": nn.Softplus}
FIN_INPUTS = ("held", "held+previous")
MODELS = ("mlp", "fossen")
# the fossen model's command unit (`Pinn.action_scale`): std floored at this share of the RMS. Below every command's
# share measured on the built-in vehicles' data (thrust 0.048-0.315, fins 0.30-1), so it acts only where a command
# barely varies: a constant command then enters the gains at 25 times its size at most.
ACTION_SCALE_FLOOR = 0.04
# what a step's evaluations share (`Pinn.held`): a fossen model's command terms, an ensemble's members' own, or None
Held = CommandTerms | tuple[CommandTerms, ...] | None


class ConfigError(ValueError):
    """A model configuration holds a value outside its allowed set or range."""


@dataclass(frozen=True)
class PinnConfig:
    """Architecture and rollout settings of a PINN, settled when built.

    Attributes:
        variant: "6dof" or "attitude".
        model: "mlp" (the paper's network) or "fossen" (the structured, passive vector field; module docstring).
        hidden_layers, width, activation: the MLP (§3.3: 8 x 64, tanh; output layer linear).
        attitude_inputs: add sin φ, cos φ, sin θ, cos θ to the input.
        fin_inputs: "held" or "held+previous" (see the module docstring).
        nu_dot_from_tau: ν̇ from the predicted τ through eq (8)-(9) instead of a free output.
        substeps: RK4 sub-steps per dt_s in rollouts (eq 23 with h = dt_s / substeps).
        dt_s: the model's step, the dataset's sample period.
    """

    variant: str = "6dof"
    model: str = "mlp"
    hidden_layers: int = 8
    width: int = 64
    activation: str = "tanh"
    attitude_inputs: bool = True
    fin_inputs: str = "held+previous"
    nu_dot_from_tau: bool = False
    substeps: int = 1
    dt_s: float = 1.0

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ConfigError(f"variant={self.variant!r}: expected one of {VARIANTS}")
        if self.model not in MODELS:
            raise ConfigError(f"model={self.model!r}: expected one of {MODELS}")
        if self.model == "fossen" and not self.attitude_inputs:
            raise ConfigError("model='fossen' needs attitude_inputs=True: the restoring forces g(η) depend on φ, θ")
        if self.model == "fossen" and self.nu_dot_from_tau:
            raise ConfigError("model='fossen' computes ν̇ from its own equations of motion: nu_dot_from_tau must be "
                              "False")  # fmt: skip
        if not (isinstance(self.hidden_layers, int) and 1 <= self.hidden_layers <= 32):
            raise ConfigError(f"hidden_layers={self.hidden_layers!r}: expected an integer in 1..32")
        if not (isinstance(self.width, int) and 1 <= self.width <= 4096):
            raise ConfigError(f"width={self.width!r}: expected an integer in 1..4096")
        if self.activation not in ACTIVATIONS:
            raise ConfigError(f"activation={self.activation!r}: expected one of {sorted(ACTIVATIONS)}")
        if not isinstance(self.attitude_inputs, bool):
            raise ConfigError(f"attitude_inputs={self.attitude_inputs!r}: expected a bool")
        if self.fin_inputs not in FIN_INPUTS:
            raise ConfigError(f"fin_inputs={self.fin_inputs!r}: expected one of {FIN_INPUTS}")
        if not isinstance(self.nu_dot_from_tau, bool):
            raise ConfigError(f"nu_dot_from_tau={self.nu_dot_from_tau!r}: expected a bool")
        if not (isinstance(self.substeps, int) and 1 <= self.substeps <= 100):
            raise ConfigError(f"substeps={self.substeps!r}: expected an integer in 1..100")
        if not (isinstance(self.dt_s, (int, float)) and math.isfinite(self.dt_s) and 0 < self.dt_s <= 10):
            raise ConfigError(f"dt_s={self.dt_s!r}: expected a finite number in (0, 10] s")

    @property
    def n_state(self) -> int:
        """Length of the rollout state x: 12 ([η, ν]) or 6 ([φ, θ, ψ, p, q, r])."""
        return 12 if self.variant == "6dof" else 6

    @property
    def nu_names(self) -> tuple[str, ...]:
        """The velocity components the model predicts the derivative of."""
        return NU_NAMES if self.variant == "6dof" else NU_NAMES[3:]

    @property
    def tau_names(self) -> tuple[str, ...]:
        return TAU_NAMES if self.variant == "6dof" else TAU_NAMES[3:]

    @property
    def input_names(self) -> tuple[str, ...]:
        names = list(self.nu_names) + list(ACTION_NAMES)
        if self.attitude_inputs:
            names += ["sin_phi", "cos_phi", "sin_theta", "cos_theta"]
        if self.fin_inputs == "held+previous":
            names += [f"{n}_prev" for n in ACTION_NAMES]
        return tuple(names)

    @property
    def output_names(self) -> tuple[str, ...]:
        """ν̇ block then τ block: 'u_dot' … 'r_dot', 'X' … 'N' (6dof) or 'p_dot' … 'N' (attitude)."""
        return tuple(f"{n}_dot" for n in self.nu_names) + self.tau_names

    @property
    def n_in(self) -> int:
        return len(self.input_names)

    @property
    def n_out(self) -> int:
        return len(self.output_names)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PinnConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"PinnConfig: unknown keys {unknown}")
        return cls(**d)


class Pinn(nn.Module):
    """F_PINN of eq (11) with its scaling, kinematics and RK4 rollout; physical units in and out.

    Args:
        config: the architecture.
        in_mean, in_std: (n_in,) feature scaling; out_mean, out_std: (n_out,) output scaling (default 0 / 1).
        vehicle: the vehicle it models (its file's content travels with the checkpoint and the ONNX metadata);
            its m and I enter eq (8)-(9) (when config.nu_dot_from_tau) and the physics loss, and its rigid body
            and restoring forces the fossen model. Default: the built-in micro-AUV.
        prior: the fossen model's initial hydrodynamics (`export.fossen.FossenField`), e.g. the vehicle file's;
            ignored by the mlp model.
    """

    def __init__(
        self,
        config: PinnConfig,
        in_mean: Tensor | None = None,
        in_std: Tensor | None = None,
        out_mean: Tensor | None = None,
        out_std: Tensor | None = None,
        vehicle: Vehicle | None = None,
        prior: dict[str, Any] | None = None,
    ) -> None:
        super().__init__()
        self.config = config
        if vehicle is None:
            raise ValueError("Pinn: vehicle: required (the vehicle file the model is of; no default vehicle)")
        self.vehicle = vehicle
        self.body = self.vehicle.body
        c = config
        self.net: nn.Sequential | None = None
        self.field: FossenField | None = None
        if c.model == "fossen":
            n_act = 6 if c.fin_inputs == "held+previous" else 3
            self.field = FossenField(len(c.nu_names), n_act, self.body, c.hidden_layers, c.width,
                                     ACTIVATIONS[c.activation], c.dt_s / c.substeps, prior)  # fmt: skip
        else:
            layers: list[nn.Module] = []
            n = c.n_in
            for _ in range(c.hidden_layers):
                layers += [nn.Linear(n, c.width), ACTIVATIONS[c.activation]()]
                n = c.width
            layers.append(nn.Linear(n, c.n_out))
            self.net = nn.Sequential(*layers)

        def buf(v: Tensor | None, size: int, fill: float) -> Tensor:
            t = torch.full((size,), fill) if v is None else torch.as_tensor(v, dtype=torch.float32).clone()
            if t.shape != (size,):
                raise ConfigError(f"scaling of shape {tuple(t.shape)}: expected ({size},)")
            return t

        self.register_buffer("in_mean", buf(in_mean, c.n_in, 0.0))
        self.register_buffer("in_std", buf(in_std, c.n_in, 1.0))
        self.register_buffer("out_mean", buf(out_mean, c.n_out, 0.0))
        self.register_buffer("out_std", buf(out_std, c.n_out, 1.0))
        mass = [self.body.mass_kg] * 3 + list(self.body.inertia_kg_m2)
        self._mass = mass if c.variant == "6dof" else mass[3:]
        n_nu = len(c.nu_names)
        self._action_index = list(range(n_nu, n_nu + 3)) + (list(range(n_nu + 7, n_nu + 10))
                                                              if c.fin_inputs == "held+previous" else [])
        if self.field is not None:
            # the lift's reference: the RMS surge speed (6dof), or the RMS thrust command in ã's unit (attitude)
            i = 0 if c.variant == "6dof" else n_nu
            rms = torch.sqrt(self.in_mean[i] ** 2 + self.in_std[i] ** 2)
            self.field.init_scales(self.in_std[:n_nu], self.out_std[n_nu:],
                                   rms if c.variant == "6dof" else rms / self.action_scale()[0])

    # -- the network ---------------------------------------------------------------------------------------------
    def forward(self, features: Tensor, held: Held = None) -> Tensor:
        """(B, n_in) physical features -> (B, n_out) physical (ν̇ block, τ block), ordered as config.output_names.
        held: `held(a, a_prev)` of the features' commands, when the caller has it (the fossen model's terms that
        read the commands only, shared by the evaluations of one step)."""
        z = (features - self.in_mean) / self.in_std
        if self.field is not None:
            n_nu = len(self.config.nu_names)
            return self.field(features, z, self.in_std[:n_nu], self.out_std[n_nu:], self.action_scale(), held)
        assert self.net is not None
        y = self.net(z) * self.out_std + self.out_mean
        if not self.config.nu_dot_from_tau:
            return y
        n_nu = len(self.config.nu_names)
        tau = y[:, n_nu:]
        return torch.cat([self.nu_dot_from_tau(features[:, :n_nu], tau), tau], -1)

    def action_scale(self) -> Tensor:
        """(n_act,) the unit of the fossen model's commands ã in τ = σ_τ (G₀ ã + …) (ã = command / scale; not
        centred, so that τ is zero at zero command): the training data's std of each command, floored at
        ACTION_SCALE_FLOOR of its RMS. A command held constant over the data (a sysid flight at one rpm) has a std of
        ~0 (clamped to 1e-3): without the floor ã was ~10⁶ and the first step's forces ~10⁴ times the data's, a NaN
        loss from epoch 1."""
        i = self._action_index
        rms = torch.sqrt(self.in_mean[i] ** 2 + self.in_std[i] ** 2)
        return torch.maximum(self.in_std[i], ACTION_SCALE_FLOOR * rms)

    def nu_dot_from_tau(self, nu: Tensor, tau: Tensor) -> Tensor:
        """Eq (8)-(9) solved for ν̇: (B, 6) or (B, 3) velocities and τ -> ν̇ (origin at the centre of mass)."""
        i_xx, i_yy, i_zz = self.body.inertia_kg_m2
        if self.config.variant == "6dof":
            m = self.body.mass_kg
            u, v, w, p, q, r = (nu[:, i] for i in range(6))
            x_f, y_f, z_f, k_m, m_m, n_m = (tau[:, i] for i in range(6))
            trans = [x_f / m + v * r - w * q, y_f / m + w * p - u * r, z_f / m + u * q - v * p]
        else:
            p, q, r = (nu[:, i] for i in range(3))
            k_m, m_m, n_m = (tau[:, i] for i in range(3))
            trans = []
        rot = [(k_m - (i_zz - i_yy) * q * r) / i_xx, (m_m - (i_xx - i_zz) * r * p) / i_yy,
               (n_m - (i_yy - i_xx) * p * q) / i_zz]  # fmt: skip
        return torch.stack(trans + rot, -1)

    # -- features, vector field, step ----------------------------------------------------------------------------
    @staticmethod
    def _trig(att: Tensor) -> Tensor:
        """(B, 4) sin φ, cos φ, sin θ, cos θ of (B, >= 2) attitudes (φ, θ, …): one sine and one cosine of both."""
        both = att[:, 0:2]
        return torch.stack([torch.sin(both), torch.cos(both)], -1).reshape(-1, 4)

    def features(self, x: Tensor, a: Tensor, a_prev: Tensor) -> Tensor:
        """(B, n_state) rollout state, (B, 3) held action, (B, 3) previous action -> (B, n_in) physical features."""
        n_nu = len(self.config.nu_names)
        return self._features(x[:, -n_nu:], a, a_prev, self._trig(x[:, -n_nu - 3:]))

    def _features(self, nu: Tensor, a: Tensor, a_prev: Tensor, trig: Tensor) -> Tensor:
        c = self.config
        parts = [nu, a]
        if c.attitude_inputs:
            parts.append(trig)
        if c.fin_inputs == "held+previous":
            parts.append(a_prev)
        return torch.cat(parts, -1)

    def held(self, a: Tensor, a_prev: Tensor) -> Held:
        """What the vector field reads from the commands alone, computed once for the evaluations of a step that
        holds them (the fossen model's damping network, its fin gains and the propeller network's first layer, the
        structure's constants: one computation for the step's 4 x sub-steps evaluations); None for the mlp, whose
        network reads everything."""
        if self.field is None:
            return None
        cmd = torch.cat([a, a_prev], -1) if self.config.fin_inputs == "held+previous" else a
        idx, n_nu = self._action_index, len(self.config.nu_names)
        return self.field.command_terms((cmd - self.in_mean[idx]) / self.in_std[idx], cmd / self.action_scale(),
                                        self.in_std[:n_nu], self.out_std[n_nu:])  # fmt: skip

    def output(self, nu: Tensor, trig: Tensor, a: Tensor, a_prev: Tensor, held: Held = None,
               force: bool = True) -> Tensor:  # fmt: skip
        """The network output at velocities ν (B, n_nu) and attitude `_trig` (B, 4): (B, n_out), or its ν̇ block
        (B, n_nu) only when not force. The fossen model's ν̇ alone, given its step's terms (held), skips the
        features and the rigid-body force (what training's RK4 stages need)."""
        n_nu = len(self.config.nu_names)
        if self.field is not None and held is not None and not force:
            z_u = (nu[:, 0:1] - self.in_mean[0:1]) / self.in_std[0:1]
            return self.field.acceleration(nu, trig, z_u, self.in_std[:n_nu], held)  # type: ignore[arg-type]
        features = self._features(nu, a, a_prev, trig)
        out = self.forward(features) if held is None else self.forward(features, held)
        return out if force else out[:, :n_nu]

    def rate(self, x: Tensor, a: Tensor, a_prev: Tensor, disturbance: Tensor | None = None,
             held: Held = None, positions: bool = True) -> Tensor:  # fmt: skip
        """ẋ of the rollout state, (B, n_state): kinematics eq (1)/(3) and the network's ν̇ (plus the disturbance
        estimate of offset-free control, (n_nu,), when given). Pure and batched. held: `held(a, a_prev)`;
        positions=False: a 6dof x without its positions (B, 9) and ẋ likewise (`rate_and_output`)."""
        return self.rate_and_output(x, a, a_prev, disturbance, held, positions, force=False)[0]

    def rate_and_output(self, x: Tensor, a: Tensor, a_prev: Tensor, disturbance: Tensor | None = None,
                        held: Held = None, positions: bool = True, force: bool = True) -> tuple[Tensor, Tensor]:
        """(ẋ, network output (B, n_out)) at x; training uses both from one network evaluation.

        positions=False: x is a 6dof state without its positions, [φ, θ, ψ, ν] (B, 9), and ẋ is its rate: nothing
        the model computes reads the positions, so training integrates what its loss compares without them.
        force=False: the output is the ν̇ block only (`output`)."""
        n_nu = len(self.config.nu_names)
        nu, att = x[:, -n_nu:], x[:, -n_nu - 3:-n_nu]
        trig = self._trig(att)
        out = self.output(nu, trig, a, a_prev, held, force)
        nu_dot = out[:, 0:n_nu] if disturbance is None else out[:, 0:n_nu] + disturbance
        sf, cf, st, ct = trig[:, 0], trig[:, 1], trig[:, 2], trig[:, 3]
        parts = [attitude_rate_trig(sf, cf, st / ct, ct, nu[:, -3:]), nu_dot]
        if self.config.variant == "6dof" and positions:
            parts.insert(0, position_rate(att, nu[:, 0:3]))
        return torch.cat(parts, -1), out

    def step(self, x: Tensor, a: Tensor, a_prev: Tensor, rate0: Tensor | None = None,
             disturbance: Tensor | None = None, held: Held = None, positions: bool = True,
             rate_fn: Callable[[Tensor, Tensor, Tensor], Tensor] | None = None) -> Tensor:  # fmt: skip
        """Eq (23): x after dt_s, RK4 with config.substeps sub-steps, the actions held over the step.

        rate0, optional: ẋ at x when the caller has it already (saves one network evaluation); disturbance,
        optional: (n_nu,) added to ν̇ at every stage (offset-free control, `runtime.disturbance`); held,
        optional: `held(a, a_prev)` when the caller has it (else computed here, once for the step's evaluations);
        positions=False: a 6dof x without its positions (`rate_and_output`); rate_fn, optional: the vector field
        (x, a, a_prev) -> ẋ to integrate instead of `rate` (training's compiled one, `export.training.StageField`).
        """
        h = self.config.dt_s / self.config.substeps
        cached = [] if rate0 is None else [rate0]
        if held is None and rate_fn is None:
            held = self.held(a, a_prev)

        def f(xx: Tensor, _: Tensor) -> Tensor:  # the actions are held over the step: a and a_prev throughout
            if cached:
                return cached.pop()
            if rate_fn is not None:
                return rate_fn(xx, a, a_prev)
            return self.rate(xx, a, a_prev, disturbance, held, positions)

        for _ in range(self.config.substeps):
            x = rk4_step(f, x, a, h)
        return x


class PinnEnsemble(nn.Module):
    """Several PINNs of one configuration (e.g. trained from different seeds) as one model: the network output is
    the members' mean, so the vector field, the RK4 step (eq 23) and everything built on them average the members.

    Same interface as `Pinn` (config, vehicle, forward, features, rate, rate_and_output, step); `in_mean` and
    friends are the first member's (for code that needs one feature scale), `members` holds them all.
    """

    def __init__(self, members: list[Pinn]) -> None:
        super().__init__()
        if not members:
            raise ConfigError("an ensemble needs at least one member")
        first = members[0]
        for i, m in enumerate(members[1:], 1):
            if m.config != first.config or m.vehicle != first.vehicle:
                raise ConfigError(f"ensemble member {i} has another configuration or vehicle than member 0")
        self.members = nn.ModuleList(members)
        self.config = first.config
        self.vehicle = first.vehicle
        self.body = first.body

    def forward(self, features: Tensor, held: Held = None) -> Tensor:
        if held is None:
            return torch.stack([m(features) for m in self.members]).mean(0)
        return torch.stack([m(features, h) for m, h in zip(self.members, held, strict=True)]).mean(0)

    def held(self, a: Tensor, a_prev: Tensor) -> Held:
        """The members' `Pinn.held`, in member order (None for mlp members)."""
        if self.members[0].field is None:
            return None
        return tuple(m.held(a, a_prev) for m in self.members)

    def output(self, nu: Tensor, trig: Tensor, a: Tensor, a_prev: Tensor, held: Held = None,
               force: bool = True) -> Tensor:  # fmt: skip
        """The members' mean `Pinn.output`."""
        each = (None,) * len(self.members) if held is None else held
        return torch.stack([m.output(nu, trig, a, a_prev, h, force)  # type: ignore[arg-type]
                            for m, h in zip(self.members, each, strict=True)]).mean(0)  # fmt: skip

    @property
    def in_mean(self) -> Tensor:
        return self.members[0].in_mean

    @property
    def in_std(self) -> Tensor:
        return self.members[0].in_std

    @property
    def out_mean(self) -> Tensor:
        return self.members[0].out_mean

    @property
    def out_std(self) -> Tensor:
        return self.members[0].out_std

    # the vector field and the step are Pinn's own code, run on the mean network output
    features = Pinn.features
    _features = Pinn._features
    _trig = staticmethod(Pinn._trig)
    rate = Pinn.rate
    rate_and_output = Pinn.rate_and_output
    step = Pinn.step
