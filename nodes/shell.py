"""The process shell every canflock node runs in: ``run_node(args, name, build, ...)``.

A node (leader, motor, bridge, gateway) is a class with ``step(now)`` that a test drives on a
stepped clock; its ``main`` only says how to build it. The shell does the rest, the same way
for every node:

1. load the rig (scenario file or preset, ``--set`` overrides) and check the node's own
   options; open the node's zenoh session (bridge, gateway) and its bus. Anything wrong there
   is a ``SetupError``: one line ``canflock: ...`` on stderr and exit code 2, with whatever was
   opened closed again;
2. install the one stop-on-signals (``Stop``: SIGINT and SIGTERM end the run cleanly);
3. put the node on the bus's shared clock (``realtime_clock``), under SCHED_FIFO where the
   rig asks for it and the system allows it;
4. build the node, then announce it on zenoh (its liveliness token ``canflock/<rig>/nodes/
   <name>``: on its own session, or on a client session of ``--zenoh`` endpoints);
5. run it: ticks on its grid (``run_realtime``) until it is done or stopped, or its own loop;
6. close the bus and zenoh, save its statistics and samples into the run folder
   (``canflock.nodes.runfolder``) and print its summary line; exit 0, or 1 when the outputs
   could not be written.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from types import FrameType
from typing import Any, Protocol

import can
import numpy as np

from canflock.nodes.clock import WallClock, reduce_timer_slack
from canflock.nodes.node import Node, run_realtime
from canflock.nodes.runfolder import save_outputs
from canflock.nodes.scheduler import LoopStats
from canflock.rig.rig import Rig
from canflock.sim_bus.capabilities import monotonic_offset
from canflock.sim_bus.url import BusUnavailableError, BusUrlError, open_bus


class SetupError(Exception):
    """Input or surroundings that keep a process from starting (a bad option or scenario, a
    bus or zenoh that cannot be opened): printed as one line, exit code 2."""


def fail(exc: BaseException) -> int:
    """Print ``canflock: <exc>`` on stderr; exit code 2."""
    print(f"canflock: {exc}", file=sys.stderr)
    return 2


# --- stopping --------------------------------------------------------------------------------


class Stop:
    """The one stop-on-signals of a process: a signal of ``signals`` (SIGINT and SIGTERM) sets
    it. ``stop()`` says whether it is set, ``wait(timeout)`` sleeps until it is (or the time is
    up). Install it with ``installed()``, which puts the previous handlers back at its end.

    interrupt: while true, a signal also raises KeyboardInterrupt in the main thread, to leave
    a blocking call at once (``interruptible()`` turns it on for a block). escalate: from the
    second signal on, raise KeyboardInterrupt (the first asked for a clean stop). notice: called
    on the first signal (e.g. to say what stopping will do)."""

    def __init__(
        self,
        signals: Sequence[signal.Signals] = (signal.SIGINT, signal.SIGTERM),
        *,
        escalate: bool = False,
        notice: Callable[[], None] | None = None,
    ) -> None:
        self.signals = tuple(signals)
        self.escalate = escalate
        self.notice = notice
        self.interrupt = False
        self.count = 0
        self._event = threading.Event()

    def __call__(self) -> bool:
        return self._event.is_set()

    def set(self) -> None:
        """Stop (as a signal would, without its side effects)."""
        self._event.set()

    def wait(self, timeout: float | None = None) -> bool:
        """Sleep until stopped or ``timeout`` s passed; whether it is stopped."""
        return self._event.wait(timeout)

    def handle(self, _signum: int, _frame: FrameType | None) -> None:
        """The signal handler."""
        self.count += 1
        first = not self._event.is_set()
        self._event.set()
        if first and self.notice is not None:
            self.notice()
        if self.interrupt or (self.escalate and not first):
            raise KeyboardInterrupt

    @contextlib.contextmanager
    def installed(self) -> Iterator[Stop]:
        """Handle the signals in this block; the previous handlers afterwards."""
        old = {s: signal.signal(s, self.handle) for s in self.signals}
        try:
            yield self
        finally:
            for s, handler in old.items():
                signal.signal(s, handler)

    def install(self) -> Stop:
        """Handle the signals from now on, for the rest of the process."""
        for s in self.signals:
            signal.signal(s, self.handle)
        return self

    @contextlib.contextmanager
    def interruptible(self) -> Iterator[None]:
        """In this block a signal raises KeyboardInterrupt (a blocking call ends at once)."""
        was, self.interrupt = self.interrupt, True
        try:
            if self():
                raise KeyboardInterrupt
            yield
        finally:
            self.interrupt = was


# --- the bus and the clock -----------------------------------------------------------------


def open_node_bus(url: str, name: str, rig: Rig) -> can.BusABC:
    """The node's bus (``name`` identifies it on a simulated segment), or SetupError."""
    options: dict[str, object] = {"fd": rig.bus.fd}
    if url.startswith("simbus:"):
        options["name"] = name
        options["connect_timeout"] = 10.0
    try:
        return open_bus(url, **options)
    except (BusUrlError, BusUnavailableError) as exc:
        raise SetupError(str(exc)) from None


