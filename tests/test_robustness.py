"""Robustness tools: perturbed plants are seeded and bounded, the RK4 sub-steps come from the plant's modes, and
the benchmark prints one table."""

from __future__ import annotations

import json

import numpy as np
import pytest

from runtime.core.dataset import Dataset
from runtime.core.vehicle import builtin
from tests.vehicles import MICRO
from tools.bench import robustness as bench
from tools.datagen import GeneratorConfig, generate
from tools.eigen import fewest_stable_substeps
from tools.sim.params import GEOMETRY, perturbed_vehicle
from tools.train import choose_substeps, plant_modes


def test_a_perturbed_plant_moves_every_coefficient_within_30_percent_seeded():
    base = builtin("micro_auv")
    a, b, c = perturbed_vehicle(base, 0), perturbed_vehicle(base, 0), perturbed_vehicle(base, 1)
    assert a == b and a.hydrodynamics != c.hydrodynamics and a.name == "micro_auv-p0"
    assert a.body == base.body and a.actuators.as_dict() == base.actuators.as_dict()
    moved = 0
    for key, value in base.hydrodynamics.items():
        if key in GEOMETRY:
            assert a.hydrodynamics[key] == value
            continue
        ratio = np.asarray(a.hydrodynamics[key], dtype=float) / np.asarray(value, dtype=float)
        assert np.all((0.7 <= ratio) & (ratio <= 1.3)), key
        moved += int(np.any(ratio != 1.0))
    assert moved == len(set(base.hydrodynamics) - GEOMETRY)
    with pytest.raises(ValueError, match="no \\[hydrodynamics\\]"):
        perturbed_vehicle(base.__class__(name="x", description="", body=base.body, actuators=base.actuators), 0)


@pytest.mark.parametrize(("lam", "expected"), [(-0.1, 1), (-2.62 + 0.59j, 2), (-8.94, 4), (+1.0, 1)])
def test_substeps_keep_every_decaying_mode_stable_and_faithful(lam, expected):
    """-2.62 ± 0.59i (the micro-AUV's fastest mode) is stable at 1 sub-step but decays to 87 % where the plant
    decays to 7 %: 2 are taken; -8.94 (REMUS 100) needs 4 to be stable at all; a growing mode sets no bound."""
    lam = np.array([lam, np.conj(lam)])
    m = choose_substeps(lam, 1.0)
    assert m == expected
    assert m >= (fewest_stable_substeps(lam, 1.0) or 1)
    z = lam[lam.real < 0] / m
    r = 1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24
    assert np.all(np.abs(r**m - np.exp(lam[lam.real < 0])) <= 0.1)


def test_plant_modes_from_the_vehicle_file_or_a_linear_fit():
    ds = generate(GeneratorConfig(n_trajectories=3, duration_s=30.0, n_train=2, seed=1), MICRO)
    lam, source = plant_modes(ds)
    assert "vehicle file micro_auv" in source and lam.size == 8 * 60 + 8
    assert choose_substeps(lam, ds.dt_s) == 2
    header = {**ds.header, "vehicle": {**ds.header["vehicle"], "hydrodynamics": None}}
    lam_fit, source = plant_modes(Dataset(header=header, arrays=ds.arrays))
    assert "linear fit" in source and lam_fit.shape == (6,) and np.all(np.isfinite(lam_fit))


