"""Fault injection: the ``--faults SPEC`` grammar, the ``[faults]`` table and the faulty bus.

:func:`load_faults` parses the faults of a run into a :class:`FaultConfig`; :func:`wrap_bus`
puts the bus-level faults of a node in front of its :class:`~drivers.bus.NodeBus`
(:class:`FaultyBus`). Device faults (frozen sensors, glitches, a dead drive …) are parsed
here, so that a bad spec fails before either process opens the bus, and are emulated by
:mod:`plant_emulator.faults`. docs/faults.md gives every fault's expected behaviour.

Grammar of ``--faults`` (items separated by commas, no spaces)::

    SPEC   := ITEM ("," ITEM)*
    ITEM   := [ROLE "."] KEY "=" VALUE
    ROLE   := "plant" | "controller"        the node whose SENT frames suffer the fault
    TIME   := NUMBER ("us" | "ms" | "s")     e.g. 2ms, 500us, 0.01s
    WHEN   := TIME [":" TIME]               start [":" duration]; no duration: to the end

    bus keys (without ROLE: both nodes)
    drop=P          lose each selected frame with probability P
    burst=P:N       with probability P per frame, lose it and the next N-1 frames
    delay=TIME      hold each selected frame for TIME (lock-step: round(TIME/period) cycles)
    jitter=TIME     add a uniform random delay in [0, TIME] (lock-step: whole cycles)
    duplicate=P     send a selected frame twice with probability P
    reorder=P       with probability P send a frame after the node's next frame
    corrupt=P       with probability P flip 1-3 bits of the frame on the wire; CAN's CRC
                    catches it, so the receiver gets an error frame instead
    ids=ID+ID...    restrict the bus faults to these frames (names like ENCODER_L or
                    identifiers like 0x181); default: the periodic frames of the node

    wire keys (the modeled wire of --bus-timing; without ROLE: both nodes, but rogue)
    error_frames=P  each transmission attempt of a selected frame is destroyed with
                    probability P: an error frame, then the frame re-arbitrates
    error_bit=AT    where the error hits: crc (after the ACK delimiter, default), end (the
                    last EOF bit, the worst case), random (seeded), or a bit number N
    bus_off=WHEN    every attempt of the node's frames fails: its TEC climbs to bus-off
    rogue=ID[:PERIOD]@WHEN   a node not of the rig sends frame ID (8 bytes) every PERIOD,
                    or back to back without one

    device keys (the plant's devices; ROLE may be omitted or "plant")
    frozen_encoder=WHEEL@WHEN   the encoder repeats its last output (WHEEL: left, right)
    frozen_gyro=WHEN            the gyro repeats its last output
    encoder_glitch=WHEEL@WHEN   count spikes of ±GLITCH_COUNTS, probability GLITCH_PROB
    gyro_saturation=RANGE@WHEN  the gyro clips at RANGE [rad/s] and reports SATURATED
    pose_outliers=METRES@WHEN   every pose fix is off by METRES in a random direction
    dead_drive=WHEEL@TIME       from TIME on the drive neither sends nor hears frames

Example: ``plant.drop=0.05,controller.duplicate=0.01,frozen_encoder=left@5s:2s``.
The ``[faults]`` table takes the same keys; role keys go in ``[faults.plant]`` and
``[faults.controller]`` (or dotted keys), numbers may be TOML numbers, ``ids`` a TOML array,
and a device key may be an array of strings to schedule it several times. Keys of the spec
override those of the table.
"""

from __future__ import annotations

import heapq
import itertools
import math
import re
import threading
import time
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, fields
from typing import Any

import can
import numpy as np

from drivers import codec, protocol
from drivers.bus import (
    BusWrapper,
    FrameBus,
    FrameHook,
    HostLocalMulticastBus,
    InProcessBus,
    NodeBus,
)
from drivers.errors import ConfigError

__all__ = [
    "BARRIER_TAG",
    "DEVICE_KEYS",
    "GLITCH_COUNTS",
    "GLITCH_PROB",
    "ROLES",
    "BusFaults",
    "FaultConfig",
    "FaultyBus",
    "Rogue",
    "WireFaults",
    "load_faults",
    "parse_time",
    "wrap_bus",
]

