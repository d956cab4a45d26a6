"""Benchmark: the bridge's ingest rate, and its latency to a subscriber over zenoh on loopback.

1. Ingest: a recorded-like stream of valid frames (Reference at 1 kHz, State of 4 followers at
   1 kHz, StateAux every 10th period, a Heartbeat per node every 100 ms) goes through
   BridgeNode.ingest, with the bridge's 100 Hz output tick (compute + encode of every key,
   publish a no-op) in between; frames/s, median of several runs, against the target of
   20,000 frames/s and a saturated 1 Mbit/s bus (~7,400 frames/s). The bare E2E receive path
   over the same stream is printed beside it, to show what the bridge adds.
2. Latency: a subscriber process (as the recorder: zenoh subscriber on every rig key, each
   sample decoded) on a zenoh peer connected over tcp/127.0.0.1; the bridge's output ticks are
   published from this process. The one-way latency of each sample (both processes read the
   same CLOCK_REALTIME) p50/p99, against a bare zenoh put/get ping (8 bytes out, echoed back;
   half the round trip) and a bare one-way put at the bridge's rate, in the same run.

    .venv/bin/python bench/bench_bridge.py [--repeat 7] [--seconds 2] [--ticks 2000] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import can
import numpy as np

from canflock.nodes.bridge import BridgeNode
from canflock.nodes.zsession import free_port, loopback, open_session, rig_key
from canflock.protocol import ids, telemetry
from canflock.protocol.codec import codec
from canflock.protocol.e2e import E2EReceiver, E2ESender
from canflock.rig import scenario_file as sf

TARGET_FPS = 20_000.0
SATURATED_FPS = 7_400.0
RIG = "bench"


class NoBus(can.BusABC):
    """The bridge's bus when frames are handed to it directly."""

    def __init__(self) -> None:
        super().__init__(channel="none")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        pass

    def _recv_internal(self, timeout: float | None) -> tuple[None, bool]:
        return None, False


def frame_stream(seconds: float, n: int = 4) -> list[can.Message]:
    """What a 1 kHz rig with n followers puts on the bus in ``seconds`` (valid E2E frames)."""
    tx = E2ESender()
    out = []
    t = 1.7e9
    start = (
        codec()
        .by_id(ids.NMT_ID)
        .encode({"command_specifier": int(ids.NmtCommand.START), "node_id": ids.NMT_ALL})
    )
    out.append(
        can.Message(timestamp=t, arbitration_id=ids.NMT_ID, data=start, is_extended_id=False)
    )

    def encode(fid: int, values: dict[str, Any]) -> bytes:
        return (
            tx.frame(fid, values) if fid < ids.HEARTBEAT_BASE else codec().by_id(fid).encode(values)
        )

    for k in range(int(seconds * 1000)):
        t += 1e-3
        ang = 0.5 * np.sin(2 * np.pi * 0.5 * k * 1e-3)
        frames = [(ids.REFERENCE_ID, {"angle_rad": ang, "speed_rad_s": 1.0})]
        for i in range(1, n + 1):
            frames.append((ids.state_id(i), {"angle_rad": ang - 0.01 * i, "speed_rad_s": 1.0}))
            if k % 10 == i % 10:
                frames.append(
                    (
                        ids.aux_id(i),
                        {
                            "flags": 0,
                            "ref_counter": k % 256,
                            "current_a": 0.1,
                            "control_effort": 0.3 * i,
                        },
                    )
                )
        if k % 100 == 0:
            for node in (ids.LEADER_NODE, *range(1, n + 1)):
                frames.append((ids.heartbeat_id(node), {"nmt_state": 5}))
        for j, (fid, values) in enumerate(frames):
            out.append(
                can.Message(
                    timestamp=t + j * 1.3e-4,
                    arbitration_id=fid,
                    data=encode(fid, values),
                    is_extended_id=False,
                )
            )
    return out


