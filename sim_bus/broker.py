"""The simulated CAN segment's broker: the bus model in real time, clients on a Unix socket.

Nodes in other processes join through ``SimBus`` (the python-can interface ``simbus``). The
broker owns the ``BusModel``: a frame a client sends is enqueued at the broker's clock, the
model arbitrates at every bus-idle instant, and each decided delivery is pushed to its
receiver at once with its delivery time, which the client releases when that time comes
(so the wire time of the model, not the broker's wake-up latency, sets when a frame arrives).

The broker never blocks on a client: output is buffered per client and a client whose buffer
passes ``MAX_BACKLOG`` bytes loses frames (counted, like a full CAN receive FIFO). A client
that sends garbage is dropped; one that disappears is removed; everyone else goes on.

A client may set acceptance filters (``{"op": "filters", ...}``, see ``wire``): like a CAN
controller's hardware filters, frames that match none of them are skipped when routing (counted
per client and in ``frames_filtered``) and never reach that client's output. Error frames pass
by the error mask of the client's HELLO instead, as on a SocketCAN raw socket; a client that
did not ask for CAN FD gets no CAN FD frames, and a CAN FD frame it sends is refused (counted
per client and in ``frames_rejected``; the client stays), as a classic raw socket refuses it.
The bus log (``on_frame``) gets every frame on the wire, error frames included.
"""

from __future__ import annotations

import contextlib
import errno
import math
import os
import select
import socket
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from canflock.sim_bus import wire
from canflock.sim_bus.config import BusConfig, Faults, faults_from_dict
from canflock.sim_bus.model import BUS_OFF, PASSIVE, BusModel, Frame, Transmission

MAX_BACKLOG = 4 * 2**20  # bytes of undelivered output per client before frames are dropped
IDLE_WAKE_S = 0.05  # housekeeping wake-up when nothing is scheduled
STATE_CHECK_S = 0.01  # error states are sent on every frame, and at least this often
STATE_CODES = {"error_active": 0, PASSIVE: 1, BUS_OFF: 2}
EXT_KEY = 1 << 29  # filter verdict keys: the identifier, this bit set for an extended one
MAX_VERDICTS = 4096  # memoized filter verdicts per client (forgotten all at once beyond)


@dataclass
class ClientConn:
    """One connected node."""

    sock: socket.socket
    reader: wire.Reader = field(default_factory=wire.Reader)
    out: bytearray = field(default_factory=bytearray)
    index: int | None = None
    name: str = "?"
    fd: bool = False
    dropped: int = 0
    rejected: int = 0  # frames refused (CAN FD from a classic client)
    last_state: tuple[int, int, int, int] = (0, 0, 0, 0)
    filters: tuple[wire.Filter, ...] = ()
    #: memoized filter verdicts by identifier (| EXT_KEY if extended); None: no filters
    verdicts: dict[int, bool] | None = None
    filtered: int = 0

    def set_filters(self, filters: tuple[wire.Filter, ...]) -> None:
        """Replace the acceptance filters (empty: every frame)."""
        self.filters = filters
        self.verdicts = {} if filters else None

    def accepts(self, key: int) -> bool:
        """Whether a frame passes the filters (``key``: the identifier | EXT_KEY if extended);
        the verdict is memoized, so the filters are scanned once per identifier."""
        ident = key & wire.MAX_ID
        ext = 1 if key & EXT_KEY else 0
        ok = False
        for can_id, mask, f_ext in self.filters:
            if ident & mask == can_id and (f_ext < 0 or f_ext == ext):
                ok = True
                break
        verdicts = self.verdicts
        if verdicts is not None:
            if len(verdicts) >= MAX_VERDICTS:
                verdicts.clear()
            verdicts[key] = ok
        return ok


@dataclass
class BrokerStats:
    """Broker-side counters (the bus's own are in the model)."""

    clients_total: int = 0
    clients_dropped_garbage: int = 0
    clients_gone: int = 0
    records_in: int = 0
    frames_out: int = 0
    frames_dropped_backlog: int = 0
    frames_filtered: int = 0
    frames_rejected: int = 0


