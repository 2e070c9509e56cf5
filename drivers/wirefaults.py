"""Bus-level faults on the modeled wire: error frames, fault confinement, a rogue node.

:class:`WireFaultModel` is the state :class:`drivers.wire.Wire` consults when it has faults
(``--faults`` wire keys with ``--bus-timing``). Pure and deterministic: its random draws
come from one seeded stream, taken in wire order, so two models fed the same frames agree
to the bit. The rules (ISO 11898-1:2015, clauses 10.4 and 12; simplified where said):

* **An error frame.** A destroyed attempt keeps the wire for its first N bits (the error
  flag starts at bit N, SOF being bit 0), then the error flag (6 dominant bits, plus up to
  6 more where the other nodes' flags superpose: :data:`SUPERPOSITION_BITS`, the worst case,
  always), the error delimiter (8 recessive) and the intermission (3). Then the frame
  re-arbitrates with everything pending. N is ``error_bit``: ``crc`` (a CRC error: right
  after the ACK delimiter), ``end`` (the last EOF bit, the worst case), ``random`` (seeded,
  uniform over bits 1 .. the last EOF bit) or a number (clamped to the last EOF bit).
* **Counters.** The transmitter's TEC +8 per error, −1 per success; every other node that is
  not bus-off: REC +1 per error, −1 per frame received (above 127: back to 127).
  Error-passive from TEC or REC ≥ 128, error-active again when both are ≤ 127.
  An error-passive node that has transmitted may not start again before 8 bits after the
  intermission (suspend transmission); its passive error flag is as long, on the wire, as
  the active flags the others superpose on it.
* **Bus-off** when TEC > 255, from the end of its error flag. Its controller is off: the
  frames it held and those handed over until it is back are lost. It counts occurrences of
  11 consecutive recessive bits on the wire (a frame's tail: ACK delimiter, EOF and
  intermission, and the idle after it; an error frame's delimiter and intermission and the
  idle after; each run counts ⌊bits / 11⌋), from its error delimiter on; after 128 it is
  error-active with TEC = REC = 0. An idle bus recovers it 128 × 11 bits after its flag; a
  busy one counts one per frame.
* **A transmit buffer per identifier** (CANopenNode's ``CO_CANsend`` overwrites a pending
  buffer): a frame handed over while an older one with the same identifier of the same node
  is still pending replaces it; the older is lost. Without wire faults the wire has no such
  rule (a set of frames that fits never needs it).
* **A rogue node** (not of the rig) sends 8 bytes of 0x55 with its identifier every period,
  or back to back (its next handed over when one is delivered), in its window. Its frames
  never suffer errors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import can
import numpy as np

from drivers.faults import WireFaults

if TYPE_CHECKING:
    from drivers.wire import Queued, Wire

__all__ = [
    "BUS_OFF_RUNS",
    "ERROR_DELIMITER_BITS",
    "ERROR_FLAG_BITS",
    "RECESSIVE_RUN_BITS",
    "ROGUE",
    "SUPERPOSITION_BITS",
    "SUSPEND_BITS",
    "NodeCounters",
    "WireEvent",
    "WireFaultModel",
    "error_frame_bits",
]

#: the node name of the rogue on the wire
ROGUE = "rogue"
#: an error flag's bits (active: dominant; passive: recessive)
ERROR_FLAG_BITS = 6
#: the other nodes' flags superposed on the first one: the worst case, always
SUPERPOSITION_BITS = 6
ERROR_DELIMITER_BITS = 8
#: an error-passive transmitter's suspend transmission after the intermission
SUSPEND_BITS = 8
#: a bus-off node's recovery: this many occurrences of RECESSIVE_RUN_BITS recessive bits
BUS_OFF_RUNS = 128
RECESSIVE_RUN_BITS = 11
#: bits from a successful frame's ACK delimiter to the end of its EOF
_TAIL_TO_END_BITS = 1 + 7
_EOF_BITS = 7
_INTERMISSION_BITS = 3
#: rounding of times to bits [bits]
_EPS = 1e-6


def error_frame_bits() -> int:
    """Bits from the error flag's first bit to the end of the intermission after it."""
    return ERROR_FLAG_BITS + SUPERPOSITION_BITS + ERROR_DELIMITER_BITS + _INTERMISSION_BITS


@dataclass
class NodeCounters:
    """One node's fault confinement (ISO 11898-1 clause 12)."""

    tec: int = 0
    rec: int = 0
    #: "active", "passive" or "off"
    state: str = "active"
    #: may not start a frame before this [s] (suspend transmission)
    earliest_s: float = -math.inf
    #: bus-off: start of the current recessive run [s] and occurrences counted so far
    run_start_s: float = math.inf
    runs: int = 0
    #: bus-off episodes
    episodes: int = 0
    #: bus-off intervals [from, until) [s] (until inf while off)
    off: list[list[float]] = field(default_factory=list)

    def lost_at(self, enqueued_s: float, at: float) -> float | None:
        """When a frame handed over at ``enqueued_s`` and pending at ``at`` [s] was lost to
        a bus-off (held when it began, or handed over during it), else None."""
        for f, u in self.off:
            if f <= at and enqueued_s < u:
                return max(f, enqueued_s)
        return None

    def confine(self) -> str:
        """The state the counters give (a bus-off node stays off until it recovers)."""
        if self.state == "off":
            return "off"
        if self.tec > 255:
            return "off"
        return "passive" if self.tec >= 128 or self.rec >= 128 else "active"


