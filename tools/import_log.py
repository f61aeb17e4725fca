"""auv-import: turn flight logs (MAVLink .tlog, or CSV from other autopilots) into a training dataset.

    auv-import flight.tlog more.tlog --vehicle my_auv.toml --out out/data/flight.npz
    auv-import log.csv --format csv --vehicle remus100 --out out/data/flight.npz --min-segment 30 --val 0

The profile follows what the logs hold (`--profile auto`): body velocities (a DVL's: LOCAL_POSITION_NED or
ODOMETRY in a tlog, u_m_s, v_m_s, w_m_s in a CSV) make a dvl-profile dataset, which the 6dof variant trains on;
without them, the field profile (attitude variant).

A log is read on the board's clock (ATTITUDE.time_boot_ms; a CSV's t_s), cut into segments where the flight is not
fit to learn from (telemetry gaps, board restarts, clock jumps, failsafe or standby, mode changes, commands missing
for more than 2 dt, dropped samples), resampled to the model's dt with the field dataset's anti-alias filter
(`line_fit`), cut into trajectories of one common length, and split into train / val / test by segment. The
header's `import` record names the sources (with SHA-256), the segments and what was dropped and why. The CSV
schema, the rules and the header record: docs/import.md.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import math
import struct
import sys
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from firmware_bridge.messages import BoardState, body_to_ned_rotation, depth_from_pressure_hpa, vehicle_uid
from runtime.core.cli import (
    OneLineParser,
    atomic_output,
    check_output_file,
    first_paragraph,
    float_arg,
    int_arg,
    run_main,
)
from runtime.core.dataset import SPLITS, SURFACE_TOLERANCE_M, Dataset, make_dataset, save_dataset
from runtime.core.kinematics import wrap_pi
from runtime.core.vehicle import Vehicle, load_vehicle
from tools.board_emulator import TRUTH_COLUMNS

FORMATS = ("tlog", "csv")
MAX_RATE_RAD_S = 2 * math.pi  # a turn a second: more than a hull of this class turns, what a glitching gyro reads
ANGLE_TOL_RAD = 1e-6  # ±π and ±π/2 pass the wire as float32
NORMALISED_TOL = 1e-6  # a command of ±1 passes the wire as float32
PWM_TOL_US = 1.0  # PWM is sent in whole µs
PWM_REFUSE_SHARE = 0.01  # more SERVO_OUTPUT_RAW than this outside the vehicle's PWM range: another vehicle's mapping
MIN_FIT_POINTS = 3
SERVO_WRAP_S = 2**32 / 1e6  # SERVO_OUTPUT_RAW.time_usec is a uint32
CSV_COLUMNS = ("t_s", "roll_rad", "pitch_rad", "yaw_rad", "p_rad_s", "q_rad_s", "r_rad_s", "depth_m", "thrust_<unit>",
               "elevator_rad", "rudder_rad")  # fmt: skip
CSV_OPTIONAL = ("elevator_pos_rad", "rudder_pos_rad", "ok", "mode")
CSV_VELOCITY = ("u_m_s", "v_m_s", "w_m_s")  # body velocities (a DVL's): all three or none
CSV_POSITION = ("x_m", "y_m")  # north, east, m (optional with the velocities; else dead-reckoned)
PROFILES = ("auto", "field", "dvl")
MAX_SPEED_M_S = 10.0  # a body velocity beyond this is a glitch, not an AUV of this class
SPEED_FOR_FRAME_CHECK_M_S = 0.2  # the frame check needs the vehicle moving: below this mean speed it passes
SPLIT_RULE = ("by segment: numpy default_rng(seed).permutation of the kept segments; the first --val go to val, the "
              "next --test to test, the rest to train; every trajectory cut from a segment goes where its segment goes")

_WANTED = frozenset(getattr(mavlink2, f"MAVLINK_MSG_ID_{name}") for name in (
    "ATTITUDE", "HIGHRES_IMU", "SCALED_PRESSURE", "ODOMETRY", "LOCAL_POSITION_NED", "SERVO_OUTPUT_RAW", "HEARTBEAT",
    "SET_ACTUATOR_CONTROL_TARGET", "AUTOPILOT_VERSION"))  # fmt: skip
_PRESSURE_UPDATED = mavlink2.HIGHRES_IMU_UPDATED_ABS_PRESSURE
_NOT_THE_VEHICLE = frozenset({mavlink2.MAV_TYPE_GCS, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER})


class FlightLogError(ValueError):
    """A flight log that cannot be imported (unreadable, of another format, missing a stream, of another vehicle's
    channel mapping, too little flight in it); the message names the file and what is wrong."""


@dataclass
class SourceReport:
    """What one log held and what the import did with it: counts by reason, and one-line notes."""

    path: Path
    format: str
    sha256: str
    frames: Counter[str] = field(default_factory=Counter)  # tlog frames / CSV rows, by kind
    samples: Counter[str] = field(default_factory=Counter)  # samples dropped, by reason
    cuts: Counter[str] = field(default_factory=Counter)  # places a segment was cut, by reason
    readings: Counter[str] = field(default_factory=Counter)  # good readings kept, by stream (the DVL's)
    notes: list[str] = field(default_factory=list)

    def note(self, text: str) -> None:
        self.notes.append(f"{self.path.name}: {text}")


@dataclass
class RawRun:
    """One stretch of a log on one continuous board clock, as read (bad samples still in); times in board s.

    Attributes:
        t_att, att: (n,), (n, 6) φ θ ψ (rad) and p q r (rad/s), the attitude and the gyro.
        t_depth, depth: (m,), (m,) depth, m, positive down.
        t_cmd, cmd: (c,), (c, 3) commands sent, physical (thrust in the vehicle's unit, fins rad).
        t_fins, fins: (f,), (f, 2) fin positions driven (elevator, rudder), rad; None where the log has none.
        states: (t, None when active else why not, mode) at each state report; None where the log has none.
        t_vel, vel: (v,), (v, 3) body velocities u, v, w (m/s), a DVL's; None where the log has none.
        pos: (v, 2) north, east (m) at t_vel (the autopilot's dead reckoning); None where the log has none.
    """

    t_att: np.ndarray
    att: np.ndarray
    t_depth: np.ndarray
    depth: np.ndarray
    t_cmd: np.ndarray
    cmd: np.ndarray
    t_fins: np.ndarray | None = None
    fins: np.ndarray | None = None
    states: list[tuple[float, str | None, int]] | None = None
    t_vel: np.ndarray | None = None
    vel: np.ndarray | None = None
    pos: np.ndarray | None = None
    vel_error: str | None = None  # why the log's velocities cannot be used (a frame neither body nor NED)


@dataclass(frozen=True)
class Segment:
    """A stretch fit to learn from, resampled: arrays of the field or dvl profile without the trajectory axis
    (`t_board`: the samples' board times, to look the truth up)."""

    source: int
    run: int
    t_start_board_s: float
    arrays: dict[str, np.ndarray]
    t_board: np.ndarray

    @property
    def n(self) -> int:
        return int(self.arrays["t"].shape[0])


# the anti-alias filter


def line_fit(t: np.ndarray, y: np.ndarray, t_k: np.ndarray, half_window_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Resample readings through the field dataset's anti-alias filter (`tools.datagen._field_measurements`).

    Each sample is the value at t_k of the least-squares line through the readings within t_k ± half_window_s, and
    the line's slope is the derivative there. With a 20 Hz gyro and half_window_s = dt/2 = 0.5 s that is the mean of
    21 readings (white noise's σ over √21, where picking single readings would alias it in whole) and their
    regression slope. Near the ends of the readings the window is one-sided (auv-import's segments start half
    a window in). Where it holds fewer than 3 readings (a log sampled at about the model's rate), the 3 readings
    nearest t_k are fitted instead.

    Args:
        t: (n,) reading times, s, increasing, n >= 1.
        y: (n, c) readings.
        t_k: (m,) sample times, s.
        half_window_s: half the window, s.

    Returns:
        (m, c) values at t_k and (m, c) slopes (unit of y per s).
    """
    eps = 1e-9 * max(1.0, half_window_s)
    lo = np.searchsorted(t, t_k - half_window_s - eps, "left")
    hi = np.searchsorted(t, t_k + half_window_s + eps, "right")
    value = np.empty((t_k.size, y.shape[1]))
    slope = np.zeros_like(value)
    for k, (a, b) in enumerate(zip(lo, hi, strict=True)):
        idx: slice | np.ndarray = slice(a, b)
        if b - a < MIN_FIT_POINTS:
            near = np.arange(max(0, a - MIN_FIT_POINTS), min(t.size, b + MIN_FIT_POINTS))
            idx = np.sort(near[np.argsort(np.abs(t[near] - t_k[k]), kind="stable")[:MIN_FIT_POINTS]])
        tau, window = t[idx] - t_k[k], y[idx]
        centred = tau - tau.mean()
        if (denom := float(centred @ centred)) > 0:
            slope[k] = centred @ window / denom
        value[k] = window.mean(0) - slope[k] * tau.mean()  # the fitted line at t_k
    return value, slope


# reading a tlog


def check_board_vehicle(msgs: list[tuple[float, Any]], path: Path, vehicle: Vehicle) -> None:
    """FlightLogError when the board that flew the log announced (AUTOPILOT_VERSION uid, as `auv-board` does)
    another vehicle than --vehicle: its commands would be rescaled to the wrong ranges. Logs without it pass."""
    ours = vehicle_uid(vehicle.fingerprint())
    for _, m in msgs:
        if m.get_type() == "AUTOPILOT_VERSION" and m.uid not in (0, ours):
            raise FlightLogError(f"{path}: flown by a board set for another vehicle (fingerprint {m.uid:016x}) than "
                                 f"--vehicle {vehicle.name} ({vehicle.fingerprint()})")  # fmt: skip


def read_tlog(path: Path, report: SourceReport) -> list[tuple[float, Any]]:
    """The messages that matter here, in file order, as (log time s, message), decoded as MAVLink 2 `common`.

    The file is a sequence of records, an 8-byte big-endian µs timestamp and one raw frame (firmware_bridge/tlog.py).
    Counted in report.frames: whole frames; frames of message ids `common` does not define (another dialect, skipped);
    corrupt frames (bad CRC or length); bytes between records that frame nothing (skipped until a good frame);
    a last record cut short (truncated file). pymavlink's own log reader is not used: its dialect is process-wide,
    and it skips unknown message ids and a cut last frame without a count.
    """
    data = path.read_bytes()
    mav = mavlink2.MAVLink(None)
    out: list[tuple[float, Any]] = []
    n, off, synced = len(data), 0, True
    while off < n:
        head = 8 + (10 if off + 8 < n and data[off + 8] == mavlink2.PROTOCOL_MARKER_V2 else 6)
        if off + head > n:
            report.frames["truncated"] += 1
            report.frames["truncated bytes"] += n - off
            break
        magic, plen = data[off + 8], data[off + 9]
        if magic == mavlink2.PROTOCOL_MARKER_V2:
            size = 10 + plen + 2 + (mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN if data[off + 10] & 1 else 0)
            msgid = data[off + 15] | data[off + 16] << 8 | data[off + 17] << 16
        elif magic == mavlink2.PROTOCOL_MARKER_V1:
            size, msgid = 6 + plen + 2, data[off + 13]
        else:
            synced = False
            report.frames["bytes skipped"] += 1
            off += 1
            continue
        if off + 8 + size > n:
            report.frames["truncated"] += 1
            report.frames["truncated bytes"] += n - off
            break
        frame = bytearray(data[off + 8 : off + 8 + size])
        known = msgid in mavlink2.mavlink_map
        msg = None
        if known and (msgid in _WANTED or not synced):
            try:
                msg = mav.decode(frame)
            except mavlink2.MAVError:
                msg = None
        if not synced and msg is None:  # between records: move on byte by byte until a frame checks out
            report.frames["bytes skipped"] += 1
            off += 1
            continue
        synced = True
        report.frames["whole"] += 1
        if not known:
            report.frames["not common dialect"] += 1
        elif msgid in _WANTED and msg is None:
            report.frames["corrupt"] += 1
        elif msgid in _WANTED:
            out.append((struct.unpack_from(">Q", data, off)[0] * 1e-6, msg))
        off += 8 + size
    if not report.frames["whole"]:
        raise FlightLogError(f"{path}: not a MAVLink telemetry log (.tlog): no whole frame in {n} bytes")
    f = report.frames
    if f["truncated"]:
        report.note(f"the last record is cut short ({f['truncated bytes']} bytes): dropped")
    if f["not common dialect"]:
        report.note(f"{f['not common dialect']} frames of message ids the MAVLink common dialect does not define: "
                    "skipped")  # fmt: skip
    if f["corrupt"]:
        report.note(f"{f['corrupt']} corrupt frames (CRC or length): skipped")
    if f["bytes skipped"]:
        report.note(f"{f['bytes skipped']} bytes between records that frame nothing: skipped")
    return out


def _tlog_runs(msgs: list[tuple[float, Any]], path: Path, vehicle: Vehicle, dt: float,
               report: SourceReport) -> list[RawRun]:  # fmt: skip
    """The board's streams of a tlog in board time, split into runs at restarts, gaps and clock jumps."""
    att_all = [(i, lt, m) for i, (lt, m) in enumerate(msgs) if m.get_type() == "ATTITUDE"]
    if not att_all:
        other = report.frames["not common dialect"]
        raise FlightLogError(f"{path}: no ATTITUDE message (the attitude and gyro rates), so nothing to import"
                             + (f"; {other} frames are not of the MAVLink common dialect" if other else ""))
    sources = Counter((m.get_srcSystem(), m.get_srcComponent()) for _, _, m in att_all)
    src = sources.most_common(1)[0][0]
    if len(sources) > 1:
        report.frames["ATTITUDE of other sources"] = sum(sources.values()) - sources[src]
        report.note(f"ATTITUDE from {len(sources)} sources: the vehicle is taken to be {src[0]}:{src[1]}, the "
                    f"most frequent; {report.frames['ATTITUDE of other sources']} others skipped")  # fmt: skip

    def from_vehicle(m: Any) -> bool:
        return bool((m.get_srcSystem(), m.get_srcComponent()) == src)

    att = [(i, lt, m) for i, lt, m in att_all if from_vehicle(m)]
    pos = np.array([i for i, _, _ in att])
    lt = np.array([t for _, t, _ in att])
    bt = np.array([m.time_boot_ms for _, _, m in att], dtype=float) / 1000.0
    values = np.array([[m.roll, m.pitch, m.yaw, m.rollspeed, m.pitchspeed, m.yawspeed] for _, _, m in att], float)

    # runs of the board clock: speed = board s per log s, to tell a gap (the log's clock ran too) from a jump
    db, dl = np.diff(bt), np.diff(lt)
    steady = (db > 0) & (db <= 2 * dt) & (dl > 0)
    speed = float(db[steady].sum() / dl[steady].sum()) if steady.any() else 1.0
    keep = np.ones(bt.size, dtype=bool)
    run_of = np.zeros(bt.size, dtype=int)
    last, run = 0, 0
    for i in range(1, bt.size):
        step = bt[i] - bt[last]
        if step == 0:
            keep[i] = False
            if np.array_equal(values[i], values[last]):  # a lockstep board re-sends a tick's telemetry as it waits
                report.frames["ATTITUDE re-sent unchanged"] += 1
            else:
                report.samples["ATTITUDE repeating a board time"] += 1
            continue
        reason = None
        if step < 0:
            reason = "board restart"
        elif step > 2 * dt:
            reason = "gap" if (lt[i] - lt[last]) * speed >= step / 2 else "clock jump"
        if reason:
            run += 1
            report.cuts[reason] += 1
            report.note(f"{reason} at board time {bt[last]:.2f} s -> {bt[i]:.2f} s: segment cut")
        run_of[i], last = run, i
    if (dl < 0).any():
        report.note(f"the log's clock steps back {int((dl < 0).sum())} times: board time used throughout")
    pos, lt, bt, values, run_of = pos[keep], lt[keep], bt[keep], values[keep], run_of[keep]

    def candidates(i: int, t_log: float) -> list[tuple[int, float, float, float]]:
        """(run, board time, the earliest and latest board time) a message at file position i may belong to: by
        file order between the ATTITUDE around it, at its log time (interpolated; past a run's end or before its
        start extrapolated at the log's speed). Past the end (before the start) the board time lies anywhere from
        the run's last (first) ATTITUDE to the extrapolation: a lockstep board's clock stands while it waits."""
        k = int(np.searchsorted(pos, i))
        out = []
        if k > 0:
            p = k - 1
            if k < pos.size and run_of[k] == run_of[p] and lt[k] > lt[p]:
                w = min(1.0, max(0.0, (t_log - lt[p]) / (lt[k] - lt[p])))
                t = bt[p] + w * (bt[k] - bt[p])
                out.append((int(run_of[p]), t, t, t))
            else:
                t = bt[p] + max(0.0, t_log - lt[p]) * speed
                out.append((int(run_of[p]), t, bt[p], t))
        if k < pos.size and (k == 0 or run_of[k] != run_of[k - 1]):
            t = bt[k] - max(0.0, lt[k] - t_log) * speed
            out.append((int(run_of[k]), t, t, bt[k]))
        return out

    n_runs = run + 1
    streams: dict[str, list[list[tuple[float, Any]]]] = {
        k: [[] for _ in range(n_runs)] for k in ("SCALED_PRESSURE", "HIGHRES_IMU", "ODOMETRY", "LOCAL_POSITION_NED",
                                                   "SERVO_OUTPUT_RAW", "HEARTBEAT",
                                                   "SET_ACTUATOR_CONTROL_TARGET")}  # fmt: skip
    for i, (t_log, m) in enumerate(msgs):
        kind = m.get_type()
        if kind == "ATTITUDE":
            continue
        if kind == "SET_ACTUATOR_CONTROL_TARGET":
            if m.target_system != src[0] or m.target_component not in (src[1], 0) or m.group_mlx != 0:
                report.frames["commands to another target or control group"] += 1
                continue
        elif not from_vehicle(m) or (kind == "HEARTBEAT" and m.type in _NOT_THE_VEHICLE):
            continue
        cand = candidates(i, t_log)
        stamp = None
        if kind in ("SCALED_PRESSURE", "LOCAL_POSITION_NED"):
            stamp = m.time_boot_ms / 1000.0
        elif kind in ("HIGHRES_IMU", "ODOMETRY", "SERVO_OUTPUT_RAW"):
            stamp = m.time_usec / 1e6
        if stamp is None:
            r, t, _, _ = cand[0]
        else:  # the board's own stamp, where it agrees with the board clock around the message
            fits = []
            for r, t, lo, hi in cand:
                s = stamp + (round((t - stamp) / SERVO_WRAP_S) * SERVO_WRAP_S if kind == "SERVO_OUTPUT_RAW" else 0.0)
                if lo - 2 * dt <= s <= hi + 2 * dt:
                    fits.append((r, s))
            if not fits:
                report.samples[f"{kind} off the board clock"] += 1
                continue
            r, t = fits[0]
        streams[kind][r].append((t, m))

    limits = vehicle.actuators
    has = {k: any(v) for k, v in streams.items()}
    if not has["SET_ACTUATOR_CONTROL_TARGET"]:
        raise FlightLogError(f"{path}: no SET_ACTUATOR_CONTROL_TARGET to the vehicle {src[0]}:{src[1]} (the "
                             "commands, the dataset's action), so nothing to import")  # fmt: skip
    if has["SCALED_PRESSURE"]:
        depth_kind = "SCALED_PRESSURE"
    elif any(m.fields_updated & _PRESSURE_UPDATED for s in streams["HIGHRES_IMU"] for _, m in s):
        depth_kind = "HIGHRES_IMU"
        report.note("no SCALED_PRESSURE: depth from HIGHRES_IMU.abs_pressure")
    elif has["ODOMETRY"]:
        depth_kind = "ODOMETRY"
        report.note("no SCALED_PRESSURE or HIGHRES_IMU pressure: depth from ODOMETRY.z")
    else:
        raise FlightLogError(f"{path}: no SCALED_PRESSURE, HIGHRES_IMU pressure or ODOMETRY (the depth), so nothing "
                             "to import")  # fmt: skip
    velocity_kind = ("LOCAL_POSITION_NED" if has["LOCAL_POSITION_NED"] else "ODOMETRY" if has["ODOMETRY"]
                     else None)  # fmt: skip
    if has["LOCAL_POSITION_NED"] and has["ODOMETRY"]:
        report.note("LOCAL_POSITION_NED and ODOMETRY: velocities from LOCAL_POSITION_NED")
    if not has["SERVO_OUTPUT_RAW"]:
        report.note("no SERVO_OUTPUT_RAW: fin positions taken from the commands")
    else:
        _check_channels([m for s in streams["SERVO_OUTPUT_RAW"] for _, m in s], path, vehicle)
    if not has["HEARTBEAT"]:
        report.note("no HEARTBEAT from the vehicle: its state taken as active wherever commands arrive")
    pwm = np.array([a.pwm_us for a in limits.actuators])

    def depth_of(m: Any) -> float:
        if depth_kind == "SCALED_PRESSURE":
            return float(depth_from_pressure_hpa(m.press_abs))
        if depth_kind == "HIGHRES_IMU":
            updated = m.fields_updated & _PRESSURE_UPDATED
            return float(depth_from_pressure_hpa(m.abs_pressure)) if updated else math.nan
        return float(m.z) if m.frame_id == mavlink2.MAV_FRAME_LOCAL_NED else math.nan

    runs = []
    for r in range(n_runs):
        sel = run_of == r
        dep = [(t, depth_of(m)) for t, m in streams[depth_kind][r]]
        cmd = [(t, limits.to_physical([m.controls[c] for c in limits.channels]))
               for t, m in streams["SET_ACTUATOR_CONTROL_TARGET"][r]]  # fmt: skip
        raw = run_fins = None
        if has["SERVO_OUTPUT_RAW"]:
            raw = np.array([[t] + [getattr(m, f"servo{c + 1}_raw") for c in limits.channels]
                            for t, m in streams["SERVO_OUTPUT_RAW"][r]], float).reshape(-1, 4)  # fmt: skip
            # a PWM outside the vehicle's range (beyond the rounding) reads as a fin position outside its range,
            # which run_segments drops and counts
            lo, hi = pwm[:, 0], pwm[:, 2]
            near = (raw[:, 1:] >= lo - PWM_TOL_US) & (raw[:, 1:] <= hi + PWM_TOL_US)
            run_fins = limits.from_pwm_us(np.where(near, np.clip(raw[:, 1:], lo, hi), raw[:, 1:]))[:, 1:3]
        states = None
        if has["HEARTBEAT"]:
            states = [(t, None if m.system_status == mavlink2.MAV_STATE_ACTIVE else _state_name(m.system_status),
                       int(m.custom_mode)) for t, m in streams["HEARTBEAT"][r]]  # fmt: skip
        try:
            t_vel, vel, pos = _tlog_velocities(streams, r, bt[sel], values[sel], path, velocity_kind)
            vel_error = None
        except FlightLogError as exc:  # refused only where the dvl profile needs the velocities
            t_vel = vel = pos = None
            vel_error = str(exc)
        runs.append(RawRun(
            t_att=bt[sel], att=values[sel],
            t_depth=np.array([t for t, _ in dep]), depth=np.array([d for _, d in dep]),
            t_cmd=np.array([t for t, _ in cmd]), cmd=np.array([c for _, c in cmd]).reshape(-1, 3),
            t_fins=None if raw is None else raw[:, 0], fins=run_fins, states=states,
            t_vel=t_vel, vel=vel, pos=pos, vel_error=vel_error,
        ))  # fmt: skip
    return runs


_BODY_FRAMES = {mavlink2.MAV_FRAME_BODY_FRD: "BODY_FRD", mavlink2.MAV_FRAME_BODY_NED: "BODY_NED"}
_NED_FRAMES = {mavlink2.MAV_FRAME_LOCAL_NED: "LOCAL_NED"}


Velocities = tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]


def _tlog_velocities(streams: dict[str, list[list[tuple[float, Any]]]], r: int, t_att: np.ndarray, att: np.ndarray,
                     path: Path, kind: str | None) -> Velocities:  # fmt: skip
    """The body velocities (and north, east) of run r from LOCAL_POSITION_NED (NED: turned into the body frame with
    the attitude interpolated at each stamp, as the board rotated them out) or ODOMETRY (velocities in its
    child frame: a body frame as they are, LOCAL_NED turned); (None, None, None) where the log has neither."""
    if kind is None:
        return None, None, None
    rows = streams[kind][r]
    if not rows:
        return np.zeros(0), np.zeros((0, 3)), np.zeros((0, 2))
    t = np.array([tt for tt, _ in rows])
    pos = np.array([[m.x, m.y] for _, m in rows], float)
    v = np.array([[m.vx, m.vy, m.vz] for _, m in rows], float)
    ned = np.ones(t.size, dtype=bool)
    if kind == "ODOMETRY":
        frames = Counter(int(m.child_frame_id) for _, m in rows)
        for frame in frames:
            if frame not in _BODY_FRAMES and frame not in _NED_FRAMES:
                raise FlightLogError(f"{path}: ODOMETRY velocities in frame {frame} (child_frame_id): expected a body "
                                     f"frame (BODY_FRD {mavlink2.MAV_FRAME_BODY_FRD}) or LOCAL_NED "
                                     f"({mavlink2.MAV_FRAME_LOCAL_NED})")  # fmt: skip
        ned = np.array([int(m.child_frame_id) in _NED_FRAMES for _, m in rows])
        pos[np.array([int(m.frame_id) not in _NED_FRAMES for _, m in rows])] = math.nan
    if ned.any() and t_att.size:
        yaw = np.unwrap(att[:, 2])
        angles = np.stack([np.interp(t[ned], t_att, att[:, 0]), np.interp(t[ned], t_att, att[:, 1]),
                           np.interp(t[ned], t_att, yaw)], 1)  # fmt: skip
        v[ned] = np.einsum("nji,nj->ni", body_to_ned_rotation(angles), v[ned])  # R^T v: NED -> body
    elif ned.any():
        v[ned] = math.nan
    return t, v, pos


def _state_name(system_status: int) -> str:
    try:
        return BoardState(system_status).name.lower()
    except ValueError:
        return f"system_status {system_status}"


def _check_channels(servo: list[Any], path: Path, vehicle: Vehicle) -> None:
    """Refuse a log whose SERVO_OUTPUT_RAW does not fit the vehicle file's channels and PWM ranges."""
    raw = np.array([[getattr(m, f"servo{i + 1}_raw") for i in range(8)] for m in servo], float)
    driven = [f"servo{i + 1}_raw" for i in np.flatnonzero((raw > 0).any(0))]
    for act in vehicle.actuators.actuators:
        col = raw[:, act.channel]
        lo, _, hi = act.pwm_us
        share = float(((col < lo - PWM_TOL_US) | (col > hi + PWM_TOL_US)).mean())
        if share <= PWM_REFUSE_SHARE:
            continue
        name = f"servo{act.channel + 1}_raw ({act.name}, channel {act.channel} of {vehicle.name})"
        if not col.any():
            raise FlightLogError(f"{path}: SERVO_OUTPUT_RAW never drives {name}; it drives "
                                 f"{', '.join(driven) or 'no channel'}: a log of another vehicle's channel mapping?")
        raise FlightLogError(f"{path}: SERVO_OUTPUT_RAW {name}: PWM {col.min():.0f}..{col.max():.0f} µs, outside the "
                             f"vehicle's {lo:.0f}..{hi:.0f} µs in {100 * share:.0f} % of messages: a log of another "
                             "vehicle's channel mapping or PWM range?")  # fmt: skip


# reading a CSV


def read_csv(path: Path, vehicle: Vehicle, dt: float, report: SourceReport) -> list[RawRun]:
    """A CSV log (schema in docs/import.md) split into runs at time going back (restart) and gaps over 2 dt."""
    thrust_col = f"thrust_{vehicle.actuators.thrust.unit.lower()}"
    required = [thrust_col if c == "thrust_<unit>" else c for c in CSV_COLUMNS]
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            lines = [(no, row) for no, row in enumerate(csv.reader(fh), 1)
                     if row and not row[0].lstrip().startswith("#")]  # fmt: skip
    except (UnicodeDecodeError, csv.Error) as exc:
        raise FlightLogError(f"{path}: not a CSV text file ({exc})") from None
    if not lines:
        raise FlightLogError(f"{path}: empty (expected a header row: {', '.join(required)})")
    header = [h.strip().lower() for h in lines[0][1]]
    for name in required:
        if name not in header:
            other = [h for h in header if h.startswith("thrust_")]
            if name == thrust_col and other:
                raise FlightLogError(f"{path}: column {other[0]}: the vehicle's thrust is in "
                                     f"{vehicle.actuators.thrust.unit}, so expected {thrust_col}")  # fmt: skip
            raise FlightLogError(f"{path}: no column {name} (the columns: {', '.join(required)}; docs/import.md)")
    pos_cols = [c in header for c in CSV_OPTIONAL[:2]]
    if any(pos_cols) and not all(pos_cols):
        raise FlightLogError(f"{path}: elevator_pos_rad and rudder_pos_rad come together (or neither)")
    for group, what in ((CSV_VELOCITY, "the body velocities"), (CSV_POSITION, "north and east")):
        present = [c in header for c in group]
        if any(present) and not all(present):
            missing = next(c for c, p in zip(group, present, strict=True) if not p)
            raise FlightLogError(f"{path}: no column {missing}: {', '.join(group)} come together ({what}; "
                                 "docs/import.md)")  # fmt: skip
    if CSV_POSITION[0] in header and CSV_VELOCITY[0] not in header:
        raise FlightLogError(f"{path}: columns x_m, y_m without u_m_s, v_m_s, w_m_s: the position comes with the "
                             "velocities (docs/import.md)")  # fmt: skip
    has_vel, has_pos = CSV_VELOCITY[0] in header, CSV_POSITION[0] in header
    cols = [c for c in (*required, *CSV_OPTIONAL, *CSV_VELOCITY, *CSV_POSITION) if c in header]
    index = [header.index(c) for c in cols]
    table = np.empty((len(lines) - 1, len(cols)))
    for r, (no, row) in enumerate(lines[1:]):
        if len(row) != len(header):
            raise FlightLogError(f"{path} line {no}: {len(row)} fields, the header has {len(header)}")
        for j, (c, i) in enumerate(zip(cols, index, strict=True)):
            cell = row[i].strip()
            try:
                table[r, j] = float(cell) if cell else math.nan
            except ValueError:
                raise FlightLogError(f"{path} line {no}: column {c}: {cell!r} is not a number") from None
    report.frames["rows"] = table.shape[0]
    col = {c: table[:, j] for j, c in enumerate(cols)}
    t = col["t_s"]
    bad_t = ~np.isfinite(t)
    report.samples["row with no finite t_s"] += int(bad_t.sum())
    # each row with no time ends a run: nothing is known between its neighbours
    run_of = np.cumsum(bad_t)
    steps = np.diff(t)
    for k in np.flatnonzero(np.isfinite(steps) & ((steps < 0) | (steps > 2 * dt))):
        reason = "board restart" if steps[k] < 0 else "gap"
        run_of[k + 1 :] += 1
        report.cuts[reason] += 1
        report.note(f"{reason} at t_s {t[k]:.3f} -> {t[k + 1]:.3f}: segment cut")
    if bad_t.any():
        report.cuts["row with no finite t_s"] += int(bad_t.sum())
    ok_steps = steps[np.isfinite(steps) & (steps > 0) & (steps <= 2 * dt)]
    if ok_steps.size and float(np.median(ok_steps)) > dt * (1 + 1e-6):
        raise FlightLogError(f"{path}: rows every {float(np.median(ok_steps)):g} s (median), fewer than one per "
                             f"--dt {dt:g} s: the import needs a sample rate at least the model's")  # fmt: skip
    keep = ~bad_t
    keep[1:] &= ~(steps == 0)
    report.samples["row repeating a t_s"] += int((steps == 0).sum())
    runs = []
    for r in np.unique(run_of[keep]):
        sel = keep & (run_of == r)
        ts = t[sel]
        att = np.stack([col[c][sel] for c in CSV_COLUMNS[1:7]], 1)
        cmd = np.stack([col[thrust_col][sel], col["elevator_rad"][sel], col["rudder_rad"][sel]], 1)
        fins = np.stack([col["elevator_pos_rad"][sel], col["rudder_pos_rad"][sel]], 1) if all(pos_cols) else None
        states: list[tuple[float, str | None, int]] | None = None
        if "ok" in col or "mode" in col:
            ok = col["ok"][sel] if "ok" in col else np.ones(ts.size)
            mode = col["mode"][sel] if "mode" in col else np.zeros(ts.size)
            states = []
            for i in range(ts.size):
                state = (float(ts[i]), None if ok[i] != 0 and np.isfinite(ok[i]) else "ok = 0",
                         int(mode[i]) if np.isfinite(mode[i]) else -1)  # fmt: skip
                if not states or state[1:] != states[-1][1:]:
                    states.append(state)
        vel = np.stack([col[c][sel] for c in CSV_VELOCITY], 1) if has_vel else None
        pos = np.stack([col[c][sel] for c in CSV_POSITION], 1) if has_pos else None
        if vel is not None and pos is None:
            pos = np.full((ts.size, 2), math.nan)
        runs.append(RawRun(ts, att, ts, col["depth_m"][sel], ts, cmd, ts if fins is not None else None, fins, states,
                           ts if vel is not None else None, vel, pos))  # fmt: skip
    if not all(pos_cols):
        report.note("no elevator_pos_rad / rudder_pos_rad: fin positions taken from the commands")
    return runs


# validation and segments


def _first_reason(checks: Sequence[tuple[str, np.ndarray]], n: int) -> np.ndarray:
    """(n,) the first failing check's name per sample, "" where all pass."""
    reason = np.full(n, "", dtype=object)
    for name, bad in checks:
        reason[(reason == "") & bad] = name
    return reason


def _screen(t: np.ndarray, checks: Sequence[tuple[str, np.ndarray]], report: SourceReport,
            held: bool = False) -> tuple[np.ndarray, list[tuple[float, float, str]]]:  # fmt: skip
    """The good samples' mask, and the stretches dropped samples leave unknown: from the good sample before to the
    good one after (from the dropped sample itself for a held stream: the command before holds until it)."""
    reason = _first_reason(checks, t.size)
    good = reason == ""
    report.samples.update(Counter(str(r) for r in reason[~good]))
    t_good = t[good]
    gaps = []
    for i in np.flatnonzero(~good):
        j = int(np.searchsorted(t_good, t[i], "right"))
        start = t[i] if held else (t_good[j - 1] if j > 0 and t_good[j - 1] < t[i] else -math.inf)
        gaps.append((start, t_good[j] if j < t_good.size else math.inf, "dropped samples"))
    return good, gaps


def _gaps(t: np.ndarray, max_gap_s: float, reason: str, hold_s: float = 0.0) -> list[tuple[float, float, str]]:
    """Stretches a stream does not cover: before its first and after its last sample (+ hold_s), gaps over max_gap_s."""
    if not t.size:
        return [(-math.inf, math.inf, reason)]
    i = np.flatnonzero(np.diff(t) > max_gap_s)
    inner = [(t[j] + hold_s, t[j + 1], reason) for j in i]
    return [(-math.inf, t[0], reason), *inner, (t[-1] + hold_s, math.inf, reason)]


def _wrap_2pi(x: np.ndarray) -> np.ndarray:
    y = np.mod(x, 2 * math.pi)
    return np.where(y >= 2 * math.pi, 0.0, y)


def _held_mean(t_c: np.ndarray, c: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(m, 3) mean over [a, b) of the commands c (issued at t_c, each held until the next; a >= t_c[0])."""
    area = np.concatenate([np.zeros((1, c.shape[1])), np.cumsum(c[:-1] * np.diff(t_c)[:, None], 0)])

    def integral(t: np.ndarray) -> np.ndarray:
        j = np.searchsorted(t_c, t, "right") - 1
        return area[j] + c[j] * (t - t_c[j])[:, None]

    return (integral(b) - integral(a)) / (b - a)[:, None]


def run_segments(run: RawRun, vehicle: Vehicle, dt: float, report: SourceReport, source: int,
                 index: int, profile: str = "field") -> list[Segment]:  # fmt: skip
    """Drop the bad samples of a run, cut it where it is not fit to learn from, and resample each stretch at dt
    (the dvl profile: the velocities too, cut where the DVL gave none for more than dt)."""
    limits = vehicle.actuators
    a = run.att
    with np.errstate(invalid="ignore"):
        good, bad = _screen(run.t_att, [
            ("attitude or rate not finite", ~np.isfinite(a).all(1)),
            ("angle beyond ±π (pitch ±π/2)", (np.abs(a[:, 0]) > math.pi + ANGLE_TOL_RAD)
             | (np.abs(a[:, 1]) > math.pi / 2 + ANGLE_TOL_RAD) | (a[:, 2] < -math.pi - ANGLE_TOL_RAD)
             | (a[:, 2] > 2 * math.pi + ANGLE_TOL_RAD)),
            (f"rate beyond ±{MAX_RATE_RAD_S:.3g} rad/s", (np.abs(a[:, 3:]) > MAX_RATE_RAD_S).any(1)),
        ], report)  # fmt: skip
        t_a, att = run.t_att[good], a[good].copy()
        if t_a.size < 2:
            return []
        att[:, [0, 2]] = np.unwrap(att[:, [0, 2]], axis=0)
        inv = list(bad)
        d_good, bad = _screen(run.t_depth, [("depth not finite", ~np.isfinite(run.depth)),
                                            ("depth above the surface", run.depth < -SURFACE_TOLERANCE_M)], report)
        t_d, depth = run.t_depth[d_good], run.depth[d_good]
        inv += bad + _gaps(t_d, 2 * dt, "depth missing")
        scale = limits.scale * (1 + NORMALISED_TOL)
        c_good, bad = _screen(run.t_cmd, [("command not finite", ~np.isfinite(run.cmd).all(1)),
                                          ("command outside the vehicle's range", (np.abs(run.cmd) > scale).any(1))],
                              report, held=True)  # fmt: skip
        t_c, cmd = run.t_cmd[c_good], run.cmd[c_good]
        inv += bad + _gaps(t_c, 2 * dt, "no command", hold_s=2 * dt)
        t_f = fins = None
        if run.t_fins is not None and run.fins is not None:
            f_good, bad = _screen(run.t_fins, [
                ("fin position not finite", ~np.isfinite(run.fins).all(1)),
                ("fin position outside the vehicle's range", (np.abs(run.fins) > scale[1:]).any(1))], report)
            t_f, fins = run.t_fins[f_good], run.fins[f_good]
            inv += bad + _gaps(t_f, 2 * dt, "fin positions missing")
        t_v = vel = pos = None
        if profile == "dvl":
            v_raw = run.vel if run.vel is not None else np.zeros((0, 3))
            t_raw = run.t_vel if run.t_vel is not None else np.zeros(0)
            v_good, bad = _screen(t_raw, [("velocity not finite", ~np.isfinite(v_raw).all(1)),
                                          (f"velocity beyond {MAX_SPEED_M_S:g} m/s",
                                           (np.abs(v_raw) > MAX_SPEED_M_S).any(1))], report)  # fmt: skip
            t_v, vel = t_raw[v_good], v_raw[v_good]
            pos = run.pos[v_good] if run.pos is not None else np.full((t_v.size, 2), math.nan)
            report.readings["velocity"] += int(t_v.size)
            _check_body_frame(vel, report.path)
            inv += bad + _gaps(t_v, dt, "DVL velocity missing")
    if run.states is not None:
        inv += _state_stretches(run.states)
    t0, t1 = float(t_a[0]), float(t_a[-1])
    _count_cuts(inv, t0, t1, report)

    # the samples start where the command first changes within dt (else at the first command): a controller's
    # commands, logged at its own rate or at a higher one, then fall on the samples
    changes = t_c[np.r_[True, (np.diff(cmd, axis=0) != 0).any(1)]] if t_c.size else t_c
    period = float(np.median(np.diff(t_a)))
    segments = []
    for lo, hi in _free(inv, t0, t1):
        # the first sample's gyro window centred, as every other's: readings from half a window before it (a
        # stretch that starts at the log's first reading, or after bad ones, starts half a window in; a window
        # one reading short counts as centred)
        lo = max(lo, float(t_a[np.searchsorted(t_a, lo - dt / 2 - 1e-9)]) + dt / 2 - period)
        j, jc = int(np.searchsorted(t_c, lo, "left")), int(np.searchsorted(changes, lo, "left"))
        start = lo
        if jc < changes.size and changes[jc] < min(hi, lo + dt):
            start = float(changes[jc])
        elif j < t_c.size and t_c[j] < hi:
            start = float(t_c[j])
        n = int(math.floor((hi - start) / dt + 1e-9))
        if n < 1:
            continue
        tk = start + dt * np.arange(n)
        ang = np.stack([np.interp(tk, t_a, att[:, i]) for i in range(3)], 1)
        ang[:, 0], ang[:, 2] = wrap_pi(ang[:, 0]), _wrap_2pi(ang[:, 2])
        rates, rates_dot = line_fit(t_a, att[:, 3:], tk, dt / 2)
        action = _held_mean(t_c, cmd, tk, tk + dt)
        if t_f is not None and fins is not None:
            fin_k = np.stack([np.interp(tk, t_f, fins[:, i]) for i in range(2)], 1)
        else:
            fin_k = cmd[np.searchsorted(t_c, tk, "right") - 1, 1:3]
        arrays = {"t": dt * np.arange(n), "att": ang, "rates": rates, "rates_dot": rates_dot,
                  "depth": np.interp(tk, t_d, depth), "action": action, "action_pwm": limits.to_pwm_us(action),
                  "fins": fin_k, "reference": np.full((n, 3), math.nan)}  # fmt: skip
        if t_v is not None and vel is not None and pos is not None:
            arrays = _dvl_arrays(arrays, tk, t_v, vel, pos, t_a, att, dt)
        segments.append(Segment(source, index, float(start), arrays, tk))
    return segments


def _check_body_frame(vel: np.ndarray, path: Path) -> None:
    """FlightLogError for velocities that cannot be the body frame's: a moving AUV's sway and heave stay below its mean
    surge; velocities in NED (or another fixed frame) put the speed into v when it heads east or west, and average
    u out when it turns."""
    if vel.shape[0] < 2 or float(np.linalg.norm(vel, axis=1).mean()) < SPEED_FOR_FRAME_CHECK_M_S:
        return
    surge, rms = abs(float(vel[:, 0].mean())), np.sqrt((vel**2).mean(0))
    if max(rms[1], rms[2]) > surge:
        raise FlightLogError(f"{path}: velocities not in the body frame (u forward, v starboard, w down): sway RMS "
                             f"{rms[1]:.2f} m/s, heave RMS {rms[2]:.2f} m/s against a mean surge of {surge:.2f} m/s "
                             "(NED velocities given as u, v, w?)")  # fmt: skip


def _dvl_arrays(field: dict[str, np.ndarray], tk: np.ndarray, t_v: np.ndarray, vel: np.ndarray, pos: np.ndarray,
                t_a: np.ndarray, att: np.ndarray, dt: float) -> dict[str, np.ndarray]:  # fmt: skip
    """A resampled segment of the field profile turned into the dvl profile's η, ν, ν̇: u, v, w through the same
    line fit as the gyro (value and slope at t_k over t_k ± dt/2); north, east from the log where it has them
    (interpolated), else dead-reckoned from the velocities (rotated with the attitude at each reading) from 0."""
    uvw, uvw_dot = line_fit(t_v, vel, tk, dt / 2)
    lo = np.searchsorted(t_v, tk - dt / 2 - 1e-9, "left")
    hi = np.searchsorted(t_v, tk + dt / 2 + 1e-9, "right")
    sum_tau2 = [float(((t_v[a:b] - t_v[a:b].mean()) ** 2).sum()) if b - a > 1 else math.nan
                for a, b in zip(lo, hi, strict=True)]  # fmt: skip
    inside = (t_v >= tk[0] - dt) & (t_v <= tk[-1] + dt)
    tv, vv, pv = t_v[inside], vel[inside], pos[inside]
    if np.isfinite(pv).all() and tv.size:
        ne = np.stack([np.interp(tk, tv, pv[:, i]) for i in range(2)], 1)
    else:
        angles = np.stack([np.interp(tv, t_a, att[:, i]) for i in range(3)], 1)
        v_ned = np.einsum("nij,nj->ni", body_to_ned_rotation(angles), vv)
        steps = np.diff(tv, prepend=tv[0])[:, None]
        track = np.cumsum(np.vstack([np.zeros((1, 3)), v_ned[:-1]]) * steps, 0)[:, :2]
        ne = np.stack([np.interp(tk, tv, track[:, i]) for i in range(2)], 1)
        ne -= ne[0]
    eta = np.concatenate([ne, field["depth"][:, None], field["att"]], 1)
    out = {k: v for k, v in field.items() if k not in ("att", "rates", "rates_dot", "depth")}
    return {**out, "eta": eta, "nu": np.concatenate([uvw, field["rates"]], 1),
            "nu_dot": np.concatenate([uvw_dot, field["rates_dot"]], 1),
            "_dvl_readings": (hi - lo).astype(float), "_dvl_sum_tau2": np.array(sum_tau2)}


def _state_stretches(states: list[tuple[float, str | None, int]]) -> list[tuple[float, float, str]]:
    """Stretches where the vehicle was not active (from a report saying so to the next saying active), before its
    first report, and a cut at each mode change."""
    if not states:
        return [(-math.inf, math.inf, "state unknown")]
    states = sorted(states, key=lambda s: s[0])
    out = [(-math.inf, states[0][0], "state unknown")]
    for i, (t, why, mode) in enumerate(states):
        if i and mode != states[i - 1][2]:
            out.append((t, t, "mode change"))
        if why is not None and (i == 0 or states[i - 1][1] is None):
            end = next((s[0] for s in states[i + 1 :] if s[1] is None), math.inf)
            out.append((t, end, why))
    return out


def _count_cuts(inv: list[tuple[float, float, str]], t0: float, t1: float, report: SourceReport) -> None:
    """Count, by reason, the stretches (overlapping ones of a reason merged) that cut a run inside its ends."""
    by_reason: dict[str, list[tuple[float, float]]] = {}
    for lo, hi, why in inv:
        by_reason.setdefault(why, []).append((lo, hi))
    for why, spans in by_reason.items():
        for lo, hi in _merge(spans):
            if t0 < lo and hi < t1:
                report.cuts[why] += 1


def _merge(spans: list[tuple[float, float]]) -> list[tuple[float, float]]:
    out: list[tuple[float, float]] = []
    for lo, hi in sorted(spans):
        if out and lo <= out[-1][1]:
            out[-1] = (out[-1][0], max(out[-1][1], hi))
        else:
            out.append((lo, hi))
    return out


def _free(inv: list[tuple[float, float, str]], t0: float, t1: float) -> list[tuple[float, float]]:
    """The stretches of [t0, t1] outside every invalid stretch."""
    free, at = [], t0
    for lo, hi in _merge([(lo, hi) for lo, hi, _ in inv if hi >= t0 and lo <= t1]):
        if lo > at:
            free.append((at, lo))
        at = max(at, hi)
    if at < t1:
        free.append((at, t1))
    return free


# the import


@dataclass(frozen=True)
class ImportConfig:
    """The options of one import (what the header records)."""

    dt_s: float = 1.0
    n_val: int = 1
    n_test: int = 2
    seed: int = 0
    min_segment_s: float = 60.0
    segment_length_s: float | None = None
    format: str | None = None
    profile: str = "auto"
    truth_logs: tuple[Path, ...] = ()

    def __post_init__(self) -> None:
        if not (math.isfinite(self.dt_s) and self.dt_s > 0):
            raise ValueError(f"--dt {self.dt_s}: expected a finite number > 0")
        for name, value in (("--min-segment", self.min_segment_s), ("--segment-length", self.segment_length_s)):
            if value is not None and not value >= 2 * self.dt_s:
                raise ValueError(f"{name} {value:g}: expected at least two samples, 2 x --dt = {2 * self.dt_s:g} s")
        if self.format is not None and self.format not in FORMATS:
            raise ValueError(f"--format {self.format}: expected one of {', '.join(FORMATS)}")
        if self.profile not in PROFILES:
            raise ValueError(f"--profile {self.profile}: expected one of {', '.join(PROFILES)}")


@dataclass
class ImportResult:
    """The dataset, the reports of its sources and the figures the summary prints."""

    dataset: Dataset
    reports: list[SourceReport]
    summary: list[str]


def _format_of(path: Path, given: str | None) -> str:
    if given is not None:
        return given
    suffix = path.suffix.lower().lstrip(".")
    if suffix not in FORMATS:
        raise FlightLogError(f"{path}: cannot tell the format from the suffix {path.suffix!r}: give --format "
                             f"({' or '.join(FORMATS)})")  # fmt: skip
    return suffix


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def import_logs(paths: Sequence[Path], vehicle: Vehicle, cfg: ImportConfig) -> ImportResult:
    """Read the logs, cut, resample and split them; raise FlightLogError naming what cannot be imported."""
    dt = cfg.dt_s
    if cfg.truth_logs and len(cfg.truth_logs) != len(paths):
        raise FlightLogError(f"--truth-log: {len(cfg.truth_logs)} given for {len(paths)} logs: one per log, in the "
                             "logs' order")  # fmt: skip
    reports, sources = [], []
    for path in paths:
        fmt = _format_of(path, cfg.format)
        report = SourceReport(path, fmt, _sha256(path))
        reports.append(report)
        if fmt == "tlog":
            msgs = read_tlog(path, report)
            check_board_vehicle(msgs, path, vehicle)
            msgs = [(t, m) for t, m in msgs if m.get_type() != "AUTOPILOT_VERSION"]
            sources.append(_tlog_runs(msgs, path, vehicle, dt, report))
        else:
            sources.append(read_csv(path, vehicle, dt, report))
    profile = _profile_of(paths, sources, reports, cfg.profile)
    truths = [read_truth(p) for p in cfg.truth_logs]
    segments = []
    for s, (runs, report) in enumerate(zip(sources, reports, strict=True)):
        for r, run in enumerate(runs):
            segments += run_segments(run, vehicle, dt, report, s, r, profile)
        if profile == "dvl" and not report.readings["velocity"]:
            raise FlightLogError(f"{report.path}: no valid DVL velocity in the whole log "
                                 f"({_velocity_stream(report)}): the DVL dropped out throughout, or its readings are "
                                 "all bad")  # fmt: skip
    min_n = int(math.ceil(cfg.min_segment_s / dt - 1e-9))
    kept = [g for g in segments if g.n >= min_n]
    dropped: Counter[str] = Counter()
    dropped["shorter than --min-segment"] = len(segments) - len(kept)
    short_s = dt * sum(g.n for g in segments if g.n < min_n)
    if not kept:
        longest = max((g.n * dt for g in segments), default=0.0)
        raise FlightLogError(f"no segment of at least --min-segment {cfg.min_segment_s:g} s in "
                             f"{', '.join(str(p) for p in paths)} (the longest: {longest:g} s of {len(segments)})")
    length = (int(round(cfg.segment_length_s / dt)) if cfg.segment_length_s is not None
              else min(g.n for g in kept))  # fmt: skip
    too_short = [g for g in kept if g.n < length]
    dropped["shorter than --segment-length"] = len(too_short)
    short_s += dt * sum(g.n for g in too_short)
    kept = [g for g in kept if g.n >= length]
    if truths:  # the plant's truth for what is kept (a dropped short stretch needs none)
        kept = [_with_truth(g, truths[g.source], cfg.truth_logs[g.source], profile) for g in kept]
    if not kept:
        raise FlightLogError(f"no segment of at least --segment-length {cfg.segment_length_s:g} s")
    n_fit = cfg.n_val + cfg.n_test
    if len(kept) < n_fit + 1:
        raise FlightLogError(f"{len(kept)} segments kept, too few for --val {cfg.n_val} and --test {cfg.n_test} "
                             f"and at least one to train on: lower --val / --test or --min-segment")  # fmt: skip
    order = np.random.default_rng(cfg.seed).permutation(len(kept))
    split_of = {int(g): ("val" if i < cfg.n_val else "test" if i < n_fit else "train") for i, g in enumerate(order)}
    pieces: list[dict[str, np.ndarray]] = []
    split: dict[str, list[int]] = {"train": [], "val": [], "test": []}
    seg_records, traj_records = [], []
    leftover = 0
    for j, g in enumerate(kept):
        first = len(pieces)
        for p in range(g.n // length):
            sl = slice(p * length, (p + 1) * length)
            pieces.append({k: (v[sl] - v[sl][0] if k == "t" else v[sl]) for k, v in g.arrays.items()})
            split[split_of[j]].append(len(pieces) - 1)
            traj_records.append({"segment": j, "t_start_board_s": g.t_start_board_s + p * length * dt})
        leftover += g.n % length
        seg_records.append({"source": g.source, "run": g.run, "t_start_board_s": g.t_start_board_s,
                            "duration_s": g.n * dt, "trajectories": list(range(first, len(pieces))),
                            "split": split_of[j]})  # fmt: skip
    stats = {k: np.concatenate([p.pop(k) for p in pieces]) for k in ("_dvl_readings", "_dvl_sum_tau2")
             if k in pieces[0]}  # fmt: skip
    arrays = {k: np.stack([p[k] for p in pieces]) for k in pieces[0]}
    velocity_noise = None
    if stats:
        n_med = float(np.median(stats["_dvl_readings"]))
        finite = stats["_dvl_sum_tau2"][np.isfinite(stats["_dvl_sum_tau2"])]
        s2 = float(np.median(finite)) if finite.size else None
        velocity_noise = {
            "readings_per_sample_median": n_med, "sum_tau2_s2_median": s2,
            "u_v_w": f"σ/√n: {1 / math.sqrt(max(n_med, 1.0)):.3g} σ for the median n = {n_med:g} readings of white "
                     "DVL noise σ",
            "u_v_w_dot": (f"σ/√Σ(τ − τ̄)²: {1 / math.sqrt(s2):.3g} σ per s for the median Σ(τ − τ̄)² = {s2:.3g} s²"
                          if s2 else "at most one reading a window: the slopes come from the nearest three readings"),
            "bias": "a constant DVL bias passes whole into u, v, w and not into their slopes"}  # fmt: skip

    def total(attr: str) -> dict[str, int]:
        c: Counter[str] = Counter()
        for r in reports:
            c.update(getattr(r, attr))
        return {k: int(v) for k, v in sorted(c.items()) if v}

    record = {
        "tool": "auv-import",
        "sources": [{"file": str(r.path), "sha256": r.sha256, "format": r.format, "bytes": r.path.stat().st_size,
                     "frames": {k: int(v) for k, v in sorted(r.frames.items()) if v},
                     "samples_dropped": {k: int(v) for k, v in sorted(r.samples.items()) if v},
                     "cuts": {k: int(v) for k, v in sorted(r.cuts.items()) if v},
                     "readings": {k: int(v) for k, v in sorted(r.readings.items()) if v}}
                    for r in reports],  # fmt: skip
        "settings": {"dt_s": dt, "min_segment_s": cfg.min_segment_s, "segment_length_s": length * dt,
                     "segment_length_rule": "--segment-length" if cfg.segment_length_s is not None
                     else "the shortest kept segment", "val": cfg.n_val, "test": cfg.n_test,
                     "profile": profile, "profile_rule": "--profile" if cfg.profile != "auto" else
                     "from the logs: dvl where every log has body velocities, else field",
                     "truth_logs": [str(p) for p in cfg.truth_logs], "velocity_noise": velocity_noise,
                     "filter": f"rates: line fit over t_k ± {dt / 2:g} s of the gyro (value and slope at t_k); "
                               "angles, depth and fins interpolated at t_k; action: the command's mean over "
                               "[t_k, t_k + dt)" + (f"; u, v, w: line fit over t_k ± {dt / 2:g} s of the DVL's "
                               "readings (value and slope: u̇, v̇, ẇ); north, east: the log's, interpolated, or "
                               "dead-reckoned" if profile == "dvl" else "")},  # fmt: skip
        "segments": seg_records,
        "trajectories": traj_records,
        "dropped": {"segments": {k: v for k, v in dropped.items() if v}, "segments_s": short_s,
                    "leftover_s": leftover * dt, "samples": total("samples"), "frames": total("frames")},
        "cuts": total("cuts"),
        "notes": [n for r in reports for n in r.notes],
        "seed": cfg.seed,
        "split_rule": SPLIT_RULE,
    }
    meta = {"dt_s": dt, "split": {k: sorted(v) for k, v in split.items()}, "families": ["flight"] * len(pieces),
            "seed": cfg.seed, "vehicle": vehicle.as_dict(), "import": record}  # fmt: skip
    ds = make_dataset(profile, arrays, meta)
    return ImportResult(ds, reports, _summary(ds, record, kept, dropped, short_s, length, leftover, cfg))


def _velocity_stream(report: SourceReport) -> str:
    return "LOCAL_POSITION_NED or ODOMETRY" if report.format == "tlog" else "columns u_m_s, v_m_s, w_m_s"


def _profile_of(paths: Sequence[Path], sources: list[list[RawRun]], reports: list[SourceReport], given: str) -> str:
    """The dataset's profile: --profile, or dvl where every log holds body velocities (auto); FlightLogError for a
    log that lacks what the profile needs, naming the stream."""
    has = [any(run.vel is not None for run in runs) for runs in sources]
    errors = [next((run.vel_error for run in runs if run.vel_error), None) for runs in sources]
    if given == "field":
        return "field"
    if given == "auto" and not any(has):
        for report, error in zip(reports, errors, strict=True):
            if error:
                report.note(f"{error.split(': ', 1)[-1]}: velocities not used, imported as the field profile")
        return "field"
    for path, report, ok, error in zip(paths, reports, has, errors, strict=True):
        if error:
            raise FlightLogError(error)
        if not ok:
            why = "--profile dvl needs them" if given == "dvl" else (
                "the other logs have them; give --profile field to import the attitude only")
            raise FlightLogError(f"{path}: no body velocities ({_velocity_stream(report)}, the DVL's): {why}")
    return "dvl"


def read_truth(path: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    """The board's truth log (`auv-board --truth-log`: TRUTH_COLUMNS, every telemetry sample) as runs of
    (board times, (n, 12) true state) split where the board time goes back (a restart)."""

    try:
        with open(path, encoding="utf-8") as fh:
            head = fh.readline().strip()
        if head != ",".join(TRUTH_COLUMNS):
            raise ValueError(f"its first line is not the header {','.join(TRUTH_COLUMNS)}")
        table = np.loadtxt(path, delimiter=",", ndmin=2, skiprows=1)
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise FlightLogError(f"--truth-log {path}: not a truth log of auv-board ({exc})") from None
    if table.shape[1] != len(TRUTH_COLUMNS) or not table.shape[0]:
        raise FlightLogError(f"--truth-log {path}: {table.shape[1]} columns in {table.shape[0]} rows, expected "
                             f"{len(TRUTH_COLUMNS)}: {', '.join(TRUTH_COLUMNS)}")  # fmt: skip
    if not np.isfinite(table).all():
        raise FlightLogError(f"--truth-log {path}: holds a value that is not finite")
    cuts = np.flatnonzero(np.diff(table[:, 0]) <= 0) + 1
    return [(part[:, 0], part[:, 1:]) for part in np.split(table, cuts)]


def _with_truth(g: Segment, truth: list[tuple[np.ndarray, np.ndarray]], path: Path, profile: str) -> Segment:
    """The segment with the plant's true state at its samples: rates_true (field) or eta_true, nu_true (dvl)."""
    tk = g.t_board
    cover = [(t, x) for t, x in truth if t[0] - 1e-6 <= tk[0] and tk[-1] <= t[-1] + 1e-6]
    if not cover:
        raise FlightLogError(f"--truth-log {path}: no stretch of it covers board time {tk[0]:.2f}-{tk[-1]:.2f} s "
                             "(a truth log of another flight?)")  # fmt: skip
    if len(cover) > 1:
        raise FlightLogError(f"--truth-log {path}: {len(cover)} stretches of it (board restarts appended to one "
                             f"file) cover board time {tk[0]:.2f}-{tk[-1]:.2f} s: give each board run its own truth "
                             "log")  # fmt: skip
    t, x = cover[0][0], cover[0][1].copy()
    x[:, 3:6] = np.unwrap(x[:, 3:6], axis=0)
    at = np.stack([np.interp(tk, t, x[:, i]) for i in range(x.shape[1])], 1)
    at[:, 3], at[:, 5] = wrap_pi(at[:, 3]), _wrap_2pi(at[:, 5])
    extra = ({"rates_true": at[:, 9:12]} if profile == "field" else {"eta_true": at[:, 0:6], "nu_true": at[:, 6:12]})
    return Segment(g.source, g.run, g.t_start_board_s, {**g.arrays, **extra}, g.t_board)


def _n(count: int, noun: str) -> str:
    return f"{count} {noun}" if count == 1 else f"{count} {noun[:-1]}ies" if noun.endswith("y") else f"{count} {noun}s"


def _counts(d: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in d.items()) or "none"


def _summary(ds: Dataset, record: dict[str, Any], kept: list[Segment], dropped: Counter[str], short_s: float,
             length: int, leftover: int, cfg: ImportConfig) -> list[str]:  # fmt: skip
    dt = cfg.dt_s
    lines = []
    for src in record["sources"]:
        f = src["frames"]
        what = (f"{f.get('whole', 0)} frames" if src["format"] == "tlog" else f"{f.get('rows', 0)} rows")
        others = {k: v for k, v in f.items() if k not in ("whole", "rows", "truncated bytes")}
        readings = src.get("readings", {})
        lines.append(f"{Path(src['file']).name} ({src['format']}): {what}" + (f"; {_counts(others)}" if others else "")
                     + (f"; DVL velocity readings kept {readings['velocity']}" if readings.get("velocity") else ""))
    lines.append(f"cuts: {_counts(record['cuts'])}")
    lines.append(f"samples dropped: {_counts(record['dropped']['samples'])}")
    gone = {k: v for k, v in dropped.items() if v}
    lines.append(f"segments: {len(kept)} kept ({sum(g.n for g in kept) * dt:g} s), {sum(gone.values())} dropped"
                 + (f" ({short_s:g} s): {_counts(gone)} (--min-segment {cfg.min_segment_s:g} s)" if gone else ""))
    lines.append(f"{ds.n_trajectories} trajectories x {length} samples (dt {dt:g} s, segment length {length * dt:g} s"
                 f" = {record['settings']['segment_length_rule']}; {leftover * dt:g} s left over)")
    by_split = Counter(s["split"] for s in record["segments"])
    parts = [f"{k} {_n(by_split[k], 'segment')} / {_n(len(ds.header['split'][k]), 'trajectory')}" for k in SPLITS]
    lines.append(f"split by segment (seed {cfg.seed}): {', '.join(parts)}")
    return lines


def build_parser() -> OneLineParser:
    p = OneLineParser(prog="auv-import", description=first_paragraph(__doc__),
                      epilog="Example: auv-import flight.tlog --vehicle remus100 --out out/data/flight.npz. "
                             "The CSV schema and the rules: docs/import.md")  # fmt: skip
    p.add_argument("logs", nargs="+", help="flight logs: MAVLink telemetry logs (.tlog) or CSV (docs/import.md)")
    p.add_argument("--vehicle", required=True,
                   help="the vehicle the logs are of: its file (.toml) or a built-in name (micro_auv, remus100); its "
                        "channels, PWM mapping and ranges read the log")  # fmt: skip
    p.add_argument("--out", required=True, help="output dataset file (.npz)")
    p.add_argument("--format", choices=FORMATS, help="format of every log (default: from each file's suffix)")
    p.add_argument("--profile", choices=PROFILES, default="auto",
                   help="the dataset's profile: dvl (body velocities: the 6dof variant), field (attitude), or auto: "
                        "dvl where every log has velocities, else field")  # fmt: skip
    p.add_argument("--truth-log", action="append", default=[],
                   help="the board's truth log of a log (auv-board --truth-log), once per log in the logs' order: "
                        "the true state goes into the dataset (rates_true; eta_true, nu_true) and auv-eval scores "
                        "against it")  # fmt: skip
    p.add_argument("--dt", type=float_arg(0.05, 10.0), default=1.0, help="the model's sample period, s")
    p.add_argument("--val", type=int_arg(0, 10_000), default=1, help="segments in the validation split")
    p.add_argument("--test", type=int_arg(0, 10_000), default=2, help="segments in the test split")
    p.add_argument("--seed", type=int_arg(0, 2**32 - 1), default=0, help="seed of the split")
    p.add_argument("--min-segment", type=float_arg(0.0, 1e6, lo_open=True), default=60.0,
                   help="shortest segment kept, s (shorter ones are dropped and counted)")  # fmt: skip
    p.add_argument("--segment-length", type=float_arg(0.0, 1e6, lo_open=True),
                   help="length of every trajectory, s: each segment is cut into pieces of it, the remainder dropped "
                        "and counted (default: the shortest kept segment)")  # fmt: skip
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    return run_main(parser.prog, lambda: _run(args))


def _run(args: argparse.Namespace) -> int:
    out = check_output_file(args.out)
    cfg = ImportConfig(dt_s=args.dt, n_val=args.val, n_test=args.test, seed=args.seed,
                       min_segment_s=args.min_segment, segment_length_s=args.segment_length, format=args.format,
                       profile=args.profile, truth_logs=tuple(Path(p) for p in args.truth_log))  # fmt: skip
    paths = [Path(p) for p in args.logs]
    for p in paths:
        if not p.is_file():
            what = "a folder; give the log files in it (e.g. DIR/*.tlog)" if p.is_dir() else "no such file"
            raise FlightLogError(f"{p}: {what}")
        if p.resolve() == out.resolve():
            raise FlightLogError(f"--out {out}: is one of the logs")
        _format_of(p, cfg.format)
    for p in cfg.truth_logs:
        if not p.is_file():
            raise FlightLogError(f"--truth-log {p}: no such file")
        if p.resolve() == out.resolve():
            raise FlightLogError(f"--out {out}: is one of the truth logs")
    vehicle = load_vehicle(args.vehicle)
    result = import_logs(paths, vehicle, cfg)
    for note in (n for r in result.reports for n in r.notes):
        print(f"auv-import: {note}", file=sys.stderr)
    with atomic_output(out) as tmp:
        save_dataset(result.dataset, tmp)
    for line in result.summary:
        print(f"auv-import: {line}")
    ds = result.dataset
    print(f"wrote {out}: vehicle {vehicle.name}, profile {ds.profile}, {ds.n_trajectories} trajectories x "
          f"{ds['t'].shape[1]} samples, sha256 {ds.content_sha256[:16]}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())

