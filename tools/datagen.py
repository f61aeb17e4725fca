"""Generate the paper's training data: PID-tracked trajectories of the 6-DOF simulator (§3.1.2, §4.2).

Profiles:
    simulation  24 trajectories x 200 s (sine, ramp and spiral references), seeded split: 10 train and 10 test
                as §3.1.2, plus 4 validation trajectories for model selection; full state, true ν̇, actions and
                the true τ of eq (8)-(9).
    field       10 runs x 120 s as the micro-AUV measures them (§4.2): attitude, gyro rates with noise and
                bias, depth; no linear velocity; angular acceleration from the measured rates. Training runs
                track sinusoids at thrusts stratified over 10-18 N, test runs a ladder, a polyline and a
                high-frequency sine.
    dvl         the simulation profile's trajectories as a DVL-equipped vehicle measures them: the field
                profile's INS, gyro and depth gauge plus a DVL (firmware_bridge.sensors.Dvl, the board's own:
                5 Hz, 1 cm/s), its velocities through the anti-alias line fit, position dead-reckoned; ν̇ from
                the fits' slopes; the true state kept as eta_true, nu_true.

Control at 1 Hz held between updates (zero-order hold), plant at 20 Hz, samples at 1 Hz.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from firmware_bridge.sensors import Dvl, DvlConfig
from runtime.core.cli import (
    OneLineParser,
    Progress,
    atomic_output,
    check_output_file,
    first_paragraph,
    float_arg,
    int_arg,
    run_main,
)
from runtime.core.dataset import Dataset, DatasetError, make_dataset, save_dataset
from runtime.core.kinematics import pitch_out_of_bounds, wrap_angles, wrap_pi
from runtime.core.vehicle import Vehicle, load_vehicle, tuned_fin_max_rad, tuned_on
from runtime.pid import AttitudePid, PidGains, PidMode
from tools.import_log import line_fit  # the import's anti-alias filter: one implementation for flights and data
from tools.sim.dynamics import S_ETA, S_FINS, S_NU, S_PROP, propeller_speed_for_thrust, steady_surge
from tools.sim.params import HydroParams
from tools.sim.references import FIELD_THRUST_N, Family, field_reference, simulation_reference
from tools.sim.simulator import Simulator

log = logging.getLogger(__name__)

def _drawn_for() -> tuple[float, float]:
    """(largest thrust, N; smallest fin range, rad) of the vehicle the references' figures were drawn for
    (`runtime.core.vehicle.tuned_on`, the paper's), from its vehicle file."""
    vehicle = tuned_on()
    return HydroParams.from_vehicle(vehicle).thrust_force_max_n(vehicle.actuators.thrust_max), tuned_fin_max_rad()

FIELD_TEST_FAMILIES = (Family.LADDER, Family.POLYLINE, Family.FAST_SINE)


@dataclass(frozen=True)
class GeneratorConfig:
    """Everything that determines a dataset; stored in its header.

    Noise figures apply to the field and dvl profiles (σ of white noise per 20 Hz sample; bias σ per run); the dvl_*
    figures to the dvl profile's DVL (`firmware_bridge.sensors.DvlConfig`).
    The depth envelope (min_depth_m, max_depth_m) bounds the references: depth references are clipped to it and
    the field runs' pitch programmes planned to stay in it (`tools.sim.references.plan_pitch_in_envelope`). 1 m
    keeps seven hull diameters of water over the vehicle; the depth PID can overshoot a reference clipped there by
    most of that (0.95 m in the worst of 40 simulation-profile seeds), so the simulator models the surface
    (free_surface) and a run that still reaches it cannot fly out.
    """

    profile: str = "simulation"
    n_trajectories: int = 20
    duration_s: float = 200.0
    n_train: int = 10
    n_val: int = 0
    seed: int = 0
    dt_s: float = 1.0
    dt_plant_s: float = 0.05
    depth0_m: float = 6.0
    min_depth_m: float = 1.0
    max_depth_m: float = 30.0
    free_surface: bool = True
    gyro_noise_rad_s: float = 0.005
    gyro_bias_rad_s: float = 0.002
    attitude_noise_rad: float = math.radians(0.2)
    heading_noise_rad: float = math.radians(0.5)
    depth_noise_m: float = 0.02
    derivative_window_s: float = 1.0
    max_turn_rate_rad_s: float = math.radians(12.0)
    dvl_rate_hz: float = DvlConfig.rate_hz
    dvl_noise_m_s: float = DvlConfig.noise_m_s
    dvl_bias_m_s: float = DvlConfig.bias_m_s
    dvl_dropouts_per_min: float = DvlConfig.dropouts_per_min
    dvl_dropout_mean_s: float = DvlConfig.dropout_mean_s
    dvl_surface_blank_m: float = DvlConfig.surface_blank_m

    def __post_init__(self) -> None:
        if self.profile not in PROFILES:
            raise ValueError(f"profile={self.profile!r}: expected one of {', '.join(PROFILES)}")
        if self.n_trajectories < 2:
            raise ValueError(f"n_trajectories={self.n_trajectories}: need at least 2 (train and test)")
        if not 1 <= self.n_train < self.n_trajectories:
            raise ValueError(f"n_train={self.n_train}: must be in 1..{self.n_trajectories - 1}")
        if not 0 <= self.n_val < self.n_trajectories - self.n_train:
            raise ValueError(f"n_val={self.n_val}: must be in 0..{self.n_trajectories - self.n_train - 1} "
                             f"(at least one test trajectory)")  # fmt: skip
        if not (math.isfinite(self.duration_s) and self.duration_s >= 2 * self.dt_s):
            raise ValueError(f"duration_s={self.duration_s!r}: must be at least two samples ({2 * self.dt_s} s)")
        ratio = self.dt_s / self.dt_plant_s
        if self.dt_plant_s <= 0 or abs(ratio - round(ratio)) > 1e-9:
            raise ValueError(f"dt_s={self.dt_s} must be a whole multiple of dt_plant_s={self.dt_plant_s}")
        self.dvl()  # the DVL figures in their ranges
        every = 1.0 / (self.dvl_rate_hz * self.dt_plant_s)
        if self.profile == "dvl" and abs(every - round(every)) > 1e-9:
            raise ValueError(f"dvl_rate_hz={self.dvl_rate_hz:g}: the plant rate {1 / self.dt_plant_s:g} Hz must be "
                             "a whole multiple of it")  # fmt: skip
        if not (math.isfinite(self.max_depth_m) and 0 <= self.min_depth_m < self.depth0_m < self.max_depth_m):
            raise ValueError(f"depth0_m={self.depth0_m!r}, min_depth_m={self.min_depth_m!r}, max_depth_m="
                             f"{self.max_depth_m!r}: need 0 <= min_depth_m < depth0_m < max_depth_m")  # fmt: skip
        for name in ("gyro_noise_rad_s", "gyro_bias_rad_s", "attitude_noise_rad", "heading_noise_rad",
                     "depth_noise_m", "derivative_window_s", "max_turn_rate_rad_s"):  # fmt: skip
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}={value!r}: must be finite and >= 0")

    def dvl(self) -> DvlConfig:
        """The DVL of the dvl profile (its seed: the dataset's, set where it is drawn)."""
        return DvlConfig(rate_hz=self.dvl_rate_hz, noise_m_s=self.dvl_noise_m_s, bias_m_s=self.dvl_bias_m_s,
                         dropouts_per_min=self.dvl_dropouts_per_min, dropout_mean_s=self.dvl_dropout_mean_s,
                         surface_blank_m=self.dvl_surface_blank_m)  # fmt: skip

    @classmethod
    def default(cls, profile: str) -> GeneratorConfig:
        if profile == "field":
            return cls(profile="field", n_trajectories=10, duration_s=120.0, n_train=7, n_val=0)
        return cls(profile=profile, n_trajectories=24, n_train=10, n_val=4)  # simulation, dvl


