"""End to end: ``wmr-hil run`` starts two real processes on a host-local bus."""

from __future__ import annotations

import contextlib
import json
import os
import re
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psutil
import pytest
from mcap.reader import make_reader

from controller.__main__ import build_parser as controller_parser
from logs.reader import read_topic_table
from plant_emulator.__main__ import build_parser as plant_parser
from tests.conftest import process_ended, process_group
from wmr_hil.__main__ import _child_args, build_parser

pytestmark = pytest.mark.slow

#: a hop limit that would let multicast leave the host: the rig must refuse it
REFUSED_HOP_LIMIT = 1


#: real-time runs in tests: watchdogs wide enough that a loaded CI machine's stalls do not
#: end them (the watchdogs themselves are tested in tests/test_faults.py)
TOLERANT_CONFIG = """
[safety]
sensor_timeout_s = 1.0
heartbeat_timeout_s = 2.0
[scenario.truth.drives]
watchdog_s = 0.5
"""


def tolerant_config(tmp_path: Path) -> str:
    path = tmp_path / "tolerant.toml"
    path.write_text(TOLERANT_CONFIG)
    return str(path)


def wmr_hil(*argv: str, timeout: float = 240) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "wmr_hil", *argv], capture_output=True,
                          text=True, timeout=timeout, check=False)


def assert_every_slot_accounted_for(folder: Path, slots: int) -> None:
    """Real time may skip slots on a loaded machine, but never silently: every slot of the
    run is a cycle or counted as skipped by the cycle before it, and the plant answered and
    logged each SYNC the controller sent."""
    cycle = read_topic_table(folder / "controller.mcap", "/control/cycle")
    truth = read_topic_table(folder / "plant.mcap", "/plant/truth")
    seq, skipped = np.asarray(cycle["seq"]), np.asarray(cycle["skipped"])
    assert seq.size > 0 and seq[0] == 0
    np.testing.assert_array_equal(seq[1:], seq[:-1] + 1 + skipped[:-1])
    assert seq[-1] < slots <= seq[-1] + 1 + skipped[-1]
    np.testing.assert_array_equal(np.asarray(truth["seq"]), seq)
    stats = json.loads((folder / "run.json").read_text())["controller_stats"]
    assert (stats["cycles"], stats["skipped_slots"]) == (seq.size, int(skipped.sum()))


def lockstep_run(out: Path, port: int, *extra: str) -> subprocess.CompletedProcess[str]:
    return wmr_hil("run", "--lockstep", "--duration", "4", "--bus-kwargs", f"port={port}",
                   "--out", str(out), *extra)


def assert_next_steps(stderr: str, folder: Path, logs: list[str]) -> list[str]:
    """The last 4 lines of ``stderr`` say where the run's files are and what to run next
    (:func:`drivers.cli.next_steps`); returns the two ``wmr-logs`` commands."""
    lines = stderr.splitlines()[-4:]
    assert len(lines) == 4 and lines[0].startswith(f"run folder {folder}: "), stderr
    assert set(logs) <= set(lines[0].split(": ", 1)[1].split(", ")), lines[0]
    commands = [line.split("  ")[1].strip() for line in lines[1:3]]
    assert commands == [f"wmr-logs report {folder}", f"wmr-logs summary {folder}"], lines
    assert lines[3].startswith("  Foxglove: Open local file(s) > "), lines[3]
    assert all(log in lines[3] for log in logs), lines[3]
    layout = lines[3].rsplit(" > ", 1)[1]
    assert Path(layout).name == "foxglove-layout.json" and Path(layout).is_file(), layout
    return commands


