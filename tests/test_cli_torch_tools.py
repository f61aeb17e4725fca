"""The torch tools' command lines (auv-train, auv-eval, auv-export, auv-ablation, auv-sweep): a bad input is one
line and exit 2, Ctrl-C one line and exit 130, and a failed run leaves a good output byte for byte as it was, with no
temporary file beside it. The tools run in-process on tiny datasets and models."""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from export import export_model
from export.checkpoint import load_checkpoint, save_checkpoint
from export.export_model import VerificationError
from export.model import Pinn, PinnConfig
from export.training import TrainConfig, Trainer
from runtime.core.dataset import Dataset, save_dataset
from runtime.core.vehicle import builtin
from tests.vehicles import MICRO
from tools import evaluate, train
from tools.datagen import GeneratorConfig, generate
from tools.study import ablation, sweep

TINY = ["--hidden-layers", "1", "--width", "8", "--steps", "2"]
TOOLS: dict[str, Callable[[list[str] | None], int]] = {"auv-train": train.main, "auv-eval": evaluate.main,
                                                       "auv-export": export_model.main, "auv-ablation": ablation.main,
                                                       "auv-sweep": sweep.main}  # fmt: skip


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Inputs good and bad: datasets, checkpoints, a text file under each suffix, a folder, a plain file."""
    d = tmp_path_factory.mktemp("inputs")
    sim = generate(GeneratorConfig(n_trajectories=4, duration_s=20.0, n_train=2, n_val=1, seed=4), MICRO)
    field = generate(GeneratorConfig(profile="field", n_trajectories=3, duration_s=20.0, n_train=2, seed=4), MICRO)
    paths = {"sim": save_dataset(sim, d / "sim.npz"), "field": save_dataset(field, d / "field.npz")}
    header = {**field.header, "generator": {k: v for k, v in field.header["generator"].items()
                                            if k != "derivative_window_s"}}  # fmt: skip
    paths["no_window"] = save_dataset(Dataset(header=header, arrays=field.arrays), d / "no_window.npz")
    remus = generate(GeneratorConfig(n_trajectories=3, duration_s=20.0, n_train=1, n_val=1, seed=4),
                     builtin("remus100"))  # fmt: skip
    paths["remus"] = save_dataset(remus, d / "remus.npz")
    no_test = {**sim.header, "split": {**sim.header["split"], "test": []}}
    paths["no_test"] = save_dataset(Dataset(header=no_test, arrays=sim.arrays), d / "no_test.npz")
    torch.manual_seed(0)
    paths["ckpt"] = save_checkpoint(d / "m.pt", Pinn(PinnConfig(hidden_layers=1, width=8), vehicle=MICRO),
                                    dataset={"sha256": sim.content_sha256}, train_config={}, epoch=3)  # fmt: skip
    for suffix in ("pt", "npz"):
        paths[f"text_{suffix}"] = d / f"text.{suffix}"
        paths[f"text_{suffix}"].write_text("time,depth\n0.0,1.5\n")
    paths["trunc_npz"] = d / "trunc.npz"
    paths["trunc_npz"].write_bytes(paths["sim"].read_bytes()[:300])
    paths["trunc_pt"] = d / "trunc.pt"
    paths["trunc_pt"].write_bytes(paths["ckpt"].read_bytes()[:300])
    paths["dir"] = d / "a_folder"
    paths["dir"].mkdir()
    paths["file"] = d / "a_file"
    paths["file"].write_text("x")
    return paths


def run_tool(tool: str, argv: list[str]) -> int:
    try:
        return TOOLS[tool](argv)
    except SystemExit as exc:  # the parser refusing an option value
        return int(exc.code or 0)


def listing(folder: Path) -> dict[str, bytes]:
    """Every file under folder (hidden ones too) and its bytes."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# (tool, argv with {placeholders} of `files`, text the one-line error must hold)