def _families(cfg: GeneratorConfig) -> list[Family]:
    if cfg.profile != "field":
        cycle = (Family.SINE, Family.RAMP, Family.SPIRAL)
        return [cycle[i % 3] for i in range(cfg.n_trajectories)]
    # field: training runs, then the test runs, then validation runs (sines too), so that adding validation
    # runs leaves the others' reference draws as they were
    n_test = cfg.n_trajectories - cfg.n_train - cfg.n_val
    return [Family.SINE] * cfg.n_train + [FIELD_TEST_FAMILIES[i % 3] for i in range(n_test)] + [Family.SINE] * cfg.n_val


def _split(cfg: GeneratorConfig, rng: np.random.Generator) -> dict[str, list[int]]:
    n_fit = cfg.n_train + cfg.n_val
    if cfg.profile != "field":
        perm = rng.permutation(cfg.n_trajectories)
        parts = perm[: cfg.n_train], perm[cfg.n_train : n_fit], perm[n_fit:]
        return {name: sorted(int(i) for i in part) for name, part in zip(("train", "val", "test"), parts, strict=True)}
    # §4.2: training (and validation) runs track sinusoids; the test runs deliberately differ.
    n_test_end = cfg.n_trajectories - cfg.n_val
    return {"train": list(range(cfg.n_train)), "val": list(range(n_test_end, cfg.n_trajectories)),
            "test": list(range(cfg.n_train, n_test_end))}  # fmt: skip


