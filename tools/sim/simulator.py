"""The 6-DOF vehicle simulator: the plant vector field of `tools.sim.dynamics` integrated with RK4.

Vectorised over a batch of vehicles with numpy. The actuator command is held over each call to `advance`
(zero-order hold); the plant is stepped at `dt_plant_s` (default 20 Hz) inside. With `free_surface` the water
ends at z = 0 (`tools.sim.dynamics.submerged_fraction`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from runtime.core.actuators import ActuatorLimits
from runtime.core.integrators import rk4_step
from runtime.core.kinematics import pitch_out_of_bounds, wrap_angles
from runtime.core.vehicle import Vehicle
from tools.sim import dynamics
from tools.sim.dynamics import N_PLANT, S_ETA, S_FINS, S_NU, S_PROP
from tools.sim.params import HydroParams


class SimulationError(ValueError):
    """A state or command handed to the simulator is malformed (wrong shape, not finite)."""


@dataclass(frozen=True)
class PlantOutputs:
    """What the plant knows at one instant, each (B, ·) in SI units.

    Attributes:
        nu_dot: (B, 6) true ν̇ of eq (25).
        tau_ext: (B, 6) external force and moment of eq (8)-(9).
        tau_control: (B, 6) propeller and fin part of τ in eq (25).
        thrust_n: (B,) thrust actually produced by the propeller.
        submerged: (B,) share of the hull under water, 1 below z = D/2 (and everywhere without the free surface).
    """

    nu_dot: np.ndarray
    tau_ext: np.ndarray
    tau_control: np.ndarray
    thrust_n: np.ndarray
    submerged: np.ndarray


class Simulator:
    """Batched RK4 simulator of one vehicle (`Simulator.for_vehicle`; the defaults are the built-in micro-AUV).

    Args:
        hydro: hydrodynamic and actuator parameters.
        limits: actuator ranges (commands are clamped to them).
        dt_plant_s: internal RK4 step, default 0.05 s (20 Hz).
        free_surface: model the surface at z = 0: above it the hull loses buoyancy and the fins lift. Off by
            default, where the plant is eq (25) as printed, water everywhere: callers that start the vehicle at
            the origin (z = 0, half out of the water with the surface on) keep their deep-water dynamics.
    """

    def __init__(
        self,
        hydro: HydroParams,
        limits: ActuatorLimits,
        dt_plant_s: float = 0.05,
        free_surface: bool = False,
    ) -> None:
        if not (math.isfinite(dt_plant_s) and 0 < dt_plant_s <= 0.5):
            raise SimulationError(f"dt_plant_s={dt_plant_s!r}: must be in (0, 0.5] s")
        self.hydro = hydro
        self.limits = limits
        self.dt_plant_s = float(dt_plant_s)
        self.free_surface = bool(free_surface)

    @classmethod
    def for_vehicle(cls, vehicle: Vehicle, dt_plant_s: float = 0.05, free_surface: bool = False) -> Simulator:
        """The simulator of a vehicle file (its [hydrodynamics] and [actuators])."""
        return cls(HydroParams.from_vehicle(vehicle), vehicle.actuators, dt_plant_s, free_surface)

    def initial_state(self, batch: int, u_m_s: float = 0.0, thrust_n: float = 0.0) -> np.ndarray:
        """(B, 15) plant state at the origin, level, heading north, moving ahead at u with the propeller running
        as the thrust command `thrust_n` (in the vehicle's thrust unit: N, or rpm) holds it."""
        s = np.zeros((batch, N_PLANT))
        s[:, S_NU.start] = u_m_s
        s[:, S_PROP] = self.hydro.propeller_speed_command(np.full(batch, float(thrust_n)))
        return s

    def rate(self, s: np.ndarray, cmd: np.ndarray) -> np.ndarray:
        """(B, 15) plant state derivative for the (B, 3) command (clamped to the actuator ranges)."""
        return dynamics.plant_rate(s, self.limits.clamp_physical(cmd), self.hydro, self.free_surface)

    def step(self, s: np.ndarray, cmd: np.ndarray, h: float | None = None) -> np.ndarray:
        """One RK4 step of h seconds (default dt_plant_s). Angles are not wrapped here."""
        clamped = self.limits.clamp_physical(cmd)
        return rk4_step(
            lambda x, a: dynamics.plant_rate(x, a, self.hydro, self.free_surface),
            s,
            clamped,
            self.dt_plant_s if h is None else h,
        )

    def advance(self, s: np.ndarray, cmd: np.ndarray, duration_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Hold cmd for duration_s (a whole number of plant steps) and integrate.

        Args:
            s: (B, 15) plant state.
            cmd: (B, 3) actuator command (thrust N, elevator rad, rudder rad).
            duration_s: hold time; must be a multiple of dt_plant_s.
        Returns:
            (B, 15) new state with φ wrapped to [-π, π) and ψ to [0, 2π) (§2.1), and (B,) valid flags: False
            where |θ| came within 5° of ±π/2 (eq 6's singularity) or the state stopped being finite.
        """
        s = self._check(s, cmd)
        n_steps = round(duration_s / self.dt_plant_s)
        if n_steps < 1 or abs(n_steps * self.dt_plant_s - duration_s) > 1e-9:
            raise SimulationError(
                f"duration_s={duration_s!r}: must be a positive multiple of dt_plant_s={self.dt_plant_s}"
            )
        valid = np.ones(s.shape[0], dtype=bool)
        for _ in range(n_steps):
            s = self.step(s, cmd)
            valid &= ~pitch_out_of_bounds(s[:, S_ETA]) & np.isfinite(s).all(axis=1)
        s = s.copy()
        s[:, S_ETA] = wrap_angles(s[:, S_ETA])
        return s, valid

    def outputs(self, s: np.ndarray) -> PlantOutputs:
        """ν̇, τ of eq (8)-(9) and the produced thrust at the (B, 15) state (they depend on the applied fins only)."""
        eta, nu = s[:, S_ETA], s[:, S_NU]
        f = dynamics.submerged_fraction(eta[:, 2], self.hydro) if self.free_surface else np.ones(s.shape[0])
        tau = dynamics.control_forces(nu, s[:, S_FINS], s[:, S_PROP], self.hydro, f)
        nudot = dynamics.nu_dot(eta, nu, tau, self.hydro, f)
        return PlantOutputs(
            nu_dot=nudot,
            tau_ext=dynamics.external_tau(eta, nu, nudot, tau, self.hydro, f),
            tau_control=tau,
            thrust_n=dynamics.propeller(s[:, S_PROP], self.hydro)[0],
            submerged=f,
        )

    @staticmethod
    def _check(s: np.ndarray, cmd: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=float)
        if s.ndim != 2 or s.shape[1] != N_PLANT:
            raise SimulationError(f"plant state shape {s.shape}: expected (B, {N_PLANT})")
        if np.shape(cmd) != (s.shape[0], 3):
            raise SimulationError(f"command shape {np.shape(cmd)}: expected ({s.shape[0]}, 3)")
        if not np.isfinite(cmd).all():
            raise SimulationError(f"command is not finite: {np.asarray(cmd)[~np.isfinite(cmd).all(axis=1)][0]}")
        if not np.isfinite(s).all():
            raise SimulationError("plant state is not finite")
        return s
