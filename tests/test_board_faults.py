"""The board under faults: bad options, a plant that blows up, a peer that reconnects, a corrupted line, a restart.

Serial tests run the board as a real `python -m tools.board_emulator` process on a pty (tests/board_fixtures.py);
the plant-fault test runs the firmware in this process on a pty it opens, with a plant that leaves float32.
"""

from __future__ import annotations

import math
import signal
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import serial
from pymavlink.dialects.v20 import common as mavlink2

from firmware_bridge.board import PLANT_FAULT_TEXT, Board, BoardConfig
from firmware_bridge.budget import budget_table, line_bytes_per_s, link_budget
from firmware_bridge.endpoint import SEQUENCE_RESTART_SILENCE_S, MavEndpoint, load_signing_state
from firmware_bridge.messages import (
    BOARD_COMPONENT_ID,
    BOARD_SYSTEM_ID,
    RUNTIME_COMPONENT_ID,
    RUNTIME_SYSTEM_ID,
    ActuatorCommand,
    BoardState,
    SensorProfile,
    TelemetryRecord,
    command_to_controls,
)
from firmware_bridge.port import SerialPort
from runtime.core.vehicle import builtin, builtin_vehicles, load_vehicle
from tests.board_fixtures import ROOT, RawClient, running_board, thrust_controls, wait_for
from tests.vehicles import MICRO_LIMITS
from tools import board_emulator
from tools.board_emulator import PtyPort, warn_if_unstable
from tools.fault_port import FaultConfig, FaultyPort

# The options and inputs the issue found taken, or crashing, or failing only after the pty path was printed.
BAD_OPTIONS = [
    (["--initial-speed", "1000"], "--initial-speed 1000: expected"),
    (["--profile", "dvl", "--dvl-rate", "0.5"], "--dvl-rate 0.5: fewer than one reading in the 1 board s"),
    (["--initial-speed", "1e20"], "--initial-speed 1e20: expected"),
    (["--initial-speed=-1e9"], "--initial-speed -1e9: expected"),
    (["--initial-thrust", "1e6"], "--initial-thrust 1e6: expected"),
    (["--initial-speed", "nan"], "--initial-speed nan: expected"),
    (["--initial-speed", "inf"], "--initial-speed inf: expected"),
    (["--initial-thrust", "nan"], "--initial-thrust nan: expected"),
    (["--exit-after", "nan"], "--exit-after nan: expected"),
    (["--exit-after", "inf"], "--exit-after inf: expected"),
    (["--exit-after", "-1"], "--exit-after -1: expected"),
    (["--seed", "-1"], "--seed -1: expected"),
    (["--telemetry-rate", "7"], "--telemetry-rate 7 with --plant-rate 20"),
    (["--baud", "0"], "--baud 0: expected"),
    (["--gyro-noise", "2"], "--gyro-noise 2: expected"),
]


def _exit_code(argv: list[str]) -> int | str | None:
    """auv-board's exit status in this process (argparse exits, the body returns)."""
    try:
        return board_emulator.main(argv)
    except SystemExit as exc:
        return exc.code


