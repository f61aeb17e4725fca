"""Firmware of the BeagleBone actuator board: command handling, actuator limits and slew, failsafe, telemetry.

The plant is handed in (a `Plant`: the emulator's simulator, or the real vehicle's drivers), and so is the port.

Clocks:
- Board time is the plant's clock: it advances by the plant step at each tick, and ticks are scheduled at
  `speed` times wall time (time.monotonic). Telemetry is stamped with it, telemetry rate and the command timeout
  are measured in it. Between ticks board time runs on continuously, capped at the next tick.
- Heartbeats (1 Hz both ways), the heartbeat timeout and SYS_STATUS run on wall time: they watch the link.

Lockstep (`lockstep`, as flight-stack SITL simulators do): board time no longer follows wall time. At each control
tick (every `control_period_s` of board time, the model's dt) the board sends that tick's telemetry and waits (wall
time) until the runtime answers with a SET_ACTUATOR_CONTROL_TARGET addressed to it, received after that telemetry
was sent (applied or rejected: the runtime has spoken for this tick); then it steps the plant to the next control
tick as fast as the CPU allows, telemetry at its rate in board time along the way, and waits again. A tick not
answered within `lockstep_deadline_s` of wall time is a deadline miss (counted) and the board goes on. While it
waits, the board re-sends the tick's telemetry unchanged (same record, same noise draw) every LOCKSTEP_RESEND_S of
wall time, so that a runtime that opens the port late (opening flushes its input) or lost the frame still sees it,
and its own no-telemetry timeout does not fire. Out of ACTIVE (in FAILSAFE or EMERGENCY, or in STANDBY past tick
0) nobody is in command to wait for, and the board runs at `speed` as in real time. Tick 0 waits for a peer on the
line (the first byte received: a runtime that connected, signed or not) however long it takes, as a simulator
waits for its flight stack, then for its command up to the deadline. The failsafe is unchanged: the command
timeout counts board time (a runtime that stops answering costs a deadline per tick until it fires), the heartbeat
timeout wall time, at least the deadline long (a single-threaded runtime sends nothing while it computes). So a
closed-loop run is a function of its seeds and not of the machine's load; real time is for latency and overruns.

Liveness of a sender (wall time): a HEARTBEAT makes it live, and any valid message from it keeps it live until it
has been silent for `heartbeat_timeout_s`; then only a new HEARTBEAT makes it live again. On a corrupted line a bad
length byte makes the parser swallow the frames after it, so a run of 1 Hz heartbeats can be lost while commands at
tens a second still arrive; counting those commands keeps the controller live, as ArduPilot's GCS failsafe counts
MANUAL_CONTROL and RC overrides from its GCS as heartbeats (`sysid_myggcs_seen`). With signing on, the endpoint has
already dropped every frame not validly signed with a fresh timestamp, so only the key holder keeps a source live.

Commands (SET_ACTUATOR_CONTROL_TARGET) are checked in this order, and a command failing a check is rejected,
counted and reported in a rate-limited STATUSTEXT: target system and component are ours; control group 0; the
sender is live; the three controls are finite (otherwise the last safe command stays). Controls outside [-1, 1] are
clamped and reported.

Failsafe: in ACTIVE, no valid command for `command_timeout_s` of board time, or the commanding controller not live
(silent for `heartbeat_timeout_s` of wall time) → outputs neutral at once (the protective slew limit is bypassed;
the servos' own rate limit in the plant still applies), HEARTBEAT system_status CRITICAL, STATUSTEXT. The next valid
command resumes ACTIVE.

A plant fault (the plant fails, or its state leaves what telemetry can carry: not finite, beyond float32) → state
EMERGENCY, outputs neutral until the board restarts, one STATUSTEXT; the details go to the log.

Every STATUSTEXT fits the message's 50 characters (`statustext_bytes` refuses longer ones).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from enum import Enum
from typing import Protocol

from pymavlink.dialects.v20 import common as mavlink2

from firmware_bridge.endpoint import LinkCounters, MavEndpoint, SigningState
from firmware_bridge.messages import (
    BOARD_COMPONENT_ID,
    BOARD_SYSTEM_ID,
    CONTROL_GROUP,
    NEUTRAL_COMMAND,
    ActuatorCommand,
    BoardReport,
    BoardState,
    SensorProfile,
    TelemetryRecord,
    controls_to_command,
    encode_board_report,
    encode_servo_output,
    encode_telemetry,
    encode_vehicle_id,
    out_of_wire_range,
    statustext_bytes,
)
from firmware_bridge.port import Port
from firmware_bridge.sensors import DvlConfig, NoiseConfig, SensorModel
from runtime.core.actuators import ActuatorLimits

logger = logging.getLogger(__name__)

_SLIP_AFTER_S = 0.25  # wall seconds behind schedule after which the board stops catching up
LOCKSTEP_RESEND_S = 0.5  # wall seconds between re-sends of the waiting tick's telemetry in lockstep
SIGNING_SAVE_PERIOD_S = 1.0  # wall seconds between saves of a changed signing state
# how much later than saved each signing stream resumes after a restart: what was accepted after the last save
# before a crash (at most a save period, plus a late loop pass) is refused as a replay too
SIGNING_RESTORE_MARGIN_S = 2.0 * SIGNING_SAVE_PERIOD_S


class BoardConfigError(ValueError):
    """A board setting is outside its allowed range."""


class PlantError(RuntimeError):
    """The plant failed (its state left the valid region); the board holds its outputs neutral."""


class Plant(Protocol):
    """What the board drives and senses: the vehicle, or the emulator's simulator."""

    @property
    def dt_s(self) -> float:
        """Plant step, s; the board ticks at this period of board time."""
        ...

    def advance(self, command: ActuatorCommand, duration_s: float) -> None:
        """Hold the driven command for duration_s. Raises PlantError."""
        ...

    def sample(self, time_boot_ms: int) -> TelemetryRecord:
        """The true state now, as a full (simulation profile) record stamped with board time. Raises PlantError."""
        ...


