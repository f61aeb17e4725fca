"""Multi-step iterative training of the PINN (Algorithm 1, Fig 3) through RK4 at the dataset's dt.

For each sampled window of N + 1 consecutive samples (Algorithm 1, step 5) the network starts at the window's
first recorded state and is rolled forward N steps with RK4 (eq 23) under the recorded actions. At every step j
the loss of eq (20) is taken at the predicted state,

    L_j = w_data · L_data (eq 19, ν̇ against the label, each component scaled by its training-set std)
        + w_phys · L_phys (eq 12-18, normalised as eq 22)
        + w_state · L_state (the predicted state after the step against the recorded one, each component scaled
                             by the std of its one-step change; 0 turns it off and leaves the paper's eq 20),

and the N losses are averaged (uniform weights: the "weighted average" of §2.2) before one Adam step
(Algorithm 1, steps 8-9). N = 1 is plain one-step training. The state term is this project's addition: eq (20)
compares derivatives only, and it is the state error that accumulates in a long forecast.

Schedules: "constant" is the paper's (Adam, lr 1e-4, batch 128, §3.3); "cosine" (this project's default, see
`TrainConfig`) starts higher and decays, which reaches the forecast targets in minutes on a CPU.

Guards, on by default (each a `TrainConfig` field, recorded in the checkpoint; docs/robustness.md measures them):
- the global gradient norm is clipped (`grad_clip`), and each epoch's mean and largest pre-clip norms are kept in
  the history;
- an epoch whose mean loss is non-finite or more than `spike_factor` times the best epoch so far (at the same
  horizon) is undone: the weights and Adam's state go back to the last good epoch and the step size is multiplied
  by `spike_lr_factor` for the rest of the run (at most `max_rollbacks` times; past that, training stops there
  and ends with the best weights so far, saying why: a guard never turns a training into no model);
- a dataset without a validation split gets one carved from its train trajectories (`val_fraction`, by trajectory,
  drawn with `split_seed`), whose forecast selects the weights kept;
- the state loss's scale of each component is bounded from below (`state_floor`): by a fraction of the largest
  scale among the components of the same kind (angles, velocities, rates) and by the component's sensor noise, so
  that a channel that barely moves (a roll angle changing 0.001 rad per step) does not swamp the loss;
- the horizon can be warmed up from 1 to N over `warmup_epochs` epochs (off by default: not shown to help yet);
- training stops early when the validation forecast has not improved over `patience` monitored epochs.

References:
    [paper] §2.2 eq (19)-(23), Algorithm 1, §3.2-3.3.
"""

from __future__ import annotations

import copy
import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from export.checkpoint import Checkpoint, CheckpointError, save_checkpoint
from export.evaluation import STATE_NAMES, evaluate, noise_levels
from export.fossen import FossenField
from export.model import Pinn, PinnConfig
from export.physics import implied_tau, physics_loss
from export.trajectories import TrainingDataError, Trajectories, trajectories
from runtime.core.cli import Progress
from runtime.core.dataset import Dataset
from runtime.core.vehicle import Vehicle

log = logging.getLogger(__name__)

SCHEDULES = ("constant", "cosine")
COMPILE_MODES = ("auto", "on", "off")
# "auto" compiles a run of at least this many Adam steps: ≈ 30 s of compiling (cold cache) against ≈ 0.13 s saved a
# step of 128 windows (micro-AUV 6dof, fossen, 2 sub-steps: `auv-bench-train`)
COMPILE_MIN_STEPS = 300


# Each model's default epochs (`TrainConfig.for_model`): the structured model's 6dof forecasts at 100 are past the
# paper's model's at 300 (docs/robustness.md, "The default model"); its epochs cost about twice as much.
EPOCHS = {"mlp": 300, "fossen": 100}


