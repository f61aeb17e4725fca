"""The closed loop's baselines (`auv-closed-loop --controller oracle-mppi | pid`) and its control-quality figures."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from firmware_bridge.board import ActuatorDrive
from firmware_bridge.messages import ActuatorCommand
from runtime.config import default_weights
from runtime.core.vehicle import builtin, load_vehicle
from runtime.daemon import STEP_LOG_FIELDS
from runtime.mppi import Mppi, MppiConfig
from tests.board_fixtures import ROOT
from tests.vehicles import MICRO
from tools.closed_loop import metrics, read_csv_columns, true_states
from tools.oracle_runtime import OracleScore
from tools.sim.simulator import Simulator

DEG = math.pi / 180


def test_the_oracle_rolls_out_what_the_board_would_fly() -> None:
    """Through the board's slew drive (held over a plant step, then moved on) and the simulator at its plant step."""
    vehicle = load_vehicle("micro_auv")
    lim = vehicle.actuators
    sim = Simulator.for_vehicle(vehicle, dt_plant_s=0.05)
    oracle = OracleScore(sim, "6dof", 1.0, lim)
    rng = np.random.default_rng(1)
    actions = np.zeros((2, 4, 3))
    actions[:, :, 0] = 14.0
    actions[:, :, 1:] = np.clip(np.cumsum(rng.normal(0, 5 * DEG, (2, 4, 2)), 1), -0.5, 0.5)
    a_prev = np.array([14.0, 0.0, 0.0])
    s0 = sim.initial_state(1, u_m_s=1.2, thrust_n=14.0)
    got = oracle.rollout(s0[0, :12], actions, a_prev)
    for k in range(2):
        s, drive = s0.copy(), ActuatorDrive(lim)
        drive.set_target(ActuatorCommand(*a_prev), 0.0)
        drive.update(10.0)  # the previous target reached
        t, held = 10.0, np.array([drive.output.as_tuple()])
        for i in range(4):
            drive.set_target(ActuatorCommand(*actions[k, i]), t)
            for _ in range(20):
                s = sim.step(s, held)
                t += 0.05
                held = np.array([drive.update(t).as_tuple()])
            np.testing.assert_allclose(got[k, i], s[0, :12], rtol=1e-9, atol=1e-9)


def test_oracle_mppi_holds_a_heading_step_on_the_simulator() -> None:
    """MPPI scoring with the plant itself, flown in-process on the same plant (true state): a 20° step is held."""
    vehicle = load_vehicle("micro_auv")
    lim = vehicle.actuators
    sim = Simulator.for_vehicle(vehicle)
    mppi = Mppi(OracleScore(sim, "6dof", 1.0, lim), 10, default_weights("6dof", lim), 1.0, lim,
                MppiConfig(samples=64, noise_std=(0.0, 6 * DEG, 6 * DEG)))  # fmt: skip
    s = sim.initial_state(1, u_m_s=1.2, thrust_n=14.0)
    mppi.reset(np.array([14.0, 0.0, 0.0]))
    err = []
    for _ in range(30):
        ref = np.repeat(s[0, :12][None], 10, 0)
        ref[:, 5], ref[:, 3:5], ref[:, 9:12] = 20 * DEG, 0.0, 0.0
        mppi.hold_thrust(np.full(10, 14.0))
        step = mppi.command(s[0, :12], ref)
        assert step.ok and np.abs(step.action[1:]).max() <= lim.fin_max_rad.max() + 1e-12
        s, valid = sim.advance(s, step.action[None], 1.0)
        assert valid[0]
        err.append(math.remainder(20 * DEG - s[0, 5], 2 * math.pi))
    assert abs(np.mean(err[-10:])) < 1.5 * DEG and np.abs(err[-10:]).max() < 3 * DEG, np.degrees(err)


