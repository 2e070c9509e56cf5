"""Study throughput: the in-process engine per core, and ``wmr-hil sweep`` on Dask.

Targets (issue 29): at least 8 simulated seconds per wall second per worker core; parallel
efficiency at least 85 % from 1 to 2 workers; per-run scheduling overhead at most 1 % of a
run; worker memory flat over a study. Measured here:

* the engine: one in-process lock-step run of ``--duration`` s, summary only: simulated
  seconds per CPU second of the process and per wall second (a loaded machine's wall clock
  counts other processes' time too), and the two-process ``wmr-hil run --lockstep`` of the
  same length for comparison (``--compare``);
* its profile (cProfile, on the process's CPU time) over ``--profile-duration`` s: the top
  entries by own time;
* ``wmr-hil sweep --scheduler`` of ``--runs`` runs of ``--run-duration`` s on a
  LocalCluster of 1 and of 2 worker processes started before (its start timed apart):
  simulated seconds per wall second of the sweep, the parallel efficiency (throughput with
  2 / twice that with 1), the per-run scheduling overhead (from the scheduler's task
  stream: the workers' time between their runs' tasks plus the tasks' time outside the
  runs, per run, as a share of a run; each worker's first task, which imports the engine,
  apart: once per worker, not per run) and each worker's resident memory after its first
  and its last run.

``python -m benchmarks.sweep --write`` stores the table in docs/benchmarks/sweep.md, with
the commit, the date and the host's load average (the conditions).
"""

from __future__ import annotations

import argparse
import cProfile
import io
import itertools
import os
import pstats
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks.common import DOCS, free_port, provenance, publish

STUDY = """
[study]
name = "bench"
samples = {runs}
seed = 1

[run]
duration_s = {duration}

[vary]
"pose.dx_m" = {{ uniform = [-0.3, 0.3] }}
"""


def engine_run(duration: float) -> dict[str, float]:
    """One in-process run, summary only: wall and CPU seconds."""
    from wmr_hil.__main__ import build_parser
    from wmr_hil.engine import InProcessRun

    args = build_parser().parse_args(["run", "--lockstep", "--duration", str(duration)])
    run = InProcessRun(args, None)
    wall, cpu = time.perf_counter(), time.process_time()
    result = run.run()
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    assert result.status == 0, result.error
    return {"wall_s": wall, "cpu_s": cpu, "per_wall": duration / wall,
            "per_cpu": duration / cpu}


def two_process_run(duration: float) -> float:
    """Wall seconds of ``wmr-hil run --lockstep`` (two processes, logs written)."""
    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        subprocess.run([sys.executable, "-m", "wmr_hil", "run", "--lockstep", "--duration",
                        str(duration), "--bus-kwargs", f"port={free_port()}", "--out",
                        str(Path(folder) / "run")], check=True, capture_output=True)
        return time.perf_counter() - start


def profile(duration: float, top: int = 15) -> str:
    """The top ``top`` entries by own time of one in-process run of ``duration`` s."""
    from wmr_hil.__main__ import build_parser
    from wmr_hil.engine import InProcessRun

    args = build_parser().parse_args(["run", "--lockstep", "--duration", str(duration)])
    run = InProcessRun(args, None)
    # the process's CPU time, not the wall clock: on a loaded host the wall clock charges
    # the time the process waited for a CPU to whatever function it was in
    profiler = cProfile.Profile(time.process_time)
    profiler.enable()
    run.run()
    profiler.disable()
    stream = io.StringIO()
    stats = pstats.Stats(profiler, stream=stream)
    total = sum(row[2] for row in stats.stats.values())  # type: ignore[attr-defined]
    entries = sorted(stats.stats.items(), key=lambda kv: kv[1][2],  # type: ignore[attr-defined]
                     reverse=True)[:top]
    lines = ["| function | calls | own time [s] | share | per call [us] |",
             "|---|---:|---:|---:|---:|"]
    root = str(Path(__file__).resolve().parent.parent) + os.sep
    for (file, line, name), (_, calls, own, _cum, _) in entries:
        where = file.replace(root, "").split("site-packages/")[-1]
        lines.append(f"| `{where}:{line}({name})` | {calls} | {own:.2f} | "
                     f"{100 * own / total:.1f} % | {1e6 * own / max(calls, 1):.1f} |")
    return "\n".join(lines) + f"\n\nProfiled total: {total:.2f} s of own CPU time (the " \
                              "profiler's overhead included)."


