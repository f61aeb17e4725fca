"""auv-board: the emulated BeagleBone actuator board, with the 6-DOF simulator as its plant, on a serial port.

    auv-board                          # opens a pty, prints its path on the first line of stdout
    auv-board --link /tmp/auv-board    # ... and keeps a symlink to it at that path (stable across restarts)
    auv-board --port /dev/ttyUSB0 --baud 115200
    auv-board --speed 20 --profile field --signing-key link.key --signing-state board.signing
    auv-board --log applied.csv        # every applied command, as CSV
    auv-board --lockstep               # board time waits for the runtime's command at each control tick

stdout: the port path on the first line; a JSON line of the board's statistics when it stops (SIGINT, SIGTERM or
--exit-after). Every option, the key file, the log and the --link and --signing-state paths are checked before
that first line: a bad one gives a one-line error naming the option, exit status 2, and nothing on stdout. SIGUSR1
re-plugs the pty: the board closes it and opens a new one behind the same --link path, as when a USB serial adapter
is pulled and put back. Logs go to stderr.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import math
import os
import pty
import select
import signal
import sys
import time
import tty
from collections.abc import Callable
from pathlib import Path
from typing import TextIO

import numpy as np

from firmware_bridge.board import SIGNING_RESTORE_MARGIN_S, Board, BoardConfig, BoardConfigError, PlantError
from firmware_bridge.budget import line_bytes_per_s
from firmware_bridge.endpoint import (
    MavEndpoint,
    SigningKeyError,
    SigningState,
    SigningStateError,
    load_signing_key,
    load_signing_state,
    save_signing_state,
)
from firmware_bridge.messages import (
    DVL_HOLD_S,
    ActuatorCommand,
    SensorProfile,
    TelemetryRecord,
    vehicle_uid,
    wrap_two_pi,
)
from firmware_bridge.port import DEFAULT_BAUD, Port, PortError, SerialPort
from firmware_bridge.sensors import DvlConfig, NoiseConfig
from firmware_bridge.tlog import TlogWriter
from runtime.core.cli import OneLineParser, OutputError, check_output_file, float_arg, int_arg, open_output, run_main
from runtime.core.vehicle import Vehicle, VehicleFileError, load_vehicle
from tools.eigen import analyse
from tools.sim.dynamics import S_ETA, S_NU
from tools.sim.params import HydroParams
from tools.sim.simulator import SimulationError, Simulator

logger = logging.getLogger("auv-board")


class SimulatorPlant:
    """The simulator as the board's plant: one vehicle, state mapped onto named telemetry quantities."""

    def __init__(self, simulator: Simulator, u_m_s: float = 0.0, thrust_n: float = 0.0, depth_m: float = 0.0) -> None:
        self.simulator = simulator
        self._s = simulator.initial_state(1, u_m_s=u_m_s, thrust_n=thrust_n)
        self._s[0, 2] = depth_m

    @property
    def dt_s(self) -> float:
        return self.simulator.dt_plant_s

    def advance(self, command: ActuatorCommand, duration_s: float) -> None:
        try:
            s, valid = self.simulator.advance(self._s, np.array([command.as_tuple()]), duration_s)
        except SimulationError as exc:
            raise PlantError(str(exc)) from exc
        if not valid[0]:
            raise PlantError("pitch reached the ±90° singularity or the state stopped being finite")
        self._s = s

    def sample(self, time_boot_ms: int) -> TelemetryRecord:
        try:
            return self._sample(time_boot_ms)
        except (ValueError, OverflowError, FloatingPointError) as exc:  # SimulationError, math.sin(inf), …
            raise PlantError(f"sampling the state failed: {exc}") from exc

    def _sample(self, time_boot_ms: int) -> TelemetryRecord:
        eta, nu = self._s[0, S_ETA], self._s[0, S_NU]
        nu_dot = self.simulator.outputs(self._s).nu_dot[0]
        phi, theta = eta[3], eta[4]
        g = self.simulator.hydro.vehicle.gravity_m_s2
        # Specific force f = a − g in the body frame: a = v̇ + ω × v (acceleration of the CG), g rotated into body.
        accel = nu_dot[0:3] + np.cross(nu[3:6], nu[0:3])
        gravity_b = g * np.array([-math.sin(theta), math.cos(theta) * math.sin(phi), math.cos(theta) * math.cos(phi)])
        f = accel - gravity_b
        return TelemetryRecord(
            time_boot_ms=time_boot_ms,
            roll_rad=float(phi),
            pitch_rad=float(theta),
            yaw_rad=wrap_two_pi(float(eta[5])),
            roll_rate_rad_s=float(nu[3]),
            pitch_rate_rad_s=float(nu[4]),
            yaw_rate_rad_s=float(nu[5]),
            depth_m=float(eta[2]),
            accel_x_m_s2=float(f[0]),
            accel_y_m_s2=float(f[1]),
            accel_z_m_s2=float(f[2]),
            north_m=float(eta[0]),
            east_m=float(eta[1]),
            down_m=float(eta[2]),
            u_m_s=float(nu[0]),
            v_m_s=float(nu[1]),
            w_m_s=float(nu[2]),
        )