def generate(cfg: GeneratorConfig, vehicle: Vehicle,
             progress: Callable[[int, int], None] | None = None) -> Dataset:  # fmt: skip
    """Run the PID-tracked trajectories of cfg on the vehicle in one batch and return the validated dataset;
    `progress(k, n)` is called after each of the n samples.

    The references scale with the vehicle: thrusts are drawn as shares of its largest thrust (the built-in
    vehicle's 8-22 N and 10-18 N of its 30 N), the turn-rate cap by its fin range over the tuned-on vehicle's, and the
    thrust command is in the vehicle's unit (N, or the rpm that gives the drawn thrust). The PID's gains (fin
    radians per radian of error) carry over unscaled, the vehicle's fin range clamps them: on the REMUS 100 file
    (±13.6°) that tracks pitch to 4.1° RMS on the field runs with the fins at a stop 0.2 % of the time, against
    10.3° RMS with the gains scaled down by the fin ranges' ratio (never at a stop).
    """
    limits = vehicle.actuators
    hydro = HydroParams.from_vehicle(vehicle)
    drawn_thrust_n, drawn_fin_rad = _drawn_for()
    thrust_scale = hydro.thrust_force_max_n(limits.thrust_max) / drawn_thrust_n
    fin_scale = float(limits.fin_max_rad.min()) / drawn_fin_rad
    seq = np.random.SeedSequence(cfg.seed)
    split_rng, ref_seed, noise_seed = (np.random.default_rng(s) for s in seq.spawn(3))
    families = _families(cfg)
    split = _split(cfg, split_rng)
    n_samples = int(round(cfg.duration_s / cfg.dt_s))
    t = np.arange(n_samples) * cfg.dt_s
    b = cfg.n_trajectories
    ref_rngs = [np.random.default_rng(s) for s in ref_seed.bit_generator.seed_seq.spawn(b)]  # type: ignore[attr-defined]
    envelope = (cfg.min_depth_m, cfg.max_depth_m)
    gains = PidGains()
    if cfg.profile != "field":
        refs = np.stack(
            [
                simulation_reference(f, r, t, cfg.depth0_m, cfg.max_turn_rate_rad_s * fin_scale, envelope,
                                     thrust_scale)  # fmt: skip
                for f, r in zip(families, ref_rngs, strict=True)
            ],
            1,
        )
        pid = AttitudePid(limits, PidMode.DEPTH, gains)
    else:
        # Like a towing-tank campaign planned over the speed envelope: the i-th of the n training runs draws its
        # thrust from the i-th n-th of the range (stratified), validation and test runs from all of it. Drawn at
        # random, 7 runs left the lowest test speed outside the training speeds (a 10.1 N ladder run against
        # 10.9 N and up in training).
        lo, hi = (thrust_scale * v for v in FIELD_THRUST_N)
        n = cfg.n_train
        ranges = [(lo + (hi - lo) * i / n, lo + (hi - lo) * (i + 1) / n) for i in range(n)]
        ranges += [(lo, hi)] * (b - cfg.n_train)
        refs = np.stack(
            [
                field_reference(f, r, t, hydro, rg, cfg.depth0_m, envelope)
                for f, r, rg in zip(families, ref_rngs, ranges, strict=True)
            ],
            1,
        )
        pid = AttitudePid(limits, PidMode.PITCH, gains)
    thrust0 = refs[0, :, 2].copy()  # N
    refs[..., 2] = hydro.command_for_thrust(refs[..., 2])  # the vehicle's command unit from here on

    sim = Simulator(hydro, limits, cfg.dt_plant_s, free_surface=cfg.free_surface)
    # Start at the steady surge of the first thrust set-point, at the start depth and the first heading.
    s = sim.initial_state(b)
    s[:, S_NU.start] = steady_surge(thrust0, hydro)
    s[:, S_PROP] = propeller_speed_for_thrust(thrust0, hydro)
    s[:, 2] = cfg.depth0_m
    s[:, 5] = refs[0, :, 0] % (2 * math.pi)
    state = pid.reset(b, refs[0, :, 2])

    sub = int(round(cfg.dt_s / cfg.dt_plant_s))
    half_window = int(round(cfg.derivative_window_s / (2 * cfg.dt_plant_s)))
    # The sensors' logger starts half a window before the first sample, as a run cut from a longer log has
    # readings on both sides of it: the vehicle leaves the initial state under the held first command, and the
    # first sample's window is centred like every other (one-sided, its line's extrapolation to t = 0 put the
    # REMUS 100's first roll-rate samples on its test runs 0.025-0.032 rad/s off a true 0).
    lead = half_window if cfg.profile != "simulation" else 0
    plant_nu = np.zeros((lead + n_samples * sub + half_window + 1, b, 6))  # at the plant rate, for the sensors
    plant_eta = np.zeros_like(plant_nu) if cfg.profile == "dvl" else None  # the DVL's depth and INS attitude
    out: dict[str, list[np.ndarray]] = {k: [] for k in ("eta", "nu", "nu_dot", "fins", "thrust", "tau", "action",
                                                        "action_prev")}  # fmt: skip
    valid = np.ones(b, dtype=bool)

    def advance(s: np.ndarray, cmd: np.ndarray, row: int, steps: int) -> np.ndarray:
        """steps plant steps under cmd from state s, recorded for the sensors from plant row `row`."""
        for j in range(steps):
            plant_nu[row + j] = s[:, S_NU]
            if plant_eta is not None:
                plant_eta[row + j] = s[:, S_ETA]
            s = sim.step(s, cmd)
        s = s.copy()
        s[:, S_ETA] = wrap_angles(s[:, S_ETA])
        return s

    cmd = state.last_cmd
    s = advance(s, cmd, 0, lead)
    for k in range(n_samples):
        o = sim.outputs(s)
        out["eta"].append(s[:, S_ETA].copy())
        out["nu"].append(s[:, S_NU].copy())
        out["nu_dot"].append(o.nu_dot)
        out["fins"].append(s[:, S_FINS].copy())
        out["thrust"].append(o.thrust_n)
        out["tau"].append(o.tau_ext)
        out["action_prev"].append(state.last_cmd)
        cmd, state = pid.command(state, s[:, S_ETA], s[:, S_NU], refs[k])
        out["action"].append(cmd)
        s = advance(s, cmd, lead + k * sub, sub if k < n_samples - 1 else half_window + 1)
        valid &= np.isfinite(s).all(axis=1) & ~pitch_out_of_bounds(s[:, S_ETA])
        if progress is not None:
            progress(k + 1, n_samples)
    if not valid.all():
        raise DatasetError(f"trajectories {np.flatnonzero(~valid).tolist()} left the valid envelope (|θ| ≥ 85° or NaN)")
    arr = {k: np.stack(v, 1) for k, v in out.items()}
    action = arr["action"]
    common = {
        "t": np.broadcast_to(t, (b, n_samples)).copy(),
        "action": action,
        "action_prev": arr["action_prev"],
        "action_pwm": limits.to_pwm_us(action),
        "fins": arr["fins"],
        "tau": arr["tau"],
        "reference": np.swapaxes(refs, 0, 1).copy(),
    }
    plant_rates = plant_nu[..., 3:6]
    if cfg.profile == "simulation":
        arrays = {**common, "eta": arr["eta"], "nu": arr["nu"], "nu_dot": arr["nu_dot"], "thrust": arr["thrust"]}
    elif cfg.profile == "field":
        arrays = {**common, **_field_measurements(cfg, arr["eta"], plant_rates, sub, lead, half_window, noise_seed)}
    else:
        ins = _field_measurements(cfg, arr["eta"], plant_rates, sub, lead, half_window, noise_seed)
        dvl = _dvl_measurements(cfg, ins, plant_eta, plant_nu, sub, lead, int(cfg.seed), noise_seed)
        arrays = {**common, **dvl, "eta_true": _from_first_sample(arr["eta"]), "nu_true": arr["nu"],
                  "thrust": arr["thrust"]}  # fmt: skip
    meta = {
        "dt_s": cfg.dt_s,
        "dt_plant_s": cfg.dt_plant_s,
        "split": split,
        "families": [f.value for f in families],
        "seed": cfg.seed,
        "generator": dataclasses.asdict(cfg),
        "pid": dataclasses.asdict(pid.gains),
        "vehicle": vehicle.as_dict(),
    }
    return make_dataset(cfg.profile, arrays, meta)


