"""ONNX export (issue 4): parity of both graphs for both variants and layouts, the numpy reference rollout, metadata,
verification that can fail, and the CLI. Small random models; no trained files needed."""

from __future__ import annotations

import collections
import copy
import json
import math
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from export.checkpoint import save_checkpoint
from export.export_model import (
    ExportConfig,
    ExportError,
    Provenance,
    VerificationError,
    export_graph,
    main,
    recorded_samples,
    relative_error,
    rollout_cases,
    verify_graph,
)
from export.model import Pinn, PinnConfig
from export.onnx_graphs import LayoutError, rk4_stage_matrices, rollout_graph
from runtime.core.cost import CostWeights, angle_mask, rollout_cost
from runtime.core.dataset import save_dataset
from runtime.core.rollout import RolloutSpec, score
from runtime.onnx_model import Expectation, open_model
from tests.vehicles import MICRO
from tools.datagen import GeneratorConfig, generate

H = 3
PROVENANCE = Provenance(dataset={"sha256": "ab" * 32, "profile": "simulation"}, train_config={"epochs": 1})


def random_pinn(variant: str, seed: int = 0, **overrides: object) -> Pinn:
    torch.manual_seed(seed)
    c = PinnConfig(variant=variant, hidden_layers=2, width=16, **overrides)  # type: ignore[arg-type]
    pinn = Pinn(c, in_mean=0.1 * torch.randn(c.n_in), in_std=0.5 + torch.rand(c.n_in),
                out_mean=0.01 * torch.randn(c.n_out), out_std=0.01 + 0.1 * torch.rand(c.n_out),
                    vehicle=MICRO)  # fmt: skip
    return pinn.eval()


@pytest.fixture(scope="module")
def dataset_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    ds = generate(GeneratorConfig(n_trajectories=2, duration_s=20.0, n_train=1, seed=3), MICRO)
    return save_dataset(ds, tmp_path_factory.mktemp("data") / "sim.npz")


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> dict[tuple[str, str], tuple[Pinn, Path]]:
    """(variant, graph) -> (model, file); graph is "dynamics", "rollout-channels" or "rollout-batch"."""
    out = tmp_path_factory.mktemp("onnx")
    files = {}
    for variant, overrides in (("6dof", {"substeps": 2}), ("attitude", {"fin_inputs": "held"})):
        pinn = random_pinn(variant, **overrides)  # type: ignore[arg-type]
        files[(variant, "dynamics")] = (pinn, export_graph(pinn, "dynamics", out / f"{variant}.dyn.onnx",
                                                           ExportConfig(horizon=H), PROVENANCE))  # fmt: skip
        for layout in ("channels", "batch"):
            cfg = ExportConfig(horizon=H, layout=layout)
            path = export_graph(pinn, "rollout", out / f"{variant}.{layout}.onnx", cfg, PROVENANCE)
            files[(variant, f"rollout-{layout}")] = (pinn, path)
    return files


@pytest.mark.parametrize("variant", ["6dof", "attitude"])
@pytest.mark.parametrize("graph", ["dynamics", "rollout-channels", "rollout-batch"])
def test_onnxruntime_matches_torch(exported: dict, variant: str, graph: str, dataset_path: Path) -> None:
    pinn, path = exported[(variant, graph)]
    kind = graph.split("-")[0]
    layout = graph.split("-")[1] if kind == "rollout" else "batch"
    recorded = recorded_samples(dataset_path, variant)
    errors = verify_graph(pinn, kind, path, ExportConfig(horizon=H, layout=layout), recorded)
    assert {k.split("/")[0] for k in errors} >= {"random", "dataset"}
    assert max(errors.values()) <= 1e-5, errors


