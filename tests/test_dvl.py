"""The dvl sensor profile: the DVL model (firmware_bridge.sensors.Dvl), LOCAL_POSITION_NED on the wire and back in
the body frame, the board sending it over a pty, and `auv-datagen --profile dvl` drawing from the same DVL."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from export.evaluation import noise_levels
from export.training import trajectories
from firmware_bridge.budget import line_bytes_per_s, link_budget
from firmware_bridge.messages import (
    DVL_HOLD_S,
    SensorProfile,
    TelemetryAssembler,
    TelemetryRecord,
    body_to_ned_rotation,
    encode_telemetry,
)
from firmware_bridge.sensors import Dvl, DvlConfig, NoiseConfig, SensorModel
from runtime.core.kinematics import rotation_body_to_ned
from runtime.disturbance import sensor_noise
from tests.board_fixtures import RawClient, running_board
from tests.vehicles import MICRO
from tools.datagen import GeneratorConfig, generate

TRUTH = TelemetryRecord(
    time_boot_ms=0, roll_rad=0.1, pitch_rad=-0.2, yaw_rad=2.0, roll_rate_rad_s=0.01, pitch_rate_rad_s=-0.02,
    yaw_rate_rad_s=0.03, depth_m=6.0, accel_x_m_s2=0.3, accel_y_m_s2=-0.1, accel_z_m_s2=-9.7, north_m=12.0,
    east_m=-3.0, down_m=6.0, u_m_s=1.3, v_m_s=0.05, w_m_s=-0.02,
)  # fmt: skip


def test_the_links_rotation_is_the_runtimes_kinematics() -> None:
    """firmware_bridge may not import runtime: its copy of T1 (eq 5) is held equal to runtime.core.kinematics'."""
    att = np.random.default_rng(0).uniform(-3.0, 3.0, size=(200, 3))
    np.testing.assert_allclose(body_to_ned_rotation(att), rotation_body_to_ned(att), atol=1e-14)


