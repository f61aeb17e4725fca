"""The PINN tools: eigenvalue analysis, trap measurements and the one-line errors of every CLI."""

from __future__ import annotations

import numpy as np
import pytest

from tests.vehicles import MICRO, MICRO_HYDRO
from tools import eigen, evaluate, train
from tools.datagen import GeneratorConfig, generate
from tools.study import ablation, sweep, traps


def test_rk4_amplification_and_cruise_eigenvalues():
    assert abs(eigen.rk4_amplification(-2.785)) == pytest.approx(1.0, abs=2e-3)
    assert abs(eigen.rk4_amplification(2.8j)) < 1.0 < abs(eigen.rk4_amplification(2.9j))
    lam, modes = eigen.analyse(15.0, 1.0, (1, 4), MICRO_HYDRO)
    assert np.all(lam.real < 0)  # a straight, level cruise is a stable equilibrium of the plant
    assert max(m.abs_h_lambda for m in modes[4]) == pytest.approx(max(m.abs_h_lambda for m in modes[1]) / 4)


def test_exact_field_forecast_is_good_with_substeps():
    ds = generate(GeneratorConfig(n_trajectories=2, duration_s=30.0, n_train=1, seed=1), MICRO)
    from export.evaluation import score
    from export.training import trajectories

    test = trajectories(ds, "test", "6dof")
    pred = traps.exact_forecast(test.x[:, 0], test.a[..., 1:3], test.a[..., 0], 1.0, 4, MICRO_HYDRO)
    s = score("6dof", test.x, pred, test.angle_index)
    assert s.r2_pooled[6] > 0.99  # u from the exact vector field


@pytest.mark.parametrize("main,argv,needle", [
    (train.main, ["missing.npz", "--out", "x.pt"], "missing.npz"),
    (evaluate.main, ["missing.pt", "missing.npz"], "missing.pt"),
    (ablation.main, ["missing.npz"], "missing.npz"),
    (sweep.main, ["missing.npz"], "missing.npz"),
    (traps.main, ["missing.npz"], "missing.npz"),
    (eigen.main, ["--thrust", "-3"], "-3"),
])  # fmt: skip
def test_cli_errors_are_one_line(main, argv, needle, capsys):
    try:
        rc = main(argv)
    except SystemExit as exc:  # a bad option value, refused by the parser
        rc = exc.code
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and ": error: " in err and needle in err


@pytest.mark.parametrize("main", [train.main, evaluate.main, ablation.main, sweep.main, traps.main, eigen.main])
def test_cli_help(main, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0 and "usage:" in capsys.readouterr().out


def test_cli_bad_choice_is_one_line(capsys):
    with pytest.raises(SystemExit) as exc:
        train.main(["d.npz", "--out", "x.pt", "--variant", "7dof"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "7dof" in err
