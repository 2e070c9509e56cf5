"""``--rt``: real-time scheduling, CPU affinity and garbage-collector control of a process.

Both processes call :func:`apply_realtime`; on a 2-core machine the plant takes CPU 0 and
the controller the last CPU, so that they never compete for one core. :class:`HostCpuWindow`
measures how busy the host's CPUs were over a run and how much time a hypervisor stole.
"""

from __future__ import annotations

import gc
import os

import psutil

from drivers.errors import ConfigError


def apply_realtime(requested: bool, cpu: int | None = None, priority: int = 50) -> str:
    """Ask for SCHED_FIFO, CPU affinity and GC control; return what was granted, in words.

    Without ``requested`` only the garbage collector's existing objects are frozen (cheap
    and always safe). With it, the process asks for SCHED_FIFO at ``priority``, pins itself
    to ``cpu`` (default: the last CPU) and disables automatic GC (the loop collects the
    young generation in its idle time instead).

    :raises ConfigError: when ``requested`` and the scheduler refuses (no permission)
    """
    gc.freeze()
    if not requested:
        return "rt: not requested (SCHED_OTHER, automatic GC)"
    granted: list[str] = []
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        granted.append(f"SCHED_FIFO priority {priority}")
    except PermissionError:
        raise ConfigError(
            "--rt: SCHED_FIFO refused (no permission); run as root, grant CAP_SYS_NICE, "
            "or set an rtprio limit in /etc/security/limits.conf"
        ) from None
    cpus = sorted(os.sched_getaffinity(0))
    target = cpus[-1] if cpu is None else cpu
    if target not in cpus:
        raise ConfigError(f"--rt: CPU {target} is not available (have {cpus})")
    os.sched_setaffinity(0, {target})
    granted.append(f"pinned to CPU {target} of {len(cpus)}")
    gc.disable()
    granted.append("automatic GC off (young generation collected in idle time)")
    return "rt: " + "; ".join(granted)


class DurationHistogram:
    """Durations of a per-cycle stage, in 1 µs bins: constant memory, ~0.3 µs per sample.

    Used for figures that belong in run.json rather than in a per-cycle log record (e.g. the
    time the loop spends on logging, which the log cannot carry for its own cycle).

    :param max_us: samples at or above this land in the last bin (their maximum is exact)
    """

    def __init__(self, max_us: int = 20_000) -> None:
        self._bins = [0] * (max_us + 1)
        self._last = max_us
        self.count = 0
        #: longest sample [s]
        self.max_s = 0.0

    def add(self, seconds: float) -> None:
        """Count one duration [s]."""
        self._bins[min(self._last, int(seconds * 1e6))] += 1
        self.count += 1
        self.max_s = max(self.max_s, seconds)

    def percentile_us(self, q: float) -> float:
        """Upper edge of the bin holding the ``q``-th percentile [µs] (0 <= q <= 100)."""
        if not self.count:
            return float("nan")
        rank = q / 100.0 * self.count
        seen = 0
        for us, n in enumerate(self._bins):
            seen += n
            if n and seen >= rank:
                return float(min(us + 1, self.max_s * 1e6))
        return self.max_s * 1e6

    def to_dict(self) -> dict[str, float]:
        """Return count, p50/p99/p99.9 and max [µs] for run.json."""
        return {"count": self.count, "p50_us": self.percentile_us(50.0),
                "p99_us": self.percentile_us(99.0), "p999_us": self.percentile_us(99.9),
                "max_us": self.max_s * 1e6}


class HostCpuWindow:
    """The host's CPU time, all CPUs together, from construction to :meth:`shares`.

    ``steal`` is the time a hypervisor ran something else while this guest's virtual CPUs
    had work (Linux's ``/proc/stat``): where it is not zero, wake-up lateness and deadline
    misses are partly the host's, not the loop's.
    """

    def __init__(self) -> None:
        self._start = psutil.cpu_times()

    def shares(self) -> dict[str, float | None]:
        """Return the busy and the stolen share of all CPUs' time in the window (0..1).

        ``steal_share`` is None where the platform does not report stolen time; both are
        None for a window shorter than the kernel's tick.
        """
        end = psutil.cpu_times()
        delta = {name: getattr(end, name) - getattr(self._start, name) for name in end._fields}
        # Linux counts guest time in user time as well
        total = sum(delta.values()) - delta.get("guest", 0.0) - delta.get("guest_nice", 0.0)
        if total <= 0.0:
            return {"busy_share": None, "steal_share": None}
        idle = delta["idle"] + delta.get("iowait", 0.0)
        steal = delta.get("steal")
        return {"busy_share": 1.0 - idle / total,
                "steal_share": None if steal is None else steal / total}
