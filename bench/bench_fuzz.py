"""Benchmark: fuzz every decoder with random and mutated input, then a real broker with
garbage clients.

1. Decoders, at least 1,000,000 inputs in all: E2EReceiver.feed across every DBC id (the
   frames of bench_codec.fuzz_frames: valid in-order frames, bit-flipped copies, random bytes
   of any DLC, unknown and 29-bit ids, stale / NaN / inf timestamps), nodes.zpayload.decode,
   protocol.gateway.decode and the broker's record reader (sim_bus.wire.Reader + parse), each fed
   valid encodings, mutations of them (bit flips, byte overwrites, truncation, extension,
   insertion, splices of two) and random bytes. Per decoder: inputs, inputs/s, the same
   decoder's throughput on VALID inputs measured in this run and the ratio, rejections by
   reason (counted), exceptions other than the decoder's own error (must be 0) and, for the
   E2E receiver, accepted values that are not finite or out of the DBC range (must be 0).
2. A broker process (``canflock bus serve``) and waves of raw-socket garbage clients (garbage
   hello, huge lengths, valid hello then garbage records, bad filters, bad control JSON,
   unknown ops) connected at the same time as one good client, which sends frames and
   receives its own echo of every one, and asks for stats while the garbage is connected.
   Checks: the broker never dies, every garbage client is closed by the broker and counted
   (dropped as garbage, or gone), every good frame arrives in order.

Exit status 1 if any exception, non-finite value, lost good frame or uncounted drop was seen.

    .venv/bin/python bench/bench_fuzz.py [--frames 1000000] [--clients 400] [--seed 1] [--quick]
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import math
import os
import random
import re
import socket
import struct
import sys
import tempfile
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_broker import start_broker  # a sibling script, not a package
from bench_codec import fuzz_frames

from canflock.protocol import gateway, telemetry
from canflock.protocol.codec import codec
from canflock.protocol.e2e import Accepted, E2EReceiver, E2ESender
from canflock.sim_bus import wire

DEADLINE_S = 30.0  # for the broker to close a garbage client (a hang fails, slowness does not)
GOOD_ID = 0x7EE
WELCOME_SIZE = len(wire.welcome(0, 0.0, 0.0, 0, 0))  # the record, length prefix included


@dataclass
class Tally:
    """What one decoder did with its inputs."""

    name: str
    frames: int = 0
    seconds: float = 0.0
    accepted: int = 0
    rejections: collections.Counter[str] = field(default_factory=collections.Counter)
    exceptions: collections.Counter[str] = field(default_factory=collections.Counter)
    non_finite: int = 0  # accepted values not finite / out of range (a controller would see)
    nan_data: int = 0  # accepted payloads carrying NaN/inf data (fine: not for a controller)
    valid_fps: float = 0.0

    @property
    def fps(self) -> float:
        return self.frames / self.seconds if self.seconds else 0.0


def mutate(rng: random.Random, a: bytes, b: bytes) -> bytes:
    """``a`` after one to four random edits (``b``: where a splice takes its tail from)."""
    buf = bytearray(a)
    for _ in range(rng.randint(1, 4)):
        op = rng.randrange(6)
        if op == 0 and buf:
            buf[rng.randrange(len(buf))] ^= 1 << rng.randrange(8)
        elif op == 1 and buf:
            buf[rng.randrange(len(buf))] = rng.randrange(256)
        elif op == 2:
            del buf[rng.randint(0, len(buf)) :]
        elif op == 3:
            buf += rng.randbytes(rng.randint(1, 16))
        elif op == 4:
            k = rng.randint(0, len(buf))
            buf[k:k] = rng.randbytes(rng.randint(1, 8))
        else:
            buf = buf[: rng.randint(0, len(buf))] + bytearray(b[rng.randint(0, len(b)) :])
    return bytes(buf)


def garbage(rng: random.Random, valid: list[bytes], n: int, max_random: int) -> list[bytes]:
    """n inputs: 20 % valid, 60 % mutated valid, 20 % random bytes."""
    out = []
    for _ in range(n):
        r = rng.random()
        if r < 0.2:
            out.append(rng.choice(valid))
        elif r < 0.8:
            out.append(mutate(rng, rng.choice(valid), rng.choice(valid)))
        else:
            out.append(rng.randbytes(rng.randint(0, max_random)))
    return out


def reason_of(exc: BaseException) -> str:
    """A rejection's reason: its message up to a colon, numbers replaced by #."""
    text = str(exc).split(":")[0]
    return re.sub(r"0x[0-9a-f]+|-?\d+(\.\d+)?", "#", text, flags=re.IGNORECASE)[:60]


