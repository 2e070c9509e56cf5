"""The ``native`` back-end's host side: the rig's own drives, on the native protocol.

Frames (:mod:`drivers.protocol`): the controller sends ``TORQUE_L``/``TORQUE_R`` every cycle
with the cycle's SYNC ``seq`` and the ENABLE flag, and ``NMT`` ARM / DISARM / CLEAR_FAULTS
to all nodes; each drive answers SYNC with ``ENCODER_L``/``ENCODER_R`` (counts and rad/s,
tagged with the SYNC ``seq``), and sends ``HEARTBEAT_DRIVE_*`` (state, error bits) and,
when an error appears, ``EMCY_DRIVE_*``. The drives are synchronous: they sample on the
controller's SYNC, so the back-end supports lock-step.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import ClassVar

import can

from drivers import codec, protocol
from drivers.errors import DriverFaultError, WatchdogError
from drivers.motor import (
    DriveFault,
    EventSink,
    MotorDriver,
    NoSettings,
    SendFrame,
    StatusSink,
    WheelSample,
)
from drivers.protocol import EstopReason, NmtCommand, NodeId, NodeState
from drivers.robot import RobotDescription

#: the drive frames this back-end consumes
ACCEPTED_FRAMES: tuple[str, ...] = (
    "ENCODER_L", "ENCODER_R", "HEARTBEAT_DRIVE_LEFT", "HEARTBEAT_DRIVE_RIGHT",
    "EMCY_DRIVE_LEFT", "EMCY_DRIVE_RIGHT",
)
#: node ids of the drives, (left, right)
DRIVE_NODES: tuple[int, int] = (int(NodeId.DRIVE_LEFT), int(NodeId.DRIVE_RIGHT))
_TORQUE_FRAMES = ("TORQUE_L", "TORQUE_R")
_ENCODER_FRAMES = ("ENCODER_L", "ENCODER_R")
_BAD_STATES = (NodeState.FAULT, NodeState.ESTOP)


def _error_names(error: int) -> list[str]:
    """The names of the :class:`~drivers.protocol.ErrorBits` set in a heartbeat's ``error``."""
    return [flag.name or "" for flag in protocol.ErrorBits if error & flag]


def _frame(name: str, values: dict[str, float | int]) -> can.Message:
    return can.Message(arbitration_id=protocol.FRAME_BY_NAME[name].frame_id,
                       data=codec.encode(name, values), is_extended_id=False)


#: heartbeat rate of every native node [Hz] (the DBC's cycle time)
HEARTBEAT_HZ = 1e3 / protocol.HEARTBEAT_PERIOD_MS


@dataclass(frozen=True)
class NativeSettings(NoSettings):
    """The native drives have no settings of their own: ``[drives]`` says it all."""


