"""auv-closed-loop: the whole loop on one machine — `auv-board` (the simulator as plant) on a pty and `auv-runtime`
(MPPI on an exported PINN) at the other end, both real processes; writes the step log, a tracking plot, and
prints the daemon's and the board's statistics.

    auv-closed-loop out/models/pinn_attitude_short.rollout.onnx --variant attitude --mission zigzag --duration 120

The board runs `--speed` times faster than wall time (board time schedules the control, so 120 s of mission take
120 / speed wall seconds); the field profile (INS attitude and rates, depth, noise) for the attitude variant, the
simulation profile (full state) for 6dof.
"""

from __future__ import annotations

import csv
import json
import select
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np

from runtime.cli import OneLineParser, fail
from runtime.daemon import MISSIONS

ROOT = Path(__file__).resolve().parents[1]


def plot(log: Path, out: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(log) as fh:
        rows = list(csv.DictReader(fh))
    d = {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}
    second = "pitch_rad" if "pitch_rad" in d else "depth_m"
    scale, unit = (180 / np.pi, "°") if second == "pitch_rad" else (1.0, "m")
    t = d["t_s"]
    psi = np.unwrap(d["heading_rad"])
    ref = d["heading_ref_rad"] + 2 * np.pi * np.round((psi - d["heading_ref_rad"]) / (2 * np.pi))
    fig, ax = plt.subplots(4, 1, figsize=(11, 8), sharex=True)
    ax[0].plot(t, np.degrees(ref), "--", color="tab:orange", label="reference")
    ax[0].plot(t, np.degrees(psi), color="tab:blue", label="measured")
    ax[0].set_ylabel("heading (°)")
    ax[0].legend(loc="upper right", fontsize=8)
    ax[1].plot(t, d[f"{second}_ref"] * scale, "--", color="tab:orange")
    ax[1].plot(t, d[second] * scale, color="tab:blue")
    ax[1].set_ylabel(f"{second.split('_')[0]} ({unit})")
    ax[2].plot(t, np.degrees(d["rudder_rad"]), label="rudder")
    ax[2].plot(t, np.degrees(d["elevator_rad"]), label="elevator")
    ax[2].set_ylabel("command (°)")
    ax[2].legend(loc="upper right", fontsize=8)
    ax[3].plot(t, d["compute_ms"], color="0.3")
    ax[3].set_ylabel("MPPI step (ms)")
    ax[3].set_xlabel("mission time (board s)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = OneLineParser(prog="auv-closed-loop", description=__doc__.split("\n")[0])
    parser.add_argument("model", help="rollout graph (<name>.rollout.onnx from auv-export)")
    parser.add_argument("--variant", choices=("6dof", "attitude"), required=True)
    parser.add_argument("--mission", choices=MISSIONS, default="zigzag")
    parser.add_argument("--duration", type=float, default=120.0, help="board seconds (default 120)")
    parser.add_argument("--speed", type=float, default=10.0, help="board time per wall time (default 10)")
    parser.add_argument("--thrust", type=float, default=14.0)
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument("--out", default="out/closed_loop", help="folder for the step log and plot")
    parser.add_argument("--signing-key", help="sign the link with this key file (both processes load it)")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if not (args.speed > 0 and args.duration > 0):
        parser.error(f"--speed {args.speed} and --duration {args.duration}: expected values > 0")
    profile = "field" if args.variant == "attitude" else "simulation"
    applied, log, board_log = out / "applied.csv", out / "steps.csv", out / "board.log"
    for stale in (applied, log):  # the board appends to its command log: start both logs afresh
        stale.unlink(missing_ok=True)
    wall_limit = args.duration / args.speed + 60.0
    board_cmd = [sys.executable, "-m", "tools.board_emulator", "--profile", profile, "--speed", str(args.speed),
                 "--initial-thrust", str(args.thrust), "--command-log", str(applied),
                 "--exit-after", str(wall_limit + 30.0)]  # fmt: skip
    signing = ["--signing-key", args.signing_key] if args.signing_key else []
    board_cmd += signing
    with open(board_log, "w") as board_err:
        board = subprocess.Popen(board_cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=board_err, text=True)
        daemon: subprocess.CompletedProcess[str] | None = None
        try:
            assert board.stdout is not None
            if not select.select([board.stdout], [], [], 20.0)[0]:
                return fail(parser.prog, TimeoutError(f"auv-board did not open its pty within 20 s (see {board_log})"))
            pty = board.stdout.readline().strip()
            if not pty:
                return fail(parser.prog, RuntimeError(f"auv-board exited at start (see {board_log})"))
            try:
                daemon = subprocess.run([sys.executable, "-m", "runtime.daemon", args.model, "--variant",
                                         args.variant, "--port", pty, "--mission", args.mission, "--duration",
                                         str(args.duration), "--thrust", str(args.thrust), "--samples",
                                         str(args.samples), "--log", str(log), *signing],
                                        cwd=ROOT, capture_output=True, text=True, timeout=wall_limit)  # fmt: skip
            except subprocess.TimeoutExpired:
                return fail(parser.prog, TimeoutError(f"auv-runtime did not finish within {wall_limit:.0f} s (wall)"))
        finally:
            if board.poll() is None:
                board.send_signal(signal.SIGTERM)
            try:
                board_out, _ = board.communicate(timeout=20)
            except subprocess.TimeoutExpired:
                board.kill()
                board_out, _ = board.communicate()
    assert daemon is not None
    if daemon.returncode != 0:
        lines = daemon.stderr.strip().splitlines() or [f"exit status {daemon.returncode}"]
        print(f"{parser.prog}: auv-runtime failed: {lines[-1]}", file=sys.stderr)
        return 1
    stats_lines = [line for line in board_out.splitlines() if line.startswith("{")]
    if not stats_lines or not log.is_file():
        return fail(parser.prog, RuntimeError(f"no statistics or step log came back (see {board_log})"))
    summary = json.loads(daemon.stdout.strip().splitlines()[-1])
    board_stats = json.loads(stats_lines[-1])
    # latency: board time at which each command was applied minus the board time of the state it was computed from
    # (telemetry age + MPPI compute + the line, all scaled by the board's speed)
    with open(log) as fh:
        state_t = np.array([float(r["board_time_s"]) for r in csv.DictReader(fh)])
    applied_t = np.loadtxt(applied, delimiter=",", ndmin=2)[: len(state_t), 0]
    lat = applied_t - state_t[: len(applied_t)]
    summary["latency_board_s_median"], summary["latency_board_s_max"] = float(np.median(lat)), float(lat.max())
    png = plot(log, out / "tracking.png", f"auv-runtime ({args.variant}, {args.mission}) on auv-board ({profile})")
    print("runtime: " + json.dumps(summary))
    print("board: " + json.dumps({k: board_stats[k] for k in ("state", "board_time_s", "commands_applied",
                                                               "commands_clamped", "failsafe_entries")}))  # fmt: skip
    print(f"wrote {log}, {applied} and {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
