"""Pieces the benchmark scripts share."""

from __future__ import annotations

import argparse
import math
import os
import socket
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import can
import numpy as np

from controller.timing import DeadlineClock
from drivers import protocol
from drivers.realtime import apply_policy

#: the rig's real-time policy flags, as the benchmarks pass them on and name their tables
POLICY_FLAGS = ("--rt", "--idle-poll")
#: the code a benchmark measures: a change here makes a table's commit "+ changes"
MEASURED_PATHS = ("benchmarks", "controller", "drivers", "logs", "plant_emulator", "wmr_hil")
_ROOT = Path(__file__).resolve().parent.parent
#: where the benchmarks' tables and plots go (``--write``)
DOCS = _ROOT / "docs" / "benchmarks"


def provenance() -> str:
    """Return "commit 264253c, 2026-12-18 08:21 UTC": the checkout and the time (now) a
    table is measured on; "+ changes" marks uncommitted changes to :data:`MEASURED_PATHS`,
    "commit unknown" a copy without git."""
    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    git = ["git", "-C", str(_ROOT)]
    try:
        commit = subprocess.run([*git, "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, check=True).stdout.strip()
        changed = subprocess.run([*git, "status", "--porcelain", "--untracked-files=no", "--",
                                  *MEASURED_PATHS], capture_output=True, text=True,
                                 check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return f"commit unknown, {stamp}"
    return f"commit {commit}{' + changes' if changed else ''}, {stamp}"


def free_port() -> int:
    """Return a UDP port nobody on this host is bound to right now (one bus per run)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def publish(text: str, path: Path, write: bool) -> None:
    """Print a benchmark's report; with ``write``, also store it at ``path``."""
    print(text)
    if write:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def add_policy_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the rig's real-time policy flags, ``--rt`` and ``--idle-poll``."""
    parser.add_argument("--rt", action="store_true", help="the rig's --rt policy")
    parser.add_argument("--idle-poll", action="store_true",
                        help="with --rt: keep the CPU from idling, as the rig's --idle-poll")


def policy_flags(parser: argparse.ArgumentParser, args: argparse.Namespace) -> list[str]:
    """Return the policy flags given in ``args``; exit with usage if ``--idle-poll`` lacks
    ``--rt``."""
    if args.idle_poll and not args.rt:
        parser.error("--idle-poll needs --rt")
    return [flag for flag, on in zip(POLICY_FLAGS, (args.rt, args.idle_poll)) if on]


def start_policy(parser: argparse.ArgumentParser, args: argparse.Namespace
                 ) -> tuple[list[str], str]:
    """Apply the policy flags in ``args`` to this process now, idle poller started; return
    the flags given (:func:`policy_flags`) and what was granted, in words."""
    flags = policy_flags(parser, args)
    granted, poller = apply_policy(args.rt, args.idle_poll)
    if poller is not None:
        poller.start()
    return flags, granted


def _python_steps(n: int) -> int:
    total = 0
    for i in range(n):
        total += i
    return total


def python_speed_us(seconds: float = 0.3) -> list[float]:
    """How fast each CPU runs Python now: the best time of a 1000-step loop [µs] over
    ``seconds`` on each CPU this process may use, in CPU order; the process's affinity is
    restored. A hypervisor can slow a virtual CPU for seconds at a time without counting it
    as stolen time; this shows it (the figure grows as the CPU slows)."""
    cpus = sorted(os.sched_getaffinity(0))
    speeds = []
    try:
        for cpu in cpus:
            os.sched_setaffinity(0, {cpu})
            best = math.inf
            end = time.perf_counter() + seconds
            while time.perf_counter() < end:
                start = time.perf_counter()
                _python_steps(1000)
                best = min(best, time.perf_counter() - start)
            speeds.append(best * 1e6)
    finally:
        os.sched_setaffinity(0, cpus)
    return speeds


def zero_frame(name: str) -> can.Message:
    """A frame of the native protocol with all data bytes zero (sizes as on the rig)."""
    frame = protocol.FRAME_BY_NAME[name]
    return can.Message(arbitration_id=frame.frame_id, is_extended_id=False,
                       data=bytes(frame.length))


def measure(work: Callable[[], object], samples: int, clock: DeadlineClock | None,
            before: Callable[[], object] | None = None) -> np.ndarray:
    """Return ``samples`` durations [µs] of ``work``: each started at a deadline of
    ``clock`` (the controller's sleep-then-spin wake-up), ``before`` run ahead of each wait;
    or back to back when ``clock`` is None."""
    out = np.empty(samples)
    k = 0
    if clock is not None:
        clock.start(time.perf_counter() + 0.01)
    for i in range(samples):
        if before is not None:
            before()
        if clock is not None:
            clock.wait_until(clock.deadline(k))
            k = clock.next_slot(k, time.perf_counter())
        start = time.perf_counter()
        work()
        out[i] = (time.perf_counter() - start) * 1e6
    return out
