"""Seeded reference trajectories for the data-generating runs (§3.1.2 and §4.2).

Each generator returns a (T, 3) reference sampled at the control times t = 0, dt, …: heading ψ (rad),
depth (m, DEPTH mode) or pitch θ (rad, PITCH mode), and the thrust schedule (N). Both keep the vehicle inside a
depth envelope (m, z down): depth references are clipped to it, pitch programmes planned to stay in it.
"""

from __future__ import annotations

import enum
import math

import numpy as np

from runtime.core.signals import composite_sine
from tools.sim.dynamics import steady_surge
from tools.sim.params import HydroParams

DEPTH_ENVELOPE_M = (1.0, 30.0)  # shallowest and deepest depth references (m): seven hull diameters under the surface


class Family(enum.Enum):
    """Reference families."""

    SINE = "sine"  # composite sinusoids of several frequencies (simulation and field training)
    RAMP = "ramp"  # piecewise linear ramps (simulation)
    SPIRAL = "spiral"  # constant turn rate with steady depth change: a helix (simulation)
    LADDER = "ladder"  # steps (field test)
    POLYLINE = "polyline"  # random-slope polyline (field test)
    FAST_SINE = "fast_sine"  # high-frequency sine (field test)


def _ramps(
    rng: np.random.Generator, t: np.ndarray, rate: tuple[float, float], seg_s: tuple[float, float]
) -> np.ndarray:
    """Piecewise-linear signal from 0 with random segment lengths and signed rates."""
    out = np.zeros_like(t)
    value, start = 0.0, t[0]
    while start <= t[-1]:
        length = rng.uniform(*seg_s)
        slope = rng.choice([-1.0, 1.0]) * rng.uniform(*rate)
        mask = (t >= start) & (t < start + length)
        out[mask] = value + slope * (t[mask] - start)
        value += slope * length
        start += length
    return out


def _ladder(
    rng: np.random.Generator, t: np.ndarray, step: tuple[float, float], hold_s: tuple[float, float]
) -> np.ndarray:
    out = np.zeros_like(t)
    value, start = 0.0, t[0]
    while start <= t[-1]:
        length = rng.uniform(*hold_s)
        out[(t >= start) & (t < start + length)] = value
        value += rng.choice([-1.0, 1.0]) * rng.uniform(*step)
        start += length
    return out


def limit_rate(signal: np.ndarray, t: np.ndarray, max_rate: float) -> np.ndarray:
    """Scale a zero-based signal down so that its steepest slope is at most max_rate (inf: unchanged)."""
    if not math.isfinite(max_rate) or len(t) < 2:
        return signal
    peak = float(np.max(np.abs(np.gradient(signal, t))))
    return signal * (max_rate / peak) if peak > max_rate else signal


def simulation_reference(family: Family, rng: np.random.Generator, t: np.ndarray, depth0_m: float,
                         max_turn_rate: float = math.inf,
                         depth_envelope_m: tuple[float, float] = DEPTH_ENVELOPE_M,
                         thrust_scale: float = 1.0) -> np.ndarray:  # fmt: skip
    """(T, 3) heading, depth and thrust (N) references of a simulation-profile trajectory.

    The thrusts are drawn for the built-in vehicle's 30 N propeller and multiplied by thrust_scale (another
    vehicle's largest thrust over 30 N), so that every vehicle flies the same share of its speed range.

    max_turn_rate (rad/s) caps the heading reference's rate: a composite sine is scaled down until its steepest
    turn is one the vehicle can fly with rudder to spare (a reference beyond that saturates the rudder and the
    PID runs bang-bang, a regime outside what the other trajectories show). The depth reference is clipped to
    depth_envelope_m (shallowest, deepest; m).
    """
    psi0 = rng.uniform(0, 2 * math.pi)
    thrust0 = rng.uniform(8.0, 22.0)
    if family is Family.SINE:
        psi = psi0 + limit_rate(
            composite_sine(rng, t, (math.radians(10), math.radians(50)), 3, (1 / 150, 1 / 25)), t, max_turn_rate
        )
        depth = depth0_m + composite_sine(rng, t, (0.5, 3.0), 2, (1 / 150, 1 / 30))
        thrust = thrust0 + composite_sine(rng, t, (1.0, 5.0), 2, (1 / 150, 1 / 20))
    elif family is Family.RAMP:
        psi = psi0 + _ramps(rng, t, (math.radians(0.5), math.radians(4.0)), (20.0, 60.0))
        depth = depth0_m + _ramps(rng, t, (0.01, 0.08), (30.0, 80.0))
        thrust = thrust0 + _ramps(rng, t, (0.02, 0.15), (30.0, 80.0))
    elif family is Family.SPIRAL:
        psi = psi0 + rng.choice([-1.0, 1.0]) * rng.uniform(math.radians(2.0), math.radians(6.0)) * t
        depth = depth0_m + rng.choice([-1.0, 1.0]) * rng.uniform(0.01, 0.04) * t
        thrust = thrust0 + composite_sine(rng, t, (0.5, 2.0), 1, (1 / 200, 1 / 50))
    else:
        raise ValueError(f"family {family.value!r} is not a simulation-profile family (sine, ramp, spiral)")
    thrust = thrust_scale * np.clip(thrust, 3.0, 28.0)
    return np.stack([psi, np.clip(depth, *depth_envelope_m), thrust], -1)


