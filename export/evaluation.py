"""Long-term forecasts (§3.3, Fig 8) and their scores: R² of eq (28) per DOF three ways, MSE, variances.

A forecast starts at each test trajectory's first recorded state and rolls the model over the whole trajectory
with the recorded actions (open loop); angles and positions come from integrating eq (1) and (3) in the same RK4
rollout. R² is reported
    per trajectory, then its mean and its median over the test set, and
    pooled: one R² over all test samples together (the sums of eq 28 over the whole set).
Each DOF's pooled variance is given beside its R², and a DOF whose variance is below its sensor noise variance
is flagged: its R² says little.

A forecast that stays finite can still be useless; it counts as *ran away* (with the non-finite ones) when, in any
DOF but the positions, its RMS error exceeds RUNAWAY_SPREADS times the trajectory's own spread of that DOF (its std
over time, bounded from below by a tenth of the pooled std and by the sensor noise: an RMS error of 5 spreads is a
per-trajectory R² below −24), or when it leaves the physically possible range (PHYSICAL_LIMITS). Each test
trajectory's envelope (speed, rates, roll and pitch, actuator use) is compared with the training one
(`compare_envelope`): a trajectory with more than ENVELOPE_SHARE of its samples beyond the training set's
ENVELOPE_QUANTILE of a quantity is out of envelope, and its figures are extrapolation.

References:
    [paper] eq (28), §3.3 (Fig 8-9), §4.2 (Fig 13-14).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from export.model import Pinn
from export.trajectories import Trajectories
from runtime.core.state import NU_NAMES

log = logging.getLogger(__name__)

StepFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]

# Sensor noise (1σ) per DOF, for the low-variance flag: a DVL's ≈1 cm/s, the field profile's gyro and INS figures
# (tools/datagen.py defaults), and a position fix of ≈0.1 m. A header's generator figures replace the defaults.
DEFAULT_NOISE = {"x_n": 0.1, "y_e": 0.1, "z_d": 0.02, "phi": math.radians(0.2), "theta": math.radians(0.2),
                 "psi": math.radians(0.5), "u": 0.01, "v": 0.01, "w": 0.01,
                 "p": 0.005, "q": 0.005, "r": 0.005}  # fmt: skip
STATE_NAMES = {"6dof": ("x_n", "y_e", "z_d", "phi", "theta", "psi", "u", "v", "w", "p", "q", "r"),
               "attitude": ("phi", "theta", "psi", "p", "q", "r")}  # fmt: skip
# A forecast whose RMS error in a DOF exceeds this many of the trajectory's spreads of it has run away.
RUNAWAY_SPREADS = 5.0
# Magnitudes no state of these vehicles reaches: a forecast beyond one has run away. Speeds m/s, rates rad/s (a
# turn per second), pitch rad (past vertical, where the Euler angles of eq 3 are singular).
PHYSICAL_LIMITS = {"u": 10.0, "v": 10.0, "w": 10.0, "p": 2 * math.pi, "q": 2 * math.pi, "r": 2 * math.pi,
                   "theta": math.pi / 2}  # fmt: skip
ENVELOPE_QUANTILE = 0.99
ENVELOPE_SHARE = 0.1
TARGETS = {"6dof": {"pooled_mean_nu": 0.92, "median_traj_mean_nu": 0.9, "min_meaningful_nu": 0.8},
           "attitude": {"pooled_mean_rates": 0.85, "pooled_mean_angles": 0.75}}  # fmt: skip


def _number(value: Any, lo: float) -> bool:
    return isinstance(value, int | float) and math.isfinite(value) and value >= lo


def noise_levels(header: dict[str, Any]) -> dict[str, float]:
    """Sensor noise (1σ) per DOF: DEFAULT_NOISE, replaced by the dataset header's generator figures."""
    g = header.get("generator", {})
    noise = dict(DEFAULT_NOISE)
    for names, key in ((("p", "q", "r"), "gyro_noise_rad_s"), (("phi", "theta"), "attitude_noise_rad"),
                       (("psi",), "heading_noise_rad"), (("z_d",), "depth_noise_m")):  # fmt: skip
        if key in g:
            for n in names:
                noise[n] = float(g[key])
    if "gyro_noise_rad_s" in g and header.get("version", 1) >= 2:
        # Version 2 rate samples average the 20 Hz gyro over the derivative window (white noise / √n); the
        # per-run bias stays whole.
        window, dt_plant = g.get("derivative_window_s"), g.get("dt_plant_s")
        if _number(window, 0.0) and _number(dt_plant, 1e-9):
            n_avg = 2 * int(round(window / (2 * dt_plant))) + 1
        else:
            n_avg = 1
            log.warning("dataset header: gyro noise without derivative_window_s >= 0 and dt_plant_s > 0: the rate "
                        "noise is taken unaveraged (an upper bound on it)")  # fmt: skip
        sigma = math.hypot(g["gyro_noise_rad_s"] / math.sqrt(n_avg), g.get("gyro_bias_rad_s", 0.0))
        for n in ("p", "q", "r"):
            noise[n] = sigma
    if header.get("profile") == "dvl" and _number(g.get("dvl_noise_m_s"), 0.0):
        # the DVL's readings in the line fit's window, t_k ± dt/2 (5 at 5 Hz and dt 1 s), its bias whole
        window, rate = header.get("dt_s", g.get("dt_s", 1.0)), g.get("dvl_rate_hz", 5.0)
        n_avg = 2 * int(window * rate / 2) + 1 if _number(window, 0.0) and _number(rate, 1e-9) else 1
        sigma = math.hypot(g["dvl_noise_m_s"] / math.sqrt(n_avg), g.get("dvl_bias_m_s", 0.0))
        for n in ("u", "v", "w"):
            noise[n] = sigma
    return noise


