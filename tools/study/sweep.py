"""auv-sweep: convergence sweeps of §3.2 (Figs 6-7) — network width, depth and the number N of multi-step iterations.

For each setting a model is trained on the train split and scored on the test split; the train error (the last
epoch's loss) and the test error (MSE of the open-loop forecast over u … r) are written as a Markdown table and
a PNG like Figs 6-7. As in §3.2: width swept at depth 2, depth at width 100, N at 8 x 64. The default budget is
short (a CPU-friendly fraction: the curves show the trend, not the converged values); `--full` gives the paper's
2000 epochs. The table and the plot are moved into --out-dir together when both are written.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import time
from pathlib import Path
from typing import Any

import torch

from export.evaluation import evaluate, noise_levels
from export.model import PinnConfig
from export.training import TrainConfig, Trainer, TrainingDataError, trajectories
from runtime.core.cli import OneLineParser, StagedDir, check_output_dir, int_arg, run_main
from runtime.core.dataset import load_dataset
from tools.tasks import add_scale_args, run_tasks

log = logging.getLogger(__name__)

SWEEPS = {"width": [10, 32, 64, 128, 256], "depth": [2, 4, 8, 12], "steps": [1, 3, 5, 7, 9, 11]}
PAPER_EPOCHS = 2000


def settings(which: str, value: int, base: PinnConfig, tc: TrainConfig) -> tuple[PinnConfig, TrainConfig]:
    if which == "width":
        return dataclasses.replace(base, hidden_layers=2, width=value), tc
    if which == "depth":
        return dataclasses.replace(base, hidden_layers=value, width=100), tc
    return dataclasses.replace(base, hidden_layers=8, width=64), dataclasses.replace(tc, steps=value)


def sweep_point(mc: PinnConfig, tc: TrainConfig, ds: Any) -> dict[str, Any]:
    """One setting's training and test forecast (a task of `tools.tasks.run_tasks`)."""
    t0 = time.perf_counter()
    res = Trainer(mc, tc, ds).run(progress=False)
    s, _ = evaluate(res.model, trajectories(ds, "test", mc.variant), noise_levels(ds.header))
    summ = s.summary()
    return {"train_loss": res.history[-1]["loss"], "test_mse": summ["mse_nu"], "test_r2": summ["pooled_mean_nu"],
            "test_r2_median": summ["median_traj_mean_nu"], "wall_s": time.perf_counter() - t0}  # fmt: skip


def sweep(which: list[str], ds: Any, base: PinnConfig, tc: TrainConfig, workers: int = 1,
          ray_address: str | None = None) -> dict[str, list[dict[str, Any]]]:  # fmt: skip
    """Every setting of the sweeps named, as independent tasks; {sweep: [row per value]}."""
    points = [(w, v) for w in which for v in SWEEPS[w]]
    calls = []
    for w, v in points:
        mc, t = settings(w, v, base, tc)
        calls.append({"mc": mc, "tc": t, "ds": ds})
    rows = run_tasks(sweep_point, calls, workers=workers, ray_address=ray_address, what="settings")
    out: dict[str, list[dict[str, Any]]] = {w: [] for w in which}
    for (w, v), r in zip(points, rows, strict=True):
        out[w].append({"value": v, **r})
        log.info("%s=%d: train loss %.4g, test MSE %.4g, R² pooled %.3f (%.0f s)", w, v, r["train_loss"],
                 r["test_mse"], r["test_r2"], r["wall_s"])  # fmt: skip
    return out


def plot(results: dict[str, list[dict[str, Any]]], path: Path, epochs: int) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(results), figsize=(4.5 * len(results), 3.6), squeeze=False)
    xlabel = {"width": "width (depth 2)", "depth": "hidden layers (width 100)", "steps": "N (8 x 64)"}
    for ax, (which, rs) in zip(axes[0], results.items(), strict=True):
        x = [r["value"] for r in rs]
        ax.semilogy(x, [r["train_loss"] for r in rs], "o-", label="train loss (last epoch)")
        ax.semilogy(x, [r["test_mse"] for r in rs], "s--", label="test forecast MSE (ν)")
        ax.set_xlabel(xlabel[which])
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"Convergence sweeps (§3.2, Figs 6-7), {epochs} epochs each")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    parser = OneLineParser(prog="auv-sweep", description=__doc__.split("\n")[0])
    parser.add_argument("data", help="simulation-profile dataset (.npz)")
    parser.add_argument("--which", nargs="+", choices=sorted(SWEEPS), default=["width", "depth", "steps"],
                        help="the sweeps to run: " + "; ".join(f"{k} {v}" for k, v in SWEEPS.items()))
    parser.add_argument("--epochs", type=int_arg(1, 1_000_000), default=20,
                        help="epochs per setting (default 20: short, trends only)")
    parser.add_argument("--full", action="store_true",
                        help=f"the paper's budget: {PAPER_EPOCHS} epochs per setting (replaces --epochs)")
    parser.add_argument("--out-dir", default="out/sweep", help="folder for the table (sweep.md) and plot (sweep.png)")
    parser.add_argument("--seed", type=int_arg(0, 10**9), default=0, help="seed of every setting's training")
    add_scale_args(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    torch.set_num_threads(1)
    return run_main(parser.prog, lambda: run(args), on_interrupt=lambda: f"{args.out_dir} left as it was")


def run(args: argparse.Namespace) -> int:
    """auv-sweep's work once the command line is parsed: the dataset and --out-dir checked before any training."""
    epochs = PAPER_EPOCHS if args.full else args.epochs
    ds = load_dataset(args.data)
    try:
        trajectories(ds, "train", "6dof")
    except TrainingDataError as exc:
        raise TrainingDataError(f"{args.data}: {exc}") from exc
    base = PinnConfig(dt_s=ds.dt_s)
    tc = TrainConfig(epochs=epochs, seed=args.seed)
    out = check_output_dir(args.out_dir)
    results = sweep(args.which, ds, base, tc, args.workers, args.ray_address)
    lines = [f"{epochs} epochs per setting{' (SHORT budget: trends only)' if not args.full else ''}", "",
             "| sweep | value | train loss | test MSE (ν) | test R² pooled | test R² median | time (s) |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    for which, rs in results.items():
        for r in rs:
            lines.append(f"| {which} | {r['value']} | {r['train_loss']:.4g} | {r['test_mse']:.4g} | "
                         f"{r['test_r2']:.3f} | {r['test_r2_median']:.3f} | {r['wall_s']:.0f} |")  # fmt: skip
    text = "\n".join(lines)
    with StagedDir(out) as staged:
        (staged.path / "sweep.md").write_text(text + "\n")
        plot(results, staged.path / "sweep.png", epochs)
        staged.commit()
    print(text)
    print(f"wrote {out / 'sweep.md'} and {out / 'sweep.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
