"""E2E protection: the CRC against anycrc, the sender, and every verdict of the receiver."""

from __future__ import annotations

import math
from typing import Any

import anycrc
import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from canflock.protocol import e2e
from canflock.protocol.codec import EncodeRangeError, MessageCodec, UnknownMessageError, codec
from canflock.protocol.e2e import Accepted, E2EReceiver, E2ESender, Reason, Rejected
from canflock.protocol.ids import REFERENCE_ID, StateFlags, heartbeat_id, state_fd_id, state_id

J1850 = anycrc.Model("CRC8-SAE-J1850")
PROTECTED = [m for m in codec() if m.protected]
STATE = {"angle_rad": 0.5, "speed_rad_s": -0.25}
FD = {"flags": 0, "ref_counter": 3, "control_effort": 1.5, "tx_time_us": 123456}


def _anycrc(frame_id: int, data: bytes) -> int:
    return int(J1850.calc(frame_id.to_bytes(2, "little") + data[1:]))


def test_protected_messages_are_the_dbcs() -> None:
    names = {m.name.split("_")[0] for m in PROTECTED}
    assert names == {"Reference", "State", "StateAux", "StateFD"}
    assert len(PROTECTED) == 1 + 3 * 16
    assert all(m.signal_names[:2] == ("crc", "counter") for m in PROTECTED)
    unprotected = {m.name.split("_")[0] for m in codec() if not m.protected}
    assert unprotected == {"Heartbeat", "Emcy", "NMT"}


def test_crc_is_sae_j1850() -> None:
    assert e2e.crc8(b"123456789") == 0x4B == J1850.calc(b"123456789")  # catalogue check value
    assert len(e2e.CRC8_TABLE) == 256 and e2e.CRC8_TABLE[1] == e2e.CRC8_POLY == 0x1D
    assert (e2e.CRC8_INIT, e2e.CRC8_XOROUT) == (0xFF, 0xFF)


@given(st.binary(max_size=64), st.integers(0, 0x7FF))
def test_crc_matches_anycrc(data: bytes, frame_id: int) -> None:
    assert e2e.crc8(data) == J1850.calc(data)
    prefix = frame_id.to_bytes(2, "little")
    assert e2e.crc8(data, e2e.crc_init(frame_id)) == J1850.calc(prefix + data)
    frame = b"\x00" + data
    assert e2e.e2e_crc(frame_id, frame) == _anycrc(frame_id, frame)


@st.composite
def payload(draw: st.DrawFn) -> tuple[MessageCodec, dict[str, Any]]:
    msg = draw(st.sampled_from(PROTECTED))
    values = {}
    for s in msg.signals[2:]:
        raw = draw(st.integers(s.raw_min, s.raw_max))
        values[s.name] = raw if s.scale == 1 else raw * s.scale
    return msg, values


@given(payload(), st.integers(1, 300))
def test_sender_frames_carry_counter_and_crc(case: tuple[MessageCodec, Any], n: int) -> None:
    msg, values = case
    tx, slow = E2ESender(), E2ESender()
    for k in range(n):
        assert tx.next_counter(msg.frame_id) == k % 256
        data = tx.frame(msg.frame_id, values)
        assert data == slow.frame(msg.frame_id, {**values, "crc": 7, "counter": 9})  # generic path
    assert data[0] == _anycrc(msg.frame_id, data) and data[1] == (n - 1) % 256
    assert msg.decode(data)._asdict() == {"crc": data[0], "counter": (n - 1) % 256, **values}
    rx = E2EReceiver()
    got = rx.feed(msg.frame_id, data, 0.0, 0.0, msg.is_fd)
    assert isinstance(got, Accepted) and got.value == msg.decode(data)


def test_sender_errors_and_clamping() -> None:
    tx = E2ESender()
    with pytest.raises(UnknownMessageError, match="1793"):
        tx.frame(heartbeat_id(1), {"nmt_state": 5})
    with pytest.raises(EncodeRangeError, match=r"State_1\.speed_rad_s"):
        tx.frame(state_id(1), {"angle_rad": 0.0, "speed_rad_s": 40.0})
    assert tx.next_counter(state_id(1)) == 0  # no frame, no counter step
    out = tx.frame_clamped(state_id(1), {"angle_rad": 0.0, "speed_rad_s": 40.0})
    assert out.clamped == ("speed_rad_s",) and out.data[1] == 0
    assert codec().by_id(state_id(1)).decode(out.data).speed_rad_s == 32.767
    assert out.data[0] == _anycrc(state_id(1), out.data)
    aux = {"control_effort": 400.0, "ref_counter": 1, "flags": 0, "current_a": 0.0}
    data = tx.frame(0x381, aux, clamp=True)
    assert codec().by_id(0x381).decode(data).flags == StateFlags.U_CLAMPED
    assert tx.frame_clamped(state_id(1), STATE).clamped == ()


def _frames(frame_id: int, n: int) -> list[bytes]:
    values = STATE if frame_id != state_fd_id(1) else STATE | FD
    tx = E2ESender()
    return [tx.frame(frame_id, values) for _ in range(n)]


