"""Export a PINN checkpoint as two self-describing ONNX files, verified against torch on onnxruntime.

    auv-export CHECKPOINT --out-dir DIR [--layout auto|channels|batch] [--horizon 10] [--dataset PATH] [--no-verify]

writes DIR/<name>.dynamics.onnx (F_PINN, eq 11) and DIR/<name>.rollout.onnx (the fused MPPI rollout-cost graph, eq
23-24). Graph inputs and outputs (float32, SI units; `K` and `B` are the dynamic axes, everything else is fixed):

    dynamics  features (B, n_in) -> outputs (B, n_out)        ν̇ block then τ block, PinnConfig's names and order
    rollout   x0 (n,), actions (K, H, 3), reference (H, n), a_prev (3,), q_s (n,), q_a (3,), q_v (3,),
              disturbance (n_nu,), a_ref (3,) [, spread_weight (1,): an ensemble's]
              -> costs (K,) [, states (K, H, n)]              H fixed at export (`horizon` in the metadata)

`disturbance` is added to ν̇ at every RK4 stage and held over the horizon (offset-free MPPI,
`runtime.disturbance`; zero: the model alone), `a_ref` centres eq (24)'s action cost (zero: eq 24 as written).
An ensemble's rollout graph adds `spread_weight` × the members' spread over the horizon to each sample's cost
(`export.onnx_graphs.member_spread`; zero: eq 24 alone).

The metadata (ONNX metadata_props, strings; JSON where structured) describes the file, see `build_metadata`.
Verification (on by default) runs each file on onnxruntime against the torch model on random inputs and, when a
dataset is given (--dataset; a checkpoint records no path), on recorded states and actions too, and fails beyond a
relative error of 1e-5 (the largest absolute difference of each output component over the largest magnitude of that
component). A file beyond it still passes if onnxruntime is, output component by component, as close to the float64
result of the same model as torch's own fp32 one is (`within_fp32_rounding`): over a rollout's H steps the network
amplifies fp32 rounding, and the structured field's ν̇ = (τ − D ν − C ν − g) / M subtracts terms larger than itself,
so two fp32 evaluation orders then part by more.

Both files are written beside their targets and moved into place together only when both are complete and
verified: a failed export leaves the files already there as they were.

References:
    [paper] eq (11), (23), (24).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import logging
import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import torch

from export.checkpoint import load_checkpoint
from export.fossen import export_form
from export.model import Pinn, PinnEnsemble
from export.onnx_graphs import LAYOUTS, DynamicsGraph, LayoutError, RolloutGraph, rollout_graph
from export.trajectories import TrainingDataError, trajectories
from runtime.core.cli import OneLineParser, atomic_output, check_output_dir, int_arg, run_main
from runtime.core.cost import angle_mask
from runtime.core.dataset import load_dataset
from runtime.core.kinematics import pitch_out_of_bounds
from runtime.core.state import (
    ACTION_NAMES,
    ACTION_UNITS,
    ETA_NAMES,
    ETA_UNITS,
    NU_DOT_UNITS,
    NU_NAMES,
    NU_UNITS,
    TAU_UNITS,
)

log = logging.getLogger(__name__)

FORMAT = "auv-pinn-onnx"
# 2: the vehicle file (Vehicle.as_dict) and its fingerprint in the metadata; 3: the rollout graph's disturbance and
# a_ref inputs (offset-free MPPI); 4: an ensemble's rollout graph takes spread_weight. runtime.onnx_model reads 2-4.
FORMAT_VERSION = 4
EXPORTERS = ("torchscript", "dynamo")
KINDS = ("dynamics", "rollout")


class ExportError(RuntimeError):
    """A model could not be exported, or the exported file does not pass onnx.checker."""


class VerificationError(ExportError):
    """onnxruntime's outputs differ from torch's beyond the tolerance."""


@dataclass(frozen=True)
class ExportConfig:
    """Export settings, validated when built.

    Attributes:
        horizon: H of the rollout graph (steps of dt_s), fixed in the graph.
        layout: the rollout graph's network layout, "channels" (CPU default) or "batch" (see export.onnx_graphs).
        opset: ONNX opset.
        exporter: "torchscript" (torch.onnx legacy tracer, unrolls the loop) or "dynamo" (torch.export + onnxscript).
        with_states: also output the predicted states (K, H, n) of the rollout.
        verify: run onnxruntime against torch after export; rtol its tolerance.
        verify_samples: K (rollout) and B (dynamics) of the random verification inputs.
        seed: of the random verification inputs.
        export_form: trace `export.fossen.export_form` of the model (a 6dof structured field's constant damping as
            one row, D ν one MatMul); False traces the training's per-row form (auv-bench-inference's comparison).
    """

    horizon: int = 10
    layout: str = "channels"
    opset: int = 17
    exporter: str = "torchscript"
    with_states: bool = True
    verify: bool = True
    rtol: float = 1e-5
    verify_samples: int = 256
    seed: int = 0
    export_form: bool = True

    def __post_init__(self) -> None:
        if not (isinstance(self.horizon, int) and 1 <= self.horizon <= 1000):
            raise ExportError(f"horizon={self.horizon!r}: expected an integer in 1..1000")
        if self.layout not in LAYOUTS:
            raise ExportError(f"layout={self.layout!r}: expected one of {LAYOUTS}")
        if not (isinstance(self.opset, int) and 17 <= self.opset <= 21):
            raise ExportError(f"opset={self.opset!r}: expected an integer in 17..21")
        if self.exporter not in EXPORTERS:
            raise ExportError(f"exporter={self.exporter!r}: expected one of {EXPORTERS}")
        if not (math.isfinite(self.rtol) and 0 < self.rtol < 1):
            raise ExportError(f"rtol={self.rtol!r}: expected a value in (0, 1)")
        if not (isinstance(self.verify_samples, int) and 1 <= self.verify_samples <= 100_000):
            raise ExportError(f"verify_samples={self.verify_samples!r}: expected an integer in 1..100000")


@dataclass(frozen=True)
class Provenance:
    """Where the model came from, recorded in the metadata: the training dataset record and training settings."""

    dataset: dict[str, Any] = field(default_factory=dict)
    train_config: dict[str, Any] = field(default_factory=dict)
    checkpoint: str = ""


# -- metadata ----------------------------------------------------------------------------------------------------
def _feature_units(name: str) -> str:
    if name in NU_NAMES:
        return NU_UNITS[NU_NAMES.index(name)]
    if name in ACTION_NAMES:
        return ACTION_UNITS[ACTION_NAMES.index(name)]
    if name.endswith("_prev"):
        return ACTION_UNITS[ACTION_NAMES.index(name[: -len("_prev")])]
    return "1"


def state_layout(variant: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """Names and units of the rollout state of a variant (runtime.core.state)."""
    if variant == "6dof":
        return ETA_NAMES + NU_NAMES, ETA_UNITS + NU_UNITS
    return ETA_NAMES[3:] + NU_NAMES[3:], ETA_UNITS[3:] + NU_UNITS[3:]


def _tensor(name: str, shape: list[int | str], units: Any, components: Any = None) -> dict[str, Any]:
    return {"name": name, "shape": shape, "dtype": "float32", "units": units, "components": components}


Spec = list[dict[str, Any]]


def io_spec(pinn: Pinn, kind: str, horizon: int, with_states: bool) -> tuple[Spec, Spec]:
    """Inputs and outputs of a graph in order: name, shape (str entries are dynamic axes), dtype, units, components."""
    c = pinn.config
    if kind == "dynamics":
        out_units = list(NU_DOT_UNITS if c.variant == "6dof" else NU_DOT_UNITS[3:])
        out_units += list(TAU_UNITS if c.variant == "6dof" else TAU_UNITS[3:])
        inputs = [_tensor("features", ["B", c.n_in], [_feature_units(n) for n in c.input_names], list(c.input_names))]
        outputs = [_tensor("outputs", ["B", c.n_out], out_units, list(c.output_names))]
        return inputs, outputs
    names, units = state_layout(c.variant)
    n, h, acts = c.n_state, horizon, list(ACTION_NAMES)
    inputs = [
        _tensor("x0", [n], list(units), list(names)),
        _tensor("actions", ["K", h, 3], list(ACTION_UNITS), acts),
        _tensor("reference", [h, n], list(units), list(names)),
        _tensor("a_prev", [3], list(ACTION_UNITS), acts),
        _tensor("q_s", [n], [f"1/({u})^2" for u in units], list(names)),
        _tensor("q_a", [3], [f"1/({u})^2" for u in ACTION_UNITS], acts),
        _tensor("q_v", [3], [f"1/({u})^2" for u in ACTION_UNITS], acts),
        _tensor("disturbance", [len(c.nu_names)], list(NU_DOT_UNITS[-len(c.nu_names):]), list(c.nu_names)),
        _tensor("a_ref", [3], list(ACTION_UNITS), acts),
    ]
    if isinstance(pinn, PinnEnsemble):
        inputs.append(_tensor("spread_weight", [1], "1", None))
    outputs = [_tensor("costs", ["K"], "1", None)]
    if with_states:
        outputs.append(_tensor("states", ["K", h, n], list(units), list(names)))
    return inputs, outputs


def dynamic_axes(spec: list[dict[str, Any]]) -> dict[str, dict[int, str]]:
    """{tensor: {axis: name}} of the str entries of each shape."""
    return {t["name"]: {i: d for i, d in enumerate(t["shape"]) if isinstance(d, str)} for t in spec
            if any(isinstance(d, str) for d in t["shape"])}  # fmt: skip


def build_metadata(pinn: Pinn, kind: str, cfg: ExportConfig, provenance: Provenance) -> dict[str, str]:
    """The metadata_props of an exported graph (every value a string; JSON for structured values).

    Keys: format, format_version, kind ("dynamics" | "rollout"), variant, layout, inputs, outputs, dynamic_axes,
    feature_names, output_names, state_names, state_units, action_names, action_units, dt_s, substeps, horizon
    (rollout), cost (rollout), scaling {in_mean, in_std, out_mean, out_std}, scaling_folded, vehicle {m, I, ρ, L, V, …},
    actuators, model_config, dataset {sha256, profile, …}, dataset_sha256, train_config, checkpoint, exporter,
    torch_version, onnx_version, onnxruntime_version, opset.
    """
    c = pinn.config
    layout = cfg.layout if kind == "rollout" else "batch"
    inputs, outputs = io_spec(pinn, kind, cfg.horizon, cfg.with_states)
    names, units = state_layout(c.variant)
    lim = pinn.vehicle.actuators
    meta: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "kind": kind,
        "variant": c.variant,
        "layout": layout,
        "inputs": inputs,
        "outputs": outputs,
        "dynamic_axes": {k: {str(a): n for a, n in v.items()} for k, v in dynamic_axes(inputs + outputs).items()},
        "feature_names": list(c.input_names),
        "output_names": list(c.output_names),
        "state_names": list(names),
        "state_units": list(units),
        "action_names": list(ACTION_NAMES),
        "action_units": list(ACTION_UNITS),
        "dt_s": c.dt_s,
        "substeps": c.substeps,
        "scaling": {k: getattr(pinn, k).tolist() for k in ("in_mean", "in_std", "out_mean", "out_std")},
        "ensemble": _ensemble_meta(pinn),
        "scaling_folded": layout == "channels",
        "vehicle": pinn.vehicle.as_dict(),
        "vehicle_fingerprint": pinn.vehicle.fingerprint(),
        "actuators": lim.as_dict(),
        "model_config": c.as_dict(),
        "dataset": provenance.dataset,
        "dataset_sha256": str(provenance.dataset.get("sha256", "")),
        "train_config": provenance.train_config,
        "checkpoint": provenance.checkpoint,
        "exporter": f"auv-pinn export.export_model via torch.onnx ({cfg.exporter})",
        "torch_version": torch.__version__,
        "onnx_version": onnx.__version__,
        "onnxruntime_version": ort.__version__,
        "opset": cfg.opset,
    }
    if kind == "rollout":
        meta["horizon"] = cfg.horizon
        meta["cost"] = {"equation": "eq (24) over S_1..S_H and A_0..A_{H-1}; V_i = A_i - A_{i-1}, V_0 = A_0 - a_prev",
                        "angle_mask": angle_mask(c.n_state).tolist(), "angle_wrap": "[-pi, pi)"}  # fmt: skip
    return {k: v if isinstance(v, str) else json.dumps(v) for k, v in meta.items()}


def _ensemble_meta(pinn: Pinn) -> dict[str, Any]:
    """members: 1 for a single network; for a PinnEnsemble the count and each member's scaling (`scaling` above is
    the first member's); the network output is the members' mean."""
    members = getattr(pinn, "members", None)
    if members is None:
        return {"members": 1}
    keys = ("in_mean", "in_std", "out_mean", "out_std")
    return {"members": len(members), "combine": "mean of the members' outputs",
            "scaling": [{k: getattr(m, k).tolist() for k in keys} for m in members]}  # fmt: skip


# -- export ------------------------------------------------------------------------------------------------------
def _trace_inputs(pinn: Pinn, kind: str, horizon: int) -> tuple[torch.Tensor, ...]:
    c = pinn.config
    if kind == "dynamics":
        return (torch.zeros(4, c.n_in),)
    n = c.n_state
    spread = (torch.ones(1),) if isinstance(pinn, PinnEnsemble) else ()
    return (torch.zeros(n), torch.zeros(4, horizon, 3), torch.zeros(horizon, n), torch.zeros(3), torch.ones(n),
            torch.ones(3), torch.ones(3), torch.zeros(len(c.nu_names)), torch.zeros(3), *spread)  # fmt: skip


def export_graph(pinn: Pinn, kind: str, path: str | Path, cfg: ExportConfig, provenance: Provenance) -> Path:
    """Trace the dynamics ("dynamics") or rollout ("rollout") graph of pinn to path, attach metadata, check it.

    The file is written beside path and renamed onto it when complete (not verified: see export_model)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(path) as tmp:
        write_graph(pinn, kind, tmp, cfg, provenance, shown_as=path)
    log.info("wrote %s (%s, %s layout)", path, kind, cfg.layout if kind == "rollout" else "batch")
    return path