def _from_first_sample(eta: np.ndarray) -> np.ndarray:
    """(b, n, 6) η with north and east from the first sample's (the lead before it moved the vehicle): the
    simulation profile's origin."""
    out = eta.copy()
    out[..., :2] -= eta[:, :1, :2]
    return out


def _field_measurements(cfg: GeneratorConfig, eta: np.ndarray, plant_rates: np.ndarray, sub: int, lead: int,
                        half_window: int, rng: np.random.Generator) -> dict[str, np.ndarray]:  # fmt: skip
    """Sensors of the micro-AUV: INS attitude, gyro (white noise + per-run bias), depth gauge.

    The 20 Hz gyro is decimated to the 1 Hz samples as a logger should, through an anti-alias filter: each rate
    sample is the value at t_k of a line fitted over the centred derivative window (±0.5 s by default, 21
    readings: the window's mean), which divides the white noise's σ by √21; picking single readings would alias it
    in whole. The angular acceleration is that line's slope. plant_rates' first `lead` rows (half a window) come
    before the first sample, so every window is centred.
    """
    b, n = eta.shape[0], eta.shape[1]
    bias = rng.normal(0.0, cfg.gyro_bias_rad_s, size=(1, b, 3))
    gyro = plant_rates + bias + rng.normal(0.0, cfg.gyro_noise_rad_s, size=plant_rates.shape)
    idx = lead + np.arange(n) * sub
    rates = np.zeros((b, n, 3))
    rates_dot = np.zeros((b, n, 3))
    for k, i in enumerate(idx):
        lo, hi = max(0, i - half_window), i + half_window + 1
        window = gyro[lo:hi]
        offset = (np.arange(lo, hi) - i) * cfg.dt_plant_s
        tau = offset - offset.mean()
        rates_dot[:, k] = np.tensordot(tau, window, axes=(0, 0)) / float(tau @ tau)
        rates[:, k] = window.mean(0) - rates_dot[:, k] * offset.mean()  # the fitted line at t_k
    att_sigma = np.array([cfg.attitude_noise_rad, cfg.attitude_noise_rad, cfg.heading_noise_rad])
    att = eta[..., 3:6] + rng.normal(0.0, 1.0, size=(b, n, 3)) * att_sigma
    att[..., 0] = wrap_pi(att[..., 0])
    att[..., 2] = att[..., 2] % (2 * math.pi)
    depth = eta[..., 2] + rng.normal(0.0, cfg.depth_noise_m, size=(b, n))
    rates_true = np.swapaxes(plant_rates[idx], 0, 1)
    return {"att": att, "rates": rates, "rates_true": rates_true, "rates_dot": rates_dot, "depth": depth}


