"""auv-train: train a PINN (§2.2, Algorithm 1) on a dataset's train split and save a checkpoint.

The model (`--structure`): by default the structured one (fossen: Fossen's equations of motion with the rigid body
and restoring forces from the vehicle file, learned passive hydrodynamics; it cannot run away), or the paper's
network (mlp), which `--paper`, `--paper-inputs`, `--no-attitude-inputs` and `--nu-dot-from-tau` select when
`--structure` is not given (they are the paper's model's options).
Default schedule: this project's fast one (Adam, cosine decay from lr 3e-3 to 1e-5, batch 128, N = 7; 100 epochs
for fossen, 300 for mlp); `--paper` gives §3.3's settings (constant lr 1e-4, batch 128, 10,000 epochs). While
training, every
`--monitor-every` epochs the model forecasts the validation split, if the dataset has one, and the test split.
The weights of the monitored epoch with the best validation forecast are the ones saved (`--select last` keeps the
last epoch's); the test forecast is monitoring only, nothing is selected on it: it gives the wall time at which
the R² targets were first met, printed along with the total.

Before training, `--substeps auto` (the default) picks the RK4 sub-steps per dataset step from the plant's fastest
decaying modes: linearised from the vehicle file's coefficients (`tools.eigen`) along the dataset where the
vehicle has [hydrodynamics], else from a linear least-squares fit of ν̇ on (ν, sin φ, sin θ, action) over the train
split. It takes the fewest sub-steps m with every decaying mode inside RK4's stability region and its decay over
one dt within SUBSTEP_TOLERANCE of the exact one, |R(hλ)^m − e^{λ dt}| <= 0.1 (h = dt / m). The choice is
printed and stored in the checkpoint (model_config.substeps, and how it was made in train_config.notes).

The checkpoint --out M is written once, when training ends; until then the last epoch goes to M.last.pt every
50 epochs, and Ctrl-C keeps the last completed epoch there (to --resume from). A run that fails or is interrupted
leaves an earlier M as it was.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from export.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from export.evaluation import evaluate, noise_levels
from export.model import ACTIVATIONS, MODELS, Pinn, PinnConfig, PinnEnsemble
from export.training import (
    COMPILE_MIN_STEPS,
    COMPILE_MODES,
    EPOCHS,
    TrainConfig,
    TrainConfigError,
    Trainer,
    TrainingDataError,
    TrainingInterrupted,
    TrainResult,
    dataset_record,
    last_checkpoint_path,
    trajectories,
)
from runtime.core.cli import OneLineParser, atomic_output, check_output_file, float_arg, int_arg, run_main
from runtime.core.dataset import Dataset, load_dataset
from runtime.core.vehicle import check_pair
from tools.eigen import SUBSTEP_TOLERANCE, auto_substeps, choose_substeps, plant_modes  # noqa: F401 (re-exported)
from tools.sim.params import HydroParams
from tools.tasks import add_scale_args, run_tasks

log = logging.getLogger(__name__)

# the demo's budget (--short), per model and variant. The fossen 6dof model at 40 epochs met the targets or missed the
# per-trajectory median (0.896) as its spike guard happened to roll back once or twice; at 60 it meets them (130 s
# compiled). Its attitude model's is its full 100 (60 s compiled; at 60 its zigzag's pitch hold was twice the MLP's).
SHORT_EPOCHS = {"fossen": {"6dof": 60, "attitude": 100}, "mlp": {"6dof": 60, "attitude": 150}}
# the options only the paper's network has: given without --structure, they select it
MLP_OPTIONS = ("paper", "paper_inputs", "no_attitude_inputs", "nu_dot_from_tau")


def structure_of(args: argparse.Namespace) -> str:
    """The model the command line asks for: --structure, else mlp where an option of the paper's network is given
    (MLP_OPTIONS), else fossen."""
    if args.structure is not None:
        return str(args.structure)
    return "mlp" if any(getattr(args, name, False) for name in MLP_OPTIONS) else "fossen"


def substeps_arg(text: str) -> str | int:
    """argparse `type=` for --substeps: "auto" or an integer in 1..100."""
    return "auto" if text == "auto" else int_arg(1, 100)(text)


substeps_arg.__name__ = "'auto' or integer"


def add_model_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("model (PinnConfig)")
    g.add_argument("--variant", choices=("6dof", "attitude"), default="6dof",
                   help="6dof: [η, ν] from a simulation-profile dataset; attitude: [φ, θ, ψ, p, q, r] (no DVL)")
    g.add_argument("--structure", choices=MODELS,
                   help="fossen: Fossen's equations of motion with the rigid body and restoring forces from the "
                        "vehicle file, added mass, damping and control forces learned and passive (cannot run "
                        "away); mlp: the paper's network (ν̇ and τ as outputs) (default: fossen, or mlp with "
                        "--paper, --paper-inputs, --no-attitude-inputs or --nu-dot-from-tau)")
    g.add_argument("--prior", choices=("vehicle", "none"), default="vehicle",
                   help="fossen: start the added mass and damping at the vehicle file's [hydrodynamics] (where it "
                        "has them) or from the data's scales only")
    g.add_argument("--hidden-layers", type=int_arg(1, 32), default=8, help="hidden layers of the MLP, 1..32")
    g.add_argument("--width", type=int_arg(1, 4096), default=64, help="units per hidden layer, 1..4096")
    g.add_argument("--activation", choices=sorted(ACTIVATIONS), default="tanh", help="hidden-layer activation")
    g.add_argument("--paper-inputs", action="store_true",
                   help="the paper's exact input: no sin/cos(φ, θ), held command only")  # fmt: skip
    g.add_argument("--no-attitude-inputs", action="store_true", help="leave sin/cos of φ, θ out of the input")
    g.add_argument("--fin-inputs", choices=("held", "held+previous"), default="held+previous",
                   help="fin commands in the input: the one held over the step, or also the previous one")
    g.add_argument("--nu-dot-from-tau", action="store_true",
                   help="physics constrains the prediction: ν̇ from the predicted τ through eq (8)-(9)")  # fmt: skip
    g.add_argument("--substeps", type=substeps_arg, default="auto",
                   help="RK4 sub-steps per dataset step, 1..100, or auto: from the plant's fastest modes (see above)")


def add_train_args(p: argparse.ArgumentParser) -> None:
    d, paper = TrainConfig(), TrainConfig.paper()
    g = p.add_argument_group("training (TrainConfig)")
    g.add_argument("--paper", action="store_true",
                   help=f"§3.3: constant lr {paper.lr:g}, batch {paper.batch_size}, {paper.epochs:,} epochs")
    short = ", ".join(f"{m} {e['6dof']} (6dof) or {e['attitude']} (attitude)" for m, e in SHORT_EPOCHS.items())
    default = ", ".join(f"{m} {e}" for m, e in EPOCHS.items())
    g.add_argument("--short", action="store_true",
                   help=f"demo budget: {short} epochs; the model is not converged (--epochs overrides it)")
    g.add_argument("--epochs", type=int_arg(1, 1_000_000),
                   help=f"epochs to train to (default {default}; {paper.epochs} with --paper; see --short)")
    g.add_argument("--steps", type=int_arg(1, 100),
                   help=f"N of Algorithm 1, 1..100 (default {d.steps}; 1 = one-step training)")
    g.add_argument("--batch-size", type=int_arg(1, 65536), help=f"windows per Adam step (default {d.batch_size})")
    g.add_argument("--lr", type=float_arg(0, 1, lo_open=True),
                   help=f"learning rate, (0, 1] (default {d.lr:g}, decaying to {d.lr_min:g}; {paper.lr:g} with "
                        "--paper)")  # fmt: skip
    g.add_argument("--schedule", choices=("constant", "cosine"),
                   help=f"learning-rate schedule (default {d.schedule}; {paper.schedule} with --paper)")
    g.add_argument("--w-data", type=float_arg(0), help=f"weight of the derivative-label loss, eq 19 (default "
                   f"{d.w_data:g})")  # fmt: skip
    g.add_argument("--w-phys", type=float_arg(0), help=f"weight of the physics loss, eq 12-18 (default {d.w_phys:g})")
    g.add_argument("--w-state", type=float_arg(0),
                   help=f"weight of the rolled-out state error (default {d.w_state:g}; 0: the paper's eq 20)")
    g.add_argument("--patience", type=int_arg(0, 10**6),
                   help=f"stop when the validation forecast has not improved over this many monitored epochs "
                        f"(--monitor-every apart; default {d.patience}; 0: train to --epochs)")
    g.add_argument("--time-budget", type=float_arg(0), default=0.0,
                   help="stop after this many seconds of training (default 0: no limit)")
    g.add_argument("--seed", type=int_arg(0, 10**9), default=0,
                   help="seed of the initial weights and the batch order (ensemble members: seed, seed+1, …)")
    g.add_argument("--torch-threads", type=int_arg(1, 1024), default=1,
                   help="torch intra-op threads (1 is the fastest for batch 128 here)")
    g.add_argument("--compile", choices=COMPILE_MODES, default=d.compile,
                   help=f"the training's vector field through torch.compile: on, off, or auto: runs of at least "
                        f"{COMPILE_MIN_STEPS} Adam steps (≈ 30 s of compiling, then ≈ 2x faster steps; default "
                        f"{d.compile})")  # fmt: skip


def model_config(args: argparse.Namespace, dt_s: float, substeps: int | None = None) -> PinnConfig:
    """The model settings of the command line; `substeps` replaces --substeps (needed where it is "auto")."""
    paper = args.paper_inputs
    return PinnConfig(variant=args.variant, model=structure_of(args), hidden_layers=args.hidden_layers,
                      width=args.width, activation=args.activation,
                      attitude_inputs=not (paper or args.no_attitude_inputs),
                      fin_inputs="held" if paper else args.fin_inputs, nu_dot_from_tau=args.nu_dot_from_tau,
                      substeps=args.substeps if substeps is None else substeps, dt_s=dt_s)  # fmt: skip


def train_config(args: argparse.Namespace) -> TrainConfig:
    model = structure_of(args)
    base = TrainConfig.paper() if args.paper else TrainConfig.for_model(model)
    if args.short:
        base = dataclasses.replace(base, epochs=SHORT_EPOCHS[model][args.variant])
    over: dict[str, Any] = {}
    for name in ("epochs", "steps", "batch_size", "lr", "schedule", "w_data", "w_phys", "w_state", "patience",
                 "compile"):
        v = getattr(args, name)
        if v is not None:
            over[name] = v
    return dataclasses.replace(base, seed=args.seed, time_budget_s=args.time_budget, **over)


def load_pair(data: str, test_data: str | None, variant: str) -> tuple[Dataset, Dataset]:
    ds = load_dataset(data)
    test_ds = load_dataset(test_data) if test_data else ds
    if test_data:
        check_pair(ds.vehicle, f"trained on {data}", test_ds.vehicle, f"--test-data {test_data}")
    for path, d, split in ((data, ds, "train"), (test_data or data, test_ds, "test")):
        try:
            trajectories(d, split, variant)
        except TrainingDataError as exc:
            raise TrainingDataError(f"{path}: {exc}") from exc
    return ds, test_ds


def hydro_prior(ds: Dataset) -> dict[str, Any] | None:
    """The fossen model's prior from the dataset's vehicle file: its [hydrodynamics] added mass and diagonal
    damping in SI units (`tools.sim.params`), or None where the file has none."""
    if not ds.vehicle.hydrodynamics:
        return None
    hp = HydroParams.from_vehicle(ds.vehicle)
    return {"added_mass": list(hp.added_mass), "linear_damping": list(hp.linear_damping),
            "quadratic_damping": list(hp.quadratic_damping)}  # fmt: skip


def fit(mc: PinnConfig, tc: TrainConfig, ds: Dataset, test_ds: Dataset, *, out: Path | None,
        resume: Checkpoint | None = None, monitor_every: int = 25, progress: bool = True,
        select: str = "val", notes: dict[str, Any] | None = None, prior: str = "vehicle") -> TrainResult:  # fmt: skip
    """Train with a monitor: the validation forecast selects the weights kept (select="val", when ds has a val
    split or the Trainer carves one), the test forecast records the time to reach the variant's targets.
    prior: "vehicle" starts a fossen model at the vehicle file's hydrodynamics (`hydro_prior`), "none" does not."""
    test = trajectories(test_ds, "test", mc.variant)
    noise = noise_levels(test_ds.header)
    if select == "last":
        tc = dataclasses.replace(tc, val_fraction=0.0)
    trainer = Trainer(mc, tc, ds, resume=resume, notes=notes,
                      prior=hydro_prior(ds) if prior == "vehicle" and mc.model == "fossen" else None)
    ds = trainer.dataset
    val = trajectories(ds, "val", mc.variant) if select == "val" and ds.header["split"].get("val") else None

    def monitor(model: Pinn, epoch: int) -> tuple[dict[str, float], bool, float | None]:
        s, _ = evaluate(model, test, noise)
        metrics = {f"test_{k}": v for k, v in s.summary().items()}
        score = None
        if val is not None:
            v, _ = evaluate(model, val, noise_levels(ds.header))
            metrics.update({f"val_{k}": x for k, x in v.summary().items()})
            score = v.selection_score()
        return metrics, all(s.targets_met().values()), score

    return trainer.run(out, monitor=monitor, monitor_every=monitor_every, progress=progress)


