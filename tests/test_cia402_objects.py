"""The CiA 402 profile of the ``cia402`` back-end: statusword coding, controlword commands,
every state-machine transition, EMCY names, and the PDO codec's identifiers and layout."""

from __future__ import annotations

import itertools

import pytest

from drivers.backends.cia402 import codec
from drivers.backends.cia402.objects import (
    AXIS_OFFSET,
    STATUSWORD_CODING,
    Command,
    State,
    axis_index,
    command_of,
    controlword_of,
    emcy_name,
    next_state,
    split_axis,
    state_of,
    statusword_of,
)

S = State

#: CiA 402's state coding: words a drive reports (bit 9 remote, bit 4 voltage enabled)
REPORTED = [(0x0000, S.NOT_READY_TO_SWITCH_ON), (0x0250, S.SWITCH_ON_DISABLED),
            (0x0231, S.READY_TO_SWITCH_ON), (0x0233, S.SWITCHED_ON),
            (0x0237, S.OPERATION_ENABLED), (0x1637, S.OPERATION_ENABLED),
            (0x0217, S.QUICK_STOP_ACTIVE), (0x021F, S.FAULT_REACTION_ACTIVE),
            (0x0218, S.FAULT), (0x0238, S.FAULT), (0x0040, S.SWITCH_ON_DISABLED)]


@pytest.mark.parametrize(("word", "state"), REPORTED)
def test_state_of_decodes_the_words_drives_report(word: int, state: State) -> None:
    assert state_of(word) is state


def test_every_statusword_codes_at_most_one_state() -> None:
    for word in range(0x10000):
        matches = [state for state, (mask, value) in STATUSWORD_CODING.items()
                   if word & mask == value]
        assert len(matches) <= 1, (hex(word), matches)
        if matches:
            assert state_of(word) is matches[0]
        else:
            with pytest.raises(ValueError, match="codes no state"):
                state_of(word)


@pytest.mark.parametrize("state", list(State))
@pytest.mark.parametrize("flags", list(itertools.product((False, True), repeat=6)))
def test_statusword_of_round_trips_whatever_the_flags(state: State,
                                                      flags: tuple[bool, ...]) -> None:
    voltage, warning, reached, limit, remote, follows = flags
    word = statusword_of(state, voltage_enabled=voltage, warning=warning,
                         target_reached=reached, internal_limit=limit, remote=remote,
                         follows_command=follows)
    assert state_of(word) is state
    assert bool(word & 0x10) == voltage and bool(word & 0x80) == warning
    assert bool(word & 0x200) == remote and bool(word & 0x400) == reached
    assert bool(word & 0x800) == limit and bool(word & 0x1000) == follows


def test_the_quick_stop_bit_is_set_only_where_the_coding_says_1() -> None:
    with_bit = {state for state in State if statusword_of(state) & 0x20}
    assert with_bit == {S.READY_TO_SWITCH_ON, S.SWITCHED_ON, S.OPERATION_ENABLED}


@pytest.mark.parametrize("cmd", list(Command))
def test_controlword_of_gives_the_command(cmd: Command) -> None:
    word = controlword_of(cmd)
    expected = Command.SWITCH_ON if cmd is Command.DISABLE_OPERATION else cmd
    assert command_of(word, 0x00) is expected


@pytest.mark.parametrize(("word", "cmd"), [
    (0x06, Command.SHUTDOWN), (0x0E, Command.SHUTDOWN), (0x07, Command.SWITCH_ON),
    (0x0F, Command.ENABLE_OPERATION), (0x00, Command.DISABLE_VOLTAGE),
    (0x0D, Command.DISABLE_VOLTAGE), (0x05, Command.DISABLE_VOLTAGE),
    (0x02, Command.QUICK_STOP), (0x0B, Command.QUICK_STOP), (0x03, Command.QUICK_STOP),
    (0x80, Command.FAULT_RESET), (0x8F, Command.FAULT_RESET)])
def test_command_of_ignores_the_dont_care_bits(word: int, cmd: Command) -> None:
    assert command_of(word, 0x00) is cmd