def run_decoder(
    tally: Tally,
    decode: Callable[[bytes], Any],
    error: type[Exception],
    inputs: list[bytes],
    check: Callable[[Any], None] | None = None,
) -> None:
    """Decode every input; counts verdicts, rejections by reason, unexpected exceptions."""
    results: list[Any] = []
    append = results.append
    t0 = time.perf_counter()
    for data in inputs:
        try:
            append(decode(data))
        except error as exc:
            append(exc)
        except Exception as exc:  # what the bench is looking for
            append(("unexpected", exc))
    tally.seconds += time.perf_counter() - t0
    tally.frames += len(inputs)
    for r in results:
        if isinstance(r, error):
            tally.rejections[reason_of(r)] += 1
        elif isinstance(r, tuple) and len(r) == 2 and r[0] == "unexpected":
            tally.exceptions[f"{type(r[1]).__name__}: {r[1]}"[:80]] += 1
        else:
            tally.accepted += 1
            if check is not None:
                check_one(tally, check, r)


def check_one(tally: Tally, check: Callable[[Any], None], value: Any) -> None:
    try:
        check(value)
    except ValueError:
        tally.nan_data += 1


def valid_rate(decode: Callable[[bytes], Any], inputs: list[bytes], repeat: int = 3) -> float:
    """Inputs/s of ``decode`` on valid inputs (best of ``repeat``)."""
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        for data in inputs:
            decode(data)
        best = min(best, time.perf_counter() - t0)
    return len(inputs) / best


# --- the decoders -------------------------------------------------------------------------------


def e2e(n: int, seed: int) -> Tally:
    """E2EReceiver.feed on bench_codec's fuzz frames (every DBC id, valid and not)."""
    tally = Tally("E2EReceiver.feed (every DBC id)")
    rng = random.Random(seed)
    tx, rx = E2ESender(), E2EReceiver()
    protected = [m for m in codec() if m.protected]
    feed = rx.feed
    done = 0
    while done < n:
        frames = fuzz_frames(rng, min(100_000, n - done), tx, protected)
        t0 = time.perf_counter()
        verdicts = []
        for i, d, ts, now, fd, ext in frames:
            try:
                verdicts.append(feed(i, d, ts, now, fd, is_extended_id=ext))
            except Exception as exc:  # E2EReceiver must never raise
                tally.exceptions[f"{type(exc).__name__}: {exc}"[:80]] += 1
                verdicts.append(None)
        tally.seconds += time.perf_counter() - t0
        for (frame_id, *_), got in zip(frames, verdicts, strict=True):
            if isinstance(got, Accepted):
                msg = codec().by_id(frame_id)
                for s, v in zip(msg.signals, got.value, strict=True):
                    if not (math.isfinite(v) and s.lo <= v <= s.hi):
                        tally.non_finite += 1
        done += len(frames)
    tally.frames = done
    tally.accepted = rx.accepted
    tally.rejections.update({r.value: k for r, k in rx.rejections.items() if k})
    if rx.accepted + rx.rejected != done:
        tally.exceptions["a frame neither accepted nor rejected"] += 1

    # baseline: valid in-order frames of every protected id through a fresh receiver
    sender = E2ESender()
    valid = []
    for _ in range(64):
        for m in protected:
            values = {s.name: rng.randint(s.raw_min, s.raw_max) * s.scale for s in m.signals[2:]}
            valid.append((m.frame_id, sender.frame(m.frame_id, values), m.is_fd))
    best = math.inf
    for _ in range(3):
        base = E2EReceiver()
        feed = base.feed
        t0 = time.perf_counter()
        for frame_id, data, fd in valid:
            feed(frame_id, data, 1.0, 1.0, fd)
        best = min(best, time.perf_counter() - t0)
        assert base.accepted == len(valid), base.rejections
    tally.valid_fps = len(valid) / best
    return tally