def test_metrics_of_a_known_step_log(tmp_path: Path) -> None:
    """RMS, the hold error 10-20 s after each step, the overshoot past the new reference, the fin rate."""
    t = np.arange(60.0)
    ref = np.where(t < 30, 0.0, 20 * DEG)
    psi = np.where(t < 30, 1 * DEG, 20 * DEG + np.where(t < 35, 4 * DEG, 0.5 * DEG))  # overshoot 4°, hold 0.5°
    rudder = np.where(np.arange(60) % 2 == 0, 0.0, 2 * DEG)  # 2° change every 1 s step
    log = tmp_path / "steps.csv"
    with open(log, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow([{"second_ref": "pitch_rad_ref", "second": "pitch_rad"}.get(f, f) for f in STEP_LOG_FIELDS])
        for i in range(60):
            row = {"t_s": t[i], "board_time_s": t[i], "heading_ref_rad": ref[i], "heading_rad": psi[i],
                   "second_ref": 0.0, "second": 0.0, "thrust": 14.0, "elevator_rad": 0.0, "rudder_rad": rudder[i],
                   "cost_min": 0.0, "effective_samples": 1.0, "compute_ms": 2.0, "ok": 1.0}  # fmt: skip
            w.writerow([row[k] for k in STEP_LOG_FIELDS])
    m = metrics(log, "attitude", 1.0)
    expected_rms = math.sqrt((30 * 1**2 + 5 * 4**2 + 25 * 0.5**2) / 60)
    assert math.isclose(m["rms_heading_deg"], expected_rms, rel_tol=1e-9)
    assert math.isclose(m["hold_heading_deg"], 0.5, rel_tol=1e-9)
    assert math.isclose(m["overshoot_heading_deg"], 4.0, rel_tol=1e-9)
    assert m["settle_heading_s"] == 5.0  # within max(10 % of the 20° step, 1°) from t = 35 s on
    assert math.isclose(m["rms_rudder_rate_deg_s"], 2.0, rel_tol=1e-9) and m["rms_pitch_deg"] == 0.0
    assert m["step_ms_median"] == 2.0 and "hold_heading_true_deg" not in m
    # the board's truth log: the true heading 0.2° nearer the reference than the measured one during the hold,
    # one sample missing (skipped, not counted as an error)
    truth = tmp_path / "truth.csv"
    with open(truth, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["board_time_s", "roll_rad", "pitch_rad", "yaw_rad", "depth_m"])
        for i in range(60):
            if i != 45:
                w.writerow([t[i], 0.0, 0.0, psi[i] - (0.2 * DEG if t[i] >= 35 else 0.0), 0.0])
    m = metrics(log, "attitude", 1.0, truth)
    assert math.isclose(m["hold_heading_true_deg"], 0.3, rel_tol=1e-9)
    assert math.isclose(m["hold_heading_deg"], 0.5, rel_tol=1e-9) and m["rms_pitch_true_deg"] == 0.0


def _closed_loop(tmp_path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "tools.closed_loop", *args, "--out-dir", str(tmp_path / "cl")],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)  # fmt: skip


