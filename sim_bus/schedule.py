"""The periodic traffic of a rig through the bus model, worked out ahead of time.

The frames a rig sends on a timetable (references, states, heartbeats) do not depend on what
the motors do, so their fate on the bus can be decided before the control loop runs: every
frame instance goes through ONE ``BusModel`` in time order, exactly as the nodes would hand it
over in lockstep (``canflock.nodes.node.Lockstep``: at each release instant, nodes in their
order, the bus advanced to the instant before each node's frames are queued), with the
configuration's arbitration, bit timing, delays, losses, error frames, bus-off and
interference (from the same seed, drawn in the same order). The result, per stream and
receiver, is when each instance was released, on the wire and delivered (or that it was not).

The caller (``canflock.studies.experiments.virtual``) describes the traffic as plain ``Stream``
data: this package knows buses, not rigs. Payloads are zero bytes of the message's length: with
the default worst-case stuffing (and with none) a frame's length depends on its DLC only, so
that is exact. With ``stuffing = "exact"`` the schedule times zero payloads (a stuff bit per
five payload bits, where real values, counters and CRCs give fewer or more, within the worst
case of one per four): a few bits per frame off, the one case where it is not the nodes' bus.
Event frames are not part of a timetable: the caller adds the ones it can predict.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from canflock.sim_bus.config import BusConfig
from canflock.sim_bus.model import BusModel, Frame, Transmission


@dataclass(frozen=True, eq=False)
class Stream:
    """The frames one node sends of one identifier: an instance at each release time.

    name: the stream's key in the schedule; node: the sender (a name of ``frame_schedule``'s
    nodes); length: payload bytes; release_s: increasing times at which the node hands the
    instances to its controller; fd: CAN FD with bit-rate switch; track: keep each instance's
    delivery time at every receiver (otherwise it only loads the bus).
    """

    name: str
    node: str
    frame_id: int
    length: int
    release_s: np.ndarray
    fd: bool = False
    track: bool = False


@dataclass(frozen=True, eq=False)
class Deliveries:
    """The fate of every instance of one stream (N instances, R receivers).

    release_s (N,); start_s, end_s (N,): on the wire (NaN if never sent: the transmit queue was
    full, the sender was bus-off, or it was still queued at the end); lost (N,): lost on the
    bus (no receiver got it); deliver_s (R, N): when each receiver got it (NaN: it did not).
    Tracked streams only; an untracked one has deliver_s of shape (R, 0).
    """

    release_s: np.ndarray
    start_s: np.ndarray
    end_s: np.ndarray
    lost: np.ndarray
    deliver_s: np.ndarray

    @property
    def sent(self) -> np.ndarray:
        """(N,) True for the instances that completed on the wire (lost ones included)."""
        return np.isfinite(self.end_s)


@dataclass(frozen=True)
class BusStatistics:
    """Counters of the segment over [0, duration_s] (``BusModel.stats`` and its nodes)."""

    duration_s: float
    load: float
    frames: int
    bits: int
    error_frames: int
    lost_frames: int
    tx_overflow: int
    flushed_bus_off: int
    bus_off_events: int
    max_queueing_s: float
    mean_queueing_s: float | None


@dataclass(frozen=True, eq=False)
class Schedule:
    """Every stream's ``Deliveries`` by name, for the receivers in this order, and the bus."""

    receivers: tuple[str, ...]
    streams: Mapping[str, Deliveries]
    stats: BusStatistics

    def row(self, receiver: str) -> int:
        """The row of ``receiver`` in every deliver_s."""
        return self.receivers.index(receiver)


