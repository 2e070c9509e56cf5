"""Command-line pieces shared by ``wmr-plant``, ``wmr-controller`` and ``wmr-hil run``.

The bus flags come from :func:`drivers.bus.add_bus_arguments`; this module adds the run
flags (docs/usage.md: ``--config``, ``--duration``, ``--rate``, ``--lockstep``, ``--seed``,
``--out`` …), merges them with the ``[run]`` table of a config file (flags win), and maps
exceptions to one-line messages and exit statuses in one place (:func:`run_main`). A stop
by signal is a request the loops honour at safe points (:class:`StopRequest`).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import errno
import fcntl
import json
import math
import os
import resource
import shlex
import signal
import sys
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any, TypeVar

from drivers.argparser import one_line
from drivers.backends import DEFAULT as DEFAULT_DRIVES
from drivers.backends import backend_names, driver_class
from drivers.bus import add_bus_arguments
from drivers.errors import ConfigError, WmrError, exit_status
from drivers.motor import MotorDriver
from drivers.robot import RobotDescription, dataclass_from_mapping, load_robot, read_toml
from drivers.sensors import SENSOR_SETS
from drivers.timedbus import add_bus_timing_arguments

#: Tables a config file may hold, and who reads them
CONFIG_TABLES = ("run", "scenario", "controller", "trajectory", "estimator", "safety",
                 "faults")


@dataclass(frozen=True)
class RunOptions:
    """Options common to both processes, resolved from flags and the config file."""

    rate_hz: float = 1000.0
    duration_s: float = 60.0
    lockstep: bool = False
    seed: int = 1
    robot: str | None = None
    trajectory: str = "circle"
    scenario: str = "default"
    controller: str = "hierarchical"
    out: str | None = None
    log_frames: bool = False
    rt: bool = False
    idle_poll: bool = False
    faults: str | None = None
    #: motor-driver back-end (:func:`drivers.backends.backend_names`)
    drives: str = DEFAULT_DRIVES
    #: the back-end's settings for this run, over its ``[drives.<name>]`` table
    #: (``--drive-kwargs k=v``, the back-end's alias flags, ``[run] drive_kwargs``)
    drive_kwargs: Mapping[str, Any] = field(default_factory=dict)
    #: the sensors on the bus besides the drives (:data:`drivers.sensors.SENSOR_SETS`);
    #: None: the back-end's default (:attr:`drivers.motor.MotorDriver.sensor_sets`)
    sensors: str | None = None
    #: model the virtual bus's bit timing and arbitration (:mod:`drivers.timedbus`)
    bus_timing: bool = False
    #: with ``bus_timing`` in lock-step: the controller's modeled compute time [us]
    lockstep_compute_us: float | None = None
    #: the config file (``--config``), or None
    config: str | None = None
    #: the other tables of the config file, by name
    tables: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)

    @property
    def resolved_sensors(self) -> str:
        """The run's sensor set: :attr:`sensors`, or the back-end's default."""
        return self.sensors or driver_class(self.drives).sensor_sets[0]

    @property
    def period_s(self) -> float:
        """Control period [s]."""
        return 1.0 / self.rate_hz

    @property
    def cycles(self) -> int:
        """Number of control cycles in the run."""
        return round(self.duration_s * self.rate_hz)


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the bus flags and the run flags shared by every process."""
    add_bus_arguments(parser)
    group = parser.add_argument_group("run arguments")
    group.add_argument("--config", metavar="FILE.toml",
                       help="run configuration (tables: " + ", ".join(CONFIG_TABLES) + ")")
    group.add_argument("--robot", metavar="FILE.toml",
                       help="robot description (default: drivers/robot.toml)")
    group.add_argument("--duration", type=float, metavar="S", help="run length [s] (60)")
    group.add_argument("--rate", type=float, metavar="HZ", help="control rate [Hz] (1000)")
    group.add_argument("--lockstep", action="store_true", default=None,
                       help="deterministic lock-step clock: each SYNC advances one period")
    group.add_argument("--seed", type=int, metavar="N", help="random seed (1)")
    group.add_argument("--out", metavar="DIR", help="run folder (default: runs/<UTC time>)")
    group.add_argument("--log-frames", action="store_true", default=None,
                       help="record every CAN frame sent and received in the MCAP log")
    group.add_argument("--rt", action="store_true", default=None,
                       help="ask for SCHED_FIFO, CPU affinity and GC control")
    group.add_argument("--idle-poll", action="store_true", default=None,
                       help="with --rt: keep the process's CPU from idling during the run "
                            "(a busy loop at SCHED_IDLE, like the kernel's idle=poll; for "
                            "VMs whose CPUs wake slowly from a halt)")
    group.add_argument("--faults", metavar="SPEC",
                       help="fault injection, e.g. 'drop=0.05,duplicate=0.01' (see "
                            "docs/faults.md; also the [faults] table of --config)")
    names = backend_names()
    group.add_argument("--drives", choices=names, metavar="NAME",
                       help=f"motor drivers, one of {', '.join(names)} (the back-ends "
                            "registered in the wmr_hil.drives entry points; default "
                            f"{DEFAULT_DRIVES}; docs/backends.md)")
    group.add_argument("--drive-kwargs", nargs="+", metavar="DRIVE_KWARG",
                       action=_DriveKwargsAction,
                       help="settings of the --drives back-end over its [drives.<name>] "
                            "table of the robot description, e.g. --drives odrive "
                            "--drive-kwargs protocol=0.5.6 encoder_rate_ms=2 "
                            "(as python-can's --bus-kwargs)")
    group.add_argument("--sensors", choices=SENSOR_SETS,
                       help="sensors on the bus besides the drives: the native IMU and pose "
                            "sensor (SYNC-sampled), or none (odometry alone); default: the "
                            "--drives back-end's (docs/backends.md)")
    for name in names:
        try:
            cls = driver_class(name)
        except ConfigError:  # a back-end that fails to import breaks only itself
            continue
        for flag, (key, text) in cls.flag_aliases.items():
            group.add_argument(flag, dest=_alias_dest(name, key), metavar=key.upper(),
                               help=f"{text} (--drives {name}; as --drive-kwargs {key}=...)")
    group.add_argument("--live", metavar="[HOST:]PORT",
                       help="serve the run live over the Foxglove WebSocket protocol at "
                            "ws://HOST:PORT (HOST 127.0.0.1 unless named; PORT 0: any free "
                            "port; docs/live.md)")
    # wmr-hil run --live: the socket its child's log sink forwards the live view to
    group.add_argument("--live-fd", type=int, help=argparse.SUPPRESS)
    add_bus_timing_arguments(parser)


