"""The ``cia402`` back-end's host side: two CiA 402 axes in cyclic synchronous torque mode.

The controller is the CANopen NMT master and SYNC producer of the drives' bus. Objects and
the wire are :mod:`drivers.backends.cia402.objects` and :mod:`drivers.backends.cia402.codec`;
settings are the ``[drives.cia402]`` table
(:class:`~drivers.backends.cia402.settings.Cia402Settings`), gear ratio and motor direction
the robot description's ``[drives]``.

* **set-up** (the first :meth:`Cia402Drives.arm`, and after a node booted again): per node,
  NMT reset communication and the wait for its boot-up; then by SDO (``canopen``'s client,
  against the drives' EDS): 0x1000 device type and 0x1018 identity checked against the EDS,
  0x1005 COB-ID SYNC, 0x1019 synchronous counter overflow value (``sync_counter``; 0x1006
  at 0 meanwhile), 0x1006 communication cycle period = the control period, 0x1017
  producer heartbeat time, the PDOs it does not use disabled and the cyclic ones of
  :func:`codec.pdo_layout` mapped (COB-ID invalid, transmission type 1, RPDO event timer =
  the command watchdog, mapping count 0, entries, count, COB-ID valid), 0x6060 = 10
  checked in 0x6061, 0x6076 motor rated torque and 0x608F position encoder resolution
  read (unless the settings give them). A drive that aborts a transfer is refused in one line naming the object and the
  abort (:class:`~drivers.errors.ConfigError`, exit status 2). canopen's ``Network`` does
  not own the bus: its ``bus`` is a queue that the caller's thread empties onto ours, and
  received frames reach it (``network.notify``) from :meth:`Cia402Drives.handle`, while the
  SDO client, which blocks, runs in a worker thread.
* **arm**: NMT start (confirmed by the heartbeat), then the CiA 402 state machine by SDO:
  0x6040 controlword written (fault reset on a rising bit 7, disable voltage out of quick
  stop, shutdown, switch on, enable operation), 0x6041 statusword read back, until every
  axis is in Operation enabled. No SYNC goes out before the controller's first cycle: the
  drives number the SYNCs as cycles (the logs join on them).
* **every cycle** (no SDO, no canopen object): the controller sends the SYNC
  (:meth:`Cia402Drives.sync_frame`: its counter is the cycle modulo ``sync_counter``, or
  none); the drives sample on it and answer with their
  TPDOs (statusword and torque actual; position and velocity actual), decoded with
  ``struct`` into the cycle's :class:`~drivers.motor.WheelSample`; the torques go out in
  the RPDOs (controlword enable operation, target torque in per mille of 0x6076), which
  the drives apply on the next SYNC.
* **faults**: a silent heartbeat (real time), a node out of NMT operational, an axis in
  Fault (its EMCY error codes named, :func:`objects.emcy_name`), or out of Operation
  enabled while armed; EMCYs are events (``/events``).
* **stop**: zero torque; E-stop: quick stop (kept until the next arm, and reported as a
  fault once an axis shows it); disarm: shutdown; each followed by a SYNC so that it is
  applied even when the loop sends no more.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

import can

from drivers import protocol
from drivers.backends.cia402 import codec, objects
from drivers.backends.cia402.objects import Command, NmtState, State
from drivers.backends.cia402.settings import VELOCITY_UNITS, Cia402Settings, load_eds
from drivers.errors import ConfigError, DriverFaultError, WatchdogError
from drivers.motor import (
    WHEELS,
    DriveFault,
    EventSink,
    MotorDriver,
    SendFrame,
    StatusSink,
    WheelSample,
)
from drivers.protocol import EstopReason
from drivers.robot import RobotDescription

if TYPE_CHECKING:
    import canopen
    from canopen.objectdictionary import ODVariable

#: NMT command specifiers (CiA 301)
NMT_START = 0x01
NMT_RESET_COMMUNICATION = 0x82
#: EMCY error codes of the drives' communication watchdogs, named ``WATCHDOG`` in
#: :meth:`Cia402Drives.fault_names`
WATCHDOG_EMCY = frozenset({objects.EMCY_COMMUNICATION, objects.EMCY_HEARTBEAT,
                           objects.EMCY_RPDO_TIMEOUT})
#: the caller's thread pumps frames in slices this long while SDO transfers run [s]
SETUP_PUMP_S = 0.002
#: native frames a CiA 402 bus may carry besides the drives: the native sensors'
SENSOR_NODES = (protocol.NodeId.IMU, protocol.NodeId.POSE_SENSOR)
_TWO_PI = 2.0 * math.pi


def _sync(counter: int | None) -> can.Message:
    """A SYNC frame, with ``counter`` (1..240) or without (None); a new one each time: the bus
    stamps what it sends."""
    return can.Message(arbitration_id=codec.SYNC_ID, is_extended_id=False,
                       data=b"" if counter is None else bytes((counter,)))


#: data length of each kind of frame consumed
_LENGTHS = {"status": codec.TPDO_STATUS.size, "motion": codec.TPDO_MOTION.size,
            "heartbeat": 1, "emcy": codec.EMCY.size, "sdo": 8}
#: controlword that moves an axis one step towards Operation enabled, by state (Fault and
#: Fault reaction active: see Cia402Drives._enable)
_TOWARDS_ENABLED = {
    State.NOT_READY_TO_SWITCH_ON: Command.DISABLE_VOLTAGE,
    State.SWITCH_ON_DISABLED: Command.SHUTDOWN,
    State.READY_TO_SWITCH_ON: Command.SWITCH_ON,
    State.SWITCHED_ON: Command.ENABLE_OPERATION,
    State.OPERATION_ENABLED: Command.ENABLE_OPERATION,
    State.QUICK_STOP_ACTIVE: Command.DISABLE_VOLTAGE,
}
_CW = {cmd: objects.controlword_of(cmd) for cmd in Command}
_FAULTED = (State.FAULT, State.FAULT_REACTION_ACTIVE)


def node_frame_ids(node: int, layout: str) -> dict[str, int]:
    """Every id of CiA 301's pre-defined connection set that a drive ``node`` uses in
    ``layout``, both directions: name -> id (``TPDO1``, ``RPDO1``, ``EMCY``, ...)."""
    axes = (0, 1) if layout == "dual_axis" else (0,)
    ids = {"EMCY": codec.emcy_id(node), "SDO_TX": codec.sdo_tx_id(node),
           "SDO_RX": codec.sdo_rx_id(node), "HEARTBEAT": codec.heartbeat_id(node)}
    for axis in axes:
        pdos = codec.pdo_layout(axis)
        ids[f"RPDO{pdos.rpdo}"] = codec.rpdo_id(pdos.rpdo, node)
        for n in pdos.tpdos:
            ids[f"TPDO{n}"] = codec.tpdo_id(n, node)
    return ids


def sensor_collisions(settings: Cia402Settings) -> dict[int, list[str]]:
    """Native sensor frames (name and id) among the CANopen ids of each drive node.

    A CiA 402 bus may still carry the native IMU and pose sensor nodes (whose frames sit at
    0x084/0x085, 0x183-0x185, 0x704/0x705): e.g. node 3's TPDO1 0x183 is the IMU frame, node
    4's EMCY 0x084 the IMU's EMCY.

    :returns: node id -> ``["IMU (0x183)", ...]``, only for colliding nodes
    """
    sensors = {f.frame_id: f.name for f in protocol.FRAMES
               if f.senders and f.senders[0] in {protocol.NODE_NAMES[n] for n in SENSOR_NODES}}
    out: dict[int, list[str]] = {}
    for node in dict.fromkeys(settings.node_ids):
        ids = set(node_frame_ids(node, settings.layout).values())
        hits = [f"{sensors[i]} ({i:#05x})" for i in sorted(ids & set(sensors))]
        if hits:
            out[node] = hits
    return out


class _QueuedBus:
    """The ``bus`` of canopen's Network: it queues frames for the thread that owns ours."""

    def __init__(self, outbox: queue.SimpleQueue[can.Message]) -> None:
        self._outbox = outbox

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._outbox.put(msg)


