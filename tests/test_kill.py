"""SIGKILL of one process mid-run: what the other side does, and within which bound.

Real time (the watchdogs run on wall-clock time), plant and controller started as two
processes the way two terminals would, so that the survivor keeps running after the kill.
The bounds are stated on the survivor's own clock and read from its log; no test here asserts
how fast the host is.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from controller.node import HOLD_S
from drivers.errors import WatchdogError, exit_status
from drivers.protocol import NodeId, NodeState
from logs.reader import read_messages, read_topic_table

RATE_HZ = 200.0
PERIOD_S = 1.0 / RATE_HZ
#: drive watchdog for these runs [s]: the default 0.1 s rides through this host's usual
#: 10-30 ms stalls, but not always a loaded CI machine's before the kill
DRIVE_WATCHDOG_S = 0.3
SENSOR_TIMEOUT_S = 0.25


def start(module: str, tmp_path: Path, port: int, *extra: str) -> subprocess.Popen[str]:
    config = tmp_path / "kill.toml"
    config.write_text(f"[safety]\nsensor_timeout_s = {SENSOR_TIMEOUT_S}\n"
                      f"heartbeat_timeout_s = 2.0\n"
                      f"[scenario.truth.drives]\nwatchdog_s = {DRIVE_WATCHDOG_S}\n")
    return subprocess.Popen(
        [sys.executable, "-m", module, "--bus-kwargs", f"port={port}", "--rate", str(RATE_HZ),
         "--config", str(config), "--out", str(tmp_path), *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def run_until_tracking(tmp_path: Path, port: int) -> tuple[subprocess.Popen[str],
                                                           subprocess.Popen[str]]:
    """Start both processes and return once the controller has run for a while."""
    plant = start("plant_emulator", tmp_path, port)
    ctrl = start("controller", tmp_path, port, "--duration", "60", "--progress", "none")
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


def test_controller_killed_the_drives_are_at_zero_torque_within_watchdog_plus_one_period(
        tmp_path: Path, bus_port: int) -> None:
    plant, ctrl = run_until_tracking(tmp_path, bus_port)
    os.kill(ctrl.pid, signal.SIGKILL)
    ctrl.communicate(timeout=20)
    time.sleep(4 * DRIVE_WATCHDOG_S)  # the plant runs on; its drives' watchdogs fire
    plant.send_signal(signal.SIGINT)
    _, stderr = plant.communicate(timeout=20)
    assert plant.returncode == 0, stderr

    path = tmp_path / "plant.mcap"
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