def ensemble_member(mc: PinnConfig, tc: TrainConfig, ds: Dataset, test_ds: Dataset, monitor_every: int,
                    select: str, notes: dict[str, Any], prior: str = "vehicle") -> dict[str, Any]:  # fmt: skip
    """One ensemble member, trained and selected as a single model (a task of `tools.tasks.run_tasks`): its
    model, its checkpoint's bytes (written by the caller, so that a task on another machine writes nothing there),
    and what the summary line says."""
    with tempfile.TemporaryDirectory(prefix="auv-train-member-") as tmp:
        path = Path(tmp) / "member.pt"
        res = fit(mc, tc, ds, test_ds, out=path, monitor_every=monitor_every, progress=False, select=select,
                  notes=notes, prior=prior)  # fmt: skip
        blob = path.read_bytes()
    return {"model": res.model, "checkpoint": blob, "epochs_done": res.epochs_done, "wall_s": res.wall_s,
            "epoch_kept": res.selection.get("epoch", res.epochs_done)}  # fmt: skip


def train_ensemble(args: argparse.Namespace, mc: PinnConfig, tc: TrainConfig, ds: Dataset, test_ds: Dataset,
                   t0: float, notes: dict[str, Any]) -> int:  # fmt: skip
    """`--ensemble N`: N members with seeds seed … seed+N−1, each trained and selected as a single model
    (checkpoints M.member<i>.pt), as independent tasks (`tools.tasks`: Ray when installed, else one after
    another), then one PinnEnsemble checkpoint at M whose output is their mean."""
    out = Path(args.out)
    calls = [{"mc": mc, "tc": dataclasses.replace(tc, seed=tc.seed + i), "ds": ds, "test_ds": test_ds,
              "monitor_every": args.monitor_every, "select": args.select, "notes": notes, "prior": args.prior}
             for i in range(args.ensemble)]  # fmt: skip
    results = run_tasks(ensemble_member, calls, workers=args.workers, ray_address=args.ray_address,
                        torch_threads=args.torch_threads, what="ensemble members")  # fmt: skip
    members, history, wall_s = [], [], 0.0
    for i, (call, r) in enumerate(zip(calls, results, strict=True)):
        path = out.with_name(f"{out.stem}.member{i}{out.suffix}")
        with atomic_output(path) as tmp:
            tmp.write_bytes(r["checkpoint"])
        members.append(r["model"])
        wall_s += r["wall_s"]
        seed = call["tc"].seed
        history.append({"member": float(i), "seed": float(seed), "epoch_kept": float(r["epoch_kept"]),
                        "wall_s": r["wall_s"]})  # fmt: skip
        print(f"member {i} (seed {seed}): {r['epochs_done']} epochs in {r['wall_s']:.1f} s, kept epoch "
              f"{r['epoch_kept']} -> {path}")  # fmt: skip
    ensemble = PinnEnsemble(members).eval()
    save_checkpoint(out, ensemble, dataset=dataset_record(ds), train_config={**tc.as_dict(), "notes": notes},
                    epoch=tc.epochs,
                    history=history, wall_s=wall_s)  # fmt: skip
    s, _ = evaluate(ensemble, trajectories(test_ds, "test", mc.variant), noise_levels(test_ds.header))
    print(f"wrote {out}: an ensemble of {args.ensemble} {mc.variant} members, training wall time {wall_s:.1f} s "
          f"summed over members (this call {time.perf_counter() - t0:.1f} s)")  # fmt: skip
    print(f"test forecast of the ensemble: { {k: round(v, 4) for k, v in s.summary().items()} }")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = OneLineParser(prog="auv-train", description=__doc__.split("\n")[0],
                           epilog="Example: auv-train out/data/simulation.npz --out out/models/6dof.pt")
    parser.add_argument("data", help="training dataset (.npz, runtime.core.dataset format)")
    parser.add_argument("--test-data", help="dataset whose test split monitors training (default: the same file)")
    parser.add_argument("--out", required=True,
                        help="checkpoint to write (M; M.last.pt beside it holds the last epoch, to resume from)")
    parser.add_argument("--resume", help="checkpoint to continue from (same dataset and variant; its model, and that "
                             "model's default epochs, unless given)")
    parser.add_argument("--monitor-every", type=int_arg(1), default=25,
                        help="epochs between validation and test forecasts")  # fmt: skip
    parser.add_argument("--select", choices=("val", "last"), default="val",
                        help="weights to keep: the best validation forecast (when the dataset has a val split) or "
                             "the last epoch's")  # fmt: skip
    parser.add_argument("--no-progress", action="store_true",
                        help="no progress bar: one line per monitored epoch (--monitor-every) instead")
    parser.add_argument("--ensemble", type=int_arg(1, 16), default=1,
                        help="train N members, 1..16 (seeds seed, seed+1, …); save their mean as one model")
    add_model_args(parser)
    add_train_args(parser)
    add_scale_args(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    interrupted: list[TrainingInterrupted] = []

    def body() -> int:
        try:
            return train(args)
        except TrainingInterrupted as exc:
            interrupted.append(exc)
            raise

    def on_interrupt() -> str | None:
        if not interrupted:
            return None
        exc = interrupted[0]
        if exc.checkpoint is None:
            return "no epoch had completed: nothing kept"
        tail = "" if args.ensemble > 1 else f" (--resume {exc.checkpoint})"
        kept = f"{args.out} is unchanged" if Path(args.out).exists() else f"{args.out} was not written"
        return f"the last completed epoch ({exc.epoch}) is kept in {exc.checkpoint}{tail}; {kept}"

    return run_main(parser.prog, body, on_interrupt=on_interrupt)


def train(args: argparse.Namespace) -> int:
    """auv-train's work once the command line is parsed: every input checked before the first epoch."""
    if args.ensemble > 1 and args.resume:
        raise TrainConfigError("--resume continues one network; it cannot be combined with --ensemble")
    out = check_output_file(args.out, inputs=(args.data, args.test_data))
    resume = load_checkpoint(args.resume, variant=args.variant) if args.resume else None
    if resume is not None:  # a run continues with its own model (and so its own default budget)
        held = resume.model.config.model
        if args.structure not in (None, held):
            raise TrainConfigError(f"--structure {args.structure}: --resume {args.resume} holds a {held} model")
        args.structure = held
    torch.set_num_threads(args.torch_threads)
    ds, test_ds = load_pair(args.data, args.test_data, args.variant)
    notes: dict[str, Any] = dict(resume.train_config.get("notes", {})) if resume is not None else {}
    substeps = None
    if args.substeps == "auto" and resume is not None:
        substeps = resume.model.config.substeps
    elif args.substeps == "auto":
        substeps, notes = auto_substeps(ds)
        lam = complex(*notes["fastest_decaying_mode"])
        print(f"auv-train: RK4 sub-steps auto -> {substeps} (fastest decaying mode λ = {lam.real:.3g}{lam.imag:+.3g}i "
              f"1/s, |hλ| = {notes['max_abs_h_lambda']:.2f} at h = {ds.dt_s / substeps:g} s; from "
              f"{notes['modes_from']})")  # fmt: skip
    mc, tc = model_config(args, ds.dt_s, substeps), train_config(args)
    if resume is not None and resume.epoch >= tc.epochs:
        raise TrainConfigError(f"--resume {args.resume}: already trained {resume.epoch} epochs, --epochs is "
                               f"{tc.epochs}: nothing to train")  # fmt: skip
    kind = "the paper's network" if mc.model == "mlp" else "Fossen's structure, passive"
    print(f"auv-train: model {mc.model} ({kind}), variant {mc.variant}, {tc.epochs} epochs")
    if args.short and tc.epochs < EPOCHS[mc.model]:
        print(f"auv-train: SHORT budget ({tc.epochs} epochs) for the demo; the model is not converged")
    t0 = time.perf_counter()
    if args.ensemble > 1:
        return train_ensemble(args, mc, tc, ds, test_ds, t0, notes)
    res = fit(mc, tc, ds, test_ds, out=out, resume=resume, monitor_every=args.monitor_every,
              progress=not args.no_progress, select=args.select, notes=notes, prior=args.prior)  # fmt: skip
    wall = time.perf_counter() - t0
    last = res.history[-1] if res.history else {}
    print(f"wrote {args.out}: {mc.variant}, {res.epochs_done} epochs, loss {last.get('loss', float('nan')):.4g} "
          f"(data {last.get('data', float('nan')):.4g}, phys {last.get('phys', float('nan')):.3g}, "
          f"state {last.get('state', float('nan')):.4g})")  # fmt: skip
    if res.stopped:
        print(f"stopped after epoch {res.epochs_done}: {res.stopped}")
    done = res.history[len(resume.history) if resume else 0:]
    in_epochs = sum(h.get("epoch_s", 0.0) for h in done)
    print(f"training wall time {res.wall_s:.1f} s (this call {wall:.1f} s, {torch.get_num_threads()} thread(s)), "
          f"{res.wall_s / max(res.epochs_done - (resume.epoch if resume else 0), 1):.2f} s an epoch: "
          f"{in_epochs:.1f} s in {len(done)} epochs of Adam steps ({in_epochs / max(len(done), 1):.2f} s each), "
          f"{res.wall_s - (resume.wall_s if resume else 0.0) - in_epochs:.1f} s in the monitor's forecasts and "
          f"checkpoints")  # fmt: skip
    if res.time_to_target_s is not None:
        print(f"time to reach the {mc.variant} R² targets: {res.time_to_target_s:.1f} s (epoch {res.epoch_to_target})")
    else:
        print(f"{mc.variant} R² targets not reached at any monitored epoch")
    if res.selection:
        sel = res.selection
        kept = next((h for h in res.history if h.get("epoch") == sel["epoch"]), {})
        print(f"kept the weights of epoch {sel['epoch']} (of {res.epochs_done}): best validation score "
              f"{sel['score']:.4f} at {sel['wall_s']:.1f} s")  # fmt: skip
        if sel["epoch"] != res.epochs_done:
            print(f"the last epoch's weights and optimizer state, to --resume from: "
                  f"{last_checkpoint_path(args.out)}")  # fmt: skip
    else:
        kept = last
        print(f"kept the weights of the last epoch ({res.epochs_done})")
    shown = {k[5:]: round(v, 4) for k, v in kept.items() if k.startswith("test_")}
    if shown:
        print(f"test forecast of the kept weights: {shown}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
