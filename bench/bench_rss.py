"""Benchmark: the base resident memory of every process of the demo (issue 17).

Runs ``canflock demo`` (broker, zenoh router, leader, N motors, bridge, recorder, and the
demo's own process; in fork mode also the fork server and multiprocessing's resource
tracker) and, --settle seconds after the run has started (the ``started`` file of the run
folder: every node is up and the reference is on), reads each process's memory once:

- RSS: /proc/<pid>/status VmRSS, every page mapped and resident, shared ones included (a
  forked node counts the fork server's pages it still shares, an exec'd one counts the
  libraries' file pages every process of the rig shares);
- PSS: /proc/<pid>/smaps_rollup Pss, each shared page divided among the processes that map it
  (the sum over the processes is the rig's memory);
- USS: Private_Clean + Private_Dirty, what the process alone holds (what ending it frees).

That is the base (after start-up, before the run's growth, which bench_soak.py measures). Each
figure is the median over --rounds runs (a motor's: over every motor of every run), for each
--launch mode (``canflock demo --launch fork|exec``).

With --baseline REF the same runs are made with the code of a baseline git ref, alternated
with this checkout's in the same session (the baseline first in even rounds, second in odd
ones), and each figure is printed as baseline, candidate and the ratio candidate/baseline.
The two versions are set up as bench_plugin_path.py sets them up (its helpers): a PYTHONPATH
shim per checkout, the baseline a detached git worktree under build/, and a check that each
version's ``canflock`` resolves to its own checkout before anything runs.

The exit code is 0 whatever the figures (a benchmark reports); 1 if a demo failed or gave no
figure, 2 if a version could not be set up.

    .venv/bin/python bench/bench_rss.py [--baseline main] [--rounds 3] [--launch fork exec]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_plugin_path import (  # a sibling script, not a package
    ROOT,
    SetupError,
    Version,
    baseline_checkout,
    candidate_desc,
    check_modules,
    median,
)

#: the processes in the order of the table; motor-1..N are pooled as "motor"
ORDER = (
    "demo", "fork-server", "resource-tracker", "zenoh-router", "broker", "leader", "motor",
    "bridge", "recorder",
)  # fmt: skip
FIELDS = ("rss", "pss", "uss")
SUM = "(sum of PSS)"  # the rig's memory in one run: every process's PSS added
#: the modules a version's check imports (the demo's command and the rig's launcher)
CHECKED = ("canflock.cli.main", "canflock.cli.demo", "canflock.nodes.launch")


def memory_mb(pid: int) -> dict[str, float] | None:
    """RSS, PSS and USS of ``pid`` in MB (see the module docstring); None once it has ended."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        rollup = Path(f"/proc/{pid}/smaps_rollup").read_text()
    except OSError:
        return None

    def kb(text: str, key: str) -> int:
        m = re.search(rf"^{key}:\s+(\d+) kB", text, re.M)
        return int(m.group(1)) if m else 0

    return {
        "rss": kb(status, "VmRSS") / 1024.0,
        "pss": kb(rollup, "Pss") / 1024.0,
        "uss": (kb(rollup, "Private_Clean") + kb(rollup, "Private_Dirty")) / 1024.0,
    }


