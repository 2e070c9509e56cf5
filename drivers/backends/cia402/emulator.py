"""One emulated CiA 402 axis in cyclic synchronous torque mode, time-stepped, without a bus.

:class:`Cia402Axis` owns no bus, no object dictionary and no clock: the caller (the plant's
personality, :mod:`drivers.backends.cia402.plant`, which puts it behind a
``canopen.LocalNode``) hands it what the bus brought -- an SDO write (:meth:`Cia402Axis.write`,
acted on at once), the mapped objects of an RPDO (:meth:`Cia402Axis.receive_pdo`, latched
until the next SYNC for a synchronous RPDO), a SYNC (:meth:`Cia402Axis.sync`) -- and runs its
timers with :meth:`Cia402Axis.step`, always with the time "now" [s]. It reads its wheel from
:meth:`Cia402Axis.measure` and answers :meth:`Cia402Axis.read` for the TPDOs and SDO uploads.
So it is deterministic and testable alone.

Behaviour (CiA 402; where the emulation simplifies, it says so):

* The state machine of :mod:`~drivers.backends.cia402.objects` (transitions 2-16); the axis
  boots through NOT_READY_TO_SWITCH_ON into SWITCH_ON_DISABLED (0, 1) at once.
* One mode: cyclic synchronous torque (0x6060 = 10, the power-on value); any other value is
  refused (SDO abort 0x06090030). In OPERATION_ENABLED the motor gets the target torque
  0x6071 clamped to ±0x6072 max torque (both per mille of 0x6076 motor rated torque, mN m);
  statusword bit 11 (internal limit) says when the clamp acts. The torque lag, the wheel's
  torque limit and friction are the plant's own (:class:`plant_emulator.devices.MotorDrive`
  and the truth model, the ``[drives]`` table): :attr:`Cia402Axis.wheel_torque_Nm` is the
  command handed to it, and 0x6077 torque actual value reports what it applies.
* Quick stop (transition 11) follows 0x605A: 0 disables the drive function at once
  (SWITCH_ON_DISABLED, torque off); 1, 2, 5, 6 ramp the torque to zero at 0x6087 torque slope
  [per mille/s] (in torque mode "slow down" is a torque ramp here); 3, 4, 7, 8 (at the current
  or voltage limit) cut it at once. Once the torque is zero, 1-4 end in SWITCH_ON_DISABLED
  (transition 12) and 5-8 stay in QUICK_STOP_ACTIVE until disable voltage (12) or enable
  operation (16).
* Faults: the fault reaction cuts the torque at once (FAULT_REACTION_ACTIVE, transition 13),
  and the next :meth:`~Cia402Axis.step` or :meth:`~Cia402Axis.sync` completes it (FAULT, 14).
  0x603F holds the error code and an EMCY is queued (:meth:`~Cia402Axis.pop_emcy`); fault
  reset (rising edge of controlword bit 7, 15) clears them and queues the EMCY "error reset".
* The communication watchdog (:mod:`~drivers.backends.cia402.objects`' docstring): while the
  power stage is on (OPERATION_ENABLED, QUICK_STOP_ACTIVE), no RPDO for
  :attr:`~Cia402Axis.rpdo_timeout_s` faults with EMCY 0x8250 (RPDO timeout), no SYNC for
  :attr:`~Cia402Axis.sync_timeout_s` with 0x8100 (communication); 0 disables either. The
  timers start on entering OPERATION_ENABLED.

Units (the drive sees the *motor*): positions in encoder increments (0x608F increments per
motor revolution), velocities in increments/s (or the configured rpm unit), torques per mille
of 0x6076 at the motor; 0x6091 (motor revolutions : shaft revolutions) and ``direction``
(+1, or -1 for the mirrored motor) convert to the wheel, as the ODrive emulator does.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass

from canopen import SdoAbortedError

from drivers.backends.cia402.objects import (
    ABORT_DEVICE_STATE,
    ABORT_VALUE_RANGE,
    CONTROLWORD,
    CYCLIC_SYNCHRONOUS_TORQUE,
    EMCY_COMMUNICATION,
    EMCY_NO_ERROR,
    EMCY_RPDO_TIMEOUT,
    ERROR_CODE,
    ERROR_REGISTER_COMMUNICATION,
    ERROR_REGISTER_GENERIC,
    GEAR_RATIO,
    MAX_TORQUE,
    MODES_OF_OPERATION,
    MODES_OF_OPERATION_DISPLAY,
    MOTOR_RATED_TORQUE,
    POSITION_ACTUAL_VALUE,
    POSITION_ENCODER_RESOLUTION,
    QUICK_STOP_OPTION_CODE,
    QUICK_STOP_STAYS,
    STATUSWORD,
    TARGET_TORQUE,
    TORQUE_ACTUAL_VALUE,
    TORQUE_SLOPE,
    VELOCITY_ACTUAL_VALUE,
    State,
    command_of,
    emcy_name,
    next_state,
    statusword_of,
)
from plant_emulator.devices import Event

#: objects (axis A's index) the axis can receive in an RPDO
RPDO_OBJECTS = frozenset({CONTROLWORD, TARGET_TORQUE, MAX_TORQUE})
#: objects (axis A's index) the axis can send in a TPDO (0x1001, the node's, besides)
TPDO_OBJECTS = frozenset({ERROR_CODE, STATUSWORD, MODES_OF_OPERATION_DISPLAY,
                          POSITION_ACTUAL_VALUE, VELOCITY_ACTUAL_VALUE, TORQUE_ACTUAL_VALUE})
#: the power stage is on
_POWERED = frozenset({State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE})
#: unit objects that cannot change while the power stage is on
_UNIT_OBJECTS = frozenset({MOTOR_RATED_TORQUE, POSITION_ENCODER_RESOLUTION, GEAR_RATIO})
#: quick stop option codes that cut the torque at once (at the current or voltage limit)
_QUICK_STOP_AT_ONCE = frozenset({3, 4, 7, 8})

_TURN_RAD = 2.0 * math.pi
_TIME_EPS_S = 1e-9
_I16 = (-0x8000, 0x7FFF)
_I32 = (-0x80000000, 0x7FFFFFFF)


@dataclass(frozen=True)
class AxisConfig:
    """The power-on configuration of one emulated axis (the values its objects start with).

    Raises
    ------
    ValueError
        At construction, for a value out of range (the field is named).
    """

    #: CANopen node id, 1..127
    node_id: int
    #: 0: axis A (0x6000...), 1: axis B of a dual-axis node (+0x800)
    axis: int = 0
    #: 0x6076 motor rated torque [mN m]
    rated_torque_mNm: int = 5000
    #: 0x6072 max torque [per mille of rated]
    max_torque_permille: int = 1000
    #: 0x608F sub 1 / sub 2: encoder increments per motor revolutions
    encoder_increments: int = 16384
    encoder_motor_revolutions: int = 1
    #: 0x6091 sub 1 / sub 2: motor revolutions per shaft (wheel) revolutions
    gear_motor_revolutions: int = 1
    gear_shaft_revolutions: int = 1
    #: sign from motor rotation to forward wheel rotation (+1, or -1 for a mirrored motor)
    direction: int = 1
    #: motor revolutions per second of one 0x606C unit (None: increments per second)
    velocity_rev_s_per_unit: float | None = None
    #: 0x605A quick stop option code
    quick_stop_option: int = 2
    #: 0x6087 torque slope [per mille/s] of the quick-stop ramp
    torque_slope_permille_s: int = 10000

    def __post_init__(self) -> None:
        if not isinstance(self.node_id, int) or not 1 <= self.node_id <= 127:
            raise ValueError(f"Expected node_id in 1..127, but got {self.node_id!r}")
        if self.axis not in (0, 1):
            raise ValueError(f"Expected axis 0 (A) or 1 (B), but got {self.axis!r}")
        if self.direction not in (1, -1):
            raise ValueError(f"Expected direction +1 or -1, but got {self.direction!r}")
        for name in ("rated_torque_mNm", "encoder_increments", "encoder_motor_revolutions",
                     "gear_motor_revolutions", "gear_shaft_revolutions"):
            value = getattr(self, name)
            if not isinstance(value, int) or not 0 < value <= 0xFFFFFFFF:
                raise ValueError(f"Expected {name} to be an integer in 1..2**32-1, but got "
                                 f"{value!r}")
        if not 0 <= self.max_torque_permille <= 0xFFFF:
            raise ValueError(f"Expected max_torque_permille in 0..65535, but got "
                             f"{self.max_torque_permille!r}")
        if not 0 <= self.quick_stop_option <= 8:
            raise ValueError(f"Expected quick_stop_option in 0..8, but got "
                             f"{self.quick_stop_option!r}")
        if not 0 <= self.torque_slope_permille_s <= 0xFFFFFFFF:
            raise ValueError(f"Expected torque_slope_permille_s in 0..2**32-1, but got "
                             f"{self.torque_slope_permille_s!r}")
        unit = self.velocity_rev_s_per_unit
        if unit is not None and not (math.isfinite(unit) and unit > 0.0):
            raise ValueError(f"Expected velocity_rev_s_per_unit > 0 or None, but got {unit!r}")

    @property
    def name(self) -> str:
        """How events name the axis: ``cia402_<node>``, axis B ``cia402_<node>b``."""
        return f"cia402_{self.node_id}{'b' if self.axis else ''}"


class Cia402Axis:
    """One emulated CiA 402 axis (see the module docstring).

    Parameters
    ----------
    config
        The axis' power-on configuration.
    """

    def __init__(self, config: AxisConfig) -> None:
        #: the power-on configuration
        self.config = config
        #: how events name the axis
        self.name = config.name
        #: events ``(level, name, text)`` since the last :meth:`pop_events`
        self.events: list[Event] = []
        #: RPDO watchdog: no RPDO for this long in a powered state faults [s]; 0: off
        self.rpdo_timeout_s = 0.0
        #: SYNC watchdog: no SYNC for this long in a powered state faults [s]; 0: off
        self.sync_timeout_s = 0.0
        #: commands the axis refused, per reason
        self.refused: Counter[str] = Counter()
        self._emcy: list[tuple[int, int]] = []
        self._wheel_angle_rad = 0.0
        self._wheel_speed_rad_s = 0.0
        self._applied_wheel_torque_Nm = 0.0
        self.power_on()

    def power_on(self) -> None:
        """The state after power-on or NMT reset node: SWITCH_ON_DISABLED, the configured
        values, no error (transitions 0 and 1 at once)."""
        config = self.config
        #: the power-drive state
        self.state = State.SWITCH_ON_DISABLED
        #: the controlword last acted on, and the one before it (for bit 7's edge)
        self.controlword = 0
        self._previous_controlword = 0
        #: 0x6071 target torque [per mille], as received
        self.target_torque = 0
        #: 0x6072 max torque [per mille]
        self.max_torque = config.max_torque_permille
        #: 0x6076 motor rated torque [mN m]
        self.rated_torque_mNm = config.rated_torque_mNm
        #: 0x608F: encoder increments per motor revolutions
        self.encoder_resolution = (config.encoder_increments, config.encoder_motor_revolutions)
        #: 0x6091: motor revolutions per shaft revolutions
        self.gear_ratio = (config.gear_motor_revolutions, config.gear_shaft_revolutions)
        #: 0x605A quick stop option code, 0x6087 torque slope [per mille/s]
        self.quick_stop_option = config.quick_stop_option
        self.torque_slope = config.torque_slope_permille_s
        #: 0x603F error code of the latched fault (0: none)
        self.error_code = 0
        #: the node's error register bits this axis sets (0x1001)
        self.error_register = 0
        self._latched: dict[int, int] = {}
        self._ramp_permille = 0.0  # the quick-stop torque [per mille]
        self._last_rpdo_s = 0.0
        self._last_sync_s = 0.0
        self._last_step_s: float | None = None
        self._reacting = False  # FAULT_REACTION_ACTIVE entered, to complete at the next call
        self._clamping = False

    # -- outputs --------------------------------------------------------------------------

    @property
    def gear(self) -> float:
        """Motor revolutions per wheel revolution (0x6091)."""
        motor, shaft = self.gear_ratio
        return motor / shaft

    @property
    def increments_per_motor_rev(self) -> float:
        """Encoder increments per motor revolution (0x608F)."""
        increments, revolutions = self.encoder_resolution
        return increments / revolutions

    @property
    def torque_permille(self) -> float:
        """Torque the axis commands the motor now [per mille of rated, at the motor]."""
        if self.state == State.OPERATION_ENABLED:
            limit = self.max_torque
            return float(min(limit, max(-limit, self.target_torque)))
        if self.state == State.QUICK_STOP_ACTIVE:
            return self._ramp_permille
        return 0.0

    @property
    def wheel_torque_Nm(self) -> float:
        """:attr:`torque_permille` at the wheel [N m]: times rated torque and gear ratio,
        signed by direction."""
        motor_Nm = self.torque_permille * self.rated_torque_mNm * 1e-6
        return self.config.direction * self.gear * motor_Nm

    def measure(self, wheel_angle_rad: float, wheel_speed_rad_s: float,
                applied_wheel_torque_Nm: float) -> None:
        """Feed the axis its wheel: angle [rad], speed [rad/s] (forward positive, as the
        wheel's encoder reads them) and the torque the motor applies now [N m at the wheel].
        """
        self._wheel_angle_rad = wheel_angle_rad
        self._wheel_speed_rad_s = wheel_speed_rad_s
        self._applied_wheel_torque_Nm = applied_wheel_torque_Nm

    @property
    def statusword(self) -> int:
        """0x6041 now."""
        enabled = self.state == State.OPERATION_ENABLED
        return statusword_of(self.state, internal_limit=enabled and self._clamping,
                             follows_command=enabled)

    def read(self, index: int, subindex: int = 0) -> int | None:
        """The value of axis object ``index`` (axis A's index) now, or None for an object
        the axis does not hold (the object dictionary's value stands)."""
        direction, motor_revs_per_rad = self.config.direction, self.gear / _TURN_RAD
        if index == STATUSWORD:
            return self.statusword
        if index == POSITION_ACTUAL_VALUE:
            increments = (direction * self._wheel_angle_rad * motor_revs_per_rad
                          * self.increments_per_motor_rev)
            return _wrap_i32(round(increments))
        if index == VELOCITY_ACTUAL_VALUE:
            motor_rev_s = direction * self._wheel_speed_rad_s * motor_revs_per_rad
            unit = self.config.velocity_rev_s_per_unit
            value = (motor_rev_s * self.increments_per_motor_rev if unit is None
                     else motor_rev_s / unit)
            return _clamp(round(value), _I32)
        if index == TORQUE_ACTUAL_VALUE:
            motor_Nm = direction * self._applied_wheel_torque_Nm / self.gear
            return _clamp(round(motor_Nm * 1e6 / self.rated_torque_mNm), _I16)
        values = {
            CONTROLWORD: self.controlword, TARGET_TORQUE: self.target_torque,
            MAX_TORQUE: self.max_torque, ERROR_CODE: self.error_code,
            MODES_OF_OPERATION: CYCLIC_SYNCHRONOUS_TORQUE,
            MODES_OF_OPERATION_DISPLAY: CYCLIC_SYNCHRONOUS_TORQUE,
            MOTOR_RATED_TORQUE: self.rated_torque_mNm,
            QUICK_STOP_OPTION_CODE: self.quick_stop_option, TORQUE_SLOPE: self.torque_slope}
        if index in values:
            return values[index]
        if index == POSITION_ENCODER_RESOLUTION and subindex in (1, 2):
            return self.encoder_resolution[subindex - 1]
        if index == GEAR_RATIO and subindex in (1, 2):
            return self.gear_ratio[subindex - 1]
        return None

    def pop_events(self) -> list[Event]:
        """Return the events since the last call, oldest first, and forget them."""
        events, self.events = self.events, []
        return events

    def pop_emcy(self) -> list[tuple[int, int]]:
        """Return the EMCYs to send, ``(error code, error register bits)``, oldest first."""
        emcy, self._emcy = self._emcy, []
        return emcy

    # -- inputs ---------------------------------------------------------------------------

    def write(self, index: int, subindex: int, value: int, now_s: float) -> None:
        """Write axis object ``index`` (axis A's index) by SDO at ``now_s`` [s]: acted on
        at once (a controlword moves the state machine now).

        Raises
        ------
        canopen.SdoAbortedError
            0x06090030 for a value out of range (a mode other than 10, a quick stop option
            code outside 0..8, a unit of 0), 0x08000022 for a unit changed while the power
            stage is on. Objects the axis does not hold are not checked here.
        """
        if index in _UNIT_OBJECTS and self.state in _POWERED:
            self._refuse("device_state", f"{index:#06x} cannot change in {self.state.value}",
                         ABORT_DEVICE_STATE)
        if index == MODES_OF_OPERATION and value != CYCLIC_SYNCHRONOUS_TORQUE:
            self._refuse("mode", f"mode of operation {value} refused: only cyclic "
                         f"synchronous torque ({CYCLIC_SYNCHRONOUS_TORQUE}) is emulated",
                         ABORT_VALUE_RANGE)
        if index == QUICK_STOP_OPTION_CODE and not 0 <= value <= 8:
            self._refuse("quick_stop_option", f"quick stop option code {value} refused "
                         "(0..8)", ABORT_VALUE_RANGE)
        if index in _UNIT_OBJECTS and value <= 0:
            self._refuse("unit", f"{index:#06x} sub {subindex} = {value} refused (> 0)",
                         ABORT_VALUE_RANGE)
        if index == CONTROLWORD:
            self._apply_controlword(value, now_s)
        elif index == TARGET_TORQUE:
            self.target_torque = value
        elif index == MAX_TORQUE:
            self.max_torque = value
        elif index == QUICK_STOP_OPTION_CODE:
            self.quick_stop_option = value
        elif index == TORQUE_SLOPE:
            self.torque_slope = value
        elif index == MOTOR_RATED_TORQUE:
            self.rated_torque_mNm = value
        elif index == POSITION_ENCODER_RESOLUTION and subindex in (1, 2):
            resolution = list(self.encoder_resolution)
            resolution[subindex - 1] = value
            self.encoder_resolution = (resolution[0], resolution[1])
        elif index == GEAR_RATIO and subindex in (1, 2):
            ratio = list(self.gear_ratio)
            ratio[subindex - 1] = value
            self.gear_ratio = (ratio[0], ratio[1])

    def receive_pdo(self, values: Mapping[int, int], now_s: float, *,
                    synchronous: bool = True) -> None:
        """Receive the :data:`RPDO_OBJECTS` an RPDO carries (axis A's index -> value) at
        ``now_s`` [s]: latched until the next :meth:`sync` (a synchronous RPDO), or acted on
        at once. Every RPDO feeds the RPDO watchdog."""
        self._last_rpdo_s = now_s
        if synchronous:
            self._latched.update(values)
        else:
            self._apply(values, now_s)

    def sync(self, now_s: float) -> None:
        """A SYNC at ``now_s`` [s]: act on the latched RPDO values, feed the SYNC watchdog."""
        self._complete_reaction()
        self._last_sync_s = now_s
        latched, self._latched = self._latched, {}
        self._apply(latched, now_s)
        self.step(now_s)

    def _apply(self, values: Mapping[int, int], now_s: float) -> None:
        if TARGET_TORQUE in values:
            self.target_torque = values[TARGET_TORQUE]
        if MAX_TORQUE in values:
            self.max_torque = values[MAX_TORQUE]
        if CONTROLWORD in values:
            self._apply_controlword(values[CONTROLWORD], now_s)

    # -- time -----------------------------------------------------------------------------

    def step(self, now_s: float) -> None:
        """Run the axis up to ``now_s`` [s]: complete a fault reaction, ramp a quick stop,
        run the watchdog."""
        self._complete_reaction()
        dt = 0.0 if self._last_step_s is None else max(0.0, now_s - self._last_step_s)
        self._last_step_s = now_s
        if self.state == State.QUICK_STOP_ACTIVE:
            self._ramp(dt)
        if self.state in _POWERED:
            self._check_watchdog(now_s)
        limit = self.max_torque
        clamping = self.state == State.OPERATION_ENABLED and abs(self.target_torque) > limit
        if clamping and not self._clamping:
            self.events.append(("WARNING", f"{self.name}.torque_limited",
                                (f"target torque {self.target_torque} per mille clamped "
                                 f"to ±{limit} (0x6072 max torque)")))
        self._clamping = clamping

    def _check_watchdog(self, now_s: float) -> None:
        for timeout, last, what, code in (
                (self.sync_timeout_s, self._last_sync_s, "SYNC", EMCY_COMMUNICATION),
                (self.rpdo_timeout_s, self._last_rpdo_s, "RPDO", EMCY_RPDO_TIMEOUT)):
            if timeout > 0.0 and now_s - last >= timeout - _TIME_EPS_S:
                self._fault(code, ERROR_REGISTER_COMMUNICATION, "watchdog",
                            f"no {what} for {1e3 * (now_s - last):.1f} ms (the last at plant "
                            f"time {last:.4f} s): torque off at plant time {now_s:.4f} s")
                return

    def _ramp(self, dt: float) -> None:
        """Quick stop: ramp the torque towards zero; complete the stop at zero."""
        torque = self._ramp_permille
        if self.quick_stop_option in _QUICK_STOP_AT_ONCE or self.torque_slope == 0:
            torque = 0.0
        else:
            step = self.torque_slope * dt
            torque = 0.0 if abs(torque) <= step else torque - math.copysign(step, torque)
        self._ramp_permille = torque
        if torque == 0.0 and self.quick_stop_option not in QUICK_STOP_STAYS:
            self._enter(State.SWITCH_ON_DISABLED, "quick stop completed (transition 12)")

    # -- state ----------------------------------------------------------------------------

    def _apply_controlword(self, controlword: int, now_s: float) -> None:
        previous, self._previous_controlword = self.controlword, self.controlword
        self.controlword = controlword
        state = self.state
        if state == State.FAULT_REACTION_ACTIVE:
            return  # the reaction runs to its end first
        new = next_state(state, controlword, previous, quick_stop_option=self.quick_stop_option)
        command = command_of(controlword, previous)
        why = "" if command is None else f"{command.value} {controlword:#06x}"
        if new == State.QUICK_STOP_ACTIVE:
            self._ramp_permille = self.torque_permille
            if self.quick_stop_option == 0:  # disable drive function at once
                self._enter(new, why)
                self._enter(State.SWITCH_ON_DISABLED, "quick stop option code 0: drive "
                            "function disabled")
                return
        if new == State.OPERATION_ENABLED and state != State.OPERATION_ENABLED:
            self._last_rpdo_s = self._last_sync_s = now_s  # the watchdog starts on entry
        if new == State.SWITCH_ON_DISABLED and state == State.FAULT:
            self._clear_fault()
        self._enter(new, why)
        if new == State.QUICK_STOP_ACTIVE:
            self._ramp(0.0)

    def _fault(self, code: int, register: int, topic: str, text: str) -> None:
        """Transition 13: latch ``code`` in 0x603F, queue its EMCY, cut the torque."""
        self.error_code = code
        self.error_register |= ERROR_REGISTER_GENERIC | register
        self._emcy.append((code, self.error_register))
        self.events.append(("ERROR", f"{self.name}.{topic}",
                            f"EMCY {code:#06x} ({emcy_name(code)}): {text}"))
        self._enter(State.FAULT_REACTION_ACTIVE, emcy_name(code))
        self._reacting = True

    def fault(self, code: int, text: str) -> None:
        """Raise fault ``code`` (a CiA 301/402 EMCY error code) now, e.g. a heartbeat
        consumer timeout (0x8130) the node detected."""
        self._fault(code, ERROR_REGISTER_COMMUNICATION if code & 0xFF00 == 0x8100 else 0,
                    "fault", text)

    def _complete_reaction(self) -> None:
        """Transition 14: the torque is off, the reaction is complete."""
        if self._reacting:
            self._reacting = False
            self._enter(State.FAULT, "fault reaction completed")

    def _clear_fault(self) -> None:
        if self.error_code:
            self.events.append(("INFO", f"{self.name}.fault_reset",
                                f"fault reset: {emcy_name(self.error_code)} cleared"))
        self.error_code = 0
        self.error_register = 0
        self._emcy.append((EMCY_NO_ERROR, 0))

    def _enter(self, state: State, why: str) -> None:
        if state != self.state:
            self.events.append(("INFO", f"{self.name}.state",
                                f"{self.state.value} -> {state.value}"
                                + (f" ({why})" if why else "")))
            self.state = state

    def _refuse(self, reason: str, text: str, code: int) -> None:
        self.refused[reason] += 1
        self.events.append(("WARNING", f"{self.name}.refused", text))
        raise SdoAbortedError(code)


def _clamp(value: int, bounds: tuple[int, int]) -> int:
    return min(bounds[1], max(bounds[0], value))


def _wrap_i32(value: int) -> int:
    """``value`` wrapped to INTEGER32 (a position counter rolls over)."""
    return (value + 0x80000000) % 0x100000000 - 0x80000000
