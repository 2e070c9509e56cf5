"""The plant's native personality (``wmr-plant --drives native``): the native drives, and the
native sensors unless ``--sensors none``, answering the controller's SYNC.

The node itself is :class:`plant_emulator.node.PlantNode` (it serves the sensors too, which
are not this back-end's); this module opens its bus, writes run.json and the plant's log,
and stops it, as :func:`drivers.backends.odrive.plant.serve` does for the ODrives.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from drivers import protocol
from drivers.bus import open_bus, undecodable_datagrams
from drivers.cli import RunOptions, process_usage, update_run_json
from drivers.faults import FaultConfig, wrap_bus
from drivers.realtime import IdlePoller
from drivers.timedbus import BusTimingConfig, TimedBus, wrap_timed
from logs.live import LiveTarget, live_announcement
from logs.writer import LogWriter
from plant_emulator.node import ACCEPTED_FRAMES, PlantNode, plant_log_path
from plant_emulator.plant import Plant

__all__ = ["log_metadata", "log_stop", "node_stats", "run_json_sections", "serve"]


def run_json_sections(plant: Plant, options: RunOptions, state: list[float],
                      faults: FaultConfig, rt_text: str, bus: dict[str, Any],
                      bus_timing: BusTimingConfig | None = None) -> dict[str, Any]:
    """run.json's ``robot`` and ``plant`` sections (``bus``: the bus choice's dict;
    ``bus_timing``: the modeled bus, if any)."""
    scenario = plant.scenario
    return {
        "robot": plant.true_parameters(),
        "plant": {"scenario": scenario.name, "seed": options.seed, "rate_hz": options.rate_hz,
                  "lockstep": options.lockstep, "substeps": scenario.substeps,
                  "initial_state": state, "bus": bus,
                  "faults": faults.to_dict(), "rt": rt_text,
                  "bus_timing": None if bus_timing is None else bus_timing.to_dict(),
                  "truth": scenario.truth.to_dict()},
    }


def log_metadata(plant: Plant, options: RunOptions) -> dict[str, dict[str, str]]:
    """plant.mcap's metadata record."""
    return {"plant": {"scenario": plant.scenario.name, "seed": str(options.seed),
                      "rate_hz": str(options.rate_hz), "lockstep": str(options.lockstep)}}


def node_stats(node: PlantNode) -> dict[str, Any]:
    """run.json's ``plant_stats`` of ``node``'s run, but for the process's CPU time."""
    bus, plant = node.bus, node.plant
    return {"frames_accepted": node.decoder.accepted,
            "rejected_frames": dict(node.decoder.rejected), "frames_sent": bus.sent,
            "undecodable_datagrams": undecodable_datagrams(bus.bus),
            "plant_time_s": plant.t,
            "faults_injected": dict(getattr(bus, "injected", {}))}


def log_stop(node: PlantNode) -> None:
    """Log the events left at the end of the run and the plant's last one."""
    plant, log = node.plant, node.log
    for level, name, text in plant.pop_events():  # e.g. the E-stop after the last SYNC
        log.event(node.log_time_ns(), level, name, text)
    log.event(node.log_time_ns(), "INFO", "plant_stopped",
              f"plant emulator stopped at plant time {plant.t:.3f} s, "
              f"{node.decoder.accepted} frames accepted, rejected: "
              f"{dict(node.decoder.rejected) or 'none'}")


def serve(args: argparse.Namespace, options: RunOptions, plant: Plant, *,
          initial_state: Sequence[float], faults: FaultConfig, rt_text: str,
          poller: IdlePoller | None, folder: Path,
          announce: Callable[[str], None] | None = None,
          check_stop: Callable[[], None],
          bus_timing: BusTimingConfig | None = None,
          live: LiveTarget | None = None) -> int:
    """Open the bus, serve ``plant`` on SYNC until stopped, and write run.json.

    :param poller: ``--idle-poll``'s poller, started on the first SYNC
    :param announce: reports the bus choice
    :param check_stop: raises KeyboardInterrupt once a stop was requested
    :param bus_timing: the modeled bus (``--bus-timing``), or None
    :param live: where the log sink serves the live view (``--live``), or None
    :returns: the exit status (0)
    """
    accept = [protocol.FRAME_BY_NAME[name].frame_id for name in ACCEPTED_FRAMES]
    node_bus, choice = open_bus(args, role="plant", accept_ids=accept, announce=announce)
    bus = wrap_timed(wrap_bus(node_bus, faults, role="plant", seed=options.seed,
                              lockstep=options.lockstep, period_s=options.period_s),
                     bus_timing, role="plant", period_s=options.period_s,
                     lockstep=options.lockstep, choice=choice)
    if options.rt:
        print(f"plant: {rt_text}", file=sys.stderr)
    update_run_json(folder, run_json_sections(plant, options, list(initial_state), faults,
                                              rt_text, choice.to_dict(), bus_timing))
    log = LogWriter(plant_log_path(folder), metadata=log_metadata(plant, options), live=live)
    if text := live_announcement("wmr-plant", live, log.live_port):
        print(text, file=sys.stderr, flush=True)
    try:
        with log:
            node = PlantNode(plant, bus, log, period_s=options.period_s,
                             lockstep=options.lockstep,
                             on_start=None if poller is None else poller.start,
                             busy_wait=not options.rt,
                             sensors=options.resolved_sensors != "none",
                             bus_model=bus.model if isinstance(bus, TimedBus) else None)
            if options.log_frames:
                from logs.frames import FrameLogger
                bus.hook = FrameLogger(log, node.log_time_ns, lockstep=options.lockstep)
            try:
                node.serve(args.stop_after, check_stop=check_stop)
            except KeyboardInterrupt:
                pass
            finally:
                bus.shutdown()
                update_run_json(folder, {"plant_stats": {**node_stats(node),
                                                         "process": process_usage()}})
                log_stop(node)
    finally:  # the log sink's own CPU time and memory, once it has finished
        update_run_json(folder, {"plant_log_sink": log.sink_usage})
    return 0