def write_graph(pinn: Pinn, kind: str, tmp: Path, cfg: ExportConfig, provenance: Provenance,
                shown_as: Path) -> None:  # fmt: skip
    """export_graph's work, into the file tmp; errors name the file as shown_as (its final path)."""
    path = shown_as
    pinn = export_form(pinn.eval()) if cfg.export_form else pinn.eval()  # type: ignore[assignment]
    if kind == "dynamics":
        module: torch.nn.Module = DynamicsGraph(pinn).eval()
    elif kind == "rollout":
        try:
            module = rollout_graph(pinn, cfg.layout, cfg.horizon, cfg.with_states)
        except LayoutError as exc:
            raise ExportError(str(exc)) from exc
    else:
        raise ExportError(f"kind={kind!r}: expected 'dynamics' or 'rollout'")
    inputs, outputs = io_spec(pinn, kind, cfg.horizon, cfg.with_states)
    args = _trace_inputs(pinn, kind, cfg.horizon)
    kwargs: dict[str, Any] = {"input_names": [t["name"] for t in inputs], "output_names": [t["name"] for t in outputs],
                              "opset_version": cfg.opset}  # fmt: skip
    axes = dynamic_axes(inputs + outputs)
    if cfg.exporter == "dynamo":
        dim = {n: torch.export.Dim(n, min=1, max=1_000_000) for n in ("B", "K")}
        kwargs["dynamic_shapes"] = {t["name"]: {i: dim[d] for i, d in axes[t["name"]].items()} if t["name"] in axes
                                    else None for t in inputs}  # fmt: skip
    else:
        kwargs["dynamic_axes"] = axes
    for p in pinn.parameters():
        p.requires_grad_(False)
    try:
        with torch.no_grad(), warnings.catch_warnings():
            # the TorchScript exporter is deprecated but traces the unrolled loop in seconds (README, export)
            warnings.simplefilter("ignore", DeprecationWarning)
            torch.onnx.export(module, args, str(tmp), dynamo=cfg.exporter == "dynamo", **kwargs)
    except Exception as exc:  # torch.onnx raises many types; re-raised with the graph named
        raise ExportError(f"{path}: torch.onnx.export ({cfg.exporter}) failed: {str(exc).splitlines()[0]}") from exc
    finally:
        for extra in tmp.parent.glob(tmp.name + "?*"):  # an exporter's side files (external data); onnx.save inlines
            extra.unlink(missing_ok=True)
    model = onnx.load(str(tmp))
    del model.metadata_props[:]
    for key, value in build_metadata(pinn, kind, cfg, provenance).items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    model.producer_name = "auv-pinn"
    try:
        onnx.checker.check_model(model, full_check=True)
    except onnx.checker.ValidationError as exc:
        raise ExportError(f"{path}: onnx.checker: {str(exc).splitlines()[0]}") from exc
    onnx.save(model, str(tmp))


