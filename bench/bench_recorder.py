"""Benchmark: the rerun recorder (``canflock record``) at the demo's rates, over zenoh on loopback.

This process plays the bridge: a zenoh peer on tcp/127.0.0.1 publishing what BridgeNode.step
publishes per output tick (default 100 Hz, 4 followers: D, E, sync errors, tracking errors, J,
the leader and 4 motor states every tick, bus statistics every 10th), each sample stamped with
its publication time on CLOCK_REALTIME. Two subscriber processes take turns, the same stream
for the same time:

1. bare: a zenoh client whose callback only reads the payload's bus time (the floor: what
   zenoh itself costs) and answers a bare put/get ping (8 bytes out, 8 back) before the stream;
2. recorder: the real ``canflock record`` process writing an .rrd file.

Reported: the recorder's CPU share of one core over the steady window (target <= 20 %) beside
the bare subscriber's, the .rrd size per minute of stream, and the latency publisher -> callback
(one way, both ends read the same clock) p50/p99 for the recorder and the bare subscriber,
against half the round trip of the bare ping. Nothing is asserted on wall-clock timing.

    .venv/bin/python bench/bench_recorder.py [--seconds 10] [--rate 100] [--flush 0.5] [--quick]
"""

from __future__ import annotations

import argparse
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

import numpy as np
import zenoh

from canflock.nodes.zsession import free_port, loopback, open_session, rig_key
from canflock.protocol import telemetry
from canflock.protocol.telemetry import Kind

RIG = "bench"
N = 4
TARGET_CPU = 0.20
WARMUP_S = 1.0


def cpu_seconds(pid: int) -> float:
    """User + system CPU of a process (all its threads) so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def pct(xs: list[float], p: float) -> float:
    return float(np.percentile(np.asarray(xs), p)) if xs else float("nan")


# -- the bare subscriber (a process of its own: --role bare) ---------------------------------------


def bare_subscriber(endpoint: str) -> None:
    """Read each sample's bus time and note its lag; answer pings; results at SIGINT."""
    session = open_session("client", [endpoint])
    lags: list[float] = []
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())

    def on_sample(sample: zenoh.Sample) -> None:
        now = time.time()
        data = sample.payload.to_bytes()
        lags.append(now - telemetry.HEADER.unpack_from(data)[5])

    def on_ping(query: zenoh.Query) -> None:
        query.reply("bench/ping", b"\0" * 8)

    sub = session.declare_subscriber(rig_key(RIG, "**"), on_sample)
    q = session.declare_queryable("bench/ping", on_ping)
    print("ready", flush=True)
    stop.wait()
    sub.undeclare()
    q.undeclare()
    print(json.dumps({"lags": lags}), flush=True)
    session.close()  # type: ignore[no-untyped-call]


# -- the bridge side ------------------------------------------------------------------------------


