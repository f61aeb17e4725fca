"""auv-eigen: a vehicle's eigenvalues at a cruise point (and along a dataset), and what they mean for RK4 at the
model's step.

Linearises the simulator's vector field (`tools.sim.dynamics.plant_rate`) of the vehicle file (`--vehicle`, by
default the dataset's vehicle) at a straight, level cruise by central differences, over the states that have
dynamics of their own — (φ, θ, u, v, w, p, q, r) with the fins and the propeller held at their trim (their own
servo and propeller lags are much faster than 1 s and are not part of what the PINN integrates) — and prints each
eigenvalue λ with |hλ| and RK4's amplification |R(hλ)| for h = dt / substeps. RK4 is stable where |R(z)| ≤ 1,
R(z) = 1 + z + z²/2 + z³/6 + z⁴/24 (on the real axis down to z ≈ −2.785, on the imaginary axis to |z| ≈ 2.83).
Last it prints the fewest RK4 sub-steps per dt that keep every mode inside that region (at the cruise point, and at
every recorded sample of the dataset if one is given).
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from typing import Any

import numpy as np

from export.trajectories import trajectories
from runtime.core.cli import OneLineParser, first_paragraph, float_arg, int_arg, run_main
from runtime.core.dataset import VELOCITY_PROFILES, Dataset, load_dataset
from runtime.core.vehicle import builtin, load_vehicle
from tools.sim.dynamics import N_PLANT, S_PROP, plant_rate, propeller_speed_for_thrust
from tools.sim.params import HydroParams

# Plant-state indices linearised: φ, θ, u, v, w, p, q, r.
LINEARISED = (3, 4, 6, 7, 8, 9, 10, 11)
LINEARISED_NAMES = ("phi", "theta", "u", "v", "w", "p", "q", "r")


@dataclass(frozen=True)
class Mode:
    """One eigenvalue of the linearised plant and its RK4 consequences at step h."""

    eigenvalue: complex
    h_s: float

    @property
    def abs_h_lambda(self) -> float:
        return abs(self.h_s * self.eigenvalue)

    @property
    def rk4_amplification(self) -> float:
        return float(abs(rk4_amplification(self.h_s * self.eigenvalue)))


def rk4_amplification(z: complex) -> complex:
    """R(z) of classical RK4 for y' = λy, z = hλ: one step multiplies y by R(z)."""
    return 1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24


MAX_SUBSTEPS = 64


def fewest_stable_substeps(lam: np.ndarray, dt_s: float) -> int | None:
    """The fewest RK4 sub-steps m of dt with |R(dt/m · λ)| <= 1 for every decaying mode (Re λ < 0) in lam (any
    shape), or None when even MAX_SUBSTEPS is not enough. A growing mode (Re λ >= 0, a state where the plant
    itself is unstable, e.g. at a turn's onset) grows in any integrator that is right: it sets no bound."""
    lam = np.asarray(lam)
    decaying = lam[lam.real < 0]
    for m in range(1, MAX_SUBSTEPS + 1):
        if decaying.size == 0 or np.abs(rk4_amplification(dt_s / m * decaying)).max() <= 1 + 1e-9:
            return m
    return None


SUBSTEP_TOLERANCE = 0.1  # `--substeps auto`: every decaying mode within this of e^(λ dt) over a step
MAX_AUTO_SUBSTEPS = 32


