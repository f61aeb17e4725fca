"""Multi-step training: the loss falls, resume continues, bad data and bad settings are refused in one line."""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest
import torch

from export.checkpoint import CheckpointError, load_checkpoint
from export.model import PinnConfig
from export.training import TrainConfig, TrainConfigError, Trainer, TrainingDataError, trajectories
from runtime.core.dataset import Dataset, save_dataset
from tests.vehicles import MICRO
from tools import train as train_cli
from tools.datagen import GeneratorConfig, generate

SMALL = PinnConfig(hidden_layers=2, width=16)


@pytest.fixture(scope="module")
def sim_ds():
    return generate(GeneratorConfig(n_trajectories=3, duration_s=40.0, n_train=2, seed=5), MICRO)


@pytest.fixture(scope="module")
def field_ds():
    return generate(GeneratorConfig(profile="field", n_trajectories=3, duration_s=30.0, n_train=2, seed=5), MICRO)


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


def test_a_resumed_run_keeps_its_model_and_its_models_budget(sim_ds, tmp_path, capsys):
    """--resume without --structure continues the checkpoint's model at that model's default epochs (an MLP run
    stopped at epoch 2 of 300 goes on to 300, not to the structured model's 100); another --structure is refused."""
    path = save_dataset(sim_ds, tmp_path / "d.npz")
    tiny = ["--hidden-layers", "1", "--width", "8", "--steps", "2", "--no-progress", "--substeps", "1"]
    assert train_cli.main([str(path), "--out", str(tmp_path / "m.pt"), "--structure", "mlp", "--epochs", "2",
                           *tiny]) == 0  # fmt: skip
    capsys.readouterr()
    resumed = [str(path), "--out", str(tmp_path / "r.pt"), "--resume", str(tmp_path / "m.pt"), *tiny]
    assert train_cli.main([*resumed, "--time-budget", "0.001"]) == 0  # stops after its first epoch
    assert "auv-train: model mlp (the paper's network), variant 6dof, 300 epochs" in capsys.readouterr().out
    assert load_checkpoint(tmp_path / "r.pt").model.config.model == "mlp"
    assert train_cli.main([*resumed, "--structure", "fossen"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "--structure fossen" in err and "holds a mlp model" in err


def test_resume_refuses_other_dataset_or_variant(sim_ds, field_ds, tmp_path):
    tc = TrainConfig(steps=2, epochs=1, batch_size=64)
    Trainer(SMALL, tc, sim_ds).run(tmp_path / "m.pt", progress=False)
    ck = load_checkpoint(tmp_path / "m.pt")
    other = generate(GeneratorConfig(n_trajectories=3, duration_s=40.0, n_train=2, seed=6), MICRO)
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


def test_the_default_model_is_the_structured_one_and_the_papers_options_select_the_papers():
    """auv-train's default: the fossen model at its budget (EPOCHS); the paper's network with --structure mlp or
    with one of its own options (--paper, --paper-inputs, --no-attitude-inputs, --nu-dot-from-tau) and no
    --structure; --short the demo budget of the model chosen."""
    import argparse

    from export.training import EPOCHS

    def parsed(*argv: str) -> tuple[PinnConfig, TrainConfig]:
        parser = argparse.ArgumentParser()
        train_cli.add_model_args(parser)
        train_cli.add_train_args(parser)
        args = parser.parse_args(list(argv))
        return train_cli.model_config(args, 1.0, 2), train_cli.train_config(args)

    mc, tc = parsed()
    assert mc.model == "fossen" and tc.epochs == EPOCHS["fossen"] == 100 and tc.lr == TrainConfig().lr
    assert parsed("--structure", "mlp")[1].epochs == EPOCHS["mlp"] == 300
    for option in ("--paper-inputs", "--no-attitude-inputs", "--nu-dot-from-tau"):
        mc, tc = parsed(option)
        assert mc.model == "mlp" and tc.epochs == 300, option
    mc, tc = parsed("--paper")
    assert mc.model == "mlp" and tc.epochs == 10_000 and tc.lr == 1e-4
    assert parsed("--structure", "fossen", "--paper")[0].model == "fossen"
    assert parsed("--short")[1].epochs == train_cli.SHORT_EPOCHS["fossen"]["6dof"]
    assert parsed("--short", "--variant", "attitude", "--structure", "mlp")[1].epochs == 150
    assert parsed("--epochs", "7")[1].epochs == 7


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
    ds = generate(GeneratorConfig(n_trajectories=4, duration_s=30.0, n_train=2, n_val=1, seed=5), MICRO)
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


def test_a_spike_that_repeats_from_the_last_weights_goes_back_to_the_lowest_loss(sim_ds, monkeypatch, caplog):
    """The loss rises over epochs 2-3 (the weights going bad), epoch 4 spikes, and spikes again when retried from
    epoch 3's weights at half the step: the guard then goes back to epoch 1's, the lowest loss so far, instead of
    spending its rollbacks on weights that are themselves the fault; the run still ends at its last epoch."""
    tc = TrainConfig(steps=2, epochs=4, batch_size=64, seed=3)
    real = Trainer.window_loss
    value = {0: 1.0, 1: 1.5, 2: 1.8}  # each epoch's loss, set (the gradient is the real one, scaled)

    def rising(self, *args):
        loss, parts = real(self, *args)
        want = value.get(self.epoch, 1.2)
        if self.epoch == 3 and self.rollbacks_at_4 < 2:
            want = 100.0
        return loss / loss.detach() * want, parts

    monkeypatch.setattr(Trainer, "window_loss", rising)
    monkeypatch.setattr(Trainer, "rollbacks_at_4", property(lambda self: sum(r["epoch"] == 4 for r in self.rollbacks)),
                        raising=False)  # fmt: skip
    with caplog.at_level("WARNING"):
        res = Trainer(SMALL, tc, sim_ds).run(progress=False)
    assert [(r["epoch"], r["back_to"]) for r in res.rollbacks] == [(4.0, 3.0), (4.0, 1.0)]
    assert res.epochs_done == 4 and [round(h["loss"], 6) for h in res.history] == [1.0, 1.5, 1.8, 1.2]
    assert "back to epoch 1's weights (the lowest loss so far" in caplog.text


def test_a_loss_spike_rolls_back_to_the_last_good_epoch_and_lowers_the_step(sim_ds, tmp_path, monkeypatch):
    """Epoch 3's loss is made 100 x larger once: it is undone (epoch 2's weights and Adam state), the step size
    halves from there, and the run still ends at its last epoch with the rollback recorded."""
    tc = TrainConfig(steps=2, epochs=4, batch_size=64, seed=3)
    real = Trainer.window_loss
    hit = {"done": False}

    def spiky(self, *args):
        loss, parts = real(self, *args)
        if self.epoch == 2 and not hit["done"]:
            hit["done"] = True
            return loss * 100.0, parts
        return loss, parts

    monkeypatch.setattr(Trainer, "window_loss", spiky)
    res = Trainer(SMALL, tc, sim_ds).run(tmp_path / "m.pt", progress=False)
    assert res.epochs_done == 4 and len(res.history) == 4
    assert [r["epoch"] for r in res.rollbacks] == [3.0] and res.rollbacks[0]["lr_scale"] == 0.5
    assert res.history[2]["lr"] == pytest.approx(0.5 * tc.lr_at(2))
    guards = load_checkpoint(tmp_path / "m.pt").train_config["guards"]
    assert guards["lr_scale"] == 0.5 and len(guards["rollbacks"]) == 1
    monkeypatch.setattr(Trainer, "window_loss", real)
    off = Trainer(SMALL, dataclasses.replace(tc, spike_factor=0.0), sim_ds).run(progress=False)
    assert off.rollbacks == []


def test_gradient_norms_are_recorded_and_clipped(sim_ds, monkeypatch):
    seen = []
    real = torch.nn.utils.clip_grad_norm_

    def spy(params, max_norm):
        seen.append(max_norm)
        return real(params, max_norm)

    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", spy)
    res = Trainer(SMALL, TrainConfig(steps=2, epochs=1, batch_size=64, grad_clip=5.0), sim_ds).run(progress=False)
    h = res.history[0]
    assert 0 < h["grad_norm"] <= h["grad_norm_max"] and set(seen) == {5.0}


def test_a_validation_split_is_carved_by_trajectory_seeded_and_recorded(tmp_path):
    from export.training import carve_validation

    ds = generate(GeneratorConfig(n_trajectories=7, duration_s=20.0, n_train=5, seed=3), MICRO)
    carved, val = carve_validation(ds, 0.2, seed=0)
    assert len(val) == 1 and val == carve_validation(ds, 0.2, seed=0)[1]
    assert set(val) <= set(ds.header["split"]["train"]) and carved.header["split"]["val"] == val
    assert not set(val) & set(carved.header["split"]["train"]) and carved.content_sha256 == ds.content_sha256
    assert {tuple(carve_validation(ds, 0.4, seed=s)[1]) for s in range(6)} != {tuple(val)}
    assert carve_validation(carved, 0.2, seed=0)[1] == []  # a dataset with a val split keeps it
    tc = TrainConfig(steps=2, epochs=2, batch_size=64)
    res = Trainer(SMALL, tc, ds).run(tmp_path / "m.pt", monitor_every=1, progress=False)
    assert res.selection["split"] == "val" and "val_pooled_mean_nu" in res.history[0]
    ck = load_checkpoint(tmp_path / "m.pt")
    assert ck.dataset["val_carved_from_train"] == val and ck.train_config["val_fraction"] == 0.2
    off = Trainer(SMALL, dataclasses.replace(tc, val_fraction=0.0), ds)
    assert off.val_carved == [] and off.tr.x.shape[0] == 5


def test_the_state_loss_scale_of_a_near_constant_channel_is_floored(sim_ds):
    from export.training import state_scale

    tr = trajectories(sim_ds, "train", "6dof")
    x = tr.x.copy()
    x[..., 3] = 1e-6 * np.arange(x.shape[1])  # φ barely moves
    tr = dataclasses.replace(tr, x=x)
    raw, _, rec0 = state_scale(SMALL, tr, 0.0)
    floored, mask, rec = state_scale(SMALL, tr, 0.05, noise_std=np.full(12, 1e-3))
    angles = np.array(rec["spread"])[[3, 4, 5]]
    assert float(raw[3]) == pytest.approx(1e-4) and not any(rec0["floored"][6:])
    assert float(floored[3]) == pytest.approx(max(0.05 * angles.max(), 1e-3))
    assert rec["floored"][3] and not rec["floored"][0]  # positions are not in the loss: never reported floored
    assert float(mask[:3].sum()) == 0.0 and np.all(floored.numpy() >= raw.numpy())
    on = Trainer(SMALL, TrainConfig(steps=2), sim_ds).state_scale_record
    off = Trainer(SMALL, TrainConfig(steps=2, state_floor=0.0), sim_ds).state_scale_record
    assert any(on["floored"]) and not any(off["floored"])  # 0 turns the sensor-noise floor off too


def test_horizon_warm_up():
    tc = TrainConfig(steps=7, warmup_epochs=6)
    assert [tc.steps_at(e) for e in range(8)] == [1, 2, 3, 4, 5, 6, 7, 7]
    assert TrainConfig(steps=7).steps_at(0) == 7


def test_guard_settings_validated():
    for bad in ({"grad_clip": -1.0}, {"spike_factor": 0.5}, {"spike_lr_factor": 2.0}, {"val_fraction": 0.9},
                {"state_floor": float("nan")}, {"max_rollbacks": -1}, {"warmup_epochs": 1.5}):  # fmt: skip
        with pytest.raises(TrainConfigError) as exc:
            TrainConfig(**bad)
        assert next(iter(bad)) in str(exc.value)


def test_train_cli_picks_the_substeps_from_the_vehicle_and_records_them(tmp_path, capsys):
    ds = generate(GeneratorConfig(n_trajectories=4, duration_s=20.0, n_train=2, n_val=1, seed=5), MICRO)
    path = save_dataset(ds, tmp_path / "d.npz")
    argv = [str(path), "--out", str(tmp_path / "m.pt"), "--hidden-layers", "1", "--width", "8", "--epochs", "1",
            "--steps", "2", "--no-progress"]  # fmt: skip
    assert train_cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "RK4 sub-steps auto -> 2" in out and "vehicle file micro_auv" in out
    ck = load_checkpoint(tmp_path / "m.pt")
    assert ck.model.config.substeps == 2 == ck.train_config["notes"]["substeps"]
    assert train_cli.main([*argv, "--substeps", "3"]) == 0
    assert load_checkpoint(tmp_path / "m.pt").model.config.substeps == 3


def test_an_epochs_loss_is_the_mean_over_its_windows_whatever_the_shuffle(sim_ds):
    """With the weights held (a step size of 1e-12) two epochs' shuffles give the same loss, the mean of the
    windows' own losses, though the last batch holds a remainder of the windows (a mean of batch means would weigh
    those more and move with the shuffle)."""
    tc = TrainConfig(steps=2, epochs=2, batch_size=48, lr=1e-12, lr_min=1e-12, seed=1)
    trainer = Trainer(SMALL, tc, sim_ds)
    n = len(trainer.windows)
    assert n % tc.batch_size, "the test needs a window count that batch_size does not divide"
    a = trainer._epoch(time.perf_counter())
    b = trainer._epoch(time.perf_counter())
    w = torch.as_tensor(trainer.windows)
    with torch.no_grad():
        each = [float(trainer.window_loss(w[i : i + 1, 0], w[i : i + 1, 1])[0]) for i in range(n)]
    assert a["loss"] == pytest.approx(b["loss"], rel=1e-5) == pytest.approx(float(np.mean(each)), rel=1e-4)
    assert 0 < a["epoch_s"] < 600 and 0 < b["epoch_s"] < 600  # the epoch's own time, not a clock reading


@pytest.mark.parametrize(("model", "variant"), [("fossen", "6dof"), ("fossen", "attitude"), ("mlp", "6dof")])
def test_the_training_loss_is_eq_20_over_the_full_rollout(model, variant, sim_ds, field_ds):
    """`Trainer.window_loss` integrates the 6dof state without its positions and computes the fossen model's
    command terms for all of a batch's steps in one call: its loss and gradients are those of the plain form, the
    full state stepped by `Pinn.step` (the rollout that evaluation and export use) step by step."""
    from export.physics import physics_loss
    from export.training import wrap

    ds = sim_ds if variant == "6dof" else field_ds
    cfg = PinnConfig(variant=variant, model=model, hidden_layers=2, width=16, substeps=2, dt_s=ds.dt_s)
    torch.manual_seed(0)
    tr = Trainer(cfg, TrainConfig(steps=4, epochs=1), ds)
    m = tr.model
    with torch.no_grad():  # away from the initial weights, so that every part carries weight
        g = torch.Generator().manual_seed(1)
        for p in m.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    idx = torch.as_tensor(tr.windows[::7][:48])
    loss, _ = tr.window_loss(idx[:, 0], idx[:, 1], 4)
    grads = torch.autograd.grad(loss, list(m.parameters()))
    n_nu = len(cfg.nu_names)
    traj, k0 = idx[:, 0], idx[:, 1]
    x = tr.x[traj, k0]
    data = phys = state = torch.zeros(())
    for j in range(4):
        a, ap = tr.a[traj, k0 + j], tr.a_prev[traj, k0 + j]
        out = m(m.features(x, a, ap))
        data = data + (((out[:, :n_nu] - tr.nu_dot[traj, k0 + j]) / m.out_std[:n_nu]) ** 2).sum(-1).mean()
        if model == "mlp":
            phys = phys + physics_loss(x[:, -n_nu:], out[:, :n_nu], out[:, n_nu:], m.body)
        x = m.step(x, a, ap)
        err = x - tr.x[traj, k0 + j + 1]
        err = torch.where(tr.angle_mask, wrap(err), err)
        state = state + (((err / tr.scale) ** 2) * tr.mask).sum(-1).mean()
    plain = (data + phys + state) / 4
    assert float(plain.detach()) > 0 and float(loss.detach()) == pytest.approx(float(plain.detach()), rel=1e-5)
    for got, want in zip(grads, torch.autograd.grad(plain, list(m.parameters())), strict=True):
        assert torch.allclose(got, want, rtol=1e-3, atol=1e-5 * float(want.abs().max()) + 1e-12)


def test_a_compiled_training_gives_the_eager_loss(sim_ds):
    """compile="on": the training's vector field through torch.compile gives the eager loss and gradients to float
    rounding, for the batches of the batch size (the epoch's remainder batch runs eagerly)."""
    cfg = PinnConfig(variant="6dof", model="fossen", hidden_layers=2, width=16, substeps=1, dt_s=sim_ds.dt_s)
    results = []
    for mode in ("off", "on"):
        torch.manual_seed(0)
        tr = Trainer(cfg, TrainConfig(steps=3, epochs=1, batch_size=16, compile=mode), sim_ds)
        assert tr.compiled == (mode == "on")
        idx = torch.as_tensor(tr.windows[:16])
        loss, _ = tr.window_loss(idx[:, 0], idx[:, 1], 3)
        grads = torch.autograd.grad(loss, list(tr.model.parameters()))
        results.append((float(loss.detach()), grads))
        assert (tr.stage.compiled is not None) == (mode == "on")  # it did not fall back
    (l_eager, g_eager), (l_comp, g_comp) = results
    assert l_comp == pytest.approx(l_eager, rel=1e-5)
    for a, b in zip(g_comp, g_eager, strict=True):
        assert torch.allclose(a, b, rtol=1e-3, atol=1e-5 * float(b.abs().max()) + 1e-12)


def test_compile_auto_compiles_long_runs_only_and_a_failed_compile_trains_eagerly(sim_ds, monkeypatch, caplog):
    from export import training

    assert not Trainer(SMALL, TrainConfig(steps=2, epochs=2), sim_ds).compiled  # a few Adam steps: not worth it
    long = Trainer(SMALL, TrainConfig(steps=2, epochs=training.COMPILE_MIN_STEPS, batch_size=1_000), sim_ds)
    assert long.compiled

    def broken(fn, **kwargs):  # what torch.compile gives where the machine has no C compiler: a call that fails
        def call(*args):
            raise RuntimeError("InductorError: CppCompileError: C++ compile error\nthe compiler's output")

        return call

    monkeypatch.setattr(training.torch, "compile", broken)
    torch.manual_seed(0)
    tr = Trainer(SMALL, TrainConfig(steps=2, epochs=1, batch_size=16, compile="on"), sim_ds)
    idx = torch.as_tensor(tr.windows[:16])
    with caplog.at_level("WARNING"):
        loss, _ = tr.window_loss(idx[:, 0], idx[:, 1], 2)
    assert math.isfinite(float(loss.detach())) and tr.stage.compiled is None
    assert [r.getMessage() for r in caplog.records if "torch.compile failed" in r.getMessage()] == [
        "torch.compile failed (InductorError: CppCompileError: C++ compile error): training eagerly"]
    torch.manual_seed(0)
    eager = Trainer(SMALL, TrainConfig(steps=2, epochs=1, batch_size=16, compile="off"), sim_ds)
    assert float(eager.window_loss(idx[:, 0], idx[:, 1], 2)[0].detach()) == float(loss.detach())
    with pytest.raises(TrainConfigError, match="compile='fast'"):
        TrainConfig(compile="fast")
