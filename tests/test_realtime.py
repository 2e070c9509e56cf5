"""Tests of drivers/realtime.py's duration histogram and host CPU window (the --rt path is
covered in test_run)."""

from __future__ import annotations

import math
import os
import time
from collections import namedtuple

import numpy as np
import psutil
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.realtime import DurationHistogram, HostCpuWindow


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
    assert shares["steal_share"] is not None and 0.0 <= shares["steal_share"] <= shares["busy_share"]
