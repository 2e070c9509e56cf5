"""The plant's cia402 personality (``wmr-plant --drives cia402``) driven by canopen's own
stack: the test is the CANopen master, with ``canopen.RemoteNode`` s built from the drive's
EDS on a real host-local bus (``udp_multicast``, a port per test), against the real plant
process.

Real time, except the lock-step test; nothing here times anything: waits are bounds
against a hang.
"""

from __future__ import annotations

import json
import signal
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
from canopen.emcy import EmcyError

from drivers.backends.cia402.objects import State, state_of
from drivers.backends.cia402.plant import EDS_PATH
from drivers.bus import DEFAULT_GROUP, HostLocalMulticastBus
from logs.reader import read_messages, read_topic_table
from tests.conftest import interrupt_and_wait

pytestmark = pytest.mark.slow

RATE_HZ = 200.0
PERIOD_S = 1.0 / RATE_HZ
#: a bound against a hang, never a timing assertion [s]
HANG_S = 20.0
NODES = (1, 2)


class Master:
    """The test's CANopen master: a canopen Network on its own bus, the two drives as
    RemoteNodes, and the frames each node sent (by id, in arrival order)."""

    def __init__(self, port: int) -> None:
        self.bus = HostLocalMulticastBus(DEFAULT_GROUP, port=port)
        self.network = canopen.Network(self.bus)
        self.frames: dict[int, list[bytes]] = {}
        self.nodes = {node: self.network.add_node(node, str(EDS_PATH)) for node in NODES}
        for node in NODES:
            for base in (0x080, 0x180, 0x280, 0x380, 0x480, 0x700):
                self.network.subscribe(base + node, self._keep)
        self.network.connect()

    def _keep(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self.frames.setdefault(can_id, []).append(bytes(data))

    def wait_for(self, what: Callable[[], object], text: str, *, sync: bool = False) -> None:
        """Wait until ``what()``; with ``sync``, a SYNC each control cycle meanwhile."""
        deadline = time.monotonic() + HANG_S
        while not what():
            assert time.monotonic() < deadline, text
            if sync:
                self.cycle()
            else:
                time.sleep(0.01)

    def cycle(self, words: dict[int, tuple[int, int]] | None = None) -> None:
        """One control cycle: SYNC, then each node's RPDO1 (controlword, target torque)."""
        self.network.sync.transmit()
        for node, (word, torque) in (words or {}).items():
            self.network.send_message(0x200 + node, struct.pack("<Hh", word, torque))
        time.sleep(PERIOD_S)

    def status(self, node: int) -> tuple[State, int]:
        """The state and torque actual value of ``node``'s last TPDO1."""
        word, torque = struct.unpack("<Hh", self.frames[0x180 + node][-1])
        return state_of(word), torque

    def enable(self, torque: int = 0) -> None:
        """NMT start, then shutdown, switch on, enable operation by RPDO on SYNC."""
        self.network.nmt.state = "OPERATIONAL"
        for word in (0x06, 0x07, 0x0F):
            for _ in range(3):
                self.cycle({node: (word, torque) for node in NODES})
        self.wait_for(lambda: all(0x180 + n in self.frames and self.status(n)[0]
                                  is State.OPERATION_ENABLED for n in NODES),
                      "the drives never reached Operation enabled", sync=True)

    def close(self) -> None:
        self.network.disconnect()


def start_plant(folder: Path, port: int, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "plant_emulator", "--drives", "cia402", "--rate", str(RATE_HZ),
         "--bus-kwargs", f"port={port}", "--out", str(folder), *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def stop_plant(plant: subprocess.Popen[str], folder: Path) -> dict[str, Any]:
    """Stop the plant (SIGINT); it must exit 0 without a traceback. Returns its run.json."""
    stderr = interrupt_and_wait(plant, HANG_S)
    assert plant.returncode == 0, stderr
    assert "Traceback" not in stderr, stderr
    run: dict[str, Any] = json.loads((folder / "run.json").read_text())
    return run


Drive = tuple[Master, subprocess.Popen[str], Path]


@pytest.fixture
def drive(tmp_path: Path, bus_port: int) -> Iterator[Drive]:
    """The master's bus first (it hears the boot-up), then the plant; both stopped after."""
    master = Master(bus_port)
    folder = tmp_path / "plant"
    plant = start_plant(folder, bus_port)
    try:
        master.wait_for(lambda: all(0x700 + n in master.frames for n in NODES),
                        "no boot-up from the drives")
        yield master, plant, folder
    finally:
        master.close()
        if plant.poll() is None:
            plant.send_signal(signal.SIGINT)
        plant.communicate(timeout=HANG_S)


def test_nodes_boot_up_then_heartbeat_pre_operational(drive: Drive) -> None:
    master, _, _ = drive
    for node in NODES:
        master.nodes[node].nmt.wait_for_heartbeat(HANG_S)
        beats = master.frames[0x700 + node]
        assert beats[0] == b"\x00"  # the boot-up message first
        assert set(beats[1:]) == {b"\x7f"}  # then PRE-OPERATIONAL heartbeats
        assert master.nodes[node].nmt.state == "PRE-OPERATIONAL"
        assert master.nodes[node].sdo[0x1017].raw == 100


def test_sdo_reads_the_identity_and_the_units(drive: Drive) -> None:
    master, _, _ = drive
    node = master.nodes[1]
    assert node.sdo[0x1000].raw == 0x00020192  # a CiA 402 servo drive
    assert [node.sdo[0x1018][sub].raw for sub in (2, 3)] == [0x402, 0x00010000]
    assert node.sdo[0x6076].raw == 5000  # the robot file's 5 N m at gear ratio 1, in mN m
    assert node.sdo[0x608F][1].raw == 16384 and node.sdo[0x6091][1].raw == 1
    assert node.sdo[0x6502].raw == 1 << 9 and node.sdo[0x6061].raw == 10
    assert state_of(node.sdo[0x6041].raw) is State.SWITCH_ON_DISABLED
    assert node.sdo["Manufacturer device name"].raw == "wmr-hil CiA 402 drive emulator"


def test_bad_mappings_and_modes_are_aborted_with_cia_301_codes(drive: Drive) -> None:
    master, _, _ = drive
    sdo = master.nodes[1].sdo

    def abort_code(write: Callable[[], None]) -> int:
        with pytest.raises(canopen.SdoAbortedError) as error:
            write()
        return int(error.value.code)

    def set_raw(variable: Any, value: int) -> Callable[[], None]:
        return lambda: setattr(variable, "raw", value)

    assert abort_code(set_raw(sdo[0x6060], 9)) == 0x06090030  # only mode 10
    assert abort_code(set_raw(sdo[0x1A00][1], 0x60410010)) == 0x06010000  # TPDO1 is valid
    sdo[0x1800][1].raw = 0x80000181  # destroy TPDO1, disable its mapping
    sdo[0x1A00][0].raw = 0
    assert abort_code(set_raw(sdo[0x1A00][1], 0x60600008)) == 0x06040041  # 0x6060: no PDO
    assert abort_code(set_raw(sdo[0x1A00][1], 0x60400010)) == 0x06040041  # an RPDO object
    assert abort_code(set_raw(sdo[0x1A00][1], 0x60410020)) == 0x06040041  # wrong length
    for sub, entry in enumerate((0x60640020, 0x606C0020, 0x60410010), start=1):
        sdo[0x1A00][sub].raw = entry
    assert abort_code(set_raw(sdo[0x1A00][0], 3)) == 0x06040042  # 80 bits
    assert abort_code(set_raw(sdo[0x1A00][0], 9)) == 0x06040042
    sdo[0x1A00][1].raw = 0x68410010  # axis B's statusword: mapped, but no axis B here
    sdo[0x1A00][0].raw = 1
    assert abort_code(set_raw(sdo[0x1800][1], 0x00000181)) == 0x06040041
    assert abort_code(set_raw(sdo[0x1800][2], 0)) == 0x06090030  # acyclic: not emulated
    sdo[0x1400][1].raw = 0x80000201
    sdo[0x1600][0].raw = 0
    assert abort_code(set_raw(sdo[0x1600][1], 0x60410010)) == 0x06040041  # a TPDO object
    assert abort_code(set_raw(sdo[0x1400][1], 0x00000222)) == 0x06090030  # not its RPDO id
    assert abort_code(set_raw(sdo[0x6091][2], 0)) == 0x06090030


def test_remapped_pdos_are_what_sync_sends(drive: Drive) -> None:
    master, _, _ = drive
    node = master.nodes[1]
    node.tpdo.read()
    node.tpdo[1].clear()
    node.tpdo[1].add_variable(0x6041)
    node.tpdo[1].add_variable(0x6064)
    node.tpdo[1].add_variable(0x1001)
    node.tpdo[1].trans_type = 2  # every 2nd SYNC
    node.tpdo[1].enabled = True
    node.tpdo[2].enabled = False
    node.tpdo.save()  # canopen's own procedure: destroy, unmap, map, count, create
    assert node.sdo[0x1A00][0].raw == 3 and node.sdo[0x1801][1].raw & 0x80000000
    master.network.nmt.state = "OPERATIONAL"
    master.wait_for(lambda: node.nmt.state == "OPERATIONAL", "no NMT start")
    for _ in range(10):
        master.cycle()
    master.wait_for(lambda: len(master.frames.get(0x181, [])) >= 5, "no TPDO1")
    time.sleep(0.2)
    frames = master.frames[0x181]
    assert all(len(frame) == 7 for frame in frames)  # statusword, position, error register
    assert 5 <= len(frames) <= 6 and 0x281 not in master.frames
    word, position, register = struct.unpack("<HiB", frames[-1])
    assert state_of(word) is State.SWITCH_ON_DISABLED and register == 0
    assert position == node.sdo[0x6064].raw  # at rest: what SDO reads
    assert len(master.frames[0x182]) >= 10  # node 2: the EDS default, every SYNC
    assert {len(frame) for frame in master.frames[0x282]} == {8}
    assert node.tpdo[1]["Statusword"].raw == word  # canopen decodes it as well


def test_rpdo_torque_turns_the_wheels(drive: Drive) -> None:
    master, _, _ = drive
    master.enable()
    start = {n: struct.unpack("<ii", master.frames[0x280 + n][-1])[0] for n in NODES}
    for _ in range(int(0.5 * RATE_HZ)):
        master.cycle({n: (0x0F, 300) for n in NODES})
    master.wait_for(lambda: all(master.status(n)[1] > 250 for n in NODES),
                    "the torque actual value never followed the target", sync=True)
    for n in NODES:  # positive motor torque turns each motor forward (the right one mirrored)
        position, velocity = struct.unpack("<ii", master.frames[0x280 + n][-1])
        assert position > start[n] and velocity > 0
        state, torque = master.status(n)
        assert state is State.OPERATION_ENABLED and torque <= 300


def test_rpdo_timeout_sends_emcy_8250_faults_and_fault_reset_recovers(drive: Drive) -> None:
    master, plant, folder = drive
    for node in NODES:
        master.nodes[node].sdo[0x1400][5].raw = 100  # RPDO deadline monitoring [ms]
    master.enable()
    for _ in range(10):
        master.cycle({n: (0x0F, 200) for n in NODES})
    deadline = time.monotonic() + HANG_S
    while not all(master.nodes[n].emcy.active for n in NODES):  # SYNC only: no RPDO
        assert time.monotonic() < deadline, "no EMCY"
        master.cycle()
    for node in NODES:
        emcy: EmcyError = master.nodes[node].emcy.active[0]
        assert emcy.code == 0x8250 and emcy.register & 0x11 == 0x11
        assert emcy.get_desc() == "Monitoring"
    master.wait_for(lambda: all(master.status(n) == (State.FAULT, 0) for n in NODES),
                    "the drives never showed FAULT", sync=True)
    assert master.nodes[1].sdo[0x603F].raw == 0x8250
    assert master.nodes[1].sdo[0x1003][1].raw & 0xFFFF == 0x8250
    for word in (0x00, 0x80, 0x80):
        master.cycle({n: (word, 0) for n in NODES})
    master.wait_for(lambda: all(master.status(n)[0] is State.SWITCH_ON_DISABLED
                                for n in NODES), "fault reset did not reset", sync=True)
    master.wait_for(lambda: not any(master.nodes[n].emcy.active for n in NODES),
                    "no EMCY error reset")
    assert master.nodes[1].sdo[0x603F].raw == 0
    master.close()
    run = stop_plant(plant, folder)
    events = [e for _, _, e in read_messages(folder / "plant.mcap", topics=["/events"])]
    watchdog = [e for e in events if e["name"].endswith(".watchdog")]
    assert {e["name"] for e in watchdog} == {"cia402_1.watchdog", "cia402_2.watchdog"}
    assert all("torque off at plant time" in e["message"] for e in watchdog)
    assert run["plant_stats"]["emcy_sent"] >= 4  # the faults and their resets
    states = read_topic_table(folder / "plant.mcap", "/drives/state")
    assert set(states["node"]) == set(NODES) and 0x8250 in set(states["error"])


def test_no_sync_for_the_watchdog_time_sends_emcy_8100(drive: Drive) -> None:
    master, _, _ = drive
    master.nodes[1].sdo[0x1006].raw = round(PERIOD_S * 1e6)  # 10 cycles without SYNC
    master.enable()
    assert master.nodes[1].emcy.wait(0x8100, HANG_S).code == 0x8100
    assert master.nodes[1].sdo[0x603F].raw == 0x8100
    assert not master.nodes[2].emcy.active  # node 2 has no SYNC watchdog


def test_a_consumed_heartbeat_that_stops_faults_with_emcy_8130(drive: Drive) -> None:
    master, _, _ = drive
    master.nodes[1].sdo[0x1016][1].raw = 127 << 16 | 200  # watch node 127, 200 ms
    master.enable()
    master.bus.send(can.Message(arbitration_id=0x77F, data=b"\x05", is_extended_id=False))
    emcy = master.nodes[1].emcy.wait(0x8130, HANG_S)  # the master's heartbeat stops
    assert emcy.code == 0x8130 and master.nodes[1].sdo[0x603F].raw == 0x8130
    assert not master.nodes[2].emcy.active  # node 2 consumes no heartbeat


def test_nmt_pre_operational_stopped_and_reset_communication(drive: Drive) -> None:
    master, _, _ = drive
    node = master.nodes[1]
    master.network.nmt.state = "OPERATIONAL"
    master.wait_for(lambda: node.nmt.state == "OPERATIONAL", "no NMT start")
    node.sdo[0x1800][2].raw = 5  # changed: reset communication restores it
    master.network.nmt.state = "PRE-OPERATIONAL"
    master.wait_for(lambda: node.nmt.state == "PRE-OPERATIONAL", "no pre-operational")
    count = len(master.frames.get(0x181, []))
    for _ in range(5):
        master.cycle()
    time.sleep(0.1)
    assert len(master.frames.get(0x181, [])) == count  # no PDOs unless operational
    node.nmt.state = "STOPPED"
    master.wait_for(lambda: node.nmt.state == "STOPPED", "no NMT stop")
    node.sdo.RESPONSE_TIMEOUT = 0.3
    with pytest.raises(canopen.SdoCommunicationError):
        _ = node.sdo[0x1000].raw  # no SDO while stopped
    beats = len(master.frames[0x701])
    node.nmt.send_command(0x82)  # reset communication
    master.wait_for(lambda: b"\x00" in master.frames[0x701][beats:], "no boot-up")
    node.sdo.RESPONSE_TIMEOUT = 1.0
    assert node.sdo[0x1800][2].raw == 1 and node.nmt.state == "PRE-OPERATIONAL"
    assert master.frames[0x702].count(b"\x00") == 1  # only node 1 was addressed
    node.sdo[0x6072].raw = 500
    node.sdo[0x1017].raw = 50
    beats = len(master.frames[0x701])
    node.nmt.send_command(0x81)  # reset node: every object, the axis too
    master.wait_for(lambda: b"\x00" in master.frames[0x701][beats:], "no boot-up")
    assert node.sdo[0x6072].raw == 1000 and node.sdo[0x1017].raw == 100


def test_malformed_and_foreign_frames_are_counted_while_the_drives_go_on(drive: Drive) -> None:
    master, plant, folder = drive
    master.enable()
    bad = [can.Message(arbitration_id=0x201, data=b"\x0f", is_extended_id=False),
           can.Message(arbitration_id=0x080, data=b"\x00\x01", is_extended_id=False),
           can.Message(arbitration_id=0x601, data=b"\x40\x00", is_extended_id=False),
           can.Message(arbitration_id=0x000, data=b"\x01", is_extended_id=False),
           can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False),
           can.Message(arbitration_id=0x1ABCDE, data=bytes(8), is_extended_id=True),
           can.Message(arbitration_id=0x181, is_remote_frame=True, is_extended_id=False),
           # an SDO download segment with no transfer initiated: canopen's server aborts it
           can.Message(arbitration_id=0x601, data=bytes(8), is_extended_id=False)]
    for msg in bad:
        master.bus.send(msg)
    for _ in range(20):
        master.cycle({n: (0x0F, 0) for n in NODES})
    assert all(master.status(n)[0] is State.OPERATION_ENABLED for n in NODES)
    master.close()
    rejected = stop_plant(plant, folder)["plant_stats"]["rejected_frames"]
    assert rejected == {"wrong_dlc": 4, "unknown_id": 1, "extended_id": 1, "remote_frame": 1,
                        "sdo_protocol": 1}
    rows = read_topic_table(folder / "plant.mcap", "/bus/rejections")
    assert sorted(rows["frame_id"]) == sorted(msg.arbitration_id for msg in bad)


def test_a_sync_counter_numbers_the_cycles_across_skipped_slots(drive: Drive) -> None:
    master, plant, folder = drive
    sdo = master.nodes[1].sdo
    sdo[0x1006].raw = round(PERIOD_S * 1e6)
    with pytest.raises(canopen.SdoAbortedError) as error:
        sdo[0x1019].raw = 240  # CiA 301: only while 0x1006 is 0
    assert error.value.code == 0x08000022
    sdo[0x1006].raw = 0
    with pytest.raises(canopen.SdoAbortedError) as error:
        sdo[0x1019].raw = 1
    assert error.value.code == 0x06090030
    sdo[0x1019].raw = 240
    sdo[0x1006].raw = round(PERIOD_S * 1e6)
    counters = [6, 7, 8, 10, 240, 1, 2]  # cycles 5, 6, 7, 9 (8 skipped), 239, 240, 241
    for counter in counters:
        master.network.sync.transmit(counter)
        time.sleep(PERIOD_S)
    master.bus.send(can.Message(arbitration_id=0x080, data=b"\x00", is_extended_id=False))
    time.sleep(0.2)
    master.close()
    run = stop_plant(plant, folder)
    assert run["plant_stats"]["rejected_frames"] == {"sync_counter": 1}
    truth = read_topic_table(folder / "plant.mcap", "/plant/truth")
    assert list(truth["seq"]) == [5, 6, 7, 9, 239, 240, 241]


def _lockstep_run(folder: Path, port: int, cycles: int) -> list[tuple[bytes, ...]]:
    """A scripted master against a lock-step plant: NMT start, enable, torque; each cycle
    waits for both nodes' TPDO1 and TPDO2 before the next SYNC. Returns each cycle's four
    TPDOs."""
    master = Master(port)
    plant = start_plant(folder, port, "--lockstep")
    received: list[tuple[bytes, ...]] = []
    try:
        master.wait_for(lambda: all(0x700 + n in master.frames for n in NODES), "no boot-up")
        master.network.nmt.state = "OPERATIONAL"
        master.wait_for(lambda: all(master.nodes[n].nmt.state == "OPERATIONAL" for n in NODES),
                        "no NMT start")
        ids = [base + n for n in NODES for base in (0x180, 0x280)]
        for k in range(cycles):
            counts = [len(master.frames.get(i, [])) for i in ids]
            master.network.sync.transmit()
            master.wait_for(lambda counts=counts: all(  # type: ignore[misc]
                len(master.frames.get(i, [])) > c for i, c in zip(ids, counts)), f"cycle {k}")
            received.append(tuple(master.frames[i][-1] for i in ids))
            word = (0x06, 0x07, 0x0F)[min(k, 2)]
            for n in NODES:
                master.network.send_message(0x200 + n, struct.pack("<Hh", word, 250 * n))
    finally:
        master.close()
        stop_plant(plant, folder)
    return received


def test_lockstep_runs_are_identical_and_torque_acts_one_sync_later(tmp_path: Path,
                                                                    bus_port: int) -> None:
    first = _lockstep_run(tmp_path / "a", bus_port, 40)
    second = _lockstep_run(tmp_path / "b", bus_port, 40)
    assert first == second
    states = [state_of(struct.unpack("<Hh", cycle[0])[0]) for cycle in first]
    # the RPDO of cycle k acts at SYNC k + 1: shutdown, switch on, enable
    assert states[:4] == [State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON,
                          State.SWITCHED_ON, State.OPERATION_ENABLED]
    torques = [struct.unpack("<Hh", cycle[0])[1] for cycle in first]
    assert torques[3] == 0 and 0 < torques[4] < torques[-1] <= 250
    truth = read_topic_table(tmp_path / "a" / "plant.mcap", "/plant/truth")
    assert list(truth["seq"]) == list(range(40))
    assert truth["t_plant"][-1] == pytest.approx(39 * PERIOD_S)
    other = read_topic_table(tmp_path / "b" / "plant.mcap", "/plant/truth")
    assert list(truth["phi1"]) == list(other["phi1"])
