"""Benchmark: one PINN evaluation at batch 1000 and one MPPI rollout scoring (K = 1000, H = 10), onnxruntime
against torch eager and pytorch_mppi, side by side in one run, with the speed levers of the exported graph.

    auv-bench-inference [CHECKPOINT] [--repeats 30] [--samples 1000] [--horizon 10]

Without a checkpoint the model is a random 8 x 64 tanh PINN of the default configuration with its scaling fitted on a
small simulated dataset (the time of a rollout does not depend on the weights); rollouts start from recorded states
and perturb recorded actions. The variants run interleaved, one call each per round, so that load from other
processes falls on all of them alike; the table gives the median and the 10th-90th percentiles over the rounds,
and each variant's largest relative difference in the costs from torch eager's (fp32 exactness).

The last row is a floor, not a variant: the channels layout's folded network alone, the 4·H·substeps RK4-stage
evaluations of one scoring (40 of K samples each, one after the other, as in the rollout) in a single onnxruntime
call on one thread, with no RK4, kinematics or cost around them. No rollout through that network can be faster on
one core; the figure over the core count bounds what perfect parallelism could give.
"""

from __future__ import annotations

import os

# torch's OpenMP workers otherwise spin after each parallel region and take the core from the row timed next
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import logging  # noqa: E402
import math
import tempfile
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from export.checkpoint import load_checkpoint
from export.export_model import ExportConfig, Provenance, export_graph, relative_error, rollout_cases
from export.model import Pinn, PinnConfig
from export.onnx_graphs import FoldedNet, RolloutGraph
from export.training import fit_scaling, trajectories
from runtime.config import ControllerSettings
from runtime.core.cli import OneLineParser, fail, first_paragraph, int_arg
from runtime.core.cost import CostWeights, angle_mask, wrap_errors
from runtime.core.dataset import VELOCITY_PROFILES
from runtime.core.rollout import RolloutSpec, score
from runtime.core.vehicle import load_vehicle
from runtime.disturbance import DisturbanceObserver, ObserverConfig, TrimEstimate
from runtime.mppi import Mppi, MppiConfig
from runtime.onnx_model import Expectation, OnnxModel, SessionConfig, open_model
from tools.datagen import GeneratorConfig, generate

log = logging.getLogger(__name__)
RUNTIME = ControllerSettings()  # auv-runtime's defaults: the observer's and the trim's time constants
TARGET_MS = 12.0
# pause after each timed call: onnxruntime's multi-threaded sessions spin their workers for a while after a run, which
# would otherwise take the core from the row timed next
SETTLE_S = 0.02


@dataclass(frozen=True)
class Row:
    """One benchmarked variant: a label, the call to time, and the output to compare (costs or model outputs)."""

    group: str
    label: str
    call: Callable[[], np.ndarray]


def _pytorch_mppi(pinn: Pinn, feeds: dict[str, np.ndarray], k: int, horizon: int) -> tuple[Callable[[], np.ndarray],
                                                                                             Callable[[], np.ndarray]]:
    """pytorch_mppi's MPPI on Pinn.step with eq (24) as its running cost: (command() to time, scoring of our actions).

    The state handed to pytorch_mppi is [x, A_t, A_{t-1}] so that the running cost sees the action change of eq (24)
    and the dynamics the previous action the PINN takes as input.
    """
    from pytorch_mppi import MPPI

    n = pinn.config.n_state
    t = {k_: torch.as_tensor(v) for k_, v in feeds.items()}
    mask = torch.as_tensor(angle_mask(n), dtype=torch.float32)

    def dynamics(s: torch.Tensor, u: torch.Tensor, step: int) -> torch.Tensor:
        return torch.cat([pinn.step(s[:, :n], u, s[:, n : n + 3]), u, s[:, n : n + 3]], -1)

    def running_cost(s: torch.Tensor, u: torch.Tensor, step: int) -> torch.Tensor:
        # eq (24) for one step: the state after it against the reference, its action, the change from A_{t-1}
        err = wrap_errors(t["reference"][step] - s[:, :n], mask)
        dv = u - s[:, n + 3 :]
        return 0.5 * ((err**2 * t["q_s"]).sum(-1) + (u**2 * t["q_a"]).sum(-1) + (dv**2 * t["q_v"]).sum(-1))

    scale = torch.as_tensor(pinn.vehicle.actuators.scale, dtype=torch.float32)
    mppi = MPPI(dynamics, running_cost, n + 6, noise_sigma=torch.diag(0.1 * scale**2), num_samples=k, horizon=horizon,
                lambda_=1.0, u_min=-scale, u_max=scale, step_dependent_dynamics=True)  # fmt: skip
    s0 = torch.cat([t["x0"], t["a_prev"], t["a_prev"]])

    def command() -> np.ndarray:
        with torch.no_grad():
            return mppi.command(s0).numpy()

    def scoring() -> np.ndarray:
        mppi.state = s0
        with torch.no_grad():
            return mppi._compute_rollout_costs(t["actions"])[0].numpy()

    return command, scoring


