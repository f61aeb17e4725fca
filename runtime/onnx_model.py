"""The on-vehicle ONNX model loader: opens an exported PINN graph, checks it describes what the caller expects, and
runs it on the configured onnxruntime execution providers. numpy and onnxruntime only.

    cfg = SessionConfig(providers=("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"))
    with open_model("out/models/pinn.rollout.onnx", Expectation("rollout", "6dof", dt_s=1.0), cfg) as model:
        log.info("executing on %s", model.provider)          # established by a real inference run at open
        costs = model.score(x0, actions, reference, a_prev, weights)   # (K,)

The file's metadata (written by `export.export_model`, see its `build_metadata`) must hold every key of
`REQUIRED_KEYS`; a missing key, a value of the wrong type, another format version, variant, kind, layout, dt or
horizon, and a truncated or corrupt file are refused with a one-line error of the classes below.

Providers: the configured list is tried in order. A provider this onnxruntime build does not list is skipped, one
whose session cannot be created is dropped and the rest retried; then one inference on zero inputs runs with
onnxruntime's profiler on, and the provider that executed the most graph nodes is reported (`provider`, with the
count per provider in `provider_nodes`): a Jetson build can list TensorRT and still place every node on the CPU.
"""

from __future__ import annotations

import json
import logging
import math
import os
import tempfile
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import onnxruntime as ort

from runtime.core.cost import CostWeights
from runtime.core.vehicle import Vehicle

log = logging.getLogger(__name__)

FORMAT = "auv-pinn-onnx"
FORMAT_VERSION = 4  # 3: the rollout graph's disturbance and a_ref inputs (offset-free MPPI); 4: an ensemble's
# rollout graph takes spread_weight (the members' spread as a cost term)
READ_VERSIONS = (2, 3, 4)  # 2: the vehicle file and its fingerprint; its rollout graphs run with d = 0, a_ref = 0
KINDS = ("dynamics", "rollout")
VARIANTS = ("6dof", "attitude")
LAYOUTS = ("batch", "channels")
OPTIMIZATION = {
    "disabled": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
    "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
    "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
    "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
}
# key -> the JSON type its value must decode to
REQUIRED_KEYS: dict[str, type | tuple[type, ...]] = {
    "format": str, "format_version": int, "kind": str, "variant": str, "layout": str, "inputs": list, "outputs": list,
    "dynamic_axes": dict, "feature_names": list, "output_names": list, "state_names": list, "state_units": list,
    "action_names": list, "action_units": list, "dt_s": (int, float), "substeps": int, "scaling": dict,
    "vehicle": dict, "model_config": dict, "dataset": dict, "dataset_sha256": str, "train_config": dict,
    "exporter": str, "torch_version": str, "opset": int,
}  # fmt: skip
ROLLOUT_KEYS: dict[str, type | tuple[type, ...]] = {"horizon": int, "cost": dict}


class ModelFileError(ValueError):
    """The model file is missing, truncated or not a readable ONNX model."""


class ModelMetadataError(ValueError):
    """The model's metadata lacks a required key, holds a malformed value or is of another format version."""


class ModelMismatchError(ValueError):
    """The model describes another kind, variant, layout, step or horizon than the caller expects."""


class ProviderError(RuntimeError):
    """None of the configured execution providers can run the model."""


class ModelInputError(ValueError):
    """Arrays handed to the model have the wrong shape or non-finite values."""


class ConfigError(ValueError):
    """A loader setting is outside its allowed set or range."""