BAD_INPUTS = [
    ("auv-train", ["{sim}", "--out", "{tmp}/m.pt", "--resume", "{text_pt}"], "not a checkpoint written by auv-train"),
    ("auv-train", ["{sim}", "--out", "{tmp}/m.pt", "--resume", "{trunc_pt}"], "not a checkpoint written by auv-train"),
    ("auv-train", ["{sim}", "--out", "{tmp}/m.pt", "--resume", "{ckpt}", "--epochs", "2"], "nothing to train"),
    ("auv-train", ["{sim}", "--out", "{tmp}/m.pt", "--seed", "-1"], "--seed -1"),
    ("auv-train", ["{sim}", "--out", "{tmp}/m.pt", "--epochs", "0"], "--epochs 0"),
    ("auv-train", ["{sim}", "--out", "{dir}"], "--out"),
    ("auv-train", ["{sim}", "--out", "{file}/m.pt"], "is not a folder"),
    ("auv-train", ["{text_npz}", "--out", "{tmp}/m.pt"], "text.npz"),
    ("auv-train", ["{trunc_npz}", "--out", "{tmp}/m.pt"], "trunc.npz"),
    ("auv-train", ["{field}", "--out", "{tmp}/m.pt"], "simulation"),
    ("auv-train", ["{no_test}", "--out", "{tmp}/m.pt"], "no_test.npz: the dataset has no test trajectories (train 2, "),
    ("auv-eval", ["{ckpt}", "{no_test}"], "no_test.npz: the dataset has no test trajectories"),
    ("auv-eval", ["{ckpt}", "{remus}"], "remus.npz is of vehicle 'remus100'"),
    ("auv-train", ["{sim}", "--out", "{tmp}/m.pt", "--test-data", "{remus}"], "remus.npz is of vehicle 'remus100'"),
    ("auv-train", ["{sim}", "--out", "{tmp}/m.pt", "--test-data", "{tmp}/missing.npz"], "missing.npz"),
    ("auv-train", ["{sim}", "--out", "{tmp}/m.pt", "--lr", "nan"], "--lr nan"),
    ("auv-train", ["{sim}", "--out", "{tmp}/m.pt", "--time-budget", "-1"], "--time-budget -1"),
    ("auv-train", ["{sim}", "--out", "{tmp}/m.pt", "--torch-threads", "0"], "--torch-threads 0"),
    ("auv-train", ["{sim}", "--out", "{tmp}/m.pt", "--ensemble", "17"], "--ensemble 17"),
    ("auv-train", ["{sim}", "--out", "{tmp}/m.pt", "--monitor-every", "0"], "--monitor-every 0"),
    ("auv-train", ["{sim}", "--out", "{tmp}/m.pt", "--substeps", "1000000"], "--substeps 1000000"),
    ("auv-train", ["{sim}", "--out", "{tmp}/m.pt", "--activation", "sigmoid"], "sigmoid"),
    ("auv-train", ["{sim}", "--out", "{tmp}/m.pt", "--width", "0"], "--width 0"),
    ("auv-eval", ["{text_pt}", "{sim}"], "not a checkpoint written by auv-train"),
    ("auv-eval", ["{sim}", "{sim}"], "sim.npz: not a checkpoint written by auv-train (a zip archive of another kind: "
                                    "a dataset .npz?"),
    ("auv-eval", ["{ckpt}", "{sim}", "--substeps", "1000000"], "--substeps 1000000"),
    ("auv-eval", ["{ckpt}", "{text_npz}"], "text.npz"),
    ("auv-eval", ["{ckpt}", "{field}"], "field.npz"),
    ("auv-eval", ["{ckpt}", "{sim}", "--out", "{dir}"], "--out"),
    ("auv-eval", ["{ckpt}", "{sim}", "--out-dir", "{file}"], "--out-dir"),
    ("auv-export", ["{text_pt}", "--out-dir", "{tmp}"], "not a checkpoint written by auv-train"),
    ("auv-export", ["{ckpt}", "--out-dir", "{tmp}", "--dataset", "{tmp}/missing.npz"], "missing.npz"),
    ("auv-export", ["{ckpt}", "--out-dir", "{tmp}", "--dataset", "{text_npz}"], "text.npz"),
    ("auv-export", ["{ckpt}", "--out-dir", "{tmp}", "--dataset", "{trunc_npz}"], "trunc.npz"),
    ("auv-export", ["{ckpt}", "--out-dir", "{tmp}", "--dataset", "{field}"], "field.npz"),
    ("auv-export", ["{ckpt}", "--out-dir", "{file}"], "--out-dir"),
    ("auv-export", ["{ckpt}", "--out-dir", "{tmp}", "--horizon", "0"], "--horizon 0"),
    ("auv-export", ["{ckpt}", "--out-dir", "{tmp}", "--opset", "99"], "--opset 99"),
    ("auv-export", ["{ckpt}", "--out-dir", "{tmp}", "--name", "sub/m"], "--name"),
    ("auv-export", ["{ckpt}", "--out-dir", "{tmp}", "--variant", "attitude"], "m.pt"),
    ("auv-ablation", ["{field}", "--out-dir", "{tmp}"], "field.npz"),
    ("auv-ablation", ["{sim}", "--out-dir", "{file}"], "--out-dir"),
    ("auv-ablation", ["{sim}", "--epochs", "0"], "--epochs 0"),
    ("auv-ablation", ["{sim}", "--w-state", "inf"], "--w-state inf"),
    ("auv-sweep", ["{text_npz}", "--out-dir", "{tmp}"], "text.npz"),
    ("auv-sweep", ["{sim}", "--out-dir", "{file}"], "--out-dir"),
    ("auv-sweep", ["{sim}", "--epochs", "-5"], "--epochs -5"),
]


