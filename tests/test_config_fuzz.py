"""Bad input gets a one-line ConfigError, never another exception (hypothesis).

Random config files, every table of them, and random robot description files, through
everything ``wmr-hil run`` checks before it starts (:func:`drivers.cli.resolve_run_options`
and the controller's and the plant's ``build``); random ``[run]`` tables and whole config
files for :func:`drivers.cli.resolve_run_options`,
random robot descriptions for :func:`drivers.robot.dataclass_from_mapping` and
:func:`drivers.robot.load_robot`, random ``[scenario]`` overrides for
:func:`plant_emulator.scenarios.load_scenario`, random waypoint files for
:func:`controller.trajectories.make_trajectory`, and random ``--faults`` specs and tables for
:func:`drivers.faults.load_faults`. Each is either accepted or refused with a
:class:`~drivers.errors.ConfigError` whose message is one line.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import math
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller.__main__ import build as build_controller
from controller.__main__ import build_parser as controller_parser
from controller.estimator import EstimatorOptions
from controller.laws import CONTROLLER_NAMES, CONTROLLERS
from controller.node import SafetyLimits
from controller.trajectories import (
    COMMON_OPTIONS,
    SHAPE_OPTIONS,
    TRAJECTORY_NAMES,
    make_trajectory,
)
from drivers.cli import CONFIG_TABLES, RunOptions, resolve_run_options
from drivers.errors import ConfigError
from drivers.faults import DEVICE_KEYS, load_faults
from drivers.robot import RobotDescription, dataclass_from_mapping, load_robot
from plant_emulator.__main__ import build as build_plant
from plant_emulator.scenarios import SCENARIO_NAMES, load_scenario

FUZZ = settings(max_examples=150, deadline=None,
                suppress_health_check=[HealthCheck.too_slow])

ROBOT = load_robot()

# --- TOML ---------------------------------------------------------------------------------


def toml_string(text: str) -> str:
    """A TOML basic string for ``text`` (control characters and DEL escaped)."""
    out = []
    for c in text:
        if c in '"\\':
            out.append("\\" + c)
        elif ord(c) < 0x20 or ord(c) == 0x7F:
            out.append(f"\\u{ord(c):04x}")
        else:
            out.append(c)
    return '"' + "".join(out) + '"'


def toml_value(value: Any) -> str:
    """``value`` as an inline TOML value."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return toml_string(value)
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    return "{" + ", ".join(f"{toml_string(k)} = {toml_value(v)}" for k, v in value.items()) + "}"


def toml_document(tables: dict[str, Any]) -> str:
    """A TOML document with one line per top-level key (tables inline)."""
    return "".join(f"{toml_string(k)} = {toml_value(v)}\n" for k, v in tables.items())


#: characters that end a line (str.splitlines); kept out of keys and strings here, see
#: test_key_with_a_line_break_is_still_reported_on_one_line
LINE_BREAKS = "\n\r\x0b\x0c\x1c\x1d\x1e\x85\u2028\u2029"


def words(max_size: int) -> st.SearchStrategy[str]:
    return st.text(st.characters(exclude_characters=LINE_BREAKS, exclude_categories=["Cs"]),
                   max_size=max_size)


scalars = st.one_of(st.booleans(), st.integers(-(2**63), 2**63 - 1), st.floats(), words(12))
values = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(words(8), inner, max_size=4)),
    max_leaves=8)


def tables_with(keys: list[str]) -> st.SearchStrategy[dict[str, Any]]:
    """Mappings whose keys are mostly from ``keys`` (and sometimes not)."""
    return st.dictionaries(st.one_of(st.sampled_from(keys), words(8)), values,
                           max_size=6)


@contextmanager
def written(text: str, suffix: str = ".toml") -> Iterator[Path]:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"input{suffix}"
        path.write_text(text, encoding="utf-8")
        yield path


def accepted_or_config_error(call: Callable[[], object]) -> None:
    """Call; a ConfigError must be one line, any other exception fails the test."""
    try:
        call()
    except ConfigError as error:
        assert len(str(error).splitlines()) == 1, repr(str(error))


# --- drivers.cli ----------------------------------------------------------------------------

RUN_KEYS = [f.name for f in dataclasses.fields(RunOptions) if f.name not in ("config", "tables")]


@FUZZ
@given(tables_with(RUN_KEYS))
def test_random_run_tables_are_accepted_or_refused_in_one_line(run: dict[str, Any]) -> None:
    with written(toml_document({"run": run})) as path:
        accepted_or_config_error(lambda: resolve_run_options(argparse.Namespace(
            config=str(path))))


@FUZZ
@given(st.dictionaries(st.one_of(st.sampled_from(CONFIG_TABLES), words(8)),
                       values, max_size=4))
def test_random_config_files_are_accepted_or_refused_in_one_line(doc: dict[str, Any]) -> None:
    with written(toml_document(doc)) as path:
        accepted_or_config_error(lambda: resolve_run_options(argparse.Namespace(
            config=str(path))))


def test_key_with_a_line_break_is_still_reported_on_one_line() -> None:
    with written(toml_document({"run": {"rate\nhz": 1}})) as path:
        accepted_or_config_error(lambda: resolve_run_options(argparse.Namespace(
            config=str(path))))


