"""auv-horizon-error: the model's forecast error over MPPI's horizon along a flown closed loop.

    auv-horizon-error out/closed_loop out/models/attitude.pt
    auv-horizon-error out/compare/pinn-mppi out/models/6dof.pt --horizon 10 --out out/compare/horizon.json

From every control step of an `auv-closed-loop` run (its `steps.csv` and the board's `truth.csv`; a run of
another variant, or, by its `run.json`, of another vehicle than the model's is refused), the checkpoint
forecasts the next H steps from the plant's true state with the commands the runtime actually sent, and compares
each step ahead with the truth: the RMS and mean error of heading and pitch (°), and of depth (m) for a 6dof
model, per step ahead, over the run and over the hold windows (10–20 s after each heading step). This is the model
error MPPI plans with — without the sensors' noise and without the controller — so the gap between MPPI on the
model and MPPI on the plant itself (oracle-mppi) can be read against it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from export.checkpoint import load_checkpoint
from runtime.core.cli import OneLineParser, atomic_output, check_output_file, first_paragraph, int_arg, run_main
from tools.closed_loop import HOLD_WINDOW_S, STEP_MIN_RAD, read_csv_columns

# truth.csv's columns in the order of each variant's state ([φ θ ψ p q r]; [η, ν])
TRUTH = {"attitude": ("roll_rad", "pitch_rad", "yaw_rad", "roll_rate_rad_s", "pitch_rate_rad_s", "yaw_rate_rad_s"),
         "6dof": ("north_m", "east_m", "depth_m", "roll_rad", "pitch_rad", "yaw_rad", "u_m_s", "v_m_s", "w_m_s",
                  "roll_rate_rad_s", "pitch_rate_rad_s", "yaw_rate_rad_s")}  # fmt: skip
CHANNELS = {"attitude": {"heading": 2, "pitch": 1}, "6dof": {"heading": 5, "pitch": 4, "depth": 2}}


def _truth_states(run: Path, variant: str) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The step log and the true state (n_steps, n) at each step's board time (from truth.csv)."""
    steps, truth = run / "steps.csv", run / "truth.csv"
    for f in (steps, truth):
        if not f.is_file():
            raise ValueError(f"{run}: no {f.name} (a folder auv-closed-loop wrote)")
    d, tr = read_csv_columns(steps), read_csv_columns(truth)
    if not d or not tr:
        raise ValueError(f"{run}: steps.csv or truth.csv is empty")
    flown = "attitude" if "pitch_rad" in d else "6dof"
    if flown != variant:
        raise ValueError(f"{run}: a run of the {flown} variant (steps.csv tracks "
                         f"{'pitch' if flown == 'attitude' else 'depth'}); the model is {variant}")  # fmt: skip
    index = {int(round(t * 1000)): i for i, t in enumerate(tr["board_time_s"])}
    rows = [index.get(int(round(t * 1000))) for t in d["board_time_s"]]
    if any(r is None for r in rows):
        raise ValueError(f"{run}: truth.csv has no sample at some step's board time")
    cols = TRUTH[variant]
    missing = [c for c in cols if c not in tr]
    if missing:
        raise ValueError(f"{run}: truth.csv lacks {', '.join(missing)}, which a {variant} model needs")
    x = np.stack([tr[c][np.asarray(rows)] for c in cols], 1)
    return d, x


