"""The MCAP log writer both processes use.

The control loop must not pay for logging on its hot path, and a killed process must not
lose more than a moment of data. :class:`LogWriter` therefore splits the work across two
processes (the row layouts are in :mod:`logs.rows`, the ring in :mod:`logs.ring`, the sink
in :mod:`logs.sink`, the recovery of a torn file in :mod:`logs.recover`):

* :meth:`LogWriter.write` only appends ``(channel, log time, message)`` to a pending queue
  (a few hundred nanoseconds);
* :meth:`LogWriter.write_row` is the cheaper form for a channel written every cycle: the
  values, in the order given once to :meth:`LogWriter.row_channel`, are packed as binary
  (one ``struct`` call) and the *sink* builds the JSON message from them;
  :meth:`LogWriter.write_rows` packs the rows of several channels at one log time in one
  call (a controller cycle's four: ~3x cheaper than four calls right after a sleep). When
  nothing waits ahead of them, the rows are packed straight into the ring buffer below
  (``struct.pack_into``): no copy of them is made, and a SIGKILL cannot lose them;
* :meth:`LogWriter.service`, called in the loop's idle time after the torques are sent,
  serialises pending messages to JSON (orjson, about 1.5 us each) and, every
  :data:`PUT_BYTES` or :data:`PUT_INTERVAL_S`, copies the bytes into a ring buffer in
  shared memory (a ``memcpy``, no system call); every :data:`SEND_BYTES` or
  :data:`SEND_INTERVAL_S` an 8-byte write on a *doorbell* pipe tells the sink how far the
  ring is filled. Handing the bytes down the pipe itself cost the loop 60-70 us a batch (the
  kernel allocates the pipe's pages), ~10 us when written every cycle;
* the log sink, a process forked when the file is opened (at a policy that never takes a
  core from the loop: :func:`logs.sink.sink_policy`), builds the MCAP records, closes chunks,
  compresses them and writes the file, off the loop's process (a chunk close costs
  0.25-4 ms: in the loop it was the p99 of the logging cost).

Chunks are closed every ``chunk_flush_s`` of *log* time or at :data:`CHUNK_BYTES`, whichever
comes first, and the file is flushed to the OS after each chunk. The sink finishes the file
(summary, index, footer) when the doorbell pipe closes, which also happens when the writing
process is killed with SIGKILL: the ring outlives the writer, so everything in it is
written and the file is indexed; only a killed sink leaves a torn file, whose
complete chunks a linear reader recovers (:func:`logs.recover.recover` rewrites it as a finished, indexed
file). Chunk boundaries depend only on the messages, never on the wall clock or on how
``service()`` was scheduled, so the same sequence of ``write()`` calls gives a byte-identical
file.
"""

from __future__ import annotations

import contextlib
import os
import struct
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, Self

from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from logs.live import ForwardLive, LiveTarget, LiveViewError, ServeLive
from logs.reader import LogFileError
from logs.ring import POSITION, Ring
from logs.rows import RowLayout, encode_message
from logs.schemas import POSE_ROW, SCHEMAS, TOPICS, TRANSFORM_ROW, log_message
from logs.sink import (
    FIRST_ROW_ID,
    FLUSHED,
    LIVE_STARTED,
    OP_CHANNEL,
    OP_FLUSH,
    OP_MESSAGE,
    OP_POSE_VIEW,
    OP_ROW_GROUP,
    OP_ROW_LAYOUT,
    OP_ROWS,
    OP_SCHEMA,
    POSE_VIEW,
    SINK_RECORD,
    LogSink,
    detach_sink,
)

#: Chunk compression. Measured on a controller's 1 kHz stream, 64 KiB chunks: LZ4 takes
#: 0.25 ms a chunk and stores 1.25 kB per cycle; zstd 0.39 ms and 0.75 kB; none 0.15 ms and
#: 2.05 kB. LZ4 keeps the sink's work short at 40 % less disk than none.
COMPRESSION = CompressionType.LZ4
#: The MCAP header's library field.
LIBRARY = f"wmr-hil {LIBRARY_IDENTIFIER}"
#: Size of the ring buffer from the writer to its sink [bytes]: several seconds of a
#: controller's 1 kHz stream if the sink falls behind (past that, records wait in the
#: writer's memory).
RING_BYTES = 1 << 22
#: Serialised records are copied into the ring once this many are waiting [bytes] ...
PUT_BYTES = 1 << 12
#: ... or once this long has passed since the last copy [s]: what a SIGKILL of the writer
#: can lose on top of the messages not yet serialised (a copy of one cycle's records cost a
#: controller ~6 us after the loop's sleep, of 4 KiB little more). Rows packed straight into
#: the ring (``Ring.pack``) are never waiting here.
PUT_INTERVAL_S = 0.01
#: The sink is told about new records in the ring once this many are waiting [bytes] ...
SEND_BYTES = 1 << 18
#: ... or once this long has passed since it was last told [s].
SEND_INTERVAL_S = 0.2