#: the nodes whose sent frames a bus fault may select
ROLES = ("plant", "controller")
#: device fault keys and the kind of argument before "@"
DEVICE_KEYS: Mapping[str, str] = {
    "frozen_encoder": "wheel", "frozen_gyro": "none", "encoder_glitch": "wheel",
    "gyro_saturation": "positive", "pose_outliers": "positive", "dead_drive": "wheel",
}
#: size of one encoder glitch [counts] (a quarter wheel turn at 16384 counts/rev)
GLITCH_COUNTS = 4096
#: probability of a glitch per encoder sample inside an ``encoder_glitch`` window
GLITCH_PROB = 0.05
#: channel tag of the lock-step barrier datagram ("the plant has answered SYNC k")
BARRIER_TAG = "wmr-lockstep-barrier"

_BUS_KEYS = ("drop", "burst", "delay", "jitter", "duplicate", "reorder", "corrupt", "ids")
#: faults of the modeled wire (``--bus-timing``); ``rogue`` is the bus's, not a role's
_WIRE_KEYS = ("error_frames", "error_bit", "bus_off")
_ERROR_BITS = ("crc", "end", "random")
_WHEELS = ("left", "right")
_TIME = re.compile(r"^([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)(us|ms|s)$")
_TIME_SCALE = {"us": 1e-6, "ms": 1e-3, "s": 1.0}
#: frames selected by default: the periodic ones (events are retransmitted until acked)
_PERIODIC = frozenset(f.frame_id for f in protocol.FRAMES if f.cycle_time_ms is not None)
_SYNC_ID = protocol.FRAME_BY_NAME["SYNC"].frame_id
#: frames of each drive node, silenced by ``dead_drive``
_DRIVE_IDS = {
    wheel: frozenset(f.frame_id for f in protocol.FRAMES if f.senders == (protocol.NODE_NAMES[node],))
    for wheel, node in (("left", protocol.NodeId.DRIVE_LEFT),
                        ("right", protocol.NodeId.DRIVE_RIGHT))
}


@dataclass(frozen=True)
class BusFaults:
    """The bus faults applied to the frames one node sends (all off by default)."""

    #: probability of losing a frame [-]
    drop: float = 0.0
    #: probability per frame that a burst of losses starts [-]
    burst_prob: float = 0.0
    #: frames lost per burst
    burst_len: int = 0
    #: fixed delay [s]
    delay_s: float = 0.0
    #: uniform random extra delay, upper bound [s]
    jitter_s: float = 0.0
    #: probability of sending a frame twice [-]
    duplicate: float = 0.0
    #: probability of sending a frame after the next one [-]
    reorder: float = 0.0
    #: probability of damaging a frame on the wire (received as an error frame) [-]
    corrupt: float = 0.0
    #: identifiers the faults apply to; None: the periodic frames (:data:`_PERIODIC`)
    ids: frozenset[int] | None = None

    @property
    def active(self) -> bool:
        """Whether any fault is on."""
        return any(getattr(self, f.name) for f in fields(self) if f.name not in ("ids",
                                                                                "burst_len"))

    def selects(self, frame_id: int) -> bool:
        """Whether the faults apply to frames with identifier ``frame_id``."""
        return frame_id in (_PERIODIC if self.ids is None else self.ids)

    def to_dict(self) -> dict[str, Any]:
        """Return the settings for run.json (ids as frame names where known)."""
        out: dict[str, Any] = {f.name: getattr(self, f.name) for f in fields(self)}
        if self.ids is not None:
            out["ids"] = sorted(_frame_name(i) for i in self.ids)
        return out


@dataclass(frozen=True)
class Rogue:
    """A node that is not part of the rig, flooding the modeled wire (``rogue=``)."""

    #: its frames' 11-bit identifier
    frame_id: int
    #: hand-over period [s]; None: back to back (the next as soon as one is delivered)
    period_s: float | None
    #: window [s] on the model's clock (duration ``math.inf``: to the end)
    start_s: float
    duration_s: float

    def to_dict(self) -> dict[str, Any]:
        """For run.json."""
        return {"id": f"0x{self.frame_id:03x}", "period_s": self.period_s,
                "start_s": self.start_s, "duration_s": _json_duration(self.duration_s)}


