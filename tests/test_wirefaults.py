"""drivers.wirefaults: error frames, TEC/REC, error-passive, bus-off and its recovery, a
rogue node, on the pure wire model (deterministic, no processes)."""

from __future__ import annotations

import itertools
import math

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.bustime import frame_bits
from drivers.faults import Rogue, WireFaults
from drivers.wire import BusTiming, Queued, Wire, schedule
from drivers.wirefaults import WireFaultModel
from tests.test_bustime import ref_classic

BIT = 1e-6  # 1 Mbit/s


def msg(can_id: int, data: bytes = b"\x00\x00") -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False)


def faults(**kwargs: object) -> WireFaultModel:
    kwargs.setdefault("ids", {"plant": frozenset(range(0x800)),
                              "controller": frozenset(range(0x800))})
    return WireFaultModel(WireFaults(**kwargs), seed=1)  # type: ignore[arg-type]


def stuffed_length(can_id: int, data: bytes) -> int:
    """Bits SOF through the last EOF bit, built literally (test_bustime's reference
    construction: format(), CRC by polynomial division, stuffing by regex)."""
    total, _ = ref_classic(can_id, data)
    return total - 3


@pytest.mark.parametrize("where", ["crc", "end", 40])
def test_an_error_frame_lengthens_the_wire_by_the_iso_bit_counts(where: str | int) -> None:
    """One destroyed attempt, then the retransmission: by hand, the wire is busy for the
    bits up to the error, 6 + 6 flag bits, 8 delimiter bits and 3 of intermission."""
    data = b"\x12\x34\x56\x78"
    model = faults(bus_off={"plant": ((0.0, 1e-9),)}, error_bit={"plant": where})
    frames = schedule([Queued("plant", 0.0, msg(0x181, data))], faults=model)
    length = stuffed_length(0x181, data)  # SOF .. last EOF bit
    error_at = {"crc": length - 7, "end": length - 1, 40: 40}[where]
    retry_sof = (error_at + 6 + 6 + 8 + 3) * BIT
    assert len(frames) == 1
    assert frames[0].start_s == pytest.approx(retry_sof)
    assert frames[0].end_s == pytest.approx(retry_sof + length * BIT)
    [event] = [e for e in model.take_events() if e.kind == "error"]
    assert event.error_bit == error_at
    assert event.error_s == pytest.approx(error_at * BIT)
    assert event.idle_s == pytest.approx(retry_sof)
    assert model.counters["plant"].tec == 8 - 1  # +8 for the error, -1 for the success
    assert model.counters["controller"].rec == 0  # +1, then -1 on the good frame


def test_tec_climbs_to_error_passive_after_16_errors_and_bus_off_after_32() -> None:
    model = faults(bus_off={"plant": ((0.0, math.inf),)})
    wire = Wire(BusTiming(), faults=model)
    wire.enqueue("plant", 0.0, [msg(0x181)])
    states = []
    for _ in range(40):
        wire.place_one()
        states += [(e.state, e.tec, e.rec) for e in model.take_events() if e.kind == "state"
                   and e.node == "plant"]
    assert states[:2] == [("passive", 128, 0), ("off", 256, 0)]
    c = model.counters["controller"]
    assert c.rec == 32 and c.state == "active"  # a receiver never goes bus-off by REC
    assert model.totals["error_frames"] == 32 and model.totals["bus_off_episodes"] == 1
    assert model.totals["lost_bus_off"] == 1  # the frame it held is gone


def test_an_error_passive_transmitter_suspends_8_bits_after_its_frame() -> None:
    model = faults()
    model.counters["plant"].tec = 130
    model.counters["plant"].state = "passive"
    wire = Wire(BusTiming(), faults=model)
    wire.enqueue("plant", 0.0, [msg(0x181), msg(0x182)])
    first = wire.place_one()
    second = wire.place_one()
    assert first is not None and second is not None
    assert second.start_s == pytest.approx(first.idle_s + 8 * BIT)
    # another node starts at once: suspension is the passive node's only
    model2 = faults()
    model2.counters["plant"].tec = 130
    model2.counters["plant"].state = "passive"
    frames = schedule([Queued("plant", 0.0, msg(0x181)), Queued("plant", 0.0, msg(0x182)),
                       Queued("controller", 10e-6, msg(0x201))], faults=model2)
    assert [f.msg.arbitration_id for f in frames] == [0x181, 0x201, 0x182]
    assert frames[1].start_s == pytest.approx(frames[0].idle_s)


