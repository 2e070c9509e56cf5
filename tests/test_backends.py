"""Drive back-ends as packages: registration by entry point, lazy import, their settings
(``[drives.<name>]``, ``--drive-kwargs``, the alias flags) and the sensor set.

A third-party back-end is simulated the way pip installs one: a ``*.dist-info`` folder with
an ``entry_points.txt`` on ``sys.path`` (``PYTHONPATH`` for a child process), found by
:mod:`importlib.metadata` as any installed distribution is.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.metadata
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.__main__ import build_parser as controller_parser
from drivers.backends import BUILTIN, GROUP, backend_names, driver_class
from drivers.backends.cia402 import Cia402Settings
from drivers.backends.odrive import ODriveSettings
from drivers.cli import load_run_robot, resolve_run_options
from drivers.errors import ConfigError
from drivers.robot import dataclass_from_mapping, load_robot
from logs.reader import read_topic_table

#: a module that fails on import, and one that imports but exports no MotorDriver
BROKEN_MODULES = {
    "wmr_raising_backend.py": "raise RuntimeError('this back-end is broken')\n",
    "wmr_not_a_driver.py": "class Drives:\n    name = 'wrong'\n",
    "wmr_extra_backend.py": ("from drivers.backends.native import NativeDrives\n\n\n"
                             "class ExtraDrives(NativeDrives):\n    name = 'extra'\n"),
}
ENTRY_POINTS = f"""[{GROUP}]
missing = wmr_no_such_module:Drives
raising = wmr_raising_backend:Drives
wrong = wmr_not_a_driver:Drives
extra = wmr_extra_backend:ExtraDrives
"""


@pytest.fixture
def third_party(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A distribution ``wmr-third-party`` registering four back-ends: three broken (missing
    module, raising on import, not a MotorDriver) and one that works (``extra``)."""
    site = tmp_path / "site"
    info = site / "wmr_third_party-1.0.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: wmr-third-party\n"
                                   "Version: 1.0\n")
    (info / "entry_points.txt").write_text(ENTRY_POINTS)
    for name, text in BROKEN_MODULES.items():
        (site / name).write_text(text)
    monkeypatch.syspath_prepend(str(site))
    return site


def test_the_shipped_backends_are_registered_through_the_entry_point_group() -> None:
    entries = {e.name: e.value for e in importlib.metadata.entry_points(group=GROUP)}
    assert entries == dict(BUILTIN)
    for name in BUILTIN:
        assert driver_class(name).name == name


def test_a_third_party_backend_is_found_and_a_broken_one_breaks_only_itself(
        third_party: Path) -> None:
    assert set(backend_names()) == {"native", "odrive", "cia402", "missing", "raising", "wrong",
                                    "extra"}
    assert backend_names()[0] == "native"
    assert driver_class("extra").name == "extra"
    for name, text in (("missing", "No module named 'wmr_no_such_module'"),
                       ("raising", "RuntimeError: this back-end is broken"),
                       ("wrong", "is not a MotorDriver subclass named 'wrong'")):
        with pytest.raises(ConfigError, match=f"the {name} drives back-end .* {text}"):
            driver_class(name)
    # the others load, and so does a robot file with a broken back-end's table
    assert driver_class("native").name == "native" and driver_class("odrive").name == "odrive"
    robot = dataclass_from_mapping(type(load_robot()), {"drives": {"raising": {"x": 1}}}, "r")
    assert robot.drives.backends["raising"] == {"x": 1}
    with pytest.raises(ConfigError, match="raising drives back-end"):
        robot.drives.settings("raising")


def test_a_broken_backend_is_refused_in_one_line_and_the_others_still_run(
        third_party: Path, tmp_path: Path, bus_port: int) -> None:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(third_party),
                                                        os.environ.get("PYTHONPATH", "")])}
    refused = subprocess.run(
        [sys.executable, "-m", "wmr_hil", "run", "--drives", "raising", "--duration", "1",
         "--out", str(tmp_path / "no")],
        capture_output=True, text=True, env=env, timeout=120, check=False)
    assert refused.returncode == 2
    assert refused.stderr.strip().splitlines() == [(
        "wmr-hil: error: the raising drives back-end (wmr_raising_backend:Drives) cannot be "
        "imported: RuntimeError: this back-end is broken")]
    assert not (tmp_path / "no").exists()
    helped = subprocess.run([sys.executable, "-m", "plant_emulator", "--help"],
                            capture_output=True, text=True, env=env, timeout=120, check=False)
    assert helped.returncode == 0 and "missing, native" not in helped.stdout
    assert "extra, missing, odrive, raising, wrong" in " ".join(helped.stdout.split())
    ran = subprocess.run(
        [sys.executable, "-m", "wmr_hil", "run", "--lockstep", "--duration", "0.5",
         "--bus-kwargs", f"port={bus_port}", "--out", str(tmp_path / "run")],
        capture_output=True, text=True, env=env, timeout=240, check=False)
    assert ran.returncode == 0, ran.stderr