def _events(
    streams: Sequence[Stream], rank: Mapping[str, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(time, stream index, instance index) of every instance, in the lockstep hand-over
    order: by time, then node order, then the order of the node's streams."""
    times = [np.asarray(s.release_s, dtype=np.float64) for s in streams]
    t = np.concatenate(times) if times else np.empty(0)
    sid = np.concatenate([np.full(x.size, k, dtype=np.int64) for k, x in enumerate(times)])
    inst = np.concatenate([np.arange(x.size, dtype=np.int64) for x in times])
    node = np.array([rank[s.node] for s in streams], dtype=np.int64)[sid]
    order = np.lexsort((sid, node, t))
    return t[order], sid[order], inst[order]


def frame_schedule(
    config: BusConfig,
    nodes: Sequence[str],
    streams: Sequence[Stream],
    receivers: Sequence[str],
    until_s: float,
) -> Schedule:
    """Run ``streams`` through one ``BusModel(config)`` up to ``until_s``.

    nodes: every node on the segment, in the order they act at a common instant (a node that
    sends nothing still receives: it takes part in the delay draws as on the real segment);
    receivers: the nodes whose deliveries are kept. Releases after ``until_s`` are ignored.
    """
    for s in streams:
        if s.node not in nodes:
            raise ValueError(f"stream {s.name}: unknown node {s.node!r}")
        r = np.asarray(s.release_s)
        if r.ndim != 1 or np.any(np.diff(r) < 0):
            raise ValueError(f"stream {s.name}: release_s must be increasing")
    for name in receivers:
        if name not in nodes:
            raise ValueError(f"unknown receiver {name!r}")
    model = BusModel(config)
    index = {name: model.add_node(name) for name in nodes}
    rank = {name: k for k, name in enumerate(nodes)}
    t_ev, s_ev, i_ev = _events(streams, rank)
    keep = t_ev <= until_s
    t_ev, s_ev, i_ev = t_ev[keep], s_ev[keep], i_ev[keep]

    senders = [index[s.node] for s in streams]
    payloads = [bytes(s.length) for s in streams]
    ids = [s.frame_id for s in streams]
    fds = [s.fd for s in streams]
    seq = np.full(t_ev.size, -1, dtype=np.int64)  # model sequence number of each event
    advance, enqueue = model.advance_frames, model.enqueue
    wire: list[Transmission] = []
    last_t, last_node = np.nan, -1
    for e, (t, k) in enumerate(zip(t_ev.tolist(), s_ev.tolist(), strict=True)):
        node = senders[k]
        if t != last_t or node != last_node:
            wire += advance(t)  # what the bus decides before this node's step at t
            last_t, last_node = t, node
        f = Frame(ids[k], payloads[k], False, fds[k], fds[k])
        if enqueue(node, f, t):
            seq[e] = f.seq
    wire += advance(until_s)
    return Schedule(
        receivers=tuple(receivers),
        streams=_extract(model, streams, receivers, index, wire, seq, s_ev, i_ev),
        stats=_statistics(model, until_s),
    )


def _extract(
    model: BusModel,
    streams: Sequence[Stream],
    receivers: Sequence[str],
    index: Mapping[str, int],
    wire: list[Transmission],
    seq: np.ndarray,
    s_ev: np.ndarray,
    i_ev: np.ndarray,
) -> dict[str, Deliveries]:
    """Per stream and receiver, from the transmissions (matched to events by sequence)."""
    R = len(receivers)
    n_tr = len(wire)
    tr_seq = np.fromiter((tr.frame.seq for tr in wire), dtype=np.int64, count=n_tr)
    tr_start = np.fromiter((tr.start_s for tr in wire), dtype=np.float64, count=n_tr)
    tr_end = np.fromiter((tr.end_s for tr in wire), dtype=np.float64, count=n_tr)
    tr_lost = np.fromiter((tr.lost for tr in wire), dtype=bool, count=n_tr)
    # the event of each transmission, by sequence number (enqueued in event order: increasing)
    enq = np.flatnonzero(seq >= 0)
    ev_tr = np.full(seq.size, -1, dtype=np.int64)  # the transmission of each event, -1: none
    if enq.size and n_tr:
        enq_seq = seq[enq]
        pos = np.minimum(np.searchsorted(enq_seq, tr_seq), enq.size - 1)
        mine = enq_seq[pos] == tr_seq  # the rest is interference
        ev_tr[enq[pos[mine]]] = np.flatnonzero(mine)

    rx_row = {index[name]: r for r, name in enumerate(receivers)}
    faults = model.faults
    # without errors and forced bus-off no node is ever bus-off: every other client gets each
    # frame that is not lost, in node order (with the delay drawn per receiver)
    always_on = faults.error_rate == 0 and not faults.bus_off
    simple = always_on and faults.delay.kind == "none"
    clients = [k for k, node in model.nodes.items() if not node.external]
    out: dict[str, Deliveries] = {}
    for k, s in enumerate(streams):
        N = np.asarray(s.release_s).size
        sel = np.flatnonzero(s_ev == k)
        inst = i_ev[sel]
        trk = ev_tr[sel]
        start = np.full(N, np.nan)
        end = np.full(N, np.nan)
        lost = np.zeros(N, dtype=bool)
        ok = trk >= 0
        start[inst[ok]] = tr_start[trk[ok]]
        end[inst[ok]] = tr_end[trk[ok]]
        lost[inst[ok]] = tr_lost[trk[ok]]
        deliver = np.full((R, N if s.track else 0), np.nan)
        if s.track:
            got = ok.copy()
            got[ok] = ~tr_lost[trk[ok]]
            others = [k for k in clients if k != index[s.node]]
            if simple:  # delivered at the end of the frame
                for r, name in enumerate(receivers):
                    if index[name] != index[s.node]:
                        deliver[r, inst[got]] = tr_end[trk[got]]
            elif always_on and _fill_in_node_order(
                deliver, wire, trk[got], inst[got], others, rx_row
            ):
                pass
            else:
                for m, tk in zip(inst[ok].tolist(), trk[ok].tolist(), strict=True):
                    for node, when, is_own in wire[tk].receivers:
                        row = rx_row.get(node)
                        if row is not None and not is_own:
                            deliver[row, m] = when
        release = np.asarray(s.release_s, dtype=np.float64)
        out[s.name] = Deliveries(release, start, end, lost, deliver)
    return out


def _fill_in_node_order(
    deliver: np.ndarray,
    wire: list[Transmission],
    trk: np.ndarray,
    inst: np.ndarray,
    others: list[int],
    rx_row: Mapping[int, int],
) -> bool:
    """deliver[row, inst] from transmissions whose receivers are exactly ``others`` in that
    order (False, nothing written, if some are not)."""
    when = np.fromiter((w for k in trk.tolist() for _, w, _ in wire[k].receivers), dtype=np.float64)
    if when.size != trk.size * len(others):
        return False
    when = when.reshape(trk.size, len(others))
    for col, node in enumerate(others):
        row = rx_row.get(node)
        if row is not None:
            deliver[row, inst] = when[:, col]
    return True


def _statistics(model: BusModel, until_s: float) -> BusStatistics:
    st = model.stats
    clients = [n for n in model.nodes.values() if not n.external]
    return BusStatistics(
        duration_s=until_s,
        load=model.load(),
        frames=st.frames,
        bits=st.bits,
        error_frames=st.error_frames,
        lost_frames=st.lost_frames,
        tx_overflow=sum(n.stats.tx_overflow for n in clients),
        flushed_bus_off=sum(n.stats.flushed_bus_off for n in clients),
        bus_off_events=sum(n.stats.bus_off_count for n in clients),
        max_queueing_s=st.max_queueing_s,
        mean_queueing_s=st.sum_queueing_s / st.frames if st.frames else None,
    )
