"""A CAN frame's time on the wire, from its real bits (ISO 11898-1:2015).

:func:`frame_bits` builds the frame's bit sequence as a transmitter sends it and counts it:

* **Classic CAN** (base 11-bit or extended 29-bit identifier, data or remote frame, DLC
  0-8): SOF, arbitration field (identifier, SRR and IDE for extended, RTR), control field
  (IDE or r1, r0, DLC), data, CRC-15. Bit stuffing (a complementary bit after five equal
  bits; a stuff bit starts the next run) is applied to that sequence, SOF through the CRC
  sequence, as it really is: the CRC is computed over the frame's own bits. Then CRC
  delimiter, ACK slot, ACK delimiter, 7 bits of EOF and 3 of intermission, unstuffed.
* **CAN FD** (FDF recessive; no remote frames; lengths 0-8, 12, 16, 20, 24, 32, 48, 64):
  SOF, arbitration field (RRS for RTR), control field (IDE, FDF, res, BRS, ESI, DLC),
  data, dynamically stuffed SOF through the last data bit; then the CRC field with fixed
  stuff bits: a fixed stuff bit (the complement of the bit before it) ahead of the
  stuff count and after every four bits, the stuff count being the number of dynamic stuff
  bits modulo 8, Gray-coded in 3 bits plus an even-parity bit, followed by CRC-17 (up to
  16 data bytes) or CRC-21 (above). The CRC field has a fixed length, so the CRC's value
  does not change the count; it is computed nonetheless (ISO's init, over the stuffed bits
  and the stuff count) so that :func:`frame_bit_string` is the frame as sent. A stuff
  condition at the very end of the data field gets no dynamic stuff bit: the first fixed
  stuff bit, the complement of the last data bit, follows it anyway.

**Where the data phase begins and ends (bit-rate switching).** The real switch happens at
the sample point of the BRS bit and at the sample point of the CRC delimiter. Here the BRS
bit counts at the nominal rate and the CRC delimiter at the data rate: with the sample
points at the same fraction ``s`` of the nominal and the data bit, the two real bits last
``s·Tn + (1-s)·Td`` and ``s·Td + (1-s)·Tn``, whose sum ``Tn + Td`` is exactly what the
convention counts. So the data phase is ESI through the CRC delimiter; everything else
(SOF through BRS, ACK, EOF, intermission) is at the nominal rate. Without BRS all of an FD
frame is at the nominal rate.

A frame is *delivered* at the end of its last EOF bit (receivers accept one bit earlier,
the transmitter then; one bit is ignored here, as a transmitter's confirmation and the
receivers' are taken as the same instant); the wire stays busy for the 3 bits of
intermission after it, which :attr:`FrameBits.bits` includes and the bus load counts.
"""

from __future__ import annotations

import array
import functools
import struct
from collections.abc import Sequence
from dataclasses import dataclass

import can

__all__ = [
    "DEFAULT_BITRATE",
    "FD_LENGTHS",
    "FrameBits",
    "classic_bit_count",
    "crc_bits",
    "frame_bit_string",
    "frame_bits",
    "frame_bits_of",
    "max_stuff_bits",
    "stuff",
    "stuffing_extremes",
    "unstuffed_stuffable_bits",
]

#: bit rate when ``-b/--bitrate`` is not given [bit/s]
DEFAULT_BITRATE = 1_000_000
#: the data lengths an FD frame can have [bytes], by DLC code 0..15
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
#: CRC generator polynomials (without the leading term) and widths (ISO 11898-1)
CRC15 = (0x4599, 15)
CRC17 = (0x1685B, 17)
CRC21 = (0x102899, 21)
#: bits after the CRC sequence: CRC delimiter, ACK slot, ACK delimiter, EOF
_TAIL_BITS = 1 + 1 + 1 + 7
#: interframe space between two frames on a busy bus [bits]
INTERMISSION_BITS = 3
#: 3-bit Gray code of the stuff count modulo 8 (ISO 11898-1:2015, table 6)
_GRAY = (0b000, 0b001, 0b011, 0b010, 0b110, 0b111, 0b101, 0b100)


