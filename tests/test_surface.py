"""The free surface (issue "The simulator leaves the water"): the plant cannot fly, the deep plant is unchanged, and
the field runs' pitch programmes are planned to stay inside the depth envelope."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.vehicles import MICRO_HYDRO, MICRO_LIMITS
from tools.sim import dynamics
from tools.sim.dynamics import S_ETA, S_FINS, S_NU, S_PROP
from tools.sim.references import Family, field_reference, predicted_depth
from tools.sim.simulator import Simulator

DEG = math.pi / 180
D = MICRO_HYDRO.vehicle.diameter_m


def test_submerged_fraction_is_a_smooth_step_over_the_hull_diameter() -> None:
    z = np.linspace(-0.2, 0.2, 4001)
    f = dynamics.submerged_fraction(z, MICRO_HYDRO)
    assert f.shape == z.shape
    assert np.all(f[z <= -D / 2] == 0.0) and np.all(f[z >= D / 2] == 1.0)
    assert np.all(np.diff(f) >= 0) and np.abs(np.diff(f)).max() < 1e-3  # monotone, no jump
    np.testing.assert_allclose(f + f[::-1], 1.0, atol=1e-12)  # as much out of the water above as in below
    assert dynamics.submerged_fraction(np.array(0.0), MICRO_HYDRO) == pytest.approx(0.5)


def random_states(rng: np.random.Generator, n: int, depth_m: np.ndarray) -> np.ndarray:
    s = np.zeros((n, 15))
    s[:, S_ETA] = rng.normal(0, 0.4, size=(n, 6))
    s[:, 2] = depth_m
    s[:, S_NU] = rng.normal(0, 0.4, size=(n, 6)) + [1.2, 0, 0, 0, 0, 0]
    s[:, S_FINS] = rng.uniform(-0.6, 0.6, size=(n, 2))
    s[:, S_PROP] = rng.uniform(0, 20, size=n)
    return s


def test_deep_dynamics_are_unchanged_to_the_bit() -> None:
    rng = np.random.default_rng(5)
    deep, free = Simulator(MICRO_HYDRO, MICRO_LIMITS), Simulator(MICRO_HYDRO, MICRO_LIMITS, free_surface=True)
    s = random_states(rng, 256, rng.uniform(D / 2, 50.0, size=256))
    cmd = np.stack([rng.uniform(0, 28, 256), rng.uniform(-0.6, 0.6, 256), rng.uniform(-0.6, 0.6, 256)], -1)
    np.testing.assert_array_equal(free.rate(s, cmd), deep.rate(s, cmd))
    a, b = free.outputs(s), deep.outputs(s)
    for name in ("nu_dot", "tau_ext", "tau_control", "thrust_n", "submerged"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert np.all(a.submerged == 1.0)
    # A manoeuvring run at depth: the same trajectory, sample for sample.
    s0 = deep.initial_state(2, u_m_s=1.3, thrust_n=15.0)
    s0[:, 2] = 8.0
    x, y = s0, s0
    for k in range(60):
        c = np.array([[15.0, 8 * DEG * math.sin(k / 7), 20 * DEG], [22.0, -5 * DEG, -10 * DEG * math.cos(k / 5)]])
        x, _ = free.advance(x, c, 1.0)
        y, _ = deep.advance(y, c, 1.0)
    np.testing.assert_array_equal(x, y)
    assert x[:, 2].min() > 1.0, "the run stayed deep"


def test_deep_rest_stays_at_rest_with_the_surface_on() -> None:
    sim = Simulator(MICRO_HYDRO, MICRO_LIMITS, free_surface=True)
    s0 = sim.initial_state(3)
    s0[:, 2] = [0.5, 5.0, 30.0]
    s, valid = sim.advance(s0, np.zeros((3, 3)), 60.0)
    assert valid.all()
    np.testing.assert_allclose(s, s0, atol=1e-12)


def climb(sim: Simulator, seconds: float) -> tuple[np.ndarray, np.ndarray]:
    """Full nose-up runs from 3 m: (4, 15) final state and (4,) shallowest depth over every plant step."""
    s = sim.initial_state(4, u_m_s=1.3, thrust_n=15.0)
    s[:, 2] = 3.0
    cmd = np.array([[28.0, 10 * DEG, 0.0], [15.0, 5 * DEG, 0.0], [10.0, 20 * DEG, 10 * DEG], [28.0, 40 * DEG, 0.0]])
    shallowest = s[:, 2].copy()
    for _ in range(round(seconds / sim.dt_plant_s)):
        s = sim.step(s, cmd)
        shallowest = np.minimum(shallowest, s[:, 2])
    assert np.isfinite(s).all()
    return s, shallowest


def test_a_climbing_vehicle_stops_at_the_surface() -> None:
    s, shallowest = climb(Simulator(MICRO_HYDRO, MICRO_LIMITS, free_surface=True), 120.0)
    # The hardest climb (full thrust, full nose-up elevator) broaches: its momentum carries the hull's centre a
    # little over a radius above the surface before the lost buoyancy pulls it back; the others never leave.
    assert np.all(shallowest >= [-D, 0.0, 0.0, -1.5 * D]), shallowest
    # It did reach the surface and stays there, within a hull diameter, no longer climbing.
    assert np.all(np.abs(s[:, 2]) < D), s[:, 2]
    assert np.all(np.abs(s[:, S_NU.start + 2] * np.cos(s[:, 4]) - s[:, S_NU.start] * np.sin(s[:, 4])) < 0.05)
    # Without the surface the same runs fly out of the water: the check above can fail.
    _, flying = climb(Simulator(MICRO_HYDRO, MICRO_LIMITS), 120.0)
    assert np.all(flying < -5.0), flying


def test_a_vehicle_dropped_above_the_water_falls_back_in() -> None:
    sim = Simulator(MICRO_HYDRO, MICRO_LIMITS, free_surface=True)
    s0 = sim.initial_state(2)
    s0[:, 2] = [-0.3, -1.0]
    s, valid = sim.advance(s0, np.zeros((2, 3)), 10.0)
    assert valid.all() and np.all(s[:, 2] >= D / 2)
    assert np.all(sim.outputs(s).submerged == 1.0)
    assert np.all(sim.outputs(s0).submerged == 0.0)


def test_batch_rows_are_independent() -> None:
    rng = np.random.default_rng(6)
    sim = Simulator(MICRO_HYDRO, MICRO_LIMITS, free_surface=True)
    s = random_states(rng, 6, np.array([-0.5, -0.05, 0.0, 0.03, 0.2, 12.0]))
    cmd = np.tile([15.0, 0.1, -0.1], (6, 1))
    batch = sim.rate(s, cmd)
    for i in range(6):
        np.testing.assert_array_equal(sim.rate(s[i : i + 1], cmd[i : i + 1])[0], batch[i])
    assert not np.array_equal(batch, Simulator(MICRO_HYDRO, MICRO_LIMITS).rate(s, cmd)), "the surfaced rows do differ"


@pytest.mark.parametrize("family", [Family.SINE, Family.LADDER, Family.POLYLINE, Family.FAST_SINE])
def test_field_pitch_programmes_keep_the_predicted_depth_inside_the_envelope(family: Family) -> None:
    t = np.arange(120.0)
    changed = 0
    for seed in range(40):
        for envelope in ((1.0, 30.0), (1.0, 10.0)):
            ref = field_reference(family, np.random.default_rng(seed), t, MICRO_HYDRO, depth0_m=6.0,
                                  depth_envelope_m=envelope)  # fmt: skip
            free = field_reference(family, np.random.default_rng(seed), t, MICRO_HYDRO, depth0_m=6.0,
                                   depth_envelope_m=(-1e9, 1e9))  # fmt: skip
            speed = float(dynamics.steady_surge(np.array(ref[0, 2]), MICRO_HYDRO))
            z = predicted_depth(ref[:, 1], t, speed, 6.0)
            assert envelope[0] <= z.min() and z.max() <= envelope[1], (seed, envelope, z.min(), z.max())
            np.testing.assert_array_equal(ref[:, [0, 2]], free[:, [0, 2]])  # heading and thrust as drawn
            z_free = predicted_depth(free[:, 1], t, speed, 6.0)
            if envelope[0] <= z_free.min() and z_free.max() <= envelope[1]:
                np.testing.assert_array_equal(ref, free)  # a programme that fits is flown as drawn
            else:
                changed += 1
                # mirrored, else scaled down: never a larger pitch than drawn
                assert np.abs(ref[:, 1]).max() <= np.abs(free[:, 1]).max() + 1e-15
    if family in (Family.LADDER, Family.POLYLINE):
        assert changed > 0, "the random walks do need planning: the test saw it"
