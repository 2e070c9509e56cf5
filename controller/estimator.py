"""Pose estimation of the axle midpoint: an extended Kalman filter on filterpy.

The filter fuses, every control cycle, the wheel encoders (prediction input), the yaw-rate
gyro (scalar measurement) and, at about 20 Hz, delayed absolute pose fixes (3-D measurement),
with Mahalanobis gating of every measurement. ``docs/estimator.md`` derives everything below.

State vector ``x`` (``numpy.array(5,)``, SI units), ``base_link`` in ``world``::

    x = (x, y, theta, omega, b_g)

- ``x, y`` [m]: position of the axle midpoint in ``world``;
- ``theta`` [rad]: heading, counter-clockwise from the ``world`` x axis, *unwrapped*;
- ``omega`` [rad/s]: mean yaw rate over the last odometry interval (re-drawn at every
  prediction from the encoders, it carries their heading noise so that the gyro can correct it);
- ``b_g`` [rad/s]: gyro bias.

Motion model over one odometry interval ``dt`` with wheel-angle increments ``(dphi1, dphi2)``
(wheel 1 left, wheel 2 right, nominal radius ``r`` and axle half-length ``b``)::

    ds = r (dphi1 + dphi2) / 2          dth = r (dphi2 - dphi1) / (2 b)
    x'     = x + ds cos(theta + dth / 2)
    y'     = y + ds sin(theta + dth / 2)
    theta' = theta + dth
    omega' = dth / dt
    b_g'   = b_g + w_b

Measurements: gyro ``h(x) = omega + b_g`` [rad/s]; pose fix ``h(x) = (x, y, theta)`` with the
heading residual wrapped to (-pi, pi].
"""

# pylint: disable=invalid-name
# (x, P, F, Q, R, H, K, y, S are the names of the equations, as in filterpy)

from __future__ import annotations

import collections
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from scipy.stats import chi2

from drivers.robot import EncoderSpec, GyroSpec, PoseSensorSpec, RobotParams

#: Random wheel slip: variance of the rolling angle per wheel angle turned [rad²/rad].
#: 4e-5 rad gives a 1-sigma slip of 2 mm per metre rolled (docs/estimator.md, "Slip").
SLIP_VARIANCE_PER_RAD = 4.0e-5
#: Unmodelled wheel motion while standing (pushes, backlash) [rad²/s per wheel].
UNMODELLED_VARIANCE_PER_S = 1.0e-8
#: Consecutive gated-out pose fixes after which the next fix resets the pose.
POSE_RESET_AFTER = 5
#: Variance of omega [(rad/s)²] before the first odometry interval (any large value).
_OMEGA_INITIAL_VARIANCE = 1.0

#: Floor of every measurement standard deviation (m, rad, rad/s): an exact sensor (spec 0)
#: still gives an invertible S.
_MIN_STD = 1.0e-6

_F_TEMPLATE = np.diag([1.0, 1.0, 1.0, 0.0, 1.0])  # omega' does not depend on omega
_H_GYRO = np.array([[0.0, 0.0, 0.0, 1.0, 1.0]])
_H_POSE = np.eye(3, 5)


@dataclass(frozen=True)
class PoseFix:
    """One absolute pose fix of the axle midpoint, in ``world``.

    :param x: position [m]
    :param y: position [m]
    :param theta: heading [rad], any branch (it is wrapped in the residual)
    :param quality: sensor quality indicator; 0 means "no fix" and the fix is ignored
    :param sample_seq: control cycle (unwrapped SYNC seq) at which the pose was sampled
    """

    x: float
    y: float
    theta: float
    quality: int
    sample_seq: int


@dataclass(frozen=True)
class Innovation:
    """One measurement's innovation and its gating decision.

    :param sensor: ``"pose"`` or ``"gyro"``
    :param innovation: residual y = z - h(x) (heading wrapped) [m, m, rad] or [rad/s]
    :param S: innovation covariance H P Hᵀ + R, row-major
    :param nis: normalised innovation squared yᵀ S⁻¹ y
    :param accepted: False when gated out (nis above the chi-square threshold)
    """

    sensor: str
    innovation: tuple[float, ...]
    S: tuple[float, ...]
    nis: float
    accepted: bool


