"""The flight-log chain on the second vehicle, tiny: `auv-board --profile field --vehicle remus100` ↔ `auv-runtime
--controller pid --mission sysid` logged to tlogs → auv-import → auv-train --variant attitude → auv-eval →
auv-export → `auv-runtime` MPPI on that model closing the loop on a board, inside the REMUS limits."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from export.checkpoint import load_checkpoint
from export.export_model import main as export_main
from runtime.core.dataset import load_dataset
from runtime.core.vehicle import builtin
from runtime.onnx_model import ModelMetadata, read_metadata
from tests.board_fixtures import ROOT, BoardProcess, running_board
from tools import evaluate, import_log, train

REMUS = builtin("remus100")
# The flights and the closed loops in lockstep (`auv-board --lockstep`): each 1 s control tick waits for the
# runtime's command, so a loaded machine skips no tick and cuts no segment (paced at 10x wall time the runtime read a
# third of the telemetry and skipped ticks, and the import cut the flights at each 2 s command gap).
FLIGHT_S = 100  # board s per sysid flight (of its first segment: composite sines)
DEPTH_M = 20.0

@contextmanager
def board_at_depth(*args: str) -> Iterator[BoardProcess]:
    """auv-board with its plant started DEPTH_M down and the surface modelled; its command timeout well above a
    runtime's start-up: these flights test the chain, not the failsafe."""
    with running_board("--initial-depth", str(DEPTH_M), "--free-surface", "--failsafe-timeout", "30", *args,
                       exit_after_s=120.0) as board:  # fmt: skip
        yield board


def daemon(*args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "runtime.daemon", *args], capture_output=True, text=True,
                          timeout=timeout_s, cwd=ROOT)  # fmt: skip


def test_sysid_flights_import_train_export_and_fly_mppi_on_the_remus(tmp_path: Path) -> None:
    tlogs = [tmp_path / f"sysid_{k}.tlog" for k in range(2)]
    sent = 0
    with board_at_depth("--profile", "field", "--vehicle", "remus100", "--lockstep") as board:
        for seed, tlog in enumerate(tlogs):  # two flights, two segments: one to train on, one to test
            config = tmp_path / f"sysid_{seed}.toml"
            config.write_text(f"[mission]\nseed = {seed}\n")
            run = daemon("--config", str(config), "--controller", "pid", "--vehicle", "remus100", "--mission",
                         "sysid", "--duration", str(FLIGHT_S), "--port", board.path, "--tlog", str(tlog))  # fmt: skip
            assert run.returncode == 0, run.stderr
            summary = json.loads(run.stdout.splitlines()[-1])
            assert summary["failsafe_entries"] == 0 and summary["steps"] >= 0.9 * FLIGHT_S
            sent += summary["commands_sent"]
        stats = board.stop()
    assert stats["commands_applied"] == sent  # every command the runtimes sent, a step a board second
    assert stats["link"]["tx_dropped"] == 0  # in lockstep the line carries each tick's telemetry whole

    data = tmp_path / "flight.npz"
    assert import_log.main([*map(str, tlogs), "--vehicle", "remus100", "--out", str(data), "--val", "0", "--test",
                            "1", "--min-segment", "40", "--segment-length", "40"]) == 0  # fmt: skip
    ds = load_dataset(data)
    assert ds.vehicle.fingerprint() == REMUS.fingerprint() and ds.profile == "field"
    assert len(ds.header["import"]["segments"]) >= 2 and len(ds.header["split"]["test"]) >= 1
    assert "rates_true" not in ds.arrays and ds.header["import"]["dropped"]["samples"] == {}
    fins = ds.arrays["fins"]
    assert np.abs(fins).max() <= REMUS.actuators.fin_max_rad.max() + 1e-9 and np.ptp(fins[..., 0]) > 0

    ckpt = tmp_path / "flight_attitude.pt"  # one RK4 step per dt (the REMUS's own is 4): 4x less for export to trace
    assert train.main([str(data), "--variant", "attitude", "--out", str(ckpt), "--epochs", "2", "--hidden-layers",
                       "2", "--width", "16", "--steps", "3", "--substeps", "1", "--no-progress"]) == 0  # fmt: skip
    assert load_checkpoint(ckpt).model.vehicle.fingerprint() == REMUS.fingerprint()
    scores = tmp_path / "eval.json"
    assert evaluate.main([str(ckpt), str(data), "--out", str(scores)]) == 0
    r2 = json.loads(scores.read_text())
    assert r2["names"][:3] == ["phi", "theta", "psi"] and len(r2["r2_per_traj"]) == 2
    assert r2["summary_vs_true_rates"] is None  # a tlog carries no true rates
    assert export_main([str(ckpt), "--dataset", str(data), "--out-dir", str(tmp_path), "--horizon", "10"]) == 0
    model = tmp_path / "flight_attitude.rollout.onnx"
    _, props = read_metadata(model)
    assert ModelMetadata.decode(props, str(model)).vehicle.fingerprint() == REMUS.fingerprint()

    log = tmp_path / "mppi.csv"
    limits = REMUS.actuators
    with running_board("--profile", "field", "--vehicle", "remus100", "--lockstep") as board:
        run = daemon(str(model), "--port", board.path, "--mission", "zigzag", "--duration", "10", "--samples", "100",
                     "--log", str(log))  # fmt: skip
        stats = board.stop()
    assert run.returncode == 0, run.stderr
    rows = list(csv.DictReader(open(log)))
    assert len(rows) == 10 and all(r["ok"] == "1" for r in rows)
    cmd = np.array([[float(r["thrust"]), float(r["elevator_rad"]), float(r["rudder_rad"])] for r in rows])
    assert np.abs(cmd[:, 0]).max() <= limits.thrust_max + 1e-9
    assert (np.abs(cmd[:, 1:]) <= limits.fin_max_rad + 1e-9).all()  # ±15° fins, not the micro-AUV's ±40°
    assert (np.abs(np.diff(cmd[:, 1:], axis=0)) <= limits.fin_slew_rad_s + 1e-9).all()  # per 1 s step
    assert stats["commands_applied"] == len(rows) + 1 and stats["failsafe_entries"] == 0