def test_bench_prints_one_table(monkeypatch, capsys, tmp_path):
    def tiny(vehicle, seed):
        cfg = GeneratorConfig(n_trajectories=5, duration_s=15.0, n_train=3, n_val=0, seed=seed)
        return {"6dof": generate(cfg, vehicle)}

    monkeypatch.setattr(bench, "datasets", tiny)
    argv = ["--vehicles", "micro_auv", "--plant-variants", "1", "--model-variants", "6dof", "--epochs", "1",
            "--structures", "mlp", "--out", str(tmp_path / "t.md"), "--workers", "1"]  # fmt: skip  # Ray: test_tasks
    assert bench.main(argv) == 0
    out = capsys.readouterr().out
    assert "| micro_auv | as generated | 6dof | mlp | default | 0 | 1 | 2 |" in out and "| micro_auv-p0 | as gen" in out
    assert "2 trainings of 1 epochs" in out and (tmp_path / "t.md").read_text().count("\n") == 4
    assert bench.main(["--ablation", "no-floor", "--vehicles", "micro_auv", "--plant-variants", "0",
                       "--epochs", "1", "--envelope", "--workers", "1"]) == 0  # fmt: skip
    out = capsys.readouterr().out
    for split, structure in (("as generated", "mlp"), ("out of envelope", "fossen")):
        assert f"| micro_auv | {split} | 6dof | {structure} | no-floor | 0 |" in out
    assert "4 trainings of 1 epochs" in out


def test_a_grid_with_rows_resumes_where_it_stopped(monkeypatch, capsys, tmp_path):
    def tiny(vehicle, seed):
        cfg = GeneratorConfig(n_trajectories=5, duration_s=15.0, n_train=3, n_val=0, seed=seed)
        return {"6dof": generate(cfg, vehicle)}

    monkeypatch.setattr(bench, "datasets", tiny)
    rows = tmp_path / "grid.jsonl"
    argv = ["--vehicles", "micro_auv", "--plant-variants", "0", "--model-variants", "6dof", "--epochs", "1",
            "--structures", "mlp", "--rows", str(rows)]  # fmt: skip
    assert bench.main(argv) == 0
    first = capsys.readouterr().out
    assert len(rows.read_text().splitlines()) == 1 and "1 trained in" in first
    trained = []
    cell = json.loads(rows.read_text())
    monkeypatch.setattr(bench, "train_cell", lambda **kw: trained.append(kw) or dict(cell))
    assert bench.main([*argv, "--seeds", "2"]) == 0  # seed 0 is on file: only seed 1 trains
    out = capsys.readouterr().out
    assert [kw["seed"] for kw in trained] == [1] and "1 of 2 cells already in" in out
    assert first.splitlines()[-1] in out  # the finished cell's row, from the file
    trained.clear()
    assert bench.main([*argv, "--seeds", "3", "--no-train"]) == 0  # the table of what is on file, nothing trained
    out = capsys.readouterr().out
    assert trained == [] and "2 of 3 cells in" in out and "1 not trained yet" in out and "2 trainings of" in out
    # a cell made from other data (its data_hash not the generator's dataset's) is trained again
    lines = rows.read_text().splitlines()
    assert all(json.loads(line)["data_hash"] == cell["data_hash"] for line in lines) and len(cell["data_hash"]) == 64
    rows.write_text("\n".join([json.dumps({**json.loads(lines[0]), "data_hash": "0" * 64}), *lines[1:]]) + "\n")
    assert bench.main([*argv, "--seeds", "2", "--no-train"]) == 0
    out = capsys.readouterr().out
    assert "1 cells in" in out and "other data" in out and "left out" in out and "1 of 2 cells in" in out
    assert bench.main([*argv, "--seeds", "2"]) == 0
    assert [kw["seed"] for kw in trained] == [0] and "training them again" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:
        bench.main(["--no-train"])
    assert exc.value.code == 2 and "--no-train: needs --rows" in capsys.readouterr().err
    bad = len(rows.read_text().splitlines()) + 1
    rows.write_text(rows.read_text() + "{not json\n")
    assert bench.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"--rows {rows}: line {bad} is not JSON" in err, err


def test_the_envelope_split_tests_on_the_faster_runs():
    ds = generate(GeneratorConfig(n_trajectories=6, duration_s=10.0, n_train=3, n_val=1, seed=2), MICRO)
    out = bench.envelope_split(ds)
    thrust = ds["action"][..., 0].mean(1)
    split = out.header["split"]
    assert sorted(split["train"] + split["test"]) == list(range(6)) and split["val"] == []
    assert thrust[split["train"]].max() <= thrust[split["test"]].min()
    assert ds.header["split"] != split and out.arrays is ds.arrays
