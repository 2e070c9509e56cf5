"""``--log-frames``: every CAN frame a node sends or receives, on ``/can/frames``; and what the
wire faults did (:class:`WireEventLogger`).

With ``--bus-timing`` each record also carries the frame's modeled time on the wire
(``bus_start_s``: SOF, ``bus_end_s``: end of EOF, its delivery; ``bus_wait_s``: from its
hand-over to SOF), on the log clock, and is written at its delivery; without it (and for
frames before the first SYNC) the three are null.

In lock-step the log must not depend on the wall clock, so that one seed gives the same
bytes (docs/logs.md). Two things would make it: the handshake before the first SYNC runs on
the wall clock (how many heartbeats it takes varies), so the record starts at the first
SYNC (the frames before it counted in :attr:`FrameLogger.skipped`); and a node receives its
frames in batches whose bounds depend on the OS, so a received frame is written when the
node next sends one (or when the log closes), after what the node wrote on handling it.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import can

from drivers.protocol import FRAME_BY_NAME
from drivers.sharedwire import Placed
from drivers.wire import WireFrame
from drivers.wirefaults import WireEvent
from logs.writer import LogWriter

#: the lock-step clock's frame: SYNC, CANopen's id, which every synchronous back-end sends
SYNC_ID = FRAME_BY_NAME["SYNC"].frame_id


class FrameLogger:
    """A :class:`drivers.bus.NodeBus` hook that records each frame in the node's log.

    :param log_time_ns: the node's log clock (lock-step: derived from seq)
    :param lockstep: record from the first SYNC on (see the module docstring)
    """

    def __init__(self, log: LogWriter, log_time_ns: Callable[[], int], *,
                 lockstep: bool = False) -> None:
        self.log = log
        self.log_time_ns = log_time_ns
        self.channel = log.channel("/can/frames")
        #: the id that starts the record (the SYNC of the lock-step clock); None: started
        self.start_id: int | None = SYNC_ID if lockstep else None
        #: frames not recorded: before the first frame of ``start_id``
        self.skipped = 0
        #: lock-step: received frames held until this node sends, as (log time, record)
        self._held: list[tuple[int, dict[str, object]]] | None = [] if lockstep else None
        if lockstep:
            log.before_close(self.flush)

    def __call__(self, msg: can.Message, direction: str) -> None:
        """Record ``msg``; ``direction`` is ``"tx"`` or ``"rx"``."""
        self._write(self.log_time_ns(), msg, direction, None)

    def record_timed(self, msg: can.Message, direction: str, frame: WireFrame | Placed,
                     log_ns: int | None = None) -> None:
        """Record ``msg`` as the modeled wire carried it (``--bus-timing``), its times on the
        log clock, at ``log_ns`` (real time: when it was handed to the node), else at its
        delivery (lock-step: the model's clock is the log clock)."""
        self._write(round(frame.end_s * 1e9) if log_ns is None else log_ns, msg, direction,
                    frame)

    def _write(self, ns: int, msg: can.Message, direction: str,
               frame: WireFrame | Placed | None) -> None:
        if self.start_id is not None:
            if msg.arbitration_id != self.start_id or msg.is_extended_id:
                self.skipped += 1
                return
            self.start_id = None
        record: dict[str, object] = {
            "t": ns * 1e-9, "id": msg.arbitration_id, "dlc": msg.dlc,
            "data": bytes(msg.data).hex(), "direction": direction,
            "is_error": msg.is_error_frame, "is_remote": msg.is_remote_frame,
            "is_extended": msg.is_extended_id,
            "bus_start_s": None if frame is None else frame.start_s,
            "bus_end_s": None if frame is None else frame.end_s,
            "bus_wait_s": None if frame is None else frame.waited_s}
        if self._held is not None:
            if direction == "rx":
                self._held.append((ns, record))
                return
            self.flush()
        self.log.write(self.channel, ns, record)

    def flush(self) -> None:
        """Write the received frames held back (lock-step)."""
        if self._held:
            for ns, record in self._held:
                self.log.write(self.channel, ns, record)
            self._held.clear()


class WireEventLogger:
    """The wire faults' trace in the controller's log (lock-step, ``--bus-timing``).

    Each node's TEC/REC state change (error-active, error-passive, bus-off) is an ``/events``
    record (``wire.<node>``; WARNING for passive, ERROR for bus-off, INFO back to active);
    with ``frames`` (``--log-frames``) every destroyed attempt, lost frame and rogue frame is
    also a ``/can/wire`` record, at its model time (the log clock in lock-step).
    """

    def __init__(self, log: LogWriter, *, frames: bool) -> None:
        self.log = log
        self.channel = log.channel("/can/wire") if frames else None

    def __call__(self, event: WireEvent) -> None:
        """Record ``event``."""
        ns = round(event.t_s * 1e9)
        if event.kind == "state":
            level = {"active": "INFO", "passive": "WARNING", "off": "ERROR"}[event.state]
            name = {"active": "error-active", "passive": "error-passive",
                    "off": "bus-off"}[event.state]
            self.log.event(ns, level, f"wire.{event.node}",
                           f"{event.node} {name} (TEC {event.tec}, REC {event.rec})")
        if self.channel is None:
            return
        msg = event.msg
        self.log.write(self.channel, ns, {
            "t": event.t_s, "kind": event.kind, "node": event.node,
            "id": None if msg is None else msg.arbitration_id,
            "data": None if msg is None else bytes(msg.data).hex(),
            "bus_handed_over_s": _finite(event.enqueued_s),
            "bus_start_s": _finite(event.start_s), "error_s": _finite(event.error_s),
            "bus_end_s": _finite(event.end_s), "bus_idle_s": _finite(event.idle_s),
            "error_bit": None if event.error_bit < 0 else event.error_bit,
            "reason": event.reason or None, "tec": event.tec, "rec": event.rec,
            "state": event.state or None})

    def rogue(self, frame: WireFrame) -> None:
        """A rogue frame delivered (``/can/wire``, kind ``rogue``)."""
        if self.channel is None:
            return
        self.__call__(WireEvent("rogue", frame.end_s, frame.node, frame.msg, frame.enqueued_s,
                                frame.start_s, end_s=frame.end_s, idle_s=frame.idle_s))


def _finite(value: float) -> float | None:
    return None if math.isnan(value) else value  # NaN: not given
