"""The oracle-MPPI baseline: `auv-runtime`'s MPPI with the simulator itself as its model instead of the PINN.

    python -m tools.oracle_runtime --port /tmp/auv-board --vehicle micro_auv --variant attitude --mission zigzag

The same daemon (`runtime.daemon.build` and `fly`: the same loop, link, mission, statistics and verdict; its
controller made through build's seam, `oracle_mppi`), the same MPPI (K, λ, noise, seed, cost weights, limits),
but each step's K sampled sequences are scored by a batched rollout
of the board's own plant (`tools.sim.Simulator.for_vehicle`, at the board's plant step, through the board's fin
slew drive and the plant's actuator lags) and eq (24)'s cost (`runtime.core.cost.rollout_cost`, as the ONNX graph
computes it). So it is the best this MPPI can do with a perfect model of the vehicle, from the state the runtime
has: the telemetry. Takes auv-runtime's options (the model positional is not used) and --plant-rate, --horizon.

What the telemetry does not carry is filled in as the vehicle holds it in steady flight: on the field profile
(attitude variant: no velocity, no position) the surge speed is the steady speed at the held thrust and v = w = 0;
the fins and the propeller start at the command held before the step (a_prev) on both profiles.

Offset-free control runs as in auv-runtime, the disturbance added to the plant's ν̇ (a constant acceleration over
each plant step) and the observer's one-step prediction made by the same plant, so that the comparison with
pinn-mppi stays fair. The observer's bound and sensor noise come from the model's metadata: give the model
(positional) for `--disturbance observer`.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from runtime import daemon
from runtime.config import ControllerKind
from runtime.core.actuators import ActuatorLimits
from runtime.core.cli import OneLineParser, fail, float_arg, int_arg
from runtime.core.cost import CostWeights, angle_mask, rollout_cost
from runtime.core.kinematics import pitch_out_of_bounds
from runtime.mppi import Mppi
from runtime.onnx_model import ModelMetadata, read_metadata
from tools.sim.dynamics import N_PLANT, S_ETA, S_FINS, S_NU, S_PROP
from tools.sim.simulator import Simulator

STEADY_SPEED_S = 120.0  # seconds of flight at a held thrust from rest to find the steady surge speed


class OracleScore:
    """The ScoreFn of `runtime.mppi` (x0 (n,), actions (K, H, 3), reference (H, n), a_prev (3,), weights) -> (K,)
    costs, with the simulator as the model.

    Args:
        simulator: the board's plant (its dt_plant_s is the board's plant step).
        variant: "attitude" (state [φ, θ, ψ, p, q, r]) or "6dof" ([η, ν]).
        dt_s: the control period, s (a whole number of plant steps): each action is held this long.
        limits: the board's actuators; their fin slew is the board's protective drive limit.
    """

    def __init__(self, simulator: Simulator, variant: str, dt_s: float, limits: ActuatorLimits) -> None:
        if variant not in ("attitude", "6dof"):
            raise ValueError(f"variant={variant!r}: expected 'attitude' or '6dof'")
        n = round(dt_s / simulator.dt_plant_s)
        if n < 1 or abs(n * simulator.dt_plant_s - dt_s) > 1e-9:
            raise ValueError(f"dt_s={dt_s!r}: must be a whole number of plant steps ({simulator.dt_plant_s:g} s)")
        self.sim, self.variant, self.substeps = simulator, variant, n
        self.fin_step = np.asarray(limits.fin_slew_rad_s, dtype=float) * simulator.dt_plant_s  # (2,) rad per step
        self._speed: dict[float, float] = {}

    def steady_speed(self, thrust: float) -> float:
        """Surge speed u (m/s) the vehicle settles at with `thrust` held, fins neutral (cached per thrust)."""
        key = round(float(thrust), 6)
        if key not in self._speed:
            s = self.sim.initial_state(1, thrust_n=key)
            s, _ = self.sim.advance(s, np.array([[key, 0.0, 0.0]]), STEADY_SPEED_S)
            self._speed[key] = float(s[0, S_NU.start])
        return self._speed[key]

    def plant_state(self, x0: np.ndarray, a_prev: np.ndarray, batch: int) -> np.ndarray:
        """(batch, 15) plant states from the runtime's state x0 (n,) and the command held a_prev (3,)."""
        s = np.zeros((batch, N_PLANT))
        if self.variant == "attitude":
            s[:, 3:6], s[:, 9:12] = x0[0:3], x0[3:6]
            s[:, S_NU.start] = self.steady_speed(float(a_prev[0]))
        else:
            s[:, 0:12] = x0
        s[:, S_FINS] = a_prev[1:3]
        s[:, S_PROP] = self.sim.hydro.propeller_speed_command(np.array([a_prev[0]]))[0]
        return s

    def rollout(self, x0: np.ndarray, actions: np.ndarray, a_prev: np.ndarray,
                disturbance: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
        """(K, H, n) runtime states S_1 … S_H (NaN where the plant left its valid region); a disturbance (n_nu,) is
        added to the plant's ν̇ (on u … r, or p, q, r for the attitude variant) as a constant acceleration over each
        plant step."""
        k, h = actions.shape[:2]
        kick = None
        if disturbance is not None:
            kick = np.zeros(6)
            kick[6 - len(disturbance):] = np.asarray(disturbance, dtype=float) * self.sim.dt_plant_s
        s = self.plant_state(np.asarray(x0, dtype=float), np.asarray(a_prev, dtype=float), k)
        out = np.broadcast_to(np.asarray(a_prev, dtype=float), (k, 3)).copy()  # the board's drive output
        valid = np.ones(k, dtype=bool)
        states = np.empty((k, h, len(x0)))
        for i in range(h):
            target = actions[:, i]
            for _ in range(self.substeps):
                # as the board: the plant holds the drive's output over a step, then the drive moves on
                s = self.sim.step(s, out)
                if kick is not None:
                    s[:, S_NU] += kick
                out[:, 0] = target[:, 0]
                out[:, 1:] += np.clip(target[:, 1:] - out[:, 1:], -self.fin_step, self.fin_step)
            valid &= ~pitch_out_of_bounds(s[:, S_ETA]) & np.isfinite(s).all(axis=1)
            states[:, i] = np.concatenate([s[:, 3:6], s[:, 9:12]], 1) if self.variant == "attitude" else s[:, 0:12]
        states[~valid] = np.nan
        return states

    def __call__(self, x0: np.ndarray, actions: np.ndarray, reference: np.ndarray, a_prev: np.ndarray,
                 weights: CostWeights, disturbance: np.ndarray | None = None,
                 a_ref: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
        u = np.asarray(actions, dtype=float)
        ap = np.asarray(a_prev, dtype=float)
        states = self.rollout(np.asarray(x0, dtype=float), u, ap, disturbance)
        q_s, q_a, q_v = weights.arrays(np.float64)
        cost = rollout_cost(states, u, np.asarray(reference, dtype=float), ap, q_s, q_a, q_v,
                            angle_mask(states.shape[2]), None if a_ref is None else np.asarray(a_ref, dtype=float))
        return np.where(np.isfinite(cost), cost, np.inf)

    def predict(self, x0: np.ndarray, action: np.ndarray, a_prev: np.ndarray,
                disturbance: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
        """The (n,) state one control step after x0 with `action` held (the observer's prediction)."""
        a = np.asarray(action, dtype=float).reshape(1, 1, 3)
        return self.rollout(np.asarray(x0, dtype=float), a, np.asarray(a_prev, dtype=float), disturbance)[0, 0]


def build_parser() -> OneLineParser:
    parser = daemon.build_parser()
    parser.prog = "oracle-runtime"
    parser.description = __doc__.split("\n\n")[0]
    parser.add_argument("--plant-rate", type=float_arg(2.0, 1000.0), default=20.0,
                        help="plant steps per board second, as the board's --plant-rate")  # fmt: skip
    parser.add_argument("--horizon", type=int_arg(1, 100), default=10, help="MPPI horizon H, control steps")
    return parser


def oracle_mppi(args: argparse.Namespace) -> daemon.ControllerMaker:
    """auv-runtime's controller seam: MPPI scoring with the simulator (the vehicle's true dynamics), with the
    observer's bound and sensor noise of the model pinn-mppi flies ([model] path) where one is given."""

    def make(f: daemon.Flying) -> daemon.Controller:
        limits, c = f.vehicle.actuators, f.cfg.controller
        sim = Simulator.for_vehicle(f.vehicle, dt_plant_s=1.0 / args.plant_rate)
        score = OracleScore(sim, f.variant, f.dt_s, limits)
        score.steady_speed(f.thrust)  # before the link opens, not in the first control step
        fields: dict[str, object] = {}
        model_path = f.cfg.model.path
        if model_path:  # the model pinn-mppi flies: the observer's bound and sensor noise, as auv-runtime's
            _, props = read_metadata(model_path)
            meta = ModelMetadata.decode(props, model_path)
            if meta.variant != f.variant:
                raise ValueError(f"{model_path}: a {meta.variant} model, the oracle flies {f.variant}")
            fields = meta.fields
        elif c.disturbance == "observer":
            raise ValueError("--disturbance observer: give the model (its metadata gives the observer's bound and "
                             "sensor noise), or --disturbance off")  # fmt: skip
        observer, trim = daemon.offset_free_parts(c, fields, f.dt_s, score.predict)
        return Mppi(score, args.horizon, c.weights(f.variant, limits), f.dt_s, limits, config=c.mppi_config(limits),
                    observer=observer, trim=trim)  # fmt: skip

    return make


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        cfg = daemon.settings_of(args)  # auv-runtime's own merge of its options
        if cfg.controller.kind is ControllerKind.PID:
            raise ValueError("--controller pid: the oracle is MPPI; run auv-runtime for the PID")
        stop = daemon.stop_on_signals()
        setup = daemon.build(cfg, oracle_mppi(args))
        step_log = daemon.step_log_of(cfg, setup.variant)
    except (ValueError, RuntimeError, OSError) as exc:
        return fail(parser.prog, exc)
    return daemon.fly(setup, step_log, None, None, stop)


if __name__ == "__main__":
    sys.exit(main())

