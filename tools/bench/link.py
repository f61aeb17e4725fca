"""auv-bench-link: the link to the emulated board at 115200 baud over a pty, with the emulator as a real process.

Prints:
  1. telemetry throughput: messages/s, bytes/s and the share of a 115200-baud line (8N1: 10 bits a byte) they need;
  2. command-to-SERVO_OUTPUT_RAW latency (median, p99): from writing a command to reading the board's output
     report that carries it, measured over the pty, plus the time the bytes of both frames take on a real line;
  3. under 1 % injected byte corruption (both directions): frame loss at each end, CRC errors, and the number of
     applied commands that were not sent as such (must be 0).

A pty does not limit the byte rate to the baud rate; the utilisation figure says whether a real line would carry it.
"""

from __future__ import annotations

import json
import math
import select
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from firmware_bridge.budget import budget_table
from firmware_bridge.link import LinkConfig, RuntimeLink
from firmware_bridge.messages import ActuatorCommand, command_to_controls, encode_servo_output
from firmware_bridge.port import open_serial
from runtime.core.cli import OneLineParser, float_arg, int_arg, run_main
from runtime.core.vehicle import builtin
from tools.fault_port import FaultConfig, faulty_factory

VEHICLE = "micro_auv"  # the vehicle file the board flies and the runtime's link maps (a built-in one)
BOARD_VEHICLE = builtin(VEHICLE)


class BenchError(RuntimeError):
    """The emulator did not start or stopped without statistics."""


@contextmanager
def _board(*args: str) -> Iterator[tuple[subprocess.Popen[str], str]]:
    cmd = [sys.executable, "-m", "tools.board_emulator", "--exit-after", "300", "--vehicle", VEHICLE, *args]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        ready, _, _ = select.select([proc.stdout], [], [], 30.0)
        path = proc.stdout.readline().strip() if ready else ""
        if not path:
            raise BenchError("the emulator did not print its port")
        yield proc, path
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=10)


def _stop(proc: subprocess.Popen[str]) -> dict[str, Any]:
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=30)
    lines = [line for line in out.splitlines() if line.startswith("{")]
    if not lines:
        raise BenchError(f"the emulator stopped without statistics: {err.strip()[-300:]}")
    return dict(json.loads(lines[-1]))


def _wait_first_record(link: RuntimeLink) -> None:
    if link.read_state(10.0) is None:
        raise BenchError("no telemetry from the emulator within 10 s")


def throughput(seconds: float, baud: int, profile: str) -> None:
    deep = ["--initial-depth", "10"] if profile == "dvl" else []  # below the DVL's surface blank
    with _board("--profile", profile, "--baud", str(baud), *deep) as (_, path):
        with RuntimeLink(LinkConfig(port=path, baud=baud, limits=BOARD_VEHICLE.actuators)) as link:
            _wait_first_record(link)
            s0, t0 = link.stats(), time.perf_counter()
            while time.perf_counter() - t0 < seconds:
                link.poll(0.05)
            s1, dt = link.stats(), time.perf_counter() - t0
    msgs = (s1.link.frames_received - s0.link.frames_received) / dt
    nbytes = (s1.link.bytes_received - s0.link.bytes_received) / dt
    records = (s1.telemetry_records - s0.telemetry_records) / dt
    print(f"telemetry ({profile} profile, 20 Hz, speed 1, {seconds:g} s, paced pty): {msgs:.1f} messages/s, "
          f"{records:.1f} records/s, {nbytes:.0f} bytes/s = {100 * nbytes * 10 / baud:.1f} % of {baud} baud "
          f"(the wire drops trailing zero bytes; the budget counts whole frames)")  # fmt: skip


def _frame_bytes() -> int:
    """Bytes of one SET_ACTUATOR_CONTROL_TARGET and one SERVO_OUTPUT_RAW frame as the link sends them."""
    mav = mavlink2.MAVLink(None, 1, 1)
    command = mav.set_actuator_control_target_encode(
        2**40, 0, 1, 1, command_to_controls(ActuatorCommand(9, 0.1, 0.1), BOARD_VEHICLE.actuators)
    )
    servo = encode_servo_output(mav, 2**31, ActuatorCommand(9, 0.1, 0.1), BOARD_VEHICLE.actuators)
    return len(command.pack(mav)) + len(servo.pack(mav))


