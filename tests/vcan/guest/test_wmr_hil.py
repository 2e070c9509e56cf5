"""``wmr-hil run`` on SocketCAN vcan0: auto selection, lock-step and real time, candump
decoded with drivers/wmr.dbc, injected junk rejected and counted, kernel filters in effect.

Runs inside the QEMU guest (software emulation: seconds per Python start-up, tens of
milliseconds per cycle), so the rates are reduced (lock-step at 50 Hz, real time at 10 Hz
with watchdogs widened to match) and nothing here judges timing.
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from tests.vcan.guest.peers import CHANNEL

pytestmark = [pytest.mark.vcan, pytest.mark.timeout(600)]

REPO = Path(__file__).resolve().parents[3]
WMR_DBC = REPO / "drivers" / "wmr.dbc"
#: run folders must live on the 9p share, not in the guest's TMPDIR tmpfs
RUNS = REPO / "tests" / "vcan" / ".cache" / "runs"


def _run_folder(name: str) -> Path:
    folder = RUNS / f"{name}-{time.time_ns()}"
    folder.parent.mkdir(parents=True, exist_ok=True)
    return folder


def _wmr_hil(*argv: str, timeout: float = 400) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "wmr_hil", "run", *argv],
                          capture_output=True, text=True, timeout=timeout, check=False)


#: real time under emulation: watchdogs wide enough for a 10 Hz loop on a slow CPU
SLOW_GUEST_CONFIG = """
[safety]
sensor_timeout_s = 3.0
heartbeat_timeout_s = 10.0
handshake_timeout_s = 120.0
[scenario.truth.drives]
watchdog_s = 3.0
"""


def _summary(folder: Path) -> dict[str, Any]:
    """The summary ``wmr-hil run`` computed at the end of the run (in run.json)."""
    return dict(json.loads((folder / "run.json").read_text())["summary"])


@pytest.mark.skipif(shutil.which("candump") is None, reason="can-utils is not installed")
def test_lockstep_run_on_auto_chosen_vcan0_decodes_completely_with_wmr_dbc() -> None:
    folder = _run_folder("lockstep")
    capture = folder.with_suffix(".candump.log")
    with open(capture, "w") as stream:
        candump = subprocess.Popen(["candump", "-L", CHANNEL], stdout=stream)
        try:
            time.sleep(1.0)
            result = _wmr_hil("--lockstep", "--rate", "50", "--duration", "8",
                              "--out", str(folder))
        finally:
            time.sleep(1.0)
            candump.terminate()
            candump.wait(30)
    assert result.returncode == 0, result.stderr
    run = json.loads((folder / "run.json").read_text())
    assert run["run"]["bus"]["interface"] == "socketcan"
    assert run["run"]["bus"]["channel"] == "vcan0"
    assert "vcan0 exists" in run["run"]["bus"]["reason"]
    summary = _summary(folder)
    assert summary["tracking"]["cycles_joined"] == 400
    assert summary["tracking"]["rms_position_m"] < 0.02
    lines = capture.read_text().splitlines()
    assert len(lines) >= 400 * 6, f"candump captured only {len(lines)} frames"
    decoded = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line",
                              str(WMR_DBC)], input="\n".join(lines) + "\n",
                             capture_output=True, text=True, timeout=300, check=True)
    out = decoded.stdout.splitlines()
    assert len(out) == len(lines)
    undecoded = [line for line in out if "::" not in line or "Unknown" in line]
    assert not undecoded, f"{len(undecoded)} frames did not decode, e.g. {undecoded[0]}"


def _inject(stop: threading.Event, counts: dict[str, int]) -> None:
    """cansend junk on an unrelated ID and wrong-DLC frames on ours until ``stop``."""
    frames = {"unrelated": "123#DEADBEEF", "encoder_dlc": "181#0102",
              "torque_dlc": "201#00"}
    while not stop.is_set():
        for name, frame in frames.items():
            subprocess.run(["cansend", CHANNEL, frame], check=True)
            counts[name] += 1
        stop.wait(0.2)


@pytest.mark.skipif(shutil.which("cansend") is None, reason="can-utils is not installed")
def test_real_time_run_on_vcan0_rejects_injected_frames_and_kernel_filters_junk() -> None:
    folder = _run_folder("realtime")
    config = folder.with_suffix(".toml")
    config.write_text(SLOW_GUEST_CONFIG)
    stop = threading.Event()
    counts = {"unrelated": 0, "encoder_dlc": 0, "torque_dlc": 0}
    injector = threading.Thread(target=_inject, args=(stop, counts), daemon=True)
    proc = subprocess.Popen([sys.executable, "-m", "wmr_hil", "run", "-i", "socketcan",
                             "-c", CHANNEL, "--rate", "10", "--duration", "10", "--config",
                             str(config), "--out", str(folder)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        # inject only once both processes are on the bus (the controller has logged)
        deadline = time.monotonic() + 300
        while not (folder / "controller.mcap").exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        injector.start()
        _, stderr = proc.communicate(timeout=400)
    finally:
        stop.set()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    assert counts["encoder_dlc"] > 0
    run = json.loads((folder / "run.json").read_text())
    controller = run["controller_stats"]["rejected_frames"]
    plant = run["plant_stats"]["rejected_frames"]
    assert controller.get("wrong_dlc", 0) > 0, controller
    assert plant.get("wrong_dlc", 0) > 0, plant
    # 0x123 is no ID of ours: the kernel filters keep it out of both processes entirely
    assert "unknown_id" not in controller and "not_accepted" not in controller
    assert "unknown_id" not in plant and "not_accepted" not in plant
    # Under software emulation a 10 Hz loop skips slots and its tracking is not meaningful
    # (tracking is checked in the lock-step run above, timing only on the host): the
    # figures must be there and finite, and are printed with the guest's output.
    tracking = _summary(folder)["tracking"]
    print(f"real time on vcan0 under emulation: {tracking}")
    assert tracking["cycles_joined"] > 0
    assert math.isfinite(tracking["rms_position_m"])
    assert math.isfinite(tracking["rms_heading_deg"])


@pytest.mark.timeout(1500)  # Python start-up alone takes minutes on a loaded host
def test_lockstep_bus_timing_run_on_vcan0_records_an_explained_wire() -> None:
    """The bus-time model over the kernel's vcan0 (lock-step, --bus-timing --log-frames):
    the recorded /can/frames wire times have no overlap and every wait is explained by
    frames on the wire that won arbitration, in each node's record.

    Not asserted: that both nodes recorded the same wire. Under emulation they do not: a
    heartbeat the plant sent during the handshake, before it saw SYNC 0, reaches the
    controller after it sent SYNC 0, so the controller times it and the plant does not
    (docs/bus-timing.md §4); and the plant stops before the controller's last frames."""
    import numpy as np

    from logs.reader import read_topic_table
    folder = _run_folder("bus-timing")
    result = _wmr_hil("-i", "socketcan", "-c", CHANNEL, "--lockstep", "--rate", "50",
                      "--duration", "2", "--bus-timing", "--log-frames", "--out", str(folder),
                      timeout=1200)
    assert result.returncode == 0, result.stderr
    run = json.loads((folder / "run.json").read_text())
    assert run["run"]["bus"]["channel"] == CHANNEL
    tables = {}
    for process in ("plant", "controller"):
        table = read_topic_table(folder / f"{process}.mcap", "/can/frames")
        keep = np.isfinite(table["bus_start_s"])
        tables[process] = {k: np.asarray(v)[keep] for k, v in table.items()}
    for frames in tables.values():
        _check_wire(frames)
    assert run["controller_stats"]["bus_timing"]["frames"] >= 100 * 6


def _check_wire(frames: dict[str, Any]) -> None:
    """No two frames on the wire at once; from hand-over to SOF the wire was busy without a
    gap, with frames of a lower identifier (or the node's own earlier one)."""
    import numpy as np
    order = np.argsort(frames["bus_start_s"], kind="stable")
    start, end, wait, ids = (frames[k][order] for k in ("bus_start_s", "bus_end_s",
                                                         "bus_wait_s", "id"))
    assert start.size >= 100 * 6
    idle = end + 3 / 1e6
    assert np.all(start[1:] >= idle[:-1] - 1e-12), "two frames on the wire at once"
    enqueued = start - wait
    for i in np.flatnonzero(wait > 1e-12):
        during = (start < start[i]) & (idle > enqueued[i] + 1e-12)
        assert np.all(ids[during & (start >= enqueued[i] - 1e-12)] <= ids[i])
        covered = enqueued[i]
        for j in np.flatnonzero(during):
            assert start[j] <= covered + 1e-12, "an idle gap while a frame waited"
            covered = max(covered, idle[j])
        assert covered >= start[i] - 1e-12
