"""ControllerNode's safety checks, driven cycle by cycle without a bus."""

from __future__ import annotations

from pathlib import Path

import pytest

from controller.node import WATCHDOG_MIN_CYCLES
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
