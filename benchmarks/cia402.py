"""CiA 402 drives against the native ones, in real time (issue 28).

For each control rate (default 1000 and 500 Hz) it runs ``wmr-hil run`` in real time over
host-local udp_multicast, on the circle from the rig's default start (0.3 m / 15° off the
reference), with each case of :data:`CASES`: ``--drives cia402`` (SYNC, RPDO torques and
TPDO status and encoder frames, odometry alone), ``--drives native`` with its sensors, and
``--drives native --sensors none`` (odometry alone, as cia402). Each case runs once with the
bus as it is and once with ``--bus-timing`` at 1 Mbit/s (the modeled wire: each frame its
real bits' time, arbitrated by identifier; ``docs/bus-timing.md``; in real time the host's
shared wire); a case that refuses it gets a row with its one-line refusal. From the logs
(:func:`logs.summary.summarize_run`) it reports the steady RMS position error of the axle
midpoint (after a third of the run, at most 20 s) against the 2 cm target, the RMS heading
error, SYNC→torque p50/p99 as the controller measured it (SYNC sent to torques sent), the
slots skipped (deadline misses), the bus load estimated from the frame rates (worst-case
stuffing), and with ``--bus-timing`` the modeled wire's load and SYNC→torque as it delivered
the torques. A case that fails is a row with its one-line error. The markdown
goes to stdout and, with ``--write``, to ``docs/benchmarks/cia402.md`` (commit and date).

    python -m benchmarks.cia402 --write                  # the table (12 runs of 60 s)
    python -m benchmarks.cia402 --duration 10 --rates 500 --no-bus-timing   # a check
"""

from __future__ import annotations

import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks.common import DOCS, free_port, provenance, publish, python_speed_us
from drivers.argparser import ArgumentParser
from logs.summary import summarize_run

REPORT = DOCS / "cia402.md"
#: (label, ``wmr-hil run`` flags) of each case, the drives under test first
CASES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("cia402", ("--drives", "cia402", "--drive-kwargs", "rpdo_watchdog_s=1.0")),
    ("native", ("--drives", "native")),
    ("native, --sensors none", ("--drives", "native", "--sensors", "none")),
)
#: the modeled wire's bit rate [bit/s]
BUS_TIMING_BITRATE = 1_000_000
#: steady RMS position error target [m]
TARGET_RMS_POSITION_M = 0.02
#: watchdogs wide enough that a host stall is measured (as misses) instead of ending the run,
#: as benchmarks.timing's (the CiA 402 drives' is the RPDO event timer: ``rpdo_watchdog_s``)
TOLERANT_CONFIG = """
[safety]
sensor_timeout_s = 1.0
heartbeat_timeout_s = 2.0
[scenario.truth.drives]
watchdog_s = 1.0
"""


def run_case(label: str, flags: tuple[str, ...], rate: float, duration: float,
             bus_timing: bool, root: Path) -> dict[str, Any]:
    """Run one case in real time and return its figures (or the one-line error)."""
    tag = f"{label.split(',')[0]}-{'timed' if bus_timing else 'bus'}-{int(rate)}"
    out = Path(tempfile.mkdtemp(prefix=f"{tag}-", dir=root))
    config = out.with_suffix(".toml")
    config.write_text(TOLERANT_CONFIG)
    timing = ["--bus-timing", "-b", str(BUS_TIMING_BITRATE)] if bus_timing else []
    cmd = [sys.executable, "-m", "wmr_hil", "run", *flags, "--trajectory", "circle",
           "--rate", str(rate), "--duration", str(duration), "--config", str(config),
           "--bus-kwargs", f"port={free_port()}", *timing, "--out", str(out / "run")]
    row: dict[str, Any] = {"case": label, "rate": rate, "bus_timing": bus_timing,
                           "utc": time.strftime("%H:%M", time.gmtime()),
                           "speed_us": max(python_speed_us(0.2))}
    result = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if result.returncode != 0:
        lines = result.stderr.strip().splitlines() or ["?"]
        row["failed"] = next((line for line in lines if "error" in line), lines[-1])
        return row
    summary = summarize_run(out / "run")
    run = json.loads((out / "run" / "run.json").read_text())
    row.update(tracking=summary["tracking"], timing=summary["timing"],
               exit_reason=run.get("controller_stats", {}).get("exit_reason"))
    return row


