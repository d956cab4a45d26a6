"""``SimBus``: the python-can interface ``simbus`` that joins a simulated CAN segment.

Registered through the ``can.interface`` entry-point group, so ``can.Bus(interface="simbus",
channel="rig1")`` and python-can's tools (``python -m can.logger -i simbus -c rig1``,
``can.viewer``) work with it. The channel is a segment name (its socket lives in the run
directory, see ``canflock.sim_bus.url.simbus_socket_path``) or an absolute socket path.

Frames arrive with their delivery time on the segment's shared clock and are released when
that time comes; ``Message.timestamp`` is that delivery time (epoch seconds, comparable with
``SimBus.now()`` in every process on the machine). A blocking ``recv`` sleeps until shortly
before a frame is due and spins the last ``spin_s`` (default 100 us, 0 to never spin), so the
frame is handed over within microseconds of its modelled arrival; ``recv(0)`` never waits.

Filters (``can_filters=...``, ``set_filters``) are acceptance filters in the broker, like a
CAN controller's: frames that match none are not even sent to this node (the own echo
included), and ``set_filters`` returns once the broker applies the new ones. Frames that
were already on their way under the old filters are filtered here, as python-can would, so
``recv`` never returns a frame the current filters reject. More than ``wire.MAX_FILTERS``
filters cannot be offloaded: the broker then sends everything and the node filters it.

As on a SocketCAN raw socket: a node's frames go out in the order it sent them (its transmit
queue is first in, first out), and those it sent before ``shutdown`` still go out after it;
remote frames keep their DLC; error frames (``is_error_frame``) are sent and received unless
``ignore_rx_error_frames``, whatever the filters; a node opened with ``fd=False`` gets no
CAN FD frames and cannot send one. ``bitrate`` and ``data_bitrate`` are the segment's (its
broker sets them): a node that asks for other rates is refused (``BitrateMismatchError``).
"""

from __future__ import annotations

import contextlib
import errno
import operator
import os
import select
import socket
import sys
import time
from collections import deque
from typing import Any

import can
from can import BusABC, BusState, CanInitializationError, CanOperationError, Message

from canflock.sim_bus import wire
from canflock.sim_bus.url import simbus_run_dir, simbus_socket_path

STATE_NAMES = {0: BusState.ACTIVE, 1: BusState.PASSIVE, 2: BusState.ERROR}
#: a filter no frame passes (bit 11 of a standard identifier is always 0)
MATCH_NOTHING: dict[str, Any] = {"can_id": 0x800, "can_mask": 0x800, "extended": False}


def broker_filters(filters: can.typechecking.CanFilters | None) -> list[dict[str, Any]] | None:
    """python-can filters as the broker takes them, passing exactly the frames python-can's
    ``_matches_filters`` passes ([]: everything); None if there are too many to offload.
    ValueError for a filter without an integer can_id and can_mask."""
    if not filters:
        return []
    out: list[dict[str, Any]] = []
    for f in filters:
        try:
            can_id, mask = operator.index(f["can_id"]), operator.index(f["can_mask"])
        except (KeyError, TypeError) as exc:
            raise ValueError(f"a CAN filter needs integer can_id and can_mask: {f!r}") from exc
        if can_id & mask & ~wire.MAX_ID:
            continue  # asks for identifier bits beyond 29: no frame matches it
        mask &= wire.MAX_ID
        item: dict[str, Any] = {"can_id": can_id & mask, "can_mask": mask}
        if "extended" in f:
            extended = f["extended"]
            if extended not in (0, 1):
                continue  # python-can compares it with is_extended_id: never equal
            item["extended"] = bool(extended)
        if item not in out:
            out.append(item)
    if not out:
        return [MATCH_NOTHING]
    return out if len(out) <= wire.MAX_FILTERS else None


class BitrateMismatchError(CanInitializationError):
    """A node asked for a bit rate other than its segment's (the broker sets the rates)."""


def _check_rate(segment: str, what: str, runs: int, asked: int | None) -> None:
    if asked is not None and int(asked) != runs:
        raise BitrateMismatchError(
            f"segment {segment} runs at {runs} bit/s{what}; this node asked for {int(asked)}"
        )


