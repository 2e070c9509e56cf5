"""The ``cia402`` back-end's settings: the ``[drives.cia402]`` table and ``--drive-kwargs``.

Each field is either what the host writes into the drives at set-up (SDO, docs/cia402.md) or
how it reads what they report (units). The EDS is checked where the back-end is used
(:func:`load_eds`), so that a robot file's ``[drives.cia402]`` table costs nothing to runs
with other drives.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from drivers.errors import ConfigError

if TYPE_CHECKING:
    import canopen

#: the EDS shipped with the back-end, the emulated drive's
SHIPPED_EDS = Path(__file__).with_name("cia402.eds")
#: the layouts: one axis per node, or one dual-axis node (axis B at index + 0x800)
LAYOUTS: tuple[str, ...] = ("single_axis", "dual_axis")
#: units of 0x606C velocity actual value -> (factor, in increments): value × factor is
#: increments per second when ``in increments``, else motor revolutions per second
VELOCITY_UNITS: dict[str, tuple[float, bool]] = {
    "inc/s": (1.0, True),          # CiA 402's default: position units per second
    "rpm": (1.0 / 60.0, False),    # EPOS4, PD4-E factory setting (0x60A9 = 0x00B44700)
    "0.1rpm": (0.1 / 60.0, False),   # 0x60A9 = 0xFFB44700
    "0.01rpm": (0.01 / 60.0, False),  # 0x60A9 = 0xFEB44700
    "0.001rpm": (0.001 / 60.0, False),  # 0x60A9 = 0xFDB44700
}
#: CiA 301 node ids
MIN_NODE_ID, MAX_NODE_ID = 1, 127


@dataclass(frozen=True)
class Cia402Settings:
    """Two CiA 402 axes, left and right (``[drives.cia402]``)."""

    #: CANopen node ids (left, right); equal for the dual-axis layout (both wheels on one node)
    node_ids: tuple[int, int] = (1, 2)
    #: "single_axis" (one axis per node) or "dual_axis" (one node: the left wheel is axis A,
    #: the right wheel axis B, its objects at index + 0x800)
    layout: str = "single_axis"
    #: the drives' EDS file ("": the one shipped with the back-end, the emulated drive's)
    eds: str = ""
    #: encoder increments of 0x6064 per motor revolution; 0: read 0x608F position encoder
    #: resolution (sub 1 increments / sub 2 motor revolutions) from the drive
    increments_per_rev: int = 0
    #: the torque that 1000 per mille of 0x6071 / 0x6077 is, at the motor [mN m]; 0: read
    #: 0x6076 motor rated torque from the drive (PD4-E: the torque at its rated current
    #: 0x203B sub 1, which it has no 0x6076 for)
    rated_torque_mNm: int = 0
    #: unit of 0x606C velocity actual value: "inc/s" (CiA 402 default), or "rpm", "0.1rpm",
    #: "0.01rpm", "0.001rpm" (EPOS4 and PD4-E: their 0x60A9 SI unit velocity)
    velocity_unit: str = "inc/s"
    #: 0x1019 synchronous counter overflow value the host writes: SYNC k carries the counter
    #: k mod this + 1 (1 byte), so the drives number the cycles exactly; 0: SYNC without a
    #: counter (DLC 0), for drives or EDS files without 0x1019
    sync_counter: int = 240
    #: 0x1017 producer heartbeat time the host writes [ms]
    heartbeat_ms: int = 100
    #: the drives' command watchdog: RPDO deadline monitoring, the RPDO event timer
    #: (0x1400+n sub 5) the host writes [s, written in ms]
    rpdo_watchdog_s: float = 0.1
    #: how long an SDO transfer may take before the host gives up [s]
    sdo_timeout_s: float = 0.5
    #: how long a node may take to boot up after NMT reset communication [s]
    boot_timeout_s: float = 2.0

    @property
    def eds_path(self) -> Path:
        """The EDS file: :attr:`eds`, or :data:`SHIPPED_EDS`."""
        return Path(self.eds) if self.eds else SHIPPED_EDS

    @property
    def dual_axis(self) -> bool:
        """Both wheels on one node."""
        return self.layout == "dual_axis"

    def _validate(self) -> None:
        where = "drives.cia402"
        if any(not MIN_NODE_ID <= node <= MAX_NODE_ID for node in self.node_ids):
            raise ConfigError(f'expected "{where}.node_ids" in {MIN_NODE_ID}..{MAX_NODE_ID}, '
                              f"but got {list(self.node_ids)}")
        if self.layout not in LAYOUTS:
            raise ConfigError(f'expected "{where}.layout" one of {", ".join(LAYOUTS)}, but '
                              f"got {self.layout!r}")
        same = self.node_ids[0] == self.node_ids[1]
        if self.dual_axis and not same:
            raise ConfigError(f'expected "{where}.node_ids" to name one node twice with '
                              f'layout "dual_axis", but got {list(self.node_ids)}')
        if same and not self.dual_axis:
            raise ConfigError(f'expected two different "{where}.node_ids" with layout '
                              f'"single_axis", but got {list(self.node_ids)} (one node with '
                              'both axes: layout = "dual_axis")')
        if self.velocity_unit not in VELOCITY_UNITS:
            raise ConfigError(f'expected "{where}.velocity_unit" one of '
                              f'{", ".join(VELOCITY_UNITS)}, but got {self.velocity_unit!r}')
        if self.increments_per_rev < 0:
            raise ConfigError(f'expected "{where}.increments_per_rev" >= 0 (0: read 0x608F), '
                              f"but got {self.increments_per_rev}")
        if self.rated_torque_mNm < 0:
            raise ConfigError(f'expected "{where}.rated_torque_mNm" >= 0 (0: read 0x6076), '
                              f"but got {self.rated_torque_mNm}")
        if self.sync_counter != 0 and not 2 <= self.sync_counter <= 240:
            raise ConfigError(f'expected "{where}.sync_counter" 0 (no counter) or 2..240 '
                              f"(CiA 301), but got {self.sync_counter}")
        if not 1 <= self.heartbeat_ms <= 0xFFFF:
            raise ConfigError(f'expected "{where}.heartbeat_ms" between 1 and 65535 ms, but '
                              f"got {self.heartbeat_ms}")
        if not 1e-3 <= self.rpdo_watchdog_s <= 0xFFFF * 1e-3:
            raise ConfigError(f'expected "{where}.rpdo_watchdog_s" between 0.001 and 65.535 '
                              f"s, but got {self.rpdo_watchdog_s}")
        for name in ("sdo_timeout_s", "boot_timeout_s"):
            if not getattr(self, name) > 0.0:
                raise ConfigError(f'expected "{where}.{name}" to be positive, but got '
                                  f"{getattr(self, name)}")
        if self.eds and not Path(self.eds).is_file():
            raise ConfigError(f'"{where}.eds": no such file: {self.eds}')


def load_eds(settings: Cia402Settings) -> canopen.ObjectDictionary:
    """The object dictionary of the drives' EDS (parsed once per file).

    :raises ConfigError: for a missing or malformed EDS (one line, naming the file)
    """
    return _load_eds(str(settings.eds_path))


@functools.lru_cache(maxsize=4)
def _load_eds(path: str) -> canopen.ObjectDictionary:
    import canopen

    if not Path(path).is_file():
        raise ConfigError(f'"drives.cia402.eds": no such file: {path}')
    # canopen logs what it finds amiss in an EDS; without a handler of the application's,
    # Python would print it to stderr: it goes into the one line instead
    logger = logging.getLogger("canopen")
    notes = _Notes()
    logger.addHandler(notes)
    try:
        od = canopen.import_od(path)
    except Exception as error:  # noqa: BLE001 (configparser's, struct's, ValueError...)
        text = " ".join(str(error).split())
        raise ConfigError(f"{path}: not a valid EDS: {type(error).__name__}: {text}"
                          f"{notes.text()}") from None
    finally:
        logger.removeHandler(notes)
    if 0x1000 not in od or 0x6041 not in od:
        missing = "0x1000 device type" if 0x1000 not in od else "0x6041 statusword"
        raise ConfigError(f"{path}: not a CiA 402 drive's EDS: it has no {missing}"
                          f"{notes.text()}")
    return od


class _Notes(logging.Handler):
    """Collects the warnings canopen logs while it reads an EDS."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(" ".join(record.getMessage().split()))

    def text(self) -> str:
        """``" (canopen: ...; ...)"``, or "" without warnings."""
        return f" (canopen: {'; '.join(self.messages)})" if self.messages else ""
