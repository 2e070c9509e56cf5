"""The hot-path codec of the native protocol (:mod:`drivers.protocol`): encode, decode.

Both processes use it at the control rate: :func:`encode`, :func:`encode_saturated`,
:func:`make_message` and :class:`FrameDecoder`. Each frame of :data:`drivers.protocol.FRAMES`
is precompiled into shifts and masks over ``int.from_bytes``; it never calls cantools, and
its errors read as cantools' do. :func:`unwrap_seq` turns a frame's 16-bit ``seq`` into the
monotonic cycle index of the logs.
"""

from __future__ import annotations

import collections
import math
import numbers
from collections.abc import Callable, Iterable, Mapping
from typing import NamedTuple, cast

import can

from drivers.errors import DecodeError, EncodeError
from drivers.protocol import FRAME_BY_NAME, FRAMES, FrameDef

__all__ = [
    "REJECTION_REASONS",
    "FrameDecoder",
    "encode",
    "encode_saturated",
    "make_message",
    "unwrap_seq",
]

#: Every reason :class:`FrameDecoder` counts a rejected frame under, in the order checked.
REJECTION_REASONS: tuple[str, ...] = (
    "error_frame",
    "remote_frame",
    "fd_frame",
    "extended_id",
    "unknown_id",
    "not_accepted",
    "wrong_dlc",
    "out_of_range",
)


class _Field(NamedTuple):
    """A signal compiled for the hot path."""

    name: str
    shift: int
    mask: int
    sign_bit: int  # 0 for unsigned signals
    scale: float
    offset: float
    is_integer: bool
    raw_min: int
    raw_max: int
    low: float  # minimum, less cantools' tolerance of 1e-6 scale steps
    high: float  # maximum, plus the same tolerance
    minimum: float
    maximum: float


#: a frame's generated encoder: the data bytes of valid ``values``, or None for any other
#: input (a missing, unknown, non-numeric or out-of-range value), which :func:`_pack` then
#: handles
_Packer = Callable[[Mapping[str, float | int]], bytes | None]
#: a frame's generated decoder: the physical values of the data word, or None when a raw
#: value is out of its range (which :meth:`FrameDecoder.decode` then rejects)
_Unpacker = Callable[[int], dict[str, float | int] | None]


class _Codec(NamedTuple):
    """A frame compiled for the hot path."""

    frame: FrameDef
    fields: tuple[_Field, ...]
    pack: _Packer
    unpack: _Unpacker


def _compile(frame: FrameDef) -> _Codec:
    """Precompute the shifts, masks and raw bounds of every signal of ``frame``."""
    fields = []
    for s in frame.signals:
        assert s.minimum is not None and s.maximum is not None
        raw_min, raw_max = s.raw_range
        tolerance = s.scale * 1e-6  # as cantools' Message._assert_signal_values_valid
        fields.append(
            _Field(
                name=s.name,
                shift=s.start_bit,
                mask=(1 << s.length) - 1,
                sign_bit=(1 << (s.length - 1)) if s.signed else 0,
                scale=s.scale,
                offset=s.offset,
                is_integer=s.is_integer,
                raw_min=raw_min,
                raw_max=raw_max,
                low=s.minimum - tolerance,
                high=s.maximum + tolerance,
                minimum=s.minimum,
                maximum=s.maximum,
            )
        )
    compiled = tuple(fields)
    return _Codec(frame, compiled, _packer(frame, compiled), _unpacker(compiled))


def _generated(source: str, name: str) -> Callable[..., object]:
    namespace: dict[str, object] = {}
    exec(source, {"round": round}, namespace)  # noqa: S102 - our own source, from FRAMES
    function = namespace[name]
    assert callable(function)
    return function