class Publisher:
    """The bridge's output at ``rate`` Hz: every key of BridgeNode.step, bus/stats every 10th."""

    def __init__(self, session: zenoh.Session) -> None:
        self.keys = [*(telemetry.KEYS[k] for k in Kind if k != Kind.MOTOR)]
        self.keys += [telemetry.motor_key(i) for i in range(1, N + 1)]
        self.pubs = {
            k: session.declare_publisher(rig_key(RIG, k), encoding=telemetry.ENCODING)
            for k in self.keys
        }
        self.seq = {k: 0 for k in self.keys}
        self.ticks = 0
        self.samples = 0

    def wait_matched(self, timeout: float = 30.0) -> None:
        deadline = time.monotonic() + timeout
        while not all(p.matching_status.matching for p in self.pubs.values()):
            if time.monotonic() > deadline:
                raise SystemExit("bench: the subscriber never matched")
            time.sleep(0.02)

    def _put(self, key: str, kind: Kind, array: np.ndarray) -> None:
        seq = self.seq[key]
        self.pubs[key].put(telemetry.encode(kind, seq, time.time(), array))
        self.seq[key] = seq + 1
        self.samples += 1

    def tick(self) -> None:
        th = 0.3 * np.sin(0.01 * self.ticks + 0.1 * np.arange(N + 1))
        D = th[:, None] - th[None, :]
        self._put("sync/matrix", Kind.MATRIX, D)
        self._put("sync/graph_error", Kind.GRAPH, D.sum(axis=1))
        self._put("sync/errors", Kind.SYNC, th[1:-1] - th[2:])
        self._put("sync/tracking", Kind.TRACKING, th[0] - th[1:])
        self._put("sync/J", Kind.COST, np.array([0.01 * self.ticks, 0.01 * self.ticks, 0.25]))
        self._put("leader/state", Kind.LEADER, np.array([th[0], 0.3]))
        for i in range(1, N + 1):
            self._put(telemetry.motor_key(i), Kind.MOTOR, np.array([th[i], 0.3, 0.1 * i, 1e-3]))
        if self.ticks % 10 == 0:
            self._put("bus/stats", Kind.BUS, np.array([0.3, 2000, 0, 0, 1000, *([4e-4] * N)]))
        self.ticks += 1

    def run(self, rate: float, seconds: float, pid: int) -> tuple[float, float]:
        """Publish for WARMUP_S + seconds; (CPU seconds of pid, wall seconds) after the warmup."""
        start = time.monotonic()
        k = 0
        cpu0 = wall0 = None
        while True:
            now = time.monotonic()
            if cpu0 is None and now - start >= WARMUP_S:
                cpu0, wall0 = cpu_seconds(pid), now
            if now - start >= WARMUP_S + seconds:
                break
            self.tick()
            k += 1
            time.sleep(max(0.0, start + k / rate - time.monotonic()))
        assert cpu0 is not None and wall0 is not None
        return cpu_seconds(pid) - cpu0, time.monotonic() - wall0


