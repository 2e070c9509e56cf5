"""One shared CAN wire, modeled: arbitration by identifier, each frame's time from its bits.

Pure and deterministic (no I/O, no clock): nodes hand frames to :meth:`Wire.enqueue` at
model times; :meth:`Wire.settle` places them on the wire. The rules (ISO 11898-1):

* The wire carries one frame at a time; a frame's time is that of its real bits at the
  bus's rates (:mod:`drivers.bustime`), and the wire stays busy for the intermission after
  its EOF.
* When the wire goes idle (or a frame is handed over while it is idle), every node offers
  its most urgent pending frame and the lowest identifier among them wins arbitration: the
  loser is not destroyed, it simply waits for the next idle moment. A frame handed over
  while the wire is busy, even during the intermission, waits for its end.
* A frame is delivered to every node, its sender included (the transmit confirmation), at
  the end of its last EOF bit: every node sees the same frames in the same order.
* Each node's transmit queue is ordered by priority (``queue="priority"``): the node offers
  its lowest identifier, as a CAN controller does with several transmit mailboxes (bxCAN,
  M_CAN's Tx buffers with priority-ordered requests). SocketCAN's default queueing discipline
  (``pfifo_fast``) is a FIFO instead: a node offers its *oldest* pending frame
  (``queue="fifo"``), so a low identifier queued behind a high one of the same node waits
  for it and for everything that beats it (priority inversion: a node's SYNC stuck behind
  its own heartbeat). The arbitration between nodes is the same in both.

Ties that the wire cannot have (two nodes offering the same identifier: a real bus would see
an error) are broken by node name and the node's own order, so that the model is a function
of the frames alone.

With ``faults`` (a :class:`drivers.wirefaults.WireFaultModel`) an attempt may be destroyed
(an error frame, then it re-arbitrates), a node's confinement decides when it may start
(suspend transmission, bus-off), a frame may be lost (bus-off, overwritten by its node's
next one with the same identifier) and a rogue node takes part: :meth:`Wire.place_one` then
returns None for an arbitration that delivered nothing.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import can

from drivers.bustime import DEFAULT_BITRATE, FrameBits, frame_bits, frame_bits_of

if TYPE_CHECKING:
    from drivers.wirefaults import WireFaultModel

__all__ = ["BusTiming", "Queued", "Wire", "WireFrame", "schedule"]

Queue = Literal["priority", "fifo"]


@dataclass(frozen=True)
class BusTiming:
    """The modeled bus's rates.

    :param bitrate: nominal (arbitration) bit rate [bit/s]
    :param data_bitrate: CAN FD data-phase bit rate [bit/s] (frames with BRS); None: the
        nominal rate
    :param fd: the bus is CAN FD (frames may be FD frames)
    """

    bitrate: float = DEFAULT_BITRATE
    data_bitrate: float | None = None
    fd: bool = False

    def __post_init__(self) -> None:
        if not self.bitrate > 0:
            raise ValueError(f"Expected a bit rate > 0, but got {self.bitrate}")
        if self.data_bitrate is not None and not self.data_bitrate > 0:
            raise ValueError(f"Expected a data bit rate > 0, but got {self.data_bitrate}")

    def bits_of(self, msg: can.Message) -> FrameBits:
        """The bits of ``msg`` on this bus: on an FD bus a classic data frame goes as an FD
        frame with the same payload, with BRS when a data rate is set."""
        if self.fd and not msg.is_fd and not msg.is_remote_frame:
            return frame_bits(msg.arbitration_id, bytes(msg.data), extended=msg.is_extended_id,
                              fd=True, brs=self.data_bitrate is not None)
        return frame_bits_of(msg)

    def times(self, bits: FrameBits) -> tuple[float, float]:
        """(SOF to delivery, SOF to the end of the intermission) [s] of a frame's bits."""
        busy = bits.duration_s(self.bitrate, self.data_bitrate)
        return busy - 3 / self.bitrate, busy

    def describe(self) -> str:
        """E.g. ``1000 kbit/s classic`` or ``1000/5000 kbit/s FD``."""
        if not self.fd:
            return f"{self.bitrate / 1e3:g} kbit/s classic"
        return f"{self.bitrate / 1e3:g}/{(self.data_bitrate or self.bitrate) / 1e3:g} kbit/s FD"


@dataclass(frozen=True, slots=True)
class Queued:
    """A frame handed to a node's CAN controller at ``enqueued_s`` (model time [s])."""

    node: str
    enqueued_s: float
    msg: can.Message
    #: the node's own order of hand-over (FIFO order, and the tie-break)
    order: int = 0


@dataclass(frozen=True, slots=True)
class WireFrame:
    """A frame as the wire carried it; all times [s] on the model's clock."""

    node: str
    msg: can.Message
    enqueued_s: float
    #: SOF
    start_s: float
    #: end of the last EOF bit: delivery to every node, and the sender's confirmation
    end_s: float
    #: end of the intermission after it: the wire is idle from here
    idle_s: float
    bits: FrameBits
    order: int

    @property
    def waited_s(self) -> float:
        """Time between hand-over and SOF [s]."""
        return self.start_s - self.enqueued_s