class NativeDrives(MotorDriver):
    """The two native drives (see the module docstring; parameters of :class:`MotorDriver`)."""

    name: ClassVar[str] = "native"
    label: ClassVar[str] = "native"
    synchronous: ClassVar[bool] = True
    settings_class: ClassVar[type[NativeSettings]] = NativeSettings
    plant: ClassVar[str] = "drivers.backends.native.plant:serve"
    sensor_sets: ClassVar[tuple[str, ...]] = ("native", "none")

    def __init__(self, send: SendFrame, description: RobotDescription, *,
                 lockstep: bool = False, events: EventSink | None = None,
                 status: StatusSink | None = None, period_s: float | None = None) -> None:
        super().__init__(send, description, lockstep=lockstep, events=events, status=status,
                         period_s=period_s)
        self._decoder = codec.FrameDecoder(ACCEPTED_FRAMES)
        self.rejected = self._decoder.rejected
        self._rad_per_count = description.encoder.rad_per_count
        #: resolution of the torque signal on the wire [N m]
        self.torque_step = protocol.FRAME_BY_NAME["TORQUE_L"].signal("torque").scale
        #: last heartbeat per drive node: (time.perf_counter() [s], state, error bits)
        self.heartbeats: dict[int, tuple[float, int, int]] = {}
        self._pending: dict[int, list[WheelSample | None]] = {}

    @classmethod
    def frame_ids(cls, description: RobotDescription) -> frozenset[int]:
        """ENCODER, HEARTBEAT and EMCY frames of both drives."""
        return frozenset(protocol.FRAME_BY_NAME[n].frame_id for n in ACCEPTED_FRAMES)

    @classmethod
    def frame_rates(cls, description: RobotDescription, rate_hz: float
                    ) -> tuple[dict[str, float], dict[str, int]]:
        """SYNC, both ENCODER and TORQUE frames every cycle, the drives' heartbeats."""
        rates = {name: rate_hz for name in ("SYNC", *_ENCODER_FRAMES, *_TORQUE_FRAMES)}
        for node in ("DRIVE_LEFT", "DRIVE_RIGHT"):
            rates[f"HEARTBEAT_{node}"] = HEARTBEAT_HZ
        return rates, {name: protocol.FRAME_BY_NAME[name].length for name in rates}

    def _handle_frame(self, msg: can.Message) -> bool:
        decoded = self._decoder.decode(msg)
        if decoded is None:
            self.last_rejection = self._decoder.last_rejection
            return False
        frame, v = decoded
        name = frame.name
        if name.startswith("HEARTBEAT_"):
            node = frame.frame_id - protocol.HEARTBEAT_BASE_ID
            state, error = int(v["state"]), int(v["error"])
            self.heartbeats[node] = (time.perf_counter(), state, error)
            self._report_status(node, state, error)
            return True
        if name.startswith("EMCY_"):
            self._event("ERROR", "emcy", f"{name}: error code 0x{int(v['error_code']):04x}")
            return True
        seq = codec.unwrap_seq(self.seq, int(v["seq"]))
        if seq != self.seq:
            self.stale_frames += 1  # a frame of another cycle: stale or out of order
            return True
        samples = self._pending.setdefault(seq, [None, None])
        wheel = 0 if name == "ENCODER_L" else 1
        if samples[wheel] is not None:
            self.duplicate_frames += 1
        stamp = msg.timestamp or time.time()
        samples[wheel] = WheelSample(int(v["position"]) * self._rad_per_count,
                                     float(v["velocity"]), stamp, seq)
        return True

    def present(self) -> bool:
        """Both drives' heartbeats have been seen."""
        return all(node in self.heartbeats for node in DRIVE_NODES)

    def missing(self) -> list[str]:
        """Native node names of the silent drives (``drive_left``, ``drive_right``)."""
        return [NodeId(n).name.lower() for n in DRIVE_NODES if n not in self.heartbeats]

    def begin_cycle(self, seq: int) -> None:
        """Start cycle ``seq``; the samples of earlier cycles are dropped."""
        super().begin_cycle(seq)
        for old in [s for s in self._pending if s < seq]:
            del self._pending[old]

    def sync_frame(self, seq: int) -> can.Message:
        """The native SYNC, with the cycle's 16-bit ``seq``."""
        return codec.make_message("SYNC", {"seq": seq & 0xFFFF})

    def host_heartbeat(self, armed: bool, counter: int) -> can.Message:
        """``HEARTBEAT_CONTROLLER``: ARMED or DISARMED, no error bits."""
        return codec.make_message("HEARTBEAT_CONTROLLER", {
            "state": int(NodeState.ARMED if armed else NodeState.DISARMED), "error": 0,
            "counter": counter & 0xFF})

    def wheel_samples(self) -> tuple[WheelSample | None, WheelSample | None]:
        """The ENCODER_L/R samples tagged with the current cycle's seq."""
        samples = self._pending.get(self.seq)
        if samples is None:
            return None, None
        return samples[0], samples[1]

    def fault(self, now: float, heartbeat_timeout_s: float) -> DriveFault | None:
        """A lost drive heartbeat (real time only) or a drive in FAULT or ESTOP."""
        if self.lockstep:
            return None  # in lock-step the heartbeats wait for SYNCs: no wall clock
        for node in DRIVE_NODES:
            last, state, error = self.heartbeats.get(node, (now, 0, 0))
            if now - last > heartbeat_timeout_s:
                return DriveFault("plant heartbeat lost", WatchdogError(
                    f"lost the heartbeat of node {node} for {now - last:.2f} s: the plant "
                    "emulator is gone"), EstopReason.HEARTBEAT_LOST)
            if state in _BAD_STATES:
                name = NodeState(state).name
                flags = ", ".join(_error_names(error)) or "no error bits"
                return DriveFault(f"drive {node} reports state {name}", DriverFaultError(
                    f"{NodeId(node).name.lower()} (node {node}) reports {name}: {flags} "
                    f"(error bits 0x{error:04x})"))
        return None

    def fault_names(self) -> list[str]:
        """``'drive_left: WATCHDOG'`` etc. for every error bit the drives report."""
        names = []
        for node in DRIVE_NODES:
            _, _, error = self.heartbeats.get(node, (0.0, 0, 0))
            names += [f"{NodeId(node).name.lower()}: {flag}" for flag in _error_names(error)]
        return names

    # -- frames out --------------------------------------------------------------------

    def _arm_frames(self) -> list[can.Message]:
        frames = []
        if any(self.heartbeats[n][1] in _BAD_STATES for n in DRIVE_NODES):
            frames.append(_frame("NMT", {"command": int(NmtCommand.CLEAR_FAULTS), "node": 0}))
        frames.append(_frame("NMT", {"command": int(NmtCommand.ARM), "node": 0}))
        return frames

    def _arm_confirmed(self) -> bool:
        # the plant arms on receipt; in lock-step its heartbeats wait for SYNCs, so accept
        # the arm as sent once the frame is out and the drives were healthy
        return self.lockstep or all(self.heartbeats[n][1] == NodeState.ARMED
                                    for n in DRIVE_NODES)

    def _arm_failure(self, timeout_s: float) -> str:
        return (f"the drives did not arm within {timeout_s:g} s (heartbeat state "
                f"{[self.heartbeats[n][1] for n in DRIVE_NODES]})")

    def _torque_frames(self, tau1: float, tau2: float, enable: bool
                       ) -> tuple[list[can.Message], tuple[float, float]]:
        seq16 = self.seq & 0xFFFF
        flags = 1 if enable else 0
        frames = [_frame(name, {"torque": tau, "seq": seq16, "flags": flags})
                  for name, tau in zip(_TORQUE_FRAMES, (tau1, tau2))]
        step = self.torque_step
        return frames, (round(tau1 / step) * step, round(tau2 / step) * step)

    def _zero_frames(self) -> list[can.Message]:
        seq16 = (self.seq + 1) & 0xFFFF  # the next cycle's command: zero, disabled
        return [_frame(name, {"torque": 0.0, "seq": seq16, "flags": 0})
                for name in _TORQUE_FRAMES]

    def _estop_frames(self, reason: EstopReason) -> list[can.Message]:
        return [_frame("ESTOP", {"source_node": int(NodeId.CONTROLLER), "reason": int(reason)})]

    def _disarm_frames(self) -> list[can.Message]:
        return [_frame("NMT", {"command": int(NmtCommand.DISARM), "node": 0})]
