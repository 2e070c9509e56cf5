"""drivers.bustime: a frame's bits and time on the wire, against an independent count.

The reference here builds each frame as a string of '0'/'1' with format(), computes the CRC
as the remainder of a polynomial division of big integers and stuffs with a regular
expression: no code shared with the module under test.
"""

from __future__ import annotations

import re

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import protocol
from drivers.backends.cia402 import codec as cia402
from drivers.bustime import (
    FD_LENGTHS,
    classic_bit_count,
    frame_bit_string,
    frame_bits,
    frame_bits_of,
    max_stuff_bits,
    stuffing_extremes,
    unstuffed_stuffable_bits,
)

POLY15 = (1 << 15) | 0x4599


def ref_crc15(bits: str) -> str:
    """CRC-15 as the remainder of bits·x^15 divided by the generator (init 0)."""
    value = int(bits, 2) << 15 if bits else 0
    width = value.bit_length()
    while width > 15:
        value ^= POLY15 << (width - 16)
        width = value.bit_length()
    return format(value, "015b")


def ref_stuff(bits: str, at_end: bool = True) -> tuple[str, int]:
    """Stuff with a regex: each run of five equal bits is followed by its complement, which
    begins the next run."""
    out, buf, count = "", bits, 0
    while (m := re.search(r"0{5}|1{5}", buf)) is not None:
        if m.end() == len(buf) and not at_end:
            break
        out += buf[:m.end()]
        buf = ("1" if buf[m.end() - 1] == "0" else "0") + buf[m.end():]
        count += 1
    return out + buf, count


def ref_classic(can_id: int, data: bytes, extended: bool = False, remote: bool = False,
                dlc: int | None = None) -> tuple[int, int]:
    """(total bits incl. intermission, stuff bits) of a classic frame, built literally."""
    n = len(data) if dlc is None else dlc
    if extended:
        arb = "0" + format(can_id >> 18, "011b") + "11" + format(can_id & 0x3FFFF, "018b")
        ctrl = ("1" if remote else "0") + "00" + format(n, "04b")
    else:
        arb = "0" + format(can_id, "011b")
        ctrl = ("1" if remote else "0") + "00" + format(n, "04b")
    body = arb + ctrl + "".join(format(b, "08b") for b in data)
    stuffed, count = ref_stuff(body + ref_crc15(body))
    return len(stuffed) + 1 + 2 + 7 + 3, count