# LogWriter closes chunks itself (so that it can flush each one); mcap's own size limit is
# set out of the way.
_MCAP_CHUNK_SIZE = 1 << 62
# How long a writer that waits for room in the ring sleeps between looks [s].
_RING_POLL_S = 5e-4


class LogWriter:
    """One MCAP log file with JSON channels, written by a forked log sink process.

    Parameters
    ----------
    path : path-like
        File to create (overwritten if it exists).
    profile : str
        MCAP header profile.
    metadata : mapping of name to mapping of str to str, optional
        Metadata records written after the header, in this order (e.g. ``{"run": {...}}``).
    chunk_flush_s : float
        Longest span of log time one chunk covers [s]; bounds what a killed sink can lose.
    live : logs.live.ServeLive or logs.live.ForwardLive, optional
        Serve the log's channels live from the sink (:mod:`logs.live`), or forward them to
        a relay; the file's bytes are the same either way.

    Raises
    ------
    LogFileError
        If the file cannot be created.
    LiveViewError
        If the live view's server cannot start (the file is removed).

    Notes
    -----
    :meth:`write` keeps a reference to the message until :meth:`service` serialises it:
    build a fresh dictionary for every message and do not change it afterwards. Create the
    writer before starting threads (the sink is forked). After :meth:`close`,
    :attr:`sink_usage` holds the sink's CPU time and peak resident memory.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        profile: str = "wmr-hil",
        metadata: Mapping[str, Mapping[str, str]] | None = None,
        chunk_flush_s: float = 0.25,
        live: LiveTarget | None = None,
    ) -> None:
        if not chunk_flush_s > 0.0:
            raise ValueError(f"Expected chunk_flush_s > 0 s, but got {chunk_flush_s}")
        self.path = Path(path)
        try:
            stream = open(self.path, "wb")  # noqa: SIM115 - the sink closes it
        except OSError as error:
            raise LogFileError(f'Cannot create log file "{path}": {error.strerror}') from None
        mcap = Writer(stream, chunk_size=_MCAP_CHUNK_SIZE, compression=COMPRESSION,
                      enable_data_crcs=True)
        mcap.start(profile=profile, library=LIBRARY)
        for name, data in (metadata or {}).items():
            for key, value in data.items():
                if not isinstance(key, str) or not isinstance(value, str):
                    stream.close()
                    raise TypeError(f'Expected str keys and values in metadata "{name}", '
                                    f"but got {key!r}: {value!r}")
            mcap.add_metadata(name, dict(data))
        stream.flush()
        # messages to serialise, and packed rows (bytes), in write order
        self._pending: deque[tuple[int, int, dict[str, Any]] | bytes] = deque()
        self._out = bytearray()  # serialised records the ring has no room for yet
        self._unsent = 0  # messages in self._out
        self._last_send = 0.0  # perf_counter of the last doorbell
        self._last_put = 0.0  # perf_counter of the last copy into the ring
        self._told = 0  # the ring head the sink was last told
        # row id -> (channel id, its layout)
        self._rows: dict[int, tuple[int, RowLayout]] = {}
        # (channel id, layout as the sink receives it) -> row id
        self._row_ids: dict[tuple[int, bytes], int] = {}
        # row id -> the row group of it alone (write_row)
        self._row_groups: dict[int, int] = {}
        # (pose row id, source row id, POSE_VIEW payload) of each pose view
        self._pose_views: set[tuple[int, int, bytes]] = set()
        # row group id -> (struct of the record with all values, payload size, row ids)
        self._groups: dict[int, tuple[struct.Struct, int, tuple[int, ...]]] = {}
        self._next_row_id = FIRST_ROW_ID  # for rows and row groups
        self._channel_ids: dict[str, int] = {}
        self._channel_schemas: dict[int, str] = {}
        self._channel_topics: dict[int, str] = {}
        self._schema_ids: dict[str, int] = {}
        self._closed = False
        self._before_close: list[Callable[[], None]] = []
        self.sink_usage: dict[str, float] | None = None
        self._failure = ""
        self._failure_raised = False  # close() does not raise the same failure again
        self._ring = Ring(RING_BYTES)
        doorbell_read, self._doorbell = os.pipe()
        self._tails, tails_write = os.pipe()
        self._status, status_write = os.pipe()
        #: process id of the log sink
        forward = (live.fd,) if isinstance(live, ForwardLive) else ()
        #: the port the sink's live view listens on (None: it serves none)
        self.live_port: int | None = None
        self.sink_pid = os.fork()
        if self.sink_pid == 0:  # the sink: never returns
            code = 1
            try:
                for fd in (self._doorbell, self._tails, self._status):
                    os.close(fd)
                detach_sink(keep=(doorbell_read, tails_write, status_write, stream.fileno(),
                                  *forward))
                tap = None
                if live is not None:
                    try:
                        tap, port = live.open()
                    except Exception as error:  # noqa: BLE001 - one line to the writer
                        os.write(status_write, str(error).encode())
                        raise SystemExit(1) from None
                    os.write(status_write, LIVE_STARTED.pack(b"L", port))
                code = LogSink(mcap, stream, round(chunk_flush_s * 1e9), tap).run(
                    self._ring, doorbell_read, tails_write, status_write)
            finally:
                os._exit(code)
        for fd in (doorbell_read, tails_write, status_write, *forward):
            os.close(fd)
        stream.close()  # the sink owns the file now (the header is flushed)
        if live is not None:
            self._wait_for_live(isinstance(live, ServeLive))
        os.set_blocking(self._doorbell, False)
        os.set_blocking(self._tails, False)

    def _wait_for_live(self, serves: bool) -> None:
        """Wait for the sink's live view to start; take its port if it serves.

        :raises LiveViewError: if it cannot start (the sink has ended; the file is removed)
        """
        reply = os.read(self._status, LIVE_STARTED.size)
        if len(reply) == LIVE_STARTED.size and reply[:1] == b"L":
            if serves:
                self.live_port = LIVE_STARTED.unpack(reply)[1]
            return
        while chunk := os.read(self._status, 4096):
            reply += chunk
        os.waitpid(self.sink_pid, 0)
        for fd in (self._doorbell, self._tails, self._status):
            os.close(fd)
        self._closed = True
        self.sink_usage = {}
        self.path.unlink(missing_ok=True)
        raise LiveViewError(reply.decode(errors="replace").strip()
                            or "--live: the log sink ended before its live view started")

    @property
    def backlog(self) -> int:
        """Records written but not yet handed to the sink: messages, and each call's packed
        rows (:meth:`write_rows`) as one."""
        return len(self._pending) + self._unsent

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has run."""
        return self._closed

    def keeps(self, topic: str) -> bool:
        """Whether messages of ``topic`` are kept: always, in a file (a node that builds a
        message only to log it asks, as :class:`logs.memory.MemoryLog` keeps few)."""
        return True

    def channel(self, topic: str, schema_name: str | None = None) -> int:
        """Register ``topic`` (once) and return its channel id.

        Parameters
        ----------
        topic : str
            A topic of :data:`logs.schemas.TOPICS`, or any topic when ``schema_name`` is given.
        schema_name : str, optional
            A schema of :data:`logs.schemas.SCHEMAS`; default: the topic's own.

        Raises
        ------
        ValueError
            If the schema is unknown, or the topic is already registered with another one.
        """
        self._check_open()
        name = schema_name if schema_name is not None else getattr(TOPICS.get(topic),
                                                                    "schema_name", None)
        if name is None:
            raise ValueError(f'Expected a topic of logs.schemas.TOPICS or a schema name, but '
                             f'got topic "{topic}" and no schema')
        if name not in SCHEMAS:
            raise ValueError(f'Expected a schema of logs.schemas.SCHEMAS, but got "{name}"')
        channel_id = self._channel_ids.get(topic)
        if channel_id is not None:
            if self._channel_schemas[channel_id] != name:
                raise ValueError(f'Expected schema "{self._channel_schemas[channel_id]}" for '
                                 f'topic "{topic}", but got "{name}"')
            return channel_id
        schema_id = self._schema_ids.get(name)
        if schema_id is None:  # ids as mcap's Writer assigns them: 1, 2, ... (the sink checks)
            schema_id = len(self._schema_ids) + 1
            self._schema_ids[name] = schema_id
            self._queue_record(OP_SCHEMA, schema_id, 0,
                               name.encode() + b"\0" + SCHEMAS[name].data)
        channel_id = len(self._channel_ids) + 1
        self._queue_record(OP_CHANNEL, channel_id, schema_id, topic.encode())
        self._channel_ids[topic] = channel_id
        self._channel_schemas[channel_id] = name
        self._channel_topics[channel_id] = topic
        return channel_id

    def row_channel(self, topic: str, fields: Sequence[str], *,
                    constants: Mapping[str, Any] | None = None,
                    schema_name: str | None = None) -> int:
        """Register a row layout of ``topic`` (its channel as :meth:`channel`) for
        :meth:`write_row`; return its row id (not a channel id).

        A topic may have several layouts, such as innovations of sensors of different
        dimensions on one channel; the same layout again returns the same id.

        Parameters
        ----------
        topic, schema_name
            As for :meth:`channel`.
        fields : sequence of str
            The message's fields in the order :meth:`write_row` takes their values; a dotted
            name for a field of a nested object (``"diagnostics.s1"``). Types come from the
            schema; a fixed-length array of ``n`` numbers takes ``n`` values, and so does
            ``"name[n]"`` for an array the schema leaves open (``"innovation[3]"``).
        constants : mapping, optional
            Fields that are the same in every message (strings, for one).

        Raises
        ------
        ValueError
            As :meth:`channel`; if the fields do not cover the schema exactly once.
        TypeError
            If a constant is not JSON-serialisable.
        """
        channel_id = self.channel(topic, schema_name)
        layout = RowLayout.from_schema(SCHEMAS[self._channel_schemas[channel_id]].definition,
                                        fields, constants or {})
        data = layout.to_bytes()
        row_id = self._row_ids.get((channel_id, data))
        if row_id is not None:
            return row_id
        row_id = self._row_ids[channel_id, data] = self._new_row_id()
        self._rows[row_id] = (channel_id, layout)
        self._queue_record(OP_ROW_LAYOUT, row_id, channel_id, data)
        self._row_groups[row_id] = self.row_group([row_id])
        return row_id

    def pose_channel(self, topic: str, source_row: int,
                     fields: tuple[str, str, str] = ("x", "y", "theta"), *,
                     schema_name: str = "foxglove.PoseInFrame",
                     constants: Mapping[str, Any] | None = None, every: int = 1,
                     counter: str = "seq", only_if: str | None = None) -> int:
        """Log a planar Foxglove pose on ``topic`` with each message of row ``source_row``
        written from now on whose ``counter`` is a multiple of ``every`` (and whose
        ``only_if`` is true); return the channel id.

        The sink builds the poses, so they cost the writing loop nothing. Each is the message
        of :func:`~logs.schemas.planar_pose_values` for the source message's log time [ns]
        (its ``timestamp`` too) and its ``fields``, right after the source message. The same
        pose registered again returns the same channel and adds no messages.

        Parameters
        ----------
        topic : str
            As for :meth:`channel`.
        source_row : int
            A row id from :meth:`row_channel`.
        fields : tuple of str
            The source's number fields of the pose: x, y [m] in the pose's frame (the child
            frame's origin in the parent frame) and the yaw about z [rad].
        schema_name : str
            ``"foxglove.PoseInFrame"`` (its fields :data:`~logs.schemas.POSE_ROW`) or
            ``"foxglove.FrameTransform"`` (:data:`~logs.schemas.TRANSFORM_ROW`).
        constants : mapping
            The frame ids, required: ``frame_id``, or ``parent_frame_id`` and
            ``child_frame_id``.
        every : int
            Divisor of ``counter``, at least 1.
        counter : str
            An integer field of the source (its cycle number).
        only_if : str, optional
            A boolean field of the source.

        Raises
        ------
        ValueError
            As :meth:`row_channel`; if ``source_row`` was not returned by :meth:`row_channel`,
            it lacks a field or has it with another type, or ``every`` is not an integer >= 1.
        TypeError
            If a constant is not JSON-serialisable.
        """
        self._check_open()
        names = {"foxglove.PoseInFrame": POSE_ROW, "foxglove.FrameTransform": TRANSFORM_ROW}
        if schema_name not in names:
            raise ValueError(f'Expected schema "foxglove.PoseInFrame" or '
                             f'"foxglove.FrameTransform" for a pose channel, but got '
                             f'"{schema_name}"')
        if source_row not in self._rows:
            raise ValueError(f"Expected a row id from LogWriter.row_channel(), but got "
                             f"{source_row!r}")
        if not isinstance(every, int) or every < 1:
            raise ValueError(f"Expected an integer every >= 1, but got {every!r}")
        channel_id, source = self._rows[source_row]
        try:
            view = POSE_VIEW.pack(*(source.index(name, "number") for name in fields),
                                   source.index(counter, "integer"),
                                   -1 if only_if is None else source.index(only_if, "boolean"),
                                   every)
        except ValueError as error:
            source_topic = self._channel_topics[channel_id]
            raise ValueError(f'Cannot make a pose of the row on "{source_topic}": {error}'
                             ) from None
        row_id = self.row_channel(topic, names[schema_name], constants=constants,
                                  schema_name=schema_name)
        if (row_id, source_row, view) not in self._pose_views:
            self._pose_views.add((row_id, source_row, view))
            record = SINK_RECORD.pack(OP_POSE_VIEW, row_id, source_row, len(view)) + view
            if self._pending:  # behind the rows written before it, which it does not cover
                self._pending.append(record)
            else:
                self._out += record
        return self._rows[row_id][0]

    def write_row(self, row_id: int, log_time_ns: int, values: Sequence[Any]) -> None:
        """Queue one message of a row layout at ``log_time_ns`` [ns]: ``values`` in the
        order of its fields (see :meth:`row_channel`).

        Cheaper than :meth:`write` (one ``struct`` call; the sink builds the JSON), for
        channels written every cycle.

        Raises
        ------
        ValueError
            If the log is closed or ``row_id`` was not returned by :meth:`row_channel`.
        TypeError
            If a value does not fit its field (a string for a number, a float for an
            integer) or their number is wrong; nothing is queued.
        """
        group_id = self._row_groups.get(row_id)
        if group_id is None or self._closed:
            self._check_open()
            raise ValueError(f"Expected a row id from LogWriter.row_channel(), but got "
                             f"{row_id!r}")
        self._queue_rows(group_id, log_time_ns, values)

    def row_group(self, row_ids: Sequence[int]) -> int:
        """Register row layouts written together at one log time (for :meth:`write_rows`);
        return the group's id.

        Raises
        ------
        ValueError
            If the log is closed, or an id was not returned by :meth:`row_channel`.
        """
        self._check_open()
        unknown = [ident for ident in row_ids if ident not in self._rows]
        if unknown or not row_ids:
            raise ValueError(f"Expected row ids from LogWriter.row_channel(), but got "
                             f"{list(row_ids)!r}")
        members = tuple(row_ids)
        for group_id, (_, _, known) in self._groups.items():
            if known == members:
                return group_id
        codes = "".join(self._rows[ident][1].codes for ident in members)
        group_id = self._new_row_id()
        record = struct.Struct(SINK_RECORD.format + codes)
        self._groups[group_id] = (record, record.size - SINK_RECORD.size, members)
        self._queue_record(OP_ROW_GROUP, group_id, 0,
                           struct.pack(f"<{len(members)}I", *members))
        return group_id

    def write_rows(self, group_id: int, log_time_ns: int, values: Sequence[Any]) -> None:
        """Queue one message on each channel of a row group, in its order, at ``log_time_ns``
        [ns]: ``values`` holds the rows' values one after the other (see :meth:`write_row`).

        One ``struct`` call for all of them: the same file as a :meth:`write_row` each, at a
        fraction of the cost.

        Raises
        ------
        ValueError
            If the log is closed or ``group_id`` was not returned by :meth:`row_group`.
        TypeError
            As :meth:`write_row`; nothing is queued.
        """
        if group_id not in self._groups or self._closed:
            self._check_open()
            raise ValueError(f"Expected a group id from LogWriter.row_group(), but got "
                             f"{group_id!r}")
        self._queue_rows(group_id, log_time_ns, values)

    def write(self, channel_id: int, log_time_ns: int, message: dict[str, Any]) -> None:
        """Queue ``message`` on ``channel_id`` at ``log_time_ns`` [ns] (also its publish time).

        Cheap enough for the control loop's hot path: nothing is serialised here.

        Raises
        ------
        ValueError
            If the log is closed or ``channel_id`` was not returned by :meth:`channel`.
        """
        if channel_id not in self._channel_topics or self._closed:
            self._check_open()
            raise ValueError(f"Expected a channel id from LogWriter.channel(), but got "
                             f"{channel_id!r}")
        self._pending.append((channel_id, log_time_ns, message))

    def event(self, log_time_ns: int, level: int | str, name: str, text: str) -> None:
        """Queue a ``foxglove.Log`` on ``/events`` (see :func:`logs.schemas.log_message`)."""
        channel_id = self._channel_ids.get("/events")
        if channel_id is None:
            channel_id = self.channel("/events")
        self.write(channel_id, log_time_ns, log_message(log_time_ns, level, name, text))

    def service(self, budget_s: float, *, wait: bool = False) -> None:
        """Serialise pending messages for about ``budget_s`` seconds and pass them to the sink.

        Always makes progress (at least one message). Without ``wait`` it never blocks: what
        the ring has no room for now goes with the next call. With ``wait`` it sleeps for
        room in the ring until everything is handed over or the budget is spent: the
        backpressure for a caller whose sink falls behind (:attr:`backlog`), which would
        otherwise keep the records in memory without bound.

        Raises
        ------
        TypeError
            If a message is not JSON-serialisable; that message is dropped.
        LogFileError
            If the sink has died (its error is in the message).
        """
        self._check_open()
        deadline = time.perf_counter() + budget_s
        pending = self._pending
        try:
            while pending:
                self._serialise(pending.popleft())
                if time.perf_counter() >= deadline:
                    break
        finally:
            self._send(block=wait, until=deadline)

    def flush(self) -> None:
        """Serialise everything pending; wait until the sink has closed the open chunk and
        flushed the file to the OS.

        Raises
        ------
        LogFileError
            If the sink has died.
        """
        self._check_open()
        while self._pending:
            self._serialise(self._pending.popleft())
        self._queue_record(OP_FLUSH, 0, 0, b"")
        self._send(block=True)
        self._ring_doorbell(block=True)
        if os.read(self._status, 1) != FLUSHED:
            self._failure_raised = True
            raise LogFileError(self._sink_failure() or f'The log sink of "{self.path}" '
                               "has stopped")

    def before_close(self, write_last: Callable[[], None]) -> None:
        """Have :meth:`close` call ``write_last()`` first (a writer that holds records back:
        :class:`logs.frames.FrameLogger`)."""
        self._before_close.append(write_last)

    def close(self) -> None:
        """Write everything pending; wait until the sink has written the summary, the index
        and the footer and closed the file.

        Safe to call twice. A message that fails to serialise is dropped, the file is still
        finished, and the first such error is raised afterwards.

        Raises
        ------
        LogFileError
            If the sink failed (its error is in the message).
        """
        if self._closed:
            return
        for write_last in self._before_close:
            write_last()
        first_error: TypeError | None = None
        self._closed = True
        try:
            while self._pending:
                try:
                    self._serialise(self._pending.popleft())
                except TypeError as error:
                    first_error = first_error or error
            raised = self._failure_raised
            try:
                self._send(block=True)
                self._ring_doorbell(block=True)
            except LogFileError:  # a dead sink: reported below, unless it was already
                self._failure_raised = raised
        finally:
            os.close(self._doorbell)
            failure = self._sink_failure()
            os.close(self._tails)
        if failure and not self._failure_raised:
            raise LogFileError(failure)
        if first_error is not None:
            raise first_error

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc_value: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()

    def _queue_rows(self, group_id: int, log_time_ns: int, values: Sequence[Any]) -> None:
        """Pack the values of a row group's messages straight into the ring when nothing
        waits ahead of them and they fit in one piece, else queue them (nothing is queued
        if they do not fit the layout)."""
        record, size, members = self._groups[group_id]
        try:
            if not self._pending and not self._out and self._ring.pack(
                    record, (OP_ROWS, group_id, log_time_ns, size), values):
                return
            packed = record.pack(OP_ROWS, group_id, log_time_ns, size, *values)
        except struct.error as error:
            count = len(record.format) - len(SINK_RECORD.format)  # one code a value
            reason = (f"expected {count} values, got {len(values)}" if len(values) != count
                      else str(error))
            topics = ", ".join(f'"{self._channel_topics[self._rows[ident][0]]}"'
                               for ident in members)
            raise TypeError(f"Cannot pack the row{'s' if len(members) > 1 else ''} on {topics} "
                            f"at log time {log_time_ns} ns: {reason}") from None
        self._pending.append(packed)

    def _new_row_id(self) -> int:
        row_id = self._next_row_id
        self._next_row_id += 1
        return row_id

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f'Log "{self.path}" is closed')

    def _queue_record(self, op: int, ident: int, log_time_ns: int, payload: bytes) -> None:
        self._out += SINK_RECORD.pack(op, ident, log_time_ns, len(payload))
        self._out += payload

    def _serialise(self, item: tuple[int, int, dict[str, Any]] | bytes) -> None:
        if isinstance(item, bytes):  # a record ready (packed rows, a pose view)
            self._out += item
            self._unsent += 1
            return
        channel_id, log_time_ns, message = item
        try:
            data = encode_message(message)
        except TypeError as error:
            raise TypeError(f'Cannot serialise the message on "{self._channel_topics[channel_id]}"'
                            f" at log time {log_time_ns} ns: {error}") from None
        self._queue_record(OP_MESSAGE, channel_id, log_time_ns, data)
        self._unsent += 1

    def _send(self, *, block: bool, until: float | None = None) -> None:
        """Move the serialised records into the ring once :data:`PUT_BYTES` or
        :data:`PUT_INTERVAL_S` is due (all of them when ``block``, waiting for room, until
        the perf_counter time ``until`` if given); ring the doorbell when :data:`SEND_BYTES`
        or :data:`SEND_INTERVAL_S` is due."""
        ring, out = self._ring, self._out
        now = time.perf_counter()
        if not block and len(out) < PUT_BYTES and now - self._last_put < PUT_INTERVAL_S:
            return
        self._last_put = now
        while True:
            if out:
                if len(out) > ring.room():
                    self._read_tails()
                del out[:ring.put(out)]
                ring.commit()
            if not out:
                self._unsent = 0
            now = time.perf_counter()
            if ring.head - self._told >= SEND_BYTES or (
                    ring.head > self._told and now - self._last_send >= SEND_INTERVAL_S):
                self._ring_doorbell()
            if not out or not block or (until is not None and now >= until):
                return
            self._ring_doorbell()  # a full ring: make sure the sink knows, and is alive
            time.sleep(_RING_POLL_S if until is None else min(_RING_POLL_S, until - now))

    def _read_tails(self) -> None:
        """Take the newest of the tails the sink has answered with."""
        with contextlib.suppress(BlockingIOError):
            while tails := os.read(self._tails, 1 << 12):  # whole 8-byte tails
                self._ring.tail = POSITION.unpack_from(tails, len(tails) - POSITION.size)[0]

    def _ring_doorbell(self, *, block: bool = False) -> None:
        """Tell the sink the ring's head; unless ``block``, give up if the pipe is full (the
        next call tells it again)."""
        self._last_send = time.perf_counter()
        head = self._ring.head
        if block:
            os.set_blocking(self._doorbell, True)
        try:
            os.write(self._doorbell, POSITION.pack(head))
            self._told = head
        except BlockingIOError:
            pass
        except BrokenPipeError:
            self._failure_raised = True
            raise LogFileError(self._sink_failure() or f'The log sink of "{self.path}" '
                               "has stopped") from None
        finally:
            if block:
                os.set_blocking(self._doorbell, False)

    def _sink_failure(self) -> str:
        """Reap the sink if it has ended; return its error ('' if none or still running)."""
        if self.sink_usage is not None:
            return self._failure
        if not self._closed:  # an early death: read what it said without waiting for more
            os.set_blocking(self._status, False)
        text = b""
        with contextlib.suppress(BlockingIOError):
            while chunk := os.read(self._status, 4096):
                text += chunk
        pid, status, usage = os.wait4(self.sink_pid, 0 if self._closed else os.WNOHANG)
        if pid == 0:
            return ""
        os.close(self._status)
        self.sink_usage = {"cpu_s": usage.ru_utime + usage.ru_stime,
                           "max_rss_mib": usage.ru_maxrss / 1024.0}
        message = text.decode(errors="replace").strip()
        code = os.waitstatus_to_exitcode(status)
        if code < 0 and not message:
            message = f'The log sink of "{self.path}" was killed by signal {-code}'
        elif code != 0 and not message:
            message = f'The log sink of "{self.path}" ended with status {code}'
        self._failure = message
        return message
