"""The points of a sweep (``canflock.rig.sweep``): overrides, rig and bus bound each.

``plan(sweep)`` expands the axes (cartesian product, or paired with ``zip``), applies the
fixed ``[set]`` overrides and each axis's share of a point to the base scenario
(``scenario_file.apply_overrides``, ``scale_followers``), builds the point's ``Rig`` and bounds
its frames' response times (``canflock.sim_bus.analysis``), so that every error is found
before the first run.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import math
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

from canflock.protocol import ids
from canflock.rig import scenario_file
from canflock.rig.rig import Rig
from canflock.rig.sweep import (
    FORMAT,
    SINGLE_KEY,
    Sweep,
    SweepError,
    digest,
    load_sweep,
    shown,
    toml_literal,
)
from canflock.sim_bus.analysis import FrameSpec, analyze
from canflock.sim_bus.config import Delay, Faults, Stuffing
from canflock.sim_bus.timing import frame_bits

Z99 = 2.3263478740408408  # the standard normal's 99th percentile


@dataclass(frozen=True)
class Bound:
    """The response-time analysis of a point's frame set (Davis et al. 2007; s).

    reference_s: worst-case response time R of the Reference frame; state_s: the largest R of
    the State (or StateFD) frames; utilization: of the frame set and interference;
    delay_q99_s: the 99th percentile of the configured added delay (inf: no bound). The
    analysis has no error frames and no loss: a point with error frames may exceed it.
    """

    reference_s: float
    state_s: float
    utilization: float
    schedulable: bool
    delay_q99_s: float

    @property
    def limit_s(self) -> float:
        """What a measured reference latency p99 may reach: R_reference + the delay's p99."""
        return self.reference_s + self.delay_q99_s

    def as_dict(self) -> dict[str, Any]:
        """Plain values with limit_s (inf as None)."""
        return finite({**dataclasses.asdict(self), "limit_s": self.limit_s})


@dataclass(frozen=True)
class Point:
    """One point: its axis values, overrides and rig (at the sweep's base seed)."""

    id: str
    index: int
    axes: dict[str, Any]
    overrides: dict[str, Any]
    followers: int | None
    data: dict[str, Any]
    rig: Rig
    bound: Bound
    skipped: str | None = None

    @property
    def label(self) -> str:
        return " ".join(f"{k}={shown(v)}" for k, v in self.axes.items()) or "base"

    def run_data(self, seed: int) -> dict[str, Any]:
        """The resolved scenario data of one repetition (seed in bus.faults and scenario)."""
        data = copy.deepcopy(self.data)
        data.setdefault("bus", {}).setdefault("faults", {})["seed"] = seed
        data.setdefault("scenario", {})["seed"] = seed
        return data


@dataclass(frozen=True)
class Plan:
    """A sweep and its points, ready to run."""

    sweep: Sweep
    points: tuple[Point, ...]

    def runs(self) -> Iterator[tuple[Point, str, int]]:
        """(point, mode, repetition) of every run, modes outermost, skipped points left out."""
        for mode in self.sweep.modes:
            for p in self.points:
                if p.skipped is None:
                    for rep in range(self.sweep.repetitions):
                        yield p, mode, rep

    def subset(self, keep: Callable[[Point], bool]) -> Plan:
        """The plan with the points ``keep`` accepts."""
        return Plan(self.sweep, tuple(p for p in self.points if keep(p)))

    def to_json(self) -> dict[str, Any]:
        """plan.json: what ``canflock experiment report`` needs beside results.jsonl."""
        s = self.sweep
        return {
            "format": FORMAT,
            "name": s.name,
            "description": s.description,
            "source": s.source,
            "base": s.base,
            "hash": s.hash,
            "modes": list(s.modes),
            "repetitions": s.repetitions,
            "seed": s.seed,
            "duration_s": s.duration_s,
            "axes": [
                {"label": a.label, "kind": a.kind, "key": a.key, "values": list(a.values)}
                for a in s.axes
            ],
            "points": [
                {
                    "id": p.id,
                    "label": p.label,
                    "axes": p.axes,
                    "followers": p.rig.scenario.n,
                    "skipped": p.skipped,
                    "bound": p.bound.as_dict(),
                }
                for p in self.points
            ],
        }


