"""Read wmr-hil MCAP logs, finished or not.

A finished file (summary, index and footer written by :meth:`logs.writer.LogWriter.close`)
is read through its index. A file whose writer was killed has no footer; it is read by a
linear pass over the complete chunks, and the torn record at its end is ignored. CRCs are
checked in both cases: a chunk whose CRC fails, or a file that is not MCAP, raises
:class:`LogFileError` with a one-line message. :func:`validate_log` checks every message
against the JSON Schema registered for its channel.
"""

from __future__ import annotations

import json
import os
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from typing import IO, Any, TypeVar

import jsonschema
import numpy as np
import orjson
from mcap.exceptions import EndOfFile, InvalidMagic, McapError
from mcap.opcode import Opcode
from mcap.reader import NonSeekingReader, SeekingReader
from mcap.records import Channel, McapRecord, Message, Schema
from mcap.stream_reader import StreamReader

from drivers.errors import WmrError
from logs.schemas import SCHEMA_ENCODING, SCHEMAS, TOPICS

#: The MCAP magic that opens and closes a file.
MCAP_MAGIC = b"\x89MCAP0\r\n"
# opcode, record length, summary_start, summary_offset_start, summary_crc
_FOOTER_RECORD_SIZE = 1 + 8 + 8 + 8 + 4

#: Extra column :func:`read_topic_table` adds: each message's log time [ns].
LOG_TIME_COLUMN = "log_time_ns"
#: A reader's progress callback: the file's name and the share of it read (0..1)
Progress = Callable[[str, float], None]
#: messages read between two progress calls
PROGRESS_EVERY = 4096

T = TypeVar("T")


class LogFileError(WmrError, OSError):
    """A log file cannot be read, or its content breaks the log contract.

    Examples: the path does not exist, the file is not MCAP, a chunk fails its CRC, a message
    is not valid JSON or does not match its channel's schema.
    """


@contextmanager
def _open(path: str | os.PathLike[str]) -> Iterator[IO[bytes]]:
    try:
        stream = open(path, "rb")  # noqa: SIM115 - closed below; only open() errors are mapped
    except FileNotFoundError:
        raise LogFileError(f'Log file "{path}" does not exist') from None
    except OSError as error:
        raise LogFileError(f'Cannot open log file "{path}": {error.strerror}') from None
    with stream:
        yield stream


def _is_finished(stream: IO[bytes]) -> bool:
    """Return whether the file ends with a footer record and the closing magic."""
    size = stream.seek(0, os.SEEK_END)
    if size < 2 * len(MCAP_MAGIC) + _FOOTER_RECORD_SIZE:
        return False
    stream.seek(size - len(MCAP_MAGIC) - _FOOTER_RECORD_SIZE)
    tail = stream.read()
    stream.seek(0)
    return tail[0] == Opcode.FOOTER and tail.endswith(MCAP_MAGIC)


def _damaged(path: str | os.PathLike[str], error: Exception) -> LogFileError:
    if isinstance(error, InvalidMagic):
        return LogFileError(f'Log file "{path}" is not an MCAP file (bad magic)')
    if isinstance(error, EndOfFile):
        return LogFileError(f'Log file "{path}" is truncated inside its header')
    reason = " ".join(str(error).split()) or type(error).__name__
    return LogFileError(f'Log file "{path}" is damaged: {reason}')


# Errors of the mcap package (and of the codecs under it) that mean a damaged file.
_READ_ERRORS = (McapError, ValueError, struct.error, zlib.error, RuntimeError, KeyError)


def iter_linear_records(path: str | os.PathLike[str], progress: Progress | None = None
                        ) -> Iterator[McapRecord]:
    """Yield every record of a file in file order, records inside chunks expanded.

    Reads linearly, as a non-seeking reader does, validating chunk CRCs (and the data
    section CRC when the file is finished). A record torn at the end of the file, as a
    killed writer leaves it, ends the iteration without error. ``progress`` as in
    :func:`read_messages`.

    Raises
    ------
    LogFileError
        If the file is missing, not MCAP, or a record fails its CRC.
    """
    with _open(path) as stream:
        records = StreamReader(stream, validate_crcs=True).records
        try:
            first = next(records)
        except (EndOfFile, *_READ_ERRORS) as error:
            raise _damaged(path, error) from None
        yield first
        try:
            yield from _reporting(records, _position_share(stream), path, progress)
        except EndOfFile:
            return
        except _READ_ERRORS as error:
            if _torn_at_end(stream):
                return
            raise _damaged(path, error) from None


def _reporting(items: Iterator[T], share: Callable[[int], float],
               path: str | os.PathLike[str], progress: Progress | None) -> Iterator[T]:
    """``items``, read from ``path``, with ``progress`` told ``share(items so far)`` (0..1)
    every :data:`PROGRESS_EVERY` items and 1.0 once the reading ends (at the end, a torn
    record, or an error)."""
    if progress is None:
        yield from items
        return
    name = os.path.basename(path)
    try:
        for count, item in enumerate(items):
            if count % PROGRESS_EVERY == 0:
                progress(name, min(1.0, share(count)))
            yield item
    finally:
        progress(name, 1.0)