UART_TX_BUFFER_BYTES = 2048  # the board's transmit buffer: a frame that does not fit is dropped (counted)
UART_BURST_S = 0.005  # bytes the line may carry at once after an idle spell: this long of them


class LinePacer:
    """A byte budget at a UART's rate: `bytes_per_s` per second of line time, at most UART_BURST_S of them at once.

    Line time advances by the larger of the wall time since the last call times `speed` and the board time since
    (`board_clock`, when set): the line keeps pace with the emulated vehicle whether the board runs on its clock
    (`--speed`) or in lockstep, where board time jumps a control period at each answered tick and stands still
    while the board waits for the runtime (whose command must still cross the line)."""

    def __init__(self, bytes_per_s: float, speed: float = 1.0) -> None:
        self.rate, self.speed = bytes_per_s, speed
        self.burst = max(64.0, bytes_per_s * UART_BURST_S)
        self.tokens = self.burst
        self.board_clock: Callable[[], float] | None = None
        self._wall = time.monotonic()
        self._board: float | None = None

    def allowance(self) -> int:
        wall = time.monotonic()
        dt = (wall - self._wall) * self.speed
        self._wall = wall
        cap = self.burst
        if self.board_clock is not None:
            board = self.board_clock()
            if self._board is not None and board > self._board:
                # what the line carried over a board step (lockstep steps many at once): the step's bytes pass
                dt = max(dt, board - self._board)
                cap = max(cap, (board - self._board) * self.rate)
            self._board = board
        self.tokens = min(cap, self.tokens + dt * self.rate)
        return int(self.tokens)

    def spend(self, n: int) -> None:
        self.tokens -= n

    def wait_for(self, n: int) -> float:
        """Wall seconds until n bytes are allowed (by the wall clock alone)."""
        return max(0.0, (min(n, self.burst) - self.tokens) / (self.rate * self.speed))


