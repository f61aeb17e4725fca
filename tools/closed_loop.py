"""auv-closed-loop: the whole loop on one machine — `auv-board` (the simulator as plant) on a pty and `auv-runtime`
(MPPI on an exported PINN, MPPI on the simulator itself, or the PID) at the other end, both real processes; writes
the step log, the board's command log, a tracking plot and the board's stderr, and prints the daemon's and the
board's statistics, the run's control-quality figures and a verdict.

    auv-closed-loop out/models/pinn_attitude_short.rollout.onnx --mission zigzag --duration 120
    auv-closed-loop --controller pid --variant attitude --vehicle micro_auv
    auv-closed-loop out/models/pinn_attitude_short.rollout.onnx --compare     # the three controllers, one table

Controllers (`--controller`): `pinn-mppi` flies MPPI on the exported model; `oracle-mppi` the same MPPI (K, H, λ,
noise, seed, weights, limits) scoring with the board's own plant (`tools.oracle_runtime`): the best this MPPI can
do; `pid` the datagen PID in auv-runtime (`--controller pid`). The model is needed for pinn-mppi only; without one,
--variant and --vehicle say what to fly.

Time: by default the board runs in lockstep (`auv-board --lockstep`): at each control tick (the model's dt) board
time waits until the runtime's command for that tick has arrived, so a run is a function of its seeds and not of the
machine's load. `--real-time` runs the board at `--speed` times wall time instead, for measuring overruns and
command latency. The field profile (INS attitude and rates, depth, noise) for the attitude variant, the simulation
profile (full state) for 6dof. A valid run's files replace those in `--out-dir`; an invalid one (failsafe entries,
commands not applied, failed steps, lost control, deadline misses in lockstep, overruns in real time) leaves the
folder as it was, puts its files in `<out-dir>.failed` and exits 1.
"""

from __future__ import annotations

import argparse
import csv
import json
import select
import shlex
import signal
import subprocess
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from firmware_bridge.endpoint import load_signing_key
from runtime.config import RuntimeConfig, add_options, argv_of, default_thrust, option_type, overrides_of
from runtime.core.cli import OneLineParser, StagedDir, check_output_dir, first_paragraph, float_arg, run_main
from runtime.core.vehicle import Vehicle, builtin_vehicles, load_vehicle
from runtime.daemon import MISSIONS
from runtime.onnx_model import Expectation, ModelMetadata, read_metadata

CONTROLLERS = ("pinn-mppi", "oracle-mppi", "pid")
# auv-runtime's settings this tool takes as options and passes on (runtime.config's table: one declaration)
PASSED = ("controller.samples", "controller.temperature", "controller.antithetic", "controller.noise_smoothing",
          "controller.disturbance", "controller.disturbance_time_constant_s", "controller.action_reference",
          "controller.spread_weight", "model.ort_threads", "model.shards", "model.providers")  # fmt: skip


def passed_settings(args: argparse.Namespace) -> RuntimeConfig:
    """auv-runtime's configuration as the passed-on options make it (its defaults where none is given)."""
    return RuntimeConfig().merged(overrides_of(args, PASSED))