@dataclass(frozen=True)
class WireFaults:
    """Faults of the modeled wire (``--bus-timing``), per sending role, and a rogue node.

    :mod:`drivers.wirefaults` emulates them; docs/faults.md gives their behaviour.
    """

    #: probability that one transmission attempt of a selected frame is destroyed [-]
    error_frames: Mapping[str, float] = field(default_factory=dict)
    #: where the error hits: "crc", "end", "random" or a bit number (SOF = bit 0)
    error_bit: Mapping[str, str | int] = field(default_factory=dict)
    #: windows (start [s], duration [s]) in which every attempt of the node's frames fails
    bus_off: Mapping[str, tuple[tuple[float, float], ...]] = field(default_factory=dict)
    #: the frames the errors select, per role (None: the periodic ones, as ``ids``)
    ids: Mapping[str, frozenset[int] | None] = field(default_factory=dict)
    rogue: Rogue | None = None

    @property
    def active(self) -> bool:
        """Whether any wire fault is on."""
        return (any(self.error_frames.values()) or any(self.bus_off.values())
                or self.rogue is not None)

    def selects(self, role: str, frame_id: int) -> bool:
        """Whether ``error_frames`` of ``role`` applies to ``frame_id``."""
        ids = self.ids.get(role)
        return frame_id in (_PERIODIC if ids is None else ids)

    def to_dict(self) -> dict[str, Any]:
        """For run.json."""
        return {"error_frames": {r: p for r, p in self.error_frames.items() if p},
                "error_bit": {r: b for r, b in self.error_bit.items()
                              if self.error_frames.get(r) or self.bus_off.get(r)},
                "bus_off": {r: [{"start_s": s, "duration_s": _json_duration(d)} for s, d in w]
                            for r, w in self.bus_off.items() if w},
                "rogue": None if self.rogue is None else self.rogue.to_dict()}


@dataclass(frozen=True)
class FaultConfig:
    """Faults of one run: bus faults per sending role and the plant's device faults.

    ``devices`` maps a key of :data:`DEVICE_KEYS` to a tuple of schedules, each a mapping
    ``{"arg": "left" | float | None, "start_s": float, "duration_s": float}`` (duration
    ``math.inf``: to the end of the run); :mod:`plant_emulator.faults` emulates them.
    """

    #: bus faults by role (:data:`ROLES`)
    bus: Mapping[str, BusFaults] = field(
        default_factory=lambda: {role: BusFaults() for role in ROLES})
    #: device faults by key
    devices: Mapping[str, tuple[Mapping[str, Any], ...]] = field(default_factory=dict)
    #: faults of the modeled wire (``--bus-timing``)
    wire: WireFaults = field(default_factory=WireFaults)

    @property
    def active(self) -> bool:
        """Whether any fault is configured."""
        return (bool(self.devices) or any(b.active for b in self.bus.values())
                or self.wire.active)

    def dead_drives(self) -> list[tuple[str, float]]:
        """Return ``(wheel, from [s])`` of every ``dead_drive`` fault."""
        return [(str(s["arg"]), float(s["start_s"])) for s in self.devices.get("dead_drive", ())]

    def to_dict(self) -> dict[str, Any]:
        """Return the configuration for run.json."""
        return {"bus": {role: b.to_dict() for role, b in self.bus.items() if b.active},
                "devices": {k: [{**s, "duration_s": _json_duration(s["duration_s"])}
                                for s in v] for k, v in self.devices.items()},
                **({"wire": self.wire.to_dict()} if self.wire.active else {})}


def _json_duration(duration_s: float) -> float | None:
    return None if math.isinf(duration_s) else duration_s


def _frame_name(frame_id: int) -> str:
    frame = protocol.FRAME_BY_ID.get(frame_id)
    return frame.name if frame is not None else f"0x{frame_id:03x}"


# --- parsing -------------------------------------------------------------------------------


def _quoted(name: str) -> str:
    """``name`` in double quotes, line breaks and other control characters escaped."""
    return '"' + name.encode("unicode_escape").decode("ascii").replace('"', '\\"') + '"'


def parse_time(text: Any, key: str) -> float:
    """Parse ``2ms``/``500us``/``0.01s`` into seconds.

    :raises ConfigError: for anything else, e.g. a bare number
    """
    match = _TIME.match(str(text).strip())
    if match is None:
        raise ConfigError(f'expected fault "{key}" to be a time like 2ms, 500us or 0.5s, '
                          f"but got {text!r}")
    return float(match.group(1)) * _TIME_SCALE[match.group(2)]


def _probability(value: Any, key: str) -> float:
    try:
        p = float(value) if not isinstance(value, bool) else math.nan
    except (TypeError, ValueError):
        p = math.nan
    if not 0.0 <= p <= 1.0:  # NaN fails too
        raise ConfigError(f'expected fault "{key}" to be a probability 0..1, but got {value!r}')
    return p


