"""``wmr-hil run --drives cia402`` on SocketCAN vcan0, captured by ``candump -L`` and read
back with python-can and canopen.

The controller is the NMT master and SYNC producer; the plant emulates two CiA 402 drives
(nodes 1 and 2, canopen ``LocalNode``s). The capture must hold the whole CANopen exchange,
and nothing else: NMT commands, boot-up and heartbeats, SDO set-up (every transfer answered,
none aborted; the mode of operation written is cyclic synchronous torque), then SYNC (its
counter, if any, counting up), RPDO1 and TPDO1/TPDO2 per node with the lengths of the PDO
layout. Runs inside the QEMU guest
(software emulation), so the run is 200 cycles of lock-step at 50 Hz (the drives' watchdogs count SYNCs),
the controller's and the host's waits are widened, and nothing here judges timing.
"""

from __future__ import annotations

import itertools
import json
import shutil
import subprocess
import time
from collections import Counter

import can
import canopen
import pytest
from canopen.nmt import NMT_COMMANDS, NMT_STATES
from canopen.sdo import constants as sdo

from drivers.backends.cia402 import codec, objects
from drivers.backends.cia402.settings import SHIPPED_EDS
from tests.vcan.guest.peers import CHANNEL
from tests.vcan.guest.test_wmr_hil import _run_folder, _summary, _wmr_hil

pytestmark = [pytest.mark.vcan, pytest.mark.timeout(600)]

NODES = (1, 2)
#: lock-step cycles of the run (50 Hz for 4 s): each costs tens of ms under emulation
CYCLES = 200
#: the host's SDO set-up on a slow CPU: each transfer a python-can round trip under emulation
SLOW_DRIVE_KWARGS = ("sdo_timeout_s=10.0", "boot_timeout_s=60.0")
#: the controller's waits for the plant: its start-up and the arm by SDO take minutes under
#: emulation on a busy host (the defaults, 5 s and 1 s, are for a real CPU)
SLOW_SAFETY = """
[safety]
handshake_timeout_s = 300.0
arm_timeout_s = 120.0
lockstep_sensor_timeout_s = 30.0
"""


def _expedited_downloads(frames: list[can.Message], node: int
                         ) -> tuple[list[tuple[int, int, bytes]], list[bytes]]:
    """The expedited SDO downloads (index, subindex, data) the host sent ``node``, and the
    server's responses, read with canopen's SDO constants."""
    writes = []
    for msg in frames:
        if msg.arbitration_id != codec.sdo_rx_id(node):
            continue
        command, index, subindex = sdo.SDO_STRUCT.unpack_from(msg.data)
        if command & 0xE0 == sdo.REQUEST_DOWNLOAD and command & sdo.EXPEDITED:
            size = 4 - ((command >> 2) & 0x3) if command & sdo.SIZE_SPECIFIED else 4
            writes.append((index, subindex, bytes(msg.data[4:4 + size])))
    responses = [bytes(m.data) for m in frames if m.arbitration_id == codec.sdo_tx_id(node)]
    return writes, responses