class PtyPort:
    """The board's end of a pseudo-terminal pair; the runtime opens the slave path.

    The board keeps the slave open too, so the pty survives the runtime closing and reopening it. Paced (the
    default, `baud`): bytes cross at the UART's rate in both directions, 10 bits a byte at `baud` per second of
    line time (LinePacer: the line keeps pace with the emulated vehicle), as a real line does; the
    board's frames queue in a transmit buffer of UART_TX_BUFFER_BYTES and one that does not fit is dropped (the
    endpoint counts it, `tx_dropped`); what the runtime writes is read no faster than the line carries it.
    Unpaced (`baud` None): an infinitely fast line; a frame the pty has no room for is dropped.
    """

    def __init__(self, link_path: str | None = None, baud: int | None = None, speed: float = 1.0) -> None:
        rate = None if baud is None else line_bytes_per_s(baud)
        self._tx = LinePacer(rate, speed) if rate else None
        self._rx = LinePacer(rate, speed) if rate else None
        self._queue = bytearray()
        self._master, self._slave = pty.openpty()
        tty.setraw(self._slave)  # no echo, no line editing: the pty carries bytes
        os.set_blocking(self._master, False)
        self.path = os.ttyname(self._slave)
        self.link_path = link_path
        if link_path is not None:
            tmp = Path(link_path).with_name(f".{Path(link_path).name}.tmp{os.getpid()}")
            try:
                tmp.unlink(missing_ok=True)
                os.symlink(self.path, tmp)
                os.replace(tmp, link_path)
            except OSError:
                tmp.unlink(missing_ok=True)
                self.close()
                raise

    def read(self, max_wait_s: float) -> bytes:
        self._drain()
        wait = max(0.0, max_wait_s)
        if self._queue and self._tx is not None:  # wake up to move the queued bytes on at the line's rate
            wait = min(wait, max(self._tx.wait_for(len(self._queue)), 0.0005))
        if self._rx is not None and self._rx.allowance() < 1:
            time.sleep(min(wait, self._rx.wait_for(1)))
            self._drain()
            return b""
        ready, _, _ = select.select([self._master], [], [], wait)
        self._drain()
        if not ready:
            return b""
        n = 4096 if self._rx is None else max(1, min(4096, self._rx.allowance()))
        try:
            data = os.read(self._master, n)
        except BlockingIOError:
            return b""
        except OSError as exc:
            raise PortError(f"pty {self.path}: read failed: {exc}") from exc
        if self._rx is not None:
            self._rx.spend(len(data))
        return data

    def write(self, data: bytes) -> bool:
        if self._tx is None:
            try:
                return os.write(self._master, data) == len(data)
            except BlockingIOError:
                return False
            except OSError as exc:
                raise PortError(f"pty {self.path}: write failed: {exc}") from exc
        if len(self._queue) + len(data) > UART_TX_BUFFER_BYTES:
            self._drain()
            if len(self._queue) + len(data) > UART_TX_BUFFER_BYTES:
                return False  # the transmit buffer is full: this frame is lost, as on a board whose line is full
        self._queue += data
        self._drain()
        return True

    def pace_with(self, board_clock: Callable[[], float]) -> None:
        """Let the line's time follow the board's clock too (LinePacer)."""
        for pacer in (self._tx, self._rx):
            if pacer is not None:
                pacer.board_clock = board_clock

    def _drain(self) -> None:
        """Move as many queued bytes to the pty as the line has carried since the last time."""
        if self._tx is None or not self._queue:
            return
        n = min(len(self._queue), self._tx.allowance())
        if n < 1:
            return
        try:
            written = os.write(self._master, bytes(self._queue[:n]))
        except BlockingIOError:
            written = n  # nobody reads the pty and its buffer is full: the bytes go out on a line nobody hears
        except OSError as exc:
            raise PortError(f"pty {self.path}: write failed: {exc}") from exc
        del self._queue[:written]
        self._tx.spend(written)

    def close(self) -> None:
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError as exc:
                logger.debug("closing pty fd %d: %s", fd, exc)


# Bounds of the options. Initial speed: the vehicle's top speed is about 2.2 m/s ahead (30 N); the initial thrust is
# within the propeller's range. Noise σ: NoiseConfig allows up to 1 (SI), the angles are given in degrees.
_SPEED_MAX_M_S = 3.0
_NOISE_DEG_MAX = 45.0


