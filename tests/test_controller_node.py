"""ControllerNode's safety checks and stop requests, driven step by step without a bus."""

from __future__ import annotations

import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from controller.node import WATCHDOG_MIN_CYCLES
from drivers.cli import STOP_POLL_S
from drivers.errors import WatchdogError
from drivers.motor import WheelSample
from logs.writer import LogWriter
from tests.conftest import offline_controller

PERIOD_S = 1e-3


def test_sensor_watchdog_fires_on_silent_cycles_not_on_a_stall_of_the_loop(
        tmp_path: Path) -> None:
    sample = WheelSample(angle_rad=0.0, rate_rad_s=0.0, stamp_s=0.0)
    with LogWriter(tmp_path / "controller.mcap") as log:
        node = offline_controller(log, cycles=5000, lockstep=False, period_s=PERIOD_S)
        limit_cycles = round(node.safety.sensor_timeout_s / PERIOD_S)
        node._check_safety(0, (sample, sample), 0.0)
        # the loop stalled for twice the watchdog's time (its slots skipped, no SYNC sent);
        # the first cycle after misses its answer, the next one has it
        node._check_safety(2 * limit_cycles, (None, sample), 0.0)
        node._check_safety(2 * limit_cycles + 1, (sample, sample), 0.0)
        # now the sensors go silent while the loop runs: it stops once both the time and
        # the cycles have passed
        start = 2 * limit_cycles + 2
        for k in range(start, start + limit_cycles - 1):
            node._check_safety(k, (None, None), 0.0)
        with pytest.raises(WatchdogError, match=r"no encoder frames for 0\.250 s"):
            node._check_safety(start + limit_cycles - 1, (None, None), 0.0)
        assert node.stats.exit_reason == "sensor watchdog"
        assert limit_cycles > WATCHDOG_MIN_CYCLES


def test_every_wait_for_frames_checks_for_a_stop_and_blocks_at_most_the_poll_time(
        tmp_path: Path) -> None:
    """The handshake and a lock-step wait for sensors (2 s) pass the stop check at least
    every STOP_POLL_S; a stop ends them there, and the run's exit reason says so."""
    timeouts: list[float | None] = []
    checks = 0

    def check_stop() -> None:
        nonlocal checks
        checks += 1
        if checks == 5:
            raise KeyboardInterrupt

    with LogWriter(tmp_path / "controller.mcap") as log:
        for wait in ("handshake", "sensors"):
            timeouts.clear()
            checks = 0
            node = offline_controller(log, cycles=10, lockstep=True, period_s=PERIOD_S)
            node.bus = SimpleNamespace(send=lambda msg: None, cycle_answered=lambda k: False,
                                       recv_all=lambda timeout: timeouts.append(timeout) or [])
            node.check_stop = check_stop
            with pytest.raises(KeyboardInterrupt):
                if wait == "handshake":
                    node.handshake()
                else:
                    node._await_sensors(0, time.perf_counter())
            node.safe_stop("interrupted")
            assert len(timeouts) == 4, wait
            assert all(t is not None and t <= STOP_POLL_S for t in timeouts), (wait, timeouts)
            assert node.stats.exit_reason == "interrupted"
