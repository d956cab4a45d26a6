"""``canflock-laws-compare``: the two laws of this package against canflock's APF and APF + SMC
on parameter set A (Experiment 2, the ``set-a`` preset), in two parts:

1. the lockstep simulator (``canflock.control.simulate``): J, convergence time, total variation
   of u per second and the sign-switch rate of u, per law;
2. a sweep of an added bus delay (fixed, per frame and receiver: ``bus.faults.delay``) in the
   virtual mode of ``canflock experiment`` (``canflock.studies.experiments.virtual``: the node
   classes' frames on the bus model in virtual time): J per delay, per law.

It writes DIR/compare.md (the tables and a few findings computed from the numbers),
DIR/compare.json (every number) and DIR/j_vs_delay.png.

Like the laws themselves, this uses canflock's public functions only; canflock never imports it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

PRESET = "set-a"
DELAYS_MS = (0.0, 2.0, 4.0, 6.0, 8.0, 10.0)
QUICK_DURATION_S = 2.0
QUICK_DELAYS_MS = (0.0, 5.0)
#: the shortest run whose sign-switch rate means something (the first half is skipped)
MIN_DURATION_S = 0.5
#: the transient skipped before counting sign switches (at most half the run), as the
#: reproduction does for its "950 switches per second" (canflock/studies/reproduce/findings.py)
SKIP_S = 1.0


@dataclass(frozen=True)
class Law:
    """A law of the comparison: its name, a label, the overrides of set A that select it and
    where its gains come from."""

    name: str
    label: str
    overrides: tuple[str, ...]
    source: str


LAWS = (
    Law(
        "apf",
        "APF",
        ("controller.kind=apf", "controller.k=30.0", "controller.d=0.45", "controller.d1=0.1125"),
        "set A's APF gains (PAPER-NOTES), as canflock's sweep rig/sweeps/delay-controllers.toml "
        "gives them",
    ),
    Law("apf_smc", "APF + SMC", (), "the set-a preset's own controller (eq. 14, sgn switching)"),
    Law(
        "super_twisting",
        "super-twisting",
        ("controller.kind=super_twisting",),
        "the plugin's defaults (canflock_laws.SuperTwisting), as this package's README and "
        "tests run it",
    ),
    Law(
        "consensus",
        "consensus",
        ("controller.kind=consensus", "topology.kind=chain"),
        "the plugin's defaults (canflock_laws.Consensus) on a chain of neighbours, as this "
        "package's tests run it",
    ),
)
LABELS = {law.name: law.label for law in LAWS}


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        """One line, not argparse's usage and message."""
        self.exit(2, f"{self.prog}: error: {message}\n")


def parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="canflock-laws-compare",
        description="APF, APF + SMC, super-twisting and consensus on set A: J, convergence "
        "time, total variation and sign switches of u in the lockstep simulator, then J "
        "under an added bus delay in the virtual mode. Writes DIR/compare.md, "
        "DIR/compare.json and DIR/j_vs_delay.png.",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=Path("runs/canflock-laws-compare"),
        metavar="DIR",
        help="output folder (default: runs/canflock-laws-compare)",
    )
    p.add_argument(
        "--delays-ms",
        type=float,
        nargs="+",
        metavar="MS",
        help="added delays of the sweep, ms (default: 0 2 4 6 8 10; --quick: 0 5)",
    )
    p.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="simulated time of every run, s (default: the preset's 10 s; --quick: 2 s)",
    )
    p.add_argument(
        "--quick", action="store_true", help="a short run (2 s, delays 0 and 5 ms) for tests"
    )
    return p


@dataclass(frozen=True)
class Options:
    out: Path
    delays_ms: tuple[float, ...]
    duration_s: float | None  # None: the preset's
    quick: bool