@dataclass(frozen=True, slots=True)
class FrameBits:
    """The bits of one frame on the wire, and its duration at given rates.

    ``bits`` = ``nominal_bits`` + ``data_bits``, intermission included.
    """

    #: bits at the nominal (arbitration) rate, intermission included
    nominal_bits: int
    #: bits at the data rate (FD with BRS: ESI through the CRC delimiter; else 0)
    data_bits: int
    #: dynamic stuff bits (SOF through CRC sequence; FD: through the data field)
    stuff_bits: int
    #: FD: fixed stuff bits of the CRC field (0 for classic CAN)
    fixed_stuff_bits: int

    @property
    def bits(self) -> int:
        """All bits, intermission included."""
        return self.nominal_bits + self.data_bits

    def duration_s(self, bitrate: float, data_bitrate: float | None = None) -> float:
        """Time on the wire [s], intermission included, at ``bitrate`` (nominal) and
        ``data_bitrate`` [bit/s] (FD data phase; default: the nominal rate)."""
        return self.nominal_bits / bitrate + self.data_bits / (data_bitrate or bitrate)

    def delivery_s(self, bitrate: float, data_bitrate: float | None = None) -> float:
        """Time from the first bit (SOF) to the end of the last EOF bit [s]: when the frame
        is delivered; the intermission follows."""
        return self.duration_s(bitrate, data_bitrate) - INTERMISSION_BITS / bitrate


def _int_bits(value: int, width: int) -> list[int]:
    """``value`` as ``width`` bits, most significant first (CAN sends MSB first)."""
    return [(value >> (width - 1 - i)) & 1 for i in range(width)]


def crc_bits(bits: Sequence[int], poly_width: tuple[int, int], init: int = 0) -> int:
    """The CAN CRC of ``bits`` (ISO 11898-1's shift register), ``poly_width`` =
    (generator polynomial without its top term, width)."""
    poly, width = poly_width
    top = 1 << (width - 1)
    mask = (1 << width) - 1
    crc = init
    for bit in bits:
        feedback = bit ^ (1 if crc & top else 0)
        crc = (crc << 1) & mask
        if feedback:
            crc ^= poly
    return crc


def stuff(bits: Sequence[int], *, stuff_at_end: bool = True) -> tuple[list[int], int]:
    """Apply CAN bit stuffing: after five equal bits, a complementary one, which counts
    as the first of the next run. Return the stuffed bits and the stuff bits inserted.

    :param stuff_at_end: whether a stuff condition after the last bit inserts a bit (classic:
        yes, the CRC sequence is stuffed through its last bit; FD's data field: no, the
        fixed stuff bit follows)
    """
    out: list[int] = []
    count = 0
    run = 0
    last = -1
    n = len(bits)
    for i, bit in enumerate(bits):
        out.append(bit)
        run = run + 1 if bit == last else 1
        last = bit
        if run == 5 and (stuff_at_end or i < n - 1):
            out.append(1 - bit)
            count += 1
            last, run = 1 - bit, 1
    return out, count


def _dlc_code(length: int, fd: bool) -> int:
    if not fd:
        if not 0 <= length <= 8:
            raise ValueError(f"Expected 0..8 data bytes in a classic CAN frame, but got {length}")
        return length
    if length not in FD_LENGTHS:
        raise ValueError(f"Expected an FD data length in {FD_LENGTHS}, but got {length}")
    return FD_LENGTHS.index(length)


