"""Benchmark: the built-in law through the plugin path against the code before it (issue 15).

Issue 15 asks for "no cost for being a plugin": the built-in law of set-a (APF+SMC, 4
followers, 10 s at 1 kHz, 2 RK4 substeps) run through the generated kernels of this checkout
(the candidate) within 10 % of the code of a baseline git ref (default ``main``, which has no
plugin path), measured in the same run. Three figures, each printed as the baseline's median,
the candidate's median, the ratio candidate/baseline and PASS (ratio <= 1.10) or FAIL:

1. one scenario: the wall time of ``simulate(scenario_file.load("set-a"))``;
2. a batch of --batch scenarios (random initial angles, built as bench_simulator.py builds
   them) through ``simulate_batch`` (every trajectory consumed) and through ``summarize_batch``
   (the metrics too), timed as bench_simulator.py times them;
3. bench_rig's CPU per motor: each version's own bench/bench_rig.py (the baseline's from the
   baseline checkout) for --seconds, --followers followers, --launch; the CPU share of every
   motor is read from its report lines; the figure is the median over all motors of all runs.

How the two versions run: every measurement is a child process of this Python
(``sys.executable``) whose PYTHONPATH is a "shim" folder ``<root>/build/typecheck/canflock/``
of links ``protocol control ... -> <root>/<name>`` (as ``./dev lint`` makes it), so that the
namespace package ``canflock`` is that checkout's code and not the editable install's. Each
child checks that every ``canflock.*`` module it imported lives in the intended checkout
(the rig's child before it runs bench_rig, whose demo processes inherit its PYTHONPATH), and
the benchmark stops with a message if one does not. The baseline checkout is a detached git
worktree of the ref at ``<this checkout>/build/bench-baseline-<short sha>/``, made on the
first run and reused afterwards (``git worktree remove`` it to drop it). The candidate is this
checkout as it is on disk, uncommitted changes included.

Warm caches: the first call of each child (numba compiling or loading its cache: the
candidate's generated kernels in CANFLOCK_KERNEL_DIR, by default ~/.cache/canflock/kernels,
the baseline's in its worktree's __pycache__) is left out of the timings and reported
separately as "first call" (median and max over the children; the max is a compile when a
cache was cold). Each figure's calls of one version all run in one child per round.

Alternation: in each of --rounds rounds the baseline's child runs, then the candidate's (the
order swapped on odd rounds), for the simulator and then for the rig, so that the machine's
noise (a test suite, the hypervisor's steal) falls on both. Medians are over all timed calls
of all rounds. The two versions' final angles of the one scenario are compared as a check
that both ran the same law.

The exit code is 0 whatever the ratios (a benchmark reports, it does not fail CI); 1 if a
measurement crashed or gave no figure, 2 if a version's code could not be set up or resolved
to the wrong checkout.

    .venv/bin/python bench/bench_plugin_path.py [--baseline main] [--rounds 3] [--quick]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import runpy
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = (
    "protocol",
    "control",
    "sim_bus",
    "rig",
    "recording",
    "nodes",
    "studies",
    "host",
    "cli",
    "api",
)
TARGET = 1.10
MARK = "BENCH_PLUGIN_PATH_RESULT "
MOTOR_LINE = re.compile(r"^\s*(motor\S*)\s+lateness p99\b.*?\bCPU\s+(\S+)\s*%")
EXIT_LINE = re.compile(r"^==.*\bdemo exit (-?\d+)")


class SetupError(Exception):
    """A version's code cannot be prepared or does not resolve to its checkout."""


# ---------------------------------------------------------------------------------- the child


def check_modules(root: Path, required: Sequence[str]) -> dict[str, str]:
    """Where ``canflock.*`` modules loaded in this process live; SystemExit(3) with a message if
    one lies outside ``root`` (the editable install won over the shim) or one of ``required``
    is not loaded."""
    root = root.resolve()
    seen: dict[str, str] = {}
    for name, mod in list(sys.modules.items()):
        path = getattr(mod, "__file__", None)
        if not name.startswith("canflock.") or path is None:
            continue
        real = Path(path).resolve()
        if not real.is_relative_to(root):
            sys.stderr.write(
                f"bench_plugin_path: {name} was imported from {real}, not from the checkout "
                f"{root}: the PYTHONPATH shim did not take precedence\n"
            )
            raise SystemExit(3)
        seen[name] = str(real)
    missing = [m for m in required if m not in seen]
    if missing:
        sys.stderr.write(f"bench_plugin_path: {', '.join(missing)} not imported from {root}\n")
        raise SystemExit(3)
    return seen


