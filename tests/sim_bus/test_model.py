"""The bus model: arbitration, wire timing, faults and statistics, in model time."""

from __future__ import annotations

import dataclasses
import math

import pytest

from canflock.sim_bus.config import BusConfig, BusOff, Delay, Faults, Interference
from canflock.sim_bus.model import BUS_OFF, PASSIVE, BusModel, Frame
from canflock.sim_bus.timing import frame_bits

T8 = frame_bits(8) / 1_000_000  # 135 bits at 1 Mbit/s


def model(**faults: object) -> BusModel:
    return BusModel(BusConfig(faults=Faults(**faults)))  # type: ignore[arg-type]


def frame(ident: int, n: int = 8) -> Frame:
    return Frame(ident, bytes(n))


def test_lowest_identifier_wins_and_frames_are_back_to_back() -> None:
    """Arbitration between the heads of the nodes' queues; a node's own frames leave in the
    order it sent them (first in, first out, as a SocketCAN socket's), so a's 0x200 waits
    behind its 0x300."""
    m = model()
    a, b, rx = m.add_node("a"), m.add_node("b"), m.add_node("rx")
    m.enqueue(a, frame(0x300), 0.0)
    m.enqueue(b, frame(0x100), 0.0)
    m.enqueue(a, frame(0x200), 0.0)
    got = [d for d in m.advance(1.0) if d.receiver == rx]
    assert [d.frame.arbitration_id for d in got] == [0x100, 0x300, 0x200]
    assert [d.deliver_s for d in got] == pytest.approx([T8, 2 * T8, 3 * T8])
    assert m.stats.frames == 3 and m.load() == pytest.approx(3 * T8)


def test_non_preemptive_a_higher_priority_frame_waits_for_the_bus() -> None:
    m = model()
    a, b, rx = m.add_node("a"), m.add_node("b"), m.add_node("rx")
    m.enqueue(a, frame(0x700), 0.0)
    out = m.advance(T8 / 3)  # 0x700 is on the wire (its delivery is decided at its start)
    m.enqueue(b, frame(0x001), T8 / 3)
    got = [d for d in out + m.advance(1.0) if d.receiver == rx]
    assert [d.frame.arbitration_id for d in got] == [0x700, 0x001]
    assert got[1].start_s == pytest.approx(T8)
    assert m.stats.max_queueing_s == pytest.approx(T8 - T8 / 3)


def test_sender_gets_its_own_echo_only_when_asked() -> None:
    m = model()
    a = m.add_node("a", receive_own=True)
    b = m.add_node("b")
    m.enqueue(a, frame(0x10), 0.0)
    m.enqueue(b, frame(0x20), 0.0)
    out = m.advance(1.0)
    assert {(d.receiver, d.frame.arbitration_id, d.own) for d in out} == {
        (b, 0x10, False),
        (a, 0x10, True),
        (a, 0x20, False),
    }


def test_loss_drops_a_frame_for_every_receiver() -> None:
    m = model(loss=1.0)
    a, b = m.add_node("a", receive_own=True), m.add_node("b")
    m.enqueue(a, frame(0x10), 0.0)
    out = m.advance(1.0)
    assert [(d.receiver, d.own) for d in out] == [(a, True)]
    assert m.stats.lost_frames == 1 and m.nodes[b].stats.rx_frames == 0


def test_error_frames_retransmit_count_and_reach_bus_off() -> None:
    m = model(error_rate=0.999999, seed=1)
    a, b = m.add_node("a"), m.add_node("b")
    m.enqueue(a, frame(0x10), 0.0)
    node = m.nodes[a]
    t = 0.0
    while node.stats.bus_off_count == 0 and t < 0.1:
        t += 1e-4
        m.advance(t)
    assert m.stats.error_frames >= 16  # 8 per error: past 127 passive, past 255 bus-off
    assert node.state == BUS_OFF and node.stats.bus_off_count == 1
    assert m.nodes[b].rec > 0 and m.nodes[b].stats.rx_frames == 0
    assert not m.enqueue(a, frame(0x11), t)  # a bus-off node cannot send
    m.set_faults(Faults())
    m.advance(t + 0.01)  # 128 x 11 bits = 1.408 ms later it is back, counters reset
    assert node.state != BUS_OFF and node.tec == 0
    assert m.enqueue(a, frame(0x12), t + 0.01)


def test_occasional_errors_delay_but_deliver() -> None:
    m = model(error_rate=0.3, seed=3)
    a, b = m.add_node("a"), m.add_node("b")
    for k in range(50):
        m.enqueue(a, frame(0x100 + k), 0.0)
    got = [d for d in m.advance(1.0) if d.receiver == b]
    assert len(got) == 50  # every frame arrives, in order
    assert [d.frame.arbitration_id for d in got] == [0x100 + k for k in range(50)]
    assert m.stats.error_frames > 5
    assert m.nodes[a].state in ("error_active", PASSIVE)


