"""``wmr-hil sweep`` for real: a ``dask scheduler`` and two ``dask worker`` processes on
127.0.0.1, the local cluster of the default, resuming, failed runs, and a run's command that
reproduces its figures exactly."""

from __future__ import annotations

import math
import os
import re
import shlex
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import pytest

from logs.summary import summarize_run
from tests.conftest import free_port
from wmr_hil.sweep import flatten

pytestmark = pytest.mark.slow

#: 2 draws x 2 cells of 2 s: one cell loses nearly every frame (the sensor watchdog ends it)
TINY_STUDY = """
[study]
name = "tiny"
samples = 2
seed = 7

[run]
duration_s = 2.0

[vary]
"pose.dx_m" = { uniform = [-0.5, 0.5] }
"pose.dtheta_deg" = { uniform = [-30.0, 30.0] }
noise = { uniform = [0.5, 3.0], scales = ["scenario.truth.gyro.noise_density"] }
"faults.plant.drop" = { grid = [0.0, 0.97] }
"""
DASK = str(Path(sys.executable).with_name("dask"))


def tiny_study(folder: Path) -> Path:
    path = folder / "tiny.toml"
    path.write_text(TINY_STUDY)
    return path


def sweep(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "wmr_hil", "sweep", *argv],
                          capture_output=True, text=True, timeout=600, check=False)


def results(folder: Path) -> list[dict[str, Any]]:
    return pq.read_table(folder / "results.parquet").to_pylist()


def stop(proc: subprocess.Popen[bytes]) -> None:
    """SIGTERM to the process (its own group: nothing else), then wait."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture
def dask_cluster(tmp_path: Path) -> Iterator[str]:
    """A ``dask scheduler`` and two single-threaded ``dask worker`` processes on 127.0.0.1,
    each in its own process group, stopped by pid."""
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    logs = [open(tmp_path / f"dask-{name}.log", "wb")  # noqa: SIM115 - closed below
            for name in ("scheduler", "worker-1", "worker-2")]
    procs = [subprocess.Popen([DASK, "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard"], stdout=logs[0], stderr=subprocess.STDOUT,
                              start_new_session=True, cwd=tmp_path)]
    try:
        for log in logs[1:]:
            procs.append(subprocess.Popen(
                [DASK, "worker", address, "--nthreads", "1", "--nworkers", "1",
                 "--host", "127.0.0.1", "--no-dashboard", "--local-directory",
                 str(tmp_path / "dask-worker-space")], stdout=log, stderr=subprocess.STDOUT,
                start_new_session=True, cwd=tmp_path))
        from dask.distributed import Client

        deadline = time.monotonic() + 120
        while True:
            try:
                with Client(address, timeout="5s") as client:
                    client.wait_for_workers(2, timeout=60)
                break
            except (OSError, TimeoutError):
                if time.monotonic() > deadline:
                    raise
                time.sleep(1.0)
        yield address
    finally:
        for proc in reversed(procs):
            stop(proc)
        for log in logs:
            log.close()


def test_a_study_on_a_dask_scheduler_and_two_workers(tmp_path: Path, dask_cluster: str) -> None:
    out = tmp_path / "results"
    study = tiny_study(tmp_path)
    result = sweep(str(study), "--scheduler", dask_cluster, "--out", str(out))
    assert result.returncode == 0, result.stderr
    rows = results(out)
    assert sorted(row["run_id"] for row in rows) == [
        "d00000-g00", "d00000-g01", "d00001-g00", "d00001-g01"]
    assert len({row["worker"] for row in rows}) == 2, "both workers ran runs"
    by_cell = {cell: [row for row in rows if row["cell"] == cell] for cell in (0, 1)}
    for row in by_cell[0]:
        assert row["status"] == "ok", row["reason"]
        assert row["timing.cycles"] == 2000
        assert 0.0 < row["tracking.rms_position_m"] < 1.0
        assert row["param.faults.plant.drop"] == 0.0
    for row in by_cell[1]:  # recorded with its one-line reason; the study went on
        assert row["status"] == "fault" and row["exit_status"] == 3
        assert "sensor watchdog" in row["reason"] and "\n" not in row["reason"]
    # the draws' seeds and values are shared by their cells (common random numbers)
    first = {row["cell"]: row for row in rows if row["draw"] == 0}
    assert first[0]["seed"] == first[1]["seed"]
    assert first[0]["param.pose.dx_m"] == first[1]["param.pose.dx_m"]
    assert "4/4 runs, 2 not ok" in result.stderr
    # started again on the same folder: nothing left to run
    again = sweep(str(study), "--scheduler", dask_cluster, "--out", str(out))
    assert again.returncode == 0, again.stderr
    assert "(4 done already)" in again.stderr
    assert results(out) == rows


def test_the_default_local_cluster_keeps_to_127_0_0_1_and_keeps_the_worst_logs(
        tmp_path: Path) -> None:
    out = tmp_path / "results"
    result = sweep(str(tiny_study(tmp_path)), "--samples", "1", "--out", str(out),
                   "--keep-logs", "worst:1")
    assert result.returncode == 0, result.stderr
    scheduler = re.search(r"Dask scheduler (\S+), dashboard (\S+)", result.stderr)
    assert scheduler is not None, result.stderr
    assert scheduler[1].startswith("tcp://127.0.0.1:")
    assert scheduler[2].startswith("http://127.0.0.1:")
    rows = {row["run_id"]: row for row in results(out)}
    assert set(rows) == {"d00000-g00", "d00000-g01"}
    assert len({row["worker"] for row in rows.values()}) >= 1
    worst = rows["d00000-g01"]  # the run that lost its frames
    assert worst["logs"] == str(out / "logs" / "d00000-g01")
    assert (Path(worst["logs"]) / "controller.mcap").exists()
    assert rows["d00000-g00"]["logs"] is None


def test_a_runs_command_reproduces_its_figures_exactly(tmp_path: Path) -> None:
    out = tmp_path / "results"
    result = sweep(str(tiny_study(tmp_path)), "--samples", "1", "--workers", "1",
                   "--out", str(out))
    assert result.returncode == 0, result.stderr
    row = next(r for r in results(out) if r["status"] == "ok")
    argv = shlex.split(row["command"])
    assert argv[:4] == ["wmr-hil", "run", "--lockstep", "--in-process"]
    again = subprocess.run([sys.executable, "-m", "wmr_hil", *argv[1:]], capture_output=True,
                           text=True, timeout=300, check=False, env={**os.environ})
    assert again.returncode == 0, again.stderr
    folder = Path(next(a for a in argv if a.startswith("--out="))[len("--out="):])
    figures = flatten({k: v for k, v in summarize_run(folder).items() if k != "run"})
    compared = 0
    for name, value in figures.items():
        if name == "launch_to_first_sync_s":  # wall clock
            continue
        if isinstance(value, float) and math.isnan(value):
            assert math.isnan(row[name]), name
        else:
            assert row[name] == value, name
        compared += 1
    assert compared > 30


#: 4 runs long enough (10 s simulated) for a worker to be killed in the middle of one
LONG_STUDY = """
[study]
name = "long"
samples = 4
seed = 3

