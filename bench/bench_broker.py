"""Benchmark: the simulated segment's broker, as real processes on these 2 cores.

1. Fan-out: one sender at a target rate, 6 receiver processes, the broker modelling a fast
   segment (100 Mbit/s, so the wire is not the limit); prints the rate each receiver saw,
   frames lost and the broker's CPU share. Target: at least 20,000 frames/s to 6 clients.
2. Latency above the modelled wire time: sender and receiver processes at 1 Mbit/s on an
   idle bus; a frame carries its send time on the shared clock; latency added = reception
   - send - wire time (135 us). Baseline in the same run: a raw Unix-socket ping-pong between
   two processes (the broker path has the same two hops). Target: p50 within 2x of it.

    .venv/bin/python bench/bench_broker.py [--rate 25000] [--seconds 4] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PY = sys.executable
RECEIVER = r"""
import can, json, sys, time
bus = can.Bus(interface="simbus", channel=sys.argv[1], name=sys.argv[2])
mode, n_expect, deadline = sys.argv[3], int(sys.argv[4]), time.monotonic() + float(sys.argv[5])
print("ready", flush=True)
count, added, first, last = 0, [], None, None
while time.monotonic() < deadline and count < n_expect:
    m = bus.recv(0.2)
    if m is None:
        continue
    now = bus.now()
    count += 1
    first = now if first is None else first
    last = now
    if mode == "latency":
        (sent,) = __import__("struct").unpack("<d", m.data)
        added.append((now - sent, m.timestamp - sent, now - m.timestamp))
span = (last - first) if first else 0.0
print(json.dumps({"count": count, "span": span, "lat": added}), flush=True)
bus.shutdown()
"""
PONG = r"""
import socket, sys
s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM); s.connect(sys.argv[1])
while True:
    b = s.recv(8)
    if not b: break
    s.sendall(b)