class TrainConfigError(ValueError):
    """A training setting is outside its allowed range."""


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C during training. `epoch` is the last completed epoch; `checkpoint` the file it was kept in, to resume
    from (None when no checkpoint path was given or no epoch had completed)."""

    def __init__(self, epoch: int, checkpoint: Path | None) -> None:
        super().__init__(f"interrupted after epoch {epoch}")
        self.epoch, self.checkpoint = epoch, checkpoint


@dataclass(frozen=True)
class TrainConfig:
    """Training settings, settled at construction.

    Defaults are this project's fast schedule (cosine decay from lr 3e-3, 300 epochs, batch 128); `for_model`
    gives a model's default budget (EPOCHS), `paper()` §3.3's settings (constant lr 1e-4, batch 128, 10,000
    epochs).

    The guards (module docstring; 0 turns each off): grad_clip, the largest global gradient norm; spike_factor,
    the loss ratio to the best epoch that counts as a spike, spike_lr_factor the step-size factor after one, at
    most max_rollbacks of them; val_fraction of the train trajectories carved off to validate when the dataset has
    no val split, drawn with split_seed (fixed apart from seed, so that seeds compare on the same split);
    state_floor, the fraction of the largest state-loss scale of a kind below which no component's scale goes
    (nor below its sensor noise σ; 0 turns both floors off);
    warmup_epochs, the epochs over which the horizon rises from 1 to N;
    patience, the monitored epochs in a row without a better validation score after which training stops (0: runs
    to `epochs`);
    compile: "on" evaluates the training's vector field through torch.compile (fused kernels: the same loss to
    float rounding, ≈ 2× faster an Adam step, after ≈ 30 s of compiling on first use, seconds from inductor's
    cache after), "off" eagerly, "auto" compiles runs of at least COMPILE_MIN_STEPS Adam steps. Where compiling
    fails (no C compiler), training says so and goes on eagerly.
    """

    steps: int = 7
    epochs: int = 300
    batch_size: int = 128
    lr: float = 3e-3
    lr_min: float = 1e-5
    schedule: str = "cosine"
    w_data: float = 1.0
    w_phys: float = 1.0
    w_state: float = 1.0
    seed: int = 0
    time_budget_s: float = 0.0
    checkpoint_every: int = 50
    grad_clip: float = 100.0
    spike_factor: float = 2.0
    spike_lr_factor: float = 0.5
    max_rollbacks: int = 8
    val_fraction: float = 0.2
    split_seed: int = 0
    state_floor: float = 0.05
    warmup_epochs: int = 0
    patience: int = 0
    compile: str = "auto"

    def __post_init__(self) -> None:
        if not (isinstance(self.steps, int) and 1 <= self.steps <= 100):
            raise TrainConfigError(f"steps (N)={self.steps!r}: expected an integer in 1..100")
        if not (isinstance(self.epochs, int) and 1 <= self.epochs <= 1_000_000):
            raise TrainConfigError(f"epochs={self.epochs!r}: expected an integer in 1..1000000")
        if not (isinstance(self.batch_size, int) and 1 <= self.batch_size <= 65536):
            raise TrainConfigError(f"batch_size={self.batch_size!r}: expected an integer in 1..65536")
        for name in ("lr", "lr_min"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 < v <= 1):
                raise TrainConfigError(f"{name}={v!r}: expected a value in (0, 1]")
        if self.schedule not in SCHEDULES:
            raise TrainConfigError(f"schedule={self.schedule!r}: expected one of {SCHEDULES}")
        for name in ("w_data", "w_phys", "w_state", "time_budget_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise TrainConfigError(f"{name}={v!r}: expected a finite value >= 0")
        if self.w_data + self.w_phys + self.w_state <= 0:
            raise TrainConfigError("w_data, w_phys and w_state are all 0: nothing to train on")
        if not (isinstance(self.checkpoint_every, int) and self.checkpoint_every >= 1):
            raise TrainConfigError(f"checkpoint_every={self.checkpoint_every!r}: expected an integer >= 1")
        for name, lo, hi in (("grad_clip", 0.0, math.inf), ("spike_factor", 0.0, math.inf),
                             ("spike_lr_factor", 0.0, 1.0), ("val_fraction", 0.0, 0.5), ("state_floor", 0.0, 1.0)):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and lo <= v <= hi):
                raise TrainConfigError(f"{name}={v!r}: expected a finite value in [{lo:g}, {hi:g}]")
        if 0 < self.spike_factor <= 1:
            raise TrainConfigError(f"spike_factor={self.spike_factor!r}: expected 0 (off) or a value > 1")
        if self.compile not in COMPILE_MODES:
            raise TrainConfigError(f"compile={self.compile!r}: expected one of {COMPILE_MODES}")
        for name in ("max_rollbacks", "split_seed", "warmup_epochs", "patience"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 0):
                raise TrainConfigError(f"{name}={v!r}: expected an integer >= 0")

    @classmethod
    def for_model(cls, model: str, **overrides: Any) -> TrainConfig:
        """The fast schedule at the model's default budget (EPOCHS: the structured model needs a third of the
        paper's model's epochs)."""
        return replace(cls(epochs=EPOCHS[model]), **overrides)

    @classmethod
    def paper(cls, **overrides: Any) -> TrainConfig:
        """§3.3: Adam at a constant lr of 1e-4, batch 128, 10,000 epochs, N = 7."""
        return replace(cls(schedule="constant", lr=1e-4, epochs=10_000), **overrides)

    def steps_at(self, epoch: int) -> int:
        """The horizon at an epoch (0-based): 1 rising to N over warmup_epochs, then N."""
        if epoch >= self.warmup_epochs:
            return self.steps
        return 1 + (self.steps - 1) * epoch // self.warmup_epochs

    def lr_at(self, epoch: int) -> float:
        if self.schedule == "constant" or self.epochs <= 1:
            return self.lr
        frac = min(epoch / (self.epochs - 1), 1.0)
        return self.lr_min + 0.5 * (self.lr - self.lr_min) * (1 + math.cos(math.pi * frac))

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


class StageField:
    """The training's vector-field evaluation, (x, a, a_prev, held) -> (ẋ, network output), through torch.compile
    for batches of `batch` rows when compiled (one static graph; the remainder batch of an epoch runs eagerly), and
    eagerly otherwise or once compiling failed (said once, in a warning)."""

    def __init__(self, fn: Callable[..., tuple[Tensor, Tensor]], batch: int, compiled: bool) -> None:
        self.eager, self.batch = fn, batch
        self.compiled: Callable[..., tuple[Tensor, Tensor]] | None = None
        if compiled:
            self.compiled = torch.compile(fn, dynamic=False)

    def __call__(self, x: Tensor, a: Tensor, a_prev: Tensor, held: Any) -> tuple[Tensor, Tensor]:
        if self.compiled is not None and x.shape[0] == self.batch:
            try:
                return self.compiled(x, a, a_prev, held)
            except Exception as exc:  # the compiler's failure (no C compiler, an unsupported operation): go on eagerly
                log.warning("torch.compile failed (%s): training eagerly", str(exc).strip().splitlines()[0][:200])
                self.compiled = None
        return self.eager(x, a, a_prev, held)


def wrap(d: Tensor) -> Tensor:
    """Angle difference wrapped to (-π, π]."""
    return torch.atan2(torch.sin(d), torch.cos(d))


def fit_scaling(config: PinnConfig, tr: Trajectories, vehicle: Vehicle) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Input and output mean/std on the training set (§3.1.2: each component equal weight).

    τ has no label: its scale is that of the τ which eq (8)-(9) implies for the labels (what the vehicle's m, I,
    the measured rates and their derivatives give), so the fit uses nothing the vehicle could not know.
    """
    probe = Pinn(config, vehicle=vehicle)
    n_state = config.n_state
    x = torch.as_tensor(tr.x.reshape(-1, n_state), dtype=torch.float32)
    a = torch.as_tensor(tr.a.reshape(-1, 3), dtype=torch.float32)
    ap = torch.as_tensor(tr.a_prev.reshape(-1, 3), dtype=torch.float32)
    feats = probe.features(x, a, ap)
    nu = x[:, 6:12] if config.variant == "6dof" else x[:, 3:6]
    nu_dot = torch.as_tensor(tr.nu_dot.reshape(-1, nu.shape[1]), dtype=torch.float32)
    out = torch.cat([nu_dot, implied_tau(nu, nu_dot, vehicle.body)], -1)

    def std(v: Tensor) -> Tensor:
        return torch.clamp(v.std(0), min=1e-3)

    return feats.mean(0), std(feats), out.mean(0), std(out)


