"""Motor drivers: the host side of the wheel drives, behind one interface.

The controller talks to its two wheel drives only through a :class:`MotorDriver`. As in
python-can's ``BusABC``, the base class holds the policy and the back-ends fill in small
frame-level hooks:

* the base clips torques to the robot's limit (a counted, logged policy, never hidden in
  the encoding), refuses non-finite torques, keeps the arm/enable state and the cycle
  ``seq``, waits (bounded) for the drives to arm, and names faults;
* a back-end says which frames it consumes (:attr:`MotorDriver.accepted_ids`, the kernel
  filters on SocketCAN), decodes them (:meth:`MotorDriver._handle_frame`), and builds the
  frames that arm, command, stop and disarm its drives.

Back-ends are one package each under ``drivers/backends/<name>/``, registered by name in
the ``wmr_hil.drives`` entry-point group and imported only when asked for
(:func:`drivers.backends.driver_class`), so a back-end that fails to import breaks only
itself. Besides the frame hooks, a back-end class says what the rest of the rig needs to
know of it, so that no other module names a back-end: :attr:`MotorDriver.settings_class`
(its ``[drives.<name>]`` table and ``--drive-kwargs``), :attr:`MotorDriver.plant` (its
emulated drives), :attr:`MotorDriver.sensor_sets` and :meth:`MotorDriver.report` (what
run.json says of its traffic). docs/backends.md walks through adding one.

Conventions: wheel 0 is the left wheel, wheel 1 the right (docs/architecture.md); torques are wheel
torques [N m] and angles wheel angles [rad], positive for forward rolling, whatever the
gear ratio and the motor's mounting; times are seconds.
"""

from __future__ import annotations

import abc
import collections
import math
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, ClassVar

import can

from drivers.errors import ConfigError, DriverFaultError, WmrError
from drivers.protocol import EstopReason
from drivers.robot import RobotDescription

__all__ = [
    "WHEELS",
    "DriveFault",
    "EventSink",
    "MotorDriver",
    "NoSettings",
    "SendFrame",
    "StatusSink",
    "WheelSample",
]


#: Wheel labels, by wheel index.
WHEELS: tuple[str, str] = ("left", "right")

#: Sends one frame on the bus.
SendFrame = Callable[[can.Message], None]
#: Receives an event for ``/events``: ``(level, name, text)``.
EventSink = Callable[[str, str, str], None]
#: Receives every drive heartbeat: ``(node, state, error)``.
StatusSink = Callable[[int, int, int], None]


@dataclass(frozen=True)
class WheelSample:
    """One wheel's encoder sample, at the wheel.

    :param angle_rad: cumulative wheel angle [rad], positive rolling forward
    :param rate_rad_s: wheel rate [rad/s], positive rolling forward
    :param stamp_s: when it was sampled or, failing that, received (``time.time()`` [s])
    :param seq: the control cycle it belongs to (synchronous drives); None otherwise
    """

    angle_rad: float
    rate_rad_s: float
    stamp_s: float
    seq: int | None = None

    def age_s(self, now_s: float) -> float:
        """Age at ``now_s`` (``time.time()`` [s]); never negative."""
        return max(0.0, now_s - self.stamp_s)

    def angle_after(self, dt_s: float) -> float:
        """The angle dead-reckoned ``dt_s`` [s] past the sample at its rate [rad]."""
        return self.angle_rad + self.rate_rad_s * dt_s


@dataclass(frozen=True)
class DriveFault:
    """A fault the drives reported or a watchdog on them expired.

    :param reason: short text for the stop event and run.json's ``exit_reason``
    :param error: the exception to raise once the drives are stopped
    :param estop: E-stop the bus with this reason on the way down (None: just disarm)
    """

    reason: str
    error: WmrError
    estop: EstopReason | None = None


@dataclass(frozen=True)
class NoSettings:
    """The settings of a back-end that has none (an empty ``[drives.<name>]`` table)."""


