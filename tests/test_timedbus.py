"""--bus-timing: the flags and refusals, the pre-run fit check, and lock-step on the model.

The lock-step runs are real ``wmr-hil run`` processes on the host-local bus; their
``/can/frames`` records are checked against the wire's rules and between the two nodes.
"""

from __future__ import annotations

import argparse
import itertools
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import codec
from drivers.bus import BusChoice
from drivers.bustime import frame_bits
from drivers.errors import ConfigError
from drivers.protocol import NmtCommand
from drivers.timedbus import (
    BusTimingConfig,
    LockstepBusModel,
    check_frame_set,
    frame_time_bounds,
    resolve_bus_timing,
)
from drivers.wire import BusTiming
from logs.reader import read_topic_table
from plant_emulator.plant import Plant
from plant_emulator.scenarios import DEFAULT_INITIAL_OFFSET, initial_state, load_scenario
from tests.conftest import free_port

RUN_S = "0.5"


def wmr_hil(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "wmr_hil", *argv], capture_output=True,
                          text=True, timeout=240, check=False)


# -- flags and refusals ---------------------------------------------------------------------

@pytest.mark.parametrize(("flags", "message"), [
    (["--bus-timing", "-i", "socketcan", "-c", "can0"], "that bus has its own timing"),
    (["--bus-timing", "-i", "pcan", "-c", "PCAN_USBBUS1"], "that bus has its own timing"),
    (["--data-bitrate", "5000000"], "needs --fd"),
    (["-b", "0"], "-b/--bitrate > 0"),
    (["--bus-timing", "-b", "500000"], "does not fit 500 kbit/s classic at 1000 Hz"),
    (["--bus-timing", "--rate", "2000"], "does not fit 1000 kbit/s classic at 2000 Hz"),
    (["--bus-timing", "--rate", "1400", "--lockstep-compute-us", "200"],
     "one cycle does not fit"),
    (["--lockstep-compute-us", "10"], "parameter of --bus-timing"),
    (["--bus-timing", "--faults", "drop=0.01"], "bus faults (or dead_drive) is not modeled"),
])
def test_bad_bus_timing_flags_get_one_line_and_exit_2(tmp_path: Path, flags: list[str],
                                                      message: str) -> None:
    lockstep = [] if "-i" in flags else ["--lockstep", "-i", "udp_multicast"]
    result = wmr_hil("run", *lockstep, *flags, "--out", str(tmp_path / "run"))
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], result.stderr
    assert not (tmp_path / "run").exists()


def test_bus_timing_in_real_time_needs_the_host_local_bus() -> None:
    args = argparse.Namespace()
    for choice in (BusChoice("virtual", "x", {}, ""), BusChoice("socketcan", "vcan0", {}, "")):
        with pytest.raises(ConfigError, match="needs the host-local udp_multicast"):
            resolve_bus_timing(args, enabled=True, lockstep=False, choice=choice)
    assert resolve_bus_timing(args, enabled=True, lockstep=False, choice=BusChoice(
        "udp_multicast", "239.74.163.2", {"port": 1}, "")) is not None


def test_virtual_buses_are_accepted_and_rates_resolved() -> None:
    args = argparse.Namespace(bitrate=500_000, fd=True, data_bitrate=2_000_000)
    for choice in (BusChoice("udp_multicast", "239.74.163.2", {}, ""),
                   BusChoice("virtual", "x", {}, ""), BusChoice("socketcan", "vcan3", {}, "")):
        config = resolve_bus_timing(args, enabled=True, lockstep=True, choice=choice,
                                    compute_us=50)
        assert config == BusTimingConfig(BusTiming(500e3, 2e6, True), 50e-6)
    default = resolve_bus_timing(argparse.Namespace(), enabled=True, lockstep=True)
    assert default is not None and default.timing == BusTiming(1e6, None, False)


def test_fit_check_warns_above_70_percent_and_bounds_the_real_frames() -> None:
    assert check_frame_set(BusTimingConfig(BusTiming(1e6)), 1000) is None  # 67 % worst case
    warning = check_frame_set(BusTimingConfig(BusTiming(1e6, None, True)), 1000)
    assert warning is not None and "above 70 %" in warning
    for timing in (BusTiming(1e6), BusTiming(1e6, 5e6, True), BusTiming(5e5, None, True)):
        low, high = frame_time_bounds(timing, 8)
        for data in (bytes(8), b"\xff" * 8, b"\x55" * 8, bytes(range(8))):
            real = timing.times(timing.bits_of(codec.make_message(
                "ENCODER_L", {"position": 0, "velocity": 0.0, "seq": 0})))[1]
            assert low <= real <= high + 1e-12
            bits = frame_bits(0x181, data, fd=timing.fd, brs=timing.data_bitrate is not None)
            assert low <= timing.times(bits)[1] <= high + 1e-12


