"""``wmr-hil sweep STUDY.toml``: a study's runs on Dask, their summaries in one Parquet file.

Each run is a task: the in-process lock-step engine (:mod:`wmr_hil.engine`) in a Dask
worker, summary only (no log written), on a :class:`~distributed.LocalCluster` of one
single-threaded worker process per core by default, or on the cluster of
``--scheduler tcp://HOST:PORT``. ``DIR/results.parquet`` gets one row per run
(:func:`result_row`), rewritten as results come in; a study started again on the same
folder skips the runs it has. A run that raises is a row with status ``failed`` and its
one-line reason, and the study goes on; the runs of a worker that is lost are run again by
the scheduler (``distributed.scheduler.allowed-failures``), each loss reported on stderr
and counted in the run's ``retries`` (:class:`Retries`). ``--keep-logs all`` writes
every run's logs, ``worst:N`` runs the N worst again at the end with logs, into
``DIR/logs/<run id>``.
"""

from __future__ import annotations

import argparse
import datetime
import gc
import json
import math
import os
import shutil
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from drivers.errors import ConfigError, WmrError

#: a run's status: completed; ended by the rig's own protection (a watchdog, a drive
#: fault: exit status 3 or 4, with a summary); raised (a bug, or input the checks missed)
STATUSES = ("ok", "fault", "failed")
#: the results are written at least this often while runs come in [s]
WRITE_EVERY_S = 10.0
#: a run's command: the first arguments (the rest are its files)
COMMAND_COLUMN = "command"


def add_sweep_parser(sub: Any) -> None:
    """Add ``sweep`` to the ``wmr-hil`` subcommands."""
    sweep = sub.add_parser("sweep", help="run a study's runs on Dask",
                           description=__doc__.splitlines()[0])
    sweep.add_argument("study", metavar="STUDY.toml", help="the study file")
    sweep.add_argument("--samples", type=int, metavar="N",
                       help="random draws (default: the study's [study] samples)")
    sweep.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                       help="an existing Dask scheduler (default: a local cluster, one "
                            "worker process per core)")
    sweep.add_argument("--workers", type=int, metavar="N",
                       help="local cluster: worker processes (default: one per core)")
    sweep.add_argument("--out", metavar="DIR",
                       help="results folder (default: studies/runs/<study>-<UTC time>); "
                            "an existing one is resumed")
    sweep.add_argument("--keep-logs", metavar="all|worst:N",
                       help="write the logs of every run, or run the N worst again with "
                            "logs at the end")


def parse_keep_logs(text: str | None) -> tuple[str, int]:
    """``all`` -> ("all", 0); ``worst:N`` -> ("worst", N); None -> ("none", 0).

    :raises ConfigError: for anything else
    """
    if text is None:
        return "none", 0
    if text == "all":
        return "all", 0
    kind, _, count = text.partition(":")
    if kind == "worst" and count.isdigit() and int(count) > 0:
        return "worst", int(count)
    raise ConfigError(f'expected --keep-logs all or worst:N (N > 0), but got "{text}"')


def flatten(summary: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """The summary's figures as dotted keys (``tracking.rms_position_m``); lists (the fault
    events) as JSON text."""
    out: dict[str, Any] = {}
    for key, value in summary.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten(value, name + "."))
        elif isinstance(value, list):
            out[name] = json.dumps(value, sort_keys=True)
        else:
            out[name] = value
    return out