@dataclass(frozen=True)
class Estimate:
    """The filter's output for one control cycle.

    :param seq: control cycle of the estimate
    :param x: axle midpoint [m], ``world``
    :param y: axle midpoint [m], ``world``
    :param theta: heading [rad], unwrapped (continuous)
    :param P: covariance of (x, y, theta), 3 x 3 row-major [m², m rad, rad²]
    :param v: midpoint speed over the last odometry interval [m/s] (encoders, unfiltered)
    :param omega: yaw rate estimate [rad/s] (encoders and gyro)
    :param gyro_bias: gyro bias estimate [rad/s]
    :param valid: False until the first pose fix initialised the filter
    :param predict_only: True when a wheel or gyro frame of this cycle was missing or unusable
    :param innovations: measurements processed in this call (gyro of this cycle, new fixes)
    """

    seq: int
    x: float
    y: float
    theta: float
    P: tuple[float, ...]
    v: float
    omega: float
    gyro_bias: float
    valid: bool
    predict_only: bool
    innovations: tuple[Innovation, ...]


def wrap_angle(angle: float) -> float:
    """Return ``angle`` [rad] wrapped to (-pi, pi]."""
    wrapped = math.remainder(angle, math.tau)
    return math.pi if wrapped == -math.pi else wrapped


def pose_residual(z: np.ndarray, hx: np.ndarray) -> np.ndarray:
    """Return z - h(x) for a pose fix, heading wrapped to (-pi, pi] (filterpy ``residual``)."""
    y = z - hx
    y[2] = wrap_angle(float(y[2]))
    return y


def _h_gyro_jacobian(x: np.ndarray) -> np.ndarray:
    return _H_GYRO


def _h_gyro(x: np.ndarray) -> np.ndarray:
    return x[3:4] + x[4:5]


def _h_pose_jacobian(x: np.ndarray) -> np.ndarray:
    return _H_POSE


def _h_pose(x: np.ndarray) -> np.ndarray:
    return x[:3]


class _Cycle:
    """One ring-buffer entry: the inputs of one cycle and the filter state after it."""

    __slots__ = ("P", "U", "dphi", "dt", "fixes", "gyro", "seq", "x")

    def __init__(
        self, seq: int, dt: float, dphi: tuple[float, float] | None, gyro: float | None
    ) -> None:
        self.seq = seq
        #: odometry interval ending at this cycle [s] (0 when no wheel frame)
        self.dt = dt
        #: wheel-angle increments over ``dt`` [rad], None when the wheel frame was missing
        self.dphi = dphi
        #: variances of the two wheel increments [rad²] (diagonal of U)
        self.U = (0.0, 0.0)
        #: gyro measurement that was accepted at this cycle [rad/s], replayed on re-propagation
        self.gyro = gyro
        #: pose fixes applied at this cycle, as (fix, reset) pairs, replayed on re-propagation
        self.fixes: list[tuple[PoseFix, bool]] = []
        #: posterior state and covariance after this cycle, None before initialisation
        self.x: np.ndarray | None = None
        self.P: np.ndarray | None = None