def build_parser() -> OneLineParser:
    p = OneLineParser(prog="auv-board", description=__doc__.split("\n\n")[0])
    p.add_argument("--port", help="device path or pyserial URL; default: open a pty and print its path")
    p.add_argument("--link", help="with a pty: keep a symlink to it at this path")
    p.add_argument("--baud", type=int_arg(50, 4_000_000), default=DEFAULT_BAUD,
                   help="baud rate; on the pty the line is paced at it (10 bits a byte, scaled by --speed), as a "
                        "real UART (default %(default)s)")  # fmt: skip
    p.add_argument("--unpaced", action="store_true",
                   help="the pty as an infinitely fast line (no pacing at --baud)")
    p.add_argument("--speed", type=float_arg(0.01, 1000.0), default=1.0,
                   help="board time per wall time (with --lockstep: only while no controller is in command)")
    p.add_argument("--lockstep", action="store_true",
                   help="board time advances to the next control tick only once the runtime's command for the "
                        "current one arrived (or the deadline passed, counted): a run is a function of its seeds")
    p.add_argument("--control-period", type=float_arg(0.01, 60.0), default=1.0,
                   help="with --lockstep: board s between control ticks (the model's dt); a multiple of the "
                        "telemetry period")  # fmt: skip
    p.add_argument("--lockstep-deadline", type=float_arg(0.01, 600.0), default=5.0,
                   help="with --lockstep: wall s a control tick waits for its command before the board goes on "
                        "(a deadline miss, counted)")  # fmt: skip
    p.add_argument("--profile", choices=[m.name.lower() for m in SensorProfile], default="simulation",
                   help="what the sensors report")  # fmt: skip
    p.add_argument("--telemetry-rate", type=float_arg(0.1, 200.0), default=20.0,
                   help="telemetry sets per board second; must divide the plant rate")  # fmt: skip
    p.add_argument("--plant-rate", type=float_arg(2.0, 1000.0), default=20.0, help="plant steps per board second")
    p.add_argument("--failsafe-timeout", type=float_arg(0.05, 600.0), default=3.0,
                   help="board s without a valid command before the failsafe")  # fmt: skip
    p.add_argument("--heartbeat-timeout", type=float_arg(0.1, 600.0), default=3.0,
                   help="wall s of silence from the controller before the failsafe")  # fmt: skip
    p.add_argument("--vehicle", default="micro_auv",
                   help="the vehicle: its file (.toml, with [hydrodynamics] for the plant), a built-in name "
                        "(micro_auv, remus100), or an exported model (.onnx) whose metadata holds it")  # fmt: skip
    p.add_argument("--fin-slew", type=float_arg(0.0, 1000.0, lo_open=True),
                   help="protective fin command slew limit, °/s, in (0, 1000] (default: the vehicle file's; 10 on "
                        "the micro-AUV, Table 4)")  # fmt: skip
    p.add_argument("--signing-key", help="MAVLink 2 signing key file (64 hex digits); unsigned link without")
    p.add_argument("--signing-state", help="with --signing-key: file keeping the signing timestamps across restarts "
                   "(read at start, written about once a second and on exit), so that frames recorded before a "
                   "restart are refused after it")  # fmt: skip
    p.add_argument("--initial-speed", type=float_arg(-_SPEED_MAX_M_S, _SPEED_MAX_M_S), default=0.0,
                   help="initial surge speed u, m/s")  # fmt: skip
    p.add_argument("--initial-depth", type=float_arg(0.0, 1000.0), default=0.0,
                   help="initial depth of the vehicle's centre, m (0: at the surface)")  # fmt: skip
    p.add_argument("--free-surface", action="store_true",
                   help="model the surface at z = 0 (above it the hull loses buoyancy and fin lift), as auv-datagen "
                        "does; without it the water is everywhere, above z = 0 too")  # fmt: skip
    p.add_argument("--initial-thrust", type=float_arg(-1e5, 1e5), default=0.0,
                   help="initial thrust command, in the vehicle's unit (N or rpm), within its range")  # fmt: skip
    noise = NoiseConfig()
    sigma = float_arg(0.0, 1.0)
    p.add_argument("--gyro-noise", type=sigma, default=noise.gyro_noise_rad_s, help="field, dvl: gyro σ, rad/s")
    p.add_argument("--gyro-bias", type=sigma, default=noise.gyro_bias_rad_s, help="field, dvl: gyro bias σ, rad/s")
    p.add_argument("--attitude-noise-deg", type=float_arg(0.0, _NOISE_DEG_MAX),
                   default=math.degrees(noise.attitude_noise_rad), help="field, dvl: roll and pitch σ, °")  # fmt: skip
    p.add_argument("--heading-noise-deg", type=float_arg(0.0, _NOISE_DEG_MAX),
                   default=math.degrees(noise.heading_noise_rad), help="field, dvl: heading σ, °")  # fmt: skip
    p.add_argument("--depth-noise", type=sigma, default=noise.depth_noise_m, help="field, dvl: depth σ, m")
    p.add_argument("--accel-noise", type=sigma, default=noise.accel_noise_m_s2,
                   help="field, dvl: accelerometer σ, m/s²")  # fmt: skip
    dvl = DvlConfig()
    p.add_argument("--dvl-rate", type=float_arg(0.1, 100.0), default=dvl.rate_hz,
                   help="dvl: DVL readings per board second (LOCAL_POSITION_NED at this rate)")  # fmt: skip
    p.add_argument("--dvl-noise", type=sigma, default=dvl.noise_m_s, help="dvl: σ of each velocity axis, m/s")
    p.add_argument("--dvl-bias", type=sigma, default=dvl.bias_m_s,
                   help="dvl: σ of a constant velocity bias per run and axis, m/s")  # fmt: skip
    p.add_argument("--dvl-dropouts", type=float_arg(0.0, 60.0), default=dvl.dropouts_per_min,
                   help="dvl: mean dropouts (lost bottom lock) a minute of board time, seeded")  # fmt: skip
    p.add_argument("--dvl-dropout-s", type=float_arg(0.01, 3600.0), default=dvl.dropout_mean_s,
                   help="dvl: mean length of a dropout, board s")  # fmt: skip
    p.add_argument("--dvl-surface-blank", type=float_arg(0.0, 100.0), default=dvl.surface_blank_m,
                   help="dvl: no reading shallower than this, m")  # fmt: skip
    p.add_argument("--seed", type=int_arg(0, 2**32 - 1), default=0, help="sensor noise seed (the DVL's too)")
    p.add_argument("--tlog", help="MAVLink telemetry log of every frame the board sends and receives (.tlog, flushed "
                                  "as it goes; mavlogdump.py, MAVProxy and auv-import read it)")  # fmt: skip
    p.add_argument("--truth-log", help="append the plant's true state at every telemetry sample as CSV: "
                                       f"{', '.join(TRUTH_COLUMNS)} (what the sensors' noise hides; for scoring "
                                       "a closed loop)")  # fmt: skip
    p.add_argument("--log", help="append each applied command as CSV: board_time_s, thrust (in the vehicle's unit), "
                                 "elevator_rad, rudder_rad; flushed at each row, so a crash loses none")
    p.add_argument("--exit-after", type=float_arg(0.0, 1e7, lo_open=True),
                   help="stop after this many wall seconds (default: run until SIGINT or SIGTERM)")  # fmt: skip
    p.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                   help="level of the log on stderr")  # fmt: skip
    return p


