"""The motor-driver interface: the base class's policy, the native and ODrive back-ends.

The ODrive back-end runs against scripted ODrives (:class:`ScriptedODrives`) that answer
the host's frames as ODrive's CAN protocol says; every frame the host sends is decoded with
the codec and, for 0.5.6, with ODrive's own DBC.
"""

from __future__ import annotations

import dataclasses
import math
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import can
import cantools
import pytest

from drivers import codec, protocol
from drivers.backends import BUILTIN, backend_names, driver_class, make_driver
from drivers.backends.native.host import NativeDrives
from drivers.backends.odrive import ODriveSettings
from drivers.backends.odrive.codec import (
    PROTOCOLS,
    AxisError,
    AxisState,
    CanSimple,
    ControlMode,
    InputMode,
    MotorError,
    ODriveError,
)
from drivers.backends.odrive.host import ODriveDrives, native_collisions
from drivers.errors import ConfigError, DriverFaultError, WatchdogError
from drivers.protocol import EstopReason, NodeState
from drivers.robot import RobotDescription, dataclass_from_mapping

DBC_PATH = Path(__file__).with_name("data") / "odrive-cansimple.dbc"


def description(**drives: Any) -> RobotDescription:
    """The default robot with ``drives`` changed; ``odrive_<key>`` is the ODrive setting."""
    odrive = {k.removeprefix("odrive_"): v for k, v in drives.items() if k.startswith("odrive_")}
    base = RobotDescription()
    spec = dataclasses.replace(base.drives, **{k: v for k, v in drives.items()
                                               if not k.startswith("odrive_")})
    if odrive:
        spec = spec.with_settings("odrive", ODriveSettings(**odrive))
    return dataclasses.replace(base, drives=spec)


class Recorder:
    """The driver's bus: records what it sends; ``events`` records its events."""

    def __init__(self) -> None:
        self.sent: list[can.Message] = []
        self.events: list[tuple[str, str, str]] = []

    def send(self, msg: can.Message) -> None:
        self.sent.append(msg)

    def event(self, level: str, name: str, text: str) -> None:
        self.events.append((level, name, text))


# -- native back-end and the base-class policy ---------------------------------------------


def native_heartbeat(node: int, state: NodeState, error: int = 0) -> can.Message:
    return codec.make_message(f"HEARTBEAT_{protocol.NodeId(node).name}",
                                 {"state": int(state), "error": error, "counter": 0})


@pytest.fixture
def native() -> tuple[NativeDrives, Recorder]:
    rec = Recorder()
    drives = NativeDrives(rec.send, RobotDescription(), lockstep=True, events=rec.event)
    for node in (2, 3):
        drives.handle(native_heartbeat(node, NodeState.DISARMED))
    drives.arm(lambda timeout: None, 1.0)
    rec.sent.clear()
    return drives, rec


def decode_native(msg: can.Message) -> tuple[str, dict[str, float | int]]:
    frame, values = codec.FrameDecoder().decode_strict(msg)
    return frame.name, values


def test_torque_beyond_the_limit_is_clipped_counted_and_logged_once_per_episode(
        native: tuple[NativeDrives, Recorder]) -> None:
    drives, rec = native
    for tau1 in (7.0, 9.0, 1.0, -6.0):
        drives.command(tau1, 0.5)
    sent = [decode_native(m)[1]["torque"] for m in rec.sent[::2]]
    assert sent == pytest.approx([5.0, 5.0, 1.0, -5.0])
    assert drives.clipped == {"left": 3}
    clip_events = [e for e in rec.events if e[1] == "torque_clipped"]
    assert len(clip_events) == 2  # 7 -> 9 is one episode, -6 starts another
    assert "left torque 7 N m clipped to 5 N m" in clip_events[0][2]


def test_non_finite_torque_is_refused_and_nothing_is_sent(
        native: tuple[NativeDrives, Recorder]) -> None:
    drives, rec = native
    with pytest.raises(DriverFaultError, match="non-finite"):
        drives.command(math.nan, 0.0)
    assert rec.sent == []


def test_torque_frames_carry_the_cycle_seq_and_report_what_was_sent(
        native: tuple[NativeDrives, Recorder]) -> None:
    drives, rec = native
    drives.begin_cycle(65537)
    sent = drives.command(1.23456, -0.5)
    names = [decode_native(m) for m in rec.sent]
    assert [n for n, _ in names] == ["TORQUE_L", "TORQUE_R"]
    assert all(v["seq"] == 1 and v["flags"] == 1 for _, v in names)
    assert sent == pytest.approx((1.235, -0.5))