def _packer(frame: FrameDef, fields: tuple[_Field, ...]) -> _Packer:
    """The valid-input path of :func:`_pack` for ``frame``, unrolled with its constants
    inlined (the same operations on the same values, so the same bytes; a third of the
    cost of the loop over :class:`_Field`)."""
    lines = ["def pack(values):", f"    if len(values) != {len(fields)}:", "        return None",
             "    try:"]
    lines += [f"        v{i} = values[{f.name!r}]" for i, f in enumerate(fields)]
    for i, f in enumerate(fields):
        lines += [f"        if not {f.low!r} <= v{i} <= {f.high!r}:", "            return None",
                  f"        r{i} = round((v{i} - {f.offset!r}) / {f.scale!r})"]
    lines += ["    except (KeyError, TypeError):", "        return None"]
    for i, f in enumerate(fields):
        lines += [f"    if r{i} > {f.raw_max}:", f"        r{i} = {f.raw_max}",
                  f"    elif r{i} < {f.raw_min}:", f"        r{i} = {f.raw_min}"]
    word = " | ".join(f"((r{i} & {f.mask}) << {f.shift})" for i, f in enumerate(fields))
    lines += [f"    return ({word}).to_bytes({frame.length}, 'little')"]
    return cast(_Packer, _generated("\n".join(lines), "pack"))


def _unpacker(fields: tuple[_Field, ...]) -> _Unpacker:
    """The loop of :meth:`FrameDecoder.decode` over the fields, unrolled with the constants
    inlined (the same operations, so the same values); the range check is left out where
    the field's bits cannot hold a value outside it."""
    lines = ["def unpack(word):"]
    for i, f in enumerate(fields):
        lines += [f"    r{i} = (word >> {f.shift}) & {f.mask}"]
        if f.sign_bit:
            lines += [f"    if r{i} & {f.sign_bit}:", f"        r{i} -= {f.mask + 1}"]
        low, high = (-f.sign_bit, f.sign_bit - 1) if f.sign_bit else (0, f.mask)
        if f.raw_min > low or f.raw_max < high:
            lines += [f"    if not {f.raw_min} <= r{i} <= {f.raw_max}:", "        return None"]
    items = ", ".join(f"{f.name!r}: " + (f"r{i}" if f.is_integer
                                          else f"r{i} * {f.scale!r} + {f.offset!r}")
                      for i, f in enumerate(fields))
    lines += [f"    return {{{items}}}"]
    return cast(_Unpacker, _generated("\n".join(lines), "unpack"))


_CODEC_BY_NAME: dict[str, _Codec] = {f.name: _compile(f) for f in FRAMES}
_CODEC_BY_ID: dict[int, _Codec] = {c.frame.frame_id: c for c in _CODEC_BY_NAME.values()}


def _codec(name: str) -> _Codec:
    """Return the compiled frame ``name``; raises EncodeError for an unknown name."""
    try:
        return _CODEC_BY_NAME[name]
    except KeyError:
        raise EncodeError(
            f'Unknown frame "{name}"; expected one of {list(FRAME_BY_NAME)}.'
        ) from None


def _value_error(frame: FrameDef, field: _Field, value: object) -> EncodeError:
    """The cantools-worded error for a value that cannot be encoded."""
    where = f'signal "{field.name}" value'
    if not isinstance(value, numbers.Real):
        return EncodeError(
            f'Expected {where} to be a number in message "{frame.name}", but got {value!r}.'
        )
    if math.isnan(value):
        return EncodeError(
            f'Expected {where} to be a number in message "{frame.name}", but got nan.'
        )
    if value < field.low:
        return EncodeError(
            f"Expected {where} greater than or equal to {field.minimum} in message "
            f'"{frame.name}", but got {value}.'
        )
    return EncodeError(
        f'Expected {where} smaller than or equal to {field.maximum} in message "{frame.name}", '
        f"but got {value}."
    )


def _pack(
    codec: _Codec, values: Mapping[str, float | int], saturate: bool
) -> tuple[bytes, list[str]]:
    """Encode ``values`` into the frame's data bytes; see :func:`encode`."""
    data = codec.pack(values)
    if data is not None:
        return data, []
    frame = codec.frame
    clipped: list[str] = []
    word = 0
    field = None
    try:
        for field in codec.fields:
            value = values[field.name]
            if not field.low <= value <= field.high:
                if not saturate or math.isnan(value):  # NaN cannot be clipped
                    raise _value_error(frame, field, value)
                value = field.minimum if value < field.low else field.maximum
                clipped.append(field.name)
            raw = round((value - field.offset) / field.scale)
            # A value within the tolerance of a range limit that is not a multiple of the
            # scale (heading = pi) rounds one step past it; keep the last valid step.
            if raw > field.raw_max:
                raw = field.raw_max
            elif raw < field.raw_min:
                raw = field.raw_min
            word |= (raw & field.mask) << field.shift
    except KeyError:
        assert field is not None
        raise EncodeError(
            f'The signal "{field.name}" is required for encoding message "{frame.name}".'
        ) from None
    except TypeError:
        assert field is not None
        raise _value_error(frame, field, values[field.name]) from None
    if len(values) != len(codec.fields):
        unknown = sorted(set(values) - {f.name for f in codec.fields})
        raise EncodeError(
            f'The following signals were specified but are not in message "{frame.name}": '
            f"{unknown}."
        )
    return word.to_bytes(frame.length, "little"), clipped


