"""Emulated devices of the plant: motor drives, wheel encoders, the gyro, the pose sensor.

Each device is configured from one section of the robot description (:mod:`drivers.robot`)
and, where it is noisy, draws from its own seeded :class:`numpy.random.Generator`, so a run
is reproducible for a seed. ``exact=True`` (the ``ideal`` scenario) returns the true value
wherever a spec field cannot say "no effect" (encoder velocity, gyro saturation).

Every node follows the network-management state machine of :class:`NodeStateMachine`
(DISARMED → ARMED on ``NMT ARM``, FAULT and ESTOP latched until ``NMT CLEAR_FAULTS``). Only
the drives act on it: they produce torque only while ARMED, and their command watchdog
faults them when the controller falls silent. Events go to a shared list of
``(level, name, text)`` tuples that :class:`plant_emulator.plant.Plant` hands to the log.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from drivers.protocol import (
    NODE_NAMES,
    ErrorBits,
    EstopReason,
    ImuStatus,
    NmtCommand,
    NodeId,
    NodeState,
)
from drivers.robot import DriveSpec, EncoderSpec, GyroSpec, PoseSensorSpec

#: Event records: (level "INFO" | "WARNING" | "ERROR", name, text).
Event = tuple[str, str, str]

#: Error bits that stay set until ``NMT CLEAR_FAULTS``; the others report "since last read".
LATCHED_BITS = ErrorBits.WATCHDOG | ErrorBits.ESTOP

#: Quality [%] of a noise-free pose fix, and of every fix of a noisy sensor (it cannot tell
#: its own outliers: the estimator must gate them).
EXACT_FIX_QUALITY = 100
NOISY_FIX_QUALITY = 90

_SEQ_MODULUS = 1 << 16
_TIME_EPS_S = 1e-9


def _seq_is_newer(seq: int, last: int) -> bool:
    """Return True when 16-bit SYNC sequence ``seq`` is after ``last`` (wrap-aware)."""
    return 0 < (seq - last) % _SEQ_MODULUS < _SEQ_MODULUS // 2


class NormalStream:
    """Standard normal draws from ``rng``, generated in blocks (a scalar draw costs ~1 µs).

    :param rng: the device's generator
    :param block: draws per refill
    """

    def __init__(self, rng: np.random.Generator, block: int = 1024) -> None:
        self._rng = rng
        self._block = block
        self._values: list[float] = []
        self._next = 0

    def draw(self) -> float:
        """Return the next N(0, 1) value."""
        if self._next == len(self._values):
            self._values = self._rng.standard_normal(self._block).tolist()
            self._next = 0
        value = self._values[self._next]
        self._next += 1
        return value


class NodeStateMachine:
    """The network-management state machine and error bits of one node.

    ========== ============================ ===========================================
    state      entered by                   left by
    ========== ============================ ===========================================
    DISARMED   start, NMT DISARM,           NMT ARM → ARMED
               NMT CLEAR_FAULTS
    ARMED      NMT ARM (from DISARMED)      NMT DISARM, :meth:`fault`, :meth:`estop`
    FAULT      :meth:`fault`                NMT CLEAR_FAULTS → DISARMED
    ESTOP      :meth:`estop` (any state)    NMT CLEAR_FAULTS → DISARMED
    ========== ============================ ===========================================

    :param node: the node's id
    :param events: shared event list this node appends to
    """

    def __init__(self, node: NodeId, events: list[Event]) -> None:
        #: the node's id on the bus
        self.node = node
        #: node name as in the DBC (``drive_left`` …)
        self.name = NODE_NAMES[node]
        #: current state
        self.state = NodeState.DISARMED
        self._events = events
        self._latched = ErrorBits(0)
        self._transient = ErrorBits(0)

    def emit(self, level: str, topic: str, text: str) -> None:
        """Append an event named ``<node name>.<topic>``."""
        self._events.append((level, f"{self.name}.{topic}", text))

    def flag(self, bit: ErrorBits) -> None:
        """Set a reporting bit (latched ones stay until CLEAR_FAULTS, others until read)."""
        if bit & LATCHED_BITS:
            self._latched |= bit
        else:
            self._transient |= bit

    def report(self, *, clear: bool = True) -> tuple[int, int, int]:
        """Return (node id, state, error bits); clear the non-latched bits (read-to-clear)
        unless ``clear`` is false (a look that is not a report: the log's)."""
        # mostly no bits at all: the flag operations (Python code in enum) only when needed
        bits = self._latched | self._transient if self._transient else self._latched
        if clear and self._transient:
            self._transient = ErrorBits(0)
        return int(self.node), int(self.state), int(bits)

    def _enter(self, state: NodeState, why: str, level: str = "INFO") -> None:
        if state != self.state:
            self.emit(level, "state", f"{self.state.name} -> {state.name} ({why})")
            self.state = state

    def nmt(self, command: int) -> bool:
        """Apply an NMT command; return True when it armed the node."""
        if command == NmtCommand.ARM:
            if self.state == NodeState.DISARMED:
                self._enter(NodeState.ARMED, "NMT ARM")
                return True
            if self.state in (NodeState.FAULT, NodeState.ESTOP):
                self.emit("WARNING", "nmt",
                          f"ARM refused in {self.state.name}: send CLEAR_FAULTS first")
        elif command == NmtCommand.DISARM:
            if self.state == NodeState.ARMED:
                self._enter(NodeState.DISARMED, "NMT DISARM")
        elif command == NmtCommand.CLEAR_FAULTS:
            self._latched = ErrorBits(0)
            self._transient = ErrorBits(0)
            if self.state in (NodeState.FAULT, NodeState.ESTOP):
                self._enter(NodeState.DISARMED, "NMT CLEAR_FAULTS")
        else:
            self.emit("WARNING", "nmt", f"unknown NMT command {command} ignored")
        return False

    def fault(self, bit: ErrorBits, text: str) -> None:
        """Latch ``bit`` and enter FAULT (unless in ESTOP), with the ERROR event
        ``<node>.<bit name>`` (e.g. ``drive_left.watchdog``) saying ``text``."""
        self.flag(bit)
        self.emit("ERROR", str(bit.name).lower(), text)
        if self.state != NodeState.ESTOP:
            self._enter(NodeState.FAULT, str(bit.name), "ERROR")

    def estop(self, source_node: int, reason: int) -> None:
        """Enter ESTOP (latched) because node ``source_node`` sent E-stop ``reason``."""
        self.flag(ErrorBits.ESTOP)
        try:
            why = EstopReason(reason).name
        except ValueError:
            why = f"reason {reason}"
        self._enter(NodeState.ESTOP, f"E-stop from node {source_node}: {why}", "ERROR")


class MotorDrive:
    """A torque-controlled wheel drive: limit, first-order lag, NMT state, command watchdog.

    The output torque is zero unless the drive is ARMED and the last command had its enable
    flag set. Commands are clamped to ±``torque_limit_Nm`` on receipt and the output is
    clamped again after the lag, so nothing bypasses the limit. The lag is the exact
    zero-order-hold discretisation of ``T tau' = tau_cmd - tau`` per substep; a drive that
    leaves ARMED cuts its torque at once (bridge off). The watchdog faults an ARMED drive
    when no valid command arrived for ``watchdog_s`` since the last one (or since arming).

    :param node: the drive's node id
    :param spec: the drive's specification (true values)
    :param events: shared event list
    """

    def __init__(self, node: NodeId, spec: DriveSpec, events: list[Event]) -> None:
        #: the drive's specification
        self.spec = spec
        #: NMT state and error bits
        self.node = NodeStateMachine(node, events)
        #: torque applied to the wheel now [N m]
        self.torque_Nm = 0.0
        self._command_Nm = 0.0
        self._enabled = False
        self._last_seq: int | None = None
        self._last_command_t = 0.0
        self._clamping = False
        self._rejecting: ErrorBits | None = None
        # the lag's factor for the substep it was made for
        self._lag_dt = math.nan
        self._lag_factor = 0.0

    def nmt(self, command: int, t: float) -> None:
        """Apply an NMT command received at plant time ``t`` [s]; arming starts the watchdog."""
        if self.node.nmt(command):  # a new session: no held command, any seq accepted
            self._command_Nm, self._enabled = 0.0, False
            self._last_seq = None
            self._last_command_t = t
        if self.node.state != NodeState.ARMED:
            self.torque_Nm = 0.0

    def estop(self, source_node: int, reason: int) -> None:
        """Latch ESTOP and cut the torque at once."""
        self.node.estop(source_node, reason)
        self.torque_Nm = 0.0

    def command(self, torque_Nm: float, enable: bool, seq: int, t: float) -> None:
        """Receive a torque command [N m] for SYNC ``seq`` at plant time ``t`` [s].

        A non-finite torque (BAD_COMMAND) or a ``seq`` not after the last accepted one
        (STALE_COMMAND) is rejected: it does not feed the watchdog. An accepted command is
        held until the next one and applied only while ARMED.
        """
        problem = None
        if not math.isfinite(torque_Nm):
            problem = ErrorBits.BAD_COMMAND
        elif self._last_seq is not None and not _seq_is_newer(seq, self._last_seq):
            problem = ErrorBits.STALE_COMMAND
        if problem is not None:
            self.node.flag(problem)
            if self._rejecting != problem:
                self.node.emit("WARNING", "command",
                               f"torque command {torque_Nm!r} (seq {seq}) rejected: "
                               f"{problem.name}")
            self._rejecting = problem
            return
        self._rejecting = None
        self._last_seq = seq
        if self.node.state != NodeState.ARMED:
            return
        self._last_command_t = t
        limit = self.spec.torque_limit_Nm
        clamped = min(limit, max(-limit, torque_Nm))
        if clamped != torque_Nm:
            self.node.flag(ErrorBits.TORQUE_LIMITED)
            if not self._clamping:
                self.node.emit("WARNING", "torque_limited",
                               f"torque command {torque_Nm:.3f} N m (seq {seq}) clamped to "
                               f"{clamped:.3f} N m")
        self._clamping = clamped != torque_Nm
        if enable != self._enabled:
            self.node.emit("INFO", "enable",
                           f"torque {'enabled' if enable else 'disabled'} by command seq {seq}")
        self._command_Nm, self._enabled = clamped, enable

    def update(self, t: float, dt: float) -> float:
        """Run the watchdog at plant time ``t`` and return the torque [N m] for [t, t + dt]."""
        node = self.node
        if node.state != NodeState.ARMED:
            self.torque_Nm = 0.0
            return 0.0
        if t - self._last_command_t >= self.spec.watchdog_s - _TIME_EPS_S:
            last = self._last_command_t
            node.fault(ErrorBits.WATCHDOG,
                       f"no valid torque command for {1e3 * (t - last):.1f} ms (the last at "
                       f"plant time {last:.4f} s): torque off at plant time {t:.4f} s; send "
                       "CLEAR_FAULTS, then ARM")
            self.torque_Nm = 0.0
            return 0.0
        target = self._command_Nm if self._enabled else 0.0
        lag = self.spec.torque_lag_s
        if lag > 0.0:
            if dt != self._lag_dt:  # the substep is fixed: its factor is made once
                self._lag_dt, self._lag_factor = dt, -math.expm1(-dt / lag)
            target = self.torque_Nm + (target - self.torque_Nm) * self._lag_factor
        limit = self.spec.torque_limit_Nm
        # min(limit, max(-limit, target)) without the calls, in the substep loop (NaN
        # included: -limit)
        low = target if target > -limit else -limit  # noqa: FURB136
        self.torque_Nm = low if low < limit else limit  # noqa: FURB136
        return self.torque_Nm


class WheelEncoder:
    """Incremental wheel encoder and the drive's ODrive-style PLL velocity estimate.

    Position: ``floor(phi / rad_per_count)`` counts (``exact``: rounded to nearest, the wire
    carries integer counts either way). Velocity: the ODrive encoder PLL (``pll_kp = 2 bw``,
    ``pll_ki = kp² / 4``, critically damped, on integer counts with its snap to zero below
    ``0.5 dt ki`` counts/s), run on the count of the linearly interpolated wheel angle with at
    least ``PLL_STEPS_PER_KP`` iterations per 1/kp, so it is stable for any substep. With
    ``exact`` the velocity is the true wheel speed.

    :param spec: the encoder's specification
    :param exact: report true values (the ``ideal`` scenario)
    """

    #: PLL iterations per 1/kp (ODrive: 8 kHz at bw = 1000 rad/s gives 4)
    PLL_STEPS_PER_KP = 4.0

    def __init__(self, spec: EncoderSpec, exact: bool = False) -> None:
        self.spec = spec
        self.exact = exact
        self._counts_per_rad = 1.0 / spec.rad_per_count
        self._kp = 2.0 * spec.pll_bandwidth_rad_s
        self._ki = 0.25 * self._kp**2
        self._pos_counts = 0.0
        self._vel_counts = 0.0
        # the PLL's iterations for the substep they were made for: (n, h, kp h, ki h, snap)
        self._step_dt = math.nan
        self._steps = (1, 0.0, 0.0, 0.0, 0.0)

    def reset(self, phi: float, phi_dot: float) -> None:
        """Lock the PLL onto wheel angle ``phi`` [rad] and speed ``phi_dot`` [rad/s]."""
        self._pos_counts = phi * self._counts_per_rad
        self._vel_counts = phi_dot * self._counts_per_rad

    def update(self, phi_start: float, phi_end: float, dt: float) -> None:
        """Run the PLL over one substep of ``dt`` seconds in which phi went start → end [rad]."""
        if self.exact:
            return
        if dt != self._step_dt:  # the substep is fixed: its PLL steps are made once
            n = max(1, math.ceil(self._kp * dt * self.PLL_STEPS_PER_KP - 1e-9))
            h = dt / n
            self._step_dt = dt
            self._steps = (n, h, self._kp * h, self._ki * h, 0.5 * self._ki * h)
        n, h, kp_h, ki_h, snap = self._steps
        pos, vel = self._pos_counts, self._vel_counts
        step = (phi_end - phi_start) * self._counts_per_rad / n
        meas = phi_start * self._counts_per_rad
        floor = math.floor
        for _ in range(n):
            meas += step
            pos += h * vel
            delta = floor(meas) - floor(pos)
            pos += kp_h * delta
            vel += ki_h * delta
            if -snap < vel < snap:  # abs(vel) < snap, without the call
                vel = 0.0
        self._pos_counts, self._vel_counts = pos, vel

    def read(self, phi: float, phi_dot: float) -> tuple[int, float]:
        """Return (counts, velocity estimate [rad/s]) at wheel angle ``phi`` [rad]."""
        if self.exact:
            return round(phi * self._counts_per_rad), phi_dot
        return math.floor(phi * self._counts_per_rad), self._vel_counts * self.spec.rad_per_count


class Gyro:
    """MEMS yaw-rate gyro: bias random walk, white noise, quantisation, saturation.

    ``rate = clip(q(theta_dot + b + sigma n), ±range)`` with ``sigma = noise_density /
    sqrt(sample_period_s)`` (the density at the SYNC sample rate), ``q`` rounding to
    ``resolution`` (0: none), and the bias ``b`` starting at N(0, bias_initial²) and walking
    by ``bias_random_walk sqrt(dt)`` per substep. A clipped sample sets
    :attr:`~drivers.protocol.ImuStatus.SATURATED` in the status and SENSOR_FAULT in the
    node's error bits. With ``exact`` the rate is the true one.

    :param spec: the gyro's specification
    :param sample_period_s: SYNC period [s]
    :param rng: the gyro's generator
    :param events: shared event list
    :param exact: report true values (the ``ideal`` scenario)
    """

    def __init__(
        self,
        spec: GyroSpec,
        sample_period_s: float,
        rng: np.random.Generator,
        events: list[Event],
        exact: bool = False,
    ) -> None:
        self.spec = spec
        self.exact = exact
        self.node = NodeStateMachine(NodeId.IMU, events)
        self._normal = NormalStream(rng)
        self._sigma = spec.noise_density / math.sqrt(sample_period_s)
        #: current bias [rad/s]
        self.bias = 0.0 if exact else spec.bias_initial * self._normal.draw()
        self._saturated = False

    def walk(self, dt: float) -> None:
        """Advance the bias random walk by ``dt`` seconds."""
        if not self.exact and self.spec.bias_random_walk > 0.0:
            self.bias += self.spec.bias_random_walk * math.sqrt(dt) * self._normal.draw()

    def read(self, theta_dot: float) -> tuple[float, int]:
        """Return (yaw rate [rad/s], :class:`~drivers.protocol.ImuStatus` bits) now."""
        if self.exact:
            return theta_dot, 0
        rate = theta_dot + self.bias
        if self._sigma > 0.0:
            rate += self._sigma * self._normal.draw()
        if self.spec.resolution > 0.0:
            rate = round(rate / self.spec.resolution) * self.spec.resolution
        limit = self.spec.range_rad_s
        saturated = abs(rate) > limit
        if saturated:
            rate = math.copysign(limit, rate)
            self.node.flag(ErrorBits.SENSOR_FAULT)
            if not self._saturated:
                self.node.emit("WARNING", "saturated",
                               f"yaw rate {theta_dot:.3f} rad/s beyond the range ±{limit} rad/s")
        self._saturated = saturated
        return rate, int(ImuStatus.SATURATED) if saturated else 0


@dataclass(frozen=True, slots=True)
class PoseFix:
    """One absolute fix of the axle midpoint (``base_link`` in ``world``)."""

    #: position [m], world
    x: float
    #: position [m], world
    y: float
    #: heading [rad], wrapped to [-pi, pi]
    theta: float
    #: fix quality [%]
    quality: int
    #: SYNC sequence at which the fix was sampled
    sample_seq: int


def wrap_angle(angle: float) -> float:
    """Return ``angle`` [rad] wrapped to [-pi, pi]."""
    return math.atan2(math.sin(angle), math.cos(angle))


class PoseSensor:
    """Absolute pose sensor (motion-capture / UWB style) at ``rate_hz`` with latency.

    Sampled on the first SYNC at or after each multiple of 1/rate_hz of plant time; a fix is
    lost with ``dropout_prob``, otherwise it carries Gaussian noise (``sigma_xy_m`` per axis,
    ``sigma_theta_rad``) and with ``outlier_prob`` a position jump of ``outlier_m`` in a
    uniformly random direction. It is released by the first :meth:`sample` at plant time
    >= sample time + ``latency_s``. With ``exact`` the fixes are the truth (still at the
    rate and with the spec's latency).

    :param spec: the sensor's specification
    :param rng: the sensor's generator
    :param events: shared event list
    :param exact: report true values (the ``ideal`` scenario)
    """

    def __init__(
        self,
        spec: PoseSensorSpec,
        rng: np.random.Generator,
        events: list[Event],
        exact: bool = False,
    ) -> None:
        self.spec = spec
        self.exact = exact
        self.node = NodeStateMachine(NodeId.POSE_SENSOR, events)
        self._rng = rng
        self._next_index = 0
        self._pending: list[tuple[float, PoseFix]] = []

    def sample(self, t: float, seq: int, pose: Sequence[float]) -> list[PoseFix]:
        """Sample at plant time ``t`` [s] if a fix is due; return the fixes released now.

        :param pose: true axle midpoint (x [m], y [m], theta [rad]) in ``world``
        """
        spec = self.spec
        if t >= self._next_index / spec.rate_hz - _TIME_EPS_S:
            self._next_index = math.floor(t * spec.rate_hz + _TIME_EPS_S) + 1
            fix = self._measure(seq, pose)
            if fix is not None:
                self._pending.append((t + spec.latency_s, fix))
        released = [fix for due, fix in self._pending if t >= due - _TIME_EPS_S]
        if released:
            self._pending = [(due, fix) for due, fix in self._pending if t < due - _TIME_EPS_S]
        return released

    def _measure(self, seq: int, pose: Sequence[float]) -> PoseFix | None:
        x, y, theta = pose
        if self.exact:
            return PoseFix(x, y, wrap_angle(theta), EXACT_FIX_QUALITY, seq)
        spec, rng = self.spec, self._rng
        if rng.random() < spec.dropout_prob:
            return None
        nx, ny, nt = rng.standard_normal(3).tolist()
        x += spec.sigma_xy_m * nx
        y += spec.sigma_xy_m * ny
        theta += spec.sigma_theta_rad * nt
        if rng.random() < spec.outlier_prob:
            direction = rng.uniform(-math.pi, math.pi)
            x += spec.outlier_m * math.cos(direction)
            y += spec.outlier_m * math.sin(direction)
        return PoseFix(x, y, wrap_angle(theta), NOISY_FIX_QUALITY, seq)
