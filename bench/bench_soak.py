"""Benchmark: a long run of the whole rig, and what it costs over time (issue 17's soak).

Runs ``canflock demo`` with every service (broker, leader, N motors, zenoh router, bridge,
recorder) for --minutes and, every --every seconds, reads each process's resident memory
(/proc/<pid>/status VmRSS) and the run folder's size by kind of file. At the end it prints:

- per process: RSS at the first sample after --settle seconds, at the end, and the slope of a
  least-squares line through the samples after --settle, in MB per hour (target <= 1 MB/h);
- disk per hour by kind (bus log, node samples, recording, other), and in all (target
  <= 300 MB/h with the defaults): over the whole run, and the growth once the span the
  retention keeps whole is full (``canflock.nodes.retention``: from --keep-full plus one
  rotation on, older data is thinned as new data comes), with the day it projects;
- the RSS samples themselves, to a CSV file (--rss-csv; in the kept run folder by default),
  and the slope over the second half of the run beside the whole: a leak keeps its slope, an
  allocator settling does not;
- J per --window seconds of the run against the lockstep simulator's J over the same window
  (the same scenario, the same duration): each window's ratio, and their spread;
- the nodes' overruns (from their statistics).

The soak targets are issue 17's; this benchmark reports, it does not fail (exit 0 whatever the
figures; 1 if the demo failed or left no data). A short version (--minutes 2 --window 30) is
what a CI budget allows; the issue's figure is --minutes 30 --window 300.

    .venv/bin/python bench/bench_soak.py [--minutes 30] [--window 300] [--followers 4]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

CLI = [sys.executable, "-m", "canflock.cli"]
KINDS = ("bus log", "node samples", "recording", "other")


def rss_mb(pid: int) -> float | None:
    """Resident memory of ``pid`` (MB), None once it has ended."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError):
        return None
    return None


def kind_of(path: Path, run: Path) -> str:
    rel = path.relative_to(run)
    if rel.name.startswith(("bus.", "bus-")) and rel.suffix not in (".json",):  # or a segment
        return "bus log"
    if rel.parts[0] == "nodes":
        return "node samples"
    if rel.suffix == ".rrd":
        return "recording"
    return "other"


def disk_by_kind(run: Path) -> dict[str, int]:
    """Bytes in the run folder by kind of file."""
    out = dict.fromkeys(KINDS, 0)
    for p in run.rglob("*"):
        if p.is_file():
            with contextlib.suppress(OSError):  # a file rotated away meanwhile
                out[kind_of(p, run)] += p.stat().st_size
    return out


def slope_mb_per_h(t_s: list[float], mb: list[float]) -> float:
    """The least-squares slope of RSS over time, MB per hour (nan with < 3 samples)."""
    if len(t_s) < 3:
        return math.nan
    a, _ = np.polyfit(np.asarray(t_s), np.asarray(mb), 1)
    return float(a * 3600.0)


def windows_j(
    run: Path, window_s: float
) -> tuple[float, list[tuple[float, float, float | None, float | None]]]:
    """The window (s) and (start s, end s, J of the run's window, J of the lockstep run's
    window) per window. A run the retention thinned: the demo's own summary, read as it ran
    (windows of ``summary.WINDOW_S``); else the run folder read again in windows of
    window_s (``canflock.nodes.summary``, bounded memory)."""
    from canflock.nodes.summary import WINDOW_S, summarize_run
    from canflock.rig.scenario_file import load_rig

    kept = run / "retention.json"
    if kept.exists() and json.loads(kept.read_text())["samples"]["files"]:
        summary = json.loads((run / "summary.json").read_text())
        window_s = WINDOW_S
    else:
        rig = load_rig(str(run / "scenario.toml"))
        summary = summarize_run(run, rig, {}, math.nan, window_s=window_s)
    windows = (summary["metrics"] or {}).get("windows", [])
    return window_s, [(w["t0_s"], w["t1_s"], w["J"], w["J_lockstep"]) for w in windows]


def _g(x: float | None) -> str:
    return "-" if x is None else f"{x:.3e}"