def test_fault_reset_is_the_rising_edge_of_bit_7() -> None:
    assert command_of(0x80, 0x06) is Command.FAULT_RESET
    assert command_of(0x80, 0x80) is None  # held high: no command at all
    assert command_of(0x86, 0x80) is None


#: every transition of CiA 402: (number, from, controlword, previous controlword, to)
TRANSITIONS = [
    (2, S.SWITCH_ON_DISABLED, 0x06, 0x00, S.READY_TO_SWITCH_ON),
    (3, S.READY_TO_SWITCH_ON, 0x07, 0x06, S.SWITCHED_ON),
    (34, S.READY_TO_SWITCH_ON, 0x0F, 0x06, S.OPERATION_ENABLED),  # 3 + 4
    (4, S.SWITCHED_ON, 0x0F, 0x07, S.OPERATION_ENABLED),
    (5, S.OPERATION_ENABLED, 0x07, 0x0F, S.SWITCHED_ON),
    (6, S.SWITCHED_ON, 0x06, 0x07, S.READY_TO_SWITCH_ON),
    (7, S.READY_TO_SWITCH_ON, 0x00, 0x06, S.SWITCH_ON_DISABLED),
    (7, S.READY_TO_SWITCH_ON, 0x02, 0x06, S.SWITCH_ON_DISABLED),
    (8, S.OPERATION_ENABLED, 0x06, 0x0F, S.READY_TO_SWITCH_ON),
    (9, S.OPERATION_ENABLED, 0x00, 0x0F, S.SWITCH_ON_DISABLED),
    (10, S.SWITCHED_ON, 0x00, 0x07, S.SWITCH_ON_DISABLED),
    (10, S.SWITCHED_ON, 0x02, 0x07, S.SWITCH_ON_DISABLED),
    (11, S.OPERATION_ENABLED, 0x02, 0x0F, S.QUICK_STOP_ACTIVE),
    (12, S.QUICK_STOP_ACTIVE, 0x00, 0x02, S.SWITCH_ON_DISABLED),
    (15, S.FAULT, 0x80, 0x00, S.SWITCH_ON_DISABLED),
    (15, S.FAULT, 0x86, 0x06, S.SWITCH_ON_DISABLED),
]


@pytest.mark.parametrize(("number", "state", "word", "previous", "expected"), TRANSITIONS)
def test_each_commanded_transition(number: int, state: State, word: int, previous: int,
                                   expected: State) -> None:
    assert next_state(state, word, previous) is expected


@pytest.mark.parametrize("option", range(9))
def test_transition_16_needs_a_quick_stop_option_code_of_5_to_8(option: int) -> None:
    after = next_state(S.QUICK_STOP_ACTIVE, 0x0F, 0x02, quick_stop_option=option)
    assert after is (S.OPERATION_ENABLED if option >= 5 else S.QUICK_STOP_ACTIVE)


def test_fault_reset_held_high_does_not_reset_twice() -> None:
    assert next_state(S.FAULT, 0x80, 0x80) is S.FAULT


#: the successors CiA 402 allows by command, per state (the drive's own 12, 13, 14 aside)
ALLOWED = {
    S.NOT_READY_TO_SWITCH_ON: set(),
    S.SWITCH_ON_DISABLED: {S.READY_TO_SWITCH_ON},
    S.READY_TO_SWITCH_ON: {S.SWITCHED_ON, S.OPERATION_ENABLED, S.SWITCH_ON_DISABLED},
    S.SWITCHED_ON: {S.OPERATION_ENABLED, S.READY_TO_SWITCH_ON, S.SWITCH_ON_DISABLED},
    S.OPERATION_ENABLED: {S.SWITCHED_ON, S.READY_TO_SWITCH_ON, S.SWITCH_ON_DISABLED,
                          S.QUICK_STOP_ACTIVE},
    S.QUICK_STOP_ACTIVE: {S.SWITCH_ON_DISABLED, S.OPERATION_ENABLED},
    S.FAULT_REACTION_ACTIVE: set(),
    S.FAULT: {S.SWITCH_ON_DISABLED},
}


