"""Lockstep (`auv-board --lockstep`, `auv-closed-loop` by default): board time stands at each control tick until the
runtime's command for it arrives (or the deadline passes, counted), so a closed-loop run is a function of its seeds
and not of the machine's load."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

from tests.board_fixtures import ROOT, RawClient, running_board, thrust_controls
from tests.test_runtime_loop import attitude_model


def _board_times(client: RawClient, duration_s: float) -> list[float]:
    return [m.time_boot_ms / 1000 for m in client.receive(duration_s, {"ATTITUDE"})]


def test_board_time_waits_for_each_ticks_command_and_counts_a_missed_deadline() -> None:
    with running_board("--lockstep", "--profile", "field", "--lockstep-deadline", "1.5") as board:
        with RawClient(board.path) as client:
            client.heartbeat()
            # tick 0 stands while nobody commands: its telemetry again and again, unchanged
            seen = _board_times(client, 1.2)
            assert seen and set(seen) == {0.0}, seen
            client.command(thrust_controls(0.2))
            seen = _board_times(client, 0.6)  # the plant runs to tick 1 as fast as it can, then stands again
            assert seen and max(seen) == 1.0 and seen == sorted(seen), seen
            seen = _board_times(client, 0.6)  # re-sent every 0.5 s while it waits: once or twice in 0.6 s
            assert seen and set(seen) == {1.0}, seen
            client.heartbeat()
            client.command(thrust_controls(0.2))
            assert max(_board_times(client, 0.4)) == 2.0
            client.heartbeat()  # live, but no command: the deadline passes and the board goes on to tick 3
            assert max(_board_times(client, 1.8)) == 3.0
        stats = board.stop()
    assert stats["lockstep_ticks"] == 2 and stats["deadline_misses"] >= 1 and stats["overruns"] == 0, stats


def _closed_loop(tmp_path: Path, model: Path, out: str) -> tuple[dict, list[dict[str, str]], bytes]:
    run = subprocess.run([sys.executable, "-m", "tools.closed_loop", str(model), "--duration", "20", "--samples",
                          "100", "--out-dir", str(tmp_path / out)], capture_output=True, text=True, timeout=300,
                         cwd=ROOT)  # fmt: skip
    assert run.returncode == 0, run.stderr
    line = next(x for x in run.stdout.splitlines() if x.startswith("metrics: "))
    with open(tmp_path / out / "steps.csv") as fh:
        rows = list(csv.DictReader(fh))
    return json.loads(line.removeprefix("metrics: ")), rows, (tmp_path / out / "applied.csv").read_bytes()


def test_a_lockstep_run_is_the_same_with_the_other_core_idle_or_loaded(tmp_path: Path) -> None:
    model = attitude_model(tmp_path)
    quiet = _closed_loop(tmp_path, model, "quiet")
    burner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        loaded = _closed_loop(tmp_path, model, "loaded")
    finally:
        burner.kill()
        burner.wait()
    (m1, rows1, applied1), (m2, rows2, applied2) = quiet, loaded
    assert applied1 == applied2  # every command, at the same board time, to the bit
    timing = ("compute_ms",)
    assert [{k: v for k, v in r.items() if k not in timing} for r in rows1] == \
        [{k: v for k, v in r.items() if k not in timing} for r in rows2]  # fmt: skip
    assert len(rows1) == 20
    assert {k: v for k, v in m1.items() if not k.startswith("step_ms")} == \
        {k: v for k, v in m2.items() if not k.startswith("step_ms")}  # fmt: skip
    assert m1["deadline_misses"] == 0 and m1["rms_heading_deg"] > 0