def test_dvl_flights_import_train_a_6dof_model_scored_against_the_truth_and_fly_mppi(tmp_path: Path) -> None:
    """The dvl profile's chain on the micro-AUV: sysid flights on `auv-board --profile dvl` (a DVL's velocities as
    LOCAL_POSITION_NED, the plant's truth logged beside) → auv-import --truth-log → a 6dof model → auv-eval against
    the truth → auv-export → MPPI on the board's dvl profile."""
    tlogs = [tmp_path / f"sysid_{k}.tlog" for k in range(2)]
    truth = tmp_path / "truth.csv"
    with board_at_depth("--profile", "dvl", "--lockstep", "--truth-log", str(truth)) as board:
        for seed, tlog in enumerate(tlogs):
            config = tmp_path / f"sysid_{seed}.toml"
            config.write_text(f"[mission]\nseed = {seed}\n")
            run = daemon("--config", str(config), "--controller", "pid", "--vehicle", "micro_auv", "--mission",
                         "sysid", "--duration", str(FLIGHT_S), "--port", board.path, "--tlog", str(tlog))  # fmt: skip
            assert run.returncode == 0, run.stderr
        board.stop()
    data = tmp_path / "flight.npz"
    truths = [a for _ in tlogs for a in ("--truth-log", str(truth))]
    assert import_log.main([*map(str, tlogs), "--vehicle", "micro_auv", *truths, "--out", str(data), "--val", "0",
                            "--test", "1", "--min-segment", "40", "--segment-length", "40"]) == 0  # fmt: skip
    ds = load_dataset(data, profile="dvl")  # chosen from the logs: they hold the DVL's velocities
    measured, true = ds["nu"][..., :3], ds["nu_true"][..., :3]
    rms = np.sqrt(((measured - true) ** 2).mean((0, 1)))
    assert (rms < 0.01).all() and np.ptp(true[..., 0]) > 0.1, rms  # the DVL's 1 cm/s, through the line fit
    assert np.abs(ds["eta"][..., 2] - ds["eta_true"][..., 2]).max() < 0.1  # depth from the pressure gauge

    ckpt = tmp_path / "flight_6dof.pt"
    assert train.main([str(data), "--variant", "6dof", "--out", str(ckpt), "--epochs", "2", "--hidden-layers", "2",
                       "--width", "16", "--steps", "3", "--substeps", "1", "--no-progress"]) == 0  # fmt: skip
    scores = tmp_path / "eval.json"
    assert evaluate.main([str(ckpt), str(data), "--out", str(scores)]) == 0
    r2 = json.loads(scores.read_text())
    assert r2["names"][6:9] == ["u", "v", "w"] and r2["summary_vs_true_rates"] is not None  # scored against truth
    assert set(r2["measured_against_truth"]) == {"u", "v", "w", "p", "q", "r"}  # the DVL and gyro against truth
    assert r2["measured_against_truth"]["u"] > 0.9  # the DVL's 1 cm/s on a speed that varies by > 0.1 m/s
    assert export_main([str(ckpt), "--dataset", str(data), "--out-dir", str(tmp_path), "--horizon", "10"]) == 0
    model = tmp_path / "flight_6dof.rollout.onnx"
    log = tmp_path / "mppi.csv"
    with board_at_depth("--profile", "dvl", "--lockstep") as board:
        run = daemon(str(model), "--port", board.path, "--mission", "steps", "--duration", "10", "--samples", "100",
                     "--log", str(log))  # fmt: skip
        stats = board.stop()
    assert run.returncode == 0, run.stderr
    rows = list(csv.DictReader(open(log)))
    assert len(rows) >= 9 and all(r["ok"] == "1" for r in rows)
    summary = json.loads(run.stdout.splitlines()[-1])
    assert summary["bad_telemetry"] == 0  # every step had the DVL's velocity (held between its 5 Hz readings)
    assert stats["failsafe_entries"] == 0
