"""The plant's CiA 402 personality (``wmr-plant --drives cia402``): the wheels' emulated
CiA 402 drives, one ``canopen.LocalNode`` per node, answering the host's SYNC.

Each node is a :class:`Cia402Node`: a ``canopen.LocalNode`` built from the shipped
``cia402.eds`` (SDO server, NMT slave, heartbeat and EMCY producers) with its one or two
:class:`~drivers.backends.cia402.emulator.Cia402Axis`. The nodes share one
``canopen.Network`` that does not own the bus: :class:`Cia402PlantNode` reads the bus,
checks each frame, and hands the slow services to canopen with ``network.notify``; the
network's bus is :class:`CanopenBus`, which sends through the plant's bus and sends the
periodic frames (heartbeats) when the plant polls it, on the plant's clock, instead of
from a thread. The fast path is the plant's own, from the mapping the host wrote by SDO
(0x1400-0x1403, 0x1600-0x1603, 0x1800-0x1803, 0x1A00-0x1A03, compiled into ``struct``
codecs): an RPDO's objects are latched by the axis (synchronous transmission types) and
acted on at the next SYNC; a SYNC samples the wheels and sends the mapped TPDOs.

NMT: a node boots (boot-up message) into PRE-OPERATIONAL with its heartbeat (0x1017); PDOs
only while OPERATIONAL; no SDO and no EMCY while STOPPED; reset communication restores the
communication objects (0x1000-0x1FFF), reset node every object and the axes' power-on state,
and each boots again.

Frames that are extended, remote, of no emulated node or service, or of the wrong length
(SYNC 0 or 1 byte, NMT 2, SDO 8, an RPDO its mapped length, a consumed heartbeat 1) are
counted per reason (``plant_stats.rejected_frames``) and logged on ``/bus/rejections``;
frames valid in CANopen but not now (a PDO while not OPERATIONAL, an SDO while STOPPED)
are counted in ``plant_stats.ignored_frames``.

Cycles. A SYNC's control cycle ``seq`` comes from its counter byte when the host sends one
(0x1019 synchronous counter overflow value: cycle k's SYNC carries k mod overflow + 1);
without one it is one more than the last SYNC's in lock-step, and in real time one more per
period elapsed since the last SYNC arrived (the controller sends no SYNC for a slot it
skips). ``/plant/truth`` is logged on each SYNC with that ``seq`` (``t = seq × period``).

Clocks. Real time: plant time is the wall clock since :meth:`Cia402PlantNode.serve`
started, integrated in whole substeps whenever a frame arrives and at least every half
period, so the drives' watchdogs run while no SYNC comes. Lock-step: each SYNC advances the
plant to ``seq × period``, a period per stretch; then the axes act on their latched RPDOs
and run their timers, EMCYs and due heartbeats go out, then the TPDOs (node by node, each in
PDO order). Before the first SYNC plant time stays 0 and heartbeats follow the wall clock.

The wheel's motor model (torque lag, the wheel's torque limit, friction) is the plant's own
drive (:class:`~plant_emulator.devices.MotorDrive`), kept armed and commanded with the
axis's torque before every stretch of integration; the axis is the drive's CANopen
personality on top of it, as :mod:`drivers.backends.odrive.plant` does for ODrives.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import struct
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import can
import canopen
from can.broadcastmanager import ModifiableCyclicTaskABC
from canopen import SdoAbortedError
from canopen.objectdictionary import ODVariable, datatypes

from drivers.backends.cia402 import codec
from drivers.backends.cia402.emulator import RPDO_OBJECTS, TPDO_OBJECTS, AxisConfig, Cia402Axis
from drivers.backends.cia402.objects import (
    ABORT_DEVICE_STATE,
    ABORT_NOT_MAPPABLE,
    ABORT_PDO_LENGTH,
    ABORT_UNSUPPORTED_ACCESS,
    ABORT_VALUE_RANGE,
    COB_ID_SYNC,
    COMMUNICATION_CYCLE_PERIOD,
    CONSUMER_HEARTBEAT_TIME,
    EMCY_HEARTBEAT,
    ERROR_REGISTER,
    PDO_COB_ID,
    PDO_COUNT,
    PDO_EVENT_TIMER,
    PDO_NOT_VALID,
    PDO_TRANSMISSION_TYPE,
    PRE_DEFINED_ERROR_FIELD,
    RPDO_COMM,
    RPDO_MAP,
    SYNC_COUNTER_OVERFLOW,
    TPDO_COMM,
    TPDO_MAP,
    TRANSMISSION_EVENT,
    TRANSMISSION_SYNC_MAX,
    WATCHDOG_CYCLES,
    NmtState,
    split_axis,
)
from drivers.bus import FrameBus, open_bus
from drivers.cli import STOP_POLL_S, RunOptions, process_usage, run_drive_settings, update_run_json
from drivers.errors import ConfigError
from drivers.faults import FaultConfig, wrap_bus
from drivers.protocol import NmtCommand, NodeId
from drivers.realtime import IdlePoller
from drivers.robot import DriveSpec, EncoderSpec
from drivers.timedbus import BusTimingConfig, wrap_timed
from logs.live import LiveTarget, live_announcement
from logs.schemas import pose_in_frame
from logs.writer import LogWriter
from plant_emulator.devices import Event
from plant_emulator.node import plant_log_path, truth_channel, write_truth
from plant_emulator.plant import Plant

#: the emulated drive's object dictionary
EDS_PATH = Path(__file__).with_name("cia402.eds")
#: /pose/truth is written every this many SYNCs (/plant/truth has every one)
POSE_EVERY = 10
#: real time: the loop wakes at least this often to run the drives' timers [s] (at most
#: half a period)
MAX_WAIT_S = 0.005
#: the heartbeat ids a node may consume (0x1016), of producers 1..127
_HEARTBEAT_IDS = range(0x701, 0x780)
#: struct codes of the PDO-mappable data types
_STRUCT_CODES = {datatypes.INTEGER8: "b", datatypes.UNSIGNED8: "B", datatypes.INTEGER16: "h",
                 datatypes.UNSIGNED16: "H", datatypes.INTEGER32: "i", datatypes.UNSIGNED32: "I"}
#: the torque seq handed to the plant's drive wraps like a SYNC sequence
_SEQ_MASK = 0xFFFF
_NMT_RESET_NODE, _NMT_RESET_COMMUNICATION = 0x81, 0x82
#: SDO abort: client/server command specifier not valid or unknown (CiA 301)
_ABORT_COMMAND_SPECIFIER = 0x05040001
_NMT_NAMES = {int(state): state.name for state in NmtState}
#: canopen's NMT state names -> the heartbeat's state byte
_NMT_STATE_OF = {"INITIALISING": NmtState.BOOT_UP, "STOPPED": NmtState.STOPPED,
                 "OPERATIONAL": NmtState.OPERATIONAL,
                 "PRE-OPERATIONAL": NmtState.PRE_OPERATIONAL}

__all__ = ["CanopenBus", "Cia402Node", "Cia402PlantNode", "build_nodes", "cia402_settings",
           "serve"]


# -- canopen's bus ------------------------------------------------------------------------


class _PolledTask(ModifiableCyclicTaskABC):
    """A periodic frame that :class:`CanopenBus` sends when polled (no thread)."""

    def __init__(self, messages: can.Message | Sequence[can.Message], period: float) -> None:
        super().__init__(messages, period)
        #: when it is due next on the polling clock [s] (None: at the next poll)
        self.next_s: float | None = None
        self.stopped = False

    def stop(self) -> None:
        self.stopped = True


class CanopenBus(can.BusABC):
    """The bus of the plant's ``canopen.Network``: frames go out through ``send`` (the
    plant's bus); periodic frames are sent by :meth:`poll` on the plant's clock. It
    receives nothing: the plant feeds the network with ``network.notify``."""

    def __init__(self, send: Callable[[can.Message], None]) -> None:
        self._send_frame = send
        self._tasks: list[_PolledTask] = []
        super().__init__(channel="cia402-plant")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._send_frame(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return None, False

    def _send_periodic_internal(
            self, msgs: can.Message | Sequence[can.Message], period: float,
            duration: float | None = None, autostart: bool = True,
            modifier_callback: Callable[[can.Message], None] | None = None,
    ) -> _PolledTask:
        task = _PolledTask(msgs, period)
        self._tasks.append(task)
        return task

    def poll(self, now_s: float) -> None:
        """Send the periodic frames due at ``now_s`` [s]; a missed period is skipped."""
        self._tasks = [task for task in self._tasks if not task.stopped]
        for task in self._tasks:
            if task.next_s is None or now_s >= task.next_s - 1e-9:
                for msg in task.messages:
                    self._send_frame(msg)
                due = now_s if task.next_s is None else task.next_s
                task.next_s = due + task.period * (int((now_s - due) / task.period + 1e-9) + 1)

    def rebase(self, now_s: float) -> None:
        """Make every periodic frame due at ``now_s`` [s] (a new polling clock)."""
        for task in self._tasks:
            task.next_s = now_s


class _CanopenErrors(logging.Handler):
    """canopen's own errors while it serves a frame (e.g. an SDO segment without its
    initiate: its server aborts the transfer and logs the exception): kept for the plant to
    count as a rejected frame, instead of a traceback on stderr."""

    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(" ".join(record.getMessage().split()))


# -- one node ------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Pdo:
    """A valid PDO, compiled: its frame id, codec, objects and transmission type."""

    number: int
    can_id: int
    codec: struct.Struct
    #: per mapped object: (axis number or None for a node object, axis A's index)
    objects: tuple[tuple[int | None, int], ...]
    transmission: int

    @property
    def synchronous(self) -> bool:
        """Acted on (RPDO) or sent (TPDO) on SYNC."""
        return self.transmission <= TRANSMISSION_SYNC_MAX


class Cia402Node:
    """One emulated CiA 402 node on ``network``: a ``canopen.LocalNode`` from ``eds`` and
    its axes (axis number 0 = A, 1 = B).

    :param clock: plant time now [s] (SDO writes act at once, at this time)
    :param events: the plant's event list, for NMT and SDO events
    """

    def __init__(self, network: canopen.Network, node_id: int, axes: dict[int, Cia402Axis],
                 eds: Path, *, clock: Callable[[], float], events: list[Event]) -> None:
        self.node_id = node_id
        self.axes = axes
        self.name = f"cia402_{node_id}"
        self._clock = clock
        self._events = events
        self.local = canopen.LocalNode(node_id, canopen.import_od(str(eds), node_id))
        self.od = self.local.object_dictionary
        network[node_id] = self.local
        network.subscribe(codec.NMT_ID, self._on_nmt)  # after the NMT slave's own handler
        self.local.add_read_callback(self._on_read)
        self.local.add_write_callback(self._on_write)
        #: RPDOs by frame id, TPDOs in PDO order (compiled from the OD when it changed)
        self._rpdos: dict[int, _Pdo] = {}
        self._tpdos: list[_Pdo] = []
        self._tpdo_counts: dict[int, int] = {}
        self._dirty = True
        #: the error history (0x1003), newest first: error code | additional info << 16
        self.errors: list[int] = []
        #: consumer heartbeat: (producer node, timeout [s]) or None, and the last seen [s]
        self._consumer: tuple[int, float] | None = None
        self._last_heartbeat_s: float | None = None
        self.emcy_sent = 0

    # -- NMT ------------------------------------------------------------------------------

    @property
    def nmt_state(self) -> int:
        """The NMT state (:class:`~drivers.backends.cia402.objects.NmtState` value; 0 while
        initialising)."""
        return _NMT_STATE_OF.get(self.local.nmt.state, NmtState.BOOT_UP)

    def boot(self) -> None:
        """Send the boot-up message and enter PRE-OPERATIONAL with the heartbeat of 0x1017."""
        self.local.nmt.stop_heartbeat()
        self.local.nmt.send_command(_NMT_RESET_COMMUNICATION)  # INITIALISING: boot-up
        self.local.nmt.send_command(0x80)  # PRE-OPERATIONAL: starts the heartbeat
        self._dirty = True
        self._tpdo_counts.clear()

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        command, node = codec.NMT_COMMAND.unpack(bytes(data))
        if node not in (0, self.node_id):
            return
        if command in (_NMT_RESET_NODE, _NMT_RESET_COMMUNICATION):
            area = range(0x1000, 0x10000) if command == _NMT_RESET_NODE else range(0x1000, 0x2000)
            for index in [index for index in self.local.data_store if index in area]:
                del self.local.data_store[index]
            if command == _NMT_RESET_NODE:
                for axis in self.axes.values():
                    axis.power_on()
            self.errors.clear()
            self._consumer, self._last_heartbeat_s = None, None
            what = "reset node" if command == _NMT_RESET_NODE else "reset communication"
            self._events.append(("INFO", f"{self.name}.nmt", f"{what}: boot-up, PRE-OPERATIONAL"))
            self.boot()
            return
        self._events.append(("INFO", f"{self.name}.nmt",
                             (f"NMT command {command:#04x}: "
                              f"{_NMT_NAMES.get(self.nmt_state, self.nmt_state)}")))
        self._tpdo_counts.clear()

    # -- the object dictionary ------------------------------------------------------------

    def _variable(self, index: int, subindex: int) -> ODVariable:
        entry = self.od[index]
        variable = entry if isinstance(entry, ODVariable) else entry[subindex]
        assert isinstance(variable, ODVariable)
        return variable

    def value(self, index: int, subindex: int = 0) -> int:
        """The value of object ``index``:``subindex`` now (as an SDO upload reads it)."""
        variable = self._variable(index, subindex)
        decoded = variable.decode_raw(self.local.get_data(index, subindex))
        assert isinstance(decoded, int)
        return decoded

    def _on_read(self, *, index: int, subindex: int, od: ODVariable) -> int | None:
        if 0x6000 <= index < 0x7000:
            axis_number, base = split_axis(index)
            axis = self.axes.get(axis_number)
            return None if axis is None else axis.read(base, subindex)
        if index == ERROR_REGISTER:
            return self.error_register
        if index == PRE_DEFINED_ERROR_FIELD:
            if subindex == 0:
                return len(self.errors)
            return self.errors[subindex - 1] if subindex <= len(self.errors) else 0
        return None

    @property
    def error_register(self) -> int:
        """0x1001: the axes' error register bits."""
        register = 0
        for axis in self.axes.values():
            register |= axis.error_register
        return register

    def _on_write(self, *, index: int, subindex: int, od: ODVariable, data: bytes) -> None:
        """Check an SDO download before canopen stores it; raise SdoAbortedError to refuse."""
        value = od.decode_raw(data)
        assert isinstance(value, int)
        if 0x6000 <= index < 0x7000:
            axis_number, base = split_axis(index)
            if axis_number in self.axes:
                self.axes[axis_number].write(base, subindex, value, self._clock())
            return
        if RPDO_COMM <= index < RPDO_COMM + PDO_COUNT or TPDO_COMM <= index < TPDO_COMM + PDO_COUNT:
            self._check_comm(index, subindex, value)
        elif RPDO_MAP <= index < RPDO_MAP + PDO_COUNT or TPDO_MAP <= index < TPDO_MAP + PDO_COUNT:
            self._check_mapping(index, subindex, value)
        elif index == PRE_DEFINED_ERROR_FIELD:
            if value != 0:
                self._abort(ABORT_VALUE_RANGE, "0x1003 sub 0: only 0 (clear the history) "
                                               f"may be written, not {value}")
            self.errors.clear()
        elif index == SYNC_COUNTER_OVERFLOW:
            if value == 1 or value > 240:
                self._abort(ABORT_VALUE_RANGE, f"0x1019 = {value} refused (0, or 2..240)")
            if self.value(COMMUNICATION_CYCLE_PERIOD):
                self._abort(ABORT_DEVICE_STATE, "0x1019 changes only while 0x1006 is 0 "
                                                "(CiA 301)")
        elif index == COB_ID_SYNC and value != codec.SYNC_ID:
            self._abort(ABORT_VALUE_RANGE, f"0x1005 = {value:#x} refused: the drive consumes "
                                           f"SYNC {codec.SYNC_ID:#05x} only")
        elif index == CONSUMER_HEARTBEAT_TIME and subindex == 1:
            producer, time_ms = value >> 16 & 0xFF, value & 0xFFFF
            if time_ms and not 1 <= producer <= 127:
                self._abort(ABORT_VALUE_RANGE, f"0x1016 sub 1: producer node {producer}")
            self._consumer = (producer, time_ms * 1e-3) if time_ms else None
            self._last_heartbeat_s = None
        self._dirty = True

    def _abort(self, code: int, text: str) -> None:
        self._events.append(("WARNING", f"{self.name}.sdo", f"SDO abort {code:#010x}: {text}"))
        raise SdoAbortedError(code)

    def _check_comm(self, index: int, subindex: int, value: int) -> None:
        receive = index < TPDO_COMM
        number = index - (RPDO_COMM if receive else TPDO_COMM) + 1
        what = f"{'R' if receive else 'T'}PDO{number}"
        if subindex == PDO_COB_ID:
            can_id, valid = value & 0x1FFFFFFF, not value & PDO_NOT_VALID
            current = self.value(index, PDO_COB_ID)
            if value & 1 << 29 or can_id > 0x7FF:
                self._abort(ABORT_VALUE_RANGE, f"{what} COB-ID {value:#010x}: 29-bit ids "
                                               "are not supported")
            if valid and not current & PDO_NOT_VALID and can_id != current & 0x7FF:
                self._abort(ABORT_VALUE_RANGE, f"{what} COB-ID changed while the PDO is valid")
            if receive and valid and can_id != codec.rpdo_id(number, self.node_id):
                self._abort(ABORT_VALUE_RANGE, f"{what} COB-ID {can_id:#05x}: the emulated "
                                               "drive receives its pre-defined RPDO ids only")
            if valid:  # the mapping it enables must be this node's (e.g. no axis B on one axis)
                mapping = (RPDO_MAP if receive else TPDO_MAP) + number - 1
                for sub in range(1, self.value(mapping, 0) + 1):
                    self._check_entry(what, codec.Mapped.of_entry(self.value(mapping, sub)),
                                      receive, enabling=True)
        elif subindex == PDO_TRANSMISSION_TYPE:
            allowed = (value <= TRANSMISSION_SYNC_MAX or value in TRANSMISSION_EVENT
                       if receive else 1 <= value <= TRANSMISSION_SYNC_MAX)
            if not allowed:
                self._abort(ABORT_VALUE_RANGE, f"{what} transmission type {value} is not "
                            f"supported (RPDO 0..240, 254, 255; TPDO 1..240)")

    def _check_mapping(self, index: int, subindex: int, value: int) -> None:
        receive = index < TPDO_MAP
        number = index - (RPDO_MAP if receive else TPDO_MAP) + 1
        what = f"{'R' if receive else 'T'}PDO{number}"
        comm = (RPDO_COMM if receive else TPDO_COMM) + number - 1
        if not self.value(comm, PDO_COB_ID) & PDO_NOT_VALID:
            self._abort(ABORT_UNSUPPORTED_ACCESS, f"{what} mapping written while the PDO is "
                                                  "valid (set COB-ID bit 31 first)")
        if subindex == 0:
            if value > 8:
                self._abort(ABORT_PDO_LENGTH, f"{what}: {value} objects (8 at most)")
            bits = 0
            for entry_sub in range(1, value + 1):
                entry = codec.Mapped.of_entry(self.value(index, entry_sub))
                self._check_entry(what, entry, receive)
                bits += entry.bits
            if bits > 64:
                self._abort(ABORT_PDO_LENGTH, f"{what}: {bits} bits mapped (64 at most)")
            return
        if self.value(index, 0) != 0:
            self._abort(ABORT_UNSUPPORTED_ACCESS, f"{what} mapping entry written while sub 0 "
                                                  "is not 0 (disable the mapping first)")
        if value:
            self._check_entry(what, codec.Mapped.of_entry(value), receive)

    def _check_entry(self, what: str, entry: codec.Mapped, receive: bool, *,
                     enabling: bool = False) -> None:
        """Refuse (0x06040041) an entry the drive cannot map in this direction; one of an
        axis the node does not have only when its PDO is enabled (the EDS's default
        mappings of axis B must read back and write again on a single-axis node)."""
        mappable = False
        if entry.index in self.od and entry.subindex == 0 and 0x6000 <= entry.index < 0x7000:
            axis_number, base = split_axis(entry.index)
            variable = self._variable(entry.index, 0)
            mappable = ((axis_number in self.axes or not enabling) and variable.pdo_mappable
                        and base in (RPDO_OBJECTS if receive else TPDO_OBJECTS)
                        and len(variable) == entry.bits)
        elif entry.index == ERROR_REGISTER and not receive:
            mappable = entry.subindex == 0 and entry.bits == 8
        if not mappable:
            self._abort(ABORT_NOT_MAPPABLE, f"{what}: object {entry.index:#06x} sub "
                        f"{entry.subindex} ({entry.bits} bits) cannot be mapped")

    # -- the fast path --------------------------------------------------------------------

    def compile(self) -> None:
        """Compile the valid PDOs from the OD and set the axes' watchdogs (if it changed)."""
        if not self._dirty:
            return
        self._dirty = False
        self._rpdos = {}
        self._tpdos = []
        rpdo_timeouts: dict[int, float] = {}
        for receive in (True, False):
            for number in range(1, PDO_COUNT + 1):
                pdo = self._compile_pdo(receive, number)
                if pdo is None:
                    continue
                if receive:
                    self._rpdos[pdo.can_id] = pdo
                    timer_s = self.value(RPDO_COMM + number - 1, PDO_EVENT_TIMER) * 1e-3
                    for axis_number, _ in pdo.objects:
                        if axis_number is not None and timer_s > 0.0:
                            rpdo_timeouts[axis_number] = min(
                                timer_s, rpdo_timeouts.get(axis_number, timer_s))
                else:
                    self._tpdos.append(pdo)
        cycle_s = self.value(COMMUNICATION_CYCLE_PERIOD) * 1e-6
        for axis_number, axis in self.axes.items():
            axis.rpdo_timeout_s = rpdo_timeouts.get(axis_number, 0.0)
            axis.sync_timeout_s = axis.rpdo_timeout_s or WATCHDOG_CYCLES * cycle_s

    def _compile_pdo(self, receive: bool, number: int) -> _Pdo | None:
        comm = (RPDO_COMM if receive else TPDO_COMM) + number - 1
        mapping = (RPDO_MAP if receive else TPDO_MAP) + number - 1
        cob_id = self.value(comm, PDO_COB_ID)
        count = self.value(mapping, 0)
        if cob_id & PDO_NOT_VALID or count == 0:
            return None
        codes = "<"
        objects: list[tuple[int | None, int]] = []
        for sub in range(1, count + 1):
            entry = codec.Mapped.of_entry(self.value(mapping, sub))
            data_type = self._variable(entry.index, entry.subindex).data_type
            assert data_type is not None  # every EDS entry has one
            codes += _STRUCT_CODES[data_type]
            if 0x6000 <= entry.index < 0x7000:
                objects.append(split_axis(entry.index))
            else:
                objects.append((None, entry.index))
        return _Pdo(number, cob_id & 0x7FF, struct.Struct(codes), tuple(objects),
                    self.value(comm, PDO_TRANSMISSION_TYPE))

    def rpdo(self, can_id: int) -> _Pdo | None:
        """The valid RPDO of frame id ``can_id``, if any."""
        self.compile()
        return self._rpdos.get(can_id)

    @property
    def rpdo_ids(self) -> frozenset[int]:
        """The node's pre-defined RPDO ids (the only ones it can be configured to)."""
        return frozenset(codec.rpdo_id(n, self.node_id) for n in range(1, PDO_COUNT + 1))

    def receive_rpdo(self, pdo: _Pdo, data: bytes, now_s: float) -> None:
        """Hand an RPDO's objects to their axes (``data`` has the mapped length)."""
        per_axis: dict[int, dict[int, int]] = {}
        for (axis_number, index), value in zip(pdo.objects, pdo.codec.unpack(data)):
            if axis_number is not None:
                per_axis.setdefault(axis_number, {})[index] = value
        for axis_number, values in per_axis.items():
            self.axes[axis_number].receive_pdo(values, now_s, synchronous=pdo.synchronous)

    def tpdos(self) -> list[can.Message]:
        """The TPDOs due on this SYNC (OPERATIONAL only), sampled now."""
        if self.nmt_state != NmtState.OPERATIONAL:
            return []
        self.compile()
        frames = []
        for pdo in self._tpdos:
            count = self._tpdo_counts.get(pdo.number, 0) + 1
            if count < pdo.transmission:
                self._tpdo_counts[pdo.number] = count
                continue
            self._tpdo_counts[pdo.number] = 0
            values = [self.error_register if axis_number is None
                      else self.axes[axis_number].read(index) or 0
                      for axis_number, index in pdo.objects]
            frames.append(can.Message(arbitration_id=pdo.can_id, is_extended_id=False,
                                      data=pdo.codec.pack(*values)))
        return frames

    def send_emcy(self) -> None:
        """Send the axes' queued EMCYs (not while STOPPED: they are dropped) and keep the
        error history (0x1003)."""
        for axis in self.axes.values():
            for code, _ in axis.pop_emcy():
                if code:
                    self.errors = [code, *self.errors][:8]
                if self.nmt_state != NmtState.STOPPED:
                    self.local.emcy.send(code, self.error_register)
                    self.emcy_sent += 1

    def heartbeat_consumed(self, can_id: int) -> bool:
        """Whether the node consumes heartbeat ``can_id`` (0x1016)."""
        return self._consumer is not None and can_id == 0x700 + self._consumer[0]

    def on_heartbeat(self, now_s: float) -> None:
        """A consumed heartbeat arrived at ``now_s`` [s]: monitoring runs from the first."""
        self._last_heartbeat_s = now_s

    def step(self, now_s: float) -> None:
        """Run the axes' timers and the heartbeat consumer at ``now_s`` [s]."""
        self.compile()
        if self._consumer is not None and self._last_heartbeat_s is not None:
            producer, timeout_s = self._consumer
            if now_s - self._last_heartbeat_s >= timeout_s - 1e-9:
                last, self._last_heartbeat_s = self._last_heartbeat_s, None
                for axis in self.axes.values():
                    axis.fault(EMCY_HEARTBEAT,
                               f"no heartbeat of node {producer} for {1e3 * timeout_s:.0f} ms "
                               f"(the last at plant time {last:.4f} s): torque off at plant "
                               f"time {now_s:.4f} s")
        for axis in self.axes.values():
            axis.step(now_s)
        self.send_emcy()

    def sync(self, now_s: float) -> None:
        """A SYNC at ``now_s`` [s] (PRE-OPERATIONAL or OPERATIONAL): the axes act on their
        latched RPDOs; then their timers run and their EMCYs go out."""
        self.compile()
        for axis in self.axes.values():
            axis.sync(now_s)
        self.step(now_s)


