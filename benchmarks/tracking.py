"""Tracking benchmark: every controller on the same lock-step runs (issue "Hierarchical").

Runs ``wmr-hil run --lockstep --in-process`` for every trajectory × scenario × controller (default:
circle, figure-eight, line × ideal, default, mismatch, payload × hierarchical,
hierarchical-paper, kanayama-pi, backstepping), 60 s each from the default start 0.3 m /
15° off the reference, two runs at a time, and computes from the logs: RMS and max position
error of the axle midpoint and RMS heading error after the settling window (20 s; 30 s for
``payload``, whose 10 kg arrive at 20 s), the time to enter and stay within 5 cm, the control
effort ∫(τ1² + τ2²) dt of the applied torques, and the share of saturated cycles. The
markdown table goes to stdout and, with ``--write``, to ``docs/benchmarks/tracking.md``
(with the commit and time it measured), together with the XY paths and the tracking error
of the paper's claim (:data:`CLAIM`: figure-eight, default scenario, the default law, from
the offset start) as ``tracking_from_offset_xy.png`` and ``tracking_from_offset_error.png``,
drawn by ``wmr-logs report``'s own figures.

    python -m benchmarks.tracking            # full table (48 runs, two at a time)
    python -m benchmarks.tracking --duration 20 --trajectories circle --jobs 2
"""

from __future__ import annotations

import concurrent.futures
import itertools
import math
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import DOCS, free_port, provenance, publish
from drivers.argparser import ArgumentParser
from logs.reader import read_topic_table
from logs.summary import RunLogs, summarize_run

REPORT = DOCS / "tracking.md"
TRAJECTORIES = ("circle", "figure-eight", "line")
SCENARIOS = ("ideal", "default", "mismatch", "payload")
CONTROLLERS = ("hierarchical", "hierarchical-paper", "kanayama-pi", "backstepping")
#: the case whose plots go with the table: (trajectory, scenario, controller)
CLAIM = ("figure-eight", "default", "hierarchical")
#: ``wmr-logs report`` figure -> the file it is written to in docs/benchmarks/
CLAIM_FIGURES = {"xy.png": "tracking_from_offset_xy.png",
                 "tracking_error.png": "tracking_from_offset_error.png"}

def window_for(scenario: str, duration: float) -> float:
    """Start of the steady-state window [s] for ``scenario``."""
    start = 30.0 if scenario == "payload" else 20.0
    return min(start, duration / 2.0)


def run_case(trajectory: str, scenario: str, controller: str, duration: float,
             seed: int, root: Path) -> dict[str, Any]:
    """Run one lock-step case and return its metrics."""
    out = root / f"{trajectory}-{scenario}-{controller}"
    # --in-process: the same logs, byte for byte, as the two-process run (tests/test_engine.py)
    cmd = [sys.executable, "-m", "wmr_hil", "run", "--lockstep", "--in-process",
           "--duration", str(duration),
           "--trajectory", trajectory, "--scenario", scenario, "--controller", controller,
           "--seed", str(seed), "--bus-kwargs", f"port={free_port()}", "--out", str(out)]
    result = subprocess.run(cmd, capture_output=True, text=True, check=False)
    row: dict[str, Any] = {"trajectory": trajectory, "scenario": scenario,
                           "controller": controller, "status": result.returncode}
    if result.returncode != 0:
        row["error"] = result.stderr.strip().splitlines()[-1] if result.stderr else "?"
        return row
    window = window_for(scenario, duration)
    summary = summarize_run(out, window_start_s=window)
    truth = read_topic_table(out / "plant.mcap", "/plant/truth")
    command = read_topic_table(out / "controller.mcap", "/control/command")
    dt = float(np.median(np.diff(truth["t"])))
    effort = float(np.sum(truth["tau1"] ** 2 + truth["tau2"] ** 2) * dt)
    row.update(summary["tracking"])
    row["effort_N2m2s"] = effort
    row["saturated_share"] = float(np.mean(command["saturated"]))
    return row


def draw_claim(run: Path) -> list[Path]:
    """Draw :data:`CLAIM_FIGURES` of the run folder ``run`` into docs/benchmarks/."""
    from logs.report import FIGURES  # matplotlib: only when the plots are written

    logs = RunLogs(run)
    written = []
    for spec in FIGURES:
        if spec.file in CLAIM_FIGURES:
            path = DOCS / CLAIM_FIGURES[spec.file]
            spec.draw(logs).savefig(path, metadata={"Software": None})
            written.append(path)
    return written


def format_table(rows: list[dict[str, Any]]) -> str:
    """Return the markdown table of the benchmark rows."""
    head = ("| trajectory | scenario | controller | RMS pos [mm] | max pos [mm] | RMS heading "
            "[deg] | settle ≤ 5 cm [s] | ∫τ² [N²m²s] | saturated |")
    lines = [head, "|---" * (head.count("|") - 1) + "|"]

    def num(value: Any, scale: float = 1.0, fmt: str = ".2f") -> str:
        if value is None or (isinstance(value, float) and not math.isfinite(value)):
            return "—"
        return format(value * scale, fmt)

    for r in rows:
        if r["status"] != 0:
            lines.append(f"| {r['trajectory']} | {r['scenario']} | {r['controller']} | "
                         f"failed: {r.get('error', '')} | | | | | |")
            continue
        lines.append(
            f"| {r['trajectory']} | {r['scenario']} | {r['controller']} | "
            f"{num(r['rms_position_m'], 1000)} | {num(r['max_position_m'], 1000)} | "
            f"{num(r['rms_heading_deg'], 1, '.3f')} | {num(r['settle_time_s'], 1, '.1f')} | "
            f"{num(r['effort_N2m2s'], 1, '.0f')} | {num(r['saturated_share'], 100, '.1f')} % |")
    return "\n".join(lines)


def main() -> None:
    """Run the benchmark and print (and with --write, store) the table."""
    parser = ArgumentParser(prog="python -m benchmarks.tracking",
                            description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--trajectories", nargs="+", default=list(TRAJECTORIES))
    parser.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    parser.add_argument("--controllers", nargs="+", default=list(CONTROLLERS))
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--jobs", type=int, default=2, help="runs at a time (2 cores: 2)")
    parser.add_argument("--write", action="store_true", help=f"also write {REPORT}")
    args = parser.parse_args()
    measured = provenance()
    root = Path(tempfile.mkdtemp(prefix="wmr-tracking-"))
    cases = list(itertools.product(args.trajectories, args.scenarios, args.controllers))
    with concurrent.futures.ThreadPoolExecutor(args.jobs) as pool:
        futures = [pool.submit(run_case, *case, args.duration, args.seed, root)
                   for case in cases]
        rows = []
        for i, future in enumerate(futures):
            rows.append(future.result())
            print(f"  {i + 1}/{len(cases)} done", file=sys.stderr)
    table = format_table(rows)
    text = (f"Lock-step, {args.duration:.0f} s runs from 0.3 m / 15° off the reference, seed "
            f"{args.seed}, EKF in the loop; steady-state window from 20 s (payload: 30 s); "
            f"{measured}. `{shlex.join(['python', '-m', 'benchmarks.tracking', *sys.argv[1:]])}`"
            f"; run folders in {root}.\n\n{table}\n")
    publish(text, REPORT, args.write)
    claim = root / "-".join(CLAIM)
    if args.write and (claim / "plant.mcap").exists():
        for path in draw_claim(claim):
            print(f"wrote {path}", file=sys.stderr)


if __name__ == "__main__":
    main()
