"""Tests of the emulated CiA 402 axis (drivers/backends/cia402/emulator.py), without a bus.

The axis is time-stepped (no bus, no clock), so its tests are exact: every time is given.
The torque lag and the wheel's limit are the plant's own drive: those tests run the axis on
a real :class:`plant_emulator.plant.Plant`, as the plant's personality does.
"""

from __future__ import annotations

import math

import pytest
from canopen import SdoAbortedError

from drivers.backends.cia402.emulator import AxisConfig, Cia402Axis
from drivers.backends.cia402.objects import (
    CONTROLWORD,
    GEAR_RATIO,
    MAX_TORQUE,
    MODES_OF_OPERATION,
    MODES_OF_OPERATION_DISPLAY,
    MOTOR_RATED_TORQUE,
    POSITION_ACTUAL_VALUE,
    POSITION_ENCODER_RESOLUTION,
    QUICK_STOP_OPTION_CODE,
    STATUSWORD,
    TARGET_TORQUE,
    TORQUE_ACTUAL_VALUE,
    TORQUE_SLOPE,
    VELOCITY_ACTUAL_VALUE,
    State,
    state_of,
)
from drivers.protocol import NmtCommand, NodeId
from drivers.robot import load_robot
from plant_emulator.plant import Plant
from plant_emulator.scenarios import DEFAULT_INITIAL_OFFSET, initial_state, load_scenario

PERIOD_S = 1e-3


def make_axis(**kwargs: object) -> Cia402Axis:
    return Cia402Axis(AxisConfig(node_id=1, **kwargs))  # type: ignore[arg-type]


def enable(axis: Cia402Axis, t: float = 0.0) -> None:
    """Shutdown, switch on, enable operation, by RPDO and SYNC as the host does."""
    for word in (0x06, 0x07, 0x0F):
        axis.receive_pdo({CONTROLWORD: word}, t)
        axis.sync(t)
    assert axis.state is State.OPERATION_ENABLED


def test_it_boots_switch_on_disabled_in_cyclic_synchronous_torque() -> None:
    axis = make_axis()
    assert axis.state is State.SWITCH_ON_DISABLED
    assert axis.read(STATUSWORD) == 0x0250  # switch on disabled, voltage enabled, remote
    assert axis.read(MODES_OF_OPERATION_DISPLAY) == 10
    assert axis.wheel_torque_Nm == 0.0


def test_a_synchronous_rpdo_is_acted_on_at_the_next_sync() -> None:
    axis = make_axis()
    axis.receive_pdo({CONTROLWORD: 0x06, TARGET_TORQUE: 100}, 0.0)
    assert axis.state is State.SWITCH_ON_DISABLED and axis.target_torque == 0
    axis.sync(0.001)
    assert axis.state is State.READY_TO_SWITCH_ON and axis.target_torque == 100


def test_an_event_driven_rpdo_and_an_sdo_write_act_at_once() -> None:
    axis = make_axis()
    axis.receive_pdo({CONTROLWORD: 0x06}, 0.0, synchronous=False)
    assert axis.state is State.READY_TO_SWITCH_ON
    axis.write(CONTROLWORD, 0, 0x0F, 0.0)  # 3 + 4
    assert axis.state is State.OPERATION_ENABLED
    assert state_of(axis.read(STATUSWORD) or 0) is State.OPERATION_ENABLED


def test_torque_reaches_the_wheel_only_in_operation_enabled() -> None:
    axis = make_axis(rated_torque_mNm=2000, gear_motor_revolutions=3, direction=-1)
    for word in (0x06, 0x07):
        axis.receive_pdo({CONTROLWORD: word, TARGET_TORQUE: 500}, 0.0)
        axis.sync(0.0)
        assert axis.wheel_torque_Nm == 0.0
    axis.receive_pdo({CONTROLWORD: 0x0F, TARGET_TORQUE: 500}, 0.0)
    axis.sync(0.0)
    # 500 per mille of 2 N m at the motor, times gear 3, mirrored
    assert axis.wheel_torque_Nm == pytest.approx(-3.0)
    axis.receive_pdo({CONTROLWORD: 0x07, TARGET_TORQUE: 500}, 0.0)  # disable operation
    axis.sync(0.0)
    assert axis.state is State.SWITCHED_ON and axis.wheel_torque_Nm == 0.0