def zpayloads(rng: random.Random, n: int) -> list[bytes]:
    out = []
    kinds = list(telemetry.Kind)
    for _ in range(n):
        rows, cols = rng.randint(0, 5), rng.randint(0, 6)
        a = np.array([rng.uniform(-10, 10) for _ in range(rows * cols)]).reshape(rows, cols)
        t = rng.choice([rng.uniform(0, 2e9), math.nan, math.inf]) if rng.random() < 0.1 else 1e9
        out.append(telemetry.encode(rng.choice(kinds), rng.getrandbits(32), t, a))
    return out


def check_zpayload(p: telemetry.Payload) -> None:
    if not (math.isfinite(p.bus_time) and np.isfinite(p.array).all()):
        raise ValueError("non-finite data")


def gateway_payloads(rng: random.Random, n: int) -> list[bytes]:
    out = []
    for _ in range(n):
        frames = []
        for _ in range(rng.randint(1, 4)):
            ext = rng.random() < 0.3
            ident = rng.randrange(gateway.ID_MASK + 1 if ext else 0x800)
            if rng.random() < 0.1:
                frames.append(
                    gateway.Frame(1e9, ident, b"", ext, remote=True, dlc=rng.randint(0, 8))
                )
                continue
            fd = rng.random() < 0.3
            k = rng.choice(sorted(gateway.FD_LENGTHS)) if fd else rng.randint(0, 8)
            brs = fd and rng.random() < 0.5
            frames.append(
                gateway.Frame(1e9, ident, rng.randbytes(k), ext, fd, brs, False, False, k)
            )
        out.append(gateway.encode(rng.getrandbits(32), rng.getrandbits(32), frames))
    return out


def check_gateway(b: gateway.Batch) -> None:
    if not all(math.isfinite(f.timestamp) for f in b.frames):
        raise ValueError("non-finite timestamp")


def wire_records(rng: random.Random, n: int) -> list[bytes]:
    out = []
    for _ in range(n):
        r = rng.randrange(7)
        if r == 0:
            out.append(
                wire.hello(f"node-{rng.randrange(1000)}", rng.random() < 0.5, rng.random() < 0.5)
            )
        elif r == 1:
            fd = rng.random() < 0.3
            k = rng.choice(sorted(wire.VALID_FD_LENGTHS)) if fd else rng.randint(0, 8)
            out.append(wire.tx(rng.randrange(0x800), rng.randbytes(k), wire.F_FD if fd else 0))
        elif r == 2:
            f = wire.WireFrame(
                rng.randrange(0x800), rng.randbytes(8), 0, 1e9, 1e9, rng.randrange(64)
            )
            out.append(wire.rx(f))
        elif r == 3:
            out.append(wire.welcome(rng.randrange(64), 1e9, 1e9, 1_000_000, 2_000_000))
        elif r == 4:
            out.append(wire.state(rng.randrange(3), rng.randrange(256), rng.randrange(256)))
        elif r == 5:
            filters = [
                {"can_id": rng.randrange(0x800), "can_mask": 0x7FF}
                for _ in range(rng.randint(0, 3))
            ]
            out.append(wire.filters_request(filters, rng.randrange(100)))
        else:
            out.append(wire.control({"op": rng.choice(["stats", "ping", "faults", "nope"])}))
    return out