def finite(d: dict[str, Any]) -> dict[str, Any]:
    """inf and nan as None (JSON)."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


def plan(sweep: Sweep) -> Plan:
    """Every point of the sweep with its rig and bound; raises SweepError for the first point
    that cannot be built, naming the axis (or [set] key) that made it so."""
    indices = [range(len(a.values)) for a in sweep.axes]
    combos = list(zip(*indices, strict=True)) if sweep.zip else list(itertools.product(*indices))
    if not sweep.axes:
        combos = [()]
    points = [_point(sweep, k, combo) for k, combo in enumerate(combos)]
    seen: dict[str, Point] = {}
    for p in points:
        if p.id in seen:
            raise SweepError(
                sweep.source, "axis", f"points {seen[p.id].label!r} and {p.label!r} are the same"
            )
        seen[p.id] = p
    return Plan(sweep, tuple(points))


def load_plan(
    source: str, *, modes: tuple[str, ...] | None = None, repetitions: int | None = None
) -> Plan:
    """``plan(load_sweep(...))``."""
    return plan(load_sweep(source, modes=modes, repetitions=repetitions))


def _point(sweep: Sweep, index: int, combo: tuple[int, ...]) -> Point:
    overrides: dict[str, Any] = {}
    origin: dict[str, str] = {}  # override key -> where it comes from (for errors)

    def put(key: str, value: Any, where: str) -> None:
        overrides.pop(key, None)
        overrides[key] = value
        origin[key] = where

    for key, value in sweep.fixed:
        put(key, value, "[set]")
    followers = None
    axes: dict[str, Any] = {}
    delay: dict[str, Any] = {}  # d, w, dist and where they come from
    for axis, k in zip(sweep.axes, combo, strict=True):
        v = axis.values[k]
        axes[axis.label] = v
        w = axis.origin
        if axis.kind == "key":
            assert axis.key is not None
            put(axis.key, v, w)
        elif axis.kind in SINGLE_KEY:
            put(SINGLE_KEY[axis.kind], v, w)
        elif axis.kind in ("controller", "set"):
            for key, value in axis.sets[k]:
                put(key, value, w)
        elif axis.kind == "followers":
            followers = v
            origin["motors"] = origin["initial"] = w
        elif axis.kind == "layout":
            put("network.layout", v, w)
            put("bus.fd", v == "fd", w)
        elif axis.kind == "interference":
            spec = {"name": "interference", "arbitration_id": axis.params["id"], "share": v}
            spec["dlc"] = axis.params.get("dlc", 8)
            put("bus.faults.interference", [spec] if v > 0 else [], w)
        elif axis.kind == "delay":
            delay.update(d=v, where=w)
            delay.setdefault("w", axis.params.get("jitter_s"))
            delay.setdefault("dist", axis.params.get("jitter"))
        elif axis.kind == "jitter":
            delay.update(w=v, dist=axis.params.get("distribution", "uniform"), where=w)
            delay.setdefault("d", axis.params.get("delay_s"))
    if delay:
        table = delay_table(delay.get("d") or 0.0, delay.get("w") or 0.0, delay.get("dist"))
        put("bus.faults.delay", table, delay["where"])
    if sweep.duration_s is not None:
        put("scenario.duration_s", sweep.duration_s, "duration_s")
    ident = digest({"overrides": sorted(overrides.items()), "followers": followers}, 10)
    data, rig = _build(sweep, overrides, followers, origin)
    try:
        bound = bound_of(rig)
    except ValueError as exc:  # e.g. interference on an identifier of the rig
        src = _blame("bus.faults.interference", origin) or f"base {sweep.base!r}"
        raise SweepError(sweep.source, src, str(exc)) from None
    skipped = None
    if sweep.max_utilization is not None and bound.utilization > sweep.max_utilization:
        skipped = f"modelled utilization {bound.utilization:.2f} > {sweep.max_utilization:g}"
    if "vcan" in sweep.modes and rig.bus.faults != Faults(seed=rig.bus.faults.seed):
        raise SweepError(
            sweep.source,
            "mode vcan",
            f"point {' '.join(f'{a}={shown(v)}' for a, v in axes.items())} sets bus.faults, "
            "which real SocketCAN does not model (use realtime for the simulated bus)",
        )
    return Point(ident, index, axes, overrides, followers, data, rig, bound, skipped)


def delay_table(d: float, w: float, dist: str | None) -> dict[str, Any]:
    """bus.faults.delay of a fixed delay d and a jitter w (s; see the module docstring)."""
    if w == 0:
        return {"kind": "fixed", "value_s": float(d)} if d > 0 else {"kind": "none"}
    if dist == "normal":
        return {"kind": "normal", "mean_s": float(d), "std_s": float(w)}
    return {"kind": "uniform", "low_s": float(d), "high_s": float(d + w)}


def _blame(key: str, origin: Mapping[str, str]) -> str | None:
    """Where the scenario key ``key`` came from: the override that is it, holds it or is
    inside it (None: from the base scenario)."""
    parts = key.split(".") if key else []
    for n in range(len(parts), 0, -1):
        head = ".".join(parts[:n])
        if head in origin:
            return origin[head]
    for k, src in origin.items():
        if key and k.startswith(key + "."):
            return src
    return None


def _build(
    sweep: Sweep, overrides: Mapping[str, Any], followers: int | None, origin: Mapping[str, str]
) -> tuple[dict[str, Any], Rig]:
    texts = [f"{k}={toml_literal(v)}" for k, v in overrides.items()]
    try:
        data = scenario_file.apply_overrides(sweep.base_data, texts)
        if followers is not None:
            data = scenario_file.scale_followers(data, followers)
        data.setdefault("bus", {}).setdefault("faults", {})["seed"] = sweep.seed
        data.setdefault("scenario", {})["seed"] = sweep.seed
        return data, scenario_file.rig_from_dict(data, sweep.base_label)
    except scenario_file.ScenarioFileError as exc:
        src = _blame(exc.key, origin)
        if src is None:
            raise SweepError(sweep.source, f"base {sweep.base!r}", str(exc)) from None
        raise SweepError(sweep.source, f"{src} key {exc.key!r}", exc.reason) from None


# --- the bus analysis --------------------------------------------------------------------------


def delay_q99(delay: Delay) -> float:
    """The 99th percentile of an added delay (s)."""
    if delay.kind == "fixed":
        return delay.value_s
    if delay.kind == "uniform":
        return delay.low_s + 0.99 * (delay.high_s - delay.low_s)
    if delay.kind == "normal":
        return max(0.0, delay.mean_s + Z99 * delay.std_s)
    if delay.kind == "histogram":
        total = sum(delay.weights)
        acc = 0.0
        for a, b, wt in zip(delay.edges_s, delay.edges_s[1:], delay.weights, strict=False):
            if wt > 0 and acc + wt >= 0.99 * total:
                return a + (b - a) * (0.99 * total - acc) / wt
            acc += wt
        return delay.edges_s[-1]
    return 0.0


def bound_of(rig: Rig) -> Bound:
    """The response-time bounds of the rig's frames and its interference (worst-case stuffing
    unless the bus says none)."""
    bus = rig.bus
    stuffing: Stuffing = "none" if bus.stuffing == "none" else "worst"
    frames = rig.frame_set()
    for k, spec in enumerate(bus.faults.interference):
        period = spec.period_s
        if period is None:
            assert spec.share is not None
            period = frame_bits(spec.dlc, stuffing=stuffing) / bus.bitrate / spec.share
        frames.append(FrameSpec(f"{spec.name}[{k}]", spec.arbitration_id, spec.dlc, period))
    result = analyze(
        frames, bus.bitrate, data_bitrate=bus.data_bitrate if bus.fd else None, stuffing=stuffing
    )
    n = rig.scenario.n
    fd = rig.network.layout == "fd"
    states = {ids.state_fd_id(i) if fd else ids.state_id(i) for i in range(1, n + 1)}
    ours = {f.arbitration_id for f in rig.frame_set()}
    ref, state = math.inf, 0.0
    for f in result.frames:
        if f.spec.arbitration_id not in ours:  # interference
            continue
        if f.spec.arbitration_id == ids.REFERENCE_ID:
            ref = f.R_s
        elif f.spec.arbitration_id in states:
            state = max(state, f.R_s)
    return Bound(ref, state, result.utilization, result.schedulable, delay_q99(bus.faults.delay))