class SimBus(BusABC):
    """A node on a simulated CAN segment (see the module docstring)."""

    _joined = False  # BusABC.__init__ sets the filters before the broker is joined

    def __init__(
        self,
        channel: str = "canflock",
        receive_own_messages: bool = False,
        fd: bool = False,
        name: str | None = None,
        connect_timeout: float = 2.0,
        send_timeout: float = 1.0,
        spin_s: float = 100e-6,
        ignore_rx_error_frames: bool = False,
        bitrate: int | None = None,
        data_bitrate: int | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(channel=channel, receive_own_messages=receive_own_messages, **kwargs)
        self.channel_name = str(channel)
        self.path = simbus_socket_path(self.channel_name)
        self.channel_info = f"simbus segment {self.channel_name} at {self.path}"
        self.receive_own_messages = receive_own_messages
        self.fd = fd
        self._can_protocol = can.CanProtocol.CAN_FD if fd else can.CanProtocol.CAN_20
        self.ignore_rx_error_frames = ignore_rx_error_frames
        self.send_timeout = send_timeout
        self.spin_s = spin_s
        self.name = name or f"{os.path.basename(sys.argv[0]) or 'python'}-{os.getpid()}"
        self._reader = wire.Reader(wire.MAX_REPLY)  # replies (stats) may exceed MAX_RECORD
        self._pending: deque[tuple[float, Message]] = deque()  # (due on time.monotonic, frame)
        self._replies: deque[dict[str, Any]] = deque()
        self._state = BusState.ACTIVE
        self.tec = self.rec = 0
        #: frames the segment refused so far (transmit queue full, bus-off): the send itself is
        #: asynchronous, so a node reads this counter instead of an exception
        self.refused = 0
        # acceptance filters: the broker has []; a request is numbered, and until the broker
        # answers the latest one (or for ever if they could not be offloaded), RX records are
        # filtered here, so _pending only ever holds frames the current filters pass
        self._broker_filters: list[dict[str, Any]] | None = []
        self._filters_sent = self._filters_acked = 0
        self._soft_filter = False
        self._open = False
        try:
            self._sock = self._connect(connect_timeout)
            self._open = True
            err_mask = 0 if ignore_rx_error_frames else wire.ERR_MASK
            self._sock.sendall(wire.hello(self.name, receive_own_messages, fd, err_mask))
            welcome = self._wait_for(wire.WELCOME, connect_timeout)
            _, _version, self.index, self.offset, _now, self.bitrate, self.data_bitrate = welcome
            _check_rate(self.channel_name, "", self.bitrate, bitrate)
            _check_rate(self.channel_name, " in its data phase", self.data_bitrate, data_bitrate)
            self._sock.setblocking(False)
            self._joined = True
            try:
                self._push_filters(broker_filters(self._filters), connect_timeout)
            except CanOperationError as exc:
                raise CanInitializationError(str(exc)) from exc
        except BaseException:
            self.shutdown()  # a half-built bus must not warn about a missing shutdown later
            raise

    def _connect(self, timeout: float) -> socket.socket:
        deadline = time.monotonic() + timeout
        while True:
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                sock.connect(str(self.path))
                return sock
            except (FileNotFoundError, ConnectionRefusedError) as exc:
                sock.close()
                if time.monotonic() >= deadline:
                    raise CanInitializationError(
                        f"no simulated bus {self.channel_name!r} is running at {self.path}: "
                        f"start it with `canflock bus serve {self.channel_name}`"
                    ) from exc
                time.sleep(0.02)
            except OSError as exc:
                sock.close()
                raise CanInitializationError(f"cannot join {self.path}: {exc}") from exc

    def _wait_for(self, kind: int, timeout: float) -> Any:
        deadline = time.monotonic() + timeout
        self._sock.settimeout(timeout)
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise CanInitializationError(f"the broker at {self.path} did not answer")
            self._sock.settimeout(remaining)
            try:
                chunk = self._sock.recv(65536)
            except TimeoutError:
                continue
            if not chunk:
                raise CanInitializationError(f"the broker at {self.path} closed the connection")
            for k, value in self._reader.feed(chunk):
                if k == kind:
                    self._sock.settimeout(None)
                    return (k, *value) if isinstance(value, tuple) else value
                self._accept_record(k, value)

    # --- time ------------------------------------------------------------------------------
    def now(self) -> float:
        """The segment's shared clock (epoch seconds)."""
        return time.monotonic() + self.offset

    # --- I/O ---------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if not self._open:
            raise CanOperationError("Cannot operate on a closed bus")

    def _accept_record(self, kind: int, value: Any) -> None:
        if kind == wire.RX:
            msg = self._message(value)
            if not self._soft_filter or msg.is_error_frame or self._matches_filters(msg):
                self._pending.append((value.deliver_s - self.offset, msg))
        elif kind == wire.STATE:
            code, self.tec, self.rec, self.refused = value
            self._state = STATE_NAMES.get(code, BusState.ERROR)
        elif kind == wire.REPLY:
            seq = value.get("seq")
            if value.get("op") == "filters" and type(seq) is int:  # the answer to _push_filters
                self._filters_acked = seq
                self._soft_filter = seq != self._filters_sent or self._broker_filters is None
            else:
                self._replies.append(value)

    def _drain(self) -> None:
        size = 262144
        while True:
            try:
                chunk = self._sock.recv(size)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                raise CanOperationError(f"lost the simulated bus: {exc}") from exc
            if not chunk:
                self._open = False
                raise CanOperationError(f"the simulated bus {self.channel_name!r} went away")
            self._take(chunk)
            if len(chunk) < size:  # a stream socket returns less only when it has no more
                return

    def _take(self, chunk: bytes) -> None:
        """Split a chunk into records; RX records (the hot path) are parsed inline."""
        try:
            bodies = self._reader.records(chunk)
        except wire.WireError as exc:
            raise CanOperationError(f"garbled data from the simulated bus: {exc}") from exc
        unpack, hdr, offset, pending = (
            wire.RX_HEADER.unpack_from,
            wire.RX_HEADER.size,
            self.offset,
            self._pending,
        )
        soft = self._soft_filter  # changes only with a REPLY record (the broker's answer)
        for body in bodies:
            if body[0] != wire.RX:
                self._accept_record(*wire.parse(body))
                soft = self._soft_filter
                continue
            _, deliver, _start, ident, flags, dlc, n, _sender = unpack(body)
            data = body[hdr:]
            if len(data) != n:
                raise CanOperationError("garbled RX record from the simulated bus")
            msg = self._rx_message(deliver, ident, flags, dlc, data)
            if soft and not msg.is_error_frame and not self._matches_filters(msg):
                continue  # routed under filters older than the current ones
            pending.append((deliver - offset, msg))

    def send(self, msg: Message, timeout: float | None = None) -> None:
        self._check_open()
        if msg.is_fd and not self.fd:  # SocketCAN: a classic raw socket takes no CAN FD frame
            raise CanOperationError(
                f"cannot send a CAN FD frame on simbus:{self.channel_name} opened with fd=False",
                errno.EINVAL,
            )
        fd = msg.is_fd
        flags = (
            (wire.F_EXTENDED if msg.is_extended_id else 0)
            | (wire.F_FD if fd else 0)
            | (wire.F_BRS if fd and msg.bitrate_switch else 0)  # classic: dropped, as SocketCAN
            | (wire.F_ESI if fd and msg.error_state_indicator else 0)
            | (wire.F_REMOTE if msg.is_remote_frame else 0)
            | (wire.F_ERROR if msg.is_error_frame else 0)
        )
        remote = msg.is_remote_frame
        try:
            record = wire.tx(
                msg.arbitration_id,
                b"" if remote else bytes(msg.data),
                flags,
                msg.dlc if remote else -1,
            )
        except wire.WireError as exc:
            raise CanOperationError(f"cannot send this frame: {exc}") from exc
        self._send_all(record, self.send_timeout if timeout is None else timeout)

    def _send_all(self, record: bytes, timeout: float) -> None:
        view = memoryview(record)
        deadline = time.monotonic() + timeout
        while view:
            try:
                n = self._sock.send(view)
                view = view[n:]
            except (BlockingIOError, InterruptedError):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise CanOperationError(
                        "the simulated bus does not take frames (timeout)"
                    ) from None
                select.select([], [self._sock], [], remaining)
            except OSError as exc:
                raise CanOperationError(f"lost the simulated bus: {exc}") from exc

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        # True: filtered already (by the broker, or here; see _accept_record)
        self._check_open()
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            pending = self._pending
            if pending and pending[0][0] <= time.monotonic():
                return pending.popleft()[1], True  # due already: no system call
            self._drain()
            now = time.monotonic()
            if pending:
                due = pending[0][0]
                if due <= now:
                    return pending.popleft()[1], True
                if deadline is not None and deadline < due:
                    wake = deadline
                elif due - now <= self.spin_s:
                    while time.monotonic() < due:  # the last microseconds: spin, do not sleep
                        pass
                    continue
                else:
                    wake = due - self.spin_s
            else:
                wake = deadline if deadline is not None else now + 3600.0
            if deadline is not None and now >= deadline:
                return None, True
            with contextlib.suppress(InterruptedError):
                select.select([self._sock], [], [], max(0.0, wake - now))

    def _message(self, f: wire.WireFrame) -> Message:
        return self._rx_message(f.deliver_s, f.arbitration_id, f.flags, f.dlc, f.data)

    def _rx_message(self, deliver: float, ident: int, flags: int, dlc: int, data: bytes) -> Message:
        return Message(
            timestamp=deliver,
            arbitration_id=ident,
            data=data,
            is_extended_id=bool(flags & wire.F_EXTENDED),
            is_fd=bool(flags & wire.F_FD),
            bitrate_switch=bool(flags & wire.F_BRS),
            error_state_indicator=bool(flags & wire.F_ESI),
            is_remote_frame=bool(flags & wire.F_REMOTE),
            is_error_frame=bool(flags & wire.F_ERROR),
            is_rx=not flags & wire.F_OWN,
            dlc=dlc,
            channel=self.channel_name,
            check=False,
        )

    # --- acceptance filters ----------------------------------------------------------------------
    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        """python-can's hook behind ``set_filters``: hand the filters to the broker and return
        once it applies them (before the broker is joined: checked now, sent on joining)."""
        wanted = broker_filters(filters)  # ValueError for a malformed filter, at once
        if not self._joined:
            return
        self._check_open()
        keep = [p for p in self._pending if p[1].is_error_frame or self._matches_filters(p[1])]
        self._pending.clear()  # what is waiting here passes the new filters, as everything will
        self._pending.extend(keep)
        self._push_filters(wanted, self.send_timeout)

    def _push_filters(self, wanted: list[dict[str, Any]] | None, timeout: float) -> None:
        if wanted == self._broker_filters and self._filters_acked == self._filters_sent:
            return
        self._filters_sent += 1
        seq = self._filters_sent
        self._broker_filters = wanted
        self._soft_filter = True  # until the broker's answer to this request
        self._send_all(wire.filters_request(wanted or [], seq), timeout)  # None: broker sends all
        deadline = time.monotonic() + timeout
        while self._filters_acked != seq:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise CanOperationError("the simulated bus did not answer the filters request")
            with contextlib.suppress(InterruptedError):
                select.select([self._sock], [], [], remaining)
            self._drain()

    # --- control and state ---------------------------------------------------------------------
    def control(self, request: dict[str, Any], timeout: float = 2.0) -> dict[str, Any]:
        """Send a control request to the broker (stats, faults, bus_off, ping); its reply."""
        self._check_open()
        self._send_all(wire.control(request), timeout)
        deadline = time.monotonic() + timeout
        while not self._replies:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise CanOperationError("the simulated bus did not answer the control request")
            select.select([self._sock], [], [], remaining)
            self._drain()
        return self._replies.popleft()

    @property
    def state(self) -> BusState:
        """ACTIVE, PASSIVE or ERROR (bus-off), as the broker reported it."""
        with contextlib.suppress(CanOperationError):
            if self._open:
                self._drain()
        return self._state

    @state.setter
    def state(self, new_state: BusState) -> None:
        raise CanOperationError("the state of a simulated node is set by its bus")

    def shutdown(self) -> None:
        super().shutdown()
        self._open = False
        sock = getattr(self, "_sock", None)
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.close()

    @staticmethod
    def _detect_available_configs() -> list[can.typechecking.AutoDetectedConfig]:
        """The segments running now: the sockets in the run directory a broker accepts on."""
        try:
            paths = sorted(simbus_run_dir().glob("*.sock"))
        except OSError:
            return []
        return [
            {"interface": "simbus", "channel": p.name.removesuffix(".sock")}
            for p in paths
            if _accepts(p)
        ]


def _accepts(path: os.PathLike[str]) -> bool:
    """Whether a broker listens on that socket (a leftover of a killed one refuses)."""
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    probe.settimeout(0.5)
    try:
        probe.connect(os.fspath(path))
    except OSError:
        return False
    finally:
        probe.close()
    return True
