"""SIGKILL of one process mid-run: what the other side does, and within which bound.

Real time (the watchdogs run on wall-clock time), plant and controller started as two
processes the way two terminals would, so that the survivor keeps running after the kill.
The bounds are stated on the survivor's own clock and read from its log; no test here asserts
how fast the host is.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.records import Channel, DataEnd, Footer, Message, Statistics
from mcap.stream_reader import StreamReader

from controller.node import HOLD_S
from drivers.errors import WatchdogError, exit_status
from drivers.protocol import NodeId, NodeState
from logs.reader import MCAP_MAGIC, read_messages, read_topic_table
from tests.conftest import free_port, process_group, without_python_can_config

RATE_HZ = 200.0
PERIOD_S = 1.0 / RATE_HZ
#: drive watchdog for these runs [s]: the default 0.1 s rides through this host's usual
#: 10-30 ms stalls, but not always a loaded CI machine's before the kill
DRIVE_WATCHDOG_S = 0.3
SENSOR_TIMEOUT_S = 0.25


def start(module: str, tmp_path: Path, port: int, *extra: str, new_session: bool = False
          ) -> subprocess.Popen[str]:
    config = tmp_path / "kill.toml"
    config.write_text(f"[safety]\nsensor_timeout_s = {SENSOR_TIMEOUT_S}\n"
                      f"heartbeat_timeout_s = 2.0\n"
                      f"[scenario.truth.drives]\nwatchdog_s = {DRIVE_WATCHDOG_S}\n")
    return subprocess.Popen(
        [sys.executable, "-m", module, "--bus-kwargs", f"port={port}", "--rate", str(RATE_HZ),
         "--config", str(config), "--out", str(tmp_path), *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=new_session)


def run_until_tracking(tmp_path: Path, port: int, *, controller_group: bool = False
                       ) -> tuple[subprocess.Popen[str], subprocess.Popen[str]]:
    """Start both processes and return once the controller has run for a while; with
    ``controller_group`` the controller (and the log sink it forks) in a process group of
    its own."""
    plant = start("plant_emulator", tmp_path, port)
    ctrl = start("controller", tmp_path, port, "--duration", "60", "--progress", "none",
                 new_session=controller_group)
    log = tmp_path / "controller.mcap"
    deadline = time.monotonic() + 30.0
    while not log.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(2.0)  # well into the run: the robot moves, the drives are commanded
    for proc in (plant, ctrl):
        if proc.poll() is not None:
            plant.kill()
            ctrl.kill()
            raise AssertionError(f"a process ended before the kill: {proc.communicate()[1]}")
    return plant, ctrl


@pytest.fixture(scope="module")
def controller_group_killed(tmp_path_factory: pytest.TempPathFactory
                            ) -> Iterator[tuple[Path, subprocess.CompletedProcess[str]]]:
    """One run shared by the tests of a controller killed with SIGKILL while tracking: its
    whole process group (``kill -9`` of the group: the controller and its log sink, so its
    log stays unfinished). The plant runs on until its drives' watchdogs fired, then gets
    Ctrl-C. Yields the run folder and the plant's outcome."""
    folder = tmp_path_factory.mktemp("controller-killed")
    with pytest.MonkeyPatch.context() as patch:  # the autouse fixture's, for a module fixture
        without_python_can_config(patch, tmp_path_factory)
        plant, ctrl = run_until_tracking(folder, free_port(), controller_group=True)
    try:
        assert len(process_group(ctrl.pid)) >= 2, "the controller forked no log sink"
        os.killpg(ctrl.pid, signal.SIGKILL)
        ctrl.communicate(timeout=20)
        deadline = time.monotonic() + 20  # a bound against a hang, not a timing assertion
        while process_group(ctrl.pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not process_group(ctrl.pid), "the controller's log sink survived SIGKILL"
        time.sleep(4 * DRIVE_WATCHDOG_S)  # the plant runs on; its drives' watchdogs fire
        plant.send_signal(signal.SIGINT)
        stdout, stderr = plant.communicate(timeout=20)
    finally:
        for proc in (plant, ctrl):
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    yield folder, subprocess.CompletedProcess(plant.args, plant.returncode, stdout, stderr)


def linear_pass(path: Path) -> tuple[list[object], dict[str, list[dict[str, Any]]]]:
    """Read ``path`` with mcap's stream reader, CRCs on, to its torn end; return its records
    (those inside chunks expanded) and each topic's messages, decoded, in file order."""
    records: list[object] = []
    with open(path, "rb") as stream:
        stream_records = StreamReader(stream, validate_crcs=True).records
        while True:
            try:
                records.append(next(stream_records))
            except (StopIteration, EndOfFile):  # EndOfFile: an unfinished file's torn tail
                break
    topics = {r.id: r.topic for r in records if isinstance(r, Channel)}
    messages: dict[str, list[dict[str, Any]]] = {}
    for record in records:
        if isinstance(record, Message):
            messages.setdefault(topics[record.channel_id], []).append(json.loads(record.data))
    return records, messages


def test_controller_killed_the_drives_are_at_zero_torque_within_watchdog_plus_one_period(
        controller_group_killed: tuple[Path, subprocess.CompletedProcess[str]]) -> None:
    folder, plant = controller_group_killed
    assert plant.returncode == 0, plant.stderr

    path = folder / "plant.mcap"
    truth = read_topic_table(path, "/plant/truth")
    last_sync_t = float(truth["t_plant"][-1])  # the controller's last cycle, plant clock
    assert np.abs(truth["tau1"][-1]) + np.abs(truth["tau2"][-1]) > 1e-3  # torque to cut
    off = {}
    for _, _, event in read_messages(path, topics=["/events"]):
        if event["name"].endswith(".watchdog"):
            match = re.search(r"the last at plant time ([0-9.]+) s\): torque off at plant "
                              r"time ([0-9.]+) s", event["message"])
            assert match, event["message"]
            off[event["name"]] = (float(match.group(1)), float(match.group(2)))
    assert set(off) == {"drive_left.watchdog", "drive_right.watchdog"}
    substep = PERIOD_S / 10  # the plant's finest time step bounds the rounding
    for name, (t_last, t_off) in off.items():
        assert t_off - last_sync_t <= DRIVE_WATCHDOG_S + PERIOD_S + substep, name
        # not spurious: a watchdog after the last command the controller sent
        assert DRIVE_WATCHDOG_S - substep <= t_off - t_last <= DRIVE_WATCHDOG_S + substep, name
        assert t_last >= last_sync_t - 2 * PERIOD_S, name
    states = read_topic_table(path, "/drives/state")
    last_state = dict(zip(states["node"].tolist(), states["state"].tolist()))
    assert last_state[NodeId.DRIVE_LEFT] == last_state[NodeId.DRIVE_RIGHT] == NodeState.FAULT


def test_controller_killed_its_unfinished_log_reads_linearly_with_every_cycle_in_order(
        controller_group_killed: tuple[Path, subprocess.CompletedProcess[str]]) -> None:
    """What a SIGKILL of the controller and its log sink leaves on disk reads in one linear
    pass, CRCs on: every /control/cycle slot up to the tear, logged or counted as skipped."""
    folder, _ = controller_group_killed
    path = folder / "controller.mcap"
    records, messages = linear_pass(path)
    # the unfinished case: no data end, no summary, no footer, no closing magic
    assert not any(isinstance(r, DataEnd | Statistics | Footer) for r in records)
    assert path.read_bytes()[-len(MCAP_MAGIC):] != MCAP_MAGIC
    cycle = [m["seq"] for m in messages["/control/cycle"]]
    skipped = [m["skipped"] for m in messages["/control/cycle"]]
    assert cycle[0] == 0 and cycle[-1] >= RATE_HZ  # a second or more of the run is there
    assert np.array_equal(np.diff(cycle) - 1, skipped[:-1])
    reference = [m["seq"] for m in messages["/control/reference"]]
    assert reference == cycle[:len(reference)]


def test_controller_killed_its_log_loses_at_most_one_second_of_cycles(
        controller_group_killed: tuple[Path, subprocess.CompletedProcess[str]]) -> None:
    """The last cycle on disk is at most 1 s of cycles before the last SYNC the plant saw."""
    folder, plant = controller_group_killed
    assert plant.returncode == 0, plant.stderr  # the plant's log is finished
    last_logged = linear_pass(folder / "controller.mcap")[1]["/control/cycle"][-1]["seq"]
    last_seen = int(read_topic_table(folder / "plant.mcap", "/plant/truth")["seq"][-1])
    assert last_seen >= last_logged
    assert last_seen - last_logged <= round(1.0 * RATE_HZ), (last_seen, last_logged)


def test_controller_killed_recover_makes_its_log_an_indexed_file_with_the_same_messages(
        controller_group_killed: tuple[Path, subprocess.CompletedProcess[str]],
        tmp_path: Path) -> None:
    folder = tmp_path / "run"  # a copy: the other tests read the run as the kill left it
    shutil.copytree(controller_group_killed[0], folder)
    records, _ = linear_pass(folder / "controller.mcap")
    linear = [m for m in records if isinstance(m, Message)]
    result = subprocess.run([sys.executable, "-m", "logs", "recover", str(folder)],
                            capture_output=True, text=True, timeout=120, check=False)
    assert result.returncode == 0, result.stderr
    assert f"recovered {len(linear)} messages" in result.stdout
    assert "plant.mcap: finished, left as it is" in result.stdout
    assert (folder / "controller.mcap.unfinished").exists()
    with open(folder / "controller.mcap", "rb") as stream:
        reader = make_reader(stream, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes and summary.statistics
        assert summary.statistics.message_count == len(linear)
        indexed = [m for _, _, m in reader.iter_messages(log_time_order=False)]
    assert [(m.channel_id, m.log_time, m.data) for m in indexed] == [
        (m.channel_id, m.log_time, m.data) for m in linear]


def test_plant_killed_the_controller_stops_safely_within_the_sensor_watchdog(
        tmp_path: Path, bus_port: int) -> None:
    plant, ctrl = run_until_tracking(tmp_path, bus_port)
    os.kill(plant.pid, signal.SIGKILL)
    plant.communicate(timeout=20)
    _, stderr = ctrl.communicate(timeout=30)
    assert ctrl.returncode == exit_status(WatchdogError("")), stderr
    lines = [line for line in stderr.splitlines() if "error" in line]
    assert len(lines) == 1 and "sensor watchdog" in lines[0], stderr
    assert "Traceback" not in stderr

    path = tmp_path / "controller.mcap"
    with open(path, "rb") as stream:  # a safe stop leaves a finished, indexed file
        summary = make_reader(stream, validate_crcs=True).get_summary()
    assert summary is not None and summary.chunk_indexes
    cycle = read_topic_table(path, "/control/cycle")
    # every slot up to the trip is accounted for: logged, or skipped and counted
    assert cycle["seq"][0] == 0
    assert np.array_equal(np.diff(cycle["seq"]) - 1, cycle["skipped"][:-1])
    match = re.search(r"cycles (\d+)\.\.(\d+)", lines[0])
    assert match, lines[0]
    first_silent, tripped = int(match.group(1)), int(match.group(2))
    # the watchdog trips on the first cycle whose silence reaches the timeout
    assert (tripped - first_silent + 1) * PERIOD_S <= SENSOR_TIMEOUT_S + PERIOD_S + 1e-9
    events = [e for _, _, e in read_messages(path, topics=["/events"])]
    assert any(e["name"] == "disarmed" and "sensor watchdog" in e["message"] for e in events)
    # after the plant fell silent the law acted on the last encoder samples, dead-reckoned,
    # for HOLD_S; from then on the commands it logged held zero torque
    silent = cycle["seq"] >= first_silent + round(HOLD_S / PERIOD_S)
    assert np.all(cycle["tau1_cmd"][silent] == 0.0) and np.all(cycle["tau2_cmd"][silent] == 0.0)