def bench_model(checkpoint: str | None) -> tuple[Pinn, dict[str, np.ndarray]]:
    """The model (a checkpoint's, or a random one of the default shape with the scaling fitted on a small simulated
    dataset, so that its outputs are of physical size) and recorded states and actions to roll out from."""
    # the checkpoint's vehicle, or the built-in micro-AUV for a random model
    vehicle = load_checkpoint(checkpoint).model.vehicle if checkpoint else load_vehicle("micro_auv")
    ds = generate(GeneratorConfig(n_trajectories=2, duration_s=60.0, n_train=1, seed=0), vehicle)
    if checkpoint:
        pinn = load_checkpoint(checkpoint).model
    else:
        torch.manual_seed(0)
        config = PinnConfig()
        pinn = Pinn(config, *fit_scaling(config, trajectories(ds, "train", config.variant), ds.vehicle),
                    vehicle=ds.vehicle).eval()  # fmt: skip
    profile_ok = pinn.config.variant == "attitude" or ds.profile in VELOCITY_PROFILES
    tr = trajectories(ds, "test", pinn.config.variant) if profile_ok else None
    recorded = {"x": tr.x[0], "a": tr.a[0], "a_prev": tr.a_prev[0]} if tr is not None else {}
    return pinn, recorded


def build_rows(pinn: Pinn, recorded: dict[str, np.ndarray], folder: Path, k: int, horizon: int, batch: int,
               torch_threads: tuple[int, ...]) -> tuple[list[Row], dict[str, np.ndarray], list[OnnxModel]]:  # fmt: skip
    """Export the graphs into folder and make every timed call; returns rows, reference outputs, models to close."""
    feeds = rollout_cases(pinn, horizon, k, seed=0, recorded=recorded)[-1].feeds
    # the model alone (pytorch_mppi's rollout has no disturbance input): d = 0, a cost centred on zero
    feeds["disturbance"], feeds["a_ref"] = np.zeros_like(feeds["disturbance"]), np.zeros_like(feeds["a_ref"])
    weights = CostWeights(*(tuple(feeds[q].tolist()) for q in ("q_s", "q_a", "q_v")))
    args = (feeds["x0"], feeds["actions"], feeds["reference"], feeds["a_prev"], weights)
    c = pinn.config
    g = np.random.default_rng(1)
    features = (pinn.in_mean.numpy() + pinn.in_std.numpy() * g.standard_normal((batch, c.n_in))).astype(np.float32)
    paths = {}
    t0 = time.perf_counter()
    # the layout auv-export writes by default: channels for the MLP (a folded network), batch for the fossen model
    # (nothing to fold); "runtime": that graph with the states output the observer's prediction reads, for the
    # runtime's own MPPI step with and without offset-free control
    folds = c.model == "mlp"
    graphs = [("dyn", "dynamics", "batch", False), ("batch", "rollout", "batch", False),
              ("runtime", "rollout", "channels" if folds else "batch", True)]
    # the 6dof structured field's graph in the training's form too (its damping one row per sample, not one)
    per_row = c.model == "fossen" and c.variant == "6dof"
    if folds:
        graphs.append(("channels", "rollout", "channels", False))
    if per_row:
        graphs.append(("per_row", "rollout", "batch", False))
    for name, kind, layout, states in graphs:
        cfg = ExportConfig(horizon=horizon, layout=layout, with_states=states, export_form=name != "per_row")
        paths[name] = export_graph(pinn, kind, folder / f"{name}.onnx", cfg, Provenance())
    log.info("exported the graphs in %.1f s", time.perf_counter() - t0)
    exp_r = Expectation("rollout", c.variant, c.dt_s, horizon=horizon)
    exp_d = Expectation("dynamics", c.variant, c.dt_s)
    models: list[OnnxModel] = []

    def model(path: Path, expect: Expectation, **cfg: object) -> OnnxModel:
        m = open_model(path, expect, SessionConfig(**cfg))  # type: ignore[arg-type]
        models.append(m)
        return m

    dyn1, dyn2 = model(paths["dyn"], exp_d), model(paths["dyn"], exp_d, intra_op_threads=2)
    spec = RolloutSpec(c.variant, c.input_names, c.dt_s, c.substeps)
    per_stage = model(paths["dyn"], exp_d)
    torch_rollout = RolloutGraph(pinn, horizon, with_states=False)
    tf = torch.as_tensor(features)
    targs = [torch.as_tensor(feeds[n]) for n in ("x0", "actions", "reference", "a_prev", "q_s", "q_a", "q_v",
                                                  "disturbance", "a_ref")]  # fmt: skip
    mppi_command, mppi_scoring = _pytorch_mppi(pinn, feeds, k, horizon)

    def threads(n: int, fn: Callable[[], np.ndarray]) -> Callable[[], np.ndarray]:
        def call() -> np.ndarray:
            torch.set_num_threads(n)
            with torch.no_grad():
                return fn()

        return call

    def torch_eval() -> np.ndarray:
        return pinn(tf).numpy()

    def torch_score() -> np.ndarray:
        return torch_rollout(*targs)[0].numpy()

    def fused(m: OnnxModel) -> Callable[[], np.ndarray]:
        return lambda: m.score(*args)

    rows = [Row("eval", f"torch eager, {n} thread(s)", threads(n, torch_eval)) for n in torch_threads]
    rows += [
        Row("eval", "onnxruntime, 1 intra-op thread", lambda: dyn1.evaluate(features)),
        Row("eval", "onnxruntime, 2 intra-op threads", lambda: dyn2.evaluate(features)),
    ]
    rows += [Row("rollout", f"torch eager, Pinn.step, {n} thread(s)", threads(n, torch_score)) for n in torch_threads]
    rows += [
        Row("rollout", "pytorch_mppi MPPI.command (same dynamics and cost), 1 thread", threads(1, mppi_command)),
        Row("rollout", "onnxruntime per RK4 stage (dynamics graph + numpy RK4)",
            lambda: score(spec, per_stage.evaluate, *args[:4], *weights.arrays(np.float64))[0]),  # fmt: skip
        Row("rollout", "fused graph, batch layout, 1 thread", fused(model(paths["batch"], exp_r))),
        Row("rollout", "fused graph, batch layout, 2 shards x 1 thread", fused(model(paths["batch"], exp_r, shards=2))),
    ]
    if per_row:
        rows.append(Row("rollout", "fused batch graph, per-row damping (as trained), 1 thread",
                        fused(model(paths["per_row"], exp_r))))  # fmt: skip
    if folds:
        rows += [
            Row("rollout", "fused channels layout, ORT_ENABLE_EXTENDED (no NCHWc), 1 thread",
                fused(model(paths["channels"], exp_r, optimization="extended"))),  # fmt: skip
            Row("rollout", "fused channels layout, ORT_ENABLE_ALL, 1 thread", fused(model(paths["channels"], exp_r))),
            Row("rollout", "fused channels layout, 2 intra-op threads",
                fused(model(paths["channels"], exp_r, intra_op_threads=2))),  # fmt: skip
            Row("rollout", "fused channels layout, 2 shards x 1 thread",
                fused(model(paths["channels"], exp_r, shards=2))),  # fmt: skip
        ]
    layout = "channels" if folds else "batch"
    # the whole step of the runtime's MPPI (sampling, feasibility, the fused channels scoring, the update), as
    # pytorch_mppi's MPPI.command above: the same K, H, weights
    limits = load_vehicle("micro_auv").actuators

    def mppi_step(scorer: OnnxModel, samples: int) -> Callable[[], np.ndarray]:
        mppi = Mppi(scorer.score, horizon, weights, c.dt_s, limits, MppiConfig(samples=samples))

        def call() -> np.ndarray:
            mppi.reset(feeds["a_prev"].astype(float))
            return mppi.command(feeds["x0"].astype(float), feeds["reference"].astype(float)).action

        return call

    def offset_free_step(scorer: OnnxModel, samples: int) -> Callable[[], np.ndarray]:
        """Mppi.command with the disturbance observer (one K = 1 prediction a step) and the trim estimate."""
        n_nu = len(c.nu_names)
        cfg = ObserverConfig(c.dt_s, tuple(float(v) for v in pinn.out_std[:n_nu]), (0.0,) * n_nu,
                             RUNTIME.disturbance_time_constant_s)  # fmt: skip
        mppi = Mppi(scorer.score, horizon, weights, c.dt_s, limits, MppiConfig(samples=samples),
                    observer=DisturbanceObserver(scorer.predict, cfg),
                    trim=TrimEstimate(RUNTIME.trim_time_constant_s, c.dt_s))  # fmt: skip
        mppi.reset(feeds["a_prev"].astype(float))
        for _ in range(2):  # the first update after a reset measures the model's sensitivity (n_nu + 1 predictions)
            mppi.command(feeds["x0"].astype(float), feeds["reference"].astype(float))

        def call() -> np.ndarray:
            return mppi.command(feeds["x0"].astype(float), feeds["reference"].astype(float)).action

        return call

    runtime = model(paths["runtime"], exp_r)
    rows.append(Row("rollout", f"runtime Mppi.command (sampling, feasibility, {layout} scoring, update), 1 thread",
                    mppi_step(runtime, k)))  # fmt: skip
    rows.append(Row("rollout", "runtime Mppi.command, offset-free (observer's prediction, trim), 1 thread",
                    offset_free_step(runtime, k)))  # fmt: skip
    rows.append(Row("rollout", f"runtime Mppi.command, {layout} scoring in 2 shards x 1 thread",
                    mppi_step(model(paths[layout], exp_r, shards=2), k)))  # fmt: skip
    ref = {"eval": threads(1, torch_eval)(), "rollout": threads(1, torch_score)(), "mppi": threads(1, mppi_scoring)()}
    if folds and not c.nu_dot_from_tau:
        floor_call, ref["floor"] = _network_floor(pinn, folder, 4 * horizon * c.substeps, k)
        rows.append(Row("floor", "channels network alone: 4 H evaluations of K samples, one call, 1 thread",
                        floor_call))  # fmt: skip
    return rows, ref, models


