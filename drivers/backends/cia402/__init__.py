"""The ``cia402`` drive back-end: CiA 402 servo drives on CANopen, cyclic synchronous torque.

============================  ===============================================================
module                        job
============================  ===============================================================
:mod:`.objects`               the CiA 402 profile: object indices, the state machine, the
                              statusword and controlword, the EMCY error codes
:mod:`.codec`                 the fast path's frames: CiA 301 ids, the PDO layout, ``struct``
                              codecs
``cia402.eds``                the emulated drive's electronic data sheet (the default EDS)
:mod:`.settings`              :class:`Cia402Settings`, the ``[drives.cia402]`` table
:mod:`.host`                  :class:`Cia402Drives`, the host side (a ``MotorDriver``): NMT
                              master, SDO set-up with ``canopen``, SYNC producer
:mod:`.emulator`              an emulated CiA 402 drive, time-stepped, without a bus
:mod:`.plant`                 the plant's CiA 402 personality: ``canopen.LocalNode`` drives
                              answering SYNC
============================  ===============================================================

docs/cia402.md: objects and units of real drives (Maxon EPOS4, Nanotec PD4-E), the
command line and a bring-up checklist.
"""

from drivers.backends.cia402.host import Cia402Drives
from drivers.backends.cia402.settings import Cia402Settings

__all__ = ["Cia402Drives", "Cia402Settings"]
