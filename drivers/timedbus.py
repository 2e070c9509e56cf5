"""The bus-time model in a run: its flags, the checks before a run, and lock-step timing.

``--bus-timing`` turns it on for a virtual bus (host-local ``udp_multicast``, python-can's
``virtual``, SocketCAN ``vcan*``); a real interface has its own timing and is refused. The
rates are python-can's flags: ``-b/--bitrate`` (default 1 000 000), ``--fd --data-bitrate
N`` for CAN FD with bit-rate switching (the native frames then go as FD frames with BRS,
their payloads unchanged). ``--lockstep-compute-us`` is the controller's modeled compute
time in lock-step (default 0).

**Lock-step** (:class:`LockstepBusModel`): every frame of a cycle is known, and when each
was handed over follows from the cycle itself, so each node evaluates the same wire model
from the frames it sent and received: no extra process, no clock. Cycle k:

1. the controller hands SYNC k over at ``k · period``;
2. the plant hands its answer (encoders, IMU, and the pose fixes and heartbeats that go with
   it) over at SYNC k's modeled end, where it samples its sensors;
3. the controller hands its frames (torques, its heartbeat, …) over at the modeled end of
   the last of the cycle's encoder and IMU frames plus its compute time.

Frames sent before the first SYNC (the start-up handshake) are not timed. SYNC k + 1 is
known to come at ``(k + 1) · period``, so it is placed on the wire ahead of its sending:
when a cycle's frames overrun the period, SYNC wins the next arbitration as it would on a
real bus. Each node places a frame only once nothing unknown can still beat it (the cycle's
causality), so both nodes compute the same times, to the bit. NMT and E-stop frames are
timed like the rest but the plant applies them when it reads them.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import can
import numpy as np

from drivers import codec, protocol
from drivers.bus import BusChoice, CountingBusWrapper, FrameBus, FrameHook
from drivers.bustime import DEFAULT_BITRATE, max_stuff_bits, unstuffed_stuffable_bits
from drivers.errors import ConfigError
from drivers.faults import FaultConfig, WireFaults
from drivers.wire import BusTiming, Queue, Queued, Wire, WireFrame
from drivers.wirefaults import ROGUE, WireEvent, WireFaultModel

__all__ = [
    "LOAD_WARNING",
    "BusTimingConfig",
    "LockstepBusModel",
    "TimedBus",
    "check_faults",
    "check_frame_set",
    "frame_time_bounds",
    "native_frame_set",
    "resolve_bus_timing",
    "wrap_timed",
]

#: a bus loaded above this share gets a warning before the run
LOAD_WARNING = 0.70
#: the cycle's frames the controller waits for before it computes (lock-step)
AWAITED = tuple(protocol.FRAME_BY_NAME[n].frame_id for n in ("ENCODER_L", "ENCODER_R", "IMU"))
_SYNC_ID = protocol.FRAME_BY_NAME["SYNC"].frame_id
_TORQUE_IDS = tuple(protocol.FRAME_BY_NAME[n].frame_id for n in ("TORQUE_L", "TORQUE_R"))
#: interfaces whose timing the model may stand in for
_VIRTUAL = ("udp_multicast", "virtual")


@dataclass(frozen=True)
class BusTimingConfig:
    """The modeled bus of a run.

    :param timing: its rates (FD: frames carried as FD frames, with BRS if a data rate is set)
    :param compute_s: the controller's compute time in lock-step [s]
    :param queue: each node's transmit queue (:mod:`drivers.wire`)
    """

    timing: BusTiming
    compute_s: float = 0.0
    queue: Queue = "priority"
    #: bus-level faults of the wire (``--faults`` wire keys), or None
    faults: WireFaults | None = None
    #: the run's seed: both nodes' models draw the same errors
    seed: int = 0

    def to_dict(self) -> dict[str, Any]:
        """For run.json."""
        return {"bitrate": self.timing.bitrate, "data_bitrate": self.timing.data_bitrate,
                "fd": self.timing.fd, "compute_s": self.compute_s, "queue": self.queue}


def add_bus_timing_arguments(parser: argparse.ArgumentParser) -> None:
    """``--bus-timing`` and ``--lockstep-compute-us`` (the rates are python-can's flags)."""
    group = parser.add_argument_group("bus-time model")
    group.add_argument("--bus-timing", action="store_true", default=None,
                       help="model the virtual bus's bit timing and arbitration at "
                            "-b/--bitrate (default 1000000; --fd --data-bitrate N: CAN FD "
                            "with bit-rate switching); lock-step only for now")
    group.add_argument("--lockstep-compute-us", type=float, metavar="US",
                       help="with --bus-timing in lock-step: the controller's modeled "
                            "compute time, SENSORS in to torques handed over [us] (0)")


def is_virtual(choice: BusChoice) -> bool:
    """Whether ``choice`` is a bus without timing of its own (the model may stand in)."""
    if choice.interface in _VIRTUAL:
        return True
    return choice.interface == "socketcan" and (choice.channel or "").startswith("vcan")


def resolve_bus_timing(args: argparse.Namespace, *, enabled: bool, lockstep: bool,
                       choice: BusChoice | None = None, compute_us: float | None = None,
                       synchronous: bool = True) -> BusTimingConfig | None:
    """Check the rate flags; return the modeled bus, or None without ``--bus-timing``.

    :param choice: the resolved bus (None: not checked against a real interface)
    :param synchronous: whether the run's drive back-end answers SYNC (the modeled cycle)
    :raises ConfigError: for a bit rate that is not positive, a data rate without ``--fd``,
        ``--bus-timing`` on a real interface or in real time, a negative compute time
    """
    bitrate = getattr(args, "bitrate", None)
    data_bitrate = getattr(args, "data_bitrate", None)
    fd = bool(getattr(args, "fd", False))
    if bitrate is not None and not bitrate > 0:
        raise ConfigError(f"expected -b/--bitrate > 0 bit/s, but got {bitrate}")
    if data_bitrate is not None and not fd:
        raise ConfigError("--data-bitrate is the CAN FD data phase's rate: it needs --fd")
    if data_bitrate is not None and not data_bitrate > 0:
        raise ConfigError(f"expected --data-bitrate > 0 bit/s, but got {data_bitrate}")
    if compute_us is not None and not (math.isfinite(compute_us) and compute_us >= 0):
        raise ConfigError(f"expected --lockstep-compute-us >= 0, but got {compute_us}")
    if not enabled:
        if compute_us:
            raise ConfigError("--lockstep-compute-us is a parameter of --bus-timing")
        return None
    if not synchronous:
        raise ConfigError("--bus-timing models the SYNC cycle's frames: it needs synchronous "
                          "drives (--drives)")
    if choice is not None and not is_virtual(choice):
        raise ConfigError(f"--bus-timing on {choice.interface} {choice.channel or ''}".rstrip()
                          + ": that bus has its own timing")
    if not lockstep and choice is not None and choice.interface != "udp_multicast":
        raise ConfigError("--bus-timing in real time needs the host-local udp_multicast bus "
                          "for now (its frames name their sender; docs/bus-timing.md)")
    timing = BusTiming(float(bitrate or DEFAULT_BITRATE),
                       float(data_bitrate) if data_bitrate is not None else None, fd)
    return BusTimingConfig(timing, (compute_us or 0.0) / 1e6)


def check_faults(config: BusTimingConfig | None, faults: FaultConfig, *, lockstep: bool = True,
                 seed: int = 0) -> BusTimingConfig | None:
    """Refuse faults the modeled wire cannot have, and give it its own (the wire keys).

    The sender-side bus faults and a dead drive are refused with the model (a frame lost at
    its sender is known to one node's model only, and the two would part); the wire keys
    need the model, and lock-step.

    :returns: ``config`` with the wire faults and the seed (None without the model)
    :raises ConfigError: naming what is not modeled
    """
    wire = faults.wire
    if config is None:
        if wire.active:
            raise ConfigError("the wire faults error_frames, bus_off and rogue are faults of "
                              "the modeled wire: they need --bus-timing")
        return None
    if any(b.active for b in faults.bus.values()) or faults.dead_drives():
        raise ConfigError("--bus-timing with bus faults (or dead_drive) is not modeled yet: "
                          "both nodes must see every frame; use the wire faults "
                          "(error_frames, bus_off, rogue), device faults, or no --bus-timing")
    if not wire.active:
        return config
    if not lockstep:
        raise ConfigError("wire faults need --lockstep: the real-time shared wire places "
                          "frames as they come and cannot destroy or retransmit them")
    if config.timing.fd and config.timing.data_bitrate is not None and any(
            not isinstance(b, str) or b == "random" for b in wire.error_bit.values()):
        raise ConfigError("error_bit=N or random on CAN FD with a data rate: a bit number "
                          "inside the data phase has no fixed time; use crc or end")
    return dataclasses.replace(config, faults=wire, seed=seed)


# -- the frame set before a run ---------------------------------------------------------------

def native_frame_set(rate_hz: float, fix_rate_hz: float = 20.0, heartbeat_hz: float = 10.0
                     ) -> list[tuple[str, float, bool]]:
    """The native protocol's frames: (name, frames per second, part of the SYNC-to-torque
    chain)."""
    frames = [(name, rate_hz, True) for name in ("SYNC", "ENCODER_L", "ENCODER_R", "IMU",
                                                  "TORQUE_L", "TORQUE_R")]
    frames += [(name, fix_rate_hz, False) for name in ("POSE_FIX_XY", "POSE_FIX_HEADING")]
    frames += [(f"HEARTBEAT_{node}", heartbeat_hz, False)
               for node in ("CONTROLLER", "DRIVE_LEFT", "DRIVE_RIGHT", "IMU", "POSE_SENSOR")]
    return frames


def frame_time_bounds(timing: BusTiming, length: int, extended: bool = False
                      ) -> tuple[float, float]:
    """(fewest, most) seconds a data frame of ``length`` bytes can take on ``timing``'s wire,
    intermission included: without a single stuff bit, and with the most its stuffed region
    can need (counted at the nominal rate, the slower)."""
    stuffable = unstuffed_stuffable_bits(length, extended=extended, fd=timing.fd)
    worst = max_stuff_bits(stuffable) / timing.bitrate
    if not timing.fd:
        bits = stuffable + 13
        return bits / timing.bitrate, bits / timing.bitrate + worst
    # SOF through BRS at the nominal rate, then ESI, DLC, data, the CRC field (fixed stuff
    # bits included) and its delimiter at the data rate (drivers.bustime); ACK, EOF and
    # intermission nominal again
    crc_field = 4 + (17 if length <= 16 else 21)
    crc_field += -(-crc_field // 4)
    data_phase = stuffable - (12 if extended else 0) - 17 + crc_field + 1
    nominal = 17 + (12 if extended else 0) + 12
    if timing.data_bitrate is None:
        nominal, data_phase = nominal + data_phase, 0
    low = nominal / timing.bitrate + data_phase / (timing.data_bitrate or timing.bitrate)
    return low, low + worst


def check_frame_set(config: BusTimingConfig, rate_hz: float,
                    frames: Iterable[tuple[str, float, bool]] | None = None) -> str | None:
    """Refuse a frame set that cannot fit the bus at ``rate_hz``; return a warning when its
    load can exceed :data:`LOAD_WARNING`, else None.

    It cannot fit when, even without a single stuff bit, its frames need more than the bus's
    time, or one cycle's SYNC-to-torque chain (plus the compute time) is longer than the
    period. The warning uses the worst-case stuffing.

    :raises ConfigError: with the numbers
    """
    timing = config.timing
    low_load = high_load = chain = 0.0
    for name, per_s, in_chain in (frames if frames is not None else native_frame_set(rate_hz)):
        low, high = frame_time_bounds(timing, protocol.FRAME_BY_NAME[name].length)
        low_load += per_s * low
        high_load += per_s * high
        chain += low if in_chain else 0.0
    period = 1.0 / rate_hz
    bus = timing.describe()
    if low_load > 1.0:
        raise ConfigError(
            f"the frame set does not fit {bus} at {rate_hz:g} Hz: it needs at least "
            f"{100 * low_load:.0f} % of the bus without a single stuff bit (up to "
            f"{100 * high_load:.0f} % with worst-case stuffing); lower --rate or raise "
            "-b/--bitrate")
    if chain + config.compute_s > period:
        raise ConfigError(
            f"one cycle does not fit {bus} at {rate_hz:g} Hz: SYNC, the sensor frames and the "
            f"torques take at least {chain * 1e6:.0f} us on the wire, plus "
            f"{config.compute_s * 1e6:g} us of compute, against a period of "
            f"{period * 1e6:.0f} us; lower --rate or raise -b/--bitrate")
    if high_load > LOAD_WARNING:
        return (f"warning: the bus ({bus}) may be {100 * high_load:.0f} % loaded at "
                f"{rate_hz:g} Hz with worst-case stuffing ({100 * low_load:.0f} % without "
                f"stuffing), above {100 * LOAD_WARNING:.0f} %")
    return None


# -- lock-step ----------------------------------------------------------------------------------

PlacedListener = Callable[[WireFrame], None]


class LockstepBusModel:
    """The modeled wire of a lock-step run, as one node evaluates it (module docstring).

    Feed it every frame the node sends and receives, in order: :meth:`controller_frame` for
    the controller's, :meth:`plant_frame` for the plant's. Each frame placed on the wire is
    passed to :attr:`on_placed` (a predicted SYNC once it has really been sent).

    With wire faults (``config.faults``) the wire destroys and retransmits frames, nodes go
    bus-off, a rogue floods it, and a frame may be lost (:meth:`lost`); each cycle then has
    a deadline, the next SYNC's hand-over at ``(k + 1) · period``: a SYNC not on the wire by
    then is lost (the next one overwrites it: the plant never sees it), and the controller
    computes at the deadline with what has been delivered by then (:meth:`ready_s`). Each
    fault's trace goes to :attr:`on_event`.

    :param config: the modeled bus
    :param period_s: control period [s]
    """

    #: placed frames are looked up (:meth:`placed`) for this many periods
    KEEP_PERIODS = 4

    def __init__(self, config: BusTimingConfig, period_s: float) -> None:
        self.config = config
        self.period_s = period_s
        self.faults = (None if config.faults is None
                       else WireFaultModel(config.faults, config.seed))
        self.wire = Wire(config.timing, config.queue, faults=self.faults)
        self.on_placed: PlacedListener | None = None
        self.on_event: Callable[[WireEvent], None] | None = None
        #: SYNCs (unwrapped seq) that never went on the wire
        self._sync_lost: set[int] = set()
        #: frames lost (id -> the frame), kept as long as placed ones
        self._lost: dict[int, tuple[can.Message, float]] = {}
        #: the current cycle (unwrapped SYNC seq; -1 before the first)
        self.seq = -1
        self._sync_end: dict[int, float] = {}
        self._awaited: list[can.Message] = []
        self._answered: list[can.Message] = []
        self._ready_s: float | None = None
        #: predicted SYNCs: seq -> the frame placed for it before it was sent, or None
        self._predicted: dict[int, WireFrame | None] = {}
        self._placed: dict[int, tuple[can.Message, WireFrame]] = {}
        #: the wire's figures (frames as delivered)
        self.figures = WireStats(config)

    # -- feeding --------------------------------------------------------------------------

    def controller_frame(self, msg: can.Message) -> bool:
        """A frame the controller sent; returns whether it is timed (False: before the
        first SYNC)."""
        if msg.arbitration_id == _SYNC_ID and not msg.is_extended_id and len(msg.data) == 2:
            self._sync(msg)
            return True
        if self.seq < 0:
            return False
        self.wire.enqueue("controller", self._ready() + self.config.compute_s, [msg])
        return True

    def plant_frame(self, msg: can.Message) -> bool:
        """A frame the plant sent; returns whether it is timed."""
        if self.seq < 0:
            return False
        self.wire.enqueue("plant", self._answer_at(), [msg])
        self._answered.append(msg)
        if msg.arbitration_id in AWAITED and not msg.is_extended_id:
            self._awaited.append(msg)
        return True

    def flush(self) -> None:
        """Place everything still pending (the end of the run); with wire faults, up to
        :attr:`KEEP_PERIODS` periods after the last hand-over (a rogue may starve the rest,
        and it may not end)."""
        if self.faults is None:
            while self.wire.pending:
                self._place_one()
            return
        rig = [q.enqueued_s for q in self.wire.pending if q.node != ROGUE]
        until = max(rig, default=0.0) + self.KEEP_PERIODS * self.period_s
        while (any(q.node != ROGUE for q in self.wire.pending)
               and self.wire.next_arbitration_s() < until):
            self._place_one()

    # -- results --------------------------------------------------------------------------

    def sync_end_s(self, seq: int) -> float:
        """When SYNC ``seq`` (unwrapped) was delivered: the plant samples then [s]."""
        return self._sync_end[seq]

    def placed(self, msg: can.Message) -> WireFrame | None:
        """The wire's record of ``msg`` if it has been placed (recently), else None."""
        entry = self._placed.get(id(msg))
        return entry[1] if entry is not None and entry[0] is msg else None

    def lost(self, msg: can.Message) -> bool:
        """Whether the wire lost ``msg`` (recently): its node never sent it (wire faults)."""
        entry = self._lost.get(id(msg))
        return entry is not None and entry[0] is msg

    def sync_lost(self, seq: int) -> bool:
        """Whether SYNC ``seq`` (unwrapped) never went on the wire (wire faults)."""
        return seq in self._sync_lost

    def ready_s(self) -> float:
        """When the controller computes the current cycle [s] (:meth:`_ready`)."""
        return self._ready()

    def stats(self) -> dict[str, Any]:
        """The wire's figures for run.json (:meth:`WireStats.to_dict`; with wire faults,
        ``faults``: their counts, each node's counters and the frame delayed most)."""
        out = self.figures.to_dict()
        if self.faults is not None:
            out["faults"] = {**self.faults.stats(), "most_delayed": self.figures.most_delayed()}
        return out

    # -- the cycle --------------------------------------------------------------------------

    def _sync(self, msg: can.Message) -> None:
        seq = codec.unwrap_seq(self.seq, int.from_bytes(bytes(msg.data[:2]), "little"))
        if seq <= self.seq:
            return  # a SYNC seen twice: nothing new on the wire
        if seq in self._predicted:
            early = self._predicted[seq]
            if early is not None:  # placed before it was sent: report it now
                self._emit(WireFrame(early.node, msg, early.enqueued_s, early.start_s,
                                     early.end_s, early.idle_s, early.bits, early.order))
                self._sync_end[seq] = early.end_s
            else:
                for i, q in enumerate(self.wire.pending):
                    if q.node == "controller" and q.msg.arbitration_id == _SYNC_ID and \
                            q.enqueued_s == seq * self.period_s:
                        self.wire.pending[i] = Queued(q.node, q.enqueued_s, msg, q.order)
                        break
            del self._predicted[seq]
        else:
            self.wire.enqueue("controller", seq * self.period_s, [msg])
        nxt = seq + 1  # on its schedule: placed ahead of its sending when the wire overruns
        self._predicted[nxt] = None
        self.wire.enqueue("controller", nxt * self.period_s,
                          [codec.make_message("SYNC", {"seq": nxt & 0xFFFF})])
        deadline = (seq + 1) * self.period_s
        while seq not in self._sync_end and seq not in self._sync_lost:
            if self.faults is not None and self.wire.next_arbitration_s() >= deadline:
                self._sync_lost.add(seq)  # SYNC seq + 1 overwrites it there
                break
            self._place_one()
        self.seq = seq
        self._awaited, self._answered, self._ready_s = [], [], None
        old = (seq - self.KEEP_PERIODS) * self.period_s
        self._placed = {k: v for k, v in self._placed.items() if v[1].end_s >= old}
        for gone in [s for s in self._sync_end if s < seq - self.KEEP_PERIODS]:
            del self._sync_end[gone]
        if self.faults is not None:
            self._sync_lost = {s for s in self._sync_lost if s >= seq - self.KEEP_PERIODS}
            self._lost = {k: v for k, v in self._lost.items() if v[1] >= old}

    def _answer_at(self) -> float:
        """When the plant hands its answer to the current SYNC over [s]: at SYNC's end (at
        the deadline if that SYNC was lost: what it sends then is not an answer)."""
        end = self._sync_end.get(self.seq)
        return (self.seq + 1) * self.period_s if end is None else end

    def _ready(self) -> float:
        """When the controller has the cycle's sensor frames [s]: the end of the last of the
        encoder and IMU frames (all of the plant's answer if none came; SYNC's end if the
        plant sent nothing)."""
        if self._ready_s is None and self.faults is not None:
            self._ready_s = self._ready_by_deadline()
        if self._ready_s is None:
            wanted = self._awaited or self._answered
            while any(self.placed(m) is None for m in wanted):
                self._place_one()
            ends = [wf.end_s for m in wanted if (wf := self.placed(m)) is not None]
            self._ready_s = max(ends, default=self._sync_end[self.seq])
        return self._ready_s

    def _ready_by_deadline(self) -> float:
        """With wire faults: the end of the last awaited frame, or the cycle's deadline if
        one has not started by then (or the SYNC was lost); what comes later is missing for
        this cycle."""
        deadline = (self.seq + 1) * self.period_s
        wanted = self._awaited or self._answered
        while (any(self.placed(m) is None and not self.lost(m) for m in wanted)
               and self.wire.next_arbitration_s() < deadline):
            self._place_one()
        ends = [wf.end_s for m in wanted if (wf := self.placed(m)) is not None]
        if self.seq in self._sync_lost or len(ends) < len(wanted):
            ends.append(deadline)
        return max(ends, default=self._sync_end.get(self.seq, deadline))

    def _place_one(self) -> None:
        frame = self.wire.place_one()
        if self.faults is not None:
            self._faults_did(self.faults.take_events())
            if frame is None:
                return
        assert frame is not None
        msg = frame.msg
        if frame.node == "controller" and msg.arbitration_id == _SYNC_ID:
            seq = codec.unwrap_seq(self.seq, int.from_bytes(bytes(msg.data[:2]), "little"))
            if seq in self._predicted:  # not sent yet: reported when it is
                self._predicted[seq] = frame
                return
            self._sync_end[seq] = frame.end_s
        self._emit(frame)

    def _faults_did(self, events: list[WireEvent]) -> None:
        for event in events:
            msg = event.msg
            if event.kind == "lost" and msg is not None:
                self._lost[id(msg)] = (msg, event.t_s)
                if event.node == "controller" and msg.arbitration_id == _SYNC_ID:
                    self._sync_lost.add(codec.unwrap_seq(
                        self.seq, int.from_bytes(bytes(msg.data[:2]), "little")))
            elif event.kind == "error":
                self.figures.add_error(event)
            if self.on_event is not None:
                self.on_event(event)

    def _emit(self, frame: WireFrame) -> None:
        msg = frame.msg
        self._placed[id(msg)] = (msg, frame)
        self.figures.add(frame.node == "controller", msg.arbitration_id, bytes(msg.data),
                         frame.enqueued_s, frame.start_s, frame.end_s, frame.idle_s,
                         rig=frame.node != ROGUE)
        if self.on_placed is not None:
            self.on_placed(frame)


class WireStats:
    """The figures of a modeled wire, from the frames it carried (any order of delivery).

    Frames carried and their wire time (load over the span from the first SOF), SYNC handed
    over to the later torque frame delivered per cycle, each identifier's wait for the wire,
    and the SYNC that waited longest with the frame on the wire when it was handed over.
    """

    def __init__(self, config: BusTimingConfig) -> None:
        self.config = config
        self.frames = 0
        self.busy_s = 0.0
        self.first_start_s: float | None = None
        self.last_idle_s = 0.0
        #: waits for the wire [s] by identifier
        self.waits: dict[int, list[float]] = {}
        #: per cycle: SYNC handed over to the later torque frame delivered [s]
        self.sync_to_torque: list[float] = []
        self._sync_at: dict[int, float] = {}
        self._torques_in: dict[int, tuple[int, float]] = {}
        self._torques_done = -1
        self._seq = -1
        #: (start, idle, id) of recent frames, to name what a SYNC waited for
        self._recent: list[tuple[float, float, int]] = []
        #: the SYNC that waited longest: (wait [s], seq, id of the frame on the wire then)
        self.worst_sync: tuple[float, int, int | None] | None = None
        #: the rig's frame that waited longest: (wait [s], id, hand-over [s])
        self.worst_wait: tuple[float, int, float] | None = None
        #: wire time of destroyed attempts and their error frames [s]
        self.error_busy_s = 0.0

    def add_error(self, event: WireEvent) -> None:
        """A destroyed attempt: its wire time, SOF to the end of the intermission."""
        self.error_busy_s += event.idle_s - event.start_s
        self.busy_s += event.idle_s - event.start_s

    def most_delayed(self) -> dict[str, Any] | None:
        """The rig's frame that waited longest for the wire, for run.json."""
        if self.worst_wait is None:
            return None
        wait, can_id, at = self.worst_wait
        return {"id": f"0x{can_id:03x}", "wait_us": wait * 1e6, "handed_over_s": at}

    def add(self, from_controller: bool, can_id: int, data: bytes, enqueued_s: float,
            start_s: float, end_s: float, idle_s: float, *, rig: bool = True) -> None:
        """One frame carried (times [s] on the model's clock)."""
        self.frames += 1
        self.busy_s += idle_s - start_s
        wait = start_s - enqueued_s
        if rig and (self.worst_wait is None or wait > self.worst_wait[0]):
            self.worst_wait = (wait, can_id, enqueued_s)
        self.waits.setdefault(can_id, []).append(wait)
        if self.first_start_s is None or start_s < self.first_start_s:
            self.first_start_s = start_s
        self.last_idle_s = max(self.last_idle_s, idle_s)
        self._recent.append((start_s, idle_s, can_id))
        if len(self._recent) > 64:
            del self._recent[:32]
        if not from_controller or len(data) < 2:
            return
        if can_id == _SYNC_ID:
            seq = self._seq = codec.unwrap_seq(self._seq, int.from_bytes(data[:2], "little"))
            self._sync_at[seq] = enqueued_s
            while self._sync_at:  # in cycle order: the oldest first
                oldest = next(iter(self._sync_at))
                if oldest >= seq - 64:
                    break
                del self._sync_at[oldest]
            if wait > 0.0 and (self.worst_sync is None or wait > self.worst_sync[0]):
                behind = [i for s, e, i in self._recent if s < enqueued_s < e]
                self.worst_sync = (wait, seq, behind[-1] if behind else None)
        elif can_id in _TORQUE_IDS and len(data) >= 4:
            seq = codec.unwrap_seq(self._seq, int.from_bytes(data[2:4], "little"))
            count, last = self._torques_in.pop(seq, (0, 0.0))
            if seq <= self._torques_done or seq not in self._sync_at:
                return  # a second command for a cycle (the stop's zero torque): not a cycle's
            if count + 1 == len(_TORQUE_IDS):
                self.sync_to_torque.append(max(last, end_s) - self._sync_at[seq])
                self._torques_done = seq
            else:
                self._torques_in[seq] = (count + 1, max(last, end_s))

    def to_dict(self) -> dict[str, Any]:
        """For run.json: the rates, frames, wire time, span and load; SYNC-to-torque-received
        p50/p99/max [us]; each identifier's wait p50/p99/max [us]; the worst SYNC wait."""
        span = self.last_idle_s - (self.first_start_s or 0.0)

        def pct(values: list[float], q: float) -> float | None:
            return float(np.percentile(values, q)) * 1e6 if values else None

        worst = self.worst_sync
        return {
            **self.config.to_dict(), "frames": self.frames, "busy_s": self.busy_s,
            "span_s": span, "load": self.busy_s / span if span > 0 else None,
            "sync_to_torque_p50_us": pct(self.sync_to_torque, 50),
            "sync_to_torque_p99_us": pct(self.sync_to_torque, 99),
            "sync_to_torque_max_us": (max(self.sync_to_torque) * 1e6
                                      if self.sync_to_torque else None),
            "wait_us": {f"0x{i:03x}": {"frames": len(w), "p50": pct(w, 50), "p99": pct(w, 99),
                                       "max": max(w) * 1e6}
                        for i, w in sorted(self.waits.items())},
            "worst_sync_wait": None if worst is None else {
                "wait_us": worst[0] * 1e6, "seq": worst[1],
                "behind": None if worst[2] is None else f"0x{worst[2]:03x}"},
        }


class TimedBus(CountingBusWrapper):
    """A node's bus with the lock-step wire model beside it (a :class:`~drivers.bus.FrameBus`).

    Frames pass through unchanged and when they pass is not changed either (lock-step has no
    wall clock); the model times them, and ``hook`` sees each frame once it is placed, with
    its wire record (``hook.record_timed(msg, direction, frame)`` if the hook has it; frames
    before the first SYNC: ``hook(msg, direction)`` at once).

    :param inner: the node's bus (a NodeBus, or one with faults in front of it)
    :param model: the node's model
    :param role: ``"controller"`` or ``"plant"``
    """

    def __init__(self, inner: FrameBus, model: LockstepBusModel, role: str) -> None:
        super().__init__(inner)
        self.model = model
        self.role = role
        self.hook: FrameHook | None = inner.hook
        inner.hook = None
        model.on_placed = self._placed
        self._direction: dict[int, tuple[can.Message, str]] = {}
        self._mine = model.controller_frame if role == "controller" else model.plant_frame
        self._theirs = model.plant_frame if role == "controller" else model.controller_frame
        #: controller, wire faults: the plant's frames not yet delivered to it
        self._held: list[can.Message] = []
        self._horizon_s = -math.inf
        #: sees what the wire faults did (a :class:`logs.frames.WireEventLogger`), if set
        self.on_wire_event: Callable[[WireEvent], None] | None = None
        #: sees each rogue frame delivered, if set
        self.on_rogue: PlacedListener | None = None
        model.on_event = self._wire_event

    @property
    def injected(self) -> Any:
        """The faults injected underneath, if any."""
        return getattr(self._inner, "injected", {})

    def send(self, msg: can.Message) -> None:
        """Send ``msg`` and hand it to the model as this node's."""
        self._inner.send(msg)
        self._note(msg, "tx", self._mine)

    def recv_all(self, timeout: float | None) -> list[can.Message]:
        """Receive as the bus underneath does; each frame goes to the model as the other
        node's.

        With wire faults a node gets only what the wire delivered: the plant never sees a
        SYNC that was lost; the controller gets the plant's frames once the plant has
        answered (the barrier), those delivered by the time it computes (the cycle's
        deadline at the latest), in wire order; later ones in a later cycle, lost ones
        never.
        """
        frames = self._inner.recv_all(timeout)
        if self.model.faults is None:
            for msg in frames:
                self._note(msg, "rx", self._theirs)
            return frames
        out = []
        for msg in frames:
            timed = self._note(msg, "rx", self._theirs)
            if not timed:
                out.append(msg)
            elif self.role == "controller":
                self._held.append(msg)
            elif not (msg.arbitration_id == _SYNC_ID and self.model.sync_lost(self.model.seq)):
                out.append(msg)
        if self.role == "controller" and self._held:
            if self._inner.cycle_answered(self.model.seq):
                self._horizon_s = self.model.ready_s()
            out += self._release()
        return out

    def _release(self) -> list[can.Message]:
        """The held frames delivered by the horizon, in wire order (lost ones dropped)."""
        due: list[tuple[float, can.Message]] = []
        keep = []
        for msg in self._held:
            frame = self.model.placed(msg)
            if frame is not None and frame.end_s <= self._horizon_s:
                due.append((frame.end_s, msg))
            elif not self.model.lost(msg):
                keep.append(msg)
        self._held = keep
        return [msg for _, msg in sorted(due, key=lambda d: d[0])]

    def _note(self, msg: can.Message, direction: str,
              feed: Callable[[can.Message], bool]) -> bool:
        if self.hook is not None:
            self._direction[id(msg)] = (msg, direction)
        timed = feed(msg)
        if not timed and self.hook is not None:
            del self._direction[id(msg)]
            self.hook(msg, direction)
        return timed

    def _wire_event(self, event: WireEvent) -> None:
        if event.kind == "lost" and event.msg is not None:
            entry = self._direction.get(id(event.msg))
            if entry is not None and entry[0] is event.msg:
                del self._direction[id(event.msg)]
        if self.on_wire_event is not None:
            self.on_wire_event(event)

    def _placed(self, frame: WireFrame) -> None:
        if frame.node == ROGUE and self.on_rogue is not None:
            self.on_rogue(frame)
        if self.hook is None:
            return
        entry = self._direction.pop(id(frame.msg), None)
        if entry is None or entry[0] is not frame.msg:
            return
        record = getattr(self.hook, "record_timed", None)
        if record is not None:
            record(frame.msg, entry[1], frame)
        else:
            self.hook(frame.msg, entry[1])

    def cycle_answered(self, seq: int) -> bool:
        """As the bus underneath."""
        return self._inner.cycle_answered(seq)

    def shutdown(self) -> None:
        """Place what is still pending (hooks see it), then close the bus underneath."""
        self.model.flush()
        self._inner.shutdown()


def wrap_timed(bus: FrameBus, config: BusTimingConfig | None, *, role: str, period_s: float,
               lockstep: bool = True, choice: BusChoice | None = None) -> FrameBus:
    """``bus`` with the modeled wire beside it (lock-step: :class:`TimedBus`; real time: the
    host's shared wire, :class:`drivers.sharedwire.RealTimeTimedBus`), or ``bus`` itself
    without a config.

    :param choice: real time: the bus, whose group and port name the shared wire
    """
    if config is None:
        return bus
    if lockstep:
        return TimedBus(bus, LockstepBusModel(config, period_s), role)
    from drivers.sharedwire import RealTimeTimedBus, SharedWire
    name = "default" if choice is None else (
        f"{choice.channel}-{choice.kwargs.get('port', '')}")
    figures = WireStats(config) if role == "controller" else None
    controller = role == "controller"
    code = tag_code_of(bus.tag)

    def note(record: Any) -> None:
        if figures is not None:
            _, tag, can_id, enqueued, start, end, idle, dlc, data = record
            figures.add(controller == (tag == code), can_id, data[:dlc], enqueued, start,
                        end, idle)

    timed = RealTimeTimedBus(bus, SharedWire(name, config.timing),
                             on_record=note if figures is not None else None)
    timed.figures = figures
    return timed


def tag_code_of(tag: str) -> int:
    """A node tag's code on the shared wire (:func:`drivers.sharedwire.tag_code`)."""
    from drivers.sharedwire import tag_code
    return tag_code(tag)