def horizon_errors(run: Path, checkpoint: str, horizon: int) -> dict[str, Any]:
    """Per channel: RMS and mean forecast error per step ahead (1 … H), over all steps and over the hold windows."""
    model = load_checkpoint(checkpoint).model.eval()
    variant = model.config.variant
    meta = run / "run.json"  # written by auv-closed-loop: the vehicle the board flew
    if meta.is_file():
        try:
            flew = json.loads(meta.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{meta}: not JSON ({exc.msg}, line {exc.lineno})") from None
        fp = flew.get("vehicle_fingerprint")
        if fp is not None and (fp != model.vehicle.fingerprint() or flew.get("vehicle") != model.vehicle.name):
            raise ValueError(f"{run}: flown by vehicle {flew.get('vehicle')!r} ({fp}), the model {checkpoint} is of "
                             f"{model.vehicle.name!r} ({model.vehicle.fingerprint()})")  # fmt: skip
    d, x_true = _truth_states(run, variant)
    a = np.stack([d["thrust"], d["elevator_rad"], d["rudder_rad"]], 1)
    a_prev = np.vstack([a[:1], a[:-1]])
    n = len(a) - horizon
    if n < 1:
        raise ValueError(f"{run}: {len(a)} steps, fewer than --horizon {horizon} + 1")
    t = d["t_s"][:n]
    ref = d["heading_ref_rad"]
    steps = np.flatnonzero(np.abs((np.diff(ref) + np.pi) % (2 * np.pi) - np.pi) > STEP_MIN_RAD) + 1
    hold = np.zeros(n, dtype=bool)
    for j, i in enumerate(steps):
        end = steps[j + 1] if j + 1 < len(steps) else len(d["t_s"])
        hold |= (t >= d["t_s"][i] + HOLD_WINDOW_S[0]) & (t < d["t_s"][i] + HOLD_WINDOW_S[1]) & \
            (np.arange(n) >= i) & (np.arange(n) < end)  # fmt: skip
    x = torch.as_tensor(x_true[:n], dtype=torch.float32)
    err: dict[str, list[np.ndarray]] = {c: [] for c in CHANNELS[variant]}
    with torch.no_grad():
        for h in range(horizon):
            x = model.step(x, torch.as_tensor(a[h : h + n], dtype=torch.float32),
                           torch.as_tensor(a_prev[h : h + n], dtype=torch.float32))  # fmt: skip
            pred, true = x.numpy().astype(float), x_true[h + 1 : h + 1 + n]
            for c, i in CHANNELS[variant].items():
                e = pred[:, i] - true[:, i]
                err[c].append(np.degrees((e + np.pi) % (2 * np.pi) - np.pi) if c != "depth" else e)
    out: dict[str, Any] = {"run": str(run), "checkpoint": checkpoint, "variant": variant, "horizon": horizon,
                           "starts": n, "hold_starts": int(hold.sum()), "channels": {}}  # fmt: skip
    for c, es in err.items():
        e = np.array(es)  # (H, n)
        out["channels"][c] = {
            "unit": "m" if c == "depth" else "deg",
            "rms": [float(np.sqrt(np.mean(v**2))) for v in e],
            "mean": [float(np.mean(v)) for v in e],
            "rms_hold": [float(np.sqrt(np.mean(v[hold] ** 2))) if hold.any() else None for v in e],
        }
    return out


def main(argv: list[str] | None = None) -> int:
    parser = OneLineParser(prog="auv-horizon-error", description=first_paragraph(__doc__),
                           epilog="Example: auv-horizon-error out/closed_loop out/models/attitude.pt")  # fmt: skip
    parser.add_argument("run", help="a folder auv-closed-loop wrote (steps.csv and truth.csv)")
    parser.add_argument("checkpoint", help="the model's checkpoint (auv-train's .pt; the one exported and flown)")
    parser.add_argument("--horizon", type=int_arg(1, 100), default=10, help="steps ahead (MPPI's H)")
    parser.add_argument("--out", help="also write the figures as JSON to this file (default: none)")
    args = parser.parse_args(argv)
    return run_main(parser.prog, lambda: _run(args))


def _run(args: argparse.Namespace) -> int:
    run = Path(args.run)
    inputs = (args.checkpoint, run / "steps.csv", run / "truth.csv")
    out = check_output_file(args.out, inputs=inputs) if args.out else None
    res = horizon_errors(run, args.checkpoint, args.horizon)
    print(f"{res['variant']} model {args.checkpoint} along {args.run}: {res['starts']} starts "
          f"({res['hold_starts']} in hold windows), from the true state with the commands sent")  # fmt: skip
    print("| channel | " + " | ".join(f"{h + 1}" for h in range(res["horizon"])) + " |")
    print("|---|" + "---|" * res["horizon"])
    for c, v in res["channels"].items():
        fmt = ".3f" if v["unit"] == "m" else ".2f"
        for key, label in (("rms", "RMS"), ("mean", "mean"), ("rms_hold", "RMS in holds")):
            cells = " | ".join("—" if x is None else format(x, fmt) for x in v[key])
            print(f"| {c} {label} ({v['unit']}) | {cells} |")
    if out is not None:
        with atomic_output(out) as tmp:
            tmp.write_text(json.dumps(res, indent=1) + "\n")
        print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