def _position_share(stream: IO[bytes]) -> Callable[[int], float]:
    """The share of ``stream``'s file read so far, for a linear reader."""
    size = max(1, os.fstat(stream.fileno()).st_size)
    return lambda _count: stream.tell() / size


def _torn_at_end(stream: Any) -> bool:
    """Whether a read error came from a record cut off by the end of the file.

    mcap's readers raise ``struct.error`` (not ``EndOfFile``) when the cut falls inside some
    records, e.g. a MessageIndex; the reader has then consumed the file to its end.
    """
    return bool(stream.tell() >= os.fstat(stream.fileno()).st_size)


def _raw_messages(
    path: str | os.PathLike[str], topics: Iterable[str] | None,
    progress: Progress | None = None,
) -> Iterator[tuple[Schema | None, Channel, Message]]:
    """Yield the messages of ``path`` in file order, errors as :class:`LogFileError`;
    ``progress`` gets the share of the file read now and then, and 1.0 at the end."""
    wanted = None if topics is None else list(topics)
    with _open(path) as stream:
        finished = _is_finished(stream)
        if not finished and stream.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise LogFileError(f'Log file "{path}" is not an MCAP file (bad magic)')
        stream.seek(0)
        try:
            reader = (SeekingReader(stream, validate_crcs=True) if finished
                      else NonSeekingReader(stream, validate_crcs=True))
            messages = reader.iter_messages(wanted, log_time_order=False)
            if progress is not None and isinstance(reader, SeekingReader):
                # it reads the chunks by seeking: the share is that of the messages
                summary = reader.get_summary()
                total = 0 if summary is None or summary.statistics is None else sum(
                    count for ident, count in summary.statistics.channel_message_counts.items()
                    if wanted is None or summary.channels[ident].topic in wanted)
                yield from _reporting(messages, lambda count: count / max(1, total), path,
                                      progress)
            else:
                yield from _reporting(messages, _position_share(stream), path, progress)
        except EndOfFile:
            if finished:
                raise LogFileError(f'Log file "{path}" is damaged: a record is truncated'
                                   ) from None
        except _READ_ERRORS as error:
            if not finished and _torn_at_end(stream):
                return
            raise _damaged(path, error) from None


def _decode(path: str | os.PathLike[str], channel: Channel, message: Message) -> dict[str, Any]:
    try:
        decoded: dict[str, Any] = orjson.loads(message.data)  # 2-3x json's speed
    except ValueError as error:
        raise LogFileError(f'Log file "{path}" is damaged: the message on "{channel.topic}" at '
                           f"log time {message.log_time} ns is not JSON ({error})") from None
    return decoded


def read_messages(
    path: str | os.PathLike[str], topics: Iterable[str] | None = None,
    progress: Progress | None = None,
) -> Iterator[tuple[str, int, dict[str, Any]]]:
    """Yield ``(topic, log_time_ns, message)`` for each message, in the order written.

    Parameters
    ----------
    path : path-like
        An MCAP file written by :class:`logs.writer.LogWriter`, finished or not.
    topics : iterable of str, optional
        Only these topics (all when omitted).
    progress : callable, optional
        Called with the file's name and the share of it read (0..1) every few thousand
        messages, and with 1.0 at the end (:data:`Progress`).

    Raises
    ------
    LogFileError
        If the file is missing, not MCAP, fails a CRC check or holds a message that is not
        JSON. For an unfinished file, only the complete chunks are read.
    """
    for _, channel, message in _raw_messages(path, topics, progress):
        yield channel.topic, message.log_time, _decode(path, channel, message)


def validate_log(path: str | os.PathLike[str]) -> dict[str, int]:
    """Check every message against the JSON Schema its channel registered in the file.

    Returns
    -------
    dict of str to int
        Messages checked per topic.

    Raises
    ------
    LogFileError
        As :func:`read_messages`, and at the first message that does not match its schema.
    """
    validators: dict[int, Any] = {}
    counts: dict[str, int] = {}
    for schema, channel, message in _raw_messages(path, None):
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
        if schema is None or schema.encoding != SCHEMA_ENCODING:
            continue
        if schema.id not in validators:
            definition = json.loads(schema.data)
            validators[schema.id] = jsonschema.validators.validator_for(definition)(definition)
        error = jsonschema.exceptions.best_match(
            validators[schema.id].iter_errors(_decode(path, channel, message)))
        if error is not None:
            reason = " ".join(error.message.split())
            raise LogFileError(
                f'Expected the message on "{channel.topic}" at log time {message.log_time} ns '
                f'in "{path}" to match schema "{schema.name}", but {error.json_path}: {reason}')
    return counts


