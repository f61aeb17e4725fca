"""The message mapping of the link: named physical quantities <-> MAVLink 2 `common` messages, defined once.

Frames: NED world frame (x north, y east, z down); body frame FRD (x forward, y starboard, z down). Actuator signs
as in `runtime.core.actuators`: thrust > 0 forward, elevator > 0 nose up, rudder > 0 nose to starboard.

Board → runtime:
    HEARTBEAT          type SUBMARINE; system_status STANDBY / ACTIVE / CRITICAL (failsafe) / EMERGENCY;
                       custom_mode = sensor profile (0 simulation, 1 field); 1 Hz wall time.
    ATTITUDE           time_boot_ms (board ms); roll, pitch, yaw rad (yaw in [-π, π) on the wire);
                       rollspeed, pitchspeed, yawspeed rad/s (body p, q, r).
    HIGHRES_IMU        time_usec (board µs); x/y/zacc specific force m/s² in body FRD (level at rest: z = −g);
                       x/y/zgyro rad/s; abs_pressure hPa.
    SCALED_PRESSURE    time_boot_ms; press_abs hPa, depth = (p − p_surface) / (ρ g); temperature cdegC.
    ODOMETRY           simulation profile only: time_usec; frame LOCAL_NED x, y, z m; q (w, x, y, z);
                       child frame BODY_FRD vx, vy, vz = u, v, w m/s; roll/pitch/yawspeed rad/s.
    SERVO_OUTPUT_RAW   time_usec (board µs, uint32, wraps after 71 min); each actuator's PWM (µs, through its
                       sign) in servo<channel+1>_raw of the vehicle file, 0 on unused outputs (the built-in
                       vehicle: servo2 elevator, servo3 rudder, servo4 thrust). Sent with each telemetry set
                       and on a change of the board's state, never once per command (a command flood must not
                       multiply the board's output).
    SYS_STATUS         1 Hz: errors_comm CRC errors, drop_rate_comm frame loss c%, errors_count1 rejected
                       commands, errors_count2 clamped, errors_count3 non-finite, errors_count4 failsafe entries.
    AUTOPILOT_VERSION  1 Hz: uid = the board's vehicle fingerprint (`runtime.core.vehicle.Vehicle.fingerprint`, 64
                       bits), so a runtime can refuse to fly a model of another vehicle; 0 when unknown.
    STATUSTEXT         clamped or rejected commands, failsafe entry and exit, faults (rate-limited).
Runtime → board:
    HEARTBEAT          type ONBOARD_CONTROLLER; 1 Hz wall time.
    SET_ACTUATOR_CONTROL_TARGET  group_mlx 0; each actuator normalised to [-1, 1] in controls[channel] of the
                       vehicle file (the built-in vehicle follows PX4's group 0 order: controls[1] elevator,
                       controls[2] rudder, controls[3] thrust); others unused.

The telemetry record keeps yaw in [0, 2π) like the project's state layout (§2.1); the wire uses MAVLink's [-π, π).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from enum import Enum

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from runtime.core.actuators import N_CONTROLS, ActuatorLimits
from runtime.core.vehicle import GRAVITY_M_S2, RHO_SEAWATER_KG_M3

# Depth gauge: absolute pressure p = p_surface + ρ g depth (ρ and g of runtime.core.vehicle).
SURFACE_PRESSURE_PA = 101325.0
WATER_TEMPERATURE_CDEGC = 1500

BOARD_SYSTEM_ID = 1
BOARD_COMPONENT_ID = mavlink2.MAV_COMP_ID_AUTOPILOT1
RUNTIME_SYSTEM_ID = 1
RUNTIME_COMPONENT_ID = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER

# SET_ACTUATOR_CONTROL_TARGET, control group 0 (PX4 order: roll, pitch, yaw, throttle, …).
CONTROL_GROUP = 0  # of N_CONTROLS (runtime.core.actuators: the channels a vehicle file may name)

# SERVO_OUTPUT_RAW channels (1-based as in the message).
SERVO_THRUST, SERVO_ELEVATOR, SERVO_RUDDER = 1, 2, 3

STATUSTEXT_MAX_CHARS = 50
FLOAT32_MAX = 3.4028234663852886e38  # the largest value a MAVLink float field carries
_UINT32 = 2**32


class SensorProfile(Enum):
    """What the board measures; the value travels in HEARTBEAT.custom_mode."""

    SIMULATION = 0  # full state, ODOMETRY with body velocities (the paper's simulation platform)
    FIELD = 1  # INS attitude and rates, depth from pressure, IMU specific force; no linear velocity (§4)
    DVL = 2  # the field profile plus a DVL: LOCAL_POSITION_NED at the DVL's rate, dead-reckoned (sensors.Dvl)


@dataclass(frozen=True)
class ActuatorCommand:
    """A physical actuator command: thrust in N, elevator and rudder in rad (signs as in actuators.py)."""

    thrust: float  # in the vehicle's thrust unit (N or rpm)
    elevator_rad: float
    rudder_rad: float

    def as_tuple(self) -> tuple[float, float, float]:
        return (self.thrust, self.elevator_rad, self.rudder_rad)

    def is_finite(self) -> bool:
        return all(math.isfinite(v) for v in self.as_tuple())


NEUTRAL_COMMAND = ActuatorCommand(0.0, 0.0, 0.0)


@dataclass(frozen=True)
class TelemetryRecord:
    """One telemetry sample of the board, in SI units, stamped with board time.

    Attributes:
        time_boot_ms: board time since the board started, ms (board time runs at --speed times wall time).
        roll_rad, pitch_rad: φ, θ; yaw_rad: ψ in [0, 2π).
        roll_rate_rad_s, pitch_rate_rad_s, yaw_rate_rad_s: p, q, r about the body axes.
        depth_m: z_d, positive down (from absolute pressure on the wire).
        accel_x_m_s2, accel_y_m_s2, accel_z_m_s2: specific force in the body frame (what an accelerometer reads).
        north_m, east_m, down_m, u_m_s, v_m_s, w_m_s: position (NED) and body velocities; simulation profile only,
            None in the field profile.
    """

    time_boot_ms: int
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    roll_rate_rad_s: float
    pitch_rate_rad_s: float
    yaw_rate_rad_s: float
    depth_m: float
    accel_x_m_s2: float
    accel_y_m_s2: float
    accel_z_m_s2: float
    north_m: float | None = None
    east_m: float | None = None
    down_m: float | None = None
    u_m_s: float | None = None
    v_m_s: float | None = None
    w_m_s: float | None = None

    @property
    def board_time_s(self) -> float:
        return self.time_boot_ms / 1000.0

    @property
    def has_velocity(self) -> bool:
        return self.u_m_s is not None


TELEMETRY_FIELDS = tuple(f.name for f in fields(TelemetryRecord))


@dataclass(frozen=True)
class ServoOutput:
    """What the board drives on its PWM outputs (SERVO_OUTPUT_RAW), read back as physical values."""

    time_usec: int
    pwm_us: tuple[int, int, int]
    command: ActuatorCommand


@dataclass(frozen=True)
class BoardReport:
    """The board's own counters as it reports them in SYS_STATUS (uint16, saturating)."""

    crc_errors: int
    frame_loss_percent: float
    rejected_commands: int
    clamped_commands: int
    nonfinite_commands: int
    failsafe_entries: int


