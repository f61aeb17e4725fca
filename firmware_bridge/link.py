"""The runtime's side of the link to the actuator board: telemetry records in, actuator commands out.

    with RuntimeLink(LinkConfig(port="/dev/ttyS1", limits=vehicle.actuators)) as link:
        while True:
            record = link.read_state(timeout_s=0.2)      # TelemetryRecord or None
            ...
            link.send_actuators(ActuatorCommand(10.0, 0.05, 0.0))

Single-threaded: each call reads what the port has, sends the 1 Hz HEARTBEAT when due and, after the port failed,
reopens it with exponential backoff (the port may disappear and come back, e.g. a USB adapter or a restarted
emulator behind a stable symlink). Nothing here raises on a lost port; `stats()` tells what happened.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace

from pymavlink.dialects.v20 import common as mavlink2

from firmware_bridge.endpoint import SIGNING_KEY_BYTES, LinkCounters, MavEndpoint
from firmware_bridge.messages import (
    BOARD_COMPONENT_ID,
    BOARD_SYSTEM_ID,
    CONTROL_GROUP,
    RUNTIME_COMPONENT_ID,
    RUNTIME_SYSTEM_ID,
    ActuatorCommand,
    BoardReport,
    BoardState,
    SensorProfile,
    ServoOutput,
    TelemetryAssembler,
    TelemetryRecord,
    command_to_controls,
    decode_board_report,
    decode_servo_output,
)
from firmware_bridge.port import DEFAULT_BAUD, Port, PortError, open_serial
from firmware_bridge.tlog import TlogWriter
from runtime.core.actuators import ActuatorLimits

logger = logging.getLogger(__name__)

_TELEMETRY = frozenset({"ATTITUDE", "HIGHRES_IMU", "SCALED_PRESSURE", "ODOMETRY", "LOCAL_POSITION_NED"})


class LinkConfigError(ValueError):
    """A link setting is outside its allowed range."""


class CommandError(ValueError):
    """An actuator command the runtime must not send (a non-finite value)."""


@dataclass(frozen=True)
class LinkConfig:
    """Settings of the runtime's link.

    Attributes:
        port: device path or pyserial URL.
        baud: baud rate.
        heartbeat_period_s: our HEARTBEAT period (wall time).
        board_timeout_s: the board counts as lost after this long without its HEARTBEAT (wall time).
        reconnect_initial_s, reconnect_max_s: backoff between attempts to reopen a failed port (doubling).
        signing_key: 32-byte MAVLink 2 signing secret, or None for an unsigned link.
    """

    port: str
    baud: int = DEFAULT_BAUD
    system_id: int = RUNTIME_SYSTEM_ID
    component_id: int = RUNTIME_COMPONENT_ID
    board_system_id: int = BOARD_SYSTEM_ID
    board_component_id: int = BOARD_COMPONENT_ID
    heartbeat_period_s: float = 1.0
    board_timeout_s: float = 3.0
    reconnect_initial_s: float = 0.1
    reconnect_max_s: float = 2.0
    signing_key: bytes | None = field(default=None, repr=False)
    limits: ActuatorLimits = field(kw_only=True)  # the vehicle's (its file's [actuators]): no default vehicle

    def __post_init__(self) -> None:
        if not self.port:
            raise LinkConfigError("port='': give a device path or a pyserial URL")
        if not (isinstance(self.baud, int) and 50 <= self.baud <= 4_000_000):
            raise LinkConfigError(f"baud={self.baud!r}: must be an integer in [50, 4000000]")
        for name in ("system_id", "component_id", "board_system_id", "board_component_id"):
            value = getattr(self, name)
            if not (isinstance(value, int) and 1 <= value <= 255):
                raise LinkConfigError(f"{name}={value!r}: must be an integer in [1, 255]")
        ranges = {"heartbeat_period_s": (0.05, 60.0), "board_timeout_s": (0.1, 600.0),
                  "reconnect_initial_s": (0.001, 60.0), "reconnect_max_s": (0.001, 600.0)}  # fmt: skip
        for name, (lo, hi) in ranges.items():
            value = getattr(self, name)
            if not (math.isfinite(value) and lo <= value <= hi):
                raise LinkConfigError(f"{name}={value!r}: must be in [{lo}, {hi}]")
        if self.reconnect_max_s < self.reconnect_initial_s:
            raise LinkConfigError(
                f"reconnect_max_s={self.reconnect_max_s!r}: must be >= reconnect_initial_s={self.reconnect_initial_s!r}"
            )
        if self.signing_key is not None and len(self.signing_key) != SIGNING_KEY_BYTES:
            raise LinkConfigError(f"signing_key of {len(self.signing_key)} bytes: must be {SIGNING_KEY_BYTES}")


@dataclass(frozen=True)
class LinkStats:
    """The link as the runtime sees it, readable at any time.

    Attributes:
        connected, connects, disconnects: the port now, and how often it was opened and lost.
        board_alive: a board HEARTBEAT arrived within board_timeout_s. board_state: its last reported state.
        board_restarts: times the board's clock went backwards (the board restarted). As with any MAVLink ground
            station watching time_boot_ms, a restart is missed when the new board's clock has already passed the
            old one's last value by the first record after it.
        telemetry_records, incomplete_sets: complete telemetry sets delivered, and sets missing a message.
        commands_sent, commands_unsent: commands written, and commands that could not be (no port, port busy).
        statustexts: STATUSTEXT received.
        link: frame, byte, CRC, sequence-gap and signing counters of our end.
        board: the board's own counters from its latest SYS_STATUS (None before the first).
    """

    connected: bool
    connects: int
    disconnects: int
    board_alive: bool
    board_state: BoardState | None
    board_restarts: int
    telemetry_records: int
    incomplete_sets: int
    commands_sent: int
    commands_unsent: int
    statustexts: int
    link: LinkCounters
    board: BoardReport | None


class RuntimeLink:
    """The runtime's end of the link.

    Args:
        config: settings.
        port_factory: opens a port from (url, baud); the default is pyserial. Tests wrap it to inject faults.
    """

    def __init__(self, config: LinkConfig, port_factory: Callable[[str, int], Port] = open_serial,
                 tlog: TlogWriter | None = None) -> None:  # fmt: skip
        self.config = config
        self._tlog = tlog
        self._factory = port_factory
        self._port: Port | None = None
        self._endpoint: MavEndpoint | None = None
        self._counters = LinkCounters()
        self._assembler = TelemetryAssembler()
        self._backoff_s = config.reconnect_initial_s
        self._next_attempt = time.monotonic()
        self._next_heartbeat = 0.0
        self._board_heartbeat = -math.inf
        self._last_board_ms: int | None = None
        self._n = {"connects": 0, "disconnects": 0, "restarts": 0, "records": 0, "sent": 0, "unsent": 0}
        self.board_state: BoardState | None = None
        self.board_report: BoardReport | None = None
        self.servo_output: ServoOutput | None = None
        self.servo_outputs: deque[ServoOutput] = deque(maxlen=256)  # the latest ones, oldest first
        self.statustexts: deque[tuple[int, str]] = deque(maxlen=100)
        self.board_vehicle_uid: int | None = None  # from AUTOPILOT_VERSION: the board's vehicle fingerprint
        self._statustext_count = 0
        self._connect()

    def __enter__(self) -> RuntimeLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._port is not None:
            self._port.close()
            self._port = None

    @property
    def connected(self) -> bool:
        return self._port is not None

    @property
    def board_alive(self) -> bool:
        return time.monotonic() - self._board_heartbeat < self.config.board_timeout_s

    @property
    def profile(self) -> SensorProfile | None:
        return self._assembler.profile

    # connection

    def _connect(self) -> None:
        try:
            port = self._factory(self.config.port, self.config.baud)
        except PortError as exc:
            logger.info("link: %s; retrying in %.2f s", exc, self._backoff_s)
            self._next_attempt = time.monotonic() + self._backoff_s
            self._backoff_s = min(2.0 * self._backoff_s, self.config.reconnect_max_s)
            return
        self._port = port
        if self._endpoint is None:
            self._endpoint = MavEndpoint(
                port, self.config.system_id, self.config.component_id, self.config.signing_key, self._counters
            )
            self._endpoint.tlog = self._tlog
        else:
            self._endpoint.reattach(port)
        self._n["connects"] += 1
        self._backoff_s = self.config.reconnect_initial_s
        logger.info("link: connected to %s", self.config.port)
        self._next_heartbeat = 0.0
        self._send_heartbeat_if_due(time.monotonic())

    def _lost(self, exc: PortError) -> None:
        logger.warning("link: port lost: %s", exc)
        self.close()
        self._n["disconnects"] += 1
        self._next_attempt = time.monotonic() + self._backoff_s

    def _send(self, msg: mavlink2.MAVLink_message) -> bool:
        if self._endpoint is None or self._port is None:
            return False
        try:
            return self._endpoint.send(msg)
        except PortError as exc:
            self._lost(exc)
            return False

    def _send_heartbeat_if_due(self, now: float) -> None:
        if self._endpoint is None or now < self._next_heartbeat:
            return
        self._next_heartbeat = now + self.config.heartbeat_period_s
        self._send(
            self._endpoint.mav.heartbeat_encode(
                mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, mavlink2.MAV_STATE_ACTIVE
            )
        )

    # reading

    def poll(self, max_wait_s: float = 0.0) -> list[TelemetryRecord]:
        """Read what arrives within max_wait_s (returns early when data came); the complete telemetry records."""
        now = time.monotonic()
        if self._port is None:
            wait = min(max_wait_s, max(0.0, self._next_attempt - now))
            time.sleep(wait)
            if time.monotonic() >= self._next_attempt:
                self._connect()
            return []
        self._send_heartbeat_if_due(now)
        assert self._endpoint is not None
        try:
            wait = min(max_wait_s, max(0.0, self._next_heartbeat - now))
            messages = self._endpoint.receive(wait)
        except PortError as exc:
            self._lost(exc)
            return []
        records = []
        for msg in messages:
            record = self._dispatch(msg)
            if record is not None:
                records.append(record)
        return records

    def read_state(self, timeout_s: float) -> TelemetryRecord | None:
        """The next complete telemetry record (the newest if several came at once), or None after timeout_s."""
        deadline = time.monotonic() + timeout_s
        while True:
            records = self.poll(max(0.0, deadline - time.monotonic()))
            if records:
                return records[-1]
            if time.monotonic() >= deadline:
                return None

    def _dispatch(self, msg: mavlink2.MAVLink_message) -> TelemetryRecord | None:
        if (msg.get_srcSystem(), msg.get_srcComponent()) != (self.config.board_system_id,
                                                              self.config.board_component_id):  # fmt: skip
            return None
        kind = msg.get_type()
        if kind in _TELEMETRY:
            record = self._assembler.add(msg)
            if record is None:
                return None
            if self._last_board_ms is not None and record.time_boot_ms < self._last_board_ms:
                self._n["restarts"] += 1
                logger.warning("link: board clock went back from %d ms to %d ms: board restarted",
                               self._last_board_ms, record.time_boot_ms)  # fmt: skip
            self._last_board_ms = record.time_boot_ms
            self._n["records"] += 1
            return record
        if kind == "HEARTBEAT":
            self._board_heartbeat = time.monotonic()
            try:
                self._assembler.profile = SensorProfile(msg.custom_mode)
                self.board_state = BoardState(msg.system_status)
            except ValueError:
                logger.warning("link: board heartbeat with unknown profile %r or state %r",
                               msg.custom_mode, msg.system_status)  # fmt: skip
        elif kind == "SERVO_OUTPUT_RAW":
            self.servo_output = decode_servo_output(msg, self.config.limits)
            self.servo_outputs.append(self.servo_output)
        elif kind == "SYS_STATUS":
            self.board_report = decode_board_report(msg)
        elif kind == "AUTOPILOT_VERSION":
            self.board_vehicle_uid = int(msg.uid)
        elif kind == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("ascii", errors="replace")
            self.statustexts.append((int(msg.severity), text))
            self._statustext_count += 1
            logger.info("board: %s", text)
        return None

    # writing

    def send_actuators(self, command: ActuatorCommand) -> bool:
        """Send one command (physical units); False when it could not be written. Raises CommandError on NaN/inf."""
        if not command.is_finite():
            raise CommandError(f"actuator command {command}: values must be finite")
        self._send_heartbeat_if_due(time.monotonic())
        if self._endpoint is None or self._port is None:
            self._n["unsent"] += 1
            return False
        msg = self._endpoint.mav.set_actuator_control_target_encode(
            int(time.monotonic() * 1e6),
            CONTROL_GROUP,
            self.config.board_system_id,
            self.config.board_component_id,
            command_to_controls(command, self.config.limits),
        )
        sent = self._send(msg)
        self._n["sent" if sent else "unsent"] += 1
        return sent

    def stats(self) -> LinkStats:
        n = self._n
        return LinkStats(
            connected=self.connected,
            connects=n["connects"],
            disconnects=n["disconnects"],
            board_alive=self.board_alive,
            board_state=self.board_state,
            board_restarts=n["restarts"],
            telemetry_records=n["records"],
            incomplete_sets=self._assembler.incomplete_sets,
            commands_sent=n["sent"],
            commands_unsent=n["unsent"],
            statustexts=self._statustext_count,
            link=replace(self._counters),
            board=self.board_report,
        )