def ingest_rate(stream: list[can.Message], repeat: int) -> tuple[list[float], list[float], int]:
    """frames/s through the bridge (with its 100 Hz tick), and through a bare E2E receiver."""
    rig = sf.load_rig("set-a")
    bridge_fps, e2e_fps = [], []
    for _ in range(repeat):
        node = BridgeNode(rig, NoBus(), lambda k, d: None, 100.0, stream[0].timestamp)
        next_tick = stream[0].timestamp + 0.01
        t0 = time.perf_counter()
        for msg in stream:
            if msg.timestamp >= next_tick:
                node.step(next_tick)
                next_tick += 0.01
            node.ingest(msg)
        bridge_fps.append(len(stream) / (time.perf_counter() - t0))
        node.bus.shutdown()
        rx = E2EReceiver(max_age_s=None)
        t0 = time.perf_counter()
        for msg in stream:
            rx.feed_message(msg, msg.timestamp)
        e2e_fps.append(len(stream) / (time.perf_counter() - t0))
    assert node.receiver.rejected == 0, node.receiver.rejections
    return bridge_fps, e2e_fps, node.ticks


def subscriber(endpoint: str, out: str) -> None:
    """The far side: echo pings, decode every rig sample, note its one-way latency."""
    session = open_session("peer", [endpoint], [])
    pong = session.declare_publisher("bench/pong")
    lat: dict[str, list[float]] = {
        "bare": [],
        "bare_express": [],
        "bridge_first": [],
        "bridge_last": [],
    }
    put_key = ["bare"]
    last_tick: dict[str, Any] = {"t": None, "first": None}
    done = threading.Event()

    def on_ping(sample: Any) -> None:
        pong.put(sample.payload.to_bytes())

    def on_put(sample: Any) -> None:
        sent = float.fromhex(sample.payload.to_bytes().decode())
        lat[put_key[0]].append(time.time() - sent)

    def on_rig(sample: Any) -> None:
        now = time.time()
        p = telemetry.decode(sample.payload.to_bytes())
        if p.bus_time != last_tick["t"]:  # a new tick: its first sample
            if last_tick["t"] is not None:
                lat["bridge_last"].append(last_tick["last"])
            last_tick["t"] = p.bus_time
            lat["bridge_first"].append(now - p.bus_time)
        last_tick["last"] = now - p.bus_time

    subs = [
        session.declare_subscriber("bench/ping", on_ping),
        session.declare_subscriber("bench/put", on_put),
        session.declare_subscriber(rig_key(RIG, "**"), on_rig),
        session.declare_subscriber("bench/mark", lambda s: put_key.__setitem__(0, "bare_express")),
        session.declare_subscriber("bench/stop", lambda s: done.set()),
    ]
    token = session.liveliness().declare_token("bench/subscriber")
    done.wait(120)
    Path(out).write_text(json.dumps(lat))
    token.undeclare()
    for s in subs:
        s.undeclare()
    session.close()


def pct(xs: list[float], p: float) -> float:
    return float(np.percentile(np.asarray(xs), p)) if xs else float("nan")


