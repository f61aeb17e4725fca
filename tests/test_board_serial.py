"""The emulated board and the runtime's link at the two ends of a pty, each end a real process.

The board runs as `python -m tools.board_emulator` (the `auv-board` entry point) on a pty it opens; the test
process is the runtime end (RuntimeLink) or a plain pymavlink client. Board time runs at --speed times wall time.
"""

from __future__ import annotations

import json
import math
import os
import pty
import select
import signal
import statistics
import subprocess
import sys
import time
import tty
from pathlib import Path

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega
from pymavlink.dialects.v20 import common as mavlink2

from firmware_bridge.link import LinkConfig, RuntimeLink
from firmware_bridge.messages import ActuatorCommand, BoardState, SensorProfile
from firmware_bridge.port import open_serial
from tests.board_fixtures import ROOT, RawClient, running_board, thrust_controls, wait_for
from tests.vehicles import MICRO_LIMITS
from tools.fault_port import FaultConfig, faulty_factory

SPEED = 10.0
PWM_PER_N = 400.0 / 30.0

STOCK_CLIENT = """
import json, sys
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega
from pymavlink.dialects.v20 import common as mavlink2
m = mavutil.mavlink_connection(sys.argv[1], baud=115200)
hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=10)
att = m.recv_match(type="ATTITUDE", blocking=True, timeout=10)
print(json.dumps({"type": hb.type, "autopilot": hb.autopilot, "att_ms": att.time_boot_ms, "roll": att.roll}))
"""


def _link(path: str, **kwargs: object) -> RuntimeLink:
    config = LinkConfig(limits=MICRO_LIMITS, port=path, reconnect_initial_s=0.05, reconnect_max_s=0.4,
                        **kwargs)  # type: ignore[arg-type]  # fmt: skip
    return RuntimeLink(config)


def _pump(link: RuntimeLink) -> None:
    link.poll(0.005)


def test_help_and_bad_arguments() -> None:
    exe = ROOT / ".venv" / "bin" / "auv-board"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "tools.board_emulator"]
    assert subprocess.run([*cmd, "--help"], capture_output=True, timeout=30).returncode == 0
    bad = subprocess.run([*cmd, "--failsafe-timeout", "-1"], capture_output=True, text=True, timeout=30)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "--failsafe-timeout -1: expected" in bad.stderr
    seed = subprocess.run([*cmd, "--seed", "-1"], capture_output=True, text=True, timeout=30)
    assert seed.returncode == 2 and seed.stdout == "" and "--seed -1: expected" in seed.stderr


def test_stock_pymavlink_client_sees_a_submarine_and_its_attitude(tmp_path) -> None:  # type: ignore[no-untyped-def]
    with running_board("--speed", "5") as board:
        out = subprocess.run([sys.executable, "-c", STOCK_CLIENT, board.path], cwd=tmp_path, capture_output=True,
                             text=True, timeout=30)  # fmt: skip
        assert out.returncode == 0, out.stderr
        seen = json.loads(out.stdout)
        assert seen["type"] == mavutil.mavlink.MAV_TYPE_SUBMARINE and seen["roll"] == pytest.approx(0.0)