@dataclass(frozen=True)
class SessionConfig:
    """How to run a model, settled at construction (from the daemon's configuration).

    Attributes:
        providers: execution providers in order of preference, e.g. ("TensorrtExecutionProvider",
            "CUDAExecutionProvider", "CPUExecutionProvider") on a Jetson, ("CPUExecutionProvider",) here.
        intra_op_threads: threads inside one node (1 is fastest for these small graphs on this CPU).
        inter_op_threads: threads across independent nodes (used with parallel_execution).
        parallel_execution: onnxruntime's ORT_PARALLEL execution mode.
        optimization: graph optimisation level, one of OPTIMIZATION ("all" enables the CPU's NCHWc kernels).
        shards: rollout only, split the K samples over this many sessions run from as many threads (onnxruntime
            releases the GIL); 1 on an accelerator.
        allow_spinning: let idle intra-op threads spin (onnxruntime's default).
    """

    providers: tuple[str, ...] = ("CPUExecutionProvider",)
    intra_op_threads: int = 1
    inter_op_threads: int = 1
    parallel_execution: bool = False
    optimization: str = "all"
    shards: int = 1
    allow_spinning: bool = True

    def __post_init__(self) -> None:
        if not self.providers or not all(isinstance(p, str) and p for p in self.providers):
            raise ConfigError(f"providers={self.providers!r}: expected a non-empty tuple of provider names")
        for name in ("intra_op_threads", "inter_op_threads", "shards"):
            v = getattr(self, name)
            if not (isinstance(v, int) and 1 <= v <= 64):
                raise ConfigError(f"{name}={v!r}: expected an integer in 1..64")
        if self.optimization not in OPTIMIZATION:
            raise ConfigError(f"optimization={self.optimization!r}: expected one of {sorted(OPTIMIZATION)}")

    def session_options(self) -> ort.SessionOptions:
        so = ort.SessionOptions()
        so.intra_op_num_threads = self.intra_op_threads
        so.inter_op_num_threads = self.inter_op_threads
        so.execution_mode = (ort.ExecutionMode.ORT_PARALLEL if self.parallel_execution
                             else ort.ExecutionMode.ORT_SEQUENTIAL)  # fmt: skip
        so.graph_optimization_level = OPTIMIZATION[self.optimization]
        so.log_severity_level = 3
        if not self.allow_spinning:
            so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        return so


@dataclass(frozen=True)
class Expectation:
    """What the caller needs the file to be; `None` fields accept any value.

    Attributes:
        kind: "dynamics" or "rollout"; variant: "6dof" or "attitude"; dt_s: the controller's model step (s).
        layout: "batch" or "channels"; horizon: the rollout's H; vehicle: the vehicle this runtime or board is
        set for (a model of another vehicle is refused).
    """

    kind: str
    variant: str | None = None
    dt_s: float | None = None
    layout: str | None = None
    horizon: int | None = None
    vehicle: Vehicle | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f"kind={self.kind!r}: expected one of {KINDS}")
        if self.variant is not None and self.variant not in VARIANTS:
            raise ConfigError(f"variant={self.variant!r}: expected one of {VARIANTS} or None")
        if self.dt_s is not None and not (isinstance(self.dt_s, int | float) and math.isfinite(self.dt_s)
                                          and self.dt_s > 0):  # fmt: skip
            raise ConfigError(f"dt_s={self.dt_s!r}: expected a finite number > 0 or None")
        if self.layout is not None and self.layout not in LAYOUTS:
            raise ConfigError(f"layout={self.layout!r}: expected one of {LAYOUTS} or None")
        if self.horizon is not None and not (isinstance(self.horizon, int) and self.horizon >= 1):
            raise ConfigError(f"horizon={self.horizon!r}: expected an integer >= 1 or None")