# -- verification ------------------------------------------------------------------------------------------------
def _components(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, np.float64)
    return a.reshape(-1, 1) if a.ndim == 1 else a.reshape(-1, a.shape[-1])


def component_scale(want: np.ndarray) -> np.ndarray:
    """Largest magnitude of each component (last axis; one component for 1-D arrays)."""
    return np.abs(_components(want)).max(0)


def relative_error(got: np.ndarray, want: np.ndarray, scale: np.ndarray | None = None) -> float:
    """max over components of max|got − want| / scale (default: max|want| of the component, at least 1e-12)."""
    if np.shape(got) != np.shape(want):
        return math.inf
    s = component_scale(want) if scale is None else scale
    err = float((np.abs(_components(got) - _components(want)).max(0) / np.maximum(s, 1e-12)).max())
    return err if math.isfinite(err) else math.inf  # a NaN anywhere is the worst error, never a pass


ARBITER_CEILING = 1e-3  # the float64 arbiter refuses a model whose own fp32 rollout is this far from float64


def within_fp32_rounding(got: np.ndarray, want: np.ndarray, exact: np.ndarray, scale: np.ndarray,
                         rtol: float) -> bool:  # fmt: skip
    """Per output component, is onnxruntime's `got` as close to the float64 `exact` as torch fp32's `want` is?

    max |got − exact| ≤ 2 max |want − exact| + rtol · scale over each component's elements (scale: the component's
    largest magnitude): twice torch's own worst rounding in that component, or rtol where torch is exact in all of
    it. Per component, not per element: two fp32 evaluation orders round independently, so where torch happens to
    be exact onnxruntime need not be (measured: 1 in 30 tiny trained 6dof fossen models failed a per-element test
    with onnxruntime closer to float64 than torch over the component). The allowance is the component's: one large
    torch rounding (a rollout's last step) allows as large an error in each of its elements, the first steps' too:
    rounding is judged by its size, not by where it falls. Refused outright when torch's fp32 result
    itself is more than ARBITER_CEILING from float64 (then fp32 says little about this model at all).
    """
    g, w, e = _components(got), _components(want), _components(exact)
    s = np.maximum(np.asarray(scale, dtype=float), 1e-12)
    if not (np.isfinite(g).all() and relative_error(want, exact, scale) <= ARBITER_CEILING):
        return False
    return bool(np.all(np.abs(g - e).max(0) <= 2.0 * np.abs(w - e).max(0) + rtol * s))


