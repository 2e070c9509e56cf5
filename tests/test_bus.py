"""The bus layer: flag resolution, host-local multicast, own-frame filtering, draining."""

from __future__ import annotations

import argparse
import time
from collections.abc import Iterator
from pathlib import Path

import can
import msgpack
import pytest
from can.interfaces.udp_multicast.utils import pack_message

from drivers.bus import (
    DEFAULT_GROUP,
    HostLocalMulticastBus,
    NodeBus,
    add_bus_arguments,
    kernel_has_socketcan,
    open_bus,
    resolve_bus,
)
from drivers.errors import BusUnavailableError, ConfigError


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_bus_arguments(parser)
    return parser.parse_args(list(argv))


def test_auto_falls_back_to_host_local_multicast_without_af_can() -> None:
    if kernel_has_socketcan()[0] and Path("/sys/class/net/vcan0").exists():
        pytest.skip("this kernel has vcan0: auto picks socketcan (tested in tests/vcan)")
    choice = resolve_bus(parse())
    assert choice.interface == "udp_multicast"
    assert choice.channel == DEFAULT_GROUP
    assert choice.reason.startswith("auto:")
    assert "hop_limit" not in choice.kwargs


def test_explicit_interface_flag_wins_over_python_can_config(monkeypatch: pytest.MonkeyPatch
                                                             ) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    choice = resolve_bus(parse("-i", "udp_multicast", "--bus-kwargs", "port=45555"))
    assert (choice.interface, choice.kwargs["port"]) == ("udp_multicast", 45555)


def test_python_can_environment_is_honoured(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "wmr-test")
    choice = resolve_bus(parse())
    assert (choice.interface, choice.channel) == ("virtual", "wmr-test")
    assert "configuration" in choice.reason


def test_canrc_file_is_honoured(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / ".canrc").write_text("[default]\ninterface = virtual\nchannel = from-rc\n")
    monkeypatch.setenv("HOME", str(tmp_path))
    choice = resolve_bus(parse())
    assert (choice.interface, choice.channel) == ("virtual", "from-rc")


def test_unknown_interface_in_environment_is_a_config_error(monkeypatch: pytest.MonkeyPatch
                                                            ) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "no-such-interface")
    with pytest.raises(ConfigError, match="python-can configuration"):
        resolve_bus(parse())


@pytest.mark.parametrize("hop_limit", [1, 2, 255])
def test_nonzero_hop_limit_is_refused(hop_limit: int) -> None:
    with pytest.raises(ConfigError, match="hop_limit=0"):
        resolve_bus(parse("-i", "udp_multicast", "--bus-kwargs", f"hop_limit={hop_limit}"))


def test_zero_hop_limit_is_accepted() -> None:
    assert resolve_bus(parse("-i", "udp_multicast", "--bus-kwargs", "hop_limit=0")).kwargs == {
        "port": 43113}


def test_ipv6_group_is_refused_with_a_clear_error(bus_port: int) -> None:
    with pytest.raises(BusUnavailableError, match="host-local multicast"):
        HostLocalMulticastBus("ff15::1", bus_port)


@pytest.fixture
def nodes(bus_port: int) -> Iterator[tuple[NodeBus, NodeBus]]:
    """Nodes "a" and "b" on this test's host-local bus."""
    ns = parse("--bus-kwargs", f"port={bus_port}")
    a, _ = open_bus(ns, role="a")
    b, _ = open_bus(ns, role="b")
    try:
        yield a, b
    finally:
        a.shutdown()
        b.shutdown()


def test_nodes_hear_each_other_but_not_their_own_frames(nodes: tuple[NodeBus, NodeBus]) -> None:
    a, b = nodes
    a.send(can.Message(arbitration_id=0x080, data=b"\x07\x00", is_extended_id=False))
    got = b.recv_all(1.0)
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x080, b"\x07\x00")]
    assert a.recv_all(0.05) == []
    assert a.echoes == 1 and a.received == 0


def test_frames_are_python_cans_own_datagrams_both_ways(bus_port: int) -> None:
    ours = HostLocalMulticastBus(DEFAULT_GROUP, bus_port)
    raw = HostLocalMulticastBus(DEFAULT_GROUP, bus_port)  # read as bytes, sent as bytes
    try:
        msg = can.Message(arbitration_id=0x181, data=bytes(range(8)), is_extended_id=False,
                          channel="wmr-test", timestamp=1234.5)
        before = time.time()
        ours.send(msg)
        data = raw._multicast.recv(1.0)[0]
        assert data == pack_message(msg)
        raw._multicast.send(pack_message(msg), None)
        got = ours.recv(1.0)
        assert got is not None and got.equals(msg, timestamp_delta=None)
        # the kernel's receive time, on the wall clock
        assert before <= got.timestamp <= time.time()
    finally:
        ours.shutdown()
        raw.shutdown()


def test_datagrams_that_are_not_frames_are_counted_and_skipped(bus_port: int) -> None:
    bus = HostLocalMulticastBus(DEFAULT_GROUP, bus_port)
    rogue = HostLocalMulticastBus(DEFAULT_GROUP, bus_port)
    try:
        junk = [b"", b"\x00\x01\x02", b"not msgpack \xc1", msgpack.packb(7),
                msgpack.packb({"arbitration_id": 1, "bogus": 2}),
                msgpack.packb({"arbitration_id": -5, "data": b""})]
        for datagram in junk:
            rogue._multicast.send(datagram, None)
        rogue.send(can.Message(arbitration_id=0x0C0, data=b"\x01", is_extended_id=False))
        got = bus.recv(1.0)
        assert got is not None and got.arbitration_id == 0x0C0
        assert bus.undecodable == len(junk)
        assert bus.recv(0.0) is None
    finally:
        bus.shutdown()
        rogue.shutdown()


