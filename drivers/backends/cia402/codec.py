"""The CANopen frames of the ``cia402`` back-end's fast path: identifiers, PDO layouts and
their ``struct`` codecs.

The identifiers are CiA 301's pre-defined connection set (11-bit, node ids 1..127):
NMT 0x000, SYNC 0x080 (no counter, DLC 0), EMCY 0x080 + node, TPDO1-4 0x180/0x280/0x380/
0x480 + node, RPDO1-4 0x200/0x300/0x400/0x500 + node, SDO 0x580/0x600 + node, heartbeat
0x700 + node. Data are little-endian.

The cyclic PDO layout (:func:`pdo_layout`) is the one place both sides take it from: the
host configures it by SDO at start-up, and it is the default mapping of the emulated drive
(``cia402.eds``). Per axis of a node (axis B's objects at + 0x800):

====  ======  ===============================================  ==========================
axis  PDO     mapped objects                                   struct
====  ======  ===============================================  ==========================
A     RPDO1   0x6040 controlword u16, 0x6071 target torque i16  :data:`RPDO_CYCLIC`
A     TPDO1   0x6041 statusword u16, 0x6077 torque actual i16   :data:`TPDO_STATUS`
A     TPDO2   0x6064 position actual i32, 0x606C velocity i32   :data:`TPDO_MOTION`
B     RPDO2   0x6840, 0x6871                                    :data:`RPDO_CYCLIC`
B     TPDO3   0x6841, 0x6877                                    :data:`TPDO_STATUS`
B     TPDO4   0x6864, 0x686C                                    :data:`TPDO_MOTION`
====  ======  ===============================================  ==========================

Torques are per mille of 0x6076 (motor rated torque), positions encoder increments,
velocities increments per second (:mod:`drivers.backends.cia402.objects`).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from drivers.backends.cia402.objects import (
    CONTROLWORD,
    POSITION_ACTUAL_VALUE,
    STATUSWORD,
    TARGET_TORQUE,
    TORQUE_ACTUAL_VALUE,
    VELOCITY_ACTUAL_VALUE,
    axis_index,
)

NMT_ID = 0x000
SYNC_ID = 0x080
#: node ids of the pre-defined connection set
NODE_IDS = range(1, 128)

RPDO_CYCLIC = struct.Struct("<Hh")
"""RPDO of an axis: controlword, target torque [per mille of rated torque]."""
TPDO_STATUS = struct.Struct("<Hh")
"""First TPDO of an axis: statusword, torque actual value [per mille of rated torque]."""
TPDO_MOTION = struct.Struct("<ii")
"""Second TPDO of an axis: position actual [increments], velocity actual [increments/s]."""
NMT_COMMAND = struct.Struct("<BB")
"""NMT: command specifier, node id (0: all nodes)."""
EMCY = struct.Struct("<HB5s")
"""EMCY: error code, error register (0x1001), manufacturer-specific bytes."""

_PDO_BASES = (0x180, 0x280, 0x380, 0x480)


def _check(n: int, node: int) -> None:
    if n not in (1, 2, 3, 4):
        raise ValueError(f"Expected PDO number 1..4, but got {n!r}")
    _check_node(node)


def _check_node(node: int) -> None:
    if node not in NODE_IDS:
        raise ValueError(f"Expected node id 1..127, but got {node!r}")


def tpdo_id(n: int, node: int) -> int:
    """COB-ID of TPDO ``n`` (1..4) of ``node`` (1..127): 0x180 + 0x100 (n - 1) + node.

    :raises ValueError: for a PDO number or node id out of range
    """
    _check(n, node)
    return _PDO_BASES[n - 1] + node


def rpdo_id(n: int, node: int) -> int:
    """COB-ID of RPDO ``n`` (1..4) of ``node`` (1..127): 0x200 + 0x100 (n - 1) + node.

    :raises ValueError: for a PDO number or node id out of range
    """
    _check(n, node)
    return _PDO_BASES[n - 1] + 0x80 + node


def emcy_id(node: int) -> int:
    """COB-ID of ``node``'s EMCY: 0x080 + node."""
    _check_node(node)
    return 0x080 + node


def heartbeat_id(node: int) -> int:
    """COB-ID of ``node``'s heartbeat (and boot-up): 0x700 + node."""
    _check_node(node)
    return 0x700 + node


def sdo_rx_id(node: int) -> int:
    """COB-ID of SDO requests to ``node`` (client to server): 0x600 + node."""
    _check_node(node)
    return 0x600 + node


def sdo_tx_id(node: int) -> int:
    """COB-ID of ``node``'s SDO responses (server to client): 0x580 + node."""
    _check_node(node)
    return 0x580 + node


@dataclass(frozen=True)
class Mapped:
    """One PDO mapping entry: object ``index``:``subindex``, ``bits`` long."""

    index: int
    subindex: int
    bits: int

    @property
    def entry(self) -> int:
        """The mapping entry's UNSIGNED32 (index << 16 | subindex << 8 | bits)."""
        return self.index << 16 | self.subindex << 8 | self.bits

    @classmethod
    def of_entry(cls, entry: int) -> Mapped:
        """The entry a mapping UNSIGNED32 describes."""
        return cls(entry >> 16 & 0xFFFF, entry >> 8 & 0xFF, entry & 0xFF)


@dataclass(frozen=True)
class PdoLayout:
    """The cyclic PDOs of one axis of a node (see the module docstring).

    :param rpdo: the RPDO number (1..4) carrying :attr:`rpdo_objects`
    :param tpdos: the TPDO numbers of the status and the motion PDO
    :param rpdo_objects: controlword, target torque
    :param tpdo_objects: (statusword, torque actual), (position actual, velocity actual)
    """

    rpdo: int
    tpdos: tuple[int, int]
    rpdo_objects: tuple[Mapped, ...]
    tpdo_objects: tuple[tuple[Mapped, ...], tuple[Mapped, ...]]


def pdo_layout(axis: int) -> PdoLayout:
    """The cyclic PDO layout of ``axis`` (0: A, 1: B) of a node.

    :raises ValueError: for an axis other than 0 or 1
    """
    def mapped(index: int, bits: int) -> Mapped:
        return Mapped(axis_index(index, axis), 0, bits)

    return PdoLayout(
        rpdo=1 + axis, tpdos=(1 + 2 * axis, 2 + 2 * axis),
        rpdo_objects=(mapped(CONTROLWORD, 16), mapped(TARGET_TORQUE, 16)),
        tpdo_objects=((mapped(STATUSWORD, 16), mapped(TORQUE_ACTUAL_VALUE, 16)),
                      (mapped(POSITION_ACTUAL_VALUE, 32), mapped(VELOCITY_ACTUAL_VALUE, 32))))