@dataclass(frozen=True)
class VerifyCase:
    """One set of inputs for verification: a label and the arrays by graph input name."""

    label: str
    feeds: dict[str, np.ndarray]


def dynamics_cases(pinn: Pinn, samples: int, seed: int, recorded: dict[str, np.ndarray] | None) -> list[VerifyCase]:
    """Random features around the training scaling (and a batch of 1), plus recorded features when given."""
    g = np.random.default_rng(seed)
    mean, std = pinn.in_mean.numpy(), pinn.in_std.numpy()
    arrays = [("random", mean + 2.0 * std * g.standard_normal((samples, len(mean)))),
              ("random B=1", mean + std * g.standard_normal((1, len(mean))))]  # fmt: skip
    if recorded is not None:
        idx = g.choice(recorded["x"].shape[0], size=min(samples, recorded["x"].shape[0]), replace=False)
        x, a, ap = (torch.as_tensor(recorded[k][idx], dtype=torch.float32) for k in ("x", "a", "a_prev"))
        with torch.no_grad():
            arrays.append(("dataset", pinn.features(x, a, ap).numpy()))
    return [VerifyCase(label, {"features": np.asarray(v, dtype=np.float32)}) for label, v in arrays]


def rollout_cases(pinn: Pinn, horizon: int, samples: int, seed: int,
                  recorded: dict[str, np.ndarray] | None) -> list[VerifyCase]:  # fmt: skip
    """Random start states, actions within the actuator ranges, references and weights; plus recorded windows."""
    g = np.random.default_rng(seed)
    n, n_nu = pinn.config.n_state, len(pinn.config.nu_names)
    scale = pinn.vehicle.actuators.scale  # random verification inputs span the vehicle's own ranges
    out_std = pinn.out_std.numpy()[:n_nu]
    f32 = np.float32

    def case(label: str, x0: np.ndarray, actions: np.ndarray, reference: np.ndarray, a_prev: np.ndarray) -> VerifyCase:
        weights = {"q_s": g.uniform(0.1, 2.0, n), "q_a": g.uniform(0, 1, 3) / scale**2,
                   "q_v": g.uniform(0, 1, 3) / scale**2,
                   # a disturbance of a tenth of the training data's ν̇ spread, an action reference in range
                   "disturbance": 0.1 * out_std * g.standard_normal(n_nu), "a_ref": g.uniform(-0.5, 0.5, 3) * scale}
        if isinstance(pinn, PinnEnsemble):  # the spread term at a weight that makes it a visible part of the cost
            weights["spread_weight"] = np.array([g.uniform(1.0, 10.0)])
        feeds = {"x0": x0, "actions": actions, "reference": reference, "a_prev": a_prev, **weights}
        return VerifyCase(label, {k: np.asarray(v, dtype=f32) for k, v in feeds.items()})

    x0 = 0.3 * g.standard_normal(n)
    cases = [case("random", x0, g.uniform(-1, 1, (samples, horizon, 3)) * scale, x0 + g.standard_normal((horizon, n)),
                  g.uniform(-1, 1, 3) * scale)]  # fmt: skip
    if recorded is not None and recorded["x"].shape[0] > horizon + 1:
        x, a, ap = recorded["x"], recorded["a"], recorded["a_prev"]
        k0 = int(g.integers(0, x.shape[0] - horizon - 1))
        noise = 0.1 * g.standard_normal((samples, horizon, 3)) * scale
        actions = np.clip(a[k0 : k0 + horizon][None] + noise, -scale, scale)
        cases.append(case("dataset", x[k0], actions, x[k0 + 1 : k0 + horizon + 1], ap[k0]))
    return cases