@dataclass(frozen=True)
class ModelMetadata:
    """The decoded metadata of a model file: the checked fields, and every key decoded (`fields`)."""

    kind: str
    variant: str
    layout: str
    dt_s: float
    substeps: int
    horizon: int | None
    feature_names: tuple[str, ...]
    output_names: tuple[str, ...]
    state_names: tuple[str, ...]
    vehicle: Vehicle
    fields: dict[str, Any] = field(repr=False)

    @classmethod
    def decode(cls, props: dict[str, str], where: str) -> ModelMetadata:
        """Decode and check metadata_props; ModelMetadataError names the first bad key."""
        values: dict[str, Any] = {}
        for key, value in props.items():
            try:
                values[key] = json.loads(value)
            except json.JSONDecodeError:
                values[key] = value
        if values.get("format") != FORMAT:
            raise ModelMetadataError(f"{where}: metadata 'format' is {values.get('format')!r}, expected {FORMAT!r} "
                                     "(not an exported auv-pinn model)")  # fmt: skip
        if values.get("format_version") not in READ_VERSIONS:
            raise ModelMetadataError(f"{where}: format_version {values.get('format_version')!r} is not supported "
                                     f"(this loader reads {', '.join(map(str, READ_VERSIONS))})")  # fmt: skip
        required = dict(REQUIRED_KEYS)
        if values.get("kind") == "rollout":
            required.update(ROLLOUT_KEYS)
        for key, typ in required.items():
            if key not in values:
                raise ModelMetadataError(f"{where}: metadata lacks the required key {key!r}")
            v = values[key]
            if not isinstance(v, typ) or isinstance(v, bool):
                raise ModelMetadataError(f"{where}: metadata {key!r}={props[key][:60]!r} is not a {typ}")
        for key, allowed in (("kind", KINDS), ("variant", VARIANTS), ("layout", LAYOUTS)):
            if values[key] not in allowed:
                raise ModelMetadataError(f"{where}: metadata {key!r}={values[key]!r}, expected one of {allowed}")
        dt = float(values["dt_s"])
        if not (math.isfinite(dt) and dt > 0) or values["substeps"] < 1:
            raise ModelMetadataError(f"{where}: metadata dt_s={dt!r}, substeps={values['substeps']!r} out of range")
        try:
            vehicle = Vehicle.from_dict(values["vehicle"])
        except ValueError as exc:
            raise ModelMetadataError(f"{where}: metadata 'vehicle': {exc}") from None
        return cls(kind=values["kind"], variant=values["variant"], layout=values["layout"], dt_s=dt, vehicle=vehicle,
                   substeps=int(values["substeps"]), horizon=values.get("horizon"),
                   feature_names=tuple(values["feature_names"]), output_names=tuple(values["output_names"]),
                   state_names=tuple(values["state_names"]), fields=values)  # fmt: skip

    def check(self, expect: Expectation, where: str) -> None:
        """ModelMismatchError when the file is not what `expect` asks for."""
        for name in ("kind", "variant", "layout", "horizon"):
            want = getattr(expect, name)
            if want is not None and getattr(self, name) != want:
                raise ModelMismatchError(f"{where}: a model of {name} {getattr(self, name)!r}, expected {want!r}")
        if expect.dt_s is not None and not math.isclose(self.dt_s, expect.dt_s, rel_tol=1e-9, abs_tol=1e-12):
            raise ModelMismatchError(f"{where}: a model of dt_s {self.dt_s!r} s, expected {expect.dt_s!r} s")
        if expect.vehicle is not None:
            try:
                expect.vehicle.check_same(self.vehicle, f"{where}: the model")
            except ValueError as exc:
                raise ModelMismatchError(str(exc)) from None


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return " ".join(text.splitlines()[0].split()) if text else type(exc).__name__


def _probe_feeds(sess: ort.InferenceSession) -> dict[str, np.ndarray]:
    """Zero inputs of every graph input with dynamic axes set to 2 (cos 0 = 1: no singular kinematics)."""
    return {i.name: np.zeros([d if isinstance(d, int) else 2 for d in i.shape], dtype=np.float32)
            for i in sess.get_inputs()}  # fmt: skip


def _establish(path: Path, model_bytes: bytes, cfg: SessionConfig,
               providers: list[str]) -> tuple[ort.InferenceSession, dict[str, int]]:  # fmt: skip
    """Create a session on `providers`, run the probe with profiling, return it and the nodes run per provider."""
    so = cfg.session_options()
    with tempfile.TemporaryDirectory(prefix="auv-ort-probe-") as tmp:
        so.enable_profiling = True
        so.profile_file_prefix = os.path.join(tmp, "probe")
        sess = ort.InferenceSession(model_bytes, so, providers=providers)
        sess.run(None, _probe_feeds(sess))
        profile = Path(sess.end_profiling())
        events = json.loads(profile.read_text())
    nodes = Counter(str(e.get("args", {}).get("provider")) for e in events
                    if e.get("cat") == "Node" and str(e.get("name", "")).endswith("_kernel_time"))  # fmt: skip
    if not nodes:
        raise ProviderError(f"{path}: the probe inference ran no graph node on {providers}")
    return sess, dict(nodes)