# Components of the same kind (and unit) whose state-loss scales bound each other from below, by state index.
STATE_KINDS = {"6dof": ((3, 4, 5), (6, 7, 8), (9, 10, 11)), "attitude": ((0, 1, 2), (3, 4, 5))}


def state_scale(config: PinnConfig, tr: Trajectories, floor: float = 0.0,
                noise_std: np.ndarray | None = None) -> tuple[Tensor, Tensor, dict[str, Any]]:  # fmt: skip
    """(n_state,) scale of each component in the state loss, the mask of components in it, and what was floored.

    The scale is the std of the component's one-step change, bounded from below by `floor` times the largest one
    among the components of its kind (STATE_KINDS) and by its sensor noise σ (noise_std, (n_state,)), and by 1e-4.
    Positions are left out of the state loss: nothing in the network's input depends on them.
    """
    dx = np.diff(tr.x, axis=1)
    for i in tr.angle_index:
        dx[..., i] = np.arctan2(np.sin(dx[..., i]), np.cos(dx[..., i]))
    spread = dx.reshape(-1, tr.x.shape[-1]).std(0)
    lower = np.full_like(spread, 1e-4)
    for kind in STATE_KINDS[config.variant]:
        lower[list(kind)] = np.maximum(lower[list(kind)], floor * spread[list(kind)].max())
    if noise_std is not None:
        lower = np.maximum(lower, noise_std)
    scale = np.maximum(spread, lower)
    mask = np.ones(config.n_state)
    if config.variant == "6dof":
        mask[0:3] = 0.0
    record = {"floor_fraction": floor, "spread": spread.tolist(), "scale": scale.tolist(),
              "floored": [bool(m and s < lo) for m, s, lo in zip(mask, spread, lower, strict=True)]}  # fmt: skip
    return torch.as_tensor(scale, dtype=torch.float32), torch.as_tensor(mask, dtype=torch.float32), record


