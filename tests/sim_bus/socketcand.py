"""A tiny socketcand server for tests: the rawmode part of the socketcand protocol
(https://github.com/linux-can/socketcand, doc/protocol.md) on 127.0.0.1, every client that
opened the same bus sharing it as one CAN segment (a frame reaches every other client, as
a frame on a SocketCAN interface reaches every other raw socket).

Enough for python-can's ``socketcand`` interface: ``< hi >``, ``< open <bus> >``,
``< rawmode >``, ``< send <id> <dlc> <bytes...> >`` in, ``< frame <id> <s.us> <hex> >`` out.
"""

from __future__ import annotations

import contextlib
import re
import socket
import threading
import time
from types import TracebackType

_SEND = re.compile(r"< send ([0-9A-Fa-f]{1,8}) ([0-9A-Fa-f]) ?((?:[0-9A-Fa-f]{1,2} ?)*)>")


class SocketcandHub:
    """``with SocketcandHub() as hub``: a server at ``hub.port``; ``hub.frames`` counts the
    frames it relayed."""

    def __init__(self) -> None:
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port: int = self._listener.getsockname()[1]
        self._lock = threading.Lock()
        self._clients: dict[socket.socket, str] = {}  # socket -> the bus it opened
        self._threads: list[threading.Thread] = []
        self.frames = 0
        self._accepting = threading.Thread(target=self._accept, daemon=True)
        self._accepting.start()

    def url(self, bus: str = "can0") -> str:
        return f"socketcand:{bus}?host=127.0.0.1&port={self.port}"

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self._listener.accept()
            except OSError:
                return
            t = threading.Thread(target=self._serve, args=(conn,), daemon=True)
            self._threads.append(t)
            t.start()

    def _serve(self, conn: socket.socket) -> None:
        try:
            conn.sendall(b"< hi >")
            buf = b""
            while True:
                data = conn.recv(4096)
                if not data:
                    return
                buf += data
                while b">" in buf:
                    command, _, buf = buf.partition(b">")
                    self._command(conn, command.decode("ascii").strip() + " >")
        except OSError:
            return
        finally:
            with self._lock:
                self._clients.pop(conn, None)
            conn.close()

    def _command(self, conn: socket.socket, command: str) -> None:
        if command.startswith("< open "):
            with self._lock:
                self._clients[conn] = command[7:-2].strip()
            conn.sendall(b"< ok >")
        elif command == "< rawmode >":
            conn.sendall(b"< ok >")
        elif m := _SEND.fullmatch(command):
            can_id, dlc, data = m.group(1), int(m.group(2), 16), m.group(3).split()
            payload = "".join(f"{int(b, 16):02X}" for b in data[:dlc])
            stamp = f"{time.time():.6f}"
            line = f"< frame {can_id.upper()} {stamp} {payload} >".encode("ascii")
            with self._lock:
                bus = self._clients.get(conn)
                others = [c for c, b in self._clients.items() if b == bus and c is not conn]
                self.frames += 1
            for other in others:
                with contextlib.suppress(OSError):
                    other.sendall(line)
        else:
            conn.sendall(b"< error unknown command >")

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self._listener.shutdown(socket.SHUT_RDWR)  # wakes the blocked accept()
        self._listener.close()
        with self._lock:
            clients = list(self._clients)
        for c in clients:
            with contextlib.suppress(OSError):
                c.shutdown(socket.SHUT_RDWR)
        self._accepting.join(timeout=5)
        for t in self._threads:
            t.join(timeout=5)

    def __enter__(self) -> SocketcandHub:
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