def parse(*argv: str) -> argparse.Namespace:
    return controller_parser().parse_args(list(argv))


def test_drive_kwargs_set_the_backend_settings_typed_by_their_fields() -> None:
    options = resolve_run_options(parse("--drives", "odrive", "--drive-kwargs", "node_ids=2,3",
                                        "protocol=0.5.6", "watchdog_timeout_s=0.25"))
    settings = load_run_robot(options).drives.settings("odrive")
    assert settings == ODriveSettings(node_ids=(2, 3), protocol="0.5.6", watchdog_timeout_s=0.25)


def test_the_odrive_flags_are_aliases_of_drive_kwargs() -> None:
    by_alias = resolve_run_options(parse("--drives", "odrive", "--odrive-protocol", "0.5.6",
                                         "--odrive-encoder-rate-ms", "2"))
    by_kwargs = resolve_run_options(parse("--drives", "odrive", "--drive-kwargs",
                                          "protocol=0.5.6", "encoder_rate_ms=2"))
    assert by_alias.drive_kwargs == by_kwargs.drive_kwargs == {"protocol": "0.5.6",
                                                               "encoder_rate_ms": "2"}
    assert (load_run_robot(by_alias).drives.settings("odrive")
            == ODriveSettings(protocol="0.5.6", encoder_rate_ms=2))


def test_the_run_table_sets_drive_kwargs_and_the_flags_win(tmp_path: Path) -> None:
    config = tmp_path / "run.toml"
    config.write_text('[run]\ndrives = "odrive"\nodrive_protocol = "0.5.6"\n'
                      "drive_kwargs = {heartbeat_rate_ms = 50, encoder_rate_ms = 5}\n")
    options = resolve_run_options(parse("--config", str(config), "--drive-kwargs",
                                        "encoder_rate_ms=2"))
    assert (load_run_robot(options).drives.settings("odrive")
            == ODriveSettings(protocol="0.5.6", heartbeat_rate_ms=50, encoder_rate_ms=2))


@pytest.mark.parametrize("argv, text", [
    (["--drives", "odrive", "--drive-kwargs", "bogus=1"],
     ("unknown --drive-kwargs key 'bogus' for --drives odrive (known: node_ids, protocol, "
      "encoder_rate_ms, heartbeat_rate_ms, watchdog_timeout_s)")),
    (["--drive-kwargs", "protocol=0.6"],
     "unknown --drive-kwargs key 'protocol' for --drives native (known: none)"),
    (["--odrive-protocol", "0.5.6"],
     "--drives odrive settings (protocol) given, but the run's drives are native"),
    (["--drives", "odrive", "--drive-kwargs", "node_ids=1"],
     'expected "drives.odrive.node_ids" to be an array of 2 ints, but got (1,)'),
    (["--drives", "odrive", "--drive-kwargs", "encoder_rate_ms=fast"],
     "expected --drive-kwargs encoder_rate_ms= a value like 10, but got 'fast'"),
    (["--drives", "odrive", "--sensors", "native"],
     "--sensors native does not run with --drives odrive (it runs with --sensors none)"),
    (["--drives", "cia402", "--drive-kwargs", "bogus=1"],
     ("unknown --drive-kwargs key 'bogus' for --drives cia402 (known: node_ids, layout, eds, "
      "increments_per_rev, rated_torque_mNm, velocity_unit, sync_counter, heartbeat_ms, "
      "rpdo_watchdog_s, sdo_timeout_s, boot_timeout_s)")),
    (["--drives", "cia402", "--drive-kwargs", "eds=/no/such.eds"],
     '"drives.cia402.eds": no such file: /no/such.eds'),
    (["--drives", "cia402", "--drive-kwargs", "node_ids=3,4"],
     ("CiA 402 node id 3 collides with the native sensors' frames on the bus: its CANopen ids "
      "hold IMU (0x183); choose other drives.cia402.node_ids")),
    (["--drives", "cia402", "--drive-kwargs", "node_ids=4,1"],
     ("CiA 402 node id 4 collides with the native sensors' frames on the bus: its CANopen ids "
      "hold EMCY_IMU (0x084), POSE_FIX_XY (0x184), HEARTBEAT_IMU (0x704); choose other "
      "drives.cia402.node_ids")),
    (["--drives", "cia402", "--drive-kwargs", "layout=dual_axis"],
     ('expected "drives.cia402.node_ids" to name one node twice with layout "dual_axis", but '
      "got [1, 2]")),
    (["--drives", "cia402", "--drive-kwargs", "velocity_unit=rps"],
     ('expected "drives.cia402.velocity_unit" one of inc/s, rpm, 0.1rpm, 0.01rpm, 0.001rpm, '
      "but got 'rps'")),
    (["--drives", "cia402", "--drive-kwargs", "sync_counter=1"],
     'expected "drives.cia402.sync_counter" 0 (no counter) or 2..240 (CiA 301), but got 1'),
    (["--drives", "cia402", "--sensors", "native"],
     "--sensors native does not run with --drives cia402 (it runs with --sensors none)"),
    (["--drives", "cia402", "--bus-timing", "--lockstep"],
     ("--bus-timing in lock-step models the native cycle's frames (SYNC with its seq, the "
      "encoder and torque frames); with --drives cia402 it runs in real time only for now")),
])
def test_bad_drive_settings_get_one_line_and_status_2(argv: list[str], text: str,
                                                      tmp_path: Path) -> None:
    result = subprocess.run([sys.executable, "-m", "controller", *argv, "--out",
                             str(tmp_path / "no")],
                            capture_output=True, text=True, timeout=120, check=False)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [f"wmr-controller: error: {text}"]


