"""auv-eval: long-term forecasts of a trained PINN over every test trajectory, scored and plotted (§3.3, §4.2).

Prints the R² table per DOF (mean and median over trajectories, pooled over the test set), each DOF's variance
and MSE, flags DOFs whose variance is below the sensor noise, the headline numbers against the targets and how
many trajectories they rest on, the forecasts that ran away (non-finite, or out of bound: `export.evaluation`),
the test trajectories outside the training envelope (and the headline numbers without them), and writes PNG plots
like the paper's Fig 8 (observed vs predicted, per DOF) and Fig 9 (distribution of R² over the test set).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from export.checkpoint import load_checkpoint
from export.evaluation import (
    ENVELOPE_QUANTILE,
    ENVELOPE_SHARE,
    TARGETS,
    EnvelopeCheck,
    ForecastScores,
    compare_envelope,
    evaluate,
    measured_against_truth,
    noise_levels,
    score,
    spread_calibration,
    unwrap_angles,
)
from export.model import Pinn
from export.training import TrainingDataError, Trajectories, trajectories
from runtime.core.cli import (
    OneLineParser,
    StagedDir,
    atomic_output,
    check_output_dir,
    check_output_file,
    int_arg,
    run_main,
)
from runtime.core.dataset import load_dataset
from runtime.core.vehicle import check_pair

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

    angle_index = tuple(i for i, n in enumerate(scores.names) if n in ("phi", "theta", "psi"))
    y, yhat = unwrap_angles(truth, angle_index), unwrap_angles(pred, angle_index)
    for i in angle_index:
        yhat[..., i] -= np.round((yhat[:, :1, i] - y[:, :1, i]) / (2 * np.pi)) * 2 * np.pi
    n_traj, t_len, n = y.shape
    t = np.arange(n_traj * t_len) * dt_s
    paths = []
    nu_names = ("u", "v", "w", "p", "q", "r")
    # The file names stay as the README and the scripts know them; the titles say what the panels hold.
    groups = [("velocities", [k for k in range(n) if scores.names[k] in nu_names]),
              ("angles_positions", [k for k in range(n) if scores.names[k] not in nu_names])]  # fmt: skip
    for tag, idx in groups:
        fig, axes = plt.subplots(len(idx), 1, figsize=(13, 1.9 * len(idx)), sharex=True, squeeze=False)
        for ax, k in zip(axes[:, 0], idx, strict=True):
            ax.plot(t, y[..., k].reshape(-1), color="tab:blue", lw=1.0, label="observed")
            ax.plot(t, yhat[..., k].reshape(-1), color="tab:red", lw=1.0, ls="--", label="predicted")
            for j in range(1, n_traj):
                ax.axvline(j * t_len * dt_s, color="0.8", lw=0.6, label="next test trajectory" if j == 1 else None)
            name = scores.names[k]
            ax.set_ylabel(f"{name} ({PLOT_UNITS[name]})")
            if name == "z_d":
                ax.invert_yaxis()  # depth down, as NED
                ax.set_ylabel("z_d (m, down)")
            ax.set_title(f"{name}: R² pooled {scores.r2_pooled[k]:.3f}, median {scores.r2_median[k]:.3f}",
                         fontsize=8, loc="left")  # fmt: skip
        axes[0, 0].legend(loc="upper right", fontsize=8)
        axes[-1, 0].set_xlabel("time (s): the test trajectories one after another, each forecast from its start")
        fig.suptitle(f"{title}: long-term forecast, observed vs predicted ({_group_title(scores.names, idx)})")
        fig.tight_layout()
        path = out_dir / f"forecast_{tag}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        paths.append(path)
    return paths


def _group_title(names: tuple[str, ...], idx: list[int]) -> str:
    """What a forecast figure's panels hold: "velocities and rates", "positions and angles", "rates", …"""
    kinds = (("velocities", ("u", "v", "w")), ("rates", ("p", "q", "r")), ("positions", ("x_n", "y_e", "z_d")),
             ("angles", ("phi", "theta", "psi")))  # fmt: skip
    return " and ".join(word for word, members in kinds if any(names[k] in members for k in idx))


