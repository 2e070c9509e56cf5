"""The modeled wire of a real-time bus, shared by the nodes of one host (``--bus-timing``).

In real time no node knows when the others will hand frames over, so the arbitration is kept
in one place every node on the host can reach: a small file in ``/dev/shm`` per bus, mapped
into each process. No extra process: the wire is advanced by whoever looks
(:meth:`SharedWire.look`): a node that holds a received frame not yet delivered places every
pending frame whose arbitration instant has passed. That placement is final, since every
frame handed over by then is in the file (a sender records its frame, with the time read
under the lock, before it sends the datagram). A receiver holds each datagram until the file
says its frame is placed and its modeled end has passed (:class:`RealTimeTimedBus`), so a
node never sees a frame before its modeled end of transmission. Times are
``time.perf_counter()`` seconds (CLOCK_MONOTONIC on Linux: one clock for every process on
the host).

The rules are those of :mod:`drivers.wire` (lowest id among the frames pending when the wire
goes idle; per-node priority order); the state is a fixed layout of :mod:`struct` records:
a write sequence, a header, the pending frames, and a ring of the frames placed. Writers (a
hand-over, a placement) hold ``flock``; readers take no lock (a seqlock on the header, a
cursor into the ring), so a look at a wire where nothing changed costs one read of the write
sequence.
"""

from __future__ import annotations

import ctypes
import fcntl
import math
import mmap
import operator
import os
import struct
import sys
import time
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import can

from drivers.bus import CountingBusWrapper, FrameBus, FrameHook
from drivers.bustime import classic_bit_count
from drivers.wire import BusTiming

__all__ = ["Placed", "RealTimeTimedBus", "Record", "SharedWire", "placed_of", "tag_code"]

#: records of frames this node did not receive are forgotten after this long [s]
FORGET_S = 1.0
#: the last stretch before a modeled end is polled, not slept [s] (0: slept to the end; the
#: waiting thread's timer slack is 1 us, :func:`tight_timer_slack`)
SPIN_S = 0.0
#: a received frame no node recorded on the wire (a sender off the model, e.g. a python-can
#: tool) is handed over this long after it came, counted in ``unmodeled`` [s]
UNMODELED_S = 5e-3

# The file: a word naming this layout, the write sequence (a seqlock: odd while a writer is
# at work), the header, the pending frames, and the ring of placed frames.
_MAGIC = 0x3252_4957  # "WIR2"
_TOP = struct.Struct("<I4xQ")
_SEQ = struct.Struct("<Q")
_SEQ_AT = 8
# header: idle time [s], hand-overs so far, frames placed so far, earliest hand-over among
# the pending [s] (meaningless without any), pending count
_HEADER = struct.Struct("<dQQdI4x")
_HEADER_AT = _TOP.size
_SEQ_HEADER = struct.Struct("<QdQQdI4x")
# pending: order, sender tag code, id, handed over [s], SOF to delivery [s], SOF to idle [s],
# dlc, data (the first 8 bytes: enough to tell a node's frames apart)
_PENDING = struct.Struct("<QIIdddB8s")
# placed: order, sender tag code, id, handed over, SOF, delivery, idle [s], dlc, data
_PLACED = struct.Struct("<QIIddddB8s")
MAX_PENDING = 256
RING = 4096
_PENDING_AT = _HEADER_AT + _HEADER.size
_RING_AT = _PENDING_AT + MAX_PENDING * _PENDING.size
_SIZE = _RING_AT + RING * _PLACED.size
#: lock-free header reads that meet a writer at work before the reader waits on the lock
_TRIES = 4
_INF = math.inf
_BY_HAND_OVER = operator.itemgetter(3, 0)
_BY_PRIORITY = operator.itemgetter(2, 1, 0)


def tag_code(tag: str) -> int:
    """A node's channel tag as the 32-bit code the file stores."""
    return zlib.crc32(tag.encode())