DEG = np.pi / 180
HOLD_WINDOW_S = (10.0, 20.0)  # the hold error: mission seconds after each reference step
STEP_MIN_RAD = 1.0 * DEG  # a reference change larger than this between two control steps is a step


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
    fig, ax = plt.subplots(5, 1, figsize=(11, 10), sharex=True)
    ax[0].plot(t, np.degrees(ref), "--", color="tab:orange", label="reference")
    ax[0].plot(t, np.degrees(psi), color="tab:blue", label="measured")
    ax[0].set_ylabel("heading (°)")
    ax[0].legend(loc="upper right", fontsize=8)
    ax[1].plot(t, d[f"{second}_ref"] * scale, "--", color="tab:orange", label="reference")
    ax[1].plot(t, d[second] * scale, color="tab:blue", label="measured")
    ax[1].set_ylabel(f"{second.split('_')[0]} ({unit})")
    ax[1].legend(loc="upper right", fontsize=8)
    if second == "depth_m":
        ax[1].invert_yaxis()  # depth down, as NED
    ax[2].plot(t, np.degrees(d["rudder_rad"]), label="rudder")
    ax[2].plot(t, np.degrees(d["elevator_rad"]), label="elevator")
    if "rudder_ref_rad" in d and np.any(d["rudder_ref_rad"] != 0):
        ax[2].plot(t, np.degrees(d["rudder_ref_rad"]), ":", color="tab:blue", label="rudder trim (cost centre)")
        ax[2].plot(t, np.degrees(d["elevator_ref_rad"]), ":", color="tab:orange", label="elevator trim")
    ax[2].set_ylabel("command (°)")
    ax[2].legend(loc="upper right", fontsize=8)
    # the disturbance estimate of offset-free MPPI on the rotational axes (what the model got wrong, as ν̇)
    for name in ("p", "q", "r"):
        if f"d_{name}" in d:
            ax[3].plot(t, np.degrees(d[f"d_{name}"]), label=f"d on {name}̇")
    ax[3].set_ylabel("disturbance (°/s²)")
    ax[3].legend(loc="upper right", fontsize=8)
    ax[4].plot(t, d["compute_ms"], color="0.3", label="MPPI step")
    ax[4].legend(loc="upper right", fontsize=8)
    ax[4].set_ylabel("MPPI step (ms)")
    ax[4].set_xlabel("mission time (board s)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return out


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


SETTLE_BAND = (1.0 * DEG, 0.1)  # settled: within max(10 % of the step, 1°) — or max(10 %, 0.1 m) of depth


def _channel(t: np.ndarray, ref: np.ndarray, y: np.ndarray, angle: bool) -> dict[str, float]:
    """RMS error, hold error (RMS over HOLD_WINDOW_S after each reference step, before the next), mean overshoot
    past each step's new reference (0 when it never passes it), mean settling time (from the step until the error
    stays within max(10 % of the step, 1° or 0.1 m) up to the end of the hold window or the next step; one that
    never settles counts to that end), and the number of steps; units of y (settling in s)."""
    err = _wrap(ref - y) if angle else ref - y
    ok = np.isfinite(err)
    d_ref = np.diff(ref)
    d_ref = _wrap(d_ref) if angle else d_ref
    steps = [i + 1 for i in np.flatnonzero(np.abs(np.nan_to_num(d_ref)) > (STEP_MIN_RAD if angle else 0.05))]
    hold = np.zeros_like(t, dtype=bool)
    overshoot, settle = [], []
    for j, i in enumerate(steps):
        end = steps[j + 1] if j + 1 < len(steps) else len(t)
        seg = slice(i, end)
        hold[seg] |= (t[seg] >= t[i] + HOLD_WINDOW_S[0]) & (t[seg] < t[i] + HOLD_WINDOW_S[1])
        overshoot.append(max(0.0, float(np.nanmax(-np.sign(d_ref[i - 1]) * err[seg]))))
        band = max(0.1 * abs(float(d_ref[i - 1])), SETTLE_BAND[0] if angle else SETTLE_BAND[1])
        # up to the end of the hold window: past it MPPI's horizon may already be turning for the next step
        stop = min(end, i + int(np.searchsorted(t[i:end], t[i] + HOLD_WINDOW_S[1])))
        outside = np.flatnonzero(~(np.abs(err[i:stop]) <= band))  # NaN counts as outside
        settled_at = t[i + outside[-1] + 1] if outside.size and i + outside[-1] + 1 < stop else t[stop - 1]
        settle.append(float(settled_at - t[i]) if outside.size else 0.0)
    held = hold & ok
    return {"rms": float(np.sqrt(np.mean(err[ok] ** 2))) if ok.any() else float("nan"),
            "hold": float(np.sqrt(np.mean(err[held] ** 2))) if held.any() else float("nan"),
            "overshoot": float(np.mean(overshoot)) if overshoot else float("nan"),
            "settle": float(np.mean(settle)) if settle else float("nan"), "steps": len(steps)}  # fmt: skip


def read_csv_columns(path: Path) -> dict[str, np.ndarray]:
    """The numeric columns of a CSV log with a header row ({} when it has no data row); ValueError naming the file,
    the line and the column at a row cut short or a cell that is not a number."""
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        rows = list(reader)
        names = reader.fieldnames or []
    columns: dict[str, list[float]] = {k: [] for k in names}
    for line, row in enumerate(rows, 2):
        if None in row or any(row[k] is None for k in names):
            raise ValueError(f"{path} line {line}: {sum(v is not None for v in row.values())} of {len(names)} "
                             f"fields (the row is cut short or too long)")  # fmt: skip
        for k in names:
            try:
                columns[k].append(float(row[k]))
            except ValueError:
                raise ValueError(f"{path} line {line}: column {k}: {row[k]!r} is not a number") from None
    return {k: np.array(v) for k, v in columns.items()} if rows else {}


TRUE_CHANNELS = {"heading_rad": "yaw_rad", "pitch_rad": "pitch_rad", "depth_m": "depth_m"}


def true_states(log: dict[str, np.ndarray], truth: Path) -> dict[str, np.ndarray]:
    """The plant's true heading, pitch and depth at the board time of each step's state (auv-board --truth-log;
    NaN where the truth log has no sample of that time)."""
    tr = read_csv_columns(truth)
    if not tr:
        return {k: np.full(len(log["t_s"]), np.nan) for k in TRUE_CHANNELS}
    ms = np.round(tr["board_time_s"] * 1000).astype(np.int64)
    order = np.argsort(ms, kind="stable")
    ms = ms[order]
    want = np.round(log["board_time_s"] * 1000).astype(np.int64)
    i = np.clip(np.searchsorted(ms, want), 0, len(ms) - 1)
    hit = ms[i] == want
    return {k: np.where(hit, tr[c][order][i], np.nan) for k, c in TRUE_CHANNELS.items()}


def metrics(log: Path, variant: str, dt_s: float, truth: Path | None = None) -> dict[str, float]:
    """Control-quality figures of one run's step log: heading and pitch (°) or depth (m) RMS, hold error and
    overshoot against the state the controller was given (the sensors', noise included); with the board's truth log,
    the RMS and hold error of the true state too (`_true`: what the vehicle did); RMS fin rates (°/s, command change
    per control step over dt); the median and p99 step time (ms)."""
    d = read_csv_columns(log)
    second = "pitch_rad" if variant == "attitude" else "depth_m"
    t = d["t_s"]
    head = _channel(t, d["heading_ref_rad"], d["heading_rad"], angle=True)
    sec = _channel(t, d[f"{second}_ref"], d[second], angle=second == "pitch_rad")
    k = 1 / DEG if second == "pitch_rad" else 1.0
    unit = "deg" if second == "pitch_rad" else "m"
    name = second.split("_")[0]
    rate = {f: float(np.sqrt(np.mean((np.diff(d[f"{f}_rad"]) / dt_s) ** 2)) / DEG) if len(t) > 1 else float("nan")
            for f in ("rudder", "elevator")}  # fmt: skip
    out = {"steps": len(t), "rms_heading_deg": head["rms"] / DEG, "hold_heading_deg": head["hold"] / DEG,
           "overshoot_heading_deg": head["overshoot"] / DEG, "settle_heading_s": head["settle"],
           f"rms_{name}_{unit}": sec["rms"] * k, f"hold_{name}_{unit}": sec["hold"] * k,
           f"overshoot_{name}_{unit}": sec["overshoot"] * k, f"settle_{name}_s": sec["settle"]}  # fmt: skip
    if truth is not None:
        true = true_states(d, truth)
        head_t = _channel(t, d["heading_ref_rad"], true["heading_rad"], angle=True)
        sec_t = _channel(t, d[f"{second}_ref"], true[second], angle=second == "pitch_rad")
        out.update({"rms_heading_true_deg": head_t["rms"] / DEG, "hold_heading_true_deg": head_t["hold"] / DEG,
                    f"rms_{name}_true_{unit}": sec_t["rms"] * k, f"hold_{name}_true_{unit}": sec_t["hold"] * k})
    return {**out, "rms_rudder_rate_deg_s": rate["rudder"], "rms_elevator_rate_deg_s": rate["elevator"],
            "step_ms_median": float(np.median(d["compute_ms"])),
            "step_ms_p99": float(np.percentile(d["compute_ms"], 99))}  # fmt: skip


def plot_compare(logs: dict[str, Path], out: Path, title: str) -> Path:
    """Heading and the second channel of several runs over one another, with the reference."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(3, 1, figsize=(11, 7), sharex=True)
    for n, (name, log) in enumerate(logs.items()):
        with open(log) as fh:
            rows = list(csv.DictReader(fh))
        d = {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}
        second = "pitch_rad" if "pitch_rad" in d else "depth_m"
        scale = 1 / DEG if second == "pitch_rad" else 1.0
        psi = np.unwrap(d["heading_rad"])
        ref = d["heading_ref_rad"] + 2 * np.pi * np.round((psi - d["heading_ref_rad"]) / (2 * np.pi))
        if n == 0:
            ax[0].plot(d["t_s"], ref / DEG, "--", color="0.4", label="reference")
            ax[1].plot(d["t_s"], d[f"{second}_ref"] * scale, "--", color="0.4", label="reference")
            ax[1].set_ylabel("pitch (°)" if second == "pitch_rad" else "depth (m)")
        ax[0].plot(d["t_s"], psi / DEG, label=name)
        ax[1].plot(d["t_s"], d[second] * scale, label=name)
        ax[2].plot(d["t_s"], d["rudder_rad"] / DEG, label=name)
    ax[0].set_ylabel("heading (°)")
    ax[2].set_ylabel("rudder (°)")
    ax[2].set_xlabel("mission time (board s)")
    for a in ax:
        a.legend(loc="upper right", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return out


class RunFailed(RuntimeError):
    """The loop ran but its result is not valid (or a process failed); exit status 1."""


def build_parser() -> OneLineParser:
    parser = OneLineParser(prog="auv-closed-loop", description=first_paragraph(__doc__),
                           epilog="Example: auv-closed-loop out/models/pinn_attitude_short.rollout.onnx "
                                  "--mission zigzag --duration 120 --out-dir out/closed_loop")  # fmt: skip
    parser.add_argument("model", nargs="?",
                        help="rollout graph (<name>.rollout.onnx from auv-export); needed for pinn-mppi, else it "
                             "gives the variant and vehicle")  # fmt: skip
    parser.add_argument("--controller", choices=CONTROLLERS, default="pinn-mppi",
                        help="MPPI on the model, MPPI on the simulator itself (the baseline), or the datagen PID")
    parser.add_argument("--compare", action="store_true",
                        help="fly the mission with each controller in turn (pinn-mppi only with a model), each into "
                             "<out-dir>/<controller>, and print one table (and <out-dir>/tracking.png)")
    parser.add_argument("--variant", choices=("6dof", "attitude"),
                        help="check that the model is of this variant (default: the model's metadata says; without "
                             "a model it is needed)")  # fmt: skip
    parser.add_argument("--mission", choices=MISSIONS, default="zigzag", help="what the daemon flies (auv-runtime)")
    parser.add_argument("--duration", type=option_type("mission.duration_s"), default=120.0,
                        help="board seconds of mission (default: 120)")
    parser.add_argument("--real-time", action="store_true",
                        help="run the board at --speed times wall time instead of in lockstep (to measure overruns "
                             "and command latency)")  # fmt: skip
    parser.add_argument("--speed", type=float_arg(0.0, 100.0, lo_open=True), default=10.0,
                        help="board time per wall time with --real-time (lockstep: while nobody is in command)")
    parser.add_argument("--lockstep-deadline", type=float_arg(0.01, 600.0), default=30.0,
                        help="lockstep: wall s a control tick waits for its command (auv-board --lockstep-deadline; "
                             "long, so that the oracle's seconds-long steps on a loaded machine fit)")
    parser.add_argument("--plant-rate", type=float_arg(2.0, 1000.0), default=20.0,
                        help="plant steps per board second, of the board and of the oracle's rollout")
    parser.add_argument("--thrust", type=option_type("mission.thrust"),
                        help="thrust command held by the daemon and the board's initial thrust, in the vehicle's unit "
                             "(default: auv-runtime's, 14/30 of the largest thrust)")
    parser.add_argument("--vehicle", help="the board's vehicle (file or built-in name; default: the model's, from "
                                          "its metadata; needed without a model)")  # fmt: skip
    parser.add_argument("--seed", type=option_type("controller.seed"), default=0,
                        help="seed of MPPI and of the board's noise (default: 0)")  # fmt: skip
    add_options(parser.add_argument_group("auv-runtime's settings, passed on to it (MPPI's to both MPPI controllers; "
                                          "default: auv-runtime's)"), PASSED)  # fmt: skip
    parser.add_argument("--signing-key", help="sign the link with this key file (both processes load it)")
    parser.add_argument("--board-args", default="",
                        help="more auv-board options, one string (e.g. \"--gyro-noise 0.01\")")
    parser.add_argument("--runtime-args", default="", help="more auv-runtime options, one string")
    parser.add_argument("--out-dir", default="out/closed_loop", help="folder for the logs and the plot")
    return parser


def read_rollout_metadata(path: str, want: str | None) -> ModelMetadata:
    _, props = read_metadata(path)
    meta = ModelMetadata.decode(props, path)
    meta.check(Expectation("rollout", want), path)
    return meta


def _last_line(path: Path) -> str:
    lines = [line for line in path.read_text(errors="replace").splitlines() if line.strip()]
    return lines[-1].strip() if lines else ""


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    return run_main(parser.prog, lambda: _run(parser, args), errors=(ValueError, OSError))


@dataclass(frozen=True)
class Flight:
    """What one run flies: the controller, variant, vehicle (and how to name it to the processes), the model."""

    controller: str
    variant: str
    vehicle: Vehicle
    vehicle_spec: str  # a vehicle file or built-in name, or the model (the board reads its metadata)
    model: str | None
    dt_s: float
    horizon: int
    profile: str  # the board's sensor profile: dvl for a model trained on DVL data, else the variant's


def flight_of(args: argparse.Namespace, controller: str) -> Flight:
    """The run's variant, vehicle, dt and horizon: from the model where there is one, else from the options."""
    meta = read_rollout_metadata(args.model, args.variant) if args.model else None
    if meta is None:
        if controller == "pinn-mppi":
            raise ValueError("no model: pinn-mppi flies the exported rollout model (<name>.rollout.onnx); "
                             "--controller oracle-mppi or pid fly without one")  # fmt: skip
        if not args.variant or not args.vehicle:
            raise ValueError(f"--controller {controller} without a model: give --variant and --vehicle")
    vehicle = load_vehicle(args.vehicle) if args.vehicle else meta.vehicle  # type: ignore[union-attr]
    if meta is not None and args.vehicle:
        meta.vehicle.check_same(vehicle, f"--vehicle {args.vehicle}")
    spec = args.vehicle or str(Path(args.model).resolve())
    if controller != "pinn-mppi" and not args.vehicle:  # the runtime needs a vehicle file or name, not a model
        if vehicle.name not in builtin_vehicles() or load_vehicle(vehicle.name).fingerprint() != vehicle.fingerprint():
            raise ValueError(f"the model's vehicle {vehicle.name!r} is not a built-in one: give its file (--vehicle)")
        spec = vehicle.name
    variant = meta.variant if meta is not None else args.variant
    dt_s = meta.dt_s if meta is not None else 1.0
    horizon = (meta.horizon or 10) if meta is not None else 10
    # a model trained on DVL data flies on the board's dvl profile, the baselines beside it too
    trained_on = ((meta.fields.get("dataset") or {}).get("profile") if meta is not None else None)
    profile = "dvl" if trained_on == "dvl" else "field" if variant == "attitude" else "simulation"
    return Flight(controller, variant, vehicle, spec, args.model if controller == "pinn-mppi" else None, dt_s,
                  horizon, profile)  # fmt: skip


def _run(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    try:
        extra_board, extra_runtime = shlex.split(args.board_args), shlex.split(args.runtime_args)
    except ValueError as exc:
        raise ValueError(f"--board-args / --runtime-args: {exc}") from None
    controllers = [c for c in CONTROLLERS if c != "pinn-mppi" or args.model] if args.compare else [args.controller]
    flights = [flight_of(args, c) for c in controllers]
    limits = flights[0].vehicle.actuators
    if args.thrust is None:
        args.thrust = default_thrust(limits)
    elif abs(args.thrust) > limits.thrust_max:
        raise ValueError(f"--thrust {args.thrust:g}: outside the vehicle's range ±{limits.thrust_max:g} "
                         f"{limits.thrust.unit}")  # fmt: skip
    if args.signing_key:
        load_signing_key(args.signing_key)  # both processes load it: refuse a bad key here, in one line
    created = [p for p in [Path(args.out_dir)] + [Path(args.out_dir) / f.controller for f in flights]
               if not p.exists()]  # fmt: skip
    out = check_output_dir(args.out_dir)
    rows, logs, status = [], {}, 0
    try:
        for flight in flights:
            folder = out / flight.controller if args.compare else out
            code, row = fly_checked(parser.prog, args, flight, check_output_dir(folder), extra_board, extra_runtime)
            status = max(status, code)
            if row is not None:
                rows.append({**row, "valid": code == 0})
                if code == 0:
                    logs[flight.controller] = folder / "steps.csv"
        if args.compare:
            print(table(rows))
            if logs:
                f = flights[0]
                plot_compare(logs, out / "tracking.png", f"{f.variant} {args.mission} on {f.vehicle.name}")
                print(f"wrote {out / 'tracking.png'}")
    finally:  # a failed run leaves its files in FOLDER.failed, never an empty folder this run made
        for folder in sorted(created, key=lambda p: -len(p.parts)):
            if folder.is_dir() and not any(folder.iterdir()):
                folder.rmdir()
    return status


TABLE_COLUMNS = ("controller", "samples", "rms_heading_deg", "hold_heading_deg", "hold_heading_true_deg",
                 "overshoot_heading_deg", "settle_heading_s", "rms_pitch_deg", "hold_pitch_deg",
                 "hold_pitch_true_deg", "settle_pitch_s", "rms_depth_m", "hold_depth_m", "hold_depth_true_m",
                 "overshoot_depth_m", "settle_depth_s", "rms_rudder_rate_deg_s", "rms_elevator_rate_deg_s",
                 "step_ms_median", "deadline_misses", "valid")  # fmt: skip


def table(rows: list[dict[str, object]], columns: tuple[str, ...] = TABLE_COLUMNS) -> str:
    """A Markdown table of the runs' figures (those of `columns` that any run has; a figure a run lacks, or None,
    is an empty cell)."""
    cols = [c for c in columns if any(c in r for r in rows)]

    def cell(v: object) -> str:
        return "" if v is None else f"{v:.3g}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(cell(r.get(c)) for c in cols) + " |" for r in rows]
    return "\n".join(lines)


def fly_checked(prog: str, args: argparse.Namespace, flight: Flight, out: Path, extra_board: list[str],
                 extra_runtime: list[str]) -> tuple[int, dict[str, object] | None]:  # fmt: skip
    """One run staged into `out`: its figures printed and its files committed when valid; (exit status, row)."""
    profile = flight.profile
    with StagedDir(out) as stage:
        try:
            summary, board_stats, lat = _fly(args, flight, profile, stage.path, extra_board, extra_runtime)
        except RunFailed as exc:
            kept = stage.keep_as(out.with_name(out.name + ".failed"))
            print(f"{prog}: run failed: {exc} (its files: {kept})", file=sys.stderr)
            return 1, None
        plot(stage.path / "steps.csv", stage.path / "tracking.png",
             f"auv-runtime {flight.controller} ({flight.variant}, {args.mission}) on auv-board ({profile})")
        summary["latency_board_s_median"], summary["latency_board_s_max"] = float(np.median(lat)), float(lat.max())
        print("runtime: " + json.dumps(summary))
        shown = ("state", "board_time_s", "commands_applied", "commands_clamped", "failsafe_entries",
                 "lockstep_ticks", "deadline_misses")  # fmt: skip
        print("board: " + json.dumps({k: board_stats.get(k) for k in shown}))
        row: dict[str, object] = {"controller": flight.controller, "variant": flight.variant,
                                  "vehicle": flight.vehicle.name, "mission": args.mission,
                                  "samples": passed_settings(args).controller.samples
                                  if flight.controller != "pid" else None,
                                  "lockstep": not args.real_time,
                                  **metrics(stage.path / "steps.csv", flight.variant, flight.dt_s,
                                            stage.path / "truth.csv"),
                                  "deadline_misses": board_stats.get("deadline_misses", 0)}  # fmt: skip
        shown_row = {k: None if isinstance(v, float) and not np.isfinite(v) else v for k, v in row.items()}
        print("metrics: " + json.dumps(shown_row))
        # what flew, for the tools that read the folder later (auv-horizon-error checks its model against it)
        (stage.path / "run.json").write_text(json.dumps({**shown_row, "vehicle_fingerprint":
                                                         flight.vehicle.fingerprint(), "seed": args.seed,
                                                         "model": flight.model}, indent=1) + "\n")  # fmt: skip
        why = []
        if board_stats["failsafe_entries"]:
            why.append(f"the board entered failsafe {board_stats['failsafe_entries']} time(s)")
        if board_stats["state"] != "ACTIVE":
            why.append(f"the board ended in {board_stats['state']}")
        # the daemon sends one neutral command after the last step
        if board_stats["commands_applied"] < summary["commands_sent"]:
            why.append(f"{summary['commands_sent'] - board_stats['commands_applied']} command(s) sent but not applied")
        if not args.real_time and board_stats.get("deadline_misses"):
            why.append(f"{board_stats['deadline_misses']} lockstep deadline miss(es): the result depends on timing")
        if summary.get("verdict"):
            why.append(summary["verdict"])
        if why:
            kept = stage.keep_as(out.with_name(out.name + ".failed"))
            print(f"{prog}: verdict: INVALID run: {'; '.join(why)} (its files: {kept}; {out} unchanged)",
                  file=sys.stderr)  # fmt: skip
            return 1, row
        moved = stage.commit()
        print(f"{prog}: verdict: valid run")
        print(f"wrote {', '.join(str(p) for p in moved)}")
    return 0, row


DVL_START_DEPTH_M = 10.0  # the dvl profile's runs start here: the DVL reads nothing near the surface (its blank)


def _fly(args: argparse.Namespace, flight: Flight, profile: str, folder: Path, extra_board: list[str],
         extra_runtime: list[str]) -> tuple[dict, dict, np.ndarray]:  # fmt: skip
    """Run the board and the daemon with their files in `folder`; (daemon summary, board statistics, latencies)."""
    applied, log, board_log = folder / "applied.csv", folder / "steps.csv", folder / "board.log"
    truth = folder / "truth.csv"
    lockstep = not args.real_time
    ticks = args.duration / flight.dt_s + 2
    wall_limit = (ticks * args.lockstep_deadline if lockstep else args.duration / args.speed) + 60.0
    signing = ["--signing-key", str(Path(args.signing_key).resolve())] if args.signing_key else []
    timing = ["--lockstep", "--control-period", str(flight.dt_s), "--lockstep-deadline",
              str(args.lockstep_deadline)] if lockstep else []  # fmt: skip
    board_cmd = [sys.executable, "-m", "tools.board_emulator", "--profile", profile, "--speed", str(args.speed),
                 "--initial-thrust", str(args.thrust), "--log", str(applied), "--truth-log", str(truth),
                 "--seed", str(args.seed),
                 "--vehicle", flight.vehicle_spec, "--plant-rate", str(args.plant_rate), *timing,
                 "--exit-after", str(wall_limit + 30.0), *signing,
                 *(["--initial-depth", str(DVL_START_DEPTH_M)] if profile == "dvl" else []), *extra_board]  # fmt: skip
    common = ["--variant", flight.variant, "--mission", args.mission, "--duration", str(args.duration),
              "--thrust", str(args.thrust), "--seed", str(args.seed), "--log", str(log), *signing,
              *(["--max-overruns", "1"] if lockstep else [])]  # in lockstep the board waits: no overruns  # fmt: skip
    given = overrides_of(args, PASSED)
    mppi = argv_of({k: v for k, v in given.items() if k.startswith("controller.")})
    if flight.controller == "pinn-mppi":
        assert flight.model is not None
        daemon_cmd = [sys.executable, "-m", "runtime.daemon", str(Path(flight.model).resolve()), *common, *mppi,
                      *argv_of({k: v for k, v in given.items() if k.startswith("model.")})]  # fmt: skip
    elif flight.controller == "oracle-mppi":
        # the model gives the oracle's observer the same bound and noise as pinn-mppi's; without one, none
        model = [str(Path(args.model).resolve())] if args.model else ["--disturbance", "off"]
        daemon_cmd = [sys.executable, "-m", "tools.oracle_runtime", *model, *common, *mppi,
                      "--vehicle", flight.vehicle_spec,
                      "--plant-rate", str(args.plant_rate), "--horizon", str(flight.horizon), "--dt",
                      str(flight.dt_s)]  # fmt: skip
    else:
        daemon_cmd = [sys.executable, "-m", "runtime.daemon", "--controller", "pid", *common, "--vehicle",
                      flight.vehicle_spec, "--dt", str(flight.dt_s)]  # fmt: skip
    daemon_cmd += extra_runtime
    with open(board_log, "w") as board_err:
        board = subprocess.Popen(board_cmd, stdout=subprocess.PIPE, stderr=board_err, text=True)
        try:
            assert board.stdout is not None
            if not select.select([board.stdout], [], [], 20.0)[0]:
                raise RunFailed(f"auv-board did not open its pty within 20 s: {_last_line(board_log)}")
            pty = board.stdout.readline().strip()
            if not pty:
                board.wait(timeout=10)
                # the board refused its options or files: bad input, its own line says which
                raise ValueError(f"auv-board: {_last_line(board_log).removeprefix('auv-board: error: ')}")
            daemon_out, daemon_rc, err_tail = _run_daemon([*daemon_cmd, "--port", pty], wall_limit)
        finally:
            if board.poll() is None:
                board.send_signal(signal.SIGTERM)
            try:
                board_out, _ = board.communicate(timeout=20)
            except subprocess.TimeoutExpired:
                board.kill()
                board_out, _ = board.communicate()
    if daemon_rc == 2:
        raise ValueError(f"auv-runtime: {err_tail.removeprefix('auv-runtime: error: ')}")
    lines = [line for line in daemon_out.splitlines() if line.startswith("{")]
    if not lines:
        raise RunFailed(f"auv-runtime exited with status {daemon_rc}: {err_tail}")
    summary = json.loads(lines[-1])
    summary["controller"] = flight.controller
    if daemon_rc != 0:
        summary["verdict"] = err_tail.removeprefix("auv-runtime: verdict: INVALID run: ")
    stats_lines = [line for line in board_out.splitlines() if line.startswith("{")]
    if not stats_lines or not log.is_file():
        raise RunFailed(f"no statistics or step log came back: {_last_line(board_log)}")
    # latency: board time at which each command was applied minus the board time of the state it was computed from
    # (telemetry age + MPPI compute + the line, all scaled by the board's speed; 0 in lockstep)
    with open(log) as fh:
        state_t = np.array([float(r["board_time_s"]) for r in csv.DictReader(fh)])
    applied_t = np.loadtxt(applied, delimiter=",", ndmin=2)[: len(state_t), 0]
    lat = applied_t - state_t[: len(applied_t)] if len(applied_t) else np.array([np.nan])
    return summary, json.loads(stats_lines[-1]), lat


def _run_daemon(cmd: list[str], wall_limit: float) -> tuple[str, int, str]:
    """Run auv-runtime, its status lines passed through to stderr as they come; (stdout, exit status, its last
    stderr line)."""
    daemon = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    tail: list[str] = []

    def forward() -> None:
        assert daemon.stderr is not None
        for line in daemon.stderr:
            tail[:] = [line.strip()]
            sys.stderr.write(line)
            sys.stderr.flush()

    out: list[str] = []

    def collect() -> None:
        assert daemon.stdout is not None
        out.append(daemon.stdout.read())

    readers = [threading.Thread(target=f, daemon=True) for f in (forward, collect)]
    for r in readers:
        r.start()
    try:
        daemon.wait(timeout=wall_limit)
    except subprocess.TimeoutExpired:
        daemon.kill()
        daemon.wait()
        raise RunFailed(f"auv-runtime did not finish within {wall_limit:.0f} s (wall)") from None
    except KeyboardInterrupt:
        daemon.send_signal(signal.SIGINT)
        daemon.wait(timeout=10)
        raise
    for r in readers:
        r.join(timeout=5)
    return "".join(out), daemon.returncode, tail[0] if tail else ""


if __name__ == "__main__":
    sys.exit(main())