def test_lockstep_run_writes_the_run_folder_and_a_summary(tmp_path: Path, bus_port: int) -> None:
    result = lockstep_run(tmp_path / "run", bus_port)
    assert result.returncode == 0, result.stderr
    folder = tmp_path / "run"
    _, summary = assert_next_steps(result.stderr, folder, ["controller.mcap", "plant.mcap"])
    again = subprocess.run([sys.executable, "-m", "logs", *summary.split()[1:]],
                           capture_output=True, text=True, timeout=120, check=False)
    assert again.returncode == 0 and "tracking" in again.stdout, again.stderr
    assert {"plant.mcap", "controller.mcap", "run.json"} <= {p.name for p in folder.iterdir()}
    run = json.loads((folder / "run.json").read_text())
    assert set(run["robot"]) == {"m_c", "m_w", "m_prime", "r", "b", "d", "w", "l"}
    assert set(run["nominal"]) == set(run["robot"])
    assert run["controller_stats"]["cycles"] == 4000
    assert "tracking" in result.stdout and "deadlines" in result.stdout
    cycle = read_topic_table(folder / "controller.mcap", "/control/cycle")
    truth = read_topic_table(folder / "plant.mcap", "/plant/truth")
    assert list(cycle["seq"]) == list(range(4000))
    assert list(truth["seq"]) == list(range(4000))


def test_run_json_records_the_free_port_the_run_chose(tmp_path: Path) -> None:
    folder = tmp_path / "run"
    result = wmr_hil("run", "--lockstep", "--duration", "2", "-i", "udp_multicast",
                     "--out", str(folder))
    assert result.returncode == 0, result.stderr
    port = int(re.search(r"wmr-hil: bus udp_multicast \S+ port (\d+)", result.stderr)[1])
    run = json.loads((folder / "run.json").read_text())["run"]
    assert run["bus"]["kwargs"]["port"] == port
    assert f"port={port}" in run["plant_argv"] and f"port={port}" in run["controller_argv"]


def test_lockstep_runs_with_one_seed_are_identical_bit_for_bit(tmp_path: Path,
                                                               bus_port: int) -> None:
    for name, port in (("a", bus_port), ("b", bus_port + 1), ("c", bus_port + 2)):
        seed = "7" if name != "c" else "8"
        result = lockstep_run(tmp_path / name, port, "--seed", seed)
        assert result.returncode == 0, result.stderr
    for log in ("plant.mcap", "controller.mcap"):
        a, b, c = ((tmp_path / n / log).read_bytes() for n in "abc")
        assert a == b, f"{log} differs between two runs with the same seed"
        assert a != c, f"{log} is the same for different seeds: the seed has no effect"