def tight_timer_slack() -> bool:
    """Set the calling thread's timer slack to 1 us (Linux; the default is 50 us, which a
    sleep until a modeled end would overrun by). True if it was set."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return int(libc.prctl(29, 1000, 0, 0, 0)) == 0  # PR_SET_TIMERSLACK, in ns
    except (OSError, AttributeError):
        return False


class Placed(NamedTuple):
    """A frame as the shared wire carried it (times: perf_counter seconds)."""

    order: int
    tag: int
    arbitration_id: int
    enqueued_s: float
    start_s: float
    end_s: float
    idle_s: float
    data: bytes

    @property
    def waited_s(self) -> float:
        """Hand-over to SOF [s]."""
        return self.start_s - self.enqueued_s


#: a ring record as read: order, sender tag code, id, handed over, SOF, delivery, idle [s],
#: dlc, the first 8 data bytes (zero-padded)
Record = tuple[int, int, int, float, float, float, float, int, bytes]


def placed_of(record: Record) -> Placed:
    """A ring record as a :class:`Placed`."""
    return Placed(*record[:7], record[8][:record[7]])


class SharedWire:
    """One bus's wire in ``/dev/shm/wmr-wire-<name>``, opened by every node on it.

    Writers (a hand-over; a placement) hold ``flock`` and bump the write sequence to odd
    before and to even after their writes. Readers take no lock: a header read is kept when
    the sequence was even and the same before and after it (else tried again, then read
    under the shared lock), and the ring's records, written before the header that counts
    them, are kept unless a writer lapped the ring meanwhile. This relies on the host's
    stores and loads not being reordered (x86-64's total store order; CPython's calls put
    the reads in program order).

    :param name: the bus's name (e.g. its multicast group and port)
    :param timing: the bus's rates
    :raises OSError: when the file cannot be made or mapped
    """

    def __init__(self, name: str, timing: BusTiming, directory: str = "/dev/shm") -> None:
        self.timing = timing
        self.path = Path(directory) / f"wmr-wire-{name}"
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX)
            try:
                if os.fstat(self._fd).st_size < _SIZE:
                    os.ftruncate(self._fd, _SIZE)  # zeros: an idle wire, nothing pending
                self._map = mmap.mmap(self._fd, _SIZE)
                if _TOP.unpack_from(self._map, 0)[0] != _MAGIC:  # another build's layout
                    self._map[:] = bytes(_SIZE)
                    _TOP.pack_into(self._map, 0, _MAGIC, 0)
            finally:
                fcntl.flock(self._fd, fcntl.LOCK_UN)
        except OSError:
            os.close(self._fd)
            raise
        self._classic = not timing.fd
        self._bitrate = timing.bitrate
        self._intermission_s = 3 / timing.bitrate  # as BusTiming.times has it
        classic_bit_count(0)  # its tables, before the first frame
        #: the write sequence and next placement instant of the last look (:meth:`look`)
        self._seen_seq = -1
        self._next_at = _INF
        #: placed frames read so far; the ring's history is read too, for frames already
        #: placed whose datagrams are still to come
        self.cursor = max(0, self._header()[3] - RING)

    def _header(self) -> tuple[int, float, int, int, float, int]:
        """(write sequence, idle, hand-overs, placed, earliest pending hand-over, pending)
        as one writer left them: without the lock if it can."""
        m = self._map
        for _ in range(_TRIES):
            state = _SEQ_HEADER.unpack_from(m, _SEQ_AT)
            if not state[0] & 1 and _SEQ.unpack_from(m, _SEQ_AT)[0] == state[0]:
                return state
        fcntl.flock(self._fd, fcntl.LOCK_SH)  # a writer at work, or one that died at it
        try:
            return _SEQ_HEADER.unpack_from(m, _SEQ_AT)
        finally:
            fcntl.flock(self._fd, fcntl.LOCK_UN)

    def durations(self, msg: can.Message) -> tuple[float, float]:
        """(SOF to delivery, SOF to the end of the intermission) [s] of ``msg`` on this
        bus: :meth:`BusTiming.times` of its bits, counted without building them on a
        classic bus."""
        if self._classic and not msg.is_fd:
            busy = classic_bit_count(msg.arbitration_id, msg.data, extended=msg.is_extended_id,
                                     remote=msg.is_remote_frame, dlc=msg.dlc) / self._bitrate
            return busy - self._intermission_s, busy
        return self.timing.times(self.timing.bits_of(msg))

    def hand_over(self, tag: int, msg: can.Message, now: float | None = None) -> None:
        """Record ``msg`` as handed over by node ``tag`` at ``now`` [s] (None: the clock,
        read under the lock, so that no placement made before it could have missed it);
        before it is sent. Nothing is placed here (a placement depends only on the frames
        pending, so the node that looks next places as this one would have), unless
        :data:`MAX_PENDING` frames are pending."""
        data: bytes | bytearray = msg.data
        if self._classic and not msg.is_fd:  # :meth:`durations`, one call less
            to_idle = classic_bit_count(msg.arbitration_id, data, extended=msg.is_extended_id,
                                        remote=msg.is_remote_frame, dlc=msg.dlc) / self._bitrate
            to_end = to_idle - self._intermission_s
        else:
            to_end, to_idle = self.durations(msg)
            data = bytes(data[:8])
        m = self._map
        fcntl.flock(self._fd, fcntl.LOCK_EX)
        try:
            if now is None:
                now = time.perf_counter()
            seq, idle, orders, placed, first, pending = _SEQ_HEADER.unpack_from(m, _SEQ_AT)
            seq += 2 if seq & 1 else 1  # odd: at work (odd already: a writer died at it)
            _SEQ.pack_into(m, _SEQ_AT, seq)
            if pending >= MAX_PENDING:
                if max(idle, first) <= now:
                    idle, placed, first, pending = self._place(now, idle, placed, pending)
                if pending >= MAX_PENDING:  # a bus that far behind is no bus: drop the oldest
                    pending -= 1
                    m.move(_PENDING_AT, _PENDING_AT + _PENDING.size, pending * _PENDING.size)
                    first = min(_PENDING.unpack_from(m, _PENDING_AT + i * _PENDING.size)[3]
                                for i in range(pending))
            _PENDING.pack_into(m, _PENDING_AT + pending * _PENDING.size, orders, tag,
                               msg.arbitration_id, now, to_end, to_idle, len(data), data)
            _HEADER.pack_into(m, _HEADER_AT, idle, orders + 1, placed,
                              min(first, now) if pending else now, pending + 1)
            _SEQ.pack_into(m, _SEQ_AT, seq + 1)
        finally:
            fcntl.flock(self._fd, fcntl.LOCK_UN)

    def settle(self, now: float) -> None:
        """Place every pending frame whose arbitration instant is at or before ``now``
        (the lock is taken only if there is one)."""
        _, idle, _, _, first, pending = self._header()
        if pending and max(idle, first) <= now:
            self._settle_locked(now)

    def _settle_locked(self, now: float) -> tuple[int, float, int, int, float, int]:
        """:meth:`settle` under ``LOCK_EX``; the header as this left it."""
        m = self._map
        fcntl.flock(self._fd, fcntl.LOCK_EX)
        try:
            state = seq, idle, orders, placed, first, pending = _SEQ_HEADER.unpack_from(
                m, _SEQ_AT)
            if not pending or max(idle, first) > now:
                return state
            seq += 2 if seq & 1 else 1
            _SEQ.pack_into(m, _SEQ_AT, seq)
            idle, placed, first, pending = self._place(now, idle, placed, pending)
            _HEADER.pack_into(m, _HEADER_AT, idle, orders, placed, first, pending)
            _SEQ.pack_into(m, _SEQ_AT, seq + 1)
            return seq + 1, idle, orders, placed, first, pending
        finally:
            fcntl.flock(self._fd, fcntl.LOCK_UN)

    def _place(self, now: float, idle: float, placed: int, pending: int
               ) -> tuple[float, int, float, int]:
        """Place the pending frames due by ``now`` (under ``LOCK_EX``, a write under way);
        the header's new (idle, placed, earliest pending hand-over, pending).

        When the wire goes idle each node offers its lowest id (then its oldest) and the
        lowest id wins (then the lowest tag code): that winner is the least of all frames
        handed over by then, by (id, tag code, order), since it is its own node's offer."""
        m = self._map
        frames = sorted(_PENDING.iter_unpack(m[_PENDING_AT:_PENDING_AT + pending * _PENDING.size]),
                        key=_BY_HAND_OVER)
        while frames:
            at = max(idle, frames[0][3])
            if at > now:
                break
            offered = 1
            while offered < len(frames) and frames[offered][3] <= at:
                offered += 1
            win = frames[0] if offered == 1 else min(frames[:offered], key=_BY_PRIORITY)
            frames.remove(win)
            order, tag, can_id, enq, to_end, to_idle, dlc, data = win
            _PLACED.pack_into(m, _RING_AT + (placed % RING) * _PLACED.size, order, tag,
                              can_id, enq, at, at + to_end, at + to_idle, dlc, data)
            placed += 1
            idle = at + to_idle
        for i, f in enumerate(frames):
            _PENDING.pack_into(m, _PENDING_AT + i * _PENDING.size, *f)
        return idle, placed, frames[0][3] if frames else 0.0, len(frames)

    def look(self, now: float, skip: int | None = None) -> tuple[list[Record], float]:
        """Settle the wire at ``now`` and read it: the records placed since the last read
        (at most the ring's worth) but those of sender ``skip``, in wire order, and the
        next instant a pending frame can be placed [s] (inf: none pending). Without a lock
        unless a frame is due to be placed; one read of the write sequence when no writer
        wrote since the last look."""
        if _SEQ.unpack_from(self._map, _SEQ_AT)[0] == self._seen_seq and now < self._next_at:
            return [], self._next_at
        seq, idle, _, placed, first, pending = self._header()
        if pending and max(idle, first) <= now:
            seq, idle, _, placed, first, pending = self._settle_locked(now)
        self._seen_seq = seq
        self._next_at = max(idle, first) if pending else _INF
        return (self._read(seq, placed, skip) if placed != self.cursor else []), self._next_at

    def _read(self, seq: int, placed: int, skip: int | None = None) -> list[Record]:
        """The records from the cursor to ``placed`` but those of sender ``skip``, counted
        by the header of write sequence ``seq``."""
        m = self._map
        start = max(self.cursor, placed - RING)
        first, last = start % RING, (placed - 1) % RING + 1
        if first < last:  # one stretch of the ring, copied at once
            raw = list(_PLACED.iter_unpack(m[_RING_AT + first * _PLACED.size:
                                             _RING_AT + last * _PLACED.size]))
        else:
            raw = [_PLACED.unpack_from(m, _RING_AT + (n % RING) * _PLACED.size)
                   for n in range(start, placed)]
        if _SEQ.unpack_from(m, _SEQ_AT)[0] != seq:  # a writer since: did it lap the ring?
            lapped = self._header()[3] - RING - start
            if lapped > 0:
                raw = raw[lapped:]
        self.cursor = placed
        return raw if skip is None else [r for r in raw if r[1] != skip]

    def read_placed(self) -> list[Placed]:
        """The frames placed since the last read (at most the ring's worth), in wire order."""
        seq, _, _, placed, _, _ = self._header()
        return [placed_of(r) for r in self._read(seq, placed)] if placed != self.cursor else []

    def close(self) -> None:
        """Unmap and close, and remove the file (the nodes that have it mapped keep it);
        safe to call twice."""
        if self._fd >= 0:
            self._map.close()
            os.close(self._fd)
            self._fd = -1
            try:
                self.path.unlink()
            except FileNotFoundError:
                pass