def print_windows(
    window: float, rows: list[tuple[float, float, float | None, float | None]]
) -> None:
    """J per window against lockstep, and the spread of the ratios after the first window."""
    print(f"\nJ per {window:g} s window against the lockstep run:")
    ratios, starts = [], []
    for a, b, j_run, j_lock in rows:
        span = f"  {f'{a:.0f}-{b:.0f} s':>13}  J {_g(j_run)}  lockstep {_g(j_lock)}"
        if b - a < window / 2:  # the run's last sliver: no figure of the window's
            print(f"{span}  (the run's last {b - a:g} s)")
            continue
        if j_run is None or not j_lock:
            why = "beyond the lockstep run's span" if j_lock is None else "no lockstep J"
            print(f"{span}  ({why})")
            continue
        ratios.append(j_run / j_lock)
        starts.append(a)
        print(f"{span}  ratio {ratios[-1]:.3f}")
    later = ratios[1:]  # the first window holds the transient
    if later:
        mean = float(np.mean(later))
        spread = np.std(later) / mean if len(later) > 1 else math.nan
        drift = slope_mb_per_h(starts[1:], [r / mean for r in later])  # per hour, of the mean
        print(f"  after the first window: ratio median {np.median(later):.3f}, "
              f"min {min(later):.3f}, max {max(later):.3f}, spread {spread:.1%} (std/mean), "
              f"drift {drift:+.1%} per hour")  # fmt: skip