def test_runtime_link_reads_records_applies_commands_and_clamps() -> None:
    # the command timeout far beyond a stall of this process (3 board s is 0.3 wall s here): no failsafe mid-slew
    with running_board("--speed", str(SPEED), "--initial-speed", "1.0", "--initial-thrust", "15",
                       "--failsafe-timeout", "100") as board:  # fmt: skip
        with _link(board.path) as link:
            first = wait_for(lambda: link.read_state(0.05), 10.0)
            # the initial 1 m/s decays while the board, in STANDBY, drives neutral: positive, however late we read
            assert link.profile is SensorProfile.SIMULATION and first.has_velocity and first.u_m_s > 0.0
            t0_wall, t0_board = time.monotonic(), first.board_time_s
            cmd = ActuatorCommand(15.0, math.radians(35.0), math.radians(-5.0))  # 3.5 board s of slewing to 35°
            link.send_actuators(cmd)
            wait_for(lambda: link.servo_output and link.servo_output.pwm_us[0] == 1700, 15.0, lambda: _pump(link))
            start = link.servo_output
            assert link.board_state is BoardState.ACTIVE or wait_for(
                lambda: link.board_state is BoardState.ACTIVE, 3.0, lambda: _pump(link)
            )
            # Keep commanding for 1 board second (board time: a loaded machine slows the board, not the slew); the
            # elevator drive follows at the 10°/s slew limit.
            def one_board_second() -> bool:
                link.send_actuators(cmd)
                link.poll(0.01)
                now = link.servo_output
                return now is not None and start is not None and now.time_usec - start.time_usec >= 1_000_000

            wait_for(one_board_second, 60.0, lambda: None)
            out = link.servo_output
            assert out is not None and start is not None
            dt_board = (out.time_usec - start.time_usec) / 1e6
            rate_deg_s = math.degrees(out.command.elevator_rad - start.command.elevator_rad) / dt_board
            assert 8.0 < rate_deg_s <= 10.0 + 0.1 / dt_board  # PWM quantisation: 0.1° per µs
            # Out of range: 60 N is twice the thrust range; the board clamps to 30 N (1900 µs) and says so.
            link.send_actuators(ActuatorCommand(60.0, 0.0, 0.0))
            wait_for(lambda: link.servo_output.pwm_us[0] == 1900, 15.0, lambda: _pump(link))  # type: ignore[union-attr]
            wait_for(lambda: any("clamped" in t for _, t in link.statustexts), 15.0, lambda: _pump(link))
            link.send_actuators(cmd)
            wait_for(lambda: link.board_report and link.board_report.clamped_commands == 1, 15.0, lambda: _pump(link))
            # Board time ran at SPEED times wall time (measured over the whole test, so that scheduling delays of
            # either process weigh little), never faster; slower only where the board says it slipped (a loaded
            # machine kept it from its schedule: counted overruns).
            record = wait_for(lambda: link.read_state(0.05), 15.0)
            wall = time.monotonic() - t0_wall
            board_s = record.board_time_s - t0_board
        stats = board.stop()
    assert stats["commands_clamped"] == 1 and stats["commands_applied"] >= 3 and stats["link"]["crc_errors"] == 0
    assert board_s <= 1.05 * SPEED * wall
    assert stats["overruns"] > 0 or board_s == pytest.approx(SPEED * wall, rel=0.5), (board_s, wall, stats["overruns"])


def _command_log(path) -> list[tuple[float, float, float, float]]:  # type: ignore[no-untyped-def]
    return [tuple(map(float, line.split(","))) for line in path.read_text().splitlines()]  # type: ignore[misc]


