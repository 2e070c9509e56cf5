"""The ``cia402`` host side (:class:`drivers.backends.cia402.Cia402Drives`) against drives.

Two kinds of drive, each on a real python-can bus: canopen's own ``LocalNode`` built from
the shipped EDS (an SDO server, NMT slave, heartbeat and EMCY producer, but no PDOs and no
state machine) on a ``virtual`` bus, for the SDO set-up, its refusals, EMCY names and
heartbeat loss; and the back-end's emulated drives (``wmr-plant --drives cia402``, real
time, host-local ``udp_multicast``) for the state machine.
"""

from __future__ import annotations

import itertools
import struct
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import canopen
import pytest
from canopen.sdo import SdoAbortedError

from drivers.backends import make_driver
from drivers.backends.cia402 import Cia402Drives, Cia402Settings
from drivers.backends.cia402.objects import State
from drivers.backends.cia402.settings import SHIPPED_EDS
from drivers.bus import DEFAULT_GROUP, HostLocalMulticastBus
from drivers.errors import ConfigError, DriverFaultError, WatchdogError
from drivers.protocol import EstopReason
from drivers.robot import DEFAULT_ROBOT_FILE, RobotDescription, load_robot
from tests.conftest import interrupt_and_wait

PERIOD_S = 0.005
#: a bound against a hang, never a timing assertion [s]
HANG_S = 20.0
_channels = itertools.count()


class BareDrives:
    """canopen LocalNodes from the shipped EDS on a ``virtual`` bus: they answer SDO and
    NMT and send heartbeats, and show 0x6061 = what 0x6060 was set to, unless refused."""

    def __init__(self, channel: str, nodes: tuple[int, ...] = (1, 2)) -> None:
        self.network = canopen.Network()
        self.network.connect(interface="virtual", channel=channel)
        #: (node, index, subindex) -> the SDO abort code a write of it gets
        self.refuse: dict[tuple[int, int, int], int] = {}
        self.follow_mode = True
        self.nodes = {n: self.network.create_node(n, str(SHIPPED_EDS)) for n in nodes}
        for node in self.nodes.values():
            node.add_write_callback(self._writer(node))
            node.nmt.state = "PRE-OPERATIONAL"
            node.nmt.start_heartbeat(50)

    def _writer(self, node: canopen.LocalNode) -> Callable[..., None]:
        def on_write(index: int, subindex: int, od: Any, data: bytes) -> None:
            code = self.refuse.get((node.id, index, subindex))
            if code is not None:
                raise SdoAbortedError(code)
            if index in (0x6060, 0x6860) and self.follow_mode:
                node.sdo[index + 1].raw = data[0]
        return on_write

    def close(self) -> None:
        for node in self.nodes.values():
            node.nmt.stop_heartbeat()
        self.network.disconnect()


