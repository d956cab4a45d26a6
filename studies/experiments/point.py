"""What one run of one sweep point measured, whatever the mode (``canflock experiment``).

The three modes fill the same record: ``virtual`` (the bus model in virtual time and the
network lockstep kernel, ``canflock.studies.experiments.virtual.run_virtual``), ``realtime`` (the
multi-process demo on the simulated bus) and ``vcan`` (the demo on real SocketCAN).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from canflock.control.simulate import Trajectory


@dataclass
class PointResult:
    """One run of one point.

    mode: "virtual", "realtime" or "vcan"; metrics: the run's ``Summary.as_dict()`` (J,
    J_by_reading, t_track_s, t_track_all_s, t_sync_s, steady_state_error_rad, max_error_rad,
    diverged_at_s, ...); reference_latency_s: follower -> the latency of every reference frame
    it received (leader send or release -> receipt, s); loop_lateness_s: follower -> lateness of
    every control tick (s; measured modes only, None in virtual time); bus_load: fraction of
    the bit rate; frames_lost / frames_rejected: over the whole bus / all followers;
    safe_stops: follower transitions into the safe stop; trajectory: the run itself (virtual
    mode: for an optional .rrd); run_dir: the demo's run folder (measured modes: demo.rrd).
    """

    mode: str
    metrics: dict[str, Any]
    reference_latency_s: dict[int, np.ndarray]
    loop_lateness_s: dict[int, np.ndarray] | None
    bus_load: float
    frames_lost: int
    frames_rejected: int
    safe_stops: int
    trajectory: Trajectory | None = None
    run_dir: Path | None = None
    extra: dict[str, Any] = field(default_factory=dict)
