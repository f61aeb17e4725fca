"""The link's pieces without a serial line: message mapping, slew limit, settings, signing, fault wrapper."""

from __future__ import annotations

import ast
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from firmware_bridge import board as board_module
from firmware_bridge import endpoint as endpoint_module
from firmware_bridge.board import ActuatorDrive, BoardConfig, BoardConfigError, RejectReason
from firmware_bridge.endpoint import (
    MavEndpoint,
    SigningKeyError,
    SigningState,
    SigningStateError,
    load_signing_key,
    load_signing_state,
    save_signing_state,
    signing_timestamp_now,
)
from firmware_bridge.link import CommandError, LinkConfig, LinkConfigError, RuntimeLink
from firmware_bridge.messages import (
    ActuatorCommand,
    SensorProfile,
    TelemetryAssembler,
    TelemetryRecord,
    command_to_controls,
    controls_to_command,
    depth_from_pressure_hpa,
    encode_telemetry,
    out_of_wire_range,
    pressure_hpa_from_depth,
    statustext_bytes,
)
from firmware_bridge.port import SerialPort
from firmware_bridge.sensors import NoiseConfig, SensorModel
from runtime.core import vehicle
from tests.vehicles import MICRO_HYDRO, MICRO_LIMITS
from tools.board_emulator import SimulatorPlant
from tools.fault_port import FaultConfig, FaultyPort
from tools.sim.simulator import Simulator

LIMITS = MICRO_LIMITS
RECORD = TelemetryRecord(
    time_boot_ms=12_350, roll_rad=0.1, pitch_rad=-0.2, yaw_rad=5.5, roll_rate_rad_s=0.01, pitch_rate_rad_s=-0.02,
    yaw_rate_rad_s=0.03, depth_m=4.2, accel_x_m_s2=0.3, accel_y_m_s2=-0.1, accel_z_m_s2=-9.7, north_m=12.0,
    east_m=-3.0, down_m=4.2, u_m_s=1.3, v_m_s=0.05, w_m_s=-0.02,
)  # fmt: skip


def test_depth_round_trips_through_the_pressure() -> None:
    for depth in (0.0, 1.5, 100.0):
        assert depth_from_pressure_hpa(pressure_hpa_from_depth(depth)) == pytest.approx(depth, abs=1e-9)


def test_command_controls_round_trip_and_channel_order() -> None:
    cmd = ActuatorCommand(15.0, math.radians(-20.0), math.radians(10.0))
    controls = command_to_controls(cmd, LIMITS)
    assert (controls[3], controls[1], controls[2]) == pytest.approx((0.5, -0.5, 0.25))
    assert controls[0] == controls[4] == 0.0
    back = controls_to_command(controls, LIMITS)
    assert back.as_tuple() == pytest.approx(cmd.as_tuple())


def _wire(profile: SensorProfile, record: TelemetryRecord) -> TelemetryRecord | None:
    tx, rx = mavlink2.MAVLink(None, 1, 1), mavlink2.MAVLink(None, 1, 191)
    assembler = TelemetryAssembler()
    assembler.profile = profile
    out = None
    for msg in encode_telemetry(tx, record, profile):
        for parsed in rx.parse_buffer(msg.pack(tx)) or []:
            out = assembler.add(parsed) or out
    return out


def test_telemetry_survives_the_wire() -> None:
    got = _wire(SensorProfile.SIMULATION, RECORD)
    assert got is not None
    for name in ("roll_rad", "pitch_rad", "yaw_rad", "yaw_rate_rad_s", "depth_m", "accel_z_m_s2", "u_m_s", "east_m"):
        assert getattr(got, name) == pytest.approx(getattr(RECORD, name), abs=1e-4), name
    assert got.time_boot_ms == RECORD.time_boot_ms and 0.0 <= got.yaw_rad < 2 * math.pi