def carve_validation(ds: Dataset, fraction: float, seed: int) -> tuple[Dataset, list[int]]:
    """ds with round(fraction · n_train) (at least 1) of its train trajectories moved to the val split, drawn with
    seed, and the moved trajectories' indices; ds itself and [] when it has a val split, fraction is 0 or fewer
    than 3 train trajectories would leave too little to train on."""
    split = ds.header["split"]
    train = [int(i) for i in split["train"]]
    if split.get("val") or fraction <= 0 or len(train) < 3:
        return ds, []
    n_val = max(1, round(fraction * len(train)))
    val = sorted(int(i) for i in np.random.default_rng(seed).choice(train, n_val, replace=False))
    header = {**ds.header, "split": {**split, "train": [i for i in train if i not in val], "val": val}}
    return Dataset(header=header, arrays=ds.arrays), val


@dataclass(frozen=True)
class TrainResult:
    """What a training run returns: the model, per-epoch history, wall time and the monitor's record; `stopped`
    says why it ended before its last epoch ("" when it ran to the end)."""

    model: Pinn
    history: list[dict[str, float]]
    wall_s: float
    epochs_done: int
    time_to_target_s: float | None
    epoch_to_target: int | None
    selection: dict[str, Any] = field(default_factory=dict)
    rollbacks: list[dict[str, float]] = field(default_factory=list)
    stopped: str = ""


# A monitor forecasts held-out trajectories: (metrics for the history, targets reached, selection score or None).
# The score (higher is better) must come from the validation split only; the weights of the best-scoring
# monitored epoch are the ones kept.
Monitor = Callable[[Pinn, int], tuple[dict[str, float], bool, float | None]]


def dataset_record(dataset: Dataset) -> dict[str, Any]:
    """What a checkpoint records of its training dataset: content hash, profile, dt, seed, generator settings."""
    h = dataset.header
    v = dataset.vehicle
    return {"sha256": dataset.content_sha256, "profile": dataset.profile, "dt_s": dataset.dt_s,
            "seed": h.get("seed"), "generator": h.get("generator", {}), "import": h.get("import", {}),
            "vehicle": v.name, "vehicle_fingerprint": v.fingerprint()}  # fmt: skip


def last_checkpoint_path(path: str | Path) -> Path:
    """Where a run with checkpoint M keeps its last epoch to resume from, M.last.pt: every checkpoint_every epochs,
    on Ctrl-C, and at the end when the kept weights are an earlier epoch's."""
    p = Path(path)
    return p.with_name(p.stem + ".last" + p.suffix)