def test_failsafe_neutral_after_the_command_timeout_and_resume(tmp_path) -> None:  # type: ignore[no-untyped-def]
    log = tmp_path / "applied.csv"
    timeout_s, speed = 3.0, 5.0  # 0.6 s of wall time to the failsafe; the tolerance below is 60 ms of wall time
    with running_board("--speed", str(speed), "--failsafe-timeout", str(timeout_s), "--log", str(log)) as board:
        with _link(board.path) as link:
            wait_for(lambda: link.read_state(0.05), 10.0)
            cmd = ActuatorCommand(15.0, 0.0, math.radians(5.0))
            for _ in range(5):
                link.send_actuators(cmd)
                link.poll(0.01)
            last_sent_wall = time.monotonic()
            wait_for(lambda: link.board_state is BoardState.FAILSAFE, 3 * timeout_s / speed + 3, lambda: _pump(link))
            seen_wall = time.monotonic()
            neutral = link.servo_output
            outputs = list(link.servo_outputs)
            assert neutral is not None and neutral.pwm_us == (1500, 1500, 1500)
            wait_for(lambda: any("failsafe: no valid command" in t for _, t in link.statustexts), 15.0,
                     lambda: _pump(link))  # fmt: skip
            link.send_actuators(cmd)  # resume
            wait_for(lambda: link.board_state is BoardState.ACTIVE, 15.0, lambda: _pump(link))
            wait_for(lambda: link.servo_output.pwm_us[0] == 1700, 15.0, lambda: _pump(link))  # type: ignore[union-attr]
            assert any("failsafe cleared" in t for _, t in link.statustexts) or wait_for(
                lambda: any("failsafe cleared" in t for _, t in link.statustexts), 15.0, lambda: _pump(link)
            )
        stats = board.stop()
    applied = _command_log(log)
    last_before = max(t for t, *_ in applied if t * 1e6 < neutral.time_usec)
    # The first neutral output after that command: a busy test process may read several outputs in one poll.
    first_neutral_us = min(
        o.time_usec for o in outputs if o.pwm_us == (1500, 1500, 1500) and o.time_usec > last_before * 1e6
    )
    to_neutral_s = first_neutral_us / 1e6 - last_before
    print(f"failsafe: last command to neutral {to_neutral_s:.3f} board s (timeout {timeout_s} s)")
    assert timeout_s <= to_neutral_s <= timeout_s + 0.3
    # In wall time the failsafe comes timeout_s / speed after the last command, never sooner (less the board's
    # reporting delay); later only by as much as the two processes were kept waiting on a loaded machine.
    assert 0.6 * timeout_s / speed <= seen_wall - last_sent_wall <= timeout_s / speed + 5.0
    assert stats["failsafe_entries"] == 1 and stats["state"] == "ACTIVE"


def test_heartbeats_at_1_hz_both_ways() -> None:
    window_s = 4.5  # 4 or 5 heartbeats at 1 Hz; the bounds tell 1 Hz from 0.5 Hz and 2 Hz
    with running_board("--speed", str(SPEED)) as board:
        with _link(board.path) as link:
            t0 = time.monotonic()
            while time.monotonic() - t0 < window_s:
                link.poll(0.05)
            open_s = time.monotonic() - t0
            sent = link.stats().link.frames_sent  # no commands: the runtime sent heartbeats only
        with RawClient(board.path) as listener:
            heartbeats = listener.receive(window_s, {"HEARTBEAT"})
        stats = board.stop()
    assert stats["link"]["frames_received"] == sent and open_s - 1 <= sent <= open_s + 2
    assert 3 <= len(heartbeats) <= 6 and {m.type for m in heartbeats} == {mavlink2.MAV_TYPE_SUBMARINE}


def test_failsafe_when_the_controller_falls_silent() -> None:
    """A HEARTBEAT makes the controller live and any valid message keeps it live; silence trips the failsafe."""
    timeout_s = 0.5
    args = ("--speed", str(SPEED), "--heartbeat-timeout", str(timeout_s), "--failsafe-timeout", "100")
    with running_board(*args) as board:
        with RawClient(board.path) as client:
            client.heartbeat()
            start = time.monotonic()
            states = set()
            while time.monotonic() - start < 3 * timeout_s:  # commands keep coming, heartbeats do not
                client.command(thrust_controls(0.5))
                states |= {m.system_status for m in client.receive(0.02, {"HEARTBEAT"})}
            assert mavlink2.MAV_STATE_CRITICAL not in states and mavlink2.MAV_STATE_ACTIVE in states
            silent_wall = time.monotonic()
            critical_wall = None
            texts = []
            while time.monotonic() - silent_wall < 3.0 and critical_wall is None:
                for msg in client.receive(0.02, {"HEARTBEAT", "STATUSTEXT"}):
                    if msg.get_type() == "STATUSTEXT":
                        texts.append(msg.text)
                    elif msg.system_status == mavlink2.MAV_STATE_CRITICAL and critical_wall is None:
                        critical_wall = time.monotonic()
            assert critical_wall is not None, "no failsafe after the controller fell silent"
            assert 0.9 * timeout_s <= critical_wall - silent_wall <= timeout_s + 1.0
            client.command(thrust_controls(0.5))  # refused: after the silence only a HEARTBEAT makes it live again
            refused = "cmd from 1/191 rejected: no heartbeat"
            texts += [m.text for m in client.receive_until(lambda seen: any(m.text == refused for m in seen), 15.0,
                                                           {"STATUSTEXT"})]  # fmt: skip
        stats = board.stop()
    assert stats["failsafe_entries"] == 1 and stats["commands_applied"] >= 10 and stats["state"] == "FAILSAFE"
    assert stats["rejected"]["NO_HEARTBEAT"] == 1
    assert "failsafe: controller silent for 0.5 s" in texts and "cmd from 1/191 rejected: no heartbeat" in texts