def recorded_samples(dataset_path: str | Path, variant: str) -> dict[str, np.ndarray]:
    """States x, actions a, previous actions a_prev of the dataset's test split, flattened over trajectories.

    Only contiguous windows within one trajectory are used for rollouts: the first test trajectory is returned for
    those ("x", "a", "a_prev" of shape (T, ·)); the dynamics cases sample rows of it too.
    """
    try:
        tr = trajectories(load_dataset(dataset_path), "test", variant)
    except TrainingDataError as exc:
        raise TrainingDataError(f"{dataset_path}: {exc}") from exc
    if tr.x.shape[0] == 0:
        raise TrainingDataError(f"{dataset_path}: the test split holds no trajectory to verify on")
    return {"x": tr.x[0], "a": tr.a[0], "a_prev": tr.a_prev[0]}


def _session(path: Path) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.log_severity_level = 3
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def verify_graph(pinn: Pinn, kind: str, path: str | Path, cfg: ExportConfig,
                 recorded: dict[str, np.ndarray] | None = None, shown_as: Path | None = None) -> dict[str, float]:
    """onnxruntime against torch on each case; returns {case/output: relative error}; VerificationError beyond rtol.

    The rollout file is checked against the torch model's own `Pinn.step` rollout (layout "batch"), whatever layout
    the file holds. Messages name the file as shown_as when given (the final path of a file verified beside it).
    """
    sess = _session(Path(path))
    path = shown_as or Path(path)
    if kind == "dynamics":
        cases = dynamics_cases(pinn, cfg.verify_samples, cfg.seed, recorded)
        reference: torch.nn.Module = DynamicsGraph(pinn)
        names = ["outputs"]
    else:
        cases = rollout_cases(pinn, cfg.horizon, cfg.verify_samples, cfg.seed, recorded)
        reference = RolloutGraph(pinn, cfg.horizon, with_states=True)
        names = ["costs", "states"] if cfg.with_states else ["costs"]
    # the float64 arbiter: the same model in float64 (a rollout's fp32 rounding grows over its H steps; a single
    # evaluation of the structured field subtracts terms larger than its ν̇, τ − D ν − C ν − g, so two fp32 orders
    # of it part by more than rtol of ν̇'s scale too)
    exact: torch.nn.Module = (RolloutGraph(copy.deepcopy(pinn).double(), cfg.horizon, with_states=True)
                              if kind == "rollout" else DynamicsGraph(copy.deepcopy(pinn).double())).double()
    results, exact_results = [], []
    for case in cases:
        got = sess.run(["costs", "states"] if kind == "rollout" else names, case.feeds)
        feeds = [torch.as_tensor(case.feeds[i.name]) for i in sess.get_inputs()]
        with torch.no_grad():
            want, want64 = reference(*feeds), exact(*(f.double() for f in feeds))
        want = [w.numpy() for w in ((want,) if isinstance(want, torch.Tensor) else want)]
        want64 = [w.numpy() for w in ((want64,) if isinstance(want64, torch.Tensor) else want64)]
        if kind == "rollout":
            got, want, want64 = _regular_samples(case.label, path, pinn, got, want, want64)
        exact_results.append(want64[: len(names)])
        results.append((case.label, got[: len(names)], want[: len(names)]))
    # each component's scale over all cases, so that a batch of one is not judged against its own tiny values
    scales = [np.max([component_scale(r[2][j]) for r in results], 0) for j in range(len(names))]
    errors = {f"{label}/{name}": relative_error(g_, w_, scales[j]) for label, got, want in results
              for j, (name, g_, w_) in enumerate(zip(names, got, want, strict=False))}  # fmt: skip
    worst = max(errors, key=lambda k: errors[k])
    log.info("verified %s: worst relative error %.2e (%s)", path.name, errors[worst], worst)
    if errors[worst] <= cfg.rtol:
        return errors
    if exact_results:
        # A rollout of H steps through the network amplifies fp32 rounding (and a structured field's evaluation
        # cancels large terms): torch's own fp32 result can be further than rtol from the exact (float64) one, and
        # then two fp32 evaluation orders differ by more than rtol too. The graph passes if, per output component,
        # it is as close to the float64 result as torch's fp32 one is (within_fp32_rounding): as exact as fp32
        # allows here.
        ort64, torch64, ok = {}, {}, True
        for (label, got, want), w64 in zip(results, exact_results, strict=True):
            for j, name in enumerate(names):
                ort64[f"{label}/{name}"] = relative_error(got[j], w64[j], scales[j])
                torch64[f"{label}/{name}"] = relative_error(want[j], w64[j], scales[j])
                ok &= within_fp32_rounding(got[j], want[j], w64[j], scales[j], cfg.rtol)
        if ok:
            k64 = max(ort64, key=lambda k: ort64[k])
            log.info("verified %s against float64: onnxruntime %.2e, torch fp32 %.2e relative (%s); the %.2e "
                     "between them is fp32 rounding amplified by the rollout", path.name, ort64[k64], torch64[k64],
                     k64, errors[worst])  # fmt: skip
            errors.update({f"{k} vs float64": v for k, v in ort64.items()})
            return errors
    raise VerificationError(f"{path}: onnxruntime differs from torch by {errors[worst]:.3e} relative on {worst} "
                            f"(tolerance {cfg.rtol:g})")  # fmt: skip


