"""drivers.sharedwire: the real-time modeled wire shared through /dev/shm, on real buses.

Two nodes on the host-local bus, each with its own map of one wire file, as two processes
would have: frames are handed to a node only after their modeled end, in wire order.
"""

from __future__ import annotations

import time
from pathlib import Path

import can
import pytest

from drivers import codec
from drivers.bus import HostLocalMulticastBus, NodeBus
from drivers.bustime import frame_bits
from drivers.sharedwire import RING, Placed, RealTimeTimedBus, SharedWire, tag_code
from drivers.wire import BusTiming


@pytest.fixture
def nodes(bus_port: int, tmp_path: Path):
    timing = BusTiming(125e3)  # slow, so that the frames' ends are far from their sending
    made = []
    for tag in ("wmr-test-a", "wmr-test-b"):
        inner = NodeBus(HostLocalMulticastBus(port=bus_port), tag)
        made.append(RealTimeTimedBus(inner, SharedWire(f"test-{bus_port}", timing,
                                                       str(tmp_path))))
    yield made
    for node in made:
        node.shutdown()


def collect(node: RealTimeTimedBus, count: int, limit_s: float = 5.0
            ) -> list[tuple[float, can.Message]]:
    out: list[tuple[float, can.Message]] = []
    end = time.perf_counter() + limit_s
    while len(out) < count and time.perf_counter() < end:
        for msg in node.recv_all(0.05):
            out.append((time.time(), msg))
    return out


def test_a_frame_is_never_handed_over_before_its_modeled_end(
        nodes: list[RealTimeTimedBus]) -> None:
    a, b = nodes
    sent = [codec.make_message("ENCODER_L", {"position": k, "velocity": 0.0, "seq": k})
            for k in range(5)]
    start = time.time()
    for msg in sent:
        a.send(msg)
    got = collect(b, len(sent))
    assert [m.arbitration_id for _, m in got] == [0x181] * 5
    ends = [m.timestamp for _, m in got]
    # back to back on a 125 kbit/s wire: each ends one frame time after the one before
    duration = frame_bits(0x181, bytes(8)).bits / 125e3
    assert ends[-1] - start >= 4 * duration * 0.9
    for handed, msg in got:
        assert handed >= msg.timestamp  # never before its modeled end


def test_frames_come_in_wire_order_lowest_id_first(nodes: list[RealTimeTimedBus]) -> None:
    a, b = nodes
    a.send(codec.make_message("HEARTBEAT_CONTROLLER", {"state": 1, "error": 0,
                                                          "counter": 1}))
    a.send(codec.make_message("TORQUE_L", {"torque": 0.1, "seq": 1, "flags": 1}))
    a.send(codec.make_message("SYNC", {"seq": 1}))
    got = [m.arbitration_id for _, m in collect(b, 3)]
    # the heartbeat was alone on the idle wire; then SYNC beats the torque
    assert got == [0x701, 0x080, 0x201]


def test_a_frame_no_node_recorded_passes_after_a_grace(nodes: list[RealTimeTimedBus],
                                                       bus_port: int) -> None:
    _, b = nodes
    outsider = NodeBus(HostLocalMulticastBus(port=bus_port), "python-can-tool")
    try:
        outsider.send(codec.make_message("SYNC", {"seq": 7}))
        got = collect(b, 1)
    finally:
        outsider.shutdown()
    assert [m.arbitration_id for _, m in got] == [0x080] and b.unmodeled == 1


def test_the_wire_file_is_shared_and_removed_when_closed(tmp_path: Path) -> None:
    one = SharedWire("x", BusTiming(), str(tmp_path))
    two = SharedWire("x", BusTiming(), str(tmp_path))
    msg = codec.make_message("SYNC", {"seq": 3})
    now = time.perf_counter()
    one.hand_over(tag_code("n"), msg, now)
    two.settle(now + 1.0)
    placed = two.read_placed()
    assert [(p.arbitration_id, p.data, p.start_s) for p in placed] == [(0x080, b"\x03\x00", now)]
    assert one.read_placed() == placed
    one.close()
    two.close()
    assert not (tmp_path / "wmr-wire-x").exists()