class PoseEKF:
    """Extended Kalman filter of the axle-midpoint pose, with delayed-fix re-propagation.

    Built on :class:`filterpy.kalman.ExtendedKalmanFilter` (attribute :attr:`kf`), whose
    ``x``, ``P``, ``F``, ``Q``, ``R``, ``H``, ``K``, ``y``, ``S`` keep their meaning: the
    prediction is computed here in floats (it is linear in the noise of the wheel increments),
    every measurement update is filterpy's Joseph-form ``update``.

    Parameters
    ----------
    nominal : RobotParams
        The controller's nominal robot; ``r`` and ``b`` [m] drive the odometry.
    encoder : EncoderSpec
        Encoder resolution; its quantisation sets the wheel-increment noise.
    gyro : GyroSpec
        Gyro white noise, bias random walk, initial bias, resolution and range.
    pose : PoseSensorSpec
        Pose-fix noise (``sigma_xy_m``, ``sigma_theta_rad``).
    period_s : float
        Control period T [s]; a cycle ``seq`` is at time ``seq * period_s``.
    gate_probability : float
        Probability mass of the chi-square gate; a measurement of dimension m is rejected when
        its NIS exceeds ``scipy.stats.chi2.ppf(gate_probability, m)``.
    history : int
        Cycles kept in the ring buffer: the oldest pose fix that can still be applied.
    q_scale : float
        Factor on every process-noise term (1 = the derived model; for tuning studies).

    Attributes
    ----------
    kf : filterpy.kalman.ExtendedKalmanFilter
        The filter, for inspection (read-only: its arrays are shared with the ring buffer):
        ``kf.x`` numpy.array(5,), ``kf.P`` numpy.array(5, 5), ``kf.F``, ``kf.Q`` of the last
        prediction, ``kf.y``, ``kf.S``, ``kf.K`` of the last update. After a delayed fix they
        belong to the last re-propagated cycle, which is the current one.
    rejected : collections.Counter[str]
        Rejections per reason: ``"pose"``, ``"gyro"`` (gated out), ``"pose_stale"`` (sampled
        before the ring buffer), ``"pose_future"`` (sampled after this cycle),
        ``"pose_quality"`` (quality 0), ``"gyro_saturated"`` (reading at the range limit).
    resets : int
        Pose resets after :data:`POSE_RESET_AFTER` consecutive gated-out fixes.
    gate : dict[str, float]
        Chi-square NIS thresholds per sensor.

    Raises
    ------
    ValueError
        On a non-positive period, a gate probability outside (0, 1), a history below 1 or a
        non-positive ``q_scale``.
    """

    def __init__(
        self,
        nominal: RobotParams,
        encoder: EncoderSpec,
        gyro: GyroSpec,
        pose: PoseSensorSpec,
        period_s: float,
        *,
        gate_probability: float = 0.999,
        history: int = 200,
        q_scale: float = 1.0,
    ) -> None:
        if not period_s > 0.0:
            raise ValueError(f'Expected "period_s" greater than 0, but got {period_s}')
        if not 0.0 < gate_probability < 1.0:
            raise ValueError(
                f'Expected "gate_probability" in (0, 1), but got {gate_probability}'
            )
        if history < 1:
            raise ValueError(f'Expected "history" of at least 1 cycle, but got {history}')
        if not q_scale > 0.0:
            raise ValueError(f'Expected "q_scale" greater than 0, but got {q_scale}')
        self.period_s = period_s
        self._r = nominal.r
        self._k = nominal.r / (2.0 * nominal.b)  # yaw per differential wheel angle [1]
        # wheel increment = difference of two quantised readings: 2 * q²/12 [rad²]
        self._var_quantisation = q_scale * 2.0 * encoder.rad_per_count**2 / 12.0
        self._slip = q_scale * SLIP_VARIANCE_PER_RAD
        self._unmodelled = q_scale * UNMODELLED_VARIANCE_PER_S
        self._var_bias_per_s = q_scale * gyro.bias_random_walk**2
        self._gyro_limit = gyro.range_rad_s - 0.5 * gyro.resolution
        var_gyro = gyro.noise_density**2 / period_s + gyro.resolution**2 / 12.0
        self._R_gyro = np.array([[max(var_gyro, _MIN_STD**2)]])
        var_xy = max(pose.sigma_xy_m, _MIN_STD) ** 2
        self._R_pose = np.diag([var_xy, var_xy, max(pose.sigma_theta_rad, _MIN_STD) ** 2])
        self._var_bias_initial = gyro.bias_initial**2
        self.gate = {
            "gyro": float(chi2.ppf(gate_probability, 1)),
            "pose": float(chi2.ppf(gate_probability, 3)),
        }
        self.kf = ExtendedKalmanFilter(dim_x=5, dim_z=3)
        self.kf.x = np.zeros(5)
        self.kf.R = self._R_pose
        self.rejected: collections.Counter[str] = collections.Counter()
        self.resets = 0
        self._history: collections.deque[_Cycle] = collections.deque(maxlen=history)
        self._valid = False
        self._last_seq: int | None = None
        self._last_wheel: tuple[float, float] | None = None
        self._last_wheel_seq = 0
        self._last_gyro: tuple[int, float] | None = None
        self._pose_rejections_in_row = 0
        self._v = 0.0
        self._wheel_speeds = (0.0, 0.0)  # |wheel rates| of the last interval [rad/s]

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(valid={self._valid}, seq={self._last_seq}, "
            f"x={self.kf.x.tolist()}, rejected={dict(self.rejected)}, resets={self.resets})"
        )

    # -- public ---------------------------------------------------------------------------

    def step(
        self,
        seq: int,
        wheel_angles: tuple[float, float] | None,
        gyro_rate: float | None,
        fixes: Sequence[PoseFix] = (),
    ) -> Estimate:
        """Run one control cycle: predict, gyro update, then apply the pose fixes that arrived.

        Parameters
        ----------
        seq : int
            Unwrapped control cycle index, strictly increasing (it may skip after an overrun).
        wheel_angles : tuple of float or None
            Cumulative (unwrapped) wheel angles (phi1, phi2) [rad], left then right, from the
            encoder counts; None when the encoder frames of this cycle are missing.
        gyro_rate : float or None
            Yaw rate reading [rad/s] sampled at this cycle; None when missing or flagged bad.
        fixes : sequence of PoseFix
            Pose fixes that arrived this cycle; each is applied at its ``sample_seq`` and the
            filter re-propagated to ``seq``.

        Returns
        -------
        Estimate
            The pose at ``seq``; ``valid`` is False until a fix initialised the filter.

        Raises
        ------
        ValueError
            When ``seq`` does not increase.
        """
        if self._last_seq is not None and seq <= self._last_seq:
            raise ValueError(
                f'Expected "seq" greater than the last seq {self._last_seq}, but got {seq}'
            )
        innovations: list[Innovation] = []
        dphi: tuple[float, float] | None = None
        interval_cycles = 0  # length of the odometry interval ending now
        if wheel_angles is not None:
            if self._last_wheel is not None:
                dphi = (
                    wheel_angles[0] - self._last_wheel[0],
                    wheel_angles[1] - self._last_wheel[1],
                )
                interval_cycles = seq - self._last_wheel_seq
            self._last_wheel = (wheel_angles[0], wheel_angles[1])
            self._last_wheel_seq = seq
        dt = interval_cycles * self.period_s
        cycle = _Cycle(seq, dt, dphi, None)
        if dphi is not None:
            self._v = self._r * 0.5 * (dphi[0] + dphi[1]) / dt
            cycle.U = self._increment_variances(dt)
            self._wheel_speeds = (abs(dphi[0]) / dt, abs(dphi[1]) / dt)
        gyro_z = self._gyro_measurement(seq, gyro_rate, interval_cycles == 1)
        predict_only = wheel_angles is None or gyro_rate is None or gyro_z is None

        previous = self._history[-1] if self._history else None
        if self._valid and previous is not None and previous.x is not None:
            self._load(previous)
            self._predict(dt, dphi, cycle.U)
            if gyro_z is not None:  # implies a one-cycle odometry interval
                innovation = self._update_gyro(gyro_z)
                innovations.append(innovation)
                if innovation.accepted:
                    cycle.gyro = gyro_z
            self._store(cycle)
        self._history.append(cycle)
        self._last_seq = seq
        if fixes:
            innovations.extend(self._apply_fixes(seq, fixes))
        return self._estimate(seq, predict_only, tuple(innovations))

    # -- measurements of this cycle -------------------------------------------------------

    def _increment_variances(self, dt: float) -> tuple[float, float]:
        """Return the variances [rad²] of the two wheel increments over ``dt`` seconds.

        Quantisation plus unmodelled motion plus slip, the slip scaled by the wheel speeds
        of the *previous* interval: a variance computed from the current increment would be
        correlated with that increment's own noise and bias the gyro's correction.
        """
        base = self._var_quantisation + self._unmodelled * dt
        w1, w2 = self._wheel_speeds
        return base + self._slip * w1 * dt, base + self._slip * w2 * dt

    def _gyro_measurement(
        self, seq: int, gyro_rate: float | None, one_cycle_interval: bool
    ) -> float | None:
        """Return the gyro measurement of the odometry interval ending at ``seq``, or None.

        The reading is sampled at the end of the interval; the mean of two consecutive
        readings (trapezoid) is the mean rate over a one-cycle interval. It is used only when
        the interval is one cycle long and the readings are within range.
        """
        if gyro_rate is not None and abs(gyro_rate) >= self._gyro_limit:
            self.rejected["gyro_saturated"] += 1
            gyro_rate = None
        previous, self._last_gyro = self._last_gyro, (
            None if gyro_rate is None else (seq, gyro_rate)
        )
        if gyro_rate is None or not one_cycle_interval:
            return None
        if previous is not None and previous[0] == seq - 1:
            return 0.5 * (previous[1] + gyro_rate)
        return gyro_rate

    # -- filter core ----------------------------------------------------------------------

    def _load(self, cycle: _Cycle) -> None:
        assert cycle.x is not None and cycle.P is not None
        # filterpy and _predict replace x and P (never write into them): no copy needed
        self.kf.x = cycle.x
        self.kf.P = cycle.P

    def _store(self, cycle: _Cycle) -> None:
        cycle.x = self.kf.x.copy()
        cycle.P = self.kf.P.copy()

    def _predict(
        self, dt: float, dphi: tuple[float, float] | None, U: tuple[float, float]
    ) -> None:
        """Propagate ``kf.x``, ``kf.P`` over one odometry interval (module docstring).

        P' = F P Fᵀ + G U Gᵀ + Q_b, with U the covariance of the two wheel increments and
        G = d(x')/d(dphi1, dphi2); no wheel frame (``dphi`` None) leaves the state as it is:
        the next frame's increment covers the gap.
        """
        if dphi is None:
            return
        kf = self.kf
        r, k = self._r, self._k
        d1, d2 = dphi
        ds = 0.5 * r * (d1 + d2)
        dth = k * (d2 - d1)
        x, y, th, _, bg = kf.x.tolist()
        thm = th + 0.5 * dth
        c, s = math.cos(thm), math.sin(thm)
        kf.x = np.array([x + ds * c, y + ds * s, th + dth, dth / dt, bg])
        F = _F_TEMPLATE.copy()
        F[0, 2] = -ds * s
        F[1, 2] = ds * c
        hr = 0.5 * r
        hk = 0.5 * k * ds
        G = np.array(
            [
                [hr * c + hk * s, hr * c - hk * s],
                [hr * s - hk * c, hr * s + hk * c],
                [-k, k],
                [-k / dt, k / dt],
                [0.0, 0.0],
            ]
        )
        Q = (G * np.array(U)) @ G.T
        Q[4, 4] += self._var_bias_per_s * dt
        kf.F = F
        kf.Q = Q
        kf.P = F @ kf.P @ F.T + Q
        kf.x_prior = kf.x.copy()
        kf.P_prior = kf.P.copy()

    def _update_gyro(self, z: float) -> Innovation:
        """Gate and apply one gyro measurement [rad/s] with filterpy's update."""
        x_saved, P_saved = self.kf.x, self.kf.P
        self.kf.update(np.array([z]), _h_gyro_jacobian, _h_gyro, R=self._R_gyro)
        return self._gate("gyro", x_saved, P_saved)

    def _update_pose(self, fix: PoseFix) -> Innovation:
        """Gate and apply one pose fix with filterpy's update (heading residual wrapped)."""
        x_saved, P_saved = self.kf.x, self.kf.P
        self._apply_pose(fix)
        return self._gate("pose", x_saved, P_saved)

    def _apply_pose(self, fix: PoseFix) -> None:
        z = np.array([fix.x, fix.y, fix.theta])
        self.kf.update(z, _h_pose_jacobian, _h_pose, R=self._R_pose, residual=pose_residual)

    def _gate(self, sensor: str, x_saved: np.ndarray, P_saved: np.ndarray) -> Innovation:
        """Decide on the update filterpy just made; undo it when its NIS is above the gate."""
        kf = self.kf
        nis = float(kf.y @ kf.SI @ kf.y)
        accepted = nis <= self.gate[sensor]
        if not accepted:
            kf.x, kf.P = x_saved, P_saved
            self.rejected[sensor] += 1
        return Innovation(sensor, tuple(kf.y.tolist()), tuple(kf.S.ravel().tolist()), nis,
                          accepted)

    def _reset_pose(self, fix: PoseFix) -> None:
        """Put the pose at ``fix`` (heading on the branch nearest the estimate), P pose = R."""
        kf = self.kf
        theta = float(kf.x[2]) + wrap_angle(fix.theta - float(kf.x[2]))
        kf.x = np.array([fix.x, fix.y, theta, kf.x[3], kf.x[4]])
        P = kf.P.copy()
        P[:3, :] = 0.0
        P[:, :3] = 0.0
        P[:3, :3] = self._R_pose
        kf.P = P

    def _initialise(self, fix: PoseFix) -> None:
        """Start the filter at ``fix``: pose from the fix, omega 0, bias 0 (spec variances)."""
        self.kf.x = np.array([fix.x, fix.y, wrap_angle(fix.theta), 0.0, 0.0])
        P = np.zeros((5, 5))
        P[:3, :3] = self._R_pose
        P[3, 3] = _OMEGA_INITIAL_VARIANCE
        P[4, 4] = self._var_bias_initial
        self.kf.P = P
        self._valid = True

    # -- delayed fixes ---------------------------------------------------------------------

    def _apply_fixes(self, seq: int, fixes: Sequence[PoseFix]) -> list[Innovation]:
        """Apply each fix at its sample cycle, in sample order, then re-propagate to ``seq``."""
        innovations: list[Innovation] = []
        oldest = self._history[0].seq
        dirty: int | None = None  # index of the first entry whose successors are stale
        for fix in sorted(fixes, key=lambda f: f.sample_seq):
            if fix.quality == 0:
                self.rejected["pose_quality"] += 1
                continue
            if fix.sample_seq > seq:
                self.rejected["pose_future"] += 1
                continue
            if fix.sample_seq < oldest:
                self.rejected["pose_stale"] += 1
                continue
            index = self._index_at(fix.sample_seq)
            if dirty is not None:
                self._repropagate(dirty, index)
            cycle = self._history[index]
            if cycle.x is None:
                self._initialise(fix)
                cycle.fixes.append((fix, True))
            else:
                self._load(cycle)
                innovation = self._update_pose(fix)
                innovations.append(innovation)
                if innovation.accepted:
                    self._pose_rejections_in_row = 0
                    cycle.fixes.append((fix, False))
                else:
                    self._pose_rejections_in_row += 1
                    if self._pose_rejections_in_row > POSE_RESET_AFTER:
                        self._reset_pose(fix)
                        self.resets += 1
                        self._pose_rejections_in_row = 0
                        cycle.fixes.append((fix, True))
            self._store(cycle)
            dirty = index
        if dirty is not None:
            self._repropagate(dirty, len(self._history) - 1)
        return innovations

    def _index_at(self, sample_seq: int) -> int:
        """Return the index of the newest ring-buffer entry at or before ``sample_seq``."""
        for index in range(len(self._history) - 1, -1, -1):
            if self._history[index].seq <= sample_seq:
                return index
        raise AssertionError("sample_seq before the ring buffer")  # checked by the caller

    def _repropagate(self, start: int, stop: int) -> None:
        """Recompute entries start+1 .. stop from entry ``start`` with their stored inputs."""
        previous = self._history[start]
        for cycle in itertools.islice(self._history, start + 1, stop + 1):
            if previous.x is not None:
                self._load(previous)
                self._predict(cycle.dt, cycle.dphi, cycle.U)
                if cycle.gyro is not None:
                    self.kf.update(np.array([cycle.gyro]), _h_gyro_jacobian, _h_gyro,
                                   R=self._R_gyro)
            for fix, reset in cycle.fixes:
                if reset and previous.x is None:
                    self._initialise(fix)
                elif reset:
                    self._reset_pose(fix)
                else:
                    self._apply_pose(fix)
            if previous.x is not None or cycle.fixes:
                self._store(cycle)
            previous = cycle

    # -- output -----------------------------------------------------------------------------

    def _estimate(
        self, seq: int, predict_only: bool, innovations: tuple[Innovation, ...]
    ) -> Estimate:
        last = self._history[-1]
        if last.x is None or last.P is None:
            return Estimate(seq, 0.0, 0.0, 0.0, (0.0,) * 9, self._v, 0.0, 0.0, False,
                            predict_only, innovations)
        x, y, theta, omega, bias = last.x.tolist()
        return Estimate(seq, x, y, theta, tuple(last.P[:3, :3].ravel().tolist()), self._v,
                        omega, bias, True, predict_only, innovations)
