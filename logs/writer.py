"""The MCAP log writer both processes use.

The control loop must not pay for logging on its hot path, and a killed process must not
lose more than a moment of data. :class:`LogWriter` therefore splits the work in two:

* :meth:`LogWriter.write` only appends ``(channel, log time, message)`` to a pending queue
  (a few hundred nanoseconds);
* :meth:`LogWriter.service`, called in the loop's idle time after the torques are sent,
  serialises pending messages to JSON and hands them to ``mcap``'s :class:`~mcap.writer.Writer`
  until its time budget is spent.

Chunks are closed every ``chunk_flush_s`` of *log* time or at :data:`CHUNK_BYTES`, whichever
comes first, and the file object is flushed to the OS after each chunk, so a process killed
by SIGKILL leaves a file whose complete chunks a linear reader recovers (:func:`recover`
rewrites it as a finished, indexed file). Chunk boundaries depend only on the messages,
never on the wall clock or on how ``service()`` was scheduled, so the same sequence of
``write()`` calls gives a byte-identical file.
"""

from __future__ import annotations

import os
import time
from collections import deque
from collections.abc import Iterator, Mapping
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import orjson
from mcap.records import Attachment, Channel, Header, McapRecord, Message, Metadata, Schema
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from logs.reader import LogFileError, iter_linear_records
from logs.schemas import MESSAGE_ENCODING, SCHEMA_ENCODING, SCHEMAS, TOPICS, log_message

#: A chunk is closed (and flushed to the OS) once its records reach this size [bytes].
#: Smaller than mcap's 1 MiB default: closing one chunk (compress, CRC, index, write) stalls
#: ``service()`` for about 0.25 ms at 64 KiB, 1 ms at 256 KiB.
CHUNK_BYTES = 64 * 1024
#: Chunk compression. Measured on a controller's 1 kHz stream, 64 KiB chunks: LZ4 closes a
#: chunk in 0.25 ms and stores 1.25 kB per cycle; zstd 0.39 ms and 0.75 kB; none 0.15 ms and
#: 2.05 kB. LZ4 keeps the stall short at 40 % less disk than none.
COMPRESSION = CompressionType.LZ4
#: The MCAP header's library field.
LIBRARY = f"wmr-hil {LIBRARY_IDENTIFIER}"

# Size of a Message record around its data: opcode, length, channel id, sequence,
# log time, publish time [bytes].
_MESSAGE_RECORD_OVERHEAD = 1 + 8 + 2 + 4 + 8 + 8
# Upper bound of a Schema or Channel record's size around its data or topic [bytes].
_RECORD_OVERHEAD = 64
# LogWriter closes chunks itself (so that it can flush each one); mcap's own size limit is
# set out of the way.
_MCAP_CHUNK_SIZE = 1 << 62


#: orjson options: keys sorted (canonical bytes), numpy scalars and arrays accepted.
_JSON_OPTIONS = orjson.OPT_SORT_KEYS | orjson.OPT_SERIALIZE_NUMPY


def encode_message(message: Mapping[str, Any]) -> bytes:
    """Serialise one message: compact UTF-8 JSON, keys sorted, NaN and infinities as ``null``.

    Uses orjson, about nine times faster than ``json.dumps`` here (5.6 us against 49 us for a
    controller cycle's seven messages). Numpy scalars and arrays are accepted.

    Raises
    ------
    TypeError
        If a value is not JSON-serialisable or a key is not a string.
    """
    return orjson.dumps(message, option=_JSON_OPTIONS)


