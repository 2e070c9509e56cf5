"""Wire faults in lock-step runs on the modeled wire (``--bus-timing --faults``): error frames
on the recorded wire, bus-off, a rogue node starving SYNC or delaying what is above it, the
refusals, and byte-identical logs for a seed. Real processes on the host-local bus."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.bustime import frame_bits
from logs.reader import read_topic_table
from tests.conftest import free_port
from tests.test_bustime import ref_classic

BIT = 1e-6  # 1 Mbit/s


def wmr_hil(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "wmr_hil", *argv], capture_output=True,
                          text=True, timeout=300, check=False)


def run(folder: Path, duration: str, faults: str, *extra: str) -> subprocess.CompletedProcess[str]:
    return wmr_hil("run", "--lockstep", "--duration", duration, "-i", "udp_multicast",
                   "--bus-kwargs", f"port={free_port()}", "--bus-timing", "--faults", faults,
                   *extra, "--out", str(folder))


def stats(folder: Path) -> dict[str, Any]:
    return json.loads((folder / "run.json").read_text())["controller_stats"]


RUNS = {
    # name: (duration, faults, extra flags, expected exit status)
    "errors": ("0.6", "error_frames=0.05,error_bit=crc,plant.bus_off=0.3s:0.02s",
               ("--log-frames",), 0),
    "seed_a": ("0.5", "error_frames=0.03,error_bit=random,rogue=0x150:300us@0.2s:0.1s", (), 0),
    "seed_b": ("0.5", "error_frames=0.03,error_bit=random,rogue=0x150:300us@0.2s:0.1s", (), 0),
    "starve": ("1.0", "rogue=0x001@0.3s", (), 3),
    "blackout": ("0.8", "rogue=0x001@0.3s:0.15s", (), 0),
    "low": ("0.5", "rogue=0x190:250us@0.1s", ("--log-frames",), 0),
    "controller_off": ("0.8", "controller.bus_off=0.3s:0.15s", (), 0),
}


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("busfaults")
    folders = {}
    for name, (duration, faults, extra, status) in RUNS.items():
        folder = root / name
        result = run(folder, duration, faults, *extra)
        assert result.returncode == status, (name, result.stderr)
        folders[name] = folder
    return folders


def test_error_frames_lengthen_the_recorded_wire_by_the_iso_bit_counts(
        runs: dict[str, Path]) -> None:
    folder = runs["errors"]
    wire = read_topic_table(folder / "controller.mcap", "/can/wire")
    frames = read_topic_table(folder / "plant.mcap", "/can/frames")
    errors = wire["kind"] == "error"
    assert errors.sum() > 50
    for i in np.flatnonzero(errors):
        # error_bit=crc: the flag starts right after the ACK delimiter, so the attempt kept
        # the wire for the frame's bits to there (built literally, independently), then
        # 6 + 6 flag bits and 8 delimiter bits; 3 of intermission follow
        data = bytes.fromhex(wire["data"][i])
        length = ref_classic(int(wire["id"][i]), data)[0] - 3  # SOF .. last EOF bit
        assert wire["error_bit"][i] == length - 7
        assert wire["error_s"][i] - wire["bus_start_s"][i] == pytest.approx((length - 7) * BIT)
        assert wire["bus_end_s"][i] - wire["error_s"][i] == pytest.approx(20 * BIT)
        assert wire["bus_idle_s"][i] - wire["bus_end_s"][i] == pytest.approx(3 * BIT)
    # frames and destroyed attempts together: one thing on the wire at a time
    timed = np.isfinite(frames["bus_start_s"])
    starts = np.concatenate([frames["bus_start_s"][timed], wire["bus_start_s"][errors]])
    idles = np.concatenate([frames["bus_end_s"][timed] + 3 * BIT, wire["bus_idle_s"][errors]])
    order = np.argsort(starts, kind="stable")
    starts, idles = starts[order], idles[order]
    _, first = np.unique(starts, return_index=True)  # a frame is in tx and rx records once
    starts, idles = starts[first], idles[first]
    assert np.all(starts[1:] >= idles[:-1] - 1e-12)
    # each destroyed frame went later, after its error frame, or was lost (bus-off,
    # overwritten by its node's next one)
    lost = wire["kind"] == "lost"
    for i in np.flatnonzero(errors):
        same = (frames["id"] == wire["id"][i]) & (frames["data"] == wire["data"][i]) & timed
        gone = lost & (wire["id"] == wire["id"][i]) & (wire["data"] == wire["data"][i])
        assert (np.any(frames["bus_start_s"][same] >= wire["bus_idle_s"][i] - 1e-12)
                or np.any(gone))
    figures = stats(folder)["bus_timing"]["faults"]
    assert figures["error_frames"] == int(errors.sum())


def test_a_bus_off_window_drives_the_plant_to_bus_off_and_back(runs: dict[str, Path]) -> None:
    folder = runs["errors"]
    events = read_topic_table(folder / "controller.mcap", "/events")
    plant = [m for n, m in zip(events["name"], events["message"], strict=True)
             if n == "wire.plant"]
    i = plant.index("plant bus-off (TEC 256, REC 0)")
    assert plant[i - 1].startswith("plant error-passive (TEC 1")
    assert plant[i + 1] == "plant error-active (TEC 0, REC 0)"
    figures = stats(folder)["bus_timing"]["faults"]
    assert figures["bus_off_episodes"] >= 1 and figures["lost_bus_off"] > 0
    assert figures["nodes"]["plant"]["bus_off_episodes"] == figures["bus_off_episodes"]
    # what the controller then sees: cycles without the plant's sensor frames
    assert stats(folder)["missing_sensor_cycles"] > 0
    wire = read_topic_table(folder / "controller.mcap", "/can/wire")
    off = np.flatnonzero((wire["kind"] == "state") & (wire["state"] == "off"))
    back = np.flatnonzero((wire["kind"] == "state") & (wire["state"] == "active")
                          & (wire["node"] == "plant"))
    # the wire is busy (the controller's frames) or idle: recovery takes 128 x 11 bits
    # of recessive runs at least
    for a in off:
        later = back[wire["t"][back] > wire["t"][a]]
        assert wire["t"][later[0]] - wire["t"][a] >= 128 * 11 * BIT - 1e-12


def test_a_controller_in_bus_off_sends_no_sync_and_no_torque(runs: dict[str, Path]) -> None:
    """150 ms of a controller driven to bus-off again and again: the plant gets no SYNC (no
    sample: a gap in /plant/truth), the drives no torque (their 100 ms watchdog)."""
    folder = runs["controller_off"]
    s = stats(folder)
    figures = s["bus_timing"]["faults"]
    assert figures["nodes"]["controller"]["bus_off_episodes"] == figures["bus_off_episodes"] > 1
    assert figures["nodes"]["controller"]["state"] == "active"  # recovered after the window
    assert 140 <= s["missing_sensor_cycles"] <= 160
    truth = read_topic_table(folder / "plant.mcap", "/plant/truth")
    assert np.max(np.diff(truth["t_plant"])) > 0.1
    assert {"drive_left.watchdog", "drive_right.watchdog"} <= set(
        read_topic_table(folder / "plant.mcap", "/events")["name"])


def test_the_same_seed_gives_byte_identical_logs_with_wire_faults(
        runs: dict[str, Path]) -> None:
    for log in ("plant.mcap", "controller.mcap"):
        assert (runs["seed_a"] / log).read_bytes() == (runs["seed_b"] / log).read_bytes(), log
    figures = stats(runs["seed_a"])["bus_timing"]["faults"]
    assert figures["error_frames"] > 0 and figures["rogue_frames"] > 0


def test_a_rogue_at_id_1_starves_sync_and_the_controller_stops_safely(
        runs: dict[str, Path]) -> None:
    """From 0.3 s no SYNC wins arbitration: the plant never sees one, the controller gets
    no sensor frames, its watchdog trips 250 ms later (exit 3). (Its E-stop has the rogue's identifier,
    0x001: the model's tie-break lets it go.)"""
    s = stats(runs["starve"])
    assert s["exit_reason"] == "sensor watchdog"
    assert s["missing_sensor_cycles"] == 250
    figures = s["bus_timing"]["faults"]
    assert figures["lost_overwritten"] >= 250  # SYNCs overwritten by the next one
    rogue_s = frame_bits(0x001, b"\x55" * 8).bits * BIT
    assert figures["rogue_frames"] == pytest.approx(0.25 / rogue_s, rel=0.02)
    truth = read_topic_table(runs["starve"] / "plant.mcap", "/plant/truth")
    assert np.max(truth["t_plant"]) < 0.3  # no SYNC, no sample


def test_a_short_blackout_trips_the_drives_watchdog_but_not_the_controllers(
        runs: dict[str, Path]) -> None:
    """150 ms without torque frames: each drive's command watchdog (100 ms) cuts its torque;
    the controller's sensor watchdog (250 ms) holds and the run completes."""
    folder = runs["blackout"]
    s = stats(folder)
    assert s["exit_reason"] is None or s["exit_reason"] == "run completed"
    assert 140 <= s["missing_sensor_cycles"] <= 160
    events = read_topic_table(folder / "plant.mcap", "/events")
    names = set(events["name"])
    assert {"drive_left.watchdog", "drive_right.watchdog"} <= names


def test_a_rogue_at_a_low_priority_delays_only_the_frames_above_it(
        runs: dict[str, Path]) -> None:
    folder = runs["low"]
    frames = read_topic_table(folder / "plant.mcap", "/can/frames")
    timed = np.isfinite(frames["bus_start_s"])
    ids, wait = frames["id"][timed], frames["bus_wait_s"][timed]
    rogue_s = frame_bits(0x190, b"\x55" * 8).bits * BIT
    figures = stats(folder)["bus_timing"]
    for can_id, w in figures["wait_us"].items():
        if int(can_id, 16) < 0x190 and can_id != "0x190":
            # above the rogue in priority: at most the one rogue frame already on the wire
            # more than without it (the cycle's own frames ahead of it: < 1 period)
            assert w["max"] * 1e-6 < 1e-3
    above = np.isin(ids, [0x201, 0x202])
    assert np.max(wait[above]) > np.max(wait[ids == 0x181]) + rogue_s
    assert figures["faults"]["rogue_frames"] > 1000


@pytest.mark.parametrize(("flags", "message"), [
    (["--faults", "error_frames=0.1"], "need --bus-timing"),
    (["--bus-timing", "--faults", "rogue=0x001"], "ID[:PERIOD]@START"),
    (["--bus-timing", "--faults", "error_bit=0"], "crc, end, random or a bit number"),
    (["--bus-timing", "--faults", "plant.rogue=0x1@1s"], "the bus's, not a role's"),
    (["--bus-timing", "--faults", "plant.bus_off=2"], "a time like"),
    (["--bus-timing", "--fd", "--data-bitrate", "5000000", "--faults",
      "error_frames=0.1,error_bit=40"], "inside the data phase"),
])
def test_bad_wire_faults_get_one_line_and_exit_2(tmp_path: Path, flags: list[str],
                                                  message: str) -> None:
    result = wmr_hil("run", "--lockstep", "-i", "udp_multicast", *flags,
                     "--out", str(tmp_path / "run"))
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], lines
    assert not (tmp_path / "run").exists()