class BoardState(Enum):
    """Board state, reported in HEARTBEAT.system_status."""

    STANDBY = mavlink2.MAV_STATE_STANDBY  # no controller has commanded yet; outputs neutral
    ACTIVE = mavlink2.MAV_STATE_ACTIVE  # applying commands
    FAILSAFE = mavlink2.MAV_STATE_CRITICAL  # commands or heartbeat lost; outputs neutral
    EMERGENCY = mavlink2.MAV_STATE_EMERGENCY  # the plant failed (emulator only); outputs neutral


def wrap_pi(angle_rad: float) -> float:
    """Angle in [-π, π)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def wrap_two_pi(angle_rad: float) -> float:
    """Angle in [0, 2π)."""
    return angle_rad % (2.0 * math.pi)


def pressure_hpa_from_depth(depth_m: float) -> float:
    return (SURFACE_PRESSURE_PA + RHO_SEAWATER_KG_M3 * GRAVITY_M_S2 * depth_m) / 100.0


def depth_from_pressure_hpa(pressure_hpa: float) -> float:
    return (pressure_hpa * 100.0 - SURFACE_PRESSURE_PA) / (RHO_SEAWATER_KG_M3 * GRAVITY_M_S2)


def quaternion_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> list[float]:
    """(w, x, y, z) of the ZYX Euler angles (body to NED)."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return [
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ]


def command_to_controls(command: ActuatorCommand, limits: ActuatorLimits) -> list[float]:
    """Physical command -> the 8 normalised controls of SET_ACTUATOR_CONTROL_TARGET, each actuator on its vehicle
    channel (no clamping)."""
    controls = [0.0] * N_CONTROLS
    for channel, value in zip(limits.channels, limits.to_normalised(command.as_tuple()), strict=True):
        controls[channel] = float(value)
    return controls