@dataclass(frozen=True)
class BoardConfig:
    """Settings of the board firmware.

    Attributes:
        profile: what the sensors report.
        telemetry_rate_hz: telemetry sets per second of board time; the plant rate must be a multiple of it.
        command_timeout_s: board time without a valid command before the failsafe (ArduSub's pilot-input timeout).
        heartbeat_timeout_s: wall time without the controller's HEARTBEAT before the failsafe.
        heartbeat_period_s, status_period_s: wall periods of HEARTBEAT and SYS_STATUS.
        speed: board time per wall time.
        statustext_per_s: most STATUSTEXT per wall second (more are counted, not sent).
        limits: actuator ranges and the command slew limit.
        noise: field-profile sensor noise (the dvl profile's too).
        dvl: the dvl profile's DVL.
        vehicle_uid: the vehicle's fingerprint as 64 bits, announced in AUTOPILOT_VERSION (0: unknown).
        lockstep: board time advances to the next control tick only when the runtime answered the current one
            (see the module docstring); `speed` then only paces a board with no controller live.
        control_period_s: board seconds between control ticks (the model's dt); a multiple of the telemetry period.
        lockstep_deadline_s: wall seconds a control tick waits for its command before it counts a deadline miss.
    """

    profile: SensorProfile = SensorProfile.SIMULATION
    telemetry_rate_hz: float = 20.0
    command_timeout_s: float = 3.0
    heartbeat_timeout_s: float = 3.0
    heartbeat_period_s: float = 1.0
    status_period_s: float = 1.0
    speed: float = 1.0
    statustext_per_s: float = 5.0
    system_id: int = BOARD_SYSTEM_ID
    component_id: int = BOARD_COMPONENT_ID
    limits: ActuatorLimits = field(kw_only=True)  # the vehicle's (its file's [actuators]): no default vehicle
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    dvl: DvlConfig = field(default_factory=DvlConfig)
    vehicle_uid: int = 0
    lockstep: bool = False
    control_period_s: float = 1.0
    lockstep_deadline_s: float = 5.0

    def __post_init__(self) -> None:
        ranges = {
            "telemetry_rate_hz": (0.1, 200.0),
            "command_timeout_s": (0.05, 600.0),
            "heartbeat_timeout_s": (0.1, 600.0),
            "heartbeat_period_s": (0.05, 60.0),
            "status_period_s": (0.05, 60.0),
            "speed": (0.01, 1000.0),
            "statustext_per_s": (0.1, 100.0),
            "control_period_s": (0.01, 60.0),
            "lockstep_deadline_s": (0.01, 600.0),
        }
        for name, (lo, hi) in ranges.items():
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and lo <= value <= hi):
                raise BoardConfigError(f"{name}={value!r}: must be in [{lo}, {hi}]")
        for name in ("system_id", "component_id"):
            value = getattr(self, name)
            if not (isinstance(value, int) and 1 <= value <= 255):
                raise BoardConfigError(f"{name}={value!r}: must be an integer in [1, 255]")

    def telemetry_every(self, plant_dt_s: float) -> int:
        """Plant ticks per telemetry set. Raises BoardConfigError unless the plant rate is a multiple."""
        ratio = 1.0 / (self.telemetry_rate_hz * plant_dt_s)
        n = round(ratio)
        if n < 1 or abs(ratio - n) > 1e-6:
            allowed = sorted({round(1.0 / (plant_dt_s * k), 3) for k in range(1, 21)}, reverse=True)
            raise BoardConfigError(
                f"telemetry_rate_hz={self.telemetry_rate_hz!r}: the plant runs at {1.0 / plant_dt_s:g} Hz, so "
                f"allowed rates are {allowed[:8]} …"
            )
        return n

    def control_every(self, plant_dt_s: float) -> int:
        """Plant ticks per control tick (lockstep). Raises BoardConfigError unless the control period is a whole
        number of telemetry periods."""
        per_telemetry = self.telemetry_every(plant_dt_s)
        ratio = self.control_period_s / (per_telemetry * plant_dt_s)
        n = round(ratio)
        if n < 1 or abs(ratio - n) > 1e-6:
            raise BoardConfigError(f"control_period_s={self.control_period_s!r}: must be a whole number of "
                                   f"telemetry periods ({per_telemetry * plant_dt_s:g} s)")  # fmt: skip
        return n * per_telemetry


