"""The ``odrive`` back-end's host side: two ODrives on CANSimple.

Uses the codec :mod:`drivers.backends.odrive.codec` (protocol 0.6, the default, or 0.5.6).
Per axis, with gear ratio and motor direction from the robot description (``[drives]``) and
node ids, protocol and rates from its ``[drives.odrive]`` table
(:class:`~drivers.backends.odrive.settings.ODriveSettings`):

* **arm**: Clear_Errors, Set_Controller_Mode (TORQUE_CONTROL, PASSTHROUGH), Set_Input_Torque
  0 (feeds the watchdog before the axis closes the loop), Set_Axis_State
  CLOSED_LOOP_CONTROL; armed once a heartbeat sent after the request reports
  CLOSED_LOOP_CONTROL without errors and an encoder estimate is in. While waiting, zero
  torques keep the watchdog fed; the wait is bounded and ends in a one-line error naming
  the axis, its state and its decoded errors (the axes are set IDLE first).
* **every cycle**: Set_Input_Torque = wheel torque / gear ratio × direction [N m at the
  motor]; it also feeds ODrive's watchdog (``watchdog_timeout``).
* **sensing**: the cyclic Get_Encoder_Estimates (motor turns, turns/s, at
  ``encoder_msg_rate_ms``; 0.5.6: ``encoder_rate_ms``) become wheel angle and rate: × 2π /
  gear ratio × direction; a sample is stamped with its reception time (the kernel's receive
  timestamp). Heartbeats (``heartbeat_msg_rate_ms``; 0.5.6: ``heartbeat_rate_ms``) give axis
  state and errors.
* **faults**: an axis error, an axis that leaves CLOSED_LOOP_CONTROL, or a silent heartbeat
  is a fault; its errors are named (0.6 ODriveError; 0.5.6 AxisError, plus the motor,
  encoder and controller error words, requested by RTR when the heartbeat flags them).
* **stop**: zero torque, (Estop,) Set_Axis_State IDLE.

ODrives stream on their own clock: the back-end is asynchronous (no SYNC, no lock-step).
In ODrive mode the rig sends no native frame, but node ids whose CANSimple ids (``node << 5
| cmd``, 32 per node) hold a native frame id are refused (:func:`native_collisions`), so an
ODrive bus can still carry native sensor nodes and native tools do not misread it.
"""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import ClassVar

import can

from drivers import protocol
from drivers.backends.odrive.codec import AxisState, CanSimple, ControlMode, InputMode, can_id
from drivers.backends.odrive.settings import ODriveSettings
from drivers.errors import ConfigError, DecodeError, DriverFaultError, WatchdogError
from drivers.motor import (
    WHEELS,
    DriveFault,
    EventSink,
    MotorDriver,
    SendFrame,
    StatusSink,
    WheelSample,
)
from drivers.protocol import EstopReason
from drivers.robot import RobotDescription

#: native frames that ODrive mode replaces with CANSimple commands (Set_Axis_State, Estop),
#: so never on an ODrive bus; they sit in node 0's ids, ODrive's factory default
NATIVE_ONLY_FRAMES: tuple[str, ...] = ("NMT", "ESTOP")
#: 0.5.6 heartbeat flags -> the message that reads the flagged error word, and its signal
_DETAIL_056 = {"Motor_Error_Flag": ("Get_Motor_Error", "Motor_Error", "motor"),
               "Encoder_Error_Flag": ("Get_Encoder_Error", "Encoder_Error", "encoder"),
               "Controller_Error_Flag": ("Get_Controller_Error", "Controller_Error",
                                         "controller")}
_TWO_PI = 2.0 * math.pi
#: odrivetool's name of the encoder message period, per protocol (``axis.config.can.<name>``)
ENCODER_RATE_SETTING = {"0.6": "encoder_msg_rate_ms", "0.5.6": "encoder_rate_ms"}


def native_collisions(node_ids: tuple[int, ...]) -> dict[int, list[str]]:
    """Native frames (name and id) inside the CANSimple ids of each of ``node_ids``.

    Every native frame counts but :data:`NATIVE_ONLY_FRAMES`. E.g. node 4 holds SYNC 0x080
    and the EMCY frames 0x081..0x085, node 12 the encoder and sensor frames, node 16 the
    torque frames, node 56 the heartbeats 0x701..0x705.

    :returns: node id -> ``["SYNC (0x080)", ...]``, only for colliding nodes
    """
    out: dict[int, list[str]] = {}
    for node in node_ids:
        low = node << 5
        hits = [f"{f.name} ({f.frame_id:#05x})" for f in protocol.FRAMES
                if low <= f.frame_id <= low | 0x1F and f.name not in NATIVE_ONLY_FRAMES]
        if hits:
            out[node] = hits
    return out


