"""``wmr-logs export RUN --candump [FILE] | --csv DIR``: a run's data for other tools.

``--candump`` writes the raw frames of ``/can/frames`` (recorded with ``--log-frames``) as a
can-utils log, one file per node, with python-can's :class:`can.CanutilsLogWriter`, so that
``canplayer``, ``cantools decode drivers/wmr.dbc`` and SavvyCAN read them. Timestamps are the
frames' log times on the run's control clock [s]; each line ends in ``R`` (received) or ``T``
(sent) as seen by that node.

``--csv`` writes one CSV per per-cycle topic (every topic whose schema has ``seq``) and
process, named ``<process>.<topic>.csv`` (``controller.control_cycle.csv``), with flat
columns: ``log_time_ns``, then the schema's fields in schema order; a list becomes
``NAME[i]`` columns (``P[0]`` … ``P[8]``) and a map ``NAME.KEY`` columns
(``diagnostics.a_hat1``). Empty cells are nulls (non-finite numbers) or missing entries.
Rows are sorted by ``seq``.
"""

from __future__ import annotations

import argparse
import csv
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import numpy as np

from drivers.errors import ConfigError
from logs.commands import file_progress
from logs.reader import LOG_TIME_COLUMN, Progress, read_messages
from logs.schemas import SCHEMAS, TOPICS
from logs.summary import LOG_FILES, RunLogs

#: default ``--candump`` file, ``{node}`` is ``plant`` or ``controller``
DEFAULT_CANDUMP = "{node}.candump.log"
#: channel name written when the run's bus was not SocketCAN
DEFAULT_CHANNEL = "vcan0"


def candump_path(template: str, node: str) -> Path:
    """The can-utils log of ``node``: ``{node}`` in ``template`` replaced, else inserted
    before the suffix (``out.log`` → ``out.plant.log``)."""
    if "{node}" in template:
        return Path(template.replace("{node}", node))
    path = Path(template)
    return path.with_name(f"{path.stem}.{node}{path.suffix}")


def _frames(path: Path, channel: str, progress: Progress | None = None
            ) -> list[can.Message]:
    """The ``/can/frames`` of one log as python-can messages, in log-time order."""
    frames = []
    for _, log_time, frame in read_messages(path, ["/can/frames"], progress):
        frames.append((log_time, can.Message(
            timestamp=log_time * 1e-9, arbitration_id=frame["id"],
            is_extended_id=frame["is_extended"], is_remote_frame=frame["is_remote"],
            is_error_frame=frame["is_error"], dlc=frame["dlc"],
            data=bytes.fromhex(frame["data"]), is_rx=frame["direction"] == "rx",
            channel=channel)))
    frames.sort(key=lambda item: item[0])
    return [message for _, message in frames]


def export_candump(run: RunLogs, template: str, channel: str) -> dict[str, tuple[Path, int]]:
    """Write one can-utils log per node; return node → (file, frames written).

    Raises
    ------
    ConfigError
        If neither log holds a frame (the run was recorded without ``--log-frames``).
    """
    frames = {node: _frames(run.path(node), channel, run.progress) for node in LOG_FILES
              if run.path(node).exists()}
    if not any(frames.values()):
        raise ConfigError(f'Run "{run.folder}" has no CAN frames (/can/frames): re-run it with '
                          "--log-frames to export a candump")
    written = {}
    for node, messages in frames.items():
        if not messages:
            continue
        path = candump_path(template, node)
        path.parent.mkdir(parents=True, exist_ok=True)
        with can.CanutilsLogWriter(path, channel=channel) as writer:
            for message in messages:
                writer.on_message_received(message)
        written[node] = (path, len(messages))
    return written


def per_cycle_topics() -> list[str]:
    """Topics of the log contract whose messages carry ``seq``."""
    return [topic for topic, spec in TOPICS.items()
            if "seq" in SCHEMAS[spec.schema_name].definition["properties"]]


def _flat_columns(topic: str, table: dict[str, np.ndarray]) -> Iterator[tuple[str, list[Any]]]:
    """Yield ``(column name, values)`` in schema order, lists and maps flattened."""
    yield LOG_TIME_COLUMN, table[LOG_TIME_COLUMN].tolist()
    for field in SCHEMAS[TOPICS[topic].schema_name].definition["properties"]:
        if field in table:
            column = table[field]
            if column.ndim == 2:
                for i in range(column.shape[1]):
                    yield f"{field}[{i}]", column[:, i].tolist()
            elif column.dtype == object:
                rows = [value if isinstance(value, list) else [] for value in column]
                for i in range(max(map(len, rows), default=0)):
                    yield f"{field}[{i}]", [row[i] if i < len(row) else None for row in rows]
            else:
                yield field, column.tolist()
        else:
            for name in (name for name in table if name.startswith(f"{field}.")):
                yield name, table[name].tolist()


def _cell(value: Any) -> Any:
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return ""
    return value


def export_csv(run: RunLogs, folder: Path) -> dict[str, tuple[Path, int]]:
    """Write one CSV per per-cycle topic and process; return ``process topic`` → (file, rows)."""
    folder.mkdir(parents=True, exist_ok=True)
    written = {}
    for process in LOG_FILES:
        if not run.path(process).exists():
            continue
        for topic in per_cycle_topics():
            table = run.table(process, topic)
            if not table[LOG_TIME_COLUMN].size:
                continue
            columns = list(_flat_columns(topic, table))
            path = folder / f"{process}.{topic.strip('/').replace('/', '_')}.csv"
            with path.open("w", newline="") as stream:
                writer = csv.writer(stream)
                writer.writerow(name for name, _ in columns)
                writer.writerows(zip(*([_cell(v) for v in values] for _, values in columns),
                                     strict=True))
            written[f"{process} {topic}"] = (path, int(table[LOG_TIME_COLUMN].size))
    return written


def _default_channel(run: RunLogs) -> str:
    bus = run.run_json.get("run", {}).get("bus", {})
    return str(bus["channel"]) if bus.get("interface") == "socketcan" else DEFAULT_CHANNEL


def _do_export(args: argparse.Namespace) -> int:
    if args.candump is None and args.csv is None:
        raise ConfigError("export needs --candump [FILE] and/or --csv DIR")
    run = RunLogs(args.run, file_progress("wmr-logs export"))
    if args.candump is not None:
        template = args.candump or str(run.folder / DEFAULT_CANDUMP)
        for node, (path, count) in export_candump(run, template,
                                                  args.channel or _default_channel(run)).items():
            print(f"{node}: {count} frames -> {path}")
    if args.csv is not None:
        for name, (path, count) in export_csv(run, Path(args.csv)).items():
            print(f"{name}: {count} rows -> {path}")
    return 0


def add_subparser(subparsers: Any) -> None:
    """Add ``export`` to ``subparsers``."""
    parser = subparsers.add_parser("export", help="candump logs and CSV files of a run",
                                   description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", metavar="RUN", help="run folder")
    parser.add_argument("--candump", nargs="?", const="", metavar="FILE",
                        help="write a can-utils log per node ({node} in FILE is replaced by "
                             "plant/controller, else inserted before the suffix; default "
                             f"RUN/{DEFAULT_CANDUMP})")
    parser.add_argument("--channel", metavar="NAME",
                        help="channel written in the candump (default: the run's SocketCAN "
                             f"channel, else {DEFAULT_CHANNEL})")
    parser.add_argument("--csv", metavar="DIR", help="write one CSV per per-cycle topic")
    parser.set_defaults(func=_do_export)