def _head(arbitration_id: int, extended: bool, remote: bool, fd: bool, brs: bool, esi: bool,
          dlc: int) -> list[int]:
    """SOF, arbitration and control fields (unstuffed)."""
    if extended:
        if not 0 <= arbitration_id < 1 << 29:
            raise ValueError(f"Expected a 29-bit identifier, but got {arbitration_id:#x}")
        bits = [0, *_int_bits(arbitration_id >> 18, 11), 1, 1,
                *_int_bits(arbitration_id & 0x3FFFF, 18)]
        if fd:  # RRS, FDF, res
            bits += [0, 1, 0]
        else:  # RTR, r1, r0
            bits += [1 if remote else 0, 0, 0]
    else:
        if not 0 <= arbitration_id < 1 << 11:
            raise ValueError(f"Expected an 11-bit identifier, but got {arbitration_id:#x}")
        bits = [0, *_int_bits(arbitration_id, 11)]
        if fd:  # RRS, IDE, FDF, res
            bits += [0, 0, 1, 0]
        else:  # RTR, IDE, r0
            bits += [1 if remote else 0, 0, 0]
    if fd:
        bits += [1 if brs else 0, 1 if esi else 0]
    return bits + _int_bits(dlc, 4)


def frame_bit_string(arbitration_id: int, data: bytes = b"", *, extended: bool = False,
                     remote: bool = False, dlc: int | None = None, fd: bool = False,
                     brs: bool = False, esi: bool = False) -> tuple[list[int], FrameBits]:
    """The frame's bits as sent (stuff bits included, intermission too) and their count.

    :param dlc: classic remote frames: the requested length (0..8); else ``len(data)``
    :raises ValueError: for an identifier wider than its format, a length the format cannot
        carry, data in a remote frame, or a remote FD frame
    """
    if remote and fd:
        raise ValueError("CAN FD has no remote frames")
    if remote and data:
        raise ValueError("a remote frame carries no data")
    length = len(data) if not remote else (0 if dlc is None else dlc)
    code = _dlc_code(length, fd)
    head = _head(arbitration_id, extended, remote, fd, brs, esi, code)
    body = head + [b for byte in (b"" if remote else data) for b in _int_bits(byte, 8)]
    if not fd:
        sent, count = stuff(body + _int_bits(crc_bits(body, CRC15), 15))
        sent += [1] * _TAIL_BITS + [1] * INTERMISSION_BITS
        return sent, FrameBits(len(sent), 0, count, 0)
    stuffed, count = stuff(body, stuff_at_end=False)
    gray = _GRAY[count % 8]
    stuff_count = [*_int_bits(gray, 3), gray.bit_count() & 1]
    poly = CRC17 if length <= 16 else CRC21
    crc = crc_bits(stuffed + stuff_count, poly, init=1 << (poly[1] - 1))
    field = stuff_count + _int_bits(crc, poly[1])
    crc_field: list[int] = []
    previous = stuffed[-1]
    for i, bit in enumerate(field):
        if i % 4 == 0:  # a fixed stuff bit ahead of every 4 bits, the first one too
            crc_field.append(1 - previous)
        crc_field.append(bit)
        previous = bit
    fixed = len(crc_field) - len(field)
    sent = stuffed + crc_field + [1] * _TAIL_BITS + [1] * INTERMISSION_BITS
    if not brs:
        return sent, FrameBits(len(sent), 0, count, fixed)
    # data phase: ESI (the bit after BRS) through the CRC delimiter; see the module docstring
    # stuffing is prefix-wise, so the stuffed prefix through BRS ends where BRS is sent (a
    # stuff bit right after BRS falls after its sample point: the data phase)
    through_brs = len(stuff(head[:len(head) - 4 - 1], stuff_at_end=False)[0])
    data_bits = len(stuffed) - through_brs + len(crc_field) + 1
    return sent, FrameBits(len(sent) - data_bits, data_bits, count, fixed)