def options(argv: Sequence[str] | None) -> Options:
    p = parser()
    a = p.parse_args(argv)
    delays = a.delays_ms if a.delays_ms is not None else (QUICK_DELAYS_MS if a.quick else DELAYS_MS)
    for d in delays:
        if not (math.isfinite(d) and d >= 0.0):
            p.error(f"argument --delays-ms: every delay must be a number >= 0 (got {d:g})")
    duration = a.duration if a.duration is not None else (QUICK_DURATION_S if a.quick else None)
    if duration is not None and not (math.isfinite(duration) and duration >= MIN_DURATION_S):
        p.error(f"argument --duration: must be at least {MIN_DURATION_S:g} s (got {duration:g})")
    if a.out.exists() and not a.out.is_dir():
        p.error(f"argument --out: {a.out} exists and is not a folder")
    return Options(a.out, tuple(sorted(set(delays))), duration, a.quick)


# --- the runs --------------------------------------------------------------------------------


def scenario_data(law: Law, duration_s: float, delay_s: float | None = None) -> dict[str, Any]:
    """Set A's parsed TOML with the law's overrides, the duration and (virtual mode) the
    added delay, through canflock's own override path (``--set``)."""
    from canflock.rig import scenario_file

    _, data = scenario_file.load_raw(PRESET)
    sets = [*law.overrides, f"scenario.duration_s={duration_s!r}"]
    if delay_s is not None:
        sets.append(f'bus.faults.delay={{kind = "fixed", value_s = {delay_s!r}}}')
    return scenario_file.apply_overrides(data, sets)


def preset_duration_s() -> float:
    from canflock.rig import scenario_file

    return float(scenario_file.load(PRESET).duration_s)


def clean(x: float | None) -> float | None:
    """JSON-ready: inf and NaN become None."""
    return None if x is None or not math.isfinite(x) else float(x)


def mean_or_none(values: Sequence[float | None]) -> float | None:
    """The mean, None if any value is None (inf)."""
    finite = [v for v in values if v is not None]
    return None if len(finite) < len(values) else clean(float(np.mean(finite)))


def skip_s(duration_s: float) -> float:
    return min(SKIP_S, duration_s / 2.0)


def switch_rate(t: np.ndarray, u: np.ndarray, skip: float) -> float:
    """Sign switches of u per second, the mean over followers: the crossings of each
    follower's u through its median after the first ``skip`` seconds (samples on the median
    are on neither side), divided by the time counted. NaN if u is not finite there."""
    tail = t >= t[0] + skip
    tt, uu = t[tail], u[:, tail]
    if not np.isfinite(uu).all() or tt.size < 2:
        return math.nan
    rates = []
    for row in uu:
        side = np.sign(row - np.median(row))
        side = side[side != 0.0]
        rates.append(np.count_nonzero(np.diff(side)) / (tt[-1] - tt[0]))
    return float(np.mean(rates))


def jump_p99(t: np.ndarray, u: np.ndarray, skip: float) -> float:
    """The 99th percentile of |u[k+1] - u[k]| after ``skip``, the mean over followers: how
    large the switches are."""
    tail = t >= t[0] + skip
    du = np.abs(np.diff(u[:, tail], axis=-1))
    if not np.isfinite(du).all() or du.shape[-1] == 0:
        return math.nan
    return float(np.mean(np.percentile(du, 99, axis=-1)))


def law_table(law: Law, duration_s: float) -> dict[str, Any]:
    """What a law is in the comparison: its overrides, gains (the validated parameters, the
    defaults filled in), topology and where the gains come from."""
    from canflock.control import plugins
    from canflock.rig import scenario_file

    data = scenario_data(law, duration_s)
    s = scenario_file.from_dict(data, PRESET)
    gains = {k: v for k, v in dataclasses.asdict(s.controller).items() if k != "kind"}
    return {
        "label": law.label,
        "kind": plugins.kind_of(s.controller),
        "overrides": list(law.overrides),
        "gains": gains,
        "topology": s.topology.kind,
        "gains_from": law.source,
    }


