"""The PINN's physics residual, vector field and RK4 rollout, configuration and checkpoints."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from export.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from export.model import ConfigError, Pinn, PinnConfig
from export.physics import implied_tau, physics_loss, residual, residual_scale
from runtime.core.vehicle import builtin
from tests.vehicles import MICRO, MICRO_HYDRO, MICRO_LIMITS
from tools.datagen import GeneratorConfig, generate
from tools.sim.dynamics import control_forces, nu_dot, propeller_speed_for_thrust
from tools.sim.simulator import Simulator

BODY = builtin("micro_auv").body


@pytest.fixture(scope="module")
def sim_ds():
    return generate(GeneratorConfig(n_trajectories=2, duration_s=40.0, n_train=1, seed=3), MICRO)


def test_residual_zero_on_simulator_samples_with_true_tau(sim_ds):
    nu = torch.as_tensor(sim_ds["nu"].reshape(-1, 6), dtype=torch.float64)
    nud = torch.as_tensor(sim_ds["nu_dot"].reshape(-1, 6), dtype=torch.float64)
    tau = torch.as_tensor(sim_ds["tau"].reshape(-1, 6), dtype=torch.float64)
    f = residual(nu, nud, tau, BODY)
    assert float(tau.abs().max()) > 1.0  # the forces are not trivially zero
    assert float(f.abs().max()) < 1e-9 * float(tau.abs().max())
    # The residual does see a wrong τ or a wrong ν̇, and the rotational-only form agrees with the full one.
    assert float(residual(nu, nud, tau * 1.01, BODY).abs().max()) > 1e-3
    assert float(residual(nu, nud * 1.01, tau, BODY).abs().max()) > 1e-4
    assert torch.allclose(residual(nu[:, 3:], nud[:, 3:], tau[:, 3:], BODY), f[:, 3:])
    assert torch.allclose(implied_tau(nu, nud, BODY), tau, atol=1e-9)
    assert float(physics_loss(nu, nud, tau, BODY)) < 1e-20
    assert residual_scale(6, BODY).shape == (6,) and residual_scale(3, BODY).shape == (3,)


class SimulatorFieldPinn(Pinn):
    """A Pinn whose ν̇ is the simulator's eq (25) with the fins at the held command and the propeller at speed."""

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        f = features.detach().numpy()
        eta = np.zeros((f.shape[0], 6))
        eta[:, 3] = np.arctan2(f[:, 9], f[:, 10])
        eta[:, 4] = np.arctan2(f[:, 11], f[:, 12])
        n_prop = propeller_speed_for_thrust(f[:, 6], MICRO_HYDRO)
        tau = control_forces(f[:, 0:6], f[:, 7:9], n_prop, MICRO_HYDRO)
        out = np.concatenate([nu_dot(eta, f[:, 0:6], tau, MICRO_HYDRO), np.zeros((f.shape[0], 6))], -1)
        return torch.as_tensor(out, dtype=features.dtype)


@pytest.mark.parametrize("substeps", [1, 4])
def test_torch_rk4_rollout_matches_numpy_simulator(substeps):
    sim = Simulator(MICRO_HYDRO, MICRO_LIMITS)
    rng = np.random.default_rng(0)
    b = 3
    cmd = np.stack([rng.uniform(8, 25, b), rng.uniform(-0.2, 0.2, b), rng.uniform(-0.3, 0.3, b)], -1)
    s = sim.initial_state(b, u_m_s=1.2)
    s[:, 12:14] = cmd[:, 1:3]  # fins at the command and the propeller at speed: both stay put
    s[:, 14] = propeller_speed_for_thrust(cmd[:, 0], MICRO_HYDRO)
    s[:, 3:6] = rng.uniform(-0.2, 0.2, (b, 3))
    model = SimulatorFieldPinn(PinnConfig(substeps=substeps), vehicle=MICRO).double()
    x = torch.as_tensor(s[:, 0:12].copy())
    a = torch.as_tensor(cmd)
    for _ in range(20):
        for _ in range(substeps):
            s = sim.step(s, cmd, 1.0 / substeps)
        x = model.step(x, a, a)
    np.testing.assert_allclose(x.numpy(), s[:, 0:12], rtol=1e-9, atol=1e-9)
    assert np.abs(s[:, 0:3]).max() > 10.0  # it moved


