"""A real CiA 402 exchange, captured by python-can and decoded by canopen's own decoders.

The host side (:class:`~drivers.backends.cia402.host.Cia402Drives`, pumped here as the
controller pumps it) sets up and drives the emulated drives (``wmr-plant --drives cia402``,
nodes 1 and 2) over a host-local bus, real time; then it stops commanding, and the drives'
watchdogs fire. A third party, python-can's :class:`can.Logger` fed by a
:class:`can.Notifier` on the same bus, writes a BLF file, read back with
:class:`can.LogReader`. The capture is then decoded with canopen, without our codec:

* SYNC's counter (CiA 301, 0x1019) numbering the cycles; NMT commands by canopen's
  ``NMT_COMMANDS``, boot-up and heartbeats by a ``RemoteNode``'s
  NMT master (``on_heartbeat``), EMCYs by its EMCY consumer (``EmcyError``);
* SDO: every request replayed, in order, into a ``LocalNode`` of the shipped EDS (canopen's
  SDO server), which must answer each download as the emulated drive did; the values the
  host uploaded are decoded with the EDS's types;
* PDOs: the replayed node's ``RPDO``/``TPDO`` ``Map`` objects, read from what the host wrote
  (0x1400.., 0x1600.., 0x1800.., 0x1A00..), decode every PDO frame of the capture, and the
  values are held against what the host sent (torques, at the wheel) and made of what it
  received (wheel angles and rates), with the units the host read by SDO.

cantools cannot load an EDS (it reads DBC, KCD, SYM, ARXML and CDD files), so the PDOs are
checked with cantools through messages built from canopen's maps: cantools' decoding of each
PDO frame must equal canopen's. Behaviour only: no timing is asserted.
"""

from __future__ import annotations

import math
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import can
import canopen
import cantools
import pytest
from canopen.emcy import EmcyError
from canopen.nmt import NMT_COMMANDS, NMT_STATES
from canopen.objectdictionary import SIGNED_TYPES
from canopen.sdo import constants as sdo

from drivers.backends import make_driver
from drivers.backends.cia402 import codec, objects
from drivers.backends.cia402.host import WATCHDOG_EMCY, Cia402Drives
from drivers.backends.cia402.settings import SHIPPED_EDS
from drivers.bus import DEFAULT_GROUP, HostLocalMulticastBus
from drivers.motor import WheelSample
from drivers.robot import DEFAULT_ROBOT_FILE, RobotDescription, load_robot
from tests.conftest import free_port, interrupt_and_wait, without_python_can_config

pytestmark = pytest.mark.slow

NODES = (1, 2)
RATE_HZ = 100.0
PERIOD_S = 1.0 / RATE_HZ
#: cycles commanded, and their torques (left, right) [N m]: both signs, several values
CYCLES = 150
TORQUES = [(0.4 * math.sin(2 * math.pi * k / 60), -0.3 * math.cos(2 * math.pi * k / 45))
           for k in range(CYCLES)]
#: the drives' RPDO watchdog in this exchange [s]: wide enough for a loaded machine's
#: stalls while commanding (the default 0.1 s is checked by the conformance suite)
RPDO_WATCHDOG_S = 0.5
#: a bound against a hang, never a timing assertion [s]
HANG_S = 20.0


@dataclass
class Exchange:
    """What the host did and saw, and the capture of the bus."""

    capture: Path
    description: RobotDescription
    #: every frame the host sent, in order
    sent: list[can.Message] = field(default_factory=list)
    #: per commanded cycle: the torques as sent at the wheel [N m], and their RPDOs
    commands: list[tuple[tuple[float, float], list[can.Message]]] = field(default_factory=list)
    #: per commanded cycle: the wheel samples, and the motion TPDO each was made of
    samples: list[tuple[tuple[WheelSample, WheelSample], tuple[bytes, bytes]]] = field(
        default_factory=list)
    #: the host's fault names once the drives' watchdogs fired
    fault_names: list[str] = field(default_factory=list)

    def frames(self) -> list[can.Message]:
        """The capture, read back."""
        return list(can.LogReader(str(self.capture)))


