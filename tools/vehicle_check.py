"""auv-vehicle: check a vehicle file on its own and say what it describes — before a dataset, a model or a board
is made of it.

    auv-vehicle my_auv.toml
    auv-vehicle remus100
    auv-vehicle micro_auv --perturb 0 --out out/vehicles/micro_auv_p0.toml    # a plant other than the model's

Reads the file as every tool does (each key checked, the rigid body and `[hydrodynamics]` bounded by physics:
docs/vehicles.md) and prints its name and fingerprint (what models, datasets and the board compare), the rigid
body, each actuator's range and slew, and — with `[hydrodynamics]` — the straight, level cruise at half the largest
thrust (its speed, and whether the vehicle is open-loop stable there: the eigenvalues `auv-eigen --vehicle`
prints). A bad file is one line naming the key, the value and the range, exit 2.

`--perturb SEED --out FILE` writes the file with every `[hydrodynamics]` coefficient multiplied by its own factor
from U[1 − s, 1 + s] (`--spread s`, 0.3), drawn with SEED as `auv-bench-robustness` draws its variants
(`tools.sim.params.perturbed_vehicle`); name, rigid body and actuators stay, so its fingerprint is the
original's and a model of the original flies it: a board whose plant is not the model's.
"""

from __future__ import annotations

import argparse
import math
import re
import sys
from pathlib import Path

from runtime.core.cli import (
    OneLineParser,
    atomic_output,
    check_output_file,
    first_paragraph,
    float_arg,
    int_arg,
    run_main,
)
from runtime.core.vehicle import BUILTIN_DIR, Vehicle, load_vehicle
from tools.eigen import analyse, cruise_state
from tools.sim.params import HydroParams, perturbed_vehicle


def build_parser() -> OneLineParser:
    p = OneLineParser(prog="auv-vehicle", description=first_paragraph(__doc__),
                      epilog="Example: auv-vehicle runtime/core/vehicles/remus100.toml")  # fmt: skip
    p.add_argument("vehicle", help="a vehicle file (.toml) or a built-in vehicle's name")
    p.add_argument("--perturb", type=int_arg(0, 2**32 - 1),
                   help="write the vehicle with its hydrodynamic coefficients perturbed, drawn with this seed "
                        "(needs --out)")  # fmt: skip
    p.add_argument("--spread", type=float_arg(0.0, 0.9), default=0.3,
                   help="with --perturb: each coefficient times U[1 - spread, 1 + spread] (default 0.3)")
    p.add_argument("--out", help="with --perturb: the vehicle file to write (default: none)")
    return p


def write_perturbed(v: Vehicle, seed: int, spread: float, out: Path) -> Vehicle:
    """The vehicle's file with its [hydrodynamics] numbers replaced by perturbed_vehicle's (comments kept)."""
    source = Path(v.source) if v.source else BUILTIN_DIR / f"{v.name}.toml"
    text = source.read_text(encoding="utf-8")
    head, sep, hydro = text.partition("[hydrodynamics]")
    if not sep:
        raise ValueError(f"{source}: no [hydrodynamics] to perturb")
    p = perturbed_vehicle(v, seed, spread)
    lines = []
    for line in hydro.splitlines():
        m = re.match(r"^(\w+)(\s*=\s*)([^#]+?)(\s*#.*)?$", line)
        value = p.hydrodynamics.get(m.group(1)) if m else None
        if m and isinstance(value, int | float | list) and not isinstance(value, bool):
            line = f"{m.group(1)}{m.group(2)}{value!r}{m.group(4) or ''}"
        lines.append(line)
    with atomic_output(out) as tmp:
        tmp.write_text(head + sep + "\n".join(lines) + "\n", encoding="utf-8")
    written = load_vehicle(out)
    print(f"wrote {out}: {v.name} with its hydrodynamics perturbed (seed {seed}, ±{100 * spread:g} %), "
          f"fingerprint {written.fingerprint()}")  # fmt: skip
    return written


def run(args: argparse.Namespace) -> int:
    if (args.perturb is None) != (args.out is None):
        raise ValueError("--perturb and --out go together")
    out = check_output_file(args.out, inputs=(args.vehicle,)) if args.out else None
    v = load_vehicle(args.vehicle)
    if out is not None:
        v = write_perturbed(v, args.perturb, args.spread, out)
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
