"""Tests of drivers/realtime.py: the duration histogram, the host CPU window, the idle
poller and the ``--rt`` permission check (``--rt`` end to end is in test_run)."""

from __future__ import annotations

import math
import os
import resource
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

from drivers.errors import ConfigError
from drivers.realtime import DurationHistogram, HostCpuWindow, check_realtime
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


def test_check_realtime_leaves_the_caller_as_it_was_and_refuses_a_missing_cpu() -> None:
    before = os.sched_getscheduler(0), os.sched_getaffinity(0)
    try:
        check_realtime((0, None))
    except ConfigError:
        pytest.skip("SCHED_FIFO is not permitted here")
    assert (os.sched_getscheduler(0), os.sched_getaffinity(0)) == before
    with pytest.raises(ConfigError, match=r"CPU 4096 is not available"):
        check_realtime((4096,))


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to become an unprivileged user")
def test_check_realtime_refuses_a_user_without_rt_permission() -> None:
    pid = os.fork()
    if pid == 0:  # as nobody, with no rtprio limit: SCHED_FIFO is refused
        status = 1
        try:
            resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
            os.setgid(65534)
            os.setuid(65534)
            check_realtime((None,))
        except ConfigError as error:
            status = 0 if "SCHED_FIFO refused" in str(error) else 2
        finally:
            os._exit(status)
    assert os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]) == 0


#: a normal busy loop on the given CPU, as a log sink beside a real-time loop is: prints its
#: pid, spins for ever
_COMPETITOR = """
import os, sys
os.sched_setaffinity(0, {int(sys.argv[1])})
print(os.getpid(), flush=True)
while True:
    pass
"""


def test_idle_poller_leaves_its_cpu_to_a_normal_task() -> None:
    """A log sink beside a real-time loop is SCHED_OTHER: the poller must not take its time."""
    parent = subprocess.Popen([sys.executable, "-c", _POLLER_PARENT], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    assert parent.stdin is not None and parent.stdout is not None
    competitor = None
    try:
        pid, cpu = map(int, parent.stdout.readline().split())
        parent.stdin.write("go\n")
        parent.stdin.flush()
        assert parent.stdout.readline().strip() == "started"
        competitor = subprocess.Popen([sys.executable, "-c", _COMPETITOR, str(cpu)],
                                      stdout=subprocess.PIPE, text=True)
        assert competitor.stdout is not None
        competitor.stdout.readline()
        poller_start, competitor_start = process_stat(pid)[1], process_stat(competitor.pid)[1]
        # the two share what other tasks leave of the CPU: wait for 50 ticks of it (0.5 s
        # on an idle CPU), however long a loaded machine takes
        end = time.monotonic() + 30.0
        while True:
            time.sleep(0.1)
            poller_ticks = process_stat(pid)[1] - poller_start
            competitor_ticks = process_stat(competitor.pid)[1] - competitor_start
            if poller_ticks + competitor_ticks >= 50 or time.monotonic() > end:
                break
        # weights of 3 against 1024: the competitor gets nearly all of it
        assert poller_ticks + competitor_ticks >= 50, "the CPU was never free for 30 s"
        assert poller_ticks < 0.05 * (poller_ticks + competitor_ticks), (poller_ticks,
                                                                         competitor_ticks)
    finally:
        if competitor is not None:
            competitor.kill()
            competitor.wait()
        parent.send_signal(signal.SIGKILL)
        parent.wait()
    assert _wait_ended(pid, 5.0), "the poller outlived its parent"