def run_lockstep(duration_s: float) -> dict[str, dict[str, Any]]:
    """Part 1: the four laws in one batch of the lockstep simulator (one kernel compile)."""
    from canflock.control.simulate import simulate_batch
    from canflock.rig import scenario_file

    scenarios = [scenario_file.from_dict(scenario_data(law, duration_s), PRESET) for law in LAWS]
    skip = skip_s(duration_s)
    out: dict[str, dict[str, Any]] = {}
    print(f"lockstep: {len(LAWS)} laws, {duration_s:g} s (compiling on a first run)", flush=True)
    for law, traj in zip(LAWS, simulate_batch(scenarios), strict=True):
        sm = traj.summary()
        row: dict[str, Any] = {
            "J": clean(sm.J),
            "sync_reading": sm.sync_reading,
            "weight": sm.weight,
            "t_conv_s": {str(b): clean(sm.t_track_all(b)) for b in sm.bands_rad},
            "tv_u_per_s": clean(float(np.mean(sm.chattering))),
            "tv_u_per_s_by_follower": [clean(float(v)) for v in sm.chattering],
            "switches_per_s": clean(switch_rate(traj.t, traj.u, skip)),
            "jump_p99": clean(jump_p99(traj.t, traj.u, skip)),
            "steady_state_error_rad": [clean(float(v)) for v in sm.steady],
            "diverged_at_s": traj.diverged_at_s,
        }
        out[law.name] = row
        print(
            f"  {law.name:15s} J = {fmt(row['J'])}, TV(u) = {fmt(row['tv_u_per_s'])}/s, "
            f"{fmt(row['switches_per_s'])} sign switches/s",
            flush=True,
        )
    return out


def run_delays(duration_s: float, delays_ms: Sequence[float]) -> dict[str, list[dict[str, Any]]]:
    """Part 2: every law at every added delay in the virtual mode (the laws at one delay share
    one bus schedule)."""
    from canflock.rig import scenario_file
    from canflock.studies.experiments.virtual import run_virtual

    out: dict[str, list[dict[str, Any]]] = {law.name: [] for law in LAWS}
    print(f"virtual: delays {' '.join(f'{d:g}' for d in delays_ms)} ms, {duration_s:g} s")
    for d_ms in delays_ms:
        for law in LAWS:
            rig = scenario_file.rig_from_dict(scenario_data(law, duration_s, d_ms / 1000.0), PRESET)
            r = run_virtual(rig)
            m = r.metrics
            row = {
                "delay_ms": d_ms,
                "J": m["J"],
                "t_conv_s": m["t_track_all_s"],
                "tv_u_per_s": mean_or_none(m["chattering_per_s"]),
                "diverged_at_s": m["diverged_at_s"],
                "safe_stops": r.safe_stops,
                "frames_lost": r.frames_lost,
                "frames_rejected": r.frames_rejected,
                "bus_load": r.bus_load,
            }
            out[law.name].append(row)
            print(f"  {d_ms:4g} ms {law.name:15s} J = {fmt(row['J'])}", flush=True)
    return out


# --- the report ------------------------------------------------------------------------------


def fmt(x: float | None, digits: int = 4) -> str:
    """A number for a table (None: inf or not a number)."""
    return "-" if x is None else f"{x:.{digits}g}"


def fmt_time(x: float | None) -> str:
    return "never" if x is None else f"{x:.3f}"


def table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def laws_md(laws: dict[str, dict[str, Any]]) -> str:
    rows = []
    for info in laws.values():
        gains = ", ".join(f"{k} = {_gain(v)}" for k, v in info["gains"].items() if v is not None)
        rows.append(
            [info["label"], f"`{info['kind']}`", info["topology"], gains, info["gains_from"]]
        )
    return table(["law", "kind", "topology", "gains", "where the gains come from"], rows)


def _gain(v: object) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    return f"{v:g}" if isinstance(v, int | float) else str(v)


def lockstep_md(lock: dict[str, dict[str, Any]], bands: Sequence[str]) -> str:
    header = [
        "law",
        "J",
        *(f"conv. {b} rad (s)" for b in bands),
        "TV(u) per s",
        "sign switches of u per s",
        "p99 abs Δu",
    ]
    rows = [
        [
            LABELS[name],
            fmt(r["J"]),
            *(fmt_time(r["t_conv_s"][b]) for b in bands),
            fmt(r["tv_u_per_s"]),
            fmt(r["switches_per_s"]),
            fmt(r["jump_p99"], 3),
        ]
        for name, r in lock.items()
    ]
    return table(header, rows)