def test_a_real_time_run_never_hands_a_frame_over_before_its_modeled_end(
        tmp_path: Path, bus_port: int) -> None:
    import subprocess
    import sys

    import numpy as np

    from logs.reader import read_topic_table
    from tests.test_run import tolerant_config
    folder = tmp_path / "run"
    result = subprocess.run(
        [sys.executable, "-m", "wmr_hil", "run", "-i", "udp_multicast", "--bus-kwargs",
         f"port={bus_port}", "--bus-timing", "--log-frames", "--rate", "200", "--duration",
         "2", "--config", tolerant_config(tmp_path), "--out", str(folder)],
        capture_output=True, text=True, timeout=240, check=False)
    assert result.returncode == 0, result.stderr
    assert "experimental" in result.stderr
    for process in ("plant", "controller"):
        frames = read_topic_table(folder / f"{process}.mcap", "/can/frames")
        rx = (frames["direction"] == "rx") & np.isfinite(frames["bus_end_s"])
        assert rx.sum() > 100
        # the log time is when the node got it; the wall clock and the model's agree to
        # the microsecond they were converted with
        assert np.all(frames["t"][rx] >= frames["bus_end_s"][rx] - 1e-5), process


# -- the lock-free read path and the placement, on the wire file itself -----------------------

_WRITER = """
import sys
from drivers.sharedwire import SharedWire
from drivers.wire import BusTiming
import can
wire = SharedWire(sys.argv[1], BusTiming(1e6), sys.argv[2])
for k in range(int(sys.argv[3])):
    msg = can.Message(arbitration_id=k % 2048, data=k.to_bytes(8, "little"),
                      is_extended_id=False)
    wire.hand_over(7, msg, 1.0 + k * 1e-3)
    wire.settle(1.0 + k * 1e-3 + 5e-4)  # places it: the wire is idle 1 ms apart
"""


def _consistent(record: Placed) -> bool:
    """Whether every field of ``record`` is that of the frame its order names (a torn read
    mixes two frames that the writer derived from different orders)."""
    k = record.order
    return (record.arbitration_id == k % 2048 and record.data == k.to_bytes(8, "little")
            and record.tag == 7 and record.enqueued_s == record.start_s == 1.0 + k * 1e-3
            and record.start_s < record.end_s < record.idle_s)


def test_a_lock_free_reader_racing_a_writer_never_reads_a_torn_record(tmp_path: Path) -> None:
    import itertools
    import random
    import subprocess
    import sys

    frames = 5 * RING
    reader = SharedWire("race", BusTiming(1e6), str(tmp_path))
    writer = subprocess.Popen([sys.executable, "-c", _WRITER, "race", str(tmp_path),
                               str(frames)])
    seen: list[int] = []
    headers = 0
    lapped = False
    rng = random.Random(3)
    try:
        while True:
            done = writer.poll() is not None
            _, _, orders, placed, _, pending = reader._header()
            assert orders == placed + pending and pending <= 1  # as one writer left it
            headers += 1
            got = reader.read_placed()
            assert all(_consistent(r) for r in got)
            orders_read = [r.order for r in got]
            if got:  # one read: consecutive frames
                assert orders_read == list(range(orders_read[0], orders_read[0] + len(got)))
            seen += orders_read
            if done:
                break
            if got and not lapped:  # far behind once: the writer laps the reader
                lapped = True
                while reader._header()[3] < seen[-1] + RING + 2 and writer.poll() is None:
                    time.sleep(0.05)
            elif rng.random() < 0.05:
                time.sleep(rng.random() * 0.02)
    finally:
        writer.wait(timeout=120)
        reader.close()
    assert writer.returncode == 0
    assert seen == sorted(set(seen)) and seen[-1] == frames - 1  # in order, up to the last
    gaps = sum(1 for a, b in itertools.pairwise(seen) if b != a + 1)
    assert headers > 10 and gaps > 0  # the reader was lapped, and went on