def controls_to_command(controls: Sequence[float], limits: ActuatorLimits) -> ActuatorCommand:
    """The normalised controls of SET_ACTUATOR_CONTROL_TARGET -> physical command (no clamping; NaN passes)."""
    thrust, elevator, rudder = limits.to_physical([controls[c] for c in limits.channels])
    return ActuatorCommand(float(thrust), float(elevator), float(rudder))


def body_to_ned_rotation(att_rad: np.ndarray) -> np.ndarray:
    """(..., 3) Euler angles φ θ ψ, rad -> (..., 3, 3) rotations, NED = R @ body (Fossen's zyx T1; the link's copy of
    runtime.core.kinematics.rotation_body_to_ned, which firmware_bridge may not import; a test holds them equal)."""
    att = np.asarray(att_rad, dtype=float)
    cf, sf, ct, st = np.cos(att[..., 0]), np.sin(att[..., 0]), np.cos(att[..., 1]), np.sin(att[..., 1])
    cp, sp = np.cos(att[..., 2]), np.sin(att[..., 2])
    rows = [[cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf],
            [sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf],
            [-st, ct * sf, ct * cf]]  # fmt: skip
    return np.stack([np.stack(r, -1) for r in rows], -2)


def body_to_ned(record: TelemetryRecord, v_body: Sequence[float]) -> list[float]:
    """A body-frame velocity in NED with the record's attitude."""
    r = body_to_ned_rotation(np.array([record.roll_rad, record.pitch_rad, record.yaw_rad]))
    return [float(v) for v in r @ np.asarray(v_body, dtype=float)]


def ned_to_body(roll: float, pitch: float, yaw: float, v_ned: Sequence[float]) -> list[float]:
    """A NED velocity in the body frame of the attitude (the transpose of body_to_ned's rotation)."""
    r = body_to_ned_rotation(np.array([roll, pitch, yaw]))
    return [float(v) for v in r.T @ np.asarray(v_ned, dtype=float)]


def encode_telemetry(
    mav: mavlink2.MAVLink, record: TelemetryRecord, profile: SensorProfile
) -> list[mavlink2.MAVLink_message]:
    """The messages of one telemetry set, all stamped with the record's board time."""
    t_ms = record.time_boot_ms
    t_us = t_ms * 1000
    rates = (record.roll_rate_rad_s, record.pitch_rate_rad_s, record.yaw_rate_rad_s)
    pressure_hpa = pressure_hpa_from_depth(record.depth_m)
    imu_fields = 0b111111 | mavlink2.HIGHRES_IMU_UPDATED_ABS_PRESSURE | mavlink2.HIGHRES_IMU_UPDATED_TEMPERATURE
    messages = [
        mav.attitude_encode(
            t_ms % _UINT32, wrap_pi(record.roll_rad), record.pitch_rad, wrap_pi(record.yaw_rad), *rates
        ),
        mav.highres_imu_encode(
            t_us,
            record.accel_x_m_s2,
            record.accel_y_m_s2,
            record.accel_z_m_s2,
            *rates,
            0.0,
            0.0,
            0.0,
            pressure_hpa,
            0.0,
            -record.depth_m,
            WATER_TEMPERATURE_CDEGC / 100.0,
            imu_fields,
        ),
        mav.scaled_pressure_encode(t_ms % _UINT32, pressure_hpa, 0.0, WATER_TEMPERATURE_CDEGC),
    ]
    if profile is SensorProfile.DVL and record.u_m_s is not None:
        # a DVL reading in this set: LOCAL_POSITION_NED as ArduSub sends it with a DVL (its EKF's output: the
        # velocity in NED, the position dead-reckoned in x, y and from the pressure in z), first in the set so that
        # the set's last message completes it; none in a dropout
        v_ned = body_to_ned(record, (record.u_m_s, record.v_m_s or 0.0, record.w_m_s or 0.0))
        messages.insert(0, mav.local_position_ned_encode(t_ms % _UINT32, record.north_m or 0.0, record.east_m or 0.0,
                                                         record.depth_m, *v_ned))  # fmt: skip
    if profile is SensorProfile.SIMULATION:
        if record.u_m_s is None or record.v_m_s is None or record.w_m_s is None:
            raise ValueError("simulation profile telemetry needs u, v, w")
        unknown_covariance = [math.nan] + [0.0] * 20  # MAVLink: NaN in the first element = covariance unknown
        messages.append(
            mav.odometry_encode(
                t_us,
                mavlink2.MAV_FRAME_LOCAL_NED,
                mavlink2.MAV_FRAME_BODY_FRD,
                record.north_m or 0.0,
                record.east_m or 0.0,
                record.down_m if record.down_m is not None else record.depth_m,
                quaternion_from_euler(record.roll_rad, record.pitch_rad, record.yaw_rad),
                record.u_m_s,
                record.v_m_s,
                record.w_m_s,
                *rates,
                unknown_covariance,
                unknown_covariance,
                0,
                mavlink2.MAV_ESTIMATOR_TYPE_UNKNOWN,
                100,
            )
        )
    return messages