class Host:
    """The back-end's host side on a bus of its own, pumped by the test."""

    def __init__(self, bus: can.BusABC, description: RobotDescription | None = None) -> None:
        self.bus = bus
        self.events: list[tuple[str, str, str]] = []
        #: every frame the host sent
        self.sent: list[can.Message] = []
        self.driver = make_driver(
            "cia402", self._send, description or RobotDescription(), period_s=PERIOD_S,
            events=lambda level, name, text: self.events.append((level, name, text)))
        assert isinstance(self.driver, Cia402Drives)
        self.drives: Cia402Drives = self.driver
        self.k = 0

    def _send(self, msg: can.Message) -> None:
        self.sent.append(msg)
        self.bus.send(msg)

    def controlwords_by_sdo(self, node: int, controlword: int = 0x6040) -> list[int]:
        """The ``controlword`` (axis A's 0x6040, or axis B's 0x6840) values the host wrote to
        ``node`` by SDO (expedited downloads)."""
        out = []
        for msg in self.sent:
            if msg.arbitration_id == 0x600 + node and msg.data[0] == 0x2B:
                index, _, value = struct.unpack_from("<HBH", msg.data, 1)
                if index == controlword:
                    out.append(value)
        return out

    def cycle(self, torque: tuple[float, float] | None) -> None:
        """One control cycle as the controller's: SYNC, the samples, the torques (None: no
        command, as a stalled host)."""
        self.driver.begin_cycle(self.k)
        sync = self.driver.sync_frame(self.k)
        assert sync is not None
        self.driver.send_sync(self.k, sync)
        deadline = time.monotonic() + HANG_S
        while not self.driver.samples_complete():
            assert time.monotonic() < deadline, f"no TPDOs for cycle {self.k}"
            self.pump(0.001)
        if torque is not None:
            self.driver.command(*torque)
        self.k += 1
        self.pump(PERIOD_S)

    def pump(self, duration_s: float) -> None:
        end = time.perf_counter() + duration_s
        while True:
            msg = self.bus.recv(max(0.0, end - time.perf_counter()))
            if msg is not None and msg.arbitration_id in self.driver.accepted_ids:
                self.driver.handle(msg)
            if msg is None and time.perf_counter() >= end:
                return

    def wait(self, condition: Callable[[], bool], what: str) -> None:
        deadline = time.monotonic() + HANG_S
        while not condition():
            assert time.monotonic() < deadline, what
            self.pump(0.01)


@pytest.fixture
def bare() -> Iterator[tuple[BareDrives, Host]]:
    channel = f"cia402-host-{next(_channels)}"
    drives = BareDrives(channel)
    bus = can.Bus(interface="virtual", channel=channel)
    host = Host(bus)
    try:
        host.wait(host.driver.present, "no heartbeat from the LocalNodes")
        yield drives, host
    finally:
        host.driver.disarm()
        bus.shutdown()
        drives.close()


def test_the_setup_maps_the_layout_sets_the_mode_and_starts_the_nodes(
        bare: tuple[BareDrives, Host]) -> None:
    drives, host = bare
    # a LocalNode has no state machine: the set-up goes through, then the statusword it reads
    # back stays 0
    with pytest.raises(DriverFaultError, match=r"^CiA 402 node 1 \(left\) did not reach "
                       r"Operation enabled within 0\.3 s \(node 1 \(left\): Not ready to "
                       r"switch on, EMCY none\)$"):
        host.driver.arm(host.pump, timeout_s=0.3)
    for node_id, node in drives.nodes.items():
        sdo = node.sdo
        assert node.nmt.state == "OPERATIONAL"
        assert sdo[0x1006].raw == round(PERIOD_S * 1e6)
        assert sdo[0x1019].raw == Cia402Settings().sync_counter == 240
        assert sdo[0x1017].raw == Cia402Settings().heartbeat_ms
        assert sdo[0x6060].raw == 10
        # RPDO1: controlword, target torque; synchronous; the watchdog as its event timer
        assert sdo[0x1400][1].raw == 0x200 + node_id
        assert sdo[0x1400][2].raw == 1
        assert sdo[0x1400][5].raw == round(Cia402Settings().rpdo_watchdog_s * 1e3)
        assert [sdo[0x1600][i].raw for i in range(sdo[0x1600][0].raw + 1)] == [
            2, 0x60400010, 0x60710010]
        # TPDO1: statusword, torque actual; TPDO2: position, velocity actual; on every SYNC
        assert sdo[0x1800][1].raw == 0x180 + node_id and sdo[0x1801][1].raw == 0x280 + node_id
        assert sdo[0x1800][2].raw == sdo[0x1801][2].raw == 1
        assert [sdo[0x1A00][i].raw for i in (0, 1, 2)] == [2, 0x60410010, 0x60770010]
        assert [sdo[0x1A01][i].raw for i in (0, 1, 2)] == [2, 0x60640020, 0x606C0020]
        # the PDOs of the layout's other axis are invalid (COB-ID bit 31)
        for comm in (0x1401, 0x1402, 0x1403, 0x1802, 0x1803):
            assert sdo[comm][1].raw & 0x80000000, hex(comm)
    assert [axis.rated_mNm for axis in host.drives.axes] == [
        drives.nodes[1].sdo[0x6076].raw] * 2