def _flatten(message: dict[str, Any], prefix: str, row: dict[str, Any]) -> None:
    for key, value in message.items():
        if isinstance(value, dict):
            _flatten(value, f"{prefix}{key}.", row)
        else:
            row[prefix + key] = value


def _column(values: list[Any], number: bool) -> np.ndarray:
    """Convert one field's values (None where null or missing) to the narrowest fitting array.

    ``number``: the schema declares the field a JSON number, so integers written for it
    still give a float column.
    """
    present = [value for value in values if value is not None]
    complete = len(present) == len(values)
    if complete and present and not number:
        if all(isinstance(value, bool) for value in present):
            return np.array(values, dtype=bool)
        if all(isinstance(value, int) and not isinstance(value, bool) for value in present):
            return np.array(values, dtype=np.int64)
        if all(isinstance(value, str) for value in present):
            return np.array(values, dtype=str)
    if all(isinstance(value, (int, float)) and not isinstance(value, bool) for value in present):
        return np.array([np.nan if value is None else value for value in values], dtype=float)
    if (complete and all(isinstance(value, list) for value in present)
            and len({len(value) for value in present}) == 1):
        return np.array([[np.nan if item is None else item for item in value]
                         for value in values], dtype=float)
    column = np.empty(len(values), dtype=object)
    column[:] = values
    return column


def _number_fields(topic: str) -> tuple[set[str], tuple[str, ...]]:
    """Return the topic's number fields and the prefixes of its number maps (from its schema)."""
    if topic not in TOPICS:
        return set(), ()
    properties = SCHEMAS[TOPICS[topic].schema_name].definition.get("properties", {})
    fields = {name for name, field in properties.items() if "number" in field.get("type", ())}
    maps = tuple(f"{name}." for name, field in properties.items()
                 if "number" in field.get("additionalProperties", {}).get("type", ()))
    return fields, maps


def read_topic_table(path: str | os.PathLike[str], topic: str) -> dict[str, np.ndarray]:
    """Return one topic as columns: ``{field: array}``, rows sorted by ``seq``.

    Nested objects become dotted names (``diagnostics.det_B2``, ``pose.position.x``); a
    fixed-length number list becomes a 2-D column (``P`` has shape (n, 9)); ``null``
    (a non-finite number) and missing fields become NaN. Integer fields are int64, booleans
    bool, strings str. :data:`LOG_TIME_COLUMN` holds each message's log time [ns]. Rows are
    sorted by ``seq`` (stable) where the topic has it, otherwise kept in log order.

    A topic of :data:`logs.schemas.TOPICS` with no message gives empty float columns for
    its schema's fields.

    Raises
    ------
    LogFileError
        As :func:`read_messages`, and if the file has no message on a topic that is not
        in the log contract.
    """
    return read_topic_tables(path, [topic])[topic]


def read_topic_tables(path: str | os.PathLike[str], topics: Iterable[str],
                      progress: Progress | None = None) -> dict[str, dict[str, np.ndarray]]:
    """Return several topics as :func:`read_topic_table` does, in one pass over the file
    (``progress`` as in :func:`read_messages`).

    Raises
    ------
    LogFileError
        As :func:`read_topic_table`.
    """
    wanted = list(dict.fromkeys(topics))
    rows: dict[str, list[dict[str, Any]]] = {topic: [] for topic in wanted}
    log_times: dict[str, list[int]] = {topic: [] for topic in wanted}
    for topic, log_time, message in read_messages(path, wanted, progress):
        row: dict[str, Any] = {}
        _flatten(message, "", row)
        rows[topic].append(row)
        log_times[topic].append(log_time)
    return {topic: _table(path, topic, rows[topic], log_times[topic]) for topic in wanted}


def empty_topic_table(topic: str) -> dict[str, np.ndarray]:
    """The columns of a contract topic (:data:`logs.schemas.TOPICS`) with no message: empty
    float columns for its schema's fields, as :func:`read_topic_table` gives."""
    fields = SCHEMAS[TOPICS[topic].schema_name].definition["properties"]
    return {LOG_TIME_COLUMN: np.empty(0, dtype=np.int64),
            **{name: np.empty(0) for name in fields}}


def _table(path: str | os.PathLike[str], topic: str, rows: list[dict[str, Any]],
           log_times: list[int]) -> dict[str, np.ndarray]:
    if not rows:
        if topic not in TOPICS:
            raise LogFileError(f'Log file "{path}" has no messages on topic "{topic}"')
        return empty_topic_table(topic)
    names = list(dict.fromkeys(name for row in rows for name in row))
    number_fields, number_maps = _number_fields(topic)
    table = {LOG_TIME_COLUMN: np.array(log_times, dtype=np.int64)}
    table.update({
        name: _column([row.get(name) for row in rows],
                      name in number_fields or name.startswith(number_maps))
        for name in names
    })
    if "seq" in table and table["seq"].dtype == np.int64:
        order = np.argsort(table["seq"], kind="stable")
        table = {name: column[order] for name, column in table.items()}
    return table