@pytest.mark.parametrize(("argv", "needle"), BAD_OPTIONS)
def test_bad_options_are_refused_before_the_first_stdout_line(
    argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    code = _exit_code(["--exit-after", "1", *argv])  # were one taken, the board would stop after a second
    out, err = capsys.readouterr()
    assert code == 2 and out == "" and err.count("\n") == 1 and needle in err, err


def test_bad_inputs_are_refused_naming_the_option_and_leave_nothing_behind(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = tmp_path / "folder"
    folder.mkdir()
    (tmp_path / "k63").write_text("a" * 63 + "\n")
    (tmp_path / "key").write_text("ab" * 32 + "\n")
    (tmp_path / "split").write_text("ab" * 16 + "\n" + "ab" * 16 + "\n")
    (tmp_path / "state").write_text("{")
    (tmp_path / "file").write_text("keep me")
    cases = [
        (["--link", str(folder)], f"--link {folder}: is a folder"),
        (["--link", str(tmp_path / "file")], "exists and is not a symlink"),
        (["--signing-key", str(tmp_path / "k63")], "wrong length: expected 64 hex digits, got 63"),
        (["--log", str(folder)], f"--log {folder}: is a folder"),
        (["--signing-key", str(tmp_path / "key"), "--signing-state", str(tmp_path / "state")],
         "--signing-state " + str(tmp_path / "state") + ": not a signing state file"),
        (["--signing-state", str(tmp_path / "new")], "needs --signing-key"),
        (["--port", "loop://", "--link", str(tmp_path / "x")], "--link"),
        (["--tlog", "/proc/x.tlog"], "--tlog /proc/x.tlog: cannot open (No such file or directory)"),
        (["--signing-key", str(tmp_path / "split")], "the key is split over 2 lines or words; expected one line"),
        (["--port", "/dev/nonexistent"], "--port /dev/nonexistent: cannot be opened at 115200 baud (No such file"),
    ]  # fmt: skip
    before = sorted(p.name for p in tmp_path.rglob("*"))
    for argv, needle in cases:
        code = _exit_code(argv)
        out, err = capsys.readouterr()
        assert code == 2 and out == "" and err.count("\n") == 1 and needle in err, (argv, err)
    assert sorted(p.name for p in tmp_path.rglob("*")) == before  # no stray symlink, log or state file
    assert (tmp_path / "file").read_text() == "keep me"


class _ExplodingPlant:
    """A plant whose state leaves what telemetry can carry after a few steps (the issue: --initial-speed 1000)."""

    dt_s = 0.05

    def __init__(self, name: str, value: float, after_steps: int = 3) -> None:
        self.name, self.value, self.after_steps = name, value, after_steps
        self.steps = 0

    def advance(self, command: ActuatorCommand, duration_s: float) -> None:
        self.steps += 1

    def sample(self, time_boot_ms: int) -> TelemetryRecord:
        record = TelemetryRecord(time_boot_ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -9.81, 0.0, 0.0, 0.0,
                                 0.0, 0.0, 0.0)  # fmt: skip
        return replace(record, **{self.name: self.value}) if self.steps >= self.after_steps else record  # type: ignore[arg-type]


@pytest.mark.parametrize(("name", "value"), [("u_m_s", 1e39), ("depth_m", 1e37), ("roll_rad", math.inf),
                                             ("accel_x_m_s2", math.nan)])  # fmt: skip
def test_a_plant_state_beyond_float32_is_a_plant_fault_not_a_crash(name: str, value: float) -> None:
    port = PtyPort()
    try:
        with RawClient(port.path) as listener:
            config = BoardConfig(speed=10.0, limits=MICRO_LIMITS)
            board = Board(config, _ExplodingPlant(name, value), MavEndpoint(port, 1, 1))
            end = time.monotonic() + 0.5
            board.run(lambda: time.monotonic() >= end)  # raised OverflowError from HIGHRES_IMU before the fix
            seen = listener.receive(0.3, {"STATUSTEXT", "HEARTBEAT"})
    finally:
        port.close()
    stats = board.stats()
    assert board.state is BoardState.EMERGENCY and stats.telemetry_sets == 3 and stats.ticks > 10
    texts = [(m.severity, m.text) for m in seen if m.get_type() == "STATUSTEXT"]
    assert texts == [(mavlink2.MAV_SEVERITY_EMERGENCY, PLANT_FAULT_TEXT)]
    assert mavlink2.MAV_STATE_EMERGENCY in {m.system_status for m in seen if m.get_type() == "HEARTBEAT"}


def test_a_peer_that_reconnects_is_not_counted_as_lost_frames() -> None:
    """Two ground-station sessions in a row (as two MAVProxy runs), each numbering its frames from 0."""
    sent = 0
    with running_board("--speed", "10") as board:
        for session in range(2):
            if session:
                time.sleep(SEQUENCE_RESTART_SILENCE_S + 0.3)
            with RawClient(board.path, system_id=255, component_id=190) as gcs:
                for _ in range(40):
                    gcs.heartbeat()
                    sent += 1
                gcs.receive(0.2)
        stats = board.stop()
    assert stats["link"]["frames_received"] == sent and stats["link"]["lost_frames"] == 0


def test_corrupted_link_keeps_a_live_controller_and_fails_safe_once_it_falls_silent(tmp_path: Path) -> None:
    """At this corruption (bit flips and garbage bursts), the controller's 10 Hz heartbeats are lost three in a row
    now and then while about a third of its commands (100/s) still arrive: rates and timeout are ten times the real
    1 Hz and 3 s, so that it shows within seconds. Before any valid message counted as liveness this tripped the
    heartbeat failsafe 1 to 3 times in these 4 s (fault seeds 1 to 4)."""
    timeout_s, heartbeat_period_s, command_period_s, active_s = 0.3, 0.1, 0.01, 4.0
    log = tmp_path / "applied.csv"
    # Only the controller's frames are corrupted, so that the board's first neutral output is seen when it is sent.
    faults = FaultConfig(byte_flip_rate=0.02, garbage_rate=0.1, seed=1, flip_reads=False)
    args = ("--speed", "1", "--heartbeat-timeout", str(timeout_s), "--failsafe-timeout", "100", "--log", str(log))
    pwm_of = {}  # wall time a SERVO_OUTPUT_RAW was read -> (board time s, thrust PWM)
    with running_board(*args) as board:
        port = FaultyPort(SerialPort(board.path), faults)
        controller = MavEndpoint(port.inner, RUNTIME_SYSTEM_ID, RUNTIME_COMPONENT_ID)
        controls = command_to_controls(ActuatorCommand(10.0, 0.0, 0.0), MICRO_LIMITS)
        heartbeat = controller.mav.heartbeat_encode(
            mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, mavlink2.MAV_STATE_ACTIVE
        )

        def pump(wait_s: float) -> None:
            for msg in controller.receive(wait_s):
                if msg.get_type() == "SERVO_OUTPUT_RAW" and msg.get_srcSystem() == BOARD_SYSTEM_ID \
                        and msg.get_srcComponent() == BOARD_COMPONENT_ID:  # fmt: skip
                    pwm_of[time.monotonic()] = (msg.time_usec / 1e6, msg.servo4_raw)

        try:
            controller.send(heartbeat)  # the controller makes itself known on a clean line; then the line goes bad
            controller.reattach(port)
            start = next_heartbeat = next_command = time.monotonic()
            while (now := time.monotonic()) - start < active_s:
                if now >= next_heartbeat:
                    controller.send(heartbeat)
                    next_heartbeat += heartbeat_period_s
                if now >= next_command:
                    controller.send(controller.mav.set_actuator_control_target_encode(
                        int(now * 1e6), 0, BOARD_SYSTEM_ID, BOARD_COMPONENT_ID, controls))  # fmt: skip
                    next_command += command_period_s
                pump(max(0.0, min(next_heartbeat, next_command) - time.monotonic()))
            silent_wall = time.monotonic()  # the controller stops sending; the line stays as bad
            while time.monotonic() - silent_wall < timeout_s + 2.0 and not any(
                t > silent_wall and pwm == 1500 for t, (_, pwm) in pwm_of.items()
            ):
                pump(0.01)
        finally:
            port.close()
        stats = board.stop()
    applied = [float(line.split(",")[0]) for line in log.read_text().splitlines()]
    sent = round(active_s / command_period_s)
    print(f"corrupted link: {len(applied)} of {sent} commands applied ({len(applied) / active_s:.0f}/s), board CRC "
          f"errors {stats['link']['crc_errors']}, framing errors {stats['link']['framing_errors']}; "
          f"failsafe entries {stats['failsafe_entries']}")  # fmt: skip
    assert stats["link"]["crc_errors"] > 50 and 0.1 * sent < len(applied) < 0.8 * sent  # the line was bad
    assert stats["failsafe_entries"] == 1  # only the one after the silence: no spurious failsafe
    assert stats["rejected"]["NO_HEARTBEAT"] == 0  # nor a command from the live controller refused
    neutral_wall = min(t for t, (_, pwm) in pwm_of.items() if t > silent_wall and pwm == 1500)
    neutral_board_s = min(b for b, pwm in pwm_of.values() if pwm == 1500 and b > applied[-1])
    to_neutral_s = neutral_board_s - applied[-1]  # board time (speed 1), from the last command the board applied
    print(f"to neutral: {to_neutral_s:.3f} board s after the last applied command, {neutral_wall - silent_wall:.3f} "
          f"wall s after the controller fell silent (timeout {timeout_s} s)")  # fmt: skip
    assert timeout_s - 0.05 <= to_neutral_s <= timeout_s + 0.5
    assert neutral_wall - silent_wall <= timeout_s + 1.0


def test_a_signed_command_recorded_before_a_restart_is_refused_after_it(tmp_path: Path) -> None:
    key = bytes(range(32))
    key_file, state = tmp_path / "link.key", tmp_path / "board.signing"
    key_file.write_text(key.hex() + "\n")
    args = ("--speed", "10", "--failsafe-timeout", "100", "--signing-key", str(key_file), "--signing-state", str(state))

    def thrust_pwm_seen(client: RawClient, pwm: int) -> bool:
        return any(m.servo4_raw == pwm for m in client.receive(0.05, {"SERVO_OUTPUT_RAW"}))

    with running_board(*args) as board:
        with RawClient(board.path, component_id=192, key=key) as client:
            recorded = [client.heartbeat(), client.command(thrust_controls(0.15))]  # 4.5 N: PWM 1560
            wait_for(lambda: thrust_pwm_seen(client, 1560), 5.0)
        # kept while the board runs (about once a second), not only when it stops
        wait_for(lambda: (s := load_signing_state(state)) is not None and (0, 1, 192) in s.streams, 5.0)
        first = board.stop()
    assert first["commands_applied"] == 1
    with running_board(*args) as board:  # restarted: the recorded frames are seconds old, within pymavlink's minute
        with serial.Serial(board.path, 115200) as attacker:
            for frame in recorded:
                attacker.write(frame)
        time.sleep(0.3)
        with RawClient(board.path, component_id=192, key=key) as client:  # the key holder, a new session: accepted
            client.heartbeat()
            client.command(thrust_controls(0.2))  # 6 N: PWM 1580
            wait_for(lambda: thrust_pwm_seen(client, 1580), 5.0)
        second = board.stop()
    assert second["link"]["replayed"] == 2 and second["commands_applied"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["board.signing", "link.key"]  # no temporary left


def test_a_signed_command_accepted_just_before_a_sigkill_is_refused_after_the_restart(tmp_path: Path) -> None:
    """The state is saved about once a second, so the last frames before a SIGKILL are not in the file: the board
    resumes each stream SIGNING_RESTORE_MARGIN_S later than saved, and their replay is refused. The key holder's
    own new commands (timestamps from its clock) get through once its clock passes that margin."""
    key = bytes(range(32))
    key_file, applied = tmp_path / "link.key", tmp_path / "applied.csv"
    key_file.write_text(key.hex() + "\n")

    def thrust_pwm_seen(client: RawClient, pwm: int) -> bool:
        return any(m.servo4_raw == pwm for m in client.receive(0.05, {"SERVO_OUTPUT_RAW"}))

    def fresh(client: RawClient) -> None:  # sign from the wall clock, as the runtime's endpoint does
        client.mav.signing.timestamp = max(client.mav.signing.timestamp, int((time.time() - 1420070400) * 100_000))

    for trial in range(3):  # a state file each: a fresh board and stream
        state = tmp_path / f"board{trial}.signing"
        args = ("--speed", "10", "--failsafe-timeout", "100", "--signing-key", str(key_file), "--signing-state",
                str(state))  # fmt: skip
        with running_board(*args) as board:
            with RawClient(board.path, component_id=192, key=key) as client:
                client.heartbeat()
                sent = client.mav.signing.timestamp - 1
                # reading meanwhile, so that what comes next is not behind a backlog of old frames
                wait_for(lambda path=state, sent=sent: (s := load_signing_state(path)) is not None
                         and s.streams.get((0, 1, 192), -1) >= sent, 10.0,
                         step=lambda: client.receive(0.02))  # fmt: skip
                client.receive(0.1 * trial)  # 0.0–0.2 s after a save: the next one is most of a second away
                recorded = [client.heartbeat(), client.command(thrust_controls(0.15))]  # 4.5 N: PWM 1560
                wait_for(lambda: thrust_pwm_seen(client, 1560), 10.0)
                board.signal(signal.SIGKILL)  # accepted, then the crash: no save on exit
                board.proc.wait(timeout=10)
        applied.unlink(missing_ok=True)
        with running_board(*args, "--log", str(applied)) as board:
            with serial.Serial(board.path, 115200) as attacker:
                for frame in recorded:
                    attacker.write(frame)
            time.sleep(0.3)
            with RawClient(board.path, component_id=192, key=key) as client:  # the key holder, retrying
                wait_for(lambda: thrust_pwm_seen(client, 1580), 10.0,
                         step=lambda: (fresh(client), client.heartbeat(), client.command(thrust_controls(0.2))))
            second = board.stop()
        thrusts = [round(row[1], 3) for row in np.loadtxt(applied, delimiter=",", ndmin=2)]
        assert second["link"]["replayed"] >= 2 and 4.5 not in thrusts and 6.0 in thrusts, (trial, second, thrusts)


def test_the_board_says_when_its_vehicle_is_open_loop_unstable(tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """Fins too small to keep the hull on its course: it turns away from it (λ ≈ +0.13 1/s in cruise); the
    shipped vehicles are stable."""
    text = (ROOT / "runtime" / "core" / "vehicles" / "micro_auv.toml").read_text()
    small_fins = tmp_path / "small_fins.toml"
    small_fins.write_text(text.replace("fin_lift_kg_m = 11.144121205268808", "fin_lift_kg_m = 0.5"))
    for name in builtin_vehicles():
        warn_if_unstable(builtin(name))
    assert capsys.readouterr().err == ""
    warn_if_unstable(load_vehicle(small_fins))
    err = capsys.readouterr().err
    assert err.startswith("auv-board: warning: vehicle 'micro_auv' is open-loop unstable in cruise") and "λ = +" in err


def test_the_link_budget_fits_a_115200_line() -> None:
    """docs/link.md's table: every message at its largest frame and its rate; the runtime's commands included."""
    line = line_bytes_per_s(115200)
    for profile, signed, share in ((SensorProfile.FIELD, False, 0.40), (SensorProfile.FIELD, True, 0.50),
                                   (SensorProfile.SIMULATION, False, 0.85), (SensorProfile.SIMULATION, True, 0.95)):
        rows = link_budget(profile, signed)
        out = sum(r.bytes_per_s for r in rows if r.direction == "board -> runtime")
        back = sum(r.bytes_per_s for r in rows if r.direction == "runtime -> board")
        assert out < share * line and back < 0.01 * line, (profile, signed, out, back)
    assert "| **board -> runtime, total** | at 115200 baud (11520 B/s)" in budget_table()


def test_the_line_carries_a_board_steps_bytes_when_the_board_clock_jumps() -> None:
    """Line time follows board time: a lockstep board steps many plant ticks in a moment of wall time, and each
    step's telemetry must cross at once (the wall-time burst alone, 5 ms of bytes, held it back and dropped frames)."""
    rate = line_bytes_per_s(115200)
    pacer = board_emulator.LinePacer(rate)
    board = [0.0]
    pacer.board_clock = lambda: board[0]
    pacer.spend(pacer.allowance())
    board[0] += 0.05  # one plant step of board time, no wall time to speak of
    assert pacer.allowance() >= 0.05 * rate - 1
    pacer.spend(pacer.allowance())
    assert pacer.allowance() < 0.05 * rate / 2  # what is spent is gone: the wall clock alone refills slowly
    board[0] = 0.0  # a board clock that went back (a restart) gives nothing extra
    assert pacer.allowance() <= pacer.burst


def _paced_run(baud: int, flood: bool) -> tuple[dict, list[Any], float]:
    """A client that heartbeats and commands (as fast as it can write, with flood) for 2 wall s at --speed 2;
    (the board's statistics, what the client received, the board seconds it covered)."""
    with running_board("--speed", "2", "--profile", "field", "--baud", str(baud)) as board:
        with RawClient(board.path) as client:
            client.heartbeat()
            got: list[Any] = []
            end = time.monotonic() + 2.0
            last_beat = time.monotonic()
            while time.monotonic() < end:
                if time.monotonic() - last_beat > 0.4:
                    client.heartbeat()
                    last_beat = time.monotonic()
                for _ in range(50 if flood else 1):
                    client.command(thrust_controls(0.3))
                got += client.receive(0.01 if flood else 0.05)
        stats = board.stop()
    times = [m.time_boot_ms for m in got if m.get_type() == "ATTITUDE"]
    return stats, got, (max(times) - min(times)) / 1000 if len(times) > 1 else 0.0


def test_a_command_flood_does_not_multiply_the_output_and_a_full_line_drops_counted_frames() -> None:
    # a flood of commands on a 115200 line: the board reads them at the line's rate, applies them, and sends its
    # actuators' positions at the telemetry rate, not once per command; no failsafe
    stats, got, board_s = _paced_run(115200, flood=True)
    servo = sum(m.get_type() == "SERVO_OUTPUT_RAW" for m in got)
    sets = sum(m.get_type() == "ATTITUDE" for m in got)
    assert stats["commands_applied"] > 100 and stats["failsafe_entries"] == 0, stats
    assert board_s > 2.0 and servo <= sets + 2 and sets >= 0.8 * 20 * board_s, (servo, sets, board_s)
    # the runtime's direction is paced too: no more commands crossed than a 115200 line carries in that time
    assert stats["link"]["bytes_received"] <= line_bytes_per_s(115200) * 2 * (board_s / 2 + 1.5)
    # a line too slow for the field profile's telemetry (≈ 3.3 kB/s on the wire, 4.3 kB/s at the largest frames,
    # at 9600 baud = 0.96 kB/s): frames are dropped and counted, telemetry thins out, the commands still come
    # through and the board never fails safe
    slow, got, board_s = _paced_run(9600, flood=False)
    kinds = ("ATTITUDE", "HIGHRES_IMU", "SCALED_PRESSURE", "SERVO_OUTPUT_RAW")
    frames = sum(m.get_type() in kinds for m in got)
    sets = sum(m.get_type() == "ATTITUDE" for m in got)
    assert slow["link"]["tx_dropped"] > 0 and slow["failsafe_entries"] == 0 and slow["commands_applied"] > 10, slow
    assert frames < 0.8 * len(kinds) * 20 * board_s, (frames, board_s)  # thinned to what the line carries
    assert sets > 0.5 * 20 * board_s, (sets, board_s)  # whole frames, so the attitude still comes through
