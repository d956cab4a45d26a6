"""The broker's client protocol: records round-trip; garbage is a WireError, never a crash."""

from __future__ import annotations

import contextlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from canflock.sim_bus import wire


@given(
    st.integers(0, 0x7FF),
    st.binary(max_size=8),
    st.sampled_from([0, wire.F_ERROR]),
    st.integers(1, 7),
)
def test_tx_records_round_trip_in_any_chunking(
    ident: int, data: bytes, flags: int, cut: int
) -> None:
    record = wire.tx(ident, data, flags) * 3
    reader = wire.Reader()
    out = reader.feed(record[:cut]) + reader.feed(record[cut:])
    assert [(k, v.arbitration_id, v.data, v.flags, v.dlc) for k, v in out] == [
        (wire.TX, ident, data, flags, len(data))
    ] * 3


@given(st.integers(0, 8))
def test_a_remote_frame_carries_its_dlc_and_no_data(dlc: int) -> None:
    ((kind, f),) = wire.Reader().feed(wire.tx(0x123, b"", wire.F_REMOTE, dlc))
    assert kind == wire.TX and f.dlc == dlc and f.data == b"" and f.flags == wire.F_REMOTE
    back = wire.WireFrame(0x123, b"", wire.F_REMOTE | wire.F_OWN, 1.0, 0.5, 3, dlc)
    assert wire.Reader().feed(wire.rx(back)) == [(wire.RX, back)]


def test_rx_state_control_and_hello_round_trip() -> None:
    f = wire.WireFrame(
        0x1ABCDE, bytes(range(12)), wire.F_EXTENDED | wire.F_FD | wire.F_OWN, 1.5, 1.25, 7
    )
    stream = (
        wire.rx(f)
        + wire.state(2, 300, 5)
        + wire.control({"op": "stats"})
        + wire.hello("motor-1", True, False, wire.ERR_MASK)
        + wire.welcome(3, 0.5, 2.0, 500_000, 2_000_000)
    )
    out = wire.Reader().feed(stream)
    assert out[0] == (wire.RX, f)
    assert out[1] == (wire.STATE, (2, 255, 5, 0))
    assert out[2] == (wire.CONTROL, {"op": "stats"})
    assert out[3] == (wire.HELLO, ("motor-1", True, False, wire.ERR_MASK))
    assert out[4][0] == wire.WELCOME and out[4][1][1:] == (3, 0.5, 2.0, 500_000, 2_000_000)


@settings(max_examples=300)
@given(st.binary(max_size=200))
def test_garbage_raises_only_wire_errors(blob: bytes) -> None:
    reader = wire.Reader()
    with contextlib.suppress(wire.WireError):
        reader.feed(blob)


def test_invalid_frames_are_refused() -> None:
    for ident, data, flags in [
        (0x800, b"", 0),
        (0x10, bytes(9), 0),
        (0x10, bytes(9), wire.F_FD),
        (-1, b"", 0),
    ]:
        try:
            wire.tx(ident, data, flags)
        except wire.WireError:
            continue
        raise AssertionError(f"accepted {ident}, {len(data)} bytes, flags {flags}")
    for ident, data, flags, dlc in [
        (0x10, b"\x01", wire.F_REMOTE, 1),  # a remote frame carries no data
        (0x10, b"", wire.F_REMOTE, 9),  # nor a DLC above 8
        (0x10, bytes(8), wire.F_FD | wire.F_REMOTE, -1),  # CAN FD has no remote frames
        (0x10, bytes(8), wire.F_BRS, -1),  # nor do classic frames switch rates
        (0x10, bytes(8), wire.F_ESI, -1),
        (0x10, bytes(4), 0, 5),  # a data frame's DLC is its length
        (0x10, b"", wire.F_OWN, -1),  # the broker's own flag
    ]:
        with pytest.raises(wire.WireError):
            wire.tx(ident, data, flags, dlc)