@pytest.mark.parametrize("state", list(State))
def test_no_controlword_makes_a_transition_cia_402_does_not_have(state: State) -> None:
    for word, previous in itertools.product(range(0x100), (0x00, 0x80)):
        after = next_state(state, word, previous, quick_stop_option=6)
        assert after is state or after in ALLOWED[state], (state, hex(word), hex(previous))


def test_commands_that_do_not_apply_leave_the_state() -> None:
    assert next_state(S.SWITCH_ON_DISABLED, 0x0F, 0x00) is S.SWITCH_ON_DISABLED
    assert next_state(S.SWITCH_ON_DISABLED, 0x07, 0x00) is S.SWITCH_ON_DISABLED
    assert next_state(S.FAULT, 0x06, 0x00) is S.FAULT
    assert next_state(S.FAULT_REACTION_ACTIVE, 0x80, 0x00) is S.FAULT_REACTION_ACTIVE
    assert next_state(S.SWITCHED_ON, 0x80, 0x00) is S.SWITCHED_ON


def test_emcy_names_and_their_class_fallback() -> None:
    assert emcy_name(0x8100) == "communication"
    assert emcy_name(0x8130) == "heartbeat error"
    assert emcy_name(0x8250) == "RPDO timeout"
    assert emcy_name(0x2310) == "continuous over-current"
    assert emcy_name(0x81FF) == "communication (0x81ff)"
    assert emcy_name(0x2399) == "current (0x2399)"
    assert emcy_name(0xFF42) == "device specific (0xff42)"


def test_axis_indices() -> None:
    assert axis_index(0x6040, 0) == 0x6040 and axis_index(0x6040, 1) == 0x6840
    assert split_axis(0x6877) == (1, 0x6077) and split_axis(0x6041) == (0, 0x6041)
    assert AXIS_OFFSET == 0x800
    with pytest.raises(ValueError, match="axis 0 or 1"):
        axis_index(0x6040, 2)
    with pytest.raises(ValueError, match="0x6000..0x67FF"):
        axis_index(0x6840, 1)


def test_cob_ids_are_the_pre_defined_connection_set() -> None:
    assert [codec.tpdo_id(n, 5) for n in (1, 2, 3, 4)] == [0x185, 0x285, 0x385, 0x485]
    assert [codec.rpdo_id(n, 5) for n in (1, 2, 3, 4)] == [0x205, 0x305, 0x405, 0x505]
    assert (codec.emcy_id(5), codec.heartbeat_id(5)) == (0x085, 0x705)
    assert (codec.sdo_rx_id(5), codec.sdo_tx_id(5), codec.SYNC_ID) == (0x605, 0x585, 0x080)
    for bad in ((0, 1), (5, 1), (1, 0), (1, 128)):
        with pytest.raises(ValueError, match="Expected"):
            codec.rpdo_id(*bad)


@pytest.mark.parametrize("axis", [0, 1])
def test_the_pdo_layout_of_each_axis(axis: int) -> None:
    layout = codec.pdo_layout(axis)
    offset = axis * AXIS_OFFSET
    assert layout.rpdo == 1 + axis and layout.tpdos == (1 + 2 * axis, 2 + 2 * axis)
    assert [m.entry for m in layout.rpdo_objects] == [
        (0x6040 + offset) << 16 | 0x10, (0x6071 + offset) << 16 | 0x10]
    status, motion = layout.tpdo_objects
    assert [m.entry for m in status] == [(0x6041 + offset) << 16 | 0x10,
                                         (0x6077 + offset) << 16 | 0x10]
    assert [m.entry for m in motion] == [(0x6064 + offset) << 16 | 0x20,
                                         (0x606C + offset) << 16 | 0x20]
    for objects, struct in ((layout.rpdo_objects, codec.RPDO_CYCLIC),
                            (status, codec.TPDO_STATUS), (motion, codec.TPDO_MOTION)):
        assert sum(m.bits for m in objects) == 8 * struct.size
        assert all(codec.Mapped.of_entry(m.entry) == m for m in objects)
