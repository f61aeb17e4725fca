"""Offset-free MPPI (runtime.disturbance): the observer finds a constant disturbance the model lacks, its gain
follows the sensor noise, a glitch cannot push it past its bound, gaps and resets forget it; in closed loop on a
plant the model gets wrong, the hold has no offset with it and has one without; the trim estimate removes the
offset a zero-centred action cost leaves. The plant and model are the small linear attitude system of
test_mppi.py (the controller sees only a scoring and a prediction function); the exported graph's disturbance
input is tested in test_export.py, the daemon's in test_runtime_loop.py."""

from __future__ import annotations

import math

import numpy as np
import pytest

from runtime.core.cost import CostWeights, angle_mask, rollout_cost
from runtime.core.vehicle import builtin
from runtime.disturbance import (
    GAP_RESET_STEPS,
    DisturbanceError,
    DisturbanceObserver,
    ObserverConfig,
    TrimEstimate,
    sensor_noise,
)
from runtime.mppi import Mppi, MppiConfig
from tests.test_mppi import plant

H, DT = 10, 1.0  # as test_mppi.py's plant
MASK = angle_mask(6)
LIMITS = builtin("micro_auv").actuators
BOUND = (0.05, 0.05, 0.05)


def score(x0, actions, reference, a_prev, w: CostWeights, disturbance=None, a_ref=None):  # type: ignore[no-untyped-def]
    x = np.broadcast_to(x0.astype(float), (actions.shape[0], 6))
    states = []
    for i in range(actions.shape[1]):
        x = plant(x, actions[:, i].astype(float), disturbance)
        states.append(x)
    return rollout_cost(np.stack(states, 1), actions, reference, a_prev, np.array(w.q_s), np.array(w.q_a),
                        np.array(w.q_v), MASK, a_ref)  # fmt: skip


def predict(x, a, a_prev, d):  # type: ignore[no-untyped-def]
    return plant(np.asarray(x, dtype=float)[None], np.asarray(a, dtype=float)[None], d)[0]


def observer(tau: float = 5.0, noise: float = 0.0) -> DisturbanceObserver:
    return DisturbanceObserver(predict, ObserverConfig(DT, BOUND, (noise,) * 3, tau))


TRUE_D = np.array([0.0, 0.012, -0.02])  # what the "vehicle" has and the model lacks: moments on q̇ and ṙ


def test_the_observer_converges_to_a_constant_disturbance_the_model_lacks() -> None:
    obs = observer(tau=3.0)
    x, a, a_prev = np.zeros(6), np.array([15.0, 0.05, -0.05]), np.array([15.0, 0.05, -0.05])
    history = []
    for _ in range(40):
        history.append(obs.update(x))
        obs.remember(x, a, a_prev)
        x = plant(x[None], a[None], TRUE_D)[0]
    assert np.allclose(history[-1], TRUE_D, atol=0.02 * np.abs(TRUE_D).max()), history[-1]
    assert np.abs(history[3] - TRUE_D).max() > 0.1 * np.abs(TRUE_D).max()  # a filter, not a raw difference
    assert obs.updates == 39


def test_the_gain_is_the_time_constants_without_noise_and_smaller_with_it() -> None:
    quiet = ObserverConfig(DT, BOUND, (0.0,) * 3, 5.0).gain(np.full(3, DT))
    assert np.allclose(quiet, 1 - math.exp(-DT / 5.0))
    noisy = ObserverConfig(DT, BOUND, (0.2,) * 3, 5.0).gain(np.full(3, DT))
    very = ObserverConfig(DT, BOUND, (1.0,) * 3, 5.0).gain(np.full(3, DT))
    assert (very < noisy).all() and (noisy < quiet).all() and (very > 0).all()
    # the steady-state Kalman gain of a random walk: L² R = Q (1 − L)
    q, r = BOUND[0] ** 2 * DT / 5.0, 2 * 1.0**2 / DT**2
    assert very[0] ** 2 * r == pytest.approx(q * (1 - very[0]), rel=1e-9)


def test_field_models_take_the_gyro_noise_simulation_models_none() -> None:
    assert sensor_noise({"profile": "field", "generator": {"gyro_noise_rad_s": 0.01}}, "attitude") == (0.01,) * 3
    assert sensor_noise({"profile": "field", "generator": {}}, "attitude") == (0.005,) * 3  # the board's default
    assert sensor_noise({"profile": "simulation"}, "6dof") == (0.0,) * 6


def test_a_glitch_moves_the_estimate_by_at_most_gain_times_bound_and_never_past_the_bound() -> None:
    obs = observer(tau=2.0)
    x, a = np.zeros(6), np.zeros(3)
    obs.update(x)
    obs.remember(x, a, a)
    glitch = x.copy()
    glitch[3:] = [50.0, -50.0, 1e6]  # a telemetry glitch, far outside anything the plant does
    d = obs.update(glitch)
    assert obs.gain is not None
    assert (np.abs(d) <= obs.gain * np.asarray(BOUND) + 1e-12).all(), d
    for _ in range(50):
        obs.remember(x, a, a)
        d = obs.update(glitch)
    assert (np.abs(d) <= np.asarray(BOUND) + 1e-12).all()