def execute(command: Sequence[str], files: Mapping[str, str],
            logs: bool = False) -> dict[str, Any]:
    """Run one study run as its ``command`` says (a Dask task); return its figures.

    :param files: the run's configuration files by path, written where missing (a worker
        that does not share the results folder)
    :param logs: write the logs into the command's ``--out`` folder
    :returns: ``status``, ``reason``, ``exit_status``, ``wall_s``, ``worker_rss_mib`` (the
        worker's resident memory after the run), ``worker`` (its address) and the summary's
        figures (:func:`flatten`)
    """
    from drivers.cli import prepare_run_folder, update_run_json
    from wmr_hil.engine import InProcessRun
    from wmr_hil.study import run_namespace

    start = time.perf_counter()
    row: dict[str, Any] = {}
    try:
        for name, text in files.items():
            path = Path(name)
            if not path.exists():
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(text)
        folder = None
        if logs:
            out = next(a for a in command if a.startswith("--out="))[len("--out="):]
            folder = prepare_run_folder(out)
            update_run_json(folder, {"run": {"command": list(command), "in_process": True}})
        result = InProcessRun(run_namespace(command), folder).run()
        if result.summary is not None:
            row.update(flatten({k: v for k, v in result.summary.items() if k != "run"}))
        row["exit_status"] = result.status
        row["status"] = "ok" if result.status == 0 else "fault" if result.summary else "failed"
        row["reason"] = result.error
    except Exception as error:  # noqa: BLE001 - a failed run is a row, the study goes on
        text = str(error).splitlines()[0] if str(error) else ""
        row.update(status="failed", exit_status=2 if isinstance(error, WmrError) else 1,
                   reason=f"{type(error).__name__}: {text}"[:500])
    row["wall_s"] = time.perf_counter() - start
    gc.collect()
    row["worker_rss_mib"] = _rss_mib()
    row["worker"] = _worker_address()
    return row


def _worker_address() -> str | None:
    try:
        from distributed import get_worker

        return str(get_worker().address)
    except (ImportError, ValueError):  # not in a Dask worker
        return None


def _rss_mib() -> float:
    try:
        import psutil

        return float(psutil.Process().memory_info().rss) / 2**20
    except Exception:  # noqa: BLE001 - a figure, not a need
        return math.nan


def default_out(name: str) -> Path:
    """``studies/runs/<study>-<UTC time>``."""
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%SZ")
    return Path("studies") / "runs" / f"{name}-{stamp}"


class Results:
    """``DIR/results.parquet``: the rows so far, written atomically."""

    def __init__(self, folder: Path) -> None:
        self.path = folder / "results.parquet"
        self.rows: list[dict[str, Any]] = []
        if self.path.exists():
            import pyarrow as pa
            import pyarrow.parquet as pq

            try:
                self.rows = pq.read_table(self.path).to_pylist()
            except (pa.ArrowInvalid, OSError) as error:
                raise ConfigError(f"{self.path}: cannot read the results to resume: "
                                  f"{str(error).splitlines()[0]}") from None
            if self.rows and "run_id" not in self.rows[0]:
                raise ConfigError(f"{self.path} holds no study results (no run_id)")
        self._written = time.monotonic()

    def done(self) -> set[str]:
        """The run ids that have a row."""
        return {str(row["run_id"]) for row in self.rows}

    def add(self, row: dict[str, Any]) -> None:
        """Add a row; write the file when :data:`WRITE_EVERY_S` have passed."""
        self.rows.append(row)
        if time.monotonic() - self._written >= WRITE_EVERY_S:
            self.write()

    def replace(self, run_id: str, updates: Mapping[str, Any]) -> None:
        """Change the row of ``run_id``."""
        for row in self.rows:
            if row["run_id"] == run_id:
                row.update(updates)

    def write(self) -> None:
        """Write every row (columns: the union of the rows' keys, in a stable order)."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        columns = list(dict.fromkeys(name for row in self.rows for name in row))
        first = [c for c in ("run_id", "draw", "cell", "seed", "status", "reason",
                             "exit_status", COMMAND_COLUMN, "config") if c in columns]
        params = sorted(c for c in columns if c.startswith("param."))
        rest = [c for c in columns if c not in first and c not in params]
        order = first + params + rest
        table = pa.Table.from_pylist([{c: row.get(c) for c in order} for row in self.rows])
        tmp = self.path.with_suffix(".parquet.tmp")
        pq.write_table(table, tmp)
        os.replace(tmp, self.path)
        self._written = time.monotonic()


class Progress:
    """The progress line: runs done of the total, failures, runs per minute, ETA."""

    def __init__(self, total: int, done: int, stream: Any = sys.stderr) -> None:
        self.total = total
        self.done = done
        self.failed = 0
        self.new = 0
        self.start = time.monotonic()
        self.stream = stream
        self.live = bool(getattr(stream, "isatty", lambda: False)())
        self._shown = 0.0

    def update(self, status: str) -> None:
        """Count one run's result and show the line (a terminal: in place; else every
        30 s)."""
        self.done += 1
        self.new += 1
        self.failed += status != "ok"
        now = time.monotonic()
        if self.live or now - self._shown >= 30.0 or self.done == self.total:
            self._shown = now
            self.show()

    def line(self) -> str:
        """The line's text."""
        minutes = (time.monotonic() - self.start) / 60.0
        rate = self.new / minutes if minutes > 0 else 0.0
        left = self.total - self.done
        eta = f"{left / rate:.1f} min" if rate > 0 else "n/a"
        return (f"{self.done}/{self.total} runs, {self.failed} not ok, {rate:.1f} runs/min, "
                f"ETA {eta}")

    def show(self) -> None:
        """Print the line."""
        if self.live:
            print(f"\r  {self.line()}  ", end="", file=self.stream, flush=True)
        else:
            print(f"  {self.line()}", file=self.stream, flush=True)