def plant_modes(ds: Dataset) -> tuple[np.ndarray, str]:
    """Eigenvalues (1/s, any shape) of the plant's modes, and where they came from.

    From the vehicle file's [hydrodynamics] (the simulator linearised by tools.eigen) at every recorded train
    sample of a simulation-profile dataset and at the cruise point (a field-profile one: the cruise point only);
    without [hydrodynamics], from a least-squares fit ν̇ ≈ A ν + B (sin φ, sin θ, a, 1) over the train split: the
    eigenvalues of A.
    """
    vehicle = ds.vehicle
    if vehicle.hydrodynamics:
        hp = HydroParams.from_vehicle(vehicle)
        thrust = 0.5 * hp.thrust_force_max_n(vehicle.actuators.thrust.max)
        lam_cruise, _ = analyse(thrust, ds.dt_s, (1,), hp)
        if ds.profile not in VELOCITY_PROFILES:
            return lam_cruise, f"vehicle file {vehicle.name} linearised at cruise ({thrust:.1f} N)"
        d = ds.split("train")
        s = np.zeros((d["t"].size, N_PLANT))
        s[:, 0:6], s[:, 6:12], s[:, 12:14] = d["eta"].reshape(-1, 6), d["nu"].reshape(-1, 6), d["fins"].reshape(-1, 2)
        if "thrust" in d:
            s[:, S_PROP] = propeller_speed_for_thrust(d["thrust"].reshape(-1), hp)
        else:
            s[:, S_PROP] = hp.propeller_speed_command(d["action"][..., 0].reshape(-1))
        lam = np.linalg.eigvals(jacobians(s, d["action"].reshape(-1, 3), hp))
        return np.concatenate([lam.reshape(-1), lam_cruise]), (
            f"vehicle file {vehicle.name} linearised at cruise and along {s.shape[0]} train samples")
    d = ds.split("train")
    if ds.profile in VELOCITY_PROFILES:
        nu, nu_dot, att = d["nu"], d["nu_dot"], d["eta"][..., 3:5]
    else:
        nu, nu_dot, att = d["rates"], d["rates_dot"], d["att"][..., 0:2]
    n = nu.shape[-1]
    x = np.concatenate([nu.reshape(-1, n), np.sin(att).reshape(-1, 2), d["action"].reshape(-1, 3),
                        np.ones((nu[..., 0].size, 1))], -1)  # fmt: skip
    coef, *_ = np.linalg.lstsq(x, nu_dot.reshape(-1, n), rcond=None)
    return np.linalg.eigvals(coef[:n].T), f"a linear fit of ν̇ on (ν, sin φ, sin θ, action) over {x.shape[0]} samples"


def choose_substeps(lam: np.ndarray, dt_s: float, tolerance: float = SUBSTEP_TOLERANCE) -> int | None:
    """The fewest RK4 sub-steps m of dt_s for which every decaying mode (Re λ < 0) of lam is inside RK4's stability
    region, |R(hλ)| <= 1, and decays over dt_s to within `tolerance` of the exact e^{λ dt}: |R(hλ)^m − e^{λ dt}| <=
    tolerance (h = dt_s / m); None past MAX_AUTO_SUBSTEPS. A growing mode sets no bound (it grows in any integrator
    that is right)."""
    lam = np.asarray(lam).reshape(-1)
    lam = lam[lam.real < 0]
    for m in range(1, MAX_AUTO_SUBSTEPS + 1):
        r = rk4_amplification(dt_s / m * lam)
        if lam.size == 0 or (np.abs(r).max() <= 1 + 1e-9 and np.abs(r**m - np.exp(lam * dt_s)).max() <= tolerance):
            return m
    return None


def auto_substeps(ds: Dataset) -> tuple[int, dict[str, Any]]:
    """`--substeps auto`: the sub-steps choose_substeps gives for the dataset's plant_modes, and the record kept
    in the checkpoint."""
    lam, source = plant_modes(ds)
    m = choose_substeps(lam, ds.dt_s)
    decaying = lam.reshape(-1)[lam.reshape(-1).real < 0]
    fastest = complex(decaying[np.argmax(np.abs(decaying))]) if decaying.size else 0j
    if m is None:
        raise ValueError(f"--substeps auto: the fastest decaying mode λ = {fastest:.3g} 1/s needs more than "
                               f"{MAX_AUTO_SUBSTEPS} RK4 sub-steps per {ds.dt_s:g} s; give --substeps N")  # fmt: skip
    record = {"substeps": m, "substeps_rule": f"auto: stable and |R^m - e^(λ dt)| <= {SUBSTEP_TOLERANCE}",
              "modes_from": source, "fastest_decaying_mode": [fastest.real, fastest.imag],
              "max_abs_h_lambda": abs(fastest) * ds.dt_s / m}  # fmt: skip
    return m, record


