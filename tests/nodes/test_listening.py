"""Nothing listens beyond loopback: the sockets of a running rig (demo with zenoh router,
broker, bridge, recorder, leader and motors), read from /proc while it runs."""

from __future__ import annotations

import ipaddress
import json
import os
import re
import stat
import subprocess
import sys
import time
from pathlib import Path

CLI = [sys.executable, "-m", "canflock.cli"]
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


def test_a_running_rig_listens_on_loopback_and_private_unix_sockets_only(tmp_path: Path) -> None:
    run_dir = tmp_path / "sockets"
    env = {**os.environ, "CANFLOCK_RUN_DIR": str(run_dir)}
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [*CLI, "demo", "--duration", "2", "--motors", "1", "--set", "rates.control_hz=250",
         "--set", "network.extrapolate_s=0.5", "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while not (out / "started").exists():
            assert proc.poll() is None, proc.communicate()[0]
            assert time.monotonic() < deadline, "the demo did not start"
            time.sleep(0.1)
        pids = _tree(proc.pid)
        pids |= {
            v for v in json.loads((out / "pids.json").read_text()).values() if isinstance(v, int)
        }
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
    finally:
        text, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, text
    assert listening, "the zenoh router should listen (on loopback)"
    assert all(addr in LOOPBACK for _, addr in listening), listening
    assert unix, "the bus broker should listen on its Unix socket"
    for path in unix:
        if path.startswith("@"):
            continue  # abstract sockets of libraries (none expected; they are not files)
        assert Path(path).is_relative_to(run_dir), path
    mode = stat.S_IMODE(run_dir.stat().st_mode)
    assert mode & 0o077 == 0, oct(mode)  # the run directory is the owner's alone