def latency(samples: int, baud: int) -> None:
    with _board("--baud", str(baud), "--failsafe-timeout", "100") as (_, path):
        with RuntimeLink(LinkConfig(port=path, baud=baud, limits=BOARD_VEHICLE.actuators)) as link:
            _wait_first_record(link)
            delays_ms = []
            for i in range(samples):
                pwm = 1510 + 4 * (i % 90)  # a new thrust output each time (30 N over 400 µs: 0.075 N per µs)
                link.send_actuators(ActuatorCommand((pwm - 1500) * 30.0 / 400.0, 0.0, 0.0))
                t0 = time.perf_counter()
                while time.perf_counter() - t0 < 1.0:
                    link.poll(0.002)
                    if link.servo_output is not None and link.servo_output.pwm_us[0] == pwm:
                        delays_ms.append(1e3 * (time.perf_counter() - t0))
                        break
                link.poll(0.05 - (time.perf_counter() - t0) % 0.05)  # commands at about 20 Hz
    if not delays_ms:
        raise BenchError("no command showed up in SERVO_OUTPUT_RAW within 1 s")
    missed = samples - len(delays_ms)
    delays_ms.sort()
    p99 = delays_ms[min(len(delays_ms) - 1, math.ceil(0.99 * len(delays_ms)) - 1)]
    wire_ms = 1e3 * 10 * _frame_bytes() / baud
    print(f"command -> SERVO_OUTPUT_RAW latency over the paced pty ({len(delays_ms)} commands, {missed} missed; the "
          f"positions go out with the next telemetry set, every 50 ms): median {statistics.median(delays_ms):.2f} "
          f"ms, p99 {p99:.2f} ms, of which {wire_ms:.1f} ms are the bytes of both frames at {baud} baud")  # fmt: skip


def corruption(seconds: float, rate: float, baud: int) -> None:
    faults = FaultConfig(byte_flip_rate=rate, seed=1)
    factory, opened = faulty_factory(faults, open_serial)
    sent: set[tuple[float, ...]] = set()
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "applied.csv"
        with _board("--baud", str(baud), "--failsafe-timeout", "100", "--log", str(log)) as (proc, path):
            config = LinkConfig(port=path, baud=baud, limits=BOARD_VEHICLE.actuators)
            with RuntimeLink(config, port_factory=factory) as link:
                _wait_first_record(link)
                t0, k = time.perf_counter(), 0
                while time.perf_counter() - t0 < seconds:
                    k += 1
                    cmd = ActuatorCommand(0.25 * (k % 200) - 25.0, math.radians(k % 71 - 35), math.radians(k % 53 - 26))
                    sent.add(tuple(round(v, 4) for v in cmd.as_tuple()))
                    link.send_actuators(cmd)
                    while time.perf_counter() < t0 + k / 50.0:  # commands at 50 Hz
                        link.poll(max(0.0, t0 + k / 50.0 - time.perf_counter()))
                runtime = link.stats()
            board = _stop(proc)
        applied = [tuple(float(v) for v in line.split(",")[1:]) for line in log.read_text().splitlines()]
    corrupt = sum(tuple(round(v, 4) for v in row) not in sent for row in applied)
    b = board["link"]
    board_loss = b["lost_frames"] / max(1, b["frames_received"] + b["lost_frames"])
    print(f"{100 * rate:g} % byte corruption both ways ({seconds:g} s, {k} commands, "
          f"{sum(p.bytes_flipped_tx + p.bytes_flipped_rx for p in opened)} bytes flipped): "
          f"frame loss runtime->board {100 * board_loss:.1f} % ({b['crc_errors']} CRC errors), "
          f"board->runtime {100 * runtime.link.loss_rate:.1f} % ({runtime.link.crc_errors} CRC errors); "
          f"{len(applied)} commands applied, {corrupt} of them corrupted")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = OneLineParser(prog="auv-bench-link", description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float_arg(0.5, 600.0), default=5.0,
                   help="duration of the throughput and corruption runs")  # fmt: skip
    p.add_argument("--samples", type=int_arg(1, 100_000), default=200, help="commands timed for the latency")
    p.add_argument("--corruption", type=float_arg(0.0, 0.5), default=0.01, help="byte corruption rate")
    p.add_argument("--baud", type=int_arg(50, 4_000_000), default=115200, help="baud rate of the line")
    p.add_argument("--profile", choices=["simulation", "field", "dvl"], default="simulation",
                   help="the board's sensors")
    args = p.parse_args(argv)

    def body() -> int:
        print(f"the link's byte budget at its largest frames (firmware_bridge.budget), {args.baud} baud:")
        print(budget_table(args.baud))
        throughput(args.seconds, args.baud, args.profile)
        latency(args.samples, args.baud)
        corruption(args.seconds, args.corruption, args.baud)
        return 0

    return run_main("auv-bench-link", body, (BenchError, OSError, subprocess.TimeoutExpired))


if __name__ == "__main__":
    raise SystemExit(main())