def test_attitude_variant_rate_uses_eq3():
    torch.manual_seed(0)
    m = Pinn(PinnConfig(variant="attitude"), vehicle=MICRO)
    x = torch.tensor([[0.1, -0.2, 1.0, 0.05, -0.02, 0.1]])
    a = torch.tensor([[15.0, 0.1, -0.1]])
    xdot = m.rate(x, a, a)
    assert xdot.shape == (1, 6)
    from runtime.core.kinematics import attitude_rate

    assert torch.allclose(xdot[:, 0:3], attitude_rate(x[:, 0:3], x[:, 3:6]))
    assert torch.allclose(xdot[:, 3:6], m(m.features(x, a, a))[:, 0:3])


def test_nu_dot_from_tau_satisfies_eq_8_9_by_construction():
    torch.manual_seed(0)
    m = Pinn(PinnConfig(nu_dot_from_tau=True), out_std=torch.full((12,), 3.0), vehicle=MICRO)
    x = torch.randn(16, 12) * 0.3
    a = torch.randn(16, 3)
    with torch.no_grad():
        out = m(m.features(x, a, a))
    f = residual(x[:, 6:12], out[:, 0:6], out[:, 6:12], BODY)
    assert float(f.abs().max()) < 1e-4 * float(out[:, 6:].abs().max())


def test_config_validation_and_names():
    c = PinnConfig(attitude_inputs=False, fin_inputs="held")
    assert c.input_names == ("u", "v", "w", "p", "q", "r", "thrust", "elevator", "rudder")
    assert c.output_names[:6] == ("u_dot", "v_dot", "w_dot", "p_dot", "q_dot", "r_dot")
    assert c.output_names[6:] == ("X", "Y", "Z", "K", "M", "N")
    assert PinnConfig(variant="attitude").n_out == 6 and PinnConfig(variant="attitude").n_state == 6
    assert PinnConfig.from_dict(c.as_dict()) == c
    for bad in ({"variant": "5dof"}, {"width": 0}, {"activation": "sigmoidish"}, {"fin_inputs": "fins"},
                {"substeps": 0}, {"dt_s": float("nan")}):  # fmt: skip
        with pytest.raises(ConfigError) as exc:
            PinnConfig(**bad)
        assert "\n" not in str(exc.value) and str(next(iter(bad))) in str(exc.value)


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(1)
    m = Pinn(PinnConfig(hidden_layers=2, width=8), in_mean=torch.arange(16.0), in_std=torch.full((16,), 2.0),
             vehicle=MICRO)
    path = save_checkpoint(tmp_path / "m.pt", m, dataset={"sha256": "abc"}, train_config={"epochs": 3}, epoch=3,
                           history=[{"loss": 1.0}])  # fmt: skip
    ck = load_checkpoint(path, variant="6dof")
    assert ck.model.config == m.config and ck.epoch == 3 and ck.dataset["sha256"] == "abc"
    x, a = torch.randn(5, 12), torch.randn(5, 3)
    assert torch.equal(ck.model.step(x, a, a), m.step(x, a, a))
    assert torch.equal(ck.model.in_mean, m.in_mean)


def test_corrupt_or_wrong_checkpoint_refused(tmp_path):
    m = Pinn(PinnConfig(hidden_layers=1, width=4), vehicle=MICRO)
    good = save_checkpoint(tmp_path / "m.pt", m, dataset={}, train_config={}, epoch=0)
    truncated = tmp_path / "trunc.pt"
    truncated.write_bytes(good.read_bytes()[:200])
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all" * 10)
    other = tmp_path / "other.pt"
    torch.save({"format": "something-else"}, other)
    for path in (truncated, garbage, other, tmp_path / "missing.pt"):
        with pytest.raises(CheckpointError) as exc:
            load_checkpoint(path)
        assert "\n" not in str(exc.value) and str(path) in str(exc.value)
    with pytest.raises(CheckpointError, match="expected variant 'attitude'"):
        load_checkpoint(good, variant="attitude")
    bad_cfg = tmp_path / "badcfg.pt"
    blob = torch.load(good, weights_only=True)
    blob["model_config"] = dataclasses.replace(m.config).as_dict() | {"width": -1}
    torch.save(blob, bad_cfg)
    with pytest.raises(CheckpointError, match="width"):
        load_checkpoint(bad_cfg)
