"""``wmr-controller`` / ``python -m controller``: the controller alone, on the bus."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import psutil

from controller.estimator import EstimatorOptions, PoseEKF
from controller.laws import CONTROLLER_NAMES, make_controller
from controller.laws.base import TrackingController
from controller.node import ControllerNode, SafetyLimits, accepted_ids
from controller.trajectories import (
    TRAJECTORY_NAMES,
    Trajectory,
    check_feasible,
    make_trajectory,
)
from drivers.argparser import ArgumentParser
from drivers.backends import driver_class
from drivers.bus import FrameBus, open_bus, resolve_bus, undecodable_datagrams
from drivers.cli import (
    RunOptions,
    StopRequest,
    add_run_arguments,
    load_run_robot,
    next_steps,
    parse_pose,
    prepare_run_folder,
    process_usage,
    resolve_run_options,
    run_main,
    update_run_json,
    with_table,
)
from drivers.errors import WmrError
from drivers.faults import FaultConfig, load_faults, wrap_bus
from drivers.realtime import HostCpuWindow, apply_policy
from drivers.robot import RobotDescription, dataclass_from_mapping
from drivers.sensors import sensor_report
from drivers.timedbus import (
    BusTimingConfig,
    TimedBus,
    check_faults,
    check_frame_set,
    resolve_bus_timing,
    wrap_timed,
)
from logs.live import live_announcement, live_target
from logs.writer import LogWriter


def build_parser() -> argparse.ArgumentParser:
    """Return the ``wmr-controller`` argument parser."""
    parser = ArgumentParser(
        prog="wmr-controller",
        description="Track a trajectory with the hierarchical controller over CAN.")
    add_run_arguments(parser)
    group = parser.add_argument_group("controller arguments")
    group.add_argument("--trajectory", metavar="NAME|FILE",
                       help=f"one of {', '.join(TRAJECTORY_NAMES)}, or a CSV/TOML file "
                            "(default: circle)")
    group.add_argument("--controller", metavar="NAME|MODULE:CLASS",
                       help=f"one of {', '.join(CONTROLLER_NAMES)} (default: hierarchical), "
                            "or a law of your own as MODULE:CLASS or FILE.py:CLASS")
    group.add_argument("--initial-pose", metavar="X,Y,THETA_DEG",
                       help="without a pose sensor (--sensors none): the robot's "
                            "axle-midpoint pose at the start, in world [m, m, deg], where "
                            "odometry starts (default: the trajectory's start pose)")
    group.add_argument("--progress", choices=("auto", "jsonl", "none"), default="auto",
                       help="live progress: a status line on a terminal (auto), JSON lines "
                            "on stdout (jsonl, for wmr-hil run), or none")
    return parser


def _progress_printer(mode: str) -> Any:
    if mode == "jsonl":
        def emit(t: float, total: float, err: float, misses: int) -> None:
            print(json.dumps({"t": round(t, 3), "total": total,
                              "err_m": None if math.isnan(err) else round(err, 5),
                              "misses": misses}), flush=True)
        return emit
    if mode == "auto" and sys.stderr.isatty():
        def show(t: float, total: float, err: float, misses: int) -> None:
            print(f"\r{t:6.1f}/{total:.0f} s  est. error {err * 1000:7.1f} mm  "
                  f"misses {misses}", end="", file=sys.stderr, flush=True)
        return show
    return None


def _bus_stats(bus: FrameBus) -> dict[str, Any] | None:
    """The modeled wire's figures (--bus-timing), for run.json; placed what was pending."""
    if isinstance(bus, TimedBus):
        bus.model.flush()
        return bus.model.stats()
    figures = getattr(bus, "figures", None)  # real time: the shared wire's records
    return None if figures is None else dict(figures.to_dict())


def _announce(text: str) -> None:
    """Say which bus was chosen (``wmr-hil run`` says it once for both children)."""
    if not os.environ.get("WMR_SUPERVISED"):
        print(text, file=sys.stderr)


@dataclass(frozen=True)
class ControllerSetup:
    """What the controller runs with, built from its flags and config file."""

    description: RobotDescription
    trajectory: Trajectory
    law: TrackingController
    estimator: PoseEKF
    safety: SafetyLimits
    faults: FaultConfig
    #: asynchronous drives: the start pose (x [m], y [m], theta [rad]) in world
    initial_pose: tuple[float, float, float] | None
    #: the frame identifiers the controller listens to
    accept_ids: list[int]
    #: --bus-timing: the modeled bus (None: off)
    bus_timing: BusTimingConfig | None = None
    #: --bus-timing: the warning of a heavily loaded bus, said before the run
    bus_warning: str | None = None


