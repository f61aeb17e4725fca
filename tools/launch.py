"""The console scripts of the tools that import torch: each imports its module inside a Ctrl-C guard, so that
Ctrl-C while torch loads (the first seconds of `auv-train`, `auv-export`, …) ends with one line and exit 130,
as it does later in the run (runtime.core.cli.run_main), instead of a traceback. This module imports nothing heavy."""

from __future__ import annotations

import importlib
import signal
import sys
from collections.abc import Callable

EXIT_INTERRUPTED = 130  # as runtime.core.cli's, which this module does not import (it pulls numpy)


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


def _entry(prog: str, target: str) -> Callable[[list[str] | None], int]:
    def entry(argv: list[str] | None = None) -> int:
        return launch(prog, target, argv)

    entry.__doc__ = f"{prog}: {target}, imported inside the Ctrl-C guard."
    return entry


# setup.cfg's console_scripts point here: entry name -> (the tool, module:function)
GUARDED = {
    "train": ("auv-train", "tools.train:main"),
    "evaluate": ("auv-eval", "tools.evaluate:main"),
    "ablation": ("auv-ablation", "tools.study.ablation:main"),
    "sweep": ("auv-sweep", "tools.study.sweep:main"),
    "export": ("auv-export", "export.export_model:main"),
    "bench_inference": ("auv-bench-inference", "tools.bench.inference:main"),
    "bench_robustness": ("auv-bench-robustness", "tools.bench.robustness:main"),
    "bench_train": ("auv-bench-train", "tools.bench.train:main"),
    "horizon_error": ("auv-horizon-error", "tools.horizon_error:main"),
}
train, evaluate, ablation, sweep, export, bench_inference, bench_robustness, bench_train, horizon_error = (
    _entry(*GUARDED[name]) for name in ("train", "evaluate", "ablation", "sweep", "export", "bench_inference",
                                        "bench_robustness", "bench_train", "horizon_error"))  # fmt: skip
