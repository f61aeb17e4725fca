"""The closed loop (mission item 3): `auv-runtime` runs MPPI on an exported rollout graph and drives the emulated
board over a pty, both real processes; plus the loop's handling of bad telemetry, in-process."""

from __future__ import annotations

import csv
import dataclasses
import functools
import json
import math
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch

from export.export_model import ExportConfig, Provenance, export_graph
from export.model import Pinn, PinnConfig
from firmware_bridge.messages import ActuatorCommand, TelemetryRecord
from runtime.config import default_weights
from runtime.core.vehicle import builtin
from runtime.daemon import BoardClock, ControlLimits, LoopSettings, LoopStats, MissionError, run_loop, state_of
from runtime.mppi import Mppi, MppiConfig
from tests.board_fixtures import ROOT, running_board
from tests.test_onnx_model import version_2
from tests.vehicles import MICRO, MICRO_LIMITS

DEG = math.pi / 180


@functools.cache
def _attitude_model_bytes() -> bytes:
    torch.manual_seed(0)
    c = PinnConfig(variant="attitude", hidden_layers=2, width=16)
    pinn = Pinn(c, in_mean=torch.zeros(c.n_in), in_std=torch.ones(c.n_in), out_mean=torch.zeros(c.n_out),
                out_std=torch.full((c.n_out,), 1e-3), vehicle=MICRO).eval()  # fmt: skip
    with tempfile.TemporaryDirectory() as d:
        return export_graph(pinn, "rollout", Path(d) / "att.rollout.onnx", ExportConfig(horizon=10),
                            Provenance()).read_bytes()  # fmt: skip


def attitude_model(tmp_path: Path) -> Path:
    """A small attitude rollout graph with stable, damped dynamics (random weights, small outputs), in tmp_path:
    exported once a test session (it is the same graph every time) and copied."""
    path = tmp_path / "att.rollout.onnx"
    path.write_bytes(_attitude_model_bytes())
    return path


def test_runtime_drives_the_board_over_a_pty(tmp_path: Path) -> None:
    model = attitude_model(tmp_path)
    log, cmd_log = tmp_path / "loop.csv", tmp_path / "applied.csv"
    with running_board("--profile", "field", "--speed", "10", "--initial-thrust", "14", "--log",
                       str(cmd_log)) as board:  # fmt: skip
        # no --variant: the model's metadata says it
        run = subprocess.run([sys.executable, "-m", "runtime.daemon", str(model), "--port", board.path,
                              "--duration", "20", "--samples", "200", "--log", str(log), "--status-every", "5"],
                             capture_output=True, text=True, timeout=120, cwd=ROOT)  # fmt: skip
        board_stats = board.stop()
    assert run.returncode == 0, run.stderr
    status = [line for line in run.stderr.splitlines() if line.startswith("auv-runtime: t ")]
    # every 5 board s, at the first step at or after: a step (1 s here) late on a busy CPU at --speed 10
    times = [float(line.split()[2]) for line in status]
    assert len(times) == 3 and all(0.0 <= t - 5 * k < 1.0 for k, t in enumerate(times, 1)), run.stderr
    assert "0 failed" in status[-1] and "overruns" in status[-1] and "board ACTIVE" in status[-1]
    assert run.stderr.splitlines()[-1].startswith("auv-runtime: verdict: valid run (")
    summary = json.loads(run.stdout.strip().splitlines()[-1])
    assert summary["steps"] >= 19 and summary["failed_steps"] == 0 and summary["bad_telemetry"] == 0, summary
    assert summary["commands_sent"] == summary["steps"] + 1  # every step, then neutral at exit
    assert summary["compute_ms_median"] > 0
    assert 1.0 < summary["board_speed"] < 10.5  # board time over wall time: 10x at most, less on a busy CPU
    rows = list(csv.DictReader(open(log)))
    sent = np.array([[float(r[k]) for k in ("thrust", "elevator_rad", "rudder_rad")] for r in rows])
    # offset-free MPPI by default: the disturbance estimate each step was scored with, within its bound (the
    # model's ν̇ spread, 1e-3), and the trim the action cost was centred on
    d = np.array([[float(r[k]) for k in ("d_p", "d_q", "d_r")] for r in rows])
    assert np.isfinite(d).all() and np.abs(d).max() <= 1e-3 + 1e-9 and np.abs(d[5:]).max() > 0
    assert not d[0].any()  # the first step has no prediction to compare with
    trim = np.array([[float(r[k]) for k in ("elevator_ref_rad", "rudder_ref_rad")] for r in rows])
    assert np.isfinite(trim).all() and np.abs(trim).max() <= builtin("micro_auv").actuators.fin_max_rad.max()
    applied = np.loadtxt(cmd_log, delimiter=",", ndmin=2)[:, 1:]
    # none while the runtime flew (its verdict above); the board's command timeout (3 board s, 0.3 wall s at
    # --speed 10) may fire once after the final neutral command, while the runtime exits and the test stops the board
    assert board_stats["commands_applied"] == summary["commands_sent"] and summary["failsafe_entries"] == 0
    assert board_stats["failsafe_entries"] <= 1
    # what the controller decided is what the board applied (float32 on the wire), the neutral command last
    np.testing.assert_allclose(applied[:-1], sent, atol=1e-6)
    np.testing.assert_allclose(applied[-1], 0.0, atol=1e-9)
    lim = MICRO_LIMITS
    assert np.isfinite(sent).all() and np.abs(sent[:, 1:]).max() <= lim.fin_max_rad.max()
    np.testing.assert_allclose(sent[:, 0], 14.0, atol=1e-6)  # thrust held at --thrust
    assert np.abs(np.diff(sent[:, 1:], axis=0)).max() <= lim.fin_slew_rad_s.max() * 1.0 + 1e-6