class RejectReason(Enum):
    """Why the board refused a command (the value goes into a STATUSTEXT: see `reject_text`)."""

    WRONG_TARGET = "wrong target"
    WRONG_GROUP = "group not 0"
    NO_HEARTBEAT = "no heartbeat"  # the sender is not live
    NON_FINITE = "non-finite"


# The STATUSTEXTs the board sends, all within STATUSTEXT's 50 characters (a test walks every one).
NON_FINITE_TEXT = "non-finite command ignored, holding last"
CLAMPED_TEXT = "cmd out of [-1, 1] clamped"
CLEARED_TEXT = "failsafe cleared: commands resumed"
PLANT_FAULT_TEXT = "plant fault: outputs neutral until restart"


def reject_text(reason: RejectReason, source: tuple[int, int]) -> str:
    return f"cmd from {source[0]}/{source[1]} rejected: {reason.value}"


def no_command_text(quiet_s: float) -> str:
    return f"failsafe: no valid command for {quiet_s:.2f} s"


def silent_text(timeout_s: float) -> str:
    return f"failsafe: controller silent for {timeout_s:.1f} s"


class ActuatorDrive:
    """The protective limit on command slew: fin drive follows the target at most `fin_slew_rad_s`, thrust at once.

    Times are board time in seconds.
    """

    def __init__(self, limits: ActuatorLimits) -> None:
        self.limits = limits
        self.target = NEUTRAL_COMMAND
        self.output = NEUTRAL_COMMAND
        self._t_s = 0.0

    def update(self, t_s: float) -> ActuatorCommand:
        """Move the fin drive towards the target over the board time since the last update."""
        step_e, step_r = (float(v) for v in self.limits.fin_slew_rad_s * max(0.0, t_s - self._t_s))
        self._t_s = max(self._t_s, t_s)

        def towards(current: float, goal: float, step: float) -> float:
            return current + max(-step, min(step, goal - current))

        self.output = ActuatorCommand(
            self.target.thrust,
            towards(self.output.elevator_rad, self.target.elevator_rad, step_e),
            towards(self.output.rudder_rad, self.target.rudder_rad, step_r),
        )
        return self.output

    @property
    def time_s(self) -> float:
        """Board time of `output`."""
        return self._t_s

    def set_target(self, command: ActuatorCommand, t_s: float) -> ActuatorCommand:
        self.update(t_s)
        self.target = command
        return self.update(t_s)

    def neutral(self, t_s: float) -> None:
        """Outputs neutral at once (failsafe)."""
        self.update(t_s)
        self.target = self.output = NEUTRAL_COMMAND