def growth(disk: list[tuple[float, dict[str, int]]], after_s: float) -> dict[str, float]:
    """MB per hour by kind (and "all") over the samples after ``after_s`` (least squares);
    nan with fewer than 3."""
    late = [(t, d) for t, d in disk if t >= after_s]
    if len(late) < 3:
        return dict.fromkeys((*KINDS, "all"), math.nan)
    ts = [t for t, _ in late]
    out = {k: slope_mb_per_h(ts, [d[k] / 1e6 for _, d in late]) for k in KINDS}
    out["all"] = slope_mb_per_h(ts, [sum(d.values()) / 1e6 for _, d in late])
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=30.0, help="run length (default 30)")
    ap.add_argument("--window", type=float, default=300.0, help="J window, s (default 300)")
    ap.add_argument("--every", type=float, default=5.0, help="sample period, s (default 5)")
    ap.add_argument("--settle", type=float, default=60.0, help="slope from here on, s (60)")
    ap.add_argument("--followers", type=int, default=4, help="followers (default 4)")
    ap.add_argument("--keep", type=Path, help="keep the run folder here")
    ap.add_argument("--rss-csv", type=Path, help="the RSS samples (default: beside the run "
                    "folder kept with --keep, else none)")  # fmt: skip
    ap.add_argument("--demo-arg", action="append", default=[], metavar="ARG",
                    help="one more argument for canflock demo (repeat), e.g. --demo-arg=--keep-full=all")  # fmt: skip
    args = ap.parse_args()
    seconds = args.minutes * 60.0
    tmp = Path(tempfile.mkdtemp(prefix="canflock-soak-"))
    run = args.keep or tmp / "run"
    cmd = [*CLI, "demo", "--duration", f"{seconds:g}", "--followers", str(args.followers),
           "--out", str(run), *args.demo_arg]  # fmt: skip
    print(f"soak: {' '.join(cmd[2:])} ({args.minutes:g} min)", flush=True)
    log = (tmp / "demo.log").open("wb")
    demo = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)

    def stop_early(signum: int, _frame: object) -> None:  # Ctrl-C, SIGTERM: a shorter soak
        nonlocal seconds
        print(f"soak: {signal.Signals(signum).name}: stopping the demo; the report follows")
        seconds = min(seconds, time.monotonic() - started) if started is not None else 0.0
        demo.send_signal(signal.SIGINT)

    signal.signal(signal.SIGINT, stop_early)
    signal.signal(signal.SIGTERM, stop_early)
    samples: dict[str, tuple[list[float], list[float]]] = {}
    disk: list[tuple[float, dict[str, int]]] = []
    started: float | None = None
    pids: dict[str, int] = {}
    while demo.poll() is None:
        time.sleep(args.every)
        if started is None:
            if not (run / "started").exists():
                continue
            started = time.monotonic()
            meta = json.loads((run / "pids.json").read_text())
            pids = {k: v for k, v in meta.items() if isinstance(v, int)}
            pids["demo"] = demo.pid
        now = time.monotonic() - started
        if now > seconds:  # the demo is stopping: its summary and snapshot are not the run
            continue
        for name, pid in pids.items():
            mb = rss_mb(pid)
            if mb is not None:
                ts, ms = samples.setdefault(name, ([], []))
                ts.append(now)
                ms.append(mb)
        disk.append((now, disk_by_kind(run)))
        if len(disk) % max(1, round(60 / args.every)) == 0:
            total = sum(disk[-1][1].values()) / 1e6
            print(f"soak: {now / 60:5.1f} min, run folder {total:.0f} MB", flush=True)
    log.close()
    if demo.returncode != 0 or started is None:
        print(f"soak: the demo failed (exit {demo.returncode}); its log: {tmp / 'demo.log'}")
        return 1
    ran_h = max(disk[-1][0], 1.0) / 3600.0 if disk else math.nan
    print(
        f"\nRSS per process (MB): at {args.settle:g} s, at the end, the change between them "
        f"(target <= 10 MB), the slope after {args.settle:g} s (target <= 1 MB/h):"
    )
    print(
        f"{'process':<12} {'at settle':>10} {'at end':>8} {'change':>8} {'MB/h':>8} {'2nd half':>9}"
    )
    for name, (ts, ms) in sorted(samples.items()):
        keep = [k for k, t in enumerate(ts) if t >= args.settle]
        first = ms[keep[0]] if keep else math.nan
        slope = slope_mb_per_h([ts[k] for k in keep], [ms[k] for k in keep])
        late = [k for k, t in enumerate(ts) if t >= ts[-1] / 2]
        slope2 = slope_mb_per_h([ts[k] for k in late], [ms[k] for k in late])
        print(
            f"{name:<12} {first:10.1f} {ms[-1]:8.1f} {ms[-1] - first:8.1f} {slope:8.2f} "
            f"{slope2:9.2f}"
        )
    csv = args.rss_csv or (args.keep.with_name(args.keep.name + "-rss.csv") if args.keep else None)
    if csv is not None:
        lines = ["process,t_s,rss_mb"]
        lines += [
            f"{n},{t:.1f},{m:.2f}"
            for n, (ts, ms) in sorted(samples.items())
            for t, m in zip(ts, ms, strict=True)
        ]
        csv.write_text("\n".join(lines) + "\n")
        print(f"RSS samples: {csv}")
    final = disk_by_kind(run)
    print("\ndisk per hour by kind (target <= 300 MB/h in all):")
    kept = (
        json.loads((run / "retention.json").read_text())
        if (run / "retention.json").exists()
        else None
    )
    full = (kept or {}).get("full_s")
    after = (full or math.inf) + 300.0 + 30.0  # the span kept whole, one rotation, a pass
    late = growth(disk, after)
    head = f"  {'':<13} {'whole run':>14}" + (
        f"   {f'after {after / 60:.1f} min':>16}" if full else ""
    )
    print(head)
    for k in (*KINDS, "all"):
        size = sum(final.values()) if k == "all" else final[k]
        row = f"  {k:<13} {size / 1e6 / ran_h:9.1f} MB/h"
        if full:
            row += f"   {late[k]:11.1f} MB/h"
        print(row + (f"   ({size / 1e6:.1f} MB)"))
    if kept is not None:
        print(f"  retention: {kept['kept']}; thinned: " + ", ".join(
            f"{k} {kept[k]['files']} files {kept[k]['bytes_before'] / 1e6:.0f} -> "
            f"{kept[k]['bytes_after'] / 1e6:.0f} MB" for k in ("samples", "bus_log", "recording")
        ))  # fmt: skip
        if full and math.isfinite(late["all"]):
            at = [d for t, d in disk if t >= after]
            base = sum(at[0].values()) / 1e6 if at else math.nan
            day = base + late["all"] * (24.0 - after / 3600.0)
            print(f"  a day at this growth: {day / 1e3:.1f} GB ({day / 24:.0f} MB/h on average)")
    print_windows(*windows_j(run, args.window))
    over: dict[str, Any] = {}
    for st in sorted((run / "nodes").glob("*.json")):
        loop = json.loads(st.read_text()).get("loop") or {}
        if "overruns" in loop:
            over[st.stem] = loop["overruns"]
    print(f"\noverruns: {over}")
    print(f"run folder: {run}")
    if args.keep is None:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
