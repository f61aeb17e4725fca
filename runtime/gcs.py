"""The ground-station link: the vehicle as QGroundControl or MAVProxy see an ArduSub vehicle behind BlueOS, over UDP.

    with GroundStation("udpin:0.0.0.0:14550", system_id=1, signing_key=key, target_timeout_s=3.0) as gcs:
        while running:
            targets = gcs.poll()                     # never blocks; sends the 1 Hz HEARTBEAT when due
            if targets.stale: ...                    # the daemon holds or ends ([gcs] on_gcs_lost)
            for command in targets.commands: ...     # GcsCommand.START / STOP, acknowledged already
            gcs.send_telemetry(record)               # the board's TelemetryRecord, forwarded
            gcs.send_status(running=True, mppi_ms=12.5, cost=3.1)

URLs (pymavlink `mavutil.mavlink_connection`): `udpin:ADDRESS:PORT` listens (the ground station sends first; what
the vehicle sends goes to every address it has heard from), `udpout:HOST:PORT` sends to a ground station listening
there (QGroundControl listens on 14550). Frames are MAVLink 2 (`common`), read and written through
`firmware_bridge.endpoint.MavEndpoint`, so signing and the counters are the board link's; MAVLink 1 frames are
counted and ignored (QGroundControl and MAVProxy answer a MAVLink 2 vehicle in MAVLink 2).

Vehicle → ground station (system `system_id`, component 1, as an autopilot):
    HEARTBEAT          1 Hz: type SUBMARINE, autopilot GENERIC; base_mode SAFETY_ARMED while a mission runs;
                       system_status ACTIVE (running), STANDBY, or CRITICAL (the daemon says so).
    ATTITUDE           from each record: roll, pitch, yaw (wrapped to [-π, π)), p, q, r; time_boot_ms board time.
    SCALED_PRESSURE    absolute pressure of the depth (firmware_bridge.messages' depth gauge).
    VFR_HUD            heading deg, alt = −depth m, climb = −ḋ (m/s, up) where the record has velocities.
    LOCAL_POSITION_NED where the record has a position (the simulation profile): x, y, z and the NED velocity.
                       GLOBAL_POSITION_INT is not sent: the board reports no geodetic position.
    NAMED_VALUE_FLOAT  "mppi_ms" (compute time of the last step) and "cost" (its lowest cost), from send_status.
    STATUSTEXT         send_text (errors), and refused targets (at most one a second); at most 50 ASCII chars.
    COMMAND_ACK        for every COMMAND_LONG addressed to us.
Ground station → vehicle (addressed to system_id or broadcast 0, component 1 or 0):
    SET_ATTITUDE_TARGET            q (w, x, y, z; body to NED, ZYX) gives the heading and pitch targets unless
                                   ATTITUDE_IGNORE (128) is set; `thrust` (−1…1 of the vehicle's thrust range) the
                                   thrust target unless THROTTLE_IGNORE (64) is set. Body-rate targets are ignored
                                   (the missions steer angles). A quaternion that is not finite or far from unit
                                   norm (not within 0.5…1.5) is refused.
    SET_POSITION_TARGET_LOCAL_NED  frame LOCAL_NED only: z (m, down) gives the depth target unless Z_IGNORE (4) is
                                   set, yaw (rad) the heading target unless YAW_IGNORE (1024) is set; x, y,
                                   velocities and accelerations are ignored. Depth outside [0, max_depth_m] refused.
    COMMAND_LONG                   MAV_CMD_MISSION_START (QGroundControl's "Start Mission", MAVProxy `long
                                   MISSION_START`) or MAV_CMD_COMPONENT_ARM_DISARM param1 = 1 (`arm throttle`):
                                   START. MAV_CMD_COMPONENT_ARM_DISARM param1 = 0 (QGC's Disarm, MAVProxy
                                   `disarm`): STOP. Answered COMMAND_ACK ACCEPTED; any other command UNSUPPORTED.

Staleness: a target older than `target_timeout_s`, or a ground station that was heard and has then been silent
that long, makes `Targets.stale` true (the values stay the last ones received); the daemon decides what to do.
Signing: with a key, outgoing frames are signed and only validly signed frames accepted (unsigned, badly signed
and replayed frames are counted in `counters` and dropped), as on the board link.
"""

