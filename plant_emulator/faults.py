"""Device faults of the emulated robot, scheduled in plant time and seeded.

:func:`drivers.faults.load_faults` parses them (``FaultConfig.devices``); :class:`DeviceFaults`
applies them inside :class:`~plant_emulator.plant.Plant`:

====================== ======================================================================
fault                  emulation while active (plant time in ``[start, start + duration)``)
====================== ======================================================================
``frozen_encoder``     the wheel's encoder repeats the reading it gave just before the window
``frozen_gyro``        the gyro repeats its reading (rate and status) of just before
``encoder_glitch``     each sample of the wheel gets, with probability
                       :data:`~drivers.faults.GLITCH_PROB`, a spike of ±GLITCH_COUNTS for
                       that sample only (EMI on the encoder lines)
``gyro_saturation``    the gyro's range shrinks to the given rad/s: beyond it the rate is
                       clipped and the IMU status says SATURATED
``pose_outliers``      every pose fix released is off by the given metres, in a uniformly
                       random direction (a multipath burst)
``dead_drive``         from ``start`` on the drive hears nothing (commands and NMT are lost,
                       so its own command watchdog cuts the torque); its frames are silenced
                       on the bus by :class:`drivers.faults.FaultyBus`
====================== ======================================================================

The start and end of each window are ``/events`` (``fault.<key>``). Timing is plant time, so
lock-step runs are reproducible for a seed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.faults import DEVICE_KEYS, GLITCH_COUNTS, GLITCH_PROB
from drivers.protocol import ImuStatus
from plant_emulator.devices import Event, PoseFix

_TIME_EPS_S = 1e-9
_WHEEL_INDEX = {"left": 0, "right": 1}

Encoders = tuple[tuple[int, float], tuple[int, float]]


@dataclass(frozen=True)
class Window:
    """One scheduled device fault: its argument and ``[start_s, start_s + duration_s)``."""

    #: fault key (:data:`drivers.faults.DEVICE_KEYS`)
    key: str
    #: wheel name, a number (range [rad/s], offset [m]) or None
    arg: str | float | None
    #: start, plant time [s]
    start_s: float
    #: length [s]; ``math.inf``: to the end of the run
    duration_s: float

    def contains(self, t: float) -> bool:
        """Whether plant time ``t`` [s] is inside the window."""
        return self.start_s - _TIME_EPS_S <= t < self.start_s + self.duration_s - _TIME_EPS_S

    @property
    def amount(self) -> float:
        """The numeric argument (range [rad/s], offset [m]) of a fault that has one."""
        return float(self.arg)  # type: ignore[arg-type]

    @property
    def wheel(self) -> int:
        """Wheel index (0 left, 1 right) of a wheel fault."""
        return _WHEEL_INDEX[str(self.arg)]

    def describe(self) -> str:
        """E.g. ``frozen_encoder left from 5.000 s for 2.000 s``."""
        arg = "" if self.arg is None else f" {self.arg}"
        length = "to the end" if math.isinf(self.duration_s) else f"for {self.duration_s:.3f} s"
        return f"{self.key}{arg} from {self.start_s:.3f} s {length}"


class DeviceFaults:
    """The scheduled device faults of a run, applied to the plant's sensor readings.

    :param schedules: ``FaultConfig.devices`` (key → schedules with ``arg``, ``start_s``,
        ``duration_s``)
    :param rng: the generator of glitch and outlier draws
    :param events: the plant's shared event list
    :raises ValueError: for a key that is not a device fault
    """

    def __init__(self, schedules: Mapping[str, Sequence[Mapping[str, Any]]],
                 rng: np.random.Generator, events: list[Event]) -> None:
        unknown = sorted(set(schedules) - set(DEVICE_KEYS))
        if unknown:
            raise ValueError(f"Expected device faults among {sorted(DEVICE_KEYS)}, "
                             f"but got {unknown}")
        self.windows = tuple(
            Window(key, s["arg"], float(s["start_s"]), float(s["duration_s"]))
            for key, items in schedules.items() for s in items)
        self._rng = rng
        self._events = events
        self._active: set[Window] = set()
        self._held_encoders: list[tuple[int, float] | None] = [None, None]
        self._held_gyro: tuple[float, int] | None = None

    def __bool__(self) -> bool:
        return bool(self.windows)

    def _on(self, key: str, t: float) -> list[Window]:
        return [w for w in self.windows if w.key == key and w.contains(t)]

    def update(self, t: float) -> None:
        """Log the windows that start or end at plant time ``t`` [s]."""
        for window in self.windows:
            inside = window.contains(t)
            if inside and window not in self._active:
                self._active.add(window)
                self._events.append(("WARNING", f"fault.{window.key}",
                                     (f"injected fault {window.describe()} started at "
                                     f"t = {t:.3f} s")))
            elif not inside and window in self._active:
                self._active.discard(window)
                self._events.append(("INFO", f"fault.{window.key}",
                                     (f"injected fault {window.describe()} ended at "
                                     f"t = {t:.3f} s")))

    def drive_is_dead(self, wheel: int, t: float) -> bool:
        """Whether drive ``wheel`` (0 left, 1 right) has stopped hearing the bus at ``t``."""
        return any(w.wheel == wheel for w in self._on("dead_drive", t))

    def encoders(self, t: float, readings: Encoders) -> Encoders:
        """Apply frozen encoders and glitches to the (counts, rad/s) readings at ``t``."""
        out = list(readings)
        frozen = {w.wheel for w in self._on("frozen_encoder", t)}
        for wheel in (0, 1):
            held = self._held_encoders[wheel]
            if wheel in frozen and held is not None:
                out[wheel] = held
            else:
                self._held_encoders[wheel] = out[wheel]
        for window in self._on("encoder_glitch", t):
            if self._rng.random() < GLITCH_PROB:
                counts, velocity = out[window.wheel]
                jump = GLITCH_COUNTS if self._rng.random() < 0.5 else -GLITCH_COUNTS
                out[window.wheel] = (counts + jump, velocity)
        return out[0], out[1]

    def gyro(self, t: float, reading: tuple[float, int]) -> tuple[float, int]:
        """Apply a frozen gyro and a shrunken range to the (rad/s, status) reading at ``t``."""
        if self._on("frozen_gyro", t) and self._held_gyro is not None:
            return self._held_gyro
        rate, status = reading
        for window in self._on("gyro_saturation", t):
            limit = window.amount
            if abs(rate) > limit:
                rate, status = math.copysign(limit, rate), status | int(ImuStatus.SATURATED)
        self._held_gyro = (rate, status)
        return rate, status

    def pose_fixes(self, t: float, fixes: list[PoseFix]) -> list[PoseFix]:
        """Offset the pose fixes released at plant time ``t`` [s] inside a ``pose_outliers``
        window."""
        offset = sum(w.amount for w in self._on("pose_outliers", t))
        if not fixes or not offset:
            return fixes
        out = []
        for fix in fixes:
            direction = float(self._rng.uniform(-math.pi, math.pi))
            out.append(PoseFix(fix.x + offset * math.cos(direction),
                               fix.y + offset * math.sin(direction), fix.theta, fix.quality,
                               fix.sample_seq))
        return out
