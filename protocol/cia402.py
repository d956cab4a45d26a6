"""The CiA 402 power state machine of a motor (a subset): controlword in, statusword out.

The states, the commands and their bit patterns are those of CiA 402 (IEC 61800-7-201)::

    controlword   bit 0 switch on, 1 enable voltage, 2 quick stop (0 = quick stop),
                  3 enable operation, 7 fault reset (a rising edge)
    statusword    bit 0 ready to switch on, 1 switched on, 2 operation enabled, 3 fault,
                  4 voltage enabled, 5 quick stop (0 = quick stop active), 6 switch on
                  disabled, 7 warning, 9 remote, 12 drive follows the command value (csp)

``TRANSITIONS`` is the table of the standard's transitions 2-12, 15 and 16 (quick stop
option 6: the drive stays in quick stop active after braking and may be enabled again);
13 and 14 (fault, fault reaction done) are the motor's own (``fault()``,
``fault_reaction_done()``), 0 and 1 happen when the machine is made or ``reset()``. A command
that the table does not list for a state leaves the state as it is, as the standard says.

What the drive applies in each state is ``output()``: the controller's u only in operation
enabled (``may_drive()``); the safe stop's braking in quick stop active and fault reaction
active; no torque (u = 0) in the others.

**Auto-enable.** canflock's rig runs without a CiA 402 master: the supervisor only sends NMT
start. So a machine with ``auto_enable`` (the default) goes to operation enabled by itself on
``nmt_start()`` (as if it had received shutdown, switch on, enable operation), unless a master
has written a controlword since the last reset: from then on only the controlword moves it.
A fault is never left by itself: it takes a fault reset, from a master or a reset of the node.

Pure: no clock, no bus. The motor calls it from its tick.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

#: modes of operation (0x6060) the drive supports: cyclic synchronous position alone
CYCLIC_SYNCHRONOUS_POSITION = 8
#: quick stop option code (0x605A): brake on the quick stop ramp, stay in quick stop active
QUICK_STOP_OPTION = 6

FAULT_RESET_BIT = 1 << 7


class State(enum.Enum):
    """The power states of CiA 402."""

    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"


class Cmd(enum.Enum):
    """The controlword commands of CiA 402."""

    SHUTDOWN = "shutdown"
    SWITCH_ON = "switch on"  # also "disable operation": the same bits (0b0111)
    ENABLE_OPERATION = "enable operation"  # also "switch on + enable operation" (0b1111)
    DISABLE_VOLTAGE = "disable voltage"
    QUICK_STOP = "quick stop"
    FAULT_RESET = "fault reset"


#: the controlword of each command (bit 7 clear; fault reset: bit 7 set, after a clear one)
CONTROLWORD: Mapping[Cmd, int] = MappingProxyType(
    {
        Cmd.SHUTDOWN: 0x06,
        Cmd.SWITCH_ON: 0x07,
        Cmd.ENABLE_OPERATION: 0x0F,
        Cmd.DISABLE_VOLTAGE: 0x00,
        Cmd.QUICK_STOP: 0x02,
        Cmd.FAULT_RESET: 0x80,
    }
)

#: the statusword bits (0-6) of each state; the decoder looks at ``STATE_MASK[state]`` only
STATUSWORD: Mapping[State, int] = MappingProxyType(
    {
        State.NOT_READY_TO_SWITCH_ON: 0x00,
        State.SWITCH_ON_DISABLED: 0x40,
        State.READY_TO_SWITCH_ON: 0x31,
        State.SWITCHED_ON: 0x33,
        State.OPERATION_ENABLED: 0x37,
        State.QUICK_STOP_ACTIVE: 0x17,
        State.FAULT_REACTION_ACTIVE: 0x0F,
        State.FAULT: 0x08,
    }
)
_LOOSE = frozenset(
    (
        State.NOT_READY_TO_SWITCH_ON,
        State.SWITCH_ON_DISABLED,
        State.FAULT_REACTION_ACTIVE,
        State.FAULT,
    )
)
#: the bits that tell a state (CiA 402: xxxx xxxx x0xx 0000 is not ready to switch on, ...)
STATE_MASK: Mapping[State, int] = MappingProxyType(
    {s: 0x4F if s in _LOOSE else 0x6F for s in State}
)

WARNING_BIT = 1 << 7
REMOTE_BIT = 1 << 9
FOLLOWING_BIT = 1 << 12  # csp: the drive follows the command value (target position)

#: (state, command) -> the next state: transitions 2-12, 15, 16 of CiA 402
TRANSITIONS: Mapping[tuple[State, Cmd], State] = MappingProxyType(
    {
        (State.SWITCH_ON_DISABLED, Cmd.SHUTDOWN): State.READY_TO_SWITCH_ON,  # 2
        (State.READY_TO_SWITCH_ON, Cmd.SWITCH_ON): State.SWITCHED_ON,  # 3
        (State.READY_TO_SWITCH_ON, Cmd.ENABLE_OPERATION): State.OPERATION_ENABLED,  # 3 + 4
        (State.SWITCHED_ON, Cmd.ENABLE_OPERATION): State.OPERATION_ENABLED,  # 4
        (State.OPERATION_ENABLED, Cmd.SWITCH_ON): State.SWITCHED_ON,  # 5 (disable operation)
        (State.SWITCHED_ON, Cmd.SHUTDOWN): State.READY_TO_SWITCH_ON,  # 6
        (State.READY_TO_SWITCH_ON, Cmd.QUICK_STOP): State.SWITCH_ON_DISABLED,  # 7
        (State.READY_TO_SWITCH_ON, Cmd.DISABLE_VOLTAGE): State.SWITCH_ON_DISABLED,  # 7
        (State.OPERATION_ENABLED, Cmd.SHUTDOWN): State.READY_TO_SWITCH_ON,  # 8
        (State.OPERATION_ENABLED, Cmd.DISABLE_VOLTAGE): State.SWITCH_ON_DISABLED,  # 9
        (State.SWITCHED_ON, Cmd.DISABLE_VOLTAGE): State.SWITCH_ON_DISABLED,  # 10
        (State.SWITCHED_ON, Cmd.QUICK_STOP): State.SWITCH_ON_DISABLED,  # 10
        (State.OPERATION_ENABLED, Cmd.QUICK_STOP): State.QUICK_STOP_ACTIVE,  # 11
        (State.QUICK_STOP_ACTIVE, Cmd.DISABLE_VOLTAGE): State.SWITCH_ON_DISABLED,  # 12
        (State.FAULT, Cmd.FAULT_RESET): State.SWITCH_ON_DISABLED,  # 15
        (State.QUICK_STOP_ACTIVE, Cmd.ENABLE_OPERATION): State.OPERATION_ENABLED,  # 16
    }
)


class Output(enum.Enum):
    """What the drive applies to its motor in a state."""

    DRIVE = "the controller's u"
    BRAKE = "the safe stop's braking"
    OFF = "no torque (u = 0)"


OUTPUT: Mapping[State, Output] = MappingProxyType(
    {
        State.NOT_READY_TO_SWITCH_ON: Output.OFF,
        State.SWITCH_ON_DISABLED: Output.OFF,
        State.READY_TO_SWITCH_ON: Output.OFF,
        State.SWITCHED_ON: Output.OFF,
        State.OPERATION_ENABLED: Output.DRIVE,
        State.QUICK_STOP_ACTIVE: Output.BRAKE,
        State.FAULT_REACTION_ACTIVE: Output.BRAKE,
        State.FAULT: Output.OFF,
    }
)


def decode(controlword: int, previous: int = 0) -> Cmd | None:
    """The command of a controlword, given the one before it (fault reset is bit 7's rising
    edge; while bit 7 stays set no command is given)."""
    if controlword & FAULT_RESET_BIT:
        return Cmd.FAULT_RESET if not previous & FAULT_RESET_BIT else None
    if not controlword & 0x02:
        return Cmd.DISABLE_VOLTAGE
    if not controlword & 0x04:
        return Cmd.QUICK_STOP
    if not controlword & 0x01:
        return Cmd.SHUTDOWN
    return Cmd.ENABLE_OPERATION if controlword & 0x08 else Cmd.SWITCH_ON


def state_of(statusword: int) -> State | None:
    """The state a statusword shows (None: no state has those bits)."""
    for state, bits in STATUSWORD.items():
        if statusword & STATE_MASK[state] == bits & STATE_MASK[state]:
            return state
    return None


@dataclass
class PowerStateMachine:
    """One drive's CiA 402 state (see the module docstring).

    ``warning`` (statusword bit 7) and ``following`` (bit 12: the drive follows its target,
    e.g. not extrapolating or stopping) are the motor's to set each tick.
    """

    auto_enable: bool = True
    state: State = State.SWITCH_ON_DISABLED  # transitions 0 and 1: nothing to initialize
    controlword: int = 0
    master: bool = False  # a controlword was written since the last reset
    warning: bool = False
    following: bool = False

    def reset(self) -> None:
        """NMT reset node: transitions 0 and 1, the controlword and the master forgotten."""
        self.state = State.SWITCH_ON_DISABLED
        self.controlword = 0
        self.master = False

    def write_controlword(self, controlword: int) -> State:
        """A controlword from a master (0x6040): the master takes control (no auto-enable
        any more); the new state."""
        cmd = decode(controlword, self.controlword)
        self.controlword = controlword & 0xFFFF
        self.master = True
        if cmd is not None:
            self.state = TRANSITIONS.get((self.state, cmd), self.state)
        return self.state

    def nmt_start(self) -> State:
        """NMT start (operational): with ``auto_enable`` and no master, on to operation
        enabled (from switch on disabled, ready to switch on or switched on); the new state."""
        if self.auto_enable and not self.master and self.state in (
            State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON, State.SWITCHED_ON,
        ):  # fmt: skip
            self.state = State.OPERATION_ENABLED
        return self.state

    def fault(self) -> None:
        """The drive found a fault (its law or plant not finite, ...): transition 13 to fault
        reaction active (it brakes), unless already there or in fault."""
        if self.state not in (State.FAULT_REACTION_ACTIVE, State.FAULT):
            self.state = State.FAULT_REACTION_ACTIVE

    def fault_reaction_done(self) -> None:
        """The fault reaction (braking) is over: transition 14 to fault."""
        if self.state == State.FAULT_REACTION_ACTIVE:
            self.state = State.FAULT

    def may_drive(self) -> bool:
        """True in operation enabled: the controller's u reaches the motor."""
        return self.state == State.OPERATION_ENABLED

    def output(self) -> Output:
        """What the drive applies in its present state."""
        return OUTPUT[self.state]

    def statusword(self) -> int:
        """0x6041: the state's bits, warning, remote (always: the controlword is processed)
        and following (in operation enabled)."""
        word = STATUSWORD[self.state] | REMOTE_BIT
        if self.warning:
            word |= WARNING_BIT
        if self.following and self.state == State.OPERATION_ENABLED:
            word |= FOLLOWING_BIT
        return word
