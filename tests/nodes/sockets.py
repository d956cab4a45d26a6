"""What a running rig's processes hold open, read from /proc: their listening sockets (TCP,
UDP) and Unix sockets. Helpers of the tests that check nothing listens beyond loopback."""

from __future__ import annotations

import ipaddress
import os
import re
from pathlib import Path

LOOPBACK = ("127.0.0.1", "::1")
TCP_LISTEN = "0A"


def _tree(pid: int) -> set[int]:
    """pid and its descendants (through /proc/<pid>/task/<tid>/children)."""
    out, todo = set(), [pid]
    while todo:
        p = todo.pop()
        if p in out:
            continue
        out.add(p)
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                todo += [int(c) for c in (task / "children").read_text().split()]
            except OSError:
                continue
    return out


def _socket_inodes(pids: set[int]) -> set[str]:
    inodes = set()
    for pid in pids:
        for fd in Path(f"/proc/{pid}/fd").glob("*"):
            try:
                m = re.fullmatch(r"socket:\[(\d+)\]", os.readlink(fd))
            except OSError:
                continue
            if m:
                inodes.add(m.group(1))
    return inodes


def _address(hexaddr: str) -> str:
    ip = hexaddr.split(":", maxsplit=1)[0]
    if len(ip) == 8:  # IPv4, little-endian
        return ".".join(str(int(ip[i : i + 2], 16)) for i in (6, 4, 2, 0))
    words = [ip[i : i + 8] for i in range(0, 32, 8)]
    raw = b"".join(bytes.fromhex(w)[::-1] for w in words)
    return str(ipaddress.IPv6Address(raw))


def open_sockets(pids: set[int]) -> tuple[list[tuple[str, str]], list[str]]:
    """(protocol, address) of every listening TCP or bound UDP socket of ``pids``, and the
    paths of their listening Unix sockets."""
    inodes = _socket_inodes(pids)
    listening = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        for line in Path(f"/proc/net/{proto}").read_text().splitlines()[1:]:
            f = line.split()
            if f[9] in inodes and (proto.startswith("udp") or f[3] == TCP_LISTEN):
                listening.append((proto, _address(f[1])))
    unix = []
    for line in Path("/proc/net/unix").read_text().splitlines()[1:]:
        f = line.split()
        if len(f) >= 8 and f[6] in inodes and f[3] == "00010000":  # __SO_ACCEPTCON
            unix.append(f[7])
    return listening, unix