def _alias_dest(backend: str, key: str) -> str:
    return f"drive_alias:{backend}:{key}"


class _DriveKwargsAction(argparse.Action):
    """``k=v …`` into a dict of strings (typed later, by the back-end's settings fields)."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: str | Sequence[Any] | None, option_string: str | None = None
                 ) -> None:
        kwargs: dict[str, str] = {}
        for arg in values or ():
            key, sep, value = str(arg).partition("=")
            if not sep or not key.replace("_", "a").isalnum() or key[0].isdigit():
                raise argparse.ArgumentError(self, f"expected KEY=VALUE, but got {arg!r}")
            kwargs[key] = value
        setattr(namespace, self.dest, kwargs)


def command_line_drive_kwargs(args: argparse.Namespace, drives: str | None = None
                              ) -> dict[str, dict[str, str]]:
    """The back-end settings given as flags (``--drive-kwargs`` and the alias flags), by
    back-end name (``--drive-kwargs`` belongs to the run's ``drives``, default: the
    ``--drives`` flag's)."""
    out: dict[str, dict[str, str]] = {}
    for dest, value in vars(args).items():
        if dest.startswith("drive_alias:") and value is not None:
            _, backend, key = dest.split(":")
            out.setdefault(backend, {})[key] = str(value)
    given = getattr(args, "drive_kwargs", None)
    if given:
        owner = drives or getattr(args, "drives", None) or DEFAULT_DRIVES
        out.setdefault(owner, {}).update(given)
    return out


def drive_kwargs_argv(args: argparse.Namespace) -> list[str]:
    """The flags that pass the command line's back-end settings on (``wmr-hil run``)."""
    given = command_line_drive_kwargs(args)
    pairs = [f"{k}={v}" for kwargs in given.values() for k, v in sorted(kwargs.items())]
    return ["--drive-kwargs", *pairs] if pairs else []


def resolve_run_options(args: argparse.Namespace) -> RunOptions:
    """Merge the flags in ``args`` over the config file's ``[run]`` table over defaults.

    Every table must be a table; the ``[run]`` table's keys are checked here, the others'
    where they are used (:func:`with_table`).

    :raises ConfigError: on an unknown table or key, or a value of a wrong type or out of
        range, naming the file and the table, or the flag
    """
    tables: dict[str, Any] = {}
    config = getattr(args, "config", None)
    if config:
        tables = read_toml(config)
        for name, table in tables.items():
            if name not in CONFIG_TABLES:
                raise ConfigError(f"{config}: unknown table {one_line(repr(name))} "
                                  f"(known: {', '.join(CONFIG_TABLES)})")
            if not isinstance(table, Mapping):
                raise ConfigError(f"{config}: [{name}] must be a table, got "
                                  f"{type(table).__name__}")
    run_table = dict(tables.get("run", {}))
    #: back-end settings from the [run] table, by back-end ("": the run's drives)
    table_kwargs: dict[str, dict[str, Any]] = {}
    run_aliases = _run_table_aliases()
    try:
        if "drive_kwargs" in run_table:
            given = run_table.pop("drive_kwargs")
            if not isinstance(given, Mapping):
                raise ConfigError(f"run.drive_kwargs must be a table, got "
                                  f"{type(given).__name__}")
            table_kwargs.setdefault("", {}).update(given)
        for key in [key for key in run_table if key in run_aliases]:
            backend, setting = run_aliases[key]
            table_kwargs.setdefault(backend, {})[setting] = run_table.pop(key)
        from_file = dataclass_from_mapping(RunOptions, run_table, "run",
                                           exclude=_NOT_IN_RUN_TABLE)
        _check_values(from_file, lambda key: f'"run.{key}"')
    except ConfigError as error:
        raise ConfigError(f"{config}: [run] {one_line(str(error))}") from None
    values = {key: getattr(from_file, key) for key in run_table}
    for key in (f.name for f in dataclasses.fields(RunOptions)):
        value = getattr(args, _FLAGS.get(key, key), None)
        if key not in _NOT_IN_RUN_TABLE and value is not None:
            values[key] = value
    drives = str(values.get("drives", DEFAULT_DRIVES))
    table_kwargs[drives] = {**table_kwargs.pop("", {}), **table_kwargs.get(drives, {})}
    for backend, kwargs in command_line_drive_kwargs(args, drives).items():
        table_kwargs.setdefault(backend, {}).update(kwargs)
    for backend, kwargs in table_kwargs.items():
        if kwargs and backend != drives:
            raise ConfigError(f"--drives {backend} settings ({', '.join(sorted(kwargs))}) "
                              f"given, but the run's drives are {drives}")
    options = RunOptions(**values, config=config, drive_kwargs=table_kwargs.get(drives, {}),
                         tables={k: v for k, v in tables.items() if k != "run"})
    _check_values(options, lambda key: "--" + _FLAGS.get(key, key).replace("_", "-"))
    _check_combination(options)
    return options


#: RunOptions fields that are not ``[run]`` keys (``drive_kwargs`` is, as a table of its own)
_NOT_IN_RUN_TABLE = ("config", "tables", "drive_kwargs")
#: RunOptions fields that name a file or folder
_PATHS = ("robot", "trajectory", "out")
#: RunOptions fields whose flag (its namespace attribute) is named otherwise
_FLAGS = {"rate_hz": "rate", "duration_s": "duration"}


def _check_values(options: RunOptions, name: Callable[[str], str]) -> None:
    """Check each value's range; ``name(field)`` names it (a flag or a key) in errors."""
    for key in _PATHS:  # the OS refuses a NUL in a path with a ValueError of its own
        value = getattr(options, key)
        if value is not None and "\0" in value:
            raise ConfigError(f"expected {name(key)} to be a file name, but got {value!r} "
                              "(a NUL character)")
    if not 1.0 <= options.rate_hz <= 10000.0:
        raise ConfigError(f"expected {name('rate_hz')} between 1 and 10000 Hz, but got "
                          f"{options.rate_hz}")
    if not 0.0 < options.duration_s <= 86400:
        raise ConfigError(f"expected {name('duration_s')} between 0 and 86400 s, but got "
                          f"{options.duration_s}")
    if options.seed < 0:
        raise ConfigError(f"expected {name('seed')} to be a non-negative integer, but got "
                          f"{options.seed!r}")
    if options.drives not in backend_names():
        raise ConfigError(f"expected {name('drives')} to be one of "
                          f"{', '.join(backend_names())}, but got {options.drives!r}")
    if options.sensors is not None and options.sensors not in SENSOR_SETS:
        raise ConfigError(f"expected {name('sensors')} to be one of {', '.join(SENSOR_SETS)}, "
                          f"but got {options.sensors!r}")


def _check_combination(options: RunOptions) -> None:
    """Check the values that depend on each other (flags and ``[run]`` keys together)."""
    if options.idle_poll and not options.rt:
        raise ConfigError("--idle-poll needs --rt: it keeps the one CPU that --rt pins the "
                          "process to from idling")
    cls = driver_class(options.drives)
    if options.lockstep and not cls.synchronous:
        raise ConfigError(cls.lockstep_refusal())
    refusal = cls.bus_timing_refusal(options.lockstep) if options.bus_timing else None
    if refusal is not None:
        raise ConfigError(refusal)
    if options.resolved_sensors not in cls.sensor_sets:
        raise ConfigError(f"--sensors {options.resolved_sensors} does not run with --drives "
                          f"{options.drives} (it runs with --sensors "
                          f"{' or '.join(cls.sensor_sets)})")
    known = [f.name for f in dataclasses.fields(cls.settings_class)]
    unknown = sorted(set(options.drive_kwargs) - set(known))
    if unknown:
        raise ConfigError(f"unknown --drive-kwargs key {unknown[0]!r} for --drives "
                          f"{options.drives} (known: {', '.join(known) or 'none'})")


T = TypeVar("T")


def with_table(options: RunOptions, name: str,
               build: Callable[[Mapping[str, Any] | None], T]) -> T:
    """Return ``build(table)`` for the config file's table ``name`` (None when absent).

    A ConfigError that the table causes (it goes away without the table) names the file
    and the table: the one place where every table's errors get them.

    :raises ConfigError: as ``build``
    """
    table = options.tables.get(name)
    try:
        return build(table)
    except ConfigError as error:
        if table is None:
            raise
        try:
            build(None)
        except ConfigError:
            raise error from None
        raise ConfigError(f"{options.config}: [{name}] {one_line(str(error))}") from None


def _run_table_aliases() -> dict[str, tuple[str, str]]:
    """``[run]`` keys that alias back-end settings (the alias flags' names): key ->
    (back-end, setting)."""
    out = {}
    for name in backend_names():
        try:
            cls = driver_class(name)
        except ConfigError:
            continue
        for flag, (key, _) in cls.flag_aliases.items():
            out[flag.lstrip("-").replace("-", "_")] = (name, key)
    return out


def run_drive_settings(description: RobotDescription, options: RunOptions) -> Any:
    """The settings of the run's back-end: the description's ``[drives.<name>]`` table with
    the run's drive kwargs (strings from the command line typed by the settings' fields)
    over it.

    :raises ConfigError: for a key or value the back-end's settings refuse (one line)
    """
    cls: type[MotorDriver] = driver_class(options.drives)
    base = description.drives.settings(options.drives)
    if not options.drive_kwargs:
        return base
    values = dataclasses.asdict(base)
    for key, value in options.drive_kwargs.items():
        if key not in values:
            raise ConfigError(f"unknown --drive-kwargs key {key!r} for --drives "
                              f"{options.drives} (known: {', '.join(values) or 'none'})")
        values[key] = _typed(values[key], value, key) if isinstance(value, str) else value
    return dataclass_from_mapping(cls.settings_class, values, f"drives.{options.drives}")


def _typed(default: Any, text: str, key: str) -> Any:
    """``text`` as a value of the type of ``default`` (tuples: comma-separated)."""
    try:
        if isinstance(default, tuple):
            return tuple(_typed(default[0], part, key) for part in text.split(","))
        if isinstance(default, bool):
            if text.lower() not in ("true", "false", "1", "0"):
                raise ValueError
            return text.lower() in ("true", "1")
        if isinstance(default, (int, float)):
            return type(default)(text)
    except (ValueError, IndexError):
        raise ConfigError(f"expected --drive-kwargs {key}= a value like {default!r}, but got "
                          f"{text!r}") from None
    return text


def load_run_robot(options: RunOptions) -> RobotDescription:
    """Load the run's robot description, with the run's back-end settings
    (:func:`run_drive_settings`) in its ``[drives.<name>]`` table.

    :raises ConfigError: as :func:`drivers.robot.load_robot` and :func:`run_drive_settings`
    """
    description = load_robot(options.robot)
    if not options.drive_kwargs:
        return description
    settings = run_drive_settings(description, options)
    return dataclasses.replace(description, drives=description.drives.with_settings(
        options.drives, settings))


def parse_pose(text: str, flag: str = "--initial-pose") -> tuple[float, float, float]:
    """Parse ``X,Y,THETA_DEG`` (axle midpoint [m], heading [deg]) into (x, y, theta [rad]).

    :raises ConfigError: for anything but three finite numbers
    """
    try:
        x, y, theta_deg = (float(p) for p in text.split(","))
    except ValueError:
        raise ConfigError(f'expected {flag} X,Y,THETA_DEG, but got "{text}"') from None
    if not all(math.isfinite(v) for v in (x, y, theta_deg)):
        raise ConfigError(f'expected finite {flag} values, but got "{text}"')
    return x, y, math.radians(theta_deg)


def default_run_folder() -> Path:
    """Return ``runs/<UTC timestamp>`` (not created)."""
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%S.%fZ")
    return Path("runs") / stamp


def prepare_run_folder(out: str | None) -> Path:
    """Create (if needed) and return the run folder.

    :raises ConfigError: when it cannot be created or is not a directory
    """
    folder = Path(out) if out else default_run_folder()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise ConfigError(f"cannot create run folder {folder}: {error.strerror}") from None
    if not os.access(folder, os.W_OK):
        raise ConfigError(f"run folder {folder} is not writable")
    return folder


#: the Foxglove layout of docs/logs.md, for both MCAP files of a run
FOXGLOVE_LAYOUT = Path(__file__).resolve().parent.parent / "docs" / "foxglove-layout.json"


def next_steps(folder: Path) -> str:
    """Where a finished run's files are and the commands to look at them, in 4 lines
    (Foxglove's steps as in docs/logs.md)."""
    run = shlex.quote(str(folder))
    names = sorted(p.name for p in folder.iterdir() if p.suffix in (".mcap", ".json"))
    logs = [name for name in names if name.endswith(".mcap")]
    layout = os.path.relpath(FOXGLOVE_LAYOUT) if FOXGLOVE_LAYOUT.is_relative_to(
        Path.cwd()) else str(FOXGLOVE_LAYOUT)
    lines = [f"run folder {run}: {', '.join(names) or 'empty'}",
             f"  wmr-logs report {run}    plots and a Markdown report",
             f"  wmr-logs summary {run}   tracking, timing and estimator figures"]
    if logs:
        both = " (both at once)" if len(logs) > 1 else ""
        lines.append(f"  Foxglove: Open local file(s) > {' and '.join(logs)}{both}, then "
                     f"Layout > Import from file > {shlex.quote(layout)}")
    return "\n".join(lines)


def update_run_json(folder: Path, section: Mapping[str, Any]) -> None:
    """Merge ``section`` into ``folder/run.json`` atomically (both processes write to it)."""
    path = folder / "run.json"
    fd = os.open(folder, os.O_RDONLY)  # lock the folder itself: no lock file left behind
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        data: dict[str, Any] = {}
        if path.exists():
            try:
                data = json.loads(path.read_text())
            except json.JSONDecodeError:
                data = {}
        data.update(section)
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
        os.replace(tmp, path)
    finally:
        os.close(fd)


def process_usage() -> dict[str, float]:
    """CPU time [s] and peak resident memory [MiB] of this process so far."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return {"cpu_user_s": usage.ru_utime, "cpu_system_s": usage.ru_stime,
            "peak_rss_mib": usage.ru_maxrss / 1024.0}


#: the longest a loop blocks before it checks for a stop request [s] (:class:`StopRequest`)
STOP_POLL_S = 0.05


class StopRequest:
    """SIGINT and SIGTERM as a request to stop, honoured where a loop calls :meth:`check`.

    Left to Python, SIGINT raises KeyboardInterrupt wherever the process happens to be:
    between counting a rejected frame and logging it, say, or between the two torque
    frames. Installed, the handlers only note the signal, and :meth:`check` raises
    KeyboardInterrupt at a point where nothing is half done; the loops call it every
    :data:`STOP_POLL_S`, or once a control period where that is longer (below 20 Hz). The
    second signal is only noted too, so that the stop's own clean-up (zero torque, finished
    logs) runs to its end; the third raises KeyboardInterrupt at once, for a clean-up that
    hangs. A SIGINT ignored from the start (a background job of a shell without job
    control) stays ignored.
    """

    #: the signal that stops the clean-up too
    FORCE_AT = 3

    def __init__(self) -> None:
        #: the first signal received, or None
        self.signum: int | None = None
        #: signals received
        self.count = 0
        for signum in (signal.SIGINT, signal.SIGTERM):
            if signal.getsignal(signum) is not signal.SIG_IGN:
                signal.signal(signum, self._note)

    def _note(self, signum: int, frame: FrameType | None) -> None:
        self.count += 1
        if self.signum is None:
            self.signum = signum
        if self.count >= self.FORCE_AT:
            raise KeyboardInterrupt

    def check(self) -> None:
        """:raises KeyboardInterrupt: once a stop was requested"""
        if self.signum is not None:
            raise KeyboardInterrupt


def run_main(prog: str, parser: argparse.ArgumentParser,
             run: Callable[[argparse.Namespace], int],
             argv: Sequence[str] | None = None) -> int:
    """Parse ``argv``, call ``run`` and map exceptions to a one-line error and exit status.

    Usage and configuration errors exit with 2 (as argparse and python-can do), watchdog
    faults with 3, driver faults with 4 (:data:`drivers.errors.EXIT_STATUS`). ``WMR_DEBUG=1``
    prints the traceback too.
    """
    args = parser.parse_args(argv)
    try:
        return run(args)
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except WmrError as error:
        if os.environ.get("WMR_DEBUG"):
            traceback.print_exc()
        print(f"{prog}: error: {error}", file=sys.stderr)
        return exit_status(error)
    except BrokenPipeError:
        return errno.EPIPE