@pytest.mark.parametrize("refused, text", [
    ((1, 0x6060, 0), ("CiA 402 node 1 (left) refuses 0x6060 Modes of operation = 10: SDO "
     "abort 0x06090030 (Value range of parameter exceeded)")),
    ((2, 0x1A01, 1), ("CiA 402 node 2 (right) refuses 0x1a01 sub 1 (TPDO mapping parameter 2: "
     "Application object 1) = 0x60640020: SDO abort 0x06040041 (Object cannot be mapped to the "
     "PDO)")),
])
def test_a_refused_setting_is_one_line_naming_the_object_and_the_abort(
        bare: tuple[BareDrives, Host], refused: tuple[int, int, int], text: str) -> None:
    drives, host = bare
    drives.refuse[refused] = 0x06090030 if refused[1] == 0x6060 else 0x06040041
    with pytest.raises(ConfigError) as raised:
        host.driver.arm(host.pump, timeout_s=0.3)
    assert str(raised.value) == text
    assert not host.driver.armed


def test_a_drive_that_does_not_show_the_mode_is_refused(bare: tuple[BareDrives, Host]) -> None:
    drives, host = bare
    drives.follow_mode = False
    drives.nodes[1].sdo[0x6061].raw = 0  # e.g. a drive still in another mode
    with pytest.raises(ConfigError, match=r"^CiA 402 node 1 \(left\) does not take mode 10 "
                       r"\(cyclic synchronous torque\): 0x6061 Modes of operation display reads 0 "
                       r"after 0x6060 Modes of operation = 10$"):
        host.driver.arm(host.pump, timeout_s=0.3)


@pytest.mark.parametrize("index, sub, value, text", [
    (0x1000, 0, 0x00020191, (r"is not a CiA 402 drive: 0x1000 Device type reads 0x00020191 "
     r"\(profile 401\)")),
    (0x1018, 2, 0x1234, (r"is not the drive of the EDS .*cia402\.eds: 0x1018 sub 2 \(Identity "
     r"object: Product code\) reads 0x00001234, the EDS says 0x00000402")),
])
def test_a_drive_that_is_not_the_one_of_the_eds_is_refused(
        bare: tuple[BareDrives, Host], index: int, sub: int, value: int, text: str) -> None:
    drives, host = bare
    variable = drives.nodes[2].sdo[index] if not sub else drives.nodes[2].sdo[index][sub]
    variable.raw = value
    with pytest.raises(ConfigError, match=rf"^CiA 402 node 2 \(right\) {text}$"):
        host.driver.arm(host.pump, timeout_s=0.3)


def test_emcy_errors_are_named_in_events_and_faults_and_reset_clears_them(
        bare: tuple[BareDrives, Host]) -> None:
    drives, host = bare
    drives.nodes[1].emcy.send(0x8100, 0x11)
    drives.nodes[2].emcy.send(0x2310, 0x03)
    host.wait(lambda: len(host.driver.fault_names()) == 2, "the EMCYs never arrived")
    assert host.driver.fault_names() == ["left: WATCHDOG (communication, EMCY 0x8100)",
                                         "right: continuous over-current (EMCY 0x2310)"]
    assert ("ERROR", "emcy", "node 1 (left): EMCY 0x8100 communication (error register 0x11)"
            ) in host.events
    drives.nodes[2].emcy.reset()
    host.wait(lambda: len(host.driver.fault_names()) == 1, "the error reset never arrived")
    assert ("INFO", "emcy", "node 2 (right): EMCY error reset") in host.events


