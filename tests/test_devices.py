"""Emulated devices: drives (limit, lag, NMT, watchdog), encoder + PLL, gyro, pose sensor."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from drivers.protocol import ErrorBits, ImuStatus, NmtCommand, NodeId, NodeState
from drivers.robot import DriveSpec, EncoderSpec, GyroSpec, PoseSensorSpec
from plant_emulator.devices import (
    EXACT_FIX_QUALITY,
    Event,
    Gyro,
    MotorDrive,
    NodeStateMachine,
    PoseFix,
    PoseSensor,
    WheelEncoder,
)

DT = 0.25e-3  # substep [s]


NO_LAG = DriveSpec(torque_lag_s=0.0, watchdog_s=0.05)  # the tests count a 50 ms watchdog


def armed_drive(spec: DriveSpec = NO_LAG) -> tuple[MotorDrive, list[Event]]:
    events: list[Event] = []
    drive = MotorDrive(NodeId.DRIVE_LEFT, spec, events)
    drive.nmt(NmtCommand.ARM, 0.0)
    return drive, events


def run(drive: MotorDrive, t0: float, n: int) -> float:
    """Run ``n`` substeps from ``t0``; return the end time [s]."""
    for i in range(n):
        drive.update(t0 + i * DT, DT)
    return t0 + n * DT


# --- motor drive ---------------------------------------------------------------------------


def test_drive_applies_no_torque_until_armed() -> None:
    events: list[Event] = []
    drive = MotorDrive(NodeId.DRIVE_LEFT, DriveSpec(torque_lag_s=0.0), events)
    drive.command(2.0, True, 1, 0.0)
    assert drive.update(0.0, DT) == 0.0
    drive.nmt(NmtCommand.ARM, 0.0)
    assert drive.update(0.0, DT) == 0.0  # the command before arming is not held
    drive.command(2.0, True, 2, 0.0)
    assert drive.update(0.0, DT) == 2.0
    assert ("INFO", "drive_left.state", "DISARMED -> ARMED (NMT ARM)") in events


def test_drive_clamps_commands_to_the_torque_limit() -> None:
    drive, events = armed_drive()
    for seq, torque in enumerate([9.0, 12.0, -30.0], start=1):
        drive.command(torque, True, seq, 0.0)
        assert drive.update(0.0, DT) == math.copysign(5.0, torque)
    assert drive.node.report()[2] & ErrorBits.TORQUE_LIMITED
    assert not drive.node.report()[2] & ErrorBits.TORQUE_LIMITED  # read-to-clear
    clamp_events = [e for e in events if e[1] == "drive_left.torque_limited"]
    assert len(clamp_events) == 1 and clamp_events[0][0] == "WARNING"  # on onset only


def test_drive_torque_lag_is_first_order() -> None:
    lag = 0.002
    drive, _ = armed_drive(DriveSpec(torque_lag_s=lag))
    drive.command(4.0, True, 1, 0.0)
    for n in range(1, 41):
        torque = drive.update((n - 1) * DT, DT)
        assert torque == pytest.approx(4.0 * (1.0 - math.exp(-n * DT / lag)), rel=1e-12)
    assert drive.torque_Nm == pytest.approx(4.0 * (1.0 - math.exp(-5.0)), rel=1e-12)


def test_disable_flag_zeroes_torque_while_armed() -> None:
    drive, events = armed_drive()
    drive.command(3.0, True, 1, 0.0)
    assert drive.update(0.0, DT) == 3.0
    drive.command(3.0, False, 2, 0.0)
    assert drive.update(DT, DT) == 0.0
    assert drive.node.state == NodeState.ARMED
    assert [e[2] for e in events if e[1] == "drive_left.enable"] == [
        "torque enabled by command seq 1", "torque disabled by command seq 2"]


def test_watchdog_faults_a_silent_armed_drive_and_needs_clear_then_arm() -> None:
    drive, events = armed_drive()
    drive.command(2.0, True, 1, 0.0)
    t = run(drive, 0.0, 200)  # last check at 49.75 ms: still alive
    assert drive.node.state == NodeState.ARMED and drive.torque_Nm == 2.0
    drive.update(t, DT)  # 50 ms without a command
    assert drive.node.state == NodeState.FAULT and drive.torque_Nm == 0.0
    assert drive.node.report()[1:] == (NodeState.FAULT, ErrorBits.WATCHDOG)
    assert ("ERROR", "drive_left.watchdog") in [e[:2] for e in events]

    drive.command(2.0, True, 2, t)
    assert drive.update(t, DT) == 0.0  # commands do not revive it
    drive.nmt(NmtCommand.ARM, t)
    assert drive.node.state == NodeState.FAULT  # ARM refused
    assert events[-1][:2] == ("WARNING", "drive_left.nmt")
    drive.nmt(NmtCommand.CLEAR_FAULTS, t)
    assert drive.node.report()[1:] == (NodeState.DISARMED, 0)
    drive.nmt(NmtCommand.ARM, t)
    drive.command(1.0, True, 3, t)
    assert drive.update(t, DT) == 1.0


def test_watchdog_is_fed_only_by_valid_commands() -> None:
    drive, _ = armed_drive()
    drive.command(1.0, True, 10, 0.0)
    i = 0
    while drive.node.state == NodeState.ARMED and i < 1000:
        if i % 40 == 39:  # every 10 ms a stale or a non-finite command
            k = i // 40
            if k % 2:
                drive.command(1.0, True, 10 - k % 3, i * DT)  # not after seq 10
            else:
                drive.command(math.nan, True, 11 + k, i * DT)
        i += 1
        drive.update(i * DT, DT)
    assert drive.node.state == NodeState.FAULT
    assert i * DT == pytest.approx(0.05)
    bits = drive.node.report()[2]
    assert bits & ErrorBits.STALE_COMMAND and bits & ErrorBits.BAD_COMMAND


def test_valid_commands_keep_the_watchdog_quiet() -> None:
    drive, _ = armed_drive()
    t = 0.0
    for seq in range(1, 21):  # a command every 40 ms for 0.8 s
        drive.command(1.0, True, seq, t)
        t = run(drive, t, 160)
    assert drive.node.state == NodeState.ARMED and drive.torque_Nm == 1.0


def test_seq_order_wraps_at_16_bits() -> None:
    drive, _ = armed_drive()
    drive.command(1.0, True, 65535, 0.0)
    drive.command(2.0, True, 0, 0.0)  # after 65535
    assert drive.update(0.0, DT) == 2.0
    drive.command(3.0, True, 65534, 0.0)  # before 0: stale
    assert drive.update(0.0, DT) == 2.0
    assert drive.node.report()[2] == ErrorBits.STALE_COMMAND


def test_rearmed_drive_accepts_a_restarted_seq() -> None:
    drive, _ = armed_drive()
    drive.command(1.0, True, 30000, 0.0)
    drive.nmt(NmtCommand.DISARM, 0.0)
    drive.nmt(NmtCommand.ARM, 0.0)
    drive.command(2.0, True, 0, 0.0)  # a restarted controller counts from 0 again
    assert drive.update(0.0, DT) == 2.0


def test_estop_latches_until_clear_faults() -> None:
    drive, events = armed_drive()
    drive.command(2.0, True, 1, 0.0)
    drive.update(0.0, DT)
    drive.estop(1, 1)
    assert drive.torque_Nm == 0.0
    for command in (NmtCommand.ARM, NmtCommand.DISARM):
        drive.nmt(command, 0.0)
        assert drive.node.state == NodeState.ESTOP
    drive.command(2.0, True, 2, 0.0)
    assert run(drive, 0.0, 400) == 0.1 and drive.torque_Nm == 0.0  # no watchdog fault either
    assert drive.node.report()[1:] == (NodeState.ESTOP, ErrorBits.ESTOP)
    drive.nmt(NmtCommand.CLEAR_FAULTS, 0.1)
    assert drive.node.report()[1:] == (NodeState.DISARMED, 0)
    assert ("ERROR", "drive_left.state", "ARMED -> ESTOP (E-stop from node 1: USER)") in events


def test_unknown_nmt_command_is_logged_and_ignored() -> None:
    events: list[Event] = []
    node = NodeStateMachine(NodeId.IMU, events)
    node.nmt(99)
    assert node.state == NodeState.DISARMED
    assert events == [("WARNING", "imu.nmt", "unknown NMT command 99 ignored")]


# --- encoder -------------------------------------------------------------------------------


@pytest.mark.parametrize("phi, counts", [(0.0, 0), (2 * math.pi, 16384), (-1e-9, -1),
                                         (math.pi / 8192 * 0.999, 0), (1.0, 2607)])
def test_encoder_counts_are_the_floor_of_the_angle(phi: float, counts: int) -> None:
    assert WheelEncoder(EncoderSpec()).read(phi, 0.0)[0] == counts


def test_exact_encoder_rounds_and_reports_true_speed() -> None:
    encoder = WheelEncoder(EncoderSpec(), exact=True)
    assert encoder.read(-1e-9, 3.25) == (0, 3.25)


def pll_run(encoder: WheelEncoder, speed: float, n: int, phi0: float = 0.0) -> np.ndarray:
    velocities = []
    for i in range(n):
        a, b = phi0 + speed * i * DT, phi0 + speed * (i + 1) * DT
        encoder.update(a, b, DT)
        velocities.append(encoder.read(b, speed)[1])
    return np.array(velocities)


def test_pll_tracks_constant_speed() -> None:
    encoder = WheelEncoder(EncoderSpec())
    velocities = pll_run(encoder, 5.0, 2000)  # 0.5 s
    assert abs(velocities[1000:].mean() - 5.0) < 1e-3
    assert np.max(np.abs(velocities[1000:] - 5.0)) < 0.1  # count quantisation x bandwidth


def test_pll_settles_within_its_bandwidth() -> None:
    encoder = WheelEncoder(EncoderSpec(pll_bandwidth_rad_s=1000.0))
    velocities = pll_run(encoder, 10.0, 80)  # 20 ms
    assert velocities[3] < 8.0  # not instantaneous ...
    assert np.all(np.abs(velocities[60:] - 10.0) < 0.1)  # ... settled within 15 ms


def test_pll_snaps_to_zero_at_standstill() -> None:
    encoder = WheelEncoder(EncoderSpec())
    encoder.reset(1.0, 0.0)
    assert np.all(pll_run(encoder, 0.0, 400, phi0=1.0) == 0.0)


def test_pll_is_stable_for_long_substeps() -> None:
    encoder = WheelEncoder(EncoderSpec())
    for i in range(100):  # 10 ms substeps (100 Hz control, 1 substep): kp dt = 20
        encoder.update(3.0 * i * 0.01, 3.0 * (i + 1) * 0.01, 0.01)
    assert encoder.read(3.0, 3.0)[1] == pytest.approx(3.0, abs=0.05)


# --- gyro ----------------------------------------------------------------------------------


def quiet_gyro(**changes: float) -> GyroSpec:
    return dataclasses.replace(GyroSpec(noise_density=0.0, bias_random_walk=0.0,
                                        bias_initial=0.0, resolution=0.0), **changes)


def test_gyro_saturates_with_status_flag() -> None:
    events: list[Event] = []
    gyro = Gyro(quiet_gyro(), 1e-3, np.random.default_rng(0), events)
    assert gyro.read(-10.0) == (-8.0, ImuStatus.SATURATED)
    assert gyro.read(7.9) == (7.9, 0)
    assert gyro.node.report()[2] == ErrorBits.SENSOR_FAULT
    assert gyro.node.report()[2] == 0
    assert [e[:2] for e in events] == [("WARNING", "imu.saturated")]


def test_gyro_quantises_to_its_resolution() -> None:
    gyro = Gyro(quiet_gyro(resolution=2.5e-4), 1e-3, np.random.default_rng(0), [])
    assert gyro.read(0.10012)[0] == pytest.approx(0.1000, abs=1e-15)
    assert gyro.read(0.10013)[0] == pytest.approx(0.10025, abs=1e-15)


def test_gyro_white_noise_follows_the_density_at_the_sample_rate() -> None:
    gyro = Gyro(quiet_gyro(noise_density=1e-3), 1e-3, np.random.default_rng(4), [])
    rates = np.array([gyro.read(0.5)[0] for _ in range(20000)])
    assert rates.mean() == pytest.approx(0.5, abs=5 * 1e-3 * math.sqrt(1e3 / 20000))
    assert rates.std() == pytest.approx(1e-3 * math.sqrt(1e3), rel=0.03)


def test_gyro_bias_random_walk_grows_with_sqrt_time() -> None:
    walks = []
    for seed in range(200):
        gyro = Gyro(quiet_gyro(bias_random_walk=1e-3), 1e-3, np.random.default_rng(seed), [])
        for _ in range(400):
            gyro.walk(DT)  # 0.1 s
        walks.append(gyro.read(0.0)[0])
    assert np.std(walks) == pytest.approx(1e-3 * math.sqrt(0.1), rel=0.15)


def test_gyro_initial_bias_is_drawn_from_the_seed() -> None:
    biases = [Gyro(GyroSpec(), 1e-3, np.random.default_rng(s), []).bias for s in (1, 1, 2)]
    assert biases[0] == biases[1] != biases[2]
    assert Gyro(GyroSpec(), 1e-3, np.random.default_rng(1), [], exact=True).read(9.0) == (9.0, 0)


# --- pose sensor ---------------------------------------------------------------------------


def exact_spec(**changes: float) -> PoseSensorSpec:
    return dataclasses.replace(PoseSensorSpec(), **changes)


def collect(sensor: PoseSensor, seconds: float,
            period_s: float = 1e-3) -> list[tuple[int, PoseFix]]:
    """Sample every period for ``seconds``; return (release seq, fix) pairs."""
    released = []
    for seq in range(round(seconds / period_s) + 1):
        pose = (0.01 * seq, -0.02 * seq, 0.004 * seq)
        released += [(seq, fix) for fix in sensor.sample(seq * period_s, seq, pose)]
    return released


def test_pose_fixes_come_at_the_rate_and_after_the_latency() -> None:
    sensor = PoseSensor(exact_spec(latency_s=0.03), np.random.default_rng(0), [], exact=True)
    released = collect(sensor, 1.0)
    assert [fix.sample_seq for _, fix in released] == list(range(0, 971, 50))
    assert all(seq == fix.sample_seq + 30 for seq, fix in released)
    _, fix = released[3]
    assert (fix.x, fix.y, fix.quality) == (1.5, -3.0, EXACT_FIX_QUALITY)
    assert fix.theta == pytest.approx(0.6)


def test_zero_latency_fix_is_released_on_its_own_sync() -> None:
    sensor = PoseSensor(exact_spec(latency_s=0.0), np.random.default_rng(0), [], exact=True)
    assert [(seq, fix.sample_seq) for seq, fix in collect(sensor, 0.1)] == [(0, 0), (50, 50),
                                                                          (100, 100)]


def test_pose_heading_is_wrapped() -> None:
    sensor = PoseSensor(exact_spec(latency_s=0.0), np.random.default_rng(0), [], exact=True)
    assert sensor.sample(0.0, 0, (0.0, 0.0, 3 * math.pi / 2))[0].theta == pytest.approx(
        -math.pi / 2)


def test_pose_dropouts_follow_their_probability_and_the_seed() -> None:
    def sample_seqs(seed: int) -> list[int]:
        sensor = PoseSensor(exact_spec(dropout_prob=0.3), np.random.default_rng(seed), [])
        return [fix.sample_seq for _, fix in collect(sensor, 50.0, period_s=0.01)]

    kept = sample_seqs(8)
    assert kept == sample_seqs(8) != sample_seqs(9)
    assert len(kept) == pytest.approx(0.7 * 1001, abs=4 * math.sqrt(1001 * 0.21))


def test_pose_noise_and_outliers_have_their_sizes() -> None:
    sensor = PoseSensor(exact_spec(latency_s=0.0, dropout_prob=0.0, outlier_prob=0.0),
                        np.random.default_rng(5), [])
    errors = np.array([(f.x - 0.0, f.theta - 0.0) for f in
                       (sensor.sample(k / 20, k, (0.0, 0.0, 0.0))[0] for k in range(4000))])
    assert errors[:, 0].std() == pytest.approx(0.01, rel=0.05)
    assert errors[:, 1].std() == pytest.approx(0.0087, rel=0.05)
    jumpy = PoseSensor(exact_spec(latency_s=0.0, dropout_prob=0.0, outlier_prob=1.0,
                                  sigma_xy_m=0.0), np.random.default_rng(5), [])
    fix = jumpy.sample(0.0, 0, (1.0, 2.0, 0.0))[0]
    assert math.hypot(fix.x - 1.0, fix.y - 2.0) == pytest.approx(0.5)