def read_records(stream: bytes) -> list[tuple[int, Any]]:
    """One connection's worth of records: a fresh reader, everything complete parsed."""
    got = wire.Reader().feed(stream)
    if not got:
        raise wire.WireError("incomplete: waits for more")
    return got


def decoders(total: int, seed: int) -> list[Tally]:
    rng = random.Random(seed)
    n_e2e = total * 2 // 5
    n_other = (total - n_e2e) // 3
    out = [e2e(n_e2e, seed)]
    cases: Iterable[tuple[str, Callable[[bytes], Any], type[Exception], list[bytes], Any, int]] = (
        ("telemetry.decode", telemetry.decode, telemetry.PayloadError, zpayloads(rng, 2000), check_zpayload, 300),
        ("gateway.decode", gateway.decode, gateway.PayloadError, gateway_payloads(rng, 2000), check_gateway, 200),
        ("wire.Reader + parse", read_records, wire.WireError, wire_records(rng, 2000), None, 64),
    )  # fmt: skip
    for name, decode, error, valid, check, max_random in cases:
        tally = Tally(name)
        for start in range(0, n_other, 100_000):
            inputs = garbage(rng, valid, min(100_000, n_other - start), max_random)
            run_decoder(tally, decode, error, inputs, check)
        tally.valid_fps = valid_rate(decode, valid * 25)
        out.append(tally)
    return out


# --- the broker -----------------------------------------------------------------------------------


def record(body: bytes) -> bytes:
    return struct.pack("<I", len(body)) + body


def garbage_client(rng: random.Random, idle: bool) -> tuple[str, list[bytes]]:
    """(kind, chunks) of one misbehaving client (``idle``: a valid hello, then nothing until it
    closes; such clients make the stats reply grow past MAX_RECORD)."""
    hello = wire.hello(f"fuzz-{rng.randrange(10**6)}", False, False)
    if idle:
        return "idle", [hello]
    kind = rng.choice(["random", "garbage-hello", "huge", "then-garbage", "filters", "control"])
    if kind == "random":
        return kind, [rng.randbytes(rng.randint(1, 300))]
    if kind == "garbage-hello":
        return kind, [mutate(rng, hello, rng.randbytes(8))]
    if kind == "huge":
        head = [hello] if rng.random() < 0.5 else []
        return kind, [
            *head,
            struct.pack("<I", rng.randint(wire.MAX_RECORD + 1, 2**32 - 1)) + rng.randbytes(16),
        ]
    if kind == "then-garbage":
        valid = wire_records(rng, 4)
        bodies = [mutate(rng, v[4:], rng.choice(valid)[4:]) for v in valid]
        return kind, [hello, *(record(b) for b in bodies if b)]
    if kind == "filters":
        bad: list[Any] = [
            {"op": "filters", "filters": [{"can_id": -1, "can_mask": 0}]},
            {"op": "filters", "filters": "all"},
            {"op": "filters", "filters": [{"can_id": 1, "can_mask": 1, "nope": 1}]},
            {"op": "filters", "filters": [{"can_id": 1.5, "can_mask": 1}]},
            {"op": "filters", "filters": [{}] * (wire.MAX_FILTERS + 1)},
            {"op": "filters", "filters": [], "seq": -1},
        ]
        return kind, [hello, record(bytes([wire.CONTROL]) + json.dumps(rng.choice(bad)).encode())]
    requests = [
        b"{" * rng.randint(1, 3000),
        b"[" * 3000,
        b'{"op": ' + b"9" * 5000 + b"}",
        rng.randbytes(rng.randint(1, 64)),
        json.dumps({"op": rng.choice(["nope", "", "STATS", None, 3])}).encode(),
        json.dumps({"op": "faults", "faults": {"loss": math.nan}}).encode(),
        json.dumps({"op": "faults", "faults": {"interference": [{"arbitration_id": 1.5, "period_s": 1}]}}).encode(),
        json.dumps({"op": "faults", "faults": {"delay": {"kind": "histogram", "edges_s": [0, 1], "weights": [math.inf]}}}).encode(),
        json.dumps({"op": "bus_off", "node": "nobody", "recover_after_s": math.nan}).encode(),
        json.dumps([1, 2, 3]).encode(),
    ]  # fmt: skip
    chosen = [
        record(bytes([wire.CONTROL]) + rng.choice(requests)[: wire.MAX_RECORD - 1])
        for _ in range(rng.randint(1, 3))
    ]
    return kind, [hello, *chosen]


