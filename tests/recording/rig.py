"""A recording written in-process: the rig's recorder fed with ``ingest`` (no zenoh), every
key of ``canflock.protocol.telemetry.SCHEMA`` at every tick, with values known in closed form.

Also runnable as a program that records and then kills itself with SIGKILL (a recording cut
short with no footer): ``python -m tests.recording.rig OUT.rrd TICKS``.
"""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path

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


def bus_time(k: int) -> float:
    return T0 + k * DT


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


def record(
    path: Path, ticks: int, *, write_footer: bool = True, close: bool = True
) -> rec_mod.Recorder:
    """Record ``ticks`` ticks of every key into ``path`` (flushing every 40); closed unless
    told not to (then the caller has the recorder, its rows sent and flushed to the file)."""
    r = rec_mod.Recorder(
        RIG, N, layout.reading_names(READING, N), None, path, None, write_footer=write_footer
    )
    prefix = f"canflock/{RIG}/"
    for k in range(ticks):
        for channel in telemetry.SCHEMA:
            shape = channel.dims(N, M)
            keys = channel.keys(N) if channel.per_follower else [channel.key]
            for i, key in enumerate(keys, start=1):
                payload = telemetry.encode(
                    channel.kind, k, bus_time(k), values(channel.kind, k, i, shape)
                )
                assert r.ingest(prefix + key, payload), key
        if k % 40 == 39:
            r.flush()
    if close:
        r.close()
    else:
        r.flush()
        r.sync()
    return r


def main(argv: list[str]) -> None:
    """Record, make sure the rows are in the file, then die by SIGKILL (no footer)."""
    record(Path(argv[0]), int(argv[1]), close=False)
    os.kill(os.getpid(), signal.SIGKILL)


if __name__ == "__main__":
    main(sys.argv[1:])
