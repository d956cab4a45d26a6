"""Several hosts on one machine: Linux network namespaces joined by veth pairs.

``Netns`` creates namespaces (each with ``lo`` up) and veth links between them, runs commands
inside one (``ip netns exec NS argv...``, always an argv list, never a shell string), sets a
link down or up (to cut a host off the network and restore it), and removes everything it
made on ``close()``, on leaving a ``with`` block, and at interpreter exit, also after a failure.
Every name carries a per-run suffix so that parallel runs and leftovers never collide.

``star(router, hosts)`` is the multi-host rig's layout: one link from each host to a router
namespace, host ``i`` (1-based) on 10.77.<i>.0/24 with the router at .1 and the host at .2.
The router side of a host's link is named ``to-<host>``, the host side ``to-<router>``.

Needs root (CAP_SYS_ADMIN and CAP_NET_ADMIN) and iproute2. Unix sockets with a path (the
simulated bus's broker) are *not* separated by namespaces: give each host its own segment name
and run directory. A tiny CLI for scripts::

    python -m canflock.host.netns up SUFFIX ROUTER HOST...   # prints the layout as JSON
    python -m canflock.host.netns exec NS -- ARGV...          # execs: same pid as ARGV
    python -m canflock.host.netns link NS DEV up|down
    python -m canflock.host.netns down SUFFIX                # every namespace ending in -SUFFIX
"""

from __future__ import annotations

import argparse
import atexit
import json
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any

IP = "ip"
_NAME = re.compile(r"^[A-Za-z0-9_.-]{1,40}$")
_DEV = re.compile(r"^[A-Za-z0-9_.-]{1,15}$")  # IFNAMSIZ - 1


class NetnsError(RuntimeError):
    """A namespace or link that cannot be made or changed, with the command's own words."""


@dataclass(frozen=True)
class Veth:
    """One veth pair: ``dev_a`` in namespace ``ns_a`` with ``addr_a`` (CIDR), and the peer."""

    ns_a: str
    dev_a: str
    addr_a: str
    ns_b: str
    dev_b: str
    addr_b: str

    @property
    def ip_a(self) -> str:
        """``addr_a`` without its prefix length."""
        return self.addr_a.split("/", 1)[0]

    @property
    def ip_b(self) -> str:
        """``addr_b`` without its prefix length."""
        return self.addr_b.split("/", 1)[0]


def _ip(*args: str) -> None:
    """Run ``ip ARGS``; NetnsError with its stderr on failure."""
    try:
        res = subprocess.run([IP, *args], capture_output=True, text=True, check=False)
    except FileNotFoundError:
        raise NetnsError("iproute2 is not installed (no `ip` command)") from None
    if res.returncode != 0:
        raise NetnsError(f"`ip {' '.join(args)}` failed: {res.stderr.strip() or res.returncode}")


def check_permitted() -> None:
    """NetnsError saying what is missing when namespaces cannot be made here."""
    if shutil.which(IP) is None:
        raise NetnsError("iproute2 is not installed (no `ip` command): apt-get install iproute2")
    probe = f"cfprobe-{os.getpid()}"
    try:
        _ip("netns", "add", probe)
    except NetnsError as exc:
        raise NetnsError(
            f"cannot create network namespaces here (needs root, CAP_SYS_ADMIN): {exc}"
        ) from None
    _ip("netns", "del", probe)


def list_namespaces() -> list[str]:
    """Names of every network namespace of ``ip netns list``."""
    res = subprocess.run([IP, "netns", "list"], capture_output=True, text=True, check=False)
    return [line.split()[0] for line in res.stdout.splitlines() if line.strip()]