def _frame_id(token: Any, key: str) -> int:
    if isinstance(token, int) and not isinstance(token, bool):
        frame_id = token
    else:
        text = str(token).strip()
        if text.upper() in protocol.FRAME_BY_NAME:
            return protocol.FRAME_BY_NAME[text.upper()].frame_id
        try:
            frame_id = int(text, 0)
        except ValueError:
            raise ConfigError(f'expected fault "{key}" to name frames (e.g. ENCODER_L) or '
                              f"11-bit identifiers (e.g. 0x181), but got {token!r}") from None
    if not 0 <= frame_id <= 0x7FF:
        raise ConfigError(f'expected fault "{key}" identifiers 0..0x7ff, but got {token!r}')
    return frame_id


def _bus_faults(values: Mapping[str, Any], where: str) -> BusFaults:
    """Build :class:`BusFaults` from the bus keys of one role."""
    settings: dict[str, Any] = {}
    for key, value in values.items():
        name = f"{where}{key}"
        if key == "burst":
            prob, _, length = str(value).partition(":")
            try:
                n = int(length)
            except ValueError:
                n = 0
            if n < 1:
                raise ConfigError(f'expected fault "{name}" as P:N (probability and frames '
                                  f"per burst, N >= 1), but got {value!r}")
            settings.update(burst_prob=_probability(prob, name), burst_len=n)
        elif key in ("delay", "jitter"):
            settings[f"{key}_s"] = parse_time(value, name)
        elif key == "ids":
            tokens = value if isinstance(value, (list, tuple)) else str(value).split("+")
            settings["ids"] = frozenset(_frame_id(t, name) for t in tokens)
        else:
            settings[key] = _probability(value, name)
    return BusFaults(**settings)


def _schedule(key: str, value: Any) -> dict[str, Any]:
    """Parse one device fault ``ARG@WHEN`` (``WHEN`` alone for ``frozen_gyro``)."""
    kind = DEVICE_KEYS[key]
    text = str(value).strip()
    arg_text, at, when = text.rpartition("@")
    if kind == "none":
        if at and arg_text:
            raise ConfigError(f'expected fault "{key}" as START[:DURATION] (e.g. 5s:2s), '
                              f"but got {value!r}")
        when = when if at else text
    elif not at:
        hint = {"wheel": "left@5s:2s", "positive": "0.5@5s:2s"}[kind]
        raise ConfigError(f'expected fault "{key}" as ARG@START[:DURATION] (e.g. {hint}), '
                          f"but got {value!r}")
    start_text, _, duration_text = when.partition(":")
    start = parse_time(start_text, key)
    duration = parse_time(duration_text, key) if duration_text else math.inf
    if key == "dead_drive" and duration_text:
        raise ConfigError(f'expected fault "dead_drive" as WHEEL@START (a dead drive stays '
                          f"dead), but got {value!r}")
    arg: str | float | None = None
    if kind == "wheel":
        if arg_text not in _WHEELS:
            raise ConfigError(f'expected fault "{key}" wheel left or right, but got '
                              f"{arg_text!r}")
        arg = arg_text
    elif kind == "positive":
        try:
            arg = float(arg_text)
        except ValueError:
            arg = math.nan
        if not (math.isfinite(arg) and arg > 0.0):
            raise ConfigError(f'expected fault "{key}" to start with a positive number, but '
                              f"got {arg_text!r}")
    return {"arg": arg, "start_s": start, "duration_s": duration}


def _split_spec(spec: str) -> dict[str, Any]:
    """Turn ``--faults`` into a table like ``[faults]`` (device keys as lists)."""
    table: dict[str, Any] = {}
    for item in spec.split(","):
        item = item.strip()
        if not item:
            continue
        key, eq, value = item.partition("=")
        if not eq or not value:
            raise ConfigError(f'expected --faults items as KEY=VALUE, but got "{item}"')
        role, dot, bare = key.partition(".")
        target = table
        if dot and role not in ROLES:
            raise ConfigError(f"unknown role {_quoted(role)} in fault {_quoted(key)} (roles: "
                              f'{", ".join(ROLES)})')
        if dot:
            target = table.setdefault(role, {})
            if not isinstance(target, dict):
                raise ConfigError(f'fault "{role}" given both as a key and as a role')
            key = bare
        if key in DEVICE_KEYS:
            target.setdefault(key, []).append(value)
        elif key in target:
            raise ConfigError(f'fault "{item.partition("=")[0]}" given twice in --faults')
        else:
            target[key] = value
    return table


def _merge(table: Mapping[str, Any], spec: Mapping[str, Any]) -> dict[str, Any]:
    merged: dict[str, Any] = {k: dict(v) if isinstance(v, Mapping) else v
                              for k, v in table.items()}
    for key, value in spec.items():
        if isinstance(value, Mapping) and isinstance(merged.get(key), dict):
            merged[key].update(value)
        else:
            merged[key] = value
    return merged


