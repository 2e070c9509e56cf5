"""A log kept in memory as columns: the summary of a run without a log file.

:class:`MemoryLog` takes the place of :class:`logs.writer.LogWriter` for a node whose run
keeps only its summary (a study's runs, :mod:`wmr_hil.engine`): the node's calls are the
same, but nothing is serialised. The values of each row written (:meth:`MemoryLog.write_rows`)
are kept as they are, for the topics asked for only, and packed into float64 arrays every
:data:`CHUNK_ROWS` rows; messages (:meth:`MemoryLog.write`: events, rejections) are kept as
dictionaries. :meth:`MemoryLog.tables` then gives each topic as the columns that
:func:`logs.reader.read_topic_tables` reads from the MCAP file of the same calls (the same
names, types and row order), so that :func:`logs.summary.summarize_run` gives the same
figures from either (:class:`MemoryRunLogs`).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import numpy as np

from logs.reader import LOG_TIME_COLUMN, _flatten, _table, empty_topic_table
from logs.rows import RowLayout
from logs.schemas import SCHEMAS, TOPICS, log_message
from logs.summary import RunLogs

#: rows of a layout packed into one float64 array at a time
CHUNK_ROWS = 4096

Table = dict[str, np.ndarray]


class _Rows:
    """The rows kept of one row layout: value lists, packed in chunks."""

    def __init__(self, topic: str, layout: RowLayout) -> None:
        self.topic = topic
        self.layout = layout
        self.width = len(layout.codes)
        self.pending: list[Sequence[Any]] = []
        self.chunks: list[np.ndarray] = []
        self.log_times: list[int] = []

    def add(self, log_time_ns: int, values: Sequence[Any]) -> None:
        self.pending.append(values)
        self.log_times.append(log_time_ns)
        if len(self.pending) >= CHUNK_ROWS:
            self.pack()

    def pack(self) -> None:
        if self.pending:
            self.chunks.append(np.array(self.pending, dtype=float).reshape(-1, self.width))
            self.pending = []

    def columns(self) -> Table:
        """The rows as columns named as the reader names them (without the log time)."""
        self.pack()
        values = (np.concatenate(self.chunks) if self.chunks
                  else np.empty((0, self.width)))
        columns: Table = {}
        i = 0
        codes = self.layout.codes
        for path, count in self.layout.fields:
            name = ".".join(path)
            if count:
                columns[name] = values[:, i:i + count]
                i += count
                continue
            code = codes[i]
            column = values[:, i]
            columns[name] = (column.astype(np.int64) if code == "q" else
                             column.astype(bool) if code == "?" else column)
            i += 1
        n = values.shape[0]
        for key, value in self.layout.constants.items():
            columns[key] = np.array([value] * n)
        return columns


class MemoryLog:
    """Stands in for :class:`logs.writer.LogWriter` and keeps ``topics`` as columns.

    :param topics: the topics to keep (others are dropped as they are written); None: all
    """

    def __init__(self, topics: Iterable[str] | None = None) -> None:
        self._keep = None if topics is None else frozenset(topics)
        self._topics: dict[int, str] = {}  # channel id -> topic
        self._schemas: dict[int, str] = {}  # channel id -> schema name
        self._channel_ids: dict[str, int] = {}
        self._widths: dict[int, int] = {}  # row id -> values per row
        self._rows: dict[int, _Rows | None] = {}  # row id -> its rows (None: not kept)
        self._layouts: dict[str, list[_Rows]] = {}  # kept topic -> its row layouts
        # row group id -> (value slice, rows, the layout's index in its topic, the topic's
        # write order or None) of each kept row of the group
        self._groups: dict[int, tuple[tuple[slice, _Rows, int, list[int] | None], ...]] = {}
        self._group_ids: dict[tuple[int, ...], int] = {}
        self._messages: dict[str, list[tuple[int, dict[str, Any]]]] = {}
        #: a topic with several row layouts: the layout index of each row, in write order
        self._order: dict[str, list[int]] = {}
        self._next_id = 1 << 16
        #: whether :meth:`close` was called
        self.closed = False
        #: always 0: nothing waits for a sink
        self.backlog = 0
        #: no log sink
        self.sink_usage: dict[str, float] | None = None

    def _kept(self, topic: str) -> bool:
        return self._keep is None or topic in self._keep

    def keeps(self, topic: str) -> bool:
        """As :meth:`logs.writer.LogWriter.keeps`: whether ``topic`` is one kept."""
        return self._kept(topic)

    # -- the LogWriter calls ------------------------------------------------------------

    def channel(self, topic: str, schema_name: str | None = None) -> int:
        """As :meth:`logs.writer.LogWriter.channel`."""
        channel_id = self._channel_ids.get(topic)
        if channel_id is None:
            channel_id = self._channel_ids[topic] = len(self._channel_ids) + 1
            self._topics[channel_id] = topic
            self._schemas[channel_id] = schema_name or TOPICS[topic].schema_name
        return channel_id

    def row_channel(self, topic: str, fields: Sequence[str], *,
                    constants: Mapping[str, Any] | None = None,
                    schema_name: str | None = None) -> int:
        """As :meth:`logs.writer.LogWriter.row_channel`."""
        channel_id = self.channel(topic, schema_name)
        layout = RowLayout.from_schema(SCHEMAS[self._schemas[channel_id]].definition,
                                        fields, constants or {})
        row_id = self._next_id
        self._next_id += 1
        self._widths[row_id] = len(layout.codes)
        rows = None
        if self._kept(topic):
            rows = _Rows(topic, layout)
            known = self._layouts.setdefault(topic, [])
            if len(known) == 1 and topic not in self._order:  # rows so far: all the first's
                self._order[topic] = [0] * len(known[0].log_times)
            known.append(rows)
        self._rows[row_id] = rows
        return row_id

    def pose_channel(self, topic: str, source_row: int, *args: Any, **kwargs: Any) -> int:
        """As :meth:`logs.writer.LogWriter.pose_channel`; the poses are not kept."""
        return self.channel(topic, kwargs.get("schema_name", "foxglove.PoseInFrame"))

    def row_group(self, row_ids: Sequence[int]) -> int:
        """As :meth:`logs.writer.LogWriter.row_group`."""
        members = tuple(row_ids)
        group_id = self._group_ids.get(members)
        if group_id is not None:
            return group_id
        parts = []
        start = 0
        for ident in members:
            rows = self._rows[ident]
            width = self._widths[ident]
            if rows is not None:
                parts.append((slice(start, start + width), rows,
                              self._layouts[rows.topic].index(rows), None))
            start += width
        group_id = self._group_ids[members] = self._next_id
        self._next_id += 1
        self._groups[group_id] = tuple(parts)
        return group_id

    def write_rows(self, group_id: int, log_time_ns: int, values: Sequence[Any]) -> None:
        """As :meth:`logs.writer.LogWriter.write_rows`: the kept rows' values are kept."""
        order = self._order
        for part, rows, index, _ in self._groups[group_id]:
            rows.add(log_time_ns, values[part])
            if order:
                written = order.get(rows.topic)
                if written is not None:
                    written.append(index)

    def write_row(self, row_id: int, log_time_ns: int, values: Sequence[Any]) -> None:
        """As :meth:`logs.writer.LogWriter.write_row`."""
        rows = self._rows[row_id]
        if rows is None:
            return
        if (self._order and rows.topic in self._order) or len(values) != rows.width:
            self.write_rows(self.row_group([row_id]), log_time_ns, values)
        else:  # a row of the only layout of its topic: kept as it is (write_rows' path)
            rows.add(log_time_ns, values)

    def write(self, channel_id: int, log_time_ns: int, message: dict[str, Any]) -> None:
        """As :meth:`logs.writer.LogWriter.write`: a kept topic's message is kept."""
        topic = self._topics[channel_id]
        if self._kept(topic):
            self._messages.setdefault(topic, []).append((log_time_ns, message))

    def event(self, log_time_ns: int, level: int | str, name: str, text: str) -> None:
        """As :meth:`logs.writer.LogWriter.event`."""
        self.write(self.channel("/events"), log_time_ns,
                   log_message(log_time_ns, level, name, text))

    def service(self, budget_s: float, *, wait: bool = False) -> None:
        """Nothing to serialise."""

    def flush(self) -> None:
        """Nothing to flush."""

    def close(self) -> None:
        """Mark the log closed (the columns stay)."""
        self.closed = True

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None,
                 exc_value: BaseException | None, traceback: TracebackType | None) -> None:
        self.close()

    # -- the columns --------------------------------------------------------------------

    def tables(self) -> dict[str, Table]:
        """Each kept topic with rows or messages, as :func:`logs.reader.read_topic_tables`
        gives it from the MCAP file of the same calls."""
        tables: dict[str, Table] = {}
        for topic in dict.fromkeys([*self._layouts, *self._messages]):
            layouts = [rows for rows in self._layouts.get(topic, []) if rows.log_times]
            messages = self._messages.get(topic, [])
            if messages:
                if layouts:
                    raise ValueError(f"topic {topic!r} has rows and messages: not kept in "
                                     "memory")
                dicts = []
                for _, message in messages:
                    row: dict[str, Any] = {}
                    _flatten(message, "", row)
                    dicts.append(row)
                tables[topic] = _table(f"memory:{topic}", topic, dicts,
                                       [ns for ns, _ in messages])
            elif layouts:
                tables[topic] = self._row_table(topic, layouts)
        return tables

    def _row_table(self, topic: str, layouts: list[_Rows]) -> Table:
        """The rows of one topic's layouts as one table, in write order, sorted by seq."""
        parts = [{LOG_TIME_COLUMN: np.array(rows.log_times, dtype=np.int64), **rows.columns()}
                 for rows in layouts]
        if len(parts) == 1:
            table = parts[0]
        else:
            every = self._layouts[topic]
            written = np.array(self._order[topic], dtype=np.int64)
            where = [np.flatnonzero(written == every.index(rows)) for rows in layouts]
            total = written.size
            table = {}
            for name in dict.fromkeys(name for part in parts for name in part):
                columns = [part.get(name) for part in parts]
                shapes = {None if c is None else c.shape[1:] for c in columns}
                present = [c for c in columns if c is not None]
                if len(shapes) == 1 and len(present) == len(columns):
                    merged = np.empty((total, *present[0].shape[1:]),
                                      dtype=np.result_type(*present))
                    for rows_at, column in zip(where, columns, strict=True):
                        merged[rows_at] = column
                else:  # arrays of different lengths, or a field some rows lack
                    merged = np.empty(total, dtype=object)
                    for rows_at, column in zip(where, columns, strict=True):
                        for i, value in zip(rows_at, column if column is not None
                                            else [np.nan] * rows_at.size, strict=True):
                            merged[i] = value
                table[name] = merged
        if "seq" in table and table["seq"].dtype == np.int64:
            order = np.argsort(table["seq"], kind="stable")
            table = {name: column[order] for name, column in table.items()}
        return table


class MemoryRunLogs(RunLogs):
    """A run's logs kept in memory (:class:`MemoryLog`), for :func:`logs.summary.summarize_run`.

    :param name: the run's name (the summary's ``run``)
    :param logs: each process's log (``"plant"``, ``"controller"``)
    :param run_json: what the run's run.json would hold
    """

    def __init__(self, name: str, logs: Mapping[str, MemoryLog],
                 run_json: Mapping[str, Any]) -> None:
        self.folder = Path(name)
        self.progress = None
        self.run_json = dict(run_json)
        self._name = name
        self._logs = dict(logs)
        self._tables = {}
        for process, log in self._logs.items():
            for topic, table in log.tables().items():
                self._tables[(process, topic)] = table

    @property
    def name(self) -> str:
        """The run's name."""
        return self._name

    def has_log(self, process: str) -> bool:
        """Whether ``process`` kept a log."""
        return process in self._logs

    def prefetch(self, process: str, topics: Iterable[str]) -> None:
        """Give each of ``topics`` without rows its empty columns."""
        for topic in topics:
            if (process, topic) not in self._tables:
                self._tables[(process, topic)] = empty_topic_table(topic)