def latency(ticks: int, pings: int) -> dict[str, list[float]]:
    port = free_port()
    session = open_session("peer", [], [loopback(port)])
    out = Path(f"/tmp/bench_bridge_{os.getpid()}.json")
    proc = subprocess.Popen([sys.executable, __file__, "--subscriber", loopback(port), str(out)])
    try:
        deadline = time.monotonic() + 30
        while not list(session.liveliness().get("bench/subscriber", timeout=1.0)):
            if time.monotonic() > deadline or proc.poll() is not None:
                raise RuntimeError("the subscriber process did not come up")
            time.sleep(0.1)
        time.sleep(0.5)  # routes settle
        # bare ping: 8 bytes out, echoed back
        got = threading.Event()
        rtt: list[float] = []
        sub = session.declare_subscriber("bench/pong", lambda s: got.set())
        ping = session.declare_publisher("bench/ping")
        for k in range(pings + 50):
            got.clear()
            t0 = time.perf_counter()
            ping.put(k.to_bytes(8, "little"))
            if not got.wait(2.0):
                continue
            if k >= 50:
                rtt.append(time.perf_counter() - t0)
        sub.undeclare()
        # bare one-way put (a float in hex, timestamped as the bridge's samples are)
        # bare one-way put at the bridge's 100 Hz (the receiver idles between samples, as it
        # does for the bridge), plain and express (no batching)
        for express in (False, True):
            put = session.declare_publisher("bench/put", express=express)
            for _ in range(max(50, ticks // 4)):
                put.put(float.hex(time.time()).encode())
                time.sleep(0.01)
            put.undeclare()
            session.put("bench/mark", b"")
            time.sleep(0.1)
        # the bridge's own output ticks, 100 Hz, its publishers
        pubs: dict[str, Any] = {}

        def publish(key: str, data: bytes) -> None:
            pub = pubs.get(key)
            if pub is None:
                pub = pubs[key] = session.declare_publisher(
                    rig_key(RIG, key), encoding=telemetry.ENCODING
                )
            pub.put(data)

        rig = sf.load_rig("set-a")
        node = BridgeNode(rig, NoBus(), publish, 100.0, time.time())
        node.state.t0 = time.time()
        for _ in range(ticks):
            node.step(time.time())
            time.sleep(0.01)
        node.bus.shutdown()
        time.sleep(0.5)
        session.put("bench/stop", b"")
        proc.wait(timeout=30)
        lat = json.loads(out.read_text())
        lat["ping_half_rtt"] = [r / 2 for r in rtt]
        lat["samples_per_tick"] = [len(pubs)]
        return lat
    finally:
        if proc.poll() is None:
            proc.kill()
        out.unlink(missing_ok=True)
        session.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--seconds", type=float, default=2.0, help="stream length (bus seconds)")
    ap.add_argument("--ticks", type=int, default=2000, help="bridge ticks for the latency part")
    ap.add_argument("--pings", type=int, default=2000)
    ap.add_argument("--quick", action="store_true", help="a short run (smoke test)")
    ap.add_argument("--subscriber", nargs=2, metavar=("ENDPOINT", "OUT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.subscriber:
        subscriber(*args.subscriber)
        return 0
    if args.quick:
        args.repeat, args.seconds, args.ticks, args.pings = 2, 0.3, 100, 100
    stream = frame_stream(args.seconds)
    bridge, bare, ticks = ingest_rate(stream, args.repeat)
    fps = statistics.median(bridge)
    print(
        f"ingest: {len(stream)} frames ({args.seconds:g} bus s, {ticks} output ticks), "
        f"{args.repeat} runs"
    )
    print(
        f"  bridge (decode, fold, 100 Hz output): median {fps:,.0f} frames/s "
        f"(min {min(bridge):,.0f}); {fps / TARGET_FPS:.2f}x the 20,000/s target "
        f"[{'met' if fps >= TARGET_FPS else 'MISSED'}], {fps / SATURATED_FPS:.1f}x a saturated "
        f"1 Mbit/s bus"
    )
    print(
        f"  bare E2E receive of the same frames: median {statistics.median(bare):,.0f} frames/s "
        f"(the bridge runs at {fps / statistics.median(bare):.2f}x of it)"
    )
    lat = latency(args.ticks, args.pings)
    us = 1e6
    ping, first, last = lat["ping_half_rtt"], lat["bridge_first"], lat["bridge_last"]
    print(
        f"latency over zenoh on loopback ({len(ping)} pings, {len(first)} bridge ticks of "
        f"{lat['samples_per_tick'][0]} samples):"
    )
    print(
        f"  bare ping (half round trip):  p50 {pct(ping, 50) * us:7.0f} us  "
        f"p99 {pct(ping, 99) * us:7.0f} us"
    )
    print(
        f"  bare put, one way:            p50 {pct(lat['bare'], 50) * us:7.0f} us  "
        f"p99 {pct(lat['bare'], 99) * us:7.0f} us"
    )
    print(
        f"  bare put, one way, express:   p50 {pct(lat['bare_express'], 50) * us:7.0f} us  "
        f"p99 {pct(lat['bare_express'], 99) * us:7.0f} us"
    )
    print(
        f"  bridge tick, first sample:    p50 {pct(first, 50) * us:7.0f} us  "
        f"p99 {pct(first, 99) * us:7.0f} us  ({pct(first, 50) / pct(ping, 50):.2f}x the ping, "
        f"{pct(first, 50) / pct(lat['bare'], 50):.2f}x the bare put)"
    )
    print(
        f"  bridge tick, last sample:     p50 {pct(last, 50) * us:7.0f} us  "
        f"p99 {pct(last, 99) * us:7.0f} us  ({pct(last, 50) / pct(ping, 50):.2f}x the ping, "
        f"{pct(last, 50) / pct(lat['bare'], 50):.2f}x the bare put)"
    )
    return 0 if fps >= TARGET_FPS else 1


if __name__ == "__main__":
    sys.exit(main())