def drive_to_bus_off(model: WireFaultModel) -> tuple[Wire, float]:
    """The plant's frame destroyed 32 times: bus-off; return the wire and its time [s]."""
    wire = Wire(BusTiming(), faults=model)
    wire.enqueue("plant", 0.0, [msg(0x181)])
    for _ in range(32):
        wire.place_one()
    assert model.counters["plant"].state == "off"
    [off] = [e for e in model.take_events() if e.kind == "state" and e.state == "off"]
    return wire, off.t_s


def test_bus_off_recovers_after_exactly_128_times_11_recessive_bits_of_idle() -> None:
    model = faults(bus_off={"plant": ((0.0, 3e-3),)})  # 3 ms of errors: 32 attempts
    wire, t_off = drive_to_bus_off(model)
    # bus-off from the end of the 32nd error flag: 31 full attempts and this one's flag;
    # error-passive from the 16th error (TEC 128): attempts 17..32 each suspended 8 bits
    attempt = stuffed_length(0x181, b"\x00\x00") - 7 + 6 + 6 + 8 + 3
    assert t_off == pytest.approx((31 * attempt + 16 * 8 + attempt - 11) * BIT)
    wire.enqueue("plant", t_off + 10e-6, [msg(0x182)])  # during bus-off: refused
    wire.enqueue("plant", 5e-3, [msg(0x183)])  # after recovery
    frames = []
    while wire.pending:
        f = wire.place_one()
        if f is not None:
            frames.append(f)
    events = model.take_events()
    [back] = [e for e in events if e.kind == "state" and e.state == "active"]
    assert back.t_s == pytest.approx(t_off + 128 * 11 * BIT)
    lost = [(e.msg.arbitration_id, e.t_s) for e in events if e.kind == "lost" and e.msg]
    assert lost == [(0x181, t_off), (0x182, t_off + 10e-6)]  # held, and refused
    assert [f.msg.arbitration_id for f in frames] == [0x183]
    assert model.counters["plant"].tec == 0 and model.counters["plant"].rec == 0


def test_a_busy_bus_delays_bus_off_recovery_one_occurrence_per_frame() -> None:
    """Back-to-back frames of another node: each tail (ACK delimiter, EOF, intermission) is
    11 recessive bits, one occurrence per frame."""
    model = faults(bus_off={"plant": ((0.0, 3e-3),)})
    wire, t_off = drive_to_bus_off(model)
    data = b"\x55" * 8
    length = frame_bits(0x201, data).bits  # SOF to the end of the intermission
    wire.enqueue("controller", t_off, [msg(0x201, data) for _ in range(300)])
    recovered = None
    delivered = 0
    while recovered is None:
        f = wire.place_one()
        delivered += f is not None
        recovered = next((e.t_s for e in model.take_events()
                          if e.kind == "state" and e.node == "plant"), None)
    # the flag's delimiter and intermission are the first occurrence (the controller's
    # first frame starts right after), then one per frame's tail: 127 frames more
    assert recovered == pytest.approx(t_off + 11 * BIT + 127 * length * BIT)
    assert delivered == 128  # recovered at the 128th frame's SOF, which it then joins
    assert recovered > t_off + 100 * 128 * 11 * BIT / 11  # far later than on an idle bus


def test_a_rogue_at_a_low_priority_delays_only_the_frames_above_it() -> None:
    rogue = Rogue(0x190, None, 0.0, 2e-3)
    model = faults(rogue=rogue)
    rig = [Queued("controller", k * 1e-3, msg(0x080, k.to_bytes(2, "little")))
           for k in range(2)]
    rig += [Queued("plant", 0.1e-3 + k * 1e-3, msg(i)) for k in range(2)
            for i in (0x181, 0x182, 0x201)]
    frames = [f for f in schedule(rig, faults=model) if f.node != "rogue"]
    plain = schedule(list(rig))
    by_id = {(f.msg.arbitration_id, round(f.enqueued_s, 6)): f for f in frames}
    rogue_s = frame_bits(0x190, b"\x55" * 8).bits * BIT
    for f in plain:
        g = by_id.get((f.msg.arbitration_id, round(f.enqueued_s, 6)))
        if f.msg.arbitration_id > 0x190:  # starved: after the rogue stops, or overwritten
            assert g is None or g.start_s >= 2e-3
        else:  # at most the rogue frame on the wire when it was handed over
            assert g is not None and g.waited_s <= f.waited_s + rogue_s
    [late] = [f for f in frames if f.msg.arbitration_id == 0x201]
    assert late.enqueued_s == pytest.approx(1.1e-3)  # the first one was overwritten
    assert model.totals["lost_overwritten"] == 1


