"""Missions: setpoint schedules over mission time — the built-in zigzag and helix, schedule files, and sysid.

A mission is bound to the vehicle's attitude and depth at the first control tick and then answers, for numpy arrays
of mission time t (s from that tick), arrays of the same shape:

    heading(t) rad, heading_rate(t) rad/s, pitch(t) rad, depth(t) m (down), thrust(t) (the vehicle's thrust unit)

`Mission(name, psi0, depth0)` is the daemon's built-in zigzag and helix, unchanged, plus thrust(t) (held at
`thrust_hold`). A schedule (`MissionPlan`: a file, or `sysid_plan`) is bound with `plan.start(psi0, depth0)`;
`resolve_mission(name, actuators, …)` gives either kind as a plan (`.start(psi0, depth0)`), validated for the vehicle
before the link opens. Where a schedule leaves pitch or depth untracked, pitch(t) / depth(t) are NaN: the caller puts
the current state there (no error, no cost) — `np.where(np.isnan(ref), x, ref)`.

Schedule files (`load_mission(path)`): CSV or TOML, one setpoint per row, times strictly increasing from 0.

    # heading_ref = relative
    t_s,heading_deg,pitch_deg,depth_m,thrust,mode
    0,0,0,,14,step
    30,20,5,,14,ramp
    60,-20,,3.0,16,step

    t_s          mission time of the setpoint, s (the first row at 0, then strictly increasing)
    heading_deg  heading, deg: relative to the start heading (default), or absolute (true, 0-360) when the file says
                 `heading_ref = absolute` (CSV: a comment line `# heading_ref = absolute` before the header;
                 TOML: a top-level key `heading_ref = "absolute"`)
    pitch_deg    pitch, deg, nose up > 0, within ±45°; empty (TOML: omitted): pitch not tracked
    depth_m      depth below the surface, m, >= 0 and within max_depth_m; empty / omitted: depth not tracked
    thrust       thrust command in the vehicle's unit (N or rpm), within ±the vehicle's thrust_max
    mode         how the setpoint goes on to the next row's: "step" (held until the next row, the default) or
                 "ramp" (linear in time to the next row's values; a value empty at either end is held). The last
                 row is held to the end of the mission.

A relative heading ramps as written (0 to 360 is a full turn); an absolute one the short way round (350 to 10 turns
20° to starboard). The TOML form has a `[[setpoint]]` table per row with the same keys. Every bad value is a
MissionError of one line naming the file, the row (CSV: its line number; TOML: the setpoint's index) and the column:
`survey.csv: line 4, column pitch_deg: 50: expected a pitch within ±45 deg`.

`sysid_plan(actuators, seed=…)`: a data-collection schedule for PID tracking (`auv-runtime --controller pid --mission
sysid`), like the field training runs of §4.2 (tools/sim/references.py `field_reference`): segments of
`segment_s`, each at one constant thrust, the thrusts stratified over a fraction of the thrust range (35-60 % by
default, as the field runs' 10-18 N of 30 N) and shuffled; alternately composite sinusoids and steps in heading and
pitch. Amplitudes are the field runs' scaled by the vehicle's fin authority (its fin range over the paper's 40°),
pitch within ±15°, and the pitch programme scaled down so that, flown at `speed_m_s`, it changes depth by at most
`max_depth_change_m`. Seeded and deterministic.

References:
    [paper] §4.2 (field training runs: heading and pitch sinusoids); Table 4 (fins ±40°).
"""

from __future__ import annotations

import csv
import enum
import io
import math
import re
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from runtime.core.actuators import ActuatorLimits
from runtime.core.signals import composite_sine
from runtime.core.vehicle import tuned_fin_max_rad

if sys.version_info >= (3, 11):
    import tomllib
else:  # JetPack 6 ships Python 3.10
    import tomli as tomllib

