"""The bridge: D, E and the sync errors from the bus (lockstep), and zenoh as a real process."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from canflock.control.topology import star
from canflock.nodes.bridge import BridgeNode, SyncState
from canflock.nodes.zsession import free_port, loopback, open_session
from canflock.protocol import telemetry
from canflock.protocol.telemetry import Kind
from canflock.recording.read import read_rrd
from canflock.rig import scenario_file as sf
from tests.nodes.test_nodes_lockstep import Rig4
from tests.nodes.test_recorder import RecorderProcess

CLI = [sys.executable, "-m", "canflock.cli"]


def test_sync_state_gives_eq_4_5_6_and_the_running_J() -> None:
    rig = sf.load_rig("set-a")
    s = SyncState(rig)
    theta = [0.5, 0.4, 0.3, 0.45, 0.2]
    for i, th in enumerate(theta):
        s.update(i, th, 0.0, 0.0)
    s.t0 = 0.0
    s.compute(0.0)
    out = s.compute(0.1)
    D = out[Kind.MATRIX]
    assert (
        D.shape == (5, 5) and D[1, 0] == pytest.approx(0.4 - 0.5) and D[2, 4] == pytest.approx(0.1)
    )
    np.testing.assert_allclose(out[Kind.GRAPH], (star(4) * D).sum(axis=1))  # eq. 5
    np.testing.assert_allclose(out[Kind.GRAPH], [0, -0.1, -0.2, -0.05, -0.3])  # eq. 6
    np.testing.assert_allclose(out[Kind.SYNC], [0.1, -0.15, 0.25])  # stop reading
    np.testing.assert_allclose(out[Kind.TRACKING], [0.1, 0.2, 0.05, 0.3])
    assert out[Kind.COST][0] == pytest.approx(0.25 * 0.5 * 0.1)  # w sum|E| dt


@pytest.fixture
def rig4() -> Iterator[Rig4]:
    r = Rig4(sf.load_rig("set-a", ["scenario.duration_s=1.0"]))
    yield r
    r.close()


def test_bridge_on_the_bus_matches_the_state_frames(rig4: Rig4) -> None:
    published: list[tuple[str, bytes]] = []
    bridge = BridgeNode(
        rig4.rig, rig4.seg.connect("bridge"), lambda k, d: published.append((k, d)), 100.0, 0.0
    )
    rig4.steps.nodes.append(bridge)
    rig4.steps._k[id(bridge)] = 0
    rig4.steps._origin[id(bridge)] = 0.0
    rig4.start()
    rig4.run(0.8)
    assert bridge.state.t0 is not None and bridge.receiver.rejected == 0
    last = {k: telemetry.decode(d) for k, d in published}
    D = last["sync/matrix"].array
    th = bridge.state.theta
    np.testing.assert_allclose(D, th[:, None] - th[None, :])
    # the motors' last published states (State frames) are what the bridge holds
    for m in rig4.motors:
        assert abs(th[m.index] - m.samples.as_dict()["theta"][-1]) < 0.01
    seqs = [telemetry.decode(d).seq for k, d in published if k == "sync/matrix"]
    assert seqs == list(range(len(seqs)))  # one per tick, no gaps
    J = last["sync/J"].array[0]
    assert 0.005 < J < 0.02  # set A, 0.8 s: the transient dominates (lockstep J(1 s) ~ 0.009)
    stats = last["bus/stats"].array
    assert 0.4 < stats[0] < 1.0 and stats[4] == pytest.approx(1000, rel=0.1)


def _alive(session: zenoh.Session, key: str) -> bool:
    replies = session.liveliness().get(key, timeout=1.0)
    return any(r.ok is not None for r in replies)


def test_bridge_and_recorder_survive_the_router_going_away_and_coming_back(
    tmp_path: Path,
) -> None:
    """A real bridge and recorder on a simulated bus; the zenoh router is killed, restarted."""
    env = {**os.environ, "CANFLOCK_RUN_DIR": str(tmp_path / "run")}
    port = free_port()
    ep = loopback(port)

    def router() -> subprocess.Popen[bytes]:
        return subprocess.Popen([*CLI, "zenoh-router", "--listen", ep], env=env)

    procs = [router()]
    broker = subprocess.Popen([*CLI, "bus", "serve", "zb", "--quiet"], env=env)
    bridge = subprocess.Popen(
        [
            *CLI,
            "bridge",
            "set-a",
            "--bus",
            "simbus:zb",
            "--rig",
            "t",
            "--connect",
            ep,
            "--rate",
            "50",
        ],
        env=env,
    )
    out = tmp_path / "rec.rrd"
    recorder = RecorderProcess("record", "--rig", "t", "--connect", ep, "--followers", "4",
                               "--out", str(out), "--flush", "0.2")  # fmt: skip
    session = open_session("client", [ep])
    got: list[int] = []
    sub = session.declare_subscriber(
        "canflock/t/sync/matrix", lambda s: got.append(telemetry.decode(s.payload.to_bytes()).seq)
    )
    try:
        deadline = time.monotonic() + 60
        while not _alive(session, "canflock/t/nodes/recorder"):  # its subscriber is up
            assert time.monotonic() < deadline and recorder.proc.poll() is None
            time.sleep(0.05)
        seen = len(got)
        while len(got) < seen + 5:  # the recorder gets these too: it logs before the cut
            assert time.monotonic() < deadline and bridge.poll() is None
            time.sleep(0.05)
        procs[0].send_signal(signal.SIGKILL)
        procs[0].wait()
        time.sleep(1.0)
        before = len(got)
        procs.append(router())
        deadline = time.monotonic() + 60
        while len(got) < before + 5:
            assert time.monotonic() < deadline, "no data after the router came back"
            assert bridge.poll() is None, "the bridge died"
            time.sleep(0.05)
        assert max(got) > before  # the stream goes on; the gap is visible in the sequence
        code, stats = recorder.finish(signal.SIGINT)
        assert code == 0, "".join(recorder.err)
    finally:
        sub.undeclare()
        session.close()
        for p in (recorder.proc, bridge, broker, *procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                p.wait(timeout=20)
    assert bridge.returncode == 0
    # the recorder dropped out with the router and rejoined: the missed samples are counted,
    # and what it logged is consistent (one D per logged sample, in bus time order)
    m = stats["keys"]["sync/matrix"]
    assert m["gaps"] >= 1 and m["missed"] >= 10 and m["duplicates"] == m["out_of_order"] == 0
    D = read_rrd(out)["/matrix/D"]
    assert len(D["bus_time"]) == m["logged"] and D["bus_time"] == sorted(D["bus_time"])


def test_a_received_sample_carries_the_telemetry_encoding() -> None:
    """What the bridge puts says what it is: the subscriber sees telemetry.ENCODING (the
    recorder rejects any other) and the config answers as TOML."""
    import queue

    from canflock.nodes.bridge import CONFIG_ENCODING, _publisher

    endpoint = loopback(free_port())
    router = open_session("router", listen=[endpoint])
    client = open_session("client", [endpoint])
    got: queue.Queue[zenoh.Sample] = queue.Queue()
    sub = client.declare_subscriber("canflock/enc/**", got.put)
    try:
        publish = _publisher(router, "enc")
        payload = telemetry.encode(Kind.COST, 0, 1.0, np.ones(3))
        sample = None
        for _ in range(600):  # until the subscription has reached the router
            publish("sync/J", payload)
            try:
                sample = got.get(timeout=0.1)
                break
            except queue.Empty:
                continue
        assert sample is not None, "nothing arrived"
        assert str(sample.encoding) == telemetry.ENCODING
        assert sample.payload.to_bytes() == payload
        assert str(zenoh.Encoding(CONFIG_ENCODING)) == "application/toml"
    finally:
        sub.undeclare()
        client.close()
        router.close()
