"""Benchmark: the multi-process rig in real time on these 2 cores.

Runs ``canflock demo`` (broker, leader, N motors, supervisor; 1 kHz) for --seconds next to a
bare Python loop with absolute deadlines at the same rate (the baseline, as in
../shared/ENVIRONMENT.md), measured in the same run. Reports per motor: loop lateness p99 as a
ratio to the bare loop's p99 (target <= 1.5x), overruns, CPU share (target <= 15 % of a core),
reference latency p50/p99 on the simulated bus (targets 200 us / 1 ms), frames lost (target 0),
and the hypervisor's steal time, which these machines show under load. With --followers
8 16 it repeats at those counts and says what breaks first. The demo runs with its zenoh
services (router, bridge, recorder: their CPU is reported); --compare-no-zenoh repeats each rig
without them, to show what they cost the motors. --launch fork exec runs each rig with both
ways of starting the processes (``canflock demo --launch``), one after the other.

    .venv/bin/python bench/bench_rig.py [--seconds 30] [--followers 4 8 16] [--launch fork exec]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

CLI = [sys.executable, "-m", "canflock.cli"]
BARE_LOOP = r"""
import json, sys, time
period, seconds = 1e-3, float(sys.argv[1])
late, t = [], time.monotonic()
end = t + seconds
while t < end:
    t += period
    d = t - time.monotonic()
    if d > 0:
        time.sleep(d)
    now = time.monotonic()
    late.append(now - t)
    if now - t > period:  # skip missed deadlines, as the node scheduler does
        t += ((now - t) // period) * period
late.sort()
n = len(late)
print(json.dumps({"p50": late[n // 2], "p99": late[int(0.99 * n)], "max": late[-1],
                  "overruns": sum(1 for x in late if x > period) / n}))
"""


def cpu_seconds(pid: int) -> float:
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def cpu_stat() -> list[int]:
    return [int(x) for x in Path("/proc/stat").read_text().split("\n")[0].split()[1:]]


def measure_cpu(run: Path, seconds: float, out: dict[str, Any]) -> None:
    """CPU share of every node process and the machine's steal, over the middle of the run."""
    while not (run / "started").exists():
        time.sleep(0.05)
    time.sleep(1.0)
    pids = {
        k: v for k, v in json.loads((run / "pids.json").read_text()).items() if isinstance(v, int)
    }
    a, s0, t0 = {n: cpu_seconds(p) for n, p in pids.items()}, cpu_stat(), time.monotonic()
    time.sleep(max(1.0, seconds - 2.0))
    b, s1, dt = {n: cpu_seconds(p) for n, p in pids.items()}, cpu_stat(), time.monotonic() - t0
    d = [y - x for x, y in zip(s0, s1, strict=False)]
    out["cpu"] = {n: (b[n] - a[n]) / dt for n in pids}
    out["steal"] = d[7] / sum(d) if sum(d) else float("nan")


def run_rig(
    followers: int, seconds: float, zenoh: bool = True, launch: str = "fork"
) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as d:
        run = Path(d) / "run"
        bare = subprocess.Popen(
            [sys.executable, "-c", BARE_LOOP, str(seconds + 3)], stdout=subprocess.PIPE, text=True
        )
        extra: dict[str, Any] = {}
        mon = threading.Thread(target=measure_cpu, args=(run, seconds, extra), daemon=True)
        mon.start()
        demo = subprocess.run(
            [
                *CLI,
                "demo",
                "set-a",
                "--duration",
                str(seconds),
                "--followers",
                str(followers),
                "--out",
                str(run),
                *([] if zenoh else ["--no-zenoh"]),
                "--launch",
                launch,
            ],
            capture_output=True,
            text=True,
            check=False,
            timeout=seconds + 300,
        )
        mon.join(timeout=10)
        baseline = json.loads(bare.communicate(timeout=seconds + 60)[0])
        summary = (
            json.loads((run / "summary.json").read_text())
            if (run / "summary.json").exists()
            else None
        )
        return {
            "followers": followers,
            "zenoh": zenoh,
            "launch": launch,
            "exit": demo.returncode,
            "summary": summary,
            "baseline": baseline,
            **extra,
            "stderr": demo.stderr[-2000:],
        }


def report(r: dict[str, Any]) -> list[str]:
    s, base = r["summary"], r["baseline"]
    lines = [
        f"== {r['followers']} followers{'' if r['zenoh'] else ' (--no-zenoh)'}, --launch "
        f"{r['launch']}: demo exit "
        f"{r['exit']}, host steal "
        f"{100 * r.get('steal', float('nan')):.0f} %; bare loop (baseline, same run): "
        f"p50 {base['p50'] * 1e6:.0f} us, p99 {base['p99'] * 1e6:.0f} us, max "
        f"{base['max'] * 1e3:.1f} ms, overruns {100 * base['overruns']:.1f} %"
    ]
    if s is None:
        return [*lines, "no summary: " + r["stderr"]]
    m = s.get("metrics")
    if m:
        lines.append(
            f"   J demo {m['demo']['J']:.5f} vs lockstep {m['lockstep']['J']:.5f} "
            f"(ratio {m['J_ratio']:.2f})"
        )
    worst_ratio = 0.0
    for name, st in s["nodes"].items():
        if not st:
            lines.append(f"   {name}: no statistics")
            continue
        if "frames" not in st:  # the bridge: a service, reported below
            continue
        loop = st["loop"]
        ratio = loop["lateness_p99_s"] / base["p99"]
        worst_ratio = max(worst_ratio, ratio if name != "leader" else 0.0)
        lat = s["latency_s"].get(name, {}).get("reference", {})
        cpu = r.get("cpu", {}).get(name, float("nan"))
        lat_txt = (
            f"ref latency p50 {lat['p50'] * 1e6:.0f} us p99 {lat['p99'] * 1e6:.0f} us"
            if lat.get("p50") is not None
            else ""
        )
        lines.append(
            f"   {name:9s} lateness p99 {loop['lateness_p99_s'] * 1e6:6.0f} us = {ratio:4.1f}x "
            f"bare, overruns {100 * loop['overrun_share']:4.1f} %, CPU {100 * cpu:4.1f} %, "
            f"lost {st['frames']['lost']}, rejected {sum(st['frames']['rejected'].values())} "
            f"{lat_txt}"
        )
    bus = s.get("bus") or {}
    services = ("broker", "bridge", "recorder", "zenoh-router")
    cpu_txt = ", ".join(f"{k} {100 * r['cpu'][k]:.0f} %" for k in services if k in r.get("cpu", {}))
    lines.append(
        f"   CPU of the services: {cpu_txt}; bus load {100 * bus.get('load', 0):.1f} %,"
        f" {bus.get('lost_frames', 0)} frames lost on the bus"
    )
    cpus = [v for k, v in r.get("cpu", {}).items() if k.startswith("motor")]
    lats = [s["latency_s"][k]["reference"] for k in s["latency_s"]]
    p50s = [x["p50"] for x in lats if x.get("p50") is not None]
    p99s = [x["p99"] for x in lats if x.get("p99") is not None]
    lines.append(
        "   targets: lateness p99 <= 1.5x bare: "
        f"{'met' if worst_ratio <= 1.5 else 'MISSED'} (worst {worst_ratio:.1f}x); CPU <= 15 %: "
        f"{'met' if cpus and max(cpus) <= 0.15 else 'MISSED'} (max {100 * max(cpus, default=0):.0f} %); "
        f"latency p50 <= 200 us: {'met' if p50s and max(p50s) <= 200e-6 else 'MISSED'} "
        f"(max {1e6 * max(p50s, default=0):.0f} us); p99 <= 1 ms: "
        f"{'met' if p99s and max(p99s) <= 1e-3 else 'MISSED'} (max {1e6 * max(p99s, default=0):.0f} us)"
    )
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=30.0, help="run length per rig")
    ap.add_argument("--followers", type=int, nargs="+", default=[4], help="follower counts")
    ap.add_argument(
        "--compare-no-zenoh",
        action="store_true",
        help="also run each rig without bridge, recorder and router (what they cost)",
    )
    ap.add_argument(
        "--launch",
        nargs="+",
        choices=("fork", "exec"),
        default=["fork"],
        help="how the demo starts its processes (each given one is run)",
    )
    args = ap.parse_args()
    for n in args.followers:
        for zenoh in (True, False) if args.compare_no_zenoh else (True,):
            for launch in args.launch:
                for line in report(run_rig(n, args.seconds, zenoh, launch)):
                    print(line, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
