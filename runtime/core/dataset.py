"""The dataset file format, version 3: one `.npz` holding the arrays and a JSON header. No torch needed.

A file holds `n_trajectories` trajectories of `n_samples` samples each, sampled every `dt_s` seconds; every
array has shape (n_trajectories, n_samples, *tail). The header (array `__header__`, a JSON string) carries:

    format "auv-pinn-dataset", version 3, profile ("simulation", "dvl" or "field"), dt_s,
    fields {name: {tail, units, names, description}}, split {train: [...], test: [...], val: [...]} (val:
    validation trajectories for model selection, optional, may be empty), vehicle (the vehicle file's content,
    `runtime.core.vehicle.Vehicle.as_dict`), the provenance (`generator` with its seed for auv-datagen, `import` for
    auv-import), families [per trajectory], content_sha256 (SHA-256 over the arrays in name order: name, dtype,
    shape, bytes).

Arrays marked optional below may be absent: the diagnostics only a simulator knows (`tau`, `rates_true`,
`eta_true`, `nu_true`, `thrust`), and `action_prev` (the command held before each sample; without it the previous
sample's action is used, and the current one at sample 0). `reference` may hold NaN where a log has none. The
thrust component of `action` is in the vehicle's thrust unit (N or rpm).

The sample at index k holds the state at t_k, the true state derivative there, and the action held over
[t_k, t_k + dt_s) (zero-order hold); `fins` are the fin positions actually applied at t_k.
Frames and units as in `runtime.core.vehicle` and `runtime.core.state`. No depth (z, down) lies above the surface by
more than SURFACE_TOLERANCE_M.
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from runtime.core.state import (
    ACTION_NAMES,
    ACTION_UNITS,
    ETA_NAMES,
    ETA_UNITS,
    NU_DOT_UNITS,
    NU_NAMES,
    NU_UNITS,
    TAU_NAMES,
    TAU_UNITS,
)
from runtime.core.vehicle import Vehicle

FORMAT = "auv-pinn-dataset"
VERSION = 3  # 3: the vehicle file in the header, optional diagnostics, action_prev, thrust in N or rpm
HEADER_KEY = "__header__"


@dataclass(frozen=True)
class FieldSpec:
    """One array of a dataset: its trailing shape, units and component names."""

    tail: tuple[int, ...]
    units: tuple[str, ...]
    names: tuple[str, ...]
    description: str

    def as_dict(self) -> dict[str, Any]:
        return {"tail": list(self.tail), "units": list(self.units), "names": list(self.names),
                "description": self.description}  # fmt: skip


_COMMON = {
    "t": FieldSpec((), ("s",), ("t",), "sample time from the start of the trajectory"),
    "action": FieldSpec((3,), ACTION_UNITS, ACTION_NAMES, "actuator command held over the next dt_s"),
    "action_pwm": FieldSpec((3,), ("us",) * 3, ACTION_NAMES, "the held command as PWM pulse width"),
    "fins": FieldSpec((2,), ("rad", "rad"), ("elevator", "rudder"), "fin positions applied at t"),
    "action_prev": FieldSpec((3,), ACTION_UNITS, ACTION_NAMES, "command held before t (optional)"),
    "tau": FieldSpec((6,), TAU_UNITS, TAU_NAMES, "true external force and moment of eq (8)-(9) (diagnostics)"),
}
OPTIONAL = frozenset({"action_prev", "tau", "rates_true", "thrust", "eta_true", "nu_true"})
MAY_BE_NAN = frozenset({"reference"})
THRUST_UNITS = ("N", "rpm")

PROFILES: dict[str, dict[str, FieldSpec]] = {
    "simulation": {
        **_COMMON,
        "eta": FieldSpec((6,), ETA_UNITS, ETA_NAMES, "position (NED) and Euler angles"),
        "nu": FieldSpec((6,), NU_UNITS, NU_NAMES, "body velocities and rates"),
        "nu_dot": FieldSpec((6,), NU_DOT_UNITS, NU_NAMES, "true derivative of nu"),
        "thrust": FieldSpec((), ("N",), ("thrust",), "thrust produced by the propeller at t (diagnostics)"),
        "reference": FieldSpec((3,), ("rad", "m", "N"), ("psi_ref", "depth_ref", "thrust_ref"), "PID references"),
    },
    "dvl": {
        **_COMMON,
        "eta": FieldSpec((6,), ETA_UNITS, ETA_NAMES,
                         "measured: north and east dead-reckoned from the DVL, depth from the pressure gauge, INS "
                         "attitude"),  # fmt: skip
        "nu": FieldSpec((6,), NU_UNITS, NU_NAMES,
                        "measured: DVL body velocities and gyro rates, each through the anti-alias line fit over the "
                        "centred window"),  # fmt: skip
        "nu_dot": FieldSpec((6,), NU_DOT_UNITS, NU_NAMES, "the line fits' slopes: derivative of the measured nu"),
        "eta_true": FieldSpec((6,), ETA_UNITS, ETA_NAMES, "true position and attitude at t (diagnostics)"),
        "nu_true": FieldSpec((6,), NU_UNITS, NU_NAMES, "true body velocities and rates at t (diagnostics)"),
        "thrust": FieldSpec((), ("N",), ("thrust",), "thrust produced by the propeller at t (diagnostics)"),
        "reference": FieldSpec((3,), ("rad", "m", "N"), ("psi_ref", "depth_ref", "thrust_ref"), "PID references"),
    },
    "field": {
        **_COMMON,
        "att": FieldSpec((3,), ("rad",) * 3, ("phi", "theta", "psi"), "INS attitude, measured"),
        "rates": FieldSpec((3,), ("rad/s",) * 3, ("p", "q", "r"),
                           "gyro rates, measured (noise and bias), mean of the 20 Hz gyro over the centred window"),
        "rates_true": FieldSpec((3,), ("rad/s",) * 3, ("p", "q", "r"),
                                "true body rates at t (diagnostics: what the gyro measures, without its errors)"),
        "rates_dot": FieldSpec((3,), ("rad/s^2",) * 3, ("p", "q", "r"), "angular acceleration from measured rates"),
        "depth": FieldSpec((), ("m",), ("depth",), "depth from the pressure gauge, measured"),
        "reference": FieldSpec((3,), ("rad", "rad", "N"), ("psi_ref", "theta_ref", "thrust_ref"), "PID references"),
    },
}


SPLITS = ("train", "val", "test")  # val: validation trajectories for model selection (optional)

# A vehicle at the surface has its centre within a hull radius (0.07 m) of it, and the depth gauge's noise is a few
# cm; a depth above −0.5 m (a third of the hull's length out of the water) is a plant that flew, not a measurement.
SURFACE_TOLERANCE_M = 0.5
VELOCITY_PROFILES = ("simulation", "dvl")  # the profiles with u, v, w (a 6dof model trains on them)
# where each profile keeps depth z (m)
DEPTH_FIELD = {"simulation": ("eta", 2), "dvl": ("eta", 2), "field": ("depth", None)}


class DatasetError(ValueError):
    """A dataset file is missing, truncated, of another format or version, or holds malformed values."""


@dataclass(frozen=True)
class Dataset:
    """A loaded, validated dataset: the header and the arrays by field name."""

    header: dict[str, Any]
    arrays: dict[str, np.ndarray]

    @property
    def profile(self) -> str:
        return str(self.header["profile"])

    @property
    def dt_s(self) -> float:
        return float(self.header["dt_s"])

    @property
    def vehicle(self) -> Vehicle:
        """The vehicle the data was recorded or simulated with (the header's copy of its vehicle file)."""
        return Vehicle.from_dict(self.header["vehicle"])

    @property
    def content_sha256(self) -> str:
        return str(self.header["content_sha256"])

    @property
    def n_trajectories(self) -> int:
        return int(self.arrays["t"].shape[0])

    def split(self, name: str) -> dict[str, np.ndarray]:
        """The arrays of the `train`, `val` or `test` trajectories (`val` may be empty)."""
        if name not in SPLITS:
            raise DatasetError(f"split {name!r}: expected one of {', '.join(SPLITS)}")
        idx = np.asarray(self.header["split"].get(name, []), dtype=int)
        return {k: v[idx] for k, v in self.arrays.items()}

    def __getitem__(self, name: str) -> np.ndarray:
        return self.arrays[name]


def content_hash(arrays: dict[str, np.ndarray]) -> str:
    """SHA-256 over the arrays in name order (name, dtype, shape, C-order bytes)."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(name.encode())
        h.update(a.dtype.str.encode())
        h.update(repr(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _field_dict(name: str, spec: FieldSpec, meta: dict[str, Any]) -> dict[str, Any]:
    d = spec.as_dict()
    unit = meta.get("vehicle", {}).get("actuators", {}).get("thrust", {}).get("unit", "N")
    if name in ("action", "action_prev"):
        d["units"][0] = unit
    elif name == "reference" and d["units"][-1] == "N":
        d["units"][-1] = unit
    return d


def make_dataset(profile: str, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> Dataset:
    """Assemble and validate a dataset from arrays and generator metadata (dt_s, split, seed, …)."""
    header = {
        "format": FORMAT,
        "version": VERSION,
        "profile": profile,
        **meta,
        "fields": {k: _field_dict(k, v, meta) for k, v in PROFILES.get(profile, {}).items() if k in arrays},
        "content_sha256": content_hash(arrays),
    }
    ds = Dataset(header=header, arrays={k: np.asarray(v, dtype=np.float64) for k, v in arrays.items()})
    validate(ds, "<new dataset>")
    return ds


def save_dataset(ds: Dataset, path: str | Path) -> Path:
    """Write ds to path (.npz), creating folders; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    try:
        with open(tmp, "wb") as fh:
            entries: dict[str, Any] = {**ds.arrays, HEADER_KEY: np.array(json.dumps(ds.header))}
            np.savez_compressed(fh, **entries)
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def load_dataset(path: str | Path, profile: str | None = None) -> Dataset:
    """Read and validate a dataset file; raise DatasetError naming what is wrong.

    Args:
        path: the .npz file.
        profile: when given, the profile the caller needs ("simulation", "dvl" or "field").
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as npz:
            files = {k: npz[k] for k in npz.files}
    except FileNotFoundError as exc:
        raise DatasetError(f"{path}: no such file") from exc
    except IsADirectoryError as exc:
        raise DatasetError(f"{path}: is a folder, expected a dataset file (.npz)") from exc
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as exc:
        # numpy reads a file that is not a zip archive as a pickle, and refuses it with a text about pickles
        raise DatasetError(f"{path}: not a dataset file (expected the .npz archive auv-datagen or auv-import "
                           f"writes; this one is truncated or of another kind)") from exc
    if HEADER_KEY not in files:
        raise DatasetError(f"{path}: no {HEADER_KEY} entry: not an {FORMAT} file")
    try:
        header = json.loads(str(files.pop(HEADER_KEY)))
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}: header is not valid JSON: {exc}") from exc
    ds = Dataset(header=header, arrays=files)
    validate(ds, str(path))
    if profile is not None and ds.profile != profile:
        raise DatasetError(f"{path}: profile {ds.profile!r}, expected {profile!r}")
    return ds


def validate(ds: Dataset, where: str) -> None:
    """Check format, version, schema, shapes, units, finite values, split, content hash and depths under water."""
    h = ds.header
    if not isinstance(h, dict) or h.get("format") != FORMAT:
        raise DatasetError(f"{where}: format {h.get('format') if isinstance(h, dict) else h!r}, expected {FORMAT!r}")
    if h.get("version") != VERSION:
        raise DatasetError(f"{where}: version {h.get('version')!r} is not supported (this reader reads {VERSION})")
    profile = h.get("profile")
    if profile not in PROFILES:
        raise DatasetError(f"{where}: profile {profile!r}, expected one of {sorted(PROFILES)}")
    schema = PROFILES[profile]
    for key in ("dt_s", "split", "fields", "content_sha256"):
        if key not in h:
            raise DatasetError(f"{where}: header lacks {key!r}")
    dt = h["dt_s"]
    if not isinstance(dt, (int, float)) or not np.isfinite(dt) or dt <= 0:
        raise DatasetError(f"{where}: dt_s={dt!r}, expected a finite number > 0")
    vehicle = h.get("vehicle")
    try:
        thrust_unit = Vehicle.from_dict(vehicle).actuators.thrust.unit if isinstance(vehicle, dict) else None
    except ValueError as exc:
        raise DatasetError(f"{where}: header vehicle: {exc}") from None
    if thrust_unit is None:
        raise DatasetError(f"{where}: header lacks the vehicle (a vehicle file's content)")
    missing = sorted(set(schema) - set(ds.arrays) - OPTIONAL)
    if missing:
        raise DatasetError(f"{where}: missing arrays {missing} for profile {profile!r}")
    extra = sorted(set(ds.arrays) - set(schema))
    if extra:
        raise DatasetError(f"{where}: unknown arrays {extra} for profile {profile!r}")
    t = ds.arrays["t"]
    if t.ndim != 2 or t.shape[0] < 1 or t.shape[1] < 2:
        raise DatasetError(f"{where}: 't' has shape {t.shape}, expected (n_trajectories, n_samples >= 2)")
    n_traj, n_samples = t.shape
    for name, spec in schema.items():
        if name not in ds.arrays:
            continue
        a = ds.arrays[name]
        want = (n_traj, n_samples, *spec.tail)
        if a.shape != want:
            raise DatasetError(f"{where}: {name!r} has shape {a.shape}, expected {want}")
        if a.dtype.kind != "f":
            raise DatasetError(f"{where}: {name!r} has dtype {a.dtype}, expected floating point")
        bad_values = np.isinf(a) if name in MAY_BE_NAN else ~np.isfinite(a)
        if bad_values.any():
            bad = np.argwhere(bad_values)[0]
            raise DatasetError(f"{where}: {name!r} holds a non-finite value at index {tuple(int(i) for i in bad)}")
        stored = h["fields"].get(name, {})
        units = spec.units
        if name in ("action", "action_prev") or (name == "reference" and stored.get("units", [""])[-1] in THRUST_UNITS):
            units = (thrust_unit, *spec.units[1:]) if name != "reference" else (*spec.units[:-1], thrust_unit)
        if tuple(stored.get("units", ())) != units:
            raise DatasetError(f"{where}: {name!r} has units {stored.get('units')!r}, expected {list(units)}")
    steps = np.diff(t, axis=1)
    if not np.allclose(steps, dt, rtol=0, atol=1e-6 * max(1.0, dt)):
        raise DatasetError(f"{where}: 't' is not evenly spaced at dt_s={dt}")
    split = h["split"]
    try:
        if not isinstance(split, dict) or set(split) - set(SPLITS):
            raise ValueError(f"expected keys {', '.join(SPLITS)} (val optional)")
        lists = {name: split.get(name, []) if name == "val" else split[name] for name in SPLITS}
        for name, idx in lists.items():
            if not isinstance(idx, list) or not all(isinstance(i, int) and not isinstance(i, bool) for i in idx):
                raise ValueError(f"{name} must be a list of integer trajectory indices")
            if len(set(idx)) != len(idx):
                raise ValueError(f"{name} lists a trajectory twice")
        train, val, test = lists["train"], lists["val"], lists["test"]
    except (KeyError, TypeError, ValueError) as exc:
        raise DatasetError(f"{where}: split {split!r} is malformed: {exc}") from exc
    for i in train + val + test:
        if not 0 <= i < n_traj:
            raise DatasetError(f"{where}: split index {i} outside 0..{n_traj - 1}")
    parts = {"train": set(train), "val": set(val), "test": set(test)}
    for one, other in (("train", "test"), ("train", "val"), ("val", "test")):
        if both := parts[one] & parts[other]:
            raise DatasetError(f"{where}: trajectories {sorted(both)} are in both {one} and {other}")
    if not train:
        raise DatasetError(f"{where}: the train split is empty")
    digest = content_hash(ds.arrays)
    if digest != h["content_sha256"]:
        raise DatasetError(
            f"{where}: content hash {digest[:12]}… differs from the header's {str(h['content_sha256'])[:12]}…"
        )
    name, column = DEPTH_FIELD[profile]
    depth = ds.arrays[name] if column is None else ds.arrays[name][..., column]
    if (depth < -SURFACE_TOLERANCE_M).any():
        i, k = (int(j) for j in np.argwhere(depth < -SURFACE_TOLERANCE_M)[0])
        raise DatasetError(
            f"{where}: trajectory {i} sample {k} (t = {float(t[i, k]):g} s) is at depth {float(depth[i, k]):.2f} m, "
            f"above the surface by more than {SURFACE_TOLERANCE_M} m: the vehicle cannot fly"
        )
