"""Hypothesis strategies shared by the fuzz tests: random bytes and mutations of valid ones.

A mutation is a short list of edits applied to a valid encoding: bit flips, byte overwrites,
truncation, extension with random bytes, an insertion in the middle, and a splice of two
valid encodings (the head of one, the tail of the other). Positions are drawn as plain integers
and taken modulo the length, so every edit applies to any buffer and shrinks well.
"""

from __future__ import annotations

import math

from hypothesis import strategies as st

OPS = ("flip", "byte", "truncate", "extend", "insert", "splice")

_edit = st.tuples(st.sampled_from(OPS), st.integers(0, 1 << 16), st.binary(max_size=24))


def mutate(a: bytes, b: bytes, edits: list[tuple[str, int, bytes]]) -> bytes:
    """``a`` after ``edits`` (``b``: the other valid encoding a splice takes its tail from)."""
    buf = bytearray(a)
    for op, k, extra in edits:
        pos = k % (len(buf) + 1)
        if op == "flip" and buf:
            buf[k % len(buf)] ^= 1 << (k % 8)
        elif op == "byte" and buf:
            buf[k % len(buf)] = extra[0] if extra else 0xFF
        elif op == "truncate":
            del buf[pos:]
        elif op == "extend":
            buf += extra or b"\x00"
        elif op == "insert":
            buf[pos:pos] = extra or b"\xff"
        elif op == "splice":
            buf = buf[:pos] + bytearray(b[k % (len(b) + 1) :])
    return bytes(buf)


def mutations(valid: st.SearchStrategy[bytes]) -> st.SearchStrategy[bytes]:
    """Valid encodings from ``valid`` with one to four edits."""
    return st.builds(mutate, valid, valid, st.lists(_edit, min_size=1, max_size=4))


def garbage(valid: st.SearchStrategy[bytes], max_size: int = 96) -> st.SearchStrategy[bytes]:
    """Random bytes, mutated valid encodings, or (rarely) valid ones untouched."""
    return st.one_of(st.binary(max_size=max_size), mutations(valid), valid)


#: timestamps: ordinary ones and every float a clock or a forger could give
timestamps = st.one_of(
    st.just(100.0),
    st.floats(99.9, 100.1),
    st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -0.0, 1e308, -1e308]),
    st.floats(allow_nan=True, allow_infinity=True),
)
