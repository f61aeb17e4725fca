"""auv-bench-train: an epoch of the default training beside its arithmetic floor, in the same run.

For each model (the paper's mlp and the structured fossen one) on the default dataset of a vehicle and variant
(`auv-datagen` defaults, generated in memory, the RK4 sub-steps `auv-train --substeps auto` picks), it times
`--epochs` epochs of `auv-train`'s defaults and, beside them, the floor: the same number of vector-field
evaluations (network, structure and kinematics; forward and backward) as one batched call. It prints the median
epoch, the floor and their ratio: how much of an epoch is arithmetic, and how much is the cost of taking it in
small sequential pieces (Python, dispatch, autograd bookkeeping). The machine is shared: the two figures are
taken side by side, and the ratio is what to compare between runs.

    auv-bench-train [--vehicle micro_auv] [--variant 6dof] [--epochs 3] [--batch-size 128] [--compile on]
"""

from __future__ import annotations

import dataclasses
import logging
import statistics
import sys
import time

import numpy as np
import torch

from export.fossen import FossenField
from export.model import MODELS, PinnConfig
from export.training import TrainConfig, Trainer
from runtime.core.cli import OneLineParser, int_arg, run_main
from runtime.core.vehicle import builtin_vehicles, load_vehicle
from tools.datagen import GeneratorConfig, generate
from tools.train import auto_substeps

log = logging.getLogger(__name__)


def evaluations_per_epoch(trainer: Trainer) -> int:
    """Vector-field evaluations in one epoch: each window's N steps of RK4 (4 per sub-step; the first stage of each
    step is the evaluation whose output the data loss uses)."""
    return len(trainer.windows) * trainer.tc.steps * 4 * trainer.mc.substeps


def floor_seconds(trainer: Trainer, n_eval: int, repeats: int = 3) -> float:
    """Median seconds of one batched forward and backward of the vector field over n_eval states drawn from the
    training set (the same arithmetic as an epoch's evaluations, in one call: the fossen model's command terms
    once for each step's evaluations, as in training)."""
    g = np.random.default_rng(0)
    n_state = trainer.mc.n_state
    x = trainer.x.reshape(-1, n_state)
    pick = torch.as_tensor(g.integers(0, x.shape[0], n_eval))
    p0 = 3 if trainer.mc.variant == "6dof" else 0  # training integrates the state without its positions
    xs = x[pick, p0:].clone().requires_grad_(True)
    # one command for each step's 4 x substeps evaluations (n_eval counts whole steps): the fossen model's command
    # terms (`Pinn.held`) are computed once a step in training, and so here
    per_step = 4 * trainer.mc.substeps
    cmd = pick[::per_step].repeat_interleave(per_step)
    a = trainer.a.reshape(-1, 3)[cmd]
    ap = trainer.a_prev.reshape(-1, 3)[cmd]
    model = trainer.model
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        terms = model.held(a[::per_step], ap[::per_step])
        held = None if terms is None else FossenField.repeat_terms(terms, per_step)  # type: ignore[arg-type]
        force = trainer.tc.w_phys > 0 and trainer.mc.model == "mlp"  # as `Trainer.window_loss` asks
        rate, out = model.rate_and_output(xs, a, ap, held=held, positions=False, force=force)  # type: ignore[arg-type]
        (rate.square().sum() + out.square().sum()).backward()
        times.append(time.perf_counter() - t0)
        model.zero_grad(set_to_none=True)
    return statistics.median(times)


def bench(model: str, variant: str, vehicle: str, epochs: int, batch_size: int | None,
          compile_mode: str = "on") -> dict[str, float]:  # fmt: skip
    """One row: median epoch seconds, floor seconds, their ratio, evaluations per epoch, and the warm-up epoch's
    seconds (with compile "on", torch.compile's first compilation is in it)."""
    profile = "simulation" if variant == "6dof" else "field"
    ds = generate(GeneratorConfig(profile=profile), load_vehicle(vehicle))
    substeps, _ = auto_substeps(ds)
    mc = PinnConfig(variant=variant, model=model, substeps=substeps, dt_s=ds.dt_s)
    tc = TrainConfig(compile=compile_mode) if batch_size is None else TrainConfig(batch_size=batch_size,
                                                                                    compile=compile_mode)
    trainer = Trainer(mc, dataclasses.replace(tc, epochs=epochs + 1), ds)
    t0 = time.perf_counter()
    trainer._epoch(t0)  # warm-up: allocator, first-call paths, the compilation
    first = time.perf_counter() - t0
    times = []
    for _ in range(epochs):
        t0 = time.perf_counter()
        trainer._epoch(t0)
        times.append(time.perf_counter() - t0)
    n_eval = evaluations_per_epoch(trainer)
    floor = floor_seconds(trainer, n_eval)
    epoch = statistics.median(times)
    return {"epoch_s": epoch, "floor_s": floor, "ratio": epoch / floor, "evaluations": float(n_eval), "first_s": first,
            "substeps": float(substeps), "batches": float(-(-len(trainer.windows) // tc.batch_size))}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = OneLineParser(prog="auv-bench-train", description=__doc__.split("\n")[0])
    parser.add_argument("--vehicle", default="micro_auv",
                        help=f"vehicle file or built-in name ({', '.join(builtin_vehicles())}) (default: micro_auv)")
    parser.add_argument("--variant", choices=("6dof", "attitude"), default="6dof", help="model variant (default: 6dof)")
    parser.add_argument("--structures", nargs="+", choices=MODELS, default=list(MODELS),
                        help=f"models to time (default: {' '.join(MODELS)})")
    parser.add_argument("--epochs", type=int_arg(1, 100), default=3, help="epochs timed per model (default: 3)")
    parser.add_argument("--batch-size", type=int_arg(1, 65536),
                        help=f"windows per Adam step (default: auv-train's, {TrainConfig().batch_size})")
    parser.add_argument("--compile", choices=("on", "off"), default="on",
                        help="the vector field through torch.compile, as auv-train's 100-epoch default has it "
                             "(default: on)")
    parser.add_argument("--torch-threads", type=int_arg(1, 1024), default=1, help="torch intra-op threads (default: 1)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(message)s")

    def body() -> int:
        torch.set_num_threads(args.torch_threads)
        print(f"auv-bench-train: {args.vehicle} {args.variant}, auv-train defaults, compile {args.compile}, median of "
              f"{args.epochs} epochs, {torch.get_num_threads()} thread(s)")  # fmt: skip
        print("| model | batches | sub-steps | evaluations / epoch | first epoch (s) | epoch (s) | floor (s) | "
              "epoch / floor |")  # fmt: skip
        print("|---|---|---|---|---|---|---|---|")
        for model in args.structures:
            r = bench(model, args.variant, args.vehicle, args.epochs, args.batch_size, args.compile)
            print(f"| {model} | {r['batches']:.0f} | {r['substeps']:.0f} | {r['evaluations']:,.0f} | "
                  f"{r['first_s']:.1f} | {r['epoch_s']:.2f} | {r['floor_s']:.2f} | {r['ratio']:.1f}x |",
                  flush=True)  # fmt: skip
        return 0

    return run_main(parser.prog, body)


if __name__ == "__main__":
    sys.exit(main())