"""


def start_broker(name: str, env: dict[str, str], bitrate: int) -> subprocess.Popen[bytes]:
    proc = subprocess.Popen(
        [
            PY,
            "-m",
            "canflock.cli",
            "bus",
            "serve",
            name,
            "--quiet",
            "--bitrate",
            str(bitrate),
            "--data-bitrate",
            str(bitrate),
        ],
        env=env,
    )
    sock = Path(env["CANFLOCK_RUN_DIR"]) / f"{name}.sock"
    deadline = time.monotonic() + 20
    while not sock.exists():
        if time.monotonic() > deadline or proc.poll() is not None:
            raise RuntimeError("broker did not start")
        time.sleep(0.02)
    return proc


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def pct(xs: list[float], p: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(p * len(s)))]


def fanout(env: dict[str, str], rate: float, seconds: float, clients: int) -> dict[str, float]:
    import can

    broker = start_broker("fan", env, 100_000_000)
    n = int(rate * seconds)
    recvs = [
        subprocess.Popen(
            [PY, "-c", RECEIVER, "fan", f"r{k}", "fanout", str(n), str(seconds + 15)],
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )
        for k in range(clients)
    ]
    for r in recvs:
        assert r.stdout is not None and r.stdout.readline().strip() == "ready"
    os.environ["CANFLOCK_RUN_DIR"] = env["CANFLOCK_RUN_DIR"]
    bus = can.Bus(interface="simbus", channel="fan", name="sender")
    msg = can.Message(arbitration_id=0x180, data=bytes(8), is_extended_id=False)
    cpu0, t0 = cpu_seconds(broker.pid), time.monotonic()
    sent = 0
    while sent < n:  # every millisecond, send what the schedule says is due (catching up)
        due = min(n, int((time.monotonic() - t0) * rate) + 1)
        for _ in range(due - sent):
            bus.send(msg)
        sent = max(sent, due)
        time.sleep(0.001)
    sent_s = time.monotonic() - t0
    results = [json.loads(r.communicate(timeout=60)[0].strip().splitlines()[-1]) for r in recvs]
    broker_cpu = (cpu_seconds(broker.pid) - cpu0) / (time.monotonic() - t0)
    stats = bus.control({"op": "stats"})
    bus.shutdown()
    broker.send_signal(signal.SIGTERM)
    broker.wait(timeout=10)
    rates = [r["count"] / r["span"] if r["span"] > 0 else 0.0 for r in results]
    return {
        "offered_fps": n / sent_s,
        "min_receiver_fps": min(rates),
        "median_receiver_fps": statistics.median(rates),
        "lost_total": float(sum(n - r["count"] for r in results)),
        "dropped_backlog": float(stats["broker"]["frames_dropped_backlog"]),
        "broker_cpu_share": broker_cpu,
    }


def latency(env: dict[str, str], frames: int) -> list[float]:
    import can

    broker = start_broker("lat", env, 1_000_000)
    rx = subprocess.Popen(
        [PY, "-c", RECEIVER, "lat", "rx", "latency", str(frames), "60"],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )
    assert rx.stdout is not None and rx.stdout.readline().strip() == "ready"
    os.environ["CANFLOCK_RUN_DIR"] = env["CANFLOCK_RUN_DIR"]
    bus = can.Bus(interface="simbus", channel="lat", name="tx")
    for _ in range(frames):
        bus.send(
            can.Message(
                arbitration_id=0x080, data=struct.pack("<d", bus.now()), is_extended_id=False
            )
        )
        time.sleep(0.004)
    out = json.loads(rx.communicate(timeout=60)[0].strip().splitlines()[-1])
    bus.shutdown()
    broker.send_signal(signal.SIGTERM)
    broker.wait(timeout=10)
    wire_s = 135e-6
    return [(x - wire_s, y - wire_s, z) for x, y, z in out["lat"]]


def raw_ping_pong(frames: int) -> list[float]:
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "pp.sock")
        srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        srv.bind(path)
        srv.listen(1)
        pong = subprocess.Popen([PY, "-c", PONG, path])
        conn, _ = srv.accept()
        rtts = []
        for _ in range(frames):
            t = time.monotonic()
            conn.sendall(b"12345678")
            conn.recv(8)
            rtts.append(time.monotonic() - t)
            time.sleep(0.004)
        conn.close()
        pong.wait(timeout=10)
        srv.close()
    return rtts


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rate", type=float, default=25_000.0, help="offered frames/s (fan-out)")
    ap.add_argument("--seconds", type=float, default=4.0, help="fan-out duration")
    ap.add_argument("--clients", type=int, default=6, help="receivers (fan-out)")
    ap.add_argument("--frames", type=int, default=1500, help="latency samples")
    ap.add_argument("--quick", action="store_true", help="short runs")
    args = ap.parse_args()
    if args.quick:
        args.seconds, args.frames = 1.5, 300
    with tempfile.TemporaryDirectory() as run_dir:
        env = {**os.environ, "CANFLOCK_RUN_DIR": run_dir}
        f = fanout(env, args.rate, args.seconds, args.clients)
        lat = latency(env, args.frames)
    raw = raw_ping_pong(args.frames)
    print(
        f"fan-out to {args.clients} receivers: offered {f['offered_fps']:.0f} frames/s, "
        f"each receiver saw median {f['median_receiver_fps']:.0f} / min "
        f"{f['min_receiver_fps']:.0f} frames/s, lost {f['lost_total']:.0f} "
        f"(backlog drops {f['dropped_backlog']:.0f}), broker CPU "
        f"{100 * f['broker_cpu_share']:.0f} % "
        f"of a core; target 20,000: {'met' if f['min_receiver_fps'] >= 20_000 else 'MISSED'}"
    )
    total = [x for x, _, _ in lat]
    p50, p99 = pct(total, 0.5) * 1e6, pct(total, 0.99) * 1e6
    hop = [y for _, y, _ in lat]
    late = [z for _, _, z in lat]
    r50, r99 = pct(raw, 0.5) * 1e6, pct(raw, 0.99) * 1e6
    print(
        f"latency above the modelled wire time (1 Mbit/s, idle bus, {len(lat)} frames): "
        f"p50 {p50:.0f} us, p99 {p99:.0f} us; of which send to wire start p50 "
        f"{pct(hop, 0.5) * 1e6:.0f} us, release after the modelled arrival p50 "
        f"{pct(late, 0.5) * 1e6:.0f} us"
    )
    print(f"raw Unix-socket ping-pong (2 hops, same run): p50 {r50:.0f} us, p99 {r99:.0f} us")
    print(
        f"ratio p50 {p50 / r50:.2f}x (target <= 2x: {'met' if p50 <= 2 * r50 else 'MISSED'}), "
        f"p99 {p99 / r99:.2f}x"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