@pytest.mark.parametrize("variant", ["6dof", "attitude"])
@pytest.mark.parametrize("layout", ["channels", "batch"])
def test_rollout_costs_equal_numpy_reference(exported: dict, variant: str, layout: str) -> None:
    """The fused graph's costs and states against runtime.core.rollout (numpy RK4 and kinematics, dynamics graph)."""
    pinn, path = exported[(variant, f"rollout-{layout}")]
    _, dyn_path = exported[(variant, "dynamics")]
    case = rollout_cases(pinn, H, 64, seed=5, recorded=None)[0].feeds
    weights = CostWeights(tuple(case["q_s"].tolist()), tuple(case["q_a"].tolist()), tuple(case["q_v"].tolist()))
    with open_model(path, Expectation("rollout", variant, dt_s=1.0, layout=layout, horizon=H)) as rollout_model, \
            open_model(dyn_path, Expectation("dynamics", variant, dt_s=1.0)) as dynamics:  # fmt: skip
        assert rollout_model.offset_free
        d, a_ref = case["disturbance"], case["a_ref"]
        assert np.abs(d).max() > 0 and np.abs(a_ref).max() > 0
        costs, states = rollout_model.score(case["x0"], case["actions"], case["reference"], case["a_prev"], weights,
                                            with_states=True, disturbance=d, a_ref=a_ref)  # fmt: skip
        alone, alone_states = rollout_model.score(case["x0"], case["actions"], case["reference"], case["a_prev"],
                                                  weights, with_states=True)  # fmt: skip
        one = rollout_model.predict(case["x0"], case["actions"][0, 0], case["a_prev"], d)
        m = dynamics.metadata
        spec = RolloutSpec(m.variant, m.feature_names, m.dt_s, m.substeps)
        ref_costs, ref_states = score(spec, dynamics.evaluate, case["x0"], case["actions"], case["reference"],
                                      case["a_prev"], *weights.arrays(np.float64), disturbance=d,
                                      a_ref=a_ref)  # fmt: skip
    assert costs.shape == (64,) and states.shape == (64, H, pinn.config.n_state)
    assert relative_error(costs, ref_costs) <= 1e-5
    assert relative_error(states, ref_states) <= 1e-5
    assert np.ptp(costs) > 1e-3 * np.abs(costs).max()  # the samples differ: the check compares something
    # the disturbance moves the predicted velocities, and through the kinematics the angles; d = 0 is the model alone
    n_nu = len(d)
    assert relative_error(alone_states[:, :, -n_nu:], states[:, :, -n_nu:]) > 1e-3
    # the observer's one-step prediction: the first state of sample 0 (step 1 depends on its first action only)
    np.testing.assert_allclose(one, states[0, 0], rtol=1e-5, atol=1e-6)


def test_numpy_features_match_torch() -> None:
    for variant, fin in (("6dof", "held+previous"), ("attitude", "held")):
        pinn = random_pinn(variant, fin_inputs=fin)
        g = np.random.default_rng(1)
        x, a, ap = g.normal(size=(7, pinn.config.n_state)), g.normal(size=(7, 3)), g.normal(size=(7, 3))
        spec = RolloutSpec(variant, pinn.config.input_names, 1.0)
        want = pinn.features(*(torch.as_tensor(v, dtype=torch.float64) for v in (x, a, ap))).numpy()
        np.testing.assert_allclose(spec.features(x, a, ap), want, rtol=1e-12)


def test_cost_is_one_function_for_numpy_and_torch_and_wraps_angles() -> None:
    g = np.random.default_rng(2)
    k, n = 5, 12
    states, actions, ref = g.normal(size=(k, H, n)), g.normal(size=(k, H, 3)), g.normal(size=(H, n))
    a_prev, q_s, q_a, q_v = g.normal(size=3), g.uniform(size=n), g.uniform(size=3), g.uniform(size=3)
    mask = angle_mask(n)
    c_np = rollout_cost(states, actions, ref, a_prev, q_s, q_a, q_v, mask)
    c_t = rollout_cost(*(torch.as_tensor(v) for v in (states, actions, ref, a_prev, q_s, q_a, q_v, mask)))
    np.testing.assert_allclose(c_np, c_t.numpy(), rtol=1e-12)
    # ψ differing by 2π − 0.01 costs what 0.01 costs; a position error of 2π − 0.01 is not wrapped
    zeros_a = np.zeros((1, H, 3))
    one = np.zeros((1, H, n))
    for idx, expect_small in ((5, True), (0, False)):
        s = one.copy()
        s[..., idx] = 2 * math.pi - 0.01
        c = rollout_cost(s, zeros_a, np.zeros((H, n)), np.zeros(3), np.ones(n), np.ones(3), np.ones(3), mask)[0]
        assert (c < 1e-3) == expect_small, (idx, c)