def load_faults(spec: str | None, table: Mapping[str, Any] | None) -> FaultConfig:
    """Parse ``--faults SPEC`` over the ``[faults]`` table (see the module docstring).

    :param spec: the ``--faults`` flag, or None
    :param table: the ``[faults]`` table of ``--config``, or None
    :returns: the faults of the run (inactive when both are empty)
    :raises ConfigError: one line naming the first bad key or value
    """
    if table is not None and not isinstance(table, Mapping):
        raise ConfigError(f"expected [faults] to be a table, but got {type(table).__name__}")
    values = _merge(table or {}, _split_spec(spec) if spec else {})
    common: dict[str, Any] = {}
    per_role: dict[str, dict[str, Any]] = {role: {} for role in ROLES}
    devices: dict[str, list[dict[str, Any]]] = {}
    wire_common: dict[str, Any] = {}
    wire_role: dict[str, dict[str, Any]] = {role: {} for role in ROLES}
    known = ", ".join((*_BUS_KEYS, *_WIRE_KEYS, "rogue", *DEVICE_KEYS, *ROLES))

    def take(key: str, value: Any, role: str | None) -> None:
        where = f"{role}." if role else ""
        if key in DEVICE_KEYS:
            if role == "controller":
                raise ConfigError(f'fault "controller.{key}" is a device fault of the plant; '
                                  f'write "{key}" or "plant.{key}"')
            items = value if isinstance(value, (list, tuple)) else [value]
            devices.setdefault(key, []).extend(_schedule(key, v) for v in items)
        elif key in _BUS_KEYS:
            (per_role[role] if role else common)[key] = value
        elif key in _WIRE_KEYS:
            (wire_role[role] if role else wire_common)[key] = value
        elif key == "rogue" and role is None:
            wire_common[key] = value
        elif key == "rogue":
            raise ConfigError(f'fault "{role}.rogue": a rogue node is the bus\'s, not a '
                              f'role\'s; write "rogue"')
        else:
            raise ConfigError(f"unknown fault {_quoted(where + key)} (known: {known})")

    for key, value in values.items():
        if not isinstance(key, str):
            raise ConfigError(f"unknown fault {key!r} (known: {known})")
        if key in ROLES:
            if not isinstance(value, Mapping):
                raise ConfigError(f'expected fault "{key}" to be a table of bus faults, but '
                                  f"got {value!r}")
            for sub, sub_value in value.items():
                if not isinstance(sub, str) or sub in ROLES:
                    raise ConfigError(f"unknown fault {_quoted(f'{key}.{sub}')} (known: {known})")
                take(sub, sub_value, key)
        else:
            take(key, value, None)
    _bus_faults(common, "")  # name a bad common value without a role
    bus = {role: _bus_faults({**common, **per_role[role]}, f"{role}.")
           for role in ROLES}
    wire = _wire_faults(wire_common, wire_role, bus)
    return FaultConfig(bus, {k: tuple(v) for k, v in devices.items()}, wire)


def _window(value: Any, key: str) -> tuple[float, float]:
    """``START[:DURATION]`` [s]; no duration: to the end (``math.inf``)."""
    start_text, _, duration_text = str(value).strip().partition(":")
    start = parse_time(start_text, key)
    duration = parse_time(duration_text, key) if duration_text else math.inf
    if duration_text and not duration > 0.0:
        raise ConfigError(f'expected fault "{key}" to last longer than 0 s, but got {value!r}')
    return start, duration


def _error_bit(value: Any, key: str) -> str | int:
    text = str(value).strip().lower()
    if text in _ERROR_BITS:
        return text
    try:
        bit = int(text, 10)
    except ValueError:
        bit = 0
    if bit < 1 or isinstance(value, bool):
        raise ConfigError(f'expected fault "{key}" to be crc, end, random or a bit number '
                          f">= 1 (SOF is bit 0), but got {value!r}")
    return bit


def _rogue(value: Any) -> Rogue:
    """``ID[:PERIOD]@START[:DURATION]``."""
    text = str(value).strip()
    head, at, when = text.partition("@")
    if not at:
        raise ConfigError(f'expected fault "rogue" as ID[:PERIOD]@START[:DURATION] (e.g. '
                          f"0x050:200us@2s:1s), but got {value!r}")
    id_text, _, period_text = head.partition(":")
    frame_id = _frame_id(id_text, "rogue")
    period = parse_time(period_text, "rogue") if period_text else None
    if period is not None and not period > 0.0:
        raise ConfigError(f'expected fault "rogue" period > 0, but got {period_text!r}')
    start, duration = _window(when, "rogue")
    return Rogue(frame_id, period, start, duration)