class _Aborted(Exception):
    """The set-up was abandoned (the caller stopped pumping)."""


@dataclass
class _Axis:
    """What the host knows of one axis (one wheel)."""

    wheel: int
    node: int
    #: 0: axis A (objects 0x6000...), 1: axis B (+ 0x800)
    axis: int
    layout: codec.PdoLayout
    label: str
    rpdo_id: int = 0
    status_id: int = 0
    motion_id: int = 0
    statusword: int | None = None
    state: State | None = None
    #: torque actual value [per mille of the rated torque]
    torque_permille: int = 0
    #: status TPDOs received, and the cycle of the last (None: outside the cycles)
    status_count: int = 0
    status_seq: int | None = None
    sample: WheelSample | None = None
    #: 0x6064 as last received, and unwrapped [increments]
    raw_position: int | None = None
    position: int = 0
    #: 0x6076 motor rated torque [mN m] (read at set-up; 0 before)
    rated_mNm: int = 0
    #: wheel angle per increment [rad], and wheel rate per unit of 0x606C [rad/s] (0 before
    #: the set-up)
    rad_per_inc: float = 0.0
    rad_s_per_unit: float = 0.0
    #: wheel torque per per mille of rated torque [N m] (0 before the set-up)
    Nm_per_permille: float = 0.0
    #: the controlword last sent
    controlword: int = 0
    #: the axis showed the host's quick stop (Quick stop active or Switch on disabled after it)
    estop_seen: bool = False

    def index(self, index: int) -> int:
        """This axis's index of axis-A object ``index``."""
        return objects.axis_index(index, self.axis)


@dataclass
class _Node:
    """What the host knows of one drive node."""

    node: int
    #: how fault names call it: the wheel, or "node N" for a dual-axis node
    name: str
    label: str
    axes: list[_Axis] = field(default_factory=list)
    #: time.perf_counter() of the last heartbeat [s]; None before the first
    last_heartbeat: float | None = None
    heartbeats: int = 0
    boots: int = 0
    nmt_state: int | None = None
    #: active EMCY error codes -> names, and the last error register
    errors: dict[int, str] = field(default_factory=dict)
    error_register: int = 0
    configured: bool = False


