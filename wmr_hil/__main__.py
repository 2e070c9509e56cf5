"""``wmr-hil``: run the plant emulator and the controller as two OS processes on one bus.

``wmr-hil run`` starts ``python -m plant_emulator`` and ``python -m controller`` with the same
bus and run flags and one run folder, supervises them (a child that dies takes the run down
with a one-line message), forwards Ctrl-C, and prints a summary table at the end.

``wmr-hil sweep STUDY.toml`` runs a study's lock-step runs on Dask (:mod:`wmr_hil.sweep`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import selectors
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

from controller.__main__ import build as build_controller
from controller.laws import CONTROLLER_NAMES
from controller.trajectories import TRAJECTORY_NAMES
from drivers.argparser import ArgumentParser
from drivers.bus import HOST_LOCAL_INTERFACES, resolve_bus
from drivers.cli import (
    StopRequest,
    add_run_arguments,
    drive_kwargs_argv,
    next_steps,
    parse_pose,
    prepare_run_folder,
    resolve_run_options,
    run_main,
    update_run_json,
)
from drivers.errors import USAGE_STATUS, ConfigError, DriverFaultError, WmrError
from drivers.realtime import check_realtime
from logs.commands import file_progress
from logs.live import LiveRelay, ServeLive, live_announcement, live_target
from logs.summary import RunLogs, format_summary_table, summarize_run
from plant_emulator.__main__ import build as build_plant
from plant_emulator.scenarios import DEFAULT_INITIAL_OFFSET
from wmr_hil.sweep import add_sweep_parser, sweep

#: how long a child gets to finish after SIGTERM before it is killed [s]
GRACE_S = 5.0


def build_parser() -> argparse.ArgumentParser:
    """Return the ``wmr-hil`` argument parser."""
    parser = ArgumentParser(prog="wmr-hil", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    run = sub.add_parser("run", help="run plant emulator and controller on one bus",
                         description=__doc__.split("\n\n")[1])
    add_run_arguments(run)
    group = run.add_argument_group("scenario and control")
    group.add_argument("--trajectory", metavar="NAME|FILE",
                       help=f"one of {', '.join(TRAJECTORY_NAMES)}, or a CSV/TOML file")
    group.add_argument("--controller", metavar="NAME|MODULE:CLASS",
                       help=f"one of {', '.join(CONTROLLER_NAMES)}, or a law of your own as "
                            "MODULE:CLASS or FILE.py:CLASS")
    group.add_argument("--scenario", help="ideal, default, mismatch or payload")
    group.add_argument("--initial-pose", metavar="X,Y,THETA_DEG",
                       help="initial axle-midpoint pose (default: 0.3 m / 15 deg off the "
                            "reference start)")
    run.add_argument("--in-process", action="store_true",
                     help="with --lockstep: both nodes in this process on python-can's "
                          "virtual bus (the same logs, byte for byte, in less time)")
    add_sweep_parser(sub)
    return parser


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


#: run flags passed on to both children as given: (namespace attribute, flag)
_VALUE_FLAGS = (("interface", "--interface"), ("channel", "--channel"),
                ("bitrate", "--bitrate"), ("data_bitrate", "--data-bitrate"),
                ("config", "--config"), ("robot", "--robot"),
                ("duration", "--duration"), ("rate", "--rate"), ("seed", "--seed"),
                ("faults", "--faults"), ("drives", "--drives"), ("sensors", "--sensors"),
                ("lockstep_compute_us", "--lockstep-compute-us"))
_SWITCHES = (("fd", "--fd"), ("lockstep", "--lockstep"), ("log_frames", "--log-frames"),
             ("rt", "--rt"), ("idle_poll", "--idle-poll"), ("bus_timing", "--bus-timing"))


def _child_args(args: argparse.Namespace, folder: Path, bus_kwargs: dict[str, Any]
                ) -> list[str]:
    """The flags both children get: the bus and run flags given, the run folder, the port."""
    out: list[str] = []
    for attribute, flag in _VALUE_FLAGS:
        value = getattr(args, attribute, None)
        if value is not None:
            out.append(f"{flag}={value}")
    out += [flag for attribute, flag in _SWITCHES if getattr(args, attribute, None)]
    timing = getattr(args, "timing", None)  # python-can's BitTiming(Fd), a mapping
    if timing is not None:
        out += ["--timing", *(f"{key}={value}" for key, value in timing.items())]
    out += drive_kwargs_argv(args)  # the back-end's settings (--drive-kwargs, alias flags)
    out += ["--out", str(folder)]
    if bus_kwargs:
        out += ["--bus-kwargs", *(f"{k}={v}" for k, v in sorted(bus_kwargs.items()))]
    return out


def initial_pose(start: tuple[float, float, float], given: str | None
                 ) -> tuple[float, float, float]:
    """The robot's initial axle-midpoint pose (x [m], y [m], theta [rad]) in ``world``.

    ``given`` (``--initial-pose X,Y,THETA_DEG``) if set, else the plant's default: the
    reference ``start`` offset by :data:`plant_emulator.scenarios.DEFAULT_INITIAL_OFFSET`
    (in the start pose's frame).
    """
    if given:
        return parse_pose(given)
    x0, y0, theta0 = start
    dx, dy, dtheta = DEFAULT_INITIAL_OFFSET
    c, s = math.cos(theta0), math.sin(theta0)
    return x0 + c * dx - s * dy, y0 + s * dx + c * dy, theta0 + dtheta


def _render_progress(line: str, live: bool) -> None:
    try:
        p = json.loads(line)
    except json.JSONDecodeError:
        return
    if live:
        err = "   n/a  " if p["err_m"] is None else f"{p['err_m'] * 1000:7.1f} mm"
        print(f"\r  {p['t']:6.1f}/{p['total']:.0f} s   est. tracking error {err}   "
              f"deadline misses {p['misses']}  ", end="", file=sys.stderr, flush=True)


def _signal_name(status: int) -> str:
    if status < 0:
        return f"signal {signal.Signals(-status).name}"
    return f"status {status}"


def _stop(proc: subprocess.Popen[bytes], sig: int) -> None:
    if proc.poll() is None:
        try:
            proc.send_signal(sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(GRACE_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def run_in_process(args: argparse.Namespace, argv: Sequence[str]) -> int:
    """``--in-process``: run both nodes here (:mod:`wmr_hil.engine`); return the status."""
    from wmr_hil.engine import InProcessRun

    options = resolve_run_options(args)
    if getattr(args, "live", None):
        raise ConfigError("--live serves the log sinks of two processes: not with --in-process")
    engine = InProcessRun(args, None, check_stop=StopRequest().check)  # checks all input
    folder = prepare_run_folder(options.out)
    engine.folder = folder
    update_run_json(folder, {"run": {"command": ["wmr-hil", *argv], "launched_unix":
                                     time.time(), "in_process": True}})
    print(f"wmr-hil: in-process lock-step run; run folder {folder}", file=sys.stderr)
    result = engine.run()
    if result.error:
        print(f"wmr-hil: error: {result.error}", file=sys.stderr)
    if result.summary is not None and result.summary["timing"]["cycles"]:
        print(format_summary_table(result.summary))
    return result.status


def _spawn(cmd: list[str], env: dict[str, str], relay: LiveRelay | None,
           stdout: int | None = None) -> subprocess.Popen[bytes]:
    """Start a child in a session of its own; with ``relay``, its log sink forwards the
    live view to it (``--live-fd``)."""
    fds: tuple[int, ...] = ()
    if relay is not None:
        fds = (relay.add_source(),)
        cmd = [*cmd, f"--live-fd={fds[0]}"]
    try:
        return subprocess.Popen(cmd, env=env, stdout=stdout, start_new_session=True,
                                pass_fds=fds)
    finally:
        for fd in fds:  # the child's now
            os.close(fd)


def run(args: argparse.Namespace, argv: Sequence[str]) -> int:
    """Run both processes; return the exit status."""
    if args.in_process:
        return run_in_process(args, argv)
    options = resolve_run_options(args)
    live = live_target(args)
    # both children's parts are built here first, so that bad input is refused before either
    # starts (and no run folder is made for it)
    setup = build_controller(args, options)
    trajectory = setup.trajectory
    if setup.bus_warning:
        print(f"wmr-hil: {setup.bus_warning}", file=sys.stderr)
    x, y, theta = trajectory.start_pose()
    start_pose = f"{x!r},{y!r},{math.degrees(theta)!r}"
    build_plant(options, args.initial_pose, start_pose)
    if options.rt:
        check_realtime((0, None))  # the plant's CPU and the controller's
    choice = resolve_bus(args)
    bus_kwargs = dict(getattr(args, "bus_kwargs", {}) or {})
    if choice.interface in HOST_LOCAL_INTERFACES and "port" not in bus_kwargs:
        bus_kwargs["port"] = _free_udp_port()
    # the bus as the children open it (the free port chosen above included)
    chosen = dataclasses.replace(choice, kwargs={**choice.kwargs, **bus_kwargs})
    folder = prepare_run_folder(options.out)
    common = _child_args(args, folder, bus_kwargs)
    plant_cmd = [sys.executable, "-m", "plant_emulator", *common]
    if args.scenario:
        plant_cmd += ["--scenario", args.scenario]
    if args.initial_pose:
        plant_cmd += [f"--initial-pose={args.initial_pose}"]
    else:
        plant_cmd += [f"--start-pose={start_pose}"]
    ctrl_cmd = [sys.executable, "-m", "controller", *common, "--progress", "jsonl"]
    if args.trajectory:
        ctrl_cmd += ["--trajectory", args.trajectory]
    if args.controller:
        ctrl_cmd += ["--controller", args.controller]
    if options.resolved_sensors == "none":  # odometry only: start where the robot is
        x0, y0, theta0 = initial_pose((x, y, theta), args.initial_pose)
        ctrl_cmd += [f"--initial-pose={x0!r},{y0!r},{math.degrees(theta0)!r}"]
    launch = time.time()
    env = {**os.environ, "WMR_LAUNCH_TIME": repr(launch), "WMR_SUPERVISED": "1"}
    update_run_json(folder, {"run": {"command": ["wmr-hil", *argv], "launched_unix": launch,
                                     "plant_argv": plant_cmd[1:], "controller_argv":
                                     ctrl_cmd[1:], "bus": chosen.to_dict()}})
    tty = sys.stderr.isatty()
    port = f" port {bus_kwargs['port']}" if "port" in bus_kwargs else ""
    print(f"wmr-hil: bus {choice.interface} {choice.channel or ''}{port} ({choice.reason}); "
          f"run folder {folder}", file=sys.stderr)
    attach = chosen.attach_command()
    if attach is not None:
        print(f"wmr-hil: watch the bus with: {attach} (can.logger takes the same flags)",
              file=sys.stderr)
    relay = None
    if isinstance(live, ServeLive):  # both children's log sinks forward to it: one port
        relay = LiveRelay(live.address)
        print(live_announcement("wmr-hil", live, relay.server.port), file=sys.stderr,
              flush=True)
    for signum in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(signum, _terminate)
    try:
        plant = _spawn(plant_cmd, env, relay)
        ctrl = _spawn(ctrl_cmd, env, relay, stdout=subprocess.PIPE)
        if relay is not None:
            relay.start()
        assert ctrl.stdout is not None
        update_run_json(folder, {"pids": {"supervisor": os.getpid(), "plant": plant.pid,
                                          "controller": ctrl.pid}})
        status = _supervise(plant, ctrl, ctrl.stdout, tty)
    finally:
        if relay is not None:
            relay.stop()
    if tty:
        print(file=sys.stderr)
    if status == USAGE_STATUS:  # refused: its one line says why
        return status
    # completed, stopped by a signal (Ctrl-C), or stopped safely by the controller on a
    # fault (its message said which): the logs are finished in each case
    try:
        summary = summarize_run(RunLogs(folder, file_progress("wmr-hil run")))
    except WmrError as error:
        if status == 0:
            raise
        print(f"wmr-hil: no summary of the stopped run: {error}", file=sys.stderr)
        return status
    update_run_json(folder, {"summary": summary})
    if status == 0 or summary["timing"]["cycles"]:  # not for a run that never started
        print(format_summary_table(summary))
        print(next_steps(folder), file=sys.stderr)
    return status


class _Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP reached the supervisor (handled like Ctrl-C where not caught)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _terminate(signum: int, _frame: object) -> None:
    raise _Terminated(signum)


def _supervise(plant: subprocess.Popen[bytes], ctrl: subprocess.Popen[bytes],
               ctrl_out: IO[bytes], live: bool) -> int:
    """Wait for the controller to finish, watching both; return the run's exit status.

    Ctrl-C (SIGINT), SIGTERM and SIGHUP stop both children the same way, since they run in
    sessions of their own and would otherwise outlive the supervisor: each gets SIGTERM, the
    controller first (zero torque, disarm, finished logs). Not SIGINT: a supervisor started
    in the background by a shell without job control ignores SIGINT, and so would they.
    """
    selector = selectors.DefaultSelector()
    os.set_blocking(ctrl_out.fileno(), False)
    selector.register(ctrl_out, selectors.EVENT_READ)
    buffer = b""
    interrupted: str | None = None
    status = 130
    try:
        while True:
            for _key, _ in selector.select(0.1):
                chunk = ctrl_out.read()
                if chunk:
                    buffer += chunk
                    *lines, buffer = buffer.split(b"\n")
                    for line in lines:
                        _render_progress(line.decode(errors="replace"), live)
            if ctrl.poll() is not None:
                break
            if plant.poll() is not None:
                _stop(ctrl, signal.SIGTERM)
                if plant.returncode == USAGE_STATUS:  # it said why, in one line
                    return USAGE_STATUS
                raise DriverFaultError(f"the plant emulator (pid {plant.pid}) exited with "
                                       f"{_signal_name(plant.returncode)} during the run; "
                                       "controller stopped")
    except _Terminated as stop:
        interrupted, status = f"terminated ({stop})", 128 + stop.signum
        _stop(ctrl, signal.SIGTERM)
    except KeyboardInterrupt:
        interrupted = "interrupted"
        _stop(ctrl, signal.SIGTERM)
    finally:
        _stop(plant, signal.SIGTERM)
        selector.close()
    if interrupted:
        print(f"wmr-hil: {interrupted}; both processes stopped, logs finished",
              file=sys.stderr)
        return status
    if ctrl.returncode != 0:
        if ctrl.returncode < 0:
            raise DriverFaultError(f"the controller (pid {ctrl.pid}) exited with "
                                   f"{_signal_name(ctrl.returncode)} during the run; "
                                   "plant emulator stopped")
        if ctrl.returncode != USAGE_STATUS:  # that one said why, in one line
            print(f"wmr-hil: controller exited with status {ctrl.returncode}; plant "
                  "emulator stopped", file=sys.stderr)
        return ctrl.returncode
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point of ``wmr-hil``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    return run_main("wmr-hil", parser,
                    lambda args: sweep(args) if args.command == "sweep" else run(args, argv),
                    argv)


if __name__ == "__main__":
    sys.exit(main())
