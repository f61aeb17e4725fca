"""auv-vehicle: check a vehicle file on its own and say what it describes — before a dataset, a model or a board
is made of it.

    auv-vehicle my_auv.toml
    auv-vehicle remus100

Reads the file as every tool does (each key checked, the rigid body and `[hydrodynamics]` bounded by physics:
docs/vehicles.md) and prints its name and fingerprint (what models, datasets and the board compare), the rigid
body, each actuator's range and slew, and — with `[hydrodynamics]` — the straight, level cruise at half the largest
thrust (its speed, and whether the vehicle is open-loop stable there: the eigenvalues `auv-eigen --vehicle`
prints). A bad file is one line naming the key, the value and the range, exit 2.
"""

from __future__ import annotations

import argparse
import math
import sys

from runtime.cli import OneLineParser, first_paragraph, run_main
from runtime.vehicle import load_vehicle
from tools.eigen import analyse, cruise_state
from tools.sim.params import HydroParams


def build_parser() -> OneLineParser:
    p = OneLineParser(prog="auv-vehicle", description=first_paragraph(__doc__),
                      epilog="Example: auv-vehicle runtime/vehicles/remus100.toml")  # fmt: skip
    p.add_argument("vehicle", help="a vehicle file (.toml) or a built-in vehicle's name")
    return p


def run(args: argparse.Namespace) -> int:
    v = load_vehicle(args.vehicle)
    b, a = v.body, v.actuators
    print(f"{v.name}: fingerprint {v.fingerprint()} ({v.source or 'built-in'})")
    print(f"rigid body: {b.mass_kg:g} kg, {b.length_m:g} m x {b.diameter_m:g} m, inertia "
          f"{', '.join(f'{i:g}' for i in b.inertia_kg_m2)} kg m², CB − CG "
          f"{', '.join(f'{cb - cg:+g}' for cb, cg in zip(b.cb_m, b.cg_m, strict=True))} m")  # fmt: skip
    for name in ("thrust", "elevator", "rudder"):
        act = getattr(a, name)
        unit = act.unit
        scale, shown = (180 / math.pi, "°") if unit == "rad" else (1.0, f" {unit}")
        slew = f"{act.rate_max_per_s * scale:g}{shown}/s" if math.isfinite(act.rate_max_per_s) else "none"
        print(f"{name}: ±{act.max * scale:g}{shown}, slew limit {slew}, channel {act.channel}")
    if not v.hydrodynamics:
        print("no [hydrodynamics]: enough for a model and the runtime; the simulator (datagen, the board) needs it")
        return 0
    hp = HydroParams.from_vehicle(v)
    thrust = 0.5 * hp.thrust_force_max_n(a.thrust_max)
    lam, _ = analyse(thrust, 1.0, (1,), hp)
    worst = max(lam, key=lambda z: z.real)
    u = cruise_state(thrust, hp)[6]
    verdict = "open-loop stable" if worst.real <= 1e-6 else "OPEN-LOOP UNSTABLE: a controller must hold it"
    print(f"cruise at {thrust:.1f} N (half the largest thrust): u = {u:.2f} m/s; least stable mode "
          f"λ = {worst.real:+.3f}{worst.imag:+.3f}i 1/s: {verdict}")  # fmt: skip
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    return run_main(parser.prog, lambda: run(args))


if __name__ == "__main__":
    sys.exit(main())