def realtime_priority(priority: int) -> bool:
    """Run this process under SCHED_FIFO at ``priority`` (Linux, needs CAP_SYS_NICE); False
    where that is not allowed. A periodic node then preempts ordinary work at its deadlines;
    the kernel's real-time throttling (95 % by default) keeps the rest of the system alive."""
    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, PermissionError):
        return False
    return True


def realtime_clock(bus: can.BusABC, spin_s: float = 50e-6) -> WallClock:
    """A wall clock on the bus's shared time base: a simulated segment's own clock, or the
    monotonic clock expressed in epoch seconds (as SocketCAN's receive timestamps)."""
    reduce_timer_slack()
    return WallClock(spin_s=spin_s, offset=monotonic_offset(bus))


# --- the shell -------------------------------------------------------------------------------


class ProcessNode(Node, Protocol):
    """What the shell needs of a node besides ``Node`` (period_s, origin_s, done, step)."""

    def statistics(self, loop: dict[str, Any] | None) -> dict[str, Any]:
        """The node's statistics for nodes/<name>.json (loop: the scheduler's summary)."""
        ...

    def arrays(self) -> dict[str, np.ndarray]:
        """The node's samples for nodes/<name>.npz ({}: none)."""
        ...

    def report(self, loop: LoopStats | None) -> str:
        """The summary line printed at the end."""
        ...


@dataclass
class Process:
    """A node's process as ``build`` sees it."""

    name: str
    args: argparse.Namespace
    rig: Rig
    bus: can.BusABC
    clock: WallClock
    stop: Stop
    session: Any = None  # the node's own zenoh session (bridge, gateway), else None
    on_close: Callable[[], None] | None = None  # what build declared that must be undone


@dataclass(frozen=True)
class ZenohSession:
    """A zenoh session the node needs (opened before its bus): mode and endpoints."""

    mode: str
    connect: Sequence[str]
    listen: Sequence[str] = ()
    config_file: str | None = None


def run_node(
    args: argparse.Namespace,
    name: str,
    build: Callable[[Process], ProcessNode],
    *,
    rig: Callable[[], Rig],
    check: Callable[[Rig], None] | None = None,
    session: ZenohSession | None = None,
    bus_url: str | None = None,
    realtime: bool = False,
    loop: Callable[[ProcessNode, Process], LoopStats | None] | None = None,
) -> int:
    """Run one node process (see the module docstring); its exit code.

    rig: loads the rig (raises SetupError, ScenarioFileError); check: the node's own option
    checks (SetupError); session: the zenoh session the node works with; bus_url: the bus
    (default: the rig's); realtime: the rig's spin and SCHED_FIFO priority (leader, motors);
    loop: the node's own run loop (default: ``run_realtime`` on its tick grid)."""
    from canflock.nodes.zsession import ZenohSetupError
    from canflock.rig.scenario_file import ScenarioFileError

    try:
        r = rig()
        if check is not None:
            check(r)
        z = _open_session(session)
    except (SetupError, ScenarioFileError, ZenohSetupError) as exc:
        return fail(exc)
    try:
        bus = open_node_bus(bus_url or r.bus.url, name, r)
    except SetupError as exc:
        _close(z)
        return fail(exc)
    stop = Stop().install()
    clock = realtime_clock(bus, r.network.spin_us * 1e-6) if realtime else realtime_clock(bus)
    if realtime:
        realtime_priority(r.network.rt_priority)
    proc = Process(name, args, r, bus, clock, stop, z)
    node = build(proc)
    try:
        presence = _announce(proc)
    except ZenohSetupError as exc:
        _shutdown(proc, None)
        return fail(exc)
    try:
        stats = (loop or _ticks)(node, proc)
    finally:
        _shutdown(proc, presence)
    summary = stats.summary() if stats is not None else None
    wrote = save_outputs(args.out, name, node.statistics(summary), node.arrays())
    print(node.report(stats), file=sys.stderr)
    return 0 if wrote else 1


def _ticks(node: ProcessNode, proc: Process) -> LoopStats:
    return run_realtime(node, proc.clock, proc.stop)


def _open_session(spec: ZenohSession | None) -> Any:
    if spec is None:
        return None
    from canflock.nodes.zsession import open_session

    return open_session(spec.mode, spec.connect, spec.listen, spec.config_file)  # type: ignore[arg-type]


def _announce(proc: Process) -> Any:
    """The node's presence: its token on its own session, or a Presence of --zenoh."""
    from canflock.nodes.presence import Presence
    from canflock.nodes.zsession import rig_key

    if proc.session is not None:
        return proc.session.liveliness().declare_token(rig_key(proc.args.rig, "nodes", proc.name))
    args = proc.args
    return Presence(args.rig, proc.name, args.zenoh, args.zenoh_config)


def _shutdown(proc: Process, presence: Any) -> None:
    """Undo what build declared, close the bus, withdraw the presence, close zenoh."""
    if proc.on_close is not None:
        with contextlib.suppress(Exception):
            proc.on_close()
    proc.bus.shutdown()
    if presence is not None:
        with contextlib.suppress(Exception):
            (presence.close if hasattr(presence, "close") else presence.undeclare)()
    _close(proc.session)


def _close(session: Any) -> None:
    if session is not None:
        with contextlib.suppress(Exception):
            session.close()
