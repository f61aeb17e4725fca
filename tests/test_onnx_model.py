"""The on-vehicle loader (issue 4): refusal of truncated, corrupt, mismatched and under-described files, provider
selection established by a real run, configuration validation, sharded scoring equal to one session."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import onnx.numpy_helper
import pytest
import torch

from export.export_model import ExportConfig, Provenance, export_graph, rollout_cases
from export.model import Pinn, PinnConfig
from runtime.core.cost import CostWeights, CostWeightsError
from runtime.onnx_model import (
    ConfigError,
    Expectation,
    ModelFileError,
    ModelInputError,
    ModelMetadataError,
    ModelMismatchError,
    ProviderError,
    SessionConfig,
    open_model,
)
from tests.vehicles import MICRO

H = 2


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    torch.manual_seed(0)
    pinn = Pinn(PinnConfig(variant="attitude", hidden_layers=2, width=8), vehicle=MICRO).eval()
    out = tmp_path_factory.mktemp("models")
    cfg = ExportConfig(horizon=H)
    return {k: export_graph(pinn, k, out / f"{k}.onnx", cfg, Provenance()) for k in ("dynamics", "rollout")}


ROLLOUT = Expectation("rollout", "attitude", dt_s=1.0)


def edited(src: Path, dst: Path, drop: str | None = None, set_: tuple[str, str] | None = None) -> Path:
    model = onnx.load(str(src))
    props = {p.key: p.value for p in model.metadata_props}
    if drop:
        del props[drop]
    if set_:
        props[set_[0]] = set_[1]
    del model.metadata_props[:]
    onnx.helper.set_model_props(model, props)
    onnx.save(model, str(dst))
    return dst


def test_opens_and_reports_the_executing_provider(files: dict[str, Path]) -> None:
    cfg = SessionConfig(providers=("NoSuchExecutionProvider", "CPUExecutionProvider"))
    with open_model(files["dynamics"], Expectation("dynamics", "attitude", 1.0), cfg) as m:
        assert m.provider == "CPUExecutionProvider"
        assert m.provider_nodes["CPUExecutionProvider"] >= 3  # 3 Gemm layers at least ran in the probe
        out = m.evaluate(np.zeros((5, len(m.metadata.feature_names))))
        assert out.shape == (5, len(m.metadata.output_names)) and np.isfinite(out).all()
        with pytest.raises(ModelInputError, match="expected"):
            m.evaluate(np.zeros((5, 2)))


def test_refuses_truncated_empty_and_missing_files(files: dict[str, Path], tmp_path: Path) -> None:
    data = files["rollout"].read_bytes()
    (tmp_path / "cut.onnx").write_bytes(data[: len(data) // 2])
    (tmp_path / "empty.onnx").write_bytes(b"")
    (tmp_path / "junk.onnx").write_bytes(b"\x08\x07not a model at all" * 10)
    for name, pattern in (("cut", "truncated or corrupt"), ("empty", "empty"), ("junk", "truncated or corrupt"),
                          ("nothere", "no such")):  # fmt: skip
        with pytest.raises(ModelFileError, match=pattern) as info:
            open_model(tmp_path / f"{name}.onnx", ROLLOUT)
        assert "\n" not in str(info.value)


@pytest.mark.parametrize(
    "expect, pattern",
    [
        (Expectation("rollout", "6dof", 1.0), "variant 'attitude', expected '6dof'"),
        (Expectation("dynamics", "attitude", 1.0), "kind 'rollout', expected 'dynamics'"),
        (Expectation("rollout", "attitude", 0.5), "dt_s 1.0 s, expected 0.5 s"),
        (Expectation("rollout", "attitude", 1.0, layout="batch"), "layout 'channels', expected 'batch'"),
        (Expectation("rollout", "attitude", 1.0, horizon=10), "horizon 2, expected 10"),
    ],
)
def test_refuses_a_mismatch(files: dict[str, Path], expect: Expectation, pattern: str) -> None:
    with pytest.raises(ModelMismatchError, match=pattern):
        open_model(files["rollout"], expect)


@pytest.mark.parametrize("key", ["variant", "dt_s", "scaling", "vehicle", "dataset_sha256", "horizon", "format"])
def test_refuses_missing_metadata(files: dict[str, Path], tmp_path: Path, key: str) -> None:
    path = edited(files["rollout"], tmp_path / "m.onnx", drop=key)
    with pytest.raises(ModelMetadataError, match=key if key != "format" else "not an exported"):
        open_model(path, ROLLOUT)


def test_refuses_malformed_metadata(files: dict[str, Path], tmp_path: Path) -> None:
    for key, value, pattern in (("dt_s", '"fast"', "dt_s"), ("format_version", "1", "format_version 1"),
                                ("vehicle", '{"name": "x"}', "metadata 'vehicle'"),
                                ("variant", '"submarine"', "variant"), ("substeps", "0", "substeps")):  # fmt: skip
        path = edited(files["rollout"], tmp_path / f"{key}.onnx", set_=(key, value))
        with pytest.raises(ModelMetadataError, match=pattern):
            open_model(path, ROLLOUT)


def test_no_runnable_provider(files: dict[str, Path]) -> None:
    with pytest.raises(ProviderError, match="none of the providers"):
        open_model(files["rollout"], ROLLOUT, SessionConfig(providers=("NoSuchExecutionProvider",)))


def test_config_validation() -> None:
    for kwargs, pattern in (({"providers": ()}, "providers"), ({"intra_op_threads": 0}, "intra_op_threads"),
                            ({"shards": 100}, "shards"), ({"optimization": "max"}, "optimization")):  # fmt: skip
        with pytest.raises(ConfigError, match=pattern):
            SessionConfig(**kwargs)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="variant"):
        Expectation("rollout", "car", 1.0)
    with pytest.raises(CostWeightsError, match="q_a"):
        CostWeights(q_s=(1.0,) * 6, q_a=(1.0, -1.0, 0.0), q_v=(0.0,) * 3)


def test_shards_score_like_one_session(files: dict[str, Path]) -> None:
    torch.manual_seed(0)
    pinn = Pinn(PinnConfig(variant="attitude", hidden_layers=2, width=8),
                vehicle=MICRO).eval()  # the model of the fixture
    c = rollout_cases(pinn, H, 37, seed=1, recorded=None)[0].feeds
    w = CostWeights(tuple(c["q_s"].tolist()), tuple(c["q_a"].tolist()), tuple(c["q_v"].tolist()))
    args = (c["x0"], c["actions"], c["reference"], c["a_prev"], w)
    with open_model(files["rollout"], ROLLOUT) as one, open_model(files["rollout"], ROLLOUT,
                                                                  SessionConfig(shards=2)) as two:  # fmt: skip
        c1, s1 = one.score(*args, with_states=True)
        c2 = two.score(*args)
        assert c1.shape == (37,) and s1.shape == (37, H, 6)
        np.testing.assert_allclose(c1, c2, rtol=1e-6)  # a row at another position in a kernel block: 1 ulp
        with pytest.raises(ModelInputError, match="actions have shape"):
            one.score(c["x0"], c["actions"][:, :1], c["reference"], c["a_prev"], w)


def test_runtime_side_imports_no_torch() -> None:
    code = ("import sys, runtime.onnx_model, runtime.core.rollout, runtime.core.cost; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('torch', 'export', 'onnx')]; "
            "assert not bad, bad")  # fmt: skip
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).parents[1])


def test_inference_benchmark_runs_and_prints_its_floor() -> None:
    """auv-bench-inference end to end on a tiny problem: every row, the costs' parity with torch, the floor row."""
    out = subprocess.run([sys.executable, "-m", "tools.bench.inference", "--repeats", "1", "--samples", "40",
                          "--horizon", "2", "--torch-threads", "1"], capture_output=True, text=True, timeout=300,
                         cwd=Path(__file__).parents[1])  # fmt: skip
    assert out.returncode == 0, out.stderr
    rows = [line for line in out.stdout.splitlines() if line.startswith(("model evaluation", "rollout", "arithmetic"))]
    assert len(rows) == 16, out.stdout
    # the whole control step, beside pytorch_mppi's: plain, offset-free, sharded
    assert sum("runtime Mppi.command" in line for line in rows) == 3
    ratios = [line for line in out.stdout.splitlines() if "x pytorch_mppi's MPPI.command in the same run" in line]
    assert len(ratios) == 3 and all(float(line.split(": ")[-1].split("x")[0]) > 0 for line in ratios), out.stdout
    errors = [float(line.split()[-1]) for line in rows if "Mppi.command" not in line]  # a step's command: no cost
    assert max(errors) < 1e-5, out.stdout  # every variant computes what torch eager computes
    assert "network arithmetic alone:" in out.stdout and "best onnxruntime rollout scoring:" in out.stdout