def load_board_vehicle(spec: str) -> Vehicle:
    """The vehicle of --vehicle: a vehicle file or built-in name, or an exported model's metadata (.onnx)."""
    if spec.endswith(".onnx"):
        from runtime.onnx_model import ModelMetadata, read_metadata

        try:
            _, props = read_metadata(spec)
            return ModelMetadata.decode(props, spec).vehicle
        except ValueError as exc:
            raise ValueError(f"--vehicle {exc}") from None
    try:
        return load_vehicle(spec)
    except VehicleFileError as exc:
        raise VehicleFileError(f"--vehicle {exc}") from None


def _config(args: argparse.Namespace, vehicle: Vehicle) -> BoardConfig:
    if args.profile == "dvl" and args.dvl_rate * DVL_HOLD_S < 1.0:
        raise ValueError(f"--dvl-rate {args.dvl_rate:g}: fewer than one reading in the {DVL_HOLD_S:g} board s the "
                         "runtime holds one for: its state would go stale between readings")  # fmt: skip
    noise = NoiseConfig(
        gyro_noise_rad_s=args.gyro_noise,
        gyro_bias_rad_s=args.gyro_bias,
        attitude_noise_rad=math.radians(args.attitude_noise_deg),
        heading_noise_rad=math.radians(args.heading_noise_deg),
        depth_noise_m=args.depth_noise,
        accel_noise_m_s2=args.accel_noise,
        seed=args.seed,
    )
    return BoardConfig(
        profile=SensorProfile[args.profile.upper()],
        telemetry_rate_hz=args.telemetry_rate,
        command_timeout_s=args.failsafe_timeout,
        heartbeat_timeout_s=args.heartbeat_timeout,
        speed=args.speed,
        limits=vehicle.actuators if args.fin_slew is None else vehicle.actuators.with_fin_slew(
            math.radians(args.fin_slew)),
        noise=noise,
        dvl=DvlConfig(rate_hz=args.dvl_rate, noise_m_s=args.dvl_noise, bias_m_s=args.dvl_bias,
                      dropouts_per_min=args.dvl_dropouts, dropout_mean_s=args.dvl_dropout_s,
                      surface_blank_m=args.dvl_surface_blank, seed=args.seed),  # fmt: skip
        vehicle_uid=vehicle_uid(vehicle.fingerprint()),
        lockstep=args.lockstep,
        control_period_s=args.control_period,
        lockstep_deadline_s=args.lockstep_deadline,
    )


def _check_link(path: str) -> str:
    """Refuse a --link path that is not ours to replace: only a symlink (a board's, from before) is replaced."""
    p = Path(path)
    if p.is_dir() and not p.is_symlink():
        raise OutputError(f"--link {path}: is a folder; expected a path for the pty's symlink")
    if p.exists() and not p.is_symlink():
        raise OutputError(f"--link {path}: exists and is not a symlink; not replacing it")
    check_output_file(p, "--link")
    return path