def test_runtime_refuses_a_6dof_model_on_a_field_board_and_bad_files(tmp_path: Path) -> None:
    bad = tmp_path / "x.onnx"
    bad.write_bytes(b"not a model")
    run = subprocess.run([sys.executable, "-m", "runtime.daemon", str(bad), "--variant", "attitude", "--port",
                          "/dev/null"], capture_output=True, text=True, timeout=60, cwd=ROOT)  # fmt: skip
    assert run.returncode == 2 and run.stderr.count("\n") == 1 and "x.onnx" in run.stderr
    model = attitude_model(tmp_path)
    run = subprocess.run([sys.executable, "-m", "runtime.daemon", str(model), "--variant", "6dof", "--port",
                          "/dev/null"], capture_output=True, text=True, timeout=60, cwd=ROOT)  # fmt: skip
    assert run.returncode == 2 and "variant" in run.stderr and run.stderr.count("\n") == 1
    run = subprocess.run([sys.executable, "-m", "runtime.daemon", str(model), "--port", "/dev/nonexistent"],
                         capture_output=True, text=True, timeout=60, cwd=ROOT)  # fmt: skip
    assert run.returncode == 2 and run.stderr.count("\n") == 1, run.stderr
    assert "--port /dev/nonexistent: cannot be opened" in run.stderr
    for bad in (["--samples", "0"], ["--duration", "nan"], ["--thrust", "2e6"], ["--seed", "-1"]):
        run = subprocess.run([sys.executable, "-m", "runtime.daemon", str(model), "--port", "/dev/null", *bad],
                             capture_output=True, text=True, timeout=60, cwd=ROOT)  # fmt: skip
        assert run.returncode == 2 and f"{bad[0]} {bad[1]}: expected" in run.stderr, run.stderr
    # a graph of format version 2 (no disturbance input): refused for offset-free control, in one line
    old = version_2(model, tmp_path / "v2.rollout.onnx")
    run = subprocess.run([sys.executable, "-m", "runtime.daemon", str(old), "--port", "/dev/null"],
                         capture_output=True, text=True, timeout=60, cwd=ROOT)  # fmt: skip
    assert run.returncode == 2 and run.stderr.count("\n") == 1, run.stderr
    assert "controller.disturbance: " in run.stderr and "re-export it with auv-export" in run.stderr
    record = TelemetryRecord(0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 5.0, 0.0, 0.0, -9.81)
    with pytest.raises(MissionError, match="6dof model needs position and u, v, w"):
        state_of(record, "6dof")


class StubLink:
    """Records handed out one per poll, board time 1 s apart; commands kept. One record carries a NaN rate."""

    def __init__(self, n: int) -> None:
        self.records = [TelemetryRecord(1000 * i, 0.0, 0.0, 1.0, math.nan if i == 3 else 0.0, 0.0, 0.0, 5.0,
                                        0.0, 0.0, -9.81) for i in range(n)]  # fmt: skip
        self.sent: list[ActuatorCommand] = []

    def read_state(self, timeout_s: float) -> TelemetryRecord:
        return self.records.pop(0)

    def poll(self, max_wait_s: float = 0.0) -> list[TelemetryRecord]:
        return [self.records.pop(0)] if self.records else []

    def send_actuators(self, command: ActuatorCommand) -> bool:
        self.sent.append(command)
        return True


LOOP = LoopSettings(variant="attitude", dt_s=1.0, duration_s=100.0, thrust=12.0)


