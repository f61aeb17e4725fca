"""auv-import (tools/import_log.py): tlogs and CSV logs to a field-profile dataset; cuts, drops, mapping, refusals.

The tlogs are written here as the link carries them: a board (1:1) sending 20 Hz telemetry sets of a known
trajectory and 1 Hz heartbeats, a runtime (1:191) sending 1 Hz commands, all through TlogWriter at a board speed of
10 (the log's clock runs at a tenth of the board's). One test records a real `auv-board --profile field` instead.
"""

from __future__ import annotations

import csv
import math
import select
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega
from pymavlink.dialects.v20 import common as mavlink2

from firmware_bridge.messages import body_to_ned_rotation, pressure_hpa_from_depth
from firmware_bridge.tlog import TlogWriter
from runtime.core.dataset import load_dataset
from runtime.core.vehicle import Vehicle, builtin
from tests.board_fixtures import RawClient, running_board
from tools import import_log
from tools.import_log import FlightLogError, ImportConfig, import_logs, line_fit

T0_US = 1_700_000_000_000_000
TELEMETRY_HZ = 20
ACTIVE, STANDBY, CRITICAL = mavlink2.MAV_STATE_ACTIVE, mavlink2.MAV_STATE_STANDBY, mavlink2.MAV_STATE_CRITICAL
FIELD = 1  # HEARTBEAT.custom_mode of the field sensor profile


def truth(t: np.ndarray) -> np.ndarray:
    """(n, 7) φ θ ψ (ψ unwrapped, crossing 2π), p q r (the angles' rates), depth, at flight times t."""
    return np.stack([0.05 * np.sin(0.3 * t), 0.1 * np.sin(0.2 * t), 3.0 + 0.15 * t + 0.5 * np.sin(0.1 * t),
                     0.015 * np.cos(0.3 * t), 0.02 * np.cos(0.2 * t), 0.15 + 0.05 * np.cos(0.1 * t),
                     5.0 + np.sin(0.05 * t)], -1)  # fmt: skip


def body_velocity(t: np.ndarray) -> np.ndarray:
    """(n, 3) u, v, w (m/s) at flight times t: a DVL-equipped flight's body velocities."""
    return np.stack([1.5 + 0.1 * np.sin(0.1 * t), 0.05 * np.sin(0.2 * t), 0.03 * np.cos(0.15 * t)], -1)


def normalised_command(j: int) -> np.ndarray:
    """The runtime's command at flight second j, normalised (thrust, elevator, rudder)."""
    return np.array([0.5, 0.5 * math.sin(0.3 * j), 0.3 * math.cos(0.2 * j)])


@dataclass
class Flight:
    """What a synthetic flight log holds; times are flight seconds (the board clock, unless restarted or jumped)."""

    duration_s: float = 150.0
    speed: float = 10.0
    gyro_noise: float = 0.0
    failsafe: tuple[float, float] | None = None  # commands stop at [0], the board fails safe 3 s later, resumes at [1]
    gap: tuple[float, float] | None = None  # nothing logged in between
    restart_at: float | None = None  # the board restarts: its clock starts again at 0
    jump_at: float | None = None  # the board clock leaps 100 s ahead
    mode_at: float | None = None  # HEARTBEAT.custom_mode changes (another sensor profile or flight mode)
    foreign: bool = False  # an ardupilotmega-only frame with every telemetry set
    attitude: bool = True
    servo: bool = True
    servo_shift: int = 0  # SERVO_OUTPUT_RAW on channels shifted by this many
    pwm: dict[float, float] = field(default_factory=dict)  # flight time -> elevator PWM written instead
    # flight time -> "roll nan", "depth above", "command 1.5", "attitude resent", "attitude repeated"
    bad: dict[float, str] = field(default_factory=dict)
    seed: int = 0
    # a DVL at 5 Hz: "lpn" (LOCAL_POSITION_NED, NED velocities as ArduSub sends them), "odometry" (body frame),
    # "odometry-frame" (ODOMETRY velocities in a frame that is neither body nor NED); "" none
    dvl: str = ""
    dvl_off: tuple[float, float] | None = None  # no DVL reading in between (a dropout)
    # a lockstep board waits this many log seconds before its first tick and after its last, its clock standing:
    # a SERVO_OUTPUT_RAW logged then, before the first ATTITUDE and after the last, at their board times
    lockstep_wait_s: float = 0.0
    lockstep_stamp_s: float = 0.0  # those two messages stamped this far off their board time


