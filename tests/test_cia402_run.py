"""End-to-end runs of ``wmr-hil run --drives cia402``: the controller as CANopen NMT master and
SYNC producer against the plant's emulated CiA 402 drives, over a host-local
``udp_multicast`` bus.

Lock-step is the correctness test: deterministic (two runs write byte-identical logs), the
plant's truth joined with the controller's cycles on ``seq``, the robot tracking its
reference on odometry alone. A short real-time run shows the same wiring on the wall clock
(behaviour only: no timing is asserted).
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.backends import driver_class
from drivers.robot import load_robot
from logs.reader import read_topic_table
from tests.conftest import free_port

pytestmark = pytest.mark.slow

#: lock-step runs [s]: long enough for the law to pull in the start offset (0.3 m, 15 deg)
LOCKSTEP_S = 3.0


def _run(folder: Path, port: int, *flags: str, drives: str = "cia402"
         ) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "wmr_hil", "run", "--drives", drives, "--bus-kwargs",
         f"port={port}", "--out", str(folder), *flags],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish(proc: subprocess.Popen[str]) -> None:
    try:
        _, stderr = proc.communicate(timeout=600)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        raise
    assert proc.returncode == 0, stderr


def _digests(folder: Path) -> dict[str, str]:
    return {name: hashlib.sha256((folder / name).read_bytes()).hexdigest()
            for name in ("controller.mcap", "plant.mcap")}


@pytest.fixture(scope="module")
def lockstep_runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """Two lock-step cia402 runs of the same seed (``--log-frames``) and one of the native
    drives on odometry alone (``--sensors none``, the sensors cia402 runs with), side by
    side, each on its own bus."""
    folders = [tmp_path_factory.mktemp("lockstep") / "run" for _ in range(3)]
    flags = ("--lockstep", "--duration", str(LOCKSTEP_S), "--seed", "7")
    procs = [_run(folders[0], free_port(), *flags, "--log-frames"),
             _run(folders[1], free_port(), *flags, "--log-frames"),
             _run(folders[2], free_port(), *flags, "--sensors", "none", drives="native")]
    for proc in procs:
        _finish(proc)
    return folders[0], folders[1], folders[2]


def test_a_lockstep_run_is_deterministic(lockstep_runs: tuple[Path, Path, Path]) -> None:
    first, second, _ = lockstep_runs
    assert _digests(first) == _digests(second)  # --log-frames included: from the first SYNC
    frames = read_topic_table(first / "plant.mcap", "/can/frames")
    assert frames["id"][0] == 0x080 and len(frames["id"]) > round(LOCKSTEP_S * 1000)


def test_a_lockstep_run_moves_the_robot_as_the_native_drives_do(
        lockstep_runs: tuple[Path, Path, Path]) -> None:
    """The same law, model and odometry behind another wire: the poses agree to a fraction
    of a millimetre (the CiA 402 torque acts one period later, as CiA 301's synchronous RPDO
    does, and its encoder has 0x608F's resolution)."""
    cia402, _, native = lockstep_runs
    poses = [read_topic_table(folder / "plant.mcap", "/plant/truth")
             for folder in (cia402, native)]
    n = round(LOCKSTEP_S * 1000)
    for pose in poses:
        assert pose["seq"][:n].tolist() == list(range(n))
    for name in ("x3", "y3"):
        assert np.abs(poses[0][name][:n] - poses[1][name][:n]).max() < 1e-3, name
    assert np.abs(poses[0]["theta3"][:n] - poses[1]["theta3"][:n]).max() < 1e-3


def test_a_lockstep_run_joins_the_plant_on_seq_and_completes_clean(
        lockstep_runs: tuple[Path, Path, Path]) -> None:
    folder, _, _ = lockstep_runs
    run: dict[str, Any] = json.loads((folder / "run.json").read_text())
    cycles = read_topic_table(folder / "controller.mcap", "/control/cycle")
    truth = read_topic_table(folder / "plant.mcap", "/plant/truth")
    n = round(LOCKSTEP_S * 1000)
    assert cycles["seq"].tolist() == list(range(n))
    # the plant numbers the SYNCs it got: one per cycle (the last ones are the disarm's)
    assert set(cycles["seq"].tolist()) <= set(truth["seq"].tolist())
    summary = run["summary"]
    assert summary["tracking"]["cycles_joined"] == n
    assert summary["faults"]["exit_reason"] == "run completed"
    assert summary["faults"]["rejected_frames"] == {"controller": {}, "plant": {}}
    assert summary["timing"]["deadline_misses"] == 0
    # odometry alone, on the drives' encoder increments: the estimate follows the truth
    assert summary["estimator"]["rms_position_m"] < 1e-3
    stats = run["controller_stats"]["drives"]
    assert stats["backend"] == "cia402" and stats["commands"] == n
    assert stats["stale_frames"] == 0 and stats["duplicate_frames"] == 0
    assert {node["nmt_state"] for node in stats["nodes"].values()} == {"OPERATIONAL"}


def test_a_real_time_run_tracks_and_reports_the_backend(tmp_path: Path) -> None:
    folder = tmp_path / "run"
    robot = tmp_path / "robot.toml"
    # a watchdog wide enough for this loaded machine's stalls (as the conformance suite)
    robot.write_text((Path(__file__).parents[1] / "drivers" / "robot.toml").read_text()
                     .replace("rpdo_watchdog_s = 0.1 ", "rpdo_watchdog_s = 0.3 "))
    config = tmp_path / "tolerant.toml"
    config.write_text("[safety]\nsensor_timeout_s = 1.0\nheartbeat_timeout_s = 2.0\n")
    _finish(_run(folder, free_port(), "--rate", "200", "--duration", "3", "--robot",
                 str(robot), "--config", str(config)))
    run = json.loads((folder / "run.json").read_text())
    report = run["controller"]["drive_report"]
    cls = driver_class("cia402")
    description = load_robot(robot)
    assert report["name"] == "cia402" and report["synchronous"] is True
    assert report["command_watchdog_s"] == 0.3
    assert report["frame_ids"] == sorted(cls.frame_ids(description))
    assert report["frame_rates"]["SYNC"] == 200.0
    assert report["frame_lengths"]["SYNC"] == 1  # the counter (0x1019)
    assert report["settings"]["node_ids"] == [1, 2]
    cycles = read_topic_table(folder / "controller.mcap", "/control/cycle")
    cmd = np.abs(cycles["tau1_cmd"]) + np.abs(cycles["tau2_cmd"])
    assert cmd.max() > 0.0
    assert run["summary"]["faults"]["exit_reason"] == "run completed"
    # the SYNC counter numbers the plant's samples by the controller's cycle, also across
    # the slots a loaded machine skips: every cycle joins its truth
    timing = run["summary"]["timing"]
    assert run["summary"]["tracking"]["cycles_joined"] == timing["cycles"]
    events = read_topic_table(folder / "controller.mcap", "/events")
    assert "armed" in list(events["name"])
