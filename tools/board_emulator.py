"""auv-board: the emulated BeagleBone actuator board, with the 6-DOF simulator as its plant, on a serial port.

    auv-board                          # opens a pty, prints its path on the first line of stdout
    auv-board --link /tmp/auv-board    # ... and keeps a symlink to it at that path (stable across restarts)
    auv-board --port /dev/ttyUSB0 --baud 115200
    auv-board --speed 20 --profile field --signing-key link.key

stdout: the port path on the first line; a JSON line of the board's statistics when it stops (SIGINT, SIGTERM or
--exit-after). SIGUSR1 re-plugs the pty: the board closes it and opens a new one behind the same --link path, as
when a USB serial adapter is pulled and put back. Logs go to stderr.
"""

from __future__ import annotations

import argparse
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
from dataclasses import replace
from pathlib import Path
from typing import NoReturn, TextIO

import numpy as np

from firmware_bridge.actuators import MICRO_AUV_ACTUATORS
from firmware_bridge.board import Board, BoardConfig, BoardConfigError, PlantError
from firmware_bridge.endpoint import MavEndpoint, SigningKeyError, load_signing_key
from firmware_bridge.messages import ActuatorCommand, SensorProfile, TelemetryRecord, wrap_two_pi
from firmware_bridge.port import DEFAULT_BAUD, Port, PortError, SerialPort
from firmware_bridge.sensors import NoiseConfig
from tools.sim.dynamics import S_ETA, S_NU
from tools.sim.simulator import SimulationError, Simulator

logger = logging.getLogger("auv-board")


class SimulatorPlant:
    """The simulator as the board's plant: one vehicle, state mapped onto named telemetry quantities."""

    def __init__(self, simulator: Simulator, u_m_s: float = 0.0, thrust_n: float = 0.0) -> None:
        self.simulator = simulator
        self._s = simulator.initial_state(1, u_m_s=u_m_s, thrust_n=thrust_n)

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


class PtyPort:
    """The board's end of a pseudo-terminal pair; the runtime opens the slave path.

    The board keeps the slave open too, so the pty survives the runtime closing and reopening it. Writes never
    block: a frame the pty has no room for is dropped, as a UART drops bytes nobody reads.
    """

    def __init__(self, link_path: str | None = None) -> None:
        self._master, self._slave = pty.openpty()
        tty.setraw(self._slave)  # no echo, no line editing: the pty carries bytes
        os.set_blocking(self._master, False)
        self.path = os.ttyname(self._slave)
        self.link_path = link_path
        if link_path is not None:
            tmp = f"{link_path}.{os.getpid()}.tmp"
            os.symlink(self.path, tmp)
            os.replace(tmp, link_path)

    def read(self, max_wait_s: float) -> bytes:
        ready, _, _ = select.select([self._master], [], [], max(0.0, max_wait_s))
        if not ready:
            return b""
        try:
            return os.read(self._master, 4096)
        except BlockingIOError:
            return b""
        except OSError as exc:
            raise PortError(f"pty {self.path}: read failed: {exc}") from exc

    def write(self, data: bytes) -> bool:
        try:
            return os.write(self._master, data) == len(data)
        except BlockingIOError:
            return False
        except OSError as exc:
            raise PortError(f"pty {self.path}: write failed: {exc}") from exc

    def close(self) -> None:
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError as exc:
                logger.debug("closing pty fd %d: %s", fd, exc)