class Retries:
    """The runs a lost worker was running, which the scheduler runs again (up to
    ``distributed.scheduler.allowed-failures`` times): counted per run, and each loss
    reported on stderr, from the scheduler's ``remove-worker`` events.

    :param client: the study's Dask client
    :param runs: the run id of each task key
    """

    def __init__(self, client: Any, runs: Mapping[str, str], stream: Any = sys.stderr) -> None:
        #: times each run was lost with its worker (run id -> count)
        self.counts: dict[str, int] = {}
        self._runs = runs
        self._stream = stream
        self._client = client
        client.subscribe_topic("all", self._event)

    def close(self) -> None:
        """Unsubscribe (before the client closes: else the scheduler fails to send the
        client's own removal, with a traceback on stderr)."""
        self._client.unsubscribe_topic("all")

    def _event(self, event: tuple[float, Any]) -> None:
        message = event[1]
        if (not isinstance(message, dict) or message.get("action") != "remove-worker"
                or message.get("expected")):  # a worker closed on purpose runs nothing
            return
        lost = sorted(self._runs[key] for key in message.get("processing-tasks", ())
                      if key in self._runs)
        for run_id in lost:
            self.counts[run_id] = self.counts.get(run_id, 0) + 1
        if lost:
            print(f"wmr-hil sweep: worker {message.get('worker')} lost while running "
                  f"{len(lost)} run(s), run again: {', '.join(lost)}", file=self._stream,
                  flush=True)

    @property
    def total(self) -> int:
        """Runs run again so far (a run lost twice counts twice)."""
        return sum(self.counts.values())


def _client(args: argparse.Namespace) -> Any:
    from dask.distributed import Client, LocalCluster

    if args.scheduler:
        try:
            return Client(args.scheduler, timeout="10s"), None
        except (OSError, TimeoutError, ValueError) as error:
            raise ConfigError(f"cannot reach the Dask scheduler {args.scheduler}: "
                              f"{str(error).splitlines()[0]}") from None
    workers = args.workers or os.cpu_count() or 1
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                           host="127.0.0.1", dashboard_address="127.0.0.1:0",
                           silence_logs=40)
    return Client(cluster), cluster