class Cia402Drives(MotorDriver):
    """Two CiA 402 axes, left and right (see the module docstring; parameters of
    :class:`MotorDriver`).

    :raises ConfigError: for a missing or malformed EDS, or node ids that collide with the
        native sensors' frames
    """

    name: ClassVar[str] = "cia402"
    label: ClassVar[str] = "CiA 402"
    synchronous: ClassVar[bool] = True
    settings_class: ClassVar[type[Cia402Settings]] = Cia402Settings
    plant: ClassVar[str] = "drivers.backends.cia402.plant:serve"
    sensor_sets: ClassVar[tuple[str, ...]] = ("none",)

    def __init__(self, send: SendFrame, description: RobotDescription, *,
                 lockstep: bool = False, events: EventSink | None = None,
                 status: StatusSink | None = None, period_s: float | None = None) -> None:
        super().__init__(send, description, lockstep=lockstep, events=events, status=status,
                         period_s=period_s)
        self.settings: Cia402Settings = self.settings_of(description)
        self.od = load_eds(self.settings)
        spec = description.drives
        self.gear_ratio = spec.gear_ratio
        self.direction = spec.direction
        nodes = dict.fromkeys(self.settings.node_ids)
        dual = self.settings.dual_axis
        self.nodes = [_Node(n, f"node {n}" if dual else WHEELS[i],
                            f"node {n} ({'left and right' if dual else WHEELS[i]})")
                      for i, n in enumerate(nodes)]
        by_node = {node.node: node for node in self.nodes}
        self.axes: list[_Axis] = []
        for wheel, node_id in enumerate(self.settings.node_ids):
            axis_no = wheel if dual else 0
            label = (f"node {node_id} axis {'AB'[axis_no]} ({WHEELS[wheel]})" if dual
                     else f"node {node_id} ({WHEELS[wheel]})")
            layout = codec.pdo_layout(axis_no)
            axis = _Axis(wheel, node_id, axis_no, layout, label,
                         rpdo_id=codec.rpdo_id(layout.rpdo, node_id),
                         status_id=codec.tpdo_id(layout.tpdos[0], node_id),
                         motion_id=codec.tpdo_id(layout.tpdos[1], node_id))
            if self.settings.increments_per_rev:
                self._set_resolution(axis, float(self.settings.increments_per_rev))
            self.axes.append(axis)
            by_node[node_id].axes.append(axis)
        #: id -> (kind, the axis or node it belongs to)
        self._handlers: dict[int, tuple[str, Any]] = {}
        for axis in self.axes:
            self._handlers[axis.status_id] = ("status", axis)
            self._handlers[axis.motion_id] = ("motion", axis)
        for node in self.nodes:
            self._handlers[codec.emcy_id(node.node)] = ("emcy", node)
            self._handlers[codec.heartbeat_id(node.node)] = ("heartbeat", node)
            self._handlers[codec.sdo_tx_id(node.node)] = ("sdo", node)
        #: the cycle whose SYNC was sent last (None: a SYNC of arm or disarm)
        self._cycle: int | None = None
        #: canopen's network, while the SDO set-up runs
        self._network: canopen.Network | None = None
        #: the cycle a SYNC sent now would count as (its counter)
        self._next_sync = 0
        #: the E-stop sent (kept until the next arm), if any
        self._estop: EstopReason | None = None

    # -- what the rest of the rig knows of the back-end -------------------------------------

    @classmethod
    def frame_ids(cls, description: RobotDescription) -> frozenset[int]:
        """EMCY, the TPDOs of the layout, SDO responses and heartbeats of each node.

        :raises ConfigError: for a missing or malformed EDS, or a node whose ids hold native
            sensor frames
        """
        settings: Cia402Settings = cls.settings_of(description)
        load_eds(settings)
        collisions = sensor_collisions(settings)
        if collisions:
            node, hits = next(iter(collisions.items()))
            raise ConfigError(
                f"CiA 402 node id {node} collides with the native sensors' frames on the bus: "
                f"its CANopen ids hold {', '.join(hits)}; choose other drives.cia402.node_ids")
        return frozenset(i for node in dict.fromkeys(settings.node_ids)
                         for name, i in node_frame_ids(node, settings.layout).items()
                         if name.startswith(("TPDO", "EMCY", "SDO_TX", "HEARTBEAT")))

    @classmethod
    def frame_rates(cls, description: RobotDescription, rate_hz: float
                    ) -> tuple[dict[str, float], dict[str, int]]:
        """SYNC, per axis its RPDO and two TPDOs every cycle; per node its heartbeat."""
        settings: Cia402Settings = cls.settings_of(description)
        rates: dict[str, float] = {"SYNC": rate_hz}
        lengths: dict[str, int] = {"SYNC": 1 if settings.sync_counter else 0}
        for wheel in WHEELS:
            for name, length in (("RPDO", codec.RPDO_CYCLIC.size),
                                 ("TPDO_STATUS", codec.TPDO_STATUS.size),
                                 ("TPDO_MOTION", codec.TPDO_MOTION.size)):
                rates[f"{name}_{wheel}"] = rate_hz
                lengths[f"{name}_{wheel}"] = length
        for node in dict.fromkeys(settings.node_ids):
            rates[f"HEARTBEAT_node{node}"] = 1e3 / settings.heartbeat_ms
            lengths[f"HEARTBEAT_node{node}"] = 1
        return rates, lengths

    @classmethod
    def bus_timing_refusal(cls, lockstep: bool) -> str | None:
        """Lock-step: the bus-time model's cycle is the native one (a SYNC with its seq, the
        native encoder and torque frames); real time: None, the wire model is the host's."""
        if not lockstep:
            return None
        return ("--bus-timing in lock-step models the native cycle's frames (SYNC with its "
                "seq, the encoder and torque frames); with --drives cia402 it runs in real "
                "time only for now")

    @classmethod
    def command_watchdog_s(cls, description: RobotDescription) -> float:
        """The RPDO event timer the host writes (``drives.cia402.rpdo_watchdog_s``) [s]."""
        settings: Cia402Settings = cls.settings_of(description)
        return settings.rpdo_watchdog_s

    # -- frames in ---------------------------------------------------------------------

    def _handle_frame(self, msg: can.Message) -> bool:
        frame_id = msg.arbitration_id
        handler = self._handlers.get(frame_id)
        if (handler is None or msg.is_extended_id or msg.is_remote_frame
                or msg.is_error_frame or msg.is_fd):
            reason = ("error_frame" if msg.is_error_frame else "fd_frame" if msg.is_fd
                      else "extended_id" if msg.is_extended_id
                      else "remote_frame" if msg.is_remote_frame else "unknown_id")
            return self._reject(reason, frame_id, f"Frame {frame_id:#05x} is not a CANopen "
                                f"frame of our drives ({reason}).")
        kind, target = handler
        if msg.dlc != _LENGTHS[kind]:
            return self._reject("wrong_dlc", frame_id, f"Frame {frame_id:#05x} ({kind} of "
                                f"{target.label}) has {msg.dlc} data bytes, expected "
                                f"{_LENGTHS[kind]}.")
        if kind == "motion":
            self._on_motion(target, msg)
        elif kind == "status":
            self._on_status(target, msg)
        elif kind == "heartbeat":
            self._on_heartbeat(target, msg)
        elif kind == "emcy":
            self._on_emcy(target, msg)
        network = self._network
        if network is not None:  # the set-up runs: canopen's SDO client and NMT master
            network.notify(frame_id, msg.data, msg.timestamp)
        return True

    def _on_motion(self, axis: _Axis, msg: can.Message) -> None:
        position, velocity = codec.TPDO_MOTION.unpack_from(msg.data)
        if axis.raw_position is None:
            axis.position = position
        else:  # 0x6064 is an INTEGER32 that wraps
            axis.position += ((position - axis.raw_position + 0x80000000) & 0xFFFFFFFF) \
                - 0x80000000
        axis.raw_position = position
        if not axis.rad_per_inc:
            return  # the resolution is read at set-up
        cycle = self._cycle
        if cycle is not None and cycle != self.seq:
            self.stale_frames += 1  # an answer to an earlier cycle's SYNC, late
        elif cycle is not None and axis.sample is not None and axis.sample.seq == cycle:
            self.duplicate_frames += 1
        axis.sample = WheelSample(axis.position * axis.rad_per_inc,
                                  velocity * axis.rad_s_per_unit,
                                  msg.timestamp or time.time(), cycle)

    def _on_status(self, axis: _Axis, msg: can.Message) -> None:
        statusword, torque = codec.TPDO_STATUS.unpack_from(msg.data)
        axis.torque_permille = torque
        axis.status_count += 1
        axis.status_seq = self._cycle
        previous = axis.state
        self._set_state(axis, statusword)
        if axis.state is not previous:
            level = ("ERROR" if axis.state in (State.FAULT, State.FAULT_REACTION_ACTIVE)
                     else "INFO")
            self._event(level, "drive_state", f"{axis.label}: {self._state_name(axis)} "
                        f"(statusword {statusword:#06x})")

    def _set_state(self, axis: _Axis, statusword: int) -> None:
        """The state ``statusword`` reports (a TPDO's, or read by SDO at arm)."""
        try:
            state: State | None = objects.state_of(statusword)
        except ValueError:
            state = None
        previous, axis.statusword, axis.state = axis.state, statusword, state
        if self._estop is not None and state in (State.QUICK_STOP_ACTIVE,
                                                 State.SWITCH_ON_DISABLED):
            axis.estop_seen = True
        if previous in _FAULTED and state not in _FAULTED:
            self._node(axis).errors.clear()  # fault reset: what the EMCYs said is gone

    def _on_heartbeat(self, node: _Node, msg: can.Message) -> None:
        state = msg.data[0] & 0x7F
        node.last_heartbeat = time.perf_counter()
        node.heartbeats += 1
        if state == NmtState.BOOT_UP:
            node.boots += 1
            if self._network is None:  # not the set-up's reset: the drive lost its set-up
                node.configured = False
                self._event("ERROR" if self.armed else "WARNING", "boot_up",
                            f"{node.label} booted up: it will be set up again at arm")
        elif state != node.nmt_state and node.nmt_state is not None:
            self._event("INFO", "nmt_state", f"{node.label}: NMT {self._nmt_name(state)}")
        node.nmt_state = state
        self._report_status(node.node, state, next(iter(node.errors), 0))

    def _on_emcy(self, node: _Node, msg: can.Message) -> None:
        code, register, _ = codec.EMCY.unpack_from(msg.data)
        node.error_register = register
        if code == objects.EMCY_NO_ERROR:
            node.errors.clear()
            self._event("INFO", "emcy", f"{node.label}: EMCY error reset")
            return
        node.errors[code] = objects.emcy_name(code)
        self._event("ERROR", "emcy", f"{node.label}: EMCY {code:#06x} {node.errors[code]} "
                    f"(error register {register:#04x})")

    # -- state -------------------------------------------------------------------------

    def _node(self, axis: _Axis) -> _Node:
        return next(node for node in self.nodes if node.node == axis.node)

    @staticmethod
    def _nmt_name(state: int | None) -> str:
        if state is None:
            return "no heartbeat yet"
        try:
            return NmtState(state).name
        except ValueError:
            return f"state {state}"

    @staticmethod
    def _state_name(axis: _Axis) -> str:
        if axis.state is not None:
            return axis.state.value
        if axis.statusword is None:
            return "no statusword yet"
        return f"statusword {axis.statusword:#06x} codes no state"

    def describe(self, axis: _Axis) -> str:
        """``'node 1 (left): Fault, EMCY 0x8100 communication'``."""
        errors = self._node(axis).errors
        emcy = ", ".join(f"{code:#06x} {name}" for code, name in errors.items())
        return f"{axis.label}: {self._state_name(axis)}, EMCY {emcy or 'none'}"

    def present(self) -> bool:
        """Every node's heartbeat (or boot-up) has been seen."""
        return all(node.last_heartbeat is not None for node in self.nodes)

    def missing(self) -> list[str]:
        """``'CiA 402 node 1 (left)'`` for each node not heard from."""
        return [f"CiA 402 {node.label}" for node in self.nodes if node.last_heartbeat is None]

    def send_sync(self, seq: int, frame: can.Message) -> None:
        """Send cycle ``seq``'s SYNC: the TPDOs that answer it are the cycle's samples."""
        self._cycle = seq
        self._next_sync = seq + 1
        self._send(frame)

    def _stop_sync(self) -> can.Message:
        """A SYNC after the cycles (a stop step's), counted on from the last cycle's."""
        self._cycle = None
        self._next_sync += 1
        return _sync(self._counter(self._next_sync - 1))

    def sync_frame(self, seq: int) -> can.Message:
        """CiA 301's SYNC: with the counter ``seq`` mod 0x1019 + 1 (``sync_counter``), or
        without one (DLC 0)."""
        return _sync(self._counter(seq))

    def _counter(self, seq: int) -> int | None:
        overflow = self.settings.sync_counter
        return seq % overflow + 1 if overflow else None

    def wheel_samples(self) -> tuple[WheelSample | None, WheelSample | None]:
        """The position and velocity TPDOs that answered the current cycle's SYNC."""
        left, right = (axis.sample for axis in self.axes)
        seq = self.seq
        return (left if left is not None and left.seq == seq else None,
                right if right is not None and right.seq == seq else None)

    def samples_complete(self) -> bool:
        """Both axes' TPDOs (status and motion) of the current cycle are in."""
        left, right = self.wheel_samples()
        return (left is not None and right is not None
                and all(axis.status_seq == self.seq for axis in self.axes))

    def fault(self, now: float, heartbeat_timeout_s: float) -> DriveFault | None:
        """A silent node (real time), a node out of NMT operational while armed, an axis in
        Fault, E-stopped, or out of Operation enabled while armed."""
        for node in self.nodes:
            if not self.lockstep:  # in lock-step the drives' clock waits for SYNCs
                silent = math.inf if node.last_heartbeat is None else now - node.last_heartbeat
                if silent > heartbeat_timeout_s:
                    return DriveFault("CiA 402 heartbeat lost", WatchdogError(
                        f"lost the heartbeat of CiA 402 {node.label} for {silent:.2f} s"),
                        EstopReason.HEARTBEAT_LOST)
            if self.armed and node.nmt_state != NmtState.OPERATIONAL:
                return DriveFault(f"{node.label} not operational", DriverFaultError(
                    f"CiA 402 {node.label} left NMT OPERATIONAL: it reports "
                    f"{self._nmt_name(node.nmt_state)}"))
        for axis in self.axes:
            if axis.state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                return DriveFault(f"{axis.label} fault", DriverFaultError(
                    f"CiA 402 fault: {self.describe(axis)}"))
            if self._estop is not None and axis.estop_seen:
                return DriveFault(f"{axis.label} quick stop", DriverFaultError(
                    f"CiA 402 quick stop ({self._estop.name}): {self.describe(axis)}"))
            if self.armed and axis.state is not State.OPERATION_ENABLED:
                return DriveFault(f"{axis.label} not enabled", DriverFaultError(
                    f"CiA 402 {self.describe(axis)}, not Operation enabled"))
        return None

    def fault_names(self) -> list[str]:
        """``'left: WATCHDOG (communication, EMCY 0x8100)'``, ``'right: FAULT'``, ..."""
        names = []
        for node in self.nodes:
            for code, name in node.errors.items():
                text = (f"WATCHDOG ({name}, EMCY {code:#06x})" if code in WATCHDOG_EMCY
                        else f"{name} (EMCY {code:#06x})")
                names.append(f"{node.name}: {text}")
        for axis in self.axes:
            if axis.state in (State.FAULT, State.FAULT_REACTION_ACTIVE,
                              State.QUICK_STOP_ACTIVE):
                names.append(f"{WHEELS[axis.wheel]}: {axis.state.name}")
        return names

    def stats(self) -> dict[str, object]:
        """Base counts, plus each axis's node, last state and statusword, and each node's
        NMT state and EMCY errors."""
        return {**super().stats(), "axes": {
            WHEELS[axis.wheel]: {"node_id": axis.node, "axis": "AB"[axis.axis],
                                 "state": self._state_name(axis),
                                 "statusword": axis.statusword,
                                 "rated_torque_mNm": axis.rated_mNm} for axis in self.axes},
            "nodes": {str(node.node): {"nmt_state": self._nmt_name(node.nmt_state),
                                       "heartbeats": node.heartbeats, "boots": node.boots,
                                       "emcy": [f"{c:#06x} {n}" for c, n in node.errors.items()]}
                      for node in self.nodes}}

    # -- arm: set-up, then the state machine ---------------------------------------------

    def arm(self, pump: Callable[[float], None], timeout_s: float) -> None:
        """Set the drives up if they need it, start them (NMT), and enable them by SDO
        (see the module docstring). No SYNC goes out: the drives count SYNCs as cycles.

        :param timeout_s: how long the axes get to reach Operation enabled [s] (the set-up
            has its own bounds, ``drives.cia402.sdo_timeout_s`` and ``boot_timeout_s``)
        :raises ConfigError: when a drive refuses a setting or does not match the EDS
        :raises DriverFaultError: when a drive does not answer or enable in time; the drives
            are disarmed first, as they are when ``pump`` raises
        """
        self._estop = None
        for axis in self.axes:
            axis.estop_seen = False
        try:
            self._in_worker(pump, lambda sdos, stop: self._start(sdos, stop, timeout_s))
        except BaseException:  # a refusal, a timeout, or a stop requested meanwhile
            self._send_all(self._disarm_frames())
            raise
        self.armed = True
        self._clipping = [False, False]

    def _in_worker(self, pump: Callable[[float], None],
                   job: Callable[[dict[int, _Sdo], threading.Event], None]) -> None:
        """Run ``job`` (SDO transfers through canopen's client, which blocks) in a worker
        thread while the caller's thread sends its frames and ``pump`` s ours."""
        import canopen

        outbox: queue.SimpleQueue[can.Message] = queue.SimpleQueue()
        network = canopen.Network(_QueuedBus(outbox))  # type: ignore[arg-type]
        stop = threading.Event()
        sdos = {}
        for node in self.nodes:
            remote = network.add_node(node.node, self.od)
            remote.sdo.RESPONSE_TIMEOUT = self.settings.sdo_timeout_s
            sdos[node.node] = _Sdo(remote, node.label, self.od, self.settings, stop)
        failures: list[BaseException] = []

        def work() -> None:
            try:
                job(sdos, stop)
            except _Aborted:
                pass
            except BaseException as error:  # noqa: BLE001 (raised on the caller's thread)
                failures.append(error)

        worker = threading.Thread(target=work, name="cia402-sdo", daemon=True)
        self._network = network
        worker.start()
        try:
            while worker.is_alive():
                self._flush(outbox)
                pump(SETUP_PUMP_S)
            self._flush(outbox)
        finally:
            stop.set()
            self._network = None
        if failures:
            raise failures[0]

    def _flush(self, outbox: queue.SimpleQueue[can.Message]) -> None:
        while True:
            try:
                msg = outbox.get_nowait()
            except queue.Empty:
                return
            self._send(msg)

    def _start(self, sdos: dict[int, _Sdo], stop: threading.Event, timeout_s: float) -> None:
        """Worker thread: set up the nodes that need it, NMT start them, enable the axes."""
        for node in self.nodes:
            sdo = sdos[node.node]
            if not node.configured:
                self._configure(node, sdo, stop)
            if node.nmt_state != NmtState.OPERATIONAL:
                self._nmt_start(node, sdo, stop)
        deadline = time.monotonic() + timeout_s
        for axis in self.axes:
            self._enable(axis, sdos[axis.node], deadline, timeout_s)

    def _nmt_start(self, node: _Node, sdo: _Sdo, stop: threading.Event) -> None:
        """Worker thread: NMT start ``node``, and wait for a heartbeat saying OPERATIONAL."""
        timeout_s = self.settings.boot_timeout_s
        sdo.remote.nmt.send_command(NMT_START)

        def started() -> bool:
            return node.nmt_state == NmtState.OPERATIONAL

        def failure() -> str:
            return (f"CiA 402 {node.label} is not NMT OPERATIONAL {timeout_s:g} s after NMT "
                    f"start: it reports {self._nmt_name(node.nmt_state)}")

        self._wait(stop, started, timeout_s, failure)

    @staticmethod
    def _wait(stop: threading.Event, done: Callable[[], bool], timeout_s: float,
              failure: Callable[[], str]) -> None:
        """Worker thread: wait until ``done()`` (the caller's thread handles the frames)."""
        deadline = time.monotonic() + timeout_s
        while not done():
            if stop.is_set():
                raise _Aborted
            if time.monotonic() > deadline:
                raise DriverFaultError(failure())
            time.sleep(0.001)

    def _configure(self, node: _Node, sdo: _Sdo, stop: threading.Event) -> None:
        """Worker thread: the set-up of one node (see the module docstring)."""
        settings = self.settings
        boots = node.boots
        sdo.remote.nmt.send_command(NMT_RESET_COMMUNICATION)
        self._wait(stop, lambda: node.boots > boots, settings.boot_timeout_s, lambda: (
            f"CiA 402 {node.label} did not boot up within {settings.boot_timeout_s:g} s of "
            "NMT reset communication (drives.cia402.boot_timeout_s)"))
        sdo.check_identity()
        if objects.COB_ID_SYNC in self.od:
            sdo.write(objects.COB_ID_SYNC, 0, codec.SYNC_ID)
        cycle = objects.COMMUNICATION_CYCLE_PERIOD
        if settings.sync_counter:  # CiA 301: 0x1019 changes only while 0x1006 is 0
            if self.od.get_variable(objects.SYNC_COUNTER_OVERFLOW) is None:
                raise ConfigError(f"the EDS {settings.eds_path} has no 0x1019 synchronous "
                                  "counter overflow value: set drives.cia402.sync_counter = 0 "
                                  "(SYNC without a counter)")
            if cycle in self.od:
                sdo.write(cycle, 0, 0)
            sdo.write(objects.SYNC_COUNTER_OVERFLOW, 0, settings.sync_counter)
        if self.period_s is not None and cycle in self.od:
            sdo.write(cycle, 0, round(self.period_s * 1e6))
        sdo.write(objects.PRODUCER_HEARTBEAT_TIME, 0, settings.heartbeat_ms)
        rpdos = {axis.layout.rpdo: axis.layout.rpdo_objects for axis in node.axes}
        tpdos = {n: mapped for axis in node.axes
                 for n, mapped in zip(axis.layout.tpdos, axis.layout.tpdo_objects)}
        watchdog_ms = round(settings.rpdo_watchdog_s * 1e3)
        for n in range(1, objects.PDO_COUNT + 1):
            sdo.map_pdo(f"RPDO{n}", objects.RPDO_COMM + n - 1, objects.RPDO_MAP + n - 1,
                        codec.rpdo_id(n, node.node), rpdos.get(n), watchdog_ms)
            sdo.map_pdo(f"TPDO{n}", objects.TPDO_COMM + n - 1, objects.TPDO_MAP + n - 1,
                        codec.tpdo_id(n, node.node), tpdos.get(n), None)
        for axis in node.axes:
            sdo.set_mode(axis.index(objects.MODES_OF_OPERATION),
                         axis.index(objects.MODES_OF_OPERATION_DISPLAY))
            axis.rated_mNm = settings.rated_torque_mNm or sdo.read_positive(
                axis.index(objects.MOTOR_RATED_TORQUE), 0, "the torque unit is per mille of "
                "it; or set drives.cia402.rated_torque_mNm")
            if not settings.increments_per_rev:
                index = axis.index(objects.POSITION_ENCODER_RESOLUTION)
                hint = "or set drives.cia402.increments_per_rev"
                increments = sdo.read_positive(index, 1, hint)
                revolutions = sdo.read_positive(index, 2, hint)
                self._set_resolution(axis, increments / revolutions)
            axis.Nm_per_permille = axis.rated_mNm * 1e-6 * self.gear_ratio \
                * self.direction[axis.wheel]
        node.configured = True

    def _enable(self, axis: _Axis, sdo: _Sdo, deadline: float, timeout_s: float) -> None:
        """Worker thread: walk ``axis`` to Operation enabled by SDO (0x6040 written by SDO
        acts at once; 0x6041 read back after each step)."""
        controlword, statusword = (axis.index(objects.CONTROLWORD),
                                   axis.index(objects.STATUSWORD))
        while True:
            self._set_state(axis, sdo.read(statusword, 0))
            if axis.state is State.OPERATION_ENABLED:
                return
            if time.monotonic() > deadline:
                raise DriverFaultError(f"CiA 402 {axis.label} did not reach Operation enabled "
                                       f"within {timeout_s:g} s ({self.describe(axis)})")
            if axis.state is State.FAULT:  # fault reset acts on a rising edge of bit 7
                word = (_CW[Command.DISABLE_VOLTAGE] if axis.controlword & objects.CW_FAULT_RESET
                        else _CW[Command.FAULT_RESET])
            elif axis.state is State.FAULT_REACTION_ACTIVE:
                time.sleep(0.01)  # the drive's reaction runs to its end first
                continue
            else:
                word = _CW[_TOWARDS_ENABLED.get(axis.state, Command.DISABLE_VOLTAGE)] \
                    if axis.state is not None else _CW[Command.DISABLE_VOLTAGE]
            sdo.write(controlword, 0, word)
            axis.controlword = word

    def _set_resolution(self, axis: _Axis, increments_per_rev: float) -> None:
        """Wheel angle and rate per unit of 0x6064 / 0x606C, at ``increments_per_rev``
        increments per motor revolution."""
        sign = self.direction[axis.wheel]
        axis.rad_per_inc = _TWO_PI / increments_per_rev / self.gear_ratio * sign
        factor, in_increments = VELOCITY_UNITS[self.settings.velocity_unit]
        axis.rad_s_per_unit = (factor * axis.rad_per_inc if in_increments
                               else factor * _TWO_PI / self.gear_ratio * sign)

    def _rpdo(self, axis: _Axis, controlword: int, permille: int = 0) -> can.Message:
        axis.controlword = controlword
        return can.Message(arbitration_id=axis.rpdo_id, is_extended_id=False,
                           data=codec.RPDO_CYCLIC.pack(controlword, permille))

    # the base class's arm hooks: this back-end arms by SDO (arm), without frames

    def _arm_frames(self) -> list[can.Message]:
        return []

    def _arm_confirmed(self) -> bool:
        return all(axis.state is State.OPERATION_ENABLED for axis in self.axes)

    def _arm_failure(self, timeout_s: float) -> str:
        axis = next(a for a in self.axes if a.state is not State.OPERATION_ENABLED)
        return (f"CiA 402 {axis.label} did not reach Operation enabled within {timeout_s:g} "
                f"s ({self.describe(axis)})")

    # -- frames out --------------------------------------------------------------------

    def _idle_controlword(self) -> int:
        """Disarmed: shutdown (power stage off); after an E-stop: quick stop, kept."""
        return _CW[Command.QUICK_STOP if self._estop is not None else Command.SHUTDOWN]

    def _torque_frames(self, tau1: float, tau2: float, enable: bool
                       ) -> tuple[list[can.Message], tuple[float, float]]:
        word = _CW[Command.ENABLE_OPERATION] if enable else self._idle_controlword()
        frames = []
        sent = []
        for axis, tau in zip(self.axes, (tau1, tau2)):
            step = axis.Nm_per_permille
            permille = max(-0x8000, min(0x7FFF, round(tau / step))) if step else 0
            frames.append(self._rpdo(axis, word, permille))
            sent.append(permille * step)
        return frames, (sent[0], sent[1])

    def _zero_frames(self) -> list[can.Message]:
        word = _CW[Command.ENABLE_OPERATION] if self.armed else self._idle_controlword()
        return [*(self._rpdo(axis, word) for axis in self.axes), self._stop_sync()]

    def _estop_frames(self, reason: EstopReason) -> list[can.Message]:
        self._estop = reason  # the idle controlword is quick stop from now on
        return self._disarm_frames()

    def _disarm_frames(self) -> list[can.Message]:
        word = self._idle_controlword()
        return [*(self._rpdo(axis, word) for axis in self.axes), self._stop_sync()]