def delays_md(sweep: dict[str, list[dict[str, Any]]], delays_ms: Sequence[float]) -> str:
    header = ["law", *(f"J at {d:g} ms" for d in delays_ms)]
    rows = [[LABELS[name], *(fmt(r["J"]) for r in runs)] for name, runs in sweep.items()]
    return table(header, rows)


def _ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None or b == 0.0 else a / b


def findings(
    lock: dict[str, dict[str, Any]], sweep: dict[str, list[dict[str, Any]]], duration_s: float
) -> list[str]:
    """Plain sentences, each computed from the numbers."""
    out = []
    finite = {k: r["J"] for k, r in lock.items() if r["J"] is not None}
    if finite:
        best, worst = min(finite, key=finite.__getitem__), max(finite, key=finite.__getitem__)
        band = min(next(iter(lock.values()))["t_conv_s"], key=float)
        conv = {k: r["t_conv_s"][band] for k, r in lock.items() if r["t_conv_s"][band] is not None}
        text = (
            f"In the lockstep simulator {LABELS[best]} has the lowest J ({fmt(finite[best])}) "
            f"and {LABELS[worst]} the highest ({fmt(finite[worst])})"
        )
        if conv:
            fastest = min(conv, key=conv.__getitem__)
            text += f"; {LABELS[fastest]} is the first inside {band} rad ({conv[fastest]:.3f} s)"
        never = [LABELS[k] for k in lock if k not in conv]
        if never:
            verb = "stays" if len(never) == 1 else "stay"
            text += f"; {' and '.join(never)} never {verb} inside {band} rad in {duration_s:g} s"
        out.append(text + ".")
    st, smc = lock["super_twisting"], lock["apf_smc"]
    rs, rm = st["switches_per_s"], smc["switches_per_s"]
    if rs is not None and rm is not None:
        verdict = "fewer" if rs < rm else "not fewer"
        out.append(
            f"Super-twisting's u switches sign (crosses its median) {rs:.0f} times per second "
            f"against {rm:.0f} for APF + SMC ({verdict}); its total variation is "
            f"{fmt(st['tv_u_per_s'])}/s against {fmt(smc['tv_u_per_s'])}/s, and its "
            f"typical largest step (p99 abs Δu) {fmt(st['jump_p99'], 3)} against "
            f"{fmt(smc['jump_p99'], 3)}."
        )
    r = _ratio(st["J"], smc["J"])
    if r is not None:
        costs = "costs" if r > 1.0 else "does not cost"
        out.append(
            f"The smoother u {costs} accuracy here: super-twisting's J is {r:.2f} times "
            f"APF + SMC's "
            f"(consensus: {fmt(_ratio(lock['consensus']['J'], smc['J']), 3)} times, APF: "
            f"{fmt(_ratio(lock['apf']['J'], smc['J']), 3)} times)."
        )
    first = {k: v[0] for k, v in sweep.items()}
    last = {k: v[-1] for k, v in sweep.items()}
    d0, d1 = first["apf"]["delay_ms"], last["apf"]["delay_ms"]
    growth = {k: _ratio(last[k]["J"], first[k]["J"]) for k in sweep}
    growth_f = {k: g for k, g in growth.items() if g is not None}
    if d1 > d0 and growth_f:
        most, least = (
            max(growth_f, key=growth_f.__getitem__),
            min(growth_f, key=growth_f.__getitem__),
        )
        up = sum(1 for g in growth_f.values() if g >= 1.0)
        out.append(
            f"From {d0:g} to {d1:g} ms of added delay J grows most for {LABELS[most]} "
            f"(x{growth_f[most]:.3f}) and least for {LABELS[least]} (x{growth_f[least]:.3f}); "
            f"{up} of the {len(growth_f)} laws have a J at {d1:g} ms at least that at {d0:g} ms."
        )
    bad = [
        f"{LABELS[k]} at {r['delay_ms']:g} ms"
        for k, runs in sweep.items()
        for r in runs
        if r["diverged_at_s"] is not None or r["safe_stops"] or r["J"] is None
    ]
    bad += [f"{LABELS[k]} in lockstep" for k, r in lock.items() if r["diverged_at_s"] is not None]
    if bad:
        out.append(f"Runs that diverged or entered a safe stop: {', '.join(bad)}.")
    else:
        out.append("No run diverged and no follower entered its safe stop.")
    return out