[run]
duration_s = 10.0

[vary]
"pose.dx_m" = { uniform = [-0.3, 0.3] }
"""


def test_the_runs_of_a_killed_worker_are_run_again(tmp_path: Path, dask_cluster: str) -> None:
    from dask.distributed import Client

    study = tmp_path / "long.toml"
    study.write_text(LONG_STUDY)
    out = tmp_path / "results"
    proc = subprocess.Popen([sys.executable, "-m", "wmr_hil", "sweep", str(study),
                             "--scheduler", dask_cluster, "--out", str(out)],
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        with Client(dask_cluster, timeout="10s") as client:
            deadline = time.monotonic() + 300
            running: dict[str, list[str]] = {}
            while not any(keys for keys in running.values()):
                assert time.monotonic() < deadline, "no run started"
                assert proc.poll() is None, proc.communicate()[1]
                time.sleep(0.2)
                # a lambda: sent by value, as the workers cannot import the tests
                running = client.run(lambda dask_worker: [
                    str(ts.key) for ts in dask_worker.state.executing])
            victim, keys = next((w, k) for w, k in running.items() if k)
            pid = client.run(os.getpid, workers=[victim])[victim]
        time.sleep(1.0)  # inside the run (of seconds), not at its start
        os.kill(pid, signal.SIGKILL)
        _, stderr = proc.communicate(timeout=600)
    finally:
        stop(proc)
    assert proc.returncode == 0, stderr
    rows = {row["run_id"]: row for row in results(out)}
    assert sorted(rows) == ["d00000-g00", "d00001-g00", "d00002-g00", "d00003-g00"]
    for row in rows.values():
        assert row["status"] == "ok", row["reason"]
        assert row["timing.cycles"] == 10000
    killed = [key.rsplit("-", 2)[-2] + "-" + key.rsplit("-", 1)[-1] for key in keys]
    lost = re.search(r"worker \S+ lost while running .*", stderr)
    assert lost is not None, stderr
    for run_id in killed:
        assert rows[run_id]["retries"] >= 1, rows[run_id]
        assert run_id in lost[0]
    assert sum(row["retries"] for row in rows.values()) >= len(killed)
    assert re.search(r"4 runs: 4 ok, 0 not ok, \d+ run again after a lost worker", stderr)
