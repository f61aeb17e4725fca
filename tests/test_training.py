"""Multi-step training: the loss falls, resume continues, bad data and bad settings are refused in one line."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from export.checkpoint import CheckpointError, load_checkpoint
from export.model import PinnConfig
from export.training import TrainConfig, TrainConfigError, Trainer, TrainingDataError, trajectories
from runtime.dataset import Dataset, save_dataset
from tools import train as train_cli
from tools.datagen import GeneratorConfig, generate

SMALL = PinnConfig(hidden_layers=2, width=16)


@pytest.fixture(scope="module")
def sim_ds():
    return generate(GeneratorConfig(n_trajectories=3, duration_s=40.0, n_train=2, seed=5))


@pytest.fixture(scope="module")
def field_ds():
    return generate(GeneratorConfig(profile="field", n_trajectories=3, duration_s=30.0, n_train=2, seed=5))


def test_tiny_training_run_lowers_the_loss(sim_ds, tmp_path):
    torch.set_num_threads(1)
    tc = TrainConfig(steps=3, epochs=30, batch_size=32, lr=3e-3, seed=0)
    res = Trainer(SMALL, tc, sim_ds).run(tmp_path / "m.pt", progress=False)
    losses = [h["loss"] for h in res.history]
    assert len(losses) == 30 and all(np.isfinite(losses))
    assert losses[-1] < 0.7 * losses[0]
    ck = load_checkpoint(tmp_path / "m.pt", variant="6dof")
    assert ck.epoch == 30 and ck.dataset["sha256"] == sim_ds.content_sha256
    assert ck.optimizer_state is not None and len(ck.history) == 30


def test_training_is_seeded(sim_ds):
    tc = TrainConfig(steps=2, epochs=2, batch_size=64, seed=7)
    a = Trainer(SMALL, tc, sim_ds).run(progress=False).history
    b = Trainer(SMALL, tc, sim_ds).run(progress=False).history
    assert [h["loss"] for h in a] == [h["loss"] for h in b]


def test_resume_continues_where_it_stopped(sim_ds, tmp_path):
    tc = TrainConfig(steps=2, epochs=4, batch_size=64, seed=1, schedule="constant")  # cosine depends on epochs
    full = Trainer(SMALL, tc, sim_ds).run(progress=False).history
    half = dataclasses.replace(tc, epochs=2)
    Trainer(SMALL, half, sim_ds).run(tmp_path / "h.pt", progress=False)
    resumed = Trainer(SMALL, tc, sim_ds, resume=load_checkpoint(tmp_path / "h.pt")).run(progress=False).history
    assert len(resumed) == 4
    np.testing.assert_allclose([h["loss"] for h in resumed], [h["loss"] for h in full], rtol=1e-5)


def test_resume_refuses_other_dataset_or_variant(sim_ds, field_ds, tmp_path):
    tc = TrainConfig(steps=2, epochs=1, batch_size=64)
    Trainer(SMALL, tc, sim_ds).run(tmp_path / "m.pt", progress=False)
    ck = load_checkpoint(tmp_path / "m.pt")
    other = generate(GeneratorConfig(n_trajectories=3, duration_s=40.0, n_train=2, seed=6))
    with pytest.raises(CheckpointError, match="trained on dataset"):
        Trainer(SMALL, tc, other, resume=ck)
    with pytest.raises(CheckpointError, match="'6dof' model"):
        Trainer(PinnConfig(variant="attitude"), tc, field_ds, resume=ck)


def test_attitude_variant_trains_on_field_data(field_ds):
    tc = TrainConfig(steps=3, epochs=6, batch_size=32, lr=3e-3)
    res = Trainer(dataclasses.replace(SMALL, variant="attitude"), tc, field_ds).run(progress=False)
    assert res.history[-1]["loss"] < res.history[0]["loss"]


def test_wrong_variant_and_nan_dataset_refused(sim_ds, field_ds):
    with pytest.raises(TrainingDataError, match="'6dof' model needs a 'simulation'"):
        trajectories(field_ds, "train", "6dof")
    arrays = {k: v.copy() for k, v in sim_ds.arrays.items()}
    arrays["nu"][0, 5, 2] = np.nan
    bad = Dataset(header=sim_ds.header, arrays=arrays)  # bypasses load_dataset's own check on purpose
    with pytest.raises(TrainingDataError) as exc:
        trajectories(bad, "train", "6dof")
    assert "non-finite" in str(exc.value) and "\n" not in str(exc.value)


def test_train_config_validated():
    for bad in ({"steps": 0}, {"lr": -1.0}, {"schedule": "warp"}, {"w_phys": float("nan")}):
        with pytest.raises(TrainConfigError) as exc:
            TrainConfig(**bad)
        assert next(iter(bad)) in str(exc.value)
    assert TrainConfig.paper().lr == 1e-4 and TrainConfig.paper().batch_size == 128
    assert TrainConfig.paper().epochs == 10_000 and TrainConfig.paper().steps == 7


def test_cli_one_line_errors(sim_ds, field_ds, tmp_path, capsys):
    field_path = save_dataset(field_ds, tmp_path / "field.npz")
    assert train_cli.main([str(field_path), "--out", str(tmp_path / "x.pt"), "--variant", "6dof"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("auv-train: error:") and "\n" not in err and "simulation" in err
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(b"\x00" * 64)
    assert train_cli.main([str(corrupt), "--out", str(tmp_path / "x.pt")]) == 2
    assert "\n" not in capsys.readouterr().err.strip()
    arrays = {k: v.copy() for k, v in sim_ds.arrays.items()}
    arrays["nu_dot"][1, 3, 0] = np.inf
    nan_path = save_dataset(Dataset(header=sim_ds.header, arrays=arrays), tmp_path / "nan.npz")
    assert train_cli.main([str(nan_path), "--out", str(tmp_path / "x.pt")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "non-finite" in err and "nu_dot" in err
    with pytest.raises(SystemExit) as exc:
        train_cli.main([str(field_path), "--out", "x.pt", "--width", "abc"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "abc" in err


def test_the_best_validation_epoch_is_kept(sim_ds, tmp_path):
    """The monitor's selection score picks the weights saved: here epoch 2 of 4 scores best."""
    tc = TrainConfig(steps=2, epochs=4, batch_size=64, seed=2)
    seen = {}

    def monitor(model, epoch):
        seen[epoch] = {k: v.clone() for k, v in model.state_dict().items()}
        return {"probe": float(epoch)}, False, -abs(epoch - 2.0)

    res = Trainer(SMALL, tc, sim_ds).run(tmp_path / "m.pt", monitor=monitor, monitor_every=1, progress=False)
    assert sorted(seen) == [1, 2, 3, 4] and res.epochs_done == 4
    assert res.selection["epoch"] == 2 and res.selection["split"] == "val"
    assert any((seen[2][k] != seen[4][k]).any() for k in seen[2]), "training moved the weights after epoch 2"
    ck = load_checkpoint(tmp_path / "m.pt")
    for k, v in ck.model.state_dict().items():
        torch.testing.assert_close(v, seen[2][k], rtol=0, atol=0)
    assert ck.selection["epoch"] == 2 and ck.epoch == 4
    last = load_checkpoint(tmp_path / "m.last.pt")  # the last epoch, to resume from
    assert last.epoch == 4 and last.selection == {}
    for k, v in last.model.state_dict().items():
        torch.testing.assert_close(v, seen[4][k], rtol=0, atol=0)