def ref_fd(can_id: int, data: bytes, brs: bool, extended: bool = False
           ) -> tuple[int, int, int]:
    """(nominal bits, data-phase bits, stuff bits) of an FD frame: the CRC field's length
    is fixed (stuff count 4 + CRC 17/21 + one fixed stuff bit per 4 bits), so only the
    dynamic region is built."""
    dlc = FD_LENGTHS.index(len(data))
    if extended:
        arb = "0" + format(can_id >> 18, "011b") + "11" + format(can_id & 0x3FFFF, "018b")
        arb += "010"  # RRS FDF res
    else:
        arb = "0" + format(can_id, "011b") + "0010"  # RRS IDE FDF res
    before_brs = arb + ("1" if brs else "0")
    rest = "0" + format(dlc, "04b") + "".join(format(b, "08b") for b in data)
    stuffed, count = ref_stuff(before_brs + rest, at_end=False)
    head, _ = ref_stuff(before_brs, at_end=False)
    crc_field = 4 + (17 if len(data) <= 16 else 21)
    crc_field += -(-crc_field // 4)  # fixed stuff bits
    dynamic = len(stuffed)
    tail = 1 + 1 + 1 + 7 + 3  # CRC delimiter, ACK slot, ACK delimiter, EOF, intermission
    if not brs:
        return dynamic + crc_field + tail, 0, count
    data_bits = dynamic - len(head) + crc_field + 1
    return len(head) + tail - 1, data_bits, count


# -- published figures ---------------------------------------------------------------------

def test_classic_base_frame_of_8_bytes_is_111_bits_unstuffed_and_at_most_135() -> None:
    assert unstuffed_stuffable_bits(8) + 13 == 111
    assert unstuffed_stuffable_bits(8) + 13 + max_stuff_bits(unstuffed_stuffable_bits(8)) == 135
    assert unstuffed_stuffable_bits(0) + 13 + max_stuff_bits(unstuffed_stuffable_bits(0)) == 55


def test_extended_frame_of_8_bytes_is_131_bits_unstuffed_and_at_most_160() -> None:
    stuffable = unstuffed_stuffable_bits(8, extended=True)
    assert stuffable + 13 == 131
    assert stuffable + 13 + max_stuff_bits(stuffable) == 160


def test_crc_polynomials_give_the_catalogued_check_values() -> None:
    # reveng catalogue: CRC-15/CAN 0x059e, CRC-17/CAN-FD 0x04f03, CRC-21/CAN-FD 0x0ed841
    from drivers.bustime import CRC15, CRC17, CRC21, crc_bits
    bits = [int(b) for c in b"123456789" for b in format(c, "08b")]
    assert crc_bits(bits, CRC15) == 0x059E
    assert crc_bits(bits, CRC17) == 0x04F03
    assert crc_bits(bits, CRC21) == 0x0ED841
    assert format(crc_bits(bits[:40], CRC15), "015b") == ref_crc15("".join(map(str, bits[:40])))


def test_sync_of_the_native_protocol_is_68_bits_with_seq_zero() -> None:
    # the figure of issue 27's arithmetic: SYNC seq 0 on the wire
    assert frame_bits(0x080, b"\x00\x00").bits == 68 == ref_classic(0x080, b"\x00\x00")[0]


# -- the native, ODrive and CiA 402 frame sets, at minimum and maximum stuffing ------------

NATIVE = [(f.name, f.frame_id, f.length) for f in protocol.FRAMES]
#: ODrive CANSimple: (node << 5) | cmd, 8 data bytes (Set_Input_Torque 0x0E, encoder 0x09,
#: heartbeat 0x01) for nodes 0 and 1, and an RTR request of the encoder estimates
ODRIVE = [(f"odrive {node} cmd {cmd:#x}", (node << 5) | cmd, 8)
          for node in (0, 1) for cmd in (0x01, 0x09, 0x0E)]


#: CiA 402 over the CiA 301 pre-defined connection set (drivers.backends.cia402.codec), nodes
#: 1 and 2: NMT, SYNC (without and with its 1-byte counter), EMCY, RPDO1 and TPDO1/TPDO2, the
#: second axis of a dual-axis node (RPDO2, TPDO3, TPDO4), SDO both ways (8 bytes) and the
#: heartbeat (1 byte: the state)
CIA402 = [("cia402 NMT", cia402.NMT_ID, cia402.NMT_COMMAND.size),
          ("cia402 SYNC", cia402.SYNC_ID, 0), ("cia402 SYNC with counter", cia402.SYNC_ID, 1)] + [
    (f"cia402 node {node} {kind}", can_id, length)
    for node in (1, 2)
    for kind, can_id, length in (
        ("EMCY", cia402.emcy_id(node), cia402.EMCY.size),
        *((f"RPDO{axis + 1}", cia402.rpdo_id(cia402.pdo_layout(axis).rpdo, node),
           cia402.RPDO_CYCLIC.size) for axis in (0, 1)),
        *((f"TPDO{n}", cia402.tpdo_id(n, node), struct.size) for axis in (0, 1)
          for n, struct in zip(cia402.pdo_layout(axis).tpdos,
                               (cia402.TPDO_STATUS, cia402.TPDO_MOTION))),
        ("SDO tx", cia402.sdo_tx_id(node), 8), ("SDO rx", cia402.sdo_rx_id(node), 8),
        ("heartbeat", cia402.heartbeat_id(node), 1))]


@pytest.mark.parametrize(("name", "can_id", "length"), NATIVE + ODRIVE + CIA402)
def test_every_frame_kind_at_min_and_max_stuffing_matches_the_literal_count(
        name: str, can_id: int, length: int) -> None:
    low, high = stuffing_extremes(can_id, length, passes=1)
    for data in (low, high, bytes(length), b"\xff" * length):
        bits, stuffing = ref_classic(can_id, data)
        model = frame_bits(can_id, data)
        assert (model.bits, model.stuff_bits) == (bits, stuffing), data.hex()
        assert model.duration_s(1e6) == pytest.approx(bits * 1e-6)
    assert frame_bits(can_id, low).stuff_bits <= frame_bits(can_id, high).stuff_bits
    msg = can.Message(arbitration_id=can_id, data=high, is_extended_id=False)
    assert frame_bits_of(msg) == frame_bits(can_id, high)


def test_odrive_rtr_request_counts_no_data_but_its_dlc() -> None:
    bits, stuffing = ref_classic(0x009, b"", remote=True, dlc=8)
    model = frame_bits(0x009, remote=True, dlc=8)
    assert (model.bits, model.stuff_bits) == (bits, stuffing)
    msg = can.Message(arbitration_id=0x009, is_remote_frame=True, dlc=8, is_extended_id=False)
    assert frame_bits_of(msg) == model


def test_duration_is_bits_over_bitrate_and_delivery_precedes_the_intermission() -> None:
    fb = frame_bits(0x181, bytes(8))
    assert fb.duration_s(1e6) == pytest.approx(fb.bits * 1e-6)
    assert fb.duration_s(500e3) == pytest.approx(fb.bits * 2e-6)
    assert fb.delivery_s(1e6) == pytest.approx((fb.bits - 3) * 1e-6)


# -- CAN FD --------------------------------------------------------------------------------

@pytest.mark.parametrize("length", FD_LENGTHS)
@pytest.mark.parametrize("brs", [False, True])
@pytest.mark.parametrize("extended", [False, True])
def test_fd_frames_match_the_literal_count(length: int, brs: bool, extended: bool) -> None:
    can_id = 0x1ABCDE0F if extended else 0x181
    for data in (bytes(length), b"\xff" * length, b"\x55" * length, bytes(range(length))):
        nominal, data_bits, stuffing = ref_fd(can_id, data, brs, extended)
        model = frame_bits(can_id, data, extended=extended, fd=True, brs=brs)
        assert (model.nominal_bits, model.data_bits, model.stuff_bits) == (
            nominal, data_bits, stuffing), data.hex()
        assert model.fixed_stuff_bits == (6 if length <= 16 else 7)


def test_fd_brs_moves_the_data_phase_to_the_data_rate() -> None:
    data = bytes(range(64))
    slow = frame_bits(0x181, data, fd=True, brs=False)
    fast = frame_bits(0x181, data, fd=True, brs=True)
    assert slow.bits == fast.bits
    assert fast.duration_s(1e6, 5e6) == pytest.approx(
        fast.nominal_bits * 1e-6 + fast.data_bits * 0.2e-6)
    assert fast.duration_s(1e6, 5e6) < slow.duration_s(1e6) / 3


def test_the_bit_string_has_the_counted_length_and_no_six_equal_bits_where_stuffed() -> None:
    bits, fb = frame_bit_string(0x181, bytes(8))
    assert len(bits) == fb.bits
    stuffed_region = "".join(map(str, bits[:fb.bits - 13]))
    assert "000000" not in stuffed_region and "111111" not in stuffed_region


def test_bad_frames_are_refused() -> None:
    with pytest.raises(ValueError, match="11-bit"):
        frame_bits(0x800)
    with pytest.raises(ValueError, match="0..8"):
        frame_bits(0x1, bytes(9))
    with pytest.raises(ValueError, match="FD data length"):
        frame_bits(0x1, bytes(9), fd=True)
    with pytest.raises(ValueError, match="no remote"):
        frame_bits(0x1, fd=True, remote=True)


# -- properties ----------------------------------------------------------------------------

@settings(max_examples=300, deadline=None)
@given(extended=st.booleans(), data=st.binary(max_size=8), can_id=st.integers(0, (1 << 29) - 1))
def test_classic_bits_lie_between_unstuffed_and_worst_case(extended: bool, data: bytes,
                                                          can_id: int) -> None:
    can_id = can_id if extended else can_id & 0x7FF
    fb = frame_bits(can_id, data, extended=extended)
    stuffable = unstuffed_stuffable_bits(len(data), extended=extended)
    assert stuffable + 13 <= fb.bits <= stuffable + 13 + max_stuff_bits(stuffable)
    assert (fb.bits, fb.stuff_bits) == ref_classic(can_id, data, extended)


@settings(max_examples=200, deadline=None)
@given(length=st.sampled_from(FD_LENGTHS), seed=st.binary(min_size=64, max_size=64),
       brs=st.booleans(), can_id=st.integers(0, 0x7FF))
def test_fd_bits_lie_between_unstuffed_and_worst_case(length: int, seed: bytes, brs: bool,
                                                     can_id: int) -> None:
    data = seed[:length]
    fb = frame_bits(can_id, data, fd=True, brs=brs)
    stuffable = unstuffed_stuffable_bits(length, fd=True)
    fixed = 4 + (17 if length <= 16 else 21)
    fixed += -(-fixed // 4)
    low = stuffable + fixed + 13
    assert low <= fb.bits <= low + max_stuff_bits(stuffable)
    assert (fb.data_bits == 0) == (not brs)
    assert (fb.nominal_bits, fb.data_bits, fb.stuff_bits) == ref_fd(can_id, data, brs)


@settings(max_examples=300, deadline=None)
@given(fd=st.booleans(), extended=st.booleans(), brs=st.booleans(),
       can_id=st.integers(0, (1 << 29) - 1), seed=st.binary(min_size=64, max_size=64),
       length=st.sampled_from(FD_LENGTHS), fill=st.sampled_from([None, 0x00, 0xFF, 0x0F]))
def test_the_fast_count_is_the_length_of_the_bit_string(fd: bool, extended: bool, brs: bool,
                                                        can_id: int, seed: bytes, length: int,
                                                        fill: int | None) -> None:
    can_id = can_id if extended else can_id & 0x7FF
    length = length if fd else min(length, 8)
    data = seed[:length] if fill is None else bytes([fill]) * length
    brs = brs and fd
    assert frame_bits(can_id, data, extended=extended, fd=fd, brs=brs) == frame_bit_string(
        can_id, data, extended=extended, fd=fd, brs=brs)[1]


@settings(max_examples=400, deadline=None)
@given(extended=st.booleans(), remote=st.booleans(), data=st.binary(max_size=8),
       can_id=st.integers(0, (1 << 29) - 1), dlc=st.integers(0, 8))
def test_the_table_count_is_the_count_of_the_bits_as_sent(extended: bool, remote: bool,
                                                          data: bytes, can_id: int,
                                                          dlc: int) -> None:
    """classic_bit_count (the real-time model's: 16-bit tables, the head's state kept per
    frame kind) against the frame built bit by bit and stuffed as a list."""
    can_id = can_id if extended else can_id & 0x7FF
    data = b"" if remote else data
    sent, bits = frame_bit_string(can_id, data, extended=extended, remote=remote, dlc=dlc)
    assert classic_bit_count(can_id, bytearray(data), extended=extended, remote=remote,
                             dlc=dlc) == bits.bits == len(sent)


def test_the_table_count_at_each_frame_kinds_stuffing_extremes() -> None:
    for frame in protocol.FRAMES:
        for data in stuffing_extremes(frame.frame_id, frame.length):
            assert classic_bit_count(frame.frame_id, data) == \
                frame_bit_string(frame.frame_id, data)[1].bits, frame.name
