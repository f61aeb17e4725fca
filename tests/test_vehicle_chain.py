"""The second vehicle through every stage: datagen → train → checkpoint → export → ONNX metadata → auv-runtime and
MPPI limits → auv-board's plant; a model of one vehicle is refused by a runtime or a board set for another."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from export.checkpoint import load_checkpoint
from export.export_model import main as export_main
from runtime.core.vehicle import builtin
from runtime.onnx_model import ModelMetadata, read_metadata
from tests.board_fixtures import ROOT, running_board
from tools import datagen, train


@pytest.fixture(scope="module")
def remus_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("remus")
    data = d / "field.npz"
    assert datagen.main(["--vehicle", "remus100", "--profile", "field", "--trajectories", "4", "--train", "2",
                         "--duration", "30", "--out", str(data), "--no-progress"]) == 0  # fmt: skip
    ckpt = d / "att.pt"  # one RK4 step per dt (the REMUS's own is 4): the structured graph's export traces 4x less
    assert train.main([str(data), "--variant", "attitude", "--out", str(ckpt), "--epochs", "2", "--hidden-layers",
                       "2", "--width", "16", "--steps", "3", "--substeps", "1", "--no-progress"]) == 0  # fmt: skip
    assert export_main([str(ckpt), "--dataset", str(data), "--out-dir", str(d), "--horizon", "10"]) == 0
    return d / "att.rollout.onnx"


def test_the_vehicle_travels_from_the_dataset_to_the_onnx_metadata(remus_model: Path) -> None:
    remus = builtin("remus100")
    ck = load_checkpoint(remus_model.with_name("att.pt"))
    assert ck.model.vehicle.fingerprint() == remus.fingerprint() and ck.dataset["vehicle"] == "remus100"
    _, props = read_metadata(remus_model)
    meta = ModelMetadata.decode(props, str(remus_model))
    assert meta.vehicle.fingerprint() == remus.fingerprint()
    assert json.loads(props["actuators"])["thrust"]["unit"] == "rpm"


def test_runtime_and_board_refuse_another_vehicles_model(remus_model: Path) -> None:
    run = subprocess.run([sys.executable, "-m", "runtime.daemon", str(remus_model), "--vehicle", "micro_auv",
                          "--port", "/dev/null"], capture_output=True, text=True, timeout=60, cwd=ROOT)  # fmt: skip
    assert run.returncode == 2 and run.stderr.count("\n") == 1, run.stderr
    assert "is for vehicle 'remus100'" in run.stderr and "set for 'micro_auv'" in run.stderr
    with running_board("--profile", "field", "--speed", "10") as board:  # the built-in micro-AUV's plant
        run = subprocess.run([sys.executable, "-m", "runtime.daemon", str(remus_model), "--port", board.path,
                              "--duration", "5", "--samples", "50"],
                             capture_output=True, text=True, timeout=60, cwd=ROOT)  # fmt: skip
        stats = board.stop()
    assert run.returncode == 1 and "the board is set for another vehicle" in run.stderr, run.stderr
    assert stats["commands_applied"] <= 1  # at most the neutral command on the way out


def test_mppi_flies_the_second_vehicle_within_its_own_limits(remus_model: Path, tmp_path: Path) -> None:
    log, applied = tmp_path / "steps.csv", tmp_path / "applied.csv"
    remus = builtin("remus100").actuators
    with running_board("--profile", "field", "--speed", "10", "--vehicle", "remus100", "--initial-thrust", "1000",
                       "--log", str(applied)) as board:  # fmt: skip
        run = subprocess.run([sys.executable, "-m", "runtime.daemon", str(remus_model), "--port", board.path,
                              "--duration", "12", "--samples", "100", "--log", str(log)],
                             capture_output=True, text=True, timeout=120, cwd=ROOT)  # fmt: skip
        stats = board.stop()
    assert run.returncode == 0, run.stderr
    rows = list(csv.DictReader(open(log)))
    fins = np.array([[float(r["elevator_rad"]), float(r["rudder_rad"])] for r in rows])
    thrust = np.array([float(r["thrust"]) for r in rows])
    assert np.abs(fins).max() <= remus.fin_max_rad.max() + 1e-9  # ±13.6°, not the micro-AUV's ±40°
    assert np.abs(np.diff(fins, axis=0)).max() <= remus.fin_slew_rad_s.max() * 1.0 + 1e-9
    np.testing.assert_allclose(thrust, math.sqrt(14 / 30) * 1525.0)  # the default: 14/30 of the largest thrust
    summary = json.loads(run.stdout.strip().splitlines()[-1])
    # none while the runtime flew; the board's command timeout (0.3 wall s at --speed 10) may fire once after the
    # final neutral command, while the runtime exits and the test stops the board
    assert stats["commands_applied"] == len(rows) + 1 and summary["failsafe_entries"] == 0
    assert stats["failsafe_entries"] <= 1 and run.stderr.splitlines()[-1].startswith("auv-runtime: verdict: valid run")
