"""Helpers for the serial tests: the emulated board as a real process on a pty, always cleaned up."""

from __future__ import annotations

import json
import select
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import serial
from pymavlink.dialects.v20 import common as mavlink2

ROOT = Path(__file__).resolve().parents[1]
START_TIMEOUT_S = 60.0  # a loaded machine takes a while to start a board process


@dataclass
class BoardProcess:
    proc: subprocess.Popen[str]
    path: str

    def stop(self, timeout_s: float = 10.0) -> dict[str, Any]:
        """SIGTERM, wait, and return the board's final statistics (its last stdout line)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        out, err = self.proc.communicate(timeout=timeout_s)
        lines = [line for line in out.splitlines() if line.startswith("{")]
        assert lines, f"board printed no statistics; stderr:\n{err}"
        return dict(json.loads(lines[-1]))

    def signal(self, sig: int) -> None:
        self.proc.send_signal(sig)


@contextmanager
def running_board(*args: str, exit_after_s: float = 60.0) -> Iterator[BoardProcess]:
    """Start `auv-board` (as `python -m tools.board_emulator`) and yield it once it printed its pty path."""
    cmd = [sys.executable, "-m", "tools.board_emulator", "--exit-after", str(exit_after_s), *args]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        ready, _, _ = select.select([proc.stdout], [], [], START_TIMEOUT_S)
        if not ready:
            raise TimeoutError(f"board did not start within {START_TIMEOUT_S} s")
        path = proc.stdout.readline().strip()
        if not path:
            raise RuntimeError(f"board exited: {proc.communicate(timeout=5)[1]}")
        yield BoardProcess(proc, path)
    finally:
        if proc.poll() is None:
            proc.kill()
        try:
            proc.communicate(timeout=5)
        except (subprocess.TimeoutExpired, ValueError):
            pass


def wait_for(predicate: Callable[[], Any], timeout_s: float, step: Callable[[], Any] | None = None) -> Any:
    """Call step() until predicate() is truthy; raise TimeoutError after timeout_s (wall)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if step is not None:
            step()
        else:
            time.sleep(0.005)
        value = predicate()
        if value:
            return value
    raise TimeoutError(f"condition not met within {timeout_s} s")


class RawClient:
    """A plain pymavlink MAVLink 2 (`common`) endpoint on a pyserial port: no project code on the wire path.

    Used to send what the project's link never would: commands before heartbeats, wrong targets, NaN, bad
    signatures, replays.
    """

    def __init__(self, path: str, system_id: int = 1, component_id: int = 191, key: bytes | None = None) -> None:
        self.serial = serial.Serial(path, 115200, timeout=0)
        self.mav = mavlink2.MAVLink(self.serial, system_id, component_id)
        self.mav.robust_parsing = True
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)

    def __enter__(self) -> RawClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.serial.close()

    def send(self, msg: mavlink2.MAVLink_message) -> bytes:
        """Frame (and sign) one message and write it; returns the frame's bytes (to replay them)."""
        frame = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        self.serial.write(frame)
        return frame

    def heartbeat(self) -> bytes:
        return self.send(self.mav.heartbeat_encode(mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                                                   mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 4))  # fmt: skip

    def command(self, controls: list[float], target: tuple[int, int] = (1, 1), group: int = 0) -> bytes:
        """Send SET_ACTUATOR_CONTROL_TARGET; returns the frame's bytes (to replay them)."""
        return self.send(self.mav.set_actuator_control_target_encode(0, group, target[0], target[1], controls))

    def receive(self, duration_s: float, types: set[str] | None = None) -> list[Any]:
        """Good messages read over duration_s (wall)."""
        out: list[Any] = []
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            ready, _, _ = select.select([self.serial.fileno()], [], [], max(0.0, end - time.monotonic()))
            if not ready:
                break
            for msg in self.mav.parse_buffer(self.serial.read(max(1, self.serial.in_waiting))) or []:
                if msg.get_type() != "BAD_DATA" and (types is None or msg.get_type() in types):
                    out.append(msg)
        return out


    def receive_until(self, done: Callable[[list[Any]], bool], timeout_s: float,
                      types: set[str] | None = None) -> list[Any]:  # fmt: skip
        """Good messages read until done(all read so far) or timeout_s (wall): what a loaded machine delays."""
        out: list[Any] = []
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and not done(out):
            out += self.receive(min(0.1, max(0.0, end - time.monotonic())), types)
        return out


def thrust_controls(normalised: float) -> list[float]:
    """The 8 controls of a thrust-only command (controls[3] is thrust)."""
    return [0.0, 0.0, 0.0, normalised, 0.0, 0.0, 0.0, 0.0]
