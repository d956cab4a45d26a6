"""Fuzzing the receive side of the wire format: every MessageCodec decode of the DBC and the
E2E receive path, with random bytes, mutated valid frames (bit flips, truncation, extension,
splices), forged frames with a valid CRC but raw values outside the DBC range, NaN/inf
timestamps and arguments of the wrong type. No exception, every verdict Accepted or Rejected
with a Reason, accepted values finite and in range, every rejection counted."""

from __future__ import annotations

import collections
import math
import random
from typing import Any

from hypothesis import given, settings
from hypothesis import strategies as st

from canflock.protocol.codec import DecodeError, MessageCodec, codec
from canflock.protocol.e2e import Accepted, E2EReceiver, Reason, Rejected, e2e_crc
from tests.fuzzing import garbage, mutate, mutations, timestamps

MESSAGES = codec().messages
IDS = [m.frame_id for m in MESSAGES]


def with_crc(msg: MessageCodec, data: bytes) -> bytes:
    """``data`` with the E2E crc byte of ``msg`` filled in (unchanged if unprotected)."""
    if not msg.protected or len(data) < 1:
        return data
    return bytes([e2e_crc(msg.frame_id, data)]) + data[1:]


def frame_of(msg: MessageCodec, raws: tuple[int, ...]) -> bytes:
    """The frame of raw signal values (crc fixed up): valid if every raw value is in range."""
    return with_crc(msg, msg.struct.pack(*raws))


@st.composite
def valid_frames(draw: st.DrawFn, msg: MessageCodec | None = None) -> bytes:
    """A valid frame (in-range raw values, right crc) of ``msg`` or of any message."""
    m = msg if msg is not None else draw(st.sampled_from(MESSAGES))
    raws = tuple(draw(st.integers(s.raw_min, s.raw_max)) for s in m.signals)
    return frame_of(m, raws)


@st.composite
def forged_frames(draw: st.DrawFn, msg: MessageCodec) -> bytes:
    """A frame with a valid crc and raw values anywhere in their type (often out of range,
    e.g. an int16 -32768 or an angle past +-214.7 rad)."""
    raws = tuple(
        draw(
            st.one_of(
                st.integers(s.type_min, s.type_max), st.sampled_from([s.type_min, s.type_max])
            )
        )
        for s in msg.signals
    )
    return frame_of(msg, raws)


@st.composite
def received(draw: st.DrawFn) -> tuple[Any, ...]:
    """One call of E2EReceiver.feed: (id, data, timestamp, now, is_fd, is_extended_id)."""
    msg = draw(st.sampled_from(MESSAGES))
    frame_id = draw(
        st.one_of(st.just(msg.frame_id), st.sampled_from(IDS), st.integers(-8, 1 << 30))
    )
    data = draw(
        st.one_of(
            garbage(valid_frames(msg)),
            forged_frames(msg),
            mutations(forged_frames(msg)),
            valid_frames(msg).map(lambda d: with_crc(msg, d)),
        )
    )
    ts = draw(timestamps)
    now = draw(st.one_of(st.just(ts), timestamps)) if math.isfinite(ts) else draw(timestamps)
    is_fd = draw(st.one_of(st.just(msg.is_fd), st.booleans()))
    ext = draw(st.booleans()) if draw(st.integers(0, 9)) == 0 else False
    return frame_id, data, ts, now, is_fd, ext


def check_verdict(got: object) -> None:
    """An Accepted with finite in-range values of its message, or a Rejected with a Reason."""
    assert isinstance(got, Accepted | Rejected), got
    if isinstance(got, Rejected):
        assert isinstance(got.reason, Reason)
        return
    msg = codec().by_name(type(got.value).__name__)
    assert len(got.value) == len(msg.signals)
    for s, v in zip(msg.signals, got.value, strict=True):
        assert isinstance(v, int | float) and math.isfinite(v), (msg.name, s.name, v)
        assert s.lo <= v <= s.hi, (msg.name, s.name, v)
    assert isinstance(got.lost, int) and got.lost >= 0


def check_counts(rx: E2EReceiver, verdicts: list[object]) -> None:
    """The receiver's counters are exactly the verdicts it gave."""
    by_reason = collections.Counter(v.reason for v in verdicts if isinstance(v, Rejected))
    assert rx.accepted == sum(isinstance(v, Accepted) for v in verdicts)
    assert rx.rejected == sum(by_reason.values()) == len(verdicts) - rx.accepted
    assert rx.rejections == {r: by_reason.get(r, 0) for r in Reason}


