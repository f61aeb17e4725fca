"""The daemon's configuration file: every setting of `auv-runtime` in one validated TOML file.

    cfg = load_config("/etc/auv-runtime/runtime.toml")          # ConfigFileError names the first bad key
    cfg = cfg.merged({"controller.samples": 500, "link.port": None})   # command-line options over the file
    print(to_toml(cfg))                                          # --print-config: re-loadable, equal config

The file (deploy/runtime.example.toml shows every key with its default):

    vehicle = "micro_auv"        # a built-in vehicle's name or a vehicle file (runtime.core.vehicle.load_vehicle)
    [link]        port, baud, signing_key             the actuator board's serial link (firmware_bridge.link)
    [model]       path, providers, ort_threads, shards, variant, dt_s        the rollout model (runtime.onnx_model)
    [controller]  kind ("mppi" or "pid"), samples, temperature, seed, noise_thrust, noise_elevator_deg,
                  noise_rudder_deg, noise_smoothing, noise_scales, antithetic, q_s, q_a, q_v,
                  disturbance ("off" or "observer"), disturbance_time_constant_s, disturbance_bound,
                  action_reference ("zero" or "trim"), trim_time_constant_s, spread_weight
                                              MPPI (runtime.mppi, runtime.core.cost), offset-free (runtime.disturbance)
    [mission]     name (zigzag, helix, steps, sysid or a .csv/.toml file), duration_s, thrust, seed, max_depth_m
    [logs]        step_csv, tlog, max_bytes, keep                 the step CSV, the .tlog, their rotation
    [gcs]         url, signing_key, system_id, target_timeout_s, on_gcs_lost      the ground station (runtime.gcs)
    [status]      every_s, max_overrun_fraction, lost_attitude_deg, lost_heading_deg, lost_depth_m, lost_after_s
                                                                  stderr status lines, the run's verdict

Every key is optional; the defaults are the daemon's command-line defaults. A key that is not set (no port, no log)
is absent from the file and None here. An unknown section or key, a value of the wrong type or out of range is
refused with ConfigFileError, one line naming the dotted key and the value, e.g.
`runtime.toml: controller.samples=0: expected an integer in [2, 100000]`.

Paths (link.signing_key, model.path, a vehicle or mission file, logs.*, gcs.signing_key) written relative in a file
are relative to the file's folder (a service's working directory is /), and `load_config` makes them absolute;
in `merged` they are taken as given (the command line's working directory). Units as the key names say; thrust
(mission.thrust, controller.noise_thrust) in the vehicle's thrust unit (N or rpm): `check_vehicle` checks the
thrust against the vehicle's range. Python 3.10 reads TOML with tomli, 3.11+ with tomllib.
"""

from __future__ import annotations

import argparse
import enum
import functools
import json
import math
import os
import re
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, ClassVar

from runtime.core.actuators import ActuatorLimits
from runtime.core.cost import CostWeights, CostWeightsError
from runtime.core.state import N_ATT_STATE, N_STATE
from runtime.core.vehicle import tuned_fin_max_rad
from runtime.mppi import MppiConfig, default_noise_std

if sys.version_info >= (3, 11):
    import tomllib
else:  # JetPack 6 ships Python 3.10
    import tomli as tomllib

BUILTIN_MISSIONS = ("zigzag", "helix", "steps", "sysid", "gcs")
MISSION_FILE_SUFFIXES = (".csv", ".toml")
VARIANTS = ("6dof", "attitude")
DISTURBANCE_MODES = ("observer", "off")
ACTION_REFERENCES = ("trim", "zero")
UINT32_MAX = 2**32 - 1
_MPPI = MppiConfig()  # MPPI's own defaults are the [controller] defaults
_GCS_URL = re.compile(r"^(udpin|udpout):([A-Za-z0-9._-]+):(\d{1,5})$")

# Q_s of eq (24) per model variant when [controller] q_s is not set (the daemon's default_weights calls
# ControllerSettings.weights): attitude [φ, θ, ψ (1/rad²), p, q, r (s²/rad²)]; 6dof [x, y, z (1/m²), φ, θ, ψ, u, v,
# w, p, q, r].
DEFAULT_Q_S = {
    "attitude": (2.0, 20.0, 20.0, 0.0, 5.0, 5.0),
    "6dof": (0.0, 0.0, 2.0, 2.0, 5.0, 20.0, 0.0, 0.0, 0.0, 0.0, 5.0, 5.0),
}



