"""The in-process lock-step engine: plant emulator and controller in one thread.

The two nodes are the same :class:`~plant_emulator.node.PlantNode` and
:class:`~controller.node.ControllerNode` as ``wmr-hil run`` starts in two processes, built
from the same flags and tables, and they exchange the same frames, on python-can's
``virtual`` bus (:class:`~drivers.bus.InProcessBus`) instead of a socket. The controller's
loop runs as it does in its own process; whenever it waits for frames and none are queued,
the plant takes its turn (:meth:`InProcessRun._plant_turn`): it handles every frame queued
for it, as its own loop would, and answers. So the two alternate deterministically, with no
sleeping, and a run gives the same ``plant.mcap`` and ``controller.mcap``, byte for byte, as
``wmr-hil run --lockstep`` of the same seed and configuration (tests/test_engine.py).

Without a run folder, each node logs to a :class:`~logs.memory.MemoryLog`: nothing is
serialised, and the summary (:func:`logs.summary.summarize_run`) is computed from the
columns kept in memory. That is how a study's runs go (:mod:`wmr_hil.sweep`).
"""

from __future__ import annotations

import argparse
import gc
import itertools
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

from controller.__main__ import ControllerSetup
from controller.__main__ import build as build_controller
from controller.__main__ import log_metadata as controller_metadata
from controller.__main__ import node_stats as controller_stats
from controller.__main__ import run_json_sections as controller_sections
from controller.node import ControllerNode
from drivers.backends import plant_personality
from drivers.backends.native.plant import log_metadata as plant_metadata
from drivers.backends.native.plant import log_stop as plant_log_stop
from drivers.backends.native.plant import node_stats as plant_stats
from drivers.backends.native.plant import run_json_sections as plant_sections
from drivers.backends.native.plant import serve as serve_native
from drivers.bus import InProcessBus, NodeBus
from drivers.cli import RunOptions, process_usage, resolve_run_options, update_run_json
from drivers.errors import ConfigError, WmrError, exit_status
from drivers.faults import wrap_bus
from logs.memory import MemoryLog, MemoryRunLogs
from logs.summary import SUMMARY_TOPICS, RunLogs, summarize_run
from logs.writer import LogWriter
from plant_emulator.__main__ import build as build_plant
from plant_emulator.node import PlantNode, plant_log_path
from plant_emulator.plant import Plant

#: the bus's description in run.json
BUS: dict[str, Any] = {"interface": "virtual", "channel": None, "kwargs": {},
       "reason": "in-process lock-step engine"}
#: allocations between two collections of the youngest generation during a run (Python's
#: default: 700)
GC_THRESHOLD = 20000
#: numbers the virtual channels of the runs in this process
_RUN_NUMBERS = itertools.count()


@dataclass
class RunResult:
    """What an in-process run gives back."""

    #: the exit status ``wmr-hil run`` would have (0: completed)
    status: int
    #: the summary of ``wmr-logs summary --json`` (None if the run never started)
    summary: dict[str, Any] | None
    #: the one-line reason of a run that failed, else None
    error: str | None = None
    #: what run.json holds (also written to the run folder, if there is one)
    run_json: dict[str, Any] = field(default_factory=dict)
    #: wall time of the run [s]
    wall_s: float = 0.0


def check_in_process(options: RunOptions) -> None:
    """:raises ConfigError: for options the in-process engine cannot run"""
    if not options.lockstep:
        raise ConfigError("--in-process needs --lockstep: the engine has no wall clock")
    if options.rt or options.idle_poll:
        raise ConfigError("--in-process runs in lock-step, without --rt or --idle-poll")
    if options.bus_timing:
        raise ConfigError("--in-process does not model the bus: run --bus-timing in two "
                          "processes")
    if plant_personality(options.drives) is not serve_native:
        raise ConfigError(f"--in-process runs the native drives' plant node, not --drives "
                          f"{options.drives}'s")


