"""SummaryStream: the Summary of a run taken in pieces is summarize's of the whole run."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from canflock.control.metrics import MetricsConfig, Summary, SummaryStream, summarize


def _run(seed: int, T: int, n: int, nan_at: int | None = None) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.5e-3, 1.5e-3, T))
    ref = np.sin(t)
    decay = np.exp(-t / rng.uniform(0.05, 2.0))
    theta = np.vstack([ref] + [ref + rng.normal(0, 0.1) * decay + rng.normal(0, 1e-3, T)
                               for _ in range(n)])  # fmt: skip
    u = rng.normal(0, 1, (n, T))
    if nan_at is not None:
        theta[1, nan_at:] = np.nan
    return t, theta, u


def _same(a: Summary, b: Summary) -> None:
    da, db = a.as_dict(), b.as_dict()
    for key in da:
        x, y = da[key], db[key]
        if isinstance(x, dict):
            for k in x:
                np.testing.assert_allclose(
                    np.array(x[k], dtype=float), np.array(y[k], dtype=float), rtol=1e-10,
                    err_msg=f"{key}[{k}]",
                )  # fmt: skip
        elif isinstance(x, list | float) and x is not None:
            np.testing.assert_allclose(
                np.array(x, dtype=float), np.array(y, dtype=float), rtol=1e-10, err_msg=key
            )
        else:
            assert x == y, key


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    T=st.integers(2, 400),
    n=st.integers(2, 5),
    cuts=st.lists(st.integers(1, 399), max_size=6),
    horizon=st.one_of(st.none(), st.floats(0.01, 0.5)),
    reading=st.sampled_from(["stop", "wrap", "lead", "track"]),
    window=st.floats(0.001, 0.2),
)
def test_pieces_give_the_whole_runs_summary(
    seed: int, T: int, n: int, cuts: list[int], horizon: float | None, reading: str,
    window: float,
) -> None:  # fmt: skip
    t, theta, u = _run(seed, T, n)
    cfg = MetricsConfig(
        sync_reading=reading,  # type: ignore[arg-type]
        horizon_s=horizon, bands_rad=(0.01, 0.05, 0.2), steady_window_s=window,
    )  # fmt: skip
    stream = SummaryStream(cfg)
    edges = [0, *sorted(c for c in set(cuts) if c < T), T]
    for a, b in itertools.pairwise(edges):
        stream.add(t[a:b], theta[:, a:b], u[:, a:b])
    _same(stream.result(), summarize(t, theta, u, cfg))


def test_one_piece_is_exactly_summarize() -> None:
    t, theta, u = _run(3, 500, 4)
    cfg = MetricsConfig()
    stream = SummaryStream(cfg)
    stream.add(t, theta, u)
    assert stream.result().as_dict() == summarize(t, theta, u, cfg).as_dict()


def test_a_follower_that_turns_nan_is_inf_as_in_summarize() -> None:
    t, theta, u = _run(5, 300, 3, nan_at=200)
    cfg = MetricsConfig()
    stream = SummaryStream(cfg)
    for a in range(0, 300, 70):
        stream.add(t[a : a + 70], theta[:, a : a + 70], u[:, a : a + 70])
    got, want = stream.result().as_dict(), summarize(t, theta, u, cfg).as_dict()
    assert got["J"] is None and want["J"] is None
    assert got["max_error_rad"] == want["max_error_rad"]
    assert got["t_track_s"] == want["t_track_s"]


def test_nothing_added_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="no samples"):
        SummaryStream(MetricsConfig()).result()