@FUZZ
@given(st.text(max_size=80))
def test_random_text_as_a_config_file_is_refused_in_one_line(text: str) -> None:
    with written(text) as path:
        accepted_or_config_error(lambda: resolve_run_options(argparse.Namespace(
            config=str(path))))


# --- drivers.robot --------------------------------------------------------------------------

ROBOT_SECTIONS = {f.name: [g.name for g in dataclasses.fields(getattr(RobotDescription(),
                                                                       f.name))]
                  for f in dataclasses.fields(RobotDescription)}
robot_sections = st.fixed_dictionaries({}, optional={
    section: tables_with(keys) for section, keys in ROBOT_SECTIONS.items()})
robot_tables = st.one_of(robot_sections, tables_with(list(ROBOT_SECTIONS)))


@FUZZ
@given(robot_tables)
def test_random_robot_mappings_are_accepted_or_refused_in_one_line(
        mapping: dict[str, Any]) -> None:
    accepted_or_config_error(lambda: dataclass_from_mapping(RobotDescription, mapping, "robot"))


@FUZZ
@given(robot_tables)
def test_random_robot_files_are_accepted_or_refused_in_one_line(
        mapping: dict[str, Any]) -> None:
    with written(toml_document(mapping)) as path:
        accepted_or_config_error(lambda: load_robot(path))


# --- plant_emulator.scenarios ---------------------------------------------------------------

scenario_overrides = st.fixed_dictionaries({}, optional={
    "substeps": scalars, "mass_scale": scalars,
    "payloads": st.one_of(values, st.lists(tables_with(["t_s", "mass_kg"]), max_size=3)),
    "truth": robot_tables, "nominal": robot_tables,
}) | tables_with(["substeps", "mass_scale", "payloads", "truth", "nominal"])


@FUZZ
@given(st.one_of(st.sampled_from(SCENARIO_NAMES), words(8)), scenario_overrides)
def test_random_scenario_overrides_are_accepted_or_refused_in_one_line(
        name: str, overrides: dict[str, Any]) -> None:
    accepted_or_config_error(lambda: load_scenario(name, ROBOT, overrides))


# --- controller.trajectories ----------------------------------------------------------------

coordinates = st.one_of(st.floats(-50, 50), st.floats(), st.integers(-100, 100),
                        words(4))
rows = st.lists(st.lists(coordinates, min_size=0, max_size=3), max_size=6)


def csv_text(table: list[list[Any]]) -> str:
    return "".join(",".join(str(v) for v in row) + "\n" for row in table)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(rows, st.booleans())
def test_random_csv_waypoints_are_accepted_or_refused_in_one_line(
        table: list[list[Any]], header: bool) -> None:
    text = ("x,y\n" if header else "") + csv_text(table)
    with written(text, ".csv") as path:
        accepted_or_config_error(lambda: make_trajectory(str(path), ROBOT.robot,
                                                         duration_s=10.0))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.fixed_dictionaries({"waypoints": st.one_of(rows, values)}, optional={
    "closed": scalars, "speed_m_s": scalars, "ramp_s": scalars}) | tables_with(
    ["waypoints", "closed", "speed_m_s", "ramp_s"]))
def test_random_toml_waypoints_are_accepted_or_refused_in_one_line(doc: dict[str, Any]) -> None:
    with written(toml_document(doc)) as path:
        accepted_or_config_error(lambda: make_trajectory(str(path), ROBOT.robot,
                                                         duration_s=10.0))


# --- drivers.faults -------------------------------------------------------------------------

FAULT_KEYS = ["drop", "burst", "delay", "jitter", "duplicate", "reorder", "corrupt", "ids",
              "error_frames", "error_bit", "bus_off", "rogue",
              *DEVICE_KEYS, "plant", "controller"]
spec_items = st.tuples(st.sampled_from(["", "plant.", "controller.", "x."]),
                       st.one_of(st.sampled_from(FAULT_KEYS), words(5)),
                       st.one_of(st.sampled_from(["0.1", "2ms", "0.1:5", "left@1s:2s", "1s",
                                                  "0.5@1s", "ENCODER_L+0x182", "2", "crc",
                                                  "end", "random", "40", "0", "2s:0.5s",
                                                  "0x001@1s", "0x050:200us@2s:1s",
                                                  "SYNC:0s@1s", "0x900@1s"]),
                                 words(8)))


@FUZZ
@given(st.lists(spec_items, max_size=5).map(
    lambda items: ",".join(f"{r}{k}={v}" for r, k, v in items)) | words(40),
       tables_with(FAULT_KEYS))
def test_random_fault_specs_and_tables_are_accepted_or_refused_in_one_line(
        spec: str, table: dict[str, Any]) -> None:
    accepted_or_config_error(lambda: load_faults(spec, table))
    accepted_or_config_error(lambda: load_faults(spec, None))


@FUZZ
@given(st.lists(spec_items, max_size=4).map(
    lambda items: ",".join(f"{r}{k}={v}" for r, k, v in items)),
       st.sampled_from([None, "classic", "fd", "fd-brs"]), st.booleans())