def test_bad_input_is_rejected_counted_and_never_applied(tmp_path) -> None:  # type: ignore[no-untyped-def]
    log = tmp_path / "applied.csv"
    with running_board("--speed", str(SPEED), "--failsafe-timeout", "100", "--log", str(log)) as board:
        with RawClient(board.path) as client:
            client.command(thrust_controls(0.9))  # before any heartbeat
            time.sleep(0.05)
            client.heartbeat()
            client.command(thrust_controls(0.8), target=(2, 1))  # wrong target system
            client.command(thrust_controls(0.7), target=(1, 5))  # wrong target component
            client.command(thrust_controls(0.6), group=1)
            apm = ardupilotmega.MAVLink(None, 1, 191)
            client.serial.write(apm.sensor_offsets_encode(1, 2, 3, 4, 5, 6, 7.0, 8.0, 9.0, 10.0, 11.0, 12.0).pack(apm))
            client.command(thrust_controls(0.2))  # valid: 6 N, PWM 1580
            client.command(thrust_controls(math.nan))
            client.command([0.0, math.inf, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0])
            kinds = {"SERVO_OUTPUT_RAW", "STATUSTEXT"}

            def reported(seen: list) -> bool:  # type: ignore[type-arg]
                texts = [m.text for m in seen if m.get_type() == "STATUSTEXT"]
                return any("non-finite" in t for t in texts) and any("rejected" in t for t in texts)

            seen = client.receive_until(reported, 15.0, kinds)
            seen += client.receive(0.3, kinds)  # and what came after the last rejection
        stats = board.stop()
    thrust_pwm = {m.servo4_raw for m in seen if m.get_type() == "SERVO_OUTPUT_RAW"}
    texts = [m.text for m in seen if m.get_type() == "STATUSTEXT"]
    assert 1580 in thrust_pwm and max(thrust_pwm) == 1580  # neither NaN nor inf nor the rejected ones drove it
    assert stats["rejected"] == {"WRONG_TARGET": 2, "WRONG_GROUP": 1, "NO_HEARTBEAT": 1, "NON_FINITE": 2}
    assert stats["link"]["unknown_messages"] == 1 and stats["commands_applied"] == 1
    assert [round(row[1], 4) for row in _command_log(log)] == [6.0]
    assert any("non-finite" in t for t in texts) and any("rejected" in t for t in texts)


