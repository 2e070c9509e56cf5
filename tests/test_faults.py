"""Fault injection: the ``--faults`` grammar, the faulty bus, and one lock-step run per fault
class asserting the behaviour documented in docs/faults.md."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, cast

import can
import numpy as np
import pytest

from drivers.bus import NodeBus
from drivers.errors import ConfigError
from drivers.faults import BARRIER_TAG, BusFaults, FaultyBus, load_faults
from logs.reader import read_messages, read_topic_table
from logs.summary import summarize_run
from tests.conftest import free_port

DURATION_S = 4.0
CYCLES = int(DURATION_S * 1000)


# --- the grammar ---------------------------------------------------------------------------


def test_spec_sets_bus_faults_per_role_and_schedules_device_faults() -> None:
    faults = load_faults("drop=0.05,burst=0.01:20,controller.delay=2ms,jitter=500us,"
                         "plant.ids=ENCODER_L+0x182,frozen_encoder=left@5s:2s,"
                         "frozen_encoder=right@1s,dead_drive=left@3s", None)
    plant, controller = faults.bus["plant"], faults.bus["controller"]
    assert (plant.drop, plant.burst_prob, plant.burst_len) == (0.05, 0.01, 20)
    assert plant.delay_s == 0.0 and controller.delay_s == pytest.approx(0.002)
    assert controller.jitter_s == pytest.approx(5e-4)
    assert plant.ids == {0x181, 0x182} and controller.ids is None
    assert [(s["arg"], s["start_s"], s["duration_s"]) for s in faults.devices["frozen_encoder"]] \
        == [("left", 5.0, 2.0), ("right", 1.0, float("inf"))]
    assert faults.dead_drives() == [("left", 3.0)]
    json.dumps(faults.to_dict())  # run.json can hold it


def test_spec_overrides_the_faults_table() -> None:
    table = {"drop": 0.5, "controller": {"corrupt": 0.01, "ids": ["TORQUE_L"]},
             "pose_outliers": ["0.5@1s:200ms"]}
    faults = load_faults("drop=0.1", table)
    assert faults.bus["plant"].drop == 0.1 and faults.bus["controller"].drop == 0.1
    assert faults.bus["controller"].corrupt == 0.01
    assert faults.bus["controller"].ids == {0x201}
    assert faults.devices["pose_outliers"][0]["arg"] == 0.5


def test_no_spec_and_no_table_is_no_fault() -> None:
    assert not load_faults(None, None).active
    assert not load_faults("", {}).active


@pytest.mark.parametrize("spec, match", [
    ("drop=1.5", 'fault "drop" to be a probability 0..1'),
    ("drop=nan", 'fault "drop" to be a probability'),
    ("drop", "KEY=VALUE"),
    ("loss=0.1", 'unknown fault "loss"'),
    ("robot.drop=0.1", 'unknown role "robot"'),
    ("burst=0.1", "P:N"),
    ("burst=0.1:0", "P:N"),
    ("delay=2", "time like 2ms"),
    ("jitter=-1ms", "time like 2ms"),
    ("ids=ENCODER_X", "11-bit identifiers"),
    ("ids=0x800", "0..0x7ff"),
    ("frozen_encoder=middle@1s", "wheel left or right"),
    ("frozen_encoder=1s", "ARG@START"),
    ("frozen_gyro=left@1s", r"START\[:DURATION\]"),
    ("gyro_saturation=-1@1s", "positive number"),
    ("dead_drive=left@1s:1s", "stays dead"),
    ("controller.frozen_gyro=1s", "device fault of the plant"),
    ("drop=0.1,drop=0.2", "given twice"),
])
def test_bad_spec_is_a_one_line_config_error(spec: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match) as info:
        load_faults(spec, None)
    assert "\n" not in str(info.value)


def test_key_with_a_line_break_is_reported_on_one_line() -> None:
    with pytest.raises(ConfigError, match=r'unknown fault "dr\\nop"') as info:
        load_faults(None, {"dr\nop": 0.1})
    assert len(str(info.value).splitlines()) == 1


def test_bad_table_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match='"plant.drop"'):
        load_faults(None, {"plant": {"drop": "often"}})
    with pytest.raises(ConfigError, match="table of bus faults"):
        load_faults(None, {"plant": 0.1})


# --- the faulty bus, against a recording bus -----------------------------------------------


class RecordingBus:
    """A NodeBus stand-in: records what is sent, returns queued frames."""

    def __init__(self) -> None:
        self.bus = self
        self.tag = "test"
        self.hook = None
        self.echoes = 0
        self.sent: list[can.Message] = []
        self.raw: list[can.Message] = []
        self.queue: list[can.Message] = []

    def send(self, msg: can.Message) -> None:  # NodeBus.send and python-can's bus.send
        (self.raw if msg.channel == BARRIER_TAG else self.sent).append(msg)

    def recv_all(self, timeout: float | None) -> list[can.Message]:
        frames, self.queue = self.queue, []
        return frames

    def shutdown(self) -> None:
        pass


def frame(frame_id: int, data: bytes = b"\x00" * 8) -> can.Message:
    return can.Message(arbitration_id=frame_id, data=data, is_extended_id=False)


def sync(seq: int) -> can.Message:
    return frame(0x080, seq.to_bytes(2, "little"))


def faulty(faults: BusFaults, role: str = "plant", **kwargs: Any) -> tuple[FaultyBus,
                                                                           RecordingBus]:
    inner = RecordingBus()
    bus = FaultyBus(cast(NodeBus, inner), faults, role=role, rng=np.random.default_rng(3),
                    lockstep=True, period_s=1e-3, **kwargs)
    return bus, inner


def plant_cycle(bus: FaultyBus, inner: RecordingBus, seq: int, frames: int = 3) -> None:
    inner.queue = [sync(seq)]
    bus.recv_all(0.0)
    for _ in range(frames):
        bus.send(frame(0x181))


def test_drop_loses_about_the_given_fraction_of_frames() -> None:
    bus, inner = faulty(BusFaults(drop=0.2))
    for k in range(1000):
        plant_cycle(bus, inner, k)
    assert bus.sent == 3000
    assert bus.injected["dropped"] == 3000 - len(inner.sent)
    assert 0.17 < bus.injected["dropped"] / 3000 < 0.23


def test_burst_loses_runs_of_the_given_length() -> None:
    bus, inner = faulty(BusFaults(burst_prob=0.01, burst_len=20))
    for k in range(1000):
        plant_cycle(bus, inner, k)
    assert bus.injected["burst"] >= 20
    assert len(inner.sent) == 3000 - bus.injected["burst"]


def test_lockstep_delay_releases_a_frame_whole_cycles_later() -> None:
    bus, inner = faulty(BusFaults(delay_s=2e-3))
    plant_cycle(bus, inner, 0, frames=1)
    plant_cycle(bus, inner, 1, frames=1)
    assert inner.sent == []
    plant_cycle(bus, inner, 2, frames=0)  # SYNC 2 releases the frame of cycle 0
    assert len(inner.sent) == 1 and bus.injected["delayed"] == 2


def test_realtime_delay_releases_held_frames_from_its_own_thread() -> None:
    inner = RecordingBus()
    bus = FaultyBus(cast(NodeBus, inner), BusFaults(delay_s=2e-3), role="controller",
                    rng=np.random.default_rng(3), lockstep=False, period_s=1e-3)
    for _ in range(5):
        bus.send(frame(0x201, b"\x00" * 5))
    deadline = time.monotonic() + 10.0
    while len(inner.sent) < 5 and time.monotonic() < deadline:
        time.sleep(0.01)
    bus.shutdown()
    assert len(inner.sent) == 5 and bus.injected["delayed"] == 5
    bus.shutdown()  # twice is fine


def test_plant_ends_each_lockstep_answer_with_a_barrier_the_controller_sees() -> None:
    plant, inner = faulty(BusFaults(drop=1.0))
    plant_cycle(plant, inner, 7)
    plant.recv_all(0.0)
    assert inner.sent == [] and [int.from_bytes(m.data, "little") for m in inner.raw] == [7]
    controller, c_inner = faulty(BusFaults(), role="controller")
    c_inner.queue = [inner.raw[0]]
    assert controller.recv_all(0.0) == []  # never handed to the node
    assert controller.cycle_answered(7) and not controller.cycle_answered(8)


def test_corrupt_frames_reach_the_wire_as_error_frames_with_flipped_bits() -> None:
    bus, inner = faulty(BusFaults(corrupt=1.0))
    plant_cycle(bus, inner, 0, frames=1)
    (sent,) = inner.sent
    assert sent.is_error_frame and sent.data != b"\x00" * 8


def test_duplicate_and_reorder() -> None:
    bus, inner = faulty(BusFaults(duplicate=1.0))
    plant_cycle(bus, inner, 0, frames=1)
    assert len(inner.sent) == 2
    bus, inner = faulty(BusFaults(reorder=1.0), role="controller")
    bus.send(sync(0))
    bus.send(frame(0x201))
    bus.send(frame(0x202, b"\x01" * 5))
    assert [m.arbitration_id for m in inner.sent] == [0x080, 0x202, 0x201]


def test_sync_and_unselected_frames_pass_untouched_in_lockstep() -> None:
    bus, inner = faulty(BusFaults(drop=1.0, ids=frozenset({0x201})), role="controller")
    bus.send(sync(0))
    bus.send(frame(0x202, b"\x00" * 5))
    bus.send(frame(0x201, b"\x00" * 5))
    assert [m.arbitration_id for m in inner.sent] == [0x080, 0x202]


def test_silenced_frames_stop_at_their_time_in_plant_time() -> None:
    bus, inner = faulty(BusFaults(), silenced=[(0.002, frozenset({0x181}))])
    for k in range(4):
        plant_cycle(bus, inner, k, frames=1)
    assert len(inner.sent) == 2 and bus.injected["silenced"] == 2


def test_hook_sees_frames_as_they_go_on_the_wire() -> None:
    bus, inner = faulty(BusFaults(corrupt=1.0))
    seen: list[tuple[bool, str]] = []
    bus.hook = lambda msg, direction: seen.append((msg.is_error_frame, direction))
    plant_cycle(bus, inner, 0, frames=1)
    assert seen == [(False, "rx"), (True, "tx")]


# --- lock-step runs, one per fault class ----------------------------------------------------

pytest_slow = pytest.mark.slow


def wmr_run(out: Path, faults: str | None, *extra: str,
            duration: float = DURATION_S) -> subprocess.CompletedProcess[str]:
    argv = [sys.executable, "-m", "wmr_hil", "run", "--lockstep", "--duration", str(duration),
            "--bus-kwargs", f"port={free_port()}", "--out", str(out), *extra]
    if faults:
        argv += ["--faults", faults]
    return subprocess.run(argv, check=False, capture_output=True, text=True, timeout=300)


def stats(out: Path) -> dict[str, Any]:
    return json.loads((out / "run.json").read_text())["controller_stats"]


def events(out: Path, process: str) -> list[tuple[float, str, str]]:
    return [(ns * 1e-9, m["name"], m["message"])
            for _, ns, m in read_messages(out / f"{process}.mcap", ["/events"])]


def steady_rms_m(out: Path) -> float:
    return float(summarize_run(out)["tracking"]["rms_position_m"])


@pytest.fixture(scope="module")
def baseline(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """The fault-free lock-step run every tracking comparison is made against."""
    out = tmp_path_factory.mktemp("baseline") / "run"
    result = wmr_run(out, None)
    assert result.returncode == 0, result.stderr
    yield out


def assert_completed(result: subprocess.CompletedProcess[str], out: Path) -> None:
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr
    assert stats(out)["cycles"] == CYCLES


def assert_tracks_like(out: Path, baseline: Path, margin_m: float) -> None:
    assert steady_rms_m(out) <= steady_rms_m(baseline) + margin_m


@pytest_slow
def test_five_percent_sensor_frame_loss_still_tracks(tmp_path: Path, baseline: Path) -> None:
    out = tmp_path / "run"
    result = wmr_run(out, "plant.drop=0.05")
    assert_completed(result, out)
    assert stats(out)["missing_sensor_cycles"] > 0.05 * CYCLES
    assert_tracks_like(out, baseline, 0.01)
    # a missing encoder frame is bridged (the last sample dead-reckoned): no zero-torque
    # glitch once the estimate is valid, and the EKF's covariance stays honest in the gaps
    commands = read_topic_table(out / "controller.mcap", "/control/command")
    state = read_topic_table(out / "controller.mcap", "/estimator/state")
    live = commands["seq"] > state["seq"][np.argmax(state["valid"])]
    assert np.all((commands["tau1_cmd"] != 0.0) | (commands["tau2_cmd"] != 0.0) | ~live)
    assert summarize_run(out)["estimator"]["nees_mean"] < 2.0


@pytest_slow
def test_loss_burst_longer_than_the_sensor_timeout_is_a_safe_stop(tmp_path: Path) -> None:
    out = tmp_path / "run"
    result = wmr_run(out, "plant.burst=0.001:1200")  # about 300 cycles of sensor frames
    assert result.returncode == 3, result.stderr
    last = result.stderr.strip().splitlines()
    assert any(line.startswith("wmr-controller: error: sensor watchdog: no encoder frames "
                               "for 0.250 s") for line in last)
    assert stats(out)["exit_reason"] == "sensor watchdog"


@pytest_slow
def test_drive_that_stops_answering_is_a_safe_stop_with_status_3(tmp_path: Path) -> None:
    out = tmp_path / "run"
    result = wmr_run(out, "dead_drive=left@2s")
    assert result.returncode == 3, result.stderr
    errors = [line for line in result.stderr.splitlines() if "error:" in line]
    assert errors == [("wmr-controller: error: sensor watchdog: no encoder frames for 0.250 s "
                      "(cycles 2000..2249)")]
    assert stats(out)["exit_reason"] == "sensor watchdog"
    names = {name for _, name, _ in events(out, "plant")}
    assert {"fault.dead_drive", "drive_left.watchdog"} <= names
    truth = read_topic_table(out / "plant.mcap", "/plant/truth")
    after = truth["t"] >= 2.1  # the drive's own 100 ms command watchdog
    assert after.any() and np.all(truth["tau1"][after] == 0.0)
    controller_events = events(out, "controller")
    assert ("disarmed", "zero torque and disarm: sensor watchdog") in [
        (n, m) for _, n, m in controller_events]


@pytest_slow
def test_duplicated_frames_are_counted_and_stale_commands_rejected(tmp_path: Path,
                                                                  baseline: Path) -> None:
    out = tmp_path / "run"
    result = wmr_run(out, "duplicate=0.05,controller.reorder=0.05")
    assert_completed(result, out)
    assert stats(out)["duplicate_frames"] > 0.05 * CYCLES
    stale_commands = [m for _, n, m in events(out, "plant")
                      if n.endswith(".command") and "STALE_COMMAND" in m]
    assert stale_commands
    assert_tracks_like(out, baseline, 0.005)


@pytest_slow
def test_delayed_sensor_frames_are_counted_as_stale(tmp_path: Path, baseline: Path) -> None:
    out = tmp_path / "run"
    result = wmr_run(out, "plant.ids=IMU,plant.delay=1ms")
    assert_completed(result, out)
    assert stats(out)["stale_frames"] >= CYCLES - 2
    assert summarize_run(out)["estimator"]["sensors"].get("gyro", {}).get("updates", 0) == 0
    assert_tracks_like(out, baseline, 0.01)


@pytest_slow
def test_corrupted_frames_are_rejected_and_never_become_a_torque(tmp_path: Path) -> None:
    out = tmp_path / "run"
    result = wmr_run(out, "corrupt=0.02,controller.drop=0.05,controller.duplicate=0.05,"
                          "controller.reorder=0.05,controller.jitter=1ms", "--scenario", "ideal")
    assert_completed(result, out)
    run = json.loads((out / "run.json").read_text())
    assert run["controller_stats"]["rejected_frames"]["error_frame"] > 0
    assert run["plant_stats"]["rejected_frames"]["error_frame"] > 0
    truth = read_topic_table(out / "plant.mcap", "/plant/truth")
    command = read_topic_table(out / "controller.mcap", "/control/command")
    for applied, sent in (("tau1", "tau1_sent"), ("tau2", "tau2_sent")):
        commanded = set(np.round(command[sent] * 1000).astype(int).tolist()) | {0}
        applied_mNm = np.round(truth[applied] * 1000).astype(int).tolist()
        assert np.allclose(truth[applied] * 1000, applied_mNm)  # on the wire's grid
        wrong = sorted(set(applied_mNm) - commanded)
        assert wrong == [], f"torques applied that were never commanded: {wrong[:5]} mN m"


@pytest_slow
def test_frozen_encoder_is_not_caught_by_the_watchdogs_but_by_the_gyro_gate(
        tmp_path: Path) -> None:
    out = tmp_path / "run"
    result = wmr_run(out, "frozen_encoder=left@2s:500ms")
    assert_completed(result, out)
    assert stats(out)["estimator_rejected"].get("gyro", 0) > 100
    plant_events = [(round(t, 3), m) for t, n, m in events(out, "plant")
                    if n == "fault.frozen_encoder"]
    assert [t for t, _ in plant_events] == [2.0, 2.5]


@pytest_slow
def test_frozen_gyro_is_gated_and_tracking_holds(tmp_path: Path, baseline: Path) -> None:
    out = tmp_path / "run"
    result = wmr_run(out, "frozen_gyro=2s:500ms")
    assert_completed(result, out)
    assert stats(out)["estimator_rejected"].get("gyro", 0) > 0
    assert_tracks_like(out, baseline, 0.005)


@pytest_slow
def test_encoder_glitches_are_gated_and_tracking_holds(tmp_path: Path, baseline: Path) -> None:
    out = tmp_path / "run"
    result = wmr_run(out, "encoder_glitch=left@2s:1s")
    assert_completed(result, out)
    assert stats(out)["estimator_rejected"].get("gyro", 0) > 0
    assert_tracks_like(out, baseline, 0.005)


@pytest_slow
def test_gyro_saturation_makes_the_estimator_drop_the_gyro(tmp_path: Path,
                                                           baseline: Path) -> None:
    out = tmp_path / "run"
    result = wmr_run(out, "gyro_saturation=0.05@1s:2s")
    assert_completed(result, out)
    gyro_updates = summarize_run(out)["estimator"]["sensors"]["gyro"]["updates"]
    base_updates = summarize_run(baseline)["estimator"]["sensors"]["gyro"]["updates"]
    assert gyro_updates < base_updates - 1000
    assert_tracks_like(out, baseline, 0.005)


@pytest_slow
def test_short_pose_outlier_burst_is_gated(tmp_path: Path, baseline: Path) -> None:
    out = tmp_path / "run"
    result = wmr_run(out, "pose_outliers=0.5@1s:200ms")
    assert_completed(result, out)
    assert stats(out)["estimator_rejected"].get("pose", 0) >= 3
    assert summarize_run(out)["estimator"]["rms_position_m"] < 0.01
    assert_tracks_like(out, baseline, 0.005)


@pytest_slow
def test_same_seed_and_faults_give_identical_logs(tmp_path: Path) -> None:
    spec = "drop=0.02,duplicate=0.02,controller.reorder=0.02,corrupt=0.01,encoder_glitch=right@1s"
    for name in ("a", "b"):
        result = wmr_run(tmp_path / name, spec, "--seed", "5", duration=2.0)
        assert result.returncode == 0, result.stderr
    for log in ("plant.mcap", "controller.mcap"):
        assert (tmp_path / "a" / log).read_bytes() == (tmp_path / "b" / log).read_bytes(), log