class InProcessRun:
    """One lock-step run of both nodes in this thread (see the module docstring).

    :param args: the flags of ``wmr-hil run`` (``--trajectory``, ``--controller``,
        ``--scenario``, ``--initial-pose`` and the run flags)
    :param folder: the run folder for the logs and run.json; None: the summary only
    :param check_stop: raises KeyboardInterrupt once a stop was requested
    :raises ConfigError: for bad flags or tables, before anything runs
    """

    def __init__(self, args: argparse.Namespace, folder: Path | None = None, *,
                 check_stop: Callable[[], None] = lambda: None) -> None:
        self.options = options = resolve_run_options(args)
        check_in_process(options)
        self.setup: ControllerSetup = build_controller(args, options)
        x, y, theta = self.setup.trajectory.start_pose()
        start_pose = f"{x!r},{y!r},{math.degrees(theta)!r}"  # as wmr-hil run hands it over
        scenario, self.state, self.faults = build_plant(options, args.initial_pose, start_pose)
        self.folder = folder
        self.check_stop = check_stop
        self.plant = Plant(scenario, self.state, options.period_s, options.seed,
                           faults=self.faults.devices)
        self._handled = 0  # frames the plant handled

    def _logs(self) -> tuple[LogWriter | MemoryLog, LogWriter | MemoryLog]:
        if self.folder is None:
            return (MemoryLog(SUMMARY_TOPICS["plant"]),
                    MemoryLog(SUMMARY_TOPICS["controller"]))
        return (LogWriter(plant_log_path(self.folder),
                          metadata=plant_metadata(self.plant, self.options)),
                LogWriter(self.folder / "controller.mcap",
                          metadata=controller_metadata(self.setup, self.options)))

    def _plant_turn(self) -> None:
        """The plant's turn: handle every frame queued for it, as its loop would (its
        heartbeats before the first SYNC: one round whenever nothing else is queued)."""
        node = self.plant_node
        handled = False
        while True:
            frames = node.bus.recv_all(0.0)  # also sends a fault barrier owed
            if not frames:
                break
            handled = True
            for msg in frames:
                node.handle(msg)
        if not handled and not node.started:
            node.send_heartbeats()
        node.log.service(0.0005)

    def run(self) -> RunResult:
        """Run to the end (or to a fault); return the status and the summary."""
        options, setup = self.options, self.setup
        start = time.perf_counter()
        launch = time.time()
        channel = f"wmr-hil-in-process-{os.getpid()}-{next(_RUN_NUMBERS)}"
        plant_raw = InProcessBus(channel)
        ctrl_raw = InProcessBus(channel, peer=self._plant_turn)
        plant_bus = wrap_bus(NodeBus(plant_raw, "wmr-plant"), self.faults, role="plant",
                             seed=options.seed, lockstep=True, period_s=options.period_s)
        ctrl_bus = wrap_bus(NodeBus(ctrl_raw, "wmr-controller"), setup.faults,
                            role="controller", seed=options.seed, lockstep=True,
                            period_s=options.period_s)
        run_json: dict[str, Any] = {
            **plant_sections(self.plant, options, self.state, self.faults, "off", BUS),
            **controller_sections(setup, options, "off", BUS)}
        if self.folder is not None:
            update_run_json(self.folder, run_json)
        plant_log, ctrl_log = self._logs()
        status, error = 0, None
        # the objects made so far are never garbage: out of the collector's sight, and its
        # young generation collected less often (a tenth of a run's CPU time otherwise)
        gc.collect()
        gc.freeze()
        thresholds = gc.get_threshold()
        gc.set_threshold(GC_THRESHOLD, *thresholds[1:])
        try:
            with plant_log, ctrl_log:
                # a MemoryLog takes LogWriter's calls
                self.plant_node = PlantNode(self.plant, plant_bus, cast(LogWriter, plant_log),
                                            period_s=options.period_s, lockstep=True,
                                            sensors=options.resolved_sensors != "none")
                node = ControllerNode(ctrl_bus, cast(LogWriter, ctrl_log), setup.description,
                                      setup.trajectory, setup.law, setup.estimator,
                                      period_s=options.period_s, cycles=options.cycles,
                                      lockstep=True, safety=setup.safety,
                                      drives=options.drives, sensors=options.resolved_sensors,
                                      initial_pose=setup.initial_pose,
                                      check_stop=self.check_stop)
                if options.log_frames and self.folder is not None:
                    from logs.frames import FrameLogger
                    plant_bus.hook = FrameLogger(cast(LogWriter, plant_log),
                                                 self.plant_node.log_time_ns, lockstep=True)
                    ctrl_bus.hook = FrameLogger(cast(LogWriter, ctrl_log), node.log_time_ns,
                                                lockstep=True)
                try:
                    node.handshake()
                    node.run()
                except KeyboardInterrupt:
                    node.safe_stop("interrupted")
                    status, error = 130, "interrupted"
                except WmrError as fault:
                    node.safe_stop("fault")
                    status, error = exit_status(fault), str(fault)
                finally:
                    run_json["controller_stats"] = {**controller_stats(node, launch),
                                                    "process": process_usage(),
                                                    "host_cpu": None}
                    ctrl_bus.shutdown()
                    self._plant_turn()  # the zero torques and the disarm
                    plant_bus.shutdown()
                    run_json["plant_stats"] = {**plant_stats(self.plant_node),
                                               "process": process_usage()}
                    plant_log_stop(self.plant_node)
        except WmrError as fault:  # a log that cannot be finished
            status, error = exit_status(fault), str(fault)
        finally:
            gc.set_threshold(*thresholds)
            gc.unfreeze()
        summary = None
        try:
            if self.folder is not None:
                update_run_json(self.folder, run_json)
                summary = summarize_run(RunLogs(self.folder))
                update_run_json(self.folder, {"summary": summary})
            elif isinstance(plant_log, MemoryLog) and isinstance(ctrl_log, MemoryLog):
                summary = summarize_run(MemoryRunLogs(
                    "in-process", {"plant": plant_log, "controller": ctrl_log}, run_json))
        except WmrError as fault:
            if status == 0:
                status, error = exit_status(fault), str(fault)
        return RunResult(status, summary, error, run_json, time.perf_counter() - start)