def test_inference_benchmark_times_a_fossen_model_in_its_batch_layout(tmp_path: Path) -> None:
    """A fossen checkpoint (nothing to fold: auv-export writes it in the batch layout): the same rows but the
    channel layout's, the runtime's MPPI step on the batch graph, the 6dof graph in the training's per-row form
    beside the exported one, and no folded-network floor."""
    from export.checkpoint import save_checkpoint
    from export.model import Pinn, PinnConfig
    from export.training import fit_scaling, trajectories
    from tests.vehicles import MICRO
    from tools.datagen import GeneratorConfig, generate

    ds = generate(GeneratorConfig(n_trajectories=2, duration_s=20.0, n_train=1, seed=3), MICRO)
    torch.manual_seed(0)
    c = PinnConfig(model="fossen", substeps=2, hidden_layers=2, width=16)
    pinn = Pinn(c, *fit_scaling(c, trajectories(ds, "train", "6dof"), ds.vehicle), vehicle=ds.vehicle)
    ckpt = save_checkpoint(tmp_path / "f.pt", pinn, dataset={}, train_config={}, epoch=1)
    out = subprocess.run([sys.executable, "-m", "tools.bench.inference", str(ckpt), "--repeats", "1", "--samples",
                          "40", "--horizon", "2", "--torch-threads", "1"], capture_output=True, text=True,
                         timeout=300, cwd=Path(__file__).parents[1])  # fmt: skip
    assert out.returncode == 0, out.stderr
    rows = [line for line in out.stdout.splitlines() if line.startswith(("model evaluation", "rollout", "arithmetic"))]
    assert len(rows) == 12 and not any("channels" in line for line in rows), out.stdout
    assert sum("per-row damping (as trained)" in line for line in rows) == 1, out.stdout
    assert sum("runtime Mppi.command" in line and "batch scoring" in line for line in rows) == 2, out.stdout
    errors = [float(line.split()[-1]) for line in rows if "Mppi.command" not in line]
    assert max(errors) < 1e-5, out.stdout
    assert "network arithmetic alone:" not in out.stdout and "best onnxruntime rollout scoring:" in out.stdout