def test_rk4_stage_matrices_integrate_exactly() -> None:
    """y' = r with r a cubic in t: RK4 is exact, so the matrices must reproduce the integral."""
    horizon, substeps, dt = 4, 2, 0.5
    h = dt / substeps
    m_stage, m_step = rk4_stage_matrices(horizon, substeps, h)
    times = np.array([j * h + c * h for j in range(horizon * substeps) for c in (0.0, 0.5, 0.5, 1.0)])
    rate = 1.0 + 2 * times - 3 * times**3
    y = lambda t: t + t**2 - 0.75 * t**4  # noqa: E731
    np.testing.assert_allclose(m_step.double().numpy() @ rate, y(dt * np.arange(1, horizon + 1)), rtol=1e-5)
    # stage values are RK4's intermediate estimates, not exact ones; the first stage of each step is exact
    np.testing.assert_allclose((m_stage.double().numpy() @ rate)[::4], y(times[::4]), rtol=1e-5, atol=1e-6)


def test_metadata_describes_the_model(exported: dict) -> None:
    pinn, path = exported[("6dof", "rollout-channels")]
    model = onnx.load(str(path))
    onnx.checker.check_model(model, full_check=True)
    meta = {p.key: p.value for p in model.metadata_props}
    with open_model(path, Expectation("rollout", "6dof", dt_s=1.0)) as m:
        f = m.metadata.fields
    assert f["variant"] == "6dof" and f["kind"] == "rollout" and f["layout"] == "channels"
    assert f["feature_names"] == list(pinn.config.input_names)
    assert f["output_names"] == list(pinn.config.output_names)
    assert f["dt_s"] == 1.0 and f["substeps"] == 2 and f["horizon"] == H
    assert f["model_config"] == pinn.config.as_dict()
    np.testing.assert_allclose(f["scaling"]["in_std"], pinn.in_std.numpy(), rtol=1e-7)
    assert f["vehicle"] == pinn.vehicle.as_dict() and f["vehicle_fingerprint"] == pinn.vehicle.fingerprint()
    assert m.metadata.vehicle.fingerprint() == pinn.vehicle.fingerprint()
    assert f["actuators"] == pinn.vehicle.actuators.as_dict()
    assert f["dataset_sha256"] == "ab" * 32 and f["train_config"] == {"epochs": 1}
    assert f["torch_version"] == torch.__version__ and f["opset"] == 17
    assert [t["name"] for t in f["inputs"]] == ["x0", "actions", "reference", "a_prev", "q_s", "q_a", "q_v",
                                                "disturbance", "a_ref"]  # fmt: skip
    assert f["inputs"][7]["shape"] == [6] and f["inputs"][7]["components"] == ["u", "v", "w", "p", "q", "r"]
    assert f["inputs"][1]["shape"] == ["K", H, 3] and f["dynamic_axes"]["actions"] == {"0": "K"}
    assert json.loads(meta["state_units"])[0] == "m"
    graph_inputs = [(i.name, [d.dim_param or d.dim_value for d in i.type.tensor_type.shape.dim])
                    for i in model.graph.input]  # fmt: skip
    assert graph_inputs[1] == ("actions", ["K", H, 3])


def test_verification_fails_for_another_model(exported: dict) -> None:
    _, path = exported[("attitude", "dynamics")]
    with pytest.raises(VerificationError, match="differs from torch"):
        verify_graph(random_pinn("attitude", seed=9, fin_inputs="held"), "dynamics", path, ExportConfig(horizon=H))


def test_rollout_verification_fails_for_a_slightly_different_model(exported: dict) -> None:
    """The float64 arbiter of the rollout check accepts fp32 rounding only: a model 1 % off in one weight (states
    2.3e-5 apart, just past rtol) is as far from the exact rollout, far more than torch's fp32 is, and is refused."""
    pinn, path = exported[("attitude", "rollout-channels")]
    other = copy.deepcopy(pinn)
    with torch.no_grad():
        next(m for m in other.net if isinstance(m, torch.nn.Linear)).weight[0, 0] *= 1.01
    with pytest.raises(VerificationError, match="differs from torch"):
        verify_graph(other, "rollout", path, ExportConfig(horizon=H))


def test_channel_layout_refuses_nu_dot_from_tau() -> None:
    with pytest.raises(LayoutError, match="batch"):
        rollout_graph(random_pinn("6dof", nu_dot_from_tau=True), "channels", H)


