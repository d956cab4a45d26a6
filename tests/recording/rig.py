"""A recording written in-process: the rig's recorder fed with ``ingest`` (no zenoh), every
key of ``canflock.protocol.telemetry.SCHEMA`` at every tick, with values known in closed form.

Also runnable as a program that records and then kills itself with SIGKILL (a recording cut
short with no footer): ``python -m tests.recording.rig OUT.rrd TICKS``; or, with a split
period, records parts until it is killed: ``python -m tests.recording.rig OUT.rrd 0 SPLIT_S``
(every 0.1 s of bus time one tick, a flush every 10 ticks; it prints ``part N`` as part N
begins).
"""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path
from typing import Any

import numpy as np

from canflock.nodes import recorder as rec_mod
from canflock.protocol import telemetry
from canflock.protocol.telemetry import Kind
from canflock.recording import layout

RIG = "test"
N = 4
READING = "stop"
M = len(layout.reading_names(READING, N))
T0 = 1_800_000_000.0  # bus time of tick 0 (epoch s)
DT = 0.01


def bus_time(k: int, dt: float = DT) -> float:
    return T0 + k * dt


def angles(k: int) -> np.ndarray:
    """theta_0..theta_n at tick k (rad): a sine each, 0.05 rad apart and breathing."""
    i = np.arange(N + 1)
    return np.sin(k / 30) + 0.05 * i * np.cos(k / 15)


def effort(k: int, i: int) -> float:
    return float(np.sin(k / 20 + i))


def values(kind: Kind, k: int, i: int, shape: tuple[int, ...]) -> np.ndarray:
    """What the fake rig publishes for ``kind`` at tick k (follower i for a motor's state)."""
    th = angles(k)
    if kind is Kind.LEADER:
        return np.array([th[0], 0.1])
    if kind is Kind.MOTOR:
        return np.array([th[i], 0.1, effort(k, i), 0.001])
    if kind is Kind.MATRIX:
        return th[:, None] - th[None, :]
    if kind is Kind.GRAPH:
        return th.copy()
    if kind is Kind.SYNC:
        return th[1 : M + 1] - th[2 : M + 2]
    if kind is Kind.TRACKING:
        return th[0] - th[1:]
    if kind is Kind.COST:
        return np.array([k * 1e-3, k * DT, 0.25])
    out = np.zeros(shape)
    if kind is Kind.BUS:
        out[0] = 0.3
        out[-N:] = 0.001 * np.arange(1, N + 1)
    return out


def keys() -> list[tuple[str, Kind, int, tuple[int, ...]]]:
    """(full key, kind, follower, shape) of every key the rig publishes, in SCHEMA order."""
    out = []
    for channel in telemetry.SCHEMA:
        shape = channel.dims(N, M)
        ks = channel.keys(N) if channel.per_follower else [channel.key]
        out += [(f"canflock/{RIG}/{key}", channel.kind, i, shape) for i, key in enumerate(ks, 1)]
    return out


def tick(r: rec_mod.Recorder, k: int, dt: float = DT) -> None:
    """Ingest tick k of every key (bus time T0 + k dt)."""
    for key, kind, i, shape in keys():
        payload = telemetry.encode(kind, k, bus_time(k, dt), values(kind, k, i, shape))
        assert r.ingest(key, payload), key


def recorder(path: Path, **kwargs: Any) -> rec_mod.Recorder:
    """The rig's recorder writing ``path`` (keyword arguments: the Recorder's)."""
    return rec_mod.Recorder(RIG, N, layout.reading_names(READING, N), None, path, None, **kwargs)


def record(
    path: Path,
    ticks: int,
    *,
    write_footer: bool = True,
    close: bool = True,
    dt: float = DT,
    every: int = 40,
    **kwargs: Any,
) -> rec_mod.Recorder:
    """Record ``ticks`` ticks of every key into ``path`` (flushing every ``every``; more
    keyword arguments: the Recorder's); closed unless told not to (then the caller has the
    recorder, its rows sent and flushed to the file)."""
    r = recorder(path, write_footer=write_footer, **kwargs)
    for k in range(ticks):
        tick(r, k, dt)
        if k % every == every - 1:
            r.flush()
    if close:
        r.close()
    else:
        r.flush()
        r.sync()
    return r


def main(argv: list[str]) -> None:
    """Record, make sure the rows are in the file, then die by SIGKILL (no footer); with a
    split period, record parts until killed from outside."""
    if len(argv) < 3:
        record(Path(argv[0]), int(argv[1]), close=False)
        os.kill(os.getpid(), signal.SIGKILL)
    r = recorder(Path(argv[0]), write_footer=False, split_s=float(argv[2]), chunk_s=1.0)
    k, parts = 0, 0
    while True:
        tick(r, k, 0.1)
        k += 1
        if k % 10 == 0:
            r.flush()
            if len(r.writer.parts) > parts:
                parts = len(r.writer.parts)
                print(f"part {parts - 1}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