FIELD_THRUST_N = (10.0, 18.0)  # the field runs' constant thrust set-points are drawn from this range


def predicted_depth(theta: np.ndarray, t: np.ndarray, speed_m_s: float, depth0_m: float) -> np.ndarray:
    """(T,) depth (m) of a run that flies the (T,) pitch programme θ (rad, held over each sample) at speed U (m/s).

    ż = −U sin θ (NED, z down), with the flight path taken as the pitch (no angle of attack, no heave) and the
    reference as flown at once (no tracking lag). The field profile's rough PID flies less pitch than it is asked
    (a steady-state error), so the depth excursions it flies are smaller than these, 40-80 % of them on the default
    field runs: a plan made with this prediction is conservative.
    """
    dz = -speed_m_s * np.sin(theta[:-1]) * np.diff(t)
    return depth0_m + np.concatenate([[0.0], np.cumsum(dz)])


def plan_pitch_in_envelope(theta: np.ndarray, t: np.ndarray, speed_m_s: float, depth0_m: float,
                           depth_envelope_m: tuple[float, float]) -> np.ndarray:  # fmt: skip
    """The (T,) pitch programme θ (rad), made to keep the `predicted_depth` inside depth_envelope_m.

    As a towing-tank team plans a run sheet: a programme that would climb through the surface (or dive into the
    floor) is flown mirrored, nose down where it was nose up (θ → −θ: the same steps and slopes, the same
    spectrum); one that fits neither way is scaled down until it fits. A programme that fits is flown as drawn.
    """
    lo, hi = depth_envelope_m
    if not lo < depth0_m < hi:
        raise ValueError(f"depth0_m={depth0_m!r}: must lie inside the depth envelope ({lo}, {hi}) m")

    def overshoot(candidate: np.ndarray) -> float:
        z = predicted_depth(candidate, t, speed_m_s, depth0_m)
        return max(0.0, lo - float(z.min())) + max(0.0, float(z.max()) - hi)

    for candidate in (theta, -theta):
        if overshoot(candidate) == 0.0:
            return candidate
    # Neither way fits: the way that leaves the envelope less, scaled down by bisection to the largest scale that
    # fits (the start depth is inside the envelope, so scale 0 fits).
    base = min((theta, -theta), key=overshoot)
    scale_ok, scale_bad = 0.0, 1.0
    for _ in range(30):
        mid = 0.5 * (scale_ok + scale_bad)
        scale_ok, scale_bad = (mid, scale_bad) if overshoot(mid * base) == 0.0 else (scale_ok, mid)
    return scale_ok * base


def field_reference(family: Family, rng: np.random.Generator, t: np.ndarray, hydro: HydroParams,
                    thrust_range: tuple[float, float] = FIELD_THRUST_N, depth0_m: float = 6.0,
                    depth_envelope_m: tuple[float, float] = DEPTH_ENVELOPE_M) -> np.ndarray:  # fmt: skip
    """(T, 3) heading, pitch and thrust references of a field-profile (towing-tank) run.

    The run's constant thrust is drawn from thrust_range (the data generator gives each training run its own
    slice of FIELD_THRUST_N, so that the training runs span the speeds the test runs fly). The pitch programme
    is planned (`plan_pitch_in_envelope`) so that a run starting at depth0_m (m) at the thrust's steady speed
    stays inside depth_envelope_m.
    """
    psi0 = rng.uniform(0, 2 * math.pi)
    thrust0 = rng.uniform(*thrust_range)
    deg = math.radians
    if family is Family.SINE:
        psi = psi0 + composite_sine(rng, t, (deg(8), deg(25)), 2, (1 / 60, 1 / 20))
        theta = composite_sine(rng, t, (deg(3), deg(8)), 2, (1 / 60, 1 / 20))
    elif family is Family.LADDER:
        psi = psi0 + _ladder(rng, t, (deg(10), deg(25)), (15.0, 30.0))
        theta = _ladder(rng, t, (deg(3), deg(8)), (15.0, 30.0))
    elif family is Family.POLYLINE:
        psi = psi0 + _ramps(rng, t, (deg(0.5), deg(2.5)), (10.0, 30.0))
        theta = _ramps(rng, t, (deg(0.1), deg(0.6)), (10.0, 30.0))
    elif family is Family.FAST_SINE:
        psi = psi0 + composite_sine(rng, t, (deg(8), deg(15)), 1, (1 / 12, 1 / 8))
        theta = composite_sine(rng, t, (deg(3), deg(6)), 1, (1 / 12, 1 / 8))
    else:
        raise ValueError(f"family {family.value!r} is not a field-profile family (sine, ladder, polyline, fast_sine)")
    theta = np.clip(theta, deg(-15), deg(15))
    speed = float(steady_surge(np.array(thrust0), hydro))
    theta = plan_pitch_in_envelope(theta, t, speed, depth0_m, depth_envelope_m)
    return np.stack([psi, theta, np.full_like(t, thrust0)], -1)
