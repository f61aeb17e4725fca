"""PINN ensembles: the mean of several networks as one model, through checkpoints, training, export and ONNX."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from export.checkpoint import load_checkpoint, save_checkpoint
from export.evaluation import forecast, spread_calibration
from export.export_model import ExportConfig, Provenance, export_graph, verify_graph
from export.model import ConfigError, Pinn, PinnConfig, PinnEnsemble
from export.onnx_graphs import RolloutGraph, member_spread
from export.training import trajectories
from runtime.config import RuntimeConfig
from runtime.core.cost import CostWeights
from runtime.core.dataset import save_dataset
from runtime.daemon import Flying, MissionError, mppi_on_model
from runtime.onnx_model import Expectation, ModelInputError, open_model
from tests.vehicles import MICRO
from tools import evaluate as eval_cli
from tools import train as train_cli
from tools.datagen import GeneratorConfig, generate

CFG = PinnConfig(variant="attitude", hidden_layers=2, width=16)


def members(n: int, config: PinnConfig = CFG) -> list[Pinn]:
    out = []
    for seed in range(n):
        torch.manual_seed(seed)
        out.append(Pinn(config, in_mean=0.1 * torch.randn(config.n_in), in_std=0.5 + torch.rand(config.n_in),
                        out_mean=0.01 * torch.randn(config.n_out),
                        out_std=0.01 + 0.05 * torch.rand(config.n_out), vehicle=MICRO).eval())  # fmt: skip
    return out


def test_ensemble_is_the_mean_of_its_members() -> None:
    ms = members(3)
    e = PinnEnsemble(ms).eval()
    x, a = torch.randn(7, 6) * 0.1, torch.randn(7, 3) * 0.1
    with torch.no_grad():
        torch.testing.assert_close(e.rate(x, a, a), torch.stack([m.rate(x, a, a) for m in ms]).mean(0))
        assert not torch.allclose(e.step(x, a, a), ms[0].step(x, a, a))
    with pytest.raises(ConfigError, match="member 1 has another configuration"):
        PinnEnsemble([ms[0], Pinn(PinnConfig(variant="attitude", hidden_layers=3, width=16), vehicle=MICRO)])


def test_ensemble_checkpoint_round_trip(tmp_path: Path) -> None:
    e = PinnEnsemble(members(2)).eval()
    save_checkpoint(tmp_path / "e.pt", e, dataset={"sha256": "ab" * 32}, train_config={}, epoch=5)
    back = load_checkpoint(tmp_path / "e.pt", variant="attitude").model
    assert isinstance(back, PinnEnsemble) and len(back.members) == 2
    f = torch.randn(4, CFG.n_in)
    with torch.no_grad():
        torch.testing.assert_close(back(f), e(f))


@pytest.mark.parametrize("layout", ["channels", "batch"])
def test_ensemble_exports_and_verifies(tmp_path: Path, layout: str) -> None:
    e = PinnEnsemble(members(2)).eval()
    cfg = ExportConfig(horizon=4, layout=layout)
    path = export_graph(e, "rollout", tmp_path / "e.onnx", cfg, Provenance())
    errors = verify_graph(e, "rollout", path, cfg)
    assert max(errors.values()) <= 1e-5
    meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    ens = json.loads(meta["ensemble"])
    assert ens["members"] == 2 and len(ens["scaling"]) == 2
    with pytest.raises(Exception, match="differs from torch"):  # the file is the mean, not member 0
        verify_graph(PinnEnsemble([e.members[0]]), "rollout", path, cfg)


def test_train_cli_ensemble(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ds = generate(GeneratorConfig(profile="field", n_trajectories=3, duration_s=30.0, n_train=2, seed=5), MICRO)
    data = save_dataset(ds, tmp_path / "f.npz")
    argv = [str(data), "--variant", "attitude", "--out", str(tmp_path / "e.pt"), "--hidden-layers", "2", "--width",
            "8", "--epochs", "2", "--steps", "2", "--no-progress", "--ensemble", "2", "--workers", "1"]  # fmt: skip
    assert train_cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "an ensemble of 2 attitude members" in out and "test forecast of the ensemble" in out
    model = load_checkpoint(tmp_path / "e.pt").model
    assert isinstance(model, PinnEnsemble) and len(model.members) == 2
    m0 = load_checkpoint(tmp_path / "e.member0.pt").model
    m1 = load_checkpoint(tmp_path / "e.member1.pt").model
    f = torch.randn(3, model.config.n_in)
    with torch.no_grad():
        torch.testing.assert_close(model(f), (m0(f) + m1(f)) / 2)
    assert any(not torch.allclose(p0, p1) for p0, p1 in zip(m0.parameters(), m1.parameters(), strict=True))  # seeds
    assert train_cli.main([*argv, "--resume", str(tmp_path / "e.pt")]) == 2
    assert "cannot be combined with --ensemble" in capsys.readouterr().err
    # auv-eval reports the spread against the error (printed, and in --out)
    assert eval_cli.main([str(tmp_path / "e.pt"), str(data), "--out", str(tmp_path / "e.json")]) == 0
    assert "ensemble spread against the forecast's error (2 members" in capsys.readouterr().out
    spread = json.loads((tmp_path / "e.json").read_text())["ensemble_spread"]
    assert spread["members"] == 2 and len(spread["bins"]) == 5


def test_the_spread_grows_where_the_error_grows() -> None:
    """Members that disagree more the further they forecast: the spread ranks with the error, and the top quintile
    of the spread holds the largest errors."""
    ds = generate(GeneratorConfig(profile="field", n_trajectories=4, duration_s=60.0, n_train=2, seed=3), MICRO)
    test = trajectories(ds, "test", "attitude")
    ens = PinnEnsemble(members(4))
    pred = forecast(ens.step, test.x[:, 0], test.a, test.a_prev)
    cal = spread_calibration(list(ens.members), test, pred, outside=np.array([False, True]))
    assert cal.rank_correlation > 0.3, cal
    assert cal.bins[-1][2] > cal.bins[0][2] and cal.bins[-1][1] > cal.bins[0][1]
    assert cal.inside is not None and cal.outside is not None
    same = spread_calibration([ens.members[0]] * 2, test, pred)
    assert all(b[1] == 0 for b in same.bins) and same.inside is None  # identical members: no spread


def _rollout_inputs(e: Pinn, k: int, h: int, seed: int = 0) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    n, n_nu, scale = e.config.n_state, len(e.config.nu_names), torch.as_tensor(e.vehicle.actuators.scale).float()
    return [0.1 * torch.randn(n, generator=g), (torch.rand(k, h, 3, generator=g) * 2 - 1) * scale,
            0.1 * torch.randn(h, n, generator=g), torch.zeros(3), torch.ones(n), torch.ones(3) * 0.1,
            torch.ones(3) * 0.1, torch.zeros(n_nu), torch.zeros(3)]  # fmt: skip


def test_the_spread_cost_is_the_members_variance_along_the_rollout() -> None:
    """cost(w) − cost(0) = w × the mean over the horizon of the members' ν̇ variance (each component over the
    training data's ν̇ std, summed) at each step's start state and action, computed here member by member."""
    e = PinnEnsemble(members(3)).eval()
    h, k, w = 4, 6, 5.0
    graph = RolloutGraph(e, h)
    args = _rollout_inputs(e, k, h)
    with torch.no_grad():
        c0, traj = graph(*args)
        cw, traj_w = graph(*args, torch.tensor([w]))
        torch.testing.assert_close(traj_w, traj)  # the weight changes the cost, not the forecast
        x0, actions, a_prev = args[0], args[1], args[3]
        n_nu = len(CFG.nu_names)
        want = torch.zeros(k)
        for t in range(h):
            x = x0.expand(k, -1) if t == 0 else traj[:, t - 1]
            prev = a_prev.expand(k, -1) if t == 0 else actions[:, t - 1]
            f = e.features(x, actions[:, t], prev)
            nu_dots = torch.stack([m(f)[:, :n_nu] for m in e.members]) / e.out_std[:n_nu]
            want += ((nu_dots - nu_dots.mean(0)) ** 2).mean(0).sum(-1) / h
        torch.testing.assert_close(cw - c0, w * want, rtol=1e-4, atol=1e-6)
        assert (want > 0).all()
        same = PinnEnsemble([e.members[0]] * 3).eval()  # identical members agree everywhere: no spread
        torch.testing.assert_close(member_spread([m(f)[:, :n_nu] for m in same.members], same.out_std[:n_nu]),
                                   torch.zeros(k))


@pytest.mark.parametrize("layout", ["channels", "batch"])
def test_the_spread_weight_reaches_the_graph_and_the_runtime(tmp_path: Path, layout: str) -> None:
    """Both layouts carry the spread term (verified against torch with a weight of 1-10); the runtime feeds the
    weight, a single model's graph has no such input and refuses a weight, and auv-runtime refuses
    controller.spread_weight on it in one line."""
    e = PinnEnsemble(members(2)).eval()
    h = 4
    cfg = ExportConfig(horizon=h, layout=layout)
    path = export_graph(e, "rollout", tmp_path / "e.onnx", cfg, Provenance())
    assert max(verify_graph(e, "rollout", path, cfg).values()) <= 1e-5
    model = open_model(path, Expectation("rollout"))
    assert model.spread_input
    args = [a.numpy() for a in _rollout_inputs(e, 5, h)]
    q_s, q_a, q_v = (tuple(float(v) for v in a) for a in args[4:7])
    weights = CostWeights(q_s=q_s, q_a=q_a, q_v=q_v)
    c0 = model.score(args[0], args[1], args[2], args[3], weights)
    c3 = model.score(args[0], args[1], args[2], args[3], weights, spread_weight=3.0)
    with torch.no_grad():
        t0 = RolloutGraph(e, h)(*map(torch.as_tensor, args))[0].numpy()
        t3 = RolloutGraph(e, h)(*map(torch.as_tensor, args), torch.tensor([3.0]))[0].numpy()
    np.testing.assert_allclose(c3 - c0, t3 - t0, rtol=1e-3, atol=1e-5)
    assert (c3 > c0).all()
    with pytest.raises(ModelInputError, match="spread_weight"):
        model.score(args[0], args[1], args[2], args[3], weights, spread_weight=-1.0)
    single = export_graph(e.members[0], "rollout", tmp_path / "one.onnx", cfg, Provenance())
    one = open_model(single, Expectation("rollout"))
    assert not one.spread_input
    np.testing.assert_allclose(one.score(args[0], args[1], args[2], args[3], weights).shape, (5,))
    with pytest.raises(ModelInputError, match="not an ensemble's rollout graph"):
        one.score(args[0], args[1], args[2], args[3], weights, spread_weight=1.0)
    flying = Flying(RuntimeConfig().merged({"controller.spread_weight": 2.0, "controller.disturbance": "off",
                                            "controller.action_reference": "zero"}), MICRO, "attitude", 1.0, 12.0,
                    one)  # fmt: skip
    with pytest.raises(MissionError, match=r"controller.spread_weight=2: .* is not an ensemble's rollout graph"):
        mppi_on_model(flying)
    ctl = mppi_on_model(Flying(flying.cfg, MICRO, "attitude", 1.0, 12.0, model))
    assert ctl.score.keywords == {"spread_weight": 2.0}  # type: ignore[attr-defined]