@torch.no_grad()
def forecast(step: StepFn, x0: np.ndarray, a: np.ndarray, a_prev: np.ndarray) -> np.ndarray:
    """Open-loop rollout: (B, n) initial state, (B, T, 3) actions -> (B, T, n) predicted states (index 0 = x0).

    Stops integrating a trajectory once it is no longer finite (its later samples stay NaN: a divergence).
    """
    b, t_len = a.shape[:2]
    x = torch.as_tensor(x0, dtype=torch.float32)
    at = torch.as_tensor(a, dtype=torch.float32)
    apt = torch.as_tensor(a_prev, dtype=torch.float32)
    out = np.full((b, t_len, x0.shape[1]), np.nan)
    out[:, 0] = x0
    for k in range(t_len - 1):
        x = step(x, at[:, k], apt[:, k])
        x = torch.where(torch.isfinite(x).all(-1, keepdim=True), x, torch.full_like(x, float("nan")))
        out[:, k + 1] = x.numpy()
    return out


def unwrap_angles(x: np.ndarray, angle_index: tuple[int, ...]) -> np.ndarray:
    """Angles made continuous along time (axis 1), so ψ crossing 0/2π does not count as an error."""
    y = np.array(x, copy=True)
    for i in angle_index:
        col = y[..., i]
        finite = np.isfinite(col)
        y[..., i] = np.where(finite, np.unwrap(np.where(finite, col, 0.0), axis=1), np.nan)
    return y


def r2(y: np.ndarray, yhat: np.ndarray, axis: int | tuple[int, ...]) -> np.ndarray:
    """Eq (28) along axis: 1 − Σ(y − ŷ)² / Σ(y − ȳ)² (−inf where a forecast diverged)."""
    ss_res = np.sum((y - yhat) ** 2, axis=axis)
    ss_tot = np.sum((y - np.mean(y, axis=axis, keepdims=True)) ** 2, axis=axis)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = 1.0 - ss_res / ss_tot
    return np.where(np.isfinite(ss_res), out, -np.inf)