def test_forced_bus_off_flushes_the_queue_and_recovers() -> None:
    cfg = BusConfig(faults=Faults(bus_off=(BusOff("a", at_s=0.001, recover_after_s=0.004),)))
    m = BusModel(cfg)
    a, b = m.add_node("a"), m.add_node("b")
    for k in range(20):
        m.enqueue(a, frame(0x100 + k), 0.0)
    got = [d for d in m.advance(0.003) if d.receiver == b]
    assert len(got) < 20 and m.nodes[a].state == BUS_OFF
    assert m.nodes[a].stats.flushed_bus_off == 20 - len(got) - (1 if m.nodes[a].queue else 0)
    m.advance(0.006)
    assert m.nodes[a].state != BUS_OFF


def test_delay_keeps_order_per_receiver() -> None:
    m = model(delay=Delay(kind="uniform", low_s=0.0, high_s=0.01), seed=5)
    a, b = m.add_node("a"), m.add_node("b")
    for k in range(100):
        m.enqueue(a, frame(0x100), k * 1e-4)
    got = [d for d in m.advance(1.0) if d.receiver == b]
    times = [d.deliver_s for d in got]
    assert times == sorted(times)
    assert all(d.deliver_s >= d.end_s for d in got)
    assert max(d.deliver_s - d.end_s for d in got) > 0.005


def test_interference_takes_its_share_of_the_bus() -> None:
    babbler = Interference(arbitration_id=0x001, share=0.5, name="babbler")
    m = BusModel(BusConfig(faults=Faults(interference=(babbler,))))
    rx = m.add_node("rx")
    m.advance(0.1)
    assert m.load() == pytest.approx(0.5, abs=0.02)
    assert m.nodes[rx].stats.rx_frames == pytest.approx(0.05 / T8, rel=0.05)


def test_a_babbling_idiot_starves_lower_priorities() -> None:
    babbler = Interference(arbitration_id=0x000, share=1.0, name="babbler")
    m = BusModel(BusConfig(faults=Faults(interference=(babbler,))))
    a, rx = m.add_node("a"), m.add_node("rx")
    m.enqueue(a, frame(0x080), 0.0)
    got = [d for d in m.advance(0.05) if d.receiver == rx and d.frame.sender == a]
    assert got == [] and m.load() > 0.95


def test_tx_queue_overflow_is_counted() -> None:
    m = BusModel(dataclasses.replace(BusConfig(), tx_queue=4))
    a = m.add_node("a")
    ok = [m.enqueue(a, frame(0x10), 0.0) for _ in range(6)]
    assert ok == [True] * 4 + [False] * 2
    assert m.nodes[a].stats.tx_overflow == 2


def test_snapshot_is_plain_data() -> None:
    m = model()
    a, _ = m.add_node("a"), m.add_node("b")
    m.enqueue(a, frame(0x10), 0.0)
    m.advance(0.01)
    snap = m.snapshot()
    assert snap["frames"] == 1 and snap["load"] == pytest.approx(T8 / 0.01)
    assert snap["nodes"]["0:a"]["tx_frames"] == 1  # type: ignore[index]


def test_a_periodic_sender_on_an_idle_bus_never_queues_a_frame_time() -> None:
    """Queueing delay is the model's: 1 kHz alone on the bus waits for nothing."""
    m = model()
    a, _ = m.add_node("a"), m.add_node("rx")
    for k in range(200):
        m.advance(k * 1e-3)
        m.enqueue(a, frame(0x100), k * 1e-3)
    m.advance(1.0)
    q = m.snapshot()["queueing_s"]
    assert m.stats.frames == 200 and q["max"] < T8  # type: ignore[index]
    assert m.load_active() == pytest.approx(200 * T8 / (0.199 + T8))


def test_a_saturated_bus_starves_the_lowest_identifier_as_the_analysis_says() -> None:
    """Nine 8-byte frames per ms (the 8-follower demo at 1 kHz) offer 1.2 ms of wire per ms:
    the lowest-priority stream has no bound and waits as long as the run lasts (what the demo's
    bus.json showed), the others keep theirs; load_active says the bus was saturated."""
    from canflock.sim_bus.analysis import FrameSpec, analyze

    ids = [0x080, *range(0x181, 0x189)]
    bounds = analyze([FrameSpec(f"{i:x}", i, 8, 1e-3) for i in ids], 1_000_000).frames
    assert [math.isinf(b.R_s) for b in bounds] == [False] * 7 + [True] * 2
    m = model()
    nodes = {i: m.add_node(f"{i:x}") for i in ids}
    for k in range(100):
        m.advance(k * 1e-3)
        for i in ids:
            m.enqueue(nodes[i], frame(i), k * 1e-3)
    m.advance(0.1)
    assert m.load_active() == pytest.approx(1.0)
    assert m.nodes[nodes[0x188]].stats.tx_frames < 10  # starved
    assert m.stats.max_queueing_s > 0.05  # half the run: it grows with the run
    assert m.nodes[nodes[0x080]].stats.tx_frames == 100
