"""The behaviour every drive back-end must have, run for each one registered.

The back-ends are those the ``wmr_hil.drives`` entry points register
(:func:`drivers.backends.backend_names`), so a third-party back-end installed next to
wmr-hil runs this suite unchanged: ``pytest tests/test_backend_conformance.py``. Nothing
here names a back-end; what differs between them comes from the back-end class
(``synchronous``, ``frame_ids``, ``command_watchdog_s``, ``report``).

Each back-end's host side (:class:`drivers.motor.MotorDriver`) talks over a real python-can
bus (host-local ``udp_multicast``, a port per test) to its emulated drives, the plant process
``wmr-plant --drives <name>`` (real time). A synchronous back-end's drives answer SYNC, which
the suite sends as the controller does (the back-end's own SYNC frame,
:meth:`~drivers.motor.MotorDriver.sync_frame`). Behaviour only; the one bound, zero torque
within the watchdog plus one period after the host is killed, is read on the plant's own
clock from its log, as tests/test_kill.py does for the native drives.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from drivers.backends import backend_names, driver_class, make_driver
from drivers.bus import DEFAULT_GROUP, HostLocalMulticastBus
from drivers.motor import MotorDriver
from drivers.protocol import EstopReason
from drivers.robot import DEFAULT_ROBOT_FILE, RobotDescription, load_robot
from logs.reader import read_messages, read_topic_table
from tests.conftest import interrupt_and_wait, process_group

pytestmark = pytest.mark.slow

#: the back-ends under test: every registered one
BACKENDS = backend_names()
RATE_HZ = 200.0
PERIOD_S = 1.0 / RATE_HZ
#: every drive watchdog of the robot file in these runs [s]: the default 0.1 s rides through
#: this host's usual stalls, but not always a loaded CI machine's (as tests/test_kill.py)
WATCHDOG_S = 0.3
#: real-time runs: watchdogs of the controller wide enough for a loaded machine
TOLERANT_CONFIG = """
[safety]
sensor_timeout_s = 1.0
heartbeat_timeout_s = 2.0
"""
#: a bound against a hang, never a timing assertion [s]
HANG_S = 20.0


def tolerant_robot(tmp_path: Path) -> Path:
    """The default robot file with every drive watchdog (``*watchdog*_s``) at WATCHDOG_S."""
    text, count = re.subn(r"^(\w*watchdog\w*_s) = [0-9.]+", rf"\1 = {WATCHDOG_S}",
                          DEFAULT_ROBOT_FILE.read_text(), flags=re.MULTILINE)
    assert count >= 1
    path = tmp_path / "robot.toml"
    path.write_text(text)
    return path


def tolerant_config(tmp_path: Path) -> Path:
    path = tmp_path / "tolerant.toml"
    path.write_text(TOLERANT_CONFIG)
    return path


class Host:
    """One back-end's host side on a host-local bus, pumped by the test."""

    def __init__(self, name: str, port: int, description: RobotDescription) -> None:
        self.bus = HostLocalMulticastBus(DEFAULT_GROUP, port=port)
        self.events: list[tuple[str, str, str]] = []
        self.driver: MotorDriver = make_driver(
            name, self.bus.send, description, period_s=PERIOD_S,
            events=lambda level, name, text: self.events.append((level, name, text)))
        self.k = 0
        self._t0 = time.perf_counter()

    def pump(self, duration_s: float) -> None:
        """Hand the driver every frame of its ids received for ``duration_s`` [s]."""
        end = time.perf_counter() + duration_s
        while True:
            msg = self.bus.recv(max(0.0, end - time.perf_counter()))
            if msg is not None and msg.arbitration_id in self.driver.accepted_ids:
                self.driver.handle(msg)
            if time.perf_counter() >= end and msg is None:
                return

    def wait_present(self) -> None:
        deadline = time.monotonic() + HANG_S
        while not self.driver.present():
            assert time.monotonic() < deadline, f"no heartbeat from {self.driver.missing()}"
            self.pump(0.05)

    def cycle(self, torque: tuple[float, float] | None) -> None:
        """One control cycle: SYNC (synchronous drives), the samples, the torques (None: no
        command, as a stalled host)."""
        if self.k == 0 or time.perf_counter() > self._t0 + (self.k + 5) * PERIOD_S:
            self._t0 = time.perf_counter() - self.k * PERIOD_S  # (re)start the schedule
        self.driver.begin_cycle(self.k)
        sync = self.driver.sync_frame(self.k)
        if sync is not None:
            self.driver.send_sync(self.k, sync)
            deadline = time.perf_counter() + 0.2
            while not self.driver.samples_complete() and time.perf_counter() < deadline:
                self.pump(0.001)
        else:
            self.pump(0.0)
        if torque is not None:
            self.driver.command(*torque)
        self.k += 1
        self.pump(max(0.0, self._t0 + self.k * PERIOD_S - time.perf_counter()))  # paced

    def close(self) -> None:
        self.bus.shutdown()


@pytest.fixture(params=BACKENDS)
def backend(request: pytest.FixtureRequest) -> str:
    name: str = request.param
    return name


