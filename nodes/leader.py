"""``canflock leader``: the leader process, broadcasting the reference on the bus.

From the start command on, every reference period it sends the Reference frame (E2E counter
and CRC): for an ``ideal`` leader theta_0 = f(t) and its speed from the scenario's reference
profile; for a ``motor`` leader (the paper's M0) its own plant, with its own controller
tracking f(t), and the measured angle and speed. The Reference is the leader's TPDO1
(0x1C0), sent in NMT operational only. It sends its heartbeat and obeys the NMT master (the
supervisor: start, stop, pre-operational).
"""

from __future__ import annotations

import argparse
import math
from typing import Any

import can
import numpy as np

from canflock.control.reference import ProfileError, evaluate_reference
from canflock.nodes.node import NodeBase, SampleLog
from canflock.nodes.scheduler import LoopStats, loop_line
from canflock.nodes.shell import run_node, ticks
from canflock.protocol import ids
from canflock.protocol.e2e import Accepted
from canflock.protocol.ids import NmtState
from canflock.rig.rig import Rig, leader_scenario
from canflock.rig.scenario_file import load_rig
from canflock.sim_bus.capabilities import bus_time

LOG_COLUMNS = ("t", "counter", "sent_at", "theta", "omega", "target")


class LeaderNode(NodeBase):
    """The leader of a rig on ``bus`` (see the module docstring)."""

    def __init__(self, rig: Rig, bus: can.BusABC, now: float) -> None:
        super().__init__("leader", ids.LEADER_NODE, bus, rig.network.heartbeat_ms / 1000.0)
        self.rig = rig
        self.period_s = 1.0 / rig.reference_hz
        self.origin_s = now
        self.t0: float | None = None
        self.j = 0  # reference period index (from the start command)
        self.frames = 0
        self.reference = rig.scenario.reference
        self.motor = rig.leader.kind == "motor"
        if self.motor:  # the compiled law and plant (numba) only for a motor leader
            from canflock.control.law import Law
            from canflock.control.plant_runner import PlantRunner

            ls = leader_scenario(rig)
            self.plant = PlantRunner(ls, 1)
            self.law = Law(ls.controller, ls.adjacency, 1, self.period_s)
            self._theta = np.zeros(2)
            self._omega = np.zeros(2)
            self._plant_period = 0
            self._u = 0.0
            # compile or load the numerics now, not on the first tick
            self.law.warm_up(1, self._theta, self._omega)
            self.plant.warm_up()
        self.reference_not_finite = 0  # periods whose f(t) was NaN or inf (the last held)
        self._last_ref = (0.0, 0.0)
        self._reference(0.0)
        self.log = SampleLog(LOG_COLUMNS)
        bus.set_filters([{"can_id": ids.NMT_ID, "can_mask": 0x7FF, "extended": False}])

    def step(self, now: float) -> None:
        """One reference period at time ``now``."""
        for msg, result in self.poll(now):
            if isinstance(result, Accepted) and msg.arbitration_id == ids.NMT_ID:
                self.handle_nmt(result.value, msg.timestamp, now)
        if self.done:
            return
        if self.t0 is None or self.nmt_state != NmtState.OPERATIONAL:
            self.heartbeat(now)
            return
        j = max(self.j, round((now - self.t0) / self.period_s))  # skipped ticks stay skipped
        t = j * self.period_s
        xd, vd = self._reference(t)
        if self.motor:
            theta, omega = self.plant.state.theta, self.plant.state.omega
            self._theta[:] = (xd, theta)
            self._omega[:] = (vd, omega)
            u = self.law(1, self._theta, self._omega)
            while self._plant_period < j:  # periods missed: the plant ran on with u held
                self.plant.advance(self._u, self._plant_period)
                self._plant_period += 1
            self._u = u if math.isfinite(u) else 0.0
            self.plant.advance(self._u, j)
            self._plant_period = j + 1
        else:
            theta, omega = float(xd), float(vd)
        counter = self.sender.next_counter(ids.REFERENCE_ID)
        sent_at = self.bus_now(now)
        self.send_protected(ids.REFERENCE_ID, {"angle_rad": theta, "speed_rad_s": omega})
        self.log.append(t, counter, sent_at, theta, omega, float(xd))
        self.frames += 1
        self.j = j + 1
        self.heartbeat(now)
        self.cut_samples()

    def _reference(self, t: float) -> tuple[float, float]:
        """f(t) and its speed; a profile that gives a value that is not finite or raises (a
        plugin's, past what the check before the run evaluated) is counted, and the last finite
        value is sent again."""
        try:
            xd, vd, _ = evaluate_reference(self.reference, np.array([t]))[:, 0]
        except ProfileError:  # a plugin's evaluate raised at this t: counted as well
            xd = vd = math.nan
        if math.isfinite(xd) and math.isfinite(vd):
            self._last_ref = (float(xd), float(vd))
        else:
            self.reference_not_finite += 1
        return self._last_ref

    def bus_now(self, fallback: float) -> float:
        """The shared clock right now (the tick time in lockstep use)."""
        return bus_time(self.bus, fallback)

    def start(self, at: float) -> None:
        """The first NMT start: the reference's t = 0 is the start frame's time."""
        if self.t0 is None:
            self.t0 = at
            self.origin_s = at

    def statistics(self, loop: dict[str, Any] | None) -> dict[str, Any]:
        return {
            "name": self.name,
            "kind": self.rig.leader.kind,
            "t0": self.t0,
            "frames_sent": self.frames,
            "periods": self.j,
            "reference_not_finite": self.reference_not_finite,
            "frames": self.counters(),
            "loop": loop,
        }

    def sample_logs(self) -> dict[str, SampleLog]:
        return {"ref": self.log}

    def sample_constants(self) -> dict[str, np.ndarray]:
        return {"t0": np.array([self.t0 if self.t0 is not None else math.nan])}

    def report(self, loop: LoopStats | None) -> str:
        """The summary line: frames sent and the loop's timing (and a reference that was not
        finite)."""
        bad = (
            f"; the reference was NaN or inf in {self.reference_not_finite} periods (the last "
            "finite value held)"
            if self.reference_not_finite
            else ""
        )
        return f"{self.name}: {self.frames} reference frames{bad}; {loop_line(loop)}"


def main(args: argparse.Namespace) -> int:
    """``canflock leader``: run until STOP, SIGINT or SIGTERM."""
    return run_node(
        args,
        "leader",
        lambda p: LeaderNode(p.rig, p.bus, p.clock.now()),
        ticks,
        rig=lambda: load_rig(args.scenario, args.overrides),
        bus_url=args.bus,
        realtime=True,
    )