def test_a_log_sink_that_falls_behind_makes_the_loop_wait_and_loses_nothing(
        tmp_path: Path, bus_port: int) -> None:
    """With the controller's log sink stopped, the loop keeps going until the backlog is
    full (the 4 MiB ring, then MAX_LOG_BACKLOG records: in lock-step with the frames logged,
    after about 5700 cycles), then waits for the sink each cycle instead of losing log
    data; once the sink runs again the run completes, every cycle is in the log and the
    summary counts the waits."""
    bus = ["--bus-kwargs", f"port={bus_port}", "--lockstep", "--out", str(tmp_path)]
    plant = subprocess.Popen([sys.executable, "-m", "plant_emulator", *bus],
                             stderr=subprocess.PIPE, text=True)
    ctrl = subprocess.Popen([sys.executable, "-m", "controller", *bus, "--duration", "10",
                             "--log-frames", "--progress", "jsonl"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    assert ctrl.stdout is not None
    sink = None
    try:
        deadline = time.monotonic() + 60
        while sink is None:  # the controller's one child
            assert time.monotonic() < deadline, "no log sink within 60 s"
            time.sleep(0.05)
            sink = next(iter(psutil.Process(ctrl.pid).children()), None)
        sink.suspend()
        t = 0.0
        while t < 8.0:  # cycles of the run (lock-step: 1000 a second), well past the 5700
            ready, _, _ = select.select([ctrl.stdout], [], [], 120)
            assert ready, "no progress from the controller for 120 s"
            line = ctrl.stdout.readline()
            assert line, ctrl.stderr.read() if ctrl.stderr else "the controller ended"
            t = json.loads(line)["t"]
        sink.resume()
        ctrl.communicate(timeout=300)
    finally:
        if sink is not None:
            with contextlib.suppress(psutil.NoSuchProcess):
                sink.resume()
        ctrl.kill()
        ctrl.wait()
        plant.send_signal(signal.SIGINT)
        plant.wait(20)
    assert ctrl.returncode == 0
    stats = json.loads((tmp_path / "run.json").read_text())["controller_stats"]
    assert stats["log_sink_waits"] > 1000 and stats["log_sink_wait_s"] > 0.0
    summary = subprocess.run([sys.executable, "-m", "logs", "summary", str(tmp_path)],
                             capture_output=True, text=True, timeout=120, check=True)
    assert f"the loop waited for the log sink {stats['log_sink_waits']} times" in summary.stdout
    cycle = read_topic_table(tmp_path / "controller.mcap", "/control/cycle")
    assert list(cycle["seq"]) == list(range(10000))


def _start_realtime(tmp_path: Path, port: int, *, sigint_ignored: bool = False,
                    new_session: bool = False, config: str | None = None
                    ) -> tuple[subprocess.Popen[str], dict[str, int]]:
    """Start a 60 s real-time run (with the tolerant config unless ``config``); with
    ``sigint_ignored`` as a shell without job control starts a background job (SIGINT
    ignored, which its children inherit); with ``new_session`` in a process group of its
    own, as a terminal's foreground job."""
    command = [sys.executable, "-m", "wmr_hil", "run", "--duration", "60",
               "--config", config or tolerant_config(tmp_path),
               "--bus-kwargs", f"port={port}", "--out", str(tmp_path / "rt")]
    if sigint_ignored:  # an ignored signal stays ignored across exec
        command = ["sh", "-c", 'trap "" INT; exec "$0" "$@"', *command]
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=new_session)
    run_json = tmp_path / "rt" / "run.json"
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        if run_json.exists():
            data = json.loads(run_json.read_text())
            if "pids" in data and "controller" in data and (
                    tmp_path / "rt" / "controller.mcap").exists():
                time.sleep(1.5)  # well into the run
                return proc, data["pids"]
        time.sleep(0.1)
    proc.kill()
    raise AssertionError("the run did not start within 30 s")


@pytest.mark.parametrize("victim", ["plant", "controller"])
def test_sigkill_of_either_child_ends_the_run_with_a_one_line_error(
        tmp_path: Path, bus_port: int, victim: str) -> None:
    proc, pids = _start_realtime(tmp_path, bus_port)
    assert proc.poll() is None, f"the run ended before the kill: {proc.communicate()[1]}"
    os.kill(pids[victim], signal.SIGKILL)
    try:
        _, stderr = proc.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise AssertionError("wmr-hil run hung after a child was killed")
    assert proc.returncode != 0
    errors = [line for line in stderr.splitlines() if line.startswith("wmr-hil: error:")]
    assert len(errors) == 1, stderr
    assert "SIGKILL" in errors[0]
    assert "Traceback" not in stderr
    other = "controller" if victim == "plant" else "plant"
    with pytest.raises(ProcessLookupError):
        os.kill(pids[other], 0)


def test_a_stalled_controller_faults_the_drives_and_its_error_says_so(
        tmp_path: Path, bus_port: int) -> None:
    """The controller stopped (SIGSTOP) for three times the drives' command watchdog, as a
    host that steals its CPU stops it: the drives fault, the controller stops them safely,
    its one line names the watchdog and the stall, and the summary follows."""
    config = tmp_path / "stall.toml"  # a 250 ms drive watchdog: a loaded host's own
    config.write_text(  # 100 ms stalls do not end the run before the test's
        "[safety]\nsensor_timeout_s = 2.0\nheartbeat_timeout_s = 3.0\n"
        "[scenario.truth.drives]\nwatchdog_s = 0.25\n")
    proc, pids = _start_realtime(tmp_path, bus_port, config=str(config))
    assert proc.poll() is None, f"the run ended before the stall: {proc.communicate()[1]}"
    os.kill(pids["controller"], signal.SIGSTOP)
    time.sleep(0.75)
    os.kill(pids["controller"], signal.SIGCONT)
    try:
        stdout, stderr = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise AssertionError("wmr-hil run did not end on the drives' fault") from None
    assert proc.returncode == 4, stderr  # docs/usage.md: 4 a drive fault
    errors = [line for line in stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and "Traceback" not in stderr, stderr
    assert errors[0].startswith("wmr-controller: error: drive_")
    assert "reports FAULT: WATCHDOG (error bits 0x0001)" in errors[0]
    stall = re.search(r"the loop fell (\d+) ms behind at cycle \d+ \((\d+) slots skipped",
                      errors[0])
    assert stall and int(stall[1]) == int(stall[2]) >= 700, errors[0]  # 1 kHz: 1 ms a slot
    assert "tracking" in stdout and "faults" in stdout, (stdout, stderr)


def test_a_run_that_never_started_ends_on_its_one_line_without_a_summary(
        tmp_path: Path, bus_port: int) -> None:
    """Every heartbeat of the left drive lost on the bus: the controller's handshake times
    out before the first cycle, and no summary of cycles that never ran follows."""
    result = wmr_hil("run", "--duration", "3", "--faults",
                     "plant.drop=1,plant.ids=HEARTBEAT_DRIVE_LEFT", "--bus-kwargs",
                     f"port={bus_port}", "--out", str(tmp_path / "x"), timeout=120)
    assert result.returncode == 3, result.stderr  # docs/usage.md: 3 a watchdog
    errors = [line for line in result.stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and "no heartbeat from the plant (drive_left) within" in errors[0]
    assert result.stdout == ""


@pytest.mark.parametrize("sigint_ignored", [False, True])
def test_sigterm_to_the_supervisor_stops_both_children_with_finished_logs(
        tmp_path: Path, bus_port: int, sigint_ignored: bool) -> None:
    proc, pids = _start_realtime(tmp_path, bus_port, sigint_ignored=sigint_ignored)
    assert proc.poll() is None, f"the run ended before the signal: {proc.communicate()[1]}"
    proc.terminate()  # what `kill PID` and service managers send
    try:
        _, stderr = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise AssertionError("wmr-hil run did not stop on SIGTERM") from None
    assert proc.returncode == 128 + signal.SIGTERM, stderr
    assert "terminated (SIGTERM); both processes stopped" in stderr
    for child in ("plant", "controller"):  # in sessions of their own: they must not outlive it
        with pytest.raises(ProcessLookupError):
            os.kill(pids[child], 0)
    # the controller stopped itself (it was not killed after the grace period): its counts
    # are in run.json, and both logs are finished
    run = json.loads((tmp_path / "rt" / "run.json").read_text())
    assert run["controller_stats"]["cycles"] > 0
    for log in ("plant.mcap", "controller.mcap"):
        with open(tmp_path / "rt" / log, "rb") as stream:
            assert make_reader(stream, validate_crcs=True).get_summary() is not None


@pytest.mark.parametrize("target", ["process group", "supervisor"])
def test_ctrl_c_stops_both_children_with_finished_logs_and_a_summary(
        tmp_path: Path, bus_port: int, target: str) -> None:
    """Ctrl-C as a terminal sends it, SIGINT to the run's whole process group; or to the
    supervisor alone (``kill -INT PID``)."""
    proc, pids = _start_realtime(tmp_path, bus_port, new_session=True)
    try:
        assert proc.poll() is None, f"the run ended before Ctrl-C: {proc.communicate()[1]}"
        if target == "process group":
            os.killpg(os.getpgid(proc.pid), signal.SIGINT)
        else:
            os.kill(proc.pid, signal.SIGINT)
        try:
            stdout, stderr = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise AssertionError("wmr-hil run did not stop on Ctrl-C") from None
    finally:  # each child, and the log sink it forked, ended with the run
        left = [pid for child in ("plant", "controller") for pid in process_group(pids[child])]
        for pid in left:  # never left behind by a failed test
            os.kill(pid, signal.SIGKILL)
    assert not left, f"processes {left} of the run's children outlived it"
    assert proc.returncode == 130, stderr  # docs/usage.md: 130 interrupted (Ctrl-C)
    assert "interrupted; both processes stopped" in stderr
    assert "Traceback" not in stderr
    run = json.loads((tmp_path / "rt" / "run.json").read_text())
    assert run["controller_stats"]["cycles"] > 0  # the controller stopped itself, not killed
    for log in ("plant.mcap", "controller.mcap"):
        with open(tmp_path / "rt" / log, "rb") as stream:
            summary = make_reader(stream, validate_crcs=True).get_summary()
        assert summary is not None and summary.chunk_indexes, f"{log} is not indexed"
        assert summary.statistics is not None and summary.statistics.message_count > 0
    assert "tracking" in stdout and "deadlines" in stdout, (stdout, stderr)


def test_bus_flags_reach_both_children_as_python_can_parses_them() -> None:
    timing = ["f_clock=8000000", "brp=1", "tseg1=5", "tseg2=2", "sjw=1", "nof_samples=1"]
    args = build_parser().parse_args(["run", "-i", "socketcan", "-c", "can1", "-b", "500000",
                                      "--fd", "--data-bitrate", "2000000", "--timing", *timing])
    for parser in (controller_parser(), plant_parser()):
        child = parser.parse_args(_child_args(args, Path("/tmp/run"), {"port": 5}))
        assert (child.interface, child.channel, child.bitrate, child.fd, child.data_bitrate,
                child.timing, child.bus_kwargs) == (
            "socketcan", "can1", 500000, True, 2000000, args.timing, {"port": 5})


def test_processes_run_alone_in_two_terminals(tmp_path: Path, bus_port: int) -> None:
    bus = ["--bus-kwargs", f"port={bus_port}", "--lockstep", "--out", str(tmp_path)]
    plant = subprocess.Popen([sys.executable, "-m", "plant_emulator", *bus],
                             stderr=subprocess.PIPE, text=True)
    try:
        ctrl = subprocess.run([sys.executable, "-m", "controller", *bus, "--duration", "2",
                               "--progress", "none"], capture_output=True, text=True,
                              timeout=120, check=False)
        assert ctrl.returncode == 0, ctrl.stderr
    finally:
        plant.send_signal(signal.SIGINT)
        _, plant_stderr = plant.communicate(timeout=20)
    assert plant.returncode == 0
    assert_next_steps(ctrl.stderr, tmp_path, ["controller.mcap"])
    assert_next_steps(plant_stderr, tmp_path, ["plant.mcap"])
    truth = read_topic_table(tmp_path / "plant.mcap", "/plant/truth")
    assert truth["seq"].size == 2000
    # alone, the controller counts from its own start (its handshake waits for the plant)
    stats = json.loads((tmp_path / "run.json").read_text())["controller_stats"]
    assert 0.0 < stats["launch_to_first_sync_s"] < 120.0


def test_controller_without_plant_times_out_with_a_hint(tmp_path: Path, bus_port: int) -> None:
    result = subprocess.run([sys.executable, "-m", "controller", "--bus-kwargs",
                             f"port={bus_port}", "--duration", "1", "--out", str(tmp_path)],
                            capture_output=True, text=True, timeout=60, check=False)
    assert result.returncode == 3
    assert result.stderr.strip().splitlines()[-1].startswith(
        "wmr-controller: error: no heartbeat from the plant")


@pytest.mark.parametrize("argv, text", [
    (["--rate", "-5"], "--rate"),
    (["--duration", "0"], "--duration"),
    (["--trajectory", "no-such-trajectory"], "no-such-trajectory"),
    (["--config", "/nonexistent.toml"], "no such file"),
    (["--bus-kwargs", f"hop_limit={REFUSED_HOP_LIMIT}", "-i", "udp_multicast"], "hop_limit"),
    (["--idle-poll"], "--idle-poll needs --rt"),
    # the children's own flags and tables, refused before either starts
    (["--scenario", "bogus"], 'unknown scenario "bogus"'),
    (["--controller", "bogus"], 'unknown controller "bogus"'),
    (["--faults", "drop=2"], "drop"),
    (["--initial-pose", "1,2"], "--initial-pose"),
])
def test_bad_input_gets_one_line_and_status_2(tmp_path: Path, argv: list[str], text: str
                                              ) -> None:
    result = wmr_hil("run", "--out", str(tmp_path / "x"), *argv, timeout=60)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and text in lines[0], result.stderr
    assert not (tmp_path / "x").exists(), "a refused run must not leave a half-written folder"


@pytest.mark.parametrize("flag, text, expected", [
    ("--config", "[estimator]\nhistory = 0\n", '[estimator] expected "estimator.history"'),
    ("--config", "[estimator]\nnoise = 1\n", "[estimator] unknown key 'estimator.noise'"),
    ("--config", "[run]\nlockstep = \"yes\"\n", '[run] expected "run.lockstep" of type bool'),
    ("--config", "trajectory = 5\n", "[trajectory] must be a table"),
    ("--robot", "[gyro]\nrange_rad_s = -1.0\n", "gyro.range_rad_s must be positive"),
])
def test_bad_table_gets_one_line_naming_the_file_and_status_2(
        tmp_path: Path, flag: str, text: str, expected: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    result = wmr_hil("run", "--out", str(tmp_path / "x"), flag, str(path), timeout=60)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"wmr-hil: error: {path}: {expected}"), \
        result.stderr
    assert not (tmp_path / "x").exists(), "a refused run must not leave a half-written folder"


@pytest.mark.parametrize("scenario", ["ideal", "default", "mismatch", "payload"])
def test_every_scenario_runs_in_lockstep(tmp_path: Path, bus_port: int, scenario: str) -> None:
    result = lockstep_run(tmp_path / scenario, bus_port, "--scenario", scenario)
    assert result.returncode == 0, result.stderr
    run = json.loads((tmp_path / scenario / "run.json").read_text())
    assert run["plant"]["scenario"] == scenario
    scale = 1.3 if scenario == "mismatch" else 1.0
    assert run["robot"]["m_c"] == pytest.approx(run["nominal"]["m_c"] * scale)


@pytest.mark.parametrize("scenario", ["ideal", "payload"])
def test_scenarios_run_in_real_time(tmp_path: Path, bus_port: int, scenario: str) -> None:
    result = wmr_hil("run", "--duration", "3", "--scenario", scenario, "--config",
                     tolerant_config(tmp_path), "--bus-kwargs", f"port={bus_port}", "--out",
                     str(tmp_path / scenario))
    assert result.returncode == 0, result.stderr
    assert_every_slot_accounted_for(tmp_path / scenario, slots=3000)


def test_rt_with_idle_poll_runs_pinned_and_leaves_no_poller(tmp_path: Path,
                                                           bus_port: int) -> None:
    result = wmr_hil("run", "--rt", "--idle-poll", "--duration", "2", "--config",
                     tolerant_config(tmp_path), "--bus-kwargs", f"port={bus_port}", "--out",
                     str(tmp_path / "rt"))
    assert result.returncode == 0, result.stderr
    run = json.loads((tmp_path / "rt" / "run.json").read_text())
    cpus = sorted(os.sched_getaffinity(0))
    for process, cpu in (("plant", cpus[0]), ("controller", cpus[-1])):
        text = run[process]["rt"]
        assert "SCHED_FIFO" in text and f"pinned to CPU {cpu}" in text, text
        match = re.search(rf"CPU {cpu} kept from idling \(idle poll, pid (\d+)\)", text)
        assert match, text
        assert process_ended(int(match[1])), f"the {process}'s idle poller outlived it"
    assert_every_slot_accounted_for(tmp_path / "rt", slots=2000)
