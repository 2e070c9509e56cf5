"""The in-process lock-step engine: the same logs as two processes, and its summary."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from logs.reader import read_topic_table
from logs.summary import summarize_run
from wmr_hil.__main__ import build_parser
from wmr_hil.engine import InProcessRun

pytestmark = pytest.mark.slow

#: frame loss and delay in lock-step: the fault barrier must work on the virtual bus too
FAULTS = "drop=0.05"


def wmr_hil(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "wmr_hil", *argv], capture_output=True,
                          text=True, timeout=240, check=False)


def comparable(summary: dict[str, Any]) -> str:
    """The summary without its run's name and the launch-time figure (wall clock)."""
    rest = {k: v for k, v in summary.items() if k not in ("run", "launch_to_first_sync_s")}
    return json.dumps(rest, sort_keys=True)


@pytest.mark.parametrize("extra", [(), ("--faults", FAULTS, "--scenario", "payload"),
                                   ("--log-frames", "--faults", FAULTS)],
                         ids=["default", "faults-payload", "log-frames"])
def test_in_process_logs_equal_the_two_process_logs_byte_for_byte(
        tmp_path: Path, bus_port: int, extra: tuple[str, ...]) -> None:
    common = ("run", "--lockstep", "--duration", "3", "--seed", "11", *extra)
    two = wmr_hil(*common, "--bus-kwargs", f"port={bus_port}", "--out", str(tmp_path / "two"))
    assert two.returncode == 0, two.stderr
    one = wmr_hil(*common, "--in-process", "--out", str(tmp_path / "one"))
    assert one.returncode == 0, one.stderr
    for log in ("plant.mcap", "controller.mcap"):
        assert (tmp_path / "one" / log).read_bytes() == (tmp_path / "two" / log).read_bytes(), \
            f"{log} differs between the in-process and the two-process run"
    assert "tracking" in one.stdout
    if "--log-frames" in extra:  # from the first SYNC on, in either process
        frames = read_topic_table(tmp_path / "one" / "plant.mcap", "/can/frames")
        assert frames["id"][0] == 0x080 and len(frames["id"]) > 3000
    if extra:  # the faults did something
        stats = json.loads((tmp_path / "one" / "run.json").read_text())["controller_stats"]
        assert sum(stats["faults_injected"].values()) > 0


def test_summary_only_run_gives_the_summary_of_its_logs(tmp_path: Path) -> None:
    argv = ["run", "--lockstep", "--duration", "3", "--seed", "5", "--faults", FAULTS]
    args = build_parser().parse_args(argv)
    kept = InProcessRun(args, tmp_path).run()
    memory = InProcessRun(args, None).run()
    assert kept.status == memory.status == 0
    assert memory.summary is not None
    assert comparable(memory.summary) == comparable(summarize_run(tmp_path))
    assert memory.summary["timing"]["cycles"] == 3000
    assert math.isfinite(memory.summary["tracking"]["rms_position_m"])


def test_in_process_refuses_real_time_in_one_line(tmp_path: Path) -> None:
    result = wmr_hil("run", "--in-process", "--duration", "1", "--out", str(tmp_path / "x"))
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "--in-process needs --lockstep" in result.stderr
    assert not (tmp_path / "x").exists()