from __future__ import annotations

import enum
import logging
import math
import select
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from firmware_bridge.endpoint import LinkCounters, MavEndpoint
from firmware_bridge.messages import (
    STATUSTEXT_MAX_CHARS,
    WATER_TEMPERATURE_CDEGC,
    TelemetryRecord,
    pressure_hpa_from_depth,
    wrap_pi,
)
from runtime.core.kinematics import position_rate

logger = logging.getLogger(__name__)

COMPONENT_ID = mavlink2.MAV_COMP_ID_AUTOPILOT1
_UINT32 = 2**32
_MAX_DATAGRAMS_PER_READ = 256
_REFUSAL_TEXT_PERIOD_S = 1.0


class GcsError(ValueError):
    """A ground-station URL or setting that cannot be used."""


class GcsCommand(enum.Enum):
    """What the ground station asked for (COMMAND_LONG, acknowledged)."""

    START = "start"  # MAV_CMD_MISSION_START, or MAV_CMD_COMPONENT_ARM_DISARM param1 = 1
    STOP = "stop"  # MAV_CMD_COMPONENT_ARM_DISARM param1 = 0


@dataclass(frozen=True)
class Targets:
    """The ground station's latest targets, as `poll()` found them.

    Attributes:
        heading_rad: heading target (ψ, [0, 2π)), None if none received.
        pitch_rad: pitch target (θ, nose up > 0), None if none.
        depth_m: depth target (m, down), None if none.
        thrust_norm: thrust target as a fraction of the vehicle's thrust range (−1…1), None if none.
        age_s: age of the oldest of the targets received (wall s), None if none.
        silent_s: time since the last good frame from the ground station (wall s), None if never heard.
        stale: a target older than target_timeout_s, or the ground station silent that long after it was heard.
        connected: heard from within target_timeout_s.
        commands: commands received since the previous poll, in order.
    """

    heading_rad: float | None = None
    pitch_rad: float | None = None
    depth_m: float | None = None
    thrust_norm: float | None = None
    age_s: float | None = None
    silent_s: float | None = None
    stale: bool = False
    connected: bool = False
    commands: tuple[GcsCommand, ...] = ()


@dataclass
class GcsStats:
    """What the ground-station link did (frame-level counts are in GroundStation.counters)."""

    targets_accepted: int = 0
    targets_refused: int = 0
    commands_accepted: int = 0
    commands_unsupported: int = 0
    telemetry_sets_sent: int = 0


class _UdpPort:
    """pymavlink's UDP connection as a firmware_bridge Port: every datagram waiting, concatenated."""

    def __init__(self, conn: mavutil.mavudp) -> None:
        self.conn = conn

    def read(self, max_wait_s: float) -> bytes:
        if max_wait_s > 0:
            select.select([self.conn.port], [], [], max_wait_s)
        chunks = []
        for _ in range(_MAX_DATAGRAMS_PER_READ):
            data = self.conn.recv()  # non-blocking: "" when nothing waits (or the peer's port is closed)
            if not data:
                break
            chunks.append(bytes(data))
        return b"".join(chunks)

    def write(self, data: bytes) -> bool:
        self.conn.write(data)  # udpin: to every client heard from; udpout: to the destination
        return True

    def close(self) -> None:
        self.conn.close()


def euler_from_quaternion(q: tuple[float, float, float, float]) -> tuple[float, float, float]:
    """(φ, θ, ψ) rad of a (w, x, y, z) quaternion, body to NED, ZYX (normalised first); ψ in [0, 2π)."""
    w, x, y, z = (v / math.sqrt(sum(c * c for c in q)) for v in q)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw % (2 * math.pi)


def _text_bytes(text: str, limit: int) -> bytes:
    """text as at most `limit` ASCII bytes, whitespace collapsed (pymavlink and ground stations read char arrays as
    ASCII: anything else becomes '?')."""
    return " ".join(text.split()).encode("ascii", errors="replace")[:limit]