# -- the plant's node ---------------------------------------------------------------------


class Cia402PlantNode:
    """Serve ``plant`` with the emulated CiA 402 drives on ``bus``; log to ``log``.

    :param wheels: per wheel (left, right): (node id, axis number)
    :param configs: the axes' power-on configurations, wheel order
    :param period_s: the control period [s]
    :param lockstep: lock-step clock (see the module docstring)
    """

    def __init__(self, plant: Plant, bus: FrameBus, log: LogWriter,
                 configs: tuple[AxisConfig, AxisConfig], *, period_s: float,
                 lockstep: bool, rad_per_count: float, eds: Path = EDS_PATH,
                 on_start: Callable[[], None] | None = None) -> None:
        self.plant = plant
        self.bus = bus
        self.log = log
        self.period_s = period_s
        self.period_ns = round(period_s * 1e9)
        self.lockstep = lockstep
        self.rad_per_count = rad_per_count
        self.on_start = on_start
        self.axes = tuple(Cia402Axis(config) for config in configs)
        self._events: list[Event] = []
        self.canbus = CanopenBus(bus.send)
        self.network = canopen.Network(self.canbus)
        self.nodes: dict[int, Cia402Node] = {}
        for config in configs:
            node_axes = {axis.config.axis: axis for axis in self.axes
                         if axis.config.node_id == config.node_id}
            if config.node_id not in self.nodes:
                self.nodes[config.node_id] = Cia402Node(
                    self.network, config.node_id, node_axes, eds, clock=self.now,
                    events=self._events)
        self._substeps = round(period_s / plant.substep_s)
        self._substeps_done = 0
        self._limit_Nm = plant.scenario.truth.drives.torque_limit_Nm
        self._command_seq = 0
        self.t0 = time.perf_counter()
        #: SYNCs handled; the control cycle of the last one (-1: none yet), its arrival [s]
        self.sync_count = 0
        self.last_seq = -1
        self._last_sync_arrival_s = 0.0
        #: frames handed on, rejected per reason, ignored (valid, not now) per reason
        self.accepted = 0
        self.rejected: Counter[str] = Counter()
        self.ignored: Counter[str] = Counter()
        self._ch_truth = truth_channel(log, plant)
        self._ch_pose = log.channel("/pose/truth", "foxglove.PoseInFrame")
        self._ch_drives = log.channel("/drives/state")
        self._ch_reject = log.channel("/bus/rejections")
        self._last_states: list[tuple[int, int]] = []
        self._sdo_ids = {codec.sdo_rx_id(node): node for node in self.nodes}
        self._canopen_errors = _CanopenErrors()
        self._canopen_log = logging.getLogger("canopen")
        self._canopen_log.addHandler(self._canopen_errors)
        self._canopen_log.propagate = False

    # -- clock ----------------------------------------------------------------------------

    def now(self) -> float:
        """Plant time now [s]: lock-step, the plant's; real time, the wall clock since the
        start."""
        return self.plant.t if self.lockstep else time.perf_counter() - self.t0

    def log_time_ns(self) -> int:
        """Log time: the last SYNC's ``seq × period`` in lock-step, else the wall clock."""
        if self.lockstep:
            return max(self.last_seq, 0) * self.period_ns
        return time.time_ns()

    def _catch_up(self, now_s: float) -> None:
        """Real time: integrate the whole substeps elapsed by ``now_s`` [s], a period at
        most per stretch, each commanded with the axes' torques."""
        due = int(now_s / self.plant.substep_s + 1e-9)
        while self._substeps_done < due:
            n = min(due - self._substeps_done, self._substeps)
            self._integrate(n)

    def _integrate(self, n: int) -> None:
        limit = self._limit_Nm
        for wheel, axis in enumerate(self.axes):
            # the axis limits the motor torque to the rated torque's share of the limit:
            # clip the float rounding so the plant's drive never reports a clamp that did not
            # happen
            torque = min(limit, max(-limit, axis.wheel_torque_Nm))
            self.plant.command_torque(wheel, torque, True, self._command_seq & _SEQ_MASK)
            self._command_seq += 1
        self.plant.advance(n)
        self._substeps_done += n

    # -- frames ---------------------------------------------------------------------------

    def handle(self, msg: can.Message) -> None:
        """Check one received frame and act on it now."""
        frame_id, dlc = msg.arbitration_id, len(msg.data)
        if msg.is_extended_id:
            self._reject("extended_id", frame_id, f"Extended frame {frame_id:#010x}: "
                                                  "CANopen (CiA 301) uses 11-bit ids here.")
            return
        if msg.is_remote_frame:
            self._reject("remote_frame", frame_id, f"Remote frame {frame_id:#05x}: the "
                                                   "emulated drives answer no RTR.")
            return
        if frame_id == codec.SYNC_ID:
            if dlc > 1 or (dlc == 1 and not 1 <= msg.data[0] <= 240):
                self._reject("wrong_dlc" if dlc > 1 else "sync_counter", frame_id,
                             f"SYNC with {dlc} data bytes (0, or 1: a counter 1..240)"
                             if dlc > 1 else f"SYNC counter {msg.data[0]} (1..240).")
                return
            self.accepted += 1
            self.on_sync(msg.data[0] if dlc else None, msg.timestamp or time.time())
            return
        if not self.lockstep:
            self._catch_up(self.now())
        node_id = self._sdo_ids.get(frame_id)
        if frame_id == codec.NMT_ID:
            if dlc != 2:
                self._reject("wrong_dlc", frame_id, f"NMT with {dlc} data bytes (2).")
                return
            self._notify(msg)
        elif node_id is not None:
            if dlc != 8:
                self._reject("wrong_dlc", frame_id, f"SDO request to node {node_id} with "
                                                    f"{dlc} data bytes (8).")
            elif self.nodes[node_id].nmt_state == NmtState.STOPPED:
                self.ignored["sdo_stopped"] += 1
            else:
                self._notify(msg)
        elif (node := self._rpdo_node(frame_id)) is not None:
            self._on_rpdo(node, msg)
        elif any(node.heartbeat_consumed(frame_id) for node in self.nodes.values()):
            if dlc != 1:
                self._reject("wrong_dlc", frame_id, f"Heartbeat with {dlc} data bytes (1).")
                return
            self.accepted += 1
            for node in self.nodes.values():
                if node.heartbeat_consumed(frame_id):
                    node.on_heartbeat(self.now())
        else:
            self._reject("unknown_id", frame_id, f"Frame id {frame_id:#05x} is no service "
                                                 "of the emulated CiA 402 nodes.")
        self._log_events(self.log_time_ns())

    def _rpdo_node(self, frame_id: int) -> Cia402Node | None:
        for node in self.nodes.values():
            if frame_id in node.rpdo_ids:
                return node
        return None

    def _on_rpdo(self, node: Cia402Node, msg: can.Message) -> None:
        pdo = node.rpdo(msg.arbitration_id)
        if pdo is None:
            self.ignored["pdo_not_valid"] += 1
            return
        if len(msg.data) != pdo.codec.size:
            self._reject("wrong_dlc", msg.arbitration_id,
                         f"RPDO{pdo.number} of node {node.node_id} with {len(msg.data)} data "
                         f"bytes ({pdo.codec.size} mapped).")
            return
        if node.nmt_state != NmtState.OPERATIONAL:
            self.ignored["pdo_not_operational"] += 1
            return
        self.accepted += 1
        node.receive_rpdo(pdo, bytes(msg.data), self.now())

    def _notify(self, msg: can.Message) -> None:
        try:
            self.network.notify(msg.arbitration_id, msg.data, msg.timestamp)
        except struct.error as error:
            # canopen's SDO server fails to word its own abort for a segment of no transfer
            # (it has no index to name): the abort goes out here, the frame is counted
            self._canopen_errors.messages.append(f"{type(error).__name__}: {error}")
            node = self._sdo_ids[msg.arbitration_id]
            self.bus.send(can.Message(
                arbitration_id=codec.sdo_tx_id(node), is_extended_id=False,
                data=struct.pack("<BHBL", 0x80, 0, 0, _ABORT_COMMAND_SPECIFIER)))
        errors = self._canopen_errors.messages
        if errors:
            self._reject("sdo_protocol", msg.arbitration_id,
                         f"canopen refused the frame {bytes(msg.data).hex()}: {'; '.join(errors)}")
            errors.clear()
        else:
            self.accepted += 1

    def _reject(self, reason: str, frame_id: int, text: str) -> None:
        self.rejected[reason] += 1
        self.log.write(self._ch_reject, self.log_time_ns(), {
            "t": self.plant.t, "reason": reason, "frame_id": frame_id, "text": text,
            "count": self.rejected[reason]})

    # -- SYNC ------------------------------------------------------------------------------

    def _sync_seq(self, counter: int | None, arrival_s: float) -> int:
        """The control cycle of a SYNC: from its counter (0x1019: the host sends cycle k's
        SYNC with k mod overflow + 1), else one more than the last in lock-step, and in real
        time one more per period elapsed since the last SYNC's arrival [s] (a controller that
        skips slots sends no SYNC for them)."""
        last = self.last_seq
        if counter is not None:
            if last < 0:
                return counter - 1
            overflow = next((node.value(SYNC_COUNTER_OVERFLOW) for node in self.nodes.values()
                             if node.value(SYNC_COUNTER_OVERFLOW)), 240)
            return last + ((counter - 1 - last) % overflow or overflow)
        if last < 0:
            return 0
        if self.lockstep:
            return last + 1
        return last + max(1, round((arrival_s - self._last_sync_arrival_s) / self.period_s))

    def on_sync(self, counter: int | None = None, arrival_s: float = 0.0) -> None:
        """One SYNC (``counter``: its counter byte, if any; ``arrival_s``: its receive time
        [s]): bring the plant to it, actuate, sample, answer, log."""
        seq = self._sync_seq(counter, arrival_s)
        first = self.last_seq < 0
        elapsed = seq if first else seq - self.last_seq
        self.last_seq, self._last_sync_arrival_s = seq, arrival_s
        self.sync_count += 1
        if self.lockstep:
            for _ in range(elapsed):  # a period per stretch, as in real time
                self._integrate(self._substeps)
        else:
            self._catch_up(self.now())
        if first:
            if self.lockstep:
                self.canbus.rebase(self.plant.t)  # heartbeats on the SYNC schedule from now
            if self.on_start is not None:
                self.on_start()
        now = self.now()
        truth = self.plant.truth()
        encoders = self.plant.sample(seq).encoders
        applied = (truth["tau1"], truth["tau2"])
        for wheel, axis in enumerate(self.axes):
            counts, speed = encoders[wheel]
            axis.measure(counts * self.rad_per_count, speed, applied[wheel])
        for node in self.nodes.values():
            if node.nmt_state in (NmtState.OPERATIONAL, NmtState.PRE_OPERATIONAL):
                node.sync(now)
            else:
                node.step(now)
        if self.lockstep:
            self.canbus.poll(now)
        for node in self.nodes.values():
            for msg in node.tpdos():
                self.bus.send(msg)
        log_ns = self.log_time_ns()
        write_truth(self.log, self._ch_truth, log_ns, seq, seq * self.period_s, self.plant.t,
                    truth)
        if seq % POSE_EVERY == 0:
            xm = 0.5 * (truth["x1"] + truth["x2"])
            ym = 0.5 * (truth["y1"] + truth["y2"])
            self.log.write(self._ch_pose, log_ns, pose_in_frame(log_ns, xm, ym, truth["theta1"]))
        self._log_events(log_ns)

    # -- timers, logging ------------------------------------------------------------------

    def step(self) -> None:
        """Real time, between SYNCs: integrate, run the drives' timers, send due heartbeats.
        Lock-step before the first SYNC: the heartbeats, on the wall clock."""
        if self.lockstep:
            if self.sync_count == 0:
                self.canbus.poll(time.perf_counter() - self.t0)
            return
        now = self.now()
        self._catch_up(now)
        for node in self.nodes.values():
            node.step(now)
        self.canbus.poll(now)
        self._log_events(self.log_time_ns())

    def pop_events(self) -> list[Event]:
        """Events of the plant, the nodes and the axes since the last call."""
        events = self.plant.pop_events()
        events.extend(self._events)
        self._events.clear()
        for axis in self.axes:
            events.extend(axis.pop_events())
        return events

    def _log_events(self, log_ns: int) -> None:
        for level, name, text in self.pop_events():
            self.log.event(log_ns, level, name, text)
        states = [(axis.statusword, axis.error_code) for axis in self.axes]
        if states != self._last_states:
            seq = max(self.last_seq, 0)
            for axis, (statusword, error) in zip(self.axes, states):
                self.log.write(self._ch_drives, log_ns, {
                    "seq": seq, "t": seq * self.period_s, "node": axis.config.node_id,
                    "state": statusword, "error": error})
            self._last_states = states

    # -- main loop ------------------------------------------------------------------------

    def serve(self, stop_after_s: float | None = None, *,
              check_stop: Callable[[], None]) -> None:
        """Boot the nodes, then serve until ``stop_after_s`` of plant time, or until
        ``check_stop`` raises (KeyboardInterrupt once a stop was requested)."""
        self.t0 = time.perf_counter()
        for node in self.nodes.values():
            node.boot()
        wait_s = min(MAX_WAIT_S, 0.5 * self.period_s)
        while stop_after_s is None or self.plant.t < stop_after_s - 1e-9:
            check_stop()
            frames = self.bus.recv_all(STOP_POLL_S if self.lockstep else wait_s)
            for msg in frames:
                self.handle(msg)
            self.step()
            self.log.service(0.0005 if self.lockstep else min(0.0005, 0.2 * self.period_s))

    def stats(self) -> dict[str, Any]:
        """Counters for run.json's ``plant_stats``."""
        refused: Counter[str] = Counter()
        for axis in self.axes:
            refused.update(axis.refused)
        return {"frames_accepted": self.accepted, "rejected_frames": dict(self.rejected),
                "ignored_frames": dict(self.ignored), "frames_sent": self.bus.sent,
                "plant_time_s": self.plant.t, "syncs": self.sync_count,
                "emcy_sent": sum(node.emcy_sent for node in self.nodes.values()),
                "cia402_refused": dict(refused)}

    def shutdown(self) -> None:
        """Stop the heartbeats and release canopen's bus."""
        for node in self.nodes.values():
            node.local.nmt.stop_heartbeat()
        self.canbus.shutdown()
        self._canopen_log.removeHandler(self._canopen_errors)
        self._canopen_log.propagate = True


