"""The console scripts of the tools that import torch: each imports its module inside a Ctrl-C guard, so that
Ctrl-C while torch loads (the first seconds of `auv-train`, `auv-export`, …) ends with one line and exit 130,
as it does later in the run (runtime.cli.run_main), instead of a traceback. This module imports nothing heavy."""

from __future__ import annotations

import importlib
import signal
import sys
from collections.abc import Callable

EXIT_INTERRUPTED = 130  # as runtime.cli's, which this module does not import (it pulls numpy)


def launch(prog: str, target: str, argv: list[str] | None = None) -> int:
    """Import `module:function` and run it on argv; Ctrl-C during the import: one line, exit 130."""
    module, function = target.split(":")
    try:
        main: Callable[[list[str] | None], int] = getattr(importlib.import_module(module), function)
    except KeyboardInterrupt:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C while this line is printed
        print(f"{prog}: interrupted while starting; nothing was done", file=sys.stderr)
        return EXIT_INTERRUPTED
    return main(argv)


def train(argv: list[str] | None = None) -> int:
    return launch("auv-train", "tools.train:main", argv)


def evaluate(argv: list[str] | None = None) -> int:
    return launch("auv-eval", "tools.evaluate:main", argv)


def ablation(argv: list[str] | None = None) -> int:
    return launch("auv-ablation", "tools.ablation:main", argv)


def sweep(argv: list[str] | None = None) -> int:
    return launch("auv-sweep", "tools.sweep:main", argv)


def export(argv: list[str] | None = None) -> int:
    return launch("auv-export", "export.export_model:main", argv)


def bench_inference(argv: list[str] | None = None) -> int:
    return launch("auv-bench-inference", "tools.bench_inference:main", argv)


def bench_robustness(argv: list[str] | None = None) -> int:
    return launch("auv-bench-robustness", "tools.bench_robustness:main", argv)


def bench_train(argv: list[str] | None = None) -> int:
    return launch("auv-bench-train", "tools.bench_train:main", argv)


def horizon_error(argv: list[str] | None = None) -> int:
    return launch("auv-horizon-error", "tools.horizon_error:main", argv)