# -- the model, as each node evaluates it -----------------------------------------------------

def cycle_frames(k: int) -> tuple[list, list, list]:
    sync = [codec.make_message("SYNC", {"seq": k})]
    answer = [codec.make_message("IMU", {"yaw_rate": 0.1, "seq": k, "status": 0}),
              codec.make_message("ENCODER_L", {"position": 10 * k, "velocity": 1.0,
                                                  "seq": k}),
              codec.make_message("ENCODER_R", {"position": -k, "velocity": 2.0, "seq": k})]
    if k % 3 == 0:
        answer.insert(0, codec.make_message("HEARTBEAT_IMU", {"state": 1, "error": 0,
                                                                 "counter": k}))
    commands = [codec.make_message(name, {"torque": 0.5, "seq": k, "flags": 1})
                for name in ("TORQUE_L", "TORQUE_R")]
    return sync, answer, commands


def test_both_nodes_compute_the_same_wire_and_the_cycle_follows_causality() -> None:
    config = BusTimingConfig(BusTiming(500e3), compute_s=100e-6)
    records: dict[str, list] = {"controller": [], "plant": []}
    models = {}
    for role, record in records.items():
        model = LockstepBusModel(config, 2e-3)
        model.on_placed = record.append
        models[role] = model
    for k in range(6):
        sync, answer, commands = cycle_frames(k)
        for role, model in models.items():
            for msg in sync:
                model.controller_frame(msg)
            for msg in answer:
                model.plant_frame(msg)
            for msg in commands:
                model.controller_frame(msg)
    for model in models.values():
        model.flush()
    key = [(f.msg.arbitration_id, bytes(f.msg.data), f.start_s, f.end_s)
           for f in records["controller"]]
    assert key == [(f.msg.arbitration_id, bytes(f.msg.data), f.start_s, f.end_s)
                   for f in records["plant"]]
    frames = records["plant"]
    syncs = [f for f in frames if f.msg.arbitration_id == 0x080]
    assert [f.enqueued_s for f in syncs] == pytest.approx([k * 2e-3 for k in range(6)])
    for k, sync in enumerate(syncs):
        answer = [f for f in frames if f.node == "plant" and sync.end_s == f.enqueued_s]
        assert answer, f"cycle {k}: the answer is handed over at SYNC's end"
        ready = max(f.end_s for f in answer if f.msg.arbitration_id in (0x181, 0x182, 0x183))
        torques = [f for f in frames if f.msg.arbitration_id in (0x201, 0x202)
                   and f.enqueued_s > sync.start_s][:2]
        assert len(torques) == 2
        assert all(t.enqueued_s == pytest.approx(ready + 100e-6) for t in torques)


def test_a_cycle_that_overruns_its_period_lets_the_next_sync_win() -> None:
    # 125 kbit/s at 1 kHz: the cycle's frames take longer than the period
    config = BusTimingConfig(BusTiming(125e3))
    model = LockstepBusModel(config, 1e-3)
    placed: list = []
    model.on_placed = placed.append
    for k in range(3):
        sync, answer, commands = cycle_frames(k)
        for msg in sync:
            model.controller_frame(msg)
        for msg in answer:
            model.plant_frame(msg)
        for msg in commands:
            model.controller_frame(msg)
    model.flush()
    order = [f.msg.arbitration_id for f in placed]
    # SYNC 1 comes at 1 ms, in the middle of cycle 0's frames, and beats the torques
    assert order.index(0x080, 1) < order.index(0x201)
    # (a SYNC placed ahead of its sending is reported once it is sent)
    on_wire = sorted(placed, key=lambda f: f.start_s)
    assert all(b.start_s >= a.idle_s for a, b in itertools.pairwise(on_wire))
    # every frame once (3 cycles of 6, one heartbeat); SYNC 3, placed but never sent, is not
    assert len(on_wire) == 3 * 6 + 1


# -- the plant on the modeled wire ------------------------------------------------------------

def make_plant() -> Plant:
    from drivers.robot import load_robot
    scenario = load_scenario("ideal", load_robot())
    x0 = initial_state((0.0, 0.0, 0.0), DEFAULT_INITIAL_OFFSET, scenario.truth.robot)
    plant = Plant(scenario, x0, 1e-3, 1)
    plant.nmt(NmtCommand.ARM, 0)
    return plant