def children(pid: int) -> list[tuple[int, str]]:
    """(pid, command line) of the processes whose parent is ``pid``."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            if ppid == pid:
                out.append((int(entry.name), (entry / "cmdline").read_text().replace("\0", " ")))
        except (OSError, IndexError, ValueError):
            continue
    return out


def processes(demo: subprocess.Popen[bytes], run: Path) -> dict[str, int]:
    """Every process of the demo by name: pids.json's, the demo's own and (fork mode) the fork
    server and the resource tracker among its children."""
    meta = json.loads((run / "pids.json").read_text())
    pids = {k: v for k, v in meta.items() if isinstance(v, int)}
    pids["demo"] = demo.pid
    for pid, cmd in children(demo.pid):
        if "multiprocessing.forkserver" in cmd:
            pids["fork-server"] = pid
        elif "multiprocessing.resource_tracker" in cmd:
            pids["resource-tracker"] = pid
    return pids


def kind(name: str) -> str:
    return "motor" if name.startswith("motor-") else name


def one_demo(
    v: Version, launch: str, args: argparse.Namespace, tmp: Path
) -> dict[str, list[dict[str, float]]]:
    """Start a demo of ``v``'s code, read every process --settle s after its start, let it end;
    {process kind: [figures of each process of that kind]}. RuntimeError if it failed."""
    run = tmp / f"run-{v.label}-{launch}"
    shutil.rmtree(run, ignore_errors=True)
    cmd = [sys.executable, "-m", "canflock.cli", "demo", "--duration", f"{args.settle + 2:g}",
           "--followers", str(args.followers), "--no-screenshot", "--launch", launch,
           "--out", str(run)]  # fmt: skip
    log_path = tmp / f"demo-{v.label}-{launch}.log"
    with log_path.open("wb") as log:
        demo = subprocess.Popen(cmd, env=v.env(), cwd=tmp, stdout=log, stderr=subprocess.STDOUT)
        try:
            deadline = time.monotonic() + args.timeout
            while not (run / "started").exists():
                if demo.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"the demo did not start (exit {demo.poll()})")
                time.sleep(0.2)
            time.sleep(args.settle)
            got: dict[str, list[dict[str, float]]] = {}
            for name, pid in processes(demo, run).items():
                mem = memory_mb(pid)
                if mem is not None:
                    got.setdefault(kind(name), []).append(mem)
            code = demo.wait(timeout=args.timeout)
        finally:
            if demo.poll() is None:
                demo.kill()
                demo.wait()
    if code != 0:
        raise RuntimeError(f"the demo exited {code}; its log: {log_path}")
    return got


def check_version(v: Version, cwd: Path) -> None:
    """SetupError unless ``v``'s code resolves to its own checkout: this script's --check in a
    child with ``v``'s PYTHONPATH (the demo's, whose processes inherit it)."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--check", str(v.root)]
    out = subprocess.run(
        cmd, env=v.env(), cwd=cwd, capture_output=True, text=True, check=False, timeout=300
    )
    if out.returncode:
        raise SetupError(f"{v.label}: {out.stderr.strip() or f'exit {out.returncode}'}")


def child_check(root: Path) -> int:
    """In the child: import the demo's modules; exit 3 (a message on stderr) if one comes from
    outside ``root`` (bench_plugin_path's check)."""
    import importlib

    for name in CHECKED:
        importlib.import_module(name)
    check_modules(root, list(CHECKED))
    return 0


def table(figs: dict[str, dict[str, dict[str, list[float]]]], labels: list[str]) -> list[str]:
    """The report lines of one launch mode: per process, each field's median per version (and
    the ratio candidate/baseline with a baseline); then the sum of the PSS of a run's processes
    (the rig's memory), its median over the runs."""

    def cells(values: list[float]) -> str:
        out = "".join(f" {v:10.1f}" for v in values)
        if len(values) == 2:
            b, c = values
            out += f" {c / b if b > 0 and not math.isnan(c) else math.nan:6.2f}"
        return out

    head = f"{'process':<17}"
    for f in FIELDS:
        head += "".join(f" {f.upper() + ' ' + lab[:4]:>10}" for lab in labels)
        head += f" {'ratio':>6}" if len(labels) == 2 else ""
    lines = [head + "   n"]
    for name in [*ORDER, *sorted(set(figs) - {*ORDER, SUM})]:
        if name not in figs:
            continue
        row = f"{name:<17}" + "".join(
            cells([median(figs[name].get(lab, {}).get(f, [])) for lab in labels]) for f in FIELDS
        )
        n = "/".join(str(len(figs[name].get(lab, {}).get("rss", []))) for lab in labels)
        lines.append(f"{row}   {n}")
    if SUM in figs:
        sums = [median(figs[SUM].get(lab, {}).get("pss", [])) for lab in labels]
        block = " " * (11 * len(labels) + (7 if len(labels) == 2 else 0))  # the RSS columns
        lines.append(f"{'all (sum of PSS)':<17}{block}{cells(sums)}")
    return lines