class OnnxModel:
    """An opened, checked model file on its established execution provider. Use `open_model` to make one.

    Attributes:
        path: the file; metadata: its decoded metadata; provider: the provider that ran most nodes of the probe;
        provider_nodes: nodes run per provider in the probe; config: the session settings.
    """

    def __init__(self, path: Path, metadata: ModelMetadata, sessions: list[ort.InferenceSession], provider: str,
                 provider_nodes: dict[str, int], config: SessionConfig) -> None:  # fmt: skip
        self.path = path
        self.metadata = metadata
        self.provider = provider
        self.provider_nodes = provider_nodes
        self.config = config
        self._sessions = sessions
        self._pool = ThreadPoolExecutor(len(sessions)) if len(sessions) > 1 else None
        self._inputs = {i.name: i.shape for i in sessions[0].get_inputs()}
        self._no_cost: tuple[CostWeights, np.ndarray] | None = None

    def __enter__(self) -> OnnxModel:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        """Release the thread pool and sessions."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        self._sessions = []

    def run(self, feeds: dict[str, np.ndarray], outputs: list[str] | None = None) -> list[np.ndarray]:
        """One inference on the first session: graph input name -> float32 array; returns the named outputs."""
        if not self._sessions:
            raise ModelInputError(f"{self.path}: the model is closed")
        return list(self._sessions[0].run(outputs, feeds))

    def evaluate(self, features: np.ndarray) -> np.ndarray:
        """Dynamics model: (B, n_in) physical features (metadata feature_names) -> (B, n_out) physical outputs."""
        self._need("dynamics")
        f = np.ascontiguousarray(features, dtype=np.float32)
        n_in = len(self.metadata.feature_names)
        if f.ndim != 2 or f.shape[1] != n_in:
            raise ModelInputError(f"features have shape {f.shape}, expected (B, {n_in})")
        return self.run({"features": f})[0]

    @property
    def offset_free(self) -> bool:
        """The rollout graph takes a disturbance and an action reference (format version 3)."""
        return "disturbance" in self._inputs and "a_ref" in self._inputs

    @property
    def spread_input(self) -> bool:
        """The rollout graph takes spread_weight: an ensemble's (format version 4)."""
        return "spread_weight" in self._inputs

    def score(self, x0: np.ndarray, actions: np.ndarray, reference: np.ndarray, a_prev: np.ndarray,
              weights: CostWeights, with_states: bool = False, disturbance: np.ndarray | None = None,
              a_ref: np.ndarray | None = None, spread_weight: float = 0.0) -> Any:  # fmt: skip
        """Rollout model: eq (24) costs of K action sequences, in one call per session (`shards`).

        Args:
            x0: (n,) current state; actions: (K, H, 3) sampled sequences (N, rad, rad); reference: (H, n) desired
            states S_1..S_H; a_prev: (3,) the action applied last; weights: Q_s, Q_A, Q_V diagonals;
            disturbance: (n_nu,) added to ν̇ over the horizon, a_ref: (3,) the action cost's centre (None: zero;
            a graph of format version 2 has neither and refuses a value that is not zero); spread_weight: the
            weight of the members' spread in the cost (an ensemble's graph; another refuses a value that is not zero).
        Returns:
            (K,) float32 costs, or a tuple ((K,) costs, (K, H, n) predicted states) when with_states.
        """
        self._need("rollout")
        if not self._sessions:
            raise ModelInputError(f"{self.path}: the model is closed")
        n, h = len(self.metadata.state_names), self.metadata.horizon
        n_nu = n // 2
        q_s, q_a, q_v = weights.arrays()
        feeds = {"x0": x0, "actions": actions, "reference": reference, "a_prev": a_prev, "q_s": q_s, "q_a": q_a,
                 "q_v": q_v}  # fmt: skip
        extra = {"disturbance": (disturbance, n_nu), "a_ref": (a_ref, 3)}
        for name, (value, size) in extra.items():
            if self.offset_free:
                feeds[name] = np.zeros(size) if value is None else value
            elif value is not None and np.any(np.asarray(value) != 0):
                raise ModelInputError(f"{self.path}: a graph of format version 2 has no {name} input: re-export "
                                      "the model with auv-export for offset-free control")  # fmt: skip
        if self.spread_input:
            feeds["spread_weight"] = np.array([spread_weight])
        elif spread_weight != 0:
            raise ModelInputError(f"{self.path}: not an ensemble's rollout graph (no spread_weight input): the spread "
                                  "cost needs an ensemble (auv-train --ensemble N) exported with auv-export")
        if not (math.isfinite(spread_weight) and spread_weight >= 0):
            raise ModelInputError(f"spread_weight={spread_weight!r}: expected a finite number >= 0")
        feeds = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in feeds.items()}
        want = {"x0": (n,), "reference": (h, n), "a_prev": (3,), "q_s": (n,), "q_a": (3,), "q_v": (3,)}
        if self.offset_free:
            want.update({"disturbance": (n_nu,), "a_ref": (3,)})
        for k, shape in want.items():
            if feeds[k].shape != shape:
                raise ModelInputError(f"{k} has shape {feeds[k].shape}, expected {shape}")
            if k in extra and not np.isfinite(feeds[k]).all():
                raise ModelInputError(f"{k} holds a non-finite value")
        u = feeds["actions"]
        if u.ndim != 3 or u.shape[1:] != (h, 3) or u.shape[0] < 1:
            raise ModelInputError(f"actions have shape {u.shape}, expected (K, {h}, 3)")
        names = ["costs", "states"] if with_states else ["costs"]
        if "states" in names and not any(o["name"] == "states" for o in self.metadata.fields["outputs"]):
            raise ModelInputError(f"{self.path}: exported without the states output")
        if self._pool is None or u.shape[0] < len(self._sessions):
            out = self._sessions[0].run(names, feeds)
        else:
            chunks = np.array_split(u, len(self._sessions))
            futures = [self._pool.submit(s.run, names, {**feeds, "actions": np.ascontiguousarray(c)})
                       for s, c in zip(self._sessions, chunks, strict=True)]  # fmt: skip
            parts = [f.result() for f in futures]
            out = [np.concatenate([p[j] for p in parts]) for j in range(len(names))]
        return (out[0], out[1]) if with_states else out[0]

    def predict(self, x0: np.ndarray, action: np.ndarray, a_prev: np.ndarray,
                disturbance: np.ndarray | None = None) -> np.ndarray:
        """Rollout model: the (n,) state one step after x0 with `action` (3,) held, a_prev before it (the
        disturbance observer's one-step prediction; the first state of a K = 1 rollout)."""
        n, h = len(self.metadata.state_names), self.metadata.horizon
        assert h is not None
        actions = np.repeat(np.asarray(action, dtype=np.float32)[None, None], h, 1)
        if self._no_cost is None:  # made once: the prediction needs the states, not the cost
            self._no_cost = (CostWeights(q_s=(0.0,) * n, q_a=(0.0,) * 3, q_v=(0.0,) * 3), np.zeros((h, n)))
        weights, reference = self._no_cost
        _, states = self.score(x0, actions, reference, a_prev, weights, with_states=True,
                               disturbance=disturbance)  # fmt: skip
        return np.asarray(states[0, 0], dtype=float)

    def _need(self, kind: str) -> None:
        if self.metadata.kind != kind:
            raise ModelInputError(f"{self.path}: a {self.metadata.kind} model, this call needs a {kind} model")


