"""Benchmark: the recorder's resident memory over minutes (issue 17: flat for a day-long run).

This process plays the bridge (``bench_recorder.Publisher``: every key of BridgeNode.step at
--rate Hz, 4 followers, over zenoh on loopback) and runs the real ``canflock record`` as a
process of its own, with any extra recorder options after ``--``. Every --every seconds it reads
the recorder's VmRSS from /proc and the bytes of its recording (every part). At the end it
prints the recorder's base RSS (the first sample after --settle s), its RSS at the end, the
slope of a least-squares line through the samples after --settle (MB per hour; target < 1
MB/h) and the recording's MB per hour of stream. It reports, it asserts nothing.

    .venv/bin/python bench/bench_recorder_memory.py [--minutes 5] [--rate 100] [-- --split-every 1min]
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from bench_recorder import RIG, N, Publisher, stop_child, wait_line  # a sibling script
from bench_soak import rss_mb, slope_mb_per_h

from canflock.nodes.zsession import free_port, loopback, open_session


def recording_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.glob("*.rrd") if p.is_file())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=5.0, help="stream length (default 5)")
    ap.add_argument("--rate", type=float, default=100.0, help="bridge ticks per s (100)")
    ap.add_argument("--every", type=float, default=5.0, help="RSS sample period, s (5)")
    ap.add_argument("--settle", type=float, default=60.0, help="slope from here on, s (60)")
    ap.add_argument("extra", nargs="*", help="options for canflock record (after --)")
    args = ap.parse_args()
    endpoint = loopback(free_port())
    session = open_session("peer", listen=[endpoint])
    with tempfile.TemporaryDirectory(prefix="canflock-recmem-") as tmp:
        out = Path(tmp) / "bench.rrd"
        cmd = [sys.executable, "-m", "canflock.cli.record", "--rig", RIG, "--followers",
               str(N), "--connect", endpoint, "--out", str(out), *args.extra]  # fmt: skip
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert proc.stderr is not None
        ts: list[float] = []
        mbs: list[float] = []
        done = threading.Event()
        try:
            wait_line(proc, proc.stderr, "recording canflock/")
            pub = Publisher(session)
            pub.wait_matched()
            t0 = time.monotonic()

            def sample() -> None:
                while not done.wait(args.every):
                    mb = rss_mb(proc.pid)
                    if mb is not None:
                        ts.append(time.monotonic() - t0)
                        mbs.append(mb)

            sampler = threading.Thread(target=sample, daemon=True)
            sampler.start()
            pub.run(args.rate, args.minutes * 60.0, proc.pid)
            done.set()
            sampler.join()
            size = recording_bytes(Path(tmp))
            proc.send_signal(signal.SIGINT)
            stdout, stderr = proc.communicate(timeout=120)
        finally:
            done.set()
            stop_child(proc)
            session.close()  # type: ignore[no-untyped-call]
        if proc.returncode != 0:
            print(f"bench: the recorder failed ({proc.returncode}): {stderr}")
            return 1
        stats = json.loads([x for x in stdout.splitlines() if x.startswith("{")][-1])
        parts = len(list(Path(tmp).glob("*.rrd")))
    keep = [k for k, t in enumerate(ts) if t >= args.settle]
    base = mbs[keep[0]] if keep else math.nan
    slope = slope_mb_per_h([ts[k] for k in keep], [mbs[k] for k in keep])
    stream_h = pub.ticks / args.rate / 3600.0
    print(f"recorder: {' '.join(args.extra) or '(defaults)'}; {args.rate:g} Hz ticks, {N} "
          f"followers, {args.minutes:g} min; {stats['logged']} samples logged, "
          f"{stats['gaps']} gaps; {parts} .rrd file(s)")  # fmt: skip
    print(f"RSS: base {base:.1f} MB (at {args.settle:g} s), end {mbs[-1]:.1f} MB, max "
          f"{max(mbs):.1f} MB; slope after {args.settle:g} s {slope:+.2f} MB/h "
          f"(target < 1 MB/h: {'met' if abs(slope) < 1 else 'MISSED'})")  # fmt: skip
    print(f"recording: {size / 1e6:.1f} MB for {stream_h * 60:.1f} min of stream = "
          f"{size / 1e6 / stream_h:.0f} MB/h")  # fmt: skip
    print(
        "RSS samples (s, MB): " + " ".join(f"{t:.0f}:{m:.1f}" for t, m in zip(ts, mbs, strict=True))
    )
    return 0 if ts else 1


if __name__ == "__main__":
    sys.exit(main())
