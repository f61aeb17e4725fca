"""runtime.missions: the built-in missions unchanged, schedule files and their one-line errors, the sysid mission."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from runtime.core.vehicle import builtin
from runtime.missions import (
    BuiltinPlan,
    HeadingRef,
    Mission,
    MissionError,
    MissionPlan,
    Mode,
    load_mission,
    resolve_mission,
    sysid_plan,
)

DEG = math.pi / 180
MICRO = builtin("micro_auv").actuators
REMUS = builtin("remus100").actuators
T = np.arange(-2.0, 250.0, 0.25)


def test_builtin_missions_are_as_documented() -> None:
    deg = np.pi / 180
    z = Mission("zigzag", 1.2, 3.0)
    t = np.array([0.0, 29.0, 30.0, 59.0, 60.0])
    np.testing.assert_allclose(z.heading(t), 1.2 + 20 * deg * np.array([1, 1, -1, -1, 1]))
    np.testing.assert_allclose(z.pitch(np.array([0.0, 39.0, 40.0, 80.0])), 5 * deg * np.array([1, 1, -1, 1]))
    np.testing.assert_allclose(z.depth(t), 5.0) and np.testing.assert_allclose(z.heading_rate(t), 0.0)
    h = Mission("helix", 1.2, 3.0)
    np.testing.assert_allclose(h.heading(T), 1.2 + 3 * deg * T)
    np.testing.assert_allclose(h.depth(T), 3.0 + 0.03 * T) and np.testing.assert_allclose(h.pitch(T), 0.0)
    np.testing.assert_array_equal(h.thrust(T), np.full_like(T, 14.0))
    s = Mission("steps", 1.2, 3.0)
    t = np.array([0.0, 19.0, 20.0, 39.0, 40.0, 59.0, 60.0, 80.0])
    np.testing.assert_allclose(s.heading(t), 1.2 + 25 * deg * np.array([1, 1, 1, 1, -1, -1, -1, 1]))
    np.testing.assert_allclose(s.depth(t), 3.0 + np.array([1, 1, 3, 3, 3, 3, 1, 1]))
    np.testing.assert_allclose(s.pitch(t), 5 * deg * np.array([1, 1, -1, -1, -1, -1, 1, 1]))
    np.testing.assert_allclose(s.heading_rate(t), 0.0)
    for name in ("zigzag", "helix", "steps"):
        plan = resolve_mission(name, MICRO, thrust=9.0)
        assert isinstance(plan, BuiltinPlan) and plan.start(1.2, 3.0) == Mission(name, 1.2, 3.0, 9.0)


def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


CSV = """# a survey leg
t_s,heading_deg,pitch_deg,depth_m,thrust,mode
0,0,0,,10,step
10,20,5,,10,ramp
20,-20,,3.0,20,step
30,0,0,4.0,20,ramp
"""


def test_a_csv_schedule_steps_and_ramps(tmp_path: Path) -> None:
    plan = load_mission(write(tmp_path, "leg.csv", CSV))
    assert plan.heading_ref is HeadingRef.RELATIVE and plan.duration_s == 30.0
    m = plan.start(psi0=1.0, depth0=7.0)
    t = np.array([-1.0, 0.0, 5.0, 10.0, 15.0, 19.999, 20.0, 25.0, 30.0, 99.0])
    np.testing.assert_allclose(m.heading(t), 1.0 + DEG * np.array([0, 0, 0, 20, 0, -19.996, -20, -20, 0, 0]),
                               atol=1e-9)  # fmt: skip
    np.testing.assert_allclose(m.heading_rate(t), [0, 0, 0, -4 * DEG, -4 * DEG, -4 * DEG, 0, 0, 0, 0], atol=1e-12)
    pitch = m.pitch(t) / DEG
    np.testing.assert_allclose(pitch[:4], [0, 0, 0, 5])
    assert pitch[4] == pytest.approx(5.0)  # a ramp towards an untracked value holds
    assert np.isnan(pitch[6:8]).all() and pitch[8] == 0.0  # empty: not tracked until the next row that has one
    assert np.isnan(m.depth(t)[:6]).all()
    np.testing.assert_allclose(m.depth(t)[6:], [3.0, 3.0, 4.0, 4.0])  # absolute depth; depth0 unused
    np.testing.assert_allclose(m.thrust(t), [10, 10, 10, 10, 15, 19.999, 20, 20, 20, 20])
    plan.validate(MICRO, max_depth_m=10.0)


def test_the_toml_form_and_absolute_headings(tmp_path: Path) -> None:
    p = write(tmp_path, "leg.toml", """
