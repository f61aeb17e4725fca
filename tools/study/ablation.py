"""auv-ablation: Table 3 of §3.4 measured on this project's data — multi-step training × physics loss.

Trains the four combinations with the same architecture, data, seed and epochs (N = 7 or N = 1; w_phys = 1 or 0),
plus the variant in which the physics constrains the prediction (ν̇ from the predicted τ through eq 8-9), forecasts
every test trajectory with each, and writes a Markdown table of the test MSE and R² (ν, pooled and median) next to
the paper's numbers. "Same budget" is the same number of epochs; an N = 1 epoch costs about a seventh of an N = 7 one.
The table and the rows' checkpoints are moved into --out-dir together when every row is done: a run that fails or
is interrupted leaves the folder as it was.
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

from export.evaluation import evaluate, noise_levels
from export.model import PinnConfig
from export.training import TrainConfig, Trainer, TrainingDataError, trajectories
from runtime.core.cli import OneLineParser, StagedDir, check_output_dir, float_arg, int_arg, run_main
from runtime.core.dataset import load_dataset
from tools.tasks import add_scale_args, run_tasks

log = logging.getLogger(__name__)

# Table 3 of the paper: (multi-step, PINN loss) -> (MSE, R²).
PAPER_TABLE3 = {(True, True): (0.0007, 0.9152), (True, False): (0.0067, -4.9098), (False, True): (0.0035, 0.6153),
                (False, False): (0.0141, -78.4603)}  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Row:
    label: str
    multi_step: bool
    physics: str  # "eq 12-18", "none", "ν̇ from τ (eq 8-9)"
    model: PinnConfig
    train: TrainConfig


def rows(base_model: PinnConfig, base_train: TrainConfig, steps: int, constrained: bool) -> list[Row]:
    out = []
    for multi in (True, False):
        for phys in (True, False):
            tc = dataclasses.replace(base_train, steps=steps if multi else 1, w_phys=1.0 if phys else 0.0)
            out.append(Row(f"N={tc.steps}, {'physics' if phys else 'no physics'}", multi,
                           "eq 12-18 (residual)" if phys else "none", base_model, tc))  # fmt: skip
    if constrained:
        mc = dataclasses.replace(base_model, nu_dot_from_tau=True)
        for multi in (True, False):
            tc = dataclasses.replace(base_train, steps=steps if multi else 1, w_phys=0.0)
            out.append(Row(f"N={tc.steps}, ν̇ from τ", multi, "ν̇ from τ via eq 8-9 (constraining)", mc, tc))
    return out


def train_row(row: Row, ds: Any) -> dict[str, Any]:
    """One row's training and test forecast (a task of `tools.tasks.run_tasks`); its checkpoint's bytes with it,
    written by the caller."""
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="auv-ablation-row-") as tmp:
        path = Path(tmp) / "row.pt"
        res = Trainer(row.model, row.train, ds).run(path, progress=False)
        blob = path.read_bytes()
    s, _ = evaluate(res.model, trajectories(ds, "test", row.model.variant), noise_levels(ds.header))
    return {"row": row, "summary": s.summary(), "wall_s": time.perf_counter() - t0, "checkpoint": blob,
            "loss": res.history[-1]["loss"] if res.history else float("nan")}  # fmt: skip


def run(rows_: list[Row], ds: Any, out_dir: Path | None, workers: int = 1,
        ray_address: str | None = None) -> list[dict[str, Any]]:  # fmt: skip
    """Every row as an independent task; each row's checkpoint goes to out_dir/row<i>.pt."""
    results = run_tasks(train_row, [{"row": r, "ds": ds} for r in rows_], workers=workers, ray_address=ray_address,
                        what="ablation rows")  # fmt: skip
    for i, r in enumerate(results):
        blob = r.pop("checkpoint")
        if out_dir is not None:
            (out_dir / f"row{i}.pt").write_bytes(blob)
        summ = r["summary"]
        log.info("%s: pooled R² %.4f, median %.4f, MSE %.3g, %.0f s", r["row"].label, summ["pooled_mean_nu"],
                 summ["median_traj_mean_nu"], summ["mse_nu"], r["wall_s"])  # fmt: skip
    return results