def version_2(src: Path, dst: Path) -> Path:
    """A graph as format version 2 wrote it: no disturbance and a_ref inputs (here: the same graph with both bound
    to zero constants, so that it computes the model alone), metadata format_version 2."""
    model = onnx.load(str(src))
    for name in ("disturbance", "a_ref"):
        graph_input = next(i for i in model.graph.input if i.name == name)
        shape = [d.dim_value for d in graph_input.type.tensor_type.shape.dim]
        model.graph.input.remove(graph_input)
        model.graph.initializer.append(onnx.numpy_helper.from_array(np.zeros(shape, dtype=np.float32), name))
    props = {p.key: p.value for p in model.metadata_props}
    props["format_version"] = "2"
    props["inputs"] = json.dumps([t for t in json.loads(props["inputs"]) if t["name"] not in ("disturbance", "a_ref")])
    del model.metadata_props[:]
    onnx.helper.set_model_props(model, props)
    onnx.save(model, str(dst))
    return dst


def test_a_format_version_2_graph_loads_and_runs_as_the_model_alone(files: dict[str, Path], tmp_path: Path) -> None:
    old = version_2(files["rollout"], tmp_path / "v2.onnx")
    g = np.random.default_rng(0)
    x0, actions, ref, a_prev = g.normal(size=6) * 0.1, g.normal(size=(16, H, 3)) * 0.1, np.zeros((H, 6)), np.zeros(3)
    w = CostWeights(q_s=(1.0,) * 6, q_a=(0.1,) * 3, q_v=(0.1,) * 3)
    with open_model(old, ROLLOUT) as m_old, open_model(files["rollout"], ROLLOUT) as m_new:
        assert not m_old.offset_free and m_new.offset_free
        np.testing.assert_allclose(m_old.score(x0, actions, ref, a_prev, w), m_new.score(x0, actions, ref, a_prev, w),
                                   rtol=1e-6)  # fmt: skip
        d = np.full(3, 1e-3)
        assert not np.allclose(m_new.score(x0, actions, ref, a_prev, w, disturbance=d),
                               m_new.score(x0, actions, ref, a_prev, w))  # fmt: skip
        with pytest.raises(ModelInputError, match="format version 2 has no disturbance input: re-export"):
            m_old.score(x0, actions, ref, a_prev, w, disturbance=d)
        with pytest.raises(ModelInputError, match="disturbance holds a non-finite value"):
            m_new.score(x0, actions, ref, a_prev, w, disturbance=np.array([0.0, np.nan, 0.0]))
