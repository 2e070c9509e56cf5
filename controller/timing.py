"""The fixed-rate cycle: absolute deadlines, sleep-then-spin waits, overrun policy.

Deadlines are absolute, ``t0 + k * period`` on ``time.perf_counter`` (CLOCK_MONOTONIC), so
lateness never accumulates into drift. Each wait sleeps until ``spin_s`` before the deadline
and spins for the rest: ``time.sleep`` alone wakes 50–100 µs late on a stock kernel.

Overrun policy (as ros2_control's controller manager): a cycle that ends after the next
deadline does not make the loop run late; the missed slots are skipped and counted, and the
next cycle starts at the first deadline still ahead. ``seq`` therefore skips too, and
``t = seq * period`` stays the true time of every cycle.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

#: default spin window before each deadline [s]
DEFAULT_SPIN_S = 200e-6


@dataclass
class DeadlineClock:
    """Absolute-deadline clock of period ``period_s`` seconds, starting at ``t0`` (perf_counter).

    :param period_s: control period [s]
    :param spin_s: busy-wait window before each deadline [s]
    """

    period_s: float
    spin_s: float = DEFAULT_SPIN_S
    t0: float = 0.0

    def start(self, t0: float | None = None) -> None:
        """Set slot 0's deadline to ``t0`` (default: now)."""
        self.t0 = time.perf_counter() if t0 is None else t0

    def deadline(self, k: int) -> float:
        """Return the deadline of slot ``k`` [perf_counter seconds]."""
        return self.t0 + k * self.period_s

    def wait_until(self, deadline: float, after_sleep: Callable[[], object] | None = None
                   ) -> float:
        """Sleep, then spin, until ``deadline``; return the wake-up time.

        :param after_sleep: called between the sleep and the spin, if there was a sleep and
            at least half the spin window is left (the controller reads the frames that
            came during the sleep there)
        """
        remaining = deadline - time.perf_counter() - self.spin_s
        if remaining > 0.0:
            time.sleep(remaining)
            if after_sleep is not None and time.perf_counter() < deadline - 0.5 * self.spin_s:
                after_sleep()
        now = time.perf_counter()
        while now < deadline:
            now = time.perf_counter()
        return now

    def next_slot(self, k: int, now: float) -> int:
        """Return the slot to run after slot ``k`` finished at ``now``: ``k + 1`` unless missed.

        Slots whose deadline has already passed at ``now`` are skipped.
        """
        nxt = k + 1
        if now > self.deadline(nxt):
            nxt = math.floor((now - self.t0) / self.period_s) + 1
        return nxt