@pytest.mark.parametrize("text, error", [
    ("[FileInfo]\nFileName=x\n[1000\n", ("not a valid EDS: ParsingError: Source contains "
     "parsing errors: ")),
    ("[FileInfo]\nFileName=x\n", ("not a CiA 402 drive's EDS: it has no 0x1000 device type "
     "(canopen: eds file does not have a DeviceInfo section. This section is mandatory)")),
])
def test_a_malformed_eds_gets_one_line_and_status_2(text: str, error: str,
                                                    tmp_path: Path) -> None:
    eds = tmp_path / "drive.eds"
    eds.write_text(text)
    result = subprocess.run([sys.executable, "-m", "controller", "--drives", "cia402",
                             "--drive-kwargs", f"eds={eds}", "--out", str(tmp_path / "no")],
                            capture_output=True, text=True, timeout=120, check=False)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"wmr-controller: error: {eds}: {error}")


@settings(max_examples=60, deadline=None)
@given(st.lists(st.text(st.characters(codec="ascii", exclude_characters="\0"), max_size=12),
                min_size=1, max_size=4))
def test_random_drive_kwargs_are_accepted_or_refused_in_one_line(pairs: list[str]) -> None:
    try:
        args = parse("--drives", "odrive", "--drive-kwargs", *pairs)
    except SystemExit as stop:  # argparse: KEY=VALUE malformed, one usage line
        assert stop.code == 2
        return
    try:
        load_run_robot(resolve_run_options(args))
    except ConfigError as error:
        assert "\n" not in str(error)


@settings(max_examples=80, deadline=None)
@given(st.lists(st.tuples(st.sampled_from([f.name for f in dataclasses.fields(Cia402Settings)]),
                          st.text(st.characters(codec="ascii", exclude_characters="\0"),
                                  max_size=12)),
                min_size=1, max_size=3))
def test_random_cia402_settings_are_accepted_or_refused_in_one_line(
        pairs: list[tuple[str, str]]) -> None:
    """Known keys, random values: typed, validated, and the node ids and EDS checked where
    the controller checks them (the ids it consumes), each refusal in one line."""
    try:
        args = parse("--drives", "cia402", "--drive-kwargs",
                     *(f"{key}={value}" for key, value in pairs))
    except SystemExit as stop:
        assert stop.code == 2
        return
    try:
        description = load_run_robot(resolve_run_options(args))
        driver_class("cia402").frame_ids(description)
    except ConfigError as error:
        assert "\n" not in str(error)


def test_the_sensor_set_is_its_own_setting(tmp_path: Path, bus_port: int) -> None:
    """Native drives without the native sensors: odometry alone, lock-step."""
    folder = tmp_path / "run"
    result = subprocess.run(
        [sys.executable, "-m", "wmr_hil", "run", "--lockstep", "--duration", "1",
         "--sensors", "none", "--bus-kwargs", f"port={bus_port}", "--out", str(folder)],
        capture_output=True, text=True, timeout=240, check=False)
    assert result.returncode == 0, result.stderr
    run = json.loads((folder / "run.json").read_text())
    assert run["controller"]["sensors"] == "none"
    assert run["controller"]["sensor_report"]["frame_rates"] == {}
    assert run["controller"]["drive_report"]["synchronous"] is True
    estimates = read_topic_table(folder / "controller.mcap", "/estimator/state")
    assert estimates["seq"].size == 1000 and all(estimates["predict_only"][1:])
    heartbeats = read_topic_table(folder / "controller.mcap", "/bus/heartbeat")
    assert set(heartbeats["node"].tolist()) == {2, 3}  # the drives only: no IMU, pose sensor
