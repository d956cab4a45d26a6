"""One sequence tracker for every stream: it judges like the recorder's and the gateway's
trackers did (their rules are kept here as oracles)."""

from __future__ import annotations

import math

from hypothesis import given
from hypothesis import strategies as st

from canflock.protocol.sequence import MODULUS, SequenceTracker, Verdict


class RecorderOracle:
    """The recorder's rules before the tracker (per key, with bus times)."""

    def __init__(self) -> None:
        self.last: int | None = None
        self.last_time = -math.inf
        self.counts = {"gaps": 0, "missed": 0, "duplicates": 0, "out_of_order": 0, "restarts": 0}

    def feed(self, seq: int, t: float) -> bool:
        last, self.last = self.last, seq
        if last is not None:
            d = (seq - last) & 0xFFFFFFFF
            if d == 0 or d >= 1 << 31:
                if t > self.last_time:
                    self.counts["restarts"] += 1
                else:
                    self.last = last
                    self.counts["duplicates" if d == 0 else "out_of_order"] += 1
                    return False
            elif d > 1:
                self.counts["gaps"] += 1
                self.counts["missed"] += d - 1
        self.last_time = t
        return True


class GatewayOracle:
    """The gateway's rules before the tracker (per origin, no times)."""

    def __init__(self) -> None:
        self.expected: int | None = None

    def feed(self, seq: int) -> tuple[int, bool]:
        if self.expected is None:
            self.expected = (seq + 1) % MODULUS
            return 0, False
        ahead = (seq - self.expected) % MODULUS
        if ahead < MODULUS // 2 - 1:  # (the old edge: a jump of exactly 2**31 was "ahead")
            self.expected = (seq + 1) % MODULUS
            return ahead, False
        return 0, True


steps = st.lists(
    st.tuples(st.one_of(st.integers(-3, 5), st.integers(0, MODULUS - 1)), st.floats(-2.0, 2.0)),
    max_size=60,
)


@given(steps, st.integers(0, MODULUS - 1))
def test_the_tracker_judges_as_the_recorder_did(moves: list[tuple[int, float]], start: int) -> None:
    tracker, oracle = SequenceTracker(), RecorderOracle()
    counts = dict.fromkeys(oracle.counts, 0)
    seq, t = start, 0.0
    for jump, dt in moves:
        seq, t = (seq + jump) % MODULUS, t + dt
        verdict, missed = tracker.feed(seq, t)
        assert verdict.accepted == oracle.feed(seq, t)
        if verdict is Verdict.GAP:
            counts["gaps"] += 1
            counts["missed"] += missed
        key = {Verdict.RESTART: "restarts", Verdict.DUPLICATE: "duplicates",
               Verdict.OLD: "out_of_order"}.get(verdict)  # fmt: skip
        if key:
            counts[key] += 1
        assert tracker.last == oracle.last
    assert counts == oracle.counts


@given(steps, st.integers(0, MODULUS - 1))
def test_the_tracker_judges_as_the_gateway_did(moves: list[tuple[int, float]], start: int) -> None:
    tracker, oracle = SequenceTracker(), GatewayOracle()
    seq = start
    for jump, _ in moves:
        seq = (seq + jump) % MODULUS
        verdict, missed = tracker.feed(seq)
        assert (missed, not verdict.accepted) == oracle.feed(seq)


def test_verdicts() -> None:
    s = SequenceTracker()
    assert s.feed(7, 0.0) == (Verdict.FIRST, 0)
    assert s.feed(8, 0.1) == (Verdict.NEXT, 0)
    assert s.feed(11, 0.2) == (Verdict.GAP, 2)
    assert s.feed(11, 0.2) == (Verdict.DUPLICATE, 0)
    assert s.feed(9, 0.2) == (Verdict.OLD, 0)
    assert s.feed(0, 0.5) == (Verdict.RESTART, 0) and s.last == 0
    assert s.feed(MODULUS - 1, None) == (Verdict.OLD, 0)  # no times: no restart
    w = SequenceTracker()
    w.feed(MODULUS - 1)
    assert w.feed(1) == (Verdict.GAP, 1)  # the numbering wraps