def cruise_state(thrust_n: float, hp: HydroParams) -> np.ndarray:
    """(15,) plant state in steady straight, level flight at the given thrust (fins neutral)."""
    d1, d2 = hp.linear_damping[0], hp.quadratic_damping[0]
    u = (-d1 + math.sqrt(d1 * d1 + 4 * d2 * thrust_n)) / (2 * d2)
    s = np.zeros(N_PLANT)
    s[6] = u
    s[S_PROP] = float(propeller_speed_for_thrust(np.array([thrust_n]), hp)[0])
    return s


def jacobian(s0: np.ndarray, cmd: np.ndarray, hp: HydroParams, eps: float = 1e-6) -> np.ndarray:
    """(8, 8) ∂ṡ/∂s over LINEARISED at s0 with the command held, by central differences."""
    idx = list(LINEARISED)
    n = len(idx)
    plus = np.repeat(s0[None], n, 0)
    minus = plus.copy()
    for j, i in enumerate(idx):
        plus[j, i] += eps
        minus[j, i] -= eps
    cmds = np.repeat(cmd[None], n, 0)
    d = (plant_rate(plus, cmds, hp) - plant_rate(minus, cmds, hp)) / (2 * eps)
    return d[:, idx].T


def analyse(thrust_n: float, dt_s: float, substeps: tuple[int, ...],
            hp: HydroParams) -> tuple[np.ndarray, dict[int, list[Mode]]]:  # fmt: skip
    s0 = cruise_state(thrust_n, hp)
    cmd = np.array([float(hp.command_for_thrust(np.array(thrust_n))), 0.0, 0.0])
    lam = np.linalg.eigvals(jacobian(s0, cmd, hp))
    lam = lam[np.argsort(-np.abs(lam))]
    return lam, {k: [Mode(complex(v), dt_s / k) for v in lam] for k in substeps}


def jacobians(s: np.ndarray, cmd: np.ndarray, hp: HydroParams, eps: float = 1e-6) -> np.ndarray:
    """(B, 8, 8) ∂ṡ/∂s over LINEARISED at each of the (B, 15) states with its (B, 3) command."""
    idx = list(LINEARISED)
    n, b = len(idx), s.shape[0]
    plus = np.repeat(s[:, None], n, 1)
    minus = plus.copy()
    for j, i in enumerate(idx):
        plus[:, j, i] += eps
        minus[:, j, i] -= eps
    cmds = np.repeat(cmd[:, None], n, 1).reshape(b * n, 3)
    d = (plant_rate(plus.reshape(b * n, -1), cmds, hp) - plant_rate(minus.reshape(b * n, -1), cmds, hp)) / (2 * eps)
    return np.swapaxes(d.reshape(b, n, -1)[:, :, idx], 1, 2)