# -- set-up --------------------------------------------------------------------------------


def cia402_settings(drives: DriveSpec, settings: Any, encoder: EncoderSpec) -> dict[str, Any]:
    """The emulated drives' configuration of the run, for run.json: the ``[drives.cia402]``
    settings and the units the drives start with (from ``[drives]`` and ``[encoder]``)."""
    from drivers.backends.cia402.settings import VELOCITY_UNITS

    gear = Fraction(drives.gear_ratio).limit_denominator(10000)
    factor, in_increments = VELOCITY_UNITS[settings.velocity_unit]
    return {
        **dataclasses.asdict(settings),
        "rated_torque_mNm": settings.rated_torque_mNm
        or max(1, round(drives.torque_limit_Nm / drives.gear_ratio * 1e3)),
        "encoder_increments": settings.increments_per_rev or encoder.counts_per_rev,
        "gear_ratio_fraction": [gear.numerator, gear.denominator],
        "velocity_rev_s_per_unit": None if in_increments else factor,
        "direction": list(drives.direction),
    }


def build_nodes(settings: dict[str, Any]) -> tuple[AxisConfig, AxisConfig]:
    """The (left, right) axes' configurations: one node each, or axes A and B of one node.

    :raises ConfigError: for a setting the axis refuses
    """
    configs = []
    gear_motor, gear_shaft = settings["gear_ratio_fraction"]
    for wheel in (0, 1):
        try:
            configs.append(AxisConfig(
                node_id=settings["node_ids"][wheel],
                axis=wheel if settings["layout"] == "dual_axis" else 0,
                rated_torque_mNm=settings["rated_torque_mNm"],
                encoder_increments=settings["encoder_increments"],
                gear_motor_revolutions=gear_motor, gear_shaft_revolutions=gear_shaft,
                direction=settings["direction"][wheel],
                velocity_rev_s_per_unit=settings["velocity_rev_s_per_unit"]))
        except ValueError as error:
            raise ConfigError(f"CiA 402 axis of wheel {wheel + 1}: {error}") from None
    return configs[0], configs[1]