DEG = math.pi / 180
PITCH_LIMIT_DEG = 45.0
BUILTIN = ("zigzag", "helix", "steps")
SYSID = "sysid"
COLUMNS = ("t_s", "heading_deg", "pitch_deg", "depth_m", "thrust", "mode")
REQUIRED_COLUMNS = ("t_s", "heading_deg", "thrust")
_HEADING_REF = re.compile(r"^#\s*heading_ref\s*[=:]\s*\"?([A-Za-z]+)\"?\s*$")


class MissionError(ValueError):
    """An unknown mission, or a schedule with a bad value; the message names the file, row and column."""


class HeadingRef(enum.Enum):
    """What a schedule's heading is measured from."""

    RELATIVE = "relative"  # offset from the heading at the first control tick
    ABSOLUTE = "absolute"  # true heading, 0-360 deg


class Mode(enum.Enum):
    """How a setpoint goes on to the next."""

    STEP = "step"  # held until the next setpoint's time
    RAMP = "ramp"  # linear in time to the next setpoint's values


class Setpoints(Protocol):
    """What the daemon asks a mission: arrays of mission time (s) -> arrays of the same shape."""

    def heading(self, t: np.ndarray) -> np.ndarray: ...
    def heading_rate(self, t: np.ndarray) -> np.ndarray: ...
    def pitch(self, t: np.ndarray) -> np.ndarray: ...
    def depth(self, t: np.ndarray) -> np.ndarray: ...
    def thrust(self, t: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class Mission:
    """The built-in missions over mission time t (s from the first control tick), from the start heading and depth.

    heading(t), pitch(t) in rad; depth(t) in m (6dof only). `zigzag`: heading steps of ±20° about the start heading
    every 30 s, pitch ±5° every 40 s (attitude variant; the 6dof variant holds the start depth + 2 m instead of
    pitch). `helix`: a 3°/s turn with a 0.03 m/s descent (6dof; the attitude variant turns at level pitch).
    `steps`: heading steps of ±25° about the start heading every 40 s, and depth steps between start + 1 m and
    start + 3 m every 40 s, 20 s after each heading step (the attitude variant: pitch steps of ±5° instead), so
    that each channel holds for 20 s before the other moves. thrust(t): `thrust_hold` throughout, in the
    vehicle's thrust unit.
    """

    name: str
    psi0: float
    depth0: float
    thrust_hold: float = 14.0

    def __post_init__(self) -> None:
        if self.name not in BUILTIN:
            raise MissionError(f"mission {self.name!r}: expected one of {', '.join(BUILTIN)}")

    def heading(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        if self.name == "zigzag":
            return self.psi0 + 20 * DEG * np.where((t // 30) % 2 == 0, 1.0, -1.0)
        if self.name == "steps":
            return self.psi0 + 25 * DEG * np.where((t // 40) % 2 == 0, 1.0, -1.0)
        return self.psi0 + 3 * DEG * t

    def heading_rate(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        return np.full_like(t, 3 * DEG) if self.name == "helix" else np.zeros_like(t)

    def pitch(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        if self.name == "zigzag":
            return 5 * DEG * np.where((t // 40) % 2 == 0, 1.0, -1.0)
        if self.name == "steps":
            return 5 * DEG * np.where(((t + 20) // 40) % 2 == 0, 1.0, -1.0)
        return np.zeros_like(t)

    def depth(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        if self.name == "zigzag":
            return np.full_like(t, self.depth0 + 2.0)
        if self.name == "steps":
            return self.depth0 + 1.0 + 2.0 * (((t + 20) // 40) % 2)
        return self.depth0 + 0.03 * t

    def thrust(self, t: np.ndarray) -> np.ndarray:
        return np.full_like(np.asarray(t, dtype=float), self.thrust_hold)


@dataclass(frozen=True)
class Setpoint:
    """One row of a schedule (units as the names say; None: not tracked). `where` names it in messages."""

    t_s: float
    heading_deg: float
    pitch_deg: float | None
    depth_m: float | None
    thrust: float
    mode: Mode = Mode.STEP
    where: str = field(default="", compare=False)


def _finite(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class MissionPlan:
    """A schedule of setpoints, not yet bound to a start (`start`); checked against a vehicle by `validate`.

    Built checked: at least one setpoint, times strictly increasing from 0, finite values, an absolute heading in
    [0, 360). `source` names it in messages (the file).
    """

    setpoints: tuple[Setpoint, ...]
    heading_ref: HeadingRef = HeadingRef.RELATIVE
    source: str = "mission"

    def __post_init__(self) -> None:
        if not self.setpoints:
            raise MissionError(f"{self.source}: no setpoints")
        previous = None
        for i, sp in enumerate(self.setpoints):
            where = f"{self.source}: {sp.where or f'row {i + 1}'}"
            for col in ("t_s", "heading_deg", "pitch_deg", "depth_m", "thrust"):
                v = getattr(sp, col)
                if not (_finite(v) or (v is None and col in ("pitch_deg", "depth_m"))):
                    raise MissionError(f"{where}, column {col}: {v!r}: expected a finite number")
            if previous is None and sp.t_s != 0:
                raise MissionError(f"{where}, column t_s: {sp.t_s!r}: the first setpoint must be at 0 s")
            if previous is not None and not sp.t_s > previous:
                raise MissionError(f"{where}, column t_s: {sp.t_s!r}: expected a time after the previous row's "
                                   f"{previous!r} s (strictly increasing)")  # fmt: skip
            if self.heading_ref is HeadingRef.ABSOLUTE and not 0 <= sp.heading_deg < 360:
                raise MissionError(f"{where}, column heading_deg: {sp.heading_deg!r}: expected an absolute heading "
                                   "in [0, 360) deg")  # fmt: skip
            if not isinstance(sp.mode, Mode):
                raise MissionError(f"{where}, column mode: {sp.mode!r}: expected step or ramp")
            previous = sp.t_s

    @property
    def duration_s(self) -> float:
        """Time of the last setpoint (held after it)."""
        return self.setpoints[-1].t_s

    def validate(self, actuators: ActuatorLimits, max_depth_m: float = math.inf) -> None:
        """MissionError unless every setpoint is within the vehicle's limits: |thrust| <= thrust_max (its unit),
        |pitch| <= 45°, 0 <= depth <= max_depth_m."""
        t = actuators.thrust
        for i, sp in enumerate(self.setpoints):
            where = f"{self.source}: {sp.where or f'row {i + 1}'}"
            if abs(sp.thrust) > t.max:
                raise MissionError(f"{where}, column thrust: {sp.thrust!r}: expected a thrust within ±{t.max:g} "
                                   f"{t.unit} (vehicle {actuators.name})")  # fmt: skip
            if sp.pitch_deg is not None and abs(sp.pitch_deg) > PITCH_LIMIT_DEG:
                raise MissionError(f"{where}, column pitch_deg: {sp.pitch_deg!r}: expected a pitch within "
                                   f"±{PITCH_LIMIT_DEG:g} deg")  # fmt: skip
            if sp.depth_m is not None and not 0 <= sp.depth_m <= max_depth_m:
                raise MissionError(f"{where}, column depth_m: {sp.depth_m!r}: expected a depth in "
                                   f"[0, {max_depth_m:g}] m")  # fmt: skip

    def start(self, psi0: float, depth0: float) -> ScheduledMission:
        """The schedule flown from start heading psi0 (rad; the reference of relative headings). depth0 is unused
        (depths are absolute) and kept for the common `start(psi0, depth0)` of plans."""
        return ScheduledMission(self, psi0)

    def to_csv(self) -> str:
        """The schedule as a CSV file that `load_mission` reads back equal."""
        out = io.StringIO()
        out.write(f"# heading_ref = {self.heading_ref.value}\n")
        writer = csv.writer(out, lineterminator="\n")
        writer.writerow(COLUMNS)
        for sp in self.setpoints:
            cells = (sp.t_s, sp.heading_deg, sp.pitch_deg, sp.depth_m, sp.thrust)
            writer.writerow(["" if v is None else repr(v) for v in cells] + [sp.mode.value])
        return out.getvalue()


class ScheduledMission:
    """A MissionPlan bound to its start heading: the Setpoints of mission time t (s; before 0: the first row)."""

    def __init__(self, plan: MissionPlan, psi0: float) -> None:
        self.plan = plan
        sps = plan.setpoints
        self._t = np.array([sp.t_s for sp in sps])
        self._ramp = np.array([sp.mode is Mode.RAMP for sp in sps[:-1]] + [False])
        heading = np.array([sp.heading_deg for sp in sps]) * DEG
        if plan.heading_ref is HeadingRef.ABSOLUTE:
            # the short way round between rows: unwrap each change to [-π, π)
            steps = (np.diff(heading) + math.pi) % (2 * math.pi) - math.pi
            heading = heading[0] + np.concatenate([[0.0], np.cumsum(steps)])
        else:
            heading = psi0 + heading
        self._heading = heading
        self._pitch = np.array([np.nan if sp.pitch_deg is None else sp.pitch_deg * DEG for sp in sps])
        self._depth = np.array([np.nan if sp.depth_m is None else sp.depth_m for sp in sps])
        self._thrust = np.array([sp.thrust for sp in sps], dtype=float)

    def _segment(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Row index i of each time, the next row's index, and the ramp fraction (0 where the row steps)."""
        n = len(self._t)
        i = np.clip(np.searchsorted(self._t, t, side="right") - 1, 0, n - 1)
        j = np.minimum(i + 1, n - 1)
        span = np.where(j > i, self._t[j] - self._t[i], 1.0)
        frac = np.where(self._ramp[i], np.clip((t - self._t[i]) / span, 0.0, 1.0), 0.0)
        return i, j, frac

    def _value(self, values: np.ndarray, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        i, j, frac = self._segment(t)
        a, b = values[i], values[j]
        return np.where(np.isfinite(b), a + frac * (b - a), a)  # an untracked end: held (NaN stays NaN)

    def heading(self, t: np.ndarray) -> np.ndarray:
        return self._value(self._heading, t)

    def heading_rate(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        i, j, _ = self._segment(t)
        span = np.where(j > i, self._t[j] - self._t[i], 1.0)
        inside = self._ramp[i] & (t >= self._t[i]) & (j > i)
        return np.where(inside, (self._heading[j] - self._heading[i]) / span, 0.0)

    def pitch(self, t: np.ndarray) -> np.ndarray:
        return self._value(self._pitch, t)

    def depth(self, t: np.ndarray) -> np.ndarray:
        return self._value(self._depth, t)

    def thrust(self, t: np.ndarray) -> np.ndarray:
        return self._value(self._thrust, t)


@dataclass(frozen=True)
class BuiltinPlan:
    """A built-in mission (zigzag, helix, steps) as a plan: `start(psi0, depth0)` gives its Mission."""

    name: str
    thrust_hold: float = 14.0

    def validate(self, actuators: ActuatorLimits, max_depth_m: float = math.inf) -> None:
        t = actuators.thrust
        if abs(self.thrust_hold) > t.max:
            raise MissionError(f"mission {self.name}: thrust {self.thrust_hold!r}: expected a thrust within "
                               f"±{t.max:g} {t.unit} (vehicle {actuators.name})")  # fmt: skip

    def start(self, psi0: float, depth0: float) -> Mission:
        return Mission(self.name, psi0, depth0, self.thrust_hold)


# --- schedule files ---------------------------------------------------------------------------------------------


def _number(text: str, where: str, col: str, optional: bool) -> float | None:
    text = text.strip()
    if not text:
        if optional:
            return None
        raise MissionError(f"{where}, column {col}: empty: expected a number")
    try:
        v = float(text)
    except ValueError:
        raise MissionError(f"{where}, column {col}: {text!r}: expected a number") from None
    if not math.isfinite(v):
        raise MissionError(f"{where}, column {col}: {text!r}: expected a finite number")
    return v


def _mode(v: object, where: str) -> Mode:
    for m in Mode:
        if v == m.value:
            return m
    raise MissionError(f"{where}, column mode: {v!r}: expected \"step\" or \"ramp\"")


def _heading_ref(v: object, where: str) -> HeadingRef:
    for h in HeadingRef:
        if v == h.value:
            return h
    raise MissionError(f"{where}: heading_ref={v!r}: expected \"relative\" or \"absolute\"")


def parse_csv(text: str, source: str = "mission.csv") -> MissionPlan:
    """A MissionPlan from CSV text (see the module docstring); rows are named by their line numbers."""
    heading_ref = HeadingRef.RELATIVE
    lines = text.splitlines()
    body_start = 0
    for no, line in enumerate(lines):
        stripped = line.strip()
        if stripped and not stripped.startswith("#"):
            body_start = no
            break
        m = _HEADING_REF.match(stripped)
        if m:
            heading_ref = _heading_ref(m.group(1).lower(), f"{source}: line {no + 1}")
    else:
        raise MissionError(f"{source}: no header line (expected {','.join(COLUMNS)})")
    reader = csv.reader(lines[body_start:])
    header = [h.strip() for h in next(reader)]
    for col in header:
        if col not in COLUMNS:
            raise MissionError(f"{source}: line {body_start + 1}, column {col!r}: unknown column (expected "
                               f"{','.join(COLUMNS)})")  # fmt: skip
    if len(set(header)) != len(header):
        raise MissionError(f"{source}: line {body_start + 1}: a column appears twice")
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise MissionError(f"{source}: line {body_start + 1}, column {missing[0]}: missing")
    setpoints = []
    for offset, row in enumerate(reader, start=body_start + 2):
        if not row or not "".join(row).strip() or row[0].lstrip().startswith("#"):
            continue
        where = f"line {offset}"
        if len(row) != len(header):
            raise MissionError(f"{source}: {where}: {len(row)} fields, the header has {len(header)}")
        cells = dict(zip(header, row, strict=True))
        values = {c: _number(cells.get(c, ""), f"{source}: {where}", c, c in ("pitch_deg", "depth_m"))
                  for c in ("t_s", "heading_deg", "pitch_deg", "depth_m", "thrust")}  # fmt: skip
        mode = _mode(cells.get("mode", "step").strip() or "step", f"{source}: {where}")
        setpoints.append(Setpoint(mode=mode, where=where, **values))  # type: ignore[arg-type]
    return MissionPlan(tuple(setpoints), heading_ref, source)


def plan_from_toml(d: Mapping[str, Any], source: str = "mission.toml") -> MissionPlan:
    """A MissionPlan from a parsed TOML schedule: `heading_ref` and `[[setpoint]]` tables."""
    unknown = sorted(set(d) - {"heading_ref", "setpoint"})
    if unknown:
        raise MissionError(f"{source}: {unknown[0]}: unknown key (expected heading_ref and [[setpoint]] tables)")
    heading_ref = _heading_ref(d.get("heading_ref", "relative"), source)
    rows = d.get("setpoint")
    if not isinstance(rows, list) or not rows:
        raise MissionError(f"{source}: no [[setpoint]] tables")
    setpoints = []
    for i, row in enumerate(rows, start=1):
        where = f"setpoint {i}"
        if not isinstance(row, Mapping):
            raise MissionError(f"{source}: {where}: expected a [[setpoint]] table")
        for key in row:
            if key not in COLUMNS:
                raise MissionError(f"{source}: {where}, column {key}: unknown key (expected {', '.join(COLUMNS)})")
        for key in REQUIRED_COLUMNS:
            if key not in row:
                raise MissionError(f"{source}: {where}, column {key}: missing")
        values: dict[str, float | None] = {}
        for key in ("t_s", "heading_deg", "pitch_deg", "depth_m", "thrust"):
            v = row.get(key)
            if v is not None and not _finite(v):
                raise MissionError(f"{source}: {where}, column {key}: {v!r}: expected a finite number")
            values[key] = None if v is None else float(v)
        mode = _mode(row.get("mode", "step"), f"{source}: {where}")
        setpoints.append(Setpoint(mode=mode, where=where, **values))  # type: ignore[arg-type]
    return MissionPlan(tuple(setpoints), heading_ref, source)


def load_mission(path: str | Path) -> MissionPlan:
    """Read a schedule file (.csv or .toml, see the module docstring). MissionError names file, row and column."""
    p = Path(path)
    try:
        text = p.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise MissionError(f"{p}: no such mission file") from None
    except OSError as exc:
        raise MissionError(f"{p}: cannot read ({exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:
        raise MissionError(f"{p}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    suffix = p.suffix.lower()
    if suffix == ".csv":
        return parse_csv(text, str(p))
    if suffix == ".toml":
        try:
            d = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise MissionError(f"{p}: not valid TOML ({' '.join(str(exc).split())})") from None
        return plan_from_toml(d, str(p))
    raise MissionError(f"{p}: expected a .csv or .toml mission file")


# --- the sysid mission ------------------------------------------------------------------------------------------


def _holds(rng: np.random.Generator, t: np.ndarray, hold_s: tuple[float, float]) -> list[np.ndarray]:
    """Masks of consecutive holds of random length covering t."""
    masks, start = [], t[0]
    while start <= t[-1]:
        length = rng.uniform(*hold_s)
        masks.append((t >= start) & (t < start + length))
        start += length
    return masks


def sysid_plan(actuators: ActuatorLimits, *, seed: int = 0, duration_s: float = 600.0, segment_s: float = 120.0,
               thrust_fraction: tuple[float, float] = (0.35, 0.60), dt_s: float = 1.0, speed_m_s: float = 1.5,
               max_depth_change_m: float = 5.0) -> MissionPlan:  # fmt: skip
    """The system-identification schedule (module docstring): relative headings, pitch tracked, depth not.

    Args:
        actuators: the vehicle's (thrust range and unit, fin range).
        seed: the same seed gives the same schedule.
        duration_s: length of the schedule, s (the last segment is cut to fit).
        segment_s: length of one constant-thrust segment, s.
        thrust_fraction: (lo, hi) fractions of the largest thrust the segments' thrusts are stratified over (in rpm:
            the square roots of these fractions of the largest propeller speed).
        dt_s: spacing of the setpoints, s (sine segments ramp between them, step segments hold).
        speed_m_s, max_depth_change_m: the pitch programme, flown at this speed, changes depth by at most this.
    """
    lo, hi = thrust_fraction
    if not (0 < lo < hi <= 1):
        raise MissionError(f"sysid: thrust_fraction={thrust_fraction!r}: expected 0 < lo < hi <= 1")
    for name, v in (("duration_s", duration_s), ("segment_s", segment_s), ("dt_s", dt_s), ("speed_m_s", speed_m_s),
                    ("max_depth_change_m", max_depth_change_m)):  # fmt: skip
        if not (_finite(v) and v > 0):
            raise MissionError(f"sysid: {name}={v!r}: expected a finite number > 0")
    rng = np.random.default_rng(seed)
    n_seg = max(1, math.ceil(duration_s / segment_s - 1e-9))
    # stratified: segment i draws from the i-th n-th of the range; flown in a shuffled order
    strata = [(lo + (hi - lo) * i / n_seg, lo + (hi - lo) * (i + 1) / n_seg) for i in range(n_seg)]
    # the fractions are of the largest thrust; a propeller commanded in rpm gives thrust with the square of its
    # speed, so its command is the square root of the fraction of the largest rpm (as auv-datagen draws thrusts)
    root = actuators.thrust.unit == "rpm"
    thrusts = [(math.sqrt(f) if root else f) * actuators.thrust_max for f in (rng.uniform(*s) for s in strata)]
    thrusts = [thrusts[i] for i in rng.permutation(n_seg)]
    authority = min(1.0, float(min(actuators.fin_max_rad)) / tuned_fin_max_rad())
    t_all = np.arange(0.0, duration_s + 1e-9, dt_s)
    heading = np.zeros_like(t_all)
    pitch = np.zeros_like(t_all)
    thrust = np.zeros_like(t_all)
    ramp = np.zeros(len(t_all), dtype=bool)
    base = 0.0
    for k in range(n_seg):
        mask = (t_all >= k * segment_s - 1e-9) & (t_all < (k + 1) * segment_s - 1e-9)
        if k == n_seg - 1:
            mask |= t_all >= k * segment_s - 1e-9
        t = t_all[mask] - k * segment_s
        if not len(t):
            continue
        if k % 2 == 0:  # composite sinusoids (the field training runs)
            psi = composite_sine(rng, t, (8 * DEG * authority, 25 * DEG * authority), 2, (1 / 60, 1 / 20))
            psi -= psi[0]
            theta = composite_sine(rng, t, (3 * DEG * authority, 8 * DEG * authority), 2, (1 / 60, 1 / 20))
            ramp[mask] = True
        else:  # steps: a heading ladder, pitch steps alternating about level
            psi, theta = np.zeros_like(t), np.zeros_like(t)
            value, sign = 0.0, rng.choice([-1.0, 1.0])
            for hold in _holds(rng, t, (15.0, 30.0)):
                psi[hold] = value
                value += rng.choice([-1.0, 1.0]) * rng.uniform(10 * DEG, 25 * DEG) * authority
            for hold in _holds(rng, t, (15.0, 30.0)):
                theta[hold] = sign * rng.uniform(3 * DEG, 8 * DEG) * authority
                sign = -sign
        heading[mask] = base + psi
        base = float(heading[mask][-1])
        pitch[mask] = np.clip(theta, -15 * DEG, 15 * DEG)
        thrust[mask] = thrusts[k]
    # depth change of the pitch programme flown at speed_m_s (ż = −U sin θ, NED): scaled down until within the cap
    for _ in range(50):  # sin is concave: each rescale leaves a little over, so repeat (twice or thrice in practice)
        dz = np.cumsum(-speed_m_s * np.sin(pitch[:-1]) * np.diff(t_all))
        excursion = float(np.max(np.abs(dz), initial=0.0))
        if excursion <= max_depth_change_m:
            break
        pitch *= 0.999 * max_depth_change_m / excursion
    setpoints = tuple(
        Setpoint(float(ti), float(psi_i / DEG), float(theta_i / DEG), None, float(f), Mode.RAMP if r else Mode.STEP,
                 where=f"row {i + 1}")  # fmt: skip
        for i, (ti, psi_i, theta_i, f, r) in enumerate(zip(t_all, heading, pitch, thrust, ramp, strict=True))
    )
    plan = MissionPlan(setpoints, HeadingRef.RELATIVE, f"sysid (seed {seed})")
    plan.validate(actuators)
    return plan


def resolve_mission(name: str, actuators: ActuatorLimits, *, thrust: float = 14.0, seed: int = 0,
                    duration_s: float = 120.0, max_depth_m: float = math.inf) -> MissionPlan | BuiltinPlan:  # fmt: skip
    """The plan of a mission name: zigzag or helix (held at `thrust`), sysid (seeded, over duration_s), or a
    schedule file (.csv, .toml); validated for the vehicle. `.start(psi0, depth0)` at the first tick gives the
    Setpoints. MissionError otherwise."""
    plan: MissionPlan | BuiltinPlan
    if name in BUILTIN:
        plan = BuiltinPlan(name, thrust)
    elif name == SYSID:
        plan = sysid_plan(actuators, seed=seed, duration_s=duration_s)
    elif name.lower().endswith((".csv", ".toml")):
        plan = load_mission(name)
    else:
        raise MissionError(f"mission {name!r}: expected {', '.join((*BUILTIN, SYSID))} or a .csv/.toml file")
    plan.validate(actuators, max_depth_m)
    return plan

