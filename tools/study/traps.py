"""auv-traps: the two traps measured with the simulator's exact vector field (no learning involved).

Forecasts every test trajectory open loop with the plant's own eq (25), integrated by RK4 at the dataset's
dt = 1 s (with 1 or more sub-steps), the propeller at the speed of the held thrust command, and the fins at
    held        the command held over the interval (what a model fed only the held command can know),
    previous    the previous interval's command (where slew-limited fins mostly still are at t_k),
    mean(k,k+1) the mean of the recorded fin positions at t_k and t_k+1 (an estimate of the interval mean:
                known only in hindsight, the upper bound of what fin information can give).
The R² of these forecasts shows (1) whether RK4 at h = 1 s is stable on this plant (trap 1; see also auv-eigen)
and (2) how much the fin lag behind the held command costs a perfect vector field (trap 2).
"""

from __future__ import annotations

import logging
import sys

import numpy as np

from export.evaluation import forecast, noise_levels, score
from export.training import TrainingDataError, trajectories
from runtime.core.cli import OneLineParser, fail, first_paragraph, int_arg
from runtime.core.dataset import VELOCITY_PROFILES, DatasetError, load_dataset
from runtime.core.integrators import rk4_step
from runtime.core.kinematics import eta_rate
from tools.sim.dynamics import control_forces, nu_dot
from tools.sim.params import HydroParams

log = logging.getLogger(__name__)


def exact_rate(x: np.ndarray, a: np.ndarray, hp: HydroParams) -> np.ndarray:
    """(B, 12) [η, ν] and (B, 3) [thrust command, elevator, rudder] with the fins there -> (B, 12) ẋ of eq (1), (3),
    (25), the propeller at the speed its command asks for."""
    eta, nu = x[:, 0:6], x[:, 6:12]
    tau = control_forces(nu, a[:, 1:3], hp.propeller_speed_command(a[:, 0]), hp)
    return np.concatenate([eta_rate(eta, nu), nu_dot(eta, nu, tau, hp)], -1)


def exact_forecast(x0: np.ndarray, fins_by_step: np.ndarray, thrust: np.ndarray, dt_s: float,
                   substeps: int, hp: HydroParams) -> np.ndarray:  # fmt: skip
    """Open-loop forecast with the exact vector field of the vehicle hp: (B, T, 2) fins and (B, T) thrust commands
    per interval -> (B, T, 12)."""
    import torch

    a = np.concatenate([thrust[..., None], fins_by_step], -1)
    h = dt_s / substeps

    def step(x: torch.Tensor, ak: torch.Tensor, _prev: torch.Tensor) -> torch.Tensor:
        y = x.double().numpy()
        for _ in range(substeps):
            y = rk4_step(lambda xx, aa: exact_rate(xx, aa, hp), y, ak.double().numpy(), h)
        return torch.as_tensor(y)

    return forecast(step, x0, a, a)


def _diverged(flags: np.ndarray, pred: np.ndarray) -> str:
    out = [f"{i}: {np.nanmax(np.abs(pred[i, :, 6][np.abs(pred[i, :, 6]) < 10])):.2f} m/s"
           for i in np.flatnonzero(flags)]  # fmt: skip
    return f"{len(out)}" + (f" ({'; '.join(out)})" if out else "")


def main(argv: list[str] | None = None) -> int:
    parser = OneLineParser(prog="auv-traps", description=first_paragraph(__doc__))
    parser.add_argument("data", help="dataset with u, v, w (.npz; simulation or dvl profile)")
    parser.add_argument("--substeps", type=int_arg(1, 64), nargs="+", default=[1, 4], help="RK4 sub-steps per dt")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    np.seterr(over="ignore", invalid="ignore")  # a diverging forecast overflows on purpose; it is reported
    try:
        ds = load_dataset(args.data)
        if ds.profile not in VELOCITY_PROFILES:  # the exact vector field needs u, v, w
            raise DatasetError(f"{args.data}: profile {ds.profile!r}, expected one of {', '.join(VELOCITY_PROFILES)}")
        test = trajectories(ds, "test", "6dof")
        hp = HydroParams.from_vehicle(ds.vehicle)
    except (DatasetError, TrainingDataError, ValueError, OSError) as exc:
        return fail("auv-traps", exc)
    fins = ds.split("test")["fins"]
    fins_mean = np.concatenate([0.5 * (fins[:, :-1] + fins[:, 1:]), fins[:, -1:]], 1)
    cases = {"held": test.a[..., 1:3], "previous": test.a_prev[..., 1:3], "mean(k,k+1)": fins_mean}
    noise = noise_levels(ds.header)
    print("Exact vector field (the simulator's eq 25), RK4 at dt = 1 s, test split, open loop over whole trajectories")
    print("| fins over each interval | substeps | R² pooled u v w p q r | R² q pooled | R² median (6-DOF mean) "
          "| diverged (test index: max u before) |")
    print("|---|---|---|---|---|---|")
    for label, f in cases.items():
        for k in args.substeps:
            pred = exact_forecast(test.x[:, 0], f, test.a[..., 0], ds.dt_s, k, hp)
            s = score("6dof", test.x, pred, test.angle_index, noise)
            summ = s.summary()
            pooled = " ".join(f"{v:.3f}" for v in s.r2_pooled[6:12])
            print(f"| {label} | {k} | {pooled} (mean {summ['pooled_mean_nu']:.3f}) | {s.r2_pooled[10]:.3f} | "
                  f"{summ['median_traj_mean_nu']:.3f} | {_diverged(s.diverged, pred)} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
