"""``--rt``: real-time scheduling, CPU affinity and garbage-collector control of a process.

Both processes call :func:`apply_realtime`; on a 2-core machine the plant takes CPU 0 and
the controller the last CPU, so that they never compete for one core.
"""

from __future__ import annotations

import gc
import os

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
