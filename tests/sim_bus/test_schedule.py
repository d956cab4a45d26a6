"""The schedule of periodic traffic: the bus model driven ahead of time, frame by frame."""

from __future__ import annotations

import math

import can
import numpy as np
import pytest

from canflock.sim_bus.config import BusConfig, Delay, Faults, Interference
from canflock.sim_bus.schedule import Schedule, Stream, frame_schedule
from canflock.sim_bus.timing import frame_bits
from canflock.sim_bus.virtual_time import VirtualSegment

DT = 1e-3
UNTIL = 2.0
NODES = ("leader", "m1", "m2", "sup")
RECEIVERS = ("m1", "m2")


def traffic(until: float = UNTIL) -> list[Stream]:
    """A leader at 1 kHz, two motors at phases 1/3 and 2/3 with a state every tick and an aux
    frame every 10, heartbeats every 100 ms (a small rig)."""
    k = np.arange(round(until / DT) + 1)
    ref = k * DT
    out = [Stream("reference", "leader", 0x080, 8, ref, track=True)]
    out.append(Stream("hb-leader", "leader", 0x740, 2, ref[::100]))
    for i in (1, 2):
        t = i / 3 * DT + k * DT
        t = t[t <= until]
        out.append(Stream(f"state-{i}", f"m{i}", 0x180 + i, 8, t, track=True))
        out.append(Stream(f"aux-{i}", f"m{i}", 0x280 + i, 8, t[::10]))
        out.append(Stream(f"hb-{i}", f"m{i}", 0x700 + i, 2, t[::100]))
    return out


def schedule(until: float = UNTIL, streams: list[Stream] | None = None, **kw: object) -> Schedule:
    faults = kw.pop("faults", Faults())
    config = BusConfig(faults=faults, **kw)  # type: ignore[arg-type]
    return frame_schedule(config, NODES, streams or traffic(until), RECEIVERS, until)


def by_hand(config: BusConfig, streams: list[Stream], until: float) -> dict[str, np.ndarray]:
    """The same traffic sent through python-can buses on a VirtualSegment, in lockstep (the
    bus advanced to each instant before each node sends); an instance carries its index."""
    seg = VirtualSegment(config)
    buses = {name: seg.connect(name) for name in NODES}
    rank = {name: k for k, name in enumerate(NODES)}
    ev = sorted(
        (float(t), rank[s.node], k, m)
        for k, s in enumerate(streams)
        for m, t in enumerate(s.release_s)
    )
    last = None
    for t, node, k, m in ev:
        if (t, node) != last:
            seg.advance_to(t)
            last = (t, node)
        s = streams[k]
        data = m.to_bytes(s.length, "little")  # big enough for the counts here
        buses[s.node].send(can.Message(arbitration_id=s.frame_id, data=data, is_extended_id=False))
    seg.advance_to(until)
    out: dict[str, np.ndarray] = {}
    for r, name in enumerate(RECEIVERS):
        while (msg := buses[name].recv(0.0)) is not None:
            s = next(x for x in streams if x.frame_id == msg.arbitration_id)
            if s.track:
                arr = out.setdefault(s.name, np.full((len(RECEIVERS), s.release_s.size), np.nan))
                arr[r, int.from_bytes(msg.data, "little")] = msg.timestamp
    for b in buses.values():
        b.shutdown()
    return out


def test_the_schedule_is_a_virtual_segment_driven_in_lockstep() -> None:
    faults = Faults(delay=Delay("uniform", low_s=0.0, high_s=0.002), loss=0.2, seed=11)
    config = BusConfig(faults=faults)
    streams = traffic(0.5)
    sched = frame_schedule(config, NODES, streams, RECEIVERS, 0.5)
    want = by_hand(config, streams, 0.5)
    for name, got in want.items():
        d = np.array(sched.streams[name].deliver_s)
        d[d > 0.5] = np.nan  # decided, but not yet delivered when the segment stopped
        np.testing.assert_array_equal(d, got)


def test_a_fixed_delay_shifts_every_delivery_by_exactly_that() -> None:
    base = schedule()
    late = schedule(faults=Faults(delay=Delay("fixed", value_s=0.002)))
    for name in ("reference", "state-1", "state-2"):
        a, b = base.streams[name], late.streams[name]
        np.testing.assert_array_equal(a.end_s, b.end_s)  # the wire is the same
        got = np.isfinite(a.deliver_s)  # not the sender's own row
        assert np.array_equal(got, np.isfinite(b.deliver_s)) and got.sum() > 1000
        np.testing.assert_allclose(b.deliver_s[got] - a.deliver_s[got], 0.002, rtol=0, atol=1e-15)