def frame_bits(arbitration_id: int, data: bytes = b"", *, extended: bool = False,
               remote: bool = False, dlc: int | None = None, fd: bool = False,
               brs: bool = False, esi: bool = False) -> FrameBits:
    """The bits of a frame on the wire: the count of :func:`frame_bit_string`, made fast.

    Classic frames from integers (:func:`classic_bit_count`: the CRC-15 and the stuff bits
    from tables); FD frames built as a string of '0'/'1', the stuff bits found by string
    search (:func:`_stuff_count`). Both many times faster than building the stuffed bits as
    a list, which matters at the control rate: the real-time model counts every frame a
    node sends. Counts are cached.
    """
    if remote and fd:
        raise ValueError("CAN FD has no remote frames")
    if remote and data:
        raise ValueError("a remote frame carries no data")
    key = (arbitration_id, bytes(data), extended, remote, dlc, fd, brs, esi)
    cached = _BITS_CACHE.get(key)
    if cached is not None:
        return cached
    length = len(data) if not remote else (0 if dlc is None else dlc)
    code = _dlc_code(length, fd)
    tail = _TAIL_BITS + INTERMISSION_BITS
    if not fd:
        total = classic_bit_count(arbitration_id, b"" if remote else data, extended=extended,
                                  remote=remote, dlc=code)
        unstuffed = unstuffed_stuffable_bits(0 if remote else length, extended=extended) + tail
        bits = FrameBits(total, 0, total - unstuffed, 0)
    else:
        head = "".join(map(str, _head(arbitration_id, extended, remote, fd, brs, esi, code)))
        body = head + (format(int.from_bytes(data, "big"), f"0{8 * len(data)}b")
                       if data else "")
        count = _stuff_count(body, at_end=False)
        field = 4 + (CRC17 if length <= 16 else CRC21)[1]
        fixed = -(-field // 4)
        total = len(body) + count + field + fixed + tail
        if not brs:
            bits = FrameBits(total, 0, count, fixed)
        else:
            prefix = head[:len(head) - 4 - 1]  # SOF through BRS
            through_brs = len(prefix) + _stuff_count(prefix, at_end=False)
            data_bits = len(body) + count - through_brs + field + fixed + 1
            bits = FrameBits(total - data_bits, data_bits, count, fixed)
    if len(_BITS_CACHE) >= _BITS_CACHE_SIZE:
        _BITS_CACHE.clear()
    _BITS_CACHE[key] = bits
    return bits


def _stuff_tables() -> tuple[tuple[int, ...], tuple[tuple[int, ...], ...]]:
    """Bit stuffing (:func:`stuff`, stuffing at the end) as a state machine run a byte at a
    time. State 0: before the first bit; 1 + 4·bit + (run − 1): after a run of 1..4 equal
    bits (a stuff bit starts a run of one). ``table[state << 8 | byte]``: the stuff bits
    inserted << 4 | the next state. ``part[r][state << r | bits]``: the same for ``r``
    bits (0..8)."""
    def run(state: int, value: int, width: int) -> int:
        inserted = 0
        for i in range(width - 1, -1, -1):
            bit = (value >> i) & 1
            if state and (state - 1) >> 2 == bit:
                length = ((state - 1) & 3) + 2
                if length == 5:
                    inserted += 1
                    state = 1 + 4 * (1 - bit)  # the stuff bit, a run of one
                else:
                    state = 1 + 4 * bit + length - 1
            else:
                state = 1 + 4 * bit
        return inserted << 4 | state
    part = tuple(tuple(run(state, value, r) for state in range(9) for value in range(1 << r))
                 for r in range(9))
    return part[8], part


_STUFF, _STUFF_PART = _stuff_tables()
_CRC15_BYTES: tuple[int, ...] = ()


@functools.cache
def _wide_tables() -> tuple[array.array, bytes, tuple[struct.Struct, ...]]:
    """16-bit steps for :func:`classic_bit_count`, composed from the 8-bit ones: the CRC-15
    register after 16 bits (``crc[(register << 1) ^ word]``: the register, one bit narrower
    than the word, top-aligned on it), the stuffing (``stuff[state << 16 | word]``), and the
    big-endian words (and last odd byte) of each data length 0..8."""
    import numpy as np

    words = np.arange(1 << 16)
    high, low = words >> 8, words & 0xFF
    byte_crc = np.array(_crc_table_of(CRC15))
    first = byte_crc[high]
    crc = ((first << 8) & 0x7FFF) ^ byte_crc[((first >> 7) ^ low) & 0xFF]
    byte_stuff = np.array(_STUFF).reshape(9, 256)
    step = byte_stuff[:, high]  # (9 states, words)
    then = byte_stuff[step & 15, low]
    stuffed = ((step >> 4) + (then >> 4)) << 4 | (then & 15)
    layouts = tuple(struct.Struct(">" + "H" * (n // 2) + "B" * (n % 2)) for n in range(9))
    return (array.array("H", crc.astype(np.uint16).tobytes()),
            stuffed.astype(np.uint8).tobytes(), layouts)


#: :func:`_head_state` by (id, extended, remote, length)
_HEADS: dict[tuple[int, bool, bool, int], tuple[int, int, int, int, struct.Struct | None]] = {}
#: :func:`_wide_tables`' CRC and stuffing steps, once built
_CRC16 = array.array("H")
_STUFF16 = b""


def classic_bit_count(arbitration_id: int, data: bytes | bytearray = b"", *,
                      extended: bool = False, remote: bool = False, dlc: int | None = None
                      ) -> int:
    """A classic frame's bits on the wire, intermission included: :func:`frame_bits`'s
    ``bits`` for it, uncached and without the :class:`FrameBits`. For the real-time model,
    which counts every frame a node sends: the state after SOF through DLC is kept per
    frame kind, the data and the CRC go through 16-bit tables (built at the first call).

    :raises ValueError: as :func:`frame_bits`
    """
    global _CRC15_BYTES, _CRC16, _STUFF16
    if remote and data:
        raise ValueError("a remote frame carries no data")
    length = len(data) if not remote else (0 if dlc is None else dlc)
    head = _HEADS.get((arbitration_id, extended, remote, length))
    if head is None:
        head = _head_state(arbitration_id, extended, remote, length)
        _CRC15_BYTES = _crc_table_of(CRC15)
        _CRC16, _STUFF16, _ = _wide_tables()
    crc, state, inserted, bits, layout = head
    if layout is not None:
        crc_table, stuff_table = _CRC16, _STUFF16
        words = layout.unpack(data)
        for word in words[:length // 2]:
            crc = crc_table[(crc << 1) ^ word]
            entry = stuff_table[state << 16 | word]
            inserted += entry >> 4
            state = entry & 15
        if length % 2:
            byte = words[-1]
            crc = ((crc << 8) & 0x7FFF) ^ _CRC15_BYTES[((crc >> 7) ^ byte) & 0xFF]
            entry = _STUFF[state << 8 | byte]
            inserted += entry >> 4
            state = entry & 15
    entry = _STUFF[state << 8 | crc >> 7]
    return bits + inserted + (entry >> 4) + (
        _STUFF_PART[7][(entry & 15) << 7 | (crc & 0x7F)] >> 4)


def _head_state(arbitration_id: int, extended: bool, remote: bool, length: int
                ) -> tuple[int, int, int, int, struct.Struct | None]:
    """:data:`_HEADS`' entry of a frame kind: the CRC-15 register, stuffing state and stuff
    bits after SOF through DLC, the frame's bits without the other stuff bits, and the
    layout of its data's words (None: no data)."""
    bits = _head(arbitration_id, extended, remote, False, False, False,
                 _dlc_code(length, False))
    state = inserted = 0
    for bit in bits:
        entry = _STUFF_PART[1][state << 1 | bit]
        inserted += entry >> 4
        state = entry & 15
    data = 0 if remote else length
    if len(_HEADS) >= _BITS_CACHE_SIZE:
        _HEADS.clear()
    head = _HEADS[(arbitration_id, extended, remote, length)] = (
        crc_bits(bits, CRC15), state, inserted,
        len(bits) + 8 * data + 15 + _TAIL_BITS + INTERMISSION_BITS,
        _wide_tables()[2][data] if data else None)
    return head


#: recent frames' counts (heartbeats, NMT and many sensor frames repeat)
_BITS_CACHE: dict[tuple[object, ...], FrameBits] = {}
_BITS_CACHE_SIZE = 4096


def _stuff_count(bits: str, *, at_end: bool) -> int:
    """Stuff bits the sequence ``bits`` ('0'/'1') needs: each five equal bits found get
    their complement inserted after them, which the search for the next five starts from
    (it counts as the first bit of the next run). ``at_end``: as :func:`stuff`'s
    ``stuff_at_end``."""
    count = pos = 0
    while True:
        zeros, ones = bits.find("00000", pos), bits.find("11111", pos)
        if zeros < 0 and ones < 0:
            return count
        at = ones if zeros < 0 else zeros if ones < 0 else min(zeros, ones)
        end = at + 5
        if end == len(bits) and not at_end:
            return count
        bits = bits[:end] + ("1" if bits[at] == "0" else "0") + bits[end:]
        count += 1
        pos = end


@functools.cache
def _crc_table_of(poly_width: tuple[int, int]) -> tuple[int, ...]:
    poly, width = poly_width
    top, mask = 1 << (width - 1), (1 << width) - 1
    table = []
    for byte in range(256):
        crc = byte << (width - 8)
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & mask if crc & top else (crc << 1) & mask
        table.append(crc)
    return tuple(table)


def frame_bits_of(msg: can.Message) -> FrameBits:
    """The bits on the wire of the python-can message ``msg``."""
    return frame_bits(msg.arbitration_id, bytes(msg.data) if not msg.is_remote_frame else b"",
                      extended=msg.is_extended_id, remote=msg.is_remote_frame, dlc=msg.dlc,
                      fd=msg.is_fd, brs=msg.bitrate_switch, esi=msg.error_state_indicator)


def unstuffed_stuffable_bits(length: int, *, extended: bool = False, fd: bool = False) -> int:
    """Bits of the stuffed region before stuffing: SOF through the CRC sequence (classic) or
    SOF through the data field (FD)."""
    head = (1 + 11 + 3 if not extended else 1 + 11 + 2 + 18 + 3) + (3 if fd else 0) + 4
    return head + 8 * length + (0 if fd else 15)


def max_stuff_bits(stuffable: int) -> int:
    """The most stuff bits ``stuffable`` bits can need: one after the first five, then one
    after every four (the stuff bit starts the next run)."""
    return 0 if stuffable < 5 else (stuffable - 1) // 4


def stuffing_extremes(arbitration_id: int, length: int, *, extended: bool = False,
                      fd: bool = False, brs: bool = False, passes: int = 2
                      ) -> tuple[bytes, bytes]:
    """Payloads of ``length`` bytes that give (about) the fewest and the most stuff bits.

    A deterministic search, not an exhaustive one (2^(8·length) payloads): the best of the
    256 one-byte-repeated payloads, then ``passes`` rounds of trying every value of each
    byte in turn with the others held. The CRC depends on every bit, so the extremes are
    those of the real frame, CRC included.
    """
    def stuffing(data: bytes) -> int:
        return frame_bits(arbitration_id, data, extended=extended, fd=fd, brs=brs).stuff_bits

    found = []
    for sign in (1, -1):  # fewest, most
        best = min((bytes([v]) * length for v in range(256)),
                   key=lambda d: (sign * stuffing(d), d))
        for _ in range(passes if length else 0):
            for i in range(length):
                best = min((best[:i] + bytes([v]) + best[i + 1:] for v in range(256)),
                           key=lambda d: (sign * stuffing(d), d))
        found.append(best)
    return found[0], found[1]
