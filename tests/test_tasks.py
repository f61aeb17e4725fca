"""Independent trainings as tasks (tools.tasks): sequential without Ray, Ray tasks with it, the same results."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from export.checkpoint import load_checkpoint
from runtime.core.dataset import save_dataset
from tests.vehicles import MICRO
from tools import tasks
from tools import train as train_cli
from tools.datagen import GeneratorConfig, generate


def test_one_worker_runs_in_order_in_this_process() -> None:
    lines: list[str] = []
    ended: list[tuple[int, object]] = []
    out = tasks.run_tasks(json.loads, [{"s": "1"}, {"s": "[2]"}, {"s": '"x"'}], workers=1, announce=lines.append,
                          on_result=lambda i, r: ended.append((i, r)))  # fmt: skip
    assert out == [1, [2], "x"] and lines == [] and ended == [(0, 1), (1, [2]), (2, "x")]


def test_without_ray_it_says_so_and_runs_sequentially(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(tasks, "ray_available", lambda: False)
    lines: list[str] = []
    assert tasks.run_tasks(json.loads, [{"s": "1"}, {"s": "2"}], announce=lines.append, what="cells") == [1, 2]
    assert lines == ["Ray is not installed (the `scale` extra): running 2 cells one after another"]
    with pytest.raises(ValueError, match="--ray-address ray://head:10001: Ray is not installed"):
        tasks.run_tasks(json.loads, [{"s": "1"}], ray_address="ray://head:10001")


def _member_weights(path: Path) -> dict[str, torch.Tensor]:
    return load_checkpoint(path).model.state_dict()


def test_ray_ensemble_equals_the_sequential_one(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                               request: pytest.FixtureRequest) -> None:  # fmt: skip
    """`auv-train --ensemble 2` as two Ray tasks on a local instance of 2 workers gives the members of the
    sequential run, bit for bit; a task's error comes back as the error itself."""
    pytest.importorskip("ray")
    ds = generate(GeneratorConfig(profile="field", n_trajectories=3, duration_s=30.0, n_train=2, seed=5), MICRO)
    data = save_dataset(ds, tmp_path / "f.npz")
    base = [str(data), "--variant", "attitude", "--hidden-layers", "2", "--width", "8", "--epochs", "3", "--steps",
            "2", "--no-progress", "--ensemble", "2", "--seed", "4"]  # fmt: skip
    assert train_cli.main([*base, "--out", str(tmp_path / "seq.pt"), "--workers", "1"]) == 0
    seq = capsys.readouterr()
    assert "Ray" not in seq.err
    assert train_cli.main([*base, "--out", str(tmp_path / "ray.pt"), "--workers", "2"]) == 0
    par = capsys.readouterr()
    assert "running 2 ensemble members as Ray tasks on a local Ray instance of 2 cores" in par.err
    import ray

    assert not ray.is_initialized()  # the instance run_tasks started, it shut down
    # the rest on one instance started here (run_tasks uses it and leaves it running): a start costs ~15 s
    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=256 * 2**20)
    request.addfinalizer(ray.shutdown)
    for i in range(2):
        a, b = _member_weights(tmp_path / f"seq.member{i}.pt"), _member_weights(tmp_path / f"ray.member{i}.pt")
        assert a.keys() == b.keys()
        for k in a:
            assert torch.equal(a[k], b[k]), f"member {i}: {k} differs between the Ray and the sequential run"
    assert not torch.equal(*(_member_weights(tmp_path / f"ray.member{i}.pt")["field.trunk.0.weight"] for i in range(2)))
    ended: list[tuple[int, object]] = []
    out = tasks.run_tasks(json.loads, [{"s": "[1]"}, {"s": "2"}, {"s": "3"}], workers=2, announce=lambda _: None,
                          on_result=lambda i, r: ended.append((i, r)))  # fmt: skip
    assert out == [[1], 2, 3] and sorted(ended, key=lambda e: e[0]) == [(0, [1]), (1, 2), (2, 3)]
    with pytest.raises(json.JSONDecodeError):
        tasks.run_tasks(json.loads, [{"s": "1"}, {"s": "{"}], workers=2, announce=lambda _: None)