def study(workers: int, runs: int, duration: float) -> dict[str, Any]:
    """A study of ``runs`` runs on a LocalCluster of ``workers`` processes, started first
    (its start is timed apart: ``startup_s``); the scheduler's task stream gives each run's
    span on its worker."""
    import pyarrow.parquet as pq
    from dask.distributed import Client, LocalCluster, get_task_stream

    from wmr_hil.sweep import sweep

    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "bench.toml"
        path.write_text(STUDY.format(runs=runs, duration=duration))
        start = time.perf_counter()
        with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                          host="127.0.0.1", dashboard_address="127.0.0.1:0",
                          silence_logs=40) as cluster, Client(cluster) as client:
            startup = time.perf_counter() - start
            args = argparse.Namespace(study=str(path), samples=None,
                                      scheduler=cluster.scheduler_address, workers=None,
                                      out=str(Path(folder) / "out"), keep_logs=None)
            with get_task_stream(client) as stream:
                start = time.perf_counter()
                sweep(args)
                elapsed = time.perf_counter() - start
            tasks = [task for task in stream.data if str(task["key"]).startswith("wmr-run-")]
        rows = pq.read_table(Path(folder) / "out" / "results.parquet").to_pylist()
    busy = sum(row["wall_s"] for row in rows)
    memory: dict[str, list[float]] = {}
    for row in rows:
        memory.setdefault(str(row["worker"]), []).append(float(row["worker_rss_mib"]))
    return {"workers": workers, "runs": len(rows), "ok": sum(r["status"] == "ok" for r in rows),
            "startup_s": startup, "elapsed_s": elapsed, "busy_s": busy,
            "run_s": busy / len(rows), **task_figures(tasks, rows),
            "sim_per_wall": runs * duration / elapsed, "memory": memory}


def task_figures(tasks: list[dict[str, Any]], rows: list[dict[str, Any]]) -> dict[str, float]:
    """From the task stream, summed over the workers: ``gaps_s``, the time between the end
    of one run's task and the start of the worker's next (the scheduler's and the
    transfers' share); ``outside_s``, the time in a task outside its run (its compute time
    less the row's ``wall_s``: the collection and the memory figure after a run) but for
    each worker's first task; ``first_s``, that of the first tasks (their imports too)."""
    wall = {str(row["run_id"]): float(row["wall_s"]) for row in rows}
    spans: dict[str, list[tuple[float, float, str]]] = {}
    for task in tasks:
        run_id = "-".join(str(task["key"]).rsplit("-", 2)[-2:])
        for ss in task["startstops"]:
            if ss["action"] == "compute":
                spans.setdefault(str(task["worker"]), []).append(
                    (ss["start"], ss["stop"], run_id))
    gaps = outside = first = 0.0
    for worker_spans in spans.values():
        worker_spans.sort()
        gaps += sum(max(0.0, nxt[0] - prev[1])
                    for prev, nxt in itertools.pairwise(worker_spans))
        extra = [max(0.0, stop - begin - wall.get(run_id, 0.0))
                 for begin, stop, run_id in worker_spans]
        first += extra[0]
        outside += sum(extra[1:])
    return {"gaps_s": gaps, "outside_s": outside, "first_s": first}