def test_disarm_sends_zero_torque_estop_and_disarm_once(
        native: tuple[NativeDrives, Recorder]) -> None:
    drives, rec = native
    drives.begin_cycle(9)
    assert drives.disarm(estop=EstopReason.SENSOR_WATCHDOG)
    frames = [decode_native(m) for m in rec.sent]
    assert [n for n, _ in frames] == ["TORQUE_L", "TORQUE_R", "ESTOP", "NMT"]
    assert frames[0][1] == {"torque": 0.0, "seq": 10, "flags": 0}
    assert frames[3][1]["command"] == protocol.NmtCommand.DISARM
    rec.sent.clear()
    assert not drives.disarm()
    assert rec.sent == [] and not drives.armed
    drives.command(3.0, 3.0)  # disarmed: zero, not enabled
    assert all(decode_native(m)[1]["torque"] == 0 and decode_native(m)[1]["flags"] == 0
               for m in rec.sent)


def test_native_encoder_frames_of_another_cycle_are_stale(
        native: tuple[NativeDrives, Recorder]) -> None:
    drives, _ = native
    drives.begin_cycle(5)
    enc = {"position": 100, "velocity": 1.5, "seq": 4}
    drives.handle(codec.make_message("ENCODER_L", enc))
    drives.handle(codec.make_message("ENCODER_L", {**enc, "seq": 5}))
    drives.handle(codec.make_message("ENCODER_L", {**enc, "seq": 5}))
    left, right = drives.wheel_samples()
    assert drives.stale_frames == 1 and drives.duplicate_frames == 1
    assert left is not None and right is None
    assert left.angle_rad == pytest.approx(100 * 2 * math.pi / 16384) and left.seq == 5


def test_native_faults_are_named_and_a_faulted_drive_stops_the_run() -> None:
    drives = NativeDrives(Recorder().send, RobotDescription())
    drives.handle(native_heartbeat(2, NodeState.FAULT, int(protocol.ErrorBits.WATCHDOG)))
    drives.handle(native_heartbeat(3, NodeState.ARMED))
    assert drives.fault_names() == ["drive_left: WATCHDOG"]
    fault = drives.fault(now=0.0, heartbeat_timeout_s=1e9)
    assert fault is not None and isinstance(fault.error, DriverFaultError)
    assert str(fault.error) == "drive_left (node 2) reports FAULT: WATCHDOG (error bits 0x0001)"


def test_unknown_backend_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="expected --drives to be one of native, cia402, "
                       "odrive, but got 'canopen'"):
        driver_class("canopen")
    assert backend_names()[0] == "native"
    assert {"native", "odrive", "cia402"} <= set(backend_names())
    assert set(BUILTIN) == {"native", "odrive", "cia402"}


