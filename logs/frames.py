"""``--log-frames``: every CAN frame a node sends or receives, on ``/can/frames``.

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

from collections.abc import Callable

import can

from drivers.protocol import FRAME_BY_NAME
from drivers.sharedwire import Placed
from drivers.wire import WireFrame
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