def test_odometry_frames_and_quaternion() -> None:
    """ODOMETRY: LOCAL_NED position, BODY_FRD velocities, q (w, x, y, z) rotating body into NED (ZYX Euler)."""
    tx, rx = mavlink2.MAVLink(None, 1, 1), mavlink2.MAVLink(None, 1, 191)
    (odo,) = [
        m for msg in encode_telemetry(tx, RECORD, SensorProfile.SIMULATION)
        for m in rx.parse_buffer(msg.pack(tx)) or [] if m.get_type() == "ODOMETRY"
    ]  # fmt: skip
    assert (odo.frame_id, odo.child_frame_id) == (mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_BODY_FRD)
    assert (odo.x, odo.y, odo.z, odo.vx, odo.vz) == pytest.approx((12.0, -3.0, 4.2, 1.3, -0.02), abs=1e-6)
    w, x, y, z = odo.q
    r_q = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip
    phi, theta, psi = RECORD.roll_rad, RECORD.pitch_rad, RECORD.yaw_rad
    rz = np.array([[math.cos(psi), -math.sin(psi), 0], [math.sin(psi), math.cos(psi), 0], [0, 0, 1]])
    ry = np.array([[math.cos(theta), 0, math.sin(theta)], [0, 1, 0], [-math.sin(theta), 0, math.cos(theta)]])
    rx_ = np.array([[1, 0, 0], [0, math.cos(phi), -math.sin(phi)], [0, math.sin(phi), math.cos(phi)]])
    assert math.sqrt(w * w + x * x + y * y + z * z) == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(r_q, rz @ ry @ rx_, atol=1e-6)  # zyx convention: R = Rz(ψ) Ry(θ) Rx(φ)
    assert math.isnan(odo.pose_covariance[0]) and math.isnan(odo.velocity_covariance[0])  # unknown, per MAVLink


def test_field_profile_has_no_velocity_and_adds_noise() -> None:
    measured = SensorModel(SensorProfile.FIELD, NoiseConfig(seed=3)).measure(RECORD)
    assert measured.u_m_s is None and measured.north_m is None
    assert measured.roll_rate_rad_s != RECORD.roll_rate_rad_s
    got = _wire(SensorProfile.FIELD, measured)
    assert got is not None and not got.has_velocity
    assert got.depth_m == pytest.approx(measured.depth_m, abs=1e-4)
    assert SensorModel(SensorProfile.SIMULATION).measure(RECORD) == RECORD


def test_incomplete_set_is_counted_not_delivered() -> None:
    tx, rx = mavlink2.MAVLink(None, 1, 1), mavlink2.MAVLink(None, 1, 191)
    assembler = TelemetryAssembler()
    assembler.profile = SensorProfile.SIMULATION
    first = encode_telemetry(tx, RECORD, SensorProfile.SIMULATION)
    later = TelemetryRecord(**{**RECORD.__dict__, "time_boot_ms": RECORD.time_boot_ms + 50})
    results = []
    for msg in first[:2] + encode_telemetry(tx, later, SensorProfile.SIMULATION):
        for parsed in rx.parse_buffer(msg.pack(tx)) or []:
            results.append(assembler.add(parsed))
    assert [r.time_boot_ms for r in results if r is not None] == [later.time_boot_ms]
    assert assembler.incomplete_sets == 1


def test_slew_limit_moves_fins_at_the_limit_and_thrust_at_once() -> None:
    drive = ActuatorDrive(LIMITS)
    drive.set_target(ActuatorCommand(20.0, math.radians(30.0), math.radians(-30.0)), 0.0)
    assert drive.output.thrust == 20.0 and drive.output.elevator_rad == 0.0
    out = drive.update(1.0)
    assert (math.degrees(out.elevator_rad), math.degrees(out.rudder_rad)) == pytest.approx((10.0, -10.0))
    assert math.degrees(drive.update(5.0).elevator_rad) == pytest.approx(30.0)  # reached, no overshoot
    drive.neutral(5.1)
    assert drive.output.as_tuple() == (0.0, 0.0, 0.0)  # the failsafe bypasses the slew limit


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [({"speed": 0.0}, "speed=0.0"), ({"command_timeout_s": math.nan}, "command_timeout_s=nan"),
     ({"system_id": 0}, "system_id=0")],
)  # fmt: skip
def test_board_config_names_the_bad_value(kwargs: dict[str, float], needle: str) -> None:
    with pytest.raises(BoardConfigError, match=needle.replace("(", r"\(")):
        BoardConfig(**kwargs, limits=MICRO_LIMITS)  # type: ignore[arg-type]


def test_telemetry_rate_must_divide_the_plant_rate() -> None:
    assert BoardConfig(telemetry_rate_hz=5.0, limits=MICRO_LIMITS).telemetry_every(0.05) == 4
    with pytest.raises(BoardConfigError, match="telemetry_rate_hz=7"):
        BoardConfig(telemetry_rate_hz=7.0, limits=MICRO_LIMITS).telemetry_every(0.05)


