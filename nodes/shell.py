"""The process shell every canflock node runs in: ``run_node(args, name, build, ...)``.

A node (leader, motor, bridge, gateway) is a class with ``step(now)`` that a test drives on a
stepped clock; its ``main`` only says how to build it. The shell does the rest, the same way
for every node:

1. load the rig (scenario file or preset, ``--set`` overrides) and check the node's own
   options; open the node's zenoh session (bridge, gateway) and its bus. Anything wrong there
   is a ``SetupError`` (``canflock.nodes.errors``): one line ``canflock: ...`` on stderr and
   exit code 2, with whatever was
   opened closed again;
2. install the one stop-on-signals (``Stop``: SIGINT and SIGTERM end the run cleanly);
3. put the node on the bus's shared clock (``realtime_clock``), under SCHED_FIFO where the
   rig asks for it and the system allows it;
4. build the node, then announce it on zenoh (its liveliness token ``canflock/<rig>/nodes/
   <name>``: on its own session, or on a client session of ``--connect`` endpoints);
5. run it: ticks on its grid (``run_realtime``) until it is done or stopped, or its own loop;
6. close the bus and zenoh, save its statistics and samples into the run folder
   (``canflock.nodes.runfolder``) and print its summary line; exit 0, or 1 when the outputs
   could not be written.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, TypeVar

import can
import numpy as np

from canflock.nodes.clock import WallClock, reduce_timer_slack
from canflock.nodes.errors import SetupError, fail
from canflock.nodes.node import Node, NodeBase, run_realtime
from canflock.nodes.runfolder import save_outputs
from canflock.nodes.samples import PART_ROWS, SampleSink
from canflock.nodes.scheduler import LoopStats
from canflock.nodes.stop import Stop
from canflock.rig.rig import Rig
from canflock.sim_bus.capabilities import monotonic_offset
from canflock.sim_bus.url import BusUnavailableError, BusUrlError, open_bus

log = logging.getLogger(__name__)

if TYPE_CHECKING:
    from canflock.nodes.presence import Presence
    from canflock.nodes.zsession import Mode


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


class ShellNode(Protocol):
    """What the shell needs of every node: its outputs and its summary line."""

    def statistics(self, loop: dict[str, Any] | None) -> dict[str, Any]:
        """The node's statistics for nodes/<name>.json (loop: the scheduler's summary)."""
        ...

    def arrays(self) -> dict[str, np.ndarray]:
        """The node's samples for nodes/<name>.npz ({}: none)."""
        ...

    def report(self, loop: LoopStats | None) -> str:
        """The summary line printed at the end."""
        ...


class TickNode(Node, ShellNode, Protocol):
    """A node that ticks on its grid (``run_realtime``): leader, motor, bridge."""


N = TypeVar("N", bound=ShellNode)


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

    mode: Mode
    connect: Sequence[str]
    listen: Sequence[str] = ()
    config_file: str | None = None


def run_node(
    args: argparse.Namespace,
    name: str,
    build: Callable[[Process], N],
    loop: Callable[[N, Process], LoopStats | None],
    *,
    rig: Callable[[], Rig],
    check: Callable[[Rig], None] | None = None,
    session: ZenohSession | None = None,
    bus_url: str | None = None,
    realtime: bool = False,
) -> int:
    """Run one node process (see the module docstring); its exit code.

    rig: loads the rig (raises SetupError, ScenarioFileError); check: the node's own option
    checks (SetupError); session: the zenoh session the node works with; bus_url: the bus
    (default: the rig's); realtime: the rig's spin and SCHED_FIFO priority (leader, motors);
    loop: how the node runs (``ticks``: on its grid; or the node's own loop)."""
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
    stop = Stop()
    with stop.installed():
        clock = realtime_clock(bus, r.network.spin_us * 1e-6) if realtime else realtime_clock(bus)
        if realtime:
            realtime_priority(r.network.rt_priority)
        proc = Process(name, args, r, bus, clock, stop, z)
        return _run(proc, build, loop)


def _run(proc: Process, build: Callable[[Process], N], loop: Callable[[N, Process], Any]) -> int:
    """Build, announce and run the node; close everything; write its outputs."""
    from canflock.nodes.presence import clear_ready, mark_ready
    from canflock.nodes.zsession import ZenohSetupError

    presence = ready = sink = None
    try:
        node = build(proc)
        sink = _stream(node, proc)
        presence = _announce(proc)
        ready = mark_ready(proc.name)
        stats = loop(node, proc)
    except ZenohSetupError as exc:
        return fail(exc)
    finally:
        clear_ready(ready)
        _shutdown(proc, presence)
        if sink is not None:
            _last_part(node, sink)
    summary = stats.summary() if stats is not None else None
    statistics = node.statistics(summary)
    if sink is not None:
        statistics["samples"] = sink.stats()
    arrays = {} if sink is not None else node.arrays()
    wrote = save_outputs(proc.args.out, proc.name, statistics, arrays)
    wrote = wrote and (sink is None or not (sink.failed or sink.dropped))
    log.info("%s", node.report(stats))
    return 0 if wrote else 1


def _stream(node: object, proc: Process) -> SampleSink | None:
    """A CAN node with a run folder streams its samples there in parts (``nodes.samples``)."""
    out = proc.args.out
    if out is None or not isinstance(node, NodeBase) or not node.sample_logs():
        return None
    sink = SampleSink(out, proc.name, getattr(proc.args, "part_rows", PART_ROWS))
    node.stream_samples(sink)
    return sink


def _last_part(node: object, sink: SampleSink) -> None:
    """The rows not yet in a part go in the last one; the writer finishes."""
    if isinstance(node, NodeBase):
        node.cut_samples(final=True)
    sink.close()


def ticks(node: TickNode, proc: Process) -> LoopStats:
    """Run a node on its tick grid until it is done or stopped (``run_realtime``)."""
    return run_realtime(node, proc.clock, proc.stop)


def _open_session(spec: ZenohSession | None) -> Any:
    if spec is None:
        return None
    from canflock.nodes.zsession import open_session

    return open_session(spec.mode, spec.connect, spec.listen, spec.config_file)


def _announce(proc: Process) -> Presence:
    """The node's presence: its token on its own session, or on a client session of the
    --connect endpoints (none: no presence)."""
    from canflock.nodes.presence import Presence

    args = proc.args
    if proc.session is not None:
        return Presence.on(proc.session, args.rig, proc.name)
    return Presence(args.rig, proc.name, args.connect, args.zenoh_config)


def _shutdown(proc: Process, presence: Presence | None) -> None:
    """Undo what build declared, close the bus, withdraw the presence, close zenoh."""
    if proc.on_close is not None:
        with contextlib.suppress(Exception):
            proc.on_close()
    proc.bus.shutdown()
    if presence is not None:
        presence.close()
    _close(proc.session)


def _close(session: Any) -> None:
    if session is not None:
        with contextlib.suppress(Exception):
            session.close()