heading_ref = "absolute"
[[setpoint]]
t_s = 0
heading_deg = 350
thrust = 12
mode = "ramp"
[[setpoint]]
t_s = 20
heading_deg = 10
pitch_deg = -3
depth_m = 2
thrust = 12
""")
    plan = load_mission(p)
    assert plan.heading_ref is HeadingRef.ABSOLUTE
    assert plan.setpoints[0].pitch_deg is None and plan.setpoints[1].mode is Mode.STEP
    m = plan.start(psi0=2.0, depth0=0.0)  # absolute: the start heading plays no part
    np.testing.assert_allclose(m.heading(np.array([0.0, 10.0, 20.0])) / DEG, [350, 360, 370])  # the short way
    assert m.heading_rate(np.array([5.0]))[0] == pytest.approx(1.0 * DEG)


def test_a_plan_round_trips_through_csv(tmp_path: Path) -> None:
    plan = sysid_plan(MICRO, seed=3, duration_s=300)
    again = load_mission(write(tmp_path, "sysid.csv", plan.to_csv()))
    assert again.setpoints == plan.setpoints and again.heading_ref is plan.heading_ref
    leg = load_mission(write(tmp_path, "leg.csv", CSV))
    assert load_mission(write(tmp_path, "leg2.csv", leg.to_csv())).setpoints == leg.setpoints


HEADER = "t_s,heading_deg,pitch_deg,depth_m,thrust,mode\n"
BAD_CSV = [
    (HEADER + "0,0,0,,10,step\n0,0,0,,10,step\n", r"line 3, column t_s: 0\.0: expected a time after"),
    (HEADER + "1,0,0,,10,step\n", r"line 2, column t_s: 1\.0: the first setpoint must be at 0 s"),
    (HEADER + "0,0,0,,10,step\n5,0,x,,10,step\n", r"line 3, column pitch_deg: 'x': expected a number"),
    (HEADER + "0,0,nan,,10,step\n", r"line 2, column pitch_deg: 'nan': expected a finite number"),
    (HEADER + "0,0,0,,inf,step\n", r"line 2, column thrust: 'inf': expected a finite number"),
    (HEADER + "0,0,0,,,step\n", r"line 2, column thrust: empty: expected a number"),
    (HEADER + "0,0,0,,10,jump\n", r"line 2, column mode: 'jump': expected \"step\" or \"ramp\""),
    (HEADER + "0,0,0,,10\n", r"line 2: 5 fields, the header has 6"),
    ("t_s,heading_deg,roll_deg,thrust\n0,0,0,10\n", r"line 1, column 'roll_deg': unknown column"),
    ("t_s,pitch_deg,thrust\n0,0,10\n", r"line 1, column heading_deg: missing"),
    ("# heading_ref = sideways\n" + HEADER + "0,0,0,,10,step\n", r"line 1: heading_ref='sideways': expected"),
    ("# heading_ref = absolute\n" + HEADER + "0,-5,0,,10,step\n", r"line 3, column heading_deg: -5\.0: expected an "
                                                                   r"absolute heading in \[0, 360\)"),
    ("# only a comment\n", r"no header line"),
    (HEADER, r"no setpoints"),
]


@pytest.mark.parametrize(("text", "message"), BAD_CSV)
def test_bad_csv_files_name_file_row_and_column(tmp_path: Path, text: str, message: str) -> None:
    p = write(tmp_path, "bad.csv", text)
    with pytest.raises(MissionError) as info:
        load_mission(p)
    assert str(info.value).startswith(f"{p}: ") and "\n" not in str(info.value)
    assert re.search(message, str(info.value)), str(info.value)


BAD_LIMITS = [
    ("0,0,0,,31,step\n", MICRO, r"line 2, column thrust: 31\.0: expected a thrust within ±30 N \(vehicle micro_auv\)"),
    ("0,0,0,,1600,step\n", REMUS, r"line 2, column thrust: 1600\.0: expected a thrust within ±1525 rpm"),
    ("0,0,0,,-31,step\n", MICRO, r"column thrust: -31\.0"),
    ("0,0,46,,10,step\n", MICRO, r"line 2, column pitch_deg: 46\.0: expected a pitch within ±45 deg"),
    ("0,0,0,-0.5,10,step\n", MICRO, r"line 2, column depth_m: -0\.5: expected a depth in \[0, 50\] m"),
    ("0,0,0,1,10,step\n5,0,0,51,10,step\n", MICRO, r"line 3, column depth_m: 51\.0: expected a depth in \[0, 50\]"),
]


@pytest.mark.parametrize(("rows", "actuators", "message"), BAD_LIMITS)
def test_schedules_beyond_the_vehicles_limits_are_refused(tmp_path: Path, rows: str, actuators: object,
                                                          message: str) -> None:  # fmt: skip
    p = write(tmp_path, "bad.csv", HEADER + rows)
    with pytest.raises(MissionError) as info:
        resolve_mission(str(p), actuators, max_depth_m=50.0)  # type: ignore[arg-type]
    assert str(info.value).startswith(f"{p}: ")
    assert re.search(message, str(info.value)), str(info.value)


BAD_TOML = [
    ("[[setpoint]]\nt_s = 0\nheading_deg = 0\n", r"setpoint 1, column thrust: missing"),
    ("[[setpoint]]\nt_s = 0\nheading_deg = 0\nthrust = 1\nroll_deg = 3\n", r"setpoint 1, column roll_deg: unknown"),
    ("[[setpoint]]\nt_s = 0\nheading_deg = 0\nthrust = '1'\n", r"setpoint 1, column thrust: '1': expected a finite"),
    ("[[setpoint]]\nt_s = 0\nheading_deg = 0\nthrust = 1\n[[setpoint]]\nt_s = -1\nheading_deg = 0\nthrust = 1\n",
     r"setpoint 2, column t_s: -1\.0: expected a time after"),
    ("[[setpoint]]\nt_s = 0\nheading_deg = 0\nthrust = 1\nmode = 'hold'\n", r"setpoint 1, column mode: 'hold'"),
    ("speed = 3\n", r"speed: unknown key"),
    ("heading_ref = 'absolute'\n", r"no \[\[setpoint\]\] tables"),
    ("[[setpoint]\n", r"not valid TOML"),
]


@pytest.mark.parametrize(("text", "message"), BAD_TOML)
def test_bad_toml_files_name_file_setpoint_and_key(tmp_path: Path, text: str, message: str) -> None:
    p = write(tmp_path, "bad.toml", text)
    with pytest.raises(MissionError) as info:
        load_mission(p)
    assert str(info.value).startswith(f"{p}: ") and "\n" not in str(info.value)
    assert re.search(message, str(info.value)), str(info.value)


def test_unknown_missions_and_files(tmp_path: Path) -> None:
    with pytest.raises(MissionError, match="no such mission file"):
        load_mission(tmp_path / "nope.csv")
    with pytest.raises(MissionError, match=r"expected a \.csv or \.toml"):
        load_mission(write(tmp_path, "plan.txt", HEADER))
    with pytest.raises(MissionError, match="figure8"):
        resolve_mission("figure8", MICRO)
    with pytest.raises(MissionError, match="thrust 40"):
        resolve_mission("zigzag", MICRO, thrust=40.0)


@pytest.mark.parametrize("actuators", [MICRO, REMUS], ids=["micro_auv", "remus100"])
def test_sysid_is_deterministic_and_within_the_vehicles_limits(actuators: object) -> None:
    a = actuators
    plan = sysid_plan(a, seed=7, duration_s=600.0)  # type: ignore[arg-type]
    assert plan.setpoints == sysid_plan(a, seed=7, duration_s=600.0).setpoints  # type: ignore[arg-type]
    assert plan.setpoints != sysid_plan(a, seed=8, duration_s=600.0).setpoints  # type: ignore[arg-type]
    assert isinstance(plan, MissionPlan) and plan.duration_s == 600.0
    plan.validate(a)  # type: ignore[arg-type]
    m = plan.start(psi0=0.5, depth0=4.0)
    t = np.arange(0.0, 600.0, 0.5)
    # the share of the largest thrust: in rpm, thrust goes with the square of the propeller's speed
    power = 2.0 if a.thrust.unit == "rpm" else 1.0  # type: ignore[attr-defined]
    thrust = (m.thrust(t) / a.thrust_max) ** power  # type: ignore[attr-defined]
    assert 0.35 - 1e-9 <= thrust.min() and thrust.max() <= 0.60 + 1e-9
    # one thrust per segment, the five segments' thrusts stratified over 35-60 %
    levels = sorted({round(float(m.thrust(np.array([s + 60.0]))[0]), 9) for s in range(0, 600, 120)})
    assert len(levels) == 5
    for i, level in enumerate(levels):
        share = (level / a.thrust_max) ** power  # type: ignore[attr-defined]
        assert 0.35 + 0.05 * i - 1e-9 <= share <= 0.35 + 0.05 * (i + 1) + 1e-9
    authority = min(1.0, float(min(a.fin_max_rad)) / (40 * DEG))  # type: ignore[attr-defined]
    pitch = m.pitch(t)
    assert np.isfinite(pitch).all() and np.abs(pitch).max() <= min(15 * DEG, 16 * DEG * authority)
    assert np.abs(pitch).max() > 0.5 * DEG * authority  # it does excite pitch
    assert np.isnan(m.depth(t)).all()  # depth not tracked
    heading = m.heading(t) - 0.5
    assert np.abs(np.diff(heading)).max() <= 2 * 25 * DEG * authority + 1e-9  # no jump beyond one step
    assert np.ptp(heading) > 10 * DEG * authority
    # both kinds of segment: ramps (sines) and steps
    modes = {sp.mode for sp in plan.setpoints}
    assert modes == {Mode.RAMP, Mode.STEP}
    # the pitch programme flown at 1.5 m/s changes depth by at most 5 m
    dz = np.cumsum(-1.5 * np.sin(m.pitch(np.arange(0.0, 600.0, 1.0))))
    assert np.abs(dz).max() <= 5.0 + 1e-6


def test_sysid_through_resolve_mission() -> None:
    plan = resolve_mission("sysid", REMUS, seed=2, duration_s=250.0)
    assert isinstance(plan, MissionPlan) and plan.duration_s == 250.0
    with pytest.raises(MissionError, match="thrust_fraction"):
        sysid_plan(MICRO, thrust_fraction=(0.6, 0.3))
