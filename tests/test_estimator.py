"""Tests of controller.estimator.PoseEKF on seeded synthetic runs.

The truth is plant_emulator.dynamics.ReducedAppellModel (nominal robot) driven by wheel
torques from a wheel-speed P loop that follows a (v, omega) profile. Sensors are simulated
here from the specs in drivers/robot.py: encoders floored to counts (as the plant emulator's)
whose wheels slip at :data:`SLIP_VARIANCE_PER_RAD` (a real robot's; 0 in the runs that mimic
the emulator), a gyro with white noise, bias random walk, quantisation and range, and pose
fixes at 20 Hz with noise, latency, dropouts and outliers. The filter is told the same slip.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter
from scipy.stats import chi2

from controller.estimator import (
    UNMODELLED_VARIANCE_PER_S,
    Estimate,
    PoseEKF,
    PoseFix,
    pose_residual,
    update_gyro_joseph,
    update_pose_joseph,
    wrap_angle,
)
from drivers.robot import DriveSpec, EncoderSpec, GyroSpec, PoseSensorSpec, RobotParams
from plant_emulator.dynamics import ReducedAppellModel, midpoint_pose, state_from_midpoint

PERIOD_S = 1.0e-3
ROBOT = RobotParams()
ENCODER = EncoderSpec()
GYRO = GyroSpec()
POSE = PoseSensorSpec()
SPEED_GAIN_NMS = 5.0  # wheel-speed P gain of the test's driver loop [N m s/rad]
#: Simulated random wheel slip [rad²/rad]: 2 mm per metre rolled, rubber on a hard floor.
SLIP_VARIANCE_PER_RAD = 4.0e-5

Profile = Callable[[float], tuple[float, float]]


def wavy_profile(t: float) -> tuple[float, float]:
    """Forward speed [m/s] and yaw rate [rad/s] of a meandering drive with stops of turning."""
    return 0.5 + 0.3 * math.sin(0.4 * t), 0.8 * math.sin(0.25 * t)


def circle_profile(t: float) -> tuple[float, float]:
    """A circle of radius 0.5 m at 0.5 m/s: the heading passes ±pi every 6.3 s."""
    return 0.5, 1.0


@dataclass
class SimRun:
    """One simulated run: truth and the sensor data the controller receives, per cycle."""

    truth: np.ndarray  # (n, 3) axle midpoint x, y [m], unwrapped theta [rad] at seq = index
    wheels: list[tuple[float, float] | None]
    gyro: list[float | None]
    arrivals: list[list[PoseFix]]  # fixes that arrive at each cycle
    gyro_bias: list[float] = field(default_factory=list)  # true gyro bias [rad/s]
    outlier_sample_seqs: list[int] = field(default_factory=list)


def simulate(
    seed: int,
    duration_s: float,
    profile: Profile = wavy_profile,
    *,
    pose: PoseSensorSpec = POSE,
    blackout_s: tuple[float, float] | None = None,
    outlier_at_s: float | None = None,
    theta0: float = 0.3,
    slip_variance_per_rad: float = SLIP_VARIANCE_PER_RAD,
) -> SimRun:
    """Simulate the robot and its sensors (see the module docstring); deterministic per seed."""
    rng = np.random.default_rng(seed)
    model = ReducedAppellModel(ROBOT)
    limit = DriveSpec().torque_limit_Nm
    q = ENCODER.rad_per_count
    n = round(duration_s / PERIOD_S)
    fix_every = round(1.0 / (pose.rate_hz * PERIOD_S))
    latency = round(pose.latency_s / PERIOD_S)
    state = state_from_midpoint(0.2, -0.1, theta0, ROBOT)
    slip = np.zeros(2)
    bias = rng.normal(0.0, GYRO.bias_initial)
    truth = np.empty((n, 3))
    run = SimRun(truth, [], [], [[] for _ in range(n)])
    last_phi = np.array(state[3:5])
    for k in range(n):
        t = k * PERIOD_S
        if k > 0:
            v_ref, w_ref = profile(t)
            phi1_dot, theta_dot = state[5], state[6]
            phi2_dot = phi1_dot + 2.0 * ROBOT.b / ROBOT.r * theta_dot
            ref1 = (v_ref - ROBOT.b * w_ref) / ROBOT.r
            ref2 = (v_ref + ROBOT.b * w_ref) / ROBOT.r
            u = [
                float(np.clip(SPEED_GAIN_NMS * (ref1 - phi1_dot), -limit, limit)),
                float(np.clip(SPEED_GAIN_NMS * (ref2 - phi2_dot), -limit, limit)),
            ]
            state = model.rk4_step(t - PERIOD_S, state, u, PERIOD_S)
        truth[k] = midpoint_pose(state, ROBOT)
        phi = np.array(state[3:5])
        slip += rng.normal(0.0, 1.0, 2) * np.sqrt(
            slip_variance_per_rad * np.abs(phi - last_phi)
            + UNMODELLED_VARIANCE_PER_S * PERIOD_S
        )
        last_phi = phi
        counts = np.floor((phi + slip) / q)
        run.wheels.append((float(counts[0] * q), float(counts[1] * q)))
        bias += rng.normal(0.0, GYRO.bias_random_walk * math.sqrt(PERIOD_S))
        run.gyro_bias.append(bias)
        rate = state[6] + bias + rng.normal(0.0, GYRO.noise_density / math.sqrt(PERIOD_S))
        rate = round(rate / GYRO.resolution) * GYRO.resolution
        run.gyro.append(float(np.clip(rate, -GYRO.range_rad_s, GYRO.range_rad_s)))
        if k % fix_every != 0 or k + latency >= n:
            rng.normal(size=3)  # keep the random stream independent of the schedule
            continue
        noise = rng.normal(0.0, 1.0, 3) * (pose.sigma_xy_m, pose.sigma_xy_m, pose.sigma_theta_rad)
        x, y, theta = truth[k] + noise
        dropped = rng.random() < pose.dropout_prob
        if blackout_s is not None and blackout_s[0] <= t < blackout_s[1]:
            dropped = True
        outlier = rng.random() < pose.outlier_prob
        if outlier_at_s is not None and abs(t - outlier_at_s) < 0.5 * fix_every * PERIOD_S:
            outlier = True
        if dropped:
            continue
        if outlier:
            direction = rng.uniform(0.0, math.tau)
            x += pose.outlier_m * math.cos(direction)
            y += pose.outlier_m * math.sin(direction)
            run.outlier_sample_seqs.append(k)
        run.arrivals[k + latency].append(PoseFix(x, y, wrap_angle(theta), 1, k))
    return run


def run_filter(
    run: SimRun, ekf: PoseEKF | None = None, *, fixes_as_current: bool = False
) -> list[Estimate]:
    """Feed a simulated run to a filter (default: the derived one), return every estimate."""
    ekf = ekf if ekf is not None else make_ekf()
    estimates = []
    for k, (wheels, rate, arrivals) in enumerate(zip(run.wheels, run.gyro, run.arrivals)):
        if fixes_as_current:
            arrivals = [PoseFix(f.x, f.y, f.theta, f.quality, k) for f in arrivals]
        estimates.append(ekf.step(k, wheels, rate, arrivals))
    return estimates


def make_ekf(**kwargs: float) -> PoseEKF:
    """Return the filter of the simulated robot (slip :data:`SLIP_VARIANCE_PER_RAD` unless
    given)."""
    kwargs.setdefault("slip_variance_per_rad", SLIP_VARIANCE_PER_RAD)
    return PoseEKF(ROBOT, ENCODER, GYRO, POSE, PERIOD_S, **kwargs)  # type: ignore[arg-type]


def errors(run: SimRun, estimates: list[Estimate]) -> np.ndarray:
    """Return (n, 3) estimate minus truth: x, y [m], theta [rad] (nan where not valid)."""
    est = np.array([(e.x, e.y, e.theta) if e.valid else (np.nan,) * 3 for e in estimates])
    return est - run.truth


def rms_after(err: np.ndarray, start: int) -> tuple[float, float]:
    """Return RMS position error [m] and RMS heading error [rad] from cycle ``start`` on."""
    tail = err[start:]
    return (
        float(np.sqrt(np.mean(tail[:, 0] ** 2 + tail[:, 1] ** 2))),
        float(np.sqrt(np.mean(tail[:, 2] ** 2))),
    )


def nees(err: np.ndarray, estimates: list[Estimate], indices: range) -> np.ndarray:
    """Return the NEES eᵀ P⁻¹ e of (x, y, theta) at the given cycles."""
    return np.array(
        [
            err[k] @ np.linalg.solve(np.reshape(estimates[k].P, (3, 3)), err[k])
            for k in indices
        ]
    )


# -- behaviour ---------------------------------------------------------------------------


def test_default_sensor_run_meets_accuracy_budget() -> None:
    run = simulate(seed=1, duration_s=30.0)
    err = errors(run, run_filter(run))
    position_rms, heading_rms = rms_after(err, start=1000)
    assert position_rms <= 3.0e-3
    assert heading_rms <= math.radians(0.3)


def test_outlier_fix_is_gated_out_and_counted() -> None:
    run = simulate(seed=2, duration_s=4.0, pose=PoseSensorSpec(dropout_prob=0.0,
                                                                outlier_prob=0.0),
                   outlier_at_s=2.0)
    ekf = make_ekf()
    estimates = run_filter(run, ekf)
    [outlier_seq] = run.outlier_sample_seqs
    arrival = outlier_seq + round(POSE.latency_s / PERIOD_S)
    [innovation] = [i for i in estimates[arrival].innovations if i.sensor == "pose"]
    assert not innovation.accepted
    assert innovation.nis > ekf.gate["pose"] == pytest.approx(chi2.ppf(0.999, 3))
    assert math.hypot(*innovation.innovation[:2]) > 0.4
    assert ekf.rejected["pose"] == 1
    err = errors(run, estimates)
    assert np.max(np.hypot(err[arrival:, 0], err[arrival:, 1])) < 0.01


def test_recovers_after_ten_seconds_without_fixes() -> None:
    blackout = (2.0, 12.0)
    run = simulate(seed=3, duration_s=15.0, pose=PoseSensorSpec(dropout_prob=0.0,
                                                                 outlier_prob=0.0),
                   blackout_s=blackout)
    ekf = make_ekf()
    estimates = run_filter(run, ekf)
    err = errors(run, estimates)
    latency = round(POSE.latency_s / PERIOD_S)
    last_before = int(blackout[0] / PERIOD_S) + latency
    first_after = int(blackout[1] / PERIOD_S) + latency
    # the covariance grows honestly: the error at the end of the blackout is within 3 sigma
    P_before = np.reshape(estimates[last_before].P, (3, 3))
    P_end = np.reshape(estimates[first_after - 1].P, (3, 3))
    assert np.trace(P_end[:2, :2]) > 2.0 * np.trace(P_before[:2, :2])
    e = err[first_after - 1]
    assert e @ np.linalg.solve(P_end, e) < chi2.ppf(0.997, 3)
    # the first fixes back are accepted, and 2 s later the error is under 3 cm
    assert ekf.rejected["pose"] == 0 and ekf.resets == 0
    recovered = first_after + int(2.0 / PERIOD_S)
    assert np.max(np.hypot(err[recovered:, 0], err[recovered:, 1])) < 0.03


def test_heading_stays_continuous_through_plus_minus_pi() -> None:
    run = simulate(seed=4, duration_s=14.0, profile=circle_profile,
                   pose=PoseSensorSpec(dropout_prob=0.0, outlier_prob=0.0))
    ekf = make_ekf()
    estimates = run_filter(run, ekf)
    valid = [e for e in estimates if e.valid]
    theta = np.array([e.theta for e in valid])
    assert theta[-1] - theta[0] > 2.0 * math.tau  # two full turns, unwrapped
    assert np.max(np.abs(np.diff(theta))) < 0.01  # no 2 pi jumps
    heading_residuals = [i.innovation[2] for e in valid for i in e.innovations
                         if i.sensor == "pose"]
    assert max(abs(r) for r in heading_residuals) < 0.05
    assert ekf.rejected["pose"] == 0
    err = errors(run, estimates)
    assert np.nanmax(np.abs(err[1000:, 2])) < math.radians(1.0)


def test_delayed_fixes_applied_at_sample_time_beat_fixes_taken_as_current() -> None:
    run = simulate(seed=5, duration_s=8.0, pose=PoseSensorSpec(dropout_prob=0.0,
                                                                outlier_prob=0.0))
    delayed = rms_after(errors(run, run_filter(run)), start=1000)
    as_current = rms_after(errors(run, run_filter(run, fixes_as_current=True)), start=1000)
    assert delayed[0] < 0.5 * as_current[0]
    assert delayed[1] < as_current[1]


def anees_in_band(slip_variance_per_rad: float, q_scale: float = 1.0, runs: int = 12,
                  duration_s: float = 4.0) -> tuple[np.ndarray, float, float]:
    """Average pose NEES over seeded runs every 0.1 s from 1 s, and its two-sided 95 % band
    (mean of ``runs`` chi-square(3) variables, Bar-Shalom, Li, Kirubarajan, sec. 5.4)."""
    indices = range(1000, int(duration_s / PERIOD_S), 100)
    spec = PoseSensorSpec(dropout_prob=0.0, outlier_prob=0.0)
    values = []
    for seed in range(runs):
        run = simulate(seed=100 + seed, duration_s=duration_s, pose=spec,
                       slip_variance_per_rad=slip_variance_per_rad)
        estimates = run_filter(run, make_ekf(q_scale=q_scale,
                                             slip_variance_per_rad=slip_variance_per_rad))
        values.append(nees(errors(run, estimates), estimates, indices))
    low, high = chi2.ppf([0.025, 0.975], 3 * runs) / runs
    return np.mean(values, axis=0), float(low), float(high)


def test_encoder_rounding_does_not_accumulate_in_the_heading() -> None:
    # no slip, one fix at the start: the heading rests on the encoders alone (and the gyro)
    run = simulate(seed=11, duration_s=10.0, pose=PoseSensorSpec(dropout_prob=0.0,
                                                                  outlier_prob=0.0),
                   slip_variance_per_rad=0.0)
    first = next(k for k, a in enumerate(run.arrivals) if a)
    run.arrivals[first + 1:] = [[] for _ in run.arrivals[first + 1:]]
    estimates = run_filter(run, make_ekf(slip_variance_per_rad=0.0))
    err = errors(run, estimates)
    # truth: the rounding of the absolute readings telescopes, the heading error stays put
    assert abs(err[-1, 2] - err[first, 2]) < 1.0e-4
    # model: the claimed heading variance grows by the unmodelled floor only (2e-9 rad²),
    # not by the 1e-7 rad² that white per-increment rounding would claim against the gyro
    growth = estimates[-1].P[8] - estimates[first].P[8]
    assert 0.0 < growth < 1.0e-8


def test_nees_flags_a_filter_with_process_noise_100_times_too_small() -> None:
    # wheels slipping at the modelled intensity: the slip is the process noise that matters
    tuned_anees, low, high = anees_in_band(SLIP_VARIANCE_PER_RAD)
    mistuned_anees, _, _ = anees_in_band(SLIP_VARIANCE_PER_RAD, q_scale=0.01)
    assert np.mean((low <= tuned_anees) & (tuned_anees <= high)) >= 0.9
    assert low <= np.mean(tuned_anees) <= high
    assert np.mean(mistuned_anees > high) >= 0.9
    assert np.mean(mistuned_anees) > high


# -- split cycle and re-propagation ------------------------------------------------------


def test_split_cycle_gives_the_same_filter_as_step_with_fixes() -> None:
    run = simulate(seed=8, duration_s=3.0)
    combined = run_filter(run)
    ekf = make_ekf()
    for k, (wheels, rate, arrivals) in enumerate(zip(run.wheels, run.gyro, run.arrivals)):
        before = ekf.step(k, wheels, rate)
        assert all(i.sensor == "gyro" for i in before.innovations)
        if not arrivals:
            assert before == combined[k]
            continue
        after = ekf.apply_fixes(arrivals)
        assert after.seq == k and after.predict_only == combined[k].predict_only
        assert all(i.sensor == "pose" for i in after.innovations)
        assert before.innovations + after.innovations == combined[k].innovations
        assert (after.x, after.y, after.theta, after.P) == (
            combined[k].x, combined[k].y, combined[k].theta, combined[k].P)


def test_re_propagation_spread_over_cycles_ends_in_the_same_filter() -> None:
    run = simulate(seed=8, duration_s=3.0, pose=PoseSensorSpec(dropout_prob=0.0,
                                                                outlier_prob=0.0))
    combined = run_filter(run)
    ekf = make_ekf()
    behind = caught_up = 0
    for k, (wheels, rate, arrivals) in enumerate(zip(run.wheels, run.gyro, run.arrivals)):
        est = ekf.step(k, wheels, rate)
        pre_fix = est
        for _ in range(4 if arrivals or ekf.catching_up else 0):
            est = ekf.apply_fixes(arrivals, budget_s=0.0)  # a zero budget: one cycle a call
            arrivals = []
        if ekf.catching_up:
            behind += 1
            assert (est.x, est.y, est.theta, est.P) == (
                pre_fix.x, pre_fix.y, pre_fix.theta, pre_fix.P)  # the fix is not in yet
        else:
            caught_up += 1
            assert (est.x, est.y, est.theta) == pytest.approx(
                (combined[k].x, combined[k].y, combined[k].theta), abs=1e-12)
            assert est.P == pytest.approx(combined[k].P, abs=1e-15)
    latency = round(POSE.latency_s / PERIOD_S)
    fixes = sum(1 for arrivals in run.arrivals if arrivals)
    # 4 replayed cycles a call, 1 appended: a fix `latency` cycles old is in ~latency / 3
    # cycles later
    assert behind >= fixes * (latency // 4) > 0 and caught_up > len(run.arrivals) / 2
    assert not ekf.catching_up


def test_delayed_fix_replay_equals_filtering_each_fix_at_its_sample_time() -> None:
    run = simulate(seed=7, duration_s=2.0, pose=PoseSensorSpec(dropout_prob=0.0,
                                                                outlier_prob=0.0))
    at_sample: list[list[PoseFix]] = [[] for _ in run.arrivals]
    for fix in (f for arrivals in run.arrivals for f in arrivals):
        at_sample[fix.sample_seq].append(fix)
    delayed = [list(a) for a in run.arrivals]
    latency = round(POSE.latency_s / PERIOD_S)
    delayed[0], delayed[latency] = at_sample[0], []  # both initialise at cycle 0
    timely, late = make_ekf(), make_ekf()
    compared = 0
    for k, (wheels, rate) in enumerate(zip(run.wheels, run.gyro)):
        reference = timely.step(k, wheels, rate, at_sample[k])
        estimate = late.step(k, wheels, rate, delayed[k])
        if delayed[k] and k > 0:
            compared += 1
            assert (estimate.x, estimate.y, estimate.theta) == pytest.approx(
                (reference.x, reference.y, reference.theta), rel=0.0, abs=1e-12)
            assert estimate.P == pytest.approx(reference.P, rel=1e-9, abs=1e-18)
    assert compared >= 30 and late.rejected == timely.rejected


class FilterpyReference(ExtendedKalmanFilter):
    """The model of docs/estimator.md with numpy Jacobians and filterpy's predict and update:
    the reference for the float arithmetic of :meth:`PoseEKF.step`."""

    def __init__(self, fix: PoseFix, slip_variance_per_rad: float) -> None:
        super().__init__(dim_x=5, dim_z=1)
        self.q = ENCODER.rad_per_count
        self.k = ROBOT.r / (2.0 * ROBOT.b)
        self.slip = slip_variance_per_rad
        var_count = self.q**2 / 12.0
        var_xy = POSE.sigma_xy_m**2 + ROBOT.r**2 * var_count / 2.0
        var_theta = POSE.sigma_theta_rad**2 + 2.0 * self.k**2 * var_count
        self.x = np.array([fix.x, fix.y, fix.theta, 0.0, 0.0])
        self.P = np.diag([var_xy, var_xy, var_theta, 1.0, GYRO.bias_initial**2])
        self.R = np.array([[GYRO.noise_density**2 / PERIOD_S + GYRO.resolution**2 / 12.0]])
        self.speeds = np.zeros(2)  # |wheel rates| of the previous interval [rad/s]
        self.motion = self.x

    def predict_x(self, u: object = 0) -> None:
        self.x = self.motion

    def step_interval(self, dphi: np.ndarray, dt: float) -> None:
        r, k = ROBOT.r, self.k
        ds, dth = 0.5 * r * (dphi[0] + dphi[1]), k * (dphi[1] - dphi[0])
        th_m = self.x[2] + 0.5 * dth
        c, s = math.cos(th_m), math.sin(th_m)
        F = np.diag([1.0, 1.0, 1.0, 0.0, 1.0])
        F[0, 2], F[1, 2] = -ds * s, ds * c
        G = np.array([[r / 2 * c + k * ds * s / 2, r / 2 * c - k * ds * s / 2],
                      [r / 2 * s - k * ds * c / 2, r / 2 * s + k * ds * c / 2],
                      [-k, k], [-k / dt, k / dt], [0.0, 0.0]])
        U = np.diag(UNMODELLED_VARIANCE_PER_S * dt + self.slip * self.speeds * dt)
        rounding = k**2 * self.q**2 / 3.0 / dt**2
        self.F = F
        self.Q = G @ U @ G.T + np.diag([0.0, 0.0, 0.0, rounding,
                                        GYRO.bias_random_walk**2 * dt])
        self.motion = self.x + np.array([ds * c, ds * s, dth, 0.0, 0.0])
        self.motion[3] = dth / dt
        self.speeds = np.abs(dphi) / dt
        self.predict()


def test_live_step_matches_a_filterpy_reference_of_the_model() -> None:
    run = simulate(seed=12, duration_s=2.0, pose=PoseSensorSpec(dropout_prob=0.0,
                                                                 outlier_prob=0.0))
    first = next(k for k, a in enumerate(run.arrivals) if a)
    ekf = make_ekf()
    for k in range(first):
        ekf.step(k, run.wheels[k], run.gyro[k])
    [fix] = run.arrivals[first]
    # initialise both at the fix's sample cycle, then step both from there
    at_sample = ekf.step(first, run.wheels[first], run.gyro[first],
                         [PoseFix(fix.x, fix.y, fix.theta, 1, first)])
    reference = FilterpyReference(PoseFix(at_sample.x, at_sample.y, at_sample.theta, 1, first),
                                  SLIP_VARIANCE_PER_RAD)
    wheels, rates = np.array(run.wheels, dtype=float), np.array(run.gyro, dtype=float)
    reference.speeds = np.abs(wheels[first] - wheels[first - 1]) / PERIOD_S
    H = np.array([[0.0, 0.0, 0.0, 1.0, 1.0]])
    for k in range(first + 1, len(wheels)):
        estimate = ekf.step(k, run.wheels[k], run.gyro[k])
        reference.step_interval(wheels[k] - wheels[k - 1], PERIOD_S)
        z = 0.5 * (rates[k - 1] + rates[k])
        x_prior, P_prior = reference.x.copy(), reference.P.copy()
        reference.update(np.array([z]), lambda _: H, lambda s: s[3:4] + s[4:5])
        [gyro] = estimate.innovations
        nis = float(reference.y @ reference.SI @ reference.y)
        assert gyro.nis == pytest.approx(nis, rel=1e-9)
        assert gyro.accepted == (nis <= chi2.ppf(0.999, 1))
        if not gyro.accepted:
            reference.x, reference.P = x_prior, P_prior
        state = (estimate.x, estimate.y, estimate.theta, estimate.omega, estimate.gyro_bias)
        np.testing.assert_allclose(state, reference.x, rtol=0.0, atol=1e-12)
        np.testing.assert_allclose(np.reshape(estimate.P, (3, 3)), reference.P[:3, :3],
                                   rtol=1e-9, atol=1e-18)


def test_scalar_gyro_update_matches_filterpy_joseph_update() -> None:
    rng = np.random.default_rng(9)
    H = np.array([[0.0, 0.0, 0.0, 1.0, 1.0]])
    for _ in range(200):
        A = rng.normal(size=(5, 5)) * rng.uniform(1e-4, 1.0, size=5)
        P = A @ A.T + 1e-9 * np.eye(5)
        x, z, R = rng.normal(size=5), float(rng.normal()), float(rng.uniform(1e-6, 1e-2))
        kf = ExtendedKalmanFilter(dim_x=5, dim_z=1)
        kf.x, kf.P = x.copy(), P.copy()
        kf.update(np.array([z]), lambda _: H, lambda s: s[3:4] + s[4:5], R=np.array([[R]]))
        x_post, P_post = update_gyro_joseph(tuple(x), tuple(P.ravel()), z, R)
        np.testing.assert_allclose(x_post, kf.x, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(np.reshape(P_post, (5, 5)), kf.P, rtol=0.0,
                                   atol=1e-12 * float(np.max(np.abs(P))))


def test_pose_update_matches_filterpy_joseph_update() -> None:
    rng = np.random.default_rng(10)
    H = np.eye(3, 5)
    for _ in range(200):
        A = rng.normal(size=(5, 5)) * rng.uniform(1e-4, 1.0, size=5)
        P = A @ A.T + 1e-9 * np.eye(5)
        x = rng.normal(size=5)
        z = (float(rng.normal()), float(rng.normal()), float(rng.uniform(-4.0, 4.0)))
        R = tuple(float(v) for v in rng.uniform(1e-6, 1e-2, size=3))
        kf = ExtendedKalmanFilter(dim_x=5, dim_z=3)
        kf.x, kf.P = x.copy(), P.copy()
        kf.update(np.array(z), lambda _: H, lambda s: s[:3], R=np.diag(R),
                  residual=pose_residual)
        x_post, P_post, y, S, nis = update_pose_joseph(tuple(x), tuple(P.ravel()), z, R)
        np.testing.assert_allclose(x_post, kf.x, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(np.reshape(P_post, (5, 5)), kf.P, rtol=1e-9, atol=1e-15)
        assert np.reshape(P_post, (5, 5)).tolist() == np.reshape(P_post, (5, 5)).T.tolist()
        np.testing.assert_allclose(y, kf.y, rtol=0.0, atol=1e-12)
        np.testing.assert_allclose(np.reshape(S, (3, 3)), kf.S, rtol=1e-12, atol=1e-18)
        assert nis == pytest.approx(float(kf.y @ kf.SI @ kf.y), rel=1e-9)


def test_apply_fixes_before_the_first_step_raises() -> None:
    with pytest.raises(RuntimeError, match=r"call step\(\) first"):
        make_ekf().apply_fixes([PoseFix(0.0, 0.0, 0.0, 1, 0)])


# -- inputs and bookkeeping --------------------------------------------------------------


def test_estimate_is_invalid_until_the_first_fix_initialises_it() -> None:
    ekf = make_ekf()
    assert not ekf.step(0, (0.0, 0.0), 0.0).valid
    assert not ekf.step(1, (0.0, 0.0), 0.0).valid
    estimate = ekf.step(2, (0.0, 0.0), 0.0, [PoseFix(1.0, 2.0, 3.0, 1, 1)])
    assert estimate.valid
    assert (estimate.x, estimate.y, estimate.theta) == pytest.approx((1.0, 2.0, 3.0))
    assert estimate.P[0] == pytest.approx(POSE.sigma_xy_m**2, rel=0.1)


def test_missing_wheel_frame_is_predict_only_and_loses_no_odometry() -> None:
    run = simulate(seed=6, duration_s=3.0, pose=PoseSensorSpec(dropout_prob=0.0,
                                                                outlier_prob=0.0))
    reference = run_filter(run)
    gappy = SimRun(run.truth, list(run.wheels), list(run.gyro), run.arrivals)
    for k in range(1500, 1600, 7):
        gappy.wheels[k] = None
    gappy.gyro[1700] = None
    estimates = run_filter(gappy)
    assert estimates[1507].predict_only and estimates[1700].predict_only
    assert estimates[1508].predict_only  # two-cycle interval: gyro sample not usable
    assert not estimates[1509].predict_only
    assert not any(i.sensor == "gyro" for i in estimates[1507].innovations)
    for k in (1650, 2999):
        assert (estimates[k].x, estimates[k].y) == pytest.approx(
            (reference[k].x, reference[k].y), abs=2e-4)


def test_estimate_in_a_wheel_frame_gap_is_dead_reckoned_with_an_honest_covariance() -> None:
    # gaps of 1 to 8 cycles without wheel frames, every 0.3 s; the NEES at each gap's last
    # cycle, over 12 seeded runs: held at the last reading it would be about twice too large
    values = []
    for seed in range(12):
        run = simulate(seed=200 + seed, duration_s=4.0,
                       pose=PoseSensorSpec(dropout_prob=0.0, outlier_prob=0.0))
        gappy = SimRun(run.truth, list(run.wheels), list(run.gyro), run.arrivals)
        ends = []
        for j, start in enumerate(range(1100, 3900, 300)):
            length = 1 + j % 8
            gappy.wheels[start:start + length] = [None] * length
            ends.append(start + length - 1)
        estimates = run_filter(gappy)
        err = errors(run, estimates)
        values += list(nees(err, estimates, ends))
        for k in ends:
            assert estimates[k].predict_only
    mean = float(np.mean(values))
    low, high = chi2.ppf([0.025, 0.975], 3 * len(values)) / len(values)
    assert mean <= high
    assert mean >= 0.5 * low  # not bought with a covariance blown up


def test_skipped_cycles_use_the_elapsed_time() -> None:
    ekf = make_ekf()
    ekf.step(0, (0.0, 0.0), 0.0, [PoseFix(0.0, 0.0, 0.0, 1, 0)])
    angle = 0.5 / ROBOT.r * 3 * PERIOD_S  # both wheels, 0.5 m/s for three cycles
    estimate = ekf.step(3, (angle, angle), 0.0)
    assert estimate.v == pytest.approx(0.5)
    assert estimate.x == pytest.approx(0.5 * 3 * PERIOD_S)


def test_saturated_gyro_is_not_used_and_counted() -> None:
    ekf = make_ekf()
    ekf.step(0, (0.0, 0.0), 0.0, [PoseFix(0.0, 0.0, 0.0, 1, 0)])
    estimate = ekf.step(1, (0.0, 0.0), GYRO.range_rad_s)
    assert estimate.predict_only
    assert ekf.rejected["gyro_saturated"] == 1
    assert not estimate.innovations


def test_fixes_outside_the_history_are_rejected_and_counted() -> None:
    ekf = make_ekf(history=10)
    for k in range(20):
        ekf.step(k, (0.0, 0.0), 0.0)
    estimate = ekf.step(20, (0.0, 0.0), 0.0, [PoseFix(0.0, 0.0, 0.0, 1, 5),
                                               PoseFix(0.0, 0.0, 0.0, 1, 25),
                                               PoseFix(0.0, 0.0, 0.0, 0, 18)])
    assert not estimate.valid
    assert ekf.rejected == {"pose_stale": 1, "pose_future": 1, "pose_quality": 1}


def test_persistent_disagreement_resets_the_pose() -> None:
    ekf = make_ekf()
    for k in range(400):
        fixes = [PoseFix(0.0, 0.0, 0.0, 1, k)] if k == 0 else []
        if k and k % 50 == 0:
            fixes = [PoseFix(1.0, 0.0, 0.0, 1, k)]  # the robot was carried 1 m
        estimate = ekf.step(k, (0.0, 0.0), 0.0, fixes)
    assert ekf.rejected["pose"] == 6
    assert ekf.resets == 1
    assert estimate.x == pytest.approx(1.0, abs=0.02)


def test_outlier_burst_in_random_directions_does_not_reset_the_pose() -> None:
    ekf = make_ekf()
    rng = np.random.default_rng(10)
    for k in range(2000):
        fixes = [PoseFix(0.0, 0.0, 0.0, 1, k)] if k % 50 == 0 else []
        if 100 <= k < 1100 and fixes:  # 1 s of multipath: 20 fixes 0.5 m off, any direction
            direction = rng.uniform(-math.pi, math.pi)
            fixes = [PoseFix(0.5 * math.cos(direction), 0.5 * math.sin(direction), 0.0, 1, k)]
        estimate = ekf.step(k, (0.0, 0.0), 0.0, fixes)
        assert math.hypot(estimate.x, estimate.y) < 0.01
    assert ekf.rejected["pose"] == 20
    assert ekf.resets == 0


def test_wrap_angle_maps_to_half_open_interval() -> None:
    assert wrap_angle(math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert wrap_angle(3.0 * math.pi / 2.0) == pytest.approx(-math.pi / 2.0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"gate_probability": 1.0}, "gate_probability"),
        ({"history": 0}, "history"),
        ({"q_scale": 0.0}, "q_scale"),
        ({"slip_variance_per_rad": -1e-6}, "slip_variance_per_rad"),
    ],
)
def test_bad_arguments_raise_value_error(kwargs: dict[str, float], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make_ekf(**kwargs)


def test_non_increasing_seq_raises() -> None:
    ekf = make_ekf()
    ekf.step(5, None, None)
    with pytest.raises(ValueError, match='Expected "seq" greater than the last seq 5'):
        ekf.step(5, None, None)


@pytest.mark.filterwarnings("error")
def test_exact_sensors_do_not_make_the_update_singular() -> None:
    exact = PoseSensorSpec(sigma_xy_m=0.0, sigma_theta_rad=0.0)
    ekf = PoseEKF(ROBOT, ENCODER, GyroSpec(noise_density=0.0, resolution=0.0), exact,
                  PERIOD_S)
    ekf.step(0, (0.0, 0.0), 0.0, [PoseFix(0.0, 0.0, math.pi / 2.0, 100, 0)])
    estimate = ekf.step(1, (0.0, 0.0), 0.0, [PoseFix(0.0, 0.0, math.pi / 2.0, 100, 1)])
    assert estimate.valid and all(math.isfinite(p) for p in estimate.P)
    assert estimate.innovations[-1].accepted