def _wire_faults(common: Mapping[str, Any], per_role: Mapping[str, Mapping[str, Any]],
                 bus: Mapping[str, BusFaults]) -> WireFaults:
    """Build :class:`WireFaults` from the wire keys (role keys override common ones)."""
    errors: dict[str, float] = {}
    where: dict[str, str | int] = {}
    off: dict[str, tuple[tuple[float, float], ...]] = {}
    for role in ROLES:
        for key in _WIRE_KEYS:  # a role's key overrides the common one; each named as given
            if key in per_role[role]:
                value, name = per_role[role][key], f"{role}.{key}"
            elif key in common:
                value, name = common[key], key
            else:
                continue
            if key == "error_frames":
                errors[role] = _probability(value, name)
            elif key == "error_bit":
                where[role] = _error_bit(value, name)
            else:
                items = value if isinstance(value, (list, tuple)) else [value]
                off[role] = tuple(_window(v, name) for v in items)
        where.setdefault(role, "crc")
    rogue = _rogue(common["rogue"]) if "rogue" in common else None
    return WireFaults(errors, where, off, {role: bus[role].ids for role in ROLES}, rogue)


# --- the faulty bus ------------------------------------------------------------------------


def _corrupted(msg: can.Message, rng: np.random.Generator) -> can.Message:
    """Return ``msg`` with 1-3 payload bits flipped, as the error frame a receiver sees."""
    data = bytearray(msg.data)
    for _ in range(int(rng.integers(1, 4))):
        if data:
            bit = int(rng.integers(0, 8 * len(data)))
            data[bit // 8] ^= 1 << (bit % 8)
    return can.Message(arbitration_id=msg.arbitration_id, data=bytes(data), dlc=msg.dlc,
                       is_extended_id=False, is_error_frame=True)


class FaultyBus(BusWrapper):
    """A :class:`~drivers.bus.NodeBus` with seeded faults on the frames its node sends.

    It is a :class:`~drivers.bus.FrameBus`, as NodeBus is, and counts what it did in
    :attr:`injected`.
    ``sent`` counts the frames the node asked to send; ``hook`` sees the frames as they go
    on the wire (after the faults) and as they are handed to the node.

    Time: in real time delays are wall-clock seconds, kept by a release thread; in
    lock-step they are whole control cycles and the clock is the SYNC sequence (sent by the
    controller, received by the plant), so a run is reproducible for a seed. In lock-step
    SYNC is exempt from bus faults (it is the clock), so is the start-up handshake before
    the first SYNC, and the plant ends its answer to each SYNC with a barrier datagram
    (:data:`BARRIER_TAG`, never handed to a node) so that the controller can stop waiting
    for frames that were lost (:meth:`cycle_answered`).

    :param inner: the node's bus
    :param faults: the faults of the frames this node sends
    :param role: ``"plant"`` or ``"controller"``
    :param rng: the fault generator
    :param lockstep: lock-step clock
    :param period_s: control period [s]
    :param silenced: ``(from [s], identifiers)``: frames never sent from that time on
    """

    def __init__(self, inner: NodeBus, faults: BusFaults, *, role: str,
                 rng: np.random.Generator, lockstep: bool, period_s: float,
                 silenced: Iterable[tuple[float, frozenset[int]]] = ()) -> None:
        super().__init__(inner)
        self.faults = faults
        self.role = role
        self.lockstep = lockstep
        self.period_s = period_s
        self.hook: FrameHook | None = inner.hook
        inner.hook = None
        #: frames the node handed to :meth:`send`
        self.sent = 0
        #: frames handed to the node
        self.received = 0
        #: what the faults did: dropped, burst, delayed, duplicated, reordered, corrupted,
        #: silenced
        self.injected: Counter[str] = Counter()
        self._rng = rng
        self._silenced = tuple(silenced)
        self._burst_left = 0
        self._held: list[tuple[float, int, can.Message]] = []  # (due, order, frame)
        self._order = itertools.count()
        self._swap: can.Message | None = None
        self._sync_seq = -1  # unwrapped seq of the last SYNC seen
        self._answer_due = False  # plant, lock-step: a SYNC was handed over, barrier owed
        self._answered16: int | None = None  # controller: seq16 of the last barrier
        self._lock = threading.Condition()
        self._released: list[can.Message] = []  # sent by the release thread, for the hook
        self._closed = False
        self._releaser: threading.Thread | None = None
        if not lockstep and (faults.delay_s or faults.jitter_s):
            self._releaser = threading.Thread(target=self._release_loop,
                                              name=f"{role}-fault-release", daemon=True)
            self._releaser.start()

    # FrameBus attributes: bus, tag and echoes are the inner bus's (BusWrapper)

    def shutdown(self) -> None:
        """Close the bus; frames still held are lost, as on a bus that goes down.

        Safe to call twice.
        """
        with self._lock:
            self._closed = True
            self._lock.notify()
        if self._releaser is not None:
            self._releaser.join(1.0)
        self._inner.shutdown()

    # clock ----------------------------------------------------------------------------

    def _now(self) -> float:
        """Lock-step: the cycle index; real time: the wall clock [s]."""
        if self.lockstep:
            return float(max(self._sync_seq, 0))
        return time.perf_counter()

    def _plant_time_s(self) -> float:
        return max(self._sync_seq, 0) * self.period_s

    def _see_sync(self, msg: can.Message) -> bool:
        if (msg.arbitration_id != _SYNC_ID or msg.is_error_frame or msg.is_extended_id
                or len(msg.data) != 2):
            return False
        seq16 = int.from_bytes(msg.data[:2], "little")
        self._sync_seq = seq16 if self._sync_seq < 0 else codec.unwrap_seq(self._sync_seq,
                                                                          seq16)
        return True

    # sending --------------------------------------------------------------------------

    def _transmit(self, msg: can.Message, *, from_releaser: bool = False) -> None:
        with self._lock:
            if self._closed:
                return
            self._inner.send(msg)
            if from_releaser:
                self._released.append(msg)
        if from_releaser:
            return
        self._hook_tx(msg)
        if self._swap is not None and msg is not self._swap:
            swapped, self._swap = self._swap, None
            self._transmit(swapped)

    def _hook_tx(self, msg: can.Message) -> None:
        if self.hook is None:
            return
        if self._released:  # frames the release thread sent, logged on the node's thread
            with self._lock:
                released, self._released = self._released, []
            for frame in released:
                self.hook(frame, "tx")
        self.hook(msg, "tx")

    def _release(self, now: float) -> None:
        """Lock-step: send the held frames due by cycle ``now``."""
        while self._held and self._held[0][0] <= now + 1e-12:
            self._transmit(heapq.heappop(self._held)[2])

    def _release_loop(self) -> None:
        """Real time: send each held frame at its due time."""
        while True:
            with self._lock:
                while not self._closed and (not self._held or
                                            self._held[0][0] > time.perf_counter()):
                    timeout = None if not self._held else self._held[0][0] - time.perf_counter()
                    self._lock.wait(timeout)
                if self._closed:
                    return
                msg = heapq.heappop(self._held)[2]
            self._transmit(msg, from_releaser=True)

    def _hold(self, msg: can.Message, delay: float) -> None:
        with self._lock:
            heapq.heappush(self._held, (self._now() + delay, next(self._order), msg))
            self._lock.notify()

    def _flush_swap(self) -> None:
        if self._swap is not None:
            swapped, self._swap = self._swap, None
            self._transmit(swapped)

    def _delay(self) -> float:
        """Delay of one frame: cycles in lock-step, seconds in real time."""
        f, rng = self.faults, self._rng
        if self.lockstep:
            cycles = round(f.delay_s / self.period_s)
            if f.jitter_s:
                cycles += int(rng.integers(0, round(f.jitter_s / self.period_s) + 1))
            return float(cycles)
        return f.delay_s + (float(rng.uniform(0.0, f.jitter_s)) if f.jitter_s else 0.0)

    def send(self, msg: can.Message) -> None:
        """Send ``msg`` through the faults (see the class docstring)."""
        self.sent += 1
        is_sync = self.role == "controller" and self._see_sync(msg)
        if self._silenced and any(self._plant_time_s() >= t - 1e-9 and msg.arbitration_id in ids
                                  for t, ids in self._silenced):
            self.injected["silenced"] += 1
            return
        f = self.faults
        clock_stopped = self.lockstep and (is_sync or self._sync_seq < 0)
        if clock_stopped or not (f.active and f.selects(msg.arbitration_id)):
            self._transmit(msg)
        else:
            self._faulty_send(msg)
        if is_sync and self.lockstep:
            self._release(self._now())  # after SYNC k+d: a d-cycle-late command

    def _faulty_send(self, msg: can.Message) -> None:
        f, rng = self.faults, self._rng
        if self._burst_left > 0:
            self._burst_left -= 1
            self.injected["burst"] += 1
            return
        if f.burst_prob and rng.random() < f.burst_prob:
            self._burst_left = f.burst_len - 1
            self.injected["burst"] += 1
            return
        if f.drop and rng.random() < f.drop:
            self.injected["dropped"] += 1
            return
        if f.corrupt and rng.random() < f.corrupt:
            msg = _corrupted(msg, rng)
            self.injected["corrupted"] += 1
        copies = 1
        if f.duplicate and rng.random() < f.duplicate:
            copies = 2
            self.injected["duplicated"] += 1
        delay = self._delay() if (f.delay_s or f.jitter_s) else 0.0
        if delay > 0.0:
            self.injected["delayed"] += 1
            for _ in range(copies):
                self._hold(msg, delay)
            return
        if f.reorder and self._swap is None and rng.random() < f.reorder:
            self.injected["reordered"] += 1
            self._swap = msg
            copies -= 1
        for _ in range(copies):
            self._transmit(msg)

    # receiving ------------------------------------------------------------------------

    def _send_barrier(self) -> None:
        self._flush_swap()
        barrier = can.Message(arbitration_id=_SYNC_ID, is_error_frame=True,
                              data=(self._sync_seq & 0xFFFF).to_bytes(2, "little"),
                              channel=BARRIER_TAG)
        self._inner.bus.send(barrier)

    def recv_all(self, timeout: float | None) -> list[can.Message]:
        """Wait up to ``timeout`` seconds for a frame, then drain what else is queued.

        :returns: the frames for the node, own echoes and barriers removed (possibly empty,
            also when a barrier arrived)
        """
        if self._answer_due:
            self._answer_due = False
            self._send_barrier()
        self._flush_swap()
        end = None if timeout is None else time.perf_counter() + timeout
        while True:
            wait = None if end is None else max(0.0, end - time.perf_counter())
            answered = self._answered16
            frames = self._accept(self._inner.recv_all(wait))
            if (frames or self._answered16 != answered
                    or (end is not None and time.perf_counter() >= end)):
                return frames

    def _accept(self, frames: list[can.Message]) -> list[can.Message]:
        out = []
        for msg in frames:
            if msg.channel == BARRIER_TAG:
                if self.role == "controller":
                    self._answered16 = int.from_bytes(msg.data[:2], "little")
                continue
            if self.role == "plant" and self._see_sync(msg) and self.lockstep:
                self._release(self._now())  # frames due at this cycle go first
                self._answer_due = True
            self.received += 1
            out.append(msg)
            if self.hook is not None:
                self.hook(msg, "rx")
        return out

    def cycle_answered(self, seq: int) -> bool:
        """Lock-step: whether the plant's barrier for cycle ``seq`` has arrived."""
        return self._answered16 == seq & 0xFFFF


def wrap_bus(bus: NodeBus, faults: FaultConfig, *, role: str, seed: int, lockstep: bool,
             period_s: float) -> FrameBus:
    """Return ``bus`` with the bus-level faults of ``role`` in front of it.

    Without any fault the bus is returned unchanged. With faults, both nodes are wrapped
    (the controller to hear the plant's lock-step barriers); a ``dead_drive`` silences that
    drive's frames at the plant from its time on.

    :raises ConfigError: for lock-step faults on a bus other than host-local udp_multicast
        or the in-process engine's (the barrier needs the frames' channel tags), or a lock-step fault selecting SYNC, the lock-step clock
    """
    if role not in ROLES:
        raise ConfigError(f"expected a role in {ROLES}, but got {role!r}")
    if not faults.active:
        return bus
    mine = faults.bus[role]
    if lockstep:
        if not isinstance(bus.bus, (HostLocalMulticastBus, InProcessBus)):
            raise ConfigError("lock-step fault injection needs the host-local udp_multicast "
                              "bus (-i udp_multicast); use real time on SocketCAN")
        if mine.ids is not None and _SYNC_ID in mine.ids and mine.active:
            raise ConfigError("in lock-step SYNC is the clock and cannot suffer bus faults; "
                              "inject SYNC faults in real time")
    silenced = []
    if role == "plant":
        silenced = [(t, _DRIVE_IDS[wheel]) for wheel, t in faults.dead_drives()]
    rng = np.random.default_rng(np.random.SeedSequence([seed, ROLES.index(role), 0xFA17]))
    return FaultyBus(bus, mine, role=role, rng=rng, lockstep=lockstep, period_s=period_s,
                     silenced=silenced)