class LogWriter:
    """One MCAP log file with JSON channels.

    Parameters
    ----------
    path : path-like
        File to create (overwritten if it exists).
    profile : str
        MCAP header profile.
    metadata : mapping of name to mapping of str to str, optional
        Metadata records written after the header, in this order (e.g. ``{"run": {...}}``).
    chunk_flush_s : float
        Longest span of log time one chunk covers [s]; bounds what SIGKILL can lose.

    Raises
    ------
    LogFileError
        If the file cannot be created.

    Notes
    -----
    :meth:`write` keeps a reference to the message until :meth:`service` serialises it:
    build a fresh dictionary for every message and do not change it afterwards.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        profile: str = "wmr-hil",
        metadata: Mapping[str, Mapping[str, str]] | None = None,
        chunk_flush_s: float = 0.25,
    ) -> None:
        if not chunk_flush_s > 0.0:
            raise ValueError(f"Expected chunk_flush_s > 0 s, but got {chunk_flush_s}")
        self.path = Path(path)
        try:
            self._file = open(self.path, "wb")  # noqa: SIM115 - closed by close()
        except OSError as error:
            raise LogFileError(f'Cannot create log file "{path}": {error.strerror}') from None
        self._mcap = Writer(self._file, chunk_size=_MCAP_CHUNK_SIZE, compression=COMPRESSION,
                            enable_data_crcs=True)
        self._mcap.start(profile=profile, library=LIBRARY)
        for name, data in (metadata or {}).items():
            for key, value in data.items():
                if not isinstance(key, str) or not isinstance(value, str):
                    raise TypeError(f'Expected str keys and values in metadata "{name}", '
                                    f"but got {key!r}: {value!r}")
            self._mcap.add_metadata(name, dict(data))
        self._file.flush()
        self._chunk_flush_ns = round(chunk_flush_s * 1e9)
        self._pending: deque[tuple[int, int, dict[str, Any]]] = deque()
        self._channel_ids: dict[str, int] = {}
        self._channel_schemas: dict[int, str] = {}
        self._channel_topics: dict[int, str] = {}
        self._schema_ids: dict[str, int] = {}
        self._sequences: dict[int, int] = {}
        self._chunk_start_ns: int | None = None
        self._chunk_bytes = 0
        self._closed = False

    @property
    def backlog(self) -> int:
        """Messages written but not yet serialised."""
        return len(self._pending)

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has run."""
        return self._closed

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
        if schema_id is None:
            schema_id = self._mcap.register_schema(name, SCHEMA_ENCODING, SCHEMAS[name].data)
            self._schema_ids[name] = schema_id
            self._chunk_bytes += len(SCHEMAS[name].data) + _RECORD_OVERHEAD
        channel_id = self._mcap.register_channel(topic, MESSAGE_ENCODING, schema_id)
        self._chunk_bytes += len(topic) + _RECORD_OVERHEAD
        self._channel_ids[topic] = channel_id
        self._channel_schemas[channel_id] = name
        self._channel_topics[channel_id] = topic
        self._sequences[channel_id] = 0
        return channel_id

    def write(self, channel_id: int, log_time_ns: int, message: dict[str, Any]) -> None:
        """Queue ``message`` on ``channel_id`` at ``log_time_ns`` [ns] (also its publish time).

        Cheap enough for the control loop's hot path: nothing is serialised here.

        Raises
        ------
        ValueError
            If the log is closed or ``channel_id`` was not returned by :meth:`channel`.
        """
        if channel_id not in self._sequences or self._closed:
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

    def service(self, budget_s: float) -> None:
        """Serialise pending messages into the file for about ``budget_s`` seconds.

        Always makes progress (at least one message); a chunk that fills up is closed and
        flushed even if that overruns the budget (one chunk close of :data:`CHUNK_BYTES`).

        Raises
        ------
        TypeError
            If a message is not JSON-serialisable; that message is dropped.
        """
        self._check_open()
        deadline = time.perf_counter() + budget_s
        pending = self._pending
        while pending:
            self._serialise(*pending.popleft())
            if time.perf_counter() >= deadline:
                return

    def flush(self) -> None:
        """Serialise everything pending, close the open chunk and flush the file to the OS."""
        self._check_open()
        while self._pending:
            self._serialise(*self._pending.popleft())
        self._close_chunk()

    def close(self) -> None:
        """Write everything pending, the summary, the index and the footer; close the file.

        Safe to call twice. A message that fails to serialise is dropped, the file is still
        finished, and the first such error is raised afterwards.
        """
        if self._closed:
            return
        first_error: TypeError | None = None
        try:
            while self._pending:
                try:
                    self._serialise(*self._pending.popleft())
                except TypeError as error:
                    first_error = first_error or error
            self._mcap.finish()
        finally:
            self._closed = True
            self._file.close()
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

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f'Log "{self.path}" is closed')

    def _serialise(self, channel_id: int, log_time_ns: int, message: dict[str, Any]) -> None:
        try:
            data = encode_message(message)
        except TypeError as error:
            raise TypeError(f'Cannot serialise the message on "{self._channel_topics[channel_id]}"'
                            f" at log time {log_time_ns} ns: {error}") from None
        if self._chunk_start_ns is None:
            self._chunk_start_ns = log_time_ns
        elif log_time_ns - self._chunk_start_ns >= self._chunk_flush_ns:
            self._close_chunk()
            self._chunk_start_ns = log_time_ns
        sequence = self._sequences[channel_id]
        self._sequences[channel_id] = sequence + 1
        self._mcap.add_message(channel_id, log_time_ns, data, log_time_ns, sequence & 0xFFFFFFFF)
        self._chunk_bytes += len(data) + _MESSAGE_RECORD_OVERHEAD
        if self._chunk_bytes >= CHUNK_BYTES:
            self._close_chunk()

    def _close_chunk(self) -> None:
        """Close the open chunk, if it holds messages, and flush the file to the OS.

        ``mcap.Writer.flush()`` (public API in mcap 1.6) finishes the chunk in progress and
        flushes the stream; no private method is needed.
        """
        self._mcap.flush()
        if self._chunk_start_ns is not None:  # mcap keeps a chunk without messages open
            self._chunk_start_ns = None
            self._chunk_bytes = 0