class _OneLineParser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    p = _OneLineParser(prog="auv-board", description=__doc__.split("\n\n")[0])
    p.add_argument("--port", help="device path or pyserial URL; default: open a pty and print its path")
    p.add_argument("--link", help="with a pty: keep a symlink to it at this path")
    p.add_argument("--baud", type=int, default=DEFAULT_BAUD, help="baud rate (default 115200)")
    p.add_argument("--speed", type=float, default=1.0, help="board time per wall time (default 1)")
    p.add_argument("--profile", choices=[m.name.lower() for m in SensorProfile], default="simulation")
    p.add_argument("--telemetry-rate", type=float, default=20.0, help="telemetry sets per board second (20)")
    p.add_argument("--plant-rate", type=float, default=20.0, help="plant steps per board second (20)")
    p.add_argument("--failsafe-timeout", type=float, default=3.0, help="board s without a valid command (3)")
    p.add_argument("--heartbeat-timeout", type=float, default=3.0, help="wall s without controller heartbeat (3)")
    p.add_argument("--fin-slew", type=float, default=10.0, help="protective fin command slew limit, °/s (Table 4: 10)")
    p.add_argument("--signing-key", help="MAVLink 2 signing key file (64 hex digits); unsigned link without")
    p.add_argument("--initial-speed", type=float, default=0.0, help="initial surge speed u, m/s (0)")
    p.add_argument("--initial-thrust", type=float, default=0.0, help="initial propeller thrust, N (0)")
    noise = NoiseConfig()
    p.add_argument("--gyro-noise", type=float, default=noise.gyro_noise_rad_s, help="field: gyro σ, rad/s")
    p.add_argument("--gyro-bias", type=float, default=noise.gyro_bias_rad_s, help="field: gyro bias σ, rad/s")
    p.add_argument("--attitude-noise-deg", type=float, default=math.degrees(noise.attitude_noise_rad))
    p.add_argument("--heading-noise-deg", type=float, default=math.degrees(noise.heading_noise_rad))
    p.add_argument("--depth-noise", type=float, default=noise.depth_noise_m, help="field: depth σ, m")
    p.add_argument("--accel-noise", type=float, default=noise.accel_noise_m_s2, help="field: accelerometer σ, m/s²")
    p.add_argument("--seed", type=int, default=0, help="sensor noise seed (0)")
    p.add_argument("--command-log", help="append each applied command as CSV: board_time_s,thrust_n,elevator,rudder")
    p.add_argument("--exit-after", type=float, help="stop after this many wall seconds")
    p.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return p


def _config(args: argparse.Namespace) -> BoardConfig:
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
        limits=replace(MICRO_AUV_ACTUATORS, fin_slew_rad_s=math.radians(args.fin_slew)),
        noise=noise,
    )


def _open_port(args: argparse.Namespace) -> tuple[Port, str]:
    if args.port:
        if args.link:
            raise PortError("--link applies to the pty only, not with --port")
        return SerialPort(args.port, args.baud, write_timeout_s=0.0), args.port
    port = PtyPort(args.link)
    return port, port.path


def run(args: argparse.Namespace, out: TextIO) -> int:
    config = _config(args)
    if not (math.isfinite(args.plant_rate) and 2.0 <= args.plant_rate <= 1000.0):
        raise BoardConfigError(f"--plant-rate={args.plant_rate!r}: must be in [2, 1000] Hz")
    plant = SimulatorPlant(Simulator(dt_plant_s=1.0 / args.plant_rate), args.initial_speed, args.initial_thrust)
    config.telemetry_every(plant.dt_s)
    key = load_signing_key(args.signing_key) if args.signing_key else None
    flags = {"stop": False, "replug": False}
    signal.signal(signal.SIGTERM, lambda *_: flags.update(stop=True))
    signal.signal(signal.SIGINT, lambda *_: flags.update(stop=True))
    signal.signal(signal.SIGUSR1, lambda *_: flags.update(replug=True))
    deadline = math.inf if args.exit_after is None else time.monotonic() + args.exit_after
    log_file = open(args.command_log, "a", encoding="ascii") if args.command_log else None  # noqa: SIM115
    current: list[Port] = []  # the port in use; opened inside the try below so that it is always closed

    def new_port() -> Port | None:
        if not flags["replug"] or not isinstance(current[0], PtyPort):
            return None
        flags["replug"] = False
        current[0].close()
        current[0] = PtyPort(args.link)
        logger.warning("re-plugged: new pty %s", current[0].path)
        return current[0]

    def log_command(t_s: float, c: ActuatorCommand) -> None:
        assert log_file is not None
        log_file.write(f"{t_s:.6f},{c.thrust_n!r},{c.elevator_rad!r},{c.rudder_rad!r}\n")

    try:
        port, path = _open_port(args)
        current.append(port)
        print(path, file=out, flush=True)
        board = Board(config, plant, MavEndpoint(port, config.system_id, config.component_id, key),
                      log_command if log_file else None)  # fmt: skip
        board.run(lambda: flags["stop"] or time.monotonic() >= deadline, new_port)
        print(json.dumps(board.stats().as_dict()), file=out, flush=True)
    finally:
        pty_port = current[0] if current and isinstance(current[0], PtyPort) else None
        if pty_port and args.link and os.path.islink(args.link) and os.readlink(args.link) == pty_port.path:
            Path(args.link).unlink()  # ours, not one a newer board put there
        if current:
            current[0].close()
        if log_file is not None:
            log_file.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, stream=sys.stderr, format="auv-board %(levelname)s %(message)s")
    try:
        return run(args, sys.stdout)
    except (BoardConfigError, SigningKeyError, PortError, SimulationError, ValueError, OSError) as exc:
        print(f"auv-board: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