class MotorDriver(abc.ABC):
    """The two wheel drives, seen from the controller.

    Call order: :meth:`handle` every received frame whose id is in :attr:`accepted_ids`;
    :meth:`arm` once the drives are :meth:`present`; per cycle :meth:`begin_cycle`,
    :meth:`wheel_samples`, :meth:`command` and :meth:`fault`; :meth:`disarm` at the end
    (safe to call twice, as python-can's ``shutdown``).

    Parameters
    ----------
    send
        Sends one frame (the node's bus).
    description
        The robot description; ``drives.torque_limit_Nm`` bounds every command.
    lockstep
        The run's clock is lock-step (synchronous back-ends only).
    period_s
        The control period [s], for drives that are told it (e.g. a CiA 402 drive's
        0x1006 communication cycle period); None: not known.
    events
        Receives the driver's events (clipping, EMCY, ...) for ``/events``.
    status
        Receives every drive heartbeat, for ``/bus/heartbeat``.

    Raises
    ------
    drivers.errors.ConfigError
        When a back-end cannot drive the robot as described, or ``lockstep`` is asked of an
        asynchronous back-end.
    """

    #: back-end name (as registered in the ``wmr_hil.drives`` entry points)
    name: ClassVar[str]
    #: True if the drives sample and answer on the controller's SYNC (lock-step capable)
    synchronous: ClassVar[bool]
    #: the frozen dataclass of the back-end's settings: its ``[drives.<name>]`` table in the
    #: robot description, and the keys of ``--drive-kwargs`` (a ``_validate`` method checks)
    settings_class: ClassVar[type[Any]] = NoSettings
    #: ``"module:function"`` of the emulated drives the plant runs for ``--drives <name>``;
    #: imported only by the plant, called as :func:`drivers.backends.native.plant.serve`
    plant: ClassVar[str]
    #: the sensor sets (:data:`drivers.sensors.SENSOR_SETS`) it runs with, its default first
    sensor_sets: ClassVar[tuple[str, ...]] = ("none",)
    #: flags kept as aliases of ``--drive-kwargs`` keys: flag -> (key, help)
    flag_aliases: ClassVar[Mapping[str, tuple[str, str]]] = MappingProxyType({})
    #: how messages name the drives (e.g. ``"ODrive"``)
    label: ClassVar[str] = ""

    def __init__(self, send: SendFrame, description: RobotDescription, *,
                 lockstep: bool = False, events: EventSink | None = None,
                 status: StatusSink | None = None, period_s: float | None = None) -> None:
        if lockstep and not self.synchronous:
            raise ConfigError(self.lockstep_refusal())
        self._send = send
        self.description = description
        self.lockstep = lockstep
        #: the control period [s]; None: not known
        self.period_s = period_s
        self._events = events
        self._status = status
        #: wheel torque limit, symmetric [N m]
        self.torque_limit_Nm = description.drives.torque_limit_Nm
        #: the drives are armed (enabled) and take torque commands
        self.armed = False
        #: current control cycle (unwrapped)
        self.seq = 0
        #: torque commands sent (pairs)
        self.commands = 0
        #: commands clipped to the torque limit, per wheel label
        self.clipped: collections.Counter[str] = collections.Counter()
        #: rejected frames per reason (the native decoder's reasons)
        self.rejected: collections.Counter[str] = collections.Counter()
        #: ``(reason, frame_id, one-line text)`` of the latest rejection
        self.last_rejection: tuple[str, int, str] | None = None
        #: frames of another cycle, and repeated frames of this one
        self.stale_frames = 0
        self.duplicate_frames = 0
        self._clipping = [False, False]
        self._accepted_ids = self.frame_ids(description)
        #: asynchronous drives: the period of their encoder samples [s] (0: synchronous)
        self.sample_period_s = 0.0

    # -- what the rest of the rig knows of the back-end -------------------------------------

    @classmethod
    def lockstep_refusal(cls) -> str:
        """One line: why an asynchronous back-end cannot run lock-step."""
        return (f"{cls.label} drives have no SYNC; lock-step needs synchronous drives "
                "(--drives native)")

    @classmethod
    def bus_timing_refusal(cls, lockstep: bool) -> str | None:
        """One line: why ``--bus-timing`` (the modeled wire, docs/bus-timing.md) cannot run
        with these drives, in lock-step or real time; None when it can (the default for
        synchronous drives: the model times the SYNC cycle's frames)."""
        if cls.synchronous:
            return None
        return ("--bus-timing models the SYNC cycle's frames: it needs synchronous drives "
                "(--drives)")

    @classmethod
    def settings_of(cls, description: RobotDescription) -> Any:
        """This back-end's settings in ``description`` (its ``[drives.<name>]`` table)."""
        return description.drives.settings(cls.name)

    @classmethod
    def command_watchdog_s(cls, description: RobotDescription) -> float:
        """How long the drives run on without a torque command before they cut torque [s]
        (default: ``drives.watchdog_s``)."""
        return description.drives.watchdog_s

    @classmethod
    def frame_rates(cls, description: RobotDescription, rate_hz: float
                    ) -> tuple[dict[str, float], dict[str, int]]:
        """The drives' frames at control rate ``rate_hz`` [Hz], both directions: frame name
        -> rate [1/s], and frame name -> data length [bytes] (for the bus load)."""
        return {}, {}

    @classmethod
    def report(cls, description: RobotDescription, rate_hz: float) -> dict[str, Any]:
        """What run.json says of the back-end (``controller.drive_report``), so that
        ``logs/`` and the supervisor need not know it: whether it is synchronous, its frame
        rates [1/s] and data lengths [bytes] at ``rate_hz``, the ids it consumes, its
        settings."""
        import dataclasses

        rates, lengths = cls.frame_rates(description, rate_hz)
        return {"name": cls.name, "synchronous": cls.synchronous,
                "command_watchdog_s": cls.command_watchdog_s(description), "frame_rates": rates,
                "frame_lengths": lengths,
                "frame_ids": sorted(cls.frame_ids(description)),
                "settings": dataclasses.asdict(cls.settings_of(description))}

    # -- frames in ---------------------------------------------------------------------

    @classmethod
    @abc.abstractmethod
    def frame_ids(cls, description: RobotDescription) -> frozenset[int]:
        """The 11-bit ids this back-end consumes for the robot ``description``.

        A class method, so that a node can set its kernel filters (SocketCAN) before it
        opens the bus and creates the driver.

        :raises ConfigError: when the description does not suit the back-end
        """

    @property
    def accepted_ids(self) -> frozenset[int]:
        """The 11-bit ids this driver consumes (:meth:`frame_ids`)."""
        return self._accepted_ids

    def handle(self, msg: can.Message) -> bool:
        """Consume one received frame of :attr:`accepted_ids`.

        :returns: False when the frame was rejected (counted in :attr:`rejected`, described
            in :attr:`last_rejection`)
        """
        return self._handle_frame(msg)

    def _reject(self, reason: str, frame_id: int, text: str) -> bool:
        """Count a rejected frame; returns False for :meth:`handle`."""
        self.rejected[reason] += 1
        self.last_rejection = (reason, frame_id, text)
        return False

    def _event(self, level: str, name: str, text: str) -> None:
        if self._events is not None:
            self._events(level, name, text)

    def _report_status(self, node: int, state: int, error: int) -> None:
        if self._status is not None:
            self._status(node, state, error)

    # -- start -------------------------------------------------------------------------

    @abc.abstractmethod
    def present(self) -> bool:
        """Whether every drive has been heard from (a heartbeat)."""

    @abc.abstractmethod
    def missing(self) -> list[str]:
        """Names of the drives not heard from yet, left first."""

    def arm(self, pump: Callable[[float], None], timeout_s: float) -> None:
        """Arm the drives and wait until they confirm it.

        :param pump: receives frames for up to the given seconds (and :meth:`handle` s them)
        :param timeout_s: how long the drives get to confirm [s]
        :raises DriverFaultError: when they do not confirm in time (one line, naming the
            drive and its decoded errors); the drives are disarmed first, as they are when
            ``pump`` raises (KeyboardInterrupt: a stop requested meanwhile)
        """
        self._send_all(self._arm_frames())
        deadline = time.perf_counter() + timeout_s
        try:
            while not self._arm_confirmed():
                if time.perf_counter() > deadline:
                    raise DriverFaultError(self._arm_failure(timeout_s))
                self._send_all(self._keepalive_frames())
                pump(0.02)
        except BaseException:  # a timeout, or a stop requested while the drives arm
            self._send_all(self._disarm_frames())
            raise
        self.armed = True
        self._clipping = [False, False]

    # -- per cycle ---------------------------------------------------------------------

    def begin_cycle(self, seq: int) -> None:
        """Start control cycle ``seq`` (unwrapped)."""
        self.seq = seq

    def sync_frame(self, seq: int) -> can.Message | None:
        """Cycle ``seq``'s SYNC frame, made ahead (in the slack of the cycle before); None
        for asynchronous drives, which get no SYNC (the default)."""
        return None

    def send_sync(self, seq: int, frame: can.Message) -> None:
        """Send cycle ``seq``'s SYNC ``frame`` (:meth:`sync_frame`): the cycle's samples
        are those the drives take on it."""
        self._send(frame)

    def host_heartbeat(self, armed: bool, counter: int) -> can.Message | None:
        """The controller's own heartbeat frame, sent about every 100 ms after a cycle's
        torques, if the drives' protocol has one (default: None).

        :param armed: the drives are armed
        :param counter: heartbeats sent so far, modulo 256
        """
        return None

    @abc.abstractmethod
    def wheel_samples(self) -> tuple[WheelSample | None, WheelSample | None]:
        """The encoder samples to use this cycle, (left, right); None for a missing one.

        Synchronous drives: the samples of the current cycle. Asynchronous drives: the
        latest sample of each wheel, whatever its age (:meth:`WheelSample.age_s`).
        """

    def samples_complete(self) -> bool:
        """Whether both wheels' samples for this cycle are in."""
        left, right = self.wheel_samples()
        return left is not None and right is not None

    def command(self, tau1: float, tau2: float) -> tuple[float, float]:
        """Send the wheel torques of the current cycle (left, right) [N m].

        Torques beyond the limit are clipped to it; each clipped command is counted in
        :attr:`clipped`, and the start of every clipping episode is an event. Disarmed
        drives get zero torque, not enabled.

        :returns: the torques as sent, at the wheel, after clipping and wire resolution [N m]
        :raises DriverFaultError: for a torque that is not a finite number (nothing is sent)
        """
        if not (math.isfinite(tau1) and math.isfinite(tau2)):
            raise DriverFaultError(f"refusing non-finite wheel torques ({tau1}, {tau2}) N m")
        limited = [tau1, tau2]
        lim = self.torque_limit_Nm
        for wheel, tau in enumerate(limited):
            clip = tau > lim or tau < -lim
            if clip:
                limited[wheel] = lim if tau > lim else -lim
                self.clipped[WHEELS[wheel]] += 1
                if not self._clipping[wheel]:
                    self._event("WARNING", "torque_clipped",
                                f"{WHEELS[wheel]} torque {tau:.4g} N m clipped to "
                                f"{limited[wheel]:g} N m at cycle {self.seq}")
            self._clipping[wheel] = clip
        if not self.armed:
            limited = [0.0, 0.0]
        frames, sent = self._torque_frames(limited[0], limited[1], self.armed)
        self._send_all(frames)
        self.commands += 1
        return sent

    @abc.abstractmethod
    def fault(self, now: float, heartbeat_timeout_s: float) -> DriveFault | None:
        """The drives' fault, or a drive silent for over ``heartbeat_timeout_s`` [s], if any.

        :param now: ``time.perf_counter()`` [s]
        """

    @abc.abstractmethod
    def fault_names(self) -> list[str]:
        """Every error the drives report now, by name (``'<drive>: <ERROR>'``)."""

    # -- stop --------------------------------------------------------------------------

    def disarm(self, *, estop: EstopReason | None = None) -> bool:
        """Command zero torque, optionally E-stop, and disarm. Safe to call twice.

        :returns: whether anything was sent (nothing when already disarmed and no E-stop)
        """
        if not self.armed and estop is None:
            return False
        self._send_all(self._zero_frames())
        if estop is not None:
            self._send_all(self._estop_frames(estop))
        self._send_all(self._disarm_frames())
        self.armed = False
        return True

    # -- reporting ---------------------------------------------------------------------

    def stats(self) -> dict[str, object]:
        """Counts for run.json."""
        return {"backend": self.name, "commands": self.commands, "clipped": dict(self.clipped),
                "rejected_frames": dict(self.rejected), "stale_frames": self.stale_frames,
                "duplicate_frames": self.duplicate_frames, "faults": self.fault_names()}

    # -- back-end hooks ------------------------------------------------------------------

    def _send_all(self, frames: Iterable[can.Message]) -> None:
        for msg in frames:
            self._send(msg)

    @abc.abstractmethod
    def _handle_frame(self, msg: can.Message) -> bool:
        """Decode and use one frame; return False after :meth:`_reject`."""

    @abc.abstractmethod
    def _arm_frames(self) -> list[can.Message]:
        """Frames that configure and arm both drives."""

    @abc.abstractmethod
    def _arm_confirmed(self) -> bool:
        """Whether both drives confirmed the arm."""

    @abc.abstractmethod
    def _arm_failure(self, timeout_s: float) -> str:
        """One line: which drive did not arm in ``timeout_s``, in what state, with what errors."""

    def _keepalive_frames(self) -> list[can.Message]:
        """Frames that keep the drives' command watchdogs fed while waiting (default none)."""
        return []

    @abc.abstractmethod
    def _torque_frames(self, tau1: float, tau2: float, enable: bool
                       ) -> tuple[list[can.Message], tuple[float, float]]:
        """Frames commanding the (limited) wheel torques, and the torques as sent [N m]."""

    @abc.abstractmethod
    def _zero_frames(self) -> list[can.Message]:
        """Frames commanding zero torque, not enabled."""

    @abc.abstractmethod
    def _estop_frames(self, reason: EstopReason) -> list[can.Message]:
        """Frames that E-stop the drives."""

    @abc.abstractmethod
    def _disarm_frames(self) -> list[can.Message]:
        """Frames that disarm both drives (idle, no torque)."""
