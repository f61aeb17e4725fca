"""auv-soak: a long closed loop with link faults switched on — the daemon's loop against auv-board on a pty, the
runtime's port wrapped in the fault-injecting port (bit flips, garbage bursts, truncated and dropped frames).

    auv-soak out/models/pinn_attitude_short.rollout.onnx --duration 3600 --speed 10

Runs `runtime.daemon`'s own setup and loop in this process (so that its memory can be read) for `--duration` board
seconds, restarting the loop when it stops on an error (counted as a crash, with its message), and prints: crashes,
the board's failsafe entries (none expected but those the faults cause), MPPI overruns against the control period,
commands sent and applied, frames corrupted, and the process's resident memory at the start and the end (growth
< 5 MB expected). The board runs `--speed` times real time: pick a speed this machine holds (auv-closed-loop prints
the step time), or overruns count the machine, not the software.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

from firmware_bridge.link import RuntimeLink
from firmware_bridge.messages import NEUTRAL_COMMAND
from firmware_bridge.port import open_serial
from runtime.config import RuntimeConfig
from runtime.core.cli import OneLineParser, first_paragraph, float_arg, int_arg, run_main
from runtime.daemon import LoopStats, build, check_board_vehicle, run_loop
from tools.fault_port import FaultConfig, faulty_factory


def rss_mb() -> float:
    """Resident set size of this process, MB (Linux /proc)."""
    with open("/proc/self/statm") as fh:
        pages = int(fh.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 1e6


def main(argv: list[str] | None = None) -> int:
    parser = OneLineParser(prog="auv-soak", description=first_paragraph(__doc__),
                           epilog="Example: auv-soak out/models/pinn_attitude_short.rollout.onnx --duration 600")
    parser.add_argument("model", help="the rollout model (auv-export's <name>.rollout.onnx)")
    parser.add_argument("--duration", type=float_arg(10.0, 86400.0), default=3600.0, help="board seconds to fly")
    parser.add_argument("--speed", type=float_arg(0.1, 100.0), default=10.0, help="board time per wall time")
    parser.add_argument("--samples", type=int_arg(2, 100_000), default=1000, help="MPPI samples K")
    parser.add_argument("--flip-rate", type=float_arg(0.0, 0.1), default=0.001,
                        help="per byte, both directions: probability of one flipped bit")
    parser.add_argument("--garbage-rate", type=float_arg(0.0, 1.0), default=0.01,
                        help="per frame written: probability of a burst of garbage after it")
    parser.add_argument("--drop-rate", type=float_arg(0.0, 1.0), default=0.01,
                        help="per frame written: probability that it is lost")
    parser.add_argument("--seed", type=int_arg(0, 2**32 - 1), default=0, help="seed of the faults and of MPPI")
    parser.add_argument("--mission-length", type=float_arg(10.0, 86400.0), default=600.0,
                        help="board seconds of each mission (the zigzag restarts after each)")
    args = parser.parse_args(argv)
    return run_main(parser.prog, lambda: _run(args))


def _run(args: argparse.Namespace) -> int:
    board = subprocess.Popen([sys.executable, "-m", "tools.board_emulator", "--profile", "field", "--speed",
                              str(args.speed), "--vehicle", str(Path(args.model).resolve()), "--initial-thrust",
                              "0", "--seed", str(args.seed)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)  # fmt: skip
    try:
        assert board.stdout is not None
        if not select.select([board.stdout], [], [], 20.0)[0]:
            raise RuntimeError("auv-board did not open its pty within 20 s")
        pty = board.stdout.readline().strip()
        if not pty:
            raise ValueError(f"auv-board: {board.communicate(timeout=5)[1].strip()}")
        cfg = RuntimeConfig().merged({"model.path": args.model, "link.port": pty, "controller.samples": args.samples,
                                      "controller.seed": args.seed, "mission.duration_s": args.mission_length})
        setup = build(cfg)
        faults = FaultConfig(byte_flip_rate=args.flip_rate, garbage_rate=args.garbage_rate, drop_rate=args.drop_rate,
                             seed=args.seed)  # fmt: skip
        factory, ports = faulty_factory(faults, open_serial)
        total, crashes, missions = LoopStats(), [], 0
        mem0 = rss_mb()
        t_start = time.monotonic()
        with setup.model or _Null(), RuntimeLink(setup.link, port_factory=factory) as link:
            check_board_vehicle(link, setup.vehicle)
            flown = 0.0
            while flown < args.duration - 1e-6:
                length = min(args.mission_length, args.duration - flown)
                try:
                    loop = dataclasses.replace(setup.loop, duration_s=length)
                    stats = run_loop(link, setup.controller, setup.plan, loop, lambda: False)
                except Exception as exc:  # noqa: BLE001 - the soak counts every failure of the loop
                    crashes.append(" ".join(str(exc).split())[:120] or type(exc).__name__)
                    time.sleep(1.0)
                    flown += 1.0
                    continue
                missions += 1
                flown += length
                for name in ("steps", "failed_steps", "skipped_ticks", "overruns", "bad_telemetry", "commands_unsent",
                             "failsafe_entries"):  # fmt: skip
                    setattr(total, name, getattr(total, name) + getattr(stats, name))
                total.compute_ms += stats.compute_ms
                print(f"auv-soak: {flown:.0f} of {args.duration:.0f} board s: {stats.status_line(length, 'ok')}",
                      file=sys.stderr, flush=True)  # fmt: skip
            link.send_actuators(NEUTRAL_COMMAND)
            ls = link.stats()
        mem1 = rss_mb()
        wall = time.monotonic() - t_start
    finally:
        if board.poll() is None:
            board.send_signal(signal.SIGTERM)
        out, err = board.communicate(timeout=30)
    reasons: dict[str, int] = {}
    for line in err.splitlines():
        if "failsafe:" in line:
            reason = line.split("failsafe:", 1)[1].strip().split(" for ")[0]
            reasons[reason] = reasons.get(reason, 0) + 1
    board_stats = json.loads([line for line in out.splitlines() if line.startswith("{")][-1])
    injected = {k: sum(getattr(p, k) for p in ports) for k in ("bytes_flipped_tx", "bytes_flipped_rx",
                                                                  "garbage_bursts", "frames_dropped")}  # fmt: skip
    d = total.as_dict()
    print(f"soak: {args.duration:g} board s in {wall:.0f} wall s ({missions} missions of {args.mission_length:g} s), "
          f"K = {args.samples}, speed {args.speed:g}x; faults injected {injected}")  # fmt: skip
    print(f"crashes: {len(crashes)}" + (f" ({'; '.join(crashes[:3])})" if crashes else ""))
    print(f"failsafe entries: board {board_stats['failsafe_entries']} (by the board's reason: {reasons}), seen by the "
          f"runtime {total.failsafe_entries}")  # fmt: skip
    print(f"overruns: {total.overruns} of {total.steps} steps (step {d['compute_ms_median']:.0f} ms median, "
          f"{d['compute_ms_p99']:.0f} ms p99); skipped ticks {total.skipped_ticks}; bad telemetry "
          f"{total.bad_telemetry}")  # fmt: skip
    print(f"commands: sent {ls.commands_sent}, unsent {ls.commands_unsent}, applied by the board "
          f"{board_stats['commands_applied']}; board link CRC errors {board_stats['link']['crc_errors']}")
    print(f"memory: {mem0:.1f} MB at the start, {mem1:.1f} MB at the end, growth {mem1 - mem0:+.1f} MB")
    return 0


class _Null:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> None:
        return None


if __name__ == "__main__":
    sys.exit(main())