def test_the_baselines_fly_without_a_model_and_say_what_they_need(tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    run = _closed_loop(tmp_path, "--controller", "pid", "--variant", "attitude", "--vehicle", "micro_auv",
                       "--duration", "8")  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert "verdict: valid run" in run.stdout and '"controller": "pid"' in run.stdout
    # the truth log is the plant before the sensors: the measured heading differs from it by the field profile's
    # 0.5° heading noise
    m = json.loads(next(line for line in run.stdout.splitlines() if line.startswith("metrics: "))[9:])
    assert m["rms_heading_true_deg"] > 0 and m["rms_pitch_true_deg"] > 0
    steps = read_csv_columns(tmp_path / "cl" / "steps.csv")
    true = true_states(steps, tmp_path / "cl" / "truth.csv")
    diff = np.degrees((steps["heading_rad"] - true["heading_rad"] + np.pi) % (2 * np.pi) - np.pi)
    assert np.isfinite(diff).all() and 0.3 < float(np.std(diff)) < 0.8, diff
    # auv-horizon-error: a model's forecast error over the horizon along this run, from the true state
    import torch

    from export.checkpoint import save_checkpoint
    from export.model import Pinn, PinnConfig
    from tools import horizon_error

    torch.manual_seed(0)
    ckpt = save_checkpoint(tmp_path / "m.pt", Pinn(PinnConfig(variant="attitude", hidden_layers=1, width=8),
                                                   vehicle=MICRO),
                           dataset={}, train_config={}, epoch=0)  # fmt: skip
    out = tmp_path / "h.json"
    assert horizon_error.main([str(tmp_path / "cl"), str(ckpt), "--horizon", "3", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["horizon"] == 3 and res["starts"] == len(steps["t_s"]) - 3 and res["hold_starts"] == 0
    head = res["channels"]["heading"]
    assert len(head["rms"]) == 3 and all(np.isfinite(head["rms"])) and head["rms_hold"] == [None] * 3
    # a model of another variant, or (by the run.json auv-closed-loop wrote) of another vehicle: refused in one line
    flew = json.loads((tmp_path / "cl" / "run.json").read_text())
    assert flew["vehicle"] == "micro_auv" and flew["controller"] == "pid" and flew["seed"] == 0
    six = save_checkpoint(tmp_path / "six.pt", Pinn(PinnConfig(variant="6dof", hidden_layers=1, width=8),
                                                    vehicle=MICRO),
                          dataset={}, train_config={}, epoch=0)  # fmt: skip
    remus = save_checkpoint(tmp_path / "remus.pt", Pinn(PinnConfig(variant="attitude", hidden_layers=1, width=8),
                                                        vehicle=builtin("remus100")), dataset={}, train_config={},
                            epoch=0)  # fmt: skip
    capsys.readouterr()
    for other, said in ((six, "a run of the attitude variant (steps.csv tracks pitch); the model is 6dof"),
                        (remus, "flown by vehicle 'micro_auv'")):  # fmt: skip
        assert horizon_error.main([str(tmp_path / "cl"), str(other)]) == 2
        err = capsys.readouterr().err
        assert said in err and err.count("\n") == 1, err
    kept, steps_csv = ckpt.read_bytes(), (tmp_path / "cl" / "steps.csv").read_bytes()
    for given in (ckpt, tmp_path / "cl" / "steps.csv"):  # an input as the output: refused, kept
        assert horizon_error.main([str(tmp_path / "cl"), str(ckpt), "--out", str(given)]) == 2
    assert ckpt.read_bytes() == kept and (tmp_path / "cl" / "steps.csv").read_bytes() == steps_csv
    lines = steps_csv.decode().splitlines(keepends=True)
    cut, text = tmp_path / "cut", tmp_path / "text"
    for folder, body in ((cut, "".join(lines[:3]) + lines[3][: len(lines[3]) // 2]),
                         (text, "".join(lines[:2]) + lines[2].replace(lines[2].split(",")[1], "abc", 1)
                          + "".join(lines[3:]))):  # fmt: skip
        folder.mkdir()
        (folder / "steps.csv").write_text(body)
        (folder / "truth.csv").write_bytes((tmp_path / "cl" / "truth.csv").read_bytes())
    capsys.readouterr()
    assert horizon_error.main([str(cut), str(ckpt)]) == 2
    assert "steps.csv line 4: " in capsys.readouterr().err
    assert horizon_error.main([str(text), str(ckpt)]) == 2
    err = capsys.readouterr().err
    assert "steps.csv line 3: column " in err and "'abc' is not a number" in err and err.count("\n") == 1
    (tmp_path / "cl" / "truth.csv").unlink()
    assert horizon_error.main([str(tmp_path / "cl"), str(ckpt)]) == 2
    run = _closed_loop(tmp_path, "--controller", "oracle-mppi", "--variant", "attitude", "--vehicle", "micro_auv",
                       "--duration", "4", "--samples", "20")  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert '"controller": "oracle-mppi"' in run.stdout and '"deadline_misses": 0' in run.stdout
    for args, said in ((("--controller", "pid"), "--controller pid without a model: give --variant and --vehicle"),
                       ((), "no model: pinn-mppi flies the exported rollout model")):  # fmt: skip
        run = _closed_loop(tmp_path, *args)
        assert run.returncode == 2 and said in run.stderr and run.stderr.count("\n") == 1, run.stderr


def test_bench_mppi_sweeps_k_in_lockstep_and_writes_its_table_and_plot(tmp_path: Path) -> None:
    from tests.test_runtime_loop import attitude_model

    model = attitude_model(tmp_path)
    out = tmp_path / "bm"
    run = subprocess.run([sys.executable, "-m", "tools.bench.mppi", str(model), "--controllers", "pinn-mppi",
                          "--sampling", "plain", "antithetic", "--samples", "20", "40", "--duration", "6",
                          "--out-dir", str(out)], capture_output=True, text=True, timeout=300, cwd=ROOT)  # fmt: skip
    assert run.returncode == 0, run.stderr
    rows = [line for line in run.stdout.splitlines() if line.startswith("| pid") or line.startswith("| pinn-mppi")]
    assert len(rows) == 2 * 5, run.stdout  # pid, then 2 samplings x 2 K, each printed as it ends and in the table
    table = (out / "mppi_k.md").read_text()
    assert "hold_heading_true_deg" in table and "| pinn-mppi | antithetic | 0.5 | 0 | 40 | 1 |" in table, table
    assert (out / "mppi_k.png").stat().st_size > 10_000
    assert sorted(p.name for p in (out / "runs").iterdir()) == [
        "pid-s0", "pinn-mppi-antithetic-l0.5-b0-k20-s0", "pinn-mppi-antithetic-l0.5-b0-k40-s0",
        "pinn-mppi-plain-l0.5-b0-k20-s0", "pinn-mppi-plain-l0.5-b0-k40-s0"]  # fmt: skip
    # a file that is not a model: one line, exit 2, and no empty output folder left behind
    text = tmp_path / "text.onnx"
    text.write_text("not a model\n")
    run = subprocess.run([sys.executable, "-m", "tools.bench.mppi", str(text), "--out-dir", str(tmp_path / "none")],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)  # fmt: skip
    assert run.returncode == 2 and "text.onnx: not a readable ONNX model" in run.stderr, run.stderr
    assert not (tmp_path / "none").exists()