class _Evaluations(torch.nn.Module):
    """The folded network applied to `count` consecutive K-sample slices in turn, as the RK4 stages apply it."""

    def __init__(self, net: FoldedNet, count: int, k: int) -> None:
        super().__init__()
        self.net, self.count, self.k = net, count, k

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.net(z[..., i * self.k : (i + 1) * self.k]) for i in range(self.count)], -1)


def _network_floor(pinn: Pinn, folder: Path, count: int, k: int) -> tuple[Callable[[], np.ndarray], np.ndarray]:
    """`count` evaluations of the folded channel network on K samples each, in one ONNX call; the call and torch's
    output."""
    import onnxruntime as ort

    c = pinn.config
    net = _Evaluations(FoldedNet(pinn, list(range(c.n_in))), count, k).eval()
    n = count * k
    g = np.random.default_rng(2)
    z = (pinn.in_mean.numpy()[:, None] + pinn.in_std.numpy()[:, None] * g.standard_normal((c.n_in, n)))
    z = z.astype(np.float32)[None, :, None, :]
    path = folder / "floor.onnx"
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(net, (torch.as_tensor(z),), str(path), dynamo=False, opset_version=17,
                          input_names=["z"], output_names=["nu_dot"])  # fmt: skip
        want = net(torch.as_tensor(z)).numpy().reshape(-1, n).T
    so = ort.SessionOptions()
    so.intra_op_num_threads, so.inter_op_num_threads = 1, 1
    so.log_severity_level = 3
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    return (lambda: sess.run(None, {"z": z})[0].reshape(-1, n).T), want