def test_random_wire_fault_specs_pass_the_bus_model_check_or_get_one_line(
        spec: str, bus: str | None, lockstep: bool) -> None:
    """What wmr-hil run checks before it starts: the spec, then the model's refusals (a wire
    fault without --bus-timing or in real time, error_bit=N inside an FD data phase)."""
    from drivers.timedbus import BusTimingConfig, check_faults
    from drivers.wire import BusTiming
    config = None if bus is None else BusTimingConfig(BusTiming(
        1e6, 5e6 if bus == "fd-brs" else None, fd=bus != "classic"))

    def check() -> None:
        check_faults(config, load_faults(spec, None), lockstep=lockstep, seed=1)
    accepted_or_config_error(check)


# --- every table, through what wmr-hil run checks before it starts -------------------------


def law_options() -> list[str]:
    """The options of every control law (each law's ``OPTIONS``)."""
    keys: set[str] = set()
    for module_name, class_name in CONTROLLERS.values():
        keys |= set(getattr(importlib.import_module(module_name), class_name).OPTIONS)
    return sorted(keys)


def named(names: tuple[str, ...]) -> st.SearchStrategy[Any]:
    """Mostly one of ``names``, sometimes any value."""
    return st.one_of(st.sampled_from(names), values)


#: the keys of each table of a config file
TABLE_KEYS: dict[str, list[str]] = {
    "run": RUN_KEYS,
    "scenario": ["substeps", "mass_scale", "payloads", "truth", "nominal"],
    "controller": law_options(),
    "trajectory": sorted({*COMMON_OPTIONS, *(k for o in SHAPE_OPTIONS.values() for k in o)}),
    "estimator": [f.name for f in dataclasses.fields(EstimatorOptions)],
    "safety": [f.name for f in dataclasses.fields(SafetyLimits)],
    "faults": FAULT_KEYS,
}
run_tables = st.fixed_dictionaries({}, optional={
    "controller": named(CONTROLLER_NAMES), "trajectory": named(TRAJECTORY_NAMES),
    "scenario": named(SCENARIO_NAMES), "drives": named(("native", "odrive")),
    "lockstep": scalars, "seed": scalars, "robot": values}) | tables_with(RUN_KEYS)
config_files = st.fixed_dictionaries({}, optional={
    "run": run_tables, "scenario": scenario_overrides,
    **{name: tables_with(keys) for name, keys in TABLE_KEYS.items()
       if name not in ("run", "scenario")}})


def check_before_start(argv: list[str]) -> None:
    """What ``wmr-hil run`` checks before it starts either process (flags, every table)."""
    # a short run at a low rate: check_feasible samples the whole run
    args = controller_parser().parse_args([*argv, "--duration", "2", "--rate", "50"])
    options = resolve_run_options(args)
    setup = build_controller(args, options)
    x, y, theta = setup.trajectory.start_pose()
    build_plant(options, None, f"{x!r},{y!r},{math.degrees(theta)!r}")


@FUZZ
@given(config_files)
def test_any_value_in_any_table_is_accepted_or_refused_in_one_line(
        doc: dict[str, Any]) -> None:
    with written(toml_document(doc)) as path:
        accepted_or_config_error(lambda: check_before_start(["--config", str(path)]))


@FUZZ
@given(robot_sections)
def test_any_robot_file_is_accepted_or_refused_in_one_line_before_start(
        mapping: dict[str, Any]) -> None:
    with written(toml_document(mapping)) as path:
        accepted_or_config_error(lambda: check_before_start(["--robot", str(path)]))


def test_a_bad_estimator_table_names_the_file_the_table_and_the_key() -> None:
    for table, text in (({"x": 1}, "unknown key 'estimator.x'"),
                        ({"history": 0}, '"estimator.history" of at least 1'),
                        ({"q_scale": "a"}, '"estimator.q_scale" to be a number')):
        with written(toml_document({"estimator": table})) as path:
            try:
                check_before_start(["--config", str(path)])
            except ConfigError as error:
                assert str(error).startswith(f"{path}: [estimator] "), str(error)
                assert text in str(error)
            else:
                raise AssertionError(f"[estimator] {table} accepted")


def test_a_flag_error_is_not_blamed_on_a_table() -> None:
    with written(toml_document({"controller": {"kappa": 2.0}})) as path:
        try:
            check_before_start(["--config", str(path), "--controller", "bogus"])
        except ConfigError as error:
            assert str(error).startswith('unknown controller "bogus"'), str(error)
        else:
            raise AssertionError("--controller bogus accepted")


def test_a_nul_character_in_a_file_name_is_refused_in_one_line() -> None:
    for key, value in (("robot", "a\0b.toml"), ("trajectory", "a\0b.csv"), ("out", "a\0b")):
        with written(toml_document({"run": {key: value}})) as path:
            try:
                check_before_start(["--config", str(path)])
            except ConfigError as error:
                assert str(error).startswith(f'{path}: [run] expected "run.{key}" to be a '
                                             "file name"), str(error)
            else:
                raise AssertionError(f"run.{key} with a NUL accepted")