@pytest.mark.parametrize("p", [0.05, 0.2])
def test_loss_p_loses_about_p_of_the_frames(p: float) -> None:
    sched = schedule(faults=Faults(loss=p, seed=3))
    lost = np.concatenate([d.lost[d.sent] for d in sched.streams.values()])
    n = lost.size
    assert abs(lost.mean() - p) < 4 * math.sqrt(p * (1 - p) / n)  # 4 sigma of a binomial
    assert sched.stats.lost_frames == lost.sum()
    ref = sched.streams["reference"]
    assert np.all(np.isnan(ref.deliver_s[:, ref.lost]))  # lost for every receiver
    assert np.all(np.isfinite(ref.deliver_s[:, ~ref.lost & ref.sent]))


def test_the_bus_load_is_the_frames_on_the_wire() -> None:
    sched = schedule()
    bits = sum(frame_bits(s.length) * int(sched.streams[s.name].sent.sum()) for s in traffic())
    assert sched.stats.frames == sum(int(d.sent.sum()) for d in sched.streams.values())
    assert sched.stats.load == pytest.approx(bits / 1e6 / UNTIL, rel=1e-12)


def test_interference_at_a_share_raises_the_load_by_that_share() -> None:
    base = schedule().stats.load
    noisy = Faults(interference=(Interference(0x7F0, share=0.2),))  # the lowest priority
    assert schedule(faults=noisy).stats.load - base == pytest.approx(0.2, abs=0.005)


@pytest.mark.parametrize("bitrate", [1_000_000, 500_000, 250_000])
def test_latency_is_at_least_one_frame_time(bitrate: int) -> None:
    sched = schedule(bitrate=bitrate, until=0.5)
    ref = sched.streams["reference"]
    latency = ref.deliver_s - ref.release_s
    frame_s = frame_bits(8) / bitrate
    assert np.nanmin(latency) == pytest.approx(frame_s, rel=1e-9)  # an idle bus: exactly
    assert np.all(latency[np.isfinite(latency)] >= frame_s * (1 - 1e-12))


def test_same_seed_same_schedule_other_seed_other_losses() -> None:
    faults = Faults(delay=Delay("normal", mean_s=0.001, std_s=0.0005), loss=0.1, seed=5)
    a, b = schedule(faults=faults), schedule(faults=faults)
    c = schedule(faults=Faults(delay=faults.delay, loss=0.1, seed=6))
    for name, d in a.streams.items():
        np.testing.assert_array_equal(d.deliver_s, b.streams[name].deliver_s)
        np.testing.assert_array_equal(d.lost, b.streams[name].lost)
    assert not np.array_equal(a.streams["reference"].lost, c.streams["reference"].lost)


def test_nodes_hand_over_in_their_order_at_a_common_instant() -> None:
    """As in lockstep, the bus runs up to t before each node's step at t: the first node's
    frame takes the idle bus at t even if the second's identifier is lower."""
    streams = [
        Stream("low-prio", "leader", 0x300, 8, np.array([0.0]), track=True),
        Stream("high-prio", "m1", 0x100, 8, np.array([0.0]), track=True),
    ]
    sched = frame_schedule(BusConfig(), NODES, streams, RECEIVERS, 0.01)
    t8 = frame_bits(8) / 1e6
    assert sched.streams["low-prio"].start_s[0] == 0.0
    assert sched.streams["high-prio"].start_s[0] == pytest.approx(t8)


def test_untracked_streams_load_the_bus_and_bad_input_is_refused() -> None:
    sched = schedule(until=0.2)
    assert sched.streams["aux-1"].deliver_s.shape == (2, 0)
    assert np.all(sched.streams["aux-1"].sent)
    assert sched.row("m2") == 1
    with pytest.raises(ValueError, match="unknown node"):
        frame_schedule(BusConfig(), NODES, [Stream("x", "nobody", 1, 8, np.zeros(1))], (), 1.0)
    with pytest.raises(ValueError, match="increasing"):
        frame_schedule(BusConfig(), NODES, [Stream("x", "m1", 1, 8, np.array([1.0, 0.5]))], (), 1.0)
    with pytest.raises(ValueError, match="receiver"):
        frame_schedule(BusConfig(), NODES, [], ("nobody",), 1.0)


def test_a_full_transmit_queue_drops_instances() -> None:
    """A babbling idiot at the top priority holds the bus: frames queue, then overflow."""
    faults = Faults(interference=(Interference(0x001, share=1.0),))
    sched = schedule(until=0.2, faults=faults, tx_queue=8)
    ref = sched.streams["reference"]
    assert not ref.sent.any() and np.all(np.isnan(ref.deliver_s))
    assert sched.stats.tx_overflow > 0