def check_canopen_capture(frames: list[can.Message]) -> None:
    """The capture of a run of :data:`CYCLES` cycles holds the CANopen exchange of nodes 1
    and 2, and only that (see the module docstring)."""
    by_id = Counter(msg.arbitration_id for msg in frames)
    known = {codec.NMT_ID, codec.SYNC_ID}
    for node in NODES:
        known |= {codec.emcy_id(node), codec.heartbeat_id(node), codec.sdo_rx_id(node),
                  codec.sdo_tx_id(node), codec.rpdo_id(1, node), codec.tpdo_id(1, node),
                  codec.tpdo_id(2, node)}
    assert set(by_id) <= known, f"frames outside the CANopen set: {set(by_id) - known}"
    assert not any(msg.is_extended_id or msg.is_remote_frame for msg in frames)

    # NMT: the host resets each node's communication, then starts it
    nmt = [codec.NMT_COMMAND.unpack(msg.data) for msg in frames
           if msg.arbitration_id == codec.NMT_ID]
    for node in NODES:
        commands = [command for command, to in nmt if to in (0, node)]
        reset = commands.index(NMT_COMMANDS["RESET COMMUNICATION"])
        assert NMT_COMMANDS["OPERATIONAL"] in commands[reset:], nmt
    for node in NODES:
        # boot-up (0x00), then heartbeats: pre-operational during the SDO set-up, then
        # operational, as canopen names the states
        states = [NMT_STATES[msg.data[0] & 0x7F] for msg in frames
                  if msg.arbitration_id == codec.heartbeat_id(node)]
        assert "INITIALISING" in states, states
        booted = len(states) - states[::-1].index("INITIALISING")  # after the last boot-up
        assert "OPERATIONAL" in states[booted:], states
        od = canopen.import_od(str(SHIPPED_EDS), node)
        writes, responses = _expedited_downloads(frames, node)
        aborted = [r.hex() for r in responses if r[0] & 0xE0 == sdo.RESPONSE_ABORTED]
        assert responses and not aborted, aborted
        modes = [od[index].decode_raw(data) for index, _, data in writes
                 if index == objects.MODES_OF_OPERATION]
        assert modes and set(modes) == {objects.CYCLIC_SYNCHRONOUS_TORQUE}, modes

    # the cycle: SYNC, without data or with CiA 301's counter (1..overflow, one up per SYNC),
    # then per node RPDO1 (4 bytes), TPDO1 (4), TPDO2 (8)
    syncs = [msg for msg in frames if msg.arbitration_id == codec.SYNC_ID]
    assert len(syncs) >= CYCLES and len({msg.dlc for msg in syncs}) == 1
    if syncs[0].dlc == 1:
        counters = [msg.data[0] for msg in syncs]
        assert all(1 <= c <= 240 for c in counters), counters
        assert all(b == a + 1 or b == 1 for a, b in itertools.pairwise(counters)), counters
    else:
        assert syncs[0].dlc == 0
    for node in NODES:
        for can_id, length in ((codec.rpdo_id(1, node), codec.RPDO_CYCLIC.size),
                               (codec.tpdo_id(1, node), codec.TPDO_STATUS.size),
                               (codec.tpdo_id(2, node), codec.TPDO_MOTION.size)):
            lengths = {msg.dlc for msg in frames if msg.arbitration_id == can_id}
            assert lengths == {length}, (hex(can_id), lengths)
            assert by_id[can_id] >= CYCLES, (hex(can_id), by_id[can_id])
        status = [objects.state_of(codec.TPDO_STATUS.unpack(msg.data)[0]) for msg in frames
                  if msg.arbitration_id == codec.tpdo_id(1, node)]
        assert objects.State.OPERATION_ENABLED in status


@pytest.mark.skipif(shutil.which("candump") is None, reason="can-utils is not installed")
def test_cia402_run_on_vcan0_speaks_canopen_and_its_candump_reads_back() -> None:
    folder = _run_folder("cia402")
    config = folder.with_suffix(".toml")
    config.write_text(SLOW_SAFETY)
    capture = folder.with_suffix(".candump.log")
    with open(capture, "w") as stream:
        candump = subprocess.Popen(["candump", "-L", CHANNEL], stdout=stream)
        try:
            time.sleep(1.0)
            result = _wmr_hil("-i", "socketcan", "-c", CHANNEL, "--drives", "cia402",
                              "--lockstep", "--rate", "50", "--duration", str(CYCLES / 50),
                              "--config", str(config), "--drive-kwargs", *SLOW_DRIVE_KWARGS,
                              "--out", str(folder), timeout=560)
        finally:
            time.sleep(1.0)
            candump.terminate()
            candump.wait(30)
    assert result.returncode == 0, result.stderr
    run = json.loads((folder / "run.json").read_text())
    assert (run["run"]["bus"]["interface"], run["run"]["bus"]["channel"]) == (
        "socketcan", CHANNEL)
    assert _summary(folder)["tracking"]["cycles_joined"] == CYCLES

    check_canopen_capture(list(can.LogReader(str(capture))))  # candump -L: canutils format