def run(pinn: Pinn, recorded: dict[str, np.ndarray], k: int, horizon: int, batch: int, repeats: int,
        torch_threads: tuple[int, ...] = (1, 2)) -> list[tuple[Row, np.ndarray, float]]:  # fmt: skip
    """Time every row `repeats` times, interleaved; returns (row, times in s, relative error vs torch eager)."""
    with tempfile.TemporaryDirectory(prefix="auv-bench-") as tmp:
        rows, ref, models = build_rows(pinn, recorded, Path(tmp), k, horizon, batch, torch_threads)
        try:
            errors = [relative_error(ref["mppi"], ref["rollout"]) if "MPPI.command" in r.label
                      else math.nan if "Mppi.command" in r.label  # its scoring is the channels row's
                      else relative_error(r.call(), ref[r.group]) for r in rows]  # fmt: skip
            for r in rows:  # warm-up
                r.call()
            times = np.zeros((len(rows), repeats))
            for i in range(repeats):
                for j, r in enumerate(rows):
                    t0 = time.perf_counter()
                    r.call()
                    times[j, i] = time.perf_counter() - t0
                    time.sleep(SETTLE_S)
        finally:
            for m in models:
                m.close()
    return [(r, times[j], errors[j]) for j, r in enumerate(rows)]


