"""MPPI (§2.3): the optimiser drives a known plant to its reference, keeps the actuator limits and the fin slew,
ignores non-finite samples and never returns NaN. A small linear attitude plant stands in for the PINN here (the
controller sees only a scoring function); the closed loop with the exported PINN is in test_runtime_loop.py."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from runtime.core.cost import CostWeights, angle_mask, rollout_cost
from runtime.core.vehicle import builtin
from runtime.mppi import FIN_NOISE_SHARE, Mppi, MppiConfig, MppiError
from tests.vehicles import MICRO_LIMITS

H, DT = 10, 1.0
MASK = angle_mask(6)


def plant(x: np.ndarray, a: np.ndarray, d: np.ndarray | None = None) -> np.ndarray:
    """(…, 6) attitude state [φ, θ, ψ, p, q, r], (…, 3) action -> state one dt later (Euler, 10 sub-steps); d (3,),
    optional: a constant disturbance on ṗ, q̇, ṙ (test_disturbance.py)."""
    d = np.zeros(3) if d is None else np.asarray(d, dtype=float)
    x = x.copy()
    for _ in range(10):
        h = DT / 10
        phi, theta, psi, p, q, r = np.moveaxis(x, -1, 0)
        thrust, elev, rud = np.moveaxis(a, -1, 0)
        gain = 0.05 * thrust
        x = np.stack([phi + h * p, theta + h * q, psi + h * r, p + h * (-0.5 * p - phi + d[0]),
                      q + h * (gain * elev - 0.8 * q - 0.6 * theta + d[1]),
                      r + h * (gain * rud - 0.8 * r + d[2])], -1)  # fmt: skip
    return x


def score(x0, actions, reference, a_prev, w: CostWeights):  # type: ignore[no-untyped-def]
    x = np.broadcast_to(x0.astype(float), (actions.shape[0], 6))
    states = []
    for i in range(actions.shape[1]):
        x = plant(x, actions[:, i].astype(float))
        states.append(x)
    return rollout_cost(np.stack(states, 1), actions, reference, a_prev, np.array(w.q_s), np.array(w.q_a),
                        np.array(w.q_v), MASK)  # fmt: skip


WEIGHTS = CostWeights(q_s=(0, 20.0, 20.0, 0, 0, 0), q_a=(0, 0.1, 0.1), q_v=(0, 1.0, 1.0))


def test_mppi_tracks_heading_and_pitch_within_the_limits() -> None:
    ctl = Mppi(score, H, WEIGHTS, DT, MICRO_LIMITS, config=MppiConfig(samples=400, temperature=0.5, seed=1))
    ctl.reset(np.array([15.0, 0.0, 0.0]))
    x = np.zeros(6)
    target = np.array([0.0, 0.1, 0.6, 0, 0, 0])
    commands = []
    for _ in range(40):
        step = ctl.command(x, np.repeat(target[None], H, 0))
        assert step.ok and np.isfinite(step.action).all()
        commands.append(step.action)
        x = plant(x, step.action)
    commands = np.array(commands)
    assert abs(x[2] - 0.6) < 0.03 and abs(x[1] - 0.1) < 0.02, x
    lim = MICRO_LIMITS
    assert np.abs(commands[:, 1:]).max() <= lim.fin_max_rad.max() + 1e-12
    fin_steps = np.abs(np.diff(np.vstack([[15.0, 0, 0], commands])[:, 1:], axis=0))
    assert fin_steps.max() <= lim.fin_slew_rad_s.max() * DT + 1e-9  # 10° per 1 s step, as Table 4
    assert np.abs(commands[:, 0]).max() <= lim.thrust_max


def test_feasible_clips_ranges_and_slew() -> None:
    ctl = Mppi(score, 3, WEIGHTS, DT, MICRO_LIMITS)
    wild = np.array([[[100.0, 1.0, -1.0], [-100.0, -1.0, 1.0], [0.0, 0.0, 0.0]]])
    out = ctl.feasible(wild, np.zeros(3))
    step = math.radians(10.0)
    np.testing.assert_allclose(out[0, :, 1], [step, 0.0, 0.0])
    np.testing.assert_allclose(out[0, :, 2], [-step, 0.0, 0.0])
    np.testing.assert_allclose(out[0, :, 0], [30.0, -30.0, 0.0])


def test_non_finite_costs_are_ignored_and_all_non_finite_holds_the_last_command() -> None:
    def half_nan(x0, actions, reference, a_prev, w):  # type: ignore[no-untyped-def]
        c = score(x0, actions, reference, a_prev, w)
        c[1::2] = np.nan
        return c

    ctl = Mppi(half_nan, H, WEIGHTS, DT, MICRO_LIMITS, config=MppiConfig(samples=50))
    step = ctl.command(np.zeros(6), np.zeros((H, 6)))
    assert step.ok and step.finite_samples == 25 and np.isfinite(step.action).all()
    held = step.action
    ctl.score = lambda *a: np.full(50, np.nan)  # type: ignore[assignment]
    step = ctl.command(np.zeros(6), np.zeros((H, 6)))
    assert not step.ok and step.finite_samples == 0
    np.testing.assert_array_equal(step.action, held)


def test_bad_settings_and_inputs_are_refused_in_one_line() -> None:
    with pytest.raises(MppiError, match="samples=1"):
        MppiConfig(samples=1)
    with pytest.raises(MppiError, match="temperature=0"):
        MppiConfig(temperature=0.0)
    ctl = Mppi(score, H, WEIGHTS, DT, MICRO_LIMITS, config=MppiConfig(samples=8))
    with pytest.raises(MppiError, match=r"state holds a non-finite value at index \(3,\)"):
        ctl.command(np.array([0, 0, 0, np.nan, 0, 0]), np.zeros((H, 6)))
    with pytest.raises(MppiError, match=r"reference has shape \(9, 6\)"):
        ctl.command(np.zeros(6), np.zeros((H - 1, 6)))


def test_warm_start_shifts_by_the_elapsed_steps_and_slew_counts_from_the_applied_command() -> None:
    seen = []

    def record(x0, actions, reference, a_prev, w):  # type: ignore[no-untyped-def]
        seen.append((actions[0].copy(), a_prev.copy()))  # sample 0 is the (feasible) warm start itself
        return np.zeros(actions.shape[0])

    ctl = Mppi(record, 4, WEIGHTS, DT, MICRO_LIMITS, config=MppiConfig(samples=4, noise_std=(0.0, 0.0, 0.0)))
    ctl.nominal = np.array([[10.0, 0.00, 0.0], [10.0, 0.05, 0.0], [10.0, 0.10, 0.0], [10.0, 0.15, 0.0]])
    ctl.a_prev = ctl.nominal[0].copy()
    ctl.command(np.zeros(6), np.zeros((4, 6)), elapsed_steps=2)
    np.testing.assert_allclose(seen[-1][0][:, 1], [0.10, 0.15, 0.15, 0.15])
    ctl.applied(np.array([10.0, -0.2, 0.0]))  # the last command could not be sent: the fins hold -0.2 rad
    ctl.command(np.zeros(6), np.zeros((4, 6)))
    np.testing.assert_allclose(seen[-1][1], [10.0, -0.2, 0.0])
    assert seen[-1][0][0, 1] <= -0.2 + math.radians(10) + 1e-6  # one slew step from where the fins are
    with pytest.raises(MppiError, match="elapsed_steps=0"):
        ctl.command(np.zeros(6), np.zeros((4, 6)), elapsed_steps=0)


SIGMA = (4.0, math.radians(6.0), math.radians(6.0))  # thrust noise too: every column's σ is checked


def default_sigma() -> np.ndarray:
    return np.array(SIGMA)


def noisy(**kwargs: Any) -> MppiConfig:
    return MppiConfig(noise_std=SIGMA, **kwargs)


def test_smoothed_noise_keeps_sigma_and_correlates_steps() -> None:
    """noise_smoothing β: every step's perturbation has the configured σ and neighbouring steps correlate by β;
    β = 0 with independent draws is plain white noise (the seed's standard normals times σ)."""
    w = WEIGHTS
    sigma = default_sigma()
    white = Mppi(score, H, w, 1.0, MICRO_LIMITS, noisy(seed=3, antithetic=False)).sample_noise(20000, H)
    np.testing.assert_array_equal(white, np.random.default_rng(3).standard_normal((20000, H, 3)) * sigma)
    for beta in (0.5, 0.9):
        m = Mppi(score, H, w, 1.0, MICRO_LIMITS, noisy(seed=3, noise_smoothing=beta, antithetic=False))
        e = m.sample_noise(20000, H) / sigma
        np.testing.assert_allclose(e.std(axis=0), 1.0, atol=0.03)
        lag1 = np.mean(e[:, 1:] * e[:, :-1], axis=(0, 1))
        np.testing.assert_allclose(lag1, beta, atol=0.03)
    for bad in (-0.1, 1.0, math.nan):
        with pytest.raises(MppiError, match="noise_smoothing="):
            MppiConfig(noise_smoothing=bad)


def test_antithetic_noise_comes_in_pairs_around_the_nominal() -> None:
    """antithetic: sample 0 is the nominal (zero perturbation), then pairs ε, −ε; for an odd K the perturbations'
    mean is exactly zero, an even K has one unpaired draw; σ per step is kept."""
    for k in (101, 100, 2):
        m = Mppi(score, H, WEIGHTS, DT, MICRO_LIMITS, noisy(samples=k, antithetic=True, seed=1))
        e = m.sample_noise(k, H)
        pairs = (k - 1) // 2
        assert e.shape == (k, H, 3) and not e[0].any()
        np.testing.assert_array_equal(e[1 : 1 + pairs], -e[1 + pairs : 1 + 2 * pairs])
        if k % 2:
            np.testing.assert_allclose(e.mean(axis=0), 0.0, atol=1e-15)
    e = Mppi(score, H, WEIGHTS, DT, MICRO_LIMITS, noisy(antithetic=True)).sample_noise(40001, H)
    np.testing.assert_allclose(e[1:].std(axis=0) / default_sigma(), 1.0, atol=0.03)
    # the controller still keeps the limits and the slew with paired noise
    ctl = Mppi(score, H, WEIGHTS, DT, MICRO_LIMITS, noisy(samples=101, antithetic=True, seed=2))
    step = ctl.command(np.zeros(6), np.tile([0, 0, 0.5, 0, 0, 0], (H, 1)))
    assert step.ok and np.all(np.abs(step.nominal) <= ctl.max + 1e-12)
    assert np.all(np.abs(np.diff(np.vstack([np.zeros(3), step.nominal]), axis=0)) <= ctl.max_step + 1e-12)


def test_noise_scales_are_given_to_the_samples_in_turn() -> None:
    """noise_scales (1, 0.25): every second sample's perturbation is drawn at σ/4 (the antithetic pairs share one
    scale); bad scales are refused."""
    sigma = default_sigma()
    e = Mppi(score, H, WEIGHTS, DT, MICRO_LIMITS,
             noisy(seed=4, noise_scales=(1.0, 0.25), antithetic=False)).sample_noise(20000, H) / sigma  # fmt: skip
    np.testing.assert_allclose(e[0::2].std(axis=(0, 1)), 1.0, atol=0.03)
    np.testing.assert_allclose(e[1::2].std(axis=(0, 1)), 0.25, atol=0.01)
    a = Mppi(score, H, WEIGHTS, DT, MICRO_LIMITS,
             noisy(seed=4, noise_scales=(1.0, 0.25), antithetic=True)).sample_noise(201, H)  # fmt: skip
    np.testing.assert_array_equal(a[1:101], -a[101:201])
    np.testing.assert_allclose(np.abs(a[2:101:2]).mean() / np.abs(a[1:101:2]).mean(), 0.25, rtol=0.15)
    for bad in ((), (1.0, 0.0), (math.inf,), (11.0,)):
        with pytest.raises(MppiError, match="noise_scales="):
            noisy(noise_scales=bad)


def test_the_default_sampling_noise_is_a_share_of_each_vehicles_fins() -> None:
    """No σ set: none on the held thrust, FIN_NOISE_SHARE of each fin's range (the vehicle's, not one vehicle's)."""
    for v in ("micro_auv", "remus100"):
        limits = builtin(v).actuators
        m = Mppi(score, H, WEIGHTS, DT, limits, MppiConfig(antithetic=False))
        np.testing.assert_allclose(m.sigma, [0.0, *(FIN_NOISE_SHARE * limits.fin_max_rad)])
    with pytest.raises(MppiError, match="noise_std="):
        MppiConfig(noise_std=(1.0, -1.0, 0.0))
