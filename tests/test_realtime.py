"""Tests of drivers/realtime.py: the duration histogram, the host CPU window and the idle
poller (``--rt`` end to end is in test_run)."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from collections import namedtuple

import numpy as np
import psutil
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.realtime import DurationHistogram, HostCpuWindow
from tests.conftest import process_ended, process_stat


@given(st.lists(st.floats(min_value=0.0, max_value=0.05), min_size=1, max_size=400),
       st.sampled_from([50.0, 99.0, 99.9]))
def test_percentile_is_within_one_bin_above_numpy_s(samples: list[float], q: float) -> None:
    histogram = DurationHistogram(max_us=20_000)
    for value in samples:
        histogram.add(value)
    exact = float(np.percentile(np.asarray(samples) * 1e6, q, method="inverted_cdf"))
    got = histogram.percentile_us(q)
    if exact < 20_000:
        assert exact - 1e-6 <= got <= exact + 1.0 + 1e-6
    assert got <= max(samples) * 1e6 + 1e-6
    assert histogram.to_dict()["max_us"] == max(samples) * 1e6
    assert histogram.count == len(samples)


def test_empty_histogram_reports_nan() -> None:
    figures = DurationHistogram().to_dict()
    assert figures["count"] == 0 and math.isnan(figures["p99_us"])


_Times = namedtuple("_Times", "user nice system idle iowait irq softirq steal guest guest_nice")


def test_host_cpu_window_shares_leave_guest_time_out_of_the_total(
        monkeypatch: pytest.MonkeyPatch) -> None:
    samples = iter([_Times(10, 0, 5, 100, 1, 0, 1, 2, 3, 0),
                    # +30 user (of which 10 guest), +10 system, +52 idle, +3 iowait, +5 steal
                    _Times(40, 0, 15, 152, 4, 0, 1, 7, 13, 0)])
    monkeypatch.setattr(psutil, "cpu_times", lambda: next(samples))
    shares = HostCpuWindow().shares()
    total = 30 + 10 + 52 + 3 + 5
    assert shares["busy_share"] == pytest.approx(1.0 - 55 / total)
    assert shares["steal_share"] == pytest.approx(5 / total)


def test_host_cpu_window_sees_a_busy_cpu() -> None:
    window = HostCpuWindow()
    end = time.perf_counter() + 0.5
    while time.perf_counter() < end:
        pass
    shares = window.shares()
    cpus = len(os.sched_getaffinity(0))
    assert shares["busy_share"] is not None and shares["busy_share"] > 0.5 / cpus
    steal = shares["steal_share"]
    assert steal is not None and 0.0 <= steal <= shares["busy_share"]


#: pins itself to the last CPU, makes a poller, says its pid, starts it on a line of stdin,
#: then waits to be killed
_POLLER_PARENT = """
import os, sys, time
from drivers.realtime import IdlePoller
os.sched_setaffinity(0, {max(os.sched_getaffinity(0))})
poller = IdlePoller()
print(poller.pid, poller.cpu, flush=True)
sys.stdin.readline()
poller.start()
print("started", flush=True)
time.sleep(60)
"""


def _wait_ended(pid: int, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while not process_ended(pid):
        if time.monotonic() > end:
            return False
        time.sleep(0.02)
    return True


def test_idle_poller_waits_then_spins_at_sched_idle_on_its_cpu_and_ends_with_its_parent(
        ) -> None:
    parent = subprocess.Popen([sys.executable, "-c", _POLLER_PARENT], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    assert parent.stdin is not None and parent.stdout is not None
    try:
        pid, cpu = map(int, parent.stdout.readline().split())
        assert cpu == max(os.sched_getaffinity(0))
        time.sleep(0.2)
        assert os.sched_getscheduler(pid) == os.SCHED_IDLE
        assert os.sched_getaffinity(pid) == {cpu}
        state, ticks = process_stat(pid)
        assert state == "S", "the poller spins before it is started"
        parent.stdin.write("go\n")
        parent.stdin.flush()
        assert parent.stdout.readline().strip() == "started"
        time.sleep(0.5)
        assert process_stat(pid)[1] - ticks >= 10, "the poller does not spin once started"
    finally:
        parent.send_signal(signal.SIGKILL)
        parent.wait()
    assert _wait_ended(pid, 5.0), "the poller outlived its parent"
