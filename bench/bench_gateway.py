"""Benchmark: one gateway hop (segment a -> zenoh -> segment b), latency and loss-free rate.

Two simulated segments (two ``canflock bus serve`` brokers), a zenoh router on
tcp/127.0.0.1 and two ``canflock gateway`` processes (clients of the router), all real
processes on this host.

1. Latency: frames sent one at a time on a (every 2 ms); each one's receive time on a (a
   listener there) and on b, both bus timestamps: the brokers run on this host and stamp with
   the same clock (CLOCK_MONOTONIC plus each broker's epoch offset, taken at its start; the
   offsets agree to a few microseconds). p50/p99 of b - a, against a bare zenoh ping through
   the same router (8 bytes to an echo process, back; half the round trip) in the same run.
   The hop includes the frame's transmission time on b (about 100 us for 8 bytes at 1 Mbit/s).
2. Rate: frames offered on a at a stepped rate for a few seconds each; the highest rate with
   every frame arriving on b (and none reported dropped by the gateways), against what segment
   a itself carries at that offered rate (the bus, not the gateway, may be the limit).

    .venv/bin/python bench/bench_gateway.py [--frames 2000] [--seconds 2] [--batch-us N] [--quick]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import can
import numpy as np

from canflock.nodes.zsession import free_port, loopback, open_session
from canflock.sim_bus.url import open_bus

CLI = [sys.executable, "-m", "canflock.cli"]
RATES = (500, 1000, 2000, 3000, 4000, 6000, 8000)


def pct(xs: list[float], p: float) -> float:
    return float(np.percentile(np.asarray(xs), p)) if xs else float("nan")


def echo(endpoint: str) -> None:
    """The far side of the bare ping: echo every ping back."""
    session = open_session("client", [endpoint])
    pong = session.declare_publisher("bench/pong", express=True)
    done = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: done.set())
    subs = [
        session.declare_subscriber("bench/ping", lambda s: pong.put(s.payload.to_bytes())),
        session.declare_subscriber("bench/stop", lambda s: done.set()),
    ]
    token = session.liveliness().declare_token("bench/echo")
    done.wait(600)
    token.undeclare()
    for s in subs:
        s.undeclare()
    session.close()


def wait_token(session: Any, key: str, procs: list[subprocess.Popen[bytes]]) -> None:
    deadline = time.monotonic() + 120
    while not list(session.liveliness().get(key, timeout=1.0)):
        if time.monotonic() > deadline or any(p.poll() is not None for p in procs):
            raise RuntimeError(f"{key} did not come up")
        time.sleep(0.1)


def ping(session: Any, n: int) -> list[float]:
    got = threading.Event()
    sub = session.declare_subscriber("bench/pong", lambda s: got.set())
    pub = session.declare_publisher("bench/ping", express=True)
    rtt = []
    for k in range(n + 50):
        got.clear()
        t0 = time.perf_counter()
        pub.put(k.to_bytes(8, "little"))
        if got.wait(2.0) and k >= 50:
            rtt.append(time.perf_counter() - t0)
        time.sleep(0.002)
    sub.undeclare()
    return [r / 2 for r in rtt]


def hop_latency(tx: can.BusABC, rx_a: can.BusABC, rx_b: can.BusABC, n: int) -> list[float]:
    lat = []
    for k in range(n):
        data = k.to_bytes(4, "little") + b"lat!"
        tx.send(can.Message(arbitration_id=0x123, data=data, is_extended_id=False))
        a = rx_a.recv(2.0)
        b = rx_b.recv(2.0)
        while b is not None and bytes(b.data) != data:  # a late one of an earlier frame
            b = rx_b.recv(2.0)
        if a is not None and b is not None and bytes(a.data) == data:
            lat.append(b.timestamp - a.timestamp)
        time.sleep(0.002)
    return lat


def offered(tx: can.BusABC, rx_a: can.BusABC, rx_b: can.BusABC, rate: float, seconds: float) -> tuple[int, int, int]:  # fmt: skip
    """(sent, carried on a, arrived on b) at ``rate`` frames/s offered for ``seconds``."""
    counts = {"a": 0, "b": 0}
    stop = threading.Event()

    def count(bus: can.BusABC, key: str) -> None:
        while not stop.is_set():
            if bus.recv(0.05) is not None:
                counts[key] += 1

    threads = [threading.Thread(target=count, args=(b, k)) for b, k in ((rx_a, "a"), (rx_b, "b"))]
    for t in threads:
        t.start()
    n = int(rate * seconds)
    sent = 0
    t0 = time.monotonic()
    for k in range(n):
        due = t0 + k / rate
        if (wait := due - time.monotonic()) > 0:
            time.sleep(wait)
        try:
            tx.send(can.Message(arbitration_id=0x200 + k % 64, data=bytes(8), is_extended_id=False))
            sent += 1
        except can.CanError:
            pass
    quiet = time.monotonic() + 15.0  # backlogs drain: stop when nothing moved for 1 s
    last = (-1, -1)
    while time.monotonic() < quiet and (counts["a"], counts["b"]) != last:
        last = (counts["a"], counts["b"])
        time.sleep(1.0)
    stop.set()
    for t in threads:
        t.join()
    return sent, counts["a"], counts["b"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--frames", type=int, default=2000, help="frames for the latency part")
    ap.add_argument("--seconds", type=float, default=2.0, help="seconds per offered rate")
    ap.add_argument("--quick", action="store_true", help="a short run (smoke test)")
    ap.add_argument("--batch-us", type=float, default=0.0, help="the gateways' --batch-us")
    ap.add_argument("--echo", metavar="ENDPOINT", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.echo:
        echo(args.echo)
        return 0
    if args.quick:
        args.frames, args.seconds = 200, 1.0
    tmp = Path(tempfile.mkdtemp(prefix="bench_gateway_"))
    env = {**os.environ, "CANFLOCK_RUN_DIR": str(tmp / "run")}
    os.environ["CANFLOCK_RUN_DIR"] = env["CANFLOCK_RUN_DIR"]
    ep = loopback(free_port())
    procs = [subprocess.Popen([*CLI, "zenoh-router", "--listen", ep], env=env)]
    for s in ("a", "b"):
        procs.append(subprocess.Popen([*CLI, "bus", "serve", s], env=env))
    for s in ("a", "b"):
        procs.append(
            subprocess.Popen(
                [
                    *CLI,
                    "gateway",
                    "--bus",
                    f"simbus:{s}",
                    "--rig",
                    "bench",
                    "--connect",
                    ep,
                    "--out",
                    str(tmp / "out"),
                    "--batch-us",
                    str(args.batch_us),
                ],
                env=env,
            )
        )
    procs.append(subprocess.Popen([sys.executable, __file__, "--echo", ep], env=env))
    session = open_session("client", [ep])
    buses = []
    try:
        for key in (
            "canflock/bench/nodes/gateway-a",
            "canflock/bench/nodes/gateway-b",
            "bench/echo",
        ):
            wait_token(session, key, procs)
        tx, rx_a, rx_b = (open_bus(f"simbus:{s}", name=n, connect_timeout=60.0)
                          for s, n in (("a", "tx"), ("a", "rx"), ("b", "rx")))  # fmt: skip
        buses = [tx, rx_a, rx_b]
        time.sleep(0.5)  # routes settle
        half = ping(session, args.frames)
        hop = hop_latency(tx, rx_a, rx_b, args.frames)
        us = 1e6
        print(f"latency on this host ({len(half)} pings, {len(hop)} frames):")
        print(f"  bare zenoh ping via the router, half RTT: p50 {pct(half, 50) * us:7.0f} us  "
              f"p99 {pct(half, 99) * us:7.0f} us")  # fmt: skip
        print(f"  gateway hop a -> b (bus time):          p50 {pct(hop, 50) * us:7.0f} us  "
              f"p99 {pct(hop, 99) * us:7.0f} us  ({pct(hop, 50) / pct(half, 50):.2f}x the ping "
              f"p50, {pct(hop, 99) / pct(half, 99):.2f}x at p99)")  # fmt: skip
        best = 0.0
        print(f"offered rate, {args.seconds:g} s each (sent / carried on a / arrived on b):")
        for rate in RATES:
            sent, on_a, on_b = offered(tx, rx_a, rx_b, rate, args.seconds)
            ok = sent == on_a == on_b
            print(f"  {rate:6d}/s: {sent} / {on_a} / {on_b}  {'no loss' if ok else 'LOSS'}")
            if ok:
                best = rate
            elif on_a < sent:
                print(
                    "  (segment a itself did not deliver every frame to this process: the bus's "
                    "capacity, about 7,400 8-byte frames/s at 1 Mbit/s worst case, or this "
                    "process's CPU is the limit, not the gateway)"
                )
                break
            else:
                break
        print(f"highest loss-free rate through one gateway hop: {best:,.0f} frames/s")
    finally:
        for b in buses:
            b.shutdown()
        session.put("bench/stop", b"")
        session.close()
        with contextlib.suppress(subprocess.TimeoutExpired):
            procs[-1].wait(timeout=10)  # the echo process, told to stop
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    p.kill()
    for s in ("a", "b"):
        f = tmp / "out" / f"gateway-{s}.json"
        if f.exists():
            st = json.loads(f.read_text())
            print(f"gateway-{s}: " + ", ".join(f"{k} {v}" for k, v in st.items() if isinstance(v, int) and k != "origin"))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
