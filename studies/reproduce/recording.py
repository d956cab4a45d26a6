"""A lockstep run as the rig's rerun recording: the entities ``canflock record`` writes live.

``record_trajectory`` replays a ``canflock.control.simulate.Trajectory`` through the bridge's
own state (``canflock.nodes.bridge.SyncState``: D, E = (A o D) 1, the sync and tracking errors,
the running J) and hands each tick's payloads (``canflock.protocol.telemetry``) to the recorder
(``canflock.nodes.recorder.Recorder``), so the .rrd has the entities, names, layout and colour
scale of a live ``demo.rrd``. What differs from a live run:

- the bus time is the simulation's time (t = 0 at the start command, shown by the viewer as
  seconds after the epoch) and every sample of tick k carries seq k;
- each follower's state is exact at the tick (its age is 0) and u_i is the control held from
  that instant (the lockstep simulator's zero-order hold);
- there is no bus: no ``bus/stats`` samples, so the bus load and reference age views are empty.

The trajectory is decimated to ``rate_hz`` (the bridge's default 100 Hz), its last instant
always included; the running J is therefore the bridge's right-rectangle sum at that rate, not
the trapezoid at the control rate of ``canflock.control.metrics.cost_J``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from canflock.control.simulate import Trajectory
from canflock.nodes.bridge import SyncState
from canflock.nodes.recorder import Recorder
from canflock.protocol.telemetry import encode
from canflock.recording.layout import reading_names
from canflock.rig.rig import Rig


def sample_indices(t: np.ndarray, rate_hz: float) -> np.ndarray:
    """Indices of the control grid ``t`` (uniform) kept at about ``rate_hz``: every k-th
    instant, k = round(control rate / rate_hz) >= 1, and the last one."""
    if not rate_hz > 0:
        raise ValueError(f"rate_hz must be positive (got {rate_hz})")
    if t.size < 2:
        return np.arange(t.size)
    step = max(1, round(1.0 / ((t[1] - t[0]) * rate_hz)))
    idx = np.arange(0, t.size, step)
    return idx if idx[-1] == t.size - 1 else np.append(idx, t.size - 1)


def record_trajectory(traj: Trajectory, rig_name: str, out: Path, rate_hz: float = 100.0) -> Path:
    """Write ``traj`` as the rig ``rig_name``'s recording to the .rrd file ``out``; ``out``.

    Raises ``canflock.nodes.recorder.RecorderSetupError`` if ``out`` cannot be written or the
    rig name is not a valid key part, ValueError if rate_hz is not positive.
    """
    s = traj.scenario
    n = s.n
    idx = sample_indices(traj.t, rate_hz)
    state = SyncState(Rig(s))
    state.t0 = float(traj.t[0])  # the lockstep run starts at its first instant
    recorder = Recorder(
        rig_name, n, reading_names(s.metrics.sync_reading, n), session=None, out=out, viewer=None
    )
    prefix = recorder.prefix  # canflock/<rig>/
    try:
        for seq, k in enumerate(idx):
            now = float(traj.t[k])
            for node in range(n + 1):
                state.update(node, float(traj.theta[node, k]), float(traj.omega[node, k]), now)
            state.u[:] = traj.u[:, k]
            for key, kind, array in state.samples(now):
                if not recorder.ingest(prefix + key, encode(kind, seq, now, array), arrival=now):
                    raise RuntimeError(f"the recorder dropped {key} at t = {now:g} s")
            if seq == 0:
                recorder.flush()  # counters at the start and the end: a line, as in a live view
    finally:
        recorder.close()
    return out