@dataclass
class Wire:
    """The wire's state: what is pending and when it is next idle.

    :param timing: the bus's rates
    :param queue: each node's transmit queue order (see the module docstring)
    """

    timing: BusTiming = field(default_factory=BusTiming)
    queue: Queue = "priority"
    #: the wire is idle from this time on [s]
    idle_s: float = -math.inf
    #: frames handed over and not yet on the wire
    pending: list[Queued] = field(default_factory=list)
    #: frames placed so far
    placed_count: int = 0
    #: bus-level faults (:mod:`drivers.wirefaults`), or None: a wire without errors
    faults: WireFaultModel | None = None
    #: each node's frames handed over so far (the next one's order)
    _orders: dict[str, int] = field(default_factory=dict)

    def enqueue(self, node: str, enqueued_s: float, msgs: Iterable[can.Message]) -> None:
        """Hand ``msgs`` to ``node``'s controller at ``enqueued_s`` [s], in this order."""
        order = self._orders.get(node, 0)
        for msg in msgs:
            self.pending.append(Queued(node, enqueued_s, msg, order))
            order += 1
        self._orders[node] = order

    def _offers(self, at: float) -> list[Queued]:
        ready: dict[str, Queued] = {}
        for q in self.pending:
            if q.enqueued_s > at:
                continue
            best = ready.get(q.node)
            key = ((q.msg.arbitration_id, q.order) if self.queue == "priority"
                   else (q.order,))
            if best is None or key < ((best.msg.arbitration_id, best.order)
                                      if self.queue == "priority" else (best.order,)):
                ready[q.node] = q
        return list(ready.values())

    def next_arbitration_s(self) -> float:
        """When the next frame starts, given what is pending now (inf: nothing pending).

        With faults: a node may start only when its confinement lets it (suspend
        transmission, bus-off recovery on an idle wire), and the rogue's next frame counts.
        """
        faults = self.faults
        if faults is None:
            if not self.pending:
                return math.inf
            return max(self.idle_s, min(q.enqueued_s for q in self.pending))
        bit_s = 1.0 / self.timing.bitrate
        earliest = {n: faults.earliest_s(n, bit_s) for n in {q.node for q in self.pending}}
        at = min((max(q.enqueued_s, earliest[q.node]) for q in self.pending),
                 default=math.inf)
        return max(self.idle_s, min(at, faults.rogue_next_s))

    def place_one(self) -> WireFrame | None:
        """Arbitrate once at :meth:`next_arbitration_s` and put the winner on the wire;
        return it, or None if nothing was delivered (nothing pending; with faults: the
        attempt was destroyed, or what was pending is lost).

        The caller asserts that every frame handed over by then has been enqueued.
        """
        at = self.next_arbitration_s()
        if at == math.inf:
            return None
        faults = self.faults
        bit_s = 1.0 / self.timing.bitrate
        if faults is None:
            offers = self._offers(at)
        else:
            faults.before_arbitration(self, at)
            offers = [q for q in self._offers(at) if faults.may_offer(q.node, at, bit_s)]
            if not offers:
                self.idle_s = max(self.idle_s, at)
                return None
        winner = min(offers, key=lambda q: (q.msg.arbitration_id, q.node, q.order))
        bits = self.timing.bits_of(winner.msg)
        to_end, to_idle = self.timing.times(bits)
        if faults is not None:
            last_eof_bit = bits.bits - 4  # SOF is bit 0; the intermission's 3 follow EOF
            bit = faults.error_bit(winner.node, winner.msg, at, last_eof_bit)
            if bit is not None:
                # the tail is at the nominal rate: time the error from the delivery back
                # (a bit number inside an FD data phase is refused before the run)
                error_s = at + to_end - (last_eof_bit + 1 - bit) * bit_s
                self.idle_s = faults.destroyed(winner, at, error_s, bit, bit_s)
                return None
        self.pending.remove(winner)
        placed = WireFrame(winner.node, winner.msg, winner.enqueued_s, at, at + to_end,
                           at + to_idle, bits, winner.order)
        self.idle_s = placed.idle_s
        self.placed_count += 1
        if faults is not None:
            faults.delivered(winner.node, at, placed.end_s, placed.idle_s, bit_s)
        return placed

    def settle(self, known_until_s: float) -> list[WireFrame]:
        """Place every frame whose arbitration falls at or before ``known_until_s`` [s].

        The caller asserts that every frame handed over at or before that time has been
        enqueued: arbitration then cannot change. Returns the frames placed, in order.
        """
        placed = []
        while (at := self.next_arbitration_s()) <= known_until_s and at < math.inf:
            frame = self.place_one()
            if frame is not None:
                placed.append(frame)
        return placed


def schedule(frames: Iterable[Queued], *, timing: BusTiming | None = None,
             queue: Queue = "priority", faults: WireFaultModel | None = None
             ) -> list[WireFrame]:
    """Place a complete set of frames on an idle wire; return them in wire order (with a
    rogue without end, only the rig's frames: the wire stops when they are placed)."""
    wire = Wire(timing or BusTiming(), queue, faults=faults)
    wire.pending = list(frames)
    placed = []
    while any(q.node != "rogue" for q in wire.pending):
        frame = wire.place_one()
        if frame is not None:
            placed.append(frame)
    return placed