def wait_line(proc: subprocess.Popen[str], stream: Any, marker: str, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    for line in stream:
        if marker in line:
            return
        if time.monotonic() > deadline:
            break
    raise SystemExit(f"bench: no {marker!r} from {proc.args} (exit {proc.poll()})")


def ping(session: zenoh.Session, count: int) -> list[float]:
    """Half round trips of a bare get to the bare subscriber's queryable (once it answers:
    its declaration travels apart from the subscriber's)."""
    deadline = time.monotonic() + 30
    half: list[float] = []
    while len(half) < count:
        t = time.perf_counter()
        replies = list(session.get("bench/ping", payload=b"\0" * 8, timeout=1.0))
        dt = time.perf_counter() - t
        if replies and replies[0].ok is not None:
            half.append(dt / 2)
        elif half or time.monotonic() > deadline:
            raise SystemExit("bench: the bare subscriber stopped answering pings")
    return half[20:] if len(half) > 40 else half


def stop_child(proc: subprocess.Popen[str]) -> None:
    """SIGKILL a child still running (a failed run must not leave it behind)."""
    if proc.poll() is None:
        proc.kill()
        proc.wait(10)


def run_bare(session: zenoh.Session, endpoint: str, args: argparse.Namespace) -> dict[str, Any]:
    proc = subprocess.Popen(
        [sys.executable, __file__, "--role", "bare", "--endpoint", endpoint],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    try:
        wait_line(proc, proc.stdout, "ready")
        pub = Publisher(session)
        pub.wait_matched()
        half = ping(session, args.pings + 20)
        cpu, wall = pub.run(args.rate, args.seconds, proc.pid)
        time.sleep(0.3)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
    finally:
        stop_child(proc)
    lags = json.loads(out.strip().splitlines()[-1])["lags"]
    for p in pub.pubs.values():
        p.undeclare()
    return {"cpu": cpu / wall, "lags": lags, "ping_half": half, "samples": pub.samples}


def run_recorder(
    session: zenoh.Session, endpoint: str, args: argparse.Namespace, out: Path
) -> dict[str, Any]:
    cmd = [
        sys.executable,
        "-m",
        "canflock.cli.record",
        "--rig",
        RIG,
        "--followers",
        str(N),
        "--connect",
        endpoint,
        "--out",
        str(out),
        "--flush",
        str(args.flush),
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None
    try:
        wait_line(proc, proc.stderr, "recording canflock/")
        pub = Publisher(session)
        pub.wait_matched()
        cpu, wall = pub.run(args.rate, args.seconds, proc.pid)
        time.sleep(0.3)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        stop_child(proc)
    if proc.returncode != 0:
        raise SystemExit(f"bench: the recorder failed ({proc.returncode}): {stderr}")
    stats = json.loads([x for x in stdout.splitlines() if x.startswith("{")][-1])
    for p in pub.pubs.values():
        p.undeclare()
    return {"cpu": cpu / wall, "stats": stats, "samples": pub.samples, "ticks": pub.ticks}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="measured window per subscriber")
    ap.add_argument("--rate", type=float, default=100.0, help="bridge output rate in Hz")
    ap.add_argument("--flush", type=float, default=0.5, help="the recorder's --flush (s)")
    ap.add_argument("--pings", type=int, default=500, help="bare put/get pings")
    ap.add_argument("--quick", action="store_true", help="short runs")
    ap.add_argument("--role", choices=["main", "bare"], default="main", help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.role == "bare":
        bare_subscriber(args.endpoint)
        return 0
    if args.quick:
        args.seconds, args.pings = 3.0, 100
    endpoint = loopback(free_port())
    session = open_session("peer", listen=[endpoint])
    try:
        bare = run_bare(session, endpoint, args)
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "bench.rrd"
            rec = run_recorder(session, endpoint, args, out)
            size = out.stat().st_size
    finally:
        session.close()  # type: ignore[no-untyped-call]
    stats = rec["stats"]
    per_tick = rec["samples"] / rec["ticks"]
    stream_s = rec["ticks"] / args.rate
    lag = stats["lag_s"]
    us = 1e6
    print(
        f"stream: {args.rate:g} Hz bridge ticks, {N} followers, {per_tick:.1f} samples/tick "
        f"({per_tick * args.rate:.0f} samples/s); {args.seconds:g} s measured per subscriber "
        f"after {WARMUP_S:g} s warm-up"
    )
    print(
        f"recorder CPU: {100 * rec['cpu']:.1f} % of a core (target <= {100 * TARGET_CPU:.0f} %: "
        f"{'met' if rec['cpu'] <= TARGET_CPU else 'MISSED'}); bare zenoh subscriber "
        f"{100 * bare['cpu']:.1f} %; recorder/bare {rec['cpu'] / max(bare['cpu'], 1e-9):.1f}x"
    )
    print(
        f"recorder: {stats['logged']} samples logged of {rec['samples']} published, "
        f"{stats['gaps']} gaps, {stats['flushes']} flushes of --flush {args.flush:g} s"
    )
    print(
        f".rrd size: {size / 1e6:.2f} MB for {stream_s:.1f} s of stream = "
        f"{size / 1e6 / stream_s * 60:.1f} MB per minute"
    )
    print("latency publisher -> callback over zenoh on loopback (one way, same clock):")
    print(
        f"  recorder         p50 {lag['p50'] * us:6.0f} us  p99 {lag['p99'] * us:6.0f} us  "
        f"({lag['samples']} samples)"
    )
    b = bare["lags"]
    print(
        f"  bare subscriber  p50 {pct(b, 50) * us:6.0f} us  p99 {pct(b, 99) * us:6.0f} us  "
        f"({len(b)} samples)"
    )
    h = bare["ping_half"]
    print(
        f"  bare put/get ping, half round trip: p50 {pct(h, 50) * us:6.0f} us  "
        f"p99 {pct(h, 99) * us:6.0f} us  ({len(h)} pings)"
    )
    print(
        f"  recorder/ping p50 {lag['p50'] / pct(h, 50):.1f}x, "
        f"recorder/bare subscriber p50 {lag['p50'] / pct(b, 50):.1f}x"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