def test_wire_faults_in_real_time_are_refused_naming_why() -> None:
    from drivers.errors import ConfigError
    from drivers.faults import load_faults
    from drivers.timedbus import BusTimingConfig, check_faults
    from drivers.wire import BusTiming
    with pytest.raises(ConfigError, match="need --lockstep: the real-time shared wire"):
        check_faults(BusTimingConfig(BusTiming()), load_faults("rogue=0x001@1s", None),
                     lockstep=False)


@pytest.mark.parametrize("name", ["errors", "low"])
def test_both_nodes_recorded_the_same_wire_with_wire_faults(runs: dict[str, Path],
                                                            name: str) -> None:
    """Both models drew the same errors and placed the same frames, to the bit."""
    def rows(process: str) -> list[tuple[Any, ...]]:
        t = read_topic_table(runs[name] / f"{process}.mcap", "/can/frames")
        keep = np.isfinite(t["bus_start_s"])
        return sorted(zip(t["bus_start_s"][keep], t["bus_end_s"][keep], t["id"][keep],
                          t["data"][keep], strict=True))
    plant = rows("plant")
    assert len(plant) > 1000 and plant == rows("controller")


def test_the_wire_keys_resolve_per_role_with_the_role_overriding() -> None:
    from drivers.faults import Rogue, load_faults
    wire = load_faults("error_frames=0.1,plant.error_frames=0.2,error_bit=end,"
                       "controller.error_bit=40,plant.bus_off=1s:10ms,"
                       "rogue=0x050:200us@2s:1s,plant.ids=ENCODER_L", None).wire
    assert wire.error_frames == {"plant": 0.2, "controller": 0.1}
    assert wire.error_bit == {"plant": "end", "controller": 40}
    assert wire.bus_off == {"plant": ((1.0, 0.01),)}
    assert wire.rogue is not None and wire.rogue.period_s == pytest.approx(200e-6)
    assert wire.rogue == Rogue(0x050, wire.rogue.period_s, 2.0, 1.0)
    assert wire.selects("plant", 0x181) and not wire.selects("plant", 0x182)
    assert wire.selects("controller", 0x080)  # default: the periodic frames
    table = load_faults(None, {"rogue": "0x001@1s", "plant": {"bus_off": ["1s:1ms", "2s"]}})
    assert table.wire.bus_off["plant"] == ((1.0, 0.001), (2.0, float("inf")))