def read_metadata(path: str | Path) -> tuple[bytes, dict[str, str]]:
    """The file's bytes and raw metadata_props; ModelFileError when it cannot be read as ONNX."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError as exc:
        raise ModelFileError(f"{path}: no such model file") from exc
    except OSError as exc:
        raise ModelFileError(f"{path}: cannot read: {_first_line(exc)}") from exc
    if not data:
        raise ModelFileError(f"{path}: empty file")
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    so.log_severity_level = 4
    try:
        sess = ort.InferenceSession(data, so, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own pybind classes (InvalidProtobuf, Fail, …)
        raise ModelFileError(f"{path}: not a readable ONNX model (truncated or corrupt): {_first_line(exc)}") from exc
    return data, dict(sess.get_modelmeta().custom_metadata_map)


def open_model(path: str | Path, expect: Expectation, config: SessionConfig | None = None) -> OnnxModel:
    """Open, check and place a model file (see the module docstring); one-line errors of this module's classes."""
    path = Path(path)
    config = config or SessionConfig()
    data, props = read_metadata(path)
    metadata = ModelMetadata.decode(props, str(path))
    metadata.check(expect, str(path))
    available = set(ort.get_available_providers())
    candidates = [p for p in config.providers if p in available]
    for p in config.providers:
        if p not in available:
            log.warning("%s: provider %s is not in this onnxruntime build; skipped", path, p)
    while candidates:
        try:
            sess, nodes = _establish(path, data, config, candidates)
            break
        except ProviderError:
            raise
        except Exception as exc:  # a provider that fails to initialise (missing TensorRT/CUDA libraries, …)
            log.warning("%s: session on %s failed (%s); dropping %s", path, candidates, _first_line(exc), candidates[0])
            candidates = candidates[1:]
    else:
        raise ProviderError(f"{path}: none of the providers {list(config.providers)} can run it "
                            f"(this build has {sorted(available)})")  # fmt: skip
    provider = max(nodes, key=lambda p: nodes[p])
    sessions = [sess]
    n_shards = config.shards if metadata.kind == "rollout" else 1
    for _ in range(n_shards - 1):
        sessions.append(ort.InferenceSession(data, config.session_options(), providers=candidates))
    log.info("%s: %s %s model (%s layout) on %s (nodes per provider %s)", path, metadata.variant, metadata.kind,
             metadata.layout, provider, nodes)  # fmt: skip
    return OnnxModel(path, metadata, sessions, provider, nodes, config)