def timed(fn: Callable[[], object], repeat: int) -> list[float]:
    """Wall times of ``repeat`` calls."""
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def child_sim(root: Path, batch: int, repeat_one: int, repeat_batch: int) -> dict[str, Any]:
    """The simulator's figures for the code this process imports (run in a child)."""
    import numpy as np

    import canflock.control.simulate as simulate_module
    from canflock.control.scenario import Initial
    from canflock.control.simulate import simulate, simulate_batch, summarize_batch
    from canflock.rig import scenario_file

    check_modules(root, ["canflock.control.simulate", "canflock.rig.scenario_file"])
    # the scenarios as bench_simulator.py builds them
    base = scenario_file.load("set-a")
    rng = np.random.default_rng(0)
    theta0 = rng.uniform(-0.4, 0.0, size=(batch, 4))
    theta0[0] = base.initial.theta_rad
    scenarios = [base.replace(initial=Initial(tuple(map(float, row)))) for row in theta0]

    def batch_sim() -> None:
        for _ in simulate_batch(scenarios):
            pass

    t0 = time.perf_counter()
    traj = simulate(base)  # compile (or load the numba cache) outside the timings
    first_one = time.perf_counter() - t0
    one = timed(lambda: simulate(base), repeat_one)
    t0 = time.perf_counter()
    batch_sim()  # the batch kernel: its own compile or cache load
    first_batch = time.perf_counter() - t0
    bat = timed(batch_sim, repeat_batch)
    summ = timed(lambda: summarize_batch(scenarios), max(1, repeat_batch // 2))
    where = check_modules(root, [])
    return {
        "one": one,
        "batch": bat,
        "summarize": summ,
        "first_one": first_one,
        "first_batch": first_batch,
        "theta_end": [float(x) for x in traj.theta[-1]],
        "simulate_file": str(Path(simulate_module.__file__).resolve()),
        "modules": len(where),
    }


def child_rig(root: Path, script: Path, argv: list[str]) -> None:
    """Check the resolution, then run ``script`` (that checkout's bench_rig.py) as __main__."""
    import importlib

    required = ["canflock.cli", "canflock.control.simulate", "canflock.nodes"]
    for name in required:
        importlib.import_module(name)
    where = check_modules(root, required)
    print(MARK + json.dumps({"simulate_file": where["canflock.control.simulate"]}), flush=True)
    sys.argv = [str(script), *argv]
    runpy.run_path(str(script), run_name="__main__")


# --------------------------------------------------------------------------------- the parent


@dataclass
class Version:
    label: str
    root: Path
    desc: str
    shim: Path = field(init=False)

    def __post_init__(self) -> None:
        self.shim = make_shim(self.root)

    def env(self) -> dict[str, str]:
        env = dict(os.environ)
        env["PYTHONPATH"] = str(self.shim)
        return env


def git(*args: str, cwd: Path = ROOT) -> str:
    out = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, check=False)
    if out.returncode:
        raise SetupError(f"git {' '.join(args)}: {out.stderr.strip()}")
    return out.stdout.strip()


def make_shim(root: Path) -> Path:
    """``root/build/typecheck`` with ``canflock/<p> -> ../../../<p>`` for the packages that
    exist in ``root`` (links already there are kept, as ``./dev lint`` keeps them)."""
    shim = root / "build" / "typecheck"
    pkg = shim / "canflock"
    pkg.mkdir(parents=True, exist_ok=True)
    for p in PACKAGES:
        link = pkg / p
        if (root / p).is_dir() and not link.is_symlink():
            link.symlink_to(Path("..", "..", "..", p))
    if not (pkg / "control").is_dir():
        raise SetupError(f"{pkg}/control: missing (no control/ in {root})")
    return shim


def baseline_checkout(ref: str) -> tuple[Path, str]:
    """A detached worktree of ``ref`` under build/ (made once, then reused)."""
    sha = git("rev-parse", "--verify", f"{ref}^{{commit}}")
    short = git("rev-parse", "--short", sha)
    path = ROOT / "build" / f"bench-baseline-{short}"
    if not path.exists():
        git("worktree", "prune")
        print(f"(creating the baseline worktree {path})", flush=True)
        git("worktree", "add", "--detach", str(path), sha)
    head = git("rev-parse", "HEAD", cwd=path)
    if head != sha:
        raise SetupError(f"{path} is at {head}, not at {ref} = {sha}: remove it and run again")
    return path, f"{ref} = {short}, worktree {path}"


def candidate_desc() -> str:
    head = git("rev-parse", "--short", "HEAD")
    branch = git("rev-parse", "--abbrev-ref", "HEAD")
    dirty = [x for x in git("status", "--porcelain", "--untracked-files=no").splitlines() if x]
    tail = f", {len(dirty)} tracked files modified" if dirty else ""
    return f"this checkout {ROOT} ({branch} at {head}{tail})"


def run_child(
    v: Version, args: list[str], cwd: Path, timeout: float
) -> subprocess.CompletedProcess[str]:
    """This script in a child process of ``v``'s code (its shim on PYTHONPATH)."""
    cmd = [sys.executable, str(Path(__file__).resolve()), *args]
    out = subprocess.run(
        cmd, env=v.env(), cwd=cwd, capture_output=True, text=True, check=False, timeout=timeout
    )
    if out.returncode == 3:
        raise SetupError(f"{v.label}: {out.stderr.strip()}")
    return out


def result_line(stdout: str) -> dict[str, Any] | None:
    for line in reversed(stdout.splitlines()):
        if line.startswith(MARK):
            got: dict[str, Any] = json.loads(line[len(MARK) :])
            return got
    return None


def parse_rig(stdout: str) -> tuple[dict[str, float], list[int]]:
    """Each motor's CPU share (a fraction of a core) and the demo's exit codes, from
    bench_rig's report lines."""
    cpu: dict[str, float] = {}
    exits = []
    for line in stdout.splitlines():
        if m := EXIT_LINE.match(line):
            exits.append(int(m.group(1)))
        elif m := MOTOR_LINE.match(line):
            try:
                cpu[m.group(1)] = float(m.group(2)) / 100.0
            except ValueError:
                cpu[m.group(1)] = math.nan
    return cpu, exits


@dataclass
class Figure:
    name: str
    unit: str  # "ms", "s" or "%"
    values: dict[str, list[float]] = field(
        default_factory=lambda: {"baseline": [], "candidate": []}
    )
    firsts: dict[str, list[float]] = field(
        default_factory=lambda: {"baseline": [], "candidate": []}
    )


def fmt(x: float, unit: str) -> str:
    if math.isnan(x):
        return "n/a"
    scale = {"ms": 1e3, "s": 1.0, "%": 100.0}[unit]
    return f"{x * scale:.2f} {unit}" if unit != "%" else f"{x * scale:.1f} %"


def median(xs: list[float]) -> float:
    ok = [x for x in xs if not math.isnan(x)]
    return statistics.median(ok) if ok else math.nan


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] in ("--child-sim", "--child-rig"):
        return child_main(sys.argv[1:])
    doc = __doc__ or ""
    ap = argparse.ArgumentParser(
        description=doc.split("\n\n    .venv")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--baseline", default="main", help="git ref of the baseline (default main)")
    ap.add_argument(
        "--rounds", type=int, default=3, help="alternations baseline/candidate (default 3)"
    )
    ap.add_argument("--batch", type=int, default=1000, help="scenarios in the batch (default 1000)")
    ap.add_argument(
        "--repeat-one", type=int, default=21, help="timed one-scenario calls per child (default 21)"
    )
    ap.add_argument(
        "--repeat-batch",
        type=int,
        default=5,
        help="timed simulate_batch calls per child (default 5; summarize_batch: "
        "half as many, at least 1)",
    )
    ap.add_argument("--seconds", type=float, default=10.0, help="bench_rig run length (default 10)")
    ap.add_argument("--followers", type=int, default=4, help="bench_rig followers (default 4)")
    ap.add_argument(
        "--launch",
        choices=("fork", "exec"),
        default="fork",
        help="bench_rig --launch (default fork)",
    )
    ap.add_argument("--no-sim", action="store_true", help="skip the simulator's figures")
    ap.add_argument("--no-rig", action="store_true", help="skip bench_rig's CPU per motor")
    ap.add_argument(
        "--quick",
        action="store_true",
        help="batch 100, 7 one-scenario and 2 batch calls per child, rig 5 s",
    )
    ap.add_argument(
        "--json", type=Path, metavar="FILE", help="also write every measured value to FILE"
    )
    ap.add_argument(
        "-v",
        "--verbose",
        action="store_true",
        help="print the children's stderr and bench_rig's report",
    )
    args = ap.parse_args()
    if args.quick:
        args.batch, args.repeat_one, args.repeat_batch, args.seconds = 100, 7, 2, 5.0
    try:
        return run(args)
    except SetupError as e:
        print(f"bench_plugin_path: {e}", file=sys.stderr)
        return 2


def child_main(argv: list[str]) -> int:
    if argv[0] == "--child-sim":
        root, batch, r1, rb = Path(argv[1]), int(argv[2]), int(argv[3]), int(argv[4])
        print(MARK + json.dumps(child_sim(root, batch, r1, rb)), flush=True)
        return 0
    child_rig(Path(argv[1]), Path(argv[2]), argv[3:])
    return 0


def run(args: argparse.Namespace) -> int:
    base_root, base_desc = baseline_checkout(args.baseline)
    versions = {
        "baseline": Version("baseline", base_root, base_desc),
        "candidate": Version("candidate", ROOT, candidate_desc()),
    }
    for v in versions.values():
        if not (v.root / "bench" / "bench_rig.py").is_file() and not args.no_rig:
            raise SetupError(f"{v.root}/bench/bench_rig.py: missing")
    figs = {
        "one": Figure("one scenario, simulate()", "ms"),
        "batch": Figure(f"batch of {args.batch}, simulate_batch", "s"),
        "summarize": Figure(f"batch of {args.batch}, summarize_batch", "s"),
        "rig": Figure(
            f"bench_rig CPU per motor ({args.followers} followers, {args.seconds:g} s)", "%"
        ),
    }
    theta_end: dict[str, list[list[float]]] = {"baseline": [], "candidate": []}
    resolved: dict[str, set[str]] = {"baseline": set(), "candidate": set()}
    crashed: list[str] = []
    load0 = os.getloadavg()
    t_start = time.monotonic()
    print(f"baseline:  {versions['baseline'].desc}")
    print(f"candidate: {versions['candidate'].desc}")
    print(f"python {sys.executable}; {args.rounds} rounds; load average {load0[0]:.2f}", flush=True)

    with tempfile.TemporaryDirectory(prefix="bench-plugin-path-") as tmp:
        cwd = Path(tmp)  # a neutral working directory: nothing in it can shadow canflock
        for rnd in range(args.rounds):
            order = ["baseline", "candidate"] if rnd % 2 == 0 else ["candidate", "baseline"]
            if not args.no_sim:
                for label in order:
                    v = versions[label]
                    a = [
                        "--child-sim",
                        str(v.root),
                        str(args.batch),
                        str(args.repeat_one),
                        str(args.repeat_batch),
                    ]
                    t0 = time.monotonic()
                    out = run_child(v, a, cwd, timeout=3600)
                    res = result_line(out.stdout) if out.returncode == 0 else None
                    if args.verbose and out.stderr.strip():
                        print(out.stderr.rstrip())
                    if res is None:
                        crashed.append(f"round {rnd + 1}, {label}, simulator")
                        print(
                            f"round {rnd + 1} {label} simulator: CRASHED (exit {out.returncode})"
                            f"\n{out.stderr[-3000:]}",
                            flush=True,
                        )
                        continue
                    for k in ("one", "batch", "summarize"):
                        figs[k].values[label] += res[k]
                    figs["one"].firsts[label].append(res["first_one"])
                    figs["batch"].firsts[label].append(res["first_batch"])
                    theta_end[label].append(res["theta_end"])
                    resolved[label].add(str(Path(res["simulate_file"]).parent.parent))
                    print(
                        f"round {rnd + 1} {label:9s} simulator ({time.monotonic() - t0:5.1f} s): "
                        f"one {median(res['one']) * 1e3:.2f} ms, batch "
                        f"{median(res['batch']):.3f} s, summarize {median(res['summarize']):.3f} s; "
                        f"first calls {res['first_one']:.2f} s / {res['first_batch']:.2f} s",
                        flush=True,
                    )
            if not args.no_rig:
                for label in order:
                    v = versions[label]
                    script = v.root / "bench" / "bench_rig.py"
                    a = [
                        "--child-rig",
                        str(v.root),
                        str(script),
                        "--seconds",
                        f"{args.seconds:g}",
                        "--followers",
                        str(args.followers),
                        "--launch",
                        args.launch,
                    ]
                    t0 = time.monotonic()
                    out = run_child(v, a, cwd, timeout=args.seconds + 900)
                    res = result_line(out.stdout)
                    cpu, exits = parse_rig(out.stdout)
                    if args.verbose:
                        print(
                            "\n".join(x for x in out.stdout.splitlines() if not x.startswith(MARK))
                        )
                        if out.stderr.strip():
                            print(out.stderr.rstrip())
                    if res is not None:
                        resolved[label].add(str(Path(res["simulate_file"]).parent.parent))
                    if out.returncode != 0 or not cpu:
                        crashed.append(f"round {rnd + 1}, {label}, rig")
                        print(
                            f"round {rnd + 1} {label} rig: CRASHED or no motor lines (exit "
                            f"{out.returncode})\n{out.stdout[-2000:]}\n{out.stderr[-3000:]}",
                            flush=True,
                        )
                        continue
                    figs["rig"].values[label] += list(cpu.values())
                    warn = f"; demo exit {exits}" if any(exits) else ""
                    cpus = ", ".join(f"{100 * c:.1f}" for c in cpu.values())
                    print(
                        f"round {rnd + 1} {label:9s} rig ({time.monotonic() - t0:5.1f} s): "
                        f"CPU per motor {cpus} %{warn}",
                        flush=True,
                    )

    load1 = os.getloadavg()
    print()
    print(
        f"code resolved to: baseline {sorted(resolved['baseline'])}, "
        f"candidate {sorted(resolved['candidate'])}"
    )
    if theta_end["baseline"] and theta_end["candidate"]:
        diff = max(
            abs(x - y)
            for x, y in zip(theta_end["baseline"][0], theta_end["candidate"][0], strict=True)
        )
        print(f"one scenario, final angles: max |candidate - baseline| = {diff:.2e} rad")
    print(
        f"{'figure':44s} {'baseline':>11s} {'candidate':>11s} {'ratio':>6s}  target <= "
        f"{TARGET:.2f}  samples"
    )
    summary: dict[str, Any] = {}
    for key, f in figs.items():
        if (key == "rig" and args.no_rig) or (key != "rig" and args.no_sim):
            continue
        b, c = median(f.values["baseline"]), median(f.values["candidate"])
        ratio = c / b if b > 0 and not math.isnan(c) else math.nan
        verdict = "n/a" if math.isnan(ratio) else ("PASS" if ratio <= TARGET else "FAIL")
        n = f"{len(f.values['baseline'])}/{len(f.values['candidate'])}"
        print(
            f"{f.name:44s} {fmt(b, f.unit):>11s} {fmt(c, f.unit):>11s} {ratio:6.3f}  {verdict:14s}"
            f"  {n}"
        )
        summary[key] = {
            "name": f.name,
            "baseline": f.values["baseline"],
            "candidate": f.values["candidate"],
            "ratio": ratio,
            "verdict": verdict,
            "first_calls": f.firsts,
        }
    for key in ("one", "batch"):
        f = figs[key]
        if f.firsts["baseline"] or f.firsts["candidate"]:
            parts = [
                f"{lab} median {median(xs):.2f} s (max {max(xs):.2f} s)"
                for lab, xs in f.firsts.items()
                if xs
            ]
            print(f"first call, {f.name}: " + "; ".join(parts))
    print(
        f"wall time {time.monotonic() - t_start:.0f} s; load average {load0[0]:.2f} at the start, "
        f"{load1[0]:.2f} at the end"
    )
    if crashed:
        print(f"crashed: {'; '.join(crashed)}")
    if args.json:
        args.json.write_text(
            json.dumps(
                {
                    "baseline": versions["baseline"].desc,
                    "candidate": versions["candidate"].desc,
                    "figures": summary,
                    "crashed": crashed,
                },
                indent=1,
            )
        )
    return 1 if crashed else 0


if __name__ == "__main__":
    sys.exit(main())