REPORT = """\
# APF, APF + SMC, super-twisting and consensus on set A

Written by `canflock-laws-compare {args}` in {elapsed:.0f} s. Preset `{preset}` (Experiment 2,
reading b1: {n} followers at {hz:g} Hz), {duration:g} s per run.

## The laws

{laws}

## Lockstep simulator

{lockstep}

J = {weight:g} times the integral of the sum of abs E_i over the run (sync reading
"{reading}"); conv.: the time from which every follower's tracking error stays inside the
band ("never": not by the end); TV(u) per s: sum of abs Δu over the run / its duration, the
mean over followers; sign switches: crossings of u through its median after the first
{skip:g} s, per second, the mean over followers; p99 abs Δu: how large those steps are.

## Added bus delay, virtual mode

{delays}

A fixed delay added to every frame for every receiver (`bus.faults.delay`, kind fixed), the
node classes' frames on the bus model in virtual time (`canflock experiment`'s virtual mode);
one run per point (a fixed delay draws nothing).

![J against the delay](j_vs_delay.png)

## Findings

{findings}
"""


def plot(sweep: dict[str, list[dict[str, Any]]], path: Path) -> None:
    """J against the delay, one line per law (Agg, no pyplot)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.2, 4.0), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for name, runs in sweep.items():
        d = [r["delay_ms"] for r in runs]
        J = [math.nan if r["J"] is None else r["J"] for r in runs]
        ax.plot(d, J, marker="o", label=LABELS[name])
    ax.set_yscale("log")
    ax.set_xlabel("added delay per frame (ms)")
    ax.set_ylabel("J")
    ax.set_title(f"{PRESET}, virtual mode: J against the bus delay")
    ax.grid(True, which="both", alpha=0.3)
    fig.legend(loc="outside right upper")
    fig.savefig(path, dpi=120)


def main(argv: Sequence[str] | None = None) -> int:
    opts = options(argv)
    from canflock.rig import scenario_file

    start = time.monotonic()
    try:
        duration = opts.duration_s if opts.duration_s is not None else preset_duration_s()
        laws = {law.name: law_table(law, duration) for law in LAWS}
        lock = run_lockstep(duration)
        sweep = run_delays(duration, opts.delays_ms)
        s = scenario_file.load(PRESET)
    except scenario_file.ScenarioFileError as exc:
        print(f"canflock-laws-compare: error: {exc}", file=sys.stderr)
        return 2
    elapsed = time.monotonic() - start
    opts.out.mkdir(parents=True, exist_ok=True)
    args = " ".join(sys.argv[1:] if argv is None else argv)
    any_lock = next(iter(lock.values()))
    bands = list(any_lock["t_conv_s"])
    facts = findings(lock, sweep, duration)
    data = {
        "preset": PRESET,
        "args": args,
        "duration_s": duration,
        "delays_ms": list(opts.delays_ms),
        "sign_switch_skip_s": skip_s(duration),
        "elapsed_s": elapsed,
        "laws": laws,
        "lockstep": lock,
        "delay_sweep": sweep,
        "findings": facts,
    }
    (opts.out / "compare.json").write_text(json.dumps(data, indent=2) + "\n")
    plot(sweep, opts.out / "j_vs_delay.png")
    report = REPORT.format(
        args=args,
        elapsed=elapsed,
        preset=PRESET,
        n=s.n,
        hz=s.rates.control_hz,
        duration=duration,
        laws=laws_md(laws),
        lockstep=lockstep_md(lock, bands),
        weight=any_lock["weight"],
        reading=any_lock["sync_reading"],
        skip=skip_s(duration),
        delays=delays_md(sweep, opts.delays_ms),
        findings="\n".join(f"- {f}" for f in facts),
    )
    path = opts.out / "compare.md"
    path.write_text(report)
    print(f"report: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