@pytest.mark.parametrize("tool,argv,needle", BAD_INPUTS, ids=[f"{t} {' '.join(a)}" for t, a, _ in BAD_INPUTS])
def test_bad_input_is_one_line_and_exit_2(tool: str, argv: list[str], needle: str, files: dict[str, Path],
                                          tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    rc = run_tool(tool, [a.format(tmp=tmp_path, **files) for a in argv])
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert "Traceback" not in err and "\n" not in err and err.startswith(f"{tool}: error: "), err
    assert needle in err, err
    assert listing(tmp_path) == {}, "a refused run wrote something"


@pytest.mark.parametrize("tool,argv,target", [
    ("auv-train", ["{sim}", "--out", "{tmp}/m.pt", *TINY, "--epochs", "3"], "export.training.Trainer.window_loss"),
    ("auv-eval", ["{ckpt}", "{sim}", "--out", "{tmp}/s.json"], "tools.evaluate.evaluate_model"),
    ("auv-export", ["{ckpt}", "--out-dir", "{tmp}", "--horizon", "2"], "export.export_model.verify_graph"),
    # in this process (--workers 1), where the patched Trainer.run is the one called
    ("auv-ablation", ["{sim}", "--out-dir", "{tmp}/abl", "--epochs", "1", "--workers", "1"],
     "export.training.Trainer.run"),
    ("auv-sweep", ["{sim}", "--out-dir", "{tmp}/sw", "--epochs", "1", "--workers", "1"], "export.training.Trainer.run"),
])  # fmt: skip
def test_ctrl_c_is_one_line_and_exit_130(tool: str, argv: list[str], target: str, files: dict[str, Path],
                                         tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                         capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    def interrupt(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(target, interrupt)
    rc = run_tool(tool, [a.format(tmp=tmp_path, **files) for a in argv])
    err = capsys.readouterr().err.strip()
    assert rc == 130 and "Traceback" not in err and "\n" not in err and err.startswith(f"{tool}: interrupted"), err
    assert [p for p in listing(tmp_path) if "tmp" in p] == [], "a temporary file was left"


def test_train_ctrl_c_keeps_the_last_completed_epoch_to_resume_from(files: dict[str, Path], tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    """Interrupted half-way through epoch 3: M is left as it was, M.last.pt holds epoch 2 (not the half-updated
    weights), and resuming from it ends where an uninterrupted run does."""
    torch.set_num_threads(1)
    argv = [str(files["sim"]), *TINY, "--epochs", "4", "--batch-size", "16", "--select", "last", "--no-progress"]
    good = tmp_path / "m.pt"
    assert train.main([*argv, "--out", str(good)]) == 0
    before = good.read_bytes()
    assert train.main([*argv, "--out", str(tmp_path / "full.pt")]) == 0  # the same run, uninterrupted
    out = capsys.readouterr().out  # where the time went: Adam steps, and the rest
    assert re.search(r"s an epoch: [0-9.]+ s in 4 epochs of Adam steps \([0-9.]+ s each\), [0-9.]+ s in the "
                     r"monitor", out)  # fmt: skip
    real = Trainer.window_loss
    calls = [0]

    def window_loss(self: Trainer, *args: object) -> object:
        calls[0] += 1
        if calls[0] == 2 * math.ceil(len(self.windows) / self.tc.batch_size) + 2:  # 2nd batch of epoch 3
            raise KeyboardInterrupt
        return real(self, *args)

    monkeypatch.setattr(Trainer, "window_loss", window_loss)
    assert train.main([*argv, "--out", str(good)]) == 130
    err = capsys.readouterr().err.strip()
    last = tmp_path / "m.last.pt"
    assert err == (f"auv-train: interrupted; the last completed epoch (2) is kept in {last} (--resume {last}); "
                   f"{good} is unchanged")  # fmt: skip
    assert good.read_bytes() == before
    kept = load_checkpoint(last)
    assert kept.epoch == 2 and len(kept.history) == 2 and kept.optimizer_state is not None
    monkeypatch.setattr(Trainer, "window_loss", real)
    assert train.main([*argv, "--out", str(tmp_path / "resumed.pt"), "--resume", str(last)]) == 0
    resumed, full = load_checkpoint(tmp_path / "resumed.pt").model, load_checkpoint(tmp_path / "full.pt").model
    for k, v in full.state_dict().items():
        torch.testing.assert_close(resumed.state_dict()[k], v)
    assert {p.name for p in tmp_path.iterdir()} == {"m.pt", "m.last.pt", "full.pt", "resumed.pt"}
    calls[0] = 0  # interrupted on a new output: it says so, not "unchanged"
    monkeypatch.setattr(Trainer, "window_loss", window_loss)
    assert train.main([*argv, "--out", str(tmp_path / "new.pt")]) == 130
    assert capsys.readouterr().err.strip().endswith(f"{tmp_path / 'new.pt'} was not written")
    assert not (tmp_path / "new.pt").exists()


def test_train_failure_leaves_a_good_checkpoint(files: dict[str, Path], tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch,
                                                capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    """A loss that diverges in the run's first epoch: exit 2, M untouched. One that diverges later: the run ends
    with the last good epoch's weights and says why (a guard never turns a training into no model)."""
    argv = [str(files["sim"]), "--out", str(tmp_path / "m.pt"), *TINY, "--no-progress"]
    assert train.main([*argv, "--epochs", "2"]) == 0
    good = listing(tmp_path)
    assert list(good) == ["m.pt"]
    for refused in (["--epochs", "0"], ["--resume", str(files["text_pt"])], ["--seed", "-1"]):
        assert run_tool("auv-train", [*argv, *refused]) == 2
        assert listing(tmp_path) == good
    real_config, real_loss = train.train_config, Trainer.window_loss
    monkeypatch.setattr(train, "train_config", lambda args: TrainConfig(**{**real_config(args).as_dict(),
                                                                           "checkpoint_every": 1}))  # fmt: skip
    diverge_from = {"epoch": 0}

    def diverge(self: Trainer, *args: object) -> tuple[torch.Tensor, dict[str, float]]:
        loss, parts = real_loss(self, *args)
        return (loss * math.nan, parts) if self.epoch >= diverge_from["epoch"] else (loss, parts)

    monkeypatch.setattr(Trainer, "window_loss", diverge)
    capsys.readouterr()
    assert train.main([*argv, "--epochs", "4"]) == 2
    assert "epoch 1: the loss became nan (diverged) after 8 rollbacks" in capsys.readouterr().err
    assert listing(tmp_path) == good
    diverge_from["epoch"] = 2
    assert train.main([*argv, "--epochs", "4"]) == 0
    out = capsys.readouterr().out
    assert "stopped after epoch 2: epoch 3: the loss became nan (diverged)" in out
    assert "stopped with the weights of epoch 2" in out
    after = listing(tmp_path)
    assert list(after) == ["m.pt"] and after["m.pt"] != good["m.pt"]
    kept = load_checkpoint(tmp_path / "m.pt")
    assert kept.epoch == 2 and all(torch.isfinite(p).all() for p in kept.model.parameters())


def test_an_input_given_as_the_output_is_refused_and_kept(files: dict[str, Path], tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    """A successful run would destroy it: auv-train's dataset, auv-eval's checkpoint or dataset as --out."""
    for path in ("sim", "ckpt"):  # copies: the module's files stay as they are for the other tests
        (tmp_path / files[path].name).write_bytes(files[path].read_bytes())
    sim, ckpt = tmp_path / files["sim"].name, tmp_path / files["ckpt"].name
    before = listing(tmp_path)
    for tool, argv, given in (("auv-train", [str(sim), *TINY, "--epochs", "1", "--out", str(sim)], sim),
                              ("auv-train", [str(sim), "--test-data", str(ckpt), "--out", str(ckpt)], ckpt),
                              ("auv-eval", [str(ckpt), str(sim), "--out", str(ckpt)], ckpt),
                              ("auv-eval", [str(ckpt), str(sim), "--out", str(tmp_path / "." / sim.name)], sim)):
        capsys.readouterr()
        assert run_tool(tool, argv) == 2, (tool, argv)
        err = capsys.readouterr().err.strip()
        assert f"{tool}: error: --out " in err and f"is an input of this run ({given})" in err
        assert len(err.splitlines()) == 1
        assert listing(tmp_path) == before, (tool, argv)


def test_train_without_progress_bar_prints_a_line_per_monitored_epoch(files: dict[str, Path], tmp_path: Path,
                                                                      caplog: pytest.LogCaptureFixture,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    argv = [str(files["sim"]), "--out", str(tmp_path / "m.pt"), *TINY, "--epochs", "4", "--monitor-every", "2"]
    with caplog.at_level("INFO"):
        assert train.main([*argv, "--no-progress"]) == 0
    lines = [r.getMessage() for r in caplog.records if ": epoch " in r.getMessage()]
    assert [line.split(",")[0] for line in lines] == ["train 6dof: epoch 2/4", "train 6dof: epoch 4/4"]
    assert "validation score" in lines[0]
    capsys.readouterr()
    assert train.main(argv) == 0  # stderr is a pipe here: the bar's lines, the last one at 100 %
    assert "train 6dof: 100.0% (4/4 epochs" in capsys.readouterr().err


def test_export_failure_leaves_a_good_pair(files: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                           caplog: pytest.LogCaptureFixture,
                                           capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    argv = [str(files["ckpt"]), "--out-dir", str(tmp_path), "--horizon", "2"]
    with caplog.at_level("INFO"):
        assert export_model.main([*argv, "--dataset", str(files["sim"])]) == 0
    log = "\n".join(r.getMessage() for r in caplog.records)
    assert "tracing the rollout graph" in log and "verifying the rollout graph" in log
    good = listing(tmp_path)
    assert list(good) == ["m.dynamics.onnx", "m.rollout.onnx"]
    for bad in ("text_npz", "trunc_npz", "field"):
        assert export_model.main([*argv, "--horizon", "3", "--dataset", str(files[bad])]) == 2
        assert listing(tmp_path) == good, bad
    real = export_model.verify_graph

    def rollout_fails(pinn: Pinn, kind: str, *args: object, **kwargs: object) -> dict[str, float]:
        if kind == "rollout":
            raise VerificationError("rollout: onnxruntime differs from torch")
        return real(pinn, kind, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(export_model, "verify_graph", rollout_fails)
    assert export_model.main([*argv, "--horizon", "3"]) == 2
    assert "differs from torch" in capsys.readouterr().err
    assert listing(tmp_path) == good  # the verified dynamics file is not moved in alone either


def test_eval_failure_leaves_good_scores_and_plots(files: dict[str, Path], tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture,
                                                   capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    argv = [str(files["ckpt"]), str(files["sim"]), "--out", str(tmp_path / "s.json"), "--out-dir",
            str(tmp_path / "plots")]  # fmt: skip
    assert evaluate.main(argv) == 0
    good = listing(tmp_path)
    assert sorted(good) == ["plots/forecast_angles_positions.png", "plots/forecast_velocities.png",
                            "plots/r2_distribution.png", "s.json"]  # fmt: skip

    def disk_full(*args: object) -> Path:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(evaluate, "plot_r2_distribution", disk_full)
    assert evaluate.main(argv) == 2
    assert listing(tmp_path) == good
    assert evaluate.main([str(files["text_pt"]), *argv[1:]]) == 2
    assert listing(tmp_path) == good
    monkeypatch.undo()
    attitude = save_checkpoint(tmp_path / "att.pt", Pinn(PinnConfig(variant="attitude", hidden_layers=1, width=8),
                                                         vehicle=MICRO),
                               dataset={}, train_config={}, epoch=0)  # fmt: skip
    capsys.readouterr()
    with caplog.at_level("WARNING"):  # a header with gyro noise but no derivative_window_s (a KeyError before)
        assert evaluate.main([str(attitude), str(files["no_window"])]) == 0
    assert any("derivative_window_s" in r.getMessage() for r in caplog.records)
    # the first line says which model it is (PinnConfig's own default is the paper's network)
    assert "att.pt: attitude, the paper's network (mlp) 1x8 tanh, ν̇ from τ: False;" in capsys.readouterr().out
    structured = save_checkpoint(tmp_path / "fossen.pt", Pinn(PinnConfig(variant="attitude", model="fossen",
                                                                         hidden_layers=1, width=8), vehicle=MICRO),
                                 dataset={}, train_config={}, epoch=0)  # fmt: skip
    assert evaluate.main([str(structured), str(files["no_window"])]) == 0
    out = capsys.readouterr().out
    assert "fossen.pt: attitude, the structured model (fossen), its damping network 1x8 tanh;" in out


def test_ablation_and_sweep_failures_leave_their_folders(files: dict[str, Path], tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    abl, sw = tmp_path / "abl", tmp_path / "sw"
    abl.mkdir()
    sw.mkdir()
    (abl / "ablation.md").write_text("good table\n")
    (abl / "row0.pt").write_bytes(b"good checkpoint")
    (sw / "sweep.md").write_text("good table\n")
    (sw / "sweep.png").write_bytes(b"good plot")
    good = listing(tmp_path)

    def row_then_fail(rows: object, ds: object, out_dir: Path, *scale: object) -> list[object]:
        (out_dir / "row0.pt").write_bytes(b"a new row, then a failure")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(ablation, "run", row_then_fail)
    assert ablation.main([str(files["sim"]), "--out-dir", str(abl), "--epochs", "1"]) == 2
    one = {"value": 1, "train_loss": 1.0, "test_mse": 1.0, "test_r2": 0.0, "test_r2_median": 0.0, "wall_s": 0.0}
    monkeypatch.setattr(sweep, "sweep", lambda *args: {"width": [one]})

    def plot_fails(*args: object) -> Path:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(sweep, "plot", plot_fails)
    assert sweep.main([str(files["sim"]), "--out-dir", str(sw), "--which", "width"]) == 2
    assert listing(tmp_path) == good
    assert sorted(p.name for p in tmp_path.iterdir()) == ["abl", "sw"]  # no staging folder left beside them


def test_ablation_writes_its_table_and_rows(files: dict[str, Path], tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    out = tmp_path / "abl"
    assert ablation.main([str(files["sim"]), "--out-dir", str(out), "--epochs", "1", "--no-constrained",
                          "--workers", "1"]) == 0  # fmt: skip  # (the Ray path: test_tasks)
    assert sorted(p.name for p in out.iterdir()) == ["ablation.md", "row0.pt", "row1.pt", "row2.pt", "row3.pt"]
    assert "| multi-step |" in (out / "ablation.md").read_text() and f"wrote {out}" in capsys.readouterr().out