@dataclass
class Netns:
    """Namespaces and veth links of one run; ``ns(name)`` is the full name of a namespace."""

    suffix: str
    names: list[str] = field(default_factory=list)
    links: list[Veth] = field(default_factory=list)
    _closed: bool = False

    def __post_init__(self) -> None:
        if not _NAME.match(self.suffix):
            raise NetnsError(f"invalid suffix {self.suffix!r} (letters, digits, _ . -)")
        atexit.register(self.close)

    def ns(self, name: str) -> str:
        """The namespace called ``name`` in this run: ``<name>-<suffix>``."""
        return f"{name}-{self.suffix}"

    def add(self, name: str) -> str:
        """Create namespace ``name`` (with ``lo`` up) and return its full name."""
        if not _NAME.match(name):
            raise NetnsError(f"invalid namespace name {name!r}")
        full = self.ns(name)
        _ip("netns", "add", full)
        self.names.append(full)
        _ip("-n", full, "link", "set", "lo", "up")
        return full

    def veth(self, a: str, dev_a: str, addr_a: str, b: str, dev_b: str, addr_b: str) -> Veth:
        """A veth pair between namespaces ``a`` and ``b`` (short names), both ends up and
        addressed (CIDR, e.g. 10.77.1.1/24). Created inside the namespaces, so device names
        only need to be unique within each."""
        for dev in (dev_a, dev_b):
            if not _DEV.match(dev):
                raise NetnsError(f"invalid device name {dev!r} (at most 15 characters)")
        na, nb = self.ns(a), self.ns(b)
        _ip("-n", na, "link", "add", dev_a, "type", "veth", "peer", "name", dev_b, "netns", nb)
        link = Veth(na, dev_a, addr_a, nb, dev_b, addr_b)
        self.links.append(link)
        for ns, dev, addr in ((na, dev_a, addr_a), (nb, dev_b, addr_b)):
            _ip("-n", ns, "addr", "add", addr, "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
        return link

    def set_link(self, name: str, dev: str, up: bool) -> None:
        """Set device ``dev`` of namespace ``name`` (short name) up or down."""
        _ip("-n", self.ns(name), "link", "set", dev, "up" if up else "down")

    def argv(self, name: str, argv: Sequence[str]) -> list[str]:
        """``ip netns exec <ns> argv...``: the argv that runs ``argv`` in namespace ``name``."""
        return [IP, "netns", "exec", self.ns(name), *argv]

    def popen(
        self, name: str, argv: Sequence[str], env: Mapping[str, str] | None = None, **kw: Any
    ) -> subprocess.Popen[bytes]:
        """Start ``argv`` inside namespace ``name`` (``env`` added to this environment)."""
        full_env = {**os.environ, **(env or {})}
        return subprocess.Popen(self.argv(name, argv), env=full_env, **kw)

    def run(
        self, name: str, argv: Sequence[str], timeout: float | None = 60.0
    ) -> subprocess.CompletedProcess[str]:
        """Run ``argv`` inside namespace ``name`` to completion; its output captured."""
        return subprocess.run(
            self.argv(name, argv), capture_output=True, text=True, check=False, timeout=timeout
        )

    def close(self) -> None:
        """Remove every namespace of this run (their veth ends go with them). Idempotent."""
        if self._closed:
            return
        self._closed = True
        errors = []
        for full in reversed(self.names):
            try:
                _ip("netns", "del", full)
            except NetnsError as exc:
                errors.append(str(exc))
        self.names.clear()
        self.links.clear()
        if errors:
            raise NetnsError("; ".join(errors))

    def __enter__(self) -> Netns:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def star(net: Netns, router: str, hosts: Sequence[str], subnet: str = "10.77") -> dict[str, Veth]:
    """Create ``router`` and ``hosts`` with one link from each host to the router (see the
    module docstring); host -> its link (``ip_a`` the router's address, ``ip_b`` the host's)."""
    net.add(router)
    links = {}
    for i, host in enumerate(hosts, start=1):
        net.add(host)
        links[host] = net.veth(
            router, f"to-{host}", f"{subnet}.{i}.1/24", host, f"to-{router}", f"{subnet}.{i}.2/24"
        )
    return links


def remove_suffix(suffix: str) -> list[str]:
    """Delete every namespace whose name ends in ``-<suffix>``; the names removed."""
    gone = [n for n in list_namespaces() if n.endswith(f"-{suffix}")]
    for n in gone:
        _ip("netns", "del", n)
    return gone


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m canflock.host.netns", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    up = sub.add_parser("up", help="create a star: ROUTER linked to each HOST")
    up.add_argument("suffix")
    up.add_argument("router")
    up.add_argument("hosts", nargs="+")
    down = sub.add_parser("down", help="remove every namespace ending in -SUFFIX")
    down.add_argument("suffix")
    ex = sub.add_parser("exec", help="run ARGV inside namespace NS (full name)")
    ex.add_argument("ns")
    ex.add_argument("command", nargs=argparse.REMAINDER)
    ln = sub.add_parser("link", help="set device DEV of namespace NS (full name) up or down")
    ln.add_argument("ns")
    ln.add_argument("dev")
    ln.add_argument("state", choices=("up", "down"))
    args = p.parse_args(argv)
    try:
        if args.cmd == "up":
            check_permitted()
            net = Netns(args.suffix)
            try:
                links = star(net, args.router, args.hosts)
            except BaseException:
                net.close()
                raise
            net.names.clear()  # keep them: `down SUFFIX` removes them
            layout = {
                "router": net.ns(args.router),
                "hosts": {
                    h: {"ns": link.ns_b, "ip": link.ip_b, "router_ip": link.ip_a,
                        "dev": link.dev_b}
                    for h, link in links.items()
                },
            }  # fmt: skip
            print(json.dumps(layout, indent=1))
        elif args.cmd == "down":
            for n in remove_suffix(args.suffix):
                print(f"removed {n}", file=sys.stderr)
        elif args.cmd == "exec":
            command = args.command[1:] if args.command[:1] == ["--"] else args.command
            if not command:
                p.error("exec needs a command after NS (--)")
            # replace this process: a signal to our pid reaches the command itself
            os.execvp(IP, [IP, "netns", "exec", args.ns, *command])
        else:
            _ip("-n", args.ns, "link", "set", args.dev, args.state)
    except NetnsError as exc:
        print(f"netns: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