class _Sdo:
    """The SDO transfers of one node's set-up (worker thread), each refused in one line
    naming the object."""

    def __init__(self, remote: canopen.RemoteNode, label: str, od: canopen.ObjectDictionary,
                 settings: Cia402Settings, stop: threading.Event) -> None:
        self.remote = remote
        self.label = f"CiA 402 {label}"
        self.od = od
        self.settings = settings
        self.stop = stop

    def _variable(self, index: int, sub: int) -> ODVariable:
        variable = self.od.get_variable(index, sub)
        if variable is None:
            raise ConfigError(f"the EDS {self.settings.eds_path} has no object "
                              f"{self.name(index, sub)}, which the host sets up")
        return variable

    def name(self, index: int, sub: int) -> str:
        """``0x6060 Modes of operation``, ``0x1400 sub 5 (RPDO ...: Event timer)``."""
        from canopen.objectdictionary import ODArray, ODRecord

        variable = self.od.get_variable(index, sub)
        if variable is None:
            return f"{index:#06x} sub {sub}"
        parent = variable.parent
        if isinstance(parent, (ODRecord, ODArray)):
            return f"{index:#06x} sub {sub} ({parent.name}: {variable.name})"
        return f"{index:#06x} {variable.name}"

    def _transfer(self, what: str, index: int, sub: int, action: Callable[[], Any]) -> Any:
        from canopen.sdo import SdoAbortedError, SdoCommunicationError

        if self.stop.is_set():
            raise _Aborted
        try:
            return action()
        except SdoAbortedError as error:
            text = SdoAbortedError.CODES.get(error.code, "an abort code CiA 301 does not list")
            raise ConfigError(f"{self.label} refuses {what}: SDO abort {error.code:#010x} "
                              f"({text})") from None
        except SdoCommunicationError as error:
            if self.stop.is_set():
                raise _Aborted from None
            raise DriverFaultError(f"{self.label} did not answer {what} within "
                                   f"{self.settings.sdo_timeout_s:g} s ({error}; "
                                   "drives.cia402.sdo_timeout_s)") from None

    def write(self, index: int, sub: int, value: int) -> None:
        """SDO download of ``value``, typed by the EDS."""
        variable = self._variable(index, sub)
        data = variable.encode_raw(value)
        shown = f"{value:#x}" if value > 0xFFFF else str(value)
        self._transfer(f"{self.name(index, sub)} = {shown}", index, sub,
                       lambda: self.remote.sdo.download(index, sub, data))

    def read(self, index: int, sub: int) -> int:
        """SDO upload, decoded by the EDS."""
        variable = self._variable(index, sub)
        data = self._transfer(f"reading {self.name(index, sub)}", index, sub,
                              lambda: self.remote.sdo.upload(index, sub))
        return int(variable.decode_raw(data))

    def read_positive(self, index: int, sub: int, hint: str) -> int:
        """:meth:`read` of a value that must be positive."""
        value = self.read(index, sub)
        if value <= 0:
            raise ConfigError(f"{self.label} reports {self.name(index, sub)} = {value}: "
                              f"expected it positive ({hint})")
        return value

    def check_identity(self) -> None:
        """0x1000 device type (a CiA 402 drive, the EDS's), 0x1018 vendor and product."""
        device_type = self.read(objects.DEVICE_TYPE, 0)
        if device_type & 0xFFFF != 402:
            raise ConfigError(f"{self.label} is not a CiA 402 drive: "
                              f"{self.name(objects.DEVICE_TYPE, 0)} reads {device_type:#010x} "
                              f"(profile {device_type & 0xFFFF})")
        checks = [(objects.DEVICE_TYPE, 0)] + [
            (objects.IDENTITY, sub) for sub in (1, 2)
            if self.od.get_variable(objects.IDENTITY, sub) is not None]
        for index, sub in checks:
            variable = self._variable(index, sub)
            expected = variable.default
            if not expected:
                continue
            got = device_type if index == objects.DEVICE_TYPE else self.read(index, sub)
            if got != expected:
                raise ConfigError(f"{self.label} is not the drive of the EDS "
                                  f"{self.settings.eds_path}: {self.name(index, sub)} reads "
                                  f"{got:#010x}, the EDS says {expected:#010x}")

    def map_pdo(self, name: str, comm: int, mapping: int, cob_id: int,
                mapped: tuple[codec.Mapped, ...] | None, event_timer_ms: int | None) -> None:
        """Disable PDO ``name``, and unless ``mapped`` is None map it (CiA 301's order:
        COB-ID invalid, transmission type, mapping count 0, entries, count, COB-ID valid)."""
        if self.od.get_variable(comm, objects.PDO_COB_ID) is None:
            if mapped is not None:
                raise ConfigError(f"the EDS {self.settings.eds_path} has no {name} "
                                  f"({comm:#06x}), which the host maps")
            return
        self.write(comm, objects.PDO_COB_ID, cob_id | objects.PDO_NOT_VALID)
        if mapped is None:
            return
        self.write(comm, objects.PDO_TRANSMISSION_TYPE, 1)
        if event_timer_ms is not None and self.od.get_variable(
                comm, objects.PDO_EVENT_TIMER) is not None:  # an EDS without it: no write
            self.write(comm, objects.PDO_EVENT_TIMER, event_timer_ms)
        self.write(mapping, 0, 0)
        for sub, entry in enumerate(mapped, start=1):
            self.write(mapping, sub, entry.entry)
        self.write(mapping, 0, len(mapped))
        self.write(comm, objects.PDO_COB_ID, cob_id)

    def set_mode(self, mode: int, display: int) -> None:
        """0x6060 = cyclic synchronous torque, and 0x6061 showing it (polled for up to the
        SDO timeout)."""
        self.write(mode, 0, objects.CYCLIC_SYNCHRONOUS_TORQUE)
        deadline = time.monotonic() + self.settings.sdo_timeout_s
        while (shown := self.read(display, 0)) != objects.CYCLIC_SYNCHRONOUS_TORQUE:
            if time.monotonic() > deadline:
                raise ConfigError(f"{self.label} does not take mode "
                                  f"{objects.CYCLIC_SYNCHRONOUS_TORQUE} (cyclic synchronous "
                                  f"torque): {self.name(display, 0)} reads {shown} after "
                                  f"{self.name(mode, 0)} = {objects.CYCLIC_SYNCHRONOUS_TORQUE}")
            time.sleep(0.01)