def sweep(args: argparse.Namespace) -> int:
    """Run the study of ``args``; return the exit status."""
    from wmr_hil.study import load_study, run_command, run_files, shell_command

    keep, worst = parse_keep_logs(args.keep_logs)
    if args.workers is not None and (args.workers < 1 or args.scheduler):
        raise ConfigError("expected --workers N >= 1, and only without --scheduler")
    if args.scheduler is not None and not args.scheduler.startswith(("tcp://", "tls://")):
        raise ConfigError(f'expected --scheduler tcp://HOST:PORT, but got "{args.scheduler}"')
    study = load_study(args.study, args.samples)  # everything is checked before anything runs
    folder = Path(args.out) if args.out else default_out(study.name)
    marker = folder / "study.json"
    if marker.exists():
        try:
            known = json.loads(marker.read_text())
        except (OSError, ValueError):
            known = {}
        if not isinstance(known, dict) or known.get("digest") != study.digest or known.get("samples") != study.samples:
            raise ConfigError(f"{folder} holds the results of another study (or another "
                              f"--samples); give another --out")
    results = Results(folder)
    done = results.done()
    todo = [spec for spec in study.runs if spec.run_id not in done]
    # the cluster first: a scheduler that cannot be reached leaves no results folder
    client, cluster = _client(args) if todo or worst else (None, None)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(study.path, folder / "study.toml")
        marker.write_text(json.dumps({"name": study.name, "digest": study.digest,
                                      "samples": study.samples, "seed": study.seed,
                                      "runs": len(study.runs)}, indent=2) + "\n")
    except OSError as error:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
        raise ConfigError(f"cannot write the results folder {folder}: {error}") from None
    print(f"wmr-hil sweep: study {study.name}, {len(study.runs)} runs ({len(done)} done "
          f"already); results in {folder / 'results.parquet'}", file=sys.stderr)
    commands = {spec.run_id: run_command(study, spec, folder) for spec in study.runs}
    progress = Progress(len(study.runs), len(done))
    retries: Retries | None = None
    try:
        if todo:
            from dask.distributed import as_completed

            assert client is not None
            print(f"wmr-hil sweep: Dask scheduler {client.scheduler.address}, dashboard "
                  f"{client.dashboard_link}", file=sys.stderr)
            futures = {}
            keys = {spec.run_id: f"wmr-run-{study.digest}-{spec.run_id}" for spec in todo}
            retries = Retries(client, {key: run_id for run_id, key in keys.items()})
            for spec in todo:
                command = commands[spec.run_id]
                config, robot = run_files(folder, spec)
                files = {str(p): p.read_text() for p in (config, robot) if p is not None}
                future = client.submit(execute, command, files, keep == "all",
                                       key=keys[spec.run_id], pure=False)
                futures[future] = spec
            for future in as_completed(futures):
                spec = futures[future]
                try:
                    figures = future.result()
                except Exception as error:  # noqa: BLE001 - e.g. KilledWorker: recorded
                    figures = {"status": "failed", "exit_status": 1,
                               "reason": f"{type(error).__name__}: "
                                         f"{str(error).splitlines()[0] if str(error) else ''}"}
                future.release()
                row = _row(spec, commands[spec.run_id], figures, shell_command, keep == "all")
                row["retries"] = retries.counts.get(spec.run_id, 0)
                results.add(row)
                progress.update(str(row["status"]))
            if progress.live:
                print(file=sys.stderr)
        results.write()
        if worst:
            _keep_worst(client, results, worst)
            results.write()
    finally:
        if retries is not None:
            retries.close()
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    rows = results.rows
    ok = sum(row["status"] == "ok" for row in rows)
    rerun = sum(int(row.get("retries") or 0) for row in rows)
    again = f", {rerun} run again after a lost worker" if rerun else ""
    print(f"wmr-hil sweep: {len(rows)} runs: {ok} ok, {len(rows) - ok} not ok{again}; "
          f"{folder / 'results.parquet'}", file=sys.stderr)
    return 0


def _row(spec: Any, command: list[str], figures: Mapping[str, Any], shell_command: Any,
         logs: bool) -> dict[str, Any]:
    """A run's row: its id, draw, cell, seed, parameters, command, config and figures."""
    config = next(a for a in command if a.startswith("--config="))[len("--config="):]
    out = next(a for a in command if a.startswith("--out="))[len("--out="):]
    return {"run_id": spec.run_id, "draw": spec.draw, "cell": spec.cell, "seed": spec.seed,
            **{f"param.{k}": v for k, v in spec.params.items()},
            COMMAND_COLUMN: shell_command(command), "config": config,
            "logs": out if logs else None, **figures}


def _keep_worst(client: Any, results: Results, count: int) -> None:
    """Run the ``count`` worst runs again with their logs."""
    import shlex

    from logs.study import worst_runs

    chosen = worst_runs(results.rows, count)
    print(f"wmr-hil sweep: running the {len(chosen)} worst runs again with logs",
          file=sys.stderr)
    futures = [client.submit(execute, shlex.split(str(row[COMMAND_COLUMN])), {}, True,
                             pure=False) for row in chosen]
    for row, future in zip(chosen, futures, strict=True):
        future.result()
        out = next(a for a in shlex.split(str(row[COMMAND_COLUMN]))
                   if a.startswith("--out="))[len("--out="):]
        results.replace(str(row["run_id"]), {"logs": out})