def _num(value: float | None, scale: float = 1.0, spec: str = ".0f") -> str:
    return "n/a" if value is None else format(value * scale, spec)


def format_table(rows: list[dict[str, Any]]) -> str:
    """Return the markdown table of the benchmark rows (a bold RMS error meets the target)."""
    head = ("| rate | drives | bus | steady RMS position [cm] | RMS heading [deg] | "
            "SYNC→torque p50 / p99 [µs] | slots skipped | bus load at 1 Mbit/s, estimated | "
            "modeled wire: load, SYNC→torque received p50 / p99 [µs] | UTC | "
            "Python speed [µs] |")
    cells = head.count("|") - 1
    lines = [head, "|---" * cells + "|"]
    for r in rows:
        bus = f"--bus-timing, {BUS_TIMING_BITRATE / 1e6:g} Mbit/s" if r["bus_timing"] else "as is"
        start = f"| {r['rate']:.0f} Hz | {r['case']} | {bus} |"
        end = f" {r['utc']} | {r['speed_us']:.0f} |"
        if "failed" in r:
            lines.append(f"{start} run failed: {r['failed']} |" + " |" * (cells - 6) + end)
            continue
        tr, ti = r["tracking"], r["timing"]
        rms = tr["rms_position_m"]
        rms_text = _num(rms, 100, ".2f")
        if rms is not None and rms < TARGET_RMS_POSITION_M:
            rms_text = f"**{rms_text}**"
        cycles = max(1, ti["cycles"] + ti["skipped_slots"])
        modeled = (f"{_num(ti['bus_load_measured'], 100)} %, "
                   f"{_num(ti['received_latency_p50_us'])} / "
                   f"{_num(ti['received_latency_p99_us'])}" if r["bus_timing"] else "")
        lines.append(
            f"{start} {rms_text} | {_num(tr['rms_heading_deg'], 1, '.2f')} | "
            f"{_num(ti['latency_p50_us'])} / {_num(ti['latency_p99_us'])} | "
            f"{ti['skipped_slots']} ({100 * ti['skipped_slots'] / cycles:.2f} %) | "
            f"{_num(ti['bus_load_1mbit'], 100)} % | {modeled} |{end}")
    return "\n".join(lines)


def main() -> None:
    """Run the cases and print (and with --write, store) the table."""
    parser = ArgumentParser(prog="python -m benchmarks.cia402",
                            description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0, help="seconds per run (60)")
    parser.add_argument("--rates", type=float, nargs="+", default=[1000.0, 500.0],
                        help="control rates [Hz] (1000 500)")
    parser.add_argument("--no-bus-timing", action="store_true",
                        help="skip the --bus-timing runs")
    parser.add_argument("--write", action="store_true", help=f"also write {REPORT}")
    args = parser.parse_args()
    if args.duration <= 0:
        parser.error("--duration must be positive")
    measured = provenance()
    load_before = os.getloadavg()[0]
    root = Path(tempfile.mkdtemp(prefix="wmr-cia402-"))
    modes = (False,) if args.no_bus_timing else (False, True)
    rows = [run_case(label, flags, rate, args.duration, timed, root)
            for rate in args.rates for timed in modes for label, flags in CASES]
    text = (f"CiA 402 drives against the native ones in real time, {args.duration:g} s per "
            "run, circle from the default start (0.3 m / 15° off), host-local udp_multicast, "
            "watchdogs widened to 1 s so that host stalls are measured, not fatal, "
            f"{platform.machine()} {platform.python_implementation()} "
            f"{platform.python_version()}, {measured}, host load average "
            f"{load_before:.1f} before and {os.getloadavg()[0]:.1f} after on "
            f"{os.cpu_count()} CPUs, "
            f"`{shlex.join(['python', '-m', 'benchmarks.cia402', *sys.argv[1:]])}`. "
            f"Target: steady RMS position error below {100 * TARGET_RMS_POSITION_M:g} cm "
            "(bold). SYNC→torque is the controller's (SYNC sent to the torques sent: for "
            "cia402 the RPDOs, for native TORQUE_L/R); the modeled one is from SYNC handed "
            "over to the later torque frame's modeled delivery (drivers.timedbus.WireStats, "
            "which knows the native SYNC and torque frames only: n/a for cia402).\n\n"
            f"{format_table(rows)}\n")
    publish(text, REPORT, args.write)


if __name__ == "__main__":
    main()