def _load_key(path: str) -> bytes:
    try:
        return load_signing_key(path)
    except SigningKeyError as exc:
        raise ValueError(f"--signing-key {exc.path}: {exc.reason}") from None


def _load_signing_state(path: str) -> SigningState | None:
    check_output_file(path, "--signing-state")
    try:
        return load_signing_state(path)
    except SigningStateError as exc:
        raise ValueError(f"--signing-state {exc.path}: {exc.reason}") from None


def _open_log(path: str, option: str = "--log") -> TextIO:
    return open_output(path, option, lambda p: open(p, "a", encoding="ascii"))  # closed by the caller's ExitStack


TRUTH_COLUMNS = ("board_time_s", "north_m", "east_m", "depth_m", "roll_rad", "pitch_rad", "yaw_rad", "u_m_s", "v_m_s",
                 "w_m_s", "roll_rate_rad_s", "pitch_rate_rad_s", "yaw_rate_rad_s")  # fmt: skip


class TruthLoggingPlant:
    """A plant whose every sample (the true state, before the sensors) is also written as a CSV row."""

    def __init__(self, plant: SimulatorPlant, out: TextIO) -> None:
        self.plant, self.out = plant, out
        if out.tell() == 0:
            out.write(",".join(TRUTH_COLUMNS) + "\n")

    @property
    def dt_s(self) -> float:
        return self.plant.dt_s

    def advance(self, command: ActuatorCommand, duration_s: float) -> None:
        self.plant.advance(command, duration_s)

    def sample(self, time_boot_ms: int) -> TelemetryRecord:
        r = self.plant.sample(time_boot_ms)
        values = [getattr(r, c) for c in TRUTH_COLUMNS[1:]]
        self.out.write(f"{time_boot_ms / 1000:.3f}," + ",".join(f"{v!r}" for v in values) + "\n")
        self.out.flush()
        return r


def _saver(path: str) -> Callable[[SigningState], None]:
    def save(state: SigningState) -> None:
        try:
            save_signing_state(path, state)
        except OSError as exc:  # the board keeps driving; the operator sees why the state is not kept
            logger.error("--signing-state %s: cannot save: %s", path, exc.strerror or exc)

    return save


