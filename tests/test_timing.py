"""The controller's cycle clock (:mod:`controller.timing`): deadlines, overruns, the wait."""

from __future__ import annotations

import time
from types import SimpleNamespace

import pytest

from controller import timing
from controller.timing import DeadlineClock

PERIOD_S = 1e-3


def test_deadlines_are_absolute_and_missed_slots_are_skipped() -> None:
    clock = DeadlineClock(PERIOD_S)
    clock.start(10.0)
    assert clock.deadline(250) == pytest.approx(10.25, abs=1e-12)
    assert clock.next_slot(4, 10.0049) == 5  # ended before the next deadline
    assert clock.next_slot(4, 10.0051) == 6  # ended past it: slot 5 is skipped
    assert clock.next_slot(4, 10.0093) == 10


def test_the_wait_ends_at_the_deadline_and_reads_the_bus_once_between_sleep_and_spin(
        monkeypatch: pytest.MonkeyPatch) -> None:
    clock = DeadlineClock(PERIOD_S)
    slept = []

    def sleep(seconds: float) -> None:  # the host's sleep, as late as the case needs
        slept.append(seconds)
        end = time.perf_counter() + seconds + late
        while time.perf_counter() < end:
            pass

    monkeypatch.setattr(timing, "time", SimpleNamespace(perf_counter=time.perf_counter,
                                                        sleep=sleep))
    calls = []
    late = -clock.spin_s  # woken at once
    deadline = time.perf_counter() + 0.01
    assert clock.wait_until(deadline, lambda: calls.append(time.perf_counter())) >= deadline
    assert len(slept) == 1 and len(calls) == 1
    assert calls[0] < deadline - 0.5 * clock.spin_s
    # a sleep that ends in the second half of the spin window: no reading
    late = 0.75 * clock.spin_s
    deadline = time.perf_counter() + 0.01
    assert clock.wait_until(deadline, lambda: calls.append(0.0)) >= deadline
    assert len(slept) == 2 and len(calls) == 1
    # a loop that comes late neither sleeps nor reads
    assert clock.wait_until(time.perf_counter() - 1e-3, lambda: calls.append(0.0)) > 0.0
    assert len(slept) == 2 and len(calls) == 1