DVL_HOLD_S = 1.0  # board s a DVL reading stands for the state (5 readings at 5 Hz); then NaN until the next


class TelemetryAssembler:
    """Collects the messages of one telemetry set (same board time) into a TelemetryRecord.

    A set is complete when ATTITUDE, HIGHRES_IMU and SCALED_PRESSURE (and ODOMETRY in the simulation profile) of
    the same board millisecond have arrived. A set left incomplete when a newer one starts is counted and dropped.
    In the dvl profile a set may open with LOCAL_POSITION_NED (a DVL reading): its velocity, turned into the body
    frame with the set's attitude, and its position are held and carried by the records that follow for up to
    DVL_HOLD_S of board time; after that (a dropout, a lost frame) the records carry NaN there, which the runtime
    counts as bad telemetry and does not act on.
    """

    _BASE = frozenset({"ATTITUDE", "HIGHRES_IMU", "SCALED_PRESSURE"})

    def __init__(self) -> None:
        self.profile: SensorProfile | None = None
        self.incomplete_sets = 0
        self._time_ms: int | None = None
        self._parts: dict[str, mavlink2.MAVLink_message] = {}
        self._dvl: tuple[int, dict[str, float]] | None = None

    def add(self, msg: mavlink2.MAVLink_message) -> TelemetryRecord | None:
        """Feed one message; returns the record when this message completes a set."""
        kind = msg.get_type()
        if kind in ("ATTITUDE", "SCALED_PRESSURE", "LOCAL_POSITION_NED"):
            t_ms = int(msg.time_boot_ms)
        elif kind in ("HIGHRES_IMU", "ODOMETRY"):
            t_ms = int(msg.time_usec) // 1000
        else:
            return None
        if t_ms != self._time_ms:
            if self._parts:
                self.incomplete_sets += 1
            self._time_ms, self._parts = t_ms, {}
        self._parts[kind] = msg
        needed = self._BASE | ({"ODOMETRY"} if self.profile is SensorProfile.SIMULATION else set())
        if self.profile is None or not needed <= self._parts.keys():
            return None
        record = self._record(t_ms)
        self._time_ms, self._parts = None, {}
        return record

    def _record(self, t_ms: int) -> TelemetryRecord:
        att, imu, pres = self._parts["ATTITUDE"], self._parts["HIGHRES_IMU"], self._parts["SCALED_PRESSURE"]
        odo, lpn = self._parts.get("ODOMETRY"), self._parts.get("LOCAL_POSITION_NED")
        extra: dict[str, float] = {}
        if odo is not None:
            extra = {"north_m": odo.x, "east_m": odo.y, "down_m": odo.z, "u_m_s": odo.vx, "v_m_s": odo.vy,
                     "w_m_s": odo.vz}  # fmt: skip
        elif self.profile is SensorProfile.DVL:
            if lpn is not None:
                u, v, w = ned_to_body(att.roll, att.pitch, att.yaw, (lpn.vx, lpn.vy, lpn.vz))
                self._dvl = (t_ms, {"north_m": lpn.x, "east_m": lpn.y, "u_m_s": u, "v_m_s": v, "w_m_s": w})
            fresh = self._dvl is not None and 0 <= t_ms - self._dvl[0] <= 1000 * DVL_HOLD_S
            extra = dict(self._dvl[1]) if fresh and self._dvl is not None else dict.fromkeys(
                ("north_m", "east_m", "u_m_s", "v_m_s", "w_m_s"), math.nan)
            extra["down_m"] = depth_from_pressure_hpa(pres.press_abs)
        return TelemetryRecord(
            time_boot_ms=t_ms,
            roll_rad=att.roll,
            pitch_rad=att.pitch,
            yaw_rad=wrap_two_pi(att.yaw),
            roll_rate_rad_s=att.rollspeed,
            pitch_rate_rad_s=att.pitchspeed,
            yaw_rate_rad_s=att.yawspeed,
            depth_m=depth_from_pressure_hpa(pres.press_abs),
            accel_x_m_s2=imu.xacc,
            accel_y_m_s2=imu.yacc,
            accel_z_m_s2=imu.zacc,
            **extra,
        )