Emulated = tuple[Host, Path, "subprocess.Popen[str]"]


@pytest.fixture
def emulated(backend: str, tmp_path: Path, bus_port: int) -> Iterator[Emulated]:
    """The back-end's emulated drives (a plant process) and its host side, one bus; yields
    the host, the plant's run folder (finished after the test) and the plant process."""
    robot = tolerant_robot(tmp_path)
    folder = tmp_path / "plant"
    plant = subprocess.Popen(
        [sys.executable, "-m", "plant_emulator", "--drives", backend, "--rate", str(RATE_HZ),
         "--robot", str(robot), "--bus-kwargs", f"port={bus_port}", "--out", str(folder)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    host = Host(backend, bus_port, load_robot(robot))
    try:
        host.wait_present()
        yield host, folder, plant
    finally:
        host.driver.disarm()
        host.close()
        stderr = interrupt_and_wait(plant, HANG_S)
        assert plant.returncode == 0, stderr


def test_it_arms_streams_torque_and_reports_samples_with_their_age(
        emulated: Emulated) -> None:
    host, _, _ = emulated
    host.driver.arm(host.pump, timeout_s=HANG_S)
    assert host.driver.armed
    stamps = []
    for _ in range(100):
        host.cycle((0.5, 0.5))
        left, right = host.driver.wheel_samples()
        assert left is not None and right is not None
        now = time.time()
        for sample in (left, right):
            assert math.isfinite(sample.age_s(now)) and sample.age_s(now) >= 0.0
        stamps.append(min(left.stamp_s, right.stamp_s))
    assert stamps == sorted(stamps) and stamps[-1] > stamps[0]  # fresh samples keep coming
    left, right = host.driver.wheel_samples()
    assert left is not None and right is not None
    assert left.rate_rad_s > 0.0 and right.rate_rad_s > 0.0  # forward torque rolls forward
    assert host.driver.commands == 100
    assert host.driver.disarm() and not host.driver.disarm()  # safe to call twice


def test_its_watchdog_expires_into_a_named_fault_and_it_arms_again(
        emulated: Emulated) -> None:
    host, _, _ = emulated
    host.driver.arm(host.pump, timeout_s=HANG_S)
    for _ in range(10):
        host.cycle((0.2, 0.2))
    deadline = time.monotonic() + HANG_S
    while host.driver.fault(time.perf_counter(), HANG_S) is None:  # no torque commands now
        assert time.monotonic() < deadline, "the drives' watchdog never fired"
        host.cycle(None)
    fault = host.driver.fault(time.perf_counter(), HANG_S)
    assert fault is not None and str(fault.error) and "\n" not in str(fault.error)
    names = host.driver.fault_names()
    assert names and any("WATCHDOG" in name for name in names), names
    host.driver.disarm()  # the controller's safe stop
    host.driver.arm(host.pump, timeout_s=HANG_S)  # it clears the fault and arms again
    for _ in range(5):
        host.cycle((0.0, 0.0))
    assert host.driver.fault(time.perf_counter(), HANG_S) is None


def test_an_estop_stops_the_drives_and_they_arm_again(emulated: Emulated) -> None:
    host, _, _ = emulated
    host.driver.arm(host.pump, timeout_s=HANG_S)
    for _ in range(10):
        host.cycle((0.3, 0.3))
    assert host.driver.disarm(estop=EstopReason.SENSOR_WATCHDOG)
    assert not host.driver.armed
    deadline = time.monotonic() + HANG_S
    while host.driver.fault(time.perf_counter(), HANG_S) is None:  # the drives report it
        assert time.monotonic() < deadline, "the drives never reported the E-stop"
        host.cycle(None)
    host.driver.arm(host.pump, timeout_s=HANG_S)
    for _ in range(5):
        host.cycle((0.0, 0.0))
    assert host.driver.armed and host.driver.fault(time.perf_counter(), HANG_S) is None


def test_malformed_and_foreign_frames_are_ignored_and_counted(
        emulated: Emulated) -> None:
    host, folder, plant = emulated
    driver = host.driver
    # the host side: each rejected, counted, described
    foreign_id = next(i for i in range(0x7FF, 0, -1) if i not in driver.accepted_ids)
    bad = [can.Message(arbitration_id=i, data=b"", is_extended_id=False)
           for i in sorted(driver.accepted_ids)]
    bad += [can.Message(arbitration_id=foreign_id, data=bytes(8), is_extended_id=False),
            can.Message(arbitration_id=0x1ABCDE, data=bytes(8), is_extended_id=True)]
    for count, msg in enumerate(bad, start=1):
        assert driver.handle(msg) is False, msg
        assert sum(driver.rejected.values()) == count
        assert driver.last_rejection is not None and driver.last_rejection[1] == msg.arbitration_id
    # the emulated drives: the host's own command frames cut short, and foreign frames, while
    # the drives stream on
    driver.arm(host.pump, timeout_s=HANG_S)
    commands, _ = driver._torque_frames(0.1, 0.1, True)
    for _ in range(3):
        for msg in commands:
            host.bus.send(can.Message(arbitration_id=msg.arbitration_id, data=b"\x01",
                                      is_extended_id=False))
        host.bus.send(can.Message(arbitration_id=0x1ABCDE, data=bytes(8), is_extended_id=True))
        host.cycle((0.1, 0.1))
    for _ in range(20):
        host.cycle((0.1, 0.1))
    assert all(sample is not None for sample in driver.wheel_samples())
    assert driver.fault(time.perf_counter(), HANG_S) is None
    driver.disarm()
    host.pump(0.2)
    plant.send_signal(signal.SIGINT)
    plant.wait(timeout=HANG_S)
    rejected = _run_json(folder)["plant_stats"]["rejected_frames"]
    assert sum(rejected.values()) >= 3 * len(commands), rejected


def _run_json(folder: Path) -> dict[str, Any]:
    path = folder / "run.json"
    data: dict[str, Any] = json.loads(path.read_text()) if path.exists() else {}
    return data


def _start(module: str, folder: Path, port: int, backend: str, robot: Path, config: Path,
           *extra: str, new_session: bool = False) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", module, "--drives", backend, "--rate", str(RATE_HZ),
         "--robot", str(robot), "--config", str(config), "--bus-kwargs", f"port={port}",
         "--out", str(folder), *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=new_session)


def test_host_killed_the_drives_reach_zero_torque_within_watchdog_plus_one_period(
        backend: str, tmp_path: Path, bus_port: int) -> None:
    robot, config = tolerant_robot(tmp_path), tolerant_config(tmp_path)
    watchdog_s = driver_class(backend).command_watchdog_s(load_robot(robot))
    assert watchdog_s == WATCHDOG_S
    plant = _start("plant_emulator", tmp_path, bus_port, backend, robot, config)
    ctrl = _start("controller", tmp_path, bus_port, backend, robot, config, "--duration", "60",
                  "--progress", "none", new_session=True)
    try:
        deadline = time.monotonic() + 60
        while not (tmp_path / "controller.mcap").exists():
            assert time.monotonic() < deadline and ctrl.poll() is None, ctrl.stderr
            time.sleep(0.1)
        time.sleep(2.0)  # into the run: the drives are commanded
        assert plant.poll() is None and ctrl.poll() is None, "a process ended before the kill"
        os.killpg(ctrl.pid, signal.SIGKILL)  # the host and its log sink
        ctrl.communicate(timeout=HANG_S)
        deadline = time.monotonic() + HANG_S
        while process_group(ctrl.pid):
            assert time.monotonic() < deadline
            time.sleep(0.05)
        time.sleep(4 * watchdog_s)  # the plant runs on; the drives' watchdogs fire
        plant.send_signal(signal.SIGINT)
        _, stderr = plant.communicate(timeout=HANG_S)
    finally:
        for proc in (plant, ctrl):
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    assert plant.returncode == 0, stderr
    off = {}
    for _, _, event in read_messages(tmp_path / "plant.mcap", topics=["/events"]):
        if event["name"].endswith(".watchdog"):
            match = re.search(r"the last at plant time ([0-9.]+) s\): torque off at plant "
                              r"time ([0-9.]+) s", event["message"])
            assert match, event["message"]
            off[event["name"]] = (float(match.group(1)), float(match.group(2)))
    assert len(off) == 2, off  # both drives
    for name, (t_last, t_off) in off.items():
        assert t_off - t_last <= watchdog_s + PERIOD_S + 1e-6, name
        assert t_off - t_last >= watchdog_s - PERIOD_S, name  # not spurious


def test_an_end_to_end_real_time_run_completes_and_reports_the_backend(
        backend: str, tmp_path: Path, bus_port: int) -> None:
    robot, config = tolerant_robot(tmp_path), tolerant_config(tmp_path)
    folder = tmp_path / "run"
    result = subprocess.run(
        [sys.executable, "-m", "wmr_hil", "run", "--drives", backend, "--rate", str(RATE_HZ),
         "--duration", "2", "--robot", str(robot), "--config", str(config),
         "--bus-kwargs", f"port={bus_port}", "--out", str(folder)],
        capture_output=True, text=True, timeout=240, check=False)
    assert result.returncode == 0, result.stderr
    events = read_topic_table(folder / "controller.mcap", "/events")
    assert "armed" in list(events["name"])
    assert "zero torque and disarm: run completed" in list(events["message"])
    cycles = read_topic_table(folder / "controller.mcap", "/control/cycle")
    assert cycles["seq"].size > 0
    cmd = np.abs(np.asarray(cycles["tau1_cmd"])) + np.abs(np.asarray(cycles["tau2_cmd"]))
    assert cmd.max() > 0.0  # it tracked: torque was commanded
    run = json.loads((folder / "run.json").read_text())
    cls = driver_class(backend)
    report = run["controller"]["drive_report"]
    assert report["name"] == backend and report["synchronous"] == cls.synchronous
    assert report["frame_ids"] == sorted(cls.frame_ids(load_robot(robot)))
    assert set(report["frame_rates"]) == set(report["frame_lengths"]) != set()
    assert run["summary"]["timing"]["bus_load_1mbit"] > 0.0
