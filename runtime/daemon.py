"""auv-runtime: the on-vehicle daemon — telemetry in, MPPI on the exported PINN rollout, actuator commands out.

    auv-runtime MODEL.rollout.onnx --port /dev/ttyUSB0 --mission zigzag --duration 120

A thin loop (DESIGN.md): `link.read_state()` → `controller.command(state, t)` → `link.send_actuators()`. Control
runs on board time, once per model step dt (1 s): at each tick the newest telemetry record becomes the state, the
mission gives the reference over the horizon, MPPI (`runtime.mppi`) scores K sampled action sequences in one
onnxruntime call, and the first action goes to the board. Each step's compute time is measured in wall time
against the control period in wall time (dt over the board's speed, measured from the telemetry's board time).
The thrust is held at `--thrust` (the missions track heading and pitch or depth, as the paper's field tests do).
Telemetry that is not finite is never fed to the controller: that tick is skipped and the board's command
failsafe takes over if it persists. On exit (end of the mission, SIGINT or SIGTERM) the daemon sends the neutral
command and prints one JSON line of statistics, then a verdict line: a run with failsafe entries, commands the
board did not get or never applied, failed steps, too many overruns, or lost control (the attitude outside its
envelope, or a heading or depth error beyond its bound for too long: [status] lost_*) is invalid and exits 1. Every
`--status-every` board seconds a one-line status goes to stderr; `--log` is flushed at every step. The model's
metadata gives the variant and dt (`--variant`, `--dt` only check them).
Needs numpy, onnxruntime, pymavlink and pyserial only.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import functools
import json
import logging
import math
import os
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from firmware_bridge.endpoint import load_signing_key
from firmware_bridge.link import LinkConfig, RuntimeLink
from firmware_bridge.messages import NEUTRAL_COMMAND, ActuatorCommand, BoardState, TelemetryRecord, vehicle_uid
from firmware_bridge.port import PortError, open_serial
from firmware_bridge.tlog import TlogWriter, rotated_path
from runtime.config import (
    ControllerKind,
    RuntimeConfig,
    add_options,
    default_thrust,
    load_config,
    overrides_of,
    to_toml,
)
from runtime.core.cli import (
    OneLineParser,
    check_output_file,
    fail,
    first_paragraph,
    open_output,
)
from runtime.core.kinematics import wrap_pi
from runtime.core.state import NU_NAMES
from runtime.core.vehicle import Vehicle, load_vehicle
from runtime.disturbance import DisturbanceObserver, ObserverConfig, TrimEstimate
from runtime.gcs import GcsCommand, GroundStation, Targets
from runtime.missions import BUILTIN, SYSID, BuiltinPlan, MissionError, MissionPlan, Setpoints, resolve_mission
from runtime.mppi import Mppi
from runtime.onnx_model import Expectation, OnnxModel, SessionConfig, open_model
from runtime.pid import PidController

log = logging.getLogger(__name__)

DEG = math.pi / 180
TIME_EPS_S = 1e-6  # board times are sums of float steps: compare them with this slack


MISSIONS = (*BUILTIN, SYSID, "gcs")  # and a schedule file (.csv, .toml)
DAEMON_EXIT_RUN_FAILED = 1  # the run was invalid or failed; 2: bad input


class GcsMission:
    """The `gcs` mission: the ground station's latest targets (heading, pitch, depth, thrust), each held at the
    start attitude and depth (and the thrust given) until the ground station sets it."""

    def __init__(self, psi0: float, depth0: float, thrust: float, thrust_max: float) -> None:
        self.psi, self.theta, self.z, self.thrust_cmd, self.thrust_max = psi0, 0.0, depth0, thrust, thrust_max

    def update(self, targets: Targets) -> None:
        if targets.heading_rad is not None:
            self.psi = targets.heading_rad
        if targets.pitch_rad is not None:
            self.theta = targets.pitch_rad
        if targets.depth_m is not None:
            self.z = targets.depth_m
        if targets.thrust_norm is not None:
            self.thrust_cmd = targets.thrust_norm * self.thrust_max

    def heading(self, t: np.ndarray) -> np.ndarray:
        return np.full_like(t, self.psi, dtype=float)

    def heading_rate(self, t: np.ndarray) -> np.ndarray:
        return np.zeros_like(t, dtype=float)

    def pitch(self, t: np.ndarray) -> np.ndarray:
        return np.full_like(t, self.theta, dtype=float)

    def depth(self, t: np.ndarray) -> np.ndarray:
        return np.full_like(t, self.z, dtype=float)

    def thrust(self, t: np.ndarray) -> np.ndarray:
        return np.full_like(t, self.thrust_cmd, dtype=float)


@dataclass(frozen=True)
class GcsPlan:
    """The `gcs` mission as a plan: `start` binds it to the start attitude and depth."""

    thrust: float
    thrust_max: float
    name: str = "gcs"

    def start(self, psi0: float, depth0: float) -> GcsMission:
        return GcsMission(psi0, depth0, self.thrust, self.thrust_max)


Plan = BuiltinPlan | MissionPlan | GcsPlan


def state_of(record: TelemetryRecord, variant: str) -> np.ndarray:
    """The rollout state of `variant` from one telemetry record ([η, ν] or [φ, θ, ψ, p, q, r])."""
    att = [record.roll_rad, record.pitch_rad, record.yaw_rad]
    rates = [record.roll_rate_rad_s, record.pitch_rate_rad_s, record.yaw_rate_rad_s]
    if variant == "attitude":
        return np.array(att + rates, dtype=float)
    if not record.has_velocity:
        raise MissionError("a 6dof model needs position and u, v, w (the board's simulation or dvl profile); "
                           "this board sends the field profile: use an attitude model")  # fmt: skip
    pos = [record.north_m, record.east_m, record.down_m]
    vel = [record.u_m_s, record.v_m_s, record.w_m_s]
    return np.array(pos + att + vel + rates, dtype=float)


def reference_of(mission: Setpoints, variant: str, t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(H, n) desired states at mission times t (H,); components the weights ignore, and pitch or depth where the
    mission leaves them untracked (NaN), are set to the current ones."""
    ref = np.repeat(x[None], len(t), 0)
    if variant == "attitude":
        ref[:, 0] = 0.0
        ref[:, 1], ref[:, 2] = mission.pitch(t), mission.heading(t)
        ref[:, 3:5] = 0.0
        ref[:, 5] = mission.heading_rate(t)
    else:
        ref[:, 2], ref[:, 3] = mission.depth(t), 0.0
        ref[:, 4], ref[:, 5] = 0.0, mission.heading(t)
        ref[:, 9:11] = 0.0
        ref[:, 11] = mission.heading_rate(t)
    return np.where(np.isnan(ref), x[None], ref)


