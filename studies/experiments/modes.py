"""The modes of ``canflock experiment``: how one run of one point is made.

A mode is a function ``RunRequest -> PointResult`` (``canflock.studies.experiments.point``):
``virtual`` (the bus model in virtual time with the network lockstep, ``nodes.netsim``),
``realtime`` (the multi-process demo on the simulated bus) and ``vcan`` (the demo on
SocketCAN vcan0). The measured modes turn the demo's run folder into the same record.
"""

from __future__ import annotations

import math
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from canflock.rig.rig import Rig
from canflock.studies.experiments.point import PointResult

NO_VCAN = (
    "no SocketCAN vcan0 here: run the sweep in the VM: "
    "canflock vcan-vm --rwdir OUT -- canflock experiment SWEEP --out OUT"
)


class RunFailed(Exception):
    """A run that ran and failed; its row records why."""


class ModeUnavailable(Exception):
    """A mode this machine cannot run (nothing ran; exit code 2)."""


@dataclass(frozen=True)
class RunRequest:
    """One run: the point's id and label, mode, repetition and its seed, the rig and its data at
    that seed, a folder of its own (measured modes: the demo's run folder) and, for repetition
    0 with rrd asked for, where its recording goes."""

    point: str
    label: str
    mode: str
    rep: int
    seed: int
    rig: Rig
    data: dict[str, Any]
    run_dir: Path
    rrd: Path | None = None


Mode = Callable[[RunRequest], PointResult]


# --- the modes ---------------------------------------------------------------------------------


def virtual_mode(req: RunRequest) -> PointResult:
    """The bus model in virtual time with the network lockstep (``nodes.netsim``)."""
    from canflock.studies.experiments.virtual import run_virtual

    return run_virtual(req.rig, req.seed)


def realtime_mode(req: RunRequest) -> PointResult:
    """The multi-process demo on the simulated bus."""
    return _demo(req, None)


def vcan_mode(req: RunRequest) -> PointResult:
    """The multi-process demo on SocketCAN vcan0."""
    check_vcan()
    return _demo(req, "socketcan:vcan0")


MODE_FUNCTIONS: dict[str, Mode] = {
    "virtual": virtual_mode,
    "realtime": realtime_mode,
    "vcan": vcan_mode,
}


def check_vcan() -> None:
    """ModeUnavailable unless SocketCAN and an up vcan0 are here."""
    from canflock.sim_bus.vcan import interface_is_up, socketcan_available

    if not (socketcan_available() and interface_is_up("vcan0")):
        raise ModeUnavailable(NO_VCAN)


def _demo(req: RunRequest, bus_url: str | None) -> PointResult:
    from canflock.nodes.demo import run_demo

    if req.run_dir.exists():  # left by an interrupted attempt
        shutil.rmtree(req.run_dir)
    # zenoh for a recording, and for the gateways of a gateway hop
    zenoh = req.rrd is not None or req.rig.network.gateway_hop
    res = run_demo(req.rig, req.data, req.run_dir, bus_url, None, zenoh=zenoh)
    s = res.summary
    if res.exit_code != 0 or not s or not s.get("metrics"):
        why = [f"{k}: {v}" for k, v in res.dead.items()]
        why += [f"missed the start: {', '.join(res.missed_start)}"] if res.missed_start else []
        raise RunFailed(f"{'; '.join(why) or 'no metrics'} (see {req.run_dir / 'logs'})")
    return measured_result(req.mode, req.run_dir, req.rig, s)


def measured_result(mode: str, run: Path, rig: Rig, summary: dict[str, Any]) -> PointResult:
    """A demo run folder and its summary as a PointResult: per-frame reference latency joined
    by counter (``summary.join_latency``); loop lateness only as each node's percentiles
    (``extra["loop_lateness"]``): the nodes keep no per-tick lateness, so loop_lateness_s is
    None."""
    from canflock.nodes.samples import read_samples
    from canflock.nodes.summary import join_latency

    nodes = run / "nodes"
    leader = read_samples(nodes, "leader") or {}
    latency: dict[int, np.ndarray] = {}
    lateness: dict[int, dict[str, float | None]] = {}
    safe = rejected = lost_rx = 0
    overruns = [
        float(st["loop"]["overrun_share"])
        for st in summary["nodes"].values()
        if st and st.get("loop") and st["loop"].get("overrun_share") is not None
    ]
    for i in range(1, rig.scenario.n + 1):
        arrays = read_samples(nodes, f"motor-{i}")
        if arrays is not None and leader:
            latency[i] = join_latency(leader, arrays)
        st = summary["nodes"].get(f"motor-{i}") or {}
        loop = st.get("loop") or {}
        lateness[i] = {q: loop.get(f"lateness_{q}_s") for q in ("p50", "p99", "max")}
        safe += int(st.get("safe_stops", 0))
        frames = st.get("frames") or {}
        rejected += sum(frames.get("rejected", {}).values())
        lost_rx += int(frames.get("lost", 0))
    bus = summary.get("bus")
    m = summary["metrics"]
    return PointResult(
        mode=mode,
        metrics=m["demo"],
        reference_latency_s=latency,
        loop_lateness_s=None,
        bus_load=float(bus["load"]) if bus else math.nan,
        frames_lost=int(bus["lost_frames"]) if bus else lost_rx,
        frames_rejected=rejected,
        safe_stops=safe,
        run_dir=run,
        extra={
            "J_lockstep": m["lockstep"]["J"],
            "J_ratio": m["J_ratio"],
            "frames_lost_seen_by_followers": lost_rx,
            "overrun_share_max": max(overruns, default=None),
            "loop_lateness": lateness,
        },
    )