def test_cli_exports_and_verifies_a_checkpoint(tmp_path: Path, dataset_path: Path) -> None:
    pinn = random_pinn("attitude")
    ckpt = save_checkpoint(tmp_path / "m.pt", pinn, dataset={"sha256": "cd" * 32}, train_config={}, epoch=3)
    rc = main([str(ckpt), "--out-dir", str(tmp_path / "o"), "--horizon", "2", "--dataset", str(dataset_path)])
    assert rc == 0
    assert (tmp_path / "o" / "m.dynamics.onnx").is_file() and (tmp_path / "o" / "m.rollout.onnx").is_file()
    with open_model(tmp_path / "o" / "m.rollout.onnx", Expectation("rollout", "attitude", 1.0, horizon=2)) as m:
        assert m.metadata.fields["checkpoint"] == str(ckpt) and m.metadata.fields["dataset_sha256"] == "cd" * 32
    assert main([str(ckpt), "--out-dir", str(tmp_path / "o"), "--variant", "6dof"]) == 2
    with pytest.raises(ExportError, match="horizon"):
        ExportConfig(horizon=0)


def test_channel_layout_is_as_precise_as_torch_with_trained_like_scaling(dataset_path: Path, tmp_path: Path) -> None:
    """Parity of the folded channel graph under data-fitted scaling, σ of cos φ, cos θ at the floor (μ/σ ≈ 1000).

    (The cancellation that folding μ into the bias caused was found on a trained checkpoint; random weights do not
    amplify it past 1e-5, so this is a parity check on realistic scaling, not a reproduction of that failure.)"""
    from export.training import fit_scaling, trajectories
    from runtime.core.dataset import load_dataset

    torch.manual_seed(3)
    config = PinnConfig(variant="6dof", hidden_layers=3, width=32)
    ds = load_dataset(dataset_path)
    in_mean, in_std, out_mean, out_std = fit_scaling(config, trajectories(ds, "train", "6dof"), ds.vehicle)
    for name in ("cos_phi", "cos_theta"):  # σ at fit_scaling's floor, as a longer run of small roll and pitch gives
        i = config.input_names.index(name)
        in_mean[i], in_std[i] = 0.9995, 1e-3
    pinn = Pinn(config, in_mean, in_std, out_mean, out_std, vehicle=MICRO).eval()
    path = export_graph(pinn, "rollout", tmp_path / "r.onnx", ExportConfig(horizon=6), PROVENANCE)
    errors = verify_graph(pinn, "rollout", path, ExportConfig(horizon=6), recorded_samples(dataset_path, "6dof"))
    assert errors["dataset/states"] <= 1e-5 and errors["dataset/costs"] <= 1e-5, errors


def test_fp32_arbiter_is_per_component_and_refuses_nan() -> None:
    from export.export_model import ARBITER_CEILING, relative_error, within_fp32_rounding

    exact = np.linspace(1.0, 2.0, 12).reshape(4, 3)
    scale = np.abs(exact).max(0)
    torch32 = exact.copy()
    torch32[0, 0] += 3e-5 * scale[0]  # torch's rounding is large in one element of component 0
    good = exact.copy()
    good[0, 0] += 4e-5 * scale[0]
    assert within_fp32_rounding(good, torch32, exact, scale, 1e-5)
    other_order = exact.copy()
    other_order[3, 0] -= 5e-5 * scale[0]  # another fp32 order rounds another element of the same component
    assert within_fp32_rounding(other_order, torch32, exact, scale, 1e-5)
    beyond = exact.copy()
    beyond[3, 0] += 8e-5 * scale[0]  # more than twice torch's worst in the component, and rtol
    assert not within_fp32_rounding(beyond, torch32, exact, scale, 1e-5)
    bad = exact.copy()
    bad[3, 2] += 3e-5 * scale[2]  # as large, but in a component where torch is exact: not rounding
    assert not within_fp32_rounding(bad, torch32, exact, scale, 1e-5)
    assert not within_fp32_rounding(np.where(exact > 1.9, np.nan, exact), torch32, exact, scale, 1e-5)
    wild = exact * (1 + 2 * ARBITER_CEILING)
    assert not within_fp32_rounding(wild, wild, exact, scale, 1e-5)  # torch itself too far: no allowance
    assert relative_error(np.array([1.0, np.nan]), np.array([1.0, 1.0])) == math.inf