def read_many(config: DvlConfig, n_readings: int, v: np.ndarray, depth: float = 5.0, yaw: float = 0.0,
              n: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    dvl = Dvl(config, n=n)
    out = [dvl.read(k * config.period_s, np.tile(v, (n, 1)), np.full(n, depth), np.tile([0.0, 0.0, yaw], (n, 1)))
           for k in range(n_readings)]  # fmt: skip
    return tuple(np.stack([o[i] for o in out]) for i in range(3))  # type: ignore[return-value]


def test_dvl_noise_bias_dropouts_and_surface_blank() -> None:
    v = np.array([1.5, 0.1, -0.05])
    measured, valid, _ = read_many(DvlConfig(noise_m_s=0.01, seed=4), 4000, v)
    assert valid.all()
    np.testing.assert_allclose((measured[:, 0] - v).std(0), 0.01, rtol=0.05)
    np.testing.assert_allclose((measured[:, 0] - v).mean(0), 0.0, atol=1e-3)
    again, _, _ = read_many(DvlConfig(noise_m_s=0.01, seed=4), 4000, v)
    np.testing.assert_array_equal(again, measured)  # seeded
    biased, _, _ = read_many(DvlConfig(noise_m_s=0.0, bias_m_s=0.05, seed=1), 50, v, n=300)
    offsets = biased - v
    assert np.ptp(offsets, axis=0).max() < 1e-12  # one bias per run, constant over it ...
    np.testing.assert_allclose(offsets[0].std(0), 0.05, rtol=0.15)  # ... of σ 0.05 over runs
    # dropouts: 2 a minute of 3 s on average: about 2 · 3 / 60 = 9 % of the readings lost, in spells
    _, valid, _ = read_many(DvlConfig(dropouts_per_min=2.0, seed=2), 30000, v)
    lost = 1.0 - valid.mean()
    assert 0.06 < lost < 0.12, lost
    starts = int((np.diff(valid[:, 0].astype(int)) == -1).sum())
    assert abs(starts - 2.0 * 30000 * 0.2 / 60) < 0.3 * 200  # about 200 dropouts in 100 minutes
    _, valid, _ = read_many(DvlConfig(surface_blank_m=0.5), 20, v, depth=0.4)
    assert not valid.any()
    with pytest.raises(ValueError, match=r"DvlConfig.rate_hz=0.0: must be in \[0.1, 100\]"):
        DvlConfig(rate_hz=0.0)


def test_dead_reckoning_integrates_the_velocity_in_ned_and_drifts_through_a_dropout() -> None:
    v = np.array([2.0, 0.0, 0.0])
    _, _, pos = read_many(DvlConfig(noise_m_s=0.0), 51, v, yaw=math.pi / 2)  # heading east, 10 s
    np.testing.assert_allclose(pos[-1, 0], [0.0, 20.0], atol=1e-9)
    dvl = Dvl(DvlConfig(noise_m_s=0.0, surface_blank_m=1.0))
    dvl.read(0.0, v[None], np.array([5.0]), np.zeros((1, 3)))
    dvl.read(1.0, np.zeros((1, 3)), np.array([0.5]), np.zeros((1, 3)))  # blanked: the last velocity holds
    _, _, pos = dvl.read(2.0, np.zeros((1, 3)), np.array([5.0]), np.zeros((1, 3)))
    np.testing.assert_allclose(pos[0], [4.0, 0.0], atol=1e-12)


def wire(records: list[TelemetryRecord]) -> list[TelemetryRecord]:
    tx, rx = mavlink2.MAVLink(None, 1, 1), mavlink2.MAVLink(None, 1, 191)
    assembler = TelemetryAssembler()
    assembler.profile = SensorProfile.DVL
    out = []
    for record in records:
        for msg in encode_telemetry(tx, record, SensorProfile.DVL):
            for parsed in rx.parse_buffer(msg.pack(tx)) or []:
                if (got := assembler.add(parsed)) is not None:
                    out.append(got)
    return out


def test_local_position_ned_at_the_dvl_rate_and_back_in_the_body_frame() -> None:
    model = SensorModel(SensorProfile.DVL, NoiseConfig(seed=1), DvlConfig(seed=1))
    measured = [model.measure(replace(TRUTH, time_boot_ms=50 * k)) for k in range(40)]  # 2 s at 20 Hz
    readings = [m for m in measured if m.u_m_s is not None]
    assert [m.time_boot_ms for m in readings] == list(range(0, 2000, 200))  # 5 Hz: every 4th set
    tx = mavlink2.MAVLink(None, 1, 1)
    kinds = [msg.get_type() for msg in encode_telemetry(tx, readings[0], SensorProfile.DVL)]
    assert kinds[0] == "LOCAL_POSITION_NED" and "ODOMETRY" not in kinds  # first: the set's last message completes it
    assert "LOCAL_POSITION_NED" not in [msg.get_type() for msg in encode_telemetry(tx, measured[1], SensorProfile.DVL)]
    got = wire(measured)
    assert len(got) == 40
    for record in got:  # every record carries the latest reading (held between readings), in the body frame
        reading = readings[record.time_boot_ms // 200]
        assert (record.u_m_s, record.v_m_s, record.w_m_s) == pytest.approx(
            (reading.u_m_s, reading.v_m_s, reading.w_m_s), abs=1e-6)
        assert record.down_m == pytest.approx(record.depth_m, abs=1e-6)
    assert abs(got[0].u_m_s - TRUTH.u_m_s) < 0.05  # type: ignore[operator]
    # a reading older than DVL_HOLD_S stands for nothing: NaN, which the runtime does not act on
    late = replace(measured[4], time_boot_ms=measured[0].time_boot_ms + round(1000 * DVL_HOLD_S) + 50, u_m_s=None)
    stale = wire([measured[0], late])[-1]
    assert math.isnan(stale.u_m_s) and math.isnan(stale.north_m)  # type: ignore[arg-type]


def test_the_board_sends_the_dvl_profile_over_a_pty(tmp_path: Path) -> None:
    truth = tmp_path / "truth.csv"
    with running_board("--profile", "dvl", "--speed", "5", "--initial-depth", "10", "--initial-speed", "1.0",
                       "--initial-thrust", "15", "--dvl-rate", "4", "--truth-log", str(truth)) as board:  # fmt: skip
        with RawClient(board.path) as client:
            client.heartbeat()
            msgs = client.receive(2.0, {"ATTITUDE", "LOCAL_POSITION_NED", "ODOMETRY", "HEARTBEAT"})
        board.stop()
    kinds = [m.get_type() for m in msgs]
    assert "ODOMETRY" not in kinds
    assert [m.custom_mode for m in msgs if m.get_type() == "HEARTBEAT"][0] == SensorProfile.DVL.value
    lpn = [m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"]
    n_att = kinds.count("ATTITUDE")
    assert n_att > 20 and abs(len(lpn) / n_att - 4 / 20) < 0.05  # 4 Hz against 20 Hz telemetry
    # against the plant's true state at the same board time: the DVL's velocity (1 cm/s noise) turned into NED with
    # the INS attitude (0.2-0.5° noise), the depth from the pressure gauge
    true = np.loadtxt(truth, delimiter=",", skiprows=1, ndmin=2)
    rows = {round(1000 * t): r for t, r in zip(true[:, 0], true, strict=True)}
    checked = 0
    for m in lpn:
        r = rows.get(m.time_boot_ms)
        if r is None:
            continue
        v_ned = body_to_ned_rotation(r[4:7]) @ r[7:10]
        np.testing.assert_allclose([m.vx, m.vy, m.vz], v_ned, atol=0.06)
        assert m.z == pytest.approx(r[3], abs=0.1)
        checked += 1
    assert checked >= len(lpn) - 1 and checked > 5


def test_the_dvl_budget_adds_its_messages_at_its_rate() -> None:
    rows = {r.message: r for r in link_budget(SensorProfile.DVL, signed=False)}
    assert rows["LOCAL_POSITION_NED"].per_s == 5.0 and "ODOMETRY" not in rows
    board = sum(r.bytes_per_s for r in rows.values() if r.direction == "board -> runtime")
    assert board / line_bytes_per_s(115200) < 0.40  # at 5 Hz a DVL adds 2 % of the line to the field profile's


def test_datagen_dvl_profile_draws_the_boards_dvl() -> None:
    cfg = replace(GeneratorConfig.default("dvl"), n_trajectories=4, n_train=2, n_val=1, duration_s=60.0)
    ds = generate(cfg, MICRO)
    assert ds.profile == "dvl" and {"eta_true", "nu_true", "eta", "nu", "nu_dot"} <= set(ds.arrays)
    err = ds["nu"][..., :3] - ds["nu_true"][..., :3]
    # 1 cm/s per reading, 5 readings in the fit's window: about 0.45 cm/s; what noise_levels gives the loss floor
    sigma = noise_levels(ds.header)["u"]
    assert sigma == pytest.approx(0.01 / math.sqrt(5))
    np.testing.assert_allclose(np.sqrt((err**2).mean((0, 1))), sigma, rtol=0.2)
    angle_err = np.angle(np.exp(1j * (ds["eta"][..., 3:] - ds["eta_true"][..., 3:])))
    assert np.abs(angle_err).max() < math.radians(3.0)
    drift = np.abs(ds["eta"][:, -1, :2] - ds["eta_true"][:, -1, :2]).max()
    assert 0.0 < drift < 2.0  # dead reckoning over 60 s
    tr = trajectories(ds, "test", "6dof")
    assert tr.x_true is not None and tr.x.shape == tr.x_true.shape
    header = {"profile": "dvl", "generator": ds.header["generator"]}
    assert sensor_noise(header, "6dof") == (0.01,) * 3 + (cfg.gyro_noise_rad_s,) * 3
    # the same seed, the same data: the board's --seed, datagen's --seed
    again = generate(cfg, MICRO)
    np.testing.assert_array_equal(again["nu"], ds["nu"])