def encode(name: str, values: Mapping[str, float | int]) -> bytes:
    """Encode the physical ``values`` of frame ``name`` into its data bytes.

    Each value is rounded to the nearest raw step. Every signal must be given, and no other.

    Parameters
    ----------
    name
        Frame name, e.g. ``"TORQUE_L"`` (:data:`FRAME_BY_NAME`).
    values
        Physical value per signal name, in the signal's unit (e.g. ``torque`` in N m).

    Returns
    -------
    bytes
        Exactly ``FRAME_BY_NAME[name].length`` bytes.

    Raises
    ------
    drivers.errors.EncodeError
        For an unknown frame, a missing or unknown signal, or a value that is not a number or
        is outside the signal's range, worded like cantools: ``Expected signal "torque" value
        smaller than or equal to 32.767 in message "TORQUE_L", but got 40.0.``
    """
    return _pack(_codec(name), values, saturate=False)[0]


def encode_saturated(name: str, values: Mapping[str, float | int]) -> tuple[bytes, tuple[str, ...]]:
    """Encode like :func:`encode`, but clip out-of-range values to the signal's range.

    Clipping is the caller's policy and must be logged: the names of the clipped signals are
    returned for that.

    Returns
    -------
    tuple
        The data bytes and the names of the signals that were clipped (empty if none).

    Raises
    ------
    drivers.errors.EncodeError
        For an unknown frame, a missing or unknown signal, or a value that is not a number
        (NaN included).
    """
    data, clipped = _pack(_codec(name), values, saturate=True)
    return data, tuple(clipped)


def make_message(name: str, values: Mapping[str, float | int]) -> can.Message:
    """Return frame ``name`` with ``values`` as a classic, 11-bit :class:`can.Message`.

    Raises
    ------
    drivers.errors.EncodeError
        As :func:`encode`.
    """
    codec = _codec(name)
    data = _pack(codec, values, saturate=False)[0]
    return can.Message(
        arbitration_id=codec.frame.frame_id,
        data=data,
        dlc=codec.frame.length,
        is_extended_id=False,
    )