def build(args: argparse.Namespace, options: RunOptions) -> ControllerSetup:
    """Build the controller's parts, checking every flag and table they use.

    ``wmr-hil run`` calls it too, so that bad input is refused before any process starts.

    :raises ConfigError: naming the bad flag, table or key
    """
    description = load_run_robot(options)
    robot, drives, period_s = description.robot, description.drives, options.period_s

    def build_trajectory(table: Mapping[str, Any] | None) -> Trajectory:
        trajectory = make_trajectory(args.trajectory or options.trajectory, robot,
                                     duration_s=options.duration_s, options=table)
        check_feasible(trajectory, robot, drives, options.duration_s)
        return trajectory

    def build_estimator(table: Mapping[str, Any] | None) -> PoseEKF:
        tuning = dataclass_from_mapping(EstimatorOptions, table or {}, "estimator")
        return PoseEKF(robot, description.encoder, description.gyro, description.pose_sensor,
                       period_s, **dataclasses.asdict(tuning))

    faults = with_table(options, "faults", lambda table: load_faults(options.faults, table))
    bus_timing = resolve_bus_timing(args, enabled=options.bus_timing,
                                    lockstep=options.lockstep, choice=resolve_bus(args),
                                    compute_us=options.lockstep_compute_us,
                                    synchronous=driver_class(options.drives).synchronous)
    bus_timing = check_faults(bus_timing, faults, lockstep=options.lockstep, seed=options.seed)
    notes = [] if bus_timing is None else [check_frame_set(bus_timing, options.rate_hz)]
    if bus_timing is not None and not options.lockstep:
        notes.append("note: --bus-timing in real time is experimental (docs/bus-timing.md)")
    bus_warning = "; ".join(n for n in notes if n) or None
    return ControllerSetup(
        description=description,
        trajectory=with_table(options, "trajectory", build_trajectory),
        law=with_table(options, "controller", lambda table: make_controller(
            args.controller or options.controller, robot, drives, period_s, table)),
        estimator=with_table(options, "estimator", build_estimator),
        safety=with_table(options, "safety", lambda table: dataclass_from_mapping(
            SafetyLimits, table or {}, "safety")),
        faults=faults,
        initial_pose=parse_pose(args.initial_pose) if args.initial_pose else None,
        accept_ids=accepted_ids(options.drives, description, options.resolved_sensors),
        bus_timing=bus_timing, bus_warning=bus_warning)


def run_json_sections(setup: ControllerSetup, options: RunOptions, rt_text: str,
                      bus: dict[str, Any]) -> dict[str, Any]:
    """run.json's ``nominal`` and ``controller`` sections (``bus``: the bus choice's dict)."""
    description, law, trajectory = setup.description, setup.law, setup.trajectory
    return {
        "nominal": {k: getattr(description.robot, k)
                    for k in ("m_c", "m_w", "m_prime", "r", "b", "d", "w", "l")},
        "controller": {"law": law.name, "trajectory": trajectory.name,
                       "rate_hz": options.rate_hz, "duration_s": options.duration_s,
                       "lockstep": options.lockstep, "seed": options.seed, "rt": rt_text,
                       "drives": options.drives, "sensors": options.resolved_sensors,
                       "drive_report": driver_class(options.drives).report(
                           description, options.rate_hz),
                       "sensor_report": sensor_report(options.resolved_sensors, description,
                                                      options.rate_hz),
                       "bus": bus, "description": description.to_dict(),
                       "faults": setup.faults.to_dict(),
                       "bus_timing": (None if setup.bus_timing is None
                                      else setup.bus_timing.to_dict())},
    }


def log_metadata(setup: ControllerSetup, options: RunOptions) -> dict[str, dict[str, str]]:
    """controller.mcap's metadata record."""
    return {"controller": {"law": setup.law.name, "trajectory": setup.trajectory.name,
                           "rate_hz": str(options.rate_hz),
                           "lockstep": str(options.lockstep)}}


def launch_time() -> float:
    """When this run was launched [s, Unix time]: by ``wmr-hil run`` (it says so in
    ``WMR_LAUNCH_TIME``), else when this process started."""
    if "WMR_LAUNCH_TIME" in os.environ:
        return float(os.environ["WMR_LAUNCH_TIME"])
    return float(psutil.Process().create_time())