def test_link_config_validation() -> None:
    with pytest.raises(LinkConfigError, match="baud=12"):
        LinkConfig(limits=MICRO_LIMITS, port="loop://", baud=12)
    with pytest.raises(LinkConfigError, match="signing_key of 3 bytes"):
        LinkConfig(limits=MICRO_LIMITS, port="loop://", signing_key=b"abc")
    assert "signing_key" not in repr(LinkConfig(limits=MICRO_LIMITS, port="loop://", signing_key=bytes(32)))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_runtime_never_sends_a_non_finite_command(bad: float) -> None:
    with RuntimeLink(LinkConfig(limits=MICRO_LIMITS, port="loop://")) as link:
        before = link.stats()
        with pytest.raises(CommandError, match="must be finite"):
            link.send_actuators(ActuatorCommand(1.0, bad, 0.0))
        after = link.stats()
    assert before.connected and after.link.frames_sent == before.link.frames_sent  # the heartbeat at connect only
    assert after.commands_sent == 0


def test_signing_key_file(tmp_path) -> None:  # type: ignore[no-untyped-def]
    good = tmp_path / "k"
    good.write_text("ab" * 32 + "\n")
    assert load_signing_key(good) == bytes([0xAB]) * 32
    (tmp_path / "short").write_text("ab" * 16)
    (tmp_path / "odd").write_text("a" * 63)  # hexadecimal, one digit short: a length error, not "not hexadecimal"
    (tmp_path / "text").write_text("not a key")
    with pytest.raises(SigningKeyError, match="wrong length: expected 64 hex digits, got 32"):
        load_signing_key(tmp_path / "short")
    with pytest.raises(SigningKeyError, match="wrong length: expected 64 hex digits, got 63"):
        load_signing_key(tmp_path / "odd")
    with pytest.raises(SigningKeyError, match="not hexadecimal"):
        load_signing_key(tmp_path / "text")
    with pytest.raises(SigningKeyError, match="cannot read"):
        load_signing_key(tmp_path / "missing")


def _heartbeat(ep: MavEndpoint) -> mavlink2.MAVLink_message:
    return ep.mav.heartbeat_encode(mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, 8, 0, 0, 4)


def test_signing_rejects_unsigned_wrong_key_and_replay_over_loop_port() -> None:
    key, other = bytes(range(32)), bytes(range(1, 33))
    with SerialPort("loop://") as port:
        rx = MavEndpoint(port, 1, 1, key)
        good, wrong, plain = MavEndpoint(port, 1, 191, key), MavEndpoint(port, 2, 191, other), MavEndpoint(port, 3, 191)
        assert good.send(_heartbeat(good))
        assert len(rx.receive(0.1)) == 1
        wrong.send(_heartbeat(wrong))
        plain.send(_heartbeat(plain))
        frame = bytes(_heartbeat(good).pack(good.mav))
        port.write(frame)
        assert len(rx.receive(0.1)) == 1
        port.write(frame)  # the same bytes again
        assert rx.receive(0.1) == []
        c = rx.counters
        assert (c.bad_signature, c.unsigned_rejected, c.replayed) == (1, 1, 1)


def test_bad_signature_from_the_future_does_not_lock_out_good_frames() -> None:
    """pymavlink stores the timestamp before it checks the signature; the endpoint undoes that."""
    key = bytes(range(32))
    with SerialPort("loop://") as port:
        rx, tx = MavEndpoint(port, 1, 1, key), MavEndpoint(port, 1, 191, key)
        forged = MavEndpoint(port, 1, 191, bytes(32))
        forged.mav.signing.timestamp += 10**9  # hours ahead, same stream (link id 0, 1/191)
        forged.send(_heartbeat(forged))
        assert rx.receive(0.1) == [] and rx.counters.bad_signature == 1
        tx.send(_heartbeat(tx))
        assert len(rx.receive(0.1)) == 1


def test_replay_is_rejected_after_a_reconnect() -> None:
    """A re-plugged port gets a fresh parser; the peers' stream timestamps must survive it."""
    key = bytes(range(32))
    with SerialPort("loop://") as port:
        rx, tx = MavEndpoint(port, 1, 1, key), MavEndpoint(port, 1, 191, key)
        frame = bytes(_heartbeat(tx).pack(tx.mav))
        port.write(frame)
        assert len(rx.receive(0.1)) == 1
        rx.reattach(port)
        port.write(frame)  # recorded before the reconnect, seconds old: within pymavlink's new-stream minute
        assert rx.receive(0.1) == [] and rx.counters.replayed == 1
        tx.send(_heartbeat(tx))
        assert len(rx.receive(0.1)) == 1