class GroundStation:
    """The vehicle's end of a ground-station link (see the module docstring).

    Args:
        url: "udpin:ADDRESS:PORT" or "udpout:HOST:PORT".
        system_id: the vehicle's MAVLink system id (component 1).
        signing_key: 32-byte MAVLink 2 signing secret (firmware_bridge.endpoint.load_signing_key), or None.
        target_timeout_s: targets older than this, or a ground station silent this long, are stale (s, wall).
        max_depth_m: depth targets beyond this are refused.
        heartbeat_period_s: HEARTBEAT period (s, wall).
        clock: monotonic clock (s), for tests.
    """

    def __init__(self, url: str, *, system_id: int = 1, signing_key: bytes | None = None,
                 target_timeout_s: float = 3.0, max_depth_m: float = math.inf, heartbeat_period_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic) -> None:  # fmt: skip
        if not url.startswith(("udpin:", "udpout:")):
            raise GcsError(f"gcs url {url!r}: expected udpin:ADDRESS:PORT or udpout:HOST:PORT")
        if not (isinstance(system_id, int) and 1 <= system_id <= 255):
            raise GcsError(f"system_id={system_id!r}: expected an integer in [1, 255]")
        if not (math.isfinite(target_timeout_s) and target_timeout_s > 0):
            raise GcsError(f"target_timeout_s={target_timeout_s!r}: expected a finite number > 0")
        try:
            conn = mavutil.mavlink_connection(url, source_system=system_id, source_component=COMPONENT_ID)
        except (OSError, ValueError) as exc:
            raise GcsError(f"gcs url {url!r}: cannot open ({exc})") from None
        self.url, self.system_id = url, system_id
        self.target_timeout_s, self.max_depth_m = target_timeout_s, max_depth_m
        self.heartbeat_period_s = heartbeat_period_s
        self._clock = clock
        self._t0 = clock()
        self._port = _UdpPort(conn)
        self._endpoint = MavEndpoint(self._port, system_id, COMPONENT_ID, signing_key=signing_key)
        self.stats = GcsStats()
        self._heading: tuple[float, float] | None = None  # (value, received at)
        self._pitch: tuple[float, float] | None = None
        self._depth: tuple[float, float] | None = None
        self._thrust: tuple[float, float] | None = None
        self._heard: float | None = None
        self._commands: list[GcsCommand] = []
        self._next_heartbeat = self._t0
        self._last_refusal_text = -math.inf
        self._running = False
        self._critical = False

    def __enter__(self) -> GroundStation:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._port.close()

    @property
    def counters(self) -> LinkCounters:
        """Frame counts of the link: received, sent, CRC errors, unsigned / badly signed / replayed frames refused."""
        return self._endpoint.counters

    # --- receiving ----------------------------------------------------------------------------------------------

    def poll(self) -> Targets:
        """Read every frame waiting (never blocks), act on them, send the HEARTBEAT when due; the latest targets."""
        now = self._clock()
        if now >= self._next_heartbeat:
            self._send_heartbeat()
            self._next_heartbeat = max(self._next_heartbeat + self.heartbeat_period_s, now)
        for msg in self._endpoint.receive(0.0):
            if (msg.get_srcSystem(), msg.get_srcComponent()) == (self.system_id, COMPONENT_ID):
                continue  # our own frames echoed back (a broadcast or a router)
            self._heard = self._clock()
            self._handle(msg)
        return self._targets(self._clock())

    def _targets(self, now: float) -> Targets:
        set_at = [t for t in (self._heading, self._pitch, self._depth, self._thrust) if t is not None]
        age = now - min(t[1] for t in set_at) if set_at else None
        silent = now - self._heard if self._heard is not None else None
        connected = silent is not None and silent <= self.target_timeout_s
        stale = (age is not None and age > self.target_timeout_s) or (silent is not None and not connected)
        commands, self._commands = tuple(self._commands), []
        return Targets(heading_rad=self._heading[0] if self._heading else None,
                       pitch_rad=self._pitch[0] if self._pitch else None,
                       depth_m=self._depth[0] if self._depth else None,
                       thrust_norm=self._thrust[0] if self._thrust else None,
                       age_s=age, silent_s=silent, stale=stale, connected=connected,
                       commands=commands)  # fmt: skip

    def _for_us(self, msg: mavlink2.MAVLink_message) -> bool:
        return msg.target_system in (0, self.system_id) and msg.target_component in (0, COMPONENT_ID)

    def _handle(self, msg: mavlink2.MAVLink_message) -> None:
        kind = msg.get_type()
        if kind == "SET_ATTITUDE_TARGET" and self._for_us(msg):
            self._attitude_target(msg)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED" and self._for_us(msg):
            self._position_target(msg)
        elif kind == "COMMAND_LONG" and self._for_us(msg):
            self._command(msg)

    def _attitude_target(self, msg: mavlink2.MAVLink_message) -> None:
        now = self._clock()
        mask = int(msg.type_mask)
        use_attitude = not mask & mavlink2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
        use_thrust = not mask & mavlink2.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
        if use_attitude:
            q = tuple(float(v) for v in msg.q)
            norm = math.sqrt(sum(v * v for v in q)) if all(math.isfinite(v) for v in q) else math.nan
            if not 0.5 <= norm <= 1.5:
                self._refuse(f"attitude target q={[round(v, 3) for v in q]} refused")
                return
        thrust = float(msg.thrust)
        if use_thrust and not (math.isfinite(thrust) and -1.0 <= thrust <= 1.0):
            self._refuse(f"thrust target {thrust:.3g} refused: expected -1..1")
            return
        if not (use_attitude or use_thrust):
            return
        if use_attitude:
            _, pitch, yaw = euler_from_quaternion(q)  # type: ignore[arg-type]
            self._heading, self._pitch = (yaw, now), (pitch, now)
        if use_thrust:
            self._thrust = (thrust, now)
        self.stats.targets_accepted += 1

    def _position_target(self, msg: mavlink2.MAVLink_message) -> None:
        now = self._clock()
        if int(msg.coordinate_frame) != mavlink2.MAV_FRAME_LOCAL_NED:
            self._refuse(f"position target in frame {int(msg.coordinate_frame)} refused: LOCAL_NED only")
            return
        mask = int(msg.type_mask)
        use_z = not mask & mavlink2.POSITION_TARGET_TYPEMASK_Z_IGNORE
        use_yaw = not mask & mavlink2.POSITION_TARGET_TYPEMASK_YAW_IGNORE
        z, yaw = float(msg.z), float(msg.yaw)
        if use_z and not (math.isfinite(z) and 0.0 <= z <= self.max_depth_m):
            self._refuse(f"depth target {z:.3g} m refused: expected 0..{self.max_depth_m:g} m")
            return
        if use_yaw and not math.isfinite(yaw):
            self._refuse("heading target refused: not finite")
            return
        if not (use_z or use_yaw):
            return
        if use_z:
            self._depth = (z, now)
        if use_yaw:
            self._heading = (yaw % (2 * math.pi), now)
        self.stats.targets_accepted += 1

    def _command(self, msg: mavlink2.MAVLink_message) -> None:
        command = int(msg.command)
        result = mavlink2.MAV_RESULT_ACCEPTED
        if command == mavlink2.MAV_CMD_MISSION_START:
            self._commands.append(GcsCommand.START)
        elif command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM and msg.param1 in (0.0, 1.0):
            self._commands.append(GcsCommand.START if msg.param1 == 1.0 else GcsCommand.STOP)
        else:
            result = mavlink2.MAV_RESULT_UNSUPPORTED
        if result == mavlink2.MAV_RESULT_ACCEPTED:
            self.stats.commands_accepted += 1
        else:
            self.stats.commands_unsupported += 1
        self._send(self._endpoint.mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(),
                                                         msg.get_srcComponent()))  # fmt: skip

    def _refuse(self, why: str) -> None:
        self.stats.targets_refused += 1
        logger.warning("ground station: %s", why)
        now = self._clock()
        if now - self._last_refusal_text >= _REFUSAL_TEXT_PERIOD_S:
            self._last_refusal_text = now
            self.send_text(why, mavlink2.MAV_SEVERITY_WARNING)

    # --- sending ------------------------------------------------------------------------------------------------

    def _send(self, msg: mavlink2.MAVLink_message) -> None:
        self._endpoint.send(msg)

    def _time_boot_ms(self) -> int:
        return int(1000 * (self._clock() - self._t0)) % _UINT32

    def _send_heartbeat(self) -> None:
        base_mode = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self._running:
            base_mode |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        state = (mavlink2.MAV_STATE_CRITICAL if self._critical
                 else mavlink2.MAV_STATE_ACTIVE if self._running else mavlink2.MAV_STATE_STANDBY)  # fmt: skip
        self._send(self._endpoint.mav.heartbeat_encode(mavlink2.MAV_TYPE_SUBMARINE, mavlink2.MAV_AUTOPILOT_GENERIC,
                                                       base_mode, 0, state))  # fmt: skip

    def send_telemetry(self, record: TelemetryRecord) -> None:
        """Forward one telemetry record: ATTITUDE, SCALED_PRESSURE, VFR_HUD, and LOCAL_POSITION_NED where it has a
        position (module docstring)."""
        mav = self._endpoint.mav
        t_ms = record.time_boot_ms % _UINT32
        self._send(mav.attitude_encode(t_ms, wrap_pi(record.roll_rad), record.pitch_rad, wrap_pi(record.yaw_rad),
                                       record.roll_rate_rad_s, record.pitch_rate_rad_s, record.yaw_rate_rad_s))
        self._send(mav.scaled_pressure_encode(t_ms, pressure_hpa_from_depth(record.depth_m), 0.0,
                                              WATER_TEMPERATURE_CDEGC))  # fmt: skip
        v_ned = None
        if record.u_m_s is not None and record.v_m_s is not None and record.w_m_s is not None:
            att = np.array([record.roll_rad, record.pitch_rad, record.yaw_rad])
            v_ned = position_rate(att, np.array([record.u_m_s, record.v_m_s, record.w_m_s]))
        speed = float(np.hypot(v_ned[0], v_ned[1])) if v_ned is not None else 0.0
        heading_deg = int(round(math.degrees(record.yaw_rad % (2 * math.pi)))) % 360
        climb = -float(v_ned[2]) if v_ned is not None else 0.0
        self._send(mav.vfr_hud_encode(record.u_m_s or 0.0, speed, heading_deg, 0, -record.depth_m, climb))
        if record.north_m is not None and record.east_m is not None and v_ned is not None:
            down = record.down_m if record.down_m is not None else record.depth_m
            self._send(mav.local_position_ned_encode(t_ms, record.north_m, record.east_m, down,
                                                     *(float(v) for v in v_ned)))  # fmt: skip
        self.stats.telemetry_sets_sent += 1

    def send_status(self, *, running: bool, mppi_ms: float | None = None, cost: float | None = None,
                    critical: bool = False) -> None:  # fmt: skip
        """Our state for the HEARTBEAT (running: armed and ACTIVE; critical: CRITICAL) and, where given, the last
        step's NAMED_VALUE_FLOAT "mppi_ms" and "cost" (non-finite values are not sent)."""
        self._running, self._critical = running, critical
        t_ms = self._time_boot_ms()
        for name, value in (("mppi_ms", mppi_ms), ("cost", cost)):
            if value is not None and math.isfinite(value):
                self._send(self._endpoint.mav.named_value_float_encode(t_ms, name.encode(), float(value)))

    def send_text(self, text: str, severity: int = mavlink2.MAV_SEVERITY_ERROR) -> None:
        """One STATUSTEXT (whitespace collapsed, cut to 50 ASCII characters, others as '?')."""
        self._send(self._endpoint.mav.statustext_encode(severity, _text_bytes(text, STATUSTEXT_MAX_CHARS)))
