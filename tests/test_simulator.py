"""Properties of the 6-DOF simulator (issue 2): rest, steady surge, turns, energy, RK4 order, bounds, eq 8-9."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from runtime.core import kinematics
from tests.vehicles import MICRO_HYDRO, MICRO_LIMITS
from tools.sim import dynamics
from tools.sim.dynamics import S_ETA, S_FINS, S_NU, S_PROP
from tools.sim.params import HydroParams
from tools.sim.simulator import SimulationError, Simulator

DEG = math.pi / 180


def run(sim: Simulator, s: np.ndarray, cmd: np.ndarray, seconds: int) -> np.ndarray:
    for _ in range(seconds):
        s, valid = sim.advance(s, cmd, 1.0)
        assert valid.all()
    return s


def test_neutral_actuators_at_rest_stay_at_rest() -> None:
    sim = Simulator(MICRO_HYDRO, MICRO_LIMITS)
    s0 = sim.initial_state(4)
    s0[:, 2] = 5.0
    s = run(sim, s0, np.zeros((4, 3)), 60)
    np.testing.assert_allclose(s, s0, atol=1e-12)


def test_constant_thrust_settles_to_steady_surge() -> None:
    sim = Simulator(MICRO_HYDRO, MICRO_LIMITS)
    thrust = np.array([12.0, 15.0, 25.0])
    cmd = np.stack([thrust, 0 * thrust, 0 * thrust], -1)
    s = run(sim, sim.initial_state(3), cmd, 120)
    u = s[:, S_NU.start]
    assert np.all((u > 1.0) & (u < 2.1)), u
    assert np.all(np.diff(u) > 0), "more thrust, more speed"
    # Settled: the surge acceleration has died out.
    assert np.all(np.abs(sim.outputs(s).nu_dot[:, 0]) < 1e-4)
    # And the balance is Table 2's surge damping: T = d1 u + d2 u².
    d1, d2 = MICRO_HYDRO.linear_damping[0], MICRO_HYDRO.quadratic_damping[0]
    np.testing.assert_allclose(d1 * u + d2 * u * u, thrust, rtol=1e-3)


@pytest.mark.parametrize("hydro", [MICRO_HYDRO, dataclasses.replace(MICRO_HYDRO, k_q=1e-12)])
def test_rudder_turns_with_documented_sign_and_mirror(hydro: HydroParams) -> None:
    sim = Simulator(hydro, MICRO_LIMITS)
    cmd = np.array([[15.0, 0.0, 10 * DEG], [15.0, 0.0, -10 * DEG]])
    s0 = sim.initial_state(2, u_m_s=1.3, thrust_n=15.0)
    s = run(sim, s0, cmd, 60)
    r = s[:, S_NU.start + 5]
    # Documented sign (runtime.core.actuators): rudder > 0 turns to starboard (r > 0).
    assert r[0] > 0.05 and r[1] < -0.05
    np.testing.assert_allclose(r[0], -r[1], rtol=0.05)
    if hydro.k_q < 1e-9:
        # Without the propeller's torque reaction the vehicle is left-right symmetric: an exact mirror.
        mirror = np.array([1, -1, 1, -1, 1, -1, 1, -1, 1, -1, 1, -1])
        a, b = s[0, :12].copy(), s[1, :12].copy()
        a[5] = kinematics.wrap_angles(np.r_[0, 0, 0, 0, 0, -a[5]])[5]
        np.testing.assert_allclose(a * np.where(np.arange(12) == 5, 1, mirror), b, atol=1e-8)


def test_elevator_sign_nose_up() -> None:
    sim = Simulator(MICRO_HYDRO, MICRO_LIMITS)
    s0 = sim.initial_state(2, u_m_s=1.3, thrust_n=15.0)
    s0[:, 2] = 10.0
    s = run(sim, s0, np.array([[15.0, 5 * DEG, 0.0], [15.0, -5 * DEG, 0.0]]), 30)
    theta, depth = s[:, 4], s[:, 2]
    assert theta[0] > 0.05 and depth[0] < 10.0, "elevator > 0: nose up, climbs"
    assert theta[1] < -0.05 and depth[1] > 10.0


def mechanical_energy(s: np.ndarray, hp: HydroParams) -> np.ndarray:
    """½ νᵀ (M_RB + M_A) ν plus the potential of the righting moment W·BG (1 − cos φ cos θ)."""
    mass = dynamics.rigid_body_mass(hp) + np.asarray(hp.added_mass)
    nu = s[:, S_NU]
    wbg = hp.vehicle.weight_n * hp.vehicle.bg_m
    return 0.5 * (mass * nu * nu).sum(-1) + wbg * (1 - np.cos(s[:, 3]) * np.cos(s[:, 4]))


def test_thrust_off_energy_decays() -> None:
    rng = np.random.default_rng(1)
    sim = Simulator(MICRO_HYDRO, MICRO_LIMITS)
    s = sim.initial_state(16)
    s[:, S_NU] = rng.normal(0, [1.0, 0.3, 0.3, 0.3, 0.2, 0.3], size=(16, 6))
    s[:, 3:5] = rng.normal(0, 0.3, size=(16, 2))
    cmd = np.zeros((16, 3))
    e = [mechanical_energy(s, MICRO_HYDRO)]
    for _ in range(400):
        s = sim.step(s, cmd)
        e.append(mechanical_energy(s, MICRO_HYDRO))
    e_arr = np.array(e)
    assert np.all(np.diff(e_arr, axis=0) <= 1e-9 * e_arr[0]), "damping and fin cross-flow never inject energy"
    assert np.all(e_arr[-1] < 0.2 * e_arr[0])


def test_rk4_is_fourth_order() -> None:
    sim = Simulator(MICRO_HYDRO, MICRO_LIMITS)
    s0 = sim.initial_state(1, u_m_s=1.3, thrust_n=15.0)
    s0[0, S_NU] = [1.3, 0.2, 0.15, 0.1, 0.1, 0.2]
    s0[0, S_FINS] = [5 * DEG, -8 * DEG]
    cmd = np.array([[15.0, 5 * DEG, -8 * DEG]])  # fins at their command: the servo clip stays inactive

    def integrate(h: float, t_end: float = 0.4) -> np.ndarray:
        s = s0
        for _ in range(round(t_end / h)):
            s = sim.step(s, cmd, h)
        return s

    ref = integrate(0.4 / 1600)
    errors = [np.abs(integrate(h) - ref).max() for h in (0.1, 0.05, 0.025)]
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all(orders > 3.6) and np.all(orders < 4.4), (errors, orders)


def test_euler_bounds_hold_or_state_is_flagged() -> None:
    sim = Simulator(MICRO_HYDRO, MICRO_LIMITS)
    s = sim.initial_state(3, u_m_s=1.3, thrust_n=15.0)
    s[0, 5] = 2 * math.pi - 0.01  # turning to starboard across north: ψ wraps to [0, 2π)
    s[1, 3] = math.pi - 0.01
    s[1, S_NU.start + 3] = 0.5  # rolling past ±π: φ wraps to [-π, π)
    s[2, 4] = 86 * DEG  # near θ = π/2, eq (6) is singular: flagged
    cmd = np.array([[15.0, 0, 20 * DEG], [15.0, 0, 0], [15.0, 0, 0]])
    out, valid = sim.advance(s, cmd, 1.0)
    assert np.all((out[:, 3] >= -math.pi) & (out[:, 3] < math.pi))
    assert np.all((out[:, 5] >= 0) & (out[:, 5] < 2 * math.pi))
    assert out[0, 5] < 1.0 and out[1, 3] < 0
    assert valid.tolist() == [True, True, False]


def test_rigid_body_part_satisfies_eq_8_9() -> None:
    rng = np.random.default_rng(2)
    sim = Simulator(MICRO_HYDRO, MICRO_LIMITS)
    s = sim.initial_state(64)
    s[:, S_ETA] = rng.normal(0, 0.5, size=(64, 6))
    s[:, S_NU] = rng.normal(0, 0.5, size=(64, 6)) + [1.2, 0, 0, 0, 0, 0]
    s[:, S_FINS] = rng.uniform(-0.6, 0.6, size=(64, 2))
    s[:, S_PROP] = rng.uniform(0, 20, size=64)
    o = sim.outputs(s)
    lhs = dynamics.rigid_body_tau(s[:, S_NU], o.nu_dot, MICRO_HYDRO)
    # eq (8)-(9) written out, the paper's notation.
    m = MICRO_HYDRO.vehicle.mass_kg
    ixx, iyy, izz = MICRO_HYDRO.vehicle.inertia_kg_m2
    u, v, w, p, q, r = s[:, S_NU].T
    ud, vd, wd, pd, qd, rd = o.nu_dot.T
    eq = np.stack(
        [
            m * (ud - v * r + w * q),
            m * (vd - w * p + u * r),
            m * (wd - u * q + v * p),
            ixx * pd + (izz - iyy) * q * r,
            iyy * qd + (ixx - izz) * r * p,
            izz * rd + (iyy - ixx) * p * q,
        ],
        -1,
    )
    np.testing.assert_allclose(lhs, eq, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(o.tau_ext, eq, rtol=1e-10, atol=1e-10)
    assert np.abs(o.tau_ext).max() > 1.0, "a non-trivial τ was checked"


def test_simulator_refuses_bad_input() -> None:
    sim = Simulator(MICRO_HYDRO, MICRO_LIMITS)
    s = sim.initial_state(2)
    with pytest.raises(SimulationError, match="not finite"):
        sim.advance(s, np.array([[np.nan, 0, 0], [0, 0, 0]]), 1.0)
    with pytest.raises(SimulationError, match="shape"):
        sim.advance(s, np.zeros((3, 3)), 1.0)
    with pytest.raises(SimulationError, match="multiple"):
        sim.advance(s, np.zeros((2, 3)), 0.07)
    with pytest.raises(SimulationError, match="dt_plant_s"):
        Simulator(MICRO_HYDRO, MICRO_LIMITS, dt_plant_s=0.0)


def test_commands_are_clamped_to_actuator_ranges() -> None:
    sim = Simulator(MICRO_HYDRO, MICRO_LIMITS)
    s = sim.initial_state(1, u_m_s=1.0, thrust_n=10.0)
    s_hi, _ = sim.advance(s, np.array([[1e3, 0.0, 10.0]]), 5.0)
    s_ok, _ = sim.advance(s, np.array([[30.0, 0.0, 40 * DEG]]), 5.0)
    np.testing.assert_allclose(s_hi, s_ok)
    assert abs(s_ok[0, S_FINS.start + 1]) <= 40 * DEG + 1e-12