class Trainer:
    """Algorithm 1 for one model on one dataset's train split.

    Args:
        model_config, train_config: the settings.
        dataset: the training dataset (its train split is used; without a val split, one is carved from it as
            train_config.val_fraction says, and `self.dataset` is the dataset with that split).
        resume: a checkpoint to continue from (same dataset content and variant).
        notes: what the caller chose before training (e.g. how the RK4 sub-steps were picked), kept in the
            checkpoint's train_config under "notes".
        prior: the fossen model's initial hydrodynamics (`export.fossen.FossenField`); ignored by the mlp model.
    """

    def __init__(self, model_config: PinnConfig, train_config: TrainConfig, dataset: Dataset,
                 resume: Checkpoint | None = None, notes: dict[str, Any] | None = None,
                 prior: dict[str, Any] | None = None) -> None:  # fmt: skip
        self.tc = train_config
        self.notes = dict(notes or {})
        dataset, self.val_carved = carve_validation(dataset, train_config.val_fraction, train_config.split_seed)
        self.dataset = dataset
        if self.val_carved:
            log.info("no validation split: trajectories %s of the train split validate (val_fraction %g, split_seed "
                     "%d)", self.val_carved, train_config.val_fraction, train_config.split_seed)  # fmt: skip
        if resume is not None:
            if resume.model.config.variant != model_config.variant:
                raise CheckpointError(
                    f"resume: checkpoint holds a {resume.model.config.variant!r} model, not {model_config.variant!r}"
                )
            sha = resume.dataset.get("sha256")
            if sha != dataset.content_sha256:
                raise CheckpointError(
                    f"resume: checkpoint was trained on dataset {str(sha)[:12]}…, not {dataset.content_sha256[:12]}…"
                )
            try:
                dataset.vehicle.check_same(resume.model.vehicle, "resume: the checkpoint")
            except ValueError as exc:
                raise CheckpointError(str(exc)) from None
            model_config = resume.model.config
        self.mc = model_config
        self.tr = trajectories(dataset, "train", model_config.variant)
        if self.tr.x.shape[1] <= train_config.steps:
            raise TrainingDataError(
                f"trajectories of {self.tr.x.shape[1]} samples are too short for N={train_config.steps} steps"
            )
        torch.manual_seed(train_config.seed)
        if resume is not None:
            self.model = resume.model
            self.model.train()
        else:
            scaling = fit_scaling(model_config, self.tr, dataset.vehicle)
            self.model = Pinn(model_config, *scaling, vehicle=dataset.vehicle, prior=prior)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=train_config.lr_at(0))
        self.epoch = 0
        self.history: list[dict[str, float]] = []
        self.wall_s = 0.0
        self.selection: dict[str, Any] = {}
        self.best_state: dict[str, Tensor] | None = None
        self.lr_scale = 1.0
        self.rollbacks: list[dict[str, float]] = []
        if resume is not None:
            if resume.optimizer_state:
                self.opt.load_state_dict(resume.optimizer_state)
            self.epoch = resume.epoch
            self.history = list(resume.history)
            self.wall_s = resume.wall_s
            guards = resume.train_config.get("guards", {})
            self.lr_scale = float(guards.get("lr_scale", 1.0))
            self.rollbacks = list(guards.get("rollbacks", []))
        self.x = torch.as_tensor(self.tr.x, dtype=torch.float32)
        self.a = torch.as_tensor(self.tr.a, dtype=torch.float32)
        self.a_prev = torch.as_tensor(self.tr.a_prev, dtype=torch.float32)
        self.nu_dot = torch.as_tensor(self.tr.nu_dot, dtype=torch.float32)

        noise = noise_levels(dataset.header)
        noise_std = np.array([noise[n] for n in STATE_NAMES[model_config.variant]])
        floored = train_config.state_floor > 0  # 0 turns both floors off
        self.scale, self.mask, self.state_scale_record = state_scale(model_config, self.tr, train_config.state_floor,
                                                                     noise_std if floored else None)  # fmt: skip
        self.angle_mask = torch.zeros(model_config.n_state, dtype=torch.bool)
        self.angle_mask[list(self.tr.angle_index)] = True
        n_traj, n_t = self.tr.x.shape[:2]
        starts = np.arange(n_t - train_config.steps)
        self.windows = np.stack(np.meshgrid(np.arange(n_traj), starts, indexing="ij"), -1).reshape(-1, 2)
        adam_steps = train_config.epochs * -(-len(self.windows) // train_config.batch_size)
        self.compiled = train_config.compile == "on" or (train_config.compile == "auto"
                                                          and adam_steps >= COMPILE_MIN_STEPS)  # fmt: skip
        force = train_config.w_phys > 0 and model_config.model == "mlp"  # the physics loss reads τ

        def stage(x: Tensor, a: Tensor, a_prev: Tensor, held: Any) -> tuple[Tensor, Tensor]:
            return self.model.rate_and_output(x, a, a_prev, held=held, positions=False, force=force)

        self.stage = StageField(stage, train_config.batch_size, self.compiled)
        log.info("vector field %s (compile %s, %d Adam steps)", "through torch.compile" if self.compiled else "eager",
                 train_config.compile, adam_steps)  # fmt: skip

    def dataset_record(self) -> dict[str, Any]:
        return {**dataset_record(self.dataset), "val_carved_from_train": list(self.val_carved)}

    def train_record(self) -> dict[str, Any]:
        """The checkpoint's train_config: the settings, the guards' state and what they derived from the data."""
        return {**self.tc.as_dict(), "state_loss": self.state_scale_record, "notes": self.notes,
                "guards": {"lr_scale": self.lr_scale, "rollbacks": list(self.rollbacks)}}  # fmt: skip

    def validation_monitor(self, model: Pinn, epoch: int) -> tuple[dict[str, float], bool, float | None]:
        """The monitor used when run() is given none and a val split was carved: its forecast selects."""

        s, _ = evaluate(model, trajectories(self.dataset, "val", self.mc.variant), noise_levels(self.dataset.header))
        return {f"val_{k}": v for k, v in s.summary().items()}, False, s.selection_score()

    def window_loss(self, traj: Tensor, k0: Tensor, steps: int | None = None) -> tuple[Tensor, dict[str, float]]:
        """Loss of Algorithm 1 over a batch of windows (traj, k0): `steps` (default N) RK4 steps from the recorded
        state at k0."""
        m, tc = self.model, self.tc
        steps = tc.steps if steps is None else steps
        n_nu = len(self.mc.nu_names)
        out_std_nu = m.out_std[:n_nu]
        # the window's records in one gather each; a 6dof state without its positions, which nothing the model
        # computes reads and the state loss leaves out (`state_scale`): the rollout integrates [φ, θ, ψ, ν]
        p0 = 3 if self.mc.variant == "6dof" else 0
        t = k0[:, None] + torch.arange(steps + 1)
        rows = traj[:, None]
        xs, a_w, ap_w, nd_w = self.x[rows, t][..., p0:], self.a[rows, t], self.a_prev[rows, t], self.nu_dot[rows, t]
        w_state = self.mask[p0:] / self.scale[p0:] ** 2
        angles = self.angle_mask[p0:]
        w_data = 1.0 / out_std_nu**2
        force = tc.w_phys > 0 and m.config.model == "mlp"  # the physics loss: zero by construction in the fossen model
        stage = self.stage
        x = xs[:, 0]
        # what each step's evaluations share (the fossen model's command terms), for all the steps in one call
        held_all = m.held(a_w[:, :steps].reshape(-1, 3), ap_w[:, :steps].reshape(-1, 3))
        each = [None] * steps if held_all is None else FossenField.split_terms(held_all, steps)  # type: ignore[arg-type]
        terms = {"data": torch.zeros(()), "phys": torch.zeros(()), "state": torch.zeros(())}
        for j in range(steps):
            a, ap, held = a_w[:, j], ap_w[:, j], each[j]
            rate0, out = stage(x, a, ap, held)
            nu_dot = out[:, :n_nu]
            terms["data"] = terms["data"] + ((nu_dot - nd_w[:, j]) ** 2 * w_data).sum(-1).mean()
            if force:
                terms["phys"] = terms["phys"] + physics_loss(x[:, -n_nu:], nu_dot, out[:, n_nu:], m.body)
            x = m.step(x, a, ap, rate0, held=held, positions=False,
                       rate_fn=lambda xx, aa, aap, h=held: stage(xx, aa, aap, h)[0])  # fmt: skip
            if tc.w_state > 0:
                err = x - xs[:, j + 1]
                err = torch.where(angles, wrap(err), err)
                terms["state"] = terms["state"] + (err**2 * w_state).sum(-1).mean()
        terms = {k: v / steps for k, v in terms.items()}
        loss = tc.w_data * terms["data"] + tc.w_phys * terms["phys"] + tc.w_state * terms["state"]
        return loss, {k: float(v.detach()) for k, v in terms.items()}

    def run(self, checkpoint_path: str | Path | None = None, monitor: Monitor | None = None,
            monitor_every: int = 25, progress: bool = True) -> TrainResult:  # fmt: skip
        """Train to train_config.epochs (or the time budget).

        With a checkpoint path M, the last epoch goes to M.last.pt every checkpoint_every epochs, and M is written
        once, at the end, with the kept weights: a run that fails or is interrupted leaves an earlier M as it was.
        Ctrl-C restores the last completed epoch, keeps it in M.last.pt and raises TrainingInterrupted. When the
        kept weights are the last epoch's, M is itself resumable and M.last.pt is removed. Without a monitor, where
        a val split was carved from the train trajectories, its forecast (validation_monitor) selects the weights.

        progress: a bar on a terminal, a line every few seconds in a pipe (stderr); False: a log line (INFO) every
        monitor_every epochs instead.
        """
        tc = self.tc
        t0 = time.perf_counter() - self.wall_s
        time_to_target: float | None = None
        epoch_to_target: int | None = None
        first = self.epoch
        bar = Progress(f"train {self.mc.variant}", tc.epochs - first, "epochs", enabled=progress)
        completed = self._snapshot()
        lowest = completed  # the snapshot of the lowest-loss epoch (at the current horizon), where a spike that
        # repeats from the last epoch's weights goes back to: those weights may be what went wrong
        if monitor is None and self.val_carved:
            monitor = self.validation_monitor
        self.model.train()
        stopped = ""
        since_best = 0
        try:
            while self.epoch < tc.epochs:
                rec = self._epoch(t0)
                if self._spike(rec):
                    if len(self.rollbacks) >= tc.max_rollbacks:
                        stopped = self._give_up(rec, completed, first)
                        break
                    again = bool(self.rollbacks) and self.rollbacks[-1]["epoch"] == self.epoch
                    if again and lowest["epoch"] < completed["epoch"]:
                        completed = lowest  # the same epoch spiked again from the last weights at a lower step
                    self._roll_back(rec, completed)
                    continue
                score = None
                if monitor is not None and (self.epoch % monitor_every == 0 or self.epoch == tc.epochs):
                    self.model.eval()
                    metrics, reached, score = monitor(self.model, self.epoch)
                    self.model.train()
                    rec.update(metrics)
                    # only finite scores select: a validation forecast that diverged (−inf) never wins
                    if score is not None and math.isfinite(score) and (not self.selection
                                                                       or score > self.selection["score"]):  # fmt: skip
                        self.selection = {"split": "val", "epoch": self.epoch, "score": score, "wall_s": self.wall_s}
                        self.best_state = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
                        since_best = 0
                    elif score is not None:
                        since_best += 1
                    if reached and time_to_target is None:
                        time_to_target, epoch_to_target = self.wall_s, self.epoch
                        log.info("target reached at epoch %d after %.1f s", self.epoch, self.wall_s)
                self.history.append(rec)
                note = (f"loss {rec['loss']:.3g} (data {rec['data']:.3g}, phys {rec['phys']:.2g}, "
                        f"state {rec['state']:.3g})")
                bar.update(self.epoch - first, note)
                if not progress and (self.epoch % monitor_every == 0 or self.epoch == tc.epochs):
                    shown = f", validation score {score:.4f}" if score is not None else ""
                    log.info("train %s: epoch %d/%d, %s%s, %.0f s", self.mc.variant, self.epoch, tc.epochs, note,
                             shown, self.wall_s)  # fmt: skip
                if checkpoint_path is not None and self.epoch % tc.checkpoint_every == 0:
                    self.save(last_checkpoint_path(checkpoint_path))
                completed = self._snapshot()
                same = [h["loss"] for h in self.history if h.get("steps") == rec["steps"]]
                if rec["loss"] <= min(same) or rec["steps"] != lowest.get("steps"):
                    lowest = {**completed, "steps": rec["steps"]}
                if tc.time_budget_s > 0 and self.wall_s >= tc.time_budget_s:
                    log.info("time budget of %.0f s spent after %d epochs", tc.time_budget_s, self.epoch)
                    stopped = f"time budget of {tc.time_budget_s:g} s spent"
                    break
                if tc.patience and since_best >= tc.patience:
                    stopped = (f"the validation forecast did not improve over {since_best} monitored epochs "
                               f"(patience {tc.patience})")  # fmt: skip
                    log.info("early stop after epoch %d: %s", self.epoch, stopped)
                    break
        except KeyboardInterrupt:
            bar.close()
            raise self._keep_interrupted(completed, checkpoint_path) from None
        bar.close()
        last = last_checkpoint_path(checkpoint_path) if checkpoint_path is not None else None
        last_is_kept = self.best_state is None or self.selection["epoch"] == self.epoch
        if last is not None and not last_is_kept:
            # the last epoch's weights with their optimizer state, to resume from (the selected ones do not match it)
            self.save(last)
        if self.best_state is not None:
            self.model.load_state_dict(self.best_state)
            log.info("kept the weights of epoch %d (best validation score %.4f)", self.selection["epoch"],
                     self.selection["score"])  # fmt: skip
        if checkpoint_path is not None:
            self.save(checkpoint_path, final=True)
        if last is not None and last_is_kept:
            last.unlink(missing_ok=True)  # a periodic one, older than the final checkpoint, which resumes as well
        self.model.eval()
        return TrainResult(self.model, self.history, self.wall_s, self.epoch, time_to_target, epoch_to_target,
                           dict(self.selection), list(self.rollbacks), stopped)  # fmt: skip

    def _epoch(self, t0: float) -> dict[str, float]:
        """One pass over the shuffled windows (one Adam step per batch, the gradient's norm clipped to grad_clip);
        the epoch's mean losses and pre-clip gradient norms (mean and largest). A non-finite batch loss ends the
        epoch there, with a non-finite mean (the spike guard undoes it, or it raises)."""
        tc = self.tc
        start = time.perf_counter()
        lr = tc.lr_at(self.epoch) * self.lr_scale
        steps = tc.steps_at(self.epoch)
        for g in self.opt.param_groups:
            g["lr"] = lr
        rng = np.random.default_rng([tc.seed, self.epoch])
        order = self.windows[rng.permutation(len(self.windows))]
        sums = {"loss": 0.0, "data": 0.0, "phys": 0.0, "state": 0.0}
        norms: list[float] = []
        params = list(self.model.parameters())
        # the epoch's losses are means over its windows, not means of batch means: window losses are heavy-tailed
        # (REMUS 100 6dof, auv-bench-robustness's layout, after 15 epochs: median 2.3, p99 67, max 332 over 1544
        # windows = 12 x 128 + 8), and a mean of batch means weighs the remainder batch's few windows 16x more, so
        # that with the weights fixed the shuffle alone moved it over 5.9-7.7 (200 shuffles): drift the spike
        # guard took for spikes. (The remainder batch still takes an Adam step of its own.)
        n_windows = len(order)
        for b0 in range(0, n_windows, tc.batch_size):
            part = order[b0 : b0 + tc.batch_size]
            idx = torch.as_tensor(part)
            loss, parts = self.window_loss(idx[:, 0], idx[:, 1], steps)
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            norm = torch.nn.utils.clip_grad_norm_(params, tc.grad_clip if tc.grad_clip > 0 else math.inf)
            norms.append(float(norm))
            share = len(part) / n_windows
            sums["loss"] += share * float(loss.detach())
            for k, v in parts.items():
                sums[k] += share * v
            if not (math.isfinite(sums["loss"]) and math.isfinite(norms[-1])):
                sums["loss"] = math.nan
                break
            self.opt.step()
        self.epoch += 1
        self.wall_s = time.perf_counter() - t0
        rec = dict(sums)
        rec.update(epoch=float(self.epoch), wall_s=self.wall_s, epoch_s=time.perf_counter() - start, lr=lr,
                   steps=float(steps),
                   grad_norm=float(np.mean(norms)), grad_norm_max=float(np.max(norms)))  # fmt: skip
        if not math.isfinite(rec["loss"]) and tc.spike_factor == 0:
            raise TrainingDataError(f"epoch {self.epoch}: the loss became {rec['loss']} (diverged)")
        return rec

    def _spike(self, rec: dict[str, float]) -> bool:
        """Whether the epoch's mean loss is non-finite or above spike_factor times the best one so far at the same
        horizon (the guard off: never)."""
        if self.tc.spike_factor == 0:
            return False
        if not math.isfinite(rec["loss"]):
            return True
        same = [h["loss"] for h in self.history if h.get("steps", self.tc.steps) == rec["steps"]]
        return bool(same) and rec["loss"] > self.tc.spike_factor * min(same)

    def _roll_back(self, rec: dict[str, float], good: dict[str, Any]) -> None:
        """Undo the epoch just run (back to the snapshot `good`) and lower the step size."""
        tc = self.tc
        wall_s = self.wall_s
        self.model.load_state_dict(good["model"])
        self.opt.load_state_dict(copy.deepcopy(good["opt"]))  # the optimizer keeps the tensors it is given
        self.epoch, self.history = good["epoch"], list(good["history"])
        self.wall_s = wall_s
        self.lr_scale *= tc.spike_lr_factor
        self.rollbacks.append({"epoch": float(rec["epoch"]), "loss": rec["loss"], "lr_scale": self.lr_scale,
                               "back_to": float(self.epoch)})  # fmt: skip
        log.warning("epoch %d: loss %.4g is a spike: back to epoch %d's weights%s, step size x%g from here",
                    rec["epoch"], rec["loss"], self.epoch,
                    " (the lowest loss so far: it spiked again from the last epoch's)" if rec["epoch"] > self.epoch + 1
                    else "", self.lr_scale)  # fmt: skip

    def _give_up(self, rec: dict[str, float], good: dict[str, Any], first: int) -> str:
        """max_rollbacks are spent: undo the epoch just run and stop there (the best validated weights, or the last
        good epoch's, are what the run ends with); the reason, for the log and TrainResult.stopped.
        TrainingDataError when this run has no epoch of its own to end with (it failed in its first)."""
        what = (f"epoch {self.epoch}: the loss became {rec['loss']:.4g}"
                f"{' (diverged)' if not math.isfinite(rec['loss']) else ' (a spike)'} after {len(self.rollbacks)} "
                f"rollbacks with a lower step size")  # fmt: skip
        if good["epoch"] <= first and not self.selection:
            raise TrainingDataError(f"{what}: no epoch trained to keep")
        why = f"{what}; stopped with the weights of epoch {self.selection.get('epoch', good['epoch'])}"
        wall_s = self.wall_s
        self.model.load_state_dict(good["model"])
        self.opt.load_state_dict(copy.deepcopy(good["opt"]))
        self.epoch, self.history = good["epoch"], list(good["history"])
        self.wall_s = wall_s
        log.warning("%s", why)
        return why

    def _snapshot(self) -> dict[str, Any]:
        """The state at the end of an epoch, to go back to when the next one is interrupted half-way."""
        return {"model": {k: v.detach().clone() for k, v in self.model.state_dict().items()},
                "opt": copy.deepcopy(self.opt.state_dict()), "epoch": self.epoch, "history": list(self.history),
                "wall_s": self.wall_s}  # fmt: skip

    def _keep_interrupted(self, snap: dict[str, Any], checkpoint_path: str | Path | None) -> TrainingInterrupted:
        """Restore the last completed epoch and keep it in M.last.pt (when there is one and a checkpoint path)."""
        self.model.load_state_dict(snap["model"])
        self.opt.load_state_dict(snap["opt"])
        self.epoch, self.history, self.wall_s = snap["epoch"], snap["history"], snap["wall_s"]
        self.model.eval()
        kept = None
        if checkpoint_path is not None and self.epoch > 0:
            kept = self.save(last_checkpoint_path(checkpoint_path))
        return TrainingInterrupted(self.epoch, kept)

    def save(self, path: str | Path, final: bool = False) -> Path:
        """Checkpoint the current weights; the final save holds the selected ones and says which epoch."""
        return save_checkpoint(path, self.model, dataset=self.dataset_record(), train_config=self.train_record(),
                               epoch=self.epoch, optimizer_state=self.opt.state_dict(), history=self.history,
                               wall_s=self.wall_s, selection=self.selection if final else {})  # fmt: skip
