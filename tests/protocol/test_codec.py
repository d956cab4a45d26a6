"""The generated codec against cantools on every message of the DBC, both ways."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from typing import Any

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from canflock.protocol.codec import (
    Codec,
    DbcError,
    DecodeError,
    EncodeError,
    EncodeRangeError,
    MessageCodec,
    SignalSpec,
    UnknownMessageError,
    build_codec,
    codec,
    database,
)
from canflock.protocol.e2e import E2EReceiver
from canflock.protocol.ids import StateFlags

MESSAGES = codec().messages


@st.composite
def in_range(draw: st.DrawFn) -> tuple[MessageCodec, dict[str, Any]]:
    """A message and physical values on its raw grid, within every signal's range."""
    msg = draw(st.sampled_from(MESSAGES))
    values: dict[str, Any] = {}
    for s in msg.signals:
        values[s.name] = _physical(s, draw(st.integers(s.raw_min, s.raw_max)))
    return msg, values


def _physical(s: SignalSpec, raw: int) -> Any:
    """The physical value of a raw one, as cantools computes it (int for scale 1)."""
    return raw if s.scale == 1 else raw * s.scale


def _cantools(msg: MessageCodec) -> Any:
    return database().get_message_by_frame_id(msg.frame_id)


@given(in_range())
def test_ours_encode_cantools_decode(case: tuple[MessageCodec, dict[str, Any]]) -> None:
    msg, values = case
    data = msg.encode(values)
    assert len(data) == msg.length
    ref = _cantools(msg)
    assert ref.decode(data, decode_choices=False, allow_excess=False) == values
    assert data == ref.encode(values, strict=True)
    assert data == msg.encode_slow(values, clamp=False).data  # the generated == the generic


@given(in_range())
def test_cantools_encode_ours_decode(case: tuple[MessageCodec, dict[str, Any]]) -> None:
    msg, values = case
    decoded = msg.decode(_cantools(msg).encode(values, strict=True), check_range=True)
    assert decoded._asdict() == values
    assert type(decoded) is msg.value_type and type(decoded).__name__ == msg.name
    assert [type(v) for v in decoded] == [int if s.scale == 1 else float for s in msg.signals]


PICKS: list[Callable[[int, int], int]] = [
    min,
    max,
    lambda lo, hi: (lo + hi) // 2,
    lambda lo, hi: lo // 3 + hi // 3,
]


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: m.name)
def test_every_message_agrees_at_the_range_ends(msg: MessageCodec) -> None:
    ref = _cantools(msg)
    for pick in PICKS:
        raws = {s.name: pick(s.raw_min, s.raw_max) for s in msg.signals}
        values = {s.name: _physical(s, raws[s.name]) for s in msg.signals}
        data = msg.encode(values)
        assert data == ref.encode(values, strict=True) == ref.encode(raws, scaling=False)
        assert ref.decode(data, decode_choices=False) == values == msg.decode(data)._asdict()


@given(st.sampled_from(MESSAGES), st.data())
def test_any_bytes_decode_as_cantools_does(msg: MessageCodec, data: st.DataObject) -> None:
    frame = data.draw(st.binary(min_size=msg.length, max_size=msg.length))
    ref = _cantools(msg).decode(frame, decode_choices=False, allow_excess=False)
    assert msg.decode(frame)._asdict() == ref
    in_range = all(s.minimum <= ref[s.name] <= s.maximum for s in msg.signals)
    if in_range:
        assert msg.encode(ref) == frame
    else:
        with pytest.raises(DecodeError, match="out of range"):
            msg.decode(frame, check_range=True)


@given(st.sampled_from(MESSAGES), st.data())
def test_out_of_range_raises_a_named_error(msg: MessageCodec, data: st.DataObject) -> None:
    s = data.draw(st.sampled_from(msg.signals))
    bad = data.draw(
        st.sampled_from([s.maximum + s.scale, s.minimum - s.scale, math.nan, math.inf, -math.inf])
    )
    values = {x.name: 0 for x in msg.signals} | {s.name: bad}
    with pytest.raises(EncodeRangeError) as err:
        msg.encode(values)
    e = err.value
    assert (e.message, e.signal, e.minimum, e.maximum) == (msg.name, s.name, s.minimum, s.maximum)
    assert e.value is bad or (math.isnan(bad) and e.value != e.value)  # NaN is itself
    assert f"{msg.name}.{s.name}" in str(e) and str(s.maximum) in str(e)
    if math.isnan(bad):
        assert "not finite" in str(e)
        with pytest.raises(EncodeRangeError):  # NaN cannot be clamped
            msg.encode(values, clamp=True)
    else:
        data_, clamped = msg.encode_clamped(values)
        assert clamped == (s.name,)
        assert msg.encode(values, clamp=True) == data_
        got = msg.decode(data_, check_range=True)
        assert getattr(got, s.name) == (s.maximum if bad > 0 else s.minimum)