def test_readers_take_no_lock_and_a_writer_that_died_at_work_is_recovered(
        tmp_path: Path) -> None:
    import fcntl
    import os
    import threading

    wire = SharedWire("locks", BusTiming(1e6), str(tmp_path))
    msg = codec.make_message("SYNC", {"seq": 1})
    wire.hand_over(tag_code("n"), msg, 1.0)
    wire.settle(2.0)
    reader = SharedWire("locks", BusTiming(1e6), str(tmp_path))  # opening takes the lock
    other = os.open(tmp_path / "wmr-wire-locks", os.O_RDWR)
    results: list[object] = []
    try:
        fcntl.flock(other, fcntl.LOCK_EX)  # a writer at work elsewhere, for ever
        thread = threading.Thread(target=lambda: results.extend(
            [reader.read_placed(), reader.look(1.5)]), daemon=True)
        thread.start()
        thread.join(timeout=60)
        assert not thread.is_alive()  # neither waited for the lock
    finally:
        fcntl.flock(other, fcntl.LOCK_UN)
        os.close(other)
    assert [p.arbitration_id for p in results[0]] == [0x080]  # type: ignore[attr-defined]
    # a writer that died at work leaves the sequence odd: readers read under the lock,
    # and the next writer makes it even again
    wire._map[8] |= 1
    assert [p.arbitration_id for p in wire.read_placed()] == [0x080]
    wire.hand_over(tag_code("n"), msg, 3.0)
    assert not wire._header()[0] & 1
    wire.settle(4.0)
    assert [p.start_s for p in wire.read_placed()] == [3.0]
    reader.close()
    wire.close()


def test_the_shared_wire_places_as_the_lock_step_wire(tmp_path: Path) -> None:
    """Frames of three nodes handed over in real-time order, the wire settled at random
    instants in between: the same frames at the same times as drivers.wire's schedule."""
    import random

    from drivers.wire import Queued, schedule

    rng = random.Random(5)
    timing = BusTiming(500e3)
    for trial in range(20):
        wire = SharedWire(f"same-{trial}", timing, str(tmp_path))
        queued, t, settled = [], 1.0, False
        for k in range(60):
            # several at one instant, but none at the instant the wire was settled at
            t += rng.choice([1e-6, 20e-6, 150e-6, 600e-6] if settled else
                            [0.0, 1e-6, 20e-6, 150e-6, 600e-6])
            settled = False
            node = rng.randrange(3)
            msg = can.Message(arbitration_id=0x100 * (node + 1) + rng.randrange(16),
                              data=bytes(rng.randrange(256) for _ in range(rng.randrange(9))),
                              is_extended_id=False)
            queued.append(Queued(f"n{node}", t, msg, k))
            wire.hand_over(tag_code(f"n{node}"), msg, t)
            if rng.random() < 0.3:
                wire.settle(t)  # nothing handed over later comes at or before t
                settled = True
        wire.settle(t + 1.0)
        got = [(p.arbitration_id, p.data, p.start_s, p.end_s, p.idle_s)
               for p in wire.read_placed()]
        want = [(f.msg.arbitration_id, bytes(f.msg.data), f.start_s, f.end_s, f.idle_s)
                for f in schedule(queued, timing=timing)]
        assert got == want, trial
        wire.close()


def test_a_waiting_node_gets_a_1_us_timer_slack() -> None:
    """A sleep until a modeled end would otherwise wake up to Linux's default 50 us late."""
    import subprocess
    import sys

    proc = Path("/proc/self/timerslack_ns")
    if not proc.exists():
        pytest.skip("no /proc/<pid>/timerslack_ns on this kernel")
    script = ("from drivers.sharedwire import tight_timer_slack; "
              "print(tight_timer_slack(), open('/proc/self/timerslack_ns').read().strip())")
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                            timeout=120, check=True)
    assert result.stdout.split() == ["True", "1000"]