def test_own_echoes_neither_end_a_drain_nor_a_wait_early(nodes: tuple[NodeBus, NodeBus]) -> None:
    a, b = nodes
    for i in range(3):  # a's own frames first in its socket, then b's
        a.send(can.Message(arbitration_id=0x200 + i, data=b"", is_extended_id=False))
    b.send(can.Message(arbitration_id=0x181, data=b"\x05", is_extended_id=False))
    time.sleep(0.05)
    assert [m.arbitration_id for m in a.recv_all(0.0)] == [0x181]
    assert a.echoes == 3
    a.send(can.Message(arbitration_id=0x203, data=b"", is_extended_id=False))
    assert a.recv_all(0.1) == []  # only an echo came: the wait runs out, empty
    assert a.echoes == 4


def test_recv_all_drains_every_queued_frame(nodes: tuple[NodeBus, NodeBus]) -> None:
    a, b = nodes
    for i in range(50):
        a.send(can.Message(arbitration_id=0x181, data=bytes([i] * 8), is_extended_id=False))
    time.sleep(0.05)
    got = b.recv_all(0.5)
    assert [m.data[0] for m in got] == list(range(50))


def test_distinct_ports_are_separate_buses(bus_port: int) -> None:
    a, _ = open_bus(parse("--bus-kwargs", f"port={bus_port}"), role="a")
    b, _ = open_bus(parse("--bus-kwargs", f"port={bus_port + 1}"), role="b")
    try:
        a.send(can.Message(arbitration_id=0x080, data=b"\x01\x00", is_extended_id=False))
        assert b.recv_all(0.1) == []
    finally:
        a.shutdown()
        b.shutdown()


def test_shutdown_twice_is_safe(bus_port: int) -> None:
    a, _ = open_bus(parse("--bus-kwargs", f"port={bus_port}"), role="a")
    a.shutdown()
    a.shutdown()


def test_missing_socketcan_channel_says_how_to_create_it() -> None:
    from drivers.bus import BusChoice, open_can_bus
    with pytest.raises(BusUnavailableError, match="ip link add dev vcan9 type vcan"):
        open_can_bus(BusChoice("socketcan", "vcan9", {}, "test"))


def test_a_batch_read_applies_the_bus_filters_and_recv_keeps_the_order(bus_port: int) -> None:
    filtered = HostLocalMulticastBus(DEFAULT_GROUP, bus_port, can_filters=[
        {"can_id": 0x180, "can_mask": 0x7F0, "extended": False}])
    peer = HostLocalMulticastBus(DEFAULT_GROUP, bus_port)
    try:
        for i, frame_id in enumerate((0x181, 0x201, 0x182, 0x183, 0x301, 0x184)):
            peer.send(can.Message(arbitration_id=frame_id, data=bytes([i]),
                                  is_extended_id=False))
        time.sleep(0.05)
        # recv reads the whole queue at once and hands the rest out one by one, in order
        first = filtered.recv(0.5)
        assert first is not None and first.arbitration_id == 0x181
        peer.send(can.Message(arbitration_id=0x185, data=b"\x09", is_extended_id=False))
        time.sleep(0.05)
        rest = filtered.recv_batch(0.0)
        assert [m.arbitration_id for m in rest] == [0x182, 0x183, 0x184, 0x185]
        assert filtered.recv_batch(0.05) == []
        assert filtered.recv(0.0) is None
    finally:
        filtered.shutdown()
        peer.shutdown()


def test_recv_batch_waits_for_the_first_frame_then_takes_what_is_queued(bus_port: int) -> None:
    bus = HostLocalMulticastBus(DEFAULT_GROUP, bus_port)
    peer = HostLocalMulticastBus(DEFAULT_GROUP, bus_port)
    try:
        start = time.perf_counter()
        assert bus.recv_batch(0.05) == []
        assert time.perf_counter() - start >= 0.05
        peer.send(can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=False))
        peer.send(can.Message(arbitration_id=0x182, data=b"\x02", is_extended_id=False))
        got = bus.recv_batch(None)  # the first one ends the wait
        while len(got) < 2:  # the second may not be queued yet at that moment
            got += bus.recv_batch(1.0)
        assert [m.arbitration_id for m in got] == [0x181, 0x182]
        assert all(m.timestamp > 0 for m in got)
    finally:
        bus.shutdown()
        peer.shutdown()


def test_node_bus_on_another_interface_drains_frame_by_frame() -> None:
    # python-can's virtual bus has no batch read: NodeBus falls back to recv per frame
    channel = f"wmr-test-{time.monotonic_ns()}"
    a = NodeBus(can.Bus(interface="virtual", channel=channel), "a")
    b = NodeBus(can.Bus(interface="virtual", channel=channel), "b")
    try:
        for i in range(3):
            a.send(can.Message(arbitration_id=0x181 + i, data=b"", is_extended_id=False))
        assert [m.arbitration_id for m in b.recv_all(0.5)] == [0x181, 0x182, 0x183]
        assert b.received == 3
        assert b.recv_all(0.01) == []
    finally:
        a.shutdown()
        b.shutdown()