def test_target_torque_is_clamped_to_max_torque_with_the_internal_limit_bit() -> None:
    axis = make_axis(max_torque_permille=800)
    enable(axis)
    axis.receive_pdo({CONTROLWORD: 0x0F, TARGET_TORQUE: -1500}, 0.0)
    axis.sync(0.0)
    assert axis.torque_permille == -800.0
    assert (axis.read(STATUSWORD) or 0) & 0x0800
    assert [name for _, name, _ in axis.pop_events()].count("cia402_1.torque_limited") == 1
    axis.receive_pdo({CONTROLWORD: 0x0F, TARGET_TORQUE: 200, MAX_TORQUE: 100}, 0.0)
    axis.sync(0.0)
    assert axis.torque_permille == 100.0  # a mapped 0x6072 acts with the same SYNC
    axis.receive_pdo({CONTROLWORD: 0x0F, TARGET_TORQUE: 50}, 0.0)
    axis.sync(0.0)
    assert not (axis.read(STATUSWORD) or 0) & 0x0800


def test_only_mode_10_is_accepted() -> None:
    axis = make_axis()
    for mode in (-1, 0, 1, 8, 9, 11):
        with pytest.raises(SdoAbortedError) as error:
            axis.write(MODES_OF_OPERATION, 0, mode, 0.0)
        assert error.value.code == 0x06090030
    axis.write(MODES_OF_OPERATION, 0, 10, 0.0)
    assert axis.read(MODES_OF_OPERATION_DISPLAY) == 10
    assert axis.refused["mode"] == 6


def test_units_position_velocity_and_torque_actual() -> None:
    axis = make_axis(encoder_increments=1000, gear_motor_revolutions=3, rated_torque_mNm=500)
    axis.measure(2.0 * math.pi, 2.0 * math.pi, 1.5)  # one wheel turn, 1 turn/s, 1.5 N m
    assert axis.read(POSITION_ACTUAL_VALUE) == 3000  # 3 motor turns of 1000 increments
    assert axis.read(VELOCITY_ACTUAL_VALUE) == 3000  # increments per second
    assert axis.read(TORQUE_ACTUAL_VALUE) == 1000  # 0.5 N m at the motor: rated
    mirrored = make_axis(encoder_increments=1000, direction=-1,
                         velocity_rev_s_per_unit=1.0 / 60.0)  # rpm
    mirrored.measure(2.0 * math.pi, 2.0 * math.pi, 0.0)
    assert mirrored.read(POSITION_ACTUAL_VALUE) == -1000
    assert mirrored.read(VELOCITY_ACTUAL_VALUE) == -60


def test_the_position_counter_rolls_over_at_32_bits() -> None:
    axis = make_axis(encoder_increments=1 << 20)
    axis.measure(2.0 * math.pi * (1 << 11), 0.0, 0.0)  # 2**31 increments
    assert axis.read(POSITION_ACTUAL_VALUE) == -(1 << 31)


def test_units_are_written_only_while_the_power_stage_is_off() -> None:
    axis = make_axis()
    axis.write(POSITION_ENCODER_RESOLUTION, 1, 4096, 0.0)
    axis.write(GEAR_RATIO, 1, 5, 0.0)
    axis.write(MOTOR_RATED_TORQUE, 0, 1234, 0.0)
    assert (axis.increments_per_motor_rev, axis.gear, axis.rated_torque_mNm) == (4096, 5, 1234)
    with pytest.raises(SdoAbortedError) as error:
        axis.write(GEAR_RATIO, 2, 0, 0.0)
    assert error.value.code == 0x06090030
    enable(axis)
    with pytest.raises(SdoAbortedError) as error:
        axis.write(MOTOR_RATED_TORQUE, 0, 1000, 0.0)
    assert error.value.code == 0x08000022 and axis.rated_torque_mNm == 1234


def quick_stopping(option: int, torque: int = 1000) -> Cia402Axis:
    axis = make_axis(quick_stop_option=option, torque_slope_permille_s=10000)
    enable(axis)
    axis.receive_pdo({CONTROLWORD: 0x0F, TARGET_TORQUE: torque}, 0.0)
    axis.sync(0.0)
    axis.receive_pdo({CONTROLWORD: 0x02}, 0.0)
    axis.sync(0.0)
    return axis


@pytest.mark.parametrize("option", [1, 2])
def test_quick_stop_ramps_the_torque_down_then_disables(option: int) -> None:
    axis = quick_stopping(option)
    assert axis.state is State.QUICK_STOP_ACTIVE and axis.torque_permille == 1000.0
    axis.step(0.05)  # 10000 per mille/s for 50 ms
    assert axis.torque_permille == pytest.approx(500.0)
    assert state_of(axis.read(STATUSWORD) or 0) is State.QUICK_STOP_ACTIVE
    axis.step(0.1)
    assert axis.state is State.SWITCH_ON_DISABLED and axis.torque_permille == 0.0


@pytest.mark.parametrize("option", [5, 6])
def test_quick_stop_5_and_6_stay_active_until_enabled_again(option: int) -> None:
    axis = quick_stopping(option, torque=-400)
    axis.step(0.02)
    assert axis.torque_permille == pytest.approx(-200.0)
    axis.step(0.2)
    assert axis.state is State.QUICK_STOP_ACTIVE and axis.torque_permille == 0.0
    axis.receive_pdo({CONTROLWORD: 0x0F}, 0.2)
    axis.sync(0.2)  # transition 16
    assert axis.state is State.OPERATION_ENABLED