def write_flight(path: Path, vehicle: Vehicle, f: Flight) -> Path:
    limits = vehicle.actuators
    board, runtime = mavlink2.MAVLink(None, 1, 1), mavlink2.MAVLink(None, 1, 191)
    apm = ardupilotmega.MAVLink(None, 1, 1)
    rng = np.random.default_rng(f.seed)
    with TlogWriter(path) as tlog:

        def send(mav: mavlink2.MAVLink, msg: mavlink2.MAVLink_message, t: float) -> None:
            tlog.write(bytes(msg.pack(mav)), t_us=T0_US + round(t / f.speed * 1e6))
            mav.seq = (mav.seq + 1) % 256

        def heartbeat(state: int, t: float) -> None:
            mode = FIELD if f.mode_at is None or t < f.mode_at else 0
            send(board, board.heartbeat_encode(mavlink2.MAV_TYPE_SUBMARINE, mavlink2.MAV_AUTOPILOT_GENERIC, 0, mode,
                                               state), t)  # fmt: skip

        def neutral_servo(ms: int, t: float) -> None:
            pwm = [0] * 8
            for a in limits.actuators:
                pwm[a.channel] = round(a.pwm_us[1])
            us = (ms + round(f.lockstep_stamp_s * 1000)) * 1000
            send(board, board.servo_output_raw_encode(us % 2**32, 0, *pwm), t)

        state, held = STANDBY, np.zeros(3)
        heartbeat(state, 0.0)
        if f.lockstep_wait_s:
            neutral_servo(0, -f.lockstep_wait_s * f.speed)
        for i in range(int(f.duration_s * TELEMETRY_HZ)):
            t = i / TELEMETRY_HZ
            if f.gap and f.gap[0] <= t < f.gap[1]:
                continue
            b = t - (f.restart_at if f.restart_at is not None and t >= f.restart_at else 0.0)
            b += 100.0 if f.jump_at is not None and t >= f.jump_at else 0.0
            if f.restart_at is not None and abs(t - f.restart_at) < 1e-9:
                state, held = STANDBY, np.zeros(3)
                heartbeat(state, t)
            if f.mode_at is not None and abs(t - f.mode_at) < 1e-9:
                heartbeat(state, t)
            if f.failsafe and abs(t - (f.failsafe[0] + 3.0)) < 1e-9:
                state, held = CRITICAL, np.zeros(3)
                heartbeat(state, t)
            x = truth(np.array([t]))[0]
            x[3:6] += rng.normal(0.0, f.gyro_noise, 3) if f.gyro_noise else 0.0
            bad = f.bad.get(round(t, 3), "")
            if bad == "roll nan":
                x[0] = math.nan
            if bad == "depth above":
                x[6] = -3.0
            ms = round(b * 1000)
            if f.dvl and i % (TELEMETRY_HZ // 5) == 0 and not (f.dvl_off and f.dvl_off[0] <= t < f.dvl_off[1]):
                v_body = body_velocity(np.array([t]))[0]
                rot = body_to_ned_rotation(np.array([x[0], x[1], x[2]]))
                if f.dvl == "lpn":
                    send(board, board.local_position_ned_encode(ms, 0.1 * t, 0.0, x[6], *(rot @ v_body)), t)
                else:
                    child = mavlink2.MAV_FRAME_BODY_FRD if f.dvl == "odometry" else mavlink2.MAV_FRAME_LOCAL_FRD
                    send(board, board.odometry_encode(ms * 1000, mavlink2.MAV_FRAME_LOCAL_NED, child, 0.1 * t, 0.0,
                                                      x[6], [1, 0, 0, 0], *v_body, *x[3:6], [math.nan] + [0] * 20,
                                                      [math.nan] + [0] * 20, 0, 0, 100), t)  # fmt: skip
            if f.attitude:
                att = (x[0], x[1], (x[2] + math.pi) % (2 * math.pi) - math.pi, *x[3:6])
                send(board, board.attitude_encode(ms, *att), t)
                if bad == "attitude resent":  # as a lockstep board re-sends a tick's telemetry while it waits
                    send(board, board.attitude_encode(ms, *att), t)
                if bad == "attitude repeated":  # the same board time, another reading: one of them is wrong
                    send(board, board.attitude_encode(ms, att[0] + 0.1, *att[1:]), t)
            pressure = pressure_hpa_from_depth(x[6])
            send(board, board.highres_imu_encode(ms * 1000, 0, 0, -9.81, *x[3:6], 0, 0, 0, pressure, 0, -x[6], 15,
                                                 0b1000111111), t)  # fmt: skip
            send(board, board.scaled_pressure_encode(ms, pressure, 0.0, 1500), t)
            if f.foreign:
                send(apm, apm.ahrs2_encode(x[0], x[1], x[2], 0.0, 0, 0), t)
            commanding = not (f.failsafe and f.failsafe[0] <= t < f.failsafe[1])
            if i % TELEMETRY_HZ == 0 and commanding:
                n = normalised_command(i // TELEMETRY_HZ)
                if bad.startswith("command"):
                    n[1] = float(bad.split()[1])
                controls = [0.0] * 8
                for c, v in zip(limits.channels, n, strict=True):
                    controls[c] = float(v)
                send(runtime, runtime.set_actuator_control_target_encode(0, 0, 1, 1, controls), t)
                held = limits.clamp_physical(limits.to_physical(n))
                if state != ACTIVE:
                    state = ACTIVE
                    heartbeat(state, t)
            if i % (TELEMETRY_HZ * round(f.speed)) == 0:  # 1 Hz of wall time, both ways
                heartbeat(state, t)
                send(runtime, runtime.heartbeat_encode(mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                                                       mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, ACTIVE), t)  # fmt: skip
            if f.servo:  # PWM as the hardware takes it: each actuator's sign, linear on each side of neutral
                pwm = [0] * 8
                for a, v in zip(limits.actuators, held, strict=True):
                    lo, mid, hi = a.pwm_us
                    n = a.sign * v / a.max
                    pwm[(a.channel + f.servo_shift) % 8] = round(mid + n * ((hi - mid) if n >= 0 else (mid - lo)))
                if round(t, 3) in f.pwm:
                    pwm[limits.elevator.channel] = round(f.pwm[round(t, 3)])
                send(board, board.servo_output_raw_encode(ms * 1000 % 2**32, 0, *pwm), t)
        if f.lockstep_wait_s:
            neutral_servo(ms, t + f.lockstep_wait_s * f.speed)
    return path


def run(paths: list[Path], vehicle: Vehicle, **kwargs: object) -> import_log.ImportResult:
    cfg = ImportConfig(**{"min_segment_s": 20.0, "n_val": 0, "n_test": 0, **kwargs})  # type: ignore[arg-type]
    return import_logs(paths, vehicle, cfg)


@pytest.fixture(scope="module")
def remus() -> Vehicle:
    return builtin("remus100")


# the filter


def test_line_fit_is_exact_on_a_line_and_averages_the_noise_away() -> None:
    t = np.arange(0, 10.001, 0.05)
    y = np.stack([2.0 + 0.3 * t, -1.0 * t], 1)
    value, slope = line_fit(t, y, np.array([0.0, 3.0, 5.5, 10.0]), 0.5)
    assert np.allclose(value, np.stack([2.0 + 0.3 * np.array([0, 3, 5.5, 10]), -np.array([0, 3, 5.5, 10])], 1))
    assert np.allclose(slope, [[0.3, -1.0]] * 4)  # one-sided windows at the ends too
    noise = np.random.default_rng(0).normal(0.0, 1.0, (t.size, 1))
    v, _ = line_fit(t, noise, np.arange(1.0, 9.5), 0.5)
    assert 0.1 < np.std(v) < 0.4  # σ / √21 = 0.22
    v3, s3 = line_fit(np.array([0.0, 1.0, 2.0, 3.0]), np.array([[0.0], [1.0], [4.0], [9.0]]), np.array([1.0]), 0.5)
    assert s3[0, 0] == pytest.approx(2.0) and v3[0, 0] == pytest.approx(5 / 3)  # a 1 Hz log: its 3 nearest readings


def test_line_fit_is_the_field_datasets_decimation() -> None:
    """Two copies of the filter (the generator's is fused with its noise model): held equal here."""
    from tools.datagen import GeneratorConfig, _field_measurements

    cfg = GeneratorConfig(profile="field", n_trajectories=10, n_train=7, gyro_noise_rad_s=0.0, gyro_bias_rad_s=0.0,
                          attitude_noise_rad=0.0, heading_noise_rad=0.0, depth_noise_m=0.0)  # fmt: skip
    n, sub, half = 30, 20, 10
    gyro = np.random.default_rng(1).normal(0.0, 0.1, (half + n * sub + half + 1, 1, 3))  # half a window's lead
    ref = _field_measurements(cfg, np.zeros((1, n, 6)), gyro, sub, half, half, np.random.default_rng(0))
    t = (np.arange(gyro.shape[0]) - half) * cfg.dt_plant_s
    value, slope = line_fit(t, gyro[:, 0], np.arange(n) * cfg.dt_s, cfg.derivative_window_s / 2)
    assert np.allclose(value, ref["rates"][0], atol=1e-12) and np.allclose(slope, ref["rates_dot"][0], atol=1e-12)


# tlog: the happy path


def test_a_clean_flight_imports_to_the_truth(tmp_path: Path, remus: Vehicle) -> None:
    path = write_flight(tmp_path / "flight.tlog", remus, Flight())
    res = run([path], remus, min_segment_s=60.0)
    ds = res.dataset
    rec = ds.header["import"]
    assert ds.profile == "field" and ds.vehicle.name == "remus100" and ds.dt_s == 1.0
    # readings from board time 0: the samples start half a window in, at the command's change at 1 s
    assert [(s["t_start_board_s"], s["duration_s"]) for s in rec["segments"]] == [(1.0, 148.0)]
    assert rec["cuts"] == {} and rec["dropped"]["samples"] == {}
    t_board = np.concatenate([s["t_start_board_s"] + ds["t"][i] for i, s in enumerate(rec["trajectories"])])
    x = truth(t_board)
    att, rates = ds["att"].reshape(-1, 3), ds["rates"].reshape(-1, 3)
    assert np.abs(att[:, :2] - x[:, :2]).max() < 1e-6
    assert np.abs(np.angle(np.exp(1j * (att[:, 2] - x[:, 2])))).max() < 1e-6  # ψ through its wrap at 2π
    assert (att[:, 2] >= 0).all() and (att[:, 2] < 2 * math.pi).all() and np.ptp(x[:, 2]) > 2 * math.pi
    # the line fit over ±0.5 s smooths a sinusoid of ω by 1 - sin(ω/2)/(ω/2): 0.4 % at ω = 0.3 rad/s
    assert np.abs(rates - x[:, 3:6]).max() < 1e-4
    assert np.abs(ds["depth"].reshape(-1) - x[:, 6]).max() < 1e-3
    expected = np.array([remus.actuators.to_physical(normalised_command(round(tb))) for tb in t_board])
    assert np.allclose(ds["action"].reshape(-1, 3), expected, atol=1e-6)
    # the fins from SERVO_OUTPUT_RAW through REMUS's elevator sign = -1 (a nose-up elevator drives servo2 below
    # 1500 µs) come back in the project's convention, equal to the commands within the PWM's 1 µs rounding
    fins, action = ds["fins"].reshape(-1, 2), ds["action"].reshape(-1, 3)
    assert remus.actuators.elevator.sign == -1 and (action[:, 1] > 0.05).any() and (action[:, 1] < -0.05).any()
    assert np.abs(fins - action[:, 1:]).max() <= remus.actuators.elevator.max / 400 * 0.5 + 1e-9
    pwm = ds["action_pwm"].reshape(-1, 3)
    assert (pwm[action[:, 1] > 0.01, 1] < 1500).all() and (pwm[action[:, 1] < -0.01, 1] > 1500).all()
    assert rec["sources"][0]["sha256"] and rec["seed"] == 0 and "split_rule" in rec


def test_noisy_gyro_rates_are_filtered(tmp_path: Path, remus: Vehicle) -> None:
    path = write_flight(tmp_path / "noisy.tlog", remus, Flight(gyro_noise=0.005))
    ds = run([path], remus, min_segment_s=60.0).dataset
    rec = ds.header["import"]
    t_board = np.concatenate([s["t_start_board_s"] + ds["t"][i] for i, s in enumerate(rec["trajectories"])])
    err = ds["rates"].reshape(-1, 3) - truth(t_board)[:, 3:6]
    rms = float(np.sqrt(np.mean(err**2)))
    assert 0.0008 < rms < 0.0015  # σ / √21 = 0.0011 rad/s, where single readings would keep 0.005


# cuts


def segment_spans(res: import_log.ImportResult) -> list[tuple[float, float]]:
    segments = res.dataset.header["import"]["segments"]
    return [(s["t_start_board_s"], s["t_start_board_s"] + s["duration_s"]) for s in segments]


def test_a_lockstep_boards_wait_keeps_its_stamped_messages(tmp_path: Path, remus: Vehicle) -> None:
    # before its first tick and after its last a lockstep board's clock stands while the log's runs on (0.5 s, 5
    # board s at the log's speed): a message stamped with the run's first (last) board time is on the board clock;
    # one stamped 30 s off is not
    path = write_flight(tmp_path / "f.tlog", remus, Flight(lockstep_wait_s=0.5))
    rec = run([path], remus, min_segment_s=60.0).dataset.header["import"]
    assert rec["dropped"]["samples"] == {} and rec["cuts"] == {}
    path = write_flight(tmp_path / "g.tlog", remus, Flight(lockstep_wait_s=0.5, lockstep_stamp_s=30.0))
    rec = run([path], remus, min_segment_s=60.0).dataset.header["import"]
    assert rec["dropped"]["samples"] == {"SERVO_OUTPUT_RAW off the board clock": 2}


def test_a_resent_attitude_is_skipped_and_a_conflicting_one_dropped(tmp_path: Path, remus: Vehicle) -> None:
    path = write_flight(tmp_path / "f.tlog", remus, Flight(bad={40.0: "attitude resent", 50.0: "attitude repeated"}))
    rec = run([path], remus, segment_length_s=20.0).dataset.header["import"]
    assert rec["sources"][0]["frames"]["ATTITUDE re-sent unchanged"] == 1
    assert rec["dropped"]["samples"] == {"ATTITUDE repeating a board time": 1}


def test_failsafe_gap_restart_clock_jump_and_mode_change_cut_segments(tmp_path: Path, remus: Vehicle) -> None:
    # (flight, the cuts counted, the segments' board-time spans): a command holds for 2 dt, then "no command"
    cases = {
        "failsafe": (Flight(failsafe=(60.0, 70.0)), {"failsafe": 1, "no command": 1}, [(1, 61), (70, 149)]),
        "gap": (Flight(gap=(60.0, 65.0)), {"gap": 1}, [(1, 59), (70, 149)]),  # 70: the next heartbeat
        "restart": (Flight(restart_at=60.0), {"board restart": 1}, [(1, 59), (1, 89)]),
        "jump": (Flight(jump_at=60.0), {"clock jump": 1}, [(1, 59), (161, 249)]),  # no readings before 160
        "mode": (Flight(mode_at=80.0), {"mode change": 1}, [(1, 80), (80, 149)]),
    }
    for name, (flight, cuts, spans) in cases.items():
        path = write_flight(tmp_path / f"{name}.tlog", remus, flight)
        res = run([path], remus, segment_length_s=20.0)
        rec = res.dataset.header["import"]
        assert rec["cuts"] == cuts, name
        assert segment_spans(res) == spans, name
        assert [len(s["trajectories"]) for s in rec["segments"]] == [(b - a) // 20 for a, b in spans]
        assert rec["dropped"]["leftover_s"] == sum((b - a) % 20 for a, b in spans)


def test_short_segments_are_dropped_and_counted_and_long_ones_cut_to_one_length(tmp_path: Path, remus: Vehicle) -> None:
    path = write_flight(tmp_path / "f.tlog", remus, Flight(duration_s=120.0, failsafe=(25.0, 30.0)))
    rec = run([path], remus, min_segment_s=40.0).dataset.header["import"]
    assert rec["dropped"]["segments"] == {"shorter than --min-segment": 1} and rec["dropped"]["segments_s"] == 25.0
    assert [(s["t_start_board_s"], s["duration_s"]) for s in rec["segments"]] == [(30.0, 89.0)]
    res = run([path], remus, min_segment_s=20.0, segment_length_s=30.0)
    rec = res.dataset.header["import"]
    assert rec["dropped"]["segments"] == {"shorter than --segment-length": 1}
    assert res.dataset["t"].shape == (2, 30) and rec["dropped"]["leftover_s"] == 29.0
    assert [t["t_start_board_s"] for t in rec["trajectories"]] == [30.0, 60.0]
    assert np.array_equal(res.dataset["t"][1], np.arange(30.0))


def test_bad_samples_are_dropped_counted_and_cut_at(tmp_path: Path, remus: Vehicle) -> None:
    flight = Flight(bad={30.0: "roll nan", 60.05: "depth above", 90.0: "command 1.5"}, pwm={110.0: 2400.0})
    res = run([write_flight(tmp_path / "bad.tlog", remus, flight)], remus, min_segment_s=10.0)
    rec = res.dataset.header["import"]
    assert rec["dropped"]["samples"] == {"attitude or rate not finite": 1, "command outside the vehicle's range": 1,
                                         "depth above the surface": 1, "fin position outside the vehicle's range": 1}
    assert rec["cuts"] == {"dropped samples": 4}
    # cut around each: a dropped sample leaves its neighbours' stretch unknown, a dropped command until the next
    assert segment_spans(res) == [(1, 29), (31, 60), (61, 90), (91, 109), (111, 149)]


# bad input


def test_truncated_file_reads_what_is_whole(tmp_path: Path, remus: Vehicle) -> None:
    path = write_flight(tmp_path / "cut.tlog", remus, Flight(duration_s=80.0))
    whole = run([path], remus).dataset
    data = path.read_bytes()
    path.write_bytes(data[:-7])
    res = run([path], remus)
    frames = res.dataset.header["import"]["dropped"]["frames"]
    assert frames["truncated"] == 1 and frames["truncated bytes"] > 7
    assert any("cut short" in n for n in res.dataset.header["import"]["notes"])
    assert res.dataset["att"].shape[0] == whole["att"].shape[0]


def test_corrupt_frames_and_bytes_between_records_are_counted_and_skipped(tmp_path: Path, remus: Vehicle) -> None:
    path = write_flight(tmp_path / "bent.tlog", remus, Flight(duration_s=80.0))
    data = bytearray(path.read_bytes())
    starts, off = [], 0
    while off < len(data):  # the writer's records: 8-byte stamp, unsigned MAVLink 2 frame
        starts.append((off, data[off + 15]))
        off += 8 + 10 + data[off + 9] + 2
    attitude = [o for o, msgid in starts if msgid == mavlink2.MAVLINK_MSG_ID_ATTITUDE]
    data[attitude[200] + 18] ^= 0xFF  # a payload byte: the CRC fails
    data[attitude[600] + 9] = 255  # a length byte: the reader loses the record boundary and finds it again
    path.write_bytes(bytes(data))
    res = run([path], remus)
    frames = res.dataset.header["import"]["dropped"]["frames"]
    assert frames["corrupt"] == 2 and frames["bytes skipped"] > 0  # the bent length frames a corrupt frame too
    assert res.dataset.header["import"]["cuts"] == {} and res.dataset.n_trajectories == 1


def test_frames_of_another_dialect_are_counted_and_skipped(tmp_path: Path, remus: Vehicle) -> None:
    clean = run([write_flight(tmp_path / "clean.tlog", remus, Flight(duration_s=80.0))], remus).dataset
    res = run([write_flight(tmp_path / "apm.tlog", remus, Flight(duration_s=80.0, foreign=True))], remus)
    assert res.dataset.header["import"]["dropped"]["frames"]["not common dialect"] == 80 * TELEMETRY_HZ
    assert res.dataset.content_sha256 == clean.content_sha256
    only_apm = tmp_path / "only_apm.tlog"
    apm = ardupilotmega.MAVLink(None, 1, 1)
    with TlogWriter(only_apm) as tlog:
        for i in range(50):
            tlog.write(bytes(apm.ahrs2_encode(0, 0, 0, 0, 0, 0).pack(apm)), t_us=T0_US + i * 50_000)
    with pytest.raises(FlightLogError, match=r"no ATTITUDE.*50 frames are not of the MAVLink common dialect"):
        run([only_apm], remus)
    garbage = tmp_path / "garbage.tlog"
    garbage.write_bytes(bytes(range(256)) * 8)
    with pytest.raises(FlightLogError, match="not a MAVLink telemetry log"):
        run([garbage], remus)


def test_missing_streams(tmp_path: Path, remus: Vehicle) -> None:
    with pytest.raises(FlightLogError, match="no ATTITUDE message"):
        run([write_flight(tmp_path / "a.tlog", remus, Flight(duration_s=40.0, attitude=False))], remus)
    res = run([write_flight(tmp_path / "s.tlog", remus, Flight(duration_s=80.0, servo=False))], remus)
    notes = res.dataset.header["import"]["notes"]
    assert notes == ["s.tlog: no SERVO_OUTPUT_RAW: fin positions taken from the commands"]
    assert np.allclose(res.dataset["fins"], res.dataset["action"][..., 1:], atol=1e-6)


def test_another_vehicles_channel_mapping_is_refused(tmp_path: Path, remus: Vehicle) -> None:
    path = write_flight(tmp_path / "shifted.tlog", remus, Flight(duration_s=40.0, servo_shift=4))
    with pytest.raises(FlightLogError, match=r"never drives servo4_raw \(thrust.*it drives servo6_raw, servo7_raw, "
                                             r"servo8_raw: a log of another vehicle's channel mapping"):
        run([path], remus)
    pwm = {round(i / TELEMETRY_HZ, 3): 2100.0 for i in range(40 * TELEMETRY_HZ)}
    path = write_flight(tmp_path / "wide.tlog", remus, Flight(duration_s=40.0, pwm=pwm))
    with pytest.raises(FlightLogError, match=r"servo2_raw \(elevator.*PWM 2100..2100 µs, outside the vehicle's "
                                             r"1100..1900 µs in 100 % of messages"):
        run([path], remus)


# CSV


def write_csv(path: Path, rate_hz: float, duration_s: float, thrust_col: str = "thrust_rpm",
              ok_off: tuple[float, float] | None = None, velocity: str = "") -> Path:  # fmt: skip
    """A CSV log of the truth; velocity: "body" (u_m_s, v_m_s, w_m_s), "ned" (NED velocities in those columns),
    "no v" (u_m_s and w_m_s only), "nan" (body, all NaN), "" none."""
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    x = truth(t)
    v_body = body_velocity(t)
    v_ned = np.einsum("nij,nj->ni", body_to_ned_rotation(x[:, :3]), v_body)
    vel_cols = {"": [], "no v": ["u_m_s", "w_m_s"]}.get(velocity, ["u_m_s", "v_m_s", "w_m_s"])
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        fh.write("# REMUS 100, autopilot X\n")
        w.writerow(["t_s", "roll_rad", "pitch_rad", "yaw_rad", "p_rad_s", "q_rad_s", "r_rad_s", "depth_m",
                    thrust_col, "elevator_rad", "rudder_rad", "ok", *vel_cols])  # fmt: skip
        for i, (ti, xi) in enumerate(zip(t, x, strict=True)):
            cmd = builtin("remus100").actuators.to_physical(normalised_command(int(ti)))
            ok = 0 if ok_off and ok_off[0] <= ti < ok_off[1] else 1
            vel = {"": [], "no v": list(v_body[i, [0, 2]]), "ned": list(v_ned[i]), "nan": ["nan"] * 3}.get(
                velocity, list(v_body[i]))
            w.writerow([f"{ti:.3f}", *(f"{v:.9g}" for v in xi[:2]), f"{xi[2] % (2 * math.pi):.9g}",
                        *(f"{v:.9g}" for v in xi[3:]), *(f"{v:.9g}" for v in cmd), ok,
                        *(v if isinstance(v, str) else f"{v:.9g}" for v in vel)])  # fmt: skip
    return path


def test_csv_imports_like_a_tlog(tmp_path: Path, remus: Vehicle) -> None:
    path = write_csv(tmp_path / "log.csv", 10.0, 130.0, ok_off=(60.0, 65.0))
    res = run([path], remus, min_segment_s=30.0)
    ds = res.dataset
    rec = ds.header["import"]
    assert rec["sources"][0]["format"] == "csv" and rec["cuts"] == {"ok = 0": 1}
    assert len(rec["segments"]) == 2
    t_board = np.concatenate([s["t_start_board_s"] + ds["t"][i] for i, s in enumerate(rec["trajectories"])])
    x = truth(t_board)
    assert np.abs(ds["rates"].reshape(-1, 3) - x[:, 3:6]).max() < 1e-4
    assert np.abs(np.angle(np.exp(1j * (ds["att"].reshape(-1, 3) - x[:, :3])))).max() < 1e-6
    expected = np.array([remus.actuators.to_physical(normalised_command(round(tb))) for tb in t_board])
    assert np.allclose(ds["action"].reshape(-1, 3), expected, atol=1e-6)


def test_csv_missing_values_and_a_restart_are_dropped_and_cut(tmp_path: Path, remus: Vehicle) -> None:
    path = write_csv(tmp_path / "log.csv", 10.0, 120.0)
    lines = path.read_text().splitlines()
    row = 2 + 400  # t = 40.0 s
    assert lines[row].startswith("40.000,")
    lines[row] = "40.000,," + lines[row].split(",", 2)[2]  # no roll
    lines[2 + 800 :] = [f"{float(line.split(',')[0]) - 80.0:.3f}," + line.split(",", 1)[1] for line in lines[2 + 800 :]]
    path.write_text("\n".join(lines) + "\n")
    res = run([path], remus, min_segment_s=10.0)
    rec = res.dataset.header["import"]
    assert rec["dropped"]["samples"] == {"attitude or rate not finite": 1}
    assert rec["cuts"] == {"board restart": 1, "dropped samples": 1}
    assert segment_spans(res) == [(1, 39), (41, 79), (1, 39)]


def test_csv_refusals(tmp_path: Path, remus: Vehicle) -> None:
    with pytest.raises(FlightLogError, match="column thrust_n: the vehicle's thrust is in rpm, so expected thrust_rpm"):
        run([write_csv(tmp_path / "n.csv", 10.0, 30.0, thrust_col="thrust_n")], remus)
    with pytest.raises(FlightLogError, match=r"rows every 2 s \(median\), fewer than one per --dt 1 s"):
        run([write_csv(tmp_path / "slow.csv", 0.5, 100.0)], remus)
    bad = tmp_path / "bad.csv"
    bad.write_text("t_s,roll_rad\n0,abc\n")
    with pytest.raises(FlightLogError, match="no column pitch_rad"):
        run([bad], remus)


# DVL velocities: the dvl profile


def board_times(res: import_log.ImportResult) -> np.ndarray:
    ds = res.dataset
    return np.concatenate([s["t_start_board_s"] + ds["t"][i]
                           for i, s in enumerate(ds.header["import"]["trajectories"])])  # fmt: skip


def test_dvl_velocities_in_a_tlog_import_to_the_truth(tmp_path: Path, remus: Vehicle) -> None:
    """LOCAL_POSITION_NED (NED, as ArduSub sends it) and ODOMETRY in the body frame give the same body velocities:
    the line fit of the 5 Hz readings, its slope as u̇, v̇, ẇ, north and east from the log."""
    for kind in ("lpn", "odometry"):
        res = run([write_flight(tmp_path / f"{kind}.tlog", remus, Flight(duration_s=100.0, dvl=kind))], remus)
        ds = res.dataset
        assert ds.profile == "dvl" and ds.header["import"]["settings"]["profile"] == "dvl"
        tb = board_times(res)
        v, x = body_velocity(tb), truth(tb)
        assert np.abs(ds["nu"].reshape(-1, 6)[:, :3] - v).max() < 2e-4, kind
        assert np.abs(ds["nu"].reshape(-1, 6)[:, 3:] - x[:, 3:6]).max() < 2e-4
        u_dot = 0.01 * np.cos(0.1 * tb)
        assert np.abs(ds["nu_dot"].reshape(-1, 6)[:, 0] - u_dot).max() < 2e-4
        eta = ds["eta"].reshape(-1, 6)
        assert np.abs(eta[:, 0] - 0.1 * tb).max() < 1e-3 and np.abs(eta[:, 2] - x[:, 6]).max() < 1e-3
    # the same log as the field profile, on request; a log without velocities as dvl: refused, naming the stream
    field_res = run([tmp_path / "lpn.tlog"], remus, profile="field")
    assert field_res.dataset.profile == "field"
    plain = write_flight(tmp_path / "plain.tlog", remus, Flight(duration_s=60.0))
    assert run([plain], remus).dataset.profile == "field"  # auto: no velocities, the field profile
    with pytest.raises(FlightLogError, match=r"plain.tlog: no body velocities \(LOCAL_POSITION_NED or ODOMETRY, the "
                                             r"DVL's\): --profile dvl needs them"):  # fmt: skip
        run([plain], remus, profile="dvl")
    with pytest.raises(FlightLogError, match=r"plain.tlog: no body velocities .*give --profile field"):
        run([tmp_path / "lpn.tlog", plain], remus)
    odd = write_flight(tmp_path / "odd.tlog", remus, Flight(duration_s=60.0, dvl="odometry-frame"))
    with pytest.raises(FlightLogError, match=r"odd.tlog: ODOMETRY velocities in frame 20 \(child_frame_id\)"):
        run([odd], remus, profile="dvl")
    for profile in ("auto", "field"):  # the attitude of such a log still imports; its velocities are not used
        res = run([odd], remus, profile=profile)
        assert res.dataset.profile == "field"
    assert any("ODOMETRY velocities in frame 20" in n for n in run([odd], remus).dataset.header["import"]["notes"])


def test_a_dvl_dropout_cuts_the_segment(tmp_path: Path, remus: Vehicle) -> None:
    path = write_flight(tmp_path / "f.tlog", remus, Flight(duration_s=120.0, dvl="lpn", dvl_off=(50.0, 58.0)))
    res = run([path], remus)
    assert res.dataset.header["import"]["cuts"] == {"DVL velocity missing": 1}
    (a0, a1), (b0, b1) = segment_spans(res)
    assert a1 <= 50 and b0 >= 57  # nothing of the dropout is in a segment (a reading at 49.8, the next at 58.0)
    gone = write_flight(tmp_path / "gone.tlog", remus, Flight(duration_s=60.0, dvl="lpn", dvl_off=(0.0, 1e9)))
    with pytest.raises(FlightLogError, match="gone.tlog: no body velocities"):  # a DVL that never read: no stream
        run([gone], remus, profile="dvl")


def test_dvl_columns_of_a_csv(tmp_path: Path, remus: Vehicle) -> None:
    res = run([write_csv(tmp_path / "log.csv", 10.0, 100.0, velocity="body")], remus)
    ds = res.dataset
    assert ds.profile == "dvl"
    tb = board_times(res)
    assert np.abs(ds["nu"].reshape(-1, 6)[:, :3] - body_velocity(tb)).max() < 2e-4
    # no x_m, y_m: north and east dead-reckoned from the velocities and the attitude, from 0 at each segment
    eta = ds["eta"]
    assert np.allclose(eta[:, 0, :2], 0.0) and np.abs(np.diff(eta[..., :2], axis=1)).max() < 1.7
    refusals = [
        ("no v", r"no column v_m_s: u_m_s, v_m_s, w_m_s come together \(the body velocities"),
        ("ned", r"velocities not in the body frame .* \(NED velocities given as u, v, w\?\)"),
        ("nan", r"no valid DVL velocity in the whole log \(columns u_m_s, v_m_s, w_m_s\)"),
    ]
    for kind, message in refusals:
        path = write_csv(tmp_path / f"{kind.replace(' ', '_')}.csv", 10.0, 100.0, velocity=kind)
        with pytest.raises(FlightLogError, match=f"{path.name}: {message}"):
            run([path], remus)


def test_nan_velocities_are_dropped_counted_and_cut_at(tmp_path: Path, remus: Vehicle) -> None:
    path = write_csv(tmp_path / "log.csv", 10.0, 120.0, velocity="body")
    lines = path.read_text().splitlines()
    for row in range(2 + 400, 2 + 420):  # t = 40.0-41.9 s: two seconds of NaN velocity
        lines[row] = ",".join(lines[row].split(",")[:-3] + ["nan"] * 3)
    path.write_text("\n".join(lines) + "\n")
    rec = run([path], remus, min_segment_s=10.0).dataset.header["import"]
    assert rec["dropped"]["samples"] == {"velocity not finite": 20}
    assert rec["cuts"] == {"DVL velocity missing": 1, "dropped samples": 1}


# the CLI and the chain to training


def test_cli_writes_a_dataset_that_trains(tmp_path: Path, remus: Vehicle, capsys: pytest.CaptureFixture[str]) -> None:
    noise = 0.005
    a = write_flight(tmp_path / "a.tlog", remus, Flight(duration_s=130.0, failsafe=(60.0, 66.0), gyro_noise=noise))
    b = write_flight(tmp_path / "b.tlog", remus, Flight(duration_s=70.0, restart_at=35.0, gyro_noise=noise, seed=1))
    out = tmp_path / "out" / "flight.npz"
    argv = [str(a), str(b), "--vehicle", "remus100", "--out", str(out), "--min-segment", "25", "--val", "1",
            "--test", "1", "--seed", "3"]  # fmt: skip
    assert import_log.main(argv) == 0
    printed = capsys.readouterr()
    assert "split by segment (seed 3): train 2 segments / 2 trajectories, val 1 segment / " in printed.out
    assert printed.out.splitlines()[-1].startswith(f"wrote {out}: vehicle remus100, profile field, 4 trajectories")
    ds = load_dataset(out, profile="field")
    rec = ds.header["import"]
    assert [s["file"] for s in rec["sources"]] == [str(a), str(b)] and rec["seed"] == 3
    assert len(ds.header["split"]["val"]) >= 1 and len(ds.header["split"]["test"]) >= 1
    assert rec["cuts"] == {"board restart": 1, "failsafe": 1, "no command": 1}
    from tools import train

    ckpt = tmp_path / "model.pt"
    assert train.main([str(out), "--out", str(ckpt), "--epochs", "2", "--hidden-layers", "2", "--width", "16",
                       "--variant", "attitude", "--no-progress"]) == 0  # fmt: skip
    assert ckpt.exists()


def test_cli_refuses_in_one_line_before_any_work(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = write_flight(tmp_path / "f.tlog", builtin("remus100"), Flight(duration_s=30.0))
    (tmp_path / "folder.npz").mkdir()
    out = str(tmp_path / "x.npz")
    cases = [
        ([str(log), "--out", str(tmp_path / "folder.npz")], "--out " + str(tmp_path / "folder.npz") + ": is a folder"),
        ([str(tmp_path / "nope.tlog"), "--out", out], "nope.tlog: no such file"),
        ([str(log), "--out", str(log)], "is one of the logs"),
        ([str(log), "--out", out, "--dt", "0"], "--dt 0: expected a finite number in [0.05, 10]"),
        ([str(log), "--out", out, "--min-segment", "1"], "--min-segment 1: expected at least two samples"),
        ([str(log), "--out", out, "--vehicle", "nosuch"], "no such vehicle file"),
        ([str(tmp_path / "folder.npz"), "--out", out], "folder.npz: a folder; give the log files in it"),
        ([str(log), "--out", out], "no segment of at least --min-segment 60 s"),
        ([str(log), "--out", out, "--profile", "dvl"], "f.tlog: no body velocities (LOCAL_POSITION_NED or ODOMETRY"),
        ([str(log), "--out", out, "--truth-log", str(tmp_path / "none.csv")], "--truth-log " + str(tmp_path)),
        ([str(log), "--out", out, "--truth-log", str(log), "--truth-log", str(log), "--min-segment", "10"],
         "--truth-log: 2 given for 1 logs"),
        ([str(log), "--out", out, "--truth-log", str(log), "--min-segment", "10"], "not a truth log of auv-board"),
    ]
    for argv, message in cases:
        argv = ["--vehicle", "remus100", *argv]
        try:
            rc = import_log.main(argv)
        except SystemExit as exc:  # the parser's refusals
            rc = exc.code
        err = capsys.readouterr().err
        assert rc == 2 and message in err and err.count("\n") == 1, (argv, err)
    assert not (tmp_path / "x.npz").exists() and not list(tmp_path.glob(".x*"))


# end to end: a real board over a pty, recorded by the client


def test_a_recorded_board_flight_imports(tmp_path: Path) -> None:
    path = tmp_path / "board.tlog"
    speed = 10.0
    sent: list[list[float]] = []
    with running_board("--profile", "field", "--speed", str(speed)) as board, RawClient(board.path) as client, \
            TlogWriter(path) as tlog:  # fmt: skip

        board_ms = [0]

        def pump(board_s: float) -> None:
            """Read until board_s of board time passed (the board's ATTITUDE stamps; a loaded machine slows the
            board, not this schedule), logging each frame as it arrives (the log's clock: wall time, as MAVProxy's)."""
            until_ms = board_ms[0] + 1000 * board_s
            cap = time.monotonic() + 30.0
            while board_ms[0] < until_ms and (left := cap - time.monotonic()) > 0:
                if select.select([client.serial.fileno()], [], [], left)[0]:
                    for msg in client.mav.parse_buffer(client.serial.read(max(1, client.serial.in_waiting))) or []:
                        if msg.get_type() != "BAD_DATA":
                            tlog.write(bytes(msg.get_msgbuf()))
                        if msg.get_type() == "ATTITUDE":
                            board_ms[0] = max(board_ms[0], msg.time_boot_ms)

        def fly(n_commands: int, j0: int) -> None:
            for j in range(j0, j0 + n_commands):
                if j % 3 == 0:
                    tlog.write(client.heartbeat())
                controls = [0.0, -0.3, 0.2 * math.sin(0.5 * j), 0.6, 0.0, 0.0, 0.0, 0.0]
                tlog.write(client.command(controls))
                sent.append(controls)
                pump(1.0)

        tlog.write(client.heartbeat())
        pump(2.0)
        fly(14, 0)
        for _ in range(6):  # 6 board s without a command: the board fails safe after 3
            tlog.write(client.heartbeat())
            pump(1.0)
        fly(14, 100)
        stats = board.stop()
    assert stats["failsafe_entries"] >= 1
    res = import_logs([path], builtin("micro_auv"), ImportConfig(min_segment_s=5.0, n_val=0, n_test=1))
    ds = res.dataset
    rec = ds.header["import"]
    # one segment before the failsafe, one after (more only where a loaded machine stalled the pty for 2 board s)
    assert len(rec["segments"]) >= 2 and rec["cuts"]["failsafe"] >= 1 and rec["dropped"]["samples"] == {}
    assert rec["segments"][-1]["t_start_board_s"] > rec["segments"][0]["t_start_board_s"] + 14 + 3
    action = ds["action"].reshape(-1, 3)
    limits = builtin("micro_auv").actuators
    assert np.allclose(action[:, 0], 0.6 * limits.thrust.max, atol=1e-4)  # thrust held constant
    assert np.allclose(action[:, 1], -0.3 * limits.elevator.max, atol=1e-4)
    sent_rudder = np.array([c[2] for c in sent]) * limits.rudder.max
    assert (action[:, 2] >= sent_rudder.min() - 1e-6).all() and (action[:, 2] <= sent_rudder.max() + 1e-6).all()
    assert (ds["fins"][:, 3:, 0] < 0).all()  # the elevator driven nose down within a couple of seconds
    assert np.isfinite(ds["rates"]).all() and (np.abs(ds["rates"]) < 0.5).all()
    # the board announced its vehicle (AUTOPILOT_VERSION uid) in the log: another --vehicle is refused
    with pytest.raises(FlightLogError, match="flown by a board set for another vehicle .* than --vehicle remus100"):
        import_logs([path], builtin("remus100"), ImportConfig(min_segment_s=5.0, n_val=0, n_test=1))


def test_a_truth_log_gives_the_true_state_and_an_ambiguous_one_is_refused(tmp_path: Path, remus: Vehicle) -> None:
    from tools.board_emulator import TRUTH_COLUMNS

    log = write_flight(tmp_path / "f.tlog", remus, Flight(duration_s=100.0, dvl="lpn"))
    t = np.arange(0.0, 100.0, 0.05)
    x = truth(t)
    rows = np.column_stack([t, 0.1 * t, np.zeros_like(t), x[:, 6], x[:, :3], body_velocity(t), x[:, 3:6]])
    once, twice = tmp_path / "truth.csv", tmp_path / "truth2.csv"
    for path, table in ((once, rows), (twice, np.vstack([rows, rows]))):  # twice: a restarted board appended
        np.savetxt(path, table, delimiter=",", header=",".join(TRUTH_COLUMNS), comments="", fmt="%.9g")
    ds = run([log], remus, truth_logs=(once,)).dataset
    tb = board_times(run([log], remus))
    np.testing.assert_allclose(ds["nu_true"].reshape(-1, 6)[:, :3], body_velocity(tb), atol=1e-6)
    np.testing.assert_allclose(ds["eta_true"].reshape(-1, 6)[:, 2], truth(tb)[:, 6], atol=1e-6)
    with pytest.raises(FlightLogError, match=r"--truth-log .*truth2.csv: 2 stretches of it .* cover board time"):
        run([log], remus, truth_logs=(twice,))