def test_advance_to_a_grid_point_is_advance_and_a_split_lands_on_time() -> None:
    a, b = make_plant(), make_plant()
    a.advance(8)
    b.advance_to(2e-3)
    assert a.truth() == b.truth() and a.t == b.t
    b.advance_to(2.1e-3)
    assert b.t == pytest.approx(2.1e-3, abs=1e-12)
    b.advance_to(2.5e-3)
    assert b.t == 2.5e-3  # back on the grid


def test_a_torque_applied_at_its_arrival_acts_from_then() -> None:
    speeds = []
    for arrival in (0.0, 0.4e-3, None):
        plant = make_plant()
        if arrival is not None:
            plant.advance_to(arrival)
            plant.command_torque(0, 2.0, True, 0)
        plant.advance_to(1e-3)
        speeds.append(plant.truth()["phi1_dot"])
    assert speeds[0] > speeds[1] > speeds[2]


# -- lock-step runs -------------------------------------------------------------------------

@pytest.fixture(scope="module")
def timed_runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """Lock-step runs on the modeled wire: with --log-frames, without, and with again."""
    root = tmp_path_factory.mktemp("bus_timing")
    folders = []
    for name, extra in (("frames", ["--log-frames"]), ("plain", []),
                        ("again", ["--log-frames"])):
        folder = root / name
        result = wmr_hil("run", "--lockstep", "--duration", RUN_S, "-i", "udp_multicast",
                         "--bus-kwargs", f"port={free_port()}", "--bus-timing",
                         "--lockstep-compute-us", "50", *extra, "--out", str(folder))
        assert result.returncode == 0, result.stderr
        folders.append(folder)
    return folders[0], folders[1], folders[2]


def test_same_seed_gives_byte_identical_logs_on_the_modeled_wire(
        timed_runs: tuple[Path, Path, Path]) -> None:
    frames, plain, again = timed_runs
    for log in ("plant.mcap", "controller.mcap"):
        assert (frames / log).read_bytes() == (again / log).read_bytes(), log
    assert len(read_topic_table(frames / "plant.mcap", "/can/frames")["id"]) > 0
    # recording the frames does not change the run
    truth = [read_topic_table(f / "plant.mcap", "/plant/truth") for f in (frames, plain)]
    for key in truth[0]:
        np.testing.assert_array_equal(truth[0][key], truth[1][key])


def _timed(folder: Path, process: str) -> dict[str, np.ndarray]:
    table = read_topic_table(folder / f"{process}.mcap", "/can/frames")
    keep = np.isfinite(table["bus_start_s"])
    return {k: np.asarray(v)[keep] for k, v in table.items()}


def test_the_recorded_wire_has_no_overlap_and_every_wait_is_explained(
        timed_runs: tuple[Path, Path, Path]) -> None:
    frames = _timed(timed_runs[0], "plant")
    order = np.argsort(frames["bus_start_s"], kind="stable")
    start, end, wait, ids = (frames[k][order] for k in ("bus_start_s", "bus_end_s",
                                                         "bus_wait_s", "id"))
    assert start.size > 1000
    bitrate = 1e6
    idle = end + 3 / bitrate
    assert np.all(start[1:] >= idle[:-1] - 1e-12), "two frames on the wire at once"
    enqueued = start - wait
    for i in np.flatnonzero(wait > 1e-12):
        # from hand-over to SOF the wire was busy without a gap, and every frame that began
        # meanwhile had a lower id (or the same: that node's own earlier frame, e.g. the stop's
        # zero torque after the last cycle's)
        during = (start < start[i]) & (idle > enqueued[i] + 1e-12)
        assert np.all(ids[during & (start >= enqueued[i] - 1e-12)] <= ids[i])
        covered = enqueued[i]
        for j in np.flatnonzero(during):
            assert start[j] <= covered + 1e-12
            covered = max(covered, idle[j])
        assert covered >= start[i] - 1e-12


def test_both_nodes_recorded_the_same_wire(timed_runs: tuple[Path, Path, Path]) -> None:
    plant, ctrl = (_timed(timed_runs[0], p) for p in ("plant", "controller"))
    def rows(t: dict[str, np.ndarray]) -> list[tuple]:
        return sorted(zip(t["bus_start_s"], t["bus_end_s"], t["id"], t["data"], strict=True))
    assert rows(plant) == rows(ctrl)
    assert set(plant["direction"]) == {"rx", "tx"}