def _dvl_measurements(cfg: GeneratorConfig, ins: dict[str, np.ndarray], plant_eta: np.ndarray, plant_nu: np.ndarray,
                      sub: int, lead: int, seed: int, rng: np.random.Generator) -> dict[str, np.ndarray]:  # fmt: skip
    """The dvl profile's η, ν, ν̇ from the field profile's INS, gyro and depth (`ins`) and the board's DVL.

    The DVL (`firmware_bridge.sensors.Dvl`, seeded with the dataset's seed as the board is with --seed) reads the
    plant's body velocities every 1 / dvl_rate_hz, rotated for dead reckoning with an INS attitude of its own
    draw; each sample's u, v, w is the line fit of the valid readings over t_k ± dt/2 (`tools.import_log.line_fit`,
    auv-import's filter: 5 readings at 5 Hz and dt 1 s) and u̇, v̇, ẇ its slope; where a dropout leaves fewer than
    3 readings in the window the 3 nearest are fitted (auv-import cuts there instead: a dataset generated here is
    rectangular). North and east: the dead reckoning at t_k.
    """
    b, n = ins["att"].shape[:2]
    every = int(round(1.0 / (cfg.dvl_rate_hz * cfg.dt_plant_s)))
    half_window = int(round(cfg.derivative_window_s / (2 * cfg.dt_plant_s)))
    # the rows the plant loop filled, the readings on the samples' times (the first `lead` rows precede t = 0)
    idx = np.arange(lead % every, lead + (n - 1) * sub + half_window + 1, every)
    t_read = (idx - lead) * cfg.dt_plant_s
    att_sigma = np.array([cfg.attitude_noise_rad, cfg.attitude_noise_rad, cfg.heading_noise_rad])
    dvl = Dvl(dataclasses.replace(cfg.dvl(), seed=seed), n=b)
    # north and east from where the vehicle is at the first sample (as the truth's, `generate`): the first reading,
    # before it, starts there
    dvl.position = plant_eta[idx[0], :, :2] - plant_eta[lead, :, :2]
    v = np.zeros((idx.size, b, 3))
    valid = np.zeros((idx.size, b), dtype=bool)
    pos = np.zeros((idx.size, b, 2))
    for j, i in enumerate(idx):
        att = plant_eta[i, :, 3:6] + rng.normal(0.0, 1.0, size=(b, 3)) * att_sigma
        v[j], valid[j], pos[j] = dvl.read(float(t_read[j]), plant_nu[i, :, :3], plant_eta[i, :, 2], att)
    t_k = np.arange(n) * cfg.dt_s
    vel, vel_dot = np.zeros((b, n, 3)), np.zeros((b, n, 3))
    for traj in range(b):
        ok = valid[:, traj]
        if ok.sum() < 3:
            raise DatasetError(f"trajectory {traj}: the DVL gave {int(ok.sum())} readings in {cfg.duration_s:g} s")
        vel[traj], vel_dot[traj] = line_fit(t_read[ok], v[ok, traj], t_k, cfg.dt_s / 2)
    at_k = np.searchsorted(t_read, t_k - 1e-9)
    eta = np.concatenate([np.swapaxes(pos[at_k], 0, 1), ins["depth"][..., None], ins["att"]], -1)
    nu = np.concatenate([vel, ins["rates"]], -1)
    nu_dot = np.concatenate([vel_dot, ins["rates_dot"]], -1)
    return {"eta": eta, "nu": nu, "nu_dot": nu_dot}