class ConfigFileError(ValueError):
    """A configuration that cannot be read or holds an unknown, mistyped or out-of-range setting.

    Attributes: key (the dotted key, "" when the whole file is at fault), value (the bad value, None if none).
    """

    def __init__(self, message: str, key: str = "", value: object = None) -> None:
        super().__init__(" ".join(message.split()))
        self.key, self.value = key, value


class ControllerKind(enum.Enum):
    """What computes the actuator command."""

    MPPI = "mppi"  # MPPI on the exported rollout model (§2.3)
    PID = "pid"  # PID tracking (data collection: the sysid mission)


class GcsLostAction(enum.Enum):
    """What the daemon does when the ground station's targets go stale or it falls silent."""

    HOLD = "hold"  # keep flying the last targets (or the mission)
    END = "end"  # end the run: neutral command, statistics, exit


def show(value: object) -> str:
    """A value as TOML writes it (strings quoted, booleans lower case), for messages and to_toml."""
    if isinstance(value, enum.Enum):
        value = value.value
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(show(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{k} = {show(v)}" for k, v in value.items()) + "}"
    return repr(value)


class _Bad(Exception):
    """Raised by a check: what was expected."""


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _comma_list(text: str) -> list[str]:
    return [p.strip() for p in text.split(",") if p.strip()]


def _numbers(text: str) -> list[float]:
    try:
        return [float(p) for p in _comma_list(text)]
    except ValueError:
        raise _Bad("expected comma-separated numbers") from None


@dataclass(frozen=True)
class _Int:
    lo: int
    hi: int

    def parse(self, text: str) -> Any:
        try:
            return int(text)
        except ValueError:
            return text  # refused by check, with its message

    def check(self, v: Any) -> int:
        if not (_is_int(v) and self.lo <= v <= self.hi):
            raise _Bad(f"expected an integer in [{self.lo}, {self.hi}]")
        return int(v)


@dataclass(frozen=True)
class _Float:
    lo: float
    hi: float
    lo_open: bool = False

    def parse(self, text: str) -> Any:
        try:
            return float(text)
        except ValueError:
            return text  # refused by check, with its message

    def check(self, v: Any) -> float:
        ok = _is_number(v) and math.isfinite(v) and (v > self.lo if self.lo_open else v >= self.lo) and v <= self.hi
        if not ok:
            raise _Bad(f"expected a finite number in {'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}]")
        return float(v)


@dataclass(frozen=True)
class _Bool:
    def check(self, v: Any) -> bool:
        if not isinstance(v, bool):
            raise _Bad("expected true or false")
        return v


@dataclass(frozen=True)
class _Scales:
    def parse(self, text: str) -> Any:
        return _numbers(text)

    def check(self, v: Any) -> tuple[float, ...]:
        if not (isinstance(v, list | tuple) and 1 <= len(v) <= 16
                and all(_is_number(x) and math.isfinite(x) and 0 < x <= 10 for x in v)):  # fmt: skip
            raise _Bad("expected a list of 1 to 16 numbers in (0, 10]")
        return tuple(float(x) for x in v)


@dataclass(frozen=True)
class _Floats:
    lengths: tuple[int, ...]

    def check(self, v: Any) -> tuple[float, ...]:
        n = " or ".join(str(n) for n in self.lengths)
        if not (isinstance(v, list | tuple) and len(v) in self.lengths
                and all(_is_number(x) and math.isfinite(x) and x >= 0 for x in v)):  # fmt: skip
            raise _Bad(f"expected a list of {n} finite numbers >= 0")
        return tuple(float(x) for x in v)


@dataclass(frozen=True)
class _Text:
    pattern: str = r".+"
    expected: str = "a non-empty string"

    def check(self, v: Any) -> str:
        if not (isinstance(v, str) and re.fullmatch(self.pattern, v, re.DOTALL)):
            raise _Bad(f"expected {self.expected}")
        return v


@dataclass(frozen=True)
class _Texts:
    def parse(self, text: str) -> Any:
        return _comma_list(text)

    def check(self, v: Any) -> tuple[str, ...]:
        if not (isinstance(v, list | tuple) and v and all(isinstance(x, str) and x.strip() for x in v)):
            raise _Bad("expected a non-empty list of non-empty strings")
        return tuple(x.strip() for x in v)


@dataclass(frozen=True)
class _Choice:
    enum_type: type[enum.Enum]

    def check(self, v: Any) -> enum.Enum:
        if isinstance(v, self.enum_type):
            return v
        for member in self.enum_type:
            if v == member.value:
                return member
        raise _Bad("expected one of " + ", ".join(show(m.value) for m in self.enum_type))


@dataclass(frozen=True)
class _OneOf:
    values: tuple[str, ...]

    def check(self, v: Any) -> str:
        if v not in self.values:
            raise _Bad("expected one of " + ", ".join(show(x) for x in self.values))
        return str(v)


@dataclass(frozen=True)
class _GcsUrl:
    def check(self, v: Any) -> str:
        m = _GCS_URL.match(v) if isinstance(v, str) else None
        if m is None or not 1 <= int(m.group(3)) <= 65535:
            raise _Bad('expected "udpin:ADDRESS:PORT" or "udpout:HOST:PORT" (port 1-65535)')
        return str(v)


@dataclass(frozen=True)
class _Mission:
    def check(self, v: Any) -> str:
        if not (isinstance(v, str) and (v in BUILTIN_MISSIONS or v.lower().endswith(MISSION_FILE_SUFFIXES))):
            raise _Bad(f"expected {', '.join(BUILTIN_MISSIONS)} or a mission file (.csv or .toml)")
        return v


_PATH = _Text(expected="a file path")


def _setting(default: Any, check: Any, doc: str, *, path: bool = False, optional: bool = False,
             option: str | None = None, words: Mapping[str, Any] | None = None) -> Any:  # fmt: skip
    """A dataclass field with its check, its one-line doc (to_toml's comment and the option's help), whether it is a
    file path, and its command-line option (None: the file only); `words` spells its values on the command line
    (e.g. --sampling antithetic for antithetic = true)."""
    return field(default=default, metadata={"check": check, "doc": doc, "path": path, "optional": optional,
                                            "option": option, "words": dict(words or {})})  # fmt: skip


class _Section:
    """Validates and normalises its fields after construction; ConfigFileError names `SECTION.key`."""

    SECTION: ClassVar[str] = ""

    def __post_init__(self) -> None:
        for f in fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            if "check" not in f.metadata or (value is None and f.metadata["optional"]):
                continue
            key = f"{self.SECTION}.{f.name}" if self.SECTION else f.name
            if value is None:
                raise ConfigFileError(f"{key}: may not be empty", key, value)
            try:
                object.__setattr__(self, f.name, f.metadata["check"].check(value))
            except _Bad as exc:
                raise ConfigFileError(f"{key}={show(value)}: {exc}", key, value) from None


@dataclass(frozen=True)
class LinkSettings(_Section):
    """[link]: the actuator board's serial link."""

    SECTION: ClassVar[str] = "link"
    port: str | None = _setting(
        None, _Text(expected="a serial device or pyserial URL"), "serial device or pyserial URL of the actuator board",
        optional=True, option="--port")
    baud: int = _setting(115200, _Int(1200, 4_000_000), "serial baud rate", option="--baud")
    signing_key: str | None = _setting(
        None, _PATH, "MAVLink 2 signing key file (64 hex digits), as the board's", path=True, optional=True,
        option="--signing-key")


@dataclass(frozen=True)
class ModelSettings(_Section):
    """[model]: the fused rollout-cost graph and how onnxruntime runs it."""

    SECTION: ClassVar[str] = "model"
    path: str | None = _setting(
        None, _PATH, "the fused rollout-cost graph (auv-export's <name>.rollout.onnx); not needed by the PID",
        path=True, optional=True, option="model")
    providers: tuple[str, ...] = _setting(
        ("CPUExecutionProvider",), _Texts(), "onnxruntime execution providers, in order of preference (e.g. "
        "TensorrtExecutionProvider,CUDAExecutionProvider,CPUExecutionProvider)", option="--providers")
    ort_threads: int = _setting(1, _Int(1, 64), "onnxruntime intra-op threads per session", option="--ort-threads")
    shards: int = _setting(1, _Int(1, 64), "sessions scoring samples/shards samples each", option="--shards")
    variant: str | None = _setting(
        None, _OneOf(VARIANTS), "check that the model is of this variant (unset: its metadata says; the PID without "
        "a model flies attitude)", optional=True, option="--variant")
    dt_s: float | None = _setting(
        None, _Float(0.0, 60.0, lo_open=True), "check that the model's step is this many seconds (unset: its "
        "metadata says; the PID without a model: 1 s)", optional=True, option="--dt")


@dataclass(frozen=True)
class ControllerSettings(_Section):
    """[controller]: MPPI's settings and the cost weights of eq (24) (or the PID for data collection)."""

    SECTION: ClassVar[str] = "controller"
    kind: ControllerKind = _setting(
        ControllerKind.MPPI, _Choice(ControllerKind), "mppi on the model, or pid (data collection, no model needed)",
        option="--controller")
    samples: int = _setting(_MPPI.samples, _Int(2, 100_000), "MPPI samples K", option="--samples")
    temperature: float = _setting(_MPPI.temperature, _Float(0.0, 1e6, lo_open=True), "MPPI lambda, cost units",
                                  option="--temperature")  # fmt: skip
    seed: int = _setting(_MPPI.seed, _Int(0, UINT32_MAX), "seed of MPPI's sampling noise", option="--seed")
    noise_thrust: float = _setting(0.0, _Float(0.0, 1e6), "sampling noise std of thrust, the vehicle's thrust unit")
    noise_elevator_deg: float | None = _setting(
        None, _Float(0.0, 90.0), "sampling noise std of the elevator, deg (unset: 15 % of its range)", optional=True)
    noise_rudder_deg: float | None = _setting(
        None, _Float(0.0, 90.0), "sampling noise std of the rudder, deg (unset: 15 % of its range)", optional=True)
    noise_smoothing: float = _setting(
        _MPPI.noise_smoothing, _Float(0.0, 0.99), "time correlation of the sampling noise over the horizon, 0 (white) "
        "to 0.99",
        option="--noise-smoothing")
    noise_scales: tuple[float, ...] = _setting(
        _MPPI.noise_scales, _Scales(), "multipliers of the noise std given to the samples in turn (e.g. 1,0.25)",
        option="--noise-scales")
    antithetic: bool = _setting(
        _MPPI.antithetic, _Bool(), "sampling noise in pairs +e, -e, whose mean is zero (antithetic), or independent "
        "draws (plain)", option="--sampling", words={"antithetic": True, "plain": False})
    q_s: tuple[float, ...] | None = _setting(
        None, _Floats((N_ATT_STATE, N_STATE)), "state-error weights, 6 (attitude) or 12 (6dof); unset: the "
        "variant's", optional=True)
    q_a: tuple[float, ...] | None = _setting(
        None, _Floats((3,)), "action weights (thrust, elevator, rudder); unset: 0, 0.5, 0.5 per rad² scaled to the "
        "vehicle's fins", optional=True)
    q_v: tuple[float, ...] | None = _setting(
        None, _Floats((3,)), "action-change weights, per step; unset: 0, 2, 2 per rad² scaled to the vehicle's fins",
        optional=True)
    disturbance: str = _setting(
        "observer", _OneOf(DISTURBANCE_MODES), "offset-free MPPI: observer (estimate the model's error as a "
        "disturbance on nu_dot from each step's prediction error and carry it over the horizon) or off",
        option="--disturbance")
    disturbance_time_constant_s: float = _setting(
        40.0, _Float(0.1, 3600.0), "the observer's shortest time constant, s (longer where the sensor noise asks for "
        "it)", option="--disturbance-tau")
    disturbance_bound: float = _setting(
        1.0, _Float(0.0, 10.0, lo_open=True), "largest disturbance, as a share of the training data's nu_dot spread "
        "per component")
    action_reference: str = _setting(
        "trim", _OneOf(ACTION_REFERENCES), "centre of the action cost: trim (the running mean of the applied "
        "commands) or zero (eq 24 as written)", option="--action-reference")
    trim_time_constant_s: float = _setting(20.0, _Float(0.1, 3600.0), "time constant of the trim estimate, s")
    spread_weight: float = _setting(
        0.0, _Float(0.0, 1e6), "weight in the cost of an ensemble's spread (the variance of its members' nu_dot, in "
        "units of the training data's nu_dot std, summed over components, mean over the horizon); 0: off; needs an "
        "ensemble's rollout graph", option="--spread-weight")

    def noise_std(self, actuators: ActuatorLimits) -> tuple[float, float, float]:
        """σ of MppiConfig: (thrust in its unit, elevator rad, rudder rad); an unset fin σ is MPPI's default for the
        vehicle's actuators (runtime.mppi.default_noise_std: 15 % of the fin's range)."""
        default = default_noise_std(actuators)
        e = math.radians(self.noise_elevator_deg) if self.noise_elevator_deg is not None else default[1]
        r = math.radians(self.noise_rudder_deg) if self.noise_rudder_deg is not None else default[2]
        return (self.noise_thrust, e, r)

    def mppi_config(self, actuators: ActuatorLimits) -> MppiConfig:
        """MPPI's settings of this section (noise σ as noise_std gives it)."""
        return MppiConfig(samples=self.samples, temperature=self.temperature, seed=self.seed,
                          noise_std=self.noise_std(actuators), noise_smoothing=self.noise_smoothing,
                          noise_scales=self.noise_scales, antithetic=self.antithetic)  # fmt: skip

    def weights(self, variant: str, actuators: ActuatorLimits) -> CostWeights:
        """The cost weights for a model variant: q_s as set (its length must fit the variant) or the variant's
        (DEFAULT_Q_S); q_a, q_v as set, or (0, 0.5, 0.5) and (0, 2, 2) per rad² of the fin range they were tuned
        for (`tuned_fin_max_rad`), scaled by (that range / the vehicle's fin range)², so that a full deflection
        costs the same on every vehicle."""
        if variant not in DEFAULT_Q_S:
            raise ConfigFileError(f"model variant {variant!r}: expected one of {', '.join(VARIANTS)}")
        q_s = self.q_s if self.q_s is not None else DEFAULT_Q_S[variant]
        if len(q_s) != len(DEFAULT_Q_S[variant]):
            raise ConfigFileError(f"controller.q_s={show(q_s)}: {len(q_s)} weights, the {variant} model's state has "
                                  f"{len(DEFAULT_Q_S[variant])}", "controller.q_s", q_s)  # fmt: skip
        k = (tuned_fin_max_rad() / actuators.fin_max_rad) ** 2
        q_a = self.q_a if self.q_a is not None else (0.0, 0.5 * float(k[0]), 0.5 * float(k[1]))
        q_v = self.q_v if self.q_v is not None else (0.0, 2.0 * float(k[0]), 2.0 * float(k[1]))
        try:
            return CostWeights(q_s=q_s, q_a=q_a, q_v=q_v)
        except CostWeightsError as exc:
            raise ConfigFileError(f"controller: {exc}") from None


DEFAULT_THRUST_SHARE = 14.0 / 30.0  # the thrust held by default: this share of the vehicle's largest thrust


def default_weights(variant: str, limits: ActuatorLimits) -> CostWeights:
    """The default cost weights of a variant on a vehicle (ControllerSettings.weights with q_s, q_a, q_v unset)."""
    return ControllerSettings().weights(variant, limits)


def default_thrust(limits: ActuatorLimits) -> float:
    """The thrust command held by default: DEFAULT_THRUST_SHARE of the largest thrust (in N; in rpm the square
    root of that share of the largest propeller speed, thrust growing with its square)."""
    share = DEFAULT_THRUST_SHARE if limits.thrust.unit == "N" else math.sqrt(DEFAULT_THRUST_SHARE)
    return share * limits.thrust_max


@dataclass(frozen=True)
class MissionSettings(_Section):
    """[mission]: what to fly, for how long, at which thrust (runtime.missions)."""

    SECTION: ClassVar[str] = "mission"
    name: str = _setting(
        "zigzag", _Mission(), "zigzag (heading ±20° every 30 s with pitch ±5° or depth steps), helix (a 3°/s turn), "
        "steps, sysid (data collection: sines and steps at stratified thrusts), gcs (the ground station's targets, "
        "after its START), or a mission file (.csv, .toml)", option="--mission")
    duration_s: float = _setting(120.0, _Float(0.0, 86400.0, lo_open=True), "board seconds of control",
                                 option="--duration")  # fmt: skip
    thrust: float | None = _setting(
        None, _Float(-1e6, 1e6), "thrust held by the built-in missions, in the vehicle's unit (unset: 14/30 of its "
        "largest thrust; rpm: the square root of that share)", optional=True, option="--thrust")
    seed: int = _setting(0, _Int(0, UINT32_MAX), "seed of the sysid mission's references: one per data-collection "
                         "flight", option="--mission-seed")  # fmt: skip
    max_depth_m: float = _setting(100.0, _Float(0.0, 11000.0, lo_open=True),
                                  "deepest depth a mission or the ground station may ask for, m")  # fmt: skip


@dataclass(frozen=True)
class LogSettings(_Section):
    """[logs]: the step CSV and the telemetry log (.tlog), size-capped and rotated."""

    SECTION: ClassVar[str] = "logs"
    step_csv: str | None = _setting(None, _PATH, "CSV of every control step, written and flushed as the mission runs",
                                    path=True, optional=True, option="--log")  # fmt: skip
    tlog: str | None = _setting(
        None, _PATH, "MAVLink telemetry log of everything sent to and received from the board (.tlog, flushed as it "
        "goes; mavlogdump.py and MAVProxy read it)", path=True, optional=True, option="--tlog")
    max_bytes: int = _setting(100_000_000, _Int(4096, 2**40), "size cap of one log file, bytes")
    keep: int = _setting(5, _Int(0, 1000), "rotated log files kept")


@dataclass(frozen=True)
class GcsSettings(_Section):
    """[gcs]: the ground-station link (runtime.gcs); no url: none."""

    SECTION: ClassVar[str] = "gcs"
    url: str | None = _setting(
        None, _GcsUrl(), "ground-station link: udpin:ADDRESS:PORT (listen, e.g. udpin:0.0.0.0:14550) or "
        "udpout:HOST:PORT (send); telemetry and status out, targets and START/STOP in", optional=True, option="--gcs")
    signing_key: str | None = _setting(None, _PATH, "MAVLink 2 signing key file of the ground-station link",
                                       path=True, optional=True)  # fmt: skip
    system_id: int = _setting(1, _Int(1, 255), "the vehicle's MAVLink system id on the ground-station link")
    target_timeout_s: float = _setting(3.0, _Float(0.0, 3600.0, lo_open=True),
                                       "targets older than this, or a ground station silent this long, are stale")
    on_gcs_lost: GcsLostAction = _setting(GcsLostAction.HOLD, _Choice(GcsLostAction),
                                          "hold (keep the last targets) or end (end the run)")  # fmt: skip


@dataclass(frozen=True)
class StatusSettings(_Section):
    """[status]: progress lines and the run's verdict."""

    SECTION: ClassVar[str] = "status"
    every_s: float = _setting(10.0, _Float(0.0, 86400.0), "board seconds between one-line status reports on stderr "
                              "(0: none)", option="--status-every")  # fmt: skip
    max_overrun_fraction: float = _setting(
        0.05, _Float(0.0, 1.0), "fraction of steps that may overrun the control period before the run is invalid",
        option="--max-overruns")
    lost_attitude_deg: float = _setting(60.0, _Float(1.0, 90.0), "control lost: roll or pitch beyond this, deg")
    lost_heading_deg: float = _setting(45.0, _Float(1.0, 180.0), "control lost: heading error beyond this for "
                                       "lost_after_s, deg")  # fmt: skip
    lost_depth_m: float = _setting(2.0, _Float(0.01, 1000.0), "control lost: depth error beyond this for "
                                   "lost_after_s (6dof), m")  # fmt: skip
    lost_after_s: float = _setting(30.0, _Float(0.0, 86400.0, lo_open=True),
                                   "how long a tracking error may stay beyond its bound, board s")


@dataclass(frozen=True)
class RuntimeConfig(_Section):
    """Every setting of the daemon (see the module docstring); built validated, equal when the settings are."""

    vehicle: str | None = _setting(None, _Text(expected="a built-in vehicle's name or a vehicle file"),
                                   "the vehicle this runtime is set for: a built-in name (micro_auv, remus100) or a "
                                   "vehicle file; a model of another is refused (unset: the model's)",
                                   optional=True, option="--vehicle")  # fmt: skip
    link: LinkSettings = field(default_factory=LinkSettings)
    model: ModelSettings = field(default_factory=ModelSettings)
    controller: ControllerSettings = field(default_factory=ControllerSettings)
    mission: MissionSettings = field(default_factory=MissionSettings)
    logs: LogSettings = field(default_factory=LogSettings)
    gcs: GcsSettings = field(default_factory=GcsSettings)
    status: StatusSettings = field(default_factory=StatusSettings)

    def __post_init__(self) -> None:
        super().__post_init__()
        for name, cls in _SECTIONS.items():
            if not isinstance(getattr(self, name), cls):
                raise ConfigFileError(f"{name}={show(getattr(self, name))}: expected a table [{name}]", name)

    def merged(self, overrides: Mapping[str, Any]) -> RuntimeConfig:
        """This configuration with dotted keys ("controller.samples", "vehicle") set; a None value is skipped (an
        option not given). ConfigFileError for an unknown key or a bad value, as load_config."""
        by_section: dict[str, dict[str, Any]] = {}
        top: dict[str, Any] = {}
        for key, value in overrides.items():
            if value is None:
                continue
            section, _, name = key.rpartition(".")
            if section:
                cls = _SECTIONS.get(section)
                if cls is None or name not in _keys(cls):
                    raise ConfigFileError(f"{key}={show(value)}: unknown setting", key, value)
                by_section.setdefault(section, {})[name] = value
            elif name in _keys(RuntimeConfig):
                top[name] = value
            else:
                raise ConfigFileError(f"{key}={show(value)}: unknown setting", key, value)
        parts = {s: replace(getattr(self, s), **values) for s, values in by_section.items()}
        return replace(self, **top, **parts)

    def check_vehicle(self, actuators: ActuatorLimits) -> None:
        """ConfigFileError when mission.thrust is outside the vehicle's thrust range."""
        t = actuators.thrust
        if self.mission.thrust is not None and abs(self.mission.thrust) > t.max:
            raise ConfigFileError(f"mission.thrust={show(self.mission.thrust)}: expected a number in "
                                  f"[{-t.max:g}, {t.max:g}] {t.unit} (vehicle {actuators.name})",
                                  "mission.thrust", self.mission.thrust)  # fmt: skip


_SECTIONS: dict[str, type[_Section]] = {
    cls.SECTION: cls
    for cls in (LinkSettings, ModelSettings, ControllerSettings, MissionSettings, LogSettings, GcsSettings,
                StatusSettings)  # fmt: skip
}


def _keys(cls: type[_Section]) -> list[str]:
    return [f.name for f in fields(cls) if "check" in f.metadata]  # type: ignore[arg-type]


def _resolve(value: Any, base: Path) -> Any:
    """A path written in a file, absolute (relative ones from the file's folder); other values unchanged."""
    if not (isinstance(value, str) and value):
        return value
    p = Path(value).expanduser()
    return str(p) if p.is_absolute() else os.path.normpath(base / p)


def _is_path_like(name: str) -> bool:
    return "/" in name or name.lower().endswith(".toml")


def config_from_dict(d: Mapping[str, Any], base_dir: str | Path | None = None) -> RuntimeConfig:
    """A RuntimeConfig from a parsed file; relative paths are made absolute against base_dir when it is given."""
    top: dict[str, Any] = {}
    parts: dict[str, Any] = {}
    base = Path(base_dir) if base_dir is not None else None
    for key, value in d.items():
        cls = _SECTIONS.get(key)
        if cls is not None:
            if not isinstance(value, Mapping):
                raise ConfigFileError(f"{key}={show(value)}: expected a table [{key}]", key, value)
            known = _keys(cls)
            values = dict(value)
            for name in values:
                if name not in known:
                    raise ConfigFileError(f"{key}.{name}={show(values[name])}: unknown key in [{key}] "
                                          f"(known: {', '.join(known)})", f"{key}.{name}", values[name])  # fmt: skip
            if base is not None:
                for f in fields(cls):  # type: ignore[arg-type]
                    if f.metadata.get("path") and f.name in values:
                        values[f.name] = _resolve(values[f.name], base)
                mission = values.get("name") if cls is MissionSettings else None
                if isinstance(mission, str) and mission.lower().endswith(MISSION_FILE_SUFFIXES):
                    values["name"] = _resolve(mission, base)
            parts[key] = cls(**values)
        elif key in _keys(RuntimeConfig):
            if key == "vehicle" and base is not None and isinstance(value, str) and _is_path_like(value):
                value = _resolve(value, base)
            top[key] = value
        elif isinstance(value, Mapping):
            raise ConfigFileError(f"[{key}]: unknown section (known: {', '.join(_SECTIONS)})", key, value)
        else:
            raise ConfigFileError(f"{key}={show(value)}: unknown key (known: vehicle and the sections "
                                  f"{', '.join(_SECTIONS)})", key, value)  # fmt: skip
    return RuntimeConfig(**top, **parts)


def load_config(path: str | Path) -> RuntimeConfig:
    """Read and validate a configuration file. ConfigFileError: "<file>: <dotted key>=<value>: <what was expected>"
    (or why the file cannot be read or parsed), one line."""
    p = Path(path)
    try:
        text = p.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise ConfigFileError(f"{p}: no such configuration file") from None
    except IsADirectoryError:
        raise ConfigFileError(f"{p}: is a folder; expected a configuration file") from None
    except OSError as exc:
        raise ConfigFileError(f"{p}: cannot read ({exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:
        raise ConfigFileError(f"{p}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigFileError(f"{p}: not valid TOML ({exc})") from None
    try:
        return config_from_dict(d, base_dir=p.resolve().parent)
    except ConfigFileError as exc:
        raise ConfigFileError(f"{p}: {exc}", exc.key, exc.value) from None


def to_toml(cfg: RuntimeConfig) -> str:
    """The configuration as a TOML file that load_config reads back equal (settings not set appear as comments)."""
    lines = ["# auv-runtime configuration (the effective settings)", ""]

    def emit(obj: _Section) -> None:
        for f in fields(obj):  # type: ignore[arg-type]
            if "check" not in f.metadata:
                continue
            value = getattr(obj, f.name)
            doc = f.metadata["doc"]
            lines.append(f"# {f.name}: not set ({doc})" if value is None else f"{f.name} = {show(value)}  # {doc}")

    emit(cfg)
    for section in _SECTIONS:
        lines += ["", f"[{section}]"]
        emit(getattr(cfg, section))
    return "\n".join(lines) + "\n"


# --- the command line, from the same table -------------------------------------------------------------------------


@dataclass(frozen=True)
class Setting:
    """One setting as the table declares it: its dotted key, default, check, doc and command-line option."""

    key: str
    default: Any
    check: Any
    doc: str
    option: str | None  # "--name", a positional's name, or None (the file only)
    words: Mapping[str, Any]  # the option's words for values (e.g. "plain" for antithetic = false), or none

    @property
    def dest(self) -> str:
        return self.key.replace(".", "__")

    @property
    def choices(self) -> list[str] | None:
        if self.words:
            return list(self.words)
        if isinstance(self.check, _OneOf):
            return list(self.check.values)
        if isinstance(self.check, _Choice):
            return [m.value for m in self.check.enum_type]
        return None

    def from_text(self, text: str) -> Any:
        """The option's text as the setting's value, checked as the file's value is (argparse `type=`)."""
        try:
            if self.words:
                return self.check.check(self.words[text])
            parse = getattr(self.check, "parse", None)
            return self.check.check(parse(text) if parse else text)
        except _Bad as exc:
            raise argparse.ArgumentTypeError(f"{text}: {exc}") from None

    def to_text(self, value: Any) -> str:
        """The option's text that gives `value` (the inverse of from_text)."""
        for word, v in self.words.items():
            if v == value:
                return word
        if isinstance(value, enum.Enum):
            return str(value.value)
        if isinstance(value, list | tuple):
            return ",".join(str(v) for v in value)
        return str(value)

    def help(self) -> str:
        """The option's help: the doc, the default as the option spells it, the file's key in brackets."""
        shown = f" (default: {self.to_text(self.default)})" if self.default is not None else ""
        return f"{self.doc}{shown} [{self.key}]"


@functools.cache
def settings() -> tuple[Setting, ...]:
    """Every setting of RuntimeConfig, in the file's order (the top-level keys, then each section's)."""
    def of(cls: type[_Section], prefix: str) -> list[Setting]:
        return [Setting(prefix + f.name, f.default, f.metadata["check"], f.metadata["doc"], f.metadata["option"],
                        f.metadata["words"])
                for f in fields(cls) if "check" in f.metadata]  # type: ignore[arg-type]  # fmt: skip
    out = of(RuntimeConfig, "")
    for name, cls in _SECTIONS.items():
        out += of(cls, f"{name}.")
    return tuple(out)


@functools.cache
def setting(key: str) -> Setting:
    """The table's setting of a dotted key (KeyError for another)."""
    return {s.key: s for s in settings()}[key]


def option_type(key: str) -> Any:
    """argparse `type=` of a setting's value (its check), for a tool's own option that stands for it."""
    return setting(key).from_text


def add_options(parser: argparse.ArgumentParser | argparse._ArgumentGroup, keys: Sequence[str] | None = None) -> None:
    """The command-line options of the settings (those with an option; `keys` picks some), each with its check as
    its type, its doc and default as its help, and no default of its own: an option not given leaves the file's
    value (overrides_of skips it)."""
    for key in keys if keys is not None else [s.key for s in settings() if s.option]:
        s = setting(key)
        if s.option is None:
            raise KeyError(f"{key}: a setting of the file only")
        kwargs: dict[str, Any] = {"help": s.help(), "default": None}
        if s.choices is not None:
            kwargs["choices"] = s.choices
        else:
            kwargs["type"] = s.from_text
        if s.option.startswith("-"):
            metavar = None if s.choices is not None else s.option.lstrip("-").replace("-", "_").upper()
            parser.add_argument(s.option, dest=s.dest, metavar=metavar, **kwargs)
        else:
            parser.add_argument(s.dest, nargs="?", metavar=s.option, **kwargs)


def overrides_of(args: argparse.Namespace, keys: Sequence[str] | None = None) -> dict[str, Any]:
    """The settings given as options (dotted key: value) in parsed arguments, for RuntimeConfig.merged."""
    out: dict[str, Any] = {}
    for s in settings():
        if (keys is None or s.key in keys) and s.option and getattr(args, s.dest, None) is not None:
            value = getattr(args, s.dest)
            out[s.key] = s.from_text(value) if s.choices is not None else value
    return out


def argv_of(overrides: Mapping[str, Any]) -> list[str]:
    """The command-line options that give these settings (dotted key: value; None skipped), e.g. to pass them on
    to an auv-runtime process."""
    argv: list[str] = []
    for key, value in overrides.items():
        s = setting(key)
        if value is None:
            continue
        if s.option is None or not s.option.startswith("-"):
            raise KeyError(f"{key}: no option to give it")
        argv += [s.option, s.to_text(value)]
    return argv
