"""auv-bench-robustness: default training on each built-in vehicle and on perturbed plants, seeds x variants, one table.

Cells: every vehicle (the built-in files, and `--variants` plants made from the built-in micro-AUV with each of
its hydrodynamic coefficients multiplied by a factor drawn uniformly from [1 − 0.3, 1 + 0.3], seeded) × model
variant (6dof on simulation-profile data, attitude on field-profile data, both generated here by
`tools.datagen.generate`) × seed. Each cell is `auv-train`'s default training (`--substeps auto`, guards on) for
`--epochs`, then `auv-eval`'s forecast of the test split. The table gives per cell the pooled R² (ν for 6dof,
rates for attitude, and the rates against the true rates on field data), the per-trajectory median and mean, the
ran-away forecasts (non-finite or out of bound, `export.evaluation`), the test trajectories out of the training
envelope, the RK4 sub-steps chosen, the spike rollbacks, the largest pre-clip gradient norm of the first 5 epochs
and the training time.

Each cell is trained with every `--structures` model (the paper's mlp, the structured fossen one). `--envelope`
adds, per vehicle and variant, the out-of-envelope split: all runs sorted by their mean thrust command, the slower
half trains (validation carved from it) and the faster half is the test split, so that every test forecast leaves
the speeds the model was trained on.

`--ablation` trains instead each guard turned off in turn (6dof only), on the same vehicles and seeds.
The defaults are a quick look (1 seed, 30 epochs, 1 plant variant); `--full` is the targets' budget (3 seeds,
each model's default epochs — `auv-train`'s: 100 fossen, 300 mlp — 3 plant variants): hours on a CPU. With
`--rows FILE` each finished cell is appended to FILE as it ends and a rerun trains only the cells not there; a
cell's row carries its dataset's hash (`data_hash`), and one made from other data than the generator's now is
trained again (with --no-train: left out of the table).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import logging
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from export.evaluation import compare_envelope, evaluate, noise_levels, score
from export.model import MODELS
from export.training import EPOCHS, TrainConfig, trajectories
from runtime.core.cli import OneLineParser, atomic_output, check_output_file, float_arg, int_arg, run_main
from runtime.core.dataset import Dataset, content_hash
from runtime.core.vehicle import Vehicle, builtin, builtin_vehicles
from tools import train as train_cli
from tools.datagen import GeneratorConfig, generate
from tools.sim.params import perturbed_vehicle
from tools.tasks import add_scale_args, run_tasks

log = logging.getLogger(__name__)

# --ablation rows: the TrainConfig fields (or "substeps") that turn one guard off; warmup_epochs -3: a third of
# the epochs.
ABLATION: dict[str, dict[str, Any]] = {
    "default": {},
    "no-clip": {"grad_clip": 0.0},
    "no-spike": {"spike_factor": 0.0},
    "no-carve": {"val_fraction": 0.0},
    "no-floor": {"state_floor": 0.0},
    "warmup": {"warmup_epochs": -3},
    "substeps-1": {"substeps": 1},
    "no-guards": {"grad_clip": 0.0, "spike_factor": 0.0, "val_fraction": 0.0, "state_floor": 0.0},
}


def vehicles(names: list[str], n_variants: int) -> list[Vehicle]:
    """The built-in vehicles named, then n_variants perturbed micro-AUVs (seeds 0 … n_variants − 1)."""
    out = [builtin(n) for n in names]
    return out + [perturbed_vehicle(builtin("micro_auv"), s) for s in range(n_variants)]


def datasets(vehicle: Vehicle, seed: int) -> dict[str, Dataset]:
    """The 6dof (simulation profile: 20 runs of 200 s, 10 train / 10 test, no val split, a layout teams bring) and
    attitude (field profile, auv-datagen's default) datasets of a vehicle."""
    sim = GeneratorConfig(n_trajectories=20, n_train=10, n_val=0, seed=seed)
    field = dataclasses.replace(GeneratorConfig.default("field"), seed=seed)
    return {"6dof": generate(sim, vehicle), "attitude": generate(field, vehicle)}


def envelope_split(ds: Dataset) -> Dataset:
    """ds with its runs re-split by speed: the half with the lower mean thrust command trains, the faster half is
    the test split (no val split: training carves one from the slow half)."""
    order = np.argsort(ds["action"][..., 0].mean(1), kind="stable")
    half = len(order) // 2
    split = {"train": sorted(int(i) for i in order[:half]), "val": [], "test": sorted(int(i) for i in order[half:])}
    return Dataset(header={**ds.header, "split": split}, arrays=ds.arrays)


def train_cell(ds: Dataset, variant: str, seed: int, epochs: int, overrides: dict[str, Any],
               structure: str = "mlp") -> dict[str, Any]:  # fmt: skip
    """auv-train's defaults (with `overrides` of TrainConfig fields, or "substeps") for the `structure` model on ds,
    then the test forecast; the table's row."""
    parser = argparse.ArgumentParser()
    train_cli.add_model_args(parser)
    train_cli.add_train_args(parser)
    args = parser.parse_args(["--variant", variant, "--structure", structure])
    over = dict(overrides)
    substeps_over = over.pop("substeps", None)
    if over.get("warmup_epochs", 0) < 0:
        over["warmup_epochs"] = epochs // -over["warmup_epochs"]
    if substeps_over is None:
        substeps, notes = train_cli.auto_substeps(ds)
    else:
        substeps, notes = substeps_over, {"substeps": substeps_over}
    mc = train_cli.model_config(args, ds.dt_s, substeps)
    tc = dataclasses.replace(TrainConfig(), epochs=epochs, seed=seed, **over)
    res = train_cli.fit(mc, tc, ds, ds, out=None, progress=False, notes=notes, prior=args.prior)
    test = trajectories(ds, "test", variant)
    s, pred = evaluate(res.model, test, noise_levels(ds.header))
    names = ("u", "v", "w", "p", "q", "r") if variant == "6dof" else ("p", "q", "r")
    idx = s.index(names)
    per = s.r2_per_traj[:, idx].mean(1)
    row = {"pooled": float(np.mean(s.r2_pooled[idx])), "median": float(np.median(per)), "mean": float(np.mean(per)),
           "ran_away": int(s.ran_away.sum()), "n_test": int(s.ran_away.size),
           "ran_away_why": [w for w in s.ran_away_why if w], "substeps": substeps,
           "train_s": res.wall_s, "rollbacks": len(res.rollbacks),
           "grad_norm": max(h["grad_norm_max"] for h in res.history[:5]),
           "data_hash": content_hash(ds.arrays)}  # fmt: skip
    if test.x_true is not None:
        noise = {**noise_levels(ds.header), "p": 0.0, "q": 0.0, "r": 0.0}
        t = score(variant, test.x_true, pred, test.angle_index, noise)
        row["pooled_true"] = float(np.mean(t.r2_pooled[t.index(names)]))
    row["out_of_envelope"] = int(compare_envelope(trajectories(ds, "train", variant), test).outside.sum())
    return row


def table(rows: list[dict[str, Any]]) -> str:
    lines = ["| vehicle | split | variant | model | guards | seed | epochs | RK4 sub-steps | pooled R² | "
             "per-traj median | per-traj mean | pooled vs true rates | ran away | out of envelope | rollbacks | "
             "early grad norm | train time |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        true = f"{r['pooled_true']:.3f}" if "pooled_true" in r else "—"
        lines.append(f"| {r['vehicle']} | {r['split']} | {r['variant']} | {r['structure']} | {r['guards']} | "
                     f"{r['seed']} | {r['epochs']} | {r['substeps']} | "
                     f"{r['pooled']:.3f} | {r['median']:.3f} | {r['mean']:.3f} | {true} | {r['ran_away']} of "
                     f"{r['n_test']} | {r['out_of_envelope']} | {r['rollbacks']} | {r['grad_norm']:.0f} | "
                     f"{r['train_s']:.0f} s |")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = OneLineParser(prog="auv-bench-robustness", description=__doc__.split("\n")[0],
                           epilog="Example: auv-bench-robustness --epochs 30 --seeds 1")  # fmt: skip
    parser.add_argument("--vehicles", nargs="*", choices=builtin_vehicles(), default=builtin_vehicles(),
                        help="built-in vehicles to train on")  # fmt: skip
    parser.add_argument("--plant-variants", type=int_arg(0, 16), default=1,
                        help="perturbed micro-AUV plants (±30 %% per coefficient), 0..16")
    parser.add_argument("--model-variants", nargs="+", choices=("6dof", "attitude"), default=["6dof", "attitude"],
                        help="model variants")  # fmt: skip
    parser.add_argument("--structures", nargs="+", choices=MODELS, default=list(MODELS),
                        help=f"models trained in every cell (default: {' '.join(MODELS)})")
    parser.add_argument("--envelope", action="store_true",
                        help="add the out-of-envelope split per vehicle and variant (slower half of the runs by "
                             "thrust trains, faster half tests)")
    parser.add_argument("--seeds", type=int_arg(1, 100), default=1, help="training seeds per cell (0, 1, …)")
    parser.add_argument("--epochs", type=int_arg(1, 1_000_000),
                        help="epochs per training (default 30; with --full each model's auv-train default)")
    parser.add_argument("--full", action="store_true",
                        help="the targets' budget: 3 seeds, each model's default epochs (fossen 100, mlp 300), "
                             "3 plant variants (overrides --seeds and --plant-variants)")
    parser.add_argument("--ablation", nargs="*", choices=sorted(ABLATION),
                        help="train these rows instead (6dof only; none named: all): each guard off in turn, "
                             "no-guards all four off, warmup a horizon warm-up over a third of the epochs")
    parser.add_argument("--data-seed", type=int_arg(0, 10**9), default=0, help="seed of the generated datasets")
    parser.add_argument("--time-per-cell", type=float_arg(0), default=0.0,
                        help="stop each training after this many seconds (0: no limit)")
    parser.add_argument("--out", help="also write the table to this Markdown file (default: none)")
    parser.add_argument("--rows", help="a JSON-lines file of finished cells: each cell is appended as it ends, and "
                                       "cells already there (same labels, epochs and data seed, and made from "
                                       "the same data: their data_hash) are not trained again, so a grid stopped "
                                       "part way resumes (default: none)")
    parser.add_argument("--no-train", action="store_true",
                        help="with --rows: print the table of the cells already there, train nothing")
    add_scale_args(parser)
    args = parser.parse_args(argv)
    if args.no_train and not args.rows:
        parser.error("--no-train: needs --rows FILE (the finished cells to print)")
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    torch.set_num_threads(1)
    return run_main(parser.prog, lambda: run(args))


_KEY = ("vehicle", "split", "variant", "structure", "guards", "seed", "epochs", "data_seed")


def read_rows(path: Path) -> list[dict[str, Any]]:
    """The finished cells of a --rows file (none when it does not exist). Raises ValueError naming the line of a
    malformed one."""
    if not path.exists():
        return []
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as exc:
            raise ValueError(f"--rows {path}: line {n} is not JSON ({exc.msg})") from None
        if not isinstance(row, dict) or any(k not in row for k in (*_KEY, "pooled")):
            raise ValueError(f"--rows {path}: line {n} is not a cell of this benchmark (needs {', '.join(_KEY)})")
        rows.append(row)
    return rows


def append_row(path: Path, row: dict[str, Any]) -> None:
    """One finished cell on disk at once (a killed run loses only the cells still training)."""
    with open(path, "a") as fh:
        fh.write(json.dumps(row) + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def run(args: argparse.Namespace) -> int:
    out = check_output_file(args.out) if args.out else None
    rows_path = check_output_file(args.rows, "--rows") if args.rows else None
    done = {tuple(r[k] for k in _KEY): r for r in read_rows(rows_path)} if rows_path else {}
    seeds, n_plants = (3, 3) if args.full else (args.seeds, args.plant_variants)

    def epochs_of(structure: str) -> int:
        if args.epochs is not None:
            return int(args.epochs)
        return EPOCHS[structure] if args.full else 30

    ablation = args.ablation is not None
    guards = {k: ABLATION[k] for k in (args.ablation or ABLATION)} if ablation else {"default": {}}
    variants = ["6dof"] if ablation else args.model_variants
    t0 = time.perf_counter()
    calls: list[dict[str, Any]] = []
    labels: list[dict[str, Any]] = []
    cells: list[int | dict[str, Any]] = []  # per cell in the table's order: a finished row, or its index in calls
    missing = 0
    generated: dict[str, dict[str, Dataset]] = {}

    def dataset(vehicle: Vehicle, variant: str, split: str) -> Dataset:  # generated when a cell of it is trained
        if vehicle.name not in generated:
            print(f"auv-bench-robustness: generating {vehicle.name}'s datasets (seed {args.data_seed})", flush=True)
            generated[vehicle.name] = datasets(vehicle, args.data_seed)
        data = generated[vehicle.name]
        return data[variant] if split == "as generated" else envelope_split(data[variant])

    hashes: dict[tuple[str, str], str] = {}
    stale = 0

    def data_hash(vehicle: Vehicle, variant: str) -> str:  # the arrays' hash (both splits share them)
        if (vehicle.name, variant) not in hashes:
            hashes[vehicle.name, variant] = content_hash(dataset(vehicle, variant, "as generated").arrays)
        return hashes[vehicle.name, variant]

    for vehicle in vehicles(args.vehicles, n_plants):
        splits = ("as generated", "out of envelope") if args.envelope else ("as generated",)
        for split, variant, structure in itertools.product(splits, variants, args.structures):
            epochs = epochs_of(structure)
            for label, over in guards.items():
                if args.time_per_cell > 0:
                    over = {**over, "time_budget_s": args.time_per_cell}
                for seed in range(seeds):
                    lab = {"vehicle": vehicle.name, "split": split, "variant": variant, "structure": structure,
                           "guards": label, "seed": seed, "epochs": epochs, "data_seed": args.data_seed}
                    key = tuple(lab[k] for k in _KEY)
                    row = done.get(key)
                    if row is not None and "data_hash" in row and row["data_hash"] != data_hash(vehicle, variant):
                        stale += 1  # trained on data this generator no longer makes
                        row = None
                    if row is not None:
                        cells.append(row)
                        continue
                    if args.no_train:
                        missing += 1
                        continue
                    cells.append(len(calls))
                    calls.append({"ds": dataset(vehicle, variant, split), "variant": variant, "seed": seed,
                                  "epochs": epochs, "overrides": over, "structure": structure})  # fmt: skip
                    labels.append(lab)
    if stale:
        print(f"auv-bench-robustness: {stale} cells in {rows_path} were trained on other data (their data_hash is "
              f"not this generator's dataset's): {'left out' if args.no_train else 'training them again'}",
              flush=True)  # fmt: skip
    if args.no_train:
        print(f"auv-bench-robustness: {len(cells)} of {len(cells) + missing} cells in {rows_path}; {missing} not "
              f"trained yet", flush=True)  # fmt: skip
    elif done:
        print(f"auv-bench-robustness: {len(cells) - len(calls)} of {len(cells)} cells already in {rows_path}; "
              f"training {len(calls)}", flush=True)

    def finished(i: int, r: dict[str, Any]) -> None:
        row = {**r, **labels[i]}
        if rows_path is not None:
            append_row(rows_path, row)
        print(table([row]).splitlines()[-1], flush=True)

    results = run_tasks(train_cell, calls, workers=args.workers, ray_address=args.ray_address, what="cells",
                        on_result=finished)
    new_rows = [{**r, **lab} for r, lab in zip(results, labels, strict=True)]
    rows: list[dict[str, Any]] = [c if isinstance(c, dict) else new_rows[c] for c in cells]
    text = table(rows)
    budget = "/".join(sorted({f"{r['epochs']}" for r in rows}))
    print(f"\n{len(rows)} trainings of {budget} epochs ({len(calls)} trained in {time.perf_counter() - t0:.0f} s):"
          f"\n{text}")
    if out is not None:
        with atomic_output(out) as tmp:
            tmp.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
