"""Sequence numbers of a stream of payloads: what arrived next, after a gap, again, too late.

Every canflock stream that is not CAN numbers its messages modulo 2**32: the bridge's zenoh
samples (one sequence per key, ``canflock.protocol.telemetry``) and the gateway's batches (one
per origin segment, ``canflock.protocol.gateway``). A receiver feeds each number to a
``SequenceTracker`` and gets a ``Verdict``:

- ``FIRST``: the first number seen sets the baseline (a receiver that joins late counts nothing);
- ``NEXT``: one ahead of the last accepted number;
- ``GAP``: k > 1 ahead: k - 1 numbers were missed (the message is accepted);
- ``DUPLICATE``: the last accepted number again; ``OLD``: behind it (both to be dropped; the
  baseline stays);
- ``RESTART``: not ahead, but the message is newer than the last accepted one (its time, when
  the stream carries one): the sender started again from another number, which becomes the
  baseline.

"Ahead" is the forward distance d = (seq - last) mod 2**32 with 0 < d < 2**31 (serial number
arithmetic, RFC 1982), so the numbering may wrap.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

MODULUS = 1 << 32


class Verdict(enum.Enum):
    """What a sequence number says about its message (see the module docstring)."""

    FIRST = "first"
    NEXT = "next"
    GAP = "gap"
    DUPLICATE = "duplicate"
    OLD = "old"
    RESTART = "restart"

    @property
    def accepted(self) -> bool:
        """True unless the message is a duplicate or older than the last accepted one."""
        return self not in (Verdict.DUPLICATE, Verdict.OLD)


@dataclass
class SequenceTracker:
    """The last accepted number (and time) of one stream; ``feed`` judges the next one."""

    last: int | None = None
    last_time: float = -math.inf

    def feed(self, seq: int, t: float | None = None) -> tuple[Verdict, int]:
        """(verdict, numbers missed before ``seq``) for message ``seq`` sent at time ``t``
        (None: the stream has no times, so a restart cannot be told from an old message)."""
        seq %= MODULUS
        last = self.last
        if last is None:
            return self._accept(seq, t, Verdict.FIRST), 0
        d = (seq - last) % MODULUS
        if 0 < d < MODULUS // 2:
            if d == 1:
                return self._accept(seq, t, Verdict.NEXT), 0
            return self._accept(seq, t, Verdict.GAP), d - 1
        if t is not None and t > self.last_time:
            return self._accept(seq, t, Verdict.RESTART), 0
        return (Verdict.DUPLICATE if d == 0 else Verdict.OLD), 0

    def _accept(self, seq: int, t: float | None, verdict: Verdict) -> Verdict:
        self.last = seq
        if t is not None:
            self.last_time = t
        return verdict