def test_the_plant_samples_at_syncs_modeled_end(timed_runs: tuple[Path, Path, Path]) -> None:
    folder = timed_runs[0]
    frames = _timed(folder, "plant")
    sync = frames["id"] == 0x080
    truth = read_topic_table(folder / "plant.mcap", "/plant/truth")
    n = min(int(sync.sum()), len(truth["t_plant"]))
    np.testing.assert_allclose(np.asarray(truth["t_plant"])[:n], frames["bus_end_s"][sync][:n],
                               atol=1e-9)
    run = json.loads((folder / "run.json").read_text())
    stats = run["controller_stats"]["bus_timing"]
    assert 0.3 < stats["load"] < 0.7 and stats["compute_s"] == 50e-6


def test_the_summary_shows_the_measured_wire_as_the_frames_record_it(
        timed_runs: tuple[Path, Path, Path]) -> None:
    from logs.summary import format_summary_table, summarize_run
    folder = timed_runs[0]
    summary = summarize_run(folder)
    bus = summary["timing"]["bus"]
    frames = _timed(folder, "plant")
    # SYNC handed over to the later torque delivered, per cycle, from the plant's records
    period = 1e-3
    ends: dict[int, list[float]] = {}
    for i in np.flatnonzero(np.isin(frames["id"], (0x201, 0x202))):
        seq = int.from_bytes(bytes.fromhex(str(frames["data"][i]))[2:4], "little")
        ends.setdefault(seq, []).append(float(frames["bus_end_s"][i]))
    syncs = {int.from_bytes(bytes.fromhex(str(d)), "little")
             for d in frames["data"][frames["id"] == 0x080]}
    latency = [max(e[:2]) - seq * period for seq, e in sorted(ends.items())
               if len(e) >= 2 and seq in syncs]  # the stop's zero torques answer no SYNC
    assert bus["sync_to_torque_p50_us"] == pytest.approx(np.percentile(latency, 50) * 1e6)
    assert bus["sync_to_torque_p99_us"] == pytest.approx(np.percentile(latency, 99) * 1e6)
    span = frames["bus_end_s"].max() + 3e-6 - frames["bus_start_s"].min()
    busy = np.sum(frames["bus_end_s"] + 3e-6 - frames["bus_start_s"])
    assert bus["load"] == pytest.approx(busy / span, rel=1e-3)
    sync = frames["id"] == 0x080
    worst = int(np.argmax(frames["bus_wait_s"][sync]))
    assert bus["worst_sync_wait"]["wait_us"] == pytest.approx(
        frames["bus_wait_s"][sync][worst] * 1e6)
    waits = frames["bus_wait_s"][frames["id"] == 0x183]
    assert bus["wait_us"]["0x183"]["p99"] == pytest.approx(np.percentile(waits, 99) * 1e6)
    table = format_summary_table(summary)
    assert "measured" in table and "SYNC delayed most" in table


def test_the_report_draws_one_cycle_of_the_modeled_wire(timed_runs: tuple[Path, Path, Path],
                                                        tmp_path: Path) -> None:
    from logs.report import write_report
    result = write_report(timed_runs[0], tmp_path / "report")
    assert "bus_timeline.png" not in result.skipped
    png = tmp_path / "report" / "bus_timeline.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "Bus timeline" in result.markdown.read_text()
    without = write_report(timed_runs[1], tmp_path / "without")  # no --log-frames
    assert "no frame on the modeled wire" in without.skipped["bus_timeline.png"]


@settings(max_examples=300, deadline=None)
@given(bitrate=st.one_of(st.none(), st.integers(-10, 10_000_000)),
       data_bitrate=st.one_of(st.none(), st.integers(-10, 20_000_000)), fd=st.booleans(),
       enabled=st.booleans(), lockstep=st.booleans(),
       compute=st.one_of(st.none(), st.floats(allow_nan=True, allow_infinity=True)),
       rate=st.floats(1.0, 10000.0))
def test_any_rate_flags_give_a_config_or_one_config_error(
        bitrate: int | None, data_bitrate: int | None, fd: bool, enabled: bool,
        lockstep: bool, compute: float | None, rate: float) -> None:
    args = argparse.Namespace(bitrate=bitrate, data_bitrate=data_bitrate, fd=fd)
    choice = BusChoice("udp_multicast", "239.74.163.2", {"port": 1}, "")
    try:
        config = resolve_bus_timing(args, enabled=enabled, lockstep=lockstep, choice=choice,
                                    compute_us=compute)
        if config is not None:
            check_frame_set(config, rate)
    except ConfigError as error:
        assert "\n" not in str(error)