def _reason(verdict: Accepted | Rejected) -> Reason | None:
    return verdict.reason if isinstance(verdict, Rejected) else None


def _verdicts(rx: E2EReceiver, frames: list[bytes], frame_id: int = REFERENCE_ID) -> list[Any]:
    out = []
    for data in frames:
        r = rx.feed(frame_id, data, 1.0, 1.0)
        out.append(r.reason if isinstance(r, Rejected) else (r.lost, r.resynced))
    return out


def test_counter_wraps_and_losses_are_counted() -> None:
    frames = _frames(REFERENCE_ID, 600)
    rx = E2EReceiver()
    assert _verdicts(rx, frames[:300]) == [(0, False)] * 300  # 255 -> 0 is a step of 1
    kept = [frames[300], frames[302], frames[305], frames[306]]  # gaps of 2 and 3
    assert _verdicts(rx, kept) == [(0, False), (1, False), (2, False), (0, False)]
    assert (rx.accepted, rx.lost, rx.rejected) == (304, 3, 0)


def test_repeated_skipped_and_resync() -> None:
    frames = _frames(REFERENCE_ID, 400)
    rx = E2EReceiver()
    got = _verdicts(rx, [frames[0], frames[0], frames[1], frames[5], frames[6], frames[7]])
    assert got == [(0, False), Reason.REPEATED, (0, False), Reason.SKIPPED, (4, True), (0, False)]
    # the sender stops for 300 frames (its counter 44 further, mod 256) and comes back
    got = _verdicts(rx, [frames[307], frames[308], frames[309]])
    assert got == [Reason.SKIPPED, (44, True), (0, False)]  # lost: (308 - 7 - 1) mod 256
    # going backwards (a restarted sender) is a skip too; it resumes after one frame
    got = _verdicts(rx, [frames[0], frames[1], frames[2]])
    assert got == [Reason.SKIPPED, (203, True), (0, False)]  # (1 - 53 - 1) mod 256
    # a frame that does not follow the skipped one is another skip
    got = _verdicts(rx, [frames[100], frames[50], frames[51]])
    assert got == [Reason.SKIPPED, Reason.SKIPPED, (48, True)]
    assert rx.rejections[Reason.SKIPPED] == 5 and rx.rejections[Reason.REPEATED] == 1
    rx.reset()
    assert _verdicts(rx, [frames[51]]) == [(0, False)]  # a first frame again


def test_max_delta() -> None:
    frames = _frames(REFERENCE_ID, 10)
    strict = E2EReceiver(max_delta=1)
    got = _verdicts(strict, [frames[0], frames[2], frames[3]])
    assert got == [(0, False), Reason.SKIPPED, (2, True)]  # frames 1 and 2 lost
    with pytest.raises(ValueError, match="max_delta"):
        E2EReceiver(max_delta=0)
    with pytest.raises(ValueError, match="max_age_s"):
        E2EReceiver(max_age_s=math.nan)


def test_each_rejection_reason() -> None:
    rx = E2EReceiver()
    data = _frames(state_id(2), 1)[0]
    fd = _frames(state_fd_id(1), 1)[0]
    flipped = bytes([data[0], data[1] ^ 0x10]) + data[2:]
    bad_speed = codec().by_id(state_id(2)).encode(
        {"crc": 0, "counter": 0, "angle_rad": 0.0, "speed_rad_s": 0.0}
    )[:6] + (-32768).to_bytes(2, "little", signed=True)
    bad_speed = bytes([e2e.e2e_crc(state_id(2), bad_speed)]) + bad_speed[1:]
    cases = [
        ((0x7FF, data, 0.0, 0.0), Reason.UNKNOWN_ID),
        ((state_id(2), data[:7], 0.0, 0.0), Reason.BAD_LENGTH),
        ((state_id(2), data, 0.0, 0.0, True), Reason.BAD_LENGTH),  # classic frame sent as FD
        ((state_fd_id(1), fd, 0.0, 0.0, False), Reason.BAD_LENGTH),
        ((state_id(2), flipped, 0.0, 0.0), Reason.BAD_CRC),
        ((state_id(3), data, 0.0, 0.0), Reason.BAD_CRC),  # the id is part of the CRC
        ((state_id(2), data, 0.0, 0.0501), Reason.STALE),
        ((state_id(2), data, 0.0501, 0.0), Reason.STALE),  # from the future
        ((state_id(2), data, math.nan, 0.0), Reason.NOT_FINITE),
        ((state_id(2), data, 0.0, math.inf), Reason.NOT_FINITE),
        ((state_id(2), bad_speed, 0.0, 0.0), Reason.OUT_OF_RANGE),
        ((heartbeat_id(1), bytes([200]), 0.0, 0.0), Reason.OUT_OF_RANGE),  # nmt_state > 127
        ((state_id(2), None, 0.0, 0.0), Reason.MALFORMED),
        ((state_id(2), data, None, 0.0), Reason.MALFORMED),
        (([1], data, 0.0, 0.0), Reason.MALFORMED),
        (("0x182", data, 0.0, 0.0), Reason.MALFORMED),
    ]
    for args, reason in cases:
        assert _reason(rx.feed(*args)) is reason, args  # type: ignore[arg-type]
    assert _reason(rx.feed(state_id(2), data, 0.0, 0.0, is_extended_id=True)) is Reason.UNKNOWN_ID
    counts = rx.rejections
    assert sum(counts.values()) == rx.rejected == len(cases) + 1 and rx.accepted == 0
    assert counts[Reason.BAD_LENGTH] == 3 and counts[Reason.STALE] == 2
    assert isinstance(rx.feed(state_id(2), data, 0.0, 0.05), Accepted)  # 0.05 s is not stale
    assert isinstance(E2EReceiver(max_age_s=None).feed(state_id(2), data, 0.0, 1e9), Accepted)
    got = E2EReceiver(max_age_s=None).feed(state_id(2), data, math.nan, 0.0)
    assert _reason(got) is Reason.NOT_FINITE


