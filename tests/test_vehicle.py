"""Vehicle files: the two built-in ones load and mean what the code assumed before them; bad files are refused in
one line naming the key; the actuators' units, channels, signs and PWM; datasets carry the vehicle."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from runtime.core.dataset import DatasetError, load_dataset, save_dataset
from runtime.core.vehicle import BUILTIN_DIR, Vehicle, VehicleFileError, builtin, builtin_vehicles, load_vehicle
from tools.datagen import GeneratorConfig, generate
from tools.sim.params import HydroParams, _scaled

# [paper] Table 2, non-dimensional (primes): what runtime/core/vehicles/micro_auv.toml must hold
TABLE2 = {
    "X_udot": -0.000418, "X_u": -0.00574, "X_uu": -0.00188,
    "Y_vdot": -0.004584, "Y_v": -0.01648, "Y_vv": -0.02683,
    "Z_wdot": -0.004339, "Z_w": -0.016897, "Z_ww": -0.09094,
    "K_pdot": -0.00584, "K_p": -0.001914, "K_pp": -0.01241,
    "M_qdot": -0.002042, "M_q": -0.005209, "M_qq": -0.00251,
    "N_rdot": -0.002061, "N_r": -0.001832, "N_rr": -0.00281,
}  # fmt: skip

MICRO = (BUILTIN_DIR / "micro_auv.toml").read_text()


def test_builtin_vehicles_load_and_the_micro_auv_file_is_the_paper_vehicle() -> None:
    assert builtin_vehicles() == ["micro_auv", "remus100"]
    micro = builtin("micro_auv")
    body, act = micro.body, micro.actuators
    # §4.1: 1.43 m, 22.5 kg; Table 4: fins ±40° at 10°/s (the protective slew limit); a 30 N thruster
    assert (body.mass_kg, body.length_m) == (22.5, 1.43)
    assert act.fin_max_rad.tolist() == [math.radians(40.0)] * 2 and act.thrust_max == 30.0
    assert act.fin_slew_rad_s.tolist() == [math.radians(10.0)] * 2
    assert {k: micro.hydrodynamics[k] for k in TABLE2} == TABLE2  # type: ignore[index]
    hp = HydroParams.from_vehicle(micro)
    for kind, name in (("dot", "added_mass"), ("lin", "linear_damping"), ("quad", "quadratic_damping")):
        assert getattr(hp, name) == _scaled(body, kind, TABLE2)
    assert hp.thrust_unit == "N" and hp.name == "micro_auv"
    assert load_vehicle("micro_auv") == micro  # a bare name picks the built-in file


def test_the_second_vehicle_differs_in_size_and_actuators() -> None:
    micro, remus = builtin("micro_auv"), builtin("remus100")
    assert remus.body.mass_kg > 1.3 * micro.body.mass_kg and remus.body.diameter_m > 1.3 * micro.body.diameter_m
    assert remus.body.buoyancy > remus.body.weight_n  # slightly positively buoyant, as Prestero's REMUS
    assert remus.actuators.thrust.unit == "rpm" and remus.actuators.elevator.sign == -1
    assert float(remus.actuators.fin_max_rad.max()) == pytest.approx(math.radians(13.6))
    assert remus.fingerprint() != micro.fingerprint()
    assert Vehicle.from_dict(remus.as_dict()).fingerprint() == remus.fingerprint()
    with pytest.raises(VehicleFileError, match="is for vehicle 'remus100'.*set for 'micro_auv'"):
        micro.check_same(remus, "the model")


def test_pwm_follows_each_actuators_sign_and_range() -> None:
    lim = builtin("remus100").actuators
    pwm = lim.to_pwm_us([1525.0, 0.1, 0.1])
    assert pwm[0] == 1900.0 and pwm[1] < 1500.0 < pwm[2]  # stern planes reversed, rudder not
    np.testing.assert_allclose(lim.from_pwm_us(pwm), [1525.0, 0.1, 0.1])
    np.testing.assert_allclose(lim.from_pwm_us([1500.0, 1500.0, 1500.0]), 0.0)


@pytest.mark.parametrize(
    "edit,message",
    [
        (("mass_kg = 22.5", "mass_kg = -1"), "rigid_body.mass_kg=-1: expected a finite number > 0"),
        (("mass_kg = 22.5", "mass_kg = \"heavy\""), "rigid_body.mass_kg='heavy'"),
        (("cg_m = [0.0, 0.0, 0.02]", "cg_m = [0.0, 0.0, -0.02]"), "must not sit above the centre of buoyancy"),
        (("rho_kg_m3 = 1025.0", "rho_kg_m3 = 1025.0\nwingspan_m = 2"), "rigid_body.wingspan_m: unknown key"),
        (("unit = \"N\"", "unit = \"kgf\""), "actuators.thrust.unit='kgf': expected one of ('N', 'rpm')"),
        (("channel = 2", "channel = 1"), "channels [3, 1, 1]"),
        (("channel = 3", "channel = 9"), "actuators.thrust.channel=9: expected an integer in 0..7"),
        (("sign = 1\n\n[actuators.elevator]", "sign = 0\n\n[actuators.elevator]"), "actuators.thrust.sign=0"),
        (("max = 0.6981317007977318   # 40°", "max = 3.0   #"), "actuators.elevator.max=3.0: a fin deflects at most"),
        (("format_version = 1", "format_version = 7"), "format_version=7, expected 1"),
        (("name = \"micro_auv\"", "name = \"micro auv!\""), "name='micro auv!'"),
        (("X_udot = -0.000418\n", ""), "hydrodynamics.X_udot=None: expected a number"),
        (("[hydrodynamics]", "[hydrodynamics]\nfoo = 1"), "hydrodynamics.foo: unknown key"),
        (("mass_kg = 22.5", "mass_kg = [22.5"), "not a TOML vehicle file"),
        (("mass_kg = 22.5", "mass_kg = 1e308"), "rigid_body.mass_kg=1e+308: outside the plausible range [0.1, 100000]"),
        (("mass_kg = 22.5", "mass_kg = 300"), "rigid_body.mass_kg=300: implausible for a hull of 1.43 x 0.1398 m"),
        (("rho_kg_m3 = 1025.0", "rho_kg_m3 = 1.2"), "rigid_body.rho_kg_m3=1.2: outside the plausible range [950, "),
        (("diameter_m = 0.1398", "diameter_m = 2.0"), "rigid_body.diameter_m=2.0: more than length_m=1.43"),
        (("inertia_kg_m2 = [0.055, 3.86, 3.86]", "inertia_kg_m2 = [0.055, 3860, 3.86]"),
         "rigid_body.inertia_kg_m2: I_yy=3860 implausible for the mass and hull"),
        # [hydrodynamics] bounded by physics: a prime, a fin, a propeller of no real vehicle
        (("X_udot = -0.000418", "X_udot = -4.18"),
         "hydrodynamics.X_udot=-4.18: outside the plausible range [-1, 1] of a SNAME non-dimensional coefficient"),
        (("fin_lift_kg_m = 11.144121205268808", "fin_lift_kg_m = 1.1e5"),
         "hydrodynamics.fin_lift_kg_m=110000.0: outside the plausible range [0, 2096] kg/m (ρ L² of the hull)"),
        (("prop_diameter_m = 0.12", "prop_diameter_m = 1.2"),
         "hydrodynamics.prop_diameter_m=1.2: outside the plausible range [0, 0.2796] m"),
        (("k_t = 0.30", "k_t = 30"), "hydrodynamics.k_t=30: outside the plausible range [0.0001, 2]"),
    ],
)
def test_bad_vehicle_files_are_refused_naming_the_key(edit: tuple[str, str], message: str, tmp_path: Path) -> None:
    old, new = edit
    assert old in MICRO
    path = tmp_path / "v.toml"
    path.write_text(MICRO.replace(old, new, 1))
    with pytest.raises(VehicleFileError) as err:
        HydroParams.from_vehicle(load_vehicle(path))
    assert message in str(err.value) and "\n" not in str(err.value), str(err.value)


def test_missing_vehicle_file_names_the_builtin_ones(tmp_path: Path) -> None:
    with pytest.raises(VehicleFileError, match="no such vehicle file .built-in: micro_auv, remus100"):
        load_vehicle(tmp_path / "nope.toml")


def test_a_dataset_of_the_second_vehicle_carries_it_and_its_units(tmp_path: Path) -> None:
    cfg = dataclasses.replace(GeneratorConfig.default("field"), n_trajectories=3, n_train=1, duration_s=20.0)
    ds = generate(cfg, builtin("remus100"))
    assert ds.vehicle.fingerprint() == builtin("remus100").fingerprint()
    assert ds.header["fields"]["action"]["units"] == ["rpm", "rad", "rad"]
    lim = ds.vehicle.actuators
    assert np.abs(ds["action"][..., 1:]).max() <= lim.fin_max_rad.max() + 1e-12
    assert 0.0 < ds["action"][..., 0].min() and ds["action"][..., 0].max() <= lim.thrust_max
    path = save_dataset(ds, tmp_path / "r.npz")
    assert load_dataset(path).vehicle == ds.vehicle
    np.testing.assert_allclose(ds["action_prev"][:, 1:], ds["action"][:, :-1])  # the command held before each


def test_a_text_file_named_npz_is_said_to_be_no_dataset(tmp_path: Path) -> None:
    bad = tmp_path / "x.npz"
    bad.write_text("t,u,v\n1,2,3\n")
    with pytest.raises(DatasetError) as err:
        load_dataset(bad)
    assert "not a dataset file" in str(err.value) and "pickle" not in str(err.value)


def test_auv_vehicle_checks_a_file_on_its_own(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from tools import vehicle_check

    assert vehicle_check.main(["remus100"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"remus100: fingerprint {builtin('remus100').fingerprint()}") and "open-loop stable" in out
    small_fins = tmp_path / "small_fins.toml"
    small_fins.write_text(MICRO.replace("fin_lift_kg_m = 11.144121205268808", "fin_lift_kg_m = 0.5"))
    assert vehicle_check.main([str(small_fins)]) == 0
    assert "OPEN-LOOP UNSTABLE" in capsys.readouterr().out
    # a plant other than the model's: the hydrodynamics perturbed as auv-bench-robustness draws them
    out = tmp_path / "p0.toml"
    assert vehicle_check.main(["micro_auv", "--perturb", "0", "--out", str(out)]) == 0
    p0 = load_vehicle(out)
    assert p0.fingerprint() == builtin("micro_auv").fingerprint() and p0.name == "micro_auv"
    from tools.sim.params import perturbed_vehicle

    assert p0.hydrodynamics == perturbed_vehicle(builtin("micro_auv"), 0).hydrodynamics
    assert "wrote " in capsys.readouterr().out
    assert vehicle_check.main(["micro_auv", "--perturb", "0"]) == 2
    assert "--perturb and --out go together" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text(MICRO.replace("k_t = 0.30", "k_t = 30"))
    assert vehicle_check.main([str(bad)]) == 2
    err = capsys.readouterr().err
    assert "hydrodynamics.k_t=30: outside the plausible range" in err and err.count("\n") == 1
