"""Independent trainings as tasks: on Ray when the `scale` extra is installed, else one after another.

`auv-train --ensemble N`, `auv-sweep`, `auv-ablation` and `auv-bench-robustness` each run trainings that share
nothing but their inputs. `run_tasks(fn, calls, ...)` runs `fn(**kwargs)` for each entry of `calls` and returns the
results in the order of `calls`:

- `--workers 1`, or Ray not installed: in this process, one after another (the tool says which and why);
- otherwise as Ray tasks: a local Ray instance on `--workers` cores (0: all of them), or the existing cluster at
  `--ray-address ADDR` (its nodes need this package installed, as `pip install -e '.[train,scale]'` does here).

Every task sets its own torch thread count (`--torch-threads`, default 1) and carries its own seed in its
arguments, so a task's result does not depend on where or beside what it ran: a Ray run gives the same weights,
bit for bit, as the sequential run of the same seeds (tests/test_tasks.py).

References: Ray Core, "Tasks" (`ray.remote`, `ray.get`), docs.ray.io.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

from runtime.core.cli import int_arg


def add_scale_args(parser: argparse.ArgumentParser) -> None:
    """--workers and --ray-address (a tool that runs several trainings)."""
    g = parser.add_argument_group("scale-out (Ray, the optional `scale` extra)")
    g.add_argument("--workers", type=int_arg(0, 4096), default=0,
                   help="trainings run at once: 1 runs them one after another in this process; 0 gives every "
                        "local core to a local Ray instance (or the cluster's, with --ray-address); without Ray "
                        "installed the trainings run one after another")  # fmt: skip
    g.add_argument("--ray-address", help="run the trainings on this existing Ray cluster (e.g. ray://head:10001 or "
                                         "auto) instead of a local instance (default: none)")  # fmt: skip


def ray_available() -> bool:
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def _call(fn: Callable[..., Any], torch_threads: int, kwargs: dict[str, Any]) -> Any:
    """One task: torch's thread count fixed first, so the arithmetic is the same wherever it runs."""
    import torch

    torch.set_num_threads(torch_threads)
    return fn(**kwargs)


def run_tasks(fn: Callable[..., Any], calls: Sequence[dict[str, Any]], *, workers: int = 0,
              ray_address: str | None = None, torch_threads: int = 1, what: str = "trainings",
              announce: Callable[[str], None] | None = None,
              on_result: Callable[[int, Any], None] | None = None) -> list[Any]:  # fmt: skip
    """fn(**kwargs) for each of `calls`, in their order: sequentially or as Ray tasks (see the module's text).

    fn must be a module-level function (a Ray task is sent by reference) and its arguments picklable.
    on_result(i, result) is called as each task ends (in the order they end), e.g. to print a table row.
    A task's exception is raised here, as the sequential run would raise it.
    """
    done = on_result or (lambda i, r: None)
    say = announce or (lambda line: print(line, file=sys.stderr, flush=True))
    n = len(calls)
    if ray_address and not ray_available():
        raise ValueError(f"--ray-address {ray_address}: Ray is not installed (pip install -e '.[scale]')")
    parallel = n > 1 and workers != 1 and (ray_available() or ray_address)
    if not parallel:
        if n > 1 and workers != 1:
            say(f"Ray is not installed (the `scale` extra): running {n} {what} one after another")
        out = []
        for i, c in enumerate(calls):
            out.append(_call(fn, torch_threads, c))
            done(i, out[-1])
        return out
    import ray

    started = not ray.is_initialized()
    if started:
        if ray_address:
            ray.init(address=ray_address, log_to_driver=True)
        else:
            cores = workers or os.cpu_count() or 1
            # the object store holds the datasets and the returned models: small; the dashboard is not needed
            ray.init(num_cpus=cores, include_dashboard=False, object_store_memory=256 * 2**20,
                     log_to_driver=True)  # fmt: skip
    where = f"the Ray cluster at {ray_address}" if ray_address else \
        f"a local Ray instance of {int(ray.cluster_resources().get('CPU', 0))} cores"  # fmt: skip
    say(f"running {n} {what} as Ray tasks on {where}")
    try:
        task = ray.remote(num_cpus=torch_threads)(_call)
        refs = [task.remote(fn, torch_threads, c) for c in calls]
        index = {ref: i for i, ref in enumerate(refs)}
        results: dict[int, Any] = {}
        pending = list(refs)
        try:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                i = index[ready[0]]
                results[i] = ray.get(ready[0])
                done(i, results[i])
            return [results[i] for i in range(n)]
        except ray.exceptions.RayTaskError as exc:  # the task's own exception, as the sequential run raises it
            raise (exc.cause if isinstance(exc.cause, BaseException) else exc) from None
    finally:
        if started:
            ray.shutdown()
