"""auv-eval: long-term forecasts of a trained PINN over every test trajectory, scored and plotted (§3.3, §4.2).

Prints the R² table per DOF (mean and median over trajectories, pooled over the test set), each DOF's variance
and MSE, flags DOFs whose variance is below the sensor noise, the headline numbers against the targets, and writes
PNG plots like the paper's Fig 8 (observed vs predicted, per DOF) and Fig 9 (distribution of R² over the test set).
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from export.checkpoint import CheckpointError, load_checkpoint
from export.evaluation import TARGETS, ForecastScores, evaluate, noise_levels
from export.model import Pinn
from export.training import TrainingDataError, Trajectories, trajectories
from runtime.cli import OneLineParser
from runtime.dataset import DatasetError, load_dataset

log = logging.getLogger(__name__)

PLOT_UNITS = {"x_n": "m", "y_e": "m", "z_d": "m", "phi": "rad", "theta": "rad", "psi": "rad", "u": "m/s",
              "v": "m/s", "w": "m/s", "p": "rad/s", "q": "rad/s", "r": "rad/s"}  # fmt: skip


def _pyplot():  # type: ignore[no-untyped-def]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_forecasts(scores: ForecastScores, truth: np.ndarray, pred: np.ndarray, dt_s: float, out_dir: Path,
                   title: str) -> list[Path]:  # fmt: skip
    """Fig 8: the test trajectories one after another (as the paper's 1000 s strip), observed vs predicted."""
    plt = _pyplot()
    from export.evaluation import unwrap_angles

    angle_index = tuple(i for i, n in enumerate(scores.names) if n in ("phi", "theta", "psi"))
    y, yhat = unwrap_angles(truth, angle_index), unwrap_angles(pred, angle_index)
    for i in angle_index:
        yhat[..., i] -= np.round((yhat[:, :1, i] - y[:, :1, i]) / (2 * np.pi)) * 2 * np.pi
    n_traj, t_len, n = y.shape
    t = np.arange(n_traj * t_len) * dt_s
    paths = []
    groups = [("velocities", [k for k in range(n) if scores.names[k] in ("u", "v", "w", "p", "q", "r")]),
              ("angles_positions", [k for k in range(n) if scores.names[k] not in ("u", "v", "w", "p", "q", "r")])]
    for tag, idx in groups:
        fig, axes = plt.subplots(len(idx), 1, figsize=(13, 1.9 * len(idx)), sharex=True, squeeze=False)
        for ax, k in zip(axes[:, 0], idx, strict=True):
            ax.plot(t, y[..., k].reshape(-1), color="tab:blue", lw=1.0, label="observed")
            ax.plot(t, yhat[..., k].reshape(-1), color="tab:red", lw=1.0, ls="--", label="predicted")
            for j in range(1, n_traj):
                ax.axvline(j * t_len * dt_s, color="0.8", lw=0.6)
            name = scores.names[k]
            ax.set_ylabel(f"{name} ({PLOT_UNITS[name]})")
            ax.set_title(f"{name}: R² pooled {scores.r2_pooled[k]:.3f}, median {scores.r2_median[k]:.3f}",
                         fontsize=8, loc="left")  # fmt: skip
        axes[0, 0].legend(loc="upper right", fontsize=8)
        axes[-1, 0].set_xlabel("time (s): the test trajectories one after another, each forecast from its start")
        fig.suptitle(f"{title}: long-term forecast, observed vs predicted ({tag.replace('_', ' and ')})")
        fig.tight_layout()
        path = out_dir / f"forecast_{tag}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        paths.append(path)
    return paths


def plot_r2_distribution(scores: ForecastScores, out_dir: Path, title: str) -> Path:
    """Fig 9: the distribution of per-trajectory R² over the test set, per DOF (clipped at −1 for display)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(10, 4))
    data = [np.clip(scores.r2_per_traj[:, k], -1.0, 1.0) for k in range(len(scores.names))]
    ax.boxplot(data, showmeans=True)
    ax.set_xticks(range(1, len(scores.names) + 1), scores.names)
    for k in range(len(scores.names)):
        ax.scatter(np.full(data[k].shape, k + 1) + np.linspace(-0.15, 0.15, len(data[k])), data[k], s=9,
                   color="tab:red", zorder=3)  # fmt: skip
    ax.axhline(0.8, color="0.6", ls=":", lw=1)
    ax.set_ylim(-1.05, 1.05)
    ax.set_ylabel("R² per test trajectory (clipped to [−1, 1])")
    ax.set_title(f"{title}: distribution of R² over {scores.r2_per_traj.shape[0]} test trajectories")
    fig.tight_layout()
    path = out_dir / "r2_distribution.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def report(scores: ForecastScores) -> str:
    s = scores.summary()
    met = scores.targets_met()
    lines = [scores.table(), ""]
    for k, v in s.items():
        target = TARGETS[scores.variant].get(k)
        tail = f"  (target ≥ {target}: {'met' if met[k] else 'NOT met'})" if target is not None else ""
        lines.append(f"{k}: {v:.4f}{tail}")
    lines.append(f"no forecast diverges: {'met' if met['no_divergence'] else 'NOT met'} "
                 f"({int(scores.diverged.sum())} of {scores.diverged.size} diverged)")  # fmt: skip
    return "\n".join(lines)


def evaluate_model(model: Pinn, test: Trajectories, header: dict[str, Any]) -> tuple[ForecastScores, np.ndarray]:
    return evaluate(model, test, noise_levels(header))


def main(argv: list[str] | None = None) -> int:
    parser = OneLineParser(prog="auv-eval", description=__doc__.split("\n")[0],
                                     epilog="Example: auv-eval out/models/6dof.pt out/data/simulation.npz "
                                            "--plots out/plots/pinn_6dof")  # fmt: skip
    parser.add_argument("checkpoint", help="trained model (auv-train output)")
    parser.add_argument("data", help="dataset whose test split is forecast")
    parser.add_argument("--variant", choices=("6dof", "attitude"), help="refuse a checkpoint of another variant")
    parser.add_argument("--plots", help="folder for the PNG plots (none when omitted)")
    parser.add_argument("--json", help="write the scores as JSON here")
    parser.add_argument("--substeps", type=int, help="override the model's RK4 sub-steps for the forecast")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    torch.set_num_threads(1)
    try:
        ckpt = load_checkpoint(args.checkpoint, variant=args.variant)
        model = ckpt.model
        if args.substeps is not None:
            if args.substeps < 1:
                raise CheckpointError(f"--substeps {args.substeps}: expected >= 1")
            import dataclasses

            model.config = dataclasses.replace(model.config, substeps=args.substeps)
        ds = load_dataset(args.data)
        test = trajectories(ds, "test", model.config.variant)
        scores, pred = evaluate_model(model, test, ds.header)
    except (CheckpointError, DatasetError, TrainingDataError, OSError) as exc:
        print(f"auv-eval: error: {exc}", file=sys.stderr)
        return 2
    c = model.config
    n_members = len(getattr(model, "members", [])) or 1
    kind = f"an ensemble of {n_members} x " if n_members > 1 else ""
    print(f"{args.checkpoint}: {c.variant}, {kind}{c.hidden_layers}x{c.width} {c.activation}, "
          f"inputs {', '.join(c.input_names)}; ν̇ from τ: {c.nu_dot_from_tau}; RK4 substeps {c.substeps}; "
          f"trained {ckpt.epoch} epochs in {ckpt.wall_s:.0f} s")
    print(f"test split of {args.data}: {test.x.shape[0]} trajectories x {test.x.shape[1]} samples, forecast open loop")
    print(report(scores))
    truth_scores = None
    if test.x_true is not None:
        from export.evaluation import score

        truth_scores = score(c.variant, test.x_true, pred, test.angle_index, {**noise_levels(ds.header),
                             **{n: 0.0 for n in ("p", "q", "r")}})  # fmt: skip
        print("\nthe same forecast against the true rates (the dataset's rates_true diagnostics; on a vehicle only "
              "the measured gyro exists, so the figures above are what a field team can check):")
        print(report(truth_scores))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"summary": scores.summary(), "names": scores.names,
                                               "r2_pooled": scores.r2_pooled.tolist(),
                                               "r2_mean": scores.r2_mean.tolist(),
                                               "r2_median": scores.r2_median.tolist(),
                                               "r2_per_traj": scores.r2_per_traj.tolist(),
                                               "summary_vs_true_rates": truth_scores.summary() if truth_scores
                                               else None}, indent=1))  # fmt: skip
    if args.plots:
        out = Path(args.plots)
        out.mkdir(parents=True, exist_ok=True)
        title = f"PINN {c.variant}"
        paths = plot_forecasts(scores, test.x, pred, ds.dt_s, out, title) + [plot_r2_distribution(scores, out, title)]
        print("plots: " + ", ".join(str(p) for p in paths))
    return 0


if __name__ == "__main__":
    sys.exit(main())