def test_signing_rejects_a_stale_timestamp_from_a_new_stream() -> None:
    """A stream first heard with a timestamp more than a minute behind ours is a replay (pymavlink's rule)."""
    key = bytes(range(32))
    with SerialPort("loop://") as port:
        rx, old = MavEndpoint(port, 1, 1, key), MavEndpoint(port, 1, 191, key)
        old.mav.signing.timestamp = signing_timestamp_now() - 120 * 100_000  # signed two minutes ago
        port.write(bytes(_heartbeat(old).pack(old.mav)))
        assert rx.receive(0.1) == [] and (rx.counters.replayed, rx.counters.bad_signature) == (1, 0)


def test_signing_state_file_round_trip_and_bad_files(tmp_path) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "board.signing"
    assert load_signing_state(path) is None  # first start: no file yet
    state = SigningState(123_456_789, {(0, 1, 191): 123_456_000, (2, 255, 190): 7})
    save_signing_state(path, state)
    assert load_signing_state(path) == state
    assert [p.name for p in tmp_path.iterdir()] == ["board.signing"]  # written beside, renamed: no temporary left
    bad_stream = '{"timestamp": 1, "streams": [{"link_id": 0, "system": 256, "component": 1, "timestamp": 1}]}'
    for bad in ("{", '{"timestamp": 1}', '{"timestamp": -1, "streams": []}', bad_stream):
        path.write_text(bad)
        with pytest.raises(SigningStateError, match="not a signing state file"):
            load_signing_state(path)


def test_signing_state_restored_refuses_a_frame_recorded_before_a_restart() -> None:
    """pymavlink takes a stream it has not heard as new and accepts it up to a minute behind its own timestamp, so a
    freshly started end accepts a recorded frame once; with the saved state restored it refuses it."""
    key = bytes(range(32))
    with SerialPort("loop://") as port:
        before, tx = MavEndpoint(port, 1, 1, key), MavEndpoint(port, 1, 191, key)
        frame = bytes(_heartbeat(tx).pack(tx.mav))
        port.write(frame)
        assert len(before.receive(0.1)) == 1
        saved = before.signing_state()
        assert saved.streams == {(0, 1, 191): tx.mav.signing.timestamp - 1}
        fresh = MavEndpoint(port, 1, 1, key)  # restarted, nothing kept: the replay gets through
        port.write(frame)
        assert len(fresh.receive(0.1)) == 1
        restarted = MavEndpoint(port, 1, 1, key)
        restarted.restore_signing_state(saved)
        port.write(frame)
        assert restarted.receive(0.1) == [] and restarted.counters.replayed == 1
        tx.send(_heartbeat(tx))  # the peer's next frame is newer: accepted
        assert len(restarted.receive(0.1)) == 1
        assert restarted.mav.signing.timestamp >= saved.timestamp