def scheduling_overhead(result: dict[str, Any]) -> float:
    """Per-run overhead as a share of a run: the workers' time between runs and in a task
    outside its run (:func:`task_figures`; a worker's first task's imports apart, once per
    worker), per run, over the mean run time."""
    return (result["gaps_s"] + result["outside_s"]) / result["runs"] / result["run_s"]


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; print (and with ``--write`` store) its table."""
    parser = argparse.ArgumentParser(prog="python -m benchmarks.sweep",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0,
                        help="the engine's run [s] (60)")
    parser.add_argument("--profile-duration", type=float, default=10.0,
                        help="the profiled run [s] (10)")
    parser.add_argument("--runs", type=int, default=20, help="runs per study (20)")
    parser.add_argument("--run-duration", type=float, default=60.0,
                        help="each study run [s] (60)")
    parser.add_argument("--compare", action="store_true",
                        help="also time the two-process lock-step run")
    parser.add_argument("--write", action="store_true",
                        help="store the table in docs/benchmarks/sweep.md")
    args = parser.parse_args(argv)
    load_before = os.getloadavg()
    engine = engine_run(args.duration)
    two = two_process_run(args.duration) if args.compare else None
    top = profile(args.profile_duration)
    one = study(1, args.runs, args.run_duration)
    both = study(2, args.runs, args.run_duration)
    load_after = os.getloadavg()
    efficiency = both["sim_per_wall"] / (2 * one["sim_per_wall"])
    lines = [
        "# Study throughput (benchmarks/sweep.py)", "",
        (f"{provenance()}; {os.cpu_count()} CPUs, load average (1 min) "
        f"{load_before[0]:.1f} before and {load_after[0]:.1f} after. Command: "
        f"`python -m benchmarks.sweep --duration {args.duration:g} --profile-duration "
        f"{args.profile_duration:g} --runs {args.runs} --run-duration {args.run_duration:g}"
        f"{' --compare' if args.compare else ''} --write`."), "",
        ("Targets (issue 29): >= 8 simulated s per wall s per worker core; >= 85 % parallel "
        "efficiency from 1 to 2 workers; <= 1 % per-run scheduling overhead; worker memory "
        "flat over a study. On a loaded host the wall-clock figures count other processes' "
        "time; the engine's per-CPU-second figure does not."), "",
        "## The engine (one in-process lock-step run, summary only)", "",
        "| run [s] | wall [s] | CPU [s] | simulated s per wall s | simulated s per CPU s |",
        "|---:|---:|---:|---:|---:|",
        (f"| {args.duration:g} | {engine['wall_s']:.1f} | {engine['cpu_s']:.1f} | "
        f"{engine['per_wall']:.2f} | **{engine['per_cpu']:.2f}** |"), ""]
    if two is not None:
        lines += [(f"Two-process `wmr-hil run --lockstep` (logs written) of the same length: "
                  f"{two:.1f} s wall, {args.duration / two:.2f} simulated s per wall s."), ""]
    lines += ["## Studies on a LocalCluster", "",
              ("| workers | runs (ok) | elapsed [s] | cluster start [s] | simulated s per "
              "wall s | per worker | scheduling overhead per run | first run's imports "
              "per worker [s] | worker RSS first -> last run [MiB] |"),
              "|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for result in (one, both):
        workers = result["workers"]
        overhead = scheduling_overhead(result)
        rss = "; ".join(f"{values[0]:.0f} -> {values[-1]:.0f}"
                        for values in result["memory"].values())
        lines.append(f"| {workers} | {result['runs']} ({result['ok']}) | "
                     f"{result['elapsed_s']:.1f} | {result['startup_s']:.1f} | "
                     f"{result['sim_per_wall']:.2f} | {result['sim_per_wall'] / workers:.2f} | "
                     f"{100 * overhead:.1f} % | {result['first_s'] / workers:.1f} | {rss} |")
    lines += ["", f"Parallel efficiency 1 -> 2 workers: **{100 * efficiency:.0f} %**.", "",
              (f"## Profile of a {args.profile_duration:g} s in-process run (top entries by "
              "own time)"), "", top, ""]
    publish("\n".join(lines), DOCS / "sweep.md", args.write)
    return 0


if __name__ == "__main__":
    sys.exit(main())