@dataclass(frozen=True)
class ControlLimits:
    """When the loop says control was lost ([status] lost_*): the attitude envelope (rad), and the heading (rad)
    and depth (m) errors that may not last beyond after_s (board s)."""

    attitude_rad: float = math.radians(60.0)
    heading_rad: float = math.radians(45.0)
    depth_m: float = 2.0
    after_s: float = 30.0

    @classmethod
    def of(cls, status: Any) -> ControlLimits:
        return cls(math.radians(status.lost_attitude_deg), math.radians(status.lost_heading_deg), status.lost_depth_m,
                   status.lost_after_s)  # fmt: skip


@dataclass
class LoopStats:
    steps: int = 0
    failed_steps: int = 0
    skipped_ticks: int = 0
    overruns: int = 0  # MPPI steps that took longer than the control period in wall time
    board_speed: float = math.nan  # board time per wall time, as measured over the mission
    bad_telemetry: int = 0
    commands_unsent: int = 0
    failsafe_entries: int = 0  # times the board's heartbeat went from another state into FAILSAFE or EMERGENCY
    board_active: bool = False  # the board reported ACTIVE (applying commands) at least once
    compute_ms: list[float] = field(default_factory=list)
    heading_err: list[float] = field(default_factory=list)
    second_err: list[float] = field(default_factory=list)
    control_lost: str = ""  # why control was lost (the first time), "" while it was not
    _beyond_since: dict[str, float] = field(default_factory=dict)

    def track(self, t: float, x: np.ndarray, variant: str, heading_err: float, second_err: float,
              limits: ControlLimits) -> None:  # fmt: skip
        """Watch the control at mission time t: roll or pitch outside the safe envelope, or a heading (or depth,
        6dof) error beyond its bound for `limits.after_s`, is control lost (recorded once, with the time)."""
        if self.control_lost:
            return
        roll, pitch = (x[0], x[1]) if variant == "attitude" else (x[3], x[4])
        worst = max(abs(float(roll)), abs(float(pitch)))
        if worst > limits.attitude_rad:
            self.control_lost = (f"control lost at t = {t:.0f} s: |{'roll' if abs(roll) >= abs(pitch) else 'pitch'}| "
                                 f"{math.degrees(worst):.0f}° beyond {math.degrees(limits.attitude_rad):.0f}°")
            return
        channels = [("heading", abs(heading_err), limits.heading_rad, "°", math.degrees(1.0))]
        if variant == "6dof" and not math.isnan(second_err):
            channels.append(("depth", abs(second_err), limits.depth_m, " m", 1.0))
        for name, err, bound, unit, k in channels:
            if err <= bound:
                self._beyond_since.pop(name, None)
                continue
            since = self._beyond_since.setdefault(name, t)
            if t - since >= limits.after_s:
                self.control_lost = (f"control lost: {name} error beyond {bound * k:g}{unit} for {t - since:.0f} s "
                                     f"from t = {since:.0f} s")  # fmt: skip
                return

    def as_dict(self) -> dict[str, Any]:
        ms = np.array(self.compute_ms or [np.nan])
        he, se = np.array(self.heading_err or [np.nan]), np.array(self.second_err or [np.nan])
        return {"steps": self.steps, "failed_steps": self.failed_steps, "skipped_ticks": self.skipped_ticks,
                "overruns": self.overruns, "board_speed": self.board_speed, "bad_telemetry": self.bad_telemetry,
                "failsafe_entries": self.failsafe_entries, "board_active": self.board_active,
                "compute_ms_median": float(np.median(ms)),
                "compute_ms_p99": float(np.percentile(ms, 99)), "compute_ms_max": float(ms.max()),
                "control_lost": self.control_lost or None,
                "rms_heading_err_deg": float(np.sqrt(np.mean(he**2)) / DEG),
                "rms_second_err": float(np.sqrt(np.mean(se**2)))}  # fmt: skip

    def status_line(self, t_s: float, board_state: str) -> str:
        """One line of progress: mission time, errors, step time, overruns, the board's state."""
        recent = self.compute_ms[-10:]
        step = f"step {float(np.median(recent)):.0f} ms (median of the last {len(recent)})" if recent else "no step yet"
        return (f"t {t_s:6.1f} s: {self.steps} steps, {self.failed_steps} failed, {self.skipped_ticks} skipped, "
                f"{self.bad_telemetry} bad telemetry, {step}, {self.overruns} overruns, {self.failsafe_entries} "
                f"failsafe entries, board {board_state}"
                + (f"; {self.control_lost.replace('control lost', 'CONTROL LOST', 1)}" if self.control_lost else ""))

    def verdict(self, max_overrun_fraction: float) -> list[str]:
        """What makes the run invalid (empty when it is valid): failsafe entries, commands the board did not get
        or never applied, failed steps, overruns above the given fraction of the steps."""
        why = []
        if self.failsafe_entries:
            why.append(f"the board entered failsafe {self.failsafe_entries} time(s)")
        if self.steps and not self.board_active:
            why.append("the board never reported applying a command (ACTIVE)")
        if self.commands_unsent:
            why.append(f"{self.commands_unsent} command(s) could not be sent")
        if self.failed_steps:
            why.append(f"{self.failed_steps} MPPI step(s) found no feasible sample")
        if self.overruns > max_overrun_fraction * max(self.steps, 1):
            why.append(f"{self.overruns} overruns in {self.steps} steps (more than {100 * max_overrun_fraction:g} %)")
        if self.control_lost:
            why.append(self.control_lost)
        return why