def main(argv: list[str] | None = None) -> int:
    parser = OneLineParser(prog="auv-bench-inference", description=first_paragraph(__doc__))
    parser.add_argument("checkpoint", nargs="?",
                        help="a trained checkpoint (default: a random model of the default shape)")
    parser.add_argument("--samples", type=int_arg(1, 100_000), default=1000, help="K")
    parser.add_argument("--horizon", type=int_arg(1, 1000), default=10, help="H")
    parser.add_argument("--batch", type=int_arg(1, 1_000_000), default=1000, help="batch of the model evaluation")
    parser.add_argument("--repeats", type=int_arg(1, 10_000), default=30, help="timed rounds")
    parser.add_argument("--torch-threads", default="1,2",
                        help="torch eager rows at these thread counts (default 1,2; torch at 2 threads can take "
                             "seconds per call when another process holds a core)")  # fmt: skip
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    try:
        torch_threads = tuple(int(n) for n in args.torch_threads.split(","))
    except ValueError:
        parser.error(f"--torch-threads {args.torch_threads!r}: expected integers separated by commas")
    if not torch_threads or min(torch_threads) < 1:
        parser.error(f"--torch-threads {args.torch_threads!r}: expected thread counts >= 1")
    try:
        what = args.checkpoint or "random 8 x 64, scaling from a small simulated dataset"
        print(f"auv-bench-inference: the model ({what}), its ONNX graphs and {args.repeats} interleaved rounds: "
              "about a minute", flush=True)  # fmt: skip
        pinn, recorded = bench_model(args.checkpoint)
        load0 = os.getloadavg()[0]
        results = run(pinn, recorded, args.samples, args.horizon, args.batch, args.repeats, torch_threads)
        load1 = os.getloadavg()[0]
    except (OSError, ValueError, RuntimeError) as exc:
        return fail(parser.prog, exc)
    c = pinn.config
    print(f"model: {c.variant}, {c.hidden_layers} x {c.width} {c.activation}, {c.n_in} inputs, substeps {c.substeps}; "
          f"K = {args.samples}, H = {args.horizon}, batch {args.batch}; {args.repeats} interleaved rounds; "
          f"{os.cpu_count()} CPUs, load average {load0:.2f} before, {load1:.2f} after; "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}")  # fmt: skip
    print(f"{'':<86} {'median ms':>9} {'p10-p90 ms':>13} {'vs torch':>8} {'rel err':>8}")
    base = {}
    for row, ts, err in results:
        med = 1e3 * float(np.median(ts))
        base.setdefault(row.group, med)
        p10, p90 = 1e3 * np.percentile(ts, [10, 90])
        title = {"eval": "model evaluation", "rollout": "rollout scoring", "floor": "arithmetic floor"}[row.group]
        print(f"{title + ': ' + row.label:<86} {med:9.2f} {f'{p10:.1f}-{p90:.1f}':>13} {base[row.group] / med:7.2f}x "
              f"{err:8.1e}")  # fmt: skip
    med = {row.label: 1e3 * float(np.median(ts)) for row, ts, _ in results}
    theirs = next(v for label, v in med.items() if "pytorch_mppi MPPI.command" in label)
    for label, v in med.items():
        if label.startswith("runtime Mppi.command"):
            print(f"{label}: {theirs / v:.2f}x pytorch_mppi's MPPI.command in the same run (goal >= 2.5x)")
    best = min(1e3 * float(np.median(ts)) for row, ts, _ in results if row.group == "rollout" and "fused" in row.label)
    print(f"best onnxruntime rollout scoring: {best:.2f} ms median (target <= {TARGET_MS:g} ms)")
    floor = [1e3 * float(np.median(ts)) for row, ts, _ in results if row.group == "floor"]
    if floor:
        cpus = os.cpu_count() or 1
        print(f"network arithmetic alone: {floor[0]:.2f} ms on one core; {floor[0] / cpus:.2f} ms if split perfectly "
              f"over all {cpus} cores, before any RK4, kinematics or cost")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