def main() -> int:
    if len(sys.argv) == 3 and sys.argv[1] == "--check":
        return child_check(Path(sys.argv[2]))
    doc = __doc__ or ""
    ap = argparse.ArgumentParser(
        description=doc.split("\n\n    .venv")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--baseline", metavar="REF", help="git ref of a baseline measured alongside")
    ap.add_argument("--rounds", type=int, default=3, help="demos per version and mode (default 3)")
    ap.add_argument(
        "--launch", nargs="+", choices=("fork", "exec"), default=["fork", "exec"],
        help="canflock demo --launch modes (default: fork exec)",
    )  # fmt: skip
    ap.add_argument("--followers", type=int, default=4, help="followers (default 4)")
    ap.add_argument(
        "--settle", type=float, default=3.0,
        help="seconds after the run's start when memory is read (default 3)",
    )  # fmt: skip
    ap.add_argument(
        "--timeout", type=float, default=300.0, help="seconds a demo may take to start or end"
    )
    ap.add_argument("--json", type=Path, metavar="FILE", help="also write every figure to FILE")
    args = ap.parse_args()
    try:
        return run(args)
    except SetupError as e:
        print(f"bench_rss: {e}", file=sys.stderr)
        return 2


def run(args: argparse.Namespace) -> int:
    versions = {"candidate": Version("candidate", ROOT, candidate_desc())}
    if args.baseline:
        root, desc = baseline_checkout(args.baseline)
        versions = {"baseline": Version("baseline", root, desc), **versions}
    labels = list(versions)
    for v in versions.values():
        print(f"{v.label + ':':<11}{v.desc}")
    print(f"python {sys.executable}; {args.rounds} rounds; {args.followers} followers; memory "
          f"read {args.settle:g} s after the start; load average {os.getloadavg()[0]:.2f}",
          flush=True)  # fmt: skip
    # figs[launch][process][version][field] = values
    figs: dict[str, dict[str, dict[str, dict[str, list[float]]]]] = {m: {} for m in args.launch}
    failed: list[str] = []
    t_start = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="bench-rss-") as tmp_name:
        tmp = Path(tmp_name)  # a neutral working directory: nothing in it can shadow canflock
        for v in versions.values():
            check_version(v, tmp)
        for rnd in range(args.rounds):
            order = labels if rnd % 2 == 0 else labels[::-1]
            for launch in args.launch:
                for label in order:
                    t0 = time.monotonic()
                    try:
                        got = one_demo(versions[label], launch, args, tmp)
                    except (RuntimeError, subprocess.TimeoutExpired) as exc:
                        failed.append(f"round {rnd + 1} {label} {launch}: {exc}")
                        print(f"round {rnd + 1} {label:9s} {launch}: FAILED: {exc}", flush=True)
                        continue
                    total = sum(m["pss"] for ms in got.values() for m in ms)
                    got[SUM] = [{"rss": math.nan, "pss": total, "uss": math.nan}]
                    for name, mems in got.items():
                        per = (
                            figs[launch]
                            .setdefault(name, {})
                            .setdefault(label, {f: [] for f in FIELDS})
                        )
                        for m in mems:
                            for f in FIELDS:
                                per[f].append(m[f])
                    short = ", ".join(
                        f"{n} {median([m['rss'] for m in got[n]]):.0f}" for n in ORDER if n in got
                    )
                    print(f"round {rnd + 1} {label:9s} {launch} ({time.monotonic() - t0:4.0f} s): "
                          f"RSS {short}; sum of PSS {total:.0f} MB", flush=True)  # fmt: skip
    print()
    for launch in args.launch:
        print(f"launch {launch}: base memory per process, MB (median; n: processes measured)")
        print("\n".join(table(figs[launch], labels)) + "\n")
    print(f"wall time {time.monotonic() - t_start:.0f} s; load average {os.getloadavg()[0]:.2f}")
    if failed:
        print("failed: " + "; ".join(failed))
    if args.json:
        args.json.write_text(json.dumps(
            {"versions": {k: v.desc for k, v in versions.items()}, "figures": figs,
             "failed": failed}, indent=1,
        ))  # fmt: skip
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