class Broker:
    """Serve one simulated segment on a Unix socket at ``path``."""

    def __init__(
        self,
        path: Path,
        config: BusConfig,
        clock: Callable[[], float] = time.monotonic,
        on_frame: Callable[[can.Message], None] | None = None,
    ) -> None:
        self.path = path
        self.config = config
        self.clock = clock
        self.offset = time.time() - time.monotonic() if clock is time.monotonic else 0.0
        self.model = BusModel(config, start_s=clock())
        self.on_frame = on_frame
        self._next_state_check = 0.0
        self.stats = BrokerStats()
        self.clients: dict[int, ClientConn] = {}
        self._leaving: set[int] = set()  # model nodes of closed clients, until their queue is sent
        path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        if path.exists() or path.is_socket():
            self._claim_stale(path)
        self.listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.listener.bind(str(path))
        os.chmod(path, 0o600)  # local user only: nothing listens on the network
        self.listener.listen(64)
        self.listener.setblocking(False)

    @staticmethod
    def _claim_stale(path: Path) -> None:
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            probe.connect(str(path))
        except OSError:
            path.unlink(missing_ok=True)  # nobody serves it: a leftover of a killed broker
            return
        finally:
            probe.close()
        raise OSError(errno.EADDRINUSE, f"a simulated bus is already running at {path}")

    def shared_time(self, t: float) -> float:
        """A model time on the shared clock (epoch seconds)."""
        return t + self.offset

    # --- main loop -----------------------------------------------------------------------------
    def serve(self, stop: Callable[[], bool], max_wait_s: float = IDLE_WAKE_S) -> None:
        """Run until ``stop()`` is true (checked at least every max_wait_s)."""
        while not stop():
            self.step(max_wait_s)

    def step(self, max_wait_s: float = IDLE_WAKE_S) -> None:
        """One turn: decide the bus up to now, push deliveries, wait for input, read it."""
        self._route(self.model.advance_frames(self.clock()))
        if self._leaving:
            self._remove_left()
        self._flush_all()
        nxt = self.model.next_event_s()
        wait = max_wait_s if nxt is None else min(max_wait_s, max(0.0, nxt - self.clock()))
        socks = [c.sock for c in self.clients.values()]
        writers = [c.sock for c in self.clients.values() if c.out]
        try:
            readable, writable, _ = select.select([self.listener, *socks], writers, [], wait)
        except (OSError, ValueError):
            self._reap_closed()
            return
        for s in writable:
            conn = self.clients.get(s.fileno())
            if conn is not None:
                self._flush(conn)
        for s in readable:
            if s is self.listener:
                self._accept()
            else:
                conn = self.clients.get(s.fileno())
                if conn is not None:
                    self._read(conn)

    # --- clients ---------------------------------------------------------------------------------
    def _accept(self) -> None:
        while True:
            try:
                sock, _ = self.listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            sock.setblocking(False)
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
            self.clients[sock.fileno()] = ClientConn(sock)
            self.stats.clients_total += 1

    def _drop(self, conn: ClientConn, garbage: bool) -> None:
        if not garbage:
            self._read_rest(conn)  # frames it sent before it went: they still go out
        fd = conn.sock.fileno()
        if garbage:
            self.stats.clients_dropped_garbage += 1
        else:
            self.stats.clients_gone += 1
        if conn.index is not None:
            self._leave(conn.index, keep_queue=not garbage)
        with contextlib.suppress(OSError):
            conn.sock.close()
        self.clients.pop(fd, None)

    def _leave(self, index: int, keep_queue: bool) -> None:
        """A client is gone. Its frames already accepted still go out, as a SocketCAN socket's
        queued frames are sent after it closes: its model node leaves once its queue is empty
        (a garbage client's at once)."""
        node = self.model.nodes.get(index)
        if keep_queue and node is not None and node.queue:
            self._leaving.add(index)
        else:
            self.model.remove_node(index)

    def _remove_left(self) -> None:
        for index in list(self._leaving):
            node = self.model.nodes.get(index)
            if node is None or not node.queue or node.bus_off_until is not None:
                self._leaving.discard(index)
                self.model.remove_node(index)

    def _reap_closed(self) -> None:
        for fd, conn in list(self.clients.items()):
            if conn.sock.fileno() < 0:
                self.clients.pop(fd, None)
                if conn.index is not None:
                    self._leave(conn.index, keep_queue=True)

    def _read_rest(self, conn: ClientConn) -> None:
        """Take what a closing client sent and the broker has not read yet (a send to it may
        fail first: a client that closes with unread input makes its peer's sends fail)."""
        while conn.index is not None and conn.sock.fileno() >= 0:
            try:
                chunk = conn.sock.recv(65536)
            except OSError:
                return
            if not chunk:
                return
            try:
                self._take(conn, chunk)
            except (wire.WireError, ValueError, TypeError, KeyError, struct.error):
                return

    def _read(self, conn: ClientConn) -> None:
        try:
            chunk = conn.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop(conn, garbage=False)
            return
        if not chunk:
            self._drop(conn, garbage=False)
            return
        try:
            self._take(conn, chunk)
        except (wire.WireError, ValueError, TypeError, KeyError, struct.error):
            self._drop(conn, garbage=True)

    def _take(self, conn: ClientConn, chunk: bytes) -> None:
        """Handle the records in a chunk from a client (WireError if one is malformed)."""
        bodies = conn.reader.records(chunk)
        self.stats.records_in += len(bodies)
        now = self.clock()
        unpack, hdr = wire.TX_HEADER.unpack_from, wire.TX_HEADER.size
        for body in bodies:
            if body[0] == wire.TX and conn.index is not None:  # the hot path, parsed inline
                _, ident, flags, dlc, n = unpack(body)
                data = body[hdr:]
                if len(data) != n:
                    raise wire.WireError("TX length does not match its data")
                self._transmit(conn, ident, data, flags, dlc, now)
            else:
                self._handle(conn, *wire.parse(body))

    def _transmit(
        self, conn: ClientConn, ident: int, data: bytes, flags: int, dlc: int, now: float
    ) -> None:
        """A client's frame to its model node (WireError if malformed; a CAN FD frame from a
        classic client is refused and counted, as a classic raw socket refuses it)."""
        wire.check_frame(ident, data, flags, dlc)
        assert conn.index is not None
        if flags & wire.F_FD and not conn.fd:
            conn.rejected += 1
            self.stats.frames_rejected += 1
            return
        frame = Frame(
            ident,
            data,
            bool(flags & wire.F_EXTENDED),
            bool(flags & wire.F_FD),
            bool(flags & wire.F_BRS),
            bool(flags & wire.F_REMOTE),
            dlc=dlc,
            error_state_indicator=bool(flags & wire.F_ESI),
            is_error=bool(flags & wire.F_ERROR),
        )
        self.model.enqueue(conn.index, frame, now)

    def _handle(self, conn: ClientConn, kind: int, value: Any) -> None:
        if conn.index is None:
            if kind != wire.HELLO:
                raise wire.WireError("the first record must be HELLO")
            name, receive_own, fd, err_mask = value
            conn.name, conn.fd = name, fd
            conn.index = self.model.add_node(name, receive_own, fd, err_mask)
            now = self.clock()
            conn.out += wire.welcome(
                conn.index,
                self.offset,
                self.shared_time(now),
                self.config.bitrate,
                self.config.data_bitrate,
            )
            return
        if kind == wire.TX:
            f: wire.WireFrame = value
            self._transmit(conn, f.arbitration_id, f.data, f.flags, f.dlc, self.clock())
        elif kind == wire.CONTROL:
            if value.get("op") == "filters":  # belongs to this connection, not to the bus
                reply = self._set_filters(conn, value)
            else:
                reply = self.control(value)
            try:
                record = wire.control(reply, wire.REPLY)
            except wire.WireError as exc:  # too large: the request was fine, the answer is not
                record = wire.control({"op": "error", "error": str(exc)}, wire.REPLY)
            conn.out += record
        else:
            raise wire.WireError(f"unexpected record type {kind} from a client")

    def _set_filters(self, conn: ClientConn, request: dict[str, Any]) -> dict[str, Any]:
        """Apply a client's filters request (WireError if malformed: the client is dropped)."""
        conn.set_filters(wire.check_filters(request))
        reply: dict[str, Any] = {"op": "filters", "ok": True, "count": len(conn.filters)}
        if "seq" in request:
            reply["seq"] = request["seq"]
        return reply

    # --- control ---------------------------------------------------------------------------------
    def control(self, request: dict[str, Any]) -> dict[str, Any]:
        """Answer a control request (stats, faults, bus_off, ping)."""
        op = request.get("op")
        if op == "stats":
            return {
                "op": "stats",
                "bus": self.model.snapshot(),
                "broker": vars(self.stats),
                "clients": {
                    c.name: {
                        "index": c.index,
                        "dropped": c.dropped,
                        "backlog_bytes": len(c.out),
                        "filters": len(c.filters),
                        "filtered": c.filtered,
                        "rejected": c.rejected,
                    }
                    for c in self.clients.values()
                },
            }
        if op == "faults":
            try:
                self.model.set_faults(_usable(faults_from_dict(request.get("faults", {}))))
            except (ValueError, TypeError) as exc:
                return {"op": "error", "error": str(exc)}
            return {"op": "faults", "ok": True}
        if op == "bus_off":
            after = request.get("recover_after_s")
            if after is not None and not (_is_number(after) and 0 <= after < math.inf):
                return {"op": "error", "error": "recover_after_s must be a finite number >= 0"}
            ok = self.model.force_bus_off(str(request.get("node")), after)
            return {"op": "bus_off", "ok": ok}
        if op == "ping":
            return {"op": "pong", "now": self.shared_time(self.clock())}
        if op == "filters":
            return {"op": "error", "error": "filters are set by a client for its connection"}
        return {"op": "error", "error": f"unknown op {op!r}"}

    # --- output ----------------------------------------------------------------------------------
    def _route(self, transmissions: list[Transmission]) -> None:
        by_index = {c.index: c for c in self.clients.values() if c.index is not None}
        rx_header = wire.RX_HEADER
        for tr in transmissions:
            f = tr.frame
            if self.on_frame is not None and not tr.lost:
                self.on_frame(self._message(f, self.shared_time(tr.end_s)))
            flags = (
                (wire.F_EXTENDED if f.is_extended else 0)
                | (wire.F_FD if f.is_fd else 0)
                | (wire.F_BRS if f.bitrate_switch else 0)
                | (wire.F_REMOTE if f.is_remote else 0)
                | (wire.F_ESI if f.error_state_indicator else 0)
                | (wire.F_ERROR if f.is_error else 0)
            )
            start = self.shared_time(tr.start_s)
            n = len(f.data)
            dlc = f.data_length_code
            key = (f.arbitration_id | EXT_KEY) if f.is_extended else f.arbitration_id
            filtered = not f.is_error  # error frames pass by the error mask (in the model)
            cache: dict[tuple[float, bool], bytes] = {}
            for receiver, when, own in tr.receivers:
                conn = by_index.get(receiver)
                if conn is None:
                    continue
                verdicts = conn.verdicts
                # acceptance filters: skipped before anything is queued
                if verdicts is not None and filtered:
                    ok = verdicts.get(key)
                    if not (conn.accepts(key) if ok is None else ok):
                        conn.filtered += 1
                        self.stats.frames_filtered += 1
                        continue
                if len(conn.out) > MAX_BACKLOG:
                    conn.dropped += 1
                    self.stats.frames_dropped_backlog += 1
                    continue
                record = cache.get((when, own))
                if record is None:  # one record per distinct (time, echo): usually one per frame
                    body = rx_header.pack(
                        wire.RX,
                        self.shared_time(when),
                        start,
                        f.arbitration_id,
                        flags | (wire.F_OWN if own else 0),
                        dlc,
                        n,
                        f.sender,
                    )
                    record = wire.frame_record(body + f.data)
                    cache[(when, own)] = record
                conn.out += record
                self.stats.frames_out += 1
        now = self.clock()
        if not transmissions and now < self._next_state_check:
            return
        self._next_state_check = now + STATE_CHECK_S
        for conn in self.clients.values():
            node = self.model.nodes.get(conn.index) if conn.index is not None else None
            if node is not None:
                refused = node.stats.tx_overflow + node.stats.flushed_bus_off
                st = (STATE_CODES[node.state], min(node.tec, 255), node.rec, refused)
                if st != conn.last_state:
                    conn.last_state = st
                    conn.out += wire.state(*st)

    def _message(self, f: Frame, timestamp: float) -> can.Message:
        return can.Message(
            timestamp=timestamp,
            arbitration_id=f.arbitration_id,
            data=f.data,
            is_extended_id=f.is_extended,
            is_fd=f.is_fd,
            bitrate_switch=f.bitrate_switch,
            is_remote_frame=f.is_remote,
            is_error_frame=f.is_error,
            error_state_indicator=f.error_state_indicator,
            dlc=f.data_length_code,
            channel="simbus",
            check=False,
        )

    def _flush(self, conn: ClientConn) -> None:
        if not conn.out:
            return
        try:
            n = conn.sock.send(conn.out)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop(conn, garbage=False)
            return
        del conn.out[:n]

    def _flush_all(self) -> None:
        for conn in list(self.clients.values()):
            self._flush(conn)

    def close(self) -> None:
        """Close every client and the listener; remove the socket file."""
        for conn in list(self.clients.values()):
            with contextlib.suppress(OSError):
                conn.sock.close()
        self.clients.clear()
        with contextlib.suppress(OSError):
            self.listener.close()
        with contextlib.suppress(OSError):
            self.path.unlink(missing_ok=True)


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _usable(faults: Faults) -> Faults:
    """``faults`` if the model can run them; TypeError for values of a type the config's checks
    let through but the bus model cannot use (a control request is JSON from any client: a
    float identifier or DLC, NaN histogram weights would break the broker's loop later)."""
    for spec in faults.interference:
        if type(spec.arbitration_id) is not int or type(spec.dlc) is not int:
            raise TypeError("interference arbitration_id and dlc must be integers")
        if not isinstance(spec.name, str):
            raise TypeError("interference name must be a string")
        for v in (spec.period_s, spec.share):
            if v is not None and not (_is_number(v) and math.isfinite(v)):
                raise TypeError("interference period_s and share must be finite numbers")
        if spec.stop_s is not None and not _is_number(spec.stop_s):
            raise TypeError("interference stop_s must be a number")
    if not all(_is_number(w) and math.isfinite(w) for w in faults.delay.weights):
        raise TypeError("delay weights must be finite numbers")
    return faults