def _robot(folder: Path) -> Path:
    text = DEFAULT_ROBOT_FILE.read_text()
    old = "\nrpdo_watchdog_s = 0.1 "
    assert old in text  # in [drives.cia402]
    path = folder / "robot.toml"
    path.write_text(text.replace(old, f"\nrpdo_watchdog_s = {RPDO_WATCHDOG_S} "))
    return path


def _exchange(folder: Path, port: int) -> Exchange:
    robot = _robot(folder)
    result = Exchange(folder / "capture.blf", load_robot(robot))
    listener = HostLocalMulticastBus(DEFAULT_GROUP, port=port)
    logger = can.Logger(str(result.capture))
    notifier = can.Notifier(listener, [logger])
    bus = HostLocalMulticastBus(DEFAULT_GROUP, port=port)
    plant = subprocess.Popen(
        [sys.executable, "-m", "plant_emulator", "--drives", "cia402", "--rate", str(RATE_HZ),
         "--robot", str(robot), "--bus-kwargs", f"port={port}", "--out", str(folder / "plant")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def send(msg: can.Message) -> None:
        result.sent.append(msg)
        bus.send(msg)

    driver = make_driver("cia402", send, result.description, period_s=PERIOD_S)
    assert isinstance(driver, Cia402Drives)
    motion: dict[int, bytes] = {}

    def pump(duration_s: float) -> None:
        end = time.perf_counter() + duration_s
        while True:
            msg = bus.recv(max(0.0, end - time.perf_counter()))
            if msg is not None and msg.arbitration_id in driver.accepted_ids:
                driver.handle(msg)
                motion[msg.arbitration_id] = bytes(msg.data)
            if msg is None and time.perf_counter() >= end:
                return

    def cycle(k: int) -> None:
        driver.begin_cycle(k)
        driver.send_sync(k, driver.sync_frame(k))
        deadline = time.perf_counter() + HANG_S
        while not driver.samples_complete() and time.perf_counter() < deadline:
            pump(0.001)

    try:
        deadline = time.monotonic() + HANG_S
        while not driver.present():
            assert time.monotonic() < deadline, f"no heartbeat from {driver.missing()}"
            pump(0.05)
        driver.arm(pump, timeout_s=HANG_S)
        motion_ids = [codec.tpdo_id(2, node) for node in NODES]
        for k, torques in enumerate(TORQUES):
            cycle(k)
            left, right = driver.wheel_samples()
            assert left is not None and right is not None, f"no samples in cycle {k}"
            result.samples.append(((left, right), (motion[motion_ids[0]],
                                                   motion[motion_ids[1]])))
            before = len(result.sent)
            sent = driver.command(*torques)
            result.commands.append((sent, result.sent[before:]))
            pump(PERIOD_S)
        k = CYCLES
        deadline = time.monotonic() + HANG_S
        while driver.fault(time.perf_counter(), HANG_S) is None:  # no commands: watchdogs
            assert time.monotonic() < deadline, "the drives' watchdogs never fired"
            cycle(k)
            pump(PERIOD_S)
            k += 1
        result.fault_names = driver.fault_names()
        driver.disarm()
        pump(0.2)
    finally:
        stderr = interrupt_and_wait(plant, HANG_S)
        bus.shutdown()
        time.sleep(0.2)  # the listener's last datagrams
        notifier.stop()  # and the logger: the BLF file is complete
        listener.shutdown()
    assert plant.returncode == 0, stderr
    return result


@pytest.fixture(scope="module")
def exchange(tmp_path_factory: pytest.TempPathFactory) -> Exchange:
    """One exchange shared by the tests of this module."""
    folder = tmp_path_factory.mktemp("cia402-capture")
    with pytest.MonkeyPatch.context() as patch:  # the autouse fixture's, for a module fixture
        without_python_can_config(patch, tmp_path_factory)
        return _exchange(folder, free_port())


@dataclass
class Replayed:
    """The host's SDO requests replayed into canopen ``LocalNode`` s of the shipped EDS, and
    their PDO maps read from what the host wrote."""

    nodes: dict[int, canopen.LocalNode]
    network: canopen.Network
    #: per node: (request, the emulated drive's response, the replayed node's response)
    transfers: dict[int, list[tuple[bytes, bytes, bytes]]]
    #: per node: its enabled PDO maps (``Map.read`` from the replayed node's dictionary)
    maps: dict[int, list[canopen.pdo.PdoMap]] = field(default_factory=dict)
    _sink: list[tuple[int, dict[int, int]]] = field(default_factory=list)

    def read_maps(self) -> None:
        """Read every PDO map of each node (canopen's ``PdoBase.read``) and subscribe them."""
        for node_id, node in self.nodes.items():
            node.rpdo.read(from_od=False)
            node.tpdo.read(from_od=False)
            self.maps[node_id] = [m for pdo in (node.rpdo, node.tpdo)
                                  for m in pdo.map.values() if m.enabled]
            for pdo_map in self.maps[node_id]:
                pdo_map.add_callback(self._received)

    def _received(self, pdo_map: canopen.pdo.PdoMap) -> None:
        self._sink.append((pdo_map.cob_id, {var.index: var.raw for var in pdo_map.map}))

    def decode(self, frames: list[can.Message]) -> list[tuple[int, dict[int, int]]]:
        """Each PDO frame of ``frames``, decoded by the map canopen's network dispatches it
        to: (COB-ID, {index: value})."""
        ids = {m.cob_id for maps in self.maps.values() for m in maps}
        self._sink = []
        for msg in frames:
            if msg.arbitration_id in ids:
                self.network.notify(msg.arbitration_id, msg.data, msg.timestamp)
        return self._sink

    def values(self, node: int, kind: int, index: int, subindex: int = 0) -> list[int]:
        """The values of ``index``:``subindex`` the host wrote to (``kind``
        ``REQUEST_DOWNLOAD``) or read from (``REQUEST_UPLOAD``) ``node``, in order, decoded
        with the EDS's type."""
        variable = self.nodes[node].object_dictionary.get_variable(index, subindex)
        assert variable is not None
        out = []
        for request, theirs, _ in self.transfers[node]:
            command, at, sub = sdo.SDO_STRUCT.unpack_from(request)
            if command & 0xE0 != kind or (at, sub) != (index, subindex):
                continue
            data = request if kind == sdo.REQUEST_DOWNLOAD else theirs
            command = data[0]
            assert command & sdo.EXPEDITED, data.hex()
            size = 4 - ((command >> 2) & 0x3) if command & sdo.SIZE_SPECIFIED else 4
            out.append(variable.decode_raw(data[4:4 + size]))
        return out

    def read(self, node: int, index: int, subindex: int = 0) -> int:
        """The value the host last read from ``node``'s ``index``:``subindex``."""
        values = self.values(node, sdo.REQUEST_UPLOAD, index, subindex)
        assert values, f"the host never read {index:#06x} sub {subindex} from node {node}"
        return values[-1]


@pytest.fixture(scope="module")
def replayed(exchange: Exchange) -> Iterator[Replayed]:
    """Every SDO request of the capture, in order, into a fresh ``LocalNode`` per node."""
    channel = f"cia402-replay-{uuid.uuid4()}"
    bus = can.Bus(interface="virtual", channel=channel)
    answers = can.Bus(interface="virtual", channel=channel)
    network = canopen.Network(bus)
    nodes = {node: network.create_node(node, str(SHIPPED_EDS)) for node in NODES}
    assert all(isinstance(node, canopen.LocalNode) for node in nodes.values())
    transfers: dict[int, list[tuple[bytes, bytes, bytes]]] = {node: [] for node in NODES}
    answered = dict.fromkeys(NODES, 0)
    try:
        for msg in exchange.frames():
            for node in NODES:
                if msg.arbitration_id == codec.sdo_rx_id(node):
                    network.notify(msg.arbitration_id, msg.data, msg.timestamp)
                    answer = answers.recv(5.0)
                    while answer is not None and answer.arbitration_id != codec.sdo_tx_id(node):
                        answer = answers.recv(5.0)  # the replayed node's heartbeats
                    assert answer is not None, "the replayed SDO server did not answer"
                    transfers[node].append((bytes(msg.data), b"", bytes(answer.data)))
                elif msg.arbitration_id == codec.sdo_tx_id(node):
                    # SDO is one transfer at a time: this answers the oldest unanswered one
                    request, _, mine = transfers[node][answered[node]]
                    transfers[node][answered[node]] = (request, bytes(msg.data), mine)
                    answered[node] += 1
        for node in nodes.values():
            node.nmt.stop_heartbeat()  # started by the replayed 0x1017 write
        result = Replayed(nodes, network, transfers)
        result.read_maps()
        yield result
    finally:
        for node in nodes.values():
            node.nmt.stop_heartbeat()
        bus.shutdown()
        answers.shutdown()


def _only(frames: list[can.Message], ids: set[int]) -> list[tuple[int, bytes]]:
    return [(msg.arbitration_id, bytes(msg.data)) for msg in frames if msg.arbitration_id in ids]


def test_the_capture_reads_back_every_frame_the_host_sent_in_order(
        exchange: Exchange) -> None:
    frames = exchange.frames()
    assert frames and not any(msg.is_extended_id or msg.is_remote_frame for msg in frames)
    ids = {msg.arbitration_id for msg in exchange.sent}
    assert _only(frames, ids) == [(msg.arbitration_id, bytes(msg.data))
                                  for msg in exchange.sent]
    captured = {(msg.arbitration_id, bytes(msg.data)) for msg in frames}
    motion_ids = [codec.tpdo_id(2, node) for node in NODES]
    for _, data in exchange.samples:
        assert {(motion_ids[0], data[0]), (motion_ids[1], data[1])} <= captured


def test_nmt_and_heartbeats_decode_with_canopens_nmt_master(exchange: Exchange) -> None:
    frames = exchange.frames()
    names = {code: name for name, code in NMT_COMMANDS.items() if name != "INITIALISING"}
    network = canopen.Network()
    remotes = {node: network.add_node(node, str(SHIPPED_EDS)) for node in NODES}
    #: per node, in capture order: (frame number, NMT command name or heartbeat state name)
    seen: dict[int, list[tuple[int, str]]] = {node: [] for node in NODES}
    at = 0
    for node in NODES:
        remotes[node].nmt.add_heartbeat_callback(
            lambda state, node=node: seen[node].append((at, NMT_STATES[state])))
    for at, msg in enumerate(frames):
        if msg.arbitration_id == codec.NMT_ID:
            command, to = msg.data
            for node in NODES if to == 0 else (to,):
                seen[node].append((at, f"NMT {names[command]}"))
        network.notify(msg.arbitration_id, msg.data, msg.timestamp)
    for node in NODES:
        events = [name for _, name in seen[node]]
        # the set-up: reset communication, boot-up, pre-operational while the SDO transfers
        # run, NMT start, operational heartbeats
        reset = events.index("NMT RESET COMMUNICATION")
        boot = events.index("INITIALISING", reset)
        start = events.index("NMT OPERATIONAL", boot)
        assert set(events[boot + 1:start]) <= {"PRE-OPERATIONAL"}, events
        assert "OPERATIONAL" in events[start:], events
        assert remotes[node].nmt.state == "OPERATIONAL"  # the last heartbeat's


def test_emcys_decode_with_canopens_emcy_consumer_as_the_host_named_them(
        exchange: Exchange) -> None:
    network = canopen.Network()
    remotes = {node: network.add_node(node, str(SHIPPED_EDS)) for node in NODES}
    for msg in exchange.frames():
        network.notify(msg.arbitration_id, msg.data, msg.timestamp)
    errors: list[EmcyError] = [e for remote in remotes.values() for e in remote.emcy.log]
    watchdogs = [e for e in errors if e.code in WATCHDOG_EMCY]
    assert watchdogs, [str(e) for e in errors]
    for error in watchdogs:
        assert error.get_desc() == "Monitoring"  # CiA 301: 0x8xxx
        assert str(error).startswith(f"Code 0x{error.code:04X}")
        assert error.register & objects.ERROR_REGISTER_COMMUNICATION
    named = " ".join(exchange.fault_names)
    assert any(objects.emcy_name(e.code) in named for e in watchdogs), named


def test_sdo_downloads_are_answered_as_canopens_sdo_server_answers_them(
        replayed: Replayed) -> None:
    for node in NODES:
        transfers = replayed.transfers[node]
        assert transfers and all(theirs for _, theirs, _ in transfers), "unanswered SDO"
        downloads = [(req, theirs, mine) for req, theirs, mine in transfers
                     if req[0] & 0xE0 == sdo.REQUEST_DOWNLOAD]
        assert len(downloads) > 20
        for request, theirs, mine in downloads:
            assert theirs == mine, (request.hex(), theirs.hex(), mine.hex())
            assert theirs[0] == sdo.RESPONSE_DOWNLOAD


def test_sdo_writes_leave_the_set_up_the_host_documents(
        exchange: Exchange, replayed: Replayed) -> None:
    settings = Cia402Drives.settings_of(exchange.description)
    for node in replayed.nodes.values():
        assert node.sdo[objects.MODES_OF_OPERATION].raw == objects.CYCLIC_SYNCHRONOUS_TORQUE
        assert node.sdo[objects.COMMUNICATION_CYCLE_PERIOD].raw == round(PERIOD_S * 1e6)
        assert node.sdo[objects.PRODUCER_HEARTBEAT_TIME].raw == settings.heartbeat_ms
        assert node.sdo[objects.RPDO_COMM][objects.PDO_EVENT_TIMER].raw == round(
            RPDO_WATCHDOG_S * 1e3)
        assert node.sdo[objects.COB_ID_SYNC].raw & 0x7FF == codec.SYNC_ID
        assert node.sdo[objects.SYNC_COUNTER_OVERFLOW].raw == settings.sync_counter


def test_each_sync_carries_the_cycle_as_cia_301_counts_it(exchange: Exchange) -> None:
    overflow = Cia402Drives.settings_of(exchange.description).sync_counter
    assert overflow  # the default: SYNC with its counter
    syncs = [msg for msg in exchange.frames() if msg.arbitration_id == codec.SYNC_ID]
    assert all(msg.dlc == 1 for msg in syncs)
    counters = [msg.data[0] for msg in syncs]
    cycles = len(counters)
    assert cycles > CYCLES
    assert counters == [k % overflow + 1 for k in range(cycles)]  # cycle 0 is the first


def test_pdo_maps_read_from_the_sdo_writes_are_the_documented_layout(
        replayed: Replayed) -> None:
    layout = codec.pdo_layout(0)
    for node_id, maps in replayed.maps.items():
        by_id = {m.cob_id: m for m in maps}
        expected = {codec.rpdo_id(layout.rpdo, node_id): layout.rpdo_objects,
                    **{codec.tpdo_id(n, node_id): mapped
                       for n, mapped in zip(layout.tpdos, layout.tpdo_objects)}}
        assert set(by_id) == set(expected)
        for cob_id, mapped in expected.items():
            pdo_map = by_id[cob_id]
            assert pdo_map.trans_type == 1  # synchronous, every SYNC
            assert [(v.index, v.subindex, v.length) for v in pdo_map.map] == [
                (m.index, m.subindex, m.bits) for m in mapped]


def test_rpdos_decoded_by_canopen_are_the_torques_the_host_sent(
        exchange: Exchange, replayed: Replayed) -> None:
    rpdo_ids = {codec.rpdo_id(1, node) for node in NODES}
    captured = [msg for msg in exchange.frames() if msg.arbitration_id in rpdo_ids]
    decoded = replayed.decode(captured)
    assert len(decoded) == len(captured) > 2 * CYCLES
    gear = exchange.description.drives.gear_ratio
    direction = exchange.description.drives.direction
    rated_mNm = [replayed.read(node, objects.MOTOR_RATED_TORQUE) for node in NODES]
    enable = objects.controlword_of(objects.Command.ENABLE_OPERATION)
    for k, (sent, _) in enumerate(exchange.commands):  # the cycles' RPDOs come first
        for wheel, node in enumerate(NODES):
            cob_id, values = decoded[2 * k + wheel]
            assert cob_id == codec.rpdo_id(1, node)
            assert values[objects.CONTROLWORD] == enable
            permille = values[objects.TARGET_TORQUE]
            assert permille * rated_mNm[wheel] * 1e-6 * gear * direction[wheel] == \
                pytest.approx(sent[wheel], rel=1e-12, abs=1e-12)
    assert max(abs(values[objects.TARGET_TORQUE]) for _, values in decoded) > 10
    # then the disarm: zero torque, and shutdown last
    assert decoded[-1][1] == {objects.CONTROLWORD: objects.controlword_of(
        objects.Command.SHUTDOWN), objects.TARGET_TORQUE: 0}


def test_tpdos_decoded_by_canopen_are_what_the_host_made_its_samples_of(
        exchange: Exchange, replayed: Replayed) -> None:
    motion_ids = [codec.tpdo_id(2, node) for node in NODES]
    # the frames each sample was made of (in the capture:
    # test_the_capture_reads_back_every_frame_the_host_sent_in_order)
    frames = [can.Message(arbitration_id=motion_ids[wheel], data=data[wheel],
                          is_extended_id=False)
              for _, data in exchange.samples for wheel in (0, 1)]
    decoded = replayed.decode(frames)
    assert len(decoded) == 2 * CYCLES
    gear = exchange.description.drives.gear_ratio
    direction = exchange.description.drives.direction
    first: list[int] = []
    for k, (samples, _) in enumerate(exchange.samples):
        for wheel, node in enumerate(NODES):
            cob_id, values = decoded[2 * k + wheel]
            assert cob_id == motion_ids[wheel]
            resolution = (replayed.read(node, objects.POSITION_ENCODER_RESOLUTION, 1)
                          / replayed.read(node, objects.POSITION_ENCODER_RESOLUTION, 2))
            rad_per_inc = 2 * math.pi / resolution / gear * direction[wheel]
            position = values[objects.POSITION_ACTUAL_VALUE]
            assert samples[wheel].angle_rad == pytest.approx(position * rad_per_inc,
                                                             rel=1e-12, abs=1e-12)
            assert samples[wheel].rate_rad_s == pytest.approx(
                values[objects.VELOCITY_ACTUAL_VALUE] * rad_per_inc, rel=1e-12, abs=1e-12)
            if k == 0:
                first.append(position)
    last = [decoded[-2][1][objects.POSITION_ACTUAL_VALUE],
            decoded[-1][1][objects.POSITION_ACTUAL_VALUE]]
    assert last != first  # the wheels turned


def test_the_state_machine_by_sdo_then_status_tpdos_decode_with_canopen(
        exchange: Exchange, replayed: Replayed) -> None:
    decoded = replayed.decode(exchange.frames())
    path = [objects.controlword_of(cmd) for cmd in (
        objects.Command.SHUTDOWN, objects.Command.SWITCH_ON, objects.Command.ENABLE_OPERATION)]
    for node in NODES:
        # arm: controlwords written by SDO, statuswords read back, up to Operation enabled
        words = replayed.values(node, sdo.REQUEST_DOWNLOAD, objects.CONTROLWORD)
        assert words[-3:] == path, [hex(word) for word in words]
        read = [objects.state_of(value) for value in replayed.values(
            node, sdo.REQUEST_UPLOAD, objects.STATUSWORD)]
        assert read[-1] is objects.State.OPERATION_ENABLED, read
        # then the cycles: the status TPDO, from Operation enabled to the watchdog's Fault
        states = [objects.state_of(values[objects.STATUSWORD]) for cob_id, values in decoded
                  if cob_id == codec.tpdo_id(1, node)]
        assert len(states) > CYCLES
        assert states[0] is objects.State.OPERATION_ENABLED, states
        assert states[-1] is objects.State.FAULT, states


def test_pdos_decode_the_same_with_cantools_messages_built_from_canopens_maps(
        exchange: Exchange, replayed: Replayed) -> None:
    messages = []
    for maps in replayed.maps.values():
        for pdo_map in maps:
            signals, offset = [], 0
            for var in pdo_map.map:
                signals.append(cantools.database.can.Signal(
                    f"x{var.index:04X}", offset, var.length, byte_order="little_endian",
                    is_signed=var.od.data_type in SIGNED_TYPES))
                offset += var.length
            messages.append(cantools.database.can.Message(
                pdo_map.cob_id, pdo_map.name, offset // 8, signals, strict=True))
    db = cantools.database.can.Database(messages)
    frames = [msg for msg in exchange.frames() if msg.arbitration_id in
              {m.frame_id for m in messages}]
    decoded = replayed.decode(frames)
    assert len(decoded) == len(frames) > 4 * CYCLES
    for msg, (cob_id, values) in zip(frames, decoded):
        assert cob_id == msg.arbitration_id
        by_cantools = db.decode_message(msg.arbitration_id, bytes(msg.data))
        assert by_cantools == {f"x{index:04X}": value for index, value in values.items()}