class RealTimeTimedBus(CountingBusWrapper):
    """A node's bus on the shared modeled wire, in real time (a :class:`~drivers.bus.FrameBus`).

    :meth:`send` records the frame on the wire, then sends it; :meth:`recv_all` holds every
    received frame until the wire has placed it and its modeled end has passed, then hands
    it over in wire order with that end as its timestamp. ``hook`` sees received frames when
    they are handed over (``record_timed`` with the wire's record, on the wall clock) and
    sent ones when sent. The wait for a modeled end is slept (the thread's timer slack made
    1 us at the first wait), or polled in its last :data:`SPIN_S`.

    :param inner: the node's bus (host-local udp_multicast: frames carry their sender's tag)
    :param wire: the bus's shared wire
    :param on_record: called with every record read from the wire, as read (the node's
        figures; :func:`placed_of` makes it a :class:`Placed`)
    """

    def __init__(self, inner: FrameBus, wire: SharedWire,
                 on_record: Callable[[Record], None] | None = None) -> None:
        super().__init__(inner)
        self.wire = wire
        self.on_record = on_record
        self.hook: FrameHook | None = inner.hook
        inner.hook = None
        self._code = tag_code(inner.tag)
        self._codes: dict[Any, int] = {}
        #: received frames not handed over yet: [frame, (tag code, id, data), when it came
        #: (perf_counter [s]), its record once found]
        self._held: list[list[Any]] = []
        #: other nodes' records not matched to a received frame yet, by (tag code, id, data)
        self._records: dict[tuple[int, int, bytes], list[Record]] = {}
        self._stored = 0
        #: the earliest instant a held frame can be handed over, from the last look [s]
        self._due = _INF
        self._slack_set = False
        #: frames handed over without a record on the wire (their senders are off the model)
        self.unmodeled = 0
        #: the wire's figures, kept by the node that reports them (the controller)
        self.figures: Any = None

    def send(self, msg: can.Message) -> None:
        """Record ``msg`` on the shared wire as handed over now, then send it."""
        self.wire.hand_over(self._code, msg)
        self._inner.send(msg)
        if self.hook is not None:
            self.hook(msg, "tx")

    def recv_all(self, timeout: float | None) -> list[can.Message]:
        """Wait up to ``timeout`` seconds for frames whose modeled end has passed; return
        them (possibly none), in wire order."""
        if not self._slack_set:
            self._slack_set = True
            tight_timer_slack()
        inner = self._inner.recv_all
        now = time.perf_counter()
        deadline = _INF if timeout is None else now + timeout
        got = inner(0.0)
        while True:
            if got:
                self._hold(got, now)
            due = _INF
            if self._held:
                out = self._release(now)
                if out:
                    return out
                due = self._due
            limit = min(due, deadline)
            if limit <= now:
                return []
            wait = limit - now - (SPIN_S if due <= deadline else 0.0)
            got = inner(None if limit == _INF else max(wait, 0.0))
            now = time.perf_counter()

    def _hold(self, frames: list[can.Message], now: float) -> None:
        codes, held = self._codes, self._held
        for msg in frames:
            code = codes.get(msg.channel)
            if code is None:
                code = codes[msg.channel] = tag_code(str(msg.channel))
            held.append([msg, (code, msg.arbitration_id, bytes(msg.data[:8])), now, None])

    def _release(self, now: float) -> list[can.Message]:
        on_record, own = self.on_record, self._code
        # a node's own frames are of no use to it but for the figures
        records, next_at = self.wire.look(now, None if on_record else own)
        store = self._records
        for record in records:
            if on_record is not None:
                on_record(record)
                if record[1] == own:
                    continue
            key = (record[1], record[2], record[8][:record[7]])
            found = store.get(key)
            if found is None:
                store[key] = [record]
            else:
                found.append(record)
            self._stored += 1
        ready: list[list[Any]] = []
        unmodeled: list[can.Message] = []
        keep = []
        due = _INF
        for held in self._held:
            record = held[3]
            if record is None:
                found = store.get(held[1])
                if found:
                    record = held[3] = found.pop(0)
                    self._stored -= 1
                    if not found:
                        del store[held[1]]
            if record is not None:
                if record[5] <= now:
                    ready.append(held)
                    continue
                due = min(due, record[5])
            elif now - held[2] >= UNMODELED_S:
                unmodeled.append(held[0])
                continue
            else:  # its record is still pending: the next placement may be it
                due = min(due, next_at, held[2] + UNMODELED_S)
            keep.append(held)
        self._held = keep
        self._due = due
        if self._stored > 64:
            self._forget(now)
        if unmodeled:
            self.unmodeled += len(unmodeled)
            if self.hook is not None:
                for msg in unmodeled:
                    self.hook(msg, "rx")
        if not ready:
            return unmodeled
        if len(ready) > 1:
            ready.sort(key=lambda held: held[3][4])  # by SOF: wire order
        wall = time.time() - time.perf_counter()
        out = unmodeled
        hook = self.hook
        timed = None if hook is None else getattr(hook, "record_timed", None)
        for msg, _, _, record in ready:
            msg.timestamp = record[5] + wall
            out.append(msg)
            if timed is not None:
                timed(msg, "rx", _on_wall_clock(placed_of(record), wall),
                      log_ns=time.time_ns())
            elif hook is not None:
                hook(msg, "rx")
        return out

    def _forget(self, now: float) -> None:
        """Drop the records older than :data:`FORGET_S` (frames this node never got)."""
        old = now - FORGET_S
        for key in list(self._records):
            kept = [r for r in self._records[key] if r[5] > old]
            self._stored -= len(self._records[key]) - len(kept)
            if kept:
                self._records[key] = kept
            else:
                del self._records[key]

    def cycle_answered(self, seq: int) -> bool:
        """As the bus underneath."""
        return self._inner.cycle_answered(seq)

    @property
    def injected(self) -> Any:
        """The faults injected underneath, if any."""
        return getattr(self._inner, "injected", {})

    def shutdown(self) -> None:
        """Close the bus underneath and the shared wire; safe to call twice."""
        self._inner.shutdown()
        self.wire.close()


def _on_wall_clock(record: Placed, wall: float) -> Placed:
    """``record`` with its times on the wall clock (the log clock in real time)."""
    return record._replace(enqueued_s=record.enqueued_s + wall, start_s=record.start_s + wall,
                           end_s=record.end_s + wall, idle_s=record.idle_s + wall)