def test_a_diverged_validation_forecast_never_selects(sim_ds):
    tc = TrainConfig(steps=2, epochs=3, batch_size=64, seed=2)
    scores = {1: float("-inf"), 2: 0.5, 3: float("nan")}
    res = Trainer(SMALL, tc, sim_ds).run(monitor=lambda m, e: ({}, False, scores[e]), monitor_every=1,
                                         progress=False)  # fmt: skip
    assert res.selection["epoch"] == 2


def test_train_cli_selects_on_the_validation_split(tmp_path, capsys):
    ds = generate(GeneratorConfig(n_trajectories=4, duration_s=30.0, n_train=2, n_val=1, seed=5))
    path = save_dataset(ds, tmp_path / "d.npz")
    argv = [str(path), "--out", str(tmp_path / "m.pt"), "--hidden-layers", "2", "--width", "16", "--epochs", "4",
            "--steps", "2", "--monitor-every", "2", "--no-progress"]  # fmt: skip
    assert train_cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "kept the weights of epoch" in out and "best validation score" in out
    ck = load_checkpoint(tmp_path / "m.pt")
    assert ck.selection["epoch"] in (2, 4)
    assert all("val_pooled_mean_nu" in h for h in ck.history if h["epoch"] in (2.0, 4.0))
    assert train_cli.main([*argv, "--select", "last"]) == 0
    assert "kept the weights of the last epoch (4)" in capsys.readouterr().out
    assert load_checkpoint(tmp_path / "m.pt").selection == {}