def serve(args: argparse.Namespace, options: RunOptions, plant: Plant, *,
          initial_state: Sequence[float], faults: FaultConfig, rt_text: str,
          poller: IdlePoller | None, folder: Path,
          announce: Callable[[str], None] | None = None,
          check_stop: Callable[[], None], bus_timing: BusTimingConfig | None = None,
          live: LiveTarget | None = None) -> int:
    """Open the bus, serve ``plant`` with the emulated CiA 402 drives until stopped, and
    write run.json.

    ``run.json`` gets the ``plant`` section of the native node plus ``drives = "cia402"``
    and the ``cia402`` settings (:func:`cia402_settings`), and ``plant_stats`` at the end.

    :param poller: ``--idle-poll``'s poller, started on the first SYNC
    :param announce: reports the bus choice
    :param check_stop: raises KeyboardInterrupt once a stop was requested
    :param bus_timing: the modeled bus (``--bus-timing``), real time only: the host's
        shared wire places every frame by id; the lock-step model knows the native cycle
    :param live: the log's live view (:mod:`logs.live`)
    :returns: the exit status (0)
    :raises ConfigError: for --bus-timing in lock-step, or settings the drives refuse
    """
    if bus_timing is not None and options.lockstep:
        raise ConfigError("--bus-timing with --drives cia402 runs in real time only: the "
                          "lock-step bus model knows the native cycle's frames")
    scenario = plant.scenario
    truth = scenario.truth
    settings = cia402_settings(truth.drives, run_drive_settings(truth, options), truth.encoder)
    configs = build_nodes(settings)
    node_bus, choice = open_bus(args, role="plant", accept_ids=_accept_ids(configs),
                                announce=announce)
    bus = wrap_timed(wrap_bus(node_bus, faults, role="plant", seed=options.seed,
                              lockstep=options.lockstep, period_s=options.period_s),
                     bus_timing, role="plant", period_s=options.period_s, lockstep=False,
                     choice=choice)
    if options.rt:
        print(f"plant: {rt_text}", file=sys.stderr)
    update_run_json(folder, {
        "robot": plant.true_parameters(),
        "plant": {"scenario": scenario.name, "seed": options.seed, "rate_hz": options.rate_hz,
                  "lockstep": options.lockstep, "substeps": scenario.substeps,
                  "initial_state": list(initial_state), "bus": choice.to_dict(),
                  "faults": faults.to_dict(), "rt": rt_text, "truth": truth.to_dict(),
                  "bus_timing": None if bus_timing is None else bus_timing.to_dict(),
                  "drives": "cia402", "cia402": settings},
    })
    metadata = {"plant": {"scenario": scenario.name, "seed": str(options.seed),
                          "rate_hz": str(options.rate_hz), "lockstep": str(options.lockstep),
                          "drives": "cia402"}}
    with LogWriter(plant_log_path(folder), metadata=metadata, live=live) as log:
        if text := live_announcement("wmr-plant", live, log.live_port):
            print(text, file=sys.stderr, flush=True)
        node = Cia402PlantNode(plant, bus, log, configs, period_s=options.period_s,
                               lockstep=options.lockstep,
                               rad_per_count=truth.encoder.rad_per_count,
                               on_start=None if poller is None else poller.start)
        if options.log_frames:
            from logs.frames import FrameLogger
            bus.hook = FrameLogger(log, node.log_time_ns, lockstep=options.lockstep)
        for drive in (NodeId.DRIVE_LEFT, NodeId.DRIVE_RIGHT):  # the axes switch the motors
            plant.nmt(NmtCommand.ARM, drive)
        try:
            node.serve(args.stop_after, check_stop=check_stop)
        except KeyboardInterrupt:
            pass
        finally:
            node.shutdown()
            bus.shutdown()
            stats = node.stats()
            update_run_json(folder, {"plant_stats": {
                **stats, "process": process_usage(),
                "faults_injected": dict(getattr(bus, "injected", {}))}})
            log_ns = node.log_time_ns()
            for level, name, text in node.pop_events():
                log.event(log_ns, level, name, text)
            log.event(log_ns, "INFO", "plant_stopped",
                      f"plant emulator (CiA 402, nodes {sorted(set(settings['node_ids']))}) "
                      f"stopped at plant time {plant.t:.3f} s, {stats['frames_accepted']} "
                      f"frames accepted, rejected: {stats['rejected_frames'] or 'none'}")
    return 0


def _accept_ids(configs: Iterable[AxisConfig]) -> list[int]:
    """The ids the emulated nodes of ``configs`` consume (before the node exists)."""
    nodes = {config.node_id for config in configs}
    ids = {codec.NMT_ID, codec.SYNC_ID}
    for node in nodes:
        ids.add(codec.sdo_rx_id(node))
        ids.update(codec.rpdo_id(n, node) for n in range(1, PDO_COUNT + 1))
    ids.update(set(_HEARTBEAT_IDS) - {codec.heartbeat_id(node) for node in nodes})
    return sorted(ids)