class FrameDecoder:
    """Decode received frames of the native protocol, counting every rejection.

    :meth:`decode` never raises for a bad frame: it returns None and counts the frame once in
    :attr:`rejected` under the first reason that applies, in the order of
    :data:`REJECTION_REASONS`.

    Parameters
    ----------
    accept
        Names of the frames this node consumes (:data:`FRAME_BY_NAME`); None accepts all.

    Raises
    ------
    ValueError
        If ``accept`` names a frame that does not exist.
    """

    def __init__(self, accept: Iterable[str] | None = None) -> None:
        accepted_names = list(FRAME_BY_NAME) if accept is None else list(accept)
        unknown = [name for name in accepted_names if name not in FRAME_BY_NAME]
        if unknown:
            raise ValueError(f"Unknown frame names {unknown}; expected names in FRAME_BY_NAME.")
        self._accept_ids = frozenset(FRAME_BY_NAME[name].frame_id for name in accepted_names)
        #: Rejected frames per reason (keys from :data:`REJECTION_REASONS`).
        self.rejected: collections.Counter[str] = collections.Counter()
        #: Number of frames decoded successfully.
        self.accepted = 0
        #: ``(reason, frame_id, one-line text)`` of the latest rejection, for logging.
        self.last_rejection: tuple[str, int, str] | None = None

    def _reject(self, reason: str, frame_id: int, text: str) -> None:
        self.rejected[reason] += 1
        self.last_rejection = (reason, frame_id, text)

    def decode(self, msg: can.Message) -> tuple[FrameDef, dict[str, float | int]] | None:
        """Return ``(frame, physical values)`` of ``msg``, or None if it is rejected.

        Unscaled signals decode to ``int``, scaled ones to ``float`` in the signal's unit.
        """
        frame_id = msg.arbitration_id
        if msg.is_error_frame:
            self._reject("error_frame", frame_id, f"Error frame (id {frame_id:#x}) ignored.")
            return None
        if msg.is_remote_frame:
            self._reject(
                "remote_frame", frame_id, f"Remote frame {frame_id:#x}: the protocol has none."
            )
            return None
        if msg.is_fd:
            self._reject(
                "fd_frame", frame_id, f"CAN FD frame {frame_id:#x}: the protocol is classic CAN."
            )
            return None
        if msg.is_extended_id:
            self._reject(
                "extended_id", frame_id, f"Extended id {frame_id:#010x}: the protocol uses 11 bits."
            )
            return None
        codec = _CODEC_BY_ID.get(frame_id)
        if codec is None:
            self._reject(
                "unknown_id", frame_id, f"Frame id {frame_id:#05x} is not in the protocol."
            )
            return None
        frame = codec.frame
        if frame_id not in self._accept_ids:
            self._reject(
                "not_accepted",
                frame_id,
                f'Frame "{frame.name}" ({frame_id:#05x}) is not consumed by this node.',
            )
            return None
        data = msg.data
        if len(data) != frame.length or msg.dlc != frame.length:
            self._reject(
                "wrong_dlc",
                frame_id,
                f'Expected {frame.length} data bytes in message "{frame.name}" '
                f"({frame_id:#05x}), but got {len(data)} (dlc {msg.dlc}).",
            )
            return None
        word = int.from_bytes(data, "little")
        decoded = codec.unpack(word)
        if decoded is not None:
            self.accepted += 1
            return frame, decoded
        values: dict[str, float | int] = {}
        for field in codec.fields:
            raw = (word >> field.shift) & field.mask
            if raw & field.sign_bit:
                raw -= field.mask + 1
            if not field.raw_min <= raw <= field.raw_max:
                self._reject("out_of_range", frame_id, _range_text(frame, field, raw))
                return None
            values[field.name] = raw if field.is_integer else raw * field.scale + field.offset
        self.accepted += 1
        return frame, values

    def decode_strict(self, msg: can.Message) -> tuple[FrameDef, dict[str, float | int]]:
        """Like :meth:`decode` (and counted the same), but raise for a rejected frame.

        Raises
        ------
        drivers.errors.DecodeError
            With the one-line text of the rejection.
        """
        decoded = self.decode(msg)
        if decoded is None:
            assert self.last_rejection is not None
            raise DecodeError(self.last_rejection[2])
        return decoded


def _range_text(frame: FrameDef, field: _Field, raw: int) -> str:
    """One-line text for a received raw value outside the signal's range."""
    got = f"{raw}" if field.is_integer else f"{raw * field.scale + field.offset} (raw {raw})"
    if raw < field.raw_min:
        bound = f"greater than or equal to {field.minimum}"
    else:
        bound = f"smaller than or equal to {field.maximum}"
    return f'Expected signal "{field.name}" value {bound} in message "{frame.name}", but got {got}.'


def unwrap_seq(last_unwrapped: int, seq16: int) -> int:
    """Unwrap a 16-bit SYNC sequence to the monotonic cycle index.

    Returns the index congruent to ``seq16`` modulo 65536 nearest to ``last_unwrapped + 1``
    (the index expected next): from ``last_unwrapped - 32767`` to ``last_unwrapped + 32768``.
    Start with ``last_unwrapped = -1`` so that seq 0 maps to index 0.

    Raises
    ------
    ValueError
        If ``seq16`` is not in 0..65535.
    """
    if not 0 <= seq16 <= 0xFFFF:
        raise ValueError(f"Expected a 16-bit seq in 0..65535, but got {seq16}.")
    expected = last_unwrapped + 1
    return expected + ((seq16 - expected + 0x8000) & 0xFFFF) - 0x8000
