"""``wmr-plant`` / ``python -m plant_emulator``: the plant emulator alone, on the bus.

The emulated drives are the personality of the ``--drives`` back-end
(:attr:`drivers.motor.MotorDriver.plant`), found by the same name as the controller's host
side.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from drivers.argparser import ArgumentParser
from drivers.backends import driver_class, plant_personality
from drivers.bus import resolve_bus
from drivers.cli import (
    RunOptions,
    StopRequest,
    add_run_arguments,
    next_steps,
    parse_pose,
    prepare_run_folder,
    resolve_run_options,
    run_drive_settings,
    run_main,
    with_table,
)
from drivers.faults import FaultConfig, load_faults
from drivers.realtime import apply_policy
from drivers.robot import load_robot
from drivers.timedbus import check_faults, resolve_bus_timing
from logs.live import live_target
from plant_emulator.plant import Plant
from plant_emulator.scenarios import (
    DEFAULT_INITIAL_OFFSET,
    SCENARIO_NAMES,
    Scenario,
    initial_state,
    load_scenario,
)


def build_parser() -> argparse.ArgumentParser:
    """Return the ``wmr-plant`` argument parser."""
    parser = ArgumentParser(
        prog="wmr-plant",
        description="Emulate the robot (truth dynamics, drives, sensors) as CAN nodes.")
    add_run_arguments(parser)
    group = parser.add_argument_group("plant arguments")
    group.add_argument("--scenario", help=f"one of {', '.join(SCENARIO_NAMES)} (default)")
    group.add_argument("--initial-pose", metavar="X,Y,THETA_DEG",
                       help="initial axle-midpoint pose in world [m, m, deg] (default: 0.3 m "
                            "right of and 15 deg off the origin, heading +x)")
    group.add_argument("--start-pose", metavar="X,Y,THETA_DEG", default="0,0,0",
                       help="reference start pose the default offset applies to")
    group.add_argument("--stop-after", type=float, metavar="S",
                       help="exit after S seconds of plant time (default: run until stopped)")
    return parser


def _announce(text: str) -> None:
    """Say which bus was chosen (``wmr-hil run`` says it once for both children)."""
    if not os.environ.get("WMR_SUPERVISED"):
        print(text, file=sys.stderr)


def build(options: RunOptions, initial_pose: str | None, start_pose: str
          ) -> tuple[Scenario, list[float], FaultConfig]:
    """Build the plant's scenario, initial state (as :func:`plant_emulator.scenarios.initial_state`)
    and faults, checking every flag and table they use; the robot starts at
    ``initial_pose``, else at the default offset from ``start_pose`` (``X,Y,THETA_DEG``).

    ``wmr-hil run`` calls it too, so that bad input is refused before any process starts.

    :raises ConfigError: naming the bad flag, table or key
    """
    robot = load_robot(options.robot)
    scenario = with_table(options, "scenario",
                          lambda table: load_scenario(options.scenario, robot, table))
    run_drive_settings(scenario.truth, options)  # the emulated drives' settings, checked
    if initial_pose:
        state = initial_state(parse_pose(initial_pose), (0.0, 0.0, 0.0), scenario.truth.robot)
    else:
        state = initial_state(parse_pose(start_pose, "--start-pose"), DEFAULT_INITIAL_OFFSET,
                              scenario.truth.robot)
    faults = with_table(options, "faults", lambda table: load_faults(options.faults, table))
    return scenario, state, faults


def run(args: argparse.Namespace) -> int:
    """Run the plant emulator until interrupted; return the exit status."""
    options = resolve_run_options(args)
    scenario, state, faults = build(options, args.initial_pose, args.start_pose)
    serve = plant_personality(options.drives)
    bus_timing = resolve_bus_timing(args, enabled=options.bus_timing,
                                    lockstep=options.lockstep, choice=resolve_bus(args),
                                    compute_us=options.lockstep_compute_us,
                                    synchronous=driver_class(options.drives).synchronous)
    bus_timing = check_faults(bus_timing, faults, lockstep=options.lockstep, seed=options.seed)
    live = live_target(args)
    rt_text, poller = apply_policy(options.rt, options.idle_poll, cpu=0)
    folder = prepare_run_folder(options.out)
    plant = Plant(scenario, state, options.period_s, options.seed, faults=faults.devices)
    stop = StopRequest()
    status = serve(args, options, plant, initial_state=state, faults=faults, rt_text=rt_text,
                   poller=poller, folder=folder, announce=_announce, check_stop=stop.check,
                   bus_timing=bus_timing, live=live)
    _announce(next_steps(folder))
    return int(status)


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point of ``wmr-plant``."""
    return run_main("wmr-plant", build_parser(), run, argv)


if __name__ == "__main__":
    sys.exit(main())