def plot_r2_distribution(scores: ForecastScores, out_dir: Path, title: str) -> Path:
    """Fig 9: the distribution of per-trajectory R² over the test set, per DOF (clipped at −1 for display)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(10, 4))
    data = [np.clip(scores.r2_per_traj[:, k], -1.0, 1.0) for k in range(len(scores.names))]
    box = ax.boxplot(data, showmeans=True)
    box["medians"][0].set_label("median")
    box["means"][0].set_label("mean")
    ax.set_xticks(range(1, len(scores.names) + 1), scores.names)
    for k in range(len(scores.names)):
        ax.scatter(np.full(data[k].shape, k + 1) + np.linspace(-0.15, 0.15, len(data[k])), data[k], s=9,
                   color="tab:red", zorder=3, label="one test trajectory" if k == 0 else None)  # fmt: skip
    ax.axhline(0.8, color="0.6", ls=":", lw=1, label="R² = 0.8")
    ax.legend(loc="lower left", fontsize=8)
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
    n = scores.ran_away.size
    ran = np.flatnonzero(scores.ran_away).tolist()
    lines.append(f"no forecast runs away: {'met' if met['no_divergence'] else 'NOT met'} ({len(ran)} of {n} ran "
                 f"away {ran}, {int(scores.diverged.sum())} of them non-finite)")  # fmt: skip
    for k in ran:
        if k < len(scores.ran_away_why) and scores.ran_away_why[k]:
            lines.append(f"  trajectory {k} ran away: {scores.ran_away_why[k]}")
    lines.append(f"each figure rests on {n} test trajectories (pooled: all their samples together; median and "
                 f"mean: one R² per trajectory), ran-away ones included")  # fmt: skip
    return "\n".join(lines)


def envelope_report(check: EnvelopeCheck, scores: ForecastScores, subset: ForecastScores | None) -> str:
    """The test trajectories outside the training envelope, and the headline numbers of the others."""
    out = np.flatnonzero(check.outside)
    edges = ", ".join(f"{q} {e:.3g}" for q, e in zip(check.quantities, check.edge, strict=True))
    lines = [f"training envelope ({100 * ENVELOPE_QUANTILE:g} % of the training samples within): {edges}"]
    if out.size == 0:
        lines.append(f"every one of the {check.outside.size} test trajectories is inside the training envelope")
        return "\n".join(lines)
    lines.append(f"{out.size} of {check.outside.size} test trajectories outside the training envelope (more than "
                 f"{100 * ENVELOPE_SHARE:g} % of their samples beyond it): their figures are extrapolation")
    for k in out:
        lines.append(f"  trajectory {k}: {check.describe(int(k))}"
                     + ("; its forecast ran away" if scores.ran_away[k] else ""))  # fmt: skip
    if subset is not None:
        shown = {k: round(v, 4) for k, v in subset.summary().items()}
        lines.append(f"headline numbers of the {int((~check.outside).sum())} trajectories inside: {shown}")
    return "\n".join(lines)


def evaluate_model(model: Pinn, test: Trajectories, header: dict[str, Any]) -> tuple[ForecastScores, np.ndarray]:
    return evaluate(model, test, noise_levels(header))


def main(argv: list[str] | None = None) -> int:
    parser = OneLineParser(prog="auv-eval", description=__doc__.split("\n")[0],
                           epilog="Example: auv-eval out/models/6dof.pt out/data/simulation.npz "
                                  "--out-dir out/plots/pinn_6dof")  # fmt: skip
    parser.add_argument("checkpoint", help="trained model (auv-train output)")
    parser.add_argument("data", help="dataset whose test split is forecast")
    parser.add_argument("--variant", choices=("6dof", "attitude"), help="refuse a checkpoint of another variant")
    parser.add_argument("--out-dir", help="folder for the PNG plots (default: no plots)")
    parser.add_argument("--out", help="file to write the scores to as JSON (default: none)")
    parser.add_argument("--substeps", type=int_arg(1, 100),
                        help="RK4 sub-steps per dataset step for the forecast, 1..100 (default: the model's own)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    torch.set_num_threads(1)
    return run_main(parser.prog, lambda: run(args))


def run(args: argparse.Namespace) -> int:
    """auv-eval's work once the command line is parsed: inputs and output paths checked before the forecast; the
    JSON and the plots written beside their targets and moved in when all are complete."""
    ckpt = load_checkpoint(args.checkpoint, variant=args.variant)
    model = ckpt.model
    if args.substeps is not None:
        model.config = dataclasses.replace(model.config, substeps=args.substeps)
    ds = load_dataset(args.data)
    check_pair(model.vehicle, args.checkpoint, ds.vehicle, args.data)
    try:
        test = trajectories(ds, "test", model.config.variant)
    except TrainingDataError as exc:
        raise TrainingDataError(f"{args.data}: {exc}") from exc
    json_path = check_output_file(args.out, inputs=(args.checkpoint, args.data)) if args.out else None
    plot_dir = check_output_dir(args.out_dir) if args.out_dir else None
    scores, pred = evaluate_model(model, test, ds.header)
    c = model.config
    n_members = len(getattr(model, "members", [])) or 1
    kind = f"an ensemble of {n_members} x " if n_members > 1 else ""
    net = f"{c.hidden_layers}x{c.width} {c.activation}"
    structure = (f"the structured model (fossen), its damping network {net}" if c.model == "fossen"
                 else f"the paper's network (mlp) {net}, ν̇ from τ: {c.nu_dot_from_tau}")  # fmt: skip
    print(f"{args.checkpoint}: {c.variant}, {kind}{structure}; inputs {', '.join(c.input_names)}; "
          f"RK4 substeps {c.substeps}; trained {ckpt.epoch} epochs in {ckpt.wall_s:.0f} s")
    print(f"test split of {args.data}: {test.x.shape[0]} trajectories x {test.x.shape[1]} samples, forecast open loop")
    print(report(scores))
    check = compare_envelope(trajectories(ds, "train", c.variant), test) if ds.header["split"].get("train") else None
    if check is not None:
        inside = ~check.outside
        subset = None
        if inside.any() and not inside.all():
            subset = score(c.variant, test.x[inside], pred[inside], test.angle_index, noise_levels(ds.header))
        print(envelope_report(check, scores, subset))
    calibration = None
    if n_members > 1:
        calibration = spread_calibration(list(model.members), test, pred,  # type: ignore[arg-type]
                                         check.outside if check is not None else None)
        print(calibration.describe())
    truth_scores, samples_r2 = None, None
    if test.x_true is not None:
        exact = ("p", "q", "r") if ds.profile == "field" else tuple(noise_levels(ds.header))
        truth_scores = score(c.variant, test.x_true, pred, test.angle_index, {**noise_levels(ds.header),
                             **{n: 0.0 for n in exact}})  # fmt: skip
        what = ("the true rates (the dataset's rates_true diagnostics; on a vehicle only the measured gyro exists"
                if ds.profile == "field" else "the true state (the dataset's eta_true, nu_true diagnostics; on a "
                "vehicle only the measured DVL, gyro and INS exist")  # fmt: skip
        print(f"\nthe same forecast against {what}, so the figures above are what a field team can check):")
        print(report(truth_scores))
        samples_r2 = measured_against_truth(c.variant, test.x, test.x_true)
        print("the measured samples themselves against the truth, each run's bias removed (what the data carry of "
              "it: short of 1 by the sensor's noise and the sampling's distortion), pooled R²: "
              + ", ".join(f"{n} {v:.3f}" for n, v in samples_r2.items()))
    plots: list[Path] = []
    with contextlib.ExitStack() as outputs:
        if plot_dir is not None:
            staged = outputs.enter_context(StagedDir(plot_dir))
            title = f"PINN {c.variant}"
            plot_forecasts(scores, test.x, pred, ds.dt_s, staged.path, title)
            plot_r2_distribution(scores, staged.path, title)
        if json_path is not None:
            tmp = outputs.enter_context(atomic_output(json_path))
            blob = scores_json(scores, truth_scores)
            if calibration is not None:
                blob["ensemble_spread"] = calibration.as_dict()
            if samples_r2 is not None:
                blob["measured_against_truth"] = samples_r2
            tmp.write_text(json.dumps(blob, indent=1))
        if plot_dir is not None:
            plots = staged.commit()
    if json_path is not None:
        print(f"scores: {json_path}")
    if plots:
        print("plots: " + ", ".join(str(p) for p in plots))
    return 0


def scores_json(scores: ForecastScores, truth_scores: ForecastScores | None) -> dict[str, Any]:
    """What --out holds: the headline numbers, R² per DOF (pooled, mean, median, per trajectory), and the headline
    numbers against the true rates where the dataset carries them."""
    return {"summary": scores.summary(), "names": list(scores.names), "r2_pooled": scores.r2_pooled.tolist(),
            "ran_away": scores.ran_away.tolist(), "ran_away_why": list(scores.ran_away_why),
            "r2_mean": scores.r2_mean.tolist(), "r2_median": scores.r2_median.tolist(),
            "r2_per_traj": scores.r2_per_traj.tolist(),
            "summary_vs_true_rates": truth_scores.summary() if truth_scores else None}  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
