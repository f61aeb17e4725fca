"""Forecast evaluation: an exact model scores R² = 1, a wrong one less, divergence and low variance are flagged."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from export.evaluation import STATE_NAMES, forecast, measured_against_truth, noise_levels, r2, score
from export.model import Pinn, PinnConfig
from export.training import trajectories
from tests.vehicles import MICRO
from tools import evaluate as eval_cli
from tools.datagen import GeneratorConfig, generate


@pytest.fixture(scope="module")
def sim_ds():
    return generate(GeneratorConfig(n_trajectories=4, duration_s=60.0, n_train=2, seed=2), MICRO)


def oracle(test):
    """A model that is exact on the recorded trajectories: step k returns the recorded state k + 1."""
    k = [0]

    def step(x, a, a_prev):
        k[0] += 1
        return torch.as_tensor(test.x[:, k[0]], dtype=torch.float64)

    return step


def test_exact_model_scores_r2_of_one(sim_ds):
    test = trajectories(sim_ds, "test", "6dof")
    pred = forecast(oracle(test), test.x[:, 0], test.a, test.a_prev)
    s = score("6dof", test.x, pred, test.angle_index, noise_levels(sim_ds.header))
    np.testing.assert_allclose(s.r2_pooled, 1.0, atol=1e-6)
    np.testing.assert_allclose(s.r2_per_traj, 1.0, atol=1e-6)
    assert s.summary()["pooled_mean_nu"] == pytest.approx(1.0, abs=1e-6)
    assert all(s.targets_met().values())
    assert np.all(s.mse < 1e-10)


def test_wrong_model_scores_below_one_and_divergence_is_flagged(sim_ds):
    test = trajectories(sim_ds, "test", "6dof")
    held = forecast(lambda x, a, ap: x, test.x[:, 0], test.a, test.a_prev)  # the state frozen at its start
    s = score("6dof", test.x, held, test.angle_index)
    nu = s.index(("u", "v", "w", "p", "q", "r"))
    assert np.all(s.r2_pooled[nu] < 0.5)
    assert not s.targets_met()["pooled_mean_nu"]

    def blow_up(x, a, ap):
        return x * 10.0

    s = score("6dof", test.x, forecast(blow_up, test.x[:, 0], test.a, test.a_prev), test.angle_index)
    assert s.diverged.all() and not s.targets_met()["no_divergence"]
    assert np.all(np.isneginf(s.r2_pooled[nu]))


def test_r2_pooled_differs_from_mean_and_low_variance_flag():
    rng = np.random.default_rng(0)
    y = rng.normal(size=(3, 50, 12))
    y[..., 3] *= 1e-4  # φ barely moves: below its sensor noise
    yhat = y + rng.normal(scale=0.3, size=y.shape)
    yhat[0] += 2.0
    s = score("6dof", y, yhat, (3, 4, 5))
    assert s.low_variance[3] and not s.low_variance[6]
    assert s.r2_pooled[6] != pytest.approx(s.r2_mean[6])
    np.testing.assert_allclose(r2(y[0, :, 6], y[0, :, 6], axis=0), 1.0)


def test_psi_wrap_is_not_an_error():
    t = np.linspace(0, 4 * np.pi, 200)
    psi = np.mod(t, 2 * np.pi)
    truth = np.zeros((1, 200, 6))
    truth[0, :, 2] = psi
    truth[0, :, 5] = 1.0 + np.sin(t)
    pred = truth.copy()
    pred[0, :, 2] = t  # the same heading, unwrapped
    s = score("attitude", truth, pred, (0, 1, 2))
    assert s.r2_pooled[2] == pytest.approx(1.0)


def test_eval_cli_runs_and_plots(sim_ds, tmp_path, capsys):
    from export.checkpoint import save_checkpoint
    from runtime.core.dataset import save_dataset

    path = save_dataset(sim_ds, tmp_path / "sim.npz")
    torch.manual_seed(0)
    ck = save_checkpoint(tmp_path / "m.pt", Pinn(PinnConfig(hidden_layers=1, width=8),
                                                 vehicle=MICRO), dataset={}, train_config={},
                         epoch=0)  # fmt: skip
    argv = [str(ck), str(path), "--out-dir", str(tmp_path / "plots"), "--out", str(tmp_path / "s.json")]
    assert eval_cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "R² pooled" in out and "pooled_mean_nu" in out
    assert sorted(p.name for p in (tmp_path / "plots").iterdir()) == [
        "forecast_angles_positions.png", "forecast_velocities.png", "r2_distribution.png"]  # fmt: skip
    assert "pooled_mean_nu" in json.loads((tmp_path / "s.json").read_text())["summary"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.pt", "plots", "s.json", "sim.npz"]  # nothing staged left
    assert eval_cli.main([str(ck), str(path), "--variant", "attitude"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("auv-eval: error:") and "\n" not in err


def test_gyro_noise_without_derivative_window_is_taken_unaveraged(sim_ds):
    """A version-2 header with gyro noise but no derivative_window_s (a KeyError before): the per-sample σ."""
    gen = {"gyro_noise_rad_s": 0.004, "gyro_bias_rad_s": 0.003, "dt_plant_s": 0.05}
    noise = noise_levels({"version": 2, "generator": gen})
    assert noise["p"] == pytest.approx(math.hypot(0.004, 0.003))
    averaged = noise_levels({"version": 2, "generator": {**gen, "derivative_window_s": 0.5}})
    assert averaged["q"] == pytest.approx(math.hypot(0.004 / math.sqrt(11), 0.003))


def test_a_finite_forecast_that_leaves_its_bound_ran_away(sim_ds):
    test = trajectories(sim_ds, "test", "6dof")
    rng = np.random.default_rng(1)
    close = test.x + rng.normal(scale=0.3, size=test.x.shape) * test.x.std(1, keepdims=True)
    s = score("6dof", test.x, close, test.angle_index)
    assert not s.ran_away.any() and s.targets_met()["no_divergence"]
    away = test.x.copy()
    away[0, :, 6] += 50 * test.x[0, :, 6].std()  # finite, far off in u on trajectory 0
    s = score("6dof", test.x, away, test.angle_index)
    assert s.ran_away.tolist() == [True] + [False] * (len(away) - 1) and not s.diverged.any()
    assert not s.targets_met()["no_divergence"] and s.summary()["ran_away"] == 1.0
    assert s.summary()["n_trajectories"] == len(away)
    assert s.ran_away_why[0].startswith("u: RMS error ") and "x its spread" in s.ran_away_why[0]
    assert set(s.ran_away_why[1:]) == {""}  # the others: nothing to say
    fast = test.x.copy()
    fast[1, 5, 9] = 7.0  # a roll rate over a turn per second at one sample
    s = score("6dof", test.x, fast, test.angle_index)
    assert s.ran_away[1] and "p beyond 6.28" in s.ran_away_why[1]
    nan = test.x.copy()
    nan[0, 3:, 6] = np.nan
    assert score("6dof", test.x, nan, test.angle_index).ran_away_why[0] == "non-finite"


def test_a_test_trajectory_outside_the_training_envelope_is_flagged(sim_ds):
    import dataclasses

    from export.evaluation import compare_envelope

    train, test = trajectories(sim_ds, "train", "6dof"), trajectories(sim_ds, "test", "6dof")
    assert not compare_envelope(train, train).outside.any()
    x = test.x.copy()
    x[0, :, 6:9] *= 3.0  # three times the speed throughout
    check = compare_envelope(train, dataclasses.replace(test, x=x))
    assert check.outside[0] and "speed" in check.describe(0)
    assert check.share[0, check.quantities.index("speed")] > 0.5


def test_eval_cli_reports_ran_away_and_envelope(sim_ds, tmp_path, capsys):
    from export.checkpoint import save_checkpoint
    from runtime.core.dataset import save_dataset

    path = save_dataset(sim_ds, tmp_path / "sim.npz")
    torch.manual_seed(0)
    ck = save_checkpoint(tmp_path / "m.pt", Pinn(PinnConfig(hidden_layers=1, width=8),
                                                 vehicle=MICRO), dataset={}, train_config={},
                         epoch=0)  # fmt: skip
    assert eval_cli.main([str(ck), str(path), "--out", str(tmp_path / "s.json")]) == 0
    out = capsys.readouterr().out
    assert "no forecast runs away" in out and "training envelope" in out and "rests on 2 test trajectories" in out
    assert len(json.loads((tmp_path / "s.json").read_text())["ran_away"]) == 2


def test_measured_against_truth_removes_each_runs_bias_and_keeps_the_noise():
    """The samples' own R² against the truth: a per-run offset (a gyro's bias) costs nothing, white noise of σ costs
    σ² / var, and only the velocities and rates are scored."""
    rng = np.random.default_rng(0)
    t = np.arange(400) * 0.1
    truth = np.zeros((3, t.size, 6))
    truth[..., 3:] = np.sin(t)[None, :, None] * np.array([1.0, 2.0, 0.5])  # p, q, r
    measured = truth + rng.normal(0.0, 1.0, (3, 1, 6))  # a bias per run and DOF
    measured[..., 4] += rng.normal(0.0, 0.3, (3, t.size))  # q: white noise, σ² / var = 0.09 / 2
    got = measured_against_truth("attitude", measured, truth)
    assert list(got) == ["p", "q", "r"] == [n for n in STATE_NAMES["attitude"] if n in ("p", "q", "r")]
    assert got["p"] == pytest.approx(1.0) and got["r"] == pytest.approx(1.0)
    assert got["q"] == pytest.approx(1.0 - 0.09 / 2.0, abs=0.01)