def encode_servo_output(
    mav: mavlink2.MAVLink, time_usec: int, command: ActuatorCommand, limits: ActuatorLimits
) -> mavlink2.MAVLink_servo_output_raw_message:
    """SERVO_OUTPUT_RAW of the driven command: each actuator's PWM in servo<channel+1>_raw, 0 (unused) elsewhere."""
    pwm = [0] * 8
    for channel, value in zip(limits.channels, limits.to_pwm_us(command.as_tuple()), strict=True):
        pwm[channel] = round(float(value))
    return mav.servo_output_raw_encode(time_usec % _UINT32, 0, *pwm)


def decode_servo_output(msg: mavlink2.MAVLink_message, limits: ActuatorLimits) -> ServoOutput:
    raw = [int(getattr(msg, f"servo{i + 1}_raw")) for i in range(8)]
    c_t, c_e, c_r = limits.channels
    pwm = (raw[c_t], raw[c_e], raw[c_r])
    thrust, elevator, rudder = limits.from_pwm_us(pwm)
    return ServoOutput(int(msg.time_usec), pwm, ActuatorCommand(float(thrust), float(elevator), float(rudder)))


def encode_vehicle_id(mav: mavlink2.MAVLink, uid: int) -> mavlink2.MAVLink_autopilot_version_message:
    """AUTOPILOT_VERSION carrying the board's vehicle fingerprint as its uid (64 bits; 0: unknown)."""
    return mav.autopilot_version_encode(mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2, 0, 0, 0, 0, [0] * 8, [0] * 8,
                                        [0] * 8, 0, 0, int(uid) & 0xFFFFFFFFFFFFFFFF)  # fmt: skip


def vehicle_uid(fingerprint: str) -> int:
    """The 64-bit uid of a vehicle fingerprint (16 hex digits)."""
    return int(fingerprint, 16)


def encode_board_report(mav: mavlink2.MAVLink, report: BoardReport) -> mavlink2.MAVLink_message:
    """SYS_STATUS carrying the board's link and command counters (saturated to uint16); load, battery not measured."""

    def u16(value: float) -> int:
        return max(0, min(65535, int(value)))

    sensors = (
        mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO
        | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
        | mavlink2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
        | mavlink2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    )
    return mav.sys_status_encode(
        sensors, sensors, sensors, 0, 65535, -1, -1,
        u16(report.frame_loss_percent * 100), u16(report.crc_errors), u16(report.rejected_commands),
        u16(report.clamped_commands), u16(report.nonfinite_commands), u16(report.failsafe_entries),
    )  # fmt: skip


def decode_board_report(msg: mavlink2.MAVLink_message) -> BoardReport:
    return BoardReport(
        crc_errors=int(msg.errors_comm),
        frame_loss_percent=msg.drop_rate_comm / 100.0,
        rejected_commands=int(msg.errors_count1),
        clamped_commands=int(msg.errors_count2),
        nonfinite_commands=int(msg.errors_count3),
        failsafe_entries=int(msg.errors_count4),
    )


def statustext_bytes(text: str) -> bytes:
    """The text field of a STATUSTEXT. Raises ValueError for a text over 50 characters or not ASCII: a text cut
    mid-word on the wire is worse than a short one, so every text the board sends is written to fit."""
    if len(text) > STATUSTEXT_MAX_CHARS or not text.isascii():
        raise ValueError(f"STATUSTEXT {text!r}: {len(text)} characters, expected at most 50 ASCII")
    return text.encode("ascii")


def out_of_wire_range(record: TelemetryRecord) -> list[str]:
    """Names of the record's quantities that telemetry cannot carry: not finite, or beyond float32 (MAVLink's float
    fields) as sent, depth also as the absolute pressure it is sent as."""

    def fits(value: float) -> bool:
        return math.isfinite(value) and abs(value) <= FLOAT32_MAX

    bad = [
        name
        for name in TELEMETRY_FIELDS[1:]  # all but time_boot_ms
        if (value := getattr(record, name)) is not None and not fits(value)
    ]
    if "depth_m" not in bad and not fits(pressure_hpa_from_depth(record.depth_m)):
        bad.append("depth_m")
    return bad