def test_a_silent_node_is_a_lost_heartbeat(bare: tuple[BareDrives, Host]) -> None:
    drives, host = bare
    host.pump(0.2)
    assert host.driver.fault(time.perf_counter(), 0.5) is None
    drives.nodes[2].nmt.stop_heartbeat()
    host.pump(0.3)
    fault = host.driver.fault(time.perf_counter(), 0.25)
    assert fault is not None and isinstance(fault.error, WatchdogError)
    assert fault.estop is EstopReason.HEARTBEAT_LOST
    assert str(fault.error).startswith("lost the heartbeat of CiA 402 node 2 (right) for ")


def test_frames_of_the_wrong_length_are_rejected_and_named() -> None:
    drives = Cia402Drives(lambda msg: None, RobotDescription())
    assert not drives.handle(can.Message(arbitration_id=0x281, data=bytes(4),
                                         is_extended_id=False))
    assert drives.last_rejection == (
        "wrong_dlc", 0x281, ("Frame 0x281 (motion of node 1 (left)) has 4 data bytes, "
        "expected 8."))
    assert not drives.handle(can.Message(arbitration_id=0x183, data=bytes(4),
                                         is_extended_id=False))
    assert drives.rejected == {"wrong_dlc": 1, "unknown_id": 1}


@pytest.fixture
def emulated(request: pytest.FixtureRequest, tmp_path: Path, bus_port: int) -> Iterator[Host]:
    """The plant's emulated CiA 402 drives (``wmr-plant --drives cia402``, real time) and the
    host side on one host-local bus; ``[drives.cia402]`` lines from the test's parameter."""
    table = getattr(request, "param", "")
    robot = tmp_path / "robot.toml"
    text = DEFAULT_ROBOT_FILE.read_text().replace("rpdo_watchdog_s = 0.1 ",
                                                  "rpdo_watchdog_s = 0.3 ")
    if table:  # the test's keys replace the defaults
        lines = [line for line in text.splitlines()
                 if line.split(" = ")[0] not in {row.split(" = ")[0]
                                                 for row in table.splitlines()}]
        text = "\n".join(lines).replace("[drives.cia402]", f"[drives.cia402]\n{table}")
    robot.write_text(text)
    plant = subprocess.Popen(
        [sys.executable, "-m", "plant_emulator", "--drives", "cia402", "--rate",
         str(1 / PERIOD_S), "--robot", str(robot), "--bus-kwargs", f"port={bus_port}",
         "--out", str(tmp_path / "plant")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    host = Host(HostLocalMulticastBus(DEFAULT_GROUP, port=bus_port), load_robot(robot))
    try:
        host.wait(host.driver.present, "no heartbeat from the emulated drives")
        yield host
    finally:
        host.driver.disarm()
        host.bus.shutdown()
        stderr = interrupt_and_wait(plant, HANG_S)
        assert plant.returncode == 0, stderr


def test_arm_walks_the_state_machine_by_sdo_without_a_sync(emulated: Host) -> None:
    host = emulated
    host.driver.arm(host.pump, timeout_s=HANG_S)
    assert [msg for msg in host.sent if msg.arbitration_id == 0x080] == []
    for node in (1, 2):  # shutdown, switch on, enable operation
        assert host.controlwords_by_sdo(node) == [0x06, 0x07, 0x0F]
    for _ in range(5):
        host.cycle((0.2, 0.2))
    # SYNC k carries the counter k mod 0x1019 + 1
    assert [bytes(msg.data) for msg in host.sent if msg.arbitration_id == 0x080] == [
        bytes((k + 1,)) for k in range(5)]
    assert [axis.state for axis in host.drives.axes] == [State.OPERATION_ENABLED] * 2
    left, right = host.drives.axes
    assert left.torque_permille > 0 > right.torque_permille  # the right motor is mirrored
    # disarm: shutdown in the RPDO, and a SYNC that applies it
    host.driver.disarm()
    host.wait(lambda: all(axis.state is State.READY_TO_SWITCH_ON for axis in host.drives.axes),
              "the drives did not shut down")


def test_a_watchdog_fault_is_named_and_the_next_arm_resets_it(emulated: Host) -> None:
    host = emulated
    host.driver.arm(host.pump, timeout_s=HANG_S)
    host.cycle((0.1, 0.1))
    deadline = time.monotonic() + HANG_S
    while host.driver.fault(time.perf_counter(), HANG_S) is None:  # SYNCs, no RPDOs
        assert time.monotonic() < deadline, "the drives' watchdog never fired"
        host.cycle(None)
    fault = host.driver.fault(time.perf_counter(), HANG_S)
    assert fault is not None and isinstance(fault.error, DriverFaultError)
    assert str(fault.error).startswith("CiA 402 fault: node 1 (left): Fault, EMCY 0x8250 "
                                       "RPDO timeout")
    assert "left: WATCHDOG (RPDO timeout, EMCY 0x8250)" in host.driver.fault_names()
    assert any(name == "emcy" and "EMCY 0x8250 RPDO timeout" in text
               for _, name, text in host.events)
    host.driver.disarm()
    before = len(host.controlwords_by_sdo(1))
    host.driver.arm(host.pump, timeout_s=HANG_S)
    # fault reset on a rising bit 7, then shutdown, switch on, enable operation
    assert host.controlwords_by_sdo(1)[before:] == [0x80, 0x06, 0x07, 0x0F]
    host.cycle((0.0, 0.0))
    assert host.driver.fault(time.perf_counter(), HANG_S) is None
    assert host.driver.fault_names() == []


@pytest.mark.parametrize("emulated", ["sync_counter = 0"], indirect=True)
def test_an_estop_is_a_quick_stop_reported_until_the_next_arm(emulated: Host) -> None:
    """(With SYNC without a counter, DLC 0.)"""
    host = emulated
    host.driver.arm(host.pump, timeout_s=HANG_S)
    for _ in range(20):
        host.cycle((0.5, 0.5))
    assert host.driver.disarm(estop=EstopReason.SENSOR_WATCHDOG)
    host.wait(lambda: host.driver.fault(time.perf_counter(), HANG_S) is not None,
              "the drives never showed the quick stop")
    fault = host.driver.fault(time.perf_counter(), HANG_S)
    assert fault is not None
    assert str(fault.error).startswith("CiA 402 quick stop (SENSOR_WATCHDOG): node 1 (left): ")
    rpdos = [msg for msg in host.sent if msg.arbitration_id == 0x201]
    assert struct.unpack_from("<H", rpdos[-1].data)[0] == 0x02  # quick stop, kept
    host.driver.arm(host.pump, timeout_s=HANG_S)
    host.cycle((0.0, 0.0))
    assert host.driver.armed and host.driver.fault(time.perf_counter(), HANG_S) is None
    assert {bytes(msg.data) for msg in host.sent if msg.arbitration_id == 0x080} == {b""}


@pytest.mark.parametrize("emulated", ['node_ids = [7, 7]\nlayout = "dual_axis"'],
                         indirect=True)
def test_a_dual_axis_node_drives_both_wheels(emulated: Host) -> None:
    host = emulated
    assert [node.node for node in host.drives.nodes] == [7]
    host.driver.arm(host.pump, timeout_s=HANG_S)
    for controlword in (0x6040, 0x6840):  # axis A, then axis B
        assert host.controlwords_by_sdo(7, controlword) == [0x06, 0x07, 0x0F]
    for _ in range(20):
        host.cycle((0.5, 0.5))
    # axis A in RPDO1 and TPDO1/2, axis B (the right wheel) in RPDO2 and TPDO3/4
    assert {msg.arbitration_id for msg in host.sent if 0x200 <= msg.arbitration_id < 0x600
            } == {0x207, 0x307}
    left, right = host.drives.axes
    assert (left.state, right.state) == (State.OPERATION_ENABLED, State.OPERATION_ENABLED)
    assert left.torque_permille > 0 > right.torque_permille
    samples = host.driver.wheel_samples()
    assert all(sample is not None and sample.rate_rad_s > 0.0 for sample in samples), samples
