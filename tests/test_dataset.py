"""Data generation and the dataset format (issue 2): determinism, content, round trip, refusal of bad files."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from runtime.core.dataset import HEADER_KEY, Dataset, DatasetError, content_hash, load_dataset, save_dataset
from tests.vehicles import MICRO, MICRO_HYDRO
from tools.datagen import GeneratorConfig, generate

DEG = math.pi / 180


@pytest.fixture(scope="module")
def sim_ds():  # type: ignore[no-untyped-def]
    return generate(GeneratorConfig(n_trajectories=6, duration_s=60.0, n_train=3, seed=3), MICRO)


@pytest.fixture(scope="module")
def field_ds():  # type: ignore[no-untyped-def]
    return generate(GeneratorConfig(profile="field", n_trajectories=5, duration_s=40.0, n_train=2, seed=3), MICRO)


def test_generation_is_seeded(sim_ds) -> None:  # type: ignore[no-untyped-def]
    again = generate(GeneratorConfig(n_trajectories=6, duration_s=60.0, n_train=3, seed=3), MICRO)
    other = generate(GeneratorConfig(n_trajectories=6, duration_s=60.0, n_train=3, seed=4), MICRO)
    assert again.content_sha256 == sim_ds.content_sha256
    assert other.content_sha256 != sim_ds.content_sha256
    assert sim_ds.header["generator"]["seed"] == 3


def test_simulation_dataset_content(sim_ds) -> None:  # type: ignore[no-untyped-def]
    n, t = 6, 60
    assert sim_ds["eta"].shape == (n, t, 6) and sim_ds["nu_dot"].shape == (n, t, 6)
    np.testing.assert_allclose(np.diff(sim_ds["t"], axis=1), 1.0)
    split = sim_ds.header["split"]
    assert len(split["train"]) == 3 and sorted(split["train"] + split["test"]) == list(range(n))
    assert set(sim_ds.header["families"]) == {"sine", "ramp", "spiral"}
    action = sim_ds["action"]
    # Table 4: fin commands within ±40°, changing by at most 10° per 1 s update.
    assert np.abs(action[..., 1:]).max() <= 40 * DEG + 1e-12
    assert np.abs(np.diff(action[..., 1:], axis=1)).max() <= 10 * DEG + 1e-9
    assert np.all((sim_ds["action_pwm"] >= 1100) & (sim_ds["action_pwm"] <= 1900))
    # The PID really tracks heading: the error is small once past the start.
    from runtime.core.kinematics import wrap_pi

    err = wrap_pi(sim_ds["reference"][:, 20:, 0] - sim_ds["eta"][:, 20:, 5])
    assert np.sqrt(np.mean(err**2)) < 20 * DEG
    # ν̇ and τ are the plant's at the stored state, fins and thrust of the same instant.
    from tools.sim import dynamics
    hp = MICRO_HYDRO

    eta, nu = sim_ds["eta"].reshape(-1, 6), sim_ds["nu"].reshape(-1, 6)
    n_prop = dynamics.propeller_speed_for_thrust(sim_ds["thrust"].ravel(), hp)
    tau = dynamics.control_forces(nu, sim_ds["fins"].reshape(-1, 2), n_prop, hp)
    nudot = dynamics.nu_dot(eta, nu, tau, hp)
    np.testing.assert_allclose(nudot, sim_ds["nu_dot"].reshape(-1, 6), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(
        dynamics.external_tau(eta, nu, nudot, tau, hp), sim_ds["tau"].reshape(-1, 6), rtol=1e-9, atol=1e-9
    )
    # The fins lag the held command: at t_k they still sit near the previous command, not the one held next.
    assert np.abs(sim_ds["fins"][:, 1:] - action[:, :-1, 1:]).max() < 0.5 * DEG
    assert np.abs(sim_ds["fins"] - action[..., 1:]).max() > 5 * DEG


def test_field_dataset_measures_what_the_micro_auv_measures(field_ds) -> None:  # type: ignore[no-untyped-def]
    assert "nu" not in field_ds.arrays and "eta" not in field_ds.arrays, "no linear velocity without a DVL"
    assert field_ds.header["families"] == ["sine", "sine", "ladder", "polyline", "fast_sine"]
    assert field_ds.header["split"] == {"train": [0, 1], "val": [], "test": [2, 3, 4]}
    # The training runs' constant thrusts are stratified over 10-18 N: one per half here.
    thrust = field_ds["reference"][:, 0, 2]
    assert 10.0 <= thrust[0] < 14.0 <= thrust[1] < 18.0 and np.all((thrust >= 10.0) & (thrust <= 18.0))
    rates, rates_dot = field_ds["rates"], field_ds["rates_dot"]
    # Angular acceleration is derived from the measured rates: it agrees with their finite difference.
    fd = (rates[:, 2:] - rates[:, :-2]) / 2.0
    assert np.corrcoef(fd[..., 2].ravel(), rates_dot[:, 1:-1, 2].ravel())[0, 1] > 0.8
    # And carries gyro noise: it is not the simulator's smooth truth. The 20 Hz gyro's white noise is averaged
    # over the 21 readings of the ±0.5 s window (anti-alias decimation), so σ/√21 of it reaches the samples.
    base = GeneratorConfig(profile="field", n_trajectories=5, duration_s=40.0, n_train=2, seed=3)
    clean = generate(dataclasses.replace(base, gyro_noise_rad_s=0.0, gyro_bias_rad_s=0.0), MICRO)
    white = generate(dataclasses.replace(base, gyro_noise_rad_s=0.005, gyro_bias_rad_s=0.0), MICRO)
    np.testing.assert_allclose(clean["rates_true"], field_ds["rates_true"])  # the truth is the same plant
    # The window's line fit smooths the truth a little (rms, rad/s) — far less than the noise it removes.
    assert np.sqrt(np.mean((clean["rates"] - clean["rates_true"]) ** 2)) < 1.5e-3
    sigma = (white["rates"] - clean["rates"]).std()  # every window is centred, sample 0's too
    assert 0.8 * 0.005 / math.sqrt(21) < sigma < 1.2 * 0.005 / math.sqrt(21)
    noise = rates - clean["rates"]
    assert 0.001 < noise.std() < 0.02


def test_the_first_rate_sample_is_a_centred_window() -> None:
    """The logger runs half a window before the first sample, so its window is centred like every other (the
    filter with its lead: test_line_fit_is_the_field_datasets_decimation), not a one-sided line extrapolated to
    t = 0, which put the REMUS 100's first roll-rate samples up to 0.051 rad/s off the truth, the runs' largest
    error. The run leaves the generator's initial state (rates 0) half a window before its first sample; the
    simulation profile, which has no window, records from the initial state."""
    from tests.vehicles import REMUS

    base = GeneratorConfig(profile="field", n_trajectories=5, duration_s=30.0, n_train=2, seed=0,
                           gyro_noise_rad_s=0.0, gyro_bias_rad_s=0.0)  # fmt: skip
    for profile in ("field", "dvl"):
        ds = generate(dataclasses.replace(base, profile=profile), REMUS)
        rates = ds["rates"] if profile == "field" else ds["nu"][..., 3:]
        truth = ds["rates_true"] if profile == "field" else ds["nu_true"][..., 3:]
        # half a window in, the roll's start-up kick (0.027-0.058 rad/s), which the window's mean halves; the
        # one-sided fit read 0.024-0.051 rad/s against the initial state's 0
        assert np.all(np.abs(truth[:, 0, 0]) > 0.02), profile
        assert np.all(np.abs(rates - truth)[:, 0, 0] < 0.6 * np.abs(truth[:, 0, 0])), profile
    # north and east from the first sample's position, the truth's and the dead reckoning's (its first reading,
    # 0.4 s before, starts where the vehicle then is)
    assert np.all(ds["eta_true"][:, 0, :2] == 0.0) and np.abs(ds["eta"][:, 0, :2]).max() < 0.01
    sim = generate(dataclasses.replace(base, profile="simulation"), REMUS)
    assert np.all(sim["nu"][:, 0, 3:] == 0.0)


def test_validation_split_is_separate_and_seeded() -> None:
    cfg = GeneratorConfig(n_trajectories=7, duration_s=20.0, n_train=3, n_val=2, seed=3)
    ds = generate(cfg, MICRO)
    split = ds.header["split"]
    assert [len(split[k]) for k in ("train", "val", "test")] == [3, 2, 2]
    assert sorted(split["train"] + split["val"] + split["test"]) == list(range(7))
    assert ds.split("val")["nu"].shape[0] == 2
    assert generate(cfg, MICRO).header["split"] == split
    field = generate(GeneratorConfig(profile="field", n_trajectories=6, duration_s=20.0, n_train=2, n_val=1, seed=3),
                     MICRO)  # fmt: skip
    assert field.header["split"] == {"train": [0, 1], "val": [5], "test": [2, 3, 4]}  # val after test: the
    assert field.header["families"] == ["sine", "sine", "ladder", "polyline", "fast_sine", "sine"]  # others as without
    default = GeneratorConfig.default("simulation")
    assert (default.n_trajectories, default.n_train, default.n_val) == (24, 10, 4)  # §3.1.2's 10/10 + 4 val
    with pytest.raises(ValueError, match="n_val=4: must be in 0..3"):
        GeneratorConfig(n_trajectories=7, n_train=3, n_val=4)


def test_heading_reference_rate_is_capped() -> None:
    from tools.sim.references import Family, simulation_reference

    t = np.arange(200.0)
    for seed in range(8):
        ref = simulation_reference(Family.SINE, np.random.default_rng(seed), t, 6.0, max_turn_rate=0.2)
        assert np.abs(np.gradient(ref[:, 0], t)).max() <= 0.2 + 1e-12
    free = simulation_reference(Family.SINE, np.random.default_rng(0), t, 6.0)
    capped = simulation_reference(Family.SINE, np.random.default_rng(0), t, 6.0, max_turn_rate=0.05)
    np.testing.assert_allclose(capped[:, 1:], free[:, 1:])  # depth and thrust untouched
    assert np.abs(np.gradient(free[:, 0], t)).max() > 0.05


def test_round_trip(sim_ds, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    path = save_dataset(sim_ds, tmp_path / "d" / "sim.npz")
    back = load_dataset(path, profile="simulation")
    assert back.header == json.loads(json.dumps(sim_ds.header))
    for k, v in sim_ds.arrays.items():
        np.testing.assert_array_equal(back[k], v)
    train = back.split("train")
    assert train["nu"].shape[0] == 3


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda a, h: h.update(version=1), "version 1 is not supported"),
        (lambda a, h: h.update(format="other"), "format 'other'"),
        (lambda a, h: a.update(nu=a["nu"][:, :, :5]), "'nu' has shape"),
        (lambda a, h: a.pop("nu_dot"), "missing arrays \\['nu_dot'\\]"),
        (lambda a, h: a["nu"].__setitem__((1, 2, 3), np.nan), "'nu' holds a non-finite value at index \\(1, 2, 3\\)"),
        (lambda a, h: a["eta"].__setitem__((0, 0, 0), 1.0), "content hash"),
        (lambda a, h: h["fields"]["nu"].update(units=["km/h"] * 6), "'nu' has units"),
        (lambda a, h: h["split"].update(test=h["split"]["train"]), "in both train and test"),
        (lambda a, h: h["split"].update(val=h["split"]["test"][:1]), "in both val and test"),
        (lambda a, h: h["split"].update(holdout=[0]), "split .* is malformed"),
        (lambda a, h: h["split"].update(test=h["split"]["test"] * 2), "test lists a trajectory twice"),
        (lambda a, h: h["split"].update(train=[0.5]), "train must be a list of integer"),
        (lambda a, h: a.pop(HEADER_KEY), "no __header__"),
    ],
)
def test_refuses_malformed_files(sim_ds, tmp_path: Path, edit, message: str) -> None:  # type: ignore[no-untyped-def]
    good = save_dataset(sim_ds, tmp_path / "good.npz")

    bad = tmp_path / "bad.npz"
    with np.load(good) as npz:
        entries = {k: npz[k] for k in npz.files}
    header = json.loads(str(entries[HEADER_KEY]))
    edit(entries, header)
    if message != "no __header__":
        entries[HEADER_KEY] = np.array(json.dumps(header))
    np.savez(bad, **entries)
    with pytest.raises(DatasetError, match=message) as info:
        load_dataset(bad)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize(("profile", "name", "index"), [("simulation", "eta", (1, 5, 2)), ("field", "depth", (1, 5))])
def test_refuses_depths_above_the_surface(sim_ds, field_ds, tmp_path: Path, profile: str, name: str,  # type: ignore[no-untyped-def]
                                          index: tuple[int, ...]) -> None:  # fmt: skip
    ds = sim_ds if profile == "simulation" else field_ds
    for depth_m in (-0.45, -0.55):
        arrays = {k: v.copy() for k, v in ds.arrays.items()}
        arrays[name][index] = depth_m
        bad = Dataset(header={**ds.header, "content_sha256": content_hash(arrays)}, arrays=arrays)
        path = save_dataset(bad, tmp_path / f"{profile}.npz")
        if depth_m > -0.5:  # a hull at the surface, with a gauge's noise: kept
            assert load_dataset(path).arrays[name][index] == depth_m
            continue
        with pytest.raises(DatasetError, match=r"trajectory 1 sample 5 \(t = 5 s\) is at depth -0.55 m, above the "
                                               r"surface by more than 0.5 m") as info:  # fmt: skip
            load_dataset(path)
        assert "\n" not in str(info.value)


def test_default_field_runs_stay_under_water() -> None:
    from tools.sim.dynamics import steady_surge
    from tools.sim.references import predicted_depth

    cfg = GeneratorConfig.default("field")
    ds = generate(cfg, MICRO)
    assert ds.header["families"][7] == "ladder"  # the ladder test run that climbed to −1.9 m before the envelope
    gen = ds.header["generator"]
    assert (gen["min_depth_m"], gen["max_depth_m"], gen["free_surface"]) == (1.0, 30.0, True)
    t, ref = ds["t"][0], ds["reference"]
    for i in range(ds.n_trajectories):
        z = predicted_depth(ref[i, :, 1], t, float(steady_surge(ref[i, 0, 2], MICRO_HYDRO)), cfg.depth0_m)
        assert cfg.min_depth_m <= z.min() and z.max() <= cfg.max_depth_m, i
    # The plan is conservative (the PID flies less pitch than it is asked): the runs keep well clear of the surface.
    assert ds["depth"].min() > cfg.min_depth_m


def test_refuses_truncated_and_missing_files(sim_ds, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    good = save_dataset(sim_ds, tmp_path / "good.npz")
    data = good.read_bytes()
    for cut in (10, len(data) // 2, len(data) - 30):
        bad = tmp_path / f"cut{cut}.npz"
        bad.write_bytes(data[:cut])
        with pytest.raises(DatasetError, match="truncated or of another kind"):
            load_dataset(bad)
    with pytest.raises(DatasetError, match="no such file"):
        load_dataset(tmp_path / "absent.npz")
    with pytest.raises(DatasetError, match="profile 'simulation', expected 'field'"):
        load_dataset(good, profile="field")
    assert zipfile.is_zipfile(good)


def test_config_validation_names_the_bad_value() -> None:
    with pytest.raises(ValueError, match="n_train=20"):
        GeneratorConfig(n_trajectories=20, n_train=20)
    with pytest.raises(ValueError, match="profile='sea'"):
        GeneratorConfig(profile="sea")
    with pytest.raises(ValueError, match="whole multiple"):
        GeneratorConfig(dt_plant_s=0.3)
    with pytest.raises(ValueError, match="depth0_m=0.5, min_depth_m=1.0, max_depth_m=30.0: need 0 <= min_depth_m"):
        GeneratorConfig(depth0_m=0.5)


def test_cli_help_and_bad_arguments(tmp_path: Path) -> None:
    for module in ("tools.datagen", "tools.plot_dataset", "tools.bench.datagen"):
        ok = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True, text=True, timeout=60)
        assert ok.returncode == 0 and "usage" in ok.stdout
    bad = subprocess.run(
        [sys.executable, "-m", "tools.datagen", "--trajectories", "1", "--out", str(tmp_path / "x.npz")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2
    assert bad.stderr.strip().count("\n") == 0 and "--trajectories 1" in bad.stderr
    junk = tmp_path / "junk.npz"
    junk.write_text("not a dataset")
    plot = subprocess.run(
        [sys.executable, "-m", "tools.plot_dataset", str(junk), "--out", str(tmp_path / "p")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert plot.returncode == 2 and "junk.npz" in plot.stderr and plot.stderr.strip().count("\n") == 0


def test_plots_are_written(field_ds, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from tools.plot_dataset import plot_dataset

    paths = plot_dataset(field_ds, tmp_path / "plots")
    assert len(paths) == 1 + field_ds.n_trajectories
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000