def test_cantools_refuses_what_we_refuse() -> None:
    msg = codec().by_name("State_1")
    values = {"crc": 0, "counter": 0, "angle_rad": 0.0, "speed_rad_s": 32.768}
    with pytest.raises(EncodeRangeError, match=r"State_1\.speed_rad_s: 32\.768 is outside"):
        msg.encode(values)
    with pytest.raises(cantools.database.EncodeError):
        _cantools(msg).encode(values, strict=True)


def test_clamping_sets_the_flags_bits() -> None:
    aux = codec().by_name("StateAux_2")
    values = {
        "crc": 0,
        "counter": 1,
        "control_effort": -500.0,
        "ref_counter": 7,
        "flags": int(StateFlags.EXTRAPOLATING),
        "current_a": 1.5,
    }
    data, clamped = aux.encode_clamped(values)
    got = aux.decode(data)
    assert clamped == ("control_effort",)
    assert got.control_effort == -327.67 and got.current_a == 1.5 and got.ref_counter == 7
    assert got.flags == StateFlags.EXTRAPOLATING | StateFlags.U_CLAMPED
    _, clamped = aux.encode_clamped(values | {"current_a": 40.0})  # clamped, but no bit for it
    assert clamped == ("control_effort", "current_a")
    fd = codec().by_name("StateFD_1")
    values = {
        "crc": 0,
        "counter": 0,
        "flags": 0,
        "ref_counter": 0,
        "angle_rad": 300.0,
        "speed_rad_s": -3000.0,
        "control_effort": 1.0,
        "tx_time_us": 5,
    }
    data, clamped = fd.encode_clamped(values)
    got = fd.decode(data)
    assert clamped == ("angle_rad", "speed_rad_s")
    assert got.flags == StateFlags.STATE_CLAMPED
    assert (got.angle_rad, got.speed_rad_s) == (214.7483647, -2147.483647)
    ref = codec().by_name("Reference")  # no flags: only the names tell
    data, clamped = ref.encode_clamped(
        {"crc": 0, "counter": 0, "angle_rad": 1e9, "speed_rad_s": 0.5}
    )
    assert clamped == ("angle_rad",) and ref.decode(data).angle_rad == 214.7483647


def test_encode_errors_name_the_problem() -> None:
    msg = codec().by_name("NMT")
    ok = {"command_specifier": 1, "node_id": 0}
    assert msg.decode(msg.encode(ok))._asdict() == ok
    with pytest.raises(EncodeError, match="NMT: missing signal node_id"):
        msg.encode({k: v for k, v in ok.items() if k != "node_id"})
    with pytest.raises(EncodeError, match="NMT: unknown signal"):
        msg.encode(ok | {"nodeid": 1})
    with pytest.raises(EncodeError, match=r"NMT\.node_id: 'x' is not a number"):
        msg.encode(ok | {"node_id": "x"})
    with pytest.raises(EncodeError, match="mapping"):
        msg.encode([1, 2, 3])  # type: ignore[arg-type]
    with pytest.raises(EncodeRangeError, match=r"NMT\.node_id: 128 is outside \[0, 127\]"):
        msg.encode(ok | {"node_id": 128})
    assert msg.encode(ok | {"command_specifier": 2.4}) == msg.encode(ok | {"command_specifier": 2})


def test_decode_errors() -> None:
    state = codec().by_name("State_3")
    with pytest.raises(DecodeError, match="State_3: expected 8 bytes, got 7"):
        state.decode(bytes(7))
    frame = bytes(6) + (-32768).to_bytes(2, "little", signed=True)
    assert state.decode(frame).speed_rad_s == -32.768  # decodes, as cantools does
    with pytest.raises(DecodeError, match="out of range: speed_rad_s"):
        state.decode(frame, check_range=True)
    assert state.decode(bytearray(8)) == state.decode(memoryview(bytes(8)))