def node_stats(node: ControllerNode, launch_unix: float) -> dict[str, Any]:
    """run.json's ``controller_stats`` of ``node``'s run, but for the process's CPU time and
    the host's CPU shares (``launch_unix``: :func:`launch_time`)."""
    bus = node.bus
    first = node.stats.first_sync_wall
    return {
        **node.stats_dict(),
        "rejected_frames": dict(node.decoder.rejected + node.drives.rejected),
        "undecodable_datagrams": undecodable_datagrams(bus.bus),
        "launch_to_first_sync_s": (first - launch_unix) if first else None,
        "estimator_rejected": dict(node.estimator.rejected),
        "frames_sent": bus.sent, "frames_received": bus.received,
        "echoes_dropped": bus.echoes, "ended_wall": time.time(),
        "faults_injected": dict(getattr(bus, "injected", {})),
        "bus_timing": _bus_stats(bus)}


def run(args: argparse.Namespace) -> int:
    """Run the controller for the configured duration; return the exit status."""
    options = resolve_run_options(args)
    setup = build(args, options)
    live = live_target(args)
    description, trajectory = setup.description, setup.trajectory
    law, estimator = setup.law, setup.estimator
    rt_text, poller = apply_policy(options.rt, options.idle_poll)
    folder = prepare_run_folder(options.out)
    node_bus, choice = open_bus(args, role="controller", accept_ids=setup.accept_ids,
                                announce=_announce)
    bus = wrap_timed(wrap_bus(node_bus, setup.faults, role="controller", seed=options.seed,
                              lockstep=options.lockstep, period_s=options.period_s),
                     setup.bus_timing, role="controller", period_s=options.period_s,
                     lockstep=options.lockstep, choice=choice)
    if setup.bus_warning:
        _announce(f"controller: {setup.bus_warning}")
    if options.rt:
        print(f"controller: {rt_text}", file=sys.stderr)
    x0, y0, th0 = trajectory.start_pose()
    _announce(f"controller: {trajectory.name} starts at ({x0:g}, {y0:g}) m heading "
              f"{math.degrees(th0):g} deg; start the plant with "
              f"--start-pose={x0:g},{y0:g},{math.degrees(th0):g} to begin 0.3 m / 15 deg off it")
    stop = StopRequest()
    update_run_json(folder, run_json_sections(setup, options, rt_text, choice.to_dict()))
    status = 0
    log = LogWriter(folder / "controller.mcap", metadata=log_metadata(setup, options),
                    live=live)
    if text := live_announcement("wmr-controller", live, log.live_port):
        print(text, file=sys.stderr, flush=True)
    try:
        with log:
            node = ControllerNode(bus, log, description, trajectory, law, estimator,
                                  period_s=options.period_s, cycles=options.cycles,
                                  lockstep=options.lockstep, safety=setup.safety,
                                  progress=_progress_printer(args.progress),
                                  drives=options.drives, sensors=options.resolved_sensors,
                                  initial_pose=setup.initial_pose, check_stop=stop.check)
            if options.log_frames:
                from logs.frames import FrameLogger
                bus.hook = FrameLogger(log, node.log_time_ns, lockstep=options.lockstep)
            if isinstance(bus, TimedBus) and bus.model.faults is not None:
                from logs.frames import WireEventLogger
                wire_log = WireEventLogger(log, frames=bool(options.log_frames))
                bus.on_wire_event, bus.on_rogue = wire_log, wire_log.rogue
            host: HostCpuWindow | None = None
            try:
                node.handshake()
                host = HostCpuWindow()
                if poller is not None:
                    poller.start()
                node.run()
            except KeyboardInterrupt:
                node.safe_stop("interrupted")
                status = 130
            except WmrError:
                node.safe_stop("fault")
                raise
            finally:
                launch = launch_time()
                update_run_json(folder, {"controller_stats": {
                    **node_stats(node, launch),
                    "process": process_usage(),
                    "host_cpu": None if host is None else host.shares()}})
                bus.shutdown()
                if args.progress == "auto" and sys.stderr.isatty():
                    print(file=sys.stderr)
    finally:  # the log sink's own CPU time and memory, once it has finished
        update_run_json(folder, {"controller_log_sink": log.sink_usage})
    _announce(next_steps(folder))
    return status


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point of ``wmr-controller``."""
    return run_main("wmr-controller", build_parser(), run, argv)


if __name__ == "__main__":
    sys.exit(main())