@dataclass(frozen=True)
class BoardStats:
    """What the board has seen and done; JSON-ready through `as_dict`."""

    state: str
    board_time_s: float
    wall_s: float
    ticks: int
    overruns: int
    telemetry_sets: int
    commands_applied: int
    commands_clamped: int
    rejected: dict[str, int]
    failsafe_entries: int
    lockstep_ticks: int  # control ticks answered in time (lockstep)
    deadline_misses: int  # control ticks not answered within the lockstep deadline
    statustext_sent: int
    statustext_suppressed: int
    link: dict[str, int]

    @property
    def commands_rejected(self) -> int:
        return sum(self.rejected.values())

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


class Board:
    """The board firmware's main loop.

    Args:
        config: settings.
        plant: what the board drives and senses.
        endpoint: the MAVLink end on the board's port.
        command_log: called with (board time s, applied command) for each applied command (a black-box record).
        save_signing_state: called with the endpoint's signing state when it changed, at most every
            SIGNING_SAVE_PERIOD_S of wall time (the caller saves it once more when the board stops).
    """

    def __init__(
        self,
        config: BoardConfig,
        plant: Plant,
        endpoint: MavEndpoint,
        command_log: Callable[[float, ActuatorCommand], None] | None = None,
        save_signing_state: Callable[[SigningState], None] | None = None,
    ) -> None:
        self.config = config
        self.plant = plant
        self.endpoint = endpoint
        self.command_log = command_log
        self.save_signing_state = save_signing_state
        self.sensors = SensorModel(config.profile, config.noise, config.dvl)
        self.drive = ActuatorDrive(config.limits)
        self.state = BoardState.STANDBY
        self._dt_us = round(plant.dt_s * 1e6)
        self._telemetry_every = config.telemetry_every(plant.dt_s)
        self._control_every = config.control_every(plant.dt_s) if config.lockstep else 0
        self._waiting = False  # lockstep: at a control tick, its telemetry sent, no command since
        self._wait_start = self._next_resend = 0.0
        self._last_record: TelemetryRecord | None = None
        self._peer_wall: float | None = None  # wall time the first byte from a peer arrived
        self._tick = 0
        self._held = NEUTRAL_COMMAND  # what the plant sees over the current step
        self._heard: dict[tuple[int, int], float] = {}  # source -> wall time of its last message while live
        self._controller: tuple[int, int] | None = None
        self._last_command_s = 0.0
        self._counts = {"overruns": 0, "telemetry_sets": 0, "applied": 0, "clamped": 0, "failsafes": 0,
                        "lockstep_ticks": 0, "deadline_misses": 0, "statustext_sent": 0,
                        "statustext_suppressed": 0}  # fmt: skip
        self._rejected = dict.fromkeys(RejectReason, 0)
        self._text_tokens = config.statustext_per_s
        self._start_wall = time.monotonic()
        self._tick_wall = self._start_wall
        self._next_heartbeat = self._start_wall
        self._next_status = self._start_wall
        self._next_signing_save = self._start_wall + SIGNING_SAVE_PERIOD_S
        self._saved_signing: SigningState | None = endpoint.signing_state() if endpoint.signing_key else None

    # clocks

    @property
    def tick_time_s(self) -> float:
        return self._tick * self._dt_us / 1e6

    def board_time_s(self, now: float | None = None) -> float:
        """Board time now: the last tick plus the scaled wall time since, capped at the next tick."""
        if self.config.lockstep:
            return self.tick_time_s  # board time stands still between the steps the board takes
        now = time.monotonic() if now is None else now
        since = (now - self._tick_wall) * self.config.speed
        return self.tick_time_s + min(self.plant.dt_s, max(0.0, since))

    def _wall_at(self, board_s: float) -> float:
        return self._tick_wall + (board_s - self.tick_time_s) / self.config.speed

    # the loop

    def run(self, should_stop: Callable[[], bool], new_port: Callable[[], Port | None] = lambda: None) -> None:
        """Run until should_stop(); new_port() may hand over a replacement port (a re-plugged cable)."""
        self._tick_wall = time.monotonic()
        self._emit_telemetry()
        self._send_servo_output()
        self._start_wait(self._tick_wall)
        while not should_stop():
            port = new_port()
            if port is not None:
                self.endpoint.reattach(port)
            now = time.monotonic()
            next_tick = self._next_tick_wall(now)
            if now >= next_tick:  # behind schedule, this repeats at once, but input is still read in between
                self._step(now, next_tick)
                next_tick = self._next_tick_wall(now)
            self._check_failsafe(now)
            if now >= self._next_heartbeat:
                self._send_heartbeat()
                self._next_heartbeat = max(self._next_heartbeat + self.config.heartbeat_period_s, now)
            if now >= self._next_status:
                self._send_status()
                self._next_status = max(self._next_status + self.config.status_period_s, now)
            if now >= self._next_signing_save:
                self._save_signing_state()
                self._next_signing_save = now + SIGNING_SAVE_PERIOD_S
            self._text_tokens = min(self.config.statustext_per_s, self._text_tokens)
            deadline = min(next_tick, self._next_heartbeat, self._next_status, self._failsafe_wall(),
                           self._next_signing_save if self._saved_signing is not None else math.inf)
            for msg in self.endpoint.receive(max(0.0, deadline - time.monotonic())):
                self._handle(msg)

    def _next_tick_wall(self, now: float) -> float:
        """Wall time of the next plant step: the schedule at `speed`, or in lockstep when the tick is answered."""
        paced = self._tick_wall + self.plant.dt_s / self.config.speed
        if not self.config.lockstep:
            return paced
        if self._waiting:
            if self._tick == 0:  # the first tick waits for a peer on the line, then for its command
                if self._peer_wall is None:
                    if not self.endpoint.counters.bytes_received:
                        return self._resend_due(now)
                    self._peer_wall = now
                self._wait_start = max(self._wait_start, self._peer_wall)
            if now - self._wait_start >= self.config.lockstep_deadline_s:
                self._counts["deadline_misses"] += 1
                logger.warning("lockstep: no command for board time %.2f s within %.2f s (wall)", self.tick_time_s,
                               self.config.lockstep_deadline_s)  # fmt: skip
                self._waiting = False
            elif self._tick > 0 and self.state is not BoardState.ACTIVE:
                self._waiting = False  # nobody in command to wait for: the board runs on at speed
            else:
                return min(self._wait_start + self.config.lockstep_deadline_s, self._resend_due(now))
        return now if self.state is BoardState.ACTIVE else paced

    def _resend_due(self, now: float) -> float:
        if now >= self._next_resend:
            self._resend_telemetry()
            self._next_resend = now + LOCKSTEP_RESEND_S
        return self._next_resend

    def _start_wait(self, now: float) -> None:
        if self.config.lockstep and self._tick % self._control_every == 0:
            self._waiting = True
            self._wait_start = now
            self._next_resend = now + LOCKSTEP_RESEND_S

    def _step(self, now: float, due: float) -> None:
        if self.config.lockstep:
            due = now  # no schedule to keep, so no overrun
        if now - due > _SLIP_AFTER_S:
            self._counts["overruns"] += 1
            due = now
        if self.state is not BoardState.EMERGENCY:
            try:
                self.plant.advance(self._held, self.plant.dt_s)
            except PlantError as exc:
                self._plant_fault(exc)
        self._tick += 1
        self._tick_wall = due
        self._text_tokens += self.plant.dt_s / self.config.speed * self.config.statustext_per_s
        self._check_failsafe(now)
        self._held = self.drive.update(self.tick_time_s)
        if self._tick % self._telemetry_every == 0:
            self._emit_telemetry()
            self._send_servo_output()
        self._start_wait(now)

    def _emit_telemetry(self) -> None:
        t_ms = self._tick * self._dt_us // 1000
        self._last_record = None
        try:
            record = self.sensors.measure(self.plant.sample(t_ms))
            bad = out_of_wire_range(record)
            if bad:
                raise PlantError(f"state out of range (not finite or beyond float32): {', '.join(bad)}")
        except PlantError as exc:
            self._plant_fault(exc)
            return  # a state the wire cannot carry is not sent
        self._last_record = record
        for msg in encode_telemetry(self.endpoint.mav, record, self.config.profile):
            self.endpoint.send(msg)
        self._counts["telemetry_sets"] += 1

    def _resend_telemetry(self) -> None:
        """The waiting tick's telemetry once more, unchanged (lockstep): no new noise draw."""
        if self._last_record is None:
            return
        for msg in encode_telemetry(self.endpoint.mav, self._last_record, self.config.profile):
            self.endpoint.send(msg)
        self._send_servo_output()

    def _plant_fault(self, exc: PlantError) -> None:
        if self.state is BoardState.EMERGENCY:
            return  # reported once; the board stays halted
        logger.error("plant failed: %s", exc)
        self._enter(BoardState.EMERGENCY, PLANT_FAULT_TEXT, mavlink2.MAV_SEVERITY_EMERGENCY)

    # failsafe

    def _failsafe_wall(self) -> float:
        if self.state is not BoardState.ACTIVE or self._controller is None:
            return math.inf
        if self.config.lockstep:  # board time moves only in steps; the command timeout is checked at each
            return self._heard.get(self._controller, -math.inf) + self._silence_allowed_s
        by_command = self._wall_at(self._last_command_s + self.config.command_timeout_s)
        by_silence = self._heard.get(self._controller, -math.inf) + self.config.heartbeat_timeout_s
        return min(by_command, by_silence)

    def _check_failsafe(self, now: float) -> None:
        if self.state is not BoardState.ACTIVE or self._controller is None:
            return
        quiet_s = self.board_time_s(now) - self._last_command_s
        if quiet_s >= self.config.command_timeout_s:
            self._failsafe(no_command_text(quiet_s))
        elif not self._live(self._controller, now):
            self._failsafe(silent_text(self.config.heartbeat_timeout_s))

    def _failsafe(self, text: str) -> None:
        self._counts["failsafes"] += 1
        self._enter(BoardState.FAILSAFE, text, mavlink2.MAV_SEVERITY_CRITICAL)

    def _enter(self, state: BoardState, text: str, severity: int) -> None:
        logger.warning("%s", text)
        self.state = state
        self.drive.neutral(self.board_time_s())
        self._held = NEUTRAL_COMMAND
        self._send_servo_output()
        self._send_heartbeat()
        self._statustext(severity, text, force=True)

    # input

    def _live(self, source: tuple[int, int], now: float) -> bool:
        return now - self._heard.get(source, -math.inf) < self._silence_allowed_s

    @property
    def _silence_allowed_s(self) -> float:
        """Wall seconds a live sender may be silent; in lockstep at least the deadline, the time a controller is
        given to compute its answer (a single-threaded runtime sends nothing while it computes)."""
        if self.config.lockstep:
            return max(self.config.heartbeat_timeout_s, self.config.lockstep_deadline_s)
        return self.config.heartbeat_timeout_s

    def _handle(self, msg: mavlink2.MAVLink_message) -> None:
        kind = msg.get_type()
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        now = time.monotonic()
        if kind == "HEARTBEAT" or self._live(source, now):  # see "Liveness" in the module docstring
            self._heard[source] = now
        if kind == "SET_ACTUATOR_CONTROL_TARGET":
            self._command(msg, source, now)

    def _reject(self, reason: RejectReason, source: tuple[int, int]) -> None:
        self._rejected[reason] += 1
        self._statustext(mavlink2.MAV_SEVERITY_WARNING, reject_text(reason, source))

    def _command(self, msg: mavlink2.MAVLink_message, source: tuple[int, int], now: float) -> None:
        ours = msg.target_system == self.config.system_id and msg.target_component == self.config.component_id
        if self._waiting and ours:  # lockstep: the runtime has answered this tick, applied or not
            self._waiting = False
            self._counts["lockstep_ticks"] += 1
        if self.state is BoardState.EMERGENCY:
            return None  # the plant has failed; nothing is driven until the board restarts
        if not ours:
            return self._reject(RejectReason.WRONG_TARGET, source)
        if msg.group_mlx != CONTROL_GROUP:
            return self._reject(RejectReason.WRONG_GROUP, source)
        if not self._live(source, now):
            return self._reject(RejectReason.NO_HEARTBEAT, source)
        used = [float(msg.controls[i]) for i in self.config.limits.channels]
        if not all(math.isfinite(v) for v in used):
            self._rejected[RejectReason.NON_FINITE] += 1
            self._statustext(mavlink2.MAV_SEVERITY_ERROR, NON_FINITE_TEXT)
            return None
        controls = [max(-1.0, min(1.0, float(v))) for v in msg.controls]
        if any(abs(v) > 1.0 for v in used):
            self._counts["clamped"] += 1
            self._statustext(mavlink2.MAV_SEVERITY_WARNING, CLAMPED_TEXT)
        command = controls_to_command(controls, self.config.limits)
        t_s = self.board_time_s(now)
        self.drive.set_target(command, t_s)
        self._last_command_s = t_s
        self._controller = source
        self._counts["applied"] += 1
        if self.state is not BoardState.ACTIVE:
            if self.state is BoardState.FAILSAFE:
                self._statustext(mavlink2.MAV_SEVERITY_NOTICE, CLEARED_TEXT, force=True)
            self.state = BoardState.ACTIVE
            self._send_heartbeat()
        if self.command_log is not None:
            self.command_log(t_s, command)
        # the actuators' positions go out with the telemetry (SERVO_OUTPUT_RAW at the telemetry rate), not once
        # per command: a command flood must not multiply the board's output beyond what the line carries
        return None

    # output

    def _send_servo_output(self) -> None:
        t_us = round(self.drive.time_s * 1e6)  # the time of the positions it reports
        self.endpoint.send(encode_servo_output(self.endpoint.mav, t_us, self.drive.output, self.config.limits))

    def _send_heartbeat(self) -> None:
        mode = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.state is BoardState.ACTIVE:
            mode |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        self.endpoint.send(
            self.endpoint.mav.heartbeat_encode(
                mavlink2.MAV_TYPE_SUBMARINE,
                mavlink2.MAV_AUTOPILOT_GENERIC,
                mode,
                self.config.profile.value,
                self.state.value,
            )
        )

    def _send_status(self) -> None:
        c = self.endpoint.counters
        report = BoardReport(
            crc_errors=c.crc_errors,
            frame_loss_percent=100.0 * c.loss_rate,
            rejected_commands=sum(self._rejected.values()) + c.signature_rejected,
            clamped_commands=self._counts["clamped"],
            nonfinite_commands=self._rejected[RejectReason.NON_FINITE],
            failsafe_entries=self._counts["failsafes"],
        )
        self.endpoint.send(encode_board_report(self.endpoint.mav, report))
        self.endpoint.send(encode_vehicle_id(self.endpoint.mav, self.config.vehicle_uid))

    def _save_signing_state(self) -> None:
        if self.save_signing_state is None or self._saved_signing is None:
            return
        state = self.endpoint.signing_state()
        if state != self._saved_signing:
            self.save_signing_state(state)
            self._saved_signing = state

    def _statustext(self, severity: int, text: str, force: bool = False) -> None:
        if not force and self._text_tokens < 1.0:
            self._counts["statustext_suppressed"] += 1
            return
        self._text_tokens = max(0.0, self._text_tokens - 1.0)
        self._counts["statustext_sent"] += 1
        self.endpoint.send(self.endpoint.mav.statustext_encode(severity, statustext_bytes(text)))

    def stats(self) -> BoardStats:
        c = self._counts
        link: LinkCounters = self.endpoint.counters
        link_dict = asdict(link)
        link_dict["signature_rejected"] = link.signature_rejected
        return BoardStats(
            state=self.state.name,
            board_time_s=self.board_time_s(),
            wall_s=time.monotonic() - self._start_wall,
            ticks=self._tick,
            overruns=c["overruns"],
            telemetry_sets=c["telemetry_sets"],
            commands_applied=c["applied"],
            commands_clamped=c["clamped"],
            rejected={reason.name: n for reason, n in self._rejected.items()},
            failsafe_entries=c["failsafes"],
            lockstep_ticks=c["lockstep_ticks"],
            deadline_misses=c["deadline_misses"],
            statustext_sent=c["statustext_sent"],
            statustext_suppressed=c["statustext_suppressed"],
            link=link_dict,
        )
