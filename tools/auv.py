"""`auv`: every tool of the package as one command with subcommands, in the order of the workflow.

    auv --help                      the subcommands, one line each
    auv datagen --profile dvl --out out/data/dvl.npz
    auv bench link --seconds 3

Each subcommand runs the tool its `auv-*` name runs (`auv train` is `auv-train`, `auv bench link` is
`auv-bench-link`), with the same options and exit statuses; the `auv-*` names stay, `auv-runtime` among them (the
service's executable). The tools are imported only when run, inside the Ctrl-C guard of `tools.launch`, so
`auv --help` imports nothing heavy.
"""

from __future__ import annotations

import os
import sys

from tools.launch import launch

# (subcommand, its auv-* name, module:function, one line) in the order of the workflow
WORKFLOW = (
    ("vehicle", "auv-vehicle", "tools.vehicle_check:main", "check a vehicle file: keys, plausibility, stability"),
    ("datagen", "auv-datagen", "tools.datagen:main", "simulated training data (simulation, field, dvl profiles)"),
    ("import", "auv-import", "tools.import_log:main", "flight logs (tlog, CSV) to a training dataset"),
    ("plot", "auv-plot-dataset", "tools.plot_dataset:main", "plots of a dataset's trajectories"),
    ("train", "auv-train", "tools.train:main", "train a PINN (6dof or attitude) on a dataset"),
    ("eval", "auv-eval", "tools.evaluate:main", "long-term forecasts and R² of a model on a test split"),
    ("export", "auv-export", "export.export_model:main", "a trained model to self-describing ONNX"),
    ("board", "auv-board", "tools.board_emulator:main", "the emulated actuator board on a pty, the simulator as plant"),
    ("runtime", "auv-runtime", "runtime.daemon:main", "the vehicle daemon: MPPI (or PID) over MAVLink"),
    ("fly", "auv-closed-loop", "tools.closed_loop:main", "a closed loop on the board, scored (--compare: baselines)"),
    ("horizon-error", "auv-horizon-error", "tools.horizon_error:main", "the model's error along the horizon of a run"),
)
GROUPS = {
    "study": (
        "the paper's studies and model diagnostics",
        (
            ("ablation", "auv-ablation", "tools.study.ablation:main", "the paper's ablation (§3.4)"),
            ("sweep", "auv-sweep", "tools.study.sweep:main", "a grid of training settings"),
            ("eigen", "auv-eigen", "tools.eigen:main", "eigenvalues of the dynamics: RK4 sub-steps"),
            ("traps", "auv-traps", "tools.study.traps:main", "where the model's vector field departs from the plant's"),
        ),
    ),
    "bench": (
        "benchmarks that print their figures",
        (
            ("datagen", "auv-bench-datagen", "tools.bench.datagen:main", "dataset generation time"),
            ("train", "auv-bench-train", "tools.bench.train:main", "an epoch beside its arithmetic floor"),
            ("inference", "auv-bench-inference", "tools.bench.inference:main", "ONNX inference across settings"),
            ("mppi", "auv-bench-mppi", "tools.bench.mppi:main", "the MPPI step on onnxruntime"),
            ("link", "auv-bench-link", "tools.bench.link:main", "the link's budget, throughput, latency"),
            ("robustness", "auv-bench-robustness", "tools.bench.robustness:main", "trainings across vehicles, seeds"),
            ("soak", "auv-soak", "tools.bench.soak:main", "the daemon and board over hours"),
        ),
    ),
}
EXIT_USAGE = 2


class _GroupHelp(Exception):
    """`auv GROUP --help`: the group's subcommands are listed."""


def usage() -> str:
    names = [name for name, *_ in WORKFLOW] + [f"{g} {name}" for g, (_, entries) in GROUPS.items()
                                                for name, *_ in entries]  # fmt: skip
    width = max(len(n) for n in names) + 2
    lines = ["usage: auv SUBCOMMAND [OPTIONS]   (auv SUBCOMMAND --help: its options)", "", "the workflow:"]
    lines += [f"  {name:<{width}}{line}  ({alias})" for name, alias, _, line in WORKFLOW]
    for group, (title, entries) in GROUPS.items():
        lines += ["", f"{title} (auv {group} NAME):"]
        lines += [f"  {group + ' ' + name:<{width}}{line}  ({alias})" for name, alias, _, line in entries]
    return "\n".join(lines)


def resolve(argv: list[str]) -> tuple[str, str, list[str]]:
    """(the tool's name, module:function, its arguments) of a command line; ValueError naming a bad subcommand."""
    table = {name: (alias, target) for name, alias, target, _ in WORKFLOW}
    if not argv:
        raise ValueError("a subcommand is needed (auv --help lists them)")
    head, rest = argv[0], argv[1:]
    if head in table:
        return (*table[head], rest)
    if head in GROUPS:
        entries = {name: (alias, target) for name, alias, target, _ in GROUPS[head][1]}
        if rest[:1] in (["-h"], ["--help"]):
            raise _GroupHelp(head)
        if not rest or rest[0] not in entries:
            what = f"'{rest[0]}'" if rest else "nothing"
            raise ValueError(f"auv {head} {what}: expected one of {', '.join(entries)}")
        return (*entries[rest[0]], rest[1:])
    raise ValueError(f"'{head}' is not a subcommand: expected one of {', '.join([*table, *GROUPS])}")


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if args[:1] in (["-h"], ["--help"]):
        try:
            print(usage(), flush=True)
        except BrokenPipeError:  # `auv --help | head`: the reader has what it wanted
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    try:
        alias, target, rest = resolve(args)
    except _GroupHelp as group:
        title, entries = GROUPS[str(group)]
        print(f"usage: auv {group} NAME [OPTIONS]: {title}")
        for name, alias, _, line in entries:
            print(f"  {name:<12}{line}  ({alias})")
        return 0
    except ValueError as exc:
        print(f"auv: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    return launch(alias, target, rest)


if __name__ == "__main__":
    sys.exit(main())
