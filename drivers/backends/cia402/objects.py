"""The CiA 402 drive profile as the ``cia402`` back-end uses it: object indices, the
power-drive state machine, the statusword and controlword, and the EMCY error codes.

Both sides share this module: the host (:mod:`drivers.backends.cia402.host`) and the
emulated drive (:mod:`drivers.backends.cia402.emulator`). Names follow CiA 402 (IEC
61800-7-201) and CiA 301; the object dictionary of the emulated drive is
``cia402.eds`` beside this file.

Axes: one node carries one axis (objects 0x6000-0x67FF) or two (axis B at +
:data:`AXIS_OFFSET`, 0x6800-0x6FFF, CiA 402's second virtual device); :func:`axis_index`
turns an axis-A index into the index of axis 0 or 1.

The state machine (CiA 402 figure "state machine", transitions numbered as there)::

    Start -0-> NOT_READY_TO_SWITCH_ON -1-> SWITCH_ON_DISABLED <-7,9,10,12,15-
    SWITCH_ON_DISABLED -2-> READY_TO_SWITCH_ON -3-> SWITCHED_ON -4-> OPERATION_ENABLED
    OPERATION_ENABLED -5-> SWITCHED_ON -6-> READY_TO_SWITCH_ON; OPERATION_ENABLED -8-> READY
    OPERATION_ENABLED -11-> QUICK_STOP_ACTIVE -16-> OPERATION_ENABLED (option codes 5..8)
    QUICK_STOP_ACTIVE -12-> SWITCH_ON_DISABLED (disable voltage, or the stop completed)
    any -13-> FAULT_REACTION_ACTIVE -14-> FAULT -15-> SWITCH_ON_DISABLED (fault reset)

Transitions 0, 1, 12 (stop completed), 13 and 14 are the drive's own;
:func:`next_state` gives those the controlword commands.

The drive's communication watchdog (the emulated drive's, documented here for the host):
while the power stage is on (OPERATION_ENABLED, QUICK_STOP_ACTIVE), an axis expects the RPDO
that carries its objects within that RPDO's event timer (0x1400 + n sub 5 [ms], CiA 301's
RPDO deadline monitoring), and a SYNC within the same time, or, with no event timer,
within :data:`WATCHDOG_CYCLES` communication cycles (0x1006 [µs]); 0 disables either. On
expiry it sends EMCY :data:`EMCY_RPDO_TIMEOUT` (0x8250) or :data:`EMCY_COMMUNICATION`
(0x8100, no SYNC) and enters the fault reaction (torque off at once). A consumer heartbeat
(0x1016) that times out sends EMCY :data:`EMCY_HEARTBEAT` (0x8130) and faults the same way.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from types import MappingProxyType

# -- CiA 301 communication objects ------------------------------------------------------

DEVICE_TYPE = 0x1000
ERROR_REGISTER = 0x1001
PRE_DEFINED_ERROR_FIELD = 0x1003
COB_ID_SYNC = 0x1005
COMMUNICATION_CYCLE_PERIOD = 0x1006
MANUFACTURER_DEVICE_NAME = 0x1008
COB_ID_EMCY = 0x1014
CONSUMER_HEARTBEAT_TIME = 0x1016
PRODUCER_HEARTBEAT_TIME = 0x1017
IDENTITY = 0x1018
#: 0x1019: SYNC carries a counter 1..this (2..240); 0: SYNC without data
SYNC_COUNTER_OVERFLOW = 0x1019
SDO_SERVER = 0x1200
#: the first of four RPDO communication / mapping parameters (0x1400-0x1403, 0x1600-0x1603)
RPDO_COMM = 0x1400
RPDO_MAP = 0x1600
#: the first of four TPDO communication / mapping parameters (0x1800-0x1803, 0x1A00-0x1A03)
TPDO_COMM = 0x1800
TPDO_MAP = 0x1A00
#: PDOs of each direction
PDO_COUNT = 4

#: PDO communication parameter sub-indices
PDO_COB_ID = 1
PDO_TRANSMISSION_TYPE = 2
PDO_INHIBIT_TIME = 3
PDO_EVENT_TIMER = 5
PDO_SYNC_START = 6
#: COB-ID bit 31: the PDO does not exist (is not valid); bit 30: no RTR allowed
PDO_NOT_VALID = 1 << 31
PDO_NO_RTR = 1 << 30
#: transmission types 1..240: synchronous, every n-th SYNC; 254, 255: event-driven
TRANSMISSION_SYNC_MAX = 240
TRANSMISSION_EVENT = (0xFE, 0xFF)

# -- CiA 402 objects (axis A; axis B at + AXIS_OFFSET) ----------------------------------

ERROR_CODE = 0x603F
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
QUICK_STOP_OPTION_CODE = 0x605A
MODES_OF_OPERATION = 0x6060
MODES_OF_OPERATION_DISPLAY = 0x6061
POSITION_ACTUAL_VALUE = 0x6064
VELOCITY_ACTUAL_VALUE = 0x606C
TARGET_TORQUE = 0x6071
MAX_TORQUE = 0x6072
MOTOR_RATED_TORQUE = 0x6076
TORQUE_ACTUAL_VALUE = 0x6077
TORQUE_SLOPE = 0x6087
POSITION_ENCODER_RESOLUTION = 0x608F
GEAR_RATIO = 0x6091
SUPPORTED_DRIVE_MODES = 0x6502
#: axis B's objects are axis A's + this (CiA 402: the second virtual device)
AXIS_OFFSET = 0x800
#: 0x6060 / 0x6061: cyclic synchronous torque mode, the only mode the emulated drive runs
CYCLIC_SYNCHRONOUS_TORQUE = 10
#: 0x6502 bit of cyclic synchronous torque mode
SUPPORTED_CST = 1 << 9
#: 0x1000 of a CiA 402 servo drive: profile 402 (bits 0-15), servo drive (bits 16-23)
DEVICE_TYPE_SERVO_DRIVE = 0x00020192

#: the watchdog time without an RPDO event timer, in communication cycles (module docstring)
WATCHDOG_CYCLES = 10

# -- SDO abort codes (CiA 301) the emulated drive answers with --------------------------

ABORT_UNSUPPORTED_ACCESS = 0x06010000
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_PDO_LENGTH = 0x06040042
ABORT_VALUE_RANGE = 0x06090030
ABORT_VALUE_TOO_HIGH = 0x06090031
ABORT_DEVICE_STATE = 0x08000022


def axis_index(index: int, axis: int) -> int:
    """The index of axis-A object ``index`` for ``axis`` (0: A, 1: B at +0x800).

    :raises ValueError: for an axis other than 0 or 1, or an index outside 0x6000-0x67FF
    """
    if axis not in (0, 1):
        raise ValueError(f"Expected axis 0 or 1, but got {axis!r}")
    if not 0x6000 <= index < 0x6000 + AXIS_OFFSET:
        raise ValueError(f"Expected an axis-A object 0x6000..0x67FF, but got {index:#06x}")
    return index + axis * AXIS_OFFSET


def split_axis(index: int) -> tuple[int, int]:
    """(axis, axis-A index) of a profile object ``index`` in 0x6000-0x6FFF.

    :raises ValueError: for an index outside the profile area
    """
    if not 0x6000 <= index < 0x6000 + 2 * AXIS_OFFSET:
        raise ValueError(f"Expected a CiA 402 object 0x6000..0x6FFF, but got {index:#06x}")
    axis = (index - 0x6000) // AXIS_OFFSET
    return axis, index - axis * AXIS_OFFSET


# -- the state machine ------------------------------------------------------------------


class State(enum.Enum):
    """The CiA 402 power-drive states."""

    NOT_READY_TO_SWITCH_ON = "Not ready to switch on"
    SWITCH_ON_DISABLED = "Switch on disabled"
    READY_TO_SWITCH_ON = "Ready to switch on"
    SWITCHED_ON = "Switched on"
    OPERATION_ENABLED = "Operation enabled"
    QUICK_STOP_ACTIVE = "Quick stop active"
    FAULT_REACTION_ACTIVE = "Fault reaction active"
    FAULT = "Fault"


#: statusword bits (CiA 402)
SW_READY_TO_SWITCH_ON = 1 << 0
SW_SWITCHED_ON = 1 << 1
SW_OPERATION_ENABLED = 1 << 2
SW_FAULT = 1 << 3
SW_VOLTAGE_ENABLED = 1 << 4
SW_QUICK_STOP = 1 << 5
SW_SWITCH_ON_DISABLED = 1 << 6
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11
#: cyclic synchronous modes: bit 12 "drive follows the command value"
SW_FOLLOWS_COMMAND = 1 << 12

#: state -> (mask, value) of the statusword (CiA 402 table "state coding")
STATUSWORD_CODING: Mapping[State, tuple[int, int]] = MappingProxyType({
    State.NOT_READY_TO_SWITCH_ON: (0x4F, 0x00),
    State.SWITCH_ON_DISABLED: (0x4F, 0x40),
    State.READY_TO_SWITCH_ON: (0x6F, 0x21),
    State.SWITCHED_ON: (0x6F, 0x23),
    State.OPERATION_ENABLED: (0x6F, 0x27),
    State.QUICK_STOP_ACTIVE: (0x6F, 0x07),
    State.FAULT_REACTION_ACTIVE: (0x4F, 0x0F),
    State.FAULT: (0x4F, 0x08),
})


def state_of(statusword: int) -> State:
    """The state a statusword reports (CiA 402 state coding, bits 0-3, 5, 6).

    :raises ValueError: for a statusword that codes no state (e.g. 0x0001)
    """
    for state, (mask, value) in STATUSWORD_CODING.items():
        if statusword & mask == value:
            return state
    raise ValueError(f"Expected a CiA 402 statusword, but got {statusword:#06x}, which "
                     "codes no state")


def statusword_of(state: State, *, voltage_enabled: bool = True, warning: bool = False,
                  target_reached: bool = False, internal_limit: bool = False,
                  remote: bool = True, follows_command: bool = False) -> int:
    """The statusword of a drive in ``state`` with the given flags.

    Bit 5 (quick stop) is set in the states that code it as 1 (ready to switch on, switched
    on, operation enabled) and clear elsewhere; ``remote`` (bit 9) says the controlword is
    obeyed (CANopen control); ``follows_command`` is bit 12 of the cyclic synchronous modes.
    """
    word = STATUSWORD_CODING[state][1]
    for flag, bit in ((voltage_enabled, SW_VOLTAGE_ENABLED), (warning, SW_WARNING),
                      (remote, SW_REMOTE), (target_reached, SW_TARGET_REACHED),
                      (internal_limit, SW_INTERNAL_LIMIT),
                      (follows_command, SW_FOLLOWS_COMMAND)):
        if flag:
            word |= bit
    return word


#: controlword bits (CiA 402)
CW_SWITCH_ON = 1 << 0
CW_ENABLE_VOLTAGE = 1 << 1
CW_QUICK_STOP = 1 << 2
CW_ENABLE_OPERATION = 1 << 3
CW_FAULT_RESET = 1 << 7


class Command(enum.Enum):
    """The CiA 402 device-control commands (controlword bits 0-3, 7)."""

    SHUTDOWN = "Shutdown"
    SWITCH_ON = "Switch on"
    ENABLE_OPERATION = "Enable operation"
    DISABLE_VOLTAGE = "Disable voltage"
    QUICK_STOP = "Quick stop"
    DISABLE_OPERATION = "Disable operation"
    FAULT_RESET = "Fault reset"


#: command -> the controlword that sends it (the don't-care bits 0)
_CONTROLWORDS: Mapping[Command, int] = MappingProxyType({
    Command.SHUTDOWN: 0x06,
    Command.SWITCH_ON: 0x07,
    Command.ENABLE_OPERATION: 0x0F,
    Command.DISABLE_VOLTAGE: 0x00,
    Command.QUICK_STOP: 0x02,
    Command.DISABLE_OPERATION: 0x07,
    Command.FAULT_RESET: 0x80,
})


def controlword_of(cmd: Command) -> int:
    """The controlword of ``cmd`` (fault reset acts on the rising edge of bit 7: send a
    word without it first)."""
    return _CONTROLWORDS[cmd]


def command_of(controlword: int, previous_controlword: int) -> Command | None:
    """The command a controlword gives after ``previous_controlword`` (CiA 402 "device
    control commands"), or None for none (bit 7 held high, or a reserved pattern).

    Switch on and disable operation share a coding (0x07): it is SWITCH_ON here;
    :func:`next_state` applies it as transition 3 or 5 by state. 0x0F is ENABLE_OPERATION,
    which from READY_TO_SWITCH_ON is transitions 3 + 4.
    """
    if controlword & CW_FAULT_RESET:
        return None if previous_controlword & CW_FAULT_RESET else Command.FAULT_RESET
    if not controlword & CW_ENABLE_VOLTAGE:
        return Command.DISABLE_VOLTAGE
    if not controlword & CW_QUICK_STOP:
        return Command.QUICK_STOP
    if not controlword & CW_SWITCH_ON:
        return Command.SHUTDOWN
    if controlword & CW_ENABLE_OPERATION:
        return Command.ENABLE_OPERATION
    return Command.SWITCH_ON


#: (state, command) -> state: transitions 2-12, 15, 16 (16: only for quick stop option
#: codes 5-8; :func:`next_state` checks it)
_TRANSITIONS: Mapping[tuple[State, Command], State] = MappingProxyType({
    (State.SWITCH_ON_DISABLED, Command.SHUTDOWN): State.READY_TO_SWITCH_ON,  # 2
    (State.READY_TO_SWITCH_ON, Command.SWITCH_ON): State.SWITCHED_ON,  # 3
    (State.READY_TO_SWITCH_ON, Command.ENABLE_OPERATION): State.OPERATION_ENABLED,  # 3 + 4
    (State.SWITCHED_ON, Command.ENABLE_OPERATION): State.OPERATION_ENABLED,  # 4
    (State.OPERATION_ENABLED, Command.SWITCH_ON): State.SWITCHED_ON,  # 5 (disable operation)
    (State.SWITCHED_ON, Command.SHUTDOWN): State.READY_TO_SWITCH_ON,  # 6
    (State.READY_TO_SWITCH_ON, Command.DISABLE_VOLTAGE): State.SWITCH_ON_DISABLED,  # 7
    (State.READY_TO_SWITCH_ON, Command.QUICK_STOP): State.SWITCH_ON_DISABLED,  # 7
    (State.OPERATION_ENABLED, Command.SHUTDOWN): State.READY_TO_SWITCH_ON,  # 8
    (State.OPERATION_ENABLED, Command.DISABLE_VOLTAGE): State.SWITCH_ON_DISABLED,  # 9
    (State.SWITCHED_ON, Command.DISABLE_VOLTAGE): State.SWITCH_ON_DISABLED,  # 10
    (State.SWITCHED_ON, Command.QUICK_STOP): State.SWITCH_ON_DISABLED,  # 10
    (State.OPERATION_ENABLED, Command.QUICK_STOP): State.QUICK_STOP_ACTIVE,  # 11
    (State.QUICK_STOP_ACTIVE, Command.DISABLE_VOLTAGE): State.SWITCH_ON_DISABLED,  # 12
    (State.FAULT, Command.FAULT_RESET): State.SWITCH_ON_DISABLED,  # 15
    (State.QUICK_STOP_ACTIVE, Command.ENABLE_OPERATION): State.OPERATION_ENABLED,  # 16
})

#: 0x605A values after which QUICK_STOP_ACTIVE stays until a command (5..8); 1..4 complete
#: into SWITCH_ON_DISABLED, 0 disables the drive function at once
QUICK_STOP_STAYS = frozenset({5, 6, 7, 8})


def next_state(state: State, controlword: int, previous_controlword: int, *,
               quick_stop_option: int = 2) -> State:
    """The state after ``controlword`` (the previous one was ``previous_controlword``) in
    ``state``: transitions 2-12, 15 and 16 of CiA 402; any other command leaves the state.

    Fault reset (15) acts on the rising edge of bit 7 only. Transition 16 (quick stop active
    -> operation enabled) needs a ``quick_stop_option`` (0x605A) of 5..8. The drive's own
    transitions (0, 1, 12 on completion, 13, 14) are not commands.
    """
    command = command_of(controlword, previous_controlword)
    if command is None:
        return state
    if (state, command) == (State.QUICK_STOP_ACTIVE, Command.ENABLE_OPERATION) \
            and quick_stop_option not in QUICK_STOP_STAYS:
        return state
    return _TRANSITIONS.get((state, command), state)


# -- NMT (CiA 301) ----------------------------------------------------------------------


class NmtState(enum.IntEnum):
    """NMT states as the heartbeat reports them (byte 0, bit 7 the toggle, unused)."""

    BOOT_UP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


# -- EMCY (CiA 301 / CiA 402 error codes) -----------------------------------------------

EMCY_NO_ERROR = 0x0000
EMCY_COMMUNICATION = 0x8100
EMCY_HEARTBEAT = 0x8130
EMCY_RPDO_TIMEOUT = 0x8250

#: error code -> name, as CiA 301 (0x0000-0x8FFF generic) and CiA 402 (drive) name them
EMCY_NAMES: Mapping[int, str] = MappingProxyType({
    0x0000: "error reset or no error",
    0x1000: "generic error",
    0x2000: "current",
    0x2310: "continuous over-current",
    0x2320: "short circuit / earth leakage",
    0x3000: "voltage",
    0x3210: "DC link over-voltage",
    0x3220: "DC link under-voltage",
    0x4000: "temperature",
    0x4210: "excess temperature device",
    0x5000: "device hardware",
    0x5530: "data storage (non-volatile memory)",
    0x6000: "device software",
    0x6100: "internal software",
    0x7000: "additional modules",
    0x7300: "sensor",
    0x7305: "incremental sensor 1 fault",
    0x8000: "monitoring",
    0x8100: "communication",
    0x8110: "CAN overrun (objects lost)",
    0x8120: "CAN in error passive mode",
    0x8130: "heartbeat error",
    0x8140: "recovered from bus off",
    0x8150: "CAN-ID collision",
    0x8210: "PDO not processed due to length error",
    0x8220: "PDO length exceeded",
    0x8240: "unexpected SYNC data length",
    0x8250: "RPDO timeout",
    0x8400: "velocity speed controller",
    0x8611: "following error",
    0x9000: "external error",
    0xFF00: "device specific",
})

#: EMCY error register (0x1001) bits (CiA 301)
ERROR_REGISTER_GENERIC = 1 << 0
ERROR_REGISTER_CURRENT = 1 << 1
ERROR_REGISTER_COMMUNICATION = 1 << 4


def emcy_name(code: int) -> str:
    """The name of EMCY error ``code``; an unlisted code is named by its class (its high
    byte, then its high nibble) with the code in hex, e.g. ``"communication (0x81ff)"``."""
    if code in EMCY_NAMES:
        return EMCY_NAMES[code]
    for mask in (0xFF00, 0xF000):
        if code & mask in EMCY_NAMES:
            return f"{EMCY_NAMES[code & mask]} ({code:#06x})"
    return f"error {code:#06x}"