def _regular_samples(label: str, path: Path, pinn: Pinn, got: list[np.ndarray], want: list[np.ndarray],
                     exact: list[np.ndarray]) -> tuple[list[np.ndarray], ...]:  # fmt: skip
    """Keep the rollouts whose torch states stay finite and clear of θ = ±π/2, the singularity of eq (3) and (6).

    Near it the Euler-angle rates diverge and any two fp32 evaluation orders part ways, so such samples say nothing
    about the export; a random, untrained model reaches it easily. VerificationError if fewer than a quarter remain.
    """
    states = want[1]
    eta = np.zeros(states.shape[:2] + (6,))
    eta[..., 4] = states[..., 4 if pinn.config.variant == "6dof" else 1]  # θ into the η layout
    ok = np.isfinite(states).all((1, 2)) & ~pitch_out_of_bounds(eta).any(1)
    if ok.sum() < max(1, len(ok) // 4):
        raise VerificationError(f"{path}: only {int(ok.sum())} of {len(ok)} {label} rollouts stay clear of "
                                "theta = +-pi/2 (eq 6 singular): cannot verify on these inputs")  # fmt: skip
    if not ok.all():
        log.info("%s: %s: %d of %d rollouts reach theta = +-pi/2 and are left out", path.name, label,
                 int((~ok).sum()), len(ok))  # fmt: skip
    return [g[ok] for g in got], [w[ok] for w in want], [e[ok] for e in exact]


@dataclass(frozen=True)
class ExportResult:
    """The files written and the verification errors by graph ({} when not verified)."""

    dynamics: Path
    rollout: Path
    errors: dict[str, dict[str, float]]


def export_model(pinn: Pinn, out_dir: str | Path, name: str, cfg: ExportConfig, provenance: Provenance | None = None,
                 dataset_path: str | Path | None = None,
                 recorded: dict[str, np.ndarray] | None = None) -> ExportResult:  # fmt: skip
    """Export both graphs of pinn to out_dir/<name>.{dynamics,rollout}.onnx and verify them (cfg.verify).

    Each graph is traced into a temporary file beside its target and verified there; both are renamed into place
    only when both are complete and verified, so a failure (ExportError, VerificationError, Ctrl-C) leaves out_dir
    as it was. Verification uses random inputs, and the recorded ones (`recorded`, or read from dataset_path, which
    is checked before anything is traced) when given.
    """
    provenance = provenance or Provenance()
    out = Path(out_dir)
    if cfg.verify and recorded is None and dataset_path is not None:
        recorded = recorded_samples(dataset_path, pinn.config.variant)
    out.mkdir(parents=True, exist_ok=True)
    targets = {k: out / f"{name}.{k}.onnx" for k in KINDS}
    errors: dict[str, dict[str, float]] = {}
    with contextlib.ExitStack() as stack:
        tmps = {k: stack.enter_context(atomic_output(p)) for k, p in targets.items()}
        for k in KINDS:
            t0 = time.perf_counter()
            log.info("tracing the %s graph (%s exporter) ...", k, cfg.exporter)
            write_graph(pinn, k, tmps[k], cfg, provenance, shown_as=targets[k])
            log.info("traced the %s graph in %.1f s", k, time.perf_counter() - t0)
        if cfg.verify:
            if recorded is None:
                log.info("no dataset given: verifying on random inputs only")
            for k in KINDS:
                log.info("verifying the %s graph on onnxruntime against torch ...", k)
                errors[k] = verify_graph(pinn, k, tmps[k], cfg, recorded, shown_as=targets[k])
    for k, path in targets.items():
        log.info("wrote %s (%s, %s layout)", path, k, cfg.layout if k == "rollout" else "batch")
    return ExportResult(targets["dynamics"], targets["rollout"], errors)


def main(argv: list[str] | None = None) -> int:
    parser = OneLineParser(prog="auv-export", description=__doc__.split("\n")[0])
    parser.add_argument("checkpoint", help="checkpoint file written by training (auv-train)")
    parser.add_argument("--out-dir", default="out/models", help="folder for the two .onnx files")
    parser.add_argument("--name", help="file stem: NAME.dynamics.onnx, NAME.rollout.onnx (default: the checkpoint's "
                        "stem)")  # fmt: skip
    parser.add_argument("--variant", choices=("6dof", "attitude"), help="refuse a checkpoint of another variant")
    parser.add_argument("--layout", choices=("auto", *LAYOUTS), default="auto",
                        help="rollout network layout: channels (CPU; mlp models only), batch, or auto: channels for an "
                             "mlp model, batch for a fossen one")
    parser.add_argument("--horizon", type=int_arg(1, 1000), default=10,
                        help="H of the rollout graph, 1..1000 steps of the model's dt, fixed in the file")
    parser.add_argument("--opset", type=int_arg(17, 21), default=17, help="ONNX opset, 17..21")
    parser.add_argument("--exporter", choices=EXPORTERS, default="torchscript",
                        help="torch.onnx exporter: torchscript (unrolls the rollout in seconds) or dynamo")
    parser.add_argument("--no-states", action="store_true", help="rollout graph outputs the costs only")
    parser.add_argument("--dataset",
                        help="dataset whose test split's recorded states and actions are verified on as well as "
                             "random inputs (default: none, random inputs only; a checkpoint records no dataset "
                             "path); checked before anything is traced")  # fmt: skip
    parser.add_argument("--no-verify", action="store_true",
                        help="skip the onnxruntime-vs-torch check (the files are still onnx.checker-checked)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    return run_main(parser.prog, lambda: export(args), errors=(ExportError, ValueError, OSError))


def export(args: argparse.Namespace) -> int:
    """auv-export's work once the command line is parsed: the checkpoint and dataset checked before any tracing."""
    name = args.name if args.name is not None else Path(args.checkpoint).stem
    if not name or Path(name).name != name or name in (".", ".."):
        raise ExportError(f"--name {name!r}: expected a file stem, without a folder")
    ckpt = load_checkpoint(args.checkpoint, variant=args.variant)
    layout = args.layout
    if layout == "auto":
        layout = "channels" if ckpt.model.config.model == "mlp" else "batch"
    elif layout == "channels" and ckpt.model.config.model != "mlp":
        raise ExportError(f"--layout channels: folds an MLP; {args.checkpoint} holds a {ckpt.model.config.model!r} "
                          "model (use --layout batch or auto)")  # fmt: skip
    cfg = ExportConfig(horizon=args.horizon, layout=layout, opset=args.opset, exporter=args.exporter,
                       with_states=not args.no_states, verify=not args.no_verify)  # fmt: skip
    recorded = recorded_samples(args.dataset, ckpt.model.config.variant) if args.dataset else None
    out_dir = check_output_dir(args.out_dir)
    provenance = Provenance(dataset=ckpt.dataset, train_config=ckpt.train_config, checkpoint=str(args.checkpoint))
    result = export_model(ckpt.model, out_dir, name, cfg, provenance, recorded=recorded)
    for kind, path in (("dynamics", result.dynamics), ("rollout", result.rollout)):
        check = f"worst relative error vs torch {max(result.errors[kind].values()):.2e}" if result.errors \
            else "not verified"  # fmt: skip
        log.info("%s: %s (%s)", kind, path, check)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