def run(args: argparse.Namespace, out: TextIO) -> int:
    # Everything that can be refused is checked before the first line of stdout: a supervisor reading the port path
    # there takes the board to be up.
    if args.port and args.link:
        raise ValueError(f"--link {args.link}: applies to the pty only, not with --port")
    if args.signing_state and not args.signing_key:
        raise ValueError(f"--signing-state {args.signing_state}: needs --signing-key")
    vehicle = load_board_vehicle(args.vehicle)
    config = _config(args, vehicle)
    limit = vehicle.actuators.thrust_max
    if abs(args.initial_thrust) > limit:
        raise ValueError(f"--initial-thrust {args.initial_thrust:g}: outside the vehicle's range ±{limit:g} "
                         f"{vehicle.actuators.thrust.unit}")  # fmt: skip
    simulator = Simulator.for_vehicle(vehicle, dt_plant_s=1.0 / args.plant_rate, free_surface=args.free_surface)
    warn_if_unstable(vehicle)
    plant = SimulatorPlant(simulator, args.initial_speed, args.initial_thrust, args.initial_depth)
    try:
        config.telemetry_every(plant.dt_s)
    except BoardConfigError as exc:
        raise BoardConfigError(f"--telemetry-rate {args.telemetry_rate:g} with --plant-rate {args.plant_rate:g}: "
                               f"{str(exc).split(': ', 1)[1]}") from None  # fmt: skip
    if args.lockstep:
        try:
            config.control_every(plant.dt_s)
        except BoardConfigError as exc:
            raise BoardConfigError(f"--control-period {args.control_period:g}: "
                                   f"{str(exc).split(': ', 1)[1]}") from None  # fmt: skip
    key = _load_key(args.signing_key) if args.signing_key else None
    signing_state = _load_signing_state(args.signing_state) if args.signing_state else None
    link = _check_link(args.link) if args.link else None
    flags = {"stop": False, "replug": False}
    deadline = math.inf if args.exit_after is None else time.monotonic() + args.exit_after
    current: list[Port] = []  # the port in use; opened inside the try below so that it is always closed
    board: Board | None = None
    save = _saver(args.signing_state) if args.signing_state else None

    def new_port() -> Port | None:
        if not flags["replug"] or not isinstance(current[0], PtyPort):
            return None
        flags["replug"] = False
        current[0].close()
        current[0] = PtyPort(link, None if args.unpaced else args.baud, args.speed)
        if board is not None:
            current[0].pace_with(board.board_time_s)
        logger.warning("re-plugged: new pty %s", current[0].path)
        return current[0]

    with contextlib.ExitStack() as stack:
        log_file = stack.enter_context(_open_log(args.log)) if args.log else None
        tlog = stack.enter_context(open_output(args.tlog, "--tlog", TlogWriter)) if args.tlog else None
        driven: SimulatorPlant | TruthLoggingPlant = plant
        if args.truth_log:
            driven = TruthLoggingPlant(plant, stack.enter_context(_open_log(args.truth_log, "--truth-log")))

        def log_command(t_s: float, c: ActuatorCommand) -> None:
            assert log_file is not None
            log_file.write(f"{t_s:.6f},{c.thrust!r},{c.elevator_rad!r},{c.rudder_rad!r}\n")
            log_file.flush()  # a black-box record: kept through a crash (SIGKILL), as --tlog and --truth-log

        try:
            if args.port:
                try:
                    port: Port = SerialPort(args.port, args.baud, write_timeout_s=0.0)
                except PortError as exc:
                    code = getattr(exc.__cause__, "errno", None)
                    reason = os.strerror(code) if isinstance(code, int) else str(exc.__cause__ or exc)
                    raise PortError(f"--port {args.port}: cannot be opened at {args.baud} baud ({reason})") from None
                path = args.port
            else:
                port = PtyPort(link, None if args.unpaced else args.baud, args.speed)
                path = port.path
            current.append(port)
            endpoint = MavEndpoint(port, config.system_id, config.component_id, key)
            endpoint.tlog = tlog
            if signing_state is not None:  # exact after a clean stop; after a crash it may miss the last second
                endpoint.restore_signing_state(signing_state,
                                               margin_s=0.0 if signing_state.closed else SIGNING_RESTORE_MARGIN_S)
            if save is not None:  # running: from here on the file is not exact (a crash skips the save on exit)
                save(endpoint.signing_state())
            board = Board(config, driven, endpoint, log_command if log_file else None, save)
            if isinstance(port, PtyPort):
                port.pace_with(board.board_time_s)
            signal.signal(signal.SIGTERM, lambda *_: flags.update(stop=True))
            signal.signal(signal.SIGINT, lambda *_: flags.update(stop=True))
            signal.signal(signal.SIGUSR1, lambda *_: flags.update(replug=True))
            print(path, file=out, flush=True)
            board.run(lambda: flags["stop"] or time.monotonic() >= deadline, new_port)
            print(json.dumps(board.stats().as_dict()), file=out, flush=True)
        finally:
            if board is not None and save is not None:
                save(dataclasses.replace(board.endpoint.signing_state(), closed=True))
            pty_port = current[0] if current and isinstance(current[0], PtyPort) else None
            if pty_port and link and os.path.islink(link) and os.readlink(link) == pty_port.path:
                Path(link).unlink()  # ours, not one a newer board put there
            if current:
                current[0].close()
    return 0


def warn_if_unstable(vehicle: Vehicle) -> None:
    """Say on stderr when the vehicle is open-loop unstable in straight, level cruise at half its largest thrust
    (an eigenvalue of the linearised plant with a positive real part, as `auv-eigen --vehicle` prints): a
    controller must hold it, and an uncontrolled one diverges."""
    hp = HydroParams.from_vehicle(vehicle)
    thrust = 0.5 * hp.thrust_force_max_n(vehicle.actuators.thrust_max)
    lam, _ = analyse(thrust, 1.0, (1,), hp)
    worst = max(lam, key=lambda v: v.real)
    if worst.real > 1e-6:
        print(f"auv-board: warning: vehicle {vehicle.name!r} is open-loop unstable in cruise at {thrust:.1f} N "
              f"(λ = {worst.real:+.3f}{worst.imag:+.3f}i 1/s; auv-eigen --vehicle shows every mode)",
              file=sys.stderr, flush=True)  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, stream=sys.stderr, format="auv-board %(levelname)s %(message)s")
    return run_main("auv-board", lambda: run(args, sys.stdout))


if __name__ == "__main__":
    raise SystemExit(main())
