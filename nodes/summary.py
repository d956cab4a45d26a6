"""The summary of a demo run, from the files its nodes left in the run folder.

Every node writes ``nodes/<name>.json`` (statistics) and ``nodes/<name>.npz`` (samples) when it
stops. From them: the synchronization metrics of the control core on the followers' sampled
angles (J, convergence, chattering), the reference latency of every frame (the leader's send
time joined with each follower's receive time by sequence number), loop lateness, frames
lost and rejected, and the bus's own statistics; beside them the lockstep simulator's J for
the same scenario and horizon.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from canflock.control.metrics import summarize
from canflock.control.simulate import simulate
from canflock.rig.rig import Rig


def _load(folder: Path, name: str) -> tuple[dict[str, Any] | None, dict[str, np.ndarray] | None]:
    js, npz = folder / f"{name}.json", folder / f"{name}.npz"
    stats = json.loads(js.read_text()) if js.exists() else None
    arrays = dict(np.load(npz)) if npz.exists() else None
    return stats, arrays


def join_latency(leader: dict[str, np.ndarray], rx: dict[str, np.ndarray]) -> np.ndarray:
    """Per received reference frame: receive time - the leader's send time of that frame.

    Frames carry an 8-bit counter: a frame received at time r with counter c is the leader's
    latest frame with counter c sent at or before r.
    """
    sent, counters = leader["ref_sent_at"], leader["ref_counter"].astype(np.int64)
    rc, rt = rx["rx_counter"].astype(np.int64), rx["rx_rx_timestamp"]
    out = np.full(rt.size, np.nan)
    for c in np.unique(rc):
        times = sent[counters == c]  # in send order, increasing
        sel = np.flatnonzero(rc == c)
        k = np.searchsorted(times, rt[sel], side="right") - 1
        ok = k >= 0
        out[sel[ok]] = rt[sel[ok]] - times[k[ok]]
    return out[np.isfinite(out)]


def _hold(t: np.ndarray, ts: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Zero-order hold of samples (ts, v) at times t: the control held between ticks."""
    k = np.clip(np.searchsorted(ts, t + 1e-9, side="right") - 1, 0, v.size - 1)
    return v[k]


def _pct(x: np.ndarray) -> dict[str, float | None]:
    if x.size == 0:
        return {"p50": None, "p99": None, "max": None, "n": 0}
    return {
        "p50": float(np.percentile(x, 50)),
        "p99": float(np.percentile(x, 99)),
        "max": float(np.max(x)),
        "n": int(x.size),
    }


def on_one_grid(
    dt: float, leader: Mapping[str, np.ndarray], motors: Sequence[Mapping[str, np.ndarray]]
) -> tuple[np.ndarray, np.ndarray]:
    """(t, theta) of a run's leader and motors on one grid of step dt up to the end of the
    shortest motor series: nodes skip the ticks they miss, so by time, not index; theta row 0
    the leader's reference."""
    end = min(float(a["sample_t"][-1]) for a in motors)
    t = np.arange(round(end / dt) + 1) * dt
    theta = np.empty((len(motors) + 1, t.size))
    theta[0] = np.interp(t, leader["ref_t"], leader["ref_theta"])
    for i, a in enumerate(motors):
        theta[i + 1] = np.interp(t, a["sample_t"], a["sample_theta"])
    return t, theta


def summarize_run(run: Path, rig: Rig, dead: dict[str, str], duration_s: float) -> dict[str, Any]:
    """The summary of the run folder ``run`` (see the module docstring)."""
    nodes = run / "nodes"
    s = rig.scenario
    leader_stats, leader = _load(nodes, "leader")
    motors = [_load(nodes, f"motor-{i}") for i in range(1, s.n + 1)]
    bus = json.loads((run / "bus.json").read_text()) if (run / "bus.json").exists() else None
    out: dict[str, Any] = {
        "scenario": s.name,
        "followers": s.n,
        "dead": dead,
        "duration_s": duration_s,
    }
    have = [a for _, a in motors if a is not None and a["sample_t"].size]
    metrics = None
    if leader is not None and len(have) == s.n and leader["ref_t"].size:
        t, theta = on_one_grid(s.dt, leader, have)
        u = np.vstack([_hold(t, a["sample_t"], a["sample_u"]) for a in have])
        horizon = min(float(t[-1]), s.metrics.horizon_s or math.inf)
        cfg = replace(s.metrics, horizon_s=horizon)
        m = summarize(t, theta, u, cfg)
        lock = simulate(s.replace(duration_s=max(horizon, s.dt), metrics=cfg)).summary()
        metrics = {
            "demo": m.as_dict(),
            "lockstep": lock.as_dict(),
            "J_ratio": m.J / lock.J if lock.J > 0 else None,
        }
    out["metrics"] = metrics
    latency: dict[str, Any] = {}
    for i, (_st, arrays) in enumerate(motors, start=1):
        if arrays is None or leader is None:
            continue
        lat = join_latency(leader, arrays)
        age = arrays["sample_ref_age"][np.isfinite(arrays["sample_ref_age"])]
        latency[f"motor-{i}"] = {"reference": _pct(lat), "age_at_use": _pct(age)}
    out["latency_s"] = latency
    out["nodes"] = {
        "leader": leader_stats,
        **{f"motor-{i}": st for i, (st, _) in enumerate(motors, start=1)},
    }
    out["bus"] = bus["bus"] if bus else None
    return out
