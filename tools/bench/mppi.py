"""auv-bench-mppi: control quality against MPPI's sample count K, in lockstep closed loops on the board.

    auv-bench-mppi out/models/attitude.rollout.onnx --samples 50 100 250 500 1000 2000
    auv-bench-mppi out/models/attitude.rollout.onnx --controllers pinn-mppi --noise-smoothing 0 0.5 0.8

For each controller (`pinn-mppi`: MPPI on the model; `oracle-mppi`: the same MPPI scoring with the board's own
plant), each temperature λ, noise smoothing β (`auv-runtime --noise-smoothing`) and K, `--seeds` runs of
`auv-closed-loop` in lockstep (so each figure is a function of its seeds, not of the machine's load), with the PID
flown as the reference. Prints one table row per setting as it ends (RMS and hold error of heading and of the
second channel, measured and true, RMS fin rates, the median MPPI step; means over the seeds), then the whole
table; writes it (`mppi_k.md`), the curves of RMS and hold error against K (`mppi_k.png`) and every run's files
(`runs/<controller>-<sampling>-l<λ>-b<β>-k<K>-s<seed>/`) into `--out-dir` (an invalid run is marked in the table and its
files kept in `<run>.failed`).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import shlex
import sys
from pathlib import Path
from typing import Any

import numpy as np

from runtime.config import default_thrust
from runtime.core.cli import OneLineParser, StagedDir, check_output_dir, float_arg, int_arg, run_main
from tools import closed_loop

K_DEFAULT = (50, 100, 250, 500, 1000, 2000)
MPPI_CONTROLLERS = ("pinn-mppi", "oracle-mppi")


def build_parser() -> OneLineParser:
    parser = OneLineParser(prog="auv-bench-mppi", description=__doc__.split("\n")[0],
                           epilog="Example: auv-bench-mppi out/models/attitude.rollout.onnx --samples 100 1000")
    parser.add_argument("model", help="rollout graph (<name>.rollout.onnx from auv-export): the variant, vehicle and "
                                      "horizon, and pinn-mppi's model")  # fmt: skip
    parser.add_argument("--controllers", nargs="+", choices=MPPI_CONTROLLERS, default=list(MPPI_CONTROLLERS),
                        help="MPPI controllers to sweep")  # fmt: skip
    parser.add_argument("--samples", nargs="+", type=int_arg(2, 100_000), default=list(K_DEFAULT),
                        help="the values of K")
    parser.add_argument("--noise-smoothing", nargs="+", type=float_arg(0.0, 0.99), default=[0.0],
                        help="the values of β (time correlation of the sampling noise)")
    parser.add_argument("--sampling", nargs="+", choices=("antithetic", "plain"), default=["antithetic"],
                        help="MPPI's sampling noise: pairs ε, −ε, or independent draws (auv-runtime --sampling)")
    parser.add_argument("--no-pid", action="store_true", help="leave out the PID reference run")
    parser.add_argument("--mission", choices=closed_loop.MISSIONS, default="zigzag", help="the mission flown")
    parser.add_argument("--duration", type=float_arg(0.0, 86400.0, lo_open=True), default=120.0,
                        help="board seconds of mission per run")
    parser.add_argument("--temperature", nargs="+", type=float_arg(0.0, 1e6, lo_open=True), default=[0.5],
                        help="the values of MPPI's λ")
    parser.add_argument("--seeds", type=int_arg(1, 100), default=1,
                        help="runs per setting, seeds 0, 1, … of MPPI and of the board's noise; the table gives "
                             "each figure's mean over them")  # fmt: skip
    parser.add_argument("--runtime-args", default="",
                        help="more auv-runtime options for every MPPI run, one string (e.g. \"--config sigma.toml\")")
    parser.add_argument("--out-dir", default="out/bench_mppi", help="folder for mppi_k.md, mppi_k.png and runs/")
    return parser


COLUMNS = ("controller", "sampling", "temperature", "noise_smoothing", "samples", "seeds", "rms_heading_deg",
           "hold_heading_deg", "hold_heading_true_deg", "rms_pitch_deg", "hold_pitch_deg", "hold_pitch_true_deg",
           "rms_depth_m", "hold_depth_m", "hold_depth_true_m", "rms_rudder_rate_deg_s", "rms_elevator_rate_deg_s",
           "step_ms_median", "valid")  # fmt: skip


def table(rows: list[dict[str, Any]]) -> str:
    return closed_loop.table(rows, COLUMNS)


def mean_row(runs: list[tuple[int, dict[str, Any]]]) -> dict[str, Any]:
    """The mean of each figure over the runs of one setting; valid when every run was."""
    out: dict[str, Any] = {"valid": all(code == 0 for code, _ in runs)}
    for key in COLUMNS:
        values = [r[key] for _, r in runs if isinstance(r.get(key), float)]
        if values:
            out[key] = float(np.mean(values))
    return out


def plot(rows: list[dict[str, Any]], out: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
    curves: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        if r["controller"] != "pid" and r["valid"]:
            curves.setdefault(f"{r['controller']} {r['sampling']}, λ = {r['temperature']:g}, "
                              f"β = {r['noise_smoothing']:g}",
                              []).append(r)  # fmt: skip
    for name, rs in curves.items():
        rs = sorted(rs, key=lambda r: r["samples"])
        k = [r["samples"] for r in rs]
        ax[0].semilogx(k, [r["rms_heading_deg"] for r in rs], "o-", label=name)
        line = ax[1].semilogx(k, [r["hold_heading_deg"] for r in rs], "o-", label=f"{name}, measured")[0]
        if all("hold_heading_true_deg" in r for r in rs):
            ax[1].semilogx(k, [r["hold_heading_true_deg"] for r in rs], "s:", color=line.get_color(),
                           label=f"{name}, true")  # fmt: skip
    for r in rows:
        if r["controller"] == "pid" and r["valid"]:
            ax[0].axhline(r["rms_heading_deg"], color="0.4", ls="--", label="pid")
            ax[1].axhline(r["hold_heading_deg"], color="0.4", ls="--", label="pid, measured")
            if "hold_heading_true_deg" in r:
                ax[1].axhline(r["hold_heading_true_deg"], color="0.4", ls=":", label="pid, true")
    ax[0].set_ylabel("RMS heading error (°)")
    ax[1].set_ylabel("hold heading error (°, 10–20 s after each step)")
    for a in ax:
        a.set_xlabel("MPPI samples K")
        a.grid(True, which="both", alpha=0.3)
        a.legend(fontsize=8)
        a.set_ylim(bottom=0)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    return run_main(parser.prog, lambda: run(args), errors=(ValueError, OSError),
                    on_interrupt=lambda: f"{args.out_dir} left as it was")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    if args.model:  # the inputs before the output folder: a bad model leaves no folder behind
        closed_loop.read_rollout_metadata(args.model, None)
    out = check_output_dir(args.out_dir)
    loop = closed_loop.build_parser()
    plan = [(c, smp, lam, b, k) for c in args.controllers for smp in args.sampling for lam in args.temperature
            for b in args.noise_smoothing for k in args.samples]  # fmt: skip
    if not args.no_pid:
        plan.insert(0, ("pid", "", 0.0, 0.0, 0))
    rows: list[dict[str, Any]] = []
    status = 0
    with StagedDir(out) as stage:
        extra = args.runtime_args
        for controller, sampling, lam, beta, k in plan:
            runs = []
            for seed in range(args.seeds):
                name = "pid" if controller == "pid" else f"{controller}-{sampling}-l{lam:g}-b{beta:g}-k{k}"
                cl = loop.parse_args([args.model, "--controller", controller, "--mission", args.mission,
                                      "--duration", str(args.duration), "--samples", str(max(k, 2)),
                                      "--temperature", str(lam or 0.5), "--noise-smoothing", str(beta), "--seed",
                                      str(seed), "--sampling", sampling or "antithetic",
                                      f"--runtime-args={extra if controller != 'pid' else ''}"])  # fmt: skip
                flight = closed_loop.flight_of(cl, controller)
                cl.thrust = default_thrust(flight.vehicle.actuators)
                folder = stage.path / "runs" / f"{name}-s{seed}"
                folder.parent.mkdir(parents=True, exist_ok=True)
                with contextlib.redirect_stdout(io.StringIO()):  # the closed loop's own lines; the row says it all
                    code, row = closed_loop.fly_checked("auv-bench-mppi", cl, flight, folder, [],
                                                         shlex.split(cl.runtime_args))  # fmt: skip
                status = max(status, code)
                runs.append((code, row or {}))
            r = mean_row(runs)
            r.update(controller=controller, sampling=sampling or None, temperature=lam if controller != "pid" else None,
                     noise_smoothing=beta if controller != "pid" else None,
                     samples=k if controller != "pid" else None, seeds=args.seeds)  # fmt: skip
            rows.append(r)
            print(table([r]).splitlines()[-1], flush=True)
        text = table(rows)
        meta = closed_loop.read_rollout_metadata(args.model, None)
        title = (f"{meta.variant} {args.mission} on {meta.vehicle.name}, lockstep, {args.duration:g} board s per run, "
                 f"mean of {args.seeds} seed(s)")  # fmt: skip
        (stage.path / "mppi_k.md").write_text(f"{title}\n\n{text}\n")
        plot(rows, stage.path / "mppi_k.png", title)
        stage.commit()
    print(f"\n{title}\n{text}")
    print(f"wrote {out / 'mppi_k.md'}, {out / 'mppi_k.png'} and {out / 'runs'}")
    return status


if __name__ == "__main__":
    sys.exit(main())