def test_missed_ticks_make_no_update_and_a_gap_forgets_the_estimate() -> None:
    obs = observer()
    x, a = np.zeros(6), np.array([15.0, 0.0, 0.0])
    for _ in range(5):
        obs.update(x)
        obs.remember(x, a, a)
        x = plant(x[None], a[None], TRUE_D)[0]
    d = obs.update(x)
    obs.remember(x, a, a)
    assert np.abs(d).max() > 0
    assert np.array_equal(obs.update(x, elapsed_steps=2), d)  # the prediction was for one step: no update
    obs.remember(x, a, a)
    assert not obs.update(x, elapsed_steps=GAP_RESET_STEPS + 1).any()  # a gap: forgotten
    with pytest.raises(DisturbanceError, match="state has shape"):
        obs.update(np.zeros(4))


def closed_loop(with_observer: bool, with_trim: bool = False, q_a: float = 0.1, steps: int = 60,
                target: tuple[float, float] = (0.1, 0.5)) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """MPPI on the model (plant without d) flying the plant with TRUE_D; (states (steps, 6), d estimates)."""
    weights = CostWeights(q_s=(0, 20.0, 20.0, 0, 0, 0), q_a=(0, q_a, q_a), q_v=(0, 1.0, 1.0))
    ctl = Mppi(score, H, weights, DT, LIMITS, config=MppiConfig(samples=300, seed=1),
               observer=observer(tau=3.0) if with_observer else None,
               trim=TrimEstimate(10.0, DT) if with_trim else None)  # fmt: skip
    ctl.reset(np.array([15.0, 0.0, 0.0]))
    ref = np.repeat(np.array([0.0, target[0], target[1], 0, 0, 0])[None], H, 0)
    x, xs, ds = np.zeros(6), [], []
    for _ in range(steps):
        step = ctl.command(x, ref)
        assert step.ok and np.isfinite(step.action).all()
        ctl.hold_thrust(np.full(H, 15.0))
        ds.append(np.zeros(3) if step.disturbance is None else step.disturbance)
        x = plant(x[None], step.action[None], TRUE_D)[0]
        xs.append(x)
    return np.array(xs), np.array(ds)


def test_offset_free_mppi_holds_the_reference_where_the_model_alone_leaves_an_offset() -> None:
    alone, _ = closed_loop(with_observer=False)
    free, ds = closed_loop(with_observer=True)
    offset_alone = np.abs((alone[-20:, 1:3] - [0.1, 0.5]).mean(0))  # the steady offset: the mean error of the hold
    offset_free = np.abs((free[-20:, 1:3] - [0.1, 0.5]).mean(0))
    assert (offset_alone > 0.01).any(), offset_alone  # the model's error shows as a steady offset
    assert (offset_free < 0.3 * offset_alone).all() and (offset_free < 0.01).all(), (offset_free, offset_alone)
    assert np.allclose(ds[-1, 1:], TRUE_D[1:], atol=0.3 * np.abs(TRUE_D).max())


def test_the_trim_removes_the_offset_of_an_action_cost_centred_on_zero() -> None:
    # a perfect model (the observer on finds d as the plant's) and a heavy action weight: pitch 0.1 rad needs an
    # elevator against the restoring term 0.6 θ, which a cost centred on zero pulls back
    zero, _ = closed_loop(with_observer=True, q_a=20.0, steps=80)
    trim, _ = closed_loop(with_observer=True, with_trim=True, q_a=20.0, steps=80)
    off_zero = abs(zero[-20:, 1].mean() - 0.1)
    off_trim = abs(trim[-20:, 1].mean() - 0.1)
    assert off_zero > 0.01 and off_trim < 0.3 * off_zero, (off_zero, off_trim)


def test_resetting_the_controller_forgets_the_disturbance_and_starts_the_trim_at_the_command() -> None:
    obs = observer()
    trim = TrimEstimate(10.0, DT)
    ctl = Mppi(score, H, CostWeights(q_s=(0, 1, 1, 0, 0, 0), q_a=(0, 0, 0), q_v=(0, 0, 0)), DT, LIMITS,
               MppiConfig(samples=8), observer=obs, trim=trim)  # fmt: skip
    obs.d = np.array([0.01, 0.01, 0.01])
    ctl.reset(np.array([10.0, 0.1, -0.1]))
    assert not obs.d.any() and np.allclose(trim.value, [10.0, 0.1, -0.1])
    with pytest.raises(DisturbanceError, match="bound"):
        ObserverConfig(DT, (0.0, 1.0, 1.0), (0.0,) * 3, 40.0)
