"""The CiA 402 power state machine: every controlword from every state gives the state the
standard's table gives, a statusword tells its state back, and auto-enable stands aside once a
master has written a controlword."""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st

from canflock.protocol import cia402
from canflock.protocol.cia402 import CONTROLWORD, Cmd, Output, PowerStateMachine, State

S = State
# CiA 402, figure "state machine" (transitions 2-12, 15, 16), written out by hand as the
# standard draws it: (from, command) -> to; every other pair keeps the state
STANDARD = {
    (S.SWITCH_ON_DISABLED, Cmd.SHUTDOWN): S.READY_TO_SWITCH_ON,
    (S.READY_TO_SWITCH_ON, Cmd.SWITCH_ON): S.SWITCHED_ON,
    (S.READY_TO_SWITCH_ON, Cmd.ENABLE_OPERATION): S.OPERATION_ENABLED,
    (S.SWITCHED_ON, Cmd.ENABLE_OPERATION): S.OPERATION_ENABLED,
    (S.OPERATION_ENABLED, Cmd.SWITCH_ON): S.SWITCHED_ON,
    (S.SWITCHED_ON, Cmd.SHUTDOWN): S.READY_TO_SWITCH_ON,
    (S.READY_TO_SWITCH_ON, Cmd.QUICK_STOP): S.SWITCH_ON_DISABLED,
    (S.READY_TO_SWITCH_ON, Cmd.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,
    (S.OPERATION_ENABLED, Cmd.SHUTDOWN): S.READY_TO_SWITCH_ON,
    (S.OPERATION_ENABLED, Cmd.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,
    (S.SWITCHED_ON, Cmd.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,
    (S.SWITCHED_ON, Cmd.QUICK_STOP): S.SWITCH_ON_DISABLED,
    (S.OPERATION_ENABLED, Cmd.QUICK_STOP): S.QUICK_STOP_ACTIVE,
    (S.QUICK_STOP_ACTIVE, Cmd.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,
    (S.FAULT, Cmd.FAULT_RESET): S.SWITCH_ON_DISABLED,
    (S.QUICK_STOP_ACTIVE, Cmd.ENABLE_OPERATION): S.OPERATION_ENABLED,
}


def expected_command(cw: int, previous: int) -> Cmd | None:
    """The command table of CiA 402 as masks (bit 7, 3, 2, 1, 0; x = any)."""
    if cw & 0x80:
        return None if previous & 0x80 else Cmd.FAULT_RESET
    patterns = [  # (mask, value, command) of "0xxx x110", "0xxx 0111", ...
        (0x82, 0x00, Cmd.DISABLE_VOLTAGE),
        (0x86, 0x02, Cmd.QUICK_STOP),
        (0x87, 0x06, Cmd.SHUTDOWN),
        (0x8F, 0x07, Cmd.SWITCH_ON),
        (0x8F, 0x0F, Cmd.ENABLE_OPERATION),
    ]
    found = [c for mask, value, c in patterns if cw & mask == value]
    assert len(found) == 1  # the standard's patterns cover every word once
    return found[0]


words = st.integers(0, 0xFFFF)


@given(st.sampled_from(list(State)), words, words)
def test_every_controlword_from_every_state_gives_the_tables_state(
    state: State, previous: int, cw: int
) -> None:
    m = PowerStateMachine(state=state, controlword=previous)
    m.write_controlword(cw)
    cmd = expected_command(cw, previous)
    assert cia402.decode(cw, previous) == cmd
    assert m.state == (STANDARD.get((state, cmd), state) if cmd else state)
    assert m.master and m.controlword == cw


@given(st.sampled_from(list(State)), st.booleans(), st.booleans())
def test_the_statusword_decodes_back_to_the_state(
    state: State, warning: bool, following: bool
) -> None:
    m = PowerStateMachine(state=state, warning=warning, following=following)
    word = m.statusword()
    assert cia402.state_of(word) == state
    assert bool(word & cia402.WARNING_BIT) == warning
    assert word & cia402.REMOTE_BIT
    assert bool(word & cia402.FOLLOWING_BIT) == (following and state == S.OPERATION_ENABLED)


def test_the_command_words_are_the_standards() -> None:
    for cmd, cw in CONTROLWORD.items():
        assert cia402.decode(cw) == cmd
    assert dict(cia402.TRANSITIONS) == STANDARD


def test_shutdown_switch_on_enable_operation_gives_the_known_statuswords() -> None:
    m = PowerStateMachine(auto_enable=False)
    assert m.statusword() & 0x6F == 0x40  # switch on disabled
    m.nmt_start()
    assert m.state == S.SWITCH_ON_DISABLED  # no auto-enable asked for
    seen = [m.write_controlword(cw) and m.statusword() & 0x6F for cw in (0x06, 0x07, 0x0F)]
    assert seen == [0x21, 0x23, 0x27]
    assert m.may_drive() and m.output() == Output.DRIVE


def test_auto_enable_on_nmt_start_unless_a_master_wrote_a_controlword() -> None:
    m = PowerStateMachine()
    assert m.nmt_start() == S.OPERATION_ENABLED
    m = PowerStateMachine()
    m.write_controlword(CONTROLWORD[Cmd.SHUTDOWN])
    assert m.nmt_start() == S.READY_TO_SWITCH_ON  # the master has control
    m.reset()
    assert m.nmt_start() == S.OPERATION_ENABLED  # a reset forgets the master


def test_a_fault_brakes_then_stays_until_a_fault_reset() -> None:
    m = PowerStateMachine()
    m.nmt_start()
    m.fault()
    assert m.state == S.FAULT_REACTION_ACTIVE and m.output() == Output.BRAKE
    m.fault_reaction_done()
    assert m.state == S.FAULT and m.output() == Output.OFF and not m.may_drive()
    assert m.nmt_start() == S.FAULT  # auto-enable does not leave a fault
    m.write_controlword(0x80)
    assert m.state == S.SWITCH_ON_DISABLED
