"""Benchmark: wall time to generate the default `simulation` dataset (24 x 200 s, RK4 at 20 Hz). Target ≤ 10 s."""

from __future__ import annotations

import statistics
import sys
import time

from runtime.core.cli import OneLineParser, first_paragraph, int_arg
from runtime.core.vehicle import load_vehicle
from tools.datagen import GeneratorConfig, generate


def main(argv: list[str] | None = None) -> int:
    parser = OneLineParser(prog="auv-bench-datagen", description=first_paragraph(__doc__))
    parser.add_argument("--repeats", type=int_arg(1, 100), default=3, help="timed repeats (median reported)")
    parser.add_argument("--profile", choices=("simulation", "field", "dvl"), default="simulation",
                        help="dataset profile")
    parser.add_argument("--vehicle", default="micro_auv", help="vehicle file (.toml) or a built-in name")
    args = parser.parse_args(argv)
    vehicle = load_vehicle(args.vehicle)
    cfg = GeneratorConfig.default(args.profile)
    times = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        ds = generate(cfg, vehicle)
        times.append(time.perf_counter() - start)
    plant_steps = cfg.n_trajectories * cfg.duration_s / cfg.dt_plant_s
    med = statistics.median(times)
    print(f"datagen {args.profile}: {cfg.n_trajectories} trajectories x {cfg.duration_s:.0f} s, "
          f"plant at {1 / cfg.dt_plant_s:.0f} Hz, batch-vectorised RK4")  # fmt: skip
    print(f"  wall time  median {med:.2f} s  (min {min(times):.2f}, max {max(times):.2f}, {args.repeats} repeats)")
    print(f"  throughput {plant_steps / med:,.0f} vehicle-steps/s; target <= 10 s: {'met' if med <= 10 else 'MISSED'}")
    print(f"  sha256 {ds.content_sha256[:16]} (same seed, same file)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