def table(results: list[dict[str, Any]], epochs: int, w_state: float) -> str:
    lines = [
        f"Same architecture, data, seed and {epochs} epochs per row; w_state = {w_state:g}; test split forecast open "
        "loop over whole trajectories; MSE and R² over u, v, w, p, q, r.",
        "",
        "| multi-step | physics | MSE (ν, pooled) | R² pooled | R² median of trajectories | R² mean of trajectories "
        "| diverged | train time (s) | paper MSE | paper R² |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        row, s = r["row"], r["summary"]
        key = (row.multi_step, row.physics.startswith("eq"))
        paper = PAPER_TABLE3.get(key) if not row.physics.startswith("ν̇") else None
        p_mse, p_r2 = (f"{paper[0]:.4f}", f"{paper[1]:.4f}") if paper else ("—", "—")
        lines.append(f"| {'✓' if row.multi_step else '✗'} (N={row.train.steps}) | {row.physics} | {s['mse_nu']:.5f} | "
                     f"{s['pooled_mean_nu']:.4f} | {s['median_traj_mean_nu']:.4f} | {s['mean_traj_mean_nu']:.4f} | "
                     f"{int(s['diverged'])} | {r['wall_s']:.0f} | {p_mse} | {p_r2} |")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = OneLineParser(prog="auv-ablation", description=__doc__.split("\n")[0])
    parser.add_argument("data", help="simulation-profile dataset (.npz)")
    parser.add_argument("--out-dir", default="out/ablation",
                        help="folder for the table (ablation.md) and the rows' checkpoints (row<i>.pt)")
    parser.add_argument("--epochs", type=int_arg(1, 1_000_000), default=300,
                        help="epochs per row (default 300, as auv-train; also with --paper)")
    parser.add_argument("--steps", type=int_arg(1, 100), default=7, help="N of the multi-step rows, 1..100")
    parser.add_argument("--w-state", type=float_arg(0), default=1.0,
                        help="state-error weight (0: the paper's eq 20 only)")
    parser.add_argument("--paper-inputs", action="store_true", help="the paper's exact network input")
    parser.add_argument("--no-constrained", action="store_true", help="skip the ν̇-from-τ rows")
    parser.add_argument("--paper", action="store_true", help="the paper's schedule (lr 1e-4 constant)")
    parser.add_argument("--seed", type=int_arg(0, 10**9), default=0, help="seed of every row's training")
    add_scale_args(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    torch.set_num_threads(1)
    return run_main(parser.prog, lambda: ablate(args), on_interrupt=lambda: f"{args.out_dir} left as it was")


def ablate(args: argparse.Namespace) -> int:
    """auv-ablation's work once the command line is parsed: the dataset and --out-dir checked before any row."""
    ds = load_dataset(args.data)
    try:
        trajectories(ds, "train", "6dof")
    except TrainingDataError as exc:
        raise TrainingDataError(f"{args.data}: {exc}") from exc
    mc = PinnConfig(dt_s=ds.dt_s, attitude_inputs=not args.paper_inputs,
                    fin_inputs="held" if args.paper_inputs else "held+previous")  # fmt: skip
    base = TrainConfig.paper() if args.paper else TrainConfig()
    tc = dataclasses.replace(base, epochs=args.epochs, w_state=args.w_state, seed=args.seed)
    out = check_output_dir(args.out_dir)
    with StagedDir(out) as staged:
        results = run(rows(mc, tc, args.steps, not args.no_constrained), ds, staged.path, args.workers,
                      args.ray_address)
        text = table(results, args.epochs, args.w_state)
        (staged.path / "ablation.md").write_text(text + "\n")
        staged.commit()
    print(text)
    print(f"wrote {out / 'ablation.md'} (and the rows' checkpoints row<i>.pt)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
