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

ROOT = Path(__file__).resolve().parents[1]
START_TIMEOUT_S = 20.0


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