@pytest.mark.parametrize(("option", "after"), [(0, State.SWITCH_ON_DISABLED),
                                               (3, State.SWITCH_ON_DISABLED),
                                               (4, State.SWITCH_ON_DISABLED),
                                               (7, State.QUICK_STOP_ACTIVE),
                                               (8, State.QUICK_STOP_ACTIVE)])
def test_quick_stop_without_a_ramp_cuts_the_torque_at_once(option: int, after: State) -> None:
    axis = quick_stopping(option)
    assert axis.state is after and axis.torque_permille == 0.0


def test_disable_voltage_ends_a_quick_stop() -> None:
    axis = quick_stopping(6)
    axis.receive_pdo({CONTROLWORD: 0x00}, 0.0)
    axis.sync(0.0)
    assert axis.state is State.SWITCH_ON_DISABLED


def test_quick_stop_option_codes_outside_0_to_8_are_refused() -> None:
    axis = make_axis()
    for value in (-1, 9):
        with pytest.raises(SdoAbortedError) as error:
            axis.write(QUICK_STOP_OPTION_CODE, 0, value, 0.0)
        assert error.value.code == 0x06090030
    axis.write(QUICK_STOP_OPTION_CODE, 0, 5, 0.0)
    axis.write(TORQUE_SLOPE, 0, 0, 0.0)
    assert axis.read(QUICK_STOP_OPTION_CODE) == 5 and axis.read(TORQUE_SLOPE) == 0


def test_the_rpdo_watchdog_faults_with_emcy_8250_and_torque_off() -> None:
    axis = make_axis()
    axis.rpdo_timeout_s = 0.1
    enable(axis, 0.0)
    axis.pop_events()
    axis.receive_pdo({CONTROLWORD: 0x0F, TARGET_TORQUE: 300}, 0.02)
    axis.sync(0.02)
    for k in range(3, 13):  # SYNCs go on, the RPDOs stop
        axis.sync(0.01 * k)
    assert axis.state is State.FAULT_REACTION_ACTIVE and axis.wheel_torque_Nm == 0.0
    assert axis.error_code == 0x8250
    assert axis.pop_emcy() == [(0x8250, 0x11)]  # generic + communication
    (level, name, text), *_ = [e for e in axis.pop_events() if e[1].endswith(".watchdog")]
    assert (level, name) == ("ERROR", "cia402_1.watchdog")
    assert text.endswith("(the last at plant time 0.0200 s): torque off at plant time "
                         "0.1200 s")
    axis.step(0.121)  # transition 14
    assert axis.state is State.FAULT
    assert state_of(axis.read(STATUSWORD) or 0) is State.FAULT


def test_the_sync_watchdog_faults_with_emcy_8100() -> None:
    axis = make_axis()
    axis.sync_timeout_s = 0.05
    enable(axis, 1.0)
    axis.receive_pdo({CONTROLWORD: 0x0F}, 1.04)  # RPDOs without SYNC
    axis.step(1.049)
    assert axis.state is State.OPERATION_ENABLED
    axis.step(1.05)
    assert axis.state is State.FAULT_REACTION_ACTIVE and axis.pop_emcy() == [(0x8100, 0x11)]


def test_the_watchdog_runs_only_with_the_power_stage_on_and_starts_on_entry() -> None:
    axis = make_axis()
    axis.rpdo_timeout_s = axis.sync_timeout_s = 0.1
    for word in (0x06, 0x07):
        axis.receive_pdo({CONTROLWORD: word}, 0.0)
        axis.sync(0.0)
    axis.step(5.0)
    assert axis.state is State.SWITCHED_ON  # no watchdog while switched on
    axis.write(CONTROLWORD, 0, 0x0F, 5.0)  # the timers start here
    axis.step(5.09)
    assert axis.state is State.OPERATION_ENABLED
    axis.step(5.1)
    assert axis.state is State.FAULT_REACTION_ACTIVE
    unguarded = make_axis()
    enable(unguarded)
    unguarded.step(100.0)
    assert unguarded.state is State.OPERATION_ENABLED  # both timers 0: off