def test_the_applied_command_log_survives_a_sigkill(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """--log is a black-box record: every applied command is on disk when the board is killed (no exit handler)."""
    log = tmp_path / "applied.csv"
    with running_board("--speed", str(SPEED), "--failsafe-timeout", "100", "--log", str(log)) as board:
        with RawClient(board.path) as client:
            client.heartbeat()
            for k in range(20):
                client.command(thrust_controls(0.01 * (k + 1)))
                time.sleep(0.01)
            seen = client.receive(0.5, {"SERVO_OUTPUT_RAW"})
            assert seen
            board.signal(signal.SIGKILL)
            board.proc.wait(timeout=10)
    rows = _command_log(log)
    assert len(rows) == 20 and round(rows[-1][1], 4) == round(0.2 * 30, 4)


def test_signing_rejects_unsigned_wrong_key_and_replayed_commands(tmp_path) -> None:  # type: ignore[no-untyped-def]
    key = bytes(range(32))
    key_file = tmp_path / "link.key"
    key_file.write_text(key.hex() + "\n")
    log = tmp_path / "applied.csv"
    args = ("--speed", str(SPEED), "--failsafe-timeout", "100", "--signing-key", str(key_file))
    # the other senders' ports are opened before the runtime's: pyserial's open() flushes the pty's input queue,
    # which the runtime's end shares, and opened mid-stream it cut the board's frame the runtime was reading
    with running_board(*args, "--log", str(log)) as board, \
            RawClient(board.path, component_id=192, key=key) as good, \
            RawClient(board.path, component_id=193) as unsigned, \
            RawClient(board.path, component_id=194, key=bytes(32)) as wrong:  # fmt: skip
        with _link(board.path, signing_key=key) as link:
            wait_for(lambda: link.read_state(0.05), 10.0)
            link.send_actuators(ActuatorCommand(3.0, 0.0, 0.0))
            wait_for(lambda: link.servo_output and link.servo_output.pwm_us[0] == 1540, 15.0, lambda: _pump(link))
            good.heartbeat()
            captured = good.command(thrust_controls(0.15))  # 4.5 N, validly signed: applied
            wait_for(lambda: link.servo_output.pwm_us[0] == 1560, 15.0, lambda: _pump(link))  # type: ignore[union-attr]
            link.send_actuators(ActuatorCommand(3.0, 0.0, 0.0))
            wait_for(lambda: link.servo_output.pwm_us[0] == 1540, 15.0, lambda: _pump(link))  # type: ignore[union-attr]
            unsigned.heartbeat()
            unsigned.command(thrust_controls(0.3))
            unsigned.serial.write(captured)  # the replay
            wrong.heartbeat()
            wrong.command(thrust_controls(0.4))
            end = time.monotonic() + 0.3
            while time.monotonic() < end:
                link.poll(0.01)
                assert link.servo_output is not None and link.servo_output.pwm_us[0] == 1540
            wait_for(lambda: link.board_report and link.board_report.rejected_commands >= 5, 15.0, lambda: _pump(link))
            assert link.stats().link.signature_rejected == 0 and link.stats().telemetry_records > 0
        stats = board.stop()
    assert (stats["link"]["unsigned_rejected"], stats["link"]["bad_signature"], stats["link"]["replayed"]) == (2, 2, 1)
    assert sorted({round(row[1], 3) for row in _command_log(log)}) == [3.0, 4.5]
    assert stats["commands_applied"] == 3


def test_corrupted_link_rejects_counts_and_never_applies_a_corrupted_command(tmp_path) -> None:  # type: ignore[no-untyped-def]
    log = tmp_path / "applied.csv"
    faults = FaultConfig(byte_flip_rate=0.005, garbage_rate=0.02, truncate_rate=0.02, drop_rate=0.02, seed=7)
    factory, opened = faulty_factory(faults, open_serial)
    sent: list[ActuatorCommand] = []
    with running_board("--speed", str(SPEED), "--failsafe-timeout", "100", "--log", str(log)) as board:
        config = LinkConfig(limits=MICRO_LIMITS, port=board.path, heartbeat_period_s=0.2)
        with RuntimeLink(config, port_factory=factory) as link:
            # 2 s of wall time, longer (up to 30 s) until a complete telemetry set came through: at ~45 % frame loss
            # a set of five messages arrives whole ~5 % of the time, and a loaded machine gives the board fewer sets
            end, cap = time.monotonic() + 2.0, time.monotonic() + 30.0
            k = 0
            while time.monotonic() < end or (link.stats().telemetry_records == 0 and time.monotonic() < cap):
                k += 1
                cmd = ActuatorCommand(0.25 * (k % 200) - 25.0, math.radians(k % 71 - 35), math.radians(-(k % 53) + 26))
                sent.append(cmd)
                link.send_actuators(cmd)
                link.poll(0.01)
            link_stats = link.stats()
        assert board.proc.poll() is None  # the board survived
        stats = board.stop()
    applied = _command_log(log)
    sent_set = {tuple(round(v, 4) for v in c.as_tuple()) for c in sent}
    corrupted = [row for row in applied if tuple(round(v, 4) for v in row[1:]) not in sent_set]
    board_loss, runtime_loss = stats["link"]["lost_frames"], link_stats.link.loss_rate
    rx = stats["link"]["frames_received"]
    print(f"faults: {opened[0].frames_corrupted} of {opened[0].frames_written} frames to the board corrupted or "
          f"dropped; board lost {board_loss} of {rx + board_loss} ({board_loss / (rx + board_loss):.1%}), "
          f"CRC errors {stats['link']['crc_errors']}; runtime lost {runtime_loss:.1%} of telemetry frames, "
          f"CRC errors {link_stats.link.crc_errors}; {len(applied)} of {len(sent)} commands applied")  # fmt: skip
    assert corrupted == []
    # some get through, not all: 30-45 % measured (a bad length byte swallows the frames after it), set by how
    # the writes group in time, which a loaded machine changes
    assert 0.15 * len(sent) < len(applied) < len(sent)
    assert stats["link"]["crc_errors"] > 0 and board_loss > 0 and link_stats.link.crc_errors > 0
    assert 0.0 < runtime_loss < 0.5 and link_stats.telemetry_records > 0 and link_stats.board_alive


def test_runtime_reconnects_when_the_port_goes_away_and_when_the_board_restarts(tmp_path) -> None:  # type: ignore[no-untyped-def]
    stable = str(tmp_path / "auv-board")
    with running_board("--speed", str(SPEED), "--link", stable) as board:
        with _link(stable, board_timeout_s=0.5) as link:
            before = wait_for(lambda: link.read_state(0.05), 10.0)
            board.signal(signal.SIGUSR1)  # the cable is pulled and put back: a new pty behind the same path
            wait_for(lambda: link.stats().disconnects == 1 and link.stats().connects == 2, 10.0, lambda: _pump(link))
            after = wait_for(lambda: link.read_state(0.05), 10.0)
            assert after.time_boot_ms > before.time_boot_ms and link.stats().board_restarts == 0
            # A restart shows as the board clock going back: run this board's clock well past where the restarted
            # one (at speed 1, its clock starting when its pty appears) can be when the runtime first reads it.
            wait_for(lambda: (r := link.read_state(0.05)) is not None and r.time_boot_ms >= 10_000, 60.0)
            board.stop()
            wait_for(lambda: not link.board_alive, 15.0, lambda: _pump(link))  # link loss detected
            with running_board("--speed", "1", "--link", stable):  # the emulator restarted
                wait_for(lambda: link.stats().connects == 3, 10.0, lambda: _pump(link))
                wait_for(lambda: link.stats().board_restarts == 1, 10.0, lambda: _pump(link))
                assert link.read_state(2.0) is not None
                assert link.send_actuators(ActuatorCommand(6.0, 0.0, 0.0))
                wait_for(lambda: link.servo_output and link.servo_output.pwm_us[0] == 1580, 15.0, lambda: _pump(link))


class _MasterPort:
    """The test's end of a pty pair it opened itself (the board opens the slave path with pyserial)."""

    def __init__(self, fd: int) -> None:
        self.fd = fd

    def read(self, max_wait_s: float) -> bytes:
        ready, _, _ = select.select([self.fd], [], [], max_wait_s)
        return os.read(self.fd, 4096) if ready else b""

    def write(self, data: bytes) -> bool:
        return os.write(self.fd, data) == len(data)

    def close(self) -> None:
        """The test owns the pty fd and closes it."""


def test_field_profile_on_a_given_port_has_no_velocity_and_noisy_sensors() -> None:
    master, slave = pty.openpty()
    tty.setraw(slave)
    try:
        args = ("--port", os.ttyname(slave), "--profile", "field", "--speed", str(SPEED), "--seed", "4")
        with running_board(*args) as board:
            config = LinkConfig(limits=MICRO_LIMITS, port="test-pty")
            with RuntimeLink(config, port_factory=lambda url, baud: _MasterPort(master)) as link:
                records = []
                wait_for(lambda: len(records) >= 10, 10.0, lambda: records.extend(link.poll(0.01)))
            stats = board.stop()
    finally:
        os.close(master)
        os.close(slave)
    assert link.profile is SensorProfile.FIELD and not any(r.has_velocity for r in records)
    depths = [r.depth_m for r in records]
    assert max(depths) > min(depths) and abs(statistics.mean(depths)) < 0.05  # 2 cm noise about the surface
    assert all(abs(r.accel_z_m_s2 + 9.81) < 0.5 for r in records)
    assert stats["telemetry_sets"] >= 10


def _logged(tlog: Path, *kinds: str) -> bool:
    """Whether the telemetry log holds the board's messages of each of ``kinds`` yet (read afresh: the file is
    still being written)."""
    return tlog.exists() and tlog.stat().st_size > 0 and all(f"{kind}@1" in _kinds(tlog) for kind in kinds)


def _kinds(tlog: Path) -> dict[str, int]:
    """How many messages of each type (and sender) the telemetry log holds: what a failed check prints."""
    log = mavutil.mavlink_connection(str(tlog))
    counts: dict[str, int] = {}
    while (m := log.recv_match()) is not None:
        key = f"{m.get_type()}@{m.get_srcSystem()}"
        counts[key] = counts.get(key, 0) + 1
    return counts


def test_mavproxy_headless_detects_the_board_and_logs_its_attitude(tmp_path) -> None:  # type: ignore[no-untyped-def]
    pytest.importorskip("MAVProxy")
    mavproxy = ROOT / ".venv" / "bin" / "mavproxy.py"
    if not mavproxy.exists():
        pytest.skip("mavproxy.py is not installed")
    tlog = tmp_path / "mav.tlog"
    with running_board("--speed", "2") as board:
        cmd = [sys.executable, str(mavproxy), f"--master={board.path}", "--baudrate", "115200", "--non-interactive",
               f"--state-basedir={tmp_path}", f"--logfile={tlog}", "--cmd=set flushlogs True"]  # fmt: skip
        proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            assert proc.stdout is not None
            lines: list[str] = []
            deadline = time.monotonic() + 20.0
            while time.monotonic() < deadline and not any("Detected vehicle 1:1" in line for line in lines):
                ready, _, _ = select.select([proc.stdout], [], [], 0.5)
                if ready:
                    lines.append(proc.stdout.readline())
            assert any("Detected vehicle 1:1" in line for line in lines), "".join(lines)
            # MAVProxy's log thread writes in batches: wait until the log holds the board's attitude and heartbeat
            start = time.monotonic()
            while time.monotonic() < start + 20.0 and not _logged(tlog, "ATTITUDE", "HEARTBEAT"):
                time.sleep(0.2)
            waited = time.monotonic() - start
        finally:
            proc.terminate()
            try:
                proc.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.communicate(timeout=5)
    # the whole log, in any order (the board's 1 Hz heartbeat may come after every ATTITUDE of a short log)
    log = mavutil.mavlink_connection(str(tlog))
    messages = list(iter(log.recv_match, None))
    heartbeats = [m for m in messages if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1]
    assert heartbeats and all(m.type == mavlink2.MAV_TYPE_SUBMARINE for m in heartbeats), _kinds(tlog)
    assert any(m.get_type() == "ATTITUDE" for m in messages), f"the log after {waited:.1f} s: {_kinds(tlog)}"
