"""auv-runtime as a vehicle service, with a real board process at the other end of a pty: the configuration file,
SIGTERM (neutral, logs closed, exit 0), SIGKILL (both logs readable), a restart mid-mission (no jump beyond the
slew limit), the data-collection mission with the PID, a schedule file, and the ground-station mission driven by
a plain pymavlink client over localhost UDP."""

from __future__ import annotations

import csv
import math
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from firmware_bridge.messages import quaternion_from_euler
from runtime.core.vehicle import builtin
from tests.board_fixtures import ROOT, running_board
from tests.test_runtime_loop import attitude_model

DAEMON = [sys.executable, "-m", "runtime.daemon"]


def wait_for_rows(log: Path, n: int, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and (not log.exists() or log.read_text().count("\n") < n + 1):
        time.sleep(0.05)


def rows(log: Path) -> list[dict[str, str]]:
    return list(csv.DictReader(open(log)))


def test_config_file_print_and_override(tmp_path: Path) -> None:
    model = attitude_model(tmp_path)
    conf = tmp_path / "runtime.toml"
    conf.write_text(f'[model]\npath = "{model.name}"\n[controller]\nsamples = 64\n[link]\nport = "/dev/null"\n')
    out = subprocess.run([*DAEMON, "--config", str(conf), "--samples", "32", "--print-config"],
                         capture_output=True, text=True, timeout=60, cwd=ROOT)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "samples = 32" in out.stdout and f'path = "{model}"' in out.stdout  # the option over the file
    (tmp_path / "printed.toml").write_text(out.stdout)
    again = subprocess.run([*DAEMON, "--config", str(tmp_path / "printed.toml"), "--print-config"],
                           capture_output=True, text=True, timeout=60, cwd=ROOT)  # fmt: skip
    assert again.stdout == out.stdout
    conf.write_text("[controller]\nsampels = 64\n")
    bad = subprocess.run([*DAEMON, "--config", str(conf)], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "controller.sampels" in bad.stderr, bad.stderr


def test_sigterm_neutral_exit_0_sigint_neutral_exit_130_sigkill_leaves_both_logs(tmp_path: Path) -> None:
    model = attitude_model(tmp_path)
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGKILL):
        log, tlog, applied = tmp_path / f"{sig.name}.csv", tmp_path / f"{sig.name}.tlog", tmp_path / f"{sig.name}.a"
        with running_board("--profile", "field", "--speed", "10", "--initial-thrust", "14", "--log",
                           str(applied)) as board:  # fmt: skip
            daemon = subprocess.Popen([*DAEMON, str(model), "--port", board.path, "--duration", "100", "--samples",
                                       "50", "--log", str(log), "--tlog", str(tlog)], cwd=ROOT,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
            wait_for_rows(log, 5)
            daemon.send_signal(sig)
            out, err = daemon.communicate(timeout=30)
            time.sleep(0.3)
            board.stop()
        steps = rows(log)
        assert 5 <= len(steps) < 99 and all(r["compute_ms"] for r in steps)
        dump = subprocess.run([sys.executable, str(Path(sys.executable).with_name("mavlogdump.py")), "--types",
                               "ATTITUDE,SET_ACTUATOR_CONTROL_TARGET", str(tlog)],
                              capture_output=True, text=True, timeout=60)  # fmt: skip
        assert dump.stdout.count("ATTITUDE {") > 20 and dump.stdout.count("SET_ACTUATOR_CONTROL_TARGET {") >= 5
        last = np.loadtxt(applied, delimiter=",", ndmin=2)[-1]
        if sig is signal.SIGTERM:  # a service stop: the run ends as at the mission's end
            assert daemon.returncode == 0 and "verdict: valid run" in err, err
            np.testing.assert_allclose(last[1:], 0.0)  # the neutral command was the last one applied
        elif sig is signal.SIGINT:  # Ctrl-C: interrupted, exit 130, never "valid run"
            assert daemon.returncode == 130 and "verdict" not in err, err
            assert err.strip().splitlines()[-1].startswith("auv-runtime: interrupted (Ctrl-C) after "), err
            np.testing.assert_allclose(last[1:], 0.0)
        else:
            assert daemon.returncode == -signal.SIGKILL


def test_a_restart_mid_mission_resumes_from_the_reported_fins(tmp_path: Path) -> None:
    """The first daemon (PID) holds a 30° turn to starboard, rudder well over; it is killed and a second one flies a
    30° turn to port. Its first command moves the rudder by at most the slew limit from where the board reports it
    (SERVO_OUTPUT_RAW): started from neutral instead, it would swing it past the other side at once."""
    slew = float(builtin("micro_auv").actuators.fin_slew_rad_s.max())  # 10°/s over the 1 s step
    for name, heading in (("starboard", 30), ("port", -30)):
        plan = f"t_s,heading_deg,pitch_deg,depth_m,thrust,mode\n0,{heading},0,,14,step\n"
        (tmp_path / f"{name}.csv").write_text(plan)
    with running_board("--profile", "field", "--speed", "2", "--initial-thrust", "14", "--failsafe-timeout", "100",
                       "--heartbeat-timeout", "60") as board:  # fmt: skip
        logs = []
        for name in ("starboard", "port"):
            log = tmp_path / f"{name}.log.csv"
            daemon = subprocess.Popen([*DAEMON, "--controller", "pid", "--vehicle", "micro_auv", "--port", board.path,
                                       "--duration", "100", "--log", str(log), "--mission",
                                       str(tmp_path / f"{name}.csv")], cwd=ROOT, stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL)  # fmt: skip
            wait_for_rows(log, 3)
            daemon.send_signal(signal.SIGKILL)
            daemon.wait(timeout=10)
            logs.append(rows(log))
        board.stop()
    before, after = logs
    rudder_before, rudder_after = float(before[-1]["rudder_rad"]), float(after[0]["rudder_rad"])
    assert rudder_before > 1.5 * slew  # hard over to starboard, more than one step from neutral
    assert float(after[-1]["rudder_rad"]) < rudder_after  # the second daemon turns to port
    pwm_step = 2 * math.radians(40.0) / 800  # SERVO_OUTPUT_RAW reports whole µs: the position is known to ±½ of it
    assert abs(rudder_after - rudder_before) <= slew + pwm_step, (rudder_before, rudder_after)


def test_the_pid_flies_the_sysid_mission_without_a_model(tmp_path: Path) -> None:
    log = tmp_path / "sysid.csv"
    remus = builtin("remus100").actuators
    # in lockstep: each control tick waits for the daemon's command, so a busy CPU costs it no tick
    with running_board("--profile", "field", "--lockstep", "--speed", "10", "--vehicle", "remus100") as board:
        run = subprocess.run([*DAEMON, "--controller", "pid", "--vehicle", "remus100", "--mission", "sysid",
                              "--port", board.path, "--duration", "60", "--log", str(log)],
                             capture_output=True, text=True, timeout=120, cwd=ROOT)  # fmt: skip
        stats = board.stop()
    assert run.returncode == 0, run.stderr
    steps = rows(log)
    fins = np.array([[float(r["elevator_rad"]), float(r["rudder_rad"])] for r in steps])
    thrust = np.array([float(r["thrust"]) for r in steps])
    assert len(steps) >= 58 and stats["commands_applied"] == len(steps) + 1
    assert np.abs(fins).max() <= remus.fin_max_rad.max() + 1e-9 and np.abs(fins).max() > 0.01
    # thrusts stratified over 35-60 % of the largest thrust: in rpm, the square roots of those shares
    lo, hi = math.sqrt(0.35) * remus.thrust_max, math.sqrt(0.6) * remus.thrust_max
    assert lo - 1e-6 <= thrust.min() and thrust.max() <= hi + 1e-6


def test_a_schedule_file_is_flown(tmp_path: Path) -> None:
    model = attitude_model(tmp_path)
    plan = tmp_path / "plan.csv"
    plan.write_text("t_s,heading_deg,pitch_deg,depth_m,thrust,mode\n0,0,0,,12,step\n5,30,4,,12,step\n")
    log = tmp_path / "steps.csv"
    with running_board("--profile", "field", "--speed", "10", "--initial-thrust", "12") as board:
        run = subprocess.run([*DAEMON, str(model), "--port", board.path, "--mission", str(plan), "--duration", "10",
                              "--samples", "50", "--log", str(log)],
                             capture_output=True, text=True, timeout=120, cwd=ROOT)  # fmt: skip
        board.stop()
    assert run.returncode == 0, run.stderr
    steps = rows(log)
    psi0 = float(steps[0]["heading_ref_rad"])
    refs = np.array([float(r["heading_ref_rad"]) - psi0 for r in steps])
    np.testing.assert_allclose(refs[[0, 4]], 0.0, atol=1e-9)
    np.testing.assert_allclose(refs[5:], math.radians(30.0), atol=1e-9)
    np.testing.assert_allclose([float(r["pitch_rad_ref"]) for r in steps[5:]], math.radians(4.0), atol=1e-9)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_the_ground_station_starts_steers_and_stops_the_vehicle(tmp_path: Path) -> None:
    """A plain pymavlink client on localhost UDP: it sees the vehicle's heartbeat (a submarine) and attitude, START
    makes the vehicle fly its SET_ATTITUDE_TARGET heading, STOP puts it back on neutral."""
    model = attitude_model(tmp_path)
    log, applied = tmp_path / "steps.csv", tmp_path / "applied.csv"
    port = free_port()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    sock.settimeout(0.05)
    mav = mavlink2.MAVLink(None, 255, mavlink2.MAV_COMP_ID_MISSIONPLANNER)
    received: list[mavlink2.MAVLink_message] = []
    vehicle: list[tuple[str, int]] = []

    def pump(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                data, addr = sock.recvfrom(65535)
            except (TimeoutError, BlockingIOError):
                continue
            vehicle[:] = [addr]
            received.extend(m for m in mav.parse_buffer(data) or [] if not isinstance(m, mavlink2.MAVLink_bad_data))

    def send(msg: mavlink2.MAVLink_message) -> None:
        sock.sendto(bytes(msg.pack(mav)), vehicle[0])
        mav.seq = (mav.seq + 1) % 256

    with running_board("--profile", "field", "--speed", "5", "--initial-thrust", "14", "--log",
                       str(applied)) as board:  # fmt: skip
        daemon = subprocess.Popen([*DAEMON, str(model), "--port", board.path, "--mission", "gcs", "--gcs",
                                   f"udpout:127.0.0.1:{port}", "--duration", "200", "--samples", "50", "--log",
                                   str(log)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True)  # fmt: skip
        try:
            for _ in range(100):  # the daemon opens the model and the link first
                pump(0.1)
                if {"HEARTBEAT", "ATTITUDE"} <= {m.get_type() for m in received}:
                    break
            kinds = {m.get_type() for m in received}
            assert {"HEARTBEAT", "ATTITUDE"} <= kinds, kinds
            hb = next(m for m in received if m.get_type() == "HEARTBEAT")
            assert hb.type == mavlink2.MAV_TYPE_SUBMARINE
            assert not log.exists() or len(rows(log)) == 0  # waiting for START: no control step
            yaw = next(m for m in reversed(received) if m.get_type() == "ATTITUDE").yaw % (2 * math.pi)
            target = (yaw + math.radians(25)) % (2 * math.pi)
            send(mav.command_long_encode(1, 1, mavlink2.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0))
            for _ in range(30):  # targets are streamed, as in offboard control
                send(mav.set_attitude_target_encode(0, 1, 1, 0b111, quaternion_from_euler(0.0, 0.0, target),
                                                    0, 0, 0, 0.0))  # fmt: skip
                pump(0.1)
            wait_for_rows(log, 4, timeout_s=20)
            steps = rows(log)
            assert len(steps) >= 3
            assert abs(math.remainder(float(steps[-1]["heading_ref_rad"]) - target, 2 * math.pi)) < 1e-6
            send(mav.command_long_encode(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0))
            pump(1.5)
            acks = [m for m in received if m.get_type() == "COMMAND_ACK"]
            assert [a.result for a in acks] == [mavlink2.MAV_RESULT_ACCEPTED] * 2
            assert any(m.get_type() == "NAMED_VALUE_FLOAT" for m in received)
        finally:
            daemon.send_signal(signal.SIGTERM)
            out, err = daemon.communicate(timeout=30)
            board.stop()
            sock.close()
    assert daemon.returncode == 0, err
    last = np.loadtxt(applied, delimiter=",", ndmin=2)[-3:]
    np.testing.assert_allclose(last[:, 1:], 0.0, atol=1e-9)  # after STOP: neutral


@pytest.mark.parametrize("argv,message", [
    (["--controller", "pid", "--port", "/dev/null"], "--controller pid needs the vehicle"),
    (["--mission", "gcs", "--port", "/dev/null"], "no model"),
    (["--mission", "nowhere.csv", "--controller", "pid", "--vehicle", "micro_auv", "--port", "/dev/null"],
     "nowhere.csv"),
    (["--gcs", "udp:1.2.3.4", "--controller", "pid", "--vehicle", "micro_auv"], "--gcs udp:1.2.3.4: expected"),
])  # fmt: skip
def test_bad_service_settings_are_one_line(argv: list[str], message: str) -> None:
    run = subprocess.run([*DAEMON, *argv], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert run.returncode == 2 and run.stderr.count("\n") == 1 and message in run.stderr, run.stderr


def test_the_soak_benchmark_runs_and_reports(tmp_path: Path) -> None:
    model = attitude_model(tmp_path)
    run = subprocess.run([sys.executable, "-m", "tools.bench.soak", str(model), "--duration", "20", "--mission-length",
                          "10", "--samples", "50", "--flip-rate", "0.002"],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)  # fmt: skip
    assert run.returncode == 0, run.stderr
    out = run.stdout
    assert "crashes: 0" in out and "memory:" in out and "overruns:" in out, out
    flipped = int(out.split("'bytes_flipped_rx': ")[1].split(",")[0])
    assert flipped > 0  # the faults were on


MAVPROXY = Path(sys.executable).with_name("mavproxy.py")


@pytest.mark.skipif(not MAVPROXY.exists(), reason="MAVProxy is not installed")
def test_mavproxy_sees_the_flying_vehicle_and_its_attitude(tmp_path: Path) -> None:
    """MAVProxy connected to the daemon's ground-station link, as a BlueOS companion routes it: it detects the
    vehicle and prints its ATTITUDE while MPPI flies on the board."""
    import queue
    import threading

    model = attitude_model(tmp_path)
    port = free_port()
    lines: queue.Queue[str] = queue.Queue()
    with running_board("--profile", "field", "--speed", "5", "--initial-thrust", "14") as board:
        daemon = subprocess.Popen([*DAEMON, str(model), "--port", board.path, "--gcs", f"udpin:127.0.0.1:{port}",
                                   "--duration", "60", "--samples", "50"], cwd=ROOT, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL)  # fmt: skip
        proxy = subprocess.Popen([sys.executable, str(MAVPROXY), f"--master=udpout:127.0.0.1:{port}", "--daemon",
                                  "--non-interactive", "--no-state", "--cmd=watch ATTITUDE"], cwd=tmp_path,
                                 stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                 stdin=subprocess.DEVNULL)  # fmt: skip
        assert proxy.stdout is not None
        out = proxy.stdout
        threading.Thread(target=lambda: [lines.put(line) for line in out], daemon=True).start()
        seen: list[str] = []
        deadline = time.monotonic() + 30.0
        try:
            while time.monotonic() < deadline:
                while not lines.empty():
                    seen.append(lines.get())
                text = "".join(seen)
                if "Detected vehicle 1:1" in text and text.count("< ATTITUDE") >= 3:
                    break
                time.sleep(0.1)
        finally:
            for proc in (proxy, daemon):
                proc.terminate()
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
            board.stop()
    text = "".join(seen)
    assert "Detected vehicle 1:1" in text and text.count("< ATTITUDE {time_boot_ms") >= 3, text[-2000:]


def test_the_board_writes_a_standard_tlog(tmp_path: Path) -> None:
    model = attitude_model(tmp_path)
    tlog = tmp_path / "board.tlog"
    with running_board("--profile", "field", "--speed", "10", "--initial-thrust", "14", "--tlog", str(tlog)) as board:
        run = subprocess.run([*DAEMON, str(model), "--port", board.path, "--duration", "5", "--samples", "50"],
                             capture_output=True, text=True, timeout=60, cwd=ROOT)  # fmt: skip
        board.stop()
    assert run.returncode == 0, run.stderr
    dump = subprocess.run([sys.executable, str(Path(sys.executable).with_name("mavlogdump.py")), "--types",
                           "ATTITUDE,SET_ACTUATOR_CONTROL_TARGET,SERVO_OUTPUT_RAW", str(tlog)],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    for kind, at_least in (("ATTITUDE", 50), ("SET_ACTUATOR_CONTROL_TARGET", 5), ("SERVO_OUTPUT_RAW", 50)):
        assert dump.stdout.count(f"{kind} {{") >= at_least, (kind, dump.stdout[-500:])