def test_a_rogue_at_id_1_back_to_back_starves_everything_until_it_stops() -> None:
    rogue = Rogue(0x001, None, 0.0, 5e-3)
    model = faults(rogue=rogue)
    frames = [f for f in schedule([Queued("controller", 0.0, msg(0x080))], faults=model)
              if f.node == "controller"]
    rogue_bits = frame_bits(0x001, b"\x55" * 8).bits
    n = model.totals["rogue_frames"]
    assert n == math.ceil(5e-3 / (rogue_bits * BIT))
    assert frames[0].start_s == pytest.approx(n * rogue_bits * BIT)


def test_a_frame_handed_over_again_overwrites_the_pending_one() -> None:
    rogue = Rogue(0x001, None, 0.0, 3e-3)
    model = faults(rogue=rogue)
    frames = [f for f in schedule([Queued("controller", k * 1e-3, msg(0x080, bytes([k, 0])))
                                   for k in range(3)], faults=model) if f.node != "rogue"]
    assert [bytes(f.msg.data) for f in frames] == [b"\x02\x00"]
    assert model.totals["lost_overwritten"] == 2


def test_the_same_seed_gives_the_same_errors() -> None:
    def run(seed: int) -> list[float]:
        model = WireFaultModel(WireFaults(error_frames={"plant": 0.3},
                                          error_bit={"plant": "random"},
                                          ids={"plant": None}), seed=seed)
        return [f.start_s for f in schedule(
            [Queued("plant", k * 1e-4, msg(0x181)) for k in range(50)], faults=model)]
    assert run(3) == run(3) != run(4)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(["plant", "controller"]), st.integers(0, 3000),
                          st.integers(1, 0x7FF), st.binary(max_size=8)),
                min_size=1, max_size=20),
       st.floats(0.0, 0.6), st.sampled_from(["crc", "end", "random", 5, 200]),
       st.none() | st.tuples(st.integers(0, 0x7FF), st.none() | st.integers(50, 400),
                             st.integers(0, 2000), st.integers(1, 3000)),
       st.integers(0, 3))
def test_any_faulty_wire_carries_one_thing_at_a_time_and_accounts_for_every_frame(
        frames: list[tuple[str, int, int, bytes]], p: float, where: str | int,
        rogue: tuple[int, int | None, int, int] | None, seed: int) -> None:
    """Whatever the errors and the rogue: delivered frames and destroyed attempts never
    overlap, and each of the rig's frames is delivered once or lost once."""
    config = WireFaults(error_frames={"plant": p, "controller": p / 2},
                        error_bit={"plant": where, "controller": where},
                        ids={"plant": frozenset(range(0x800)),
                             "controller": frozenset(range(0x800))},
                        rogue=None if rogue is None else Rogue(
                            rogue[0], None if rogue[1] is None else rogue[1] * 1e-6,
                            rogue[2] * 1e-6, rogue[3] * 1e-6))
    model = WireFaultModel(config, seed=seed)
    queued = [Queued(node, t * 1e-6, msg(i, data), n)
              for n, (node, t, i, data) in enumerate(frames)]
    placed = schedule(queued, faults=model)
    events = model.take_events()
    spans = sorted([(f.start_s, f.idle_s) for f in placed]
                   + [(e.start_s, e.idle_s) for e in events if e.kind == "error"])
    for (_, idle), (start, _) in itertools.pairwise(spans):
        assert start >= idle - 1e-12
    rig = [id(f.msg) for f in placed if f.node != "rogue"]
    lost = [id(e.msg) for e in events if e.kind == "lost" and e.node != "rogue"]
    assert sorted(rig + lost) == sorted(id(q.msg) for q in queued)