@settings(max_examples=60, deadline=None)
@given(st.lists(received(), min_size=1, max_size=30))
def test_e2e_receiver_gives_a_counted_verdict_for_every_frame(
    frames: list[tuple[Any, ...]],
) -> None:
    rx = E2EReceiver()
    verdicts: list[object] = []
    for frame_id, data, ts, now, is_fd, ext in frames:
        got = rx.feed(frame_id, data, ts, now, is_fd, is_extended_id=ext)
        check_verdict(got)
        if isinstance(got, Accepted):
            msg = codec().by_id(frame_id)
            assert not ext and len(data) == msg.length
            assert got.value == msg.decode(data, check_range=True)
            if msg.protected:
                assert math.isfinite(ts) and math.isfinite(now) and abs(now - ts) <= 0.05
                assert data[0] == e2e_crc(frame_id, data)
        verdicts.append(got)
    check_counts(rx, verdicts)
    assert rx.rejections[Reason.MALFORMED] == 0  # well-typed frames are never "malformed"


forged_with_message = st.sampled_from(MESSAGES).flatmap(
    lambda m: st.tuples(st.just(m), forged_frames(m))
)


@settings(max_examples=50, deadline=None)
@given(st.lists(forged_with_message, min_size=1, max_size=20))
def test_forged_frames_with_a_valid_crc_never_pass_out_of_range(
    frames: list[tuple[MessageCodec, bytes]],
) -> None:
    rx = E2EReceiver(max_delta=255, max_age_s=None)
    verdicts: list[object] = []
    for msg, data in frames:
        got = rx.feed(msg.frame_id, data, 1.0, 1.0, msg.is_fd)
        check_verdict(got)
        raw = msg.struct.unpack(data)
        in_range = all(s.raw_min <= r <= s.raw_max for s, r in zip(msg.signals, raw, strict=True))
        if not in_range:
            assert got == Rejected(msg.frame_id, Reason.OUT_OF_RANGE)
        verdicts.append(got)
    check_counts(rx, verdicts)


odd_values = st.one_of(
    st.none(),
    st.booleans(),
    st.text(max_size=4),
    st.floats(),
    st.lists(st.integers(-300, 300), max_size=10),
    st.binary(max_size=10).map(bytearray),
    st.binary(max_size=10).map(memoryview),
    st.sampled_from(IDS).map(float),
)


@settings(max_examples=80, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.one_of(st.sampled_from(IDS), odd_values),
            st.one_of(valid_frames(), odd_values),
            st.one_of(timestamps, odd_values),
            st.one_of(timestamps, odd_values),
            st.one_of(st.booleans(), odd_values),
            st.one_of(st.booleans(), odd_values),
        ),
        min_size=1,
        max_size=20,
    )
)
def test_arguments_of_the_wrong_type_are_rejected_and_counted(calls: list[tuple[Any, ...]]) -> None:
    rx = E2EReceiver()
    verdicts: list[object] = []
    for frame_id, data, ts, now, is_fd, ext in calls:
        got = rx.feed(frame_id, data, ts, now, is_fd, is_extended_id=ext)
        check_verdict(got)
        verdicts.append(got)
    check_counts(rx, verdicts)


class NotAFrame:
    arbitration_id = 0x080

    @property
    def data(self) -> bytes:
        raise RuntimeError("a driver bug")


def test_feed_message_of_a_broken_message_object_is_malformed() -> None:
    rx = E2EReceiver()
    assert rx.feed_message(NotAFrame(), 0.0) == Rejected(-1, Reason.MALFORMED)  # type: ignore[arg-type]
    assert rx.feed_message(object(), 0.0).reason is Reason.MALFORMED  # type: ignore[arg-type, union-attr]
    assert rx.rejections[Reason.MALFORMED] == rx.rejected == 2


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(MESSAGES).flatmap(lambda m: st.tuples(st.just(m), garbage(valid_frames(m)))))
def test_every_message_decode_returns_its_values_or_raises_decode_error(
    case: tuple[MessageCodec, bytes],
) -> None:
    msg, data = case
    check_decode(msg, data)


def check_decode(msg: MessageCodec, data: bytes) -> None:
    try:
        value = msg.decode(data)
    except DecodeError:
        assert len(data) != msg.length
        return
    assert isinstance(value, msg.value_type) and len(value) == len(msg.signals)
    assert all(math.isfinite(v) for v in value)
    try:
        checked = msg.decode(data, check_range=True)
    except DecodeError:
        assert any(not s.lo <= v <= s.hi for s, v in zip(msg.signals, value, strict=True))
        return
    assert checked == value
    assert all(s.lo <= v <= s.hi for s, v in zip(msg.signals, value, strict=True))


def test_every_message_of_the_dbc_survives_mutations_of_its_frames() -> None:
    """Deterministic: each of the DBC's messages, 60 mutated and random frames."""
    rng = random.Random(7)
    ops = ("flip", "byte", "truncate", "extend", "insert", "splice")
    for msg in MESSAGES:
        base = frame_of(msg, tuple(rng.randint(s.raw_min, s.raw_max) for s in msg.signals))
        other = rng.randbytes(msg.length)
        for _ in range(60):
            edits = [
                (rng.choice(ops), rng.randrange(1 << 16), rng.randbytes(rng.randint(0, 8)))
                for _ in range(rng.randint(1, 3))
            ]
            check_decode(msg, mutate(base, other, edits))
        check_decode(msg, other)