def along_dataset(ds: Dataset, path: str, dt_s: float, substeps: tuple[int, ...], hp: HydroParams) -> np.ndarray:
    """Linearise at every recorded sample of a simulation dataset, print where RK4 at h would be unstable; returns
    the (n_samples, 8) eigenvalues."""
    n_traj, n_t = ds["t"].shape
    s = np.zeros((n_traj * n_t, N_PLANT))
    s[:, 0:6] = ds["eta"].reshape(-1, 6)
    s[:, 6:12] = ds["nu"].reshape(-1, 6)
    s[:, 12:14] = ds["fins"].reshape(-1, 2)
    if "thrust" in ds.arrays:
        s[:, S_PROP] = propeller_speed_for_thrust(ds["thrust"].reshape(-1), hp)
    else:  # no recorded thrust (a log): the propeller at the speed its command asks for
        s[:, S_PROP] = hp.propeller_speed_command(ds["action"][..., 0].reshape(-1))
    lam = np.linalg.eigvals(jacobians(s, ds["action"].reshape(-1, 3), hp))
    print(f"along {path}: {s.shape[0]} recorded samples linearised (fins and propeller as recorded)")
    worst = np.argmax(np.abs(lam).max(1))
    w = lam[worst][np.argmax(np.abs(lam[worst]))]
    traj, k = divmod(int(worst), n_t)
    print(f"largest |λ| = {abs(w):.2f} 1/s (λ = {w.real:+.2f}{w.imag:+.2f}i) at trajectory {traj}, "
          f"t = {k * ds.dt_s:g} s, u = {s[worst, 6]:.2f} m/s, r = {s[worst, 11]:+.3f} rad/s")
    for m in substeps:
        h = dt_s / m
        amp = np.abs(rk4_amplification(h * lam)).max(1)
        bad = amp > 1 + 1e-9
        trajs = sorted({int(i) // n_t for i in np.flatnonzero(bad)})
        print(f"substeps {m}: h = {h:g} s, max |hλ| = {np.abs(h * lam).max():.2f}, max |R(hλ)| = {amp.max():.3f}; "
              f"{int(bad.sum())} of {bad.size} samples outside RK4's stability region (trajectories {trajs})")
    return lam


def main(argv: list[str] | None = None) -> int:
    parser = OneLineParser(prog="auv-eigen", description=first_paragraph(__doc__),
                           epilog="Example: auv-eigen out/data/simulation.npz out/models/6dof.pt --substeps 1 2")
    parser.add_argument("data", nargs="?", help="also linearise at every sample of this simulation dataset (optional)")
    parser.add_argument("model", nargs="?", help="a trained checkpoint (auv-train's .pt, optional, after DATA): "
                                                 "linearise its learned vector field at the dataset's test samples "
                                                 "and report its modes at its own RK4 step")  # fmt: skip
    parser.add_argument("--vehicle", help="vehicle file or built-in name (default: the dataset's vehicle, or "
                                          "micro_auv without a dataset)")  # fmt: skip
    parser.add_argument("--thrust", type=float_arg(0.0, 1e4, lo_open=True),
                        help="cruise thrust, N (default: half the vehicle's largest, 15 N on the micro-AUV)")
    parser.add_argument("--dt", type=float_arg(0.0, 60.0, lo_open=True), default=1.0, help="model step, s")
    parser.add_argument("--substeps", type=int_arg(1, 64), nargs="+", default=[1, 2, 4], help="RK4 sub-steps to check")
    args = parser.parse_args(argv)
    return run_main(parser.prog, lambda: _run(args))


def model_modes(ckpt_path: str, ds: Dataset, dt_s: float, eps: float = 1e-4) -> None:
    """Linearise a trained PINN's vector field (ẋ of its rollout state) at the dataset's test samples by central
    differences over the states with dynamics of their own (roll and pitch, the velocities and rates), and print
    its largest |hλ| and the fewest RK4 sub-steps per dt that keep its decaying modes stable."""
    import torch

    from export.checkpoint import load_checkpoint

    model = load_checkpoint(ckpt_path).model
    c = model.config
    tr = trajectories(ds, "test", c.variant)
    x = torch.as_tensor(tr.x.reshape(-1, tr.x.shape[-1]), dtype=torch.float64)
    a = torch.as_tensor(tr.a.reshape(-1, 3), dtype=torch.float64)
    ap = torch.as_tensor(tr.a_prev.reshape(-1, 3), dtype=torch.float64)
    idx = [3, 4, *range(6, 12)] if c.variant == "6dof" else [0, 1, 3, 4, 5]
    model = model.double()
    cols = []
    with torch.no_grad():
        for i in idx:
            dx = torch.zeros_like(x)
            dx[:, i] = eps
            cols.append((model.rate(x + dx, a, ap) - model.rate(x - dx, a, ap))[:, idx] / (2 * eps))
    jac = torch.stack(cols, -1).numpy()  # (B, n, n): d ẋ_i / d x_j
    lam = np.linalg.eigvals(jac)
    h = dt_s / c.substeps
    worst = lam.reshape(-1)[np.argmax(np.abs(lam).reshape(-1))]
    print(f"model {ckpt_path}: {c.variant}, {c.substeps} RK4 sub-step(s) (h = {h:g} s), linearised at the "
          f"{x.shape[0]} test samples: largest |λ| = {abs(worst):.2f} 1/s (λ = {worst.real:+.2f}{worst.imag:+.2f}i), "
          f"max |hλ| = {np.abs(h * lam).max():.2f}")  # fmt: skip
    fewest = fewest_stable_substeps(lam, dt_s)
    verdict = "stable" if fewest is not None and fewest <= c.substeps else "UNSTABLE"
    print(f"fewest RK4 sub-steps per dt = {dt_s:g} s that keep the model's decaying modes stable: "
          f"{fewest if fewest is not None else f'more than {MAX_SUBSTEPS}'} -> its {c.substeps} sub-step(s) are "
          f"{verdict}")  # fmt: skip

    auto = choose_substeps(lam, dt_s)
    print(f"the auto rule (auv-train --substeps auto) on the model's own modes: "
          f"{auto if auto is not None else 'more than the largest allowed'}; the checkpoint has {c.substeps}")


def _run(args: argparse.Namespace) -> int:
    if args.data and args.data.endswith(".pt") and not args.model:
        raise ValueError(f"{args.data}: a checkpoint; give the dataset to linearise at first: auv-eigen DATA MODEL")
    ds = load_dataset(args.data) if args.data else None
    if ds is not None and ds.profile not in VELOCITY_PROFILES:
        raise ValueError(f"{args.data}: profile {ds.profile!r}: linearising along the data needs u, v, w "
                         f"({' or '.join(VELOCITY_PROFILES)})")  # fmt: skip
    vehicle = load_vehicle(args.vehicle) if args.vehicle else (ds.vehicle if ds else builtin("micro_auv"))
    hp = HydroParams.from_vehicle(vehicle)
    thrust_max_n = hp.thrust_force_max_n(vehicle.actuators.thrust_max)
    thrust = 0.5 * thrust_max_n if args.thrust is None else args.thrust
    if thrust > thrust_max_n:
        raise ValueError(f"--thrust {thrust:g}: more than the vehicle's largest thrust, {thrust_max_n:.1f} N")
    s0 = cruise_state(thrust, hp)
    lam, modes = analyse(thrust, args.dt, tuple(args.substeps), hp)
    print(f"vehicle {vehicle.name}: cruise thrust {thrust:.1f} N, u = {s0[6]:.3f} m/s, fins neutral; "
          f"states {', '.join(LINEARISED_NAMES)}")  # fmt: skip
    header = "| λ (1/s) | " + " | ".join(f"|hλ|, |R(hλ)| at h={args.dt / k:g} s" for k in args.substeps) + " |"
    print(header)
    print("|" + "---|" * (1 + len(args.substeps)))
    for i, v in enumerate(lam):
        cells = []
        for k in args.substeps:
            m = modes[k][i]
            flag = " UNSTABLE" if m.rk4_amplification > 1 + 1e-9 else ""
            cells.append(f"{m.abs_h_lambda:.2f}, {m.rk4_amplification:.3f}{flag}")
        print(f"| {v.real:+.3f}{v.imag:+.3f}i | " + " | ".join(cells) + " |")
    for k in args.substeps:
        worst = max(modes[k], key=lambda m: m.rk4_amplification)
        verdict = "stable" if worst.rk4_amplification <= 1 + 1e-9 else "UNSTABLE"
        print(f"substeps {k}: h = {args.dt / k:g} s, max |hλ| = {max(m.abs_h_lambda for m in modes[k]):.2f}, "
              f"max |R(hλ)| = {worst.rk4_amplification:.3f} -> RK4 of the exact vector field is {verdict}")  # fmt: skip
    fewest = fewest_stable_substeps(lam, args.dt)
    if ds is not None:
        lam_ds = along_dataset(ds, args.data, args.dt, tuple(args.substeps), hp)
        fewest_ds = fewest_stable_substeps(lam_ds, args.dt)
        fewest = None if fewest is None or fewest_ds is None else max(fewest, fewest_ds)
    where = "at the cruise point and every recorded sample" if ds is not None else "at the cruise point"
    print(f"fewest RK4 sub-steps per dt = {args.dt:g} s that keep every mode stable {where}: "
          + (str(fewest) if fewest is not None else f"more than {MAX_SUBSTEPS}"))
    if ds is not None:

        m, note = auto_substeps(ds)
        lam_f = complex(*note["fastest_decaying_mode"])
        print(f"auv-train --substeps auto on {args.data}: {m} (stable, and every decaying mode within "
              f"{SUBSTEP_TOLERANCE} of e^(λ dt) over a step; fastest decaying λ = {lam_f.real:.3g}{lam_f.imag:+.3g}i "
              f"1/s from {note['modes_from']})")  # fmt: skip
    if args.model:
        assert ds is not None
        model_modes(args.model, ds, args.dt)
    return 0


if __name__ == "__main__":
    sys.exit(main())