PROFILES = ("simulation", "field", "dvl")
MAX_TRAJECTORIES = 1000
MAX_DURATION_S = 3600.0
MAX_SAMPLES = 2_000_000  # trajectories x samples: about 1.5 GB of arrays in memory at the plant rate


def main(argv: list[str] | None = None) -> int:
    parser = OneLineParser(prog="auv-datagen", description=first_paragraph(__doc__),
                           epilog="Example: auv-datagen --profile field --out out/data/field.npz")  # fmt: skip
    parser.add_argument("--profile", choices=PROFILES, default="simulation",
                        help="what the data looks like: full state (simulation), the micro-AUV's sensors (field), "
                             "or those and a DVL (dvl)")  # fmt: skip
    parser.add_argument("--out", required=True, help="output dataset file (.npz)")
    parser.add_argument("--trajectories", type=int_arg(2, MAX_TRAJECTORIES),
                        help="number of trajectories (default: the profile's, 24 simulation / 10 field)")
    parser.add_argument("--duration", type=float_arg(2.0, MAX_DURATION_S),
                        help="seconds per trajectory (default: the profile's, 200 simulation / 120 field)")
    parser.add_argument("--train", type=int_arg(1, MAX_TRAJECTORIES - 1),
                        help="trajectories in the train split (default: the profile's, 10 simulation / 7 field)")
    parser.add_argument("--val", type=int_arg(0, MAX_TRAJECTORIES - 2),
                        help="validation trajectories (default: the profile's, 4 simulation / 0 field; 0 = none)")
    parser.add_argument("--vehicle", default="micro_auv",
                        help="vehicle file (.toml, with [hydrodynamics]) or a built-in name (micro_auv, remus100)")
    parser.add_argument("--seed", type=int_arg(0, 2**32 - 1), default=0, help="seed of references, split and noise")
    dvl = DvlConfig()
    parser.add_argument("--dvl-noise", type=float_arg(0.0, 1.0), default=dvl.noise_m_s,
                        help="dvl: σ of each DVL velocity axis per reading, m/s")  # fmt: skip
    parser.add_argument("--dvl-bias", type=float_arg(0.0, 1.0), default=dvl.bias_m_s,
                        help="dvl: σ of a constant DVL bias per trajectory and axis, m/s")  # fmt: skip
    parser.add_argument("--dvl-dropouts", type=float_arg(0.0, 60.0), default=dvl.dropouts_per_min,
                        help="dvl: mean DVL dropouts a minute (mean length 3 s)")  # fmt: skip
    parser.add_argument("--no-progress", action="store_true", help="no progress bar or lines")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    return run_main(parser.prog, lambda: _run(args))