def test_sequence_gaps_count_as_loss_but_a_restarted_peer_does_not(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(endpoint_module, "SEQUENCE_RESTART_SILENCE_S", 0.2)
    with SerialPort("loop://") as port:
        rx, tx = MavEndpoint(port, 1, 1), MavEndpoint(port, 1, 191)
        for _ in range(40):
            tx.send(_heartbeat(tx))
        tx.mav.seq += 5  # five frames lost on the line
        tx.send(_heartbeat(tx))
        assert len(rx.receive(0.1)) == 41 and rx.counters.lost_frames == 5
        time.sleep(0.3)  # silence, then the peer restarts: a new sender numbering from 0
        restarted = MavEndpoint(port, 1, 191)
        for _ in range(3):
            restarted.send(_heartbeat(restarted))
        assert len(rx.receive(0.1)) == 3 and rx.counters.lost_frames == 5


def test_every_statustext_the_board_sends_fits_50_characters() -> None:
    """The board's texts are the constants and builders in board.py; every call that sends one uses them."""
    b = board_module
    texts = [b.NON_FINITE_TEXT, b.CLAMPED_TEXT, b.CLEARED_TEXT, b.PLANT_FAULT_TEXT, b.no_command_text(1e9),
             b.silent_text(600.0)]  # fmt: skip
    texts += [b.reject_text(reason, (255, 255)) for reason in RejectReason]
    for text in texts:
        assert len(statustext_bytes(text)) <= 50, text
    with pytest.raises(ValueError, match="51 characters"):
        statustext_bytes("x" * 51)
    known = {"NON_FINITE_TEXT", "CLAMPED_TEXT", "CLEARED_TEXT", "PLANT_FAULT_TEXT", "no_command_text",
             "silent_text", "reject_text", "text"}  # fmt: skip
    tree = ast.parse(Path(board_module.__file__).read_text())
    calls = [c for c in ast.walk(tree) if isinstance(c, ast.Call) and isinstance(c.func, ast.Attribute)
             and c.func.attr in ("_statustext", "_enter", "_failsafe")]  # fmt: skip
    assert len(calls) >= 8
    for call in calls:
        arg = call.args[0 if call.func.attr == "_failsafe" else 1]  # type: ignore[attr-defined]
        name = arg.func.id if isinstance(arg, ast.Call) else getattr(arg, "id", None)  # type: ignore[attr-defined]
        assert name in known, f"board.py line {call.lineno}: a STATUSTEXT not among the checked ones"


@pytest.mark.parametrize(("name", "value"), [("u_m_s", 1e39), ("accel_z_m_s2", -math.inf), ("pitch_rad", math.nan),
                                             ("depth_m", 1e37)])  # fmt: skip
def test_telemetry_outside_float32_is_flagged(name: str, value: float) -> None:
    assert out_of_wire_range(RECORD) == []
    assert out_of_wire_range(TelemetryRecord(**{**RECORD.__dict__, name: value})) == [name]


def test_simulator_plant_reads_gravity_at_rest() -> None:
    plant = SimulatorPlant(Simulator(MICRO_HYDRO, MICRO_LIMITS))
    plant.advance(ActuatorCommand(0.0, 0.0, 0.0), 0.5)
    rec = plant.sample(500)
    assert (rec.accel_x_m_s2, rec.accel_y_m_s2) == pytest.approx((0.0, 0.0), abs=1e-9)
    assert rec.accel_z_m_s2 == pytest.approx(-vehicle.GRAVITY_M_S2, abs=1e-9)
    assert rec.u_m_s == pytest.approx(0.0, abs=1e-12) and rec.time_boot_ms == 500


class _Sink:
    """Collects what the fault wrapper lets through."""

    def __init__(self) -> None:
        self.written: list[bytes] = []

    def read(self, max_wait_s: float) -> bytes:
        return b""

    def write(self, data: bytes) -> bool:
        self.written.append(data)
        return True

    def close(self) -> None:
        """Nothing to release: the sink only records what was written."""


def test_fault_wrapper_injects_at_the_set_rates() -> None:
    sink = _Sink()
    port = FaultyPort(sink, FaultConfig(byte_flip_rate=0.05, drop_rate=0.2, truncate_rate=0.1, seed=1))
    frame = bytes(np.arange(40, dtype=np.uint8))
    for _ in range(500):
        port.write(frame)
    assert 70 < port.frames_dropped < 130 and len(sink.written) == 500 - port.frames_dropped
    assert 25 < port.frames_truncated < 75
    assert sum(len(w) < 40 for w in sink.written) == port.frames_truncated
    flipped = sum(bin(a ^ b).count("1") for w in sink.written for a, b in zip(w, frame, strict=False))
    assert flipped == port.bytes_flipped_tx and 0.03 < flipped / sum(map(len, sink.written)) < 0.07


def test_firmware_bridge_imports_only_its_own_layer() -> None:
    """Beyond the standard library: pymavlink (and its fastcrc), pyserial, numpy and the core below it
    (runtime.core: the vehicle and its actuators); never the daemon's runtime, tools, export."""
    code = (
        "import json, sys, firmware_bridge.board, firmware_bridge.link, firmware_bridge.sensors; "
        "print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] not in sys.stdlib_module_names)))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    modules = [m for m in json.loads(out.stdout) if not m.startswith("_")]  # _-names: site and editable-install hooks
    tops = {m.split(".")[0] for m in modules}
    assert "firmware_bridge" in tops
    assert tops <= {"firmware_bridge", "runtime", "pymavlink", "fastcrc", "serial", "numpy"}, tops
    ours = [m for m in modules if m.split(".")[0] == "runtime"]
    assert ours and all(m in ("runtime", "runtime.core") or m.startswith("runtime.core.") for m in ours), ours