def test_lookup_and_metadata() -> None:
    c = codec()
    assert c is codec() and database() is database()
    assert len(c) == len(database().messages) == 86
    assert [m.frame_id for m in c] == sorted(m.frame_id for m in database().messages)
    fd = c.by_id(0x481)
    assert (fd.name, fd.length, fd.is_fd, fd.protected) == ("StateFD_1", 20, True, True)
    assert fd.signal_names == (
        "crc",
        "counter",
        "flags",
        "ref_counter",
        "angle_rad",
        "speed_rad_s",
        "control_effort",
        "tx_time_us",
    )
    assert c.by_name("Heartbeat_Leader").frame_id == 0x740
    assert not c.by_name("Heartbeat_Leader").protected and c.get(0x7FF) is None
    with pytest.raises(UnknownMessageError, match="0x7ff"):
        c.by_id(0x7FF)
    with pytest.raises(UnknownMessageError, match="'Nope'"):
        c.by_name("Nope")
    assert "def encode" in c.by_name("Reference").source
    for msg in c:
        ref = _cantools(msg)
        assert msg.signal_names == tuple(s.name for s in ref.signals)
        assert (msg.length, msg.is_fd) == (ref.length, ref.is_fd)


DBC = """VERSION ""
BU_: A
BO_ 256 Test: 8 A
 SG_ crc : 0|8@1+ (1,0) [0|255] "" A
{}
"""


@pytest.mark.parametrize(
    ("line", "error"),
    [
        (' SG_ x : 15|16@0- (1,0) [0|0] "" A', "big-endian"),
        (' SG_ x : 12|16@1- (1,0) [0|0] "" A', "not byte-aligned"),
        (' SG_ x : 8|12@1+ (1,0) [0|0] "" A', "not byte-aligned"),
        (' SG_ x : 8|16@1- (0.5,1) [-10|10] "" A', "offset 1"),
        (' SG_ x : 8|16@1- (0.5,0) [-10|10.25] "" A', "not a multiple of the scale"),
        (' SG_ x : 8|8@1+ (1,0) [0|300] "" A', "does not fit"),
        (' SG_ _x : 8|8@1+ (1,0) [0|255] "" A', "identifier"),
        (' SG_ counter : 16|8@1+ (1,0) [0|255] "" A', "E2E needs crc at byte 0"),
    ],
)
def test_dbc_that_breaks_the_assumptions(line: str, error: str) -> None:
    db = cantools.database.load_string(DBC.format(line), database_format="dbc", strict=True)
    with pytest.raises(DbcError, match=error):
        E2EReceiver(build_codec(db))


def test_float_signal_is_refused() -> None:
    text = DBC.format(' SG_ x : 8|32@1- (1,0) [0|0] "" A') + "SIG_VALTYPE_ 256 x : 1;\n"
    db = cantools.database.load_string(text, database_format="dbc", strict=True)
    with pytest.raises(DbcError, match="IEEE float"):
        build_codec(db)


def test_a_sparse_layout_pads_the_gaps() -> None:
    line = ' SG_ x : 24|16@1- (0.5,0) [-10|10] "m" A'
    c: Codec = build_codec(cantools.database.load_string(DBC.format(line), strict=True))
    msg = c.by_name("Test")
    assert msg.struct.format == "<Bxxhxxx" and msg.signals[1].unit == "m"
    data = msg.encode({"crc": 3, "x": -2.5})
    assert data == bytes([3, 0, 0]) + (-5).to_bytes(2, "little", signed=True) + bytes(3)
    assert msg.decode(data)._asdict() == {"crc": 3, "x": -2.5}


@settings(max_examples=50)
@given(in_range())
def test_values_of_a_decode_encode_again(case: tuple[MessageCodec, dict[str, Any]]) -> None:
    msg, values = case
    data = msg.encode(values)
    assert msg.encode(msg.decode(data)._asdict()) == data
    assert msg.encode_clamped(values) == (data, ())


# --- the parse cache (protocol/canflock.dbc.json) --------------------------------------------


def test_the_parse_cache_is_the_dbc_as_cantools_parses_it() -> None:
    from canflock.protocol.codec import cached_table, dbc_table, dbc_text

    table = cached_table()
    assert table is not None, "stale: run tools/dbc-cache.py after changing the DBC"
    assert table == json.loads(json.dumps(dbc_table(database(), dbc_text())))


def test_the_codec_of_the_cache_is_the_codec_of_cantools() -> None:
    cached, parsed = codec(), build_codec(database())
    assert [m.name for m in cached] == [m.name for m in parsed]
    for a, b in zip(cached, parsed, strict=True):
        assert (a.frame_id, a.length, a.is_fd, a.signals) == (
            b.frame_id,
            b.length,
            b.is_fd,
            b.signals,
        )
        assert a.source == b.source and a.struct.format == b.struct.format


def test_a_cache_of_another_dbc_is_not_used(monkeypatch: pytest.MonkeyPatch) -> None:
    from canflock.protocol import codec as codec_module

    monkeypatch.setattr(codec_module, "dbc_text", lambda: 'VERSION "other"\n')
    assert codec_module.cached_table() is None