STEP_LOG_FIELDS = ("t_s", "board_time_s", "heading_ref_rad", "heading_rad", "second_ref", "second", "thrust",
                   "elevator_rad", "rudder_rad", "cost_min", "effective_samples", "compute_ms", "ok")  # fmt: skip


def disturbance_fields(variant: str) -> tuple[str, ...]:
    """The step log's disturbance columns: d_u … d_r (6dof, m/s² and rad/s²) or d_p, d_q, d_r (attitude), the
    estimate each step's samples were scored with (0 with the observer off), then the action cost's centre."""
    names = NU_NAMES if variant == "6dof" else NU_NAMES[3:]
    return (*(f"d_{n}" for n in names), "elevator_ref_rad", "rudder_ref_rad")


class StepLog:
    """The step CSV (`--log`), one row per control step, flushed as it is written so that a killed daemon's log
    holds every step but the one in flight; at `max_bytes` the file rotates (`steps.csv` → `steps.1.csv` …, `keep`
    older files), each file with its header. The second tracked channel's columns are named for the variant
    (`pitch_rad`, `pitch_rad_ref` or `depth_m`, `depth_m_ref`), then the disturbance estimate and the action
    reference (`disturbance_fields`)."""

    def __init__(self, path: str | Path, variant: str, max_bytes: int = 100_000_000, keep: int = 5) -> None:
        second = "pitch_rad" if variant == "attitude" else "depth_m"
        self.keys = (*STEP_LOG_FIELDS, *disturbance_fields(variant))
        self.fields = [{"second_ref": f"{second}_ref", "second": second}.get(f, f) for f in self.keys]
        self.path, self.max_bytes, self.keep = Path(path), max_bytes, keep
        self._open()

    def _open(self) -> None:
        self._fh = open(self.path, "w", newline="")  # noqa: SIM115 - closed by close() / the context manager
        self._writer = csv.writer(self._fh)
        self._writer.writerow(self.fields)
        self._fh.flush()

    def __enter__(self) -> StepLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def write(self, row: dict[str, float]) -> None:
        if self._fh.tell() >= self.max_bytes:
            self._fh.close()
            for i in range(self.keep - 1, -1, -1):
                if rotated_path(self.path, i).exists():
                    os.replace(rotated_path(self.path, i), rotated_path(self.path, i + 1))
            rotated_path(self.path, self.keep + 1).unlink(missing_ok=True)
            self._open()
        self._writer.writerow([f"{row[k]:.9g}" for k in self.keys])
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()


class Controller(Protocol):
    """What the loop drives: `runtime.mppi.Mppi` or `runtime.pid.PidController`."""

    horizon: int
    lead_steps: int
    a_prev: np.ndarray

    def reset(self, a_prev: np.ndarray | None = None) -> None: ...
    def applied(self, action: np.ndarray) -> None: ...
    def hold_thrust(self, thrust: np.ndarray) -> None: ...
    def command(self, x0: np.ndarray, reference: np.ndarray, elapsed_steps: int = 1) -> Any: ...


TELEMETRY_TO_GCS_S = 0.1  # forward at most 10 telemetry sets per wall second to the ground station


@dataclass(frozen=True)
class LoopSettings:
    """What the control loop needs to know besides its parts: the model's variant and step, the mission's length
    (board s) and thrust, the timeouts (wall s), the status period (board s), what to do when the ground station
    is lost (hold or end) and when control counts as lost."""

    variant: str
    dt_s: float
    duration_s: float
    thrust: float
    start_timeout_s: float = 10.0
    telemetry_timeout_s: float = 3.0
    status_every_s: float = 10.0
    gcs_lost: str = "hold"
    control: ControlLimits = ControlLimits()

    @classmethod
    def of(cls, cfg: RuntimeConfig, variant: str, dt_s: float, thrust: float) -> LoopSettings:
        return cls(variant, dt_s, cfg.mission.duration_s, thrust, status_every_s=cfg.status.every_s,
                   gcs_lost=cfg.gcs.on_gcs_lost.value, control=ControlLimits.of(cfg.status))  # fmt: skip