@pytest.mark.parametrize("variant", ["6dof", "attitude"])
def test_fossen_model_exports_with_parity_and_runs_in_the_runtime(variant: str, dataset_path: Path,
                                                                  tmp_path: Path) -> None:  # fmt: skip
    """The structured model through the same two graphs: batch layout (auto), channels refused, parity with torch,
    and the fused graph's costs against the numpy rollout of its dynamics graph."""
    from export.training import fit_scaling, trajectories
    from runtime.core.dataset import load_dataset

    ds = load_dataset(dataset_path)
    torch.manual_seed(4)
    c = PinnConfig(variant=variant, model="fossen", substeps=2, hidden_layers=2, width=16)
    pinn = Pinn(c, *fit_scaling(c, trajectories(ds, "train", variant), ds.vehicle), vehicle=ds.vehicle)
    # away from the near-zero initial heads (4x their scale), so that the check compares a working model; at 0.3
    # three of eight seeds' random forces drive the sway to 2.7 m/s in 3 steps, where the stiffness bound acts and
    # RK4's fp32 rollouts (torch's and onnxruntime's alike) part from float64 by 1e-4: a chaotic model, not a check
    with torch.no_grad():
        for net in (pinn.field.trunk, pinn.field.gain_net, pinn.field.thrust_net):
            if net is not None:
                net[-1].weight.normal_(0.0, 0.1)
    pinn.eval()
    with pytest.raises(LayoutError, match="batch"):
        rollout_graph(pinn, "channels", H)
    recorded = recorded_samples(dataset_path, variant)
    dyn = export_graph(pinn, "dynamics", tmp_path / "f.dyn.onnx", ExportConfig(horizon=H), PROVENANCE)
    roll = export_graph(pinn, "rollout", tmp_path / "f.roll.onnx", ExportConfig(horizon=H, layout="batch"), PROVENANCE)
    for kind, path in (("dynamics", dyn), ("rollout", roll)):
        errors = verify_graph(pinn, kind, path, ExportConfig(horizon=H, layout="batch"), recorded)  # raises beyond
        assert max(v for k, v in errors.items() if kind == "dynamics" or k.endswith("costs")) <= 1e-5, errors
    case = rollout_cases(pinn, H, 32, seed=2, recorded=None)[0].feeds
    weights = CostWeights(tuple(case["q_s"].tolist()), tuple(case["q_a"].tolist()), tuple(case["q_v"].tolist()))
    with open_model(roll, Expectation("rollout", variant, dt_s=1.0, layout="batch", horizon=H)) as rollout_model, \
            open_model(dyn, Expectation("dynamics", variant, dt_s=1.0)) as dynamics:  # fmt: skip
        assert rollout_model.metadata.fields["model_config"]["model"] == "fossen"
        costs = rollout_model.score(case["x0"], case["actions"], case["reference"], case["a_prev"], weights)
        m = dynamics.metadata
        ref, _ = score(RolloutSpec(m.variant, m.feature_names, m.dt_s, m.substeps), dynamics.evaluate, case["x0"],
                       case["actions"], case["reference"], case["a_prev"], *weights.arrays(np.float64))  # fmt: skip
    assert relative_error(costs, ref) <= 1e-5 and np.ptp(costs) > 1e-3 * np.abs(costs).max()
    # the 6dof graph holds the export form (`export_form`): D ν one MatMul at each of the rollout's 4·H·substeps
    # field evaluations, where the training's per-row form has a Mul and a ReduceSum; both verify
    per_row = ExportConfig(horizon=H, layout="batch", export_form=False)
    flat = export_graph(pinn, "rollout", tmp_path / "f.rows.onnx", per_row, PROVENANCE)
    verify_graph(pinn, "rollout", flat, per_row, recorded)
    ops = [collections.Counter(n.op_type for n in onnx.load(p).graph.node) for p in (roll, flat)]
    evaluations = 4 * H * c.substeps if variant == "6dof" else 0
    assert ops[0]["MatMul"] - ops[1]["MatMul"] == evaluations == ops[1]["ReduceSum"] - ops[0]["ReduceSum"], ops