def test_a_backend_is_imported_only_when_asked_for() -> None:
    code = ("import sys, drivers.backends, controller.node; "
            "print('drivers.backends.odrive.host' in sys.modules); "
            "drivers.backends.driver_class('odrive'); "
            "print('drivers.backends.odrive.host' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["False", "True"]


def test_lockstep_is_refused_for_asynchronous_drives() -> None:
    with pytest.raises(ConfigError, match=r"ODrive drives have no SYNC; lock-step needs "
                                          r"synchronous drives \(--drives native\)"):
        make_driver("odrive", Recorder().send, RobotDescription(), lockstep=True)


# -- ODrive back-end -----------------------------------------------------------------------


class ScriptedODrives:
    """Two ODrives as the host sees them: they answer Set_Axis_State with heartbeats.

    :param fail: node id that refuses CLOSED_LOOP_CONTROL with ``error`` bits (and, 0.5.6,
        a motor error answered on Get_Motor_Error)
    """

    def __init__(self, protocol_version: str, nodes: tuple[int, int] = (0, 1),
                 fail: int | None = None, error: int = 0, motor_error: int = 0) -> None:
        self.codec = CanSimple(protocol_version)
        self.nodes = nodes
        self.state = {n: AxisState.IDLE for n in nodes}
        self.fail, self.error, self.motor_error = fail, error, motor_error
        self.seen = 0
        self.drives: ODriveDrives | None = None
        #: whether the ODrives send encoder estimates (encoder_msg_rate_ms not 0)
        self.streaming = True

    def heartbeat(self, node: int, state: AxisState, error: int = 0) -> can.Message:
        values: dict[str, float | int] = {"Axis_Error": error, "Axis_State": int(state),
                                          "Trajectory_Done_Flag": 0}
        if self.codec.protocol == "0.6":
            values["Procedure_Result"] = 0
        else:
            values.update(Motor_Error_Flag=int(bool(self.motor_error and node == self.fail)),
                          Encoder_Error_Flag=0, Controller_Error_Flag=0)
        return self.codec.message(node, "Heartbeat", values)

    def estimates(self, node: int, pos: float, vel: float) -> can.Message:
        msg = self.codec.message(node, "Get_Encoder_Estimates",
                                 {"Pos_Estimate": pos, "Vel_Estimate": vel})
        msg.timestamp = 1000.0
        return msg

    def attach(self, drives: ODriveDrives, rec: Recorder) -> None:
        self.drives, self.rec = drives, rec
        for node in self.nodes:
            drives.handle(self.heartbeat(node, AxisState.IDLE))

    def pump(self, timeout: float) -> None:
        """Answer what the host sent since the last call, as the ODrives would."""
        assert self.drives is not None
        new, self.seen = self.rec.sent[self.seen:], len(self.rec.sent)
        for msg in new:
            decoded = self.codec.decode(msg)
            assert decoded is not None, msg
            node, name, values = decoded
            if name == "Set_Axis_State":
                wanted = AxisState(int(values["Axis_Requested_State"]))
                self.state[node] = AxisState.IDLE if node == self.fail else wanted
            elif name == "Get_Motor_Error" and msg.is_remote_frame:
                self.drives.handle(self.codec.message(node, "Get_Motor_Error",
                                                      {"Motor_Error": self.motor_error}))
            elif name == "Get_Error" and msg.is_remote_frame:
                self.drives.handle(self.codec.message(node, "Get_Error", {
                    "Active_Errors": self.error, "Disarm_Reason": self.error}))
        for node in self.nodes:
            error = self.error if node == self.fail else 0
            self.drives.handle(self.heartbeat(node, self.state[node], error))
            if self.streaming:
                self.drives.handle(self.estimates(node, 0.25, 0.5))


def odrive(protocol_version: str = "0.6", **kwargs: object
           ) -> tuple[ODriveDrives, Recorder, ScriptedODrives]:
    rec = Recorder()
    drives = ODriveDrives(rec.send, description(odrive_protocol=protocol_version, **kwargs),
                          events=rec.event)
    nodes = drives.description.drives.settings("odrive").node_ids
    script = ScriptedODrives(protocol_version, nodes)
    script.attach(drives, rec)
    return drives, rec, script


def decoded(codec: CanSimple, frames: list[can.Message]) -> list[tuple[int, str, dict]]:
    out = []
    for msg in frames:
        result = codec.decode(msg)
        assert result is not None
        out.append(result)
    return out


@pytest.mark.parametrize("version", PROTOCOLS)
def test_arming_clears_errors_sets_torque_passthrough_and_closes_the_loop(version: str) -> None:
    drives, rec, script = odrive(version)
    drives.arm(script.pump, 1.0)
    assert drives.armed
    frames = decoded(script.codec, rec.sent)
    first = [(node, name) for node, name, _ in frames[:8]]
    assert first == [(n, m) for n in (0, 1) for m in (
        "Clear_Errors", "Set_Controller_Mode", "Set_Input_Torque", "Set_Axis_State")]
    mode = frames[1][2]
    assert mode == {"Control_Mode": ControlMode.TORQUE_CONTROL,
                    "Input_Mode": InputMode.PASSTHROUGH}
    assert frames[3][2] == {"Axis_Requested_State": AxisState.CLOSED_LOOP_CONTROL}
    # while waiting for the heartbeats, zero torques keep ODrive's watchdog fed
    assert {(node, name, values["Input_Torque"]) for node, name, values in frames[8:]} == {
        (0, "Set_Input_Torque", 0.0), (1, "Set_Input_Torque", 0.0)}


def test_arming_frames_decode_with_odrives_dbc_for_0_5_6() -> None:
    db = cantools.database.load_file(DBC_PATH)
    assert isinstance(db, cantools.database.can.Database)
    drives, rec, script = odrive("0.5.6")
    drives.arm(script.pump, 1.0)
    drives.command(1.0, 1.0)
    drives.disarm()
    names = set()
    for msg in rec.sent:
        message = db.get_message_by_frame_id(msg.arbitration_id)
        names.add(message.name)
        if message.signals:
            db.decode_message(msg.arbitration_id, bytes(msg.data).ljust(message.length, b"\0"))
        assert len(msg.data) == message.length
    assert names == {f"Axis{a}_{m}" for a in (0, 1) for m in (
        "Clear_Errors", "Set_Controller_Mode", "Set_Input_Torque", "Set_Axis_State")}


@pytest.mark.parametrize("version, setting", [("0.6", "encoder_msg_rate_ms"),
                                              ("0.5.6", "encoder_rate_ms")])
def test_an_arm_without_encoder_estimates_names_the_odrivetool_setting_of_the_protocol(
        version: str, setting: str) -> None:
    drives, _, script = odrive(version)
    script.streaming = False
    with pytest.raises(DriverFaultError) as info:
        drives.arm(script.pump, 0.1)
    assert str(info.value) == (
        "no encoder estimates from ODrive node 0 (left) and ODrive node 1 (right) within "
        f"0.1 s: is axis.config.can.{setting} set (not 0)?")


def test_a_closed_loop_heartbeat_from_before_the_request_does_not_confirm_the_arm() -> None:
    drives, _, script = odrive()
    for node in (0, 1):  # left over from an earlier run
        drives.handle(script.heartbeat(node, AxisState.CLOSED_LOOP_CONTROL))
        drives.handle(script.estimates(node, 0.0, 0.0))
    script.fail, script.error = 0, 0  # node 0 stays IDLE, without an error
    with pytest.raises(DriverFaultError, match=r"ODrive node 0 \(left\) did not enter "
                                               r"CLOSED_LOOP_CONTROL within 0.1 s"):
        drives.arm(script.pump, 0.1)


def test_a_stop_requested_while_the_drives_arm_sets_them_idle() -> None:
    drives, rec, script = odrive()
    script.fail, script.error = 0, 0  # node 0 never confirms: the host keeps waiting

    def pump(timeout: float) -> None:
        script.pump(timeout)
        raise KeyboardInterrupt  # drivers.cli.StopRequest.check, in the node's receive

    with pytest.raises(KeyboardInterrupt):
        drives.arm(pump, 1.0)
    last = decoded(script.codec, rec.sent[-2:])
    assert [(n, name, v) for n, name, v in last] == [
        (n, "Set_Axis_State", {"Axis_Requested_State": AxisState.IDLE}) for n in (0, 1)]
    assert not drives.armed


@pytest.mark.parametrize("version, error, names", [
    ("0.6", int(ODriveError.DC_BUS_UNDER_VOLTAGE | ODriveError.WATCHDOG_TIMER_EXPIRED),
     "axis errors DC_BUS_UNDER_VOLTAGE, WATCHDOG_TIMER_EXPIRED"),
    ("0.5.6", int(AxisError.MOTOR_FAILED), "axis errors MOTOR_FAILED; motor errors DRV_FAULT"),
])
def test_an_axis_that_fails_to_arm_is_named_with_its_errors_and_set_idle(
        version: str, error: int, names: str) -> None:
    drives, rec, script = odrive(version)
    script.fail, script.error = 1, error
    script.motor_error = int(MotorError.DRV_FAULT)
    with pytest.raises(DriverFaultError) as info:
        drives.arm(script.pump, 0.1)
    text = str(info.value)
    assert "\n" not in text
    assert text.startswith("ODrive node 1 (right) did not enter CLOSED_LOOP_CONTROL")
    assert f"IDLE, {names}" in text
    last = decoded(script.codec, rec.sent[-2:])
    assert [(n, name, v) for n, name, v in last] == [
        (n, "Set_Axis_State", {"Axis_Requested_State": AxisState.IDLE}) for n in (0, 1)]
    assert not drives.armed


def test_every_command_feeds_both_watchdogs_with_motor_torque_through_gear_and_direction(
        ) -> None:
    drives, rec, script = odrive(gear_ratio=4.0, direction=(1, -1))
    drives.arm(script.pump, 1.0)
    rec.sent.clear()
    for _ in range(3):
        sent = drives.command(2.0, 3.0)
    frames = decoded(script.codec, rec.sent)
    assert [(n, name) for n, name, _ in frames] == [(0, "Set_Input_Torque"),
                                                   (1, "Set_Input_Torque")] * 3
    assert [v["Input_Torque"] for _, _, v in frames[:2]] == pytest.approx([0.5, -0.75])
    assert sent == pytest.approx((2.0, 3.0))


def test_encoder_estimates_become_wheel_angles_and_rates() -> None:
    drives, _, script = odrive(gear_ratio=2.0, direction=(1, -1))
    drives.handle(script.estimates(0, 1.0, 0.5))
    drives.handle(script.estimates(1, 1.0, 0.5))
    left, right = drives.wheel_samples()
    assert left is not None and right is not None
    assert (left.angle_rad, left.rate_rad_s) == pytest.approx((math.pi, math.pi / 2))
    assert (right.angle_rad, right.rate_rad_s) == pytest.approx((-math.pi, -math.pi / 2))
    assert left.stamp_s == 1000.0 and left.age_s(1000.25) == pytest.approx(0.25)


@pytest.mark.parametrize("version, error, expected", [
    ("0.6", int(ODriveError.WATCHDOG_TIMER_EXPIRED), ["right: WATCHDOG_TIMER_EXPIRED"]),
    ("0.5.6", int(AxisError.WATCHDOG_TIMER_EXPIRED), ["right: WATCHDOG_TIMER_EXPIRED"]),
])
def test_an_axis_error_while_armed_is_a_named_fault(version: str, error: int,
                                                    expected: list[str]) -> None:
    drives, _, script = odrive(version)
    drives.arm(script.pump, 1.0)
    assert drives.fault(now=float("-inf"), heartbeat_timeout_s=math.inf) is None
    drives.handle(script.heartbeat(1, AxisState.IDLE, error))
    fault = drives.fault(now=float("-inf"), heartbeat_timeout_s=math.inf)
    assert fault is not None and isinstance(fault.error, DriverFaultError)
    assert str(fault.error) == ("ODrive fault: ODrive node 1 (right): IDLE, axis errors "
                                "WATCHDOG_TIMER_EXPIRED")
    assert drives.fault_names() == expected


def test_a_silent_odrive_is_a_watchdog_fault_that_estops() -> None:
    drives, rec, script = odrive()
    drives.arm(script.pump, 1.0)
    fault = drives.fault(now=1e12, heartbeat_timeout_s=0.5)
    assert fault is not None and isinstance(fault.error, WatchdogError)
    assert fault.estop is EstopReason.HEARTBEAT_LOST
    rec.sent.clear()
    drives.disarm(estop=fault.estop)
    names = [(n, name) for n, name, _ in decoded(script.codec, rec.sent)]
    assert names == [(0, "Set_Input_Torque"), (1, "Set_Input_Torque"), (0, "Estop"),
                     (1, "Estop"), (0, "Set_Axis_State"), (1, "Set_Axis_State")]


def test_a_frame_too_short_is_rejected_and_counted() -> None:
    drives, _, _ = odrive()
    short = can.Message(arbitration_id=0x009, data=b"\x00\x00", is_extended_id=False)
    assert not drives.handle(short)
    assert drives.rejected == {"wrong_dlc": 1}
    assert drives.last_rejection is not None and "Get_Encoder_Estimates" in drives.last_rejection[2]


@pytest.mark.parametrize("node, frame", [(4, "SYNC (0x080)"), (12, "ENCODER_L (0x181)"),
                                         (16, "TORQUE_L (0x201)"),
                                         (56, "HEARTBEAT_CONTROLLER (0x701)")])
def test_node_ids_colliding_with_native_frames_are_refused(node: int, frame: str) -> None:
    with pytest.raises(ConfigError, match=rf"ODrive node id {node} \(right\) collides with "
                                          rf"native frames on the bus: .*{re.escape(frame)}"):
        ODriveDrives(Recorder().send, description(odrive_node_ids=(1, node)))


def test_the_default_node_ids_do_not_collide() -> None:
    assert native_collisions((0, 1)) == {}
    ids = ODriveDrives.frame_ids(RobotDescription())
    assert 0x001 in ids and 0x029 in ids  # heartbeat of node 0, estimates of node 1
    assert 0x00E not in ids  # Set_Input_Torque is the host's own


def test_the_odrive_table_knows_the_codecs_protocols() -> None:
    for version in PROTOCOLS:
        loaded = dataclass_from_mapping(RobotDescription, {"drives": {"odrive": {
            "protocol": version}}}, "robot")
        assert loaded.drives.settings("odrive") == ODriveSettings(protocol=version)
    with pytest.raises(ConfigError, match='"drives.odrive.protocol"'):
        dataclass_from_mapping(RobotDescription, {"drives": {"odrive": {"protocol": "0.4"}}},
                               "robot")
