"""Bad input to the data, analysis and closed-loop tools: one line naming the option or file, exit status 2, no
traceback; Ctrl-C one line and 130; a failed run leaves a good output byte-identical and no stray files."""

from __future__ import annotations

from pathlib import Path

import pytest

from runtime.core.cli import atomic_output, run_main
from tests.vehicles import MICRO
from tools import closed_loop, datagen, eigen, plot_dataset
from tools.study import traps

ROOT = Path(__file__).resolve().parents[1]
SMALL = ["--trajectories", "3", "--train", "1", "--val", "0", "--duration", "4", "--no-progress"]


def files_in(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("data") / "sim.npz"
    assert datagen.main([*SMALL, "--out", str(path)]) == 0
    return path


CASES = [
    (datagen.main, ["--trajectories", "0", "--out", "x.npz"], "--trajectories 0: expected an integer in [2, 1000]"),
    (datagen.main, ["--duration", "0", "--out", "x.npz"], "--duration 0: expected a finite number in [2, 3600]"),
    (datagen.main, ["--duration", "1e9", "--out", "x.npz"], "--duration 1e9"),
    (datagen.main, ["--duration", "nan", "--out", "x.npz"], "--duration nan"),
    (datagen.main, ["--train", "0", "--out", "x.npz"], "--train 0"),
    (datagen.main, ["--seed", "-1", "--out", "x.npz"], "--seed -1: expected an integer in [0, 4294967295]"),
    (datagen.main, ["--trajectories", "1000000000", "--out", "x.npz"], "--trajectories 1000000000"),
    (datagen.main, ["--trajectories", "1000", "--out", "x.npz"], "more than the 2000000 this tool holds"),
    (datagen.main, ["--trajectories", "4", "--train", "4", "--out", "x.npz"], "--train 4: must be in 1..3"),
    (datagen.main, ["--train", "30", "--out", "x.npz"], "--train 30: must be in 1..23 (with --trajectories 24)"),
    (eigen.main, ["--substeps", "0"], "--substeps 0: expected an integer in [1, 64]"),
    (eigen.main, ["--thrust", "inf"], "--thrust inf"),
    (eigen.main, ["missing.npz"], "missing.npz: no such file"),
    (traps.main, ["missing.npz"], "missing.npz: no such file"),
    (traps.main, ["missing.npz", "--substeps", "-2"], "--substeps -2"),
    (plot_dataset.main, ["missing.npz", "--out-dir", "p"], "missing.npz: no such file"),
    (closed_loop.main, ["missing.onnx"], "missing.onnx: no such model file"),
    (closed_loop.main, ["m.onnx", "--duration", "1e9"], "--duration 1e9: expected a finite number in (0, 86400]"),
    (closed_loop.main, ["m.onnx", "--speed", "1e6"], "--speed 1e6"),
    (closed_loop.main, ["m.onnx", "--samples", "0"], "--samples 0"),
    (closed_loop.main, ["m.onnx", "--samples", "1"], "--samples 1: expected an integer in [2, 100000]"),
    (closed_loop.main, ["m.onnx", "--board-args", "'unclosed"], "--board-args / --runtime-args"),
]


@pytest.mark.parametrize("main,argv,message", CASES, ids=[f"{m.__module__}:{' '.join(a)}" for m, a, _ in CASES])
def test_bad_input_is_one_line_and_exit_2(main, argv, message, tmp_path, monkeypatch, capsys) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.chdir(tmp_path)
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2 and message in err and err.count("\n") == 1 and "Traceback" not in err, err
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "stray temporary files"


def test_datagen_checks_the_output_path_before_any_work(tmp_path: Path, monkeypatch, capsys) -> None:  # type: ignore[no-untyped-def]
    called = []
    monkeypatch.setattr(datagen, "generate", lambda *a, **k: called.append(1))
    assert datagen.main([*SMALL, "--out", str(tmp_path)]) == 2
    assert "is a folder; expected a file path" in capsys.readouterr().err and not called
    (tmp_path / "file").write_text("x")
    assert datagen.main([*SMALL, "--out", str(tmp_path / "file" / "x.npz")]) == 2
    assert "is not a folder" in capsys.readouterr().err and not called
    vehicle = tmp_path / "v.toml"  # the vehicle file given as the output
    vehicle.write_bytes((ROOT / "runtime" / "core" / "vehicles" / "micro_auv.toml").read_bytes())
    assert datagen.main([*SMALL, "--vehicle", str(vehicle), "--out", str(vehicle)]) == 2
    assert "is an input of this run" in capsys.readouterr().err and not called
    assert vehicle.read_bytes() == (ROOT / "runtime" / "core" / "vehicles" / "micro_auv.toml").read_bytes()


def test_datagen_failure_or_ctrl_c_leaves_the_good_dataset(small_dataset: Path, tmp_path: Path, monkeypatch,
                                                           capsys) -> None:  # type: ignore[no-untyped-def]  # fmt: skip
    out = tmp_path / "d.npz"
    out.write_bytes(small_dataset.read_bytes())
    before = files_in(tmp_path)
    real_save = datagen.save_dataset

    def save_then_fail(ds, path):  # type: ignore[no-untyped-def]
        real_save(ds, path)  # a complete temporary file exists when the failure comes
        raise OSError("disk full")

    monkeypatch.setattr(datagen, "save_dataset", save_then_fail)
    assert datagen.main([*SMALL, "--seed", "5", "--out", str(out)]) == 2
    assert "disk full" in capsys.readouterr().err
    assert files_in(tmp_path) == before and [p.name for p in tmp_path.iterdir()] == ["d.npz"]

    def interrupted(*a, **k):  # type: ignore[no-untyped-def]
        raise KeyboardInterrupt

    monkeypatch.setattr(datagen, "generate", interrupted)
    assert datagen.main([*SMALL, "--out", str(out)]) == 130
    err = capsys.readouterr().err
    assert err == "auv-datagen: interrupted\n" and files_in(tmp_path) == before


def test_plot_dataset_failure_leaves_the_plots_folder(small_dataset: Path, tmp_path: Path, monkeypatch,
                                                      capsys) -> None:  # type: ignore[no-untyped-def]  # fmt: skip
    out = tmp_path / "plots"
    assert plot_dataset.main([str(small_dataset), "--out-dir", str(out)]) == 0
    before = files_in(out)
    assert len(before) == 4  # 3-D view and three trajectories

    def fail_midway(ds, folder):  # type: ignore[no-untyped-def]
        (folder / "trajectories_3d.png").write_bytes(b"half")
        raise OSError("no space left")

    monkeypatch.setattr(plot_dataset, "plot_dataset", fail_midway)
    assert plot_dataset.main([str(small_dataset), "--out-dir", str(out)]) == 2
    assert files_in(out) == before and sorted(p.name for p in tmp_path.iterdir()) == ["plots"]


def test_atomic_output_and_run_main(tmp_path: Path) -> None:
    target = tmp_path / "never-written.txt"
    with pytest.raises(RuntimeError), atomic_output(target) as tmp:
        assert tmp.parent == target.parent and tmp.name.startswith(".never-written.tmp") and tmp.suffix == ".txt"
        raise RuntimeError("boom")
    assert not list(tmp_path.iterdir())

    def interrupt() -> int:
        raise KeyboardInterrupt

    assert run_main("tool", interrupt, on_interrupt=lambda: "kept x.pt") == 130
    assert run_main("tool", lambda: (_ for _ in ()).throw(ValueError("bad"))) == 2


def test_eigen_linearises_a_trained_model(small_dataset: Path, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    import torch

    from export.checkpoint import save_checkpoint
    from export.model import Pinn, PinnConfig

    torch.manual_seed(0)
    ckpt = save_checkpoint(tmp_path / "m.pt", Pinn(PinnConfig(hidden_layers=1, width=8), vehicle=MICRO), dataset={},
                           train_config={}, epoch=0)  # fmt: skip
    assert eigen.main([str(small_dataset), str(ckpt), "--substeps", "1"]) == 0
    out = capsys.readouterr().out
    assert "test samples: largest |λ| =" in out and "model " in out
    assert "keep the model's decaying modes stable:" in out
    # the choice auv-train --substeps auto makes for this dataset (the micro-AUV's file: 2), and the rule on the
    # model's own modes
    assert f"auv-train --substeps auto on {small_dataset}: 2 (" in out, out
    assert "the auto rule (auv-train --substeps auto) on the model's own modes: " in out
    assert eigen.main([str(ckpt)]) == 2  # no dataset to linearise at
    assert "give the dataset to linearise at first" in capsys.readouterr().err


def test_an_output_folder_that_cannot_be_written_is_named(tmp_path: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """A read-only folder (a read-only mount: as root, os.access is what sees it) is refused by name, before any
    work, not through the temporary file written into it later."""
    import os

    from runtime.core import cli

    folder = tmp_path / "ro"
    folder.mkdir()
    real = os.access
    monkeypatch.setattr(cli.os, "access", lambda p, mode: False if Path(p) == folder else real(p, mode))
    with pytest.raises(cli.OutputError, match=f"--out-dir {folder}: is not writable"):
        cli.check_output_dir(folder)
    assert cli.check_output_dir(tmp_path / "rw") == tmp_path / "rw"


def test_traps_names_the_profile_it_needs(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    """auv-traps forecasts with the simulator's exact vector field: a field dataset is refused as such, not as
    a model's."""
    from runtime.core.dataset import save_dataset
    from tools.datagen import GeneratorConfig, generate

    field = save_dataset(generate(GeneratorConfig(profile="field", n_trajectories=3, duration_s=10.0, n_train=1,
                                                  seed=1), MICRO), tmp_path / "field.npz")  # fmt: skip
    assert traps.main([str(field)]) == 2
    err = capsys.readouterr().err
    assert "field.npz: profile 'field', expected one of simulation, dvl" in err and "model" not in err