def _float32(value: float) -> float:
    """``value`` rounded to IEEE 754 float32, as on the wire."""
    return float(struct.unpack("<f", struct.pack("<f", value))[0])


@dataclass
class _Axis:
    """What the host knows of one ODrive axis."""

    node: int
    wheel: str
    #: time.perf_counter() of the last heartbeat [s]; None before the first
    last_heartbeat: float | None = None
    heartbeats: int = 0
    state: int = int(AxisState.UNDEFINED)
    error: int = 0
    #: 0.5.6 error flags set in the last heartbeat (signal names)
    flags: tuple[str, ...] = ()
    sample: WheelSample | None = None
    #: decoded error words answered on request, e.g. {"motor": ["DRV_FAULT"]}
    details: dict[str, list[str]] = field(default_factory=dict)
    #: details already requested for this error episode
    requested: bool = False

    @property
    def label(self) -> str:
        return f"ODrive node {self.node} ({self.wheel})"

    def state_name(self) -> str:
        try:
            return AxisState(self.state).name
        except ValueError:
            return f"state {self.state}"


class ODriveDrives(MotorDriver):
    """Two ODrive axes, left and right (see the module docstring; parameters of
    :class:`MotorDriver`).

    :raises ConfigError: for node ids that collide with native frames, or lock-step
    """

    name: ClassVar[str] = "odrive"
    label: ClassVar[str] = "ODrive"
    synchronous: ClassVar[bool] = False
    settings_class: ClassVar[type[ODriveSettings]] = ODriveSettings
    plant: ClassVar[str] = "drivers.backends.odrive.plant:serve"
    sensor_sets: ClassVar[tuple[str, ...]] = ("none",)
    flag_aliases: ClassVar[Mapping[str, tuple[str, str]]] = MappingProxyType({
        "--odrive-protocol": (
            "protocol", "ODrive CANSimple version: 0.6 (Pro/S1/Micro) or 0.5.6 (v3)"),
        "--odrive-encoder-rate-ms": (
            "encoder_rate_ms", "ODrive encoder_msg_rate_ms, the period of the encoder estimates"),
    })

    def __init__(self, send: SendFrame, description: RobotDescription, *,
                 lockstep: bool = False, events: EventSink | None = None,
                 status: StatusSink | None = None, period_s: float | None = None) -> None:
        super().__init__(send, description, lockstep=lockstep, events=events, status=status,
                         period_s=period_s)
        spec = description.drives
        settings: ODriveSettings = self.settings_of(description)
        #: the CANSimple codec of the configured protocol
        self.codec = CanSimple(settings.protocol)
        self.gear_ratio = spec.gear_ratio
        self.direction = spec.direction
        self.axes = (_Axis(settings.node_ids[0], WHEELS[0]),
                     _Axis(settings.node_ids[1], WHEELS[1]))
        self._by_node = {axis.node: axis for axis in self.axes}
        self._heartbeats_at_arm = (0, 0)
        self.sample_period_s = settings.encoder_rate_ms * 1e-3

    @classmethod
    def frame_ids(cls, description: RobotDescription) -> frozenset[int]:
        """Ids of the messages the two ODrives send (heartbeat, estimates, answers).

        :raises ConfigError: when a node id's CANSimple ids hold native frames
        """
        settings: ODriveSettings = cls.settings_of(description)
        nodes = settings.node_ids
        collisions = native_collisions(nodes)
        if collisions:
            node, hits = next(iter(collisions.items()))
            raise ConfigError(
                f"ODrive node id {node} ({WHEELS[nodes.index(node)]}) collides with native "
                f"frames on the bus: its CANSimple ids {node << 5:#05x}..{node << 5 | 0x1F:#05x} "
                f"hold {', '.join(hits)}; choose other drives.odrive.node_ids")
        codec = CanSimple(settings.protocol)
        return frozenset(can_id(node, codec.cmd_id(name)) for node in nodes
                         for name in codec.names if "ODrive" in codec.definition(name).senders)

    @classmethod
    def frame_rates(cls, description: RobotDescription, rate_hz: float
                    ) -> tuple[dict[str, float], dict[str, int]]:
        """Per axis: Set_Input_Torque every cycle, the cyclic encoder estimates and
        heartbeats (every CANSimple frame here has 8 data bytes)."""
        settings: ODriveSettings = cls.settings_of(description)
        rates: dict[str, float] = {}
        for axis in WHEELS:
            rates[f"Set_Input_Torque_{axis}"] = rate_hz
            rates[f"Get_Encoder_Estimates_{axis}"] = 1e3 / settings.encoder_rate_ms
            rates[f"Heartbeat_{axis}"] = 1e3 / settings.heartbeat_rate_ms
        return rates, dict.fromkeys(rates, 8)

    @classmethod
    def command_watchdog_s(cls, description: RobotDescription) -> float:
        """ODrive's ``watchdog_timeout`` (``drives.odrive.watchdog_timeout_s``) [s]."""
        settings: ODriveSettings = cls.settings_of(description)
        return settings.watchdog_timeout_s

    # -- frames in ---------------------------------------------------------------------

    def _handle_frame(self, msg: can.Message) -> bool:
        frame_id = msg.arbitration_id
        try:
            decoded = self.codec.decode(msg)
        except DecodeError as error:
            return self._reject("wrong_dlc", frame_id, str(error))
        if decoded is None:
            reason = ("error_frame" if msg.is_error_frame else "fd_frame" if msg.is_fd
                      else "extended_id" if msg.is_extended_id else "unknown_id")
            return self._reject(reason, frame_id, f"Frame {frame_id:#05x} is not a CANSimple "
                                f"{self.codec.protocol} message of ours ({reason}).")
        node, name, values = decoded
        if msg.is_remote_frame:
            return self._reject("remote_frame", frame_id, f'Remote frame "{name}" of node '
                                f"{node}: a request from another host, not an answer.")
        axis = self._by_node.get(node)
        if axis is None:  # another node's: the kernel filters them out on SocketCAN
            return self._reject("unknown_node", frame_id, f'"{name}" of node {node}: not one '
                                "of our ODrives.")
        if name == "Heartbeat":
            self._heartbeat(axis, values)
        elif name == "Get_Encoder_Estimates":
            scale = _TWO_PI / self.gear_ratio * self.direction[WHEELS.index(axis.wheel)]
            axis.sample = WheelSample(float(values["Pos_Estimate"]) * scale,
                                      float(values["Vel_Estimate"]) * scale,
                                      msg.timestamp or time.time())
        elif name == "Get_Error":
            axis.details["active"] = self.codec.axis_error_names(int(values["Active_Errors"]))
            axis.details["disarm reason"] = self.codec.axis_error_names(
                int(values["Disarm_Reason"]))
        elif name in ("Get_Motor_Error", "Get_Encoder_Error", "Get_Controller_Error"):
            self._detail_056(axis, name, values)
        return True

    def _heartbeat(self, axis: _Axis, values: dict[str, float | int]) -> None:
        axis.last_heartbeat = time.perf_counter()
        axis.heartbeats += 1
        axis.state, axis.error = int(values["Axis_State"]), int(values["Axis_Error"])
        axis.flags = tuple(flag for flag in _DETAIL_056 if values.get(flag))
        if axis.error or axis.flags:
            if not axis.requested:  # read the error words once per episode
                axis.requested = True
                self._send_all(self._detail_requests(axis))
        else:
            axis.requested = False
            axis.details.clear()
        self._report_status(axis.node, axis.state, axis.error)

    def _detail_requests(self, axis: _Axis) -> list[can.Message]:
        if self.codec.protocol == "0.6":
            return [self.codec.message(axis.node, "Get_Error", rtr=True)]
        return [self.codec.message(axis.node, _DETAIL_056[flag][0], rtr=True)
                for flag in axis.flags]

    def _detail_056(self, axis: _Axis, name: str, values: dict[str, float | int]) -> None:
        for message, signal, word in _DETAIL_056.values():
            if message == name:
                names = getattr(self.codec, f"{word}_error_names")(int(values[signal]))
                axis.details[word] = names

    def describe(self, axis: _Axis) -> str:
        """``'ODrive node 0 (left): IDLE, axis errors WATCHDOG_TIMER_EXPIRED'`` and details."""
        errors = self.codec.axis_error_names(axis.error)
        text = f"{axis.label}: {axis.state_name()}, axis errors {', '.join(errors) or 'none'}"
        flagged = [_DETAIL_056[flag][2] for flag in axis.flags]
        for word in flagged:
            if word not in axis.details:
                text += f"; {word} error flagged"
        for word, names in axis.details.items():
            if names:
                text += f"; {word} errors {', '.join(names)}"
        return text

    # -- state -------------------------------------------------------------------------

    def present(self) -> bool:
        """Both ODrives' heartbeats have been seen."""
        return all(axis.last_heartbeat is not None for axis in self.axes)

    def missing(self) -> list[str]:
        """``'ODrive node 0 (left)'`` for each ODrive not heard from."""
        return [axis.label for axis in self.axes if axis.last_heartbeat is None]

    def wheel_samples(self) -> tuple[WheelSample | None, WheelSample | None]:
        """The latest encoder estimate of each wheel, whatever its age."""
        return self.axes[0].sample, self.axes[1].sample

    def fault(self, now: float, heartbeat_timeout_s: float) -> DriveFault | None:
        """A silent ODrive, an axis error, or an armed axis out of CLOSED_LOOP_CONTROL."""
        for axis in self.axes:
            silent = math.inf if axis.last_heartbeat is None else now - axis.last_heartbeat
            if silent > heartbeat_timeout_s:
                return DriveFault("ODrive heartbeat lost", WatchdogError(
                    f"lost the heartbeat of {axis.label} for {silent:.2f} s"),
                    EstopReason.HEARTBEAT_LOST)
            if axis.error or axis.flags or (
                    self.armed and axis.state != AxisState.CLOSED_LOOP_CONTROL):
                return DriveFault(f"{axis.label} fault", DriverFaultError(
                    f"ODrive fault: {self.describe(axis)}"))
        return None

    def fault_names(self) -> list[str]:
        """``'left: WATCHDOG_TIMER_EXPIRED'``, ``'right: motor DRV_FAULT'``, ..."""
        names = []
        for axis in self.axes:
            names += [f"{axis.wheel}: {n}" for n in self.codec.axis_error_names(axis.error)]
            for word, words in axis.details.items():
                if word != "active":
                    names += [f"{axis.wheel}: {word} {n}" for n in words]
        return names

    def stats(self) -> dict[str, object]:
        """Base counts, plus the protocol and each axis's last state and errors."""
        return {**super().stats(), "protocol": self.codec.protocol, "axes": {
            axis.wheel: {"node_id": axis.node, "state": axis.state_name(),
                         "errors": self.codec.axis_error_names(axis.error),
                         "heartbeats": axis.heartbeats} for axis in self.axes}}

    # -- frames out --------------------------------------------------------------------

    def _each(self, name: str, values: dict[str, float | int] | None = None
              ) -> list[can.Message]:
        return [self.codec.message(axis.node, name, values) for axis in self.axes]

    def _arm_frames(self) -> list[can.Message]:
        self._heartbeats_at_arm = (self.axes[0].heartbeats, self.axes[1].heartbeats)
        clear = {"Identify": 0} if self.codec.protocol == "0.6" else None
        frames = []
        for axis in self.axes:
            node, message = axis.node, self.codec.message
            frames += [
                message(node, "Clear_Errors", clear),
                message(node, "Set_Controller_Mode", {
                    "Control_Mode": int(ControlMode.TORQUE_CONTROL),
                    "Input_Mode": int(InputMode.PASSTHROUGH)}),
                message(node, "Set_Input_Torque", {"Input_Torque": 0.0}),
                message(node, "Set_Axis_State", {
                    "Axis_Requested_State": int(AxisState.CLOSED_LOOP_CONTROL)}),
            ]
        return frames

    def _arm_confirmed(self) -> bool:
        return all(axis.heartbeats > before and axis.state == AxisState.CLOSED_LOOP_CONTROL
                   and not axis.error and not axis.flags and axis.sample is not None
                   for axis, before in zip(self.axes, self._heartbeats_at_arm))

    def _arm_failure(self, timeout_s: float) -> str:
        failed = [axis for axis, before in zip(self.axes, self._heartbeats_at_arm)
                  if not (axis.heartbeats > before
                          and axis.state == AxisState.CLOSED_LOOP_CONTROL and not axis.error)]
        if failed:
            return (f"{failed[0].label} did not enter CLOSED_LOOP_CONTROL within "
                    f"{timeout_s:g} s ({self.describe(failed[0])})")
        silent = [axis.label for axis in self.axes if axis.sample is None]
        setting = ENCODER_RATE_SETTING[self.codec.protocol]
        return (f"no encoder estimates from {' and '.join(silent)} within {timeout_s:g} s: "
                f"is axis.config.can.{setting} set (not 0)?")

    def _keepalive_frames(self) -> list[can.Message]:
        return self._zero_frames()

    def _torque_frames(self, tau1: float, tau2: float, enable: bool
                       ) -> tuple[list[can.Message], tuple[float, float]]:
        frames = []
        sent = []
        for wheel, tau in enumerate((tau1, tau2)):
            sign = self.direction[wheel]
            motor = _float32(tau / self.gear_ratio * sign)
            frames.append(self.codec.message(self.axes[wheel].node, "Set_Input_Torque",
                                             {"Input_Torque": motor}))
            sent.append(motor * self.gear_ratio * sign)
        return frames, (sent[0], sent[1])

    def _zero_frames(self) -> list[can.Message]:
        return self._each("Set_Input_Torque", {"Input_Torque": 0.0})

    def _estop_frames(self, reason: EstopReason) -> list[can.Message]:
        return self._each("Estop")

    def _disarm_frames(self) -> list[can.Message]:
        return self._each("Set_Axis_State", {"Axis_Requested_State": int(AxisState.IDLE)})