@dataclass(frozen=True, slots=True)
class WireEvent:
    """Something the faults did on the wire, at ``t_s`` (model time [s]).

    ``kind``: ``error`` (a destroyed attempt: ``start_s`` SOF, ``error_s`` the error flag's
    first bit, ``end_s`` the end of the error delimiter, ``idle_s`` the end of the
    intermission, ``error_bit``), ``lost`` (a frame its node will never send: ``reason``
    ``bus_off`` or ``overwritten``), ``state`` (a node's TEC/REC state change), ``rogue`` (a
    rogue frame delivered).
    """

    kind: str
    t_s: float
    node: str
    msg: can.Message | None = None
    enqueued_s: float = math.nan
    start_s: float = math.nan
    error_s: float = math.nan
    end_s: float = math.nan
    idle_s: float = math.nan
    error_bit: int = -1
    reason: str = ""
    tec: int = 0
    rec: int = 0
    state: str = ""


@dataclass
class WireFaultModel:
    """The wire faults' state: counters per node, the rogue, the seeded draws.

    :param faults: the configured wire faults
    :param seed: the run's seed (both nodes use the same: their draws agree)
    :param nodes: the rig's nodes on the wire
    """

    faults: WireFaults
    seed: int = 0
    nodes: tuple[str, ...] = ("controller", "plant")
    counters: dict[str, NodeCounters] = field(default_factory=dict)
    #: what happened, in wire order, until the owner takes it (:meth:`take_events`)
    events: list[WireEvent] = field(default_factory=list)
    #: totals for run.json
    totals: dict[str, int] = field(default_factory=dict)
    #: the rogue's next hand-over [s] (inf: none due)
    rogue_next_s: float = math.inf
    _rng: np.random.Generator = field(init=False)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0x0B05]))
        names = (*self.nodes, ROGUE) if self.faults.rogue is not None else self.nodes
        self.counters = {n: NodeCounters() for n in names}
        for key in ("error_frames", "bus_off_episodes", "rogue_frames", "lost_bus_off",
                    "lost_overwritten"):
            self.totals[key] = 0
        rogue = self.faults.rogue
        if rogue is not None:
            self.rogue_next_s = rogue.start_s

    def take_events(self) -> list[WireEvent]:
        """The events since the last call, in wire order."""
        out, self.events = self.events, []
        return out

    # -- what the wire asks before an arbitration --------------------------------------------

    def earliest_s(self, node: str, bit_s: float) -> float:
        """When ``node`` may start a frame next [s] (bus-off: its recovery on an idle bus)."""
        c = self.counters.get(node)
        if c is None:
            return -math.inf
        if c.state == "off":
            return c.run_start_s + (BUS_OFF_RUNS - c.runs) * RECESSIVE_RUN_BITS * bit_s
        return c.earliest_s

    def before_arbitration(self, wire: Wire, at: float) -> None:
        """Bring the state to the arbitration at ``at`` [s]: recoveries, the rogue's frames
        due, frames lost (handed over while bus-off, overwritten)."""
        bit_s = 1.0 / wire.timing.bitrate
        for node, c in self.counters.items():
            if c.state == "off":
                recovered = self.earliest_s(node, bit_s)
                if recovered <= at + _EPS * bit_s:
                    self._recover(node, c, recovered)
        rogue = self.faults.rogue
        while rogue is not None and self.rogue_next_s <= at:
            t = self.rogue_next_s
            if t >= rogue.start_s + rogue.duration_s:
                self.rogue_next_s = math.inf
                break
            wire.enqueue(ROGUE, t, [can.Message(arbitration_id=rogue.frame_id,
                                                data=b"\x55" * 8, is_extended_id=False)])
            self.rogue_next_s = t + rogue.period_s if rogue.period_s else math.inf
        newest: dict[tuple[str, int], Queued] = {}
        for q in wire.pending:
            if q.enqueued_s <= at:
                key = (q.node, q.msg.arbitration_id)
                best = newest.get(key)
                if best is None or (q.enqueued_s, q.order) > (best.enqueued_s, best.order):
                    newest[key] = q
        keep = []
        for q in wire.pending:
            if q.enqueued_s > at:
                keep.append(q)
                continue
            counters = self.counters.get(q.node)
            off_s = None if counters is None else counters.lost_at(q.enqueued_s, at)
            latest = newest[(q.node, q.msg.arbitration_id)]
            if off_s is not None:
                self._lost(q, off_s, "bus_off")
            elif latest.enqueued_s > q.enqueued_s:
                self._lost(q, latest.enqueued_s, "overwritten")
            else:
                keep.append(q)
        wire.pending[:] = keep

    def may_offer(self, node: str, at: float, bit_s: float) -> bool:
        """Whether ``node`` may take part in the arbitration at ``at`` [s]."""
        c = self.counters.get(node)
        return c is None or (c.state != "off" and c.earliest_s <= at + _EPS * bit_s)

    # -- an attempt ------------------------------------------------------------------------

    def error_bit(self, node: str, msg: can.Message, at: float, last_eof_bit: int) -> int | None:
        """Whether the attempt of ``msg`` by ``node`` at ``at`` [s] is destroyed: the bit its
        error flag starts at, or None (it succeeds). ``last_eof_bit``: the frame's last EOF
        bit's number."""
        if node == ROGUE:
            return None
        f = self.faults
        forced = any(s <= at < s + d for s, d in f.bus_off.get(node, ()))
        p = f.error_frames.get(node, 0.0)
        if not forced:
            if not (p and f.selects(node, msg.arbitration_id)):
                return None
            if not self._rng.random() < p:
                return None
        where = f.error_bit.get(node, "crc")
        if where == "crc":
            return last_eof_bit - _EOF_BITS + 1
        if where == "end":
            return last_eof_bit
        if where == "random":
            return int(self._rng.integers(1, last_eof_bit + 1))
        return min(int(where), last_eof_bit)

    def destroyed(self, q: Queued, at: float, error_s: float, bit: int, bit_s: float
                  ) -> float:
        """Account an attempt (SOF at ``at``) destroyed at bit ``bit``, whose error flag
        starts at ``error_s`` [s]; return when the wire is idle again [s]."""
        flag_end = error_s + (ERROR_FLAG_BITS + SUPERPOSITION_BITS) * bit_s
        end_s = flag_end + ERROR_DELIMITER_BITS * bit_s
        idle_s = end_s + _INTERMISSION_BITS * bit_s
        self._sof(at, bit_s)
        self.totals["error_frames"] += 1
        self.events.append(WireEvent("error", error_s, q.node, q.msg, q.enqueued_s, at,
                                     error_s, end_s, idle_s, bit))
        for node, c in self.counters.items():
            if node == q.node:
                c.tec += 8
            elif c.state != "off":
                c.rec += 1
            self._restate(node, c, flag_end)
            if c.state == "off" and node != q.node:
                c.run_start_s = flag_end  # its run restarts at the delimiter
        mine = self.counters.get(q.node)
        if mine is not None and mine.state == "passive":
            mine.earliest_s = idle_s + SUSPEND_BITS * bit_s
        return idle_s

    def delivered(self, node: str, at: float, end_s: float, idle_s: float,
                  bit_s: float) -> None:
        """Account a frame of ``node`` delivered (SOF at ``at``, EOF ends at ``end_s``)."""
        self._sof(at, bit_s)
        for name, c in self.counters.items():
            if name == node:
                c.tec = max(0, c.tec - 1)
            elif c.state == "off":
                c.run_start_s = end_s - _TAIL_TO_END_BITS * bit_s
                continue
            else:
                c.rec = 127 if c.rec > 127 else max(0, c.rec - 1)
            self._restate(name, c, end_s)
        mine = self.counters.get(node)
        if mine is not None and mine.state == "passive":
            mine.earliest_s = idle_s + SUSPEND_BITS * bit_s
        if node == ROGUE:
            self.totals["rogue_frames"] += 1
            rogue = self.faults.rogue
            if rogue is not None and rogue.period_s is None:
                self.rogue_next_s = (end_s if end_s < rogue.start_s + rogue.duration_s
                                     else math.inf)

    def stats(self) -> dict[str, Any]:
        """For run.json: the totals and each node's final counters."""
        return {**self.totals,
                "nodes": {n: {"tec": c.tec, "rec": c.rec, "state": c.state,
                              "bus_off_episodes": c.episodes}
                          for n, c in self.counters.items()}}

    # -- the counters ----------------------------------------------------------------------

    def _sof(self, at: float, bit_s: float) -> None:
        """A frame starts at ``at``: it ends every bus-off node's recessive run."""
        for c in self.counters.values():
            if c.state == "off":
                bits = (at - c.run_start_s) / bit_s
                c.runs += math.floor(bits / RECESSIVE_RUN_BITS + _EPS)
                c.run_start_s = math.inf

    def _restate(self, node: str, c: NodeCounters, t_s: float) -> None:
        new = c.confine()
        if new == c.state:
            return
        c.state = new
        if new == "off":
            c.episodes += 1
            self.totals["bus_off_episodes"] += 1
            c.run_start_s, c.runs = t_s, 0
            c.off.append([t_s, math.inf])
        self.events.append(WireEvent("state", t_s, node, tec=c.tec, rec=c.rec, state=new))

    def _recover(self, node: str, c: NodeCounters, t_s: float) -> None:
        c.tec = c.rec = c.runs = 0
        c.state = "active"
        c.off[-1][1] = t_s
        c.run_start_s = math.inf
        c.earliest_s = t_s
        self.events.append(WireEvent("state", t_s, node, tec=0, rec=0, state="active"))

    def _lost(self, q: Queued, t_s: float, reason: str) -> None:
        self.totals[f"lost_{reason}"] += 1
        self.events.append(WireEvent("lost", t_s, q.node, q.msg, q.enqueued_s, reason=reason))
