"""The multi-host rig (issue 8): three hosts and a router, one machine, network namespaces.

Layout (``canflock.host.netns.star``), each host on its own simulated CAN segment and run
directory (Unix sockets are not separated by namespaces)::

    R  zenoh router listening on 10.77.1.1, 10.77.2.1, 10.77.3.1 (port 7447), no scouting
    A  10.77.1.2  bus a, leader, gateway a, supervise (waits for bridge and recorder on zenoh)
    B  10.77.2.2  bus b, motor 1 and motor 2, gateway b
    C  10.77.3.2  bus c, gateway c, bridge, record -> rig.rrd

The followers converge on the leader's reference carried across two gateways; cutting B's
link brings them to their safe stop (EMCY, status SAFE_STOP), restoring it resumes them. The
test watches B's segment from here (its socket is reachable) and asserts on data only.
Needs root and iproute2: without them it fails and says so.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import pytest

from canflock.host.netns import Netns, NetnsError, check_permitted, list_namespaces, star
from canflock.nodes.samples import read_samples
from canflock.protocol import ids
from canflock.protocol.codec import codec
from canflock.recording.read import read_rrd
from canflock.rig import scenario_file

pytestmark = [pytest.mark.slow, pytest.mark.netns]

PORT = 7447  # each namespace has its own port space
CLI = [sys.executable, "-m", "canflock.cli"]
FOLLOWERS = (1, 2)
RUNNING, SAFE_STOP = int(ids.MotorStatus.RUNNING), int(ids.MotorStatus.SAFE_STOP)


@pytest.fixture
def net() -> Iterator[tuple[Netns, dict[str, str]]]:
    """R, A, B, C with a per-run suffix; every namespace gone afterwards, even on failure."""
    try:
        check_permitted()
    except NetnsError as exc:
        pytest.fail(f"the multi-host test needs network namespaces: {exc}")
    suffix = f"cf{uuid.uuid4().hex[:6]}"
    netns = Netns(suffix)
    # a SIGTERM (a CI timeout) ends the test through its finalizers, not around them
    old = signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    try:
        links = star(netns, "r", ["a", "b", "c"])
        yield netns, {h: link.ip_a for h, link in links.items()}
    finally:
        signal.signal(signal.SIGTERM, old)
        netns.close()
        left = [n for n in list_namespaces() if n.endswith(f"-{suffix}")]
        assert not left, f"namespaces left behind: {left}"


@dataclass
class Procs:
    """The rig's processes, each in its namespace, logs in ``logs``; all ended by ``close``."""

    net: Netns
    logs: Path
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)
    files: list[IO[bytes]] = field(default_factory=list)

    def start(self, name: str, host: str, argv: list[str], run_dir: Path | None = None) -> None:
        log = (self.logs / f"{name}.log").open("wb")
        self.files.append(log)
        env = {"CANFLOCK_RUN_DIR": str(run_dir)} if run_dir else {}
        self.procs[name] = self.net.popen(
            host, [*CLI, *argv], env=env, stdout=log, stderr=subprocess.STDOUT
        )

    def check_alive(self) -> None:
        dead = {n: p.returncode for n, p in self.procs.items() if p.poll() is not None}
        assert not dead, f"died: {dead}; logs: {self.tail(*dead)}"

    def stop(self, *names: str, timeout: float = 30.0) -> dict[str, int]:
        """SIGTERM ``names`` and wait; their exit codes (killed after ``timeout``: -9)."""
        for n in names:
            if self.procs[n].poll() is None:
                self.procs[n].send_signal(signal.SIGTERM)
        codes = {}
        for n in names:
            try:
                codes[n] = self.procs[n].wait(timeout)
            except subprocess.TimeoutExpired:
                self.procs[n].kill()
                codes[n] = self.procs[n].wait()
        return codes

    def tail(self, *names: str) -> str:
        return "\n".join(
            f"--- {n}\n" + (self.logs / f"{n}.log").read_text(errors="replace")[-2000:]
            for n in names
        )

    def close(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
        for f in self.files:
            f.close()


@dataclass
class BusWatch:
    """B's segment as seen from here: the followers' status as their last StateAux flags
    say it (running, extrapolating or in the safe stop), EMCY and State frames counted per
    follower."""

    bus: Any
    status: dict[int, int] = field(default_factory=dict)
    emcy: Counter[int] = field(default_factory=Counter)
    states: Counter[int] = field(default_factory=Counter)

    def poll(self) -> None:
        c = codec()
        until = time.monotonic() + 0.1  # a bounded drain: the bus never falls silent
        while time.monotonic() < until and (msg := self.bus.recv(0.05)) is not None:
            for n in FOLLOWERS:
                if msg.arbitration_id == ids.aux_id(n):
                    flags = c.by_id(msg.arbitration_id).decode(msg.data).flags
                    self.status[n] = int(
                        ids.MotorStatus.SAFE_STOP
                        if flags & ids.StateFlags.SAFE_STOP
                        else ids.MotorStatus.EXTRAPOLATING
                        if flags & ids.StateFlags.EXTRAPOLATING
                        else ids.MotorStatus.RUNNING
                    )
                elif msg.arbitration_id == ids.emcy_id(n):
                    self.emcy[n] += 1
                elif msg.arbitration_id == ids.state_id(n):
                    self.states[n] += 1

    def wait(self, what: str, pred: Callable[[], bool], procs: Procs, within: float) -> None:
        """Poll until ``pred()``; fail after ``within`` seconds (a generous deadline)."""
        deadline = time.monotonic() + within
        while not pred():
            procs.check_alive()
            if time.monotonic() > deadline:
                pytest.fail(f"not reached within {within:g} s: {what} (seen {self})")
            self.poll()


def zenoh_nodes(netns: Netns, host: str, router_ip: str, rig: str) -> set[str]:
    """The presence tokens of ``rig`` as a fresh client in ``host`` sees them now."""
    code = (
        "import sys\n"
        "from canflock.nodes.zsession import open_session, rig_key\n"
        "s = open_session('client', [sys.argv[1]])\n"
        "r = s.liveliness().get(rig_key(sys.argv[2], 'nodes', '*'), timeout=2.0)\n"
        "print(' '.join(str(x.ok.key_expr).rsplit('/', 1)[-1] for x in r if x.ok is not None))\n"
        "s.close()\n"
    )
    res = netns.run(host, [sys.executable, "-c", code, f"tcp/{router_ip}:{PORT}", rig])
    assert res.returncode == 0, res.stderr
    return set(res.stdout.split())


def _router_config(path: Path, ips: list[str]) -> Path:
    cfg = {
        "mode": "router",
        "listen": {"endpoints": [f"tcp/{ip}:{PORT}" for ip in ips]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    path.write_text(json.dumps(cfg))
    return path


def _wait_for_socket(path: Path, procs: Procs, within: float = 30.0) -> None:
    deadline = time.monotonic() + within
    while not path.exists():
        procs.check_alive()
        assert time.monotonic() < deadline, f"no bus socket {path}"
        time.sleep(0.05)


def test_multihost_rig_cut_and_restore(net: tuple[Netns, dict[str, str]], tmp_path: Path) -> None:
    netns, router_ip = net
    t_begin = time.monotonic()
    _, data = scenario_file.load_raw("set-a")
    # 250 Hz and a 0.5 s extrapolation: a loaded host's stalls are no reference timeouts, the
    # cut of B's link is (and the rig behaves the same, for a quarter of the CPU)
    data = scenario_file.apply_overrides(
        data, ["rates.control_hz=250", "network.extrapolate_s=0.5"]
    )
    data = scenario_file.scale_followers(data, len(FOLLOWERS))
    data.setdefault("scenario", {})["duration_s"] = 600.0  # the test decides when to stop
    import tomli_w

    scen = tmp_path / "scenario.toml"
    scen.write_bytes(tomli_w.dumps(data).encode())
    rig_cfg = scenario_file.load_rig(str(scen))
    control_hz = rig_cfg.scenario.rates.control_hz
    rig = f"mh{uuid.uuid4().hex[:6]}"
    logs = tmp_path / "logs"
    logs.mkdir()
    run = {h: tmp_path / f"run-{h}" for h in "abc"}
    out = {h: tmp_path / h / "nodes" for h in "abc"}
    for h in "abc":
        run[h].mkdir()
        out[h].mkdir(parents=True)
    procs = Procs(netns, logs)
    watch_bus = None
    try:
        cfg = _router_config(tmp_path / "router.json5", list(router_ip.values()))
        procs.start("router", "r", ["zenoh-router", "--zenoh-config", str(cfg)])
        for h in "abc":
            procs.start(f"bus-{h}", h, ["bus", "serve", h, str(scen), "--quiet"],
                        run[h])  # fmt: skip
        for h in "abc":
            _wait_for_socket(run[h] / f"{h}.sock", procs)
        zc = {h: ["--rig", rig, "--connect", f"tcp/{router_ip[h]}:{PORT}"] for h in "abc"}
        for h in "abc":
            procs.start(f"gateway-{h}", h, ["gateway", str(scen), "--bus", f"simbus:{h}",
                                                "--segment", h, *zc[h]], run[h])  # fmt: skip
        procs.start("bridge", "c", ["bridge", str(scen), "--bus", "simbus:c", *zc["c"]], run["c"])
        procs.start("record", "c", ["record", str(scen), *zc["c"],
                                    "--out", str(tmp_path / "rig.rrd")])  # fmt: skip
        for n in FOLLOWERS:
            procs.start(f"motor-{n}", "b", ["motor", str(scen), "--id", str(n), "--bus",
                                            "simbus:b", "--out", str(out["b"])], run["b"])  # fmt: skip
        procs.start("leader", "a", ["leader", str(scen), "--bus", "simbus:a",
                                    "--out", str(out["a"])], run["a"])  # fmt: skip
        procs.start("supervise", "a", [
            "supervise", str(scen), "--bus", "simbus:a", "--rig", rig,
            "--connect", f"tcp/{router_ip['a']}:{PORT}", "--wait-for", "bridge",
            "--wait-for", "recorder", "--start-timeout", "120", "--status-every", "1",
        ], run["a"])  # fmt: skip

        from canflock.sim_bus.url import open_bus

        watch_bus = open_bus(f"simbus:{run['b'] / 'b.sock'}")
        watch = BusWatch(watch_bus)

        def every(status: int) -> Callable[[], bool]:
            return lambda: all(watch.status.get(n) == status for n in FOLLOWERS)

        # 1. started (START came from A through two gateways) and tracking
        watch.wait("followers RUNNING", every(RUNNING), procs, 180)
        base = Counter(watch.states)
        watch.wait("3 s of State frames", lambda: all(
            watch.states[n] - base[n] >= 3 * control_hz for n in FOLLOWERS), procs, 120)  # fmt: skip
        t_cut = time.monotonic()
        # 2. cut B off: no references, safe stop with EMCY
        netns.set_link("b", "to-r", False)
        emcy0 = Counter(watch.emcy)
        watch.wait("followers SAFE_STOP", every(SAFE_STOP), procs, 60)
        watch.wait("EMCY from each follower",
                   lambda: all(watch.emcy[n] > emcy0[n] for n in FOLLOWERS), procs, 30)  # fmt: skip
        # hold the cut until zenoh has noticed (the lease expired: gateway-b's token gone)
        deadline = time.monotonic() + 90
        while "gateway-b" in (seen := zenoh_nodes(netns, "c", router_ip["c"], rig)):
            watch.poll()
            assert time.monotonic() < deadline, f"gateway-b still present after the cut: {seen}"
        t_lease = time.monotonic()
        # 3. restore: the gateway's session reconnects, the followers resume
        netns.set_link("b", "to-r", True)
        deadline = time.monotonic() + 120
        while "gateway-b" not in (seen := zenoh_nodes(netns, "c", router_ip["c"], rig)):
            watch.poll()
            procs.check_alive()
            assert time.monotonic() < deadline, (
                f"gateway-b did not reconnect to the router after the link came back: {seen}\n"
                + procs.tail("gateway-b")
            )
        watch.wait("followers RUNNING again", every(RUNNING), procs, 120)
        t_resumed = time.monotonic()
        base = Counter(watch.states)
        watch.wait("5 s of State frames after the resume", lambda: all(
            watch.states[n] - base[n] >= 5 * control_hz for n in FOLLOWERS), procs, 120)  # fmt: skip
        # 4. stop: supervise sends STOP (through the gateways), the nodes write their outputs
        sup_code = procs.stop("supervise", timeout=60)["supervise"]
        nodes = ["leader", *(f"motor-{n}" for n in FOLLOWERS)]
        for n in nodes:  # they end on STOP by themselves; SIGTERM only as a fallback
            try:
                procs.procs[n].wait(30)
            except subprocess.TimeoutExpired:
                procs.stop(n)
        rec_code = procs.stop("record", timeout=60)["record"]
        procs.stop("bridge", "gateway-a", "gateway-b", "gateway-c", "bus-a", "bus-b", "bus-c",
                   "router")  # fmt: skip
    finally:
        if watch_bus is not None:
            watch_bus.shutdown()
        procs.close()
    t_end = time.monotonic()
    print(f"timings: start+track {t_cut - t_begin:.1f} s, cut until lease expiry "
          f"{t_lease - t_cut:.1f} s, restore until RUNNING {t_resumed - t_lease:.1f} s, "
          f"total {t_end - t_begin:.1f} s")  # fmt: skip
    sup_log = (logs / "supervise.log").read_text()
    # the supervisor saw B's followers go silent during the cut, so it exits 1, not 0
    assert sup_code == 1 and "motor-1 went silent" in sup_log, sup_log[-2000:]
    assert rec_code == 0, procs.tail("record")
    # gateway-b's final statistics (its last stdout line): the frames lost in the cut are
    # counted as a gap in the sequence of A's puts, none were reordered
    last = (logs / "gateway-b.log").read_text().strip().splitlines()[-1]
    gw = json.loads(last[last.index("{") :])  # its statistics, the log line's message
    assert gw["gaps"] >= 1 and gw["missed"] > 0 and gw["reorders"] == 0, gw
    assert gw["payload_errors"] == 0 and gw["from_zenoh_frames"] > 0, gw
    for n in FOLLOWERS:
        stats = json.loads((out["b"] / f"motor-{n}.json").read_text())
        # STOP reaches B after the leader has stopped sending (one more hop): the followers
        # may extrapolate for their last few periods
        assert stats["final_status"] in ("RUNNING", "EXTRAPOLATING"), stats
        assert stats["frames"]["accepted"] > 0 and stats["safe_stops"] >= 1, stats
        assert stats["emcy_sent"] >= 1, stats
        s = read_samples(out["b"], f"motor-{n}")
        assert s is not None
        status = s["sample_status"]
        stops = np.flatnonzero(status == SAFE_STOP)
        assert stops.size > 0, f"motor-{n}: no SAFE_STOP sample"
        # tracking: RUNNING, or EXTRAPOLATING between references that came late over the two
        # gateways (a reference older than 1.5 periods; on a loaded host, half the periods)
        tracking = (RUNNING, int(ids.MotorStatus.EXTRAPOLATING))
        after = status[stops[-1] + 1 :]
        assert np.isin(after, tracking).sum() > 3 * control_hz, f"motor-{n}: no resume"
        last = int(control_hz)  # the last second
        e = np.abs(s["sample_theta"][-last:] - s["sample_ref_theta"][-last:])
        assert np.isin(status[-last:], tracking).all(), f"motor-{n}: stopped at the end"
        print(
            f"motor-{n}: {stops.size} SAFE_STOP samples, {stats['emcy_sent']} EMCY, "
            f"|theta - ref| over the last second max {e.max():.5f} rad"
        )
        assert e.max() < 0.05, f"motor-{n}: tracking error {e.max():.4f} rad at the end"
    rec = read_rrd(tmp_path / "rig.rrd")
    for entity in ("/angles/theta_1", "/angles/theta_2", "/sync/E"):
        assert entity in rec, f"{entity} not recorded: {sorted(rec)}"
        assert len(rec[entity].get("bus_time", [])) > 100, entity
    for i in (1, 2):
        theta = np.array([v[0] for v in rec[f"/angles/theta_{i}"]["Scalars:scalars"]])
        assert np.isfinite(theta).all() and np.ptp(theta) > 0.1  # the follower moved
    assert os.path.exists(tmp_path / "rig.rrd")