def test_unprotected_frames_check_length_and_range_only() -> None:
    rx = E2EReceiver()
    for _ in range(2):  # no counter: a repeat is fine, and so is any timestamp
        got = rx.feed(heartbeat_id(0x40), bytes([5]), math.nan, 0.0)
        assert isinstance(got, Accepted) and got == (got.value, 0, False)
        assert got.value._asdict() == {"nmt_state": 5}
    values = {"error_code": 0x8130, "error_register": 1, "reason": 1, "detail": 7}
    emcy = codec().by_name("Emcy_Motor_4").encode(values)
    got = rx.feed(0x84, emcy, 0.0, 0.0)
    assert isinstance(got, Accepted) and got.value._asdict() == values
    assert _reason(rx.feed(0x84, emcy[:7], 0.0, 0.0)) is Reason.BAD_LENGTH


def test_feed_message_takes_python_can_messages() -> None:
    rx = E2EReceiver()
    data = _frames(state_id(1), 1)[0]
    msg = can.Message(arbitration_id=state_id(1), data=data, timestamp=10.0, is_extended_id=False)
    got = rx.feed_message(msg, now=10.01)
    assert isinstance(got, Accepted) and got.value.angle_rad == 0.5
    assert _reason(rx.feed_message(msg, now=10.01)) is Reason.REPEATED
    assert _reason(rx.feed_message(object(), now=0.0)) is Reason.MALFORMED  # type: ignore[arg-type]


IDS = sorted(m.frame_id for m in codec())
TIMES = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, 0.01]))


@st.composite
def frames(draw: st.DrawFn) -> tuple[int, bytes, float, float, bool, bool]:
    """Random or mutated frames: ids of the DBC and beyond, any DLC 0..64, odd timestamps."""
    frame_id = draw(st.one_of(st.sampled_from(IDS), st.integers(-5, 0x20000000)))
    if draw(st.booleans()) and frame_id in IDS:
        msg = codec().by_id(frame_id)
        data = bytearray(draw(st.sampled_from(_VALID[frame_id])))
        for _ in range(draw(st.integers(0, 2))):
            data[draw(st.integers(0, msg.length - 1))] ^= 1 << draw(st.integers(0, 7))
        is_fd = msg.is_fd
    else:
        data = bytearray(draw(st.binary(max_size=64)))
        is_fd = draw(st.booleans())
    ts = draw(TIMES)
    now = draw(st.sampled_from([ts, ts + 0.01, ts + 1.0]))
    return frame_id, bytes(data), ts, now, is_fd, draw(st.sampled_from([False] * 7 + [True]))


_VALID = {
    m.frame_id: (
        [E2ESender().frame(m.frame_id, {s.name: 0 for s in m.signals[2:]}) for _ in range(3)]
        if m.protected
        else [m.encode({s.name: 0 for s in m.signals})]
    )
    for m in codec()
}


def _finite(value: Any) -> bool:
    return all(not isinstance(v, float) or math.isfinite(v) for v in value)


@settings(max_examples=300)
@given(st.lists(frames(), min_size=1, max_size=40))
def test_fuzz_never_raises_and_counts_everything(batch: list[Any]) -> None:
    rx = E2EReceiver()
    accepted = 0
    for frame_id, data, ts, now, is_fd, extended in batch:
        got = rx.feed(frame_id, data, ts, now, is_fd, is_extended_id=extended)
        if isinstance(got, Accepted):
            accepted += 1
            msg = codec().by_id(frame_id)
            assert _finite(got.value) and type(got.value) is msg.value_type
            assert all(
                s.minimum <= v <= s.maximum for s, v in zip(msg.signals, got.value, strict=True)
            )
        else:
            assert isinstance(got, Rejected) and got.frame_id == frame_id
    assert rx.accepted == accepted and rx.accepted + rx.rejected == len(batch)
    assert rx.rejections[Reason.MALFORMED] == 0