def recover(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> int:
    """Rewrite a log, finished or not, as a finished and indexed MCAP file.

    Reads ``src`` linearly (its complete chunks, CRCs checked) and writes the same header,
    schemas, channels, metadata, attachments and messages (same log and publish times and
    sequence numbers) to ``dst``.

    Returns
    -------
    int
        Number of messages written to ``dst``.

    Raises
    ------
    LogFileError
        If ``src`` cannot be read or ``dst`` cannot be created.
    ValueError
        If ``src`` and ``dst`` are the same file.
    """
    if Path(dst).resolve() == Path(src).resolve():
        raise ValueError(f'Expected a destination other than the source, but got "{dst}"')
    records = iter_linear_records(src)
    header = next(records)
    if not isinstance(header, Header):
        raise LogFileError(f'Log file "{src}" does not start with a header record')
    try:
        output = open(dst, "wb")  # noqa: SIM115 - closed below; only open() errors are mapped
    except OSError as error:
        raise LogFileError(f'Cannot create log file "{dst}": {error.strerror}') from None
    with output:
        writer = Writer(output, chunk_size=4 * CHUNK_BYTES, compression=COMPRESSION,
                        enable_data_crcs=True)
        writer.start(profile=header.profile, library=header.library)
        try:
            count = _copy_records(records, writer)
        except KeyError as error:
            raise LogFileError(f'Log file "{src}" is damaged: a record refers to the '
                               f"missing schema or channel {error}") from None
        writer.finish()
    return count


def _copy_records(records: Iterator[McapRecord], writer: Writer) -> int:
    """Copy records after the header to ``writer``, renumbering ids; return the message count."""
    schema_ids: dict[int, int] = {0: 0}
    channel_ids: dict[int, int] = {}
    count = 0
    for record in records:
        if isinstance(record, Schema) and record.id not in schema_ids:
            schema_ids[record.id] = writer.register_schema(record.name, record.encoding,
                                                           record.data)
        elif isinstance(record, Channel) and record.id not in channel_ids:
            channel_ids[record.id] = writer.register_channel(
                record.topic, record.message_encoding, schema_ids[record.schema_id],
                record.metadata)
        elif isinstance(record, Message):
            writer.add_message(channel_ids[record.channel_id], record.log_time,
                               record.data, record.publish_time, record.sequence)
            count += 1
        elif isinstance(record, Metadata):
            writer.add_metadata(record.name, record.metadata)
        elif isinstance(record, Attachment):
            writer.add_attachment(record.create_time, record.log_time, record.name,
                                  record.media_type, record.data)
    return count