def _run(args: argparse.Namespace) -> int:
    out = check_output_file(args.out, inputs=(args.vehicle,))  # a vehicle file given as --out
    vehicle = load_vehicle(args.vehicle)
    HydroParams.from_vehicle(vehicle)  # the simulator needs its coefficients: refuse a file without, before work
    base = GeneratorConfig.default(args.profile)
    given = {"n_trajectories": args.trajectories, "duration_s": args.duration, "n_train": args.train,
             "n_val": args.val, "dvl_noise_m_s": args.dvl_noise, "dvl_bias_m_s": args.dvl_bias,
             "dvl_dropouts_per_min": args.dvl_dropouts}  # fmt: skip
    try:
        cfg = dataclasses.replace(base, seed=args.seed, **{k: v for k, v in given.items() if v is not None})
    except ValueError as exc:  # GeneratorConfig names its fields: name the options instead
        text = str(exc)
        for field, option in (("n_train", "--train"), ("n_val", "--val"), ("n_trajectories", "--trajectories"),
                              ("duration_s", "--duration")):  # fmt: skip
            text = text.replace(f"{field}=", f"{option} ")
        raise ValueError(f"{text} (with --trajectories {given['n_trajectories'] or base.n_trajectories})") from None
    n_samples = cfg.n_trajectories * round(cfg.duration_s / cfg.dt_s) * round(cfg.dt_s / cfg.dt_plant_s)
    if n_samples > MAX_SAMPLES:
        raise ValueError(f"--trajectories {cfg.n_trajectories} x --duration {cfg.duration_s:g}: "
                         f"{n_samples} plant steps, more than the {MAX_SAMPLES} this tool holds in memory")  # fmt: skip
    bar = Progress(f"auv-datagen ({cfg.profile})", round(cfg.duration_s / cfg.dt_s), "samples",
                   enabled=not args.no_progress)  # fmt: skip
    ds = generate(cfg, vehicle, progress=lambda k, n: bar.update(k))
    bar.close()
    with atomic_output(out) as tmp:
        save_dataset(ds, tmp)
    print(f"wrote {out}: vehicle {vehicle.name}, profile {ds.profile}, {ds.n_trajectories} trajectories x "
          f"{ds['t'].shape[1]} samples, "
          f"sha256 {ds.content_sha256[:16]}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