@dataclass(frozen=True)
class ForecastScores:
    """Scores of one model's forecasts over a test set; arrays are per DOF in `names` order.

    Attributes:
        names: the DOFs scored (rollout state components).
        r2_per_traj: (n_traj, n_dof) R² of each trajectory.
        r2_mean, r2_median: (n_dof,) over trajectories; r2_pooled: (n_dof,) over all samples together.
        mse: (n_dof,) pooled mean squared error; variance: (n_dof,) pooled variance of the truth.
        low_variance: (n_dof,) True where the variance is below the sensor noise variance.
        diverged: (n_traj,) True where a forecast stopped being finite.
        ran_away: (n_traj,) True where a forecast diverged, or its error left RUNAWAY_SPREADS of the trajectory's
            spread, or it left PHYSICAL_LIMITS (see the module docstring).
        ran_away_why: per trajectory, why it ran away ("" where it did not; `runaway_why`).
    """

    variant: str
    names: tuple[str, ...]
    r2_per_traj: np.ndarray
    r2_mean: np.ndarray
    r2_median: np.ndarray
    r2_pooled: np.ndarray
    mse: np.ndarray
    variance: np.ndarray
    noise_std: np.ndarray
    low_variance: np.ndarray
    diverged: np.ndarray
    ran_away: np.ndarray
    ran_away_why: tuple[str, ...] = ()

    @property
    def r2_ceiling(self) -> np.ndarray:
        """(n_dof,) 1 − σ²/variance: the pooled R² a perfect model reaches against truth measured with noise σ
        (meaningful where the truth is a measurement, as in the field profile)."""
        with np.errstate(divide="ignore"):
            return 1.0 - self.noise_std**2 / self.variance

    def index(self, names: tuple[str, ...]) -> list[int]:
        return [self.names.index(n) for n in names]

    def summary(self) -> dict[str, float]:
        """The headline numbers the targets are stated in."""
        if self.variant == "6dof":
            nu = self.index(NU_NAMES)
            meaningful = [i for i in nu if not self.low_variance[i]]
            return {
                "pooled_mean_nu": float(np.mean(self.r2_pooled[nu])),
                "median_traj_mean_nu": float(np.median(self.r2_per_traj[:, nu].mean(1))),
                "mean_traj_mean_nu": float(np.mean(self.r2_per_traj[:, nu].mean(1))),
                "min_meaningful_nu": float(np.min(self.r2_pooled[meaningful])) if meaningful else float("nan"),
                "mse_nu": float(np.mean(self.mse[nu])),
                "pooled_mean_angles": float(np.mean(self.r2_pooled[self.index(("phi", "theta", "psi"))])),
                "diverged": float(self.diverged.sum()),
                "ran_away": float(self.ran_away.sum()),
                "n_trajectories": float(self.ran_away.size),
            }
        rates, angles = self.index(("p", "q", "r")), self.index(("phi", "theta", "psi"))
        return {
            "pooled_mean_rates": float(np.mean(self.r2_pooled[rates])),
            "pooled_mean_angles": float(np.mean(self.r2_pooled[angles])),
            "median_traj_mean_rates": float(np.median(self.r2_per_traj[:, rates].mean(1))),
            "median_traj_mean_angles": float(np.median(self.r2_per_traj[:, angles].mean(1))),
            "mse_rates": float(np.mean(self.mse[rates])),
            "diverged": float(self.diverged.sum()),
            "ran_away": float(self.ran_away.sum()),
            "n_trajectories": float(self.ran_away.size),
        }

    def selection_score(self) -> float:
        """One number to select a model on (higher is better): the pooled mean R² of ν (6dof) or of the rates
        (attitude); −inf if any forecast diverged."""
        s = self.summary()
        value = s["pooled_mean_nu" if self.variant == "6dof" else "pooled_mean_rates"]
        return value if math.isfinite(value) and not self.diverged.any() else -math.inf

    def targets_met(self) -> dict[str, bool]:
        s = self.summary()
        met = {k: bool(s[k] >= v) for k, v in TARGETS[self.variant].items()}
        met["no_divergence"] = not bool(self.ran_away.any())
        return met

    def table(self) -> str:
        """Markdown table: per DOF variance, noise flag, R² (mean, median, pooled) and MSE."""
        lines = ["| DOF | variance | noise σ | R² ceiling | R² mean | R² median | R² pooled | MSE | note |",
                 "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for i, n in enumerate(self.names):
            note = "variance below sensor noise: R² means little" if self.low_variance[i] else ""
            lines.append(f"| {n} | {self.variance[i]:.3g} | {self.noise_std[i]:.3g} | {self.r2_ceiling[i]:.3f} | "
                         f"{self.r2_mean[i]:.3f} | {self.r2_median[i]:.3f} | {self.r2_pooled[i]:.3f} | "
                         f"{self.mse[i]:.3g} | {note} |")  # fmt: skip
        return "\n".join(lines)


def score(variant: str, truth: np.ndarray, pred: np.ndarray, angle_index: tuple[int, ...],
          noise: dict[str, float] | None = None) -> ForecastScores:  # fmt: skip
    """Score (n_traj, T, n) predicted against recorded states."""
    names = STATE_NAMES[variant]
    noise = noise or DEFAULT_NOISE
    y, yhat = unwrap_angles(truth, angle_index), unwrap_angles(pred, angle_index)
    # Unwrapping each on its own can leave them 2π apart where the forecast started on the other side of 0/2π.
    for i in angle_index:
        shift = np.round((yhat[:, :1, i] - y[:, :1, i]) / (2 * np.pi)) * 2 * np.pi
        yhat[..., i] -= shift
    diverged = ~np.isfinite(yhat).all(axis=(1, 2))
    noise_std = np.array([noise[n] for n in names])
    why = runaway_why(names, y, yhat, noise_std)
    ran_away = diverged | np.array([bool(w) for w in why], dtype=bool)
    per = r2(y, yhat, axis=1)
    flat_y, flat_yhat = y.reshape(-1, y.shape[-1]), yhat.reshape(-1, y.shape[-1])
    pooled = r2(flat_y, flat_yhat, axis=0)
    mse = np.mean((flat_y - flat_yhat) ** 2, axis=0)
    mse = np.where(np.isfinite(mse), mse, np.inf)
    var = flat_y.var(0)
    return ForecastScores(variant=variant, names=names, r2_per_traj=per, r2_mean=per.mean(0),
                          r2_median=np.median(per, 0), r2_pooled=pooled, mse=mse, variance=var,
                          noise_std=noise_std, low_variance=var < noise_std**2, diverged=diverged,
                          ran_away=ran_away, ran_away_why=why)  # fmt: skip


def measured_against_truth(variant: str, measured: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """Pooled R² (eq 28) of the measured velocities and rates against the true ones, per DOF, each run's mean
    offset (a sensor's bias, which no model of the motion predicts) removed: what the samples carry of the truth.
    Its shortfall from 1 is the sensor's white noise, which a model fitted to the samples can average away, and
    the sampling's distortion (a rate averaged over a window, motion faster than the samples' Nyquist rate), which
    it cannot. (n_traj, T, n) arrays of STATE_NAMES."""
    out = {}
    for i, n in enumerate(STATE_NAMES[variant]):
        if n in NU_NAMES:
            unbiased = measured[..., i] - (measured[..., i] - truth[..., i]).mean(1, keepdims=True)
            out[n] = float(r2(truth[..., i].reshape(-1), unbiased.reshape(-1), axis=0))
    return out


def runaway_why(names: tuple[str, ...], y: np.ndarray, yhat: np.ndarray, noise_std: np.ndarray) -> tuple[str, ...]:
    """Per trajectory, why its forecast counts as run away (module docstring; "" where it does not): non-finite,
    the worst DOF (of all but the positions) beyond RUNAWAY_SPREADS of its spread, or the physical limits left.
    (n_traj, T, n_dof) truth and forecast, angles unwrapped; (n_dof,) sensor noise σ."""
    keep = [i for i, n in enumerate(names) if n not in ("x_n", "y_e", "z_d")]
    err = yhat[..., keep] - y[..., keep]
    spread = np.maximum.reduce([y[..., keep].std(1), np.broadcast_to(0.1 * y[..., keep].reshape(-1, len(keep)).std(0),
                                (y.shape[0], len(keep))), np.broadcast_to(noise_std[keep], (y.shape[0], len(keep)))])
    spread = np.maximum(spread, 1e-12)
    with np.errstate(invalid="ignore", over="ignore"):
        rms = np.sqrt(np.nanmean(err**2, axis=1))
        ratio = np.where(np.isfinite(rms / spread), rms / spread, -np.inf)  # a DOF never measured says nothing
        beyond = {n: (np.abs(yhat[..., names.index(n)]) > limit).any(-1) for n, limit in PHYSICAL_LIMITS.items()
                  if n in names}  # fmt: skip
    why = []
    for k in range(y.shape[0]):
        if not np.isfinite(yhat[k]).all():
            why.append("non-finite")
            continue
        parts = [f"{n} beyond {PHYSICAL_LIMITS[n]:.3g}" for n, hit in beyond.items() if hit[k]]
        worst = int(np.argmax(ratio[k]))
        if ratio[k, worst] > RUNAWAY_SPREADS:
            parts.insert(0, f"{names[keep[worst]]}: RMS error {rms[k, worst]:.3g} = {ratio[k, worst]:.1f}x its "
                            f"spread {spread[k, worst]:.3g}")  # fmt: skip
        why.append("; ".join(parts))
    return tuple(why)


@dataclass(frozen=True)
class EnvelopeCheck:
    """Test trajectories against the training envelope.

    Attributes:
        quantities: what is compared ("speed" m/s, |p| |q| |r| rad/s, |φ| |θ| rad, |thrust| in the vehicle's unit,
            |elevator| |rudder| rad).
        edge: (n_q,) the training samples' ENVELOPE_QUANTILE of each quantity.
        share: (n_traj, n_q) share of each test trajectory's samples beyond the edge.
        outside: (n_traj,) True where some share exceeds ENVELOPE_SHARE.
    """

    quantities: tuple[str, ...]
    edge: np.ndarray
    share: np.ndarray
    outside: np.ndarray

    def describe(self, k: int) -> str:
        """Which quantities put test trajectory k outside, e.g. "speed 64 % beyond 2.11"."""
        return ", ".join(f"{q} {100 * self.share[k, j]:.0f} % beyond {self.edge[j]:.3g}"
                         for j, q in enumerate(self.quantities) if self.share[k, j] > ENVELOPE_SHARE)  # fmt: skip


def envelope_quantities(tr: Trajectories) -> tuple[tuple[str, ...], np.ndarray]:
    """The envelope's quantities of every sample: names and (n_traj, T, n_q) values (EnvelopeCheck)."""
    x = tr.x
    if x.shape[-1] == 12:
        cols = [np.linalg.norm(x[..., 6:9], axis=-1), *(np.abs(x[..., i]) for i in (9, 10, 11, 3, 4))]
        names = ["speed", "|p|", "|q|", "|r|", "|phi|", "|theta|"]
    else:
        cols = [np.abs(x[..., i]) for i in (3, 4, 5, 0, 1)]
        names = ["|p|", "|q|", "|r|", "|phi|", "|theta|"]
    cols += [np.abs(tr.a[..., i]) for i in range(3)]
    names += ["|thrust|", "|elevator|", "|rudder|"]
    return tuple(names), np.stack(cols, -1)


def compare_envelope(train: Trajectories, test: Trajectories) -> EnvelopeCheck:
    """Each test trajectory's envelope against the training set's (EnvelopeCheck)."""
    names, q_train = envelope_quantities(train)
    _, q_test = envelope_quantities(test)
    edge = np.quantile(q_train.reshape(-1, len(names)), ENVELOPE_QUANTILE, axis=0)
    share = (q_test > edge).mean(1)
    return EnvelopeCheck(quantities=names, edge=edge, share=share, outside=(share > ENVELOPE_SHARE).any(-1))


def evaluate(model: Pinn, test: Trajectories,
             noise: dict[str, float] | None = None) -> tuple[ForecastScores, np.ndarray]:  # fmt: skip
    """Forecast every test trajectory with the model and score it; returns the scores and the (n, T, n) forecast."""
    model.eval()
    pred = forecast(model.step, test.x[:, 0], test.a, test.a_prev)
    return score(model.config.variant, test.x, pred, test.angle_index, noise), pred


@dataclass(frozen=True)
class SpreadCalibration:
    """Whether an ensemble's spread says where its forecast is wrong (auv-eval on an ensemble checkpoint).

    spread: each member forecasts on its own; at every (trajectory, time) the std over the members of ν, each
    component over its test-split std, averaged over the components. error: the ensemble forecast's |ν − truth|, in
    the same units. Attributes: rank_correlation (Spearman's, spread against error, over every finite sample;
    > 0: the spread grows where the error grows), bins (spread quintile edges' upper bound, mean spread, RMS error
    per quintile), inside and outside (mean spread, RMS error of the trajectories inside and outside the training
    envelope; None without such trajectories), members.
    """

    rank_correlation: float
    bins: list[tuple[float, float, float]]
    inside: tuple[float, float] | None
    outside: tuple[float, float] | None
    members: int

    def describe(self) -> str:
        lines = [f"ensemble spread against the forecast's error ({self.members} members, ν in units of its test std):",
                 f"  rank correlation (Spearman) {self.rank_correlation:.3f} over every sample",
                 "  spread quintile: mean spread -> RMS error  " + ", ".join(
                     f"{s:.3g} -> {e:.3g}" for _, s, e in self.bins)]  # fmt: skip
        for name, cell in (("inside", self.inside), ("outside", self.outside)):
            if cell is not None:
                lines.append(f"  trajectories {name} the training envelope: mean spread {cell[0]:.3g}, RMS error "
                             f"{cell[1]:.3g}")  # fmt: skip
        return "\n".join(lines)

    def as_dict(self) -> dict[str, Any]:
        return {"rank_correlation": self.rank_correlation, "members": self.members,
                "bins": [{"spread_max": a, "spread_mean": s, "rms_error": e} for a, s, e in self.bins],
                "inside": self.inside, "outside": self.outside}  # fmt: skip


def _ranks(v: np.ndarray) -> np.ndarray:
    order = np.argsort(v, kind="stable")
    ranks = np.empty(len(v))
    ranks[order] = np.arange(len(v))
    return ranks


def spread_calibration(members: list[Any], test: Trajectories, pred: np.ndarray,
                       outside: np.ndarray | None = None) -> SpreadCalibration:  # fmt: skip
    """SpreadCalibration of an ensemble (its member Pinns) whose forecast of `test` is pred (n, T, n_state);
    outside: (n,) True for the trajectories outside the training envelope (`compare_envelope`)."""
    n_nu = test.x.shape[-1] // 2
    runs = np.stack([forecast(m.eval().step, test.x[:, 0], test.a, test.a_prev)[..., -n_nu:] for m in members])
    scale = np.nanstd(test.x[..., -n_nu:].reshape(-1, n_nu), 0)
    scale = np.where(scale > 0, scale, 1.0)
    spread = (np.nanstd(runs, 0) / scale).mean(-1)  # (n, T)
    error = (np.abs(pred[..., -n_nu:] - test.x[..., -n_nu:]) / scale).mean(-1)
    spread[:, 0] = np.nan  # the start state: no forecast yet
    ok = np.isfinite(spread) & np.isfinite(error)
    s, e = spread[ok], error[ok]
    rho = float(np.corrcoef(_ranks(s), _ranks(e))[0, 1]) if s.size > 2 and np.ptp(s) > 0 else float("nan")
    edges = np.quantile(s, [0.2, 0.4, 0.6, 0.8, 1.0]) if s.size else np.zeros(0)
    bins, lo = [], -np.inf
    for hi in edges:
        sel = (s > lo) & (s <= hi)
        if sel.any():
            bins.append((float(hi), float(s[sel].mean()), float(np.sqrt(np.mean(e[sel] ** 2)))))
        lo = hi

    def cell(rows: np.ndarray) -> tuple[float, float] | None:
        m = ok & rows[:, None]
        return (float(spread[m].mean()), float(np.sqrt(np.mean(error[m] ** 2)))) if m.any() else None

    if outside is None:
        return SpreadCalibration(rho, bins, None, None, len(members))
    return SpreadCalibration(rho, bins, cell(~outside), cell(outside), len(members))