class BoardClock:
    """Control ticks on board time, once per dt from the first record's time t0: `due(now)` says whether a tick
    is due, `tick(now)` takes it and counts the ticks missed before it (a slow step or a telemetry gap), which the
    warm start skips."""

    def __init__(self, t0: float, dt_s: float) -> None:
        self.t0, self.dt_s, self.next_tick = t0, dt_s, t0

    def due(self, now: float) -> bool:
        return now >= self.next_tick - TIME_EPS_S

    def tick(self, now: float) -> int:
        """Take the tick due at board time `now`; the number of ticks missed before it."""
        missed = int((now - self.next_tick + TIME_EPS_S) // self.dt_s)
        self.next_tick += (missed + 1) * self.dt_s
        return missed


class GroundStationHandling:
    """The ground station's part of the loop: telemetry forwarded (at most every TELEMETRY_TO_GCS_S wall s), its
    STOP and START, and its targets for the gcs mission (stale ones held, or the run ended with gcs_lost "end").
    `waiting`: the gcs mission before START or after STOP (neutral commands, the board stays in command)."""

    def __init__(self, gcs: GroundStation | None, setpoints: Setpoints, gcs_lost: str) -> None:
        self.gcs, self.gcs_lost = gcs, gcs_lost
        self.targets_mission = setpoints if isinstance(setpoints, GcsMission) else None  # the gcs mission's
        self.waiting = self.targets_mission is not None
        self.last_forward = time.monotonic()

    def poll(self, new_records: bool, latest: TelemetryRecord) -> bool:
        """Read the station, forward the telemetry; True when its STOP ends the run (a mission other than gcs)."""
        if self.gcs is None:
            return False
        targets = self.gcs.poll()
        if new_records and time.monotonic() - self.last_forward >= TELEMETRY_TO_GCS_S:
            self.gcs.send_telemetry(latest)
            self.last_forward = time.monotonic()
        if GcsCommand.STOP in targets.commands:
            if self.targets_mission is None:
                return True
            self.waiting = True
        if GcsCommand.START in targets.commands and self.targets_mission is not None:
            self.waiting = False
        if self.targets_mission is not None and not self.waiting:
            if targets.stale and self.gcs_lost == "end":
                raise MissionError("the ground station's targets went stale: run ended")
            if not targets.stale:
                self.targets_mission.update(targets)
        return False

    def status(self, running: bool, mppi_ms: float | None = None, cost: float | None = None) -> None:
        if self.gcs is not None:
            self.gcs.send_status(running=running, mppi_ms=mppi_ms, cost=cost)


def first_state(link: RuntimeLink, variant: str, timeout_s: float) -> TelemetryRecord:
    """The first telemetry record with a complete state (a DVL's first reading may come a few sets after the first
    record: 5 Hz against 20 Hz); MissionError when none comes within timeout_s (wall)."""
    first = link.read_state(timeout_s)
    if first is None:
        raise MissionError(f"no telemetry from the board within {timeout_s} s (wall)")
    deadline = time.monotonic() + timeout_s
    while variant == "6dof" and first.has_velocity and not np.isfinite(state_of(first, variant)).all():
        if (later := link.read_state(max(0.0, deadline - time.monotonic()))) is None:
            raise MissionError(f"no complete state (position and u, v, w) from the board within {timeout_s} s "
                               "(wall): no DVL reading")  # fmt: skip
        first = later
    return first


class ControlStep:
    """One control step: the state of the newest record, the mission's reference over the horizon, the
    controller's command sent to the board (or, where it cannot be sent, the last one kept as applied), the step's
    statistics and its step-log row."""

    def __init__(self, link: RuntimeLink, controller: Controller, setpoints: Setpoints, settings: LoopSettings,
                 stats: LoopStats) -> None:  # fmt: skip
        self.link, self.controller, self.setpoints, self.s, self.stats = link, controller, setpoints, settings, stats
        self.i_psi, self.i_2nd = (2, 1) if settings.variant == "attitude" else (5, 2)
        self.d_names = disturbance_fields(settings.variant)  # the step log's d_* columns, then the trim's
        self.no_d = np.zeros(len(self.d_names) - 2)
        self.last_sent = controller.a_prev.copy()
        self.elapsed = 1  # control steps since the last command (the warm start moves on by as many)

    def reset(self, a_prev: np.ndarray) -> None:
        """The controller starts again from a_prev (a failsafe, a neutral wait)."""
        self.controller.reset(a_prev)
        self.last_sent, self.elapsed = self.controller.a_prev.copy(), 1

    def skip(self, ticks: int) -> None:
        self.elapsed += ticks

    def __call__(self, record: TelemetryRecord, t: float, wall0: float) -> dict[str, float] | None:
        """The step at mission time t (board s since the first tick, at wall time wall0 (monotonic)); its
        step-log row, or None where the state was not finite (no step: the board's failsafe takes over if that
        lasts)."""
        s, stats, controller, setpoints = self.s, self.stats, self.controller, self.setpoints
        x = state_of(record, s.variant)
        if not np.isfinite(x).all():
            stats.bad_telemetry += 1
            self.elapsed += 1  # no step this tick: the warm start moves on by one more
            return None
        tt = t + s.dt_s * np.arange(controller.lead_steps, controller.lead_steps + controller.horizon)
        ref = reference_of(setpoints, s.variant, tt, x)
        controller.hold_thrust(setpoints.thrust(tt))
        c0 = time.perf_counter()
        step = controller.command(x, ref, elapsed_steps=self.elapsed)
        self.elapsed = 1
        ms = 1e3 * (time.perf_counter() - c0)
        wall_s = time.monotonic() - wall0
        if t > 0 and wall_s > 0:
            # the control period in wall time is dt over the board's speed (1 on a vehicle, >1 when emulated)
            stats.board_speed = t / wall_s
            stats.overruns += int(ms / 1e3 > s.dt_s / stats.board_speed)
        command = ActuatorCommand(*(float(v) for v in step.action))
        # the controller never returns NaN (belt and braces before the vehicle); a command that could not be
        # written leaves the actuators on the last one that was, and the slew counts from there
        if command.is_finite() and self.link.send_actuators(command):
            self.last_sent = step.action
        else:
            stats.commands_unsent += 1
            controller.applied(self.last_sent)
        stats.steps += 1
        stats.failed_steps += int(not step.ok)
        stats.compute_ms.append(ms)
        now_t = np.array([t])
        psi_ref = float(setpoints.heading(now_t)[0])
        ref_2nd = float(setpoints.pitch(now_t)[0] if s.variant == "attitude" else setpoints.depth(now_t)[0])
        if not math.isnan(ref_2nd):
            stats.second_err.append(ref_2nd - x[self.i_2nd])
        stats.heading_err.append(float(wrap_pi(psi_ref - x[self.i_psi])))
        stats.track(t, x, s.variant, stats.heading_err[-1], ref_2nd - x[self.i_2nd], s.control)
        d = getattr(step, "disturbance", None)
        d = self.no_d if d is None else d  # the PID, or MPPI with the observer off: the model alone
        a_ref = getattr(step, "a_ref", None)
        a_ref = (0.0, 0.0, 0.0) if a_ref is None else a_ref
        extra = dict(zip(self.d_names, [*d, a_ref[1], a_ref[2]], strict=True))
        return {"t_s": t, "board_time_s": record.board_time_s, "heading_ref_rad": psi_ref,
                "heading_rad": float(x[self.i_psi]), "second_ref": ref_2nd, "second": float(x[self.i_2nd]),
                "thrust": command.thrust, "elevator_rad": command.elevator_rad, "rudder_rad": command.rudder_rad,
                "cost_min": step.cost_min, "effective_samples": step.effective_samples, "compute_ms": ms,
                "ok": float(step.ok), **{k: float(v) for k, v in extra.items()}}  # fmt: skip


def run_loop(link: RuntimeLink, controller: Controller, mission: str | Plan, settings: LoopSettings,
             stop: Callable[[], bool], on_step: Callable[[dict[str, float]], None] | None = None,
             on_status: Callable[[LoopStats, float], None] | None = None,
             gcs: GroundStation | None = None) -> LoopStats:  # fmt: skip
    """Control until `settings.duration_s` of board time has passed since the first tick (or stop() is true).

    mission: a built-in name (flown at `settings.thrust`) or a plan (`runtime.missions.resolve_mission`,
    `GcsPlan`), bound to the attitude and depth of the first complete state. The pieces: the board's clock
    (BoardClock), the ground station (GroundStationHandling), the step (ControlStep) and the controller, passed
    in (MPPI on the model, the oracle's MPPI or the PID alike). `on_step(row)` receives each step's record
    (STEP_LOG_FIELDS), `on_status(stats, t)` is called every `status_every_s` of mission time. With a ground
    station the telemetry and the loop's status go to it; STOP ends the run (neutral command), except in the gcs
    mission, which waits for START (sending neutral commands), flies the station's targets and goes back to
    waiting on STOP. MissionError when no new telemetry record arrives for telemetry_timeout_s of wall time (board
    or line lost: the board's own failsafe neutralises the actuators), or when board time goes backwards (the
    board restarted: the mission's clock and its start attitude no longer hold).
    """
    s, stats = settings, LoopStats()
    first = first_state(link, s.variant, s.start_timeout_s)
    wall0 = time.monotonic()
    plan = BuiltinPlan(mission, s.thrust) if isinstance(mission, str) else mission
    setpoints = plan.start(first.yaw_rad, first.depth_m)
    station = GroundStationHandling(gcs, setpoints, s.gcs_lost)
    # the fins' slew counts from where the board says they are (SERVO_OUTPUT_RAW), neutral if it has not said yet
    servo = getattr(link, "servo_output", None)
    fins = (servo.command.elevator_rad, servo.command.rudder_rad) if servo is not None else (0.0, 0.0)
    step = ControlStep(link, controller, setpoints, s, stats)
    step.reset(np.array([float(setpoints.thrust(np.zeros(1))[0]), *fins]))
    clock = BoardClock(first.board_time_s, s.dt_s)
    latest, last_new = first, time.monotonic()
    next_status = s.status_every_s
    board_state = getattr(link, "board_state", None)
    while not stop():
        records = link.poll(max_wait_s=0.005)
        state_now = getattr(link, "board_state", None)
        if state_now is not board_state:
            if state_now in (BoardState.FAILSAFE, BoardState.EMERGENCY):
                stats.failsafe_entries += 1
                step.reset(np.zeros(3))  # the board neutralised the actuators; the estimates start again
            board_state = state_now
        stats.board_active |= state_now is BoardState.ACTIVE
        if records:
            back = records[-1].board_time_s
            if back < latest.board_time_s:
                raise MissionError(f"board time went back from {latest.board_time_s:.2f} s to {back:.2f} s: "
                                   "the board restarted; mission stopped")  # fmt: skip
            latest, last_new = records[-1], time.monotonic()
        elif time.monotonic() - last_new > s.telemetry_timeout_s:
            raise MissionError(f"no telemetry for {s.telemetry_timeout_s:g} s (wall) at board time "
                               f"{latest.board_time_s:.2f} s: board or line lost; mission stopped")  # fmt: skip
        if station.poll(bool(records), latest):
            break
        now = latest.board_time_s
        if not clock.due(now):
            continue
        if now - clock.t0 >= s.duration_s - TIME_EPS_S:
            break
        missed = clock.tick(now)
        stats.skipped_ticks += missed
        step.skip(missed)
        t = now - clock.t0
        if on_status is not None and s.status_every_s > 0 and t >= next_status - TIME_EPS_S:
            on_status(stats, t)
            next_status += s.status_every_s * max(1, math.floor((t - next_status) / s.status_every_s) + 1)
        if station.waiting:  # the gcs mission before START or after STOP: neutral, the board stays in command
            link.send_actuators(NEUTRAL_COMMAND)
            step.reset(np.zeros(3))
            station.status(running=False)
            continue
        row = step(latest, t, wall0)
        if row is None:
            continue
        cost = row["cost_min"]
        station.status(running=True, mppi_ms=row["compute_ms"], cost=cost if math.isfinite(cost) else None)
        if on_step is not None:
            on_step(row)
    return stats


def check_board_vehicle(link: RuntimeLink, vehicle: Vehicle, timeout_s: float = 5.0) -> None:
    """MissionError when the board announces (AUTOPILOT_VERSION uid) another vehicle than the model's; a board that
    announces none within timeout_s is flown with a warning."""
    deadline = time.monotonic() + timeout_s
    while link.board_vehicle_uid is None and time.monotonic() < deadline:
        link.poll(max_wait_s=0.05)
    uid = link.board_vehicle_uid
    counters = link.stats().link
    if uid is None and counters.unsigned_rejected and not counters.frames_received:
        raise MissionError(f"signing: every frame from the board is unsigned ({counters.unsigned_rejected} "
                           f"refused in {timeout_s:g} s) while this runtime signs (--signing-key): start the board "
                           f"with the same --signing-key, or this runtime without; mission not started")  # fmt: skip
    if uid is None and counters.bad_signature and not counters.frames_received:
        raise MissionError(f"signing: every signed frame from the board fails the signature check "
                           f"({counters.bad_signature} in {timeout_s:g} s): the board's --signing-key is another "
                           f"key; mission not started")  # fmt: skip
    if uid is None or uid == 0:
        log.warning("the board does not say which vehicle it is set for; flying %s's model", vehicle.name)
    elif uid != vehicle_uid(vehicle.fingerprint()):
        raise MissionError(f"the board is set for another vehicle (fingerprint {uid:016x}) than the model's "
                           f"{vehicle.name!r} ({vehicle.fingerprint()}); mission not started")  # fmt: skip


def build_parser() -> OneLineParser:
    """auv-runtime's options: --config, --print-config and one option for each setting of the table in
    runtime.config that has one (its check, doc and default there)."""
    parser = OneLineParser(prog="auv-runtime", description=first_paragraph(__doc__),
                           epilog="Example: auv-runtime out/models/pinn_attitude_short.rollout.onnx "
                                  "--port /tmp/auv-board --mission zigzag --duration 120; on a vehicle: "
                                  "auv-runtime --config /etc/auv-runtime/runtime.toml. Each option sets the "
                                  "configuration key in brackets.")  # fmt: skip
    parser.add_argument("--config", help="the configuration file (TOML, runtime.config: every setting below, and "
                                         "those of the file only); an option given here overrides it")  # fmt: skip
    parser.add_argument("--print-config", action="store_true", help="print the effective settings as TOML and exit")
    add_options(parser)
    return parser


def settings_of(args: argparse.Namespace) -> RuntimeConfig:
    """The configuration file (or the defaults) with the options given on the command line over it."""
    cfg = load_config(args.config) if args.config else RuntimeConfig()
    return cfg.merged(overrides_of(args))


@dataclass(frozen=True)
class Flying:
    """What a controller is made for: the configuration, the vehicle, the model's variant and step, the thrust
    held, and the model (None for the PID and the oracle)."""

    cfg: RuntimeConfig
    vehicle: Vehicle
    variant: str
    dt_s: float
    thrust: float
    model: OnnxModel | None = None


ControllerMaker = Callable[[Flying], "Controller"]


def mppi_on_model(f: Flying) -> Controller:
    """PINN-MPPI: MPPI scoring with the exported rollout graph, with the offset-free parts [controller] asks for."""
    model, c, limits = f.model, f.cfg.controller, f.vehicle.actuators
    assert model is not None and model.metadata.horizon is not None
    check_offset_free(c, model)
    observer, trim = offset_free_parts(c, model.metadata.fields, f.dt_s, model.predict)
    score = model.score
    if c.spread_weight > 0:
        if not model.spread_input:
            raise MissionError(f"controller.spread_weight={c.spread_weight:g}: {model.path} is not an ensemble's "
                               "rollout graph (no spread_weight input): train with auv-train --ensemble N and "
                               "export it, or set it to 0")  # fmt: skip
        score = functools.partial(model.score, spread_weight=c.spread_weight)
    return Mppi(score, model.metadata.horizon, c.weights(f.variant, limits), f.dt_s, limits,
                config=c.mppi_config(limits), observer=observer, trim=trim)  # fmt: skip


def pid(f: Flying) -> Controller:
    """The PID (data collection: the sysid mission; no model)."""
    return PidController(f.vehicle.actuators, f.variant)


@dataclass
class Setup:
    """What main() builds before the link opens, every part of it checked."""

    cfg: RuntimeConfig
    vehicle: Vehicle
    variant: str
    dt_s: float
    controller: Controller
    plan: Plan
    thrust: float
    model: OnnxModel | None
    link: LinkConfig

    @property
    def loop(self) -> LoopSettings:
        return LoopSettings.of(self.cfg, self.variant, self.dt_s, self.thrust)


def build(cfg: RuntimeConfig, make_controller: ControllerMaker | None = None) -> Setup:
    """The model, controller, mission and link settings of a configuration; ValueError (one line) otherwise.

    The controller: `make_controller` where it is given (the oracle's MPPI; no model is opened, the vehicle, the
    variant and dt are the configuration's), else MPPI on the model or the PID as [controller] kind says."""
    vehicle = load_vehicle(cfg.vehicle) if cfg.vehicle else None
    model = None
    if make_controller is None and cfg.controller.kind is ControllerKind.MPPI:
        if not cfg.model.path:
            raise MissionError("no model: give the rollout model (auv-export's <name>.rollout.onnx) or [model] path")
        session = SessionConfig(providers=cfg.model.providers, intra_op_threads=cfg.model.ort_threads,
                                shards=cfg.model.shards)  # fmt: skip
        model = open_model(cfg.model.path, Expectation("rollout", cfg.model.variant, cfg.model.dt_s, vehicle=vehicle),
                           session)  # fmt: skip
        vehicle, variant, dt_s = model.metadata.vehicle, model.metadata.variant, model.metadata.dt_s
        make_controller = mppi_on_model
    else:
        if vehicle is None:
            who = "--controller pid" if make_controller is None else "this controller"
            raise MissionError(f"{who} needs the vehicle (--vehicle FILE or a built-in name)")
        variant, dt_s = cfg.model.variant or "attitude", cfg.model.dt_s or 1.0
        make_controller = make_controller or pid
    limits = vehicle.actuators
    thrust = default_thrust(limits) if cfg.mission.thrust is None else cfg.mission.thrust
    if abs(thrust) > limits.thrust_max:
        raise MissionError(f"--thrust {thrust:g}: outside the vehicle's range ±{limits.thrust_max:g} "
                           f"{limits.thrust.unit}")  # fmt: skip
    controller = make_controller(Flying(cfg, vehicle, variant, dt_s, thrust, model))
    name = cfg.mission.name
    plan: Plan
    if name == "gcs":
        if not cfg.gcs.url:
            raise MissionError("mission gcs needs a ground station (--gcs URL or [gcs] url)")
        plan = GcsPlan(thrust, limits.thrust_max)
    else:
        plan = resolve_mission(name, limits, thrust=thrust, seed=cfg.mission.seed, duration_s=cfg.mission.duration_s,
                               max_depth_m=cfg.mission.max_depth_m)  # fmt: skip
    key = load_signing_key(cfg.link.signing_key) if cfg.link.signing_key else None
    if not cfg.link.port:
        raise MissionError("no port: give --port or [link] port")
    try:  # the link retries a lost port for ever; a port that cannot be opened at start is bad input
        open_serial(cfg.link.port, cfg.link.baud).close()
    except PortError as exc:
        raise MissionError(f"--port {cfg.link.port}: cannot be opened ({exc})") from None
    link = LinkConfig(port=cfg.link.port, baud=cfg.link.baud, signing_key=key, limits=limits)
    return Setup(cfg, vehicle, variant, dt_s, controller, plan, thrust, model, link)


def check_offset_free(c: Any, model: OnnxModel) -> None:
    """MissionError when the rollout graph cannot take what [controller] asks for: the disturbance and a_ref
    inputs (format version 3) and, for the observer's one-step prediction, the states output."""
    wants = [k for k, on in (("disturbance", c.disturbance == "observer"),
                             ("action_reference", c.action_reference == "trim")) if on]  # fmt: skip
    if wants and not model.offset_free:
        raise MissionError(f"controller.{wants[0]}: {model.path} has no disturbance and a_ref inputs (a graph of "
                           f"format version 2): re-export it with auv-export, or set --disturbance off and "
                           f"--action-reference zero")  # fmt: skip
    if c.disturbance == "observer" and not any(o["name"] == "states" for o in model.metadata.fields["outputs"]):
        raise MissionError(f"controller.disturbance: {model.path} was exported without its states output, which "
                           "the observer's prediction needs: re-export it, or --disturbance off")


def offset_free_parts(c: Any, fields: dict[str, Any], dt_s: float,
                      predict: Any) -> tuple[DisturbanceObserver | None, TrimEstimate | None]:  # fmt: skip
    """The disturbance observer and the trim estimate [controller] asks for (None where off), for a model of these
    metadata fields (its bound and sensor noise) whose one-step prediction is `predict`."""
    observer = None
    if c.disturbance == "observer":
        observer = DisturbanceObserver(predict, ObserverConfig.for_model(fields, c.disturbance_time_constant_s,
                                                                         c.disturbance_bound))  # fmt: skip
    trim = TrimEstimate(c.trim_time_constant_s, dt_s) if c.action_reference == "trim" else None
    return observer, trim


class StopFlag:
    """The question the loop asks each tick (`stop()`: was SIGINT or SIGTERM received?) and which signal it was."""

    def __init__(self) -> None:
        self.signum: int | None = None

    def __call__(self) -> bool:
        return self.signum is not None

    def on_signal(self, signum: int, frame: object) -> None:
        self.signum = signum


def stop_on_signals() -> StopFlag:
    """Install SIGINT and SIGTERM handlers that ask the loop to stop. SIGTERM (a service stop) ends the run as the
    mission's end does; SIGINT (Ctrl-C) does too, and the run then exits 130 (interrupted), whatever its verdict."""
    flag = StopFlag()
    signal.signal(signal.SIGINT, flag.on_signal)
    signal.signal(signal.SIGTERM, flag.on_signal)
    return flag


def step_log_of(cfg: RuntimeConfig, variant: str) -> StepLog | None:
    """The step CSV of [logs] step_csv (checked before any work), or None."""
    logs = cfg.logs
    if not logs.step_csv:
        return None
    return StepLog(check_output_file(logs.step_csv, "--log"), variant, logs.max_bytes, logs.keep)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        cfg = settings_of(args)
        if args.print_config:
            print(to_toml(cfg), end="")
            return 0
        stop = stop_on_signals()
        setup = build(cfg)
        logs = cfg.logs
        step_log = step_log_of(cfg, setup.variant)
        tlog = None
        if logs.tlog:
            tlog = open_output(logs.tlog, "--tlog", lambda p: TlogWriter(p, logs.max_bytes, logs.keep))
        gcs_key = load_signing_key(cfg.gcs.signing_key) if cfg.gcs.signing_key else None
        gcs = GroundStation(cfg.gcs.url, system_id=cfg.gcs.system_id, signing_key=gcs_key,
                            target_timeout_s=cfg.gcs.target_timeout_s,
                            max_depth_m=cfg.mission.max_depth_m) if cfg.gcs.url else None  # fmt: skip
    except (ValueError, RuntimeError, OSError) as exc:
        return fail(parser.prog, exc)
    return fly(setup, step_log, tlog, gcs, stop)


def fly(setup: Setup, step_log: StepLog | None, tlog: TlogWriter | None, gcs: GroundStation | None,
        stop: StopFlag) -> int:  # fmt: skip
    """Run the loop with the logs and the ground station open; the statistics line and the verdict; exit status."""
    cfg = setup.cfg

    def status(stats: LoopStats, t: float) -> None:
        state = link.board_state.name if link.board_state is not None else "unknown"
        print(f"auv-runtime: {stats.status_line(t, state)}", file=sys.stderr, flush=True)

    with contextlib.ExitStack() as stack:
        for resource in (setup.model, step_log, tlog, gcs):
            if resource is not None:
                stack.enter_context(resource)
        link = stack.enter_context(RuntimeLink(setup.link, tlog=tlog))
        try:
            check_board_vehicle(link, setup.vehicle)
            stats = run_loop(link, setup.controller, setup.plan, setup.loop, stop,
                             step_log.write if step_log else None, on_status=status, gcs=gcs)  # fmt: skip
        except Exception as exc:  # noqa: BLE001 - any failure in the loop: one line, neutral command, exit 1
            first_line = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            print(f"auv-runtime: error: {first_line}", file=sys.stderr)
            if gcs is not None:
                gcs.send_text(first_line[:50])
            return DAEMON_EXIT_RUN_FAILED
        finally:
            link.send_actuators(NEUTRAL_COMMAND)
        ls = link.stats()
    out = {"mission": cfg.mission.name, "variant": setup.variant, "vehicle": setup.vehicle.name,
           "controller": cfg.controller.kind.value,
           "provider": setup.model.provider if setup.model is not None else None,
           "samples": setup.controller.config.samples if isinstance(setup.controller, Mppi) else None,
           "horizon": setup.controller.horizon,
           **stats.as_dict(), "commands_sent": ls.commands_sent, "commands_unsent": ls.commands_unsent,
           "telemetry_records": ls.telemetry_records}  # fmt: skip
    print(json.dumps({k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in out.items()}))
    why = stats.verdict(cfg.status.max_overrun_fraction)
    if stop.signum == signal.SIGINT:
        print(f"auv-runtime: interrupted (Ctrl-C) after {stats.steps} steps of the "
              f"{cfg.mission.duration_s:g} s mission; neutral command sent", file=sys.stderr)  # fmt: skip
        return 130
    if why:
        print(f"auv-runtime: verdict: INVALID run: {'; '.join(why)}", file=sys.stderr)
        return DAEMON_EXIT_RUN_FAILED
    print(f"auv-runtime: verdict: valid run ({stats.steps} steps)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