def test_loop_skips_non_finite_telemetry_and_never_sends_nan() -> None:
    def score(x0, actions, reference, a_prev, w):  # type: ignore[no-untyped-def]
        return (actions[..., 2] ** 2).sum(-1) + (reference[None, :, 2] - x0[2]).sum()

    link = StubLink(8)
    ctl = Mppi(score, 10, default_weights("attitude", MICRO_LIMITS), 1.0, MICRO_LIMITS, config=MppiConfig(samples=16))
    n = len(link.records)
    stats = run_loop(link, ctl, "zigzag", LOOP, stop=lambda: not link.records)  # type: ignore[arg-type]
    # record 0 starts the mission clock (its tick is taken by record 1, one board second later, counted as skipped);
    # record 3's NaN rate is never fed to the controller, and nothing is sent for it
    assert stats.bad_telemetry == 1 and stats.skipped_ticks == 1 and stats.steps == n - 2
    assert len(link.sent) == stats.steps and all(c.is_finite() for c in link.sent)


def score_fins(x0, actions, reference, a_prev, w):  # type: ignore[no-untyped-def]
    return (actions[..., 2] ** 2).sum(-1)


def test_loop_stops_when_telemetry_stops_or_the_board_restarts() -> None:
    ctl = Mppi(score_fins, 10, default_weights("attitude", MICRO_LIMITS), 1.0, MICRO_LIMITS,
               config=MppiConfig(samples=8))  # fmt: skip
    link = StubLink(3)  # then silence: the line is lost
    with pytest.raises(MissionError, match="no telemetry for 0.2 s"):
        run_loop(link, ctl, "zigzag", dataclasses.replace(LOOP, telemetry_timeout_s=0.2),  # type: ignore[arg-type]
                 stop=lambda: False)  # fmt: skip
    link = StubLink(5)
    link.records[3] = TelemetryRecord(500, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 5.0, 0.0, 0.0, -9.81)  # clock went back
    with pytest.raises(MissionError, match="board time went back from 2.00 s to 0.50 s"):
        run_loop(link, ctl, "zigzag", LOOP, stop=lambda: False)  # type: ignore[arg-type]


def test_runtime_signs_its_commands_when_the_board_requires_it(tmp_path: Path) -> None:
    import secrets

    model = attitude_model(tmp_path)
    key = tmp_path / "link.key"
    key.write_text(secrets.token_hex(32) + "\n")
    daemon = [sys.executable, "-m", "runtime.daemon", str(model), "--variant", "attitude", "--duration", "5",
              "--samples", "50"]  # fmt: skip
    for signed in (True, False):
        with running_board("--profile", "field", "--speed", "5", "--signing-key", str(key)) as board:
            run = subprocess.run([*daemon, "--port", board.path, *(["--signing-key", str(key)] if signed else [])],
                                 capture_output=True, text=True, timeout=120, cwd=ROOT)  # fmt: skip
            stats = board.stop()
        sent = json.loads(run.stdout.strip().splitlines()[-1])["commands_sent"]
        if signed:
            assert run.returncode == 0, run.stderr
            assert stats["commands_applied"] == sent and stats["link"]["unsigned_rejected"] == 0
        else:  # an unsigned runtime moves nothing on a signing board, and says its run is invalid
            assert stats["commands_applied"] == 0 and stats["link"]["unsigned_rejected"] >= sent
            assert run.returncode == 1 and "never reported applying a command" in run.stderr.splitlines()[-1]
    # a signing runtime on an unsigned board: it says signing, not "the board does not say which vehicle"
    with running_board("--profile", "field", "--speed", "10") as board:
        run = subprocess.run([*daemon, "--port", board.path, "--signing-key", str(key)], capture_output=True,
                             text=True, timeout=120, cwd=ROOT)  # fmt: skip
        stats = board.stop()
    assert run.returncode == 1 and stats["commands_applied"] <= 1, run.stderr  # the neutral command on exit only
    assert "signing: every frame from the board is unsigned" in run.stderr and "which vehicle" not in run.stderr


def test_the_step_log_survives_a_sigkill(tmp_path: Path) -> None:
    """The step CSV is flushed at every step: a daemon killed mid-mission leaves a readable log of its steps."""
    import signal
    import time

    model = attitude_model(tmp_path)
    log = tmp_path / "steps.csv"
    with running_board("--profile", "field", "--speed", "10", "--initial-thrust", "14") as board:
        daemon = subprocess.Popen([sys.executable, "-m", "runtime.daemon", str(model), "--port", board.path,
                                   "--duration", "100", "--samples", "50", "--log", str(log)],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT)  # fmt: skip
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and (not log.exists() or log.read_text().count("\n") < 6):
            time.sleep(0.1)
        daemon.send_signal(signal.SIGKILL)
        daemon.wait(timeout=10)
        board.stop()
    rows = list(csv.DictReader(open(log)))
    assert 5 <= len(rows) < 99, len(rows)
    assert all(r["heading_rad"] and r["pitch_rad_ref"] and r["compute_ms"] for r in rows)  # every row complete
    t = [float(r["t_s"]) for r in rows]
    assert t == sorted(t) and t[-1] < 100