@dataclass
class BrokerRun:
    clients: int = 0
    records_sent: int = 0
    bytes_sent: int = 0
    replies: int = 0
    errors_answered: int = 0
    by_kind: collections.Counter[str] = field(default_factory=collections.Counter)
    good_sent: int = 0
    good_received: int = 0
    good_out_of_order: int = 0
    not_closed: int = 0
    stats: dict[str, Any] = field(default_factory=dict)
    stats_midway_clients: int = 0
    seconds: float = 0.0


def broker_run(clients: int, wave: int, seed: int) -> tuple[BrokerRun, bool]:
    """Waves of ``wave`` garbage clients at once against a broker process; (result, ok)."""
    import can

    from canflock.sim_bus.client import SimBus

    rng = random.Random(seed)
    res = BrokerRun()
    with tempfile.TemporaryDirectory() as run_dir:
        env = {**os.environ, "CANFLOCK_RUN_DIR": run_dir}
        proc = start_broker("fuzzbench", env, 1_000_000)
        path = Path(run_dir) / "fuzzbench.sock"
        good = SimBus(channel=str(path), name="good-client", receive_own_messages=True)
        t0 = time.perf_counter()
        try:
            k = 0
            while res.clients < clients and proc.poll() is None:
                socks = []
                for j in range(min(wave, clients - res.clients)):
                    kind, chunks = garbage_client(rng, idle=j < wave // 2)
                    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                    s.settimeout(DEADLINE_S)
                    s.connect(str(path))
                    try:
                        for c in chunks:
                            s.sendall(c)
                            res.bytes_sent += len(c)
                    except (BrokenPipeError, ConnectionResetError):
                        pass
                    if kind == "idle":  # joined for sure before the good client asks for stats
                        s.recv(WELCOME_SIZE, socket.MSG_WAITALL)
                    res.records_sent += len(chunks)
                    res.by_kind[kind] += 1
                    res.clients += 1
                    socks.append(s)
                # the good client, with the whole wave still connected
                midway = len(good.control({"op": "stats"})["clients"])
                res.stats_midway_clients = max(res.stats_midway_clients, midway)
                for _ in range(50):
                    good.send(
                        can.Message(
                            arbitration_id=GOOD_ID, data=struct.pack("<Q", k), is_extended_id=False
                        )
                    )
                    k += 1
                    res.good_sent += 1
                expect = res.good_sent - 50
                deadline = time.monotonic() + DEADLINE_S
                while expect < res.good_sent and time.monotonic() < deadline:
                    m = good.recv(0.5)
                    if m is None or m.arbitration_id != GOOD_ID or m.is_rx:
                        continue
                    (got,) = struct.unpack("<Q", m.data)
                    res.good_out_of_order += got != expect
                    expect = got + 1
                    res.good_received += 1
                for s in socks:
                    with_replies = close_and_read(s)
                    if with_replies is None:
                        res.not_closed += 1
                        continue
                    res.replies += len(with_replies)
                    res.errors_answered += sum(
                        1 for t, v in with_replies if t == wire.REPLY and v.get("op") == "error"
                    )
            res.seconds = time.perf_counter() - t0
            res.stats = good.control({"op": "stats"})["broker"]
        finally:
            good.shutdown()
            alive = proc.poll() is None
            proc.terminate()
            proc.wait(timeout=DEADLINE_S)
    s = res.stats
    counted = s.get("clients_dropped_garbage", 0) + s.get("clients_gone", 0) == res.clients
    ok = (
        alive
        and counted
        and res.not_closed == 0
        and res.good_received == res.good_sent
        and res.good_out_of_order == 0
    )
    return res, ok


def close_and_read(s: socket.socket) -> list[tuple[int, Any]] | None:
    """Close our side, read what the broker answered until it closes; None if it never does."""
    got = bytearray()
    try:
        with contextlib.suppress(OSError):
            s.shutdown(socket.SHUT_WR)
        while True:
            try:
                chunk = s.recv(65536)
            except ConnectionResetError:
                break
            except TimeoutError:
                return None
            if not chunk:
                break
            got += chunk
    finally:
        s.close()
    try:
        return wire.Reader(wire.MAX_REPLY).feed(bytes(got))
    except wire.WireError:
        return []  # cut off mid-record by the drop: what came before was read


# --- report ----------------------------------------------------------------------------------------


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=1_000_000, help="decoder inputs in all")
    ap.add_argument("--clients", type=int, default=400, help="garbage clients of the broker run")
    ap.add_argument("--wave", type=int, default=40, help="garbage clients connected at once")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="100k inputs, 60 garbage clients")
    args = ap.parse_args()
    if args.quick:
        args.frames, args.clients, args.wave = 100_000, 60, 20

    failed = False
    tallies = decoders(args.frames, args.seed)
    total = sum(t.frames for t in tallies)
    print(f"fuzz benchmark: Python {sys.version.split()[0]}; {total:,} random/mutated inputs")
    print(
        f"{'decoder':34s} {'inputs':>9s} {'inputs/s':>11s} {'valid/s':>11s} {'ratio':>6s} "
        f"{'accepted':>9s} {'exceptions':>10s} {'non-finite':>10s}"
    )
    for t in tallies:
        print(
            f"{t.name:34s} {t.frames:9d} {t.fps:11,.0f} {t.valid_fps:11,.0f} "
            f"{t.fps / t.valid_fps:6.2f} {t.accepted:9d} {sum(t.exceptions.values()):10d} "
            f"{t.non_finite:10d}"
        )
    for t in tallies:
        print(f"\n{t.name}: rejections by reason ({sum(t.rejections.values())} in all)")
        for reason, count in t.rejections.most_common(12):
            print(f"  {count:9d}  {reason}")
        if len(t.rejections) > 12:
            rest = sum(c for _, c in t.rejections.most_common()[12:])
            print(f"  {rest:9d}  ({len(t.rejections) - 12} other reasons)")
        if t.nan_data:
            print(f"  accepted payloads carrying NaN/inf data (not for a controller): {t.nan_data}")
        for what, count in t.exceptions.items():
            print(f"  EXCEPTION x{count}: {what}")
        failed |= bool(t.exceptions) or t.non_finite > 0

    res, ok = broker_run(args.clients, args.wave, args.seed)
    s = res.stats
    print(
        f"\nbroker process: {res.clients} garbage clients in waves of {args.wave} "
        f"({dict(res.by_kind)}), {res.records_sent} records / {res.bytes_sent:,} bytes of "
        f"garbage in {res.seconds:.2f} s"
    )
    print(
        f"  broker stats: clients_total {s.get('clients_total')}, dropped as garbage "
        f"{s.get('clients_dropped_garbage')}, gone {s.get('clients_gone')} "
        f"(counted {s.get('clients_dropped_garbage', 0) + s.get('clients_gone', 0)} of "
        f"{res.clients}); not closed by the broker: {res.not_closed}"
    )
    print(
        f"  replies to the garbage: {res.replies} records, {res.errors_answered} error replies; "
        f"stats answered with up to {res.stats_midway_clients} clients connected"
    )
    print(
        f"  good client: sent {res.good_sent}, received its echo of {res.good_received}, "
        f"out of order {res.good_out_of_order}: {'ok' if ok else 'FAILED'}"
    )
    failed |= not ok
    print(
        "\nverdict:",
        "FAILED" if failed else "no exception, no non-finite value, every rejection counted",
    )
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