def test_fault_reset_on_the_rising_edge_of_bit_7_clears_the_error() -> None:
    axis = make_axis()
    axis.rpdo_timeout_s = 0.1
    enable(axis)
    axis.step(0.2)
    axis.step(0.3)
    assert axis.state is State.FAULT
    axis.pop_emcy()
    axis.receive_pdo({CONTROLWORD: 0x0F}, 0.3)  # ignored in FAULT
    axis.sync(0.3)
    axis.receive_pdo({CONTROLWORD: 0x80}, 0.3)
    axis.sync(0.3)
    assert axis.state is State.SWITCH_ON_DISABLED and axis.error_code == 0
    assert axis.pop_emcy() == [(0x0000, 0)]  # error reset
    axis.receive_pdo({CONTROLWORD: 0x80}, 0.3)  # held high: nothing more
    axis.sync(0.3)
    assert axis.pop_emcy() == []
    enable(axis, 0.3)


def test_a_fault_the_node_raises_latches_like_the_watchdog() -> None:
    axis = make_axis()
    enable(axis)
    axis.fault(0x8130, "no heartbeat of node 127")
    assert axis.state is State.FAULT_REACTION_ACTIVE and axis.error_code == 0x8130
    axis.write(CONTROLWORD, 0, 0x80, 0.0)  # ignored: the reaction runs to its end first
    assert axis.state is State.FAULT_REACTION_ACTIVE
    axis.receive_pdo({CONTROLWORD: 0x00}, 0.0)
    axis.sync(0.0)  # the reaction completes, then the controlword acts
    assert axis.state is State.FAULT
    axis.receive_pdo({CONTROLWORD: 0x80}, 0.0)
    axis.sync(0.0)
    assert axis.state is State.SWITCH_ON_DISABLED


def test_power_on_restores_the_configuration() -> None:
    axis = make_axis(max_torque_permille=700)
    enable(axis)
    axis.write(MAX_TORQUE, 0, 100, 0.0)
    axis.power_on()
    assert axis.state is State.SWITCH_ON_DISABLED and axis.max_torque == 700


def test_the_configuration_is_checked() -> None:
    for kwargs, match in (({"node_id": 0}, "node_id"), ({"axis": 2}, "axis"),
                          ({"direction": 0}, "direction"), ({"gear_shaft_revolutions": 0},
                                                            "gear_shaft_revolutions"),
                          ({"quick_stop_option": 9}, "quick_stop_option")):
        with pytest.raises(ValueError, match=match):
            AxisConfig(**{"node_id": 1, **kwargs})  # type: ignore[arg-type]


# -- on the plant's drive: lag and limit -----------------------------------------------------


def make_plant() -> Plant:
    scenario = load_scenario("default", load_robot())  # the robot file's torque lag
    state = initial_state((0.0, 0.0, 0.0), DEFAULT_INITIAL_OFFSET, scenario.truth.robot)
    plant = Plant(scenario, state, PERIOD_S, seed=1)
    for drive in (NodeId.DRIVE_LEFT, NodeId.DRIVE_RIGHT):
        plant.nmt(NmtCommand.ARM, drive)
    return plant


def run_on_plant(axis: Cia402Axis, plant: Plant, target: int, cycles: int) -> list[int]:
    """CST cycles: SYNC (measure, act on the RPDO), then one period of the plant with the
    axis's torque; returns 0x6077 of each SYNC."""
    substeps = round(PERIOD_S / plant.substep_s)
    actual = []
    for k in range(cycles):
        axis.measure(0.0, 0.0, plant.truth()["tau1"])
        axis.receive_pdo({CONTROLWORD: 0x0F, TARGET_TORQUE: target}, k * PERIOD_S)
        axis.sync(k * PERIOD_S)
        actual.append(axis.read(TORQUE_ACTUAL_VALUE) or 0)
        plant.command_torque(0, axis.wheel_torque_Nm, True, k + 1)
        plant.advance(substeps)
    return actual


def test_cst_torque_follows_the_drives_first_order_lag() -> None:
    plant = make_plant()
    drives = plant.scenario.truth.drives
    axis = make_axis(rated_torque_mNm=round(drives.torque_limit_Nm * 1e3))
    enable(axis)
    actual = run_on_plant(axis, plant, 400, 12)
    lag = drives.torque_lag_s
    for k, value in enumerate(actual):  # sampled at SYNC k: the lag for k periods
        expected = 400.0 * -math.expm1(-k * PERIOD_S / lag)
        assert value == pytest.approx(expected, abs=1.0), k
    assert actual[-1] > 390


def test_the_wheels_torque_limit_holds_whatever_the_drive_asks() -> None:
    plant = make_plant()
    limit = plant.scenario.truth.drives.torque_limit_Nm
    axis = make_axis(rated_torque_mNm=round(limit * 1e3), max_torque_permille=3000)
    enable(axis)
    actual = run_on_plant(axis, plant, 3000, 40)
    assert axis.wheel_torque_Nm == pytest.approx(3.0 * limit)  # the drive asks 3x
    assert max(actual) == 1000  # the wheel gets its limit (rated torque = the limit)
    assert abs(plant.truth()["tau1"]) <= limit