def test_closed_loop_writes_a_valid_run_and_keeps_it_through_an_invalid_one(tmp_path: Path) -> None:
    """auv-closed-loop end to end, from the caller's folder with relative paths: a valid run fills --out-dir; an
    invalid one (an unsigned runtime on a signing board: nothing applied) exits 1 with a verdict, leaves the folder
    byte-identical and its own files in <out-dir>.failed; a board that refuses its options is bad input (2),
    with the board's own line."""
    import secrets

    model = attitude_model(tmp_path)
    (tmp_path / "link.key").write_text(secrets.token_hex(32) + "\n")
    cmd = [sys.executable, "-m", "tools.closed_loop", model.name, "--duration", "12", "--samples", "50",
           "--out-dir", "cl"]  # fmt: skip
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    assert "auv-closed-loop: verdict: valid run" in run.stdout and "auv-runtime: t " in run.stderr
    out = tmp_path / "cl"
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert sorted(before) == ["applied.csv", "board.log", "run.json", "steps.csv", "tracking.png", "truth.csv"]
    # (its first tick waits for a command that never comes: for 1 s, not the default 30)
    run = subprocess.run([*cmd, "--lockstep-deadline", "1", "--board-args", "--signing-key link.key"],
                         capture_output=True, text=True, timeout=120, cwd=tmp_path)  # fmt: skip
    assert run.returncode == 1 and "verdict: INVALID run" in run.stderr, run.stderr
    assert "the board never reported applying a command" in run.stderr
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert (tmp_path / "cl.failed" / "steps.csv").is_file()
    run = subprocess.run([*cmd, "--board-args", "--seed -1"], capture_output=True, text=True, timeout=120,
                         cwd=tmp_path)  # fmt: skip
    assert run.returncode == 2 and "--seed -1" in run.stderr and run.stderr.count("\n") == 1, run.stderr
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    # a runtime that refuses its options, into a new folder: no empty folder left behind
    new = [*cmd[:-1], "cl_new", "--runtime-args", "--samples 0"]
    run = subprocess.run(new, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert run.returncode != 0 and "--samples 0" in run.stderr, run.stderr
    assert not (tmp_path / "cl_new").exists()


def test_control_lost_when_the_attitude_leaves_its_envelope_or_an_error_lasts() -> None:
    limits = ControlLimits(attitude_rad=math.radians(60), heading_rad=math.radians(45), depth_m=2.0, after_s=30.0)
    ok = np.zeros(12)
    stats = LoopStats()
    for t in range(100):  # a heading error beyond 45° for 29 s, then back: a turn, not a loss
        stats.track(float(t), ok, "6dof", math.radians(50 if 10 <= t < 39 else 5), 0.5, limits)
    assert not stats.control_lost and not stats.verdict(1.0)
    for t in range(100, 140):  # depth 3 m off for 30 s: lost, said once with when
        stats.track(float(t), ok, "6dof", 0.0, 3.0, limits)
    assert stats.control_lost == "control lost: depth error beyond 2 m for 30 s from t = 100 s"
    assert stats.control_lost in stats.verdict(1.0) and "CONTROL LOST" in stats.status_line(140.0, "ACTIVE")
    tumbling = LoopStats()
    x = np.zeros(6)
    x[1] = math.radians(75)  # attitude layout: pitch
    tumbling.track(12.0, x, "attitude", 0.0, math.nan, limits)
    assert tumbling.control_lost == "control lost at t = 12 s: |pitch| 75° beyond 60°"
    assert tumbling.as_dict()["control_lost"] == tumbling.control_lost and LoopStats().as_dict()["control_lost"] is None


def test_the_board_clock_ticks_once_per_step_and_counts_the_missed_ones() -> None:
    clock = BoardClock(10.0, 1.0)
    assert clock.due(10.0) and clock.tick(10.0) == 0 and clock.next_tick == 11.0
    assert not clock.due(10.5) and clock.due(11.0 - 1e-9)  # board times are sums of float steps: a slack
    assert clock.tick(11.0) == 0
    assert clock.tick(14.6) == 2 and clock.next_tick == 15.0  # ticks 12 and 13 were missed, 14 is taken late
