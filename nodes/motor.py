"""``canflock motor --id N``: one follower motor as its own process.

Each control period the node reads the bus (the leader's reference, the NMT master's
commands, and the state of the followers its graph couples it to), runs its controller on the
latest valid reference, publishes its state, and advances its plant (with the scenario's
parameter variation) by one period. The plant and the control law are the control core's
(``PlantRunner``, ``kernel.law_one``): the lockstep simulator runs exactly the same numerics.

References stop: the node extrapolates from the last one (angle + speed x age) for at most
``network.extrapolate_s``, then brings its motor to a safe stop (u = -stop_gain omega / b) and
sends an emergency frame; when valid references return it resumes (and says so, EMCY "resumed").

The motor is a CANopen drive (``canflock.nodes.motor_sdo``): an SDO server over its object
dictionary (``protocol/canflock_motor.eds``), served in its own tick, through which a master
reads its state and sets its gains and limits at run time, and a CiA 402 power state machine
(``protocol/cia402.py``) whose state decides what reaches the plant: the controller's u in
operation enabled (where NMT start puts it by itself, unless a master drives the
controlword), the safe stop's braking in quick stop and fault reaction, no torque otherwise. A
law or plant that is not finite is a fault (fault reaction: braking); the safe stop on a lost
reference is a warning (statusword bit 7).
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from typing import Any

import can
import numpy as np

from canflock.control.law import Law
from canflock.control.plant_runner import PlantRunner
from canflock.nodes.errors import SetupError
from canflock.nodes.motor_sdo import MotorSdo
from canflock.nodes.node import NodeBase, SampleLog
from canflock.nodes.scheduler import LoopStats, loop_line
from canflock.nodes.shell import run_node, ticks
from canflock.protocol import cia402, ids
from canflock.protocol.e2e import Accepted
from canflock.protocol.ids import (
    CLAMP_FLAGS,
    EmcyCode,
    EmcyReason,
    MotorStatus,
    NmtCommand,
    NmtState,
    StateFlags,
)
from canflock.rig.rig import Network, Rig
from canflock.rig.scenario_file import load_rig

SAMPLE_COLUMNS = ("t", "theta", "omega", "u", "current", "status", "ref_theta", "ref_age")
RX_COLUMNS = ("counter", "rx_timestamp", "used_at")


@dataclass
class Reference:
    """The last accepted reference frame."""

    theta: float
    omega: float
    counter: int
    rx_s: float


class MotorNode(NodeBase):
    """Follower ``index`` of a rig on ``bus`` (see the module docstring)."""

    def __init__(self, rig: Rig, index: int, bus: can.BusABC, now: float) -> None:
        s = rig.scenario
        net = rig.network
        super().__init__(
            f"motor-{index}",
            index,
            bus,
            net.heartbeat_ms / 1000.0,
            max_age_s=max(0.05, net.extrapolate_s),
        )
        self.rig = rig
        self._network = net  # the [network] settings now: a master may set limits over SDO
        self.index = index
        self.period_s = s.dt
        self.origin_s = now  # waiting: tick on a grid of our own until the start command
        self.t0: float | None = None
        # ticks staggered across the period (the leader at phase 0): the nodes of one rig do
        # not all wake at the same instant and queue for the CPU
        self.phase_s = index / (s.n + 1) * s.dt if net.stagger else 0.0
        self.plant = PlantRunner(s, index)
        self.law = Law(s.controller, s.adjacency, s.n, s.dt)
        self._theta = np.zeros(s.n + 1)
        self._omega = np.zeros(s.n + 1)
        init = s.initial.state(s.n)
        self._theta[1:], self._omega[1:] = init[:, 0], init[:, 1]
        self.neighbours = self.law.listens_to(index)
        self.ref: Reference | None = None
        self.status = MotorStatus.WAITING
        self.period = 0
        self.u = 0.0
        self.b_nom = self.plant.gain  # the plant's input gain: the DC motor's nominal b
        self.state_id = ids.state_fd_id(index) if net.layout == "fd" else ids.state_id(index)
        self.aux_id = ids.aux_id(index)
        self.samples = SampleLog(SAMPLE_COLUMNS)
        self.rx_log = SampleLog(RX_COLUMNS)
        self.safe_stops = 0
        self.law_not_finite = 0  # calls of the law that gave NaN or inf (the first stops it)
        self.plant_not_finite = 0  # 1 once the plant's state turned NaN or inf (it stops)
        self._last_x = self.plant.state.x.copy()  # the last finite state of the plant
        self.missed_periods = 0
        self.emcy_sent = 0
        self.clamped = 0
        self._sticky_flags = 0
        self._rejections_seen = 0
        # compile (or load from numba's cache) the law and the plant step now, before the
        # node reports ready: never on the first tick of the run
        self.law.warm_up(index, self._theta, self._omega)
        self.plant.warm_up()
        self.power = cia402.PowerStateMachine()
        self.sdo = MotorSdo.for_rig(rig, index, drive=self, bus=bus)
        self.handle(self.sdo.rx_id, self.sdo.on_frame)
        bus.set_filters(
            [
                {"can_id": i, "can_mask": 0x7FF, "extended": False}
                for i in (
                    ids.REFERENCE_ID,
                    ids.NMT_ID,
                    self.sdo.rx_id,
                    *(self._state_of(j) for j in self.neighbours),
                )
            ]
        )

    # --- the drive a CANopen master sees (motor_sdo.Drive) -----------------------------------
    @property
    def network(self) -> Network:
        """The ``[network]`` settings the motor runs under now (limits, heartbeat time)."""
        return self._network

    @network.setter
    def network(self, value: Network) -> None:
        self._network = value
        self.heartbeat_s = value.heartbeat_ms / 1000.0

    @property
    def position_rad(self) -> float:
        return float(self.plant.state.theta)

    @property
    def velocity_rad_s(self) -> float:
        return float(self.plant.state.omega)

    @property
    def control_effort(self) -> float:
        return self.u

    @property
    def current_a(self) -> float:
        return float(self.plant.state.current)

    @property
    def target_rad(self) -> float | None:
        return self.ref.theta if self.ref is not None else None

    def _state_of(self, j: int) -> int:
        return ids.state_fd_id(j) if self.network.layout == "fd" else ids.state_id(j)

    # --- one tick ----------------------------------------------------------------------------
    def step(self, now: float) -> None:
        """One control period at time ``now`` (a deadline of the node's grid)."""
        for msg, result in self.poll(now):
            if isinstance(result, Accepted):
                self._on_frame(msg, result, now)
        if self.done:
            return
        if self.t0 is None:
            self.heartbeat(now)
            return
        # the plant keeps real time: periods the node missed (overruns) pass with u held for
        # network.drive_hold_periods, then with u = 0 (the drive's command watchdog)
        k = max(self.period, round((now - self.t0 - self.phase_s) / self.period_s))
        hold = self.network.drive_hold_periods
        missed = 0
        while self.period < k:
            self._advance(self.u if hold == 0 or missed < hold else 0.0, self.period)
            self.period += 1
            missed += 1
        self.missed_periods += missed
        t = k * self.period_s + self.phase_s
        self._check_plant()
        theta, omega = self.plant.state.theta, self.plant.state.omega
        ref_theta, ref_age = math.nan, math.nan
        if self.ref is None:
            u, self.status = 0.0, MotorStatus.WAITING
        else:
            ref_age = now - self.ref.rx_s
            if self.plant_not_finite:
                u = 0.0  # a broken plant: no drive command any more
            elif ref_age <= self.network.extrapolate_s and not self.law_not_finite:
                ref_theta = self.ref.theta + self.ref.omega * max(0.0, ref_age)
                self._theta[0], self._omega[0] = ref_theta, self.ref.omega
                self._theta[self.index], self._omega[self.index] = theta, omega
                u = self.law(self.index, self._theta, self._omega)
                late = ref_age > 1.5 / self.rig.reference_hz
                self._set_status(MotorStatus.EXTRAPOLATING if late else MotorStatus.RUNNING)
                if not math.isfinite(u):
                    u = self._law_fault(u, omega)
            else:
                u = self._brake(omega)
                self._set_status(MotorStatus.SAFE_STOP)
        u = self._drive_output(u, omega)
        if not math.isfinite(u):
            u = 0.0
        self.u = u
        self.samples.append(
            t, theta, omega, u, self.plant.state.current, int(self.status), ref_theta, ref_age
        )
        self._publish(k, theta, omega, u)
        self._advance(u, k)
        self.period = k + 1
        self.heartbeat(now)
        self.cut_samples()

    def _drive_output(self, u: float, omega: float) -> float:
        """What the CiA 402 state lets through of the controller's u: all of it in operation
        enabled, the safe stop's braking in quick stop or fault reaction, nothing otherwise."""
        out = self.power.output()
        if out is cia402.Output.DRIVE:
            return u
        if out is cia402.Output.BRAKE:
            return self._brake(omega)
        return 0.0

    def _brake(self, omega: float) -> float:
        """The safe stop's u: braking the speed away, u = -stop_gain omega / b."""
        return -self.network.stop_gain * omega / self.b_nom

    def _advance(self, u: float, period: int) -> None:
        """The plant over one period, unless it broke (its state turned non-finite)."""
        if not self.plant_not_finite:
            self.plant.advance(u, period)

    def _check_plant(self) -> None:
        """A plant whose state turned NaN or inf (a plant plugin's, or parameters that make it
        blow up): counted, an EMCY, the safe stop for the rest of the run; the state stays at
        its last finite value, which the frames and samples carry (never a NaN on the bus)."""
        if self.plant_not_finite:
            return
        x = self.plant.state.x  # the angle, speed and current the node reads and sends
        if math.isfinite(x[0]) and math.isfinite(x[1]) and math.isfinite(x[2]):
            self._last_x[:] = x
            return
        x[:] = self._last_x
        self.plant_not_finite = 1
        self.power.fault()  # a broken plant: fault, no torque (the reaction has nothing to do)
        self.power.fault_reaction_done()
        self._set_status(MotorStatus.SAFE_STOP, quiet=True)
        self.emcy(EmcyCode.USER_SOFTWARE, EmcyReason.PLANT_NOT_FINITE, 0)
        self.emcy_sent += 1

    def _law_fault(self, u: float, omega: float) -> float:
        """The law gave NaN or inf: count it, send an EMCY and stay in the safe stop for the
        rest of the run (the law's memory may hold the bad value); the safe stop's u."""
        self.law_not_finite += 1
        self.power.fault()  # fault reaction: the safe stop's braking, for the rest of the run
        self._set_status(MotorStatus.SAFE_STOP, quiet=True)
        self.emcy(EmcyCode.USER_SOFTWARE, EmcyReason.LAW_NOT_FINITE, 1 if math.isnan(u) else 2)
        self.emcy_sent += 1
        return self._brake(omega)

    def _set_status(self, status: MotorStatus, quiet: bool = False) -> None:
        if status == self.status:
            return
        if status == MotorStatus.SAFE_STOP:
            self.safe_stops += 1
        if status == MotorStatus.SAFE_STOP and not quiet:
            self.emcy(
                EmcyCode.REFERENCE_TIMEOUT,
                EmcyReason.REFERENCE_TIMEOUT,
                round(self.network.extrapolate_s * 1000),
            )
            self.emcy_sent += 1
        elif self.status == MotorStatus.SAFE_STOP:
            self.emcy(EmcyCode.ERROR_RESET, EmcyReason.RESUMED)
            self.emcy_sent += 1
        self.status = status
        # the statusword's warning (the safe stop) and following bits: set on a change only
        self.power.warning = status == MotorStatus.SAFE_STOP
        self.power.following = status == MotorStatus.RUNNING

    def _publish(self, k: int, theta: float, omega: float, u: float) -> None:
        if self.nmt_state != NmtState.OPERATIONAL:  # PDOs only in operational (CiA 301)
            return
        flags = self._sticky_flags
        if self.status == MotorStatus.EXTRAPOLATING:
            flags |= StateFlags.EXTRAPOLATING
        elif self.status == MotorStatus.SAFE_STOP:
            flags |= StateFlags.SAFE_STOP | StateFlags.REFERENCE_TIMEOUT
        rejected = self.receiver.rejected
        if rejected != self._rejections_seen:
            flags |= StateFlags.E2E_REJECTIONS
            self._rejections_seen = rejected
        ref_counter = self.ref.counter if self.ref else 0
        net = self.network
        if net.layout == "fd":
            tx_us = round((self.t0 or 0.0) * 1e6 + k * self.period_s * 1e6) & 0xFFFFFFFF
            self._send_clamped(
                self.state_id,
                {
                    "flags": int(flags),
                    "ref_counter": ref_counter,
                    "angle_rad": theta,
                    "speed_rad_s": omega,
                    "control_effort": u,
                    "tx_time_us": tx_us,
                },
            )
            self._sticky_flags = 0
            return
        if k % net.state_divider == 0:
            self._send_clamped(self.state_id, {"angle_rad": theta, "speed_rad_s": omega})
        if k % net.aux_divider == 0:
            self._send_clamped(
                self.aux_id,
                {
                    "control_effort": u,
                    "ref_counter": ref_counter,
                    "flags": int(flags),
                    "current_a": self.plant.state.current,
                },
            )
            self._sticky_flags = 0

    def _send_clamped(self, frame_id: int, values: dict[str, float]) -> None:
        """Send with out-of-range values clamped; clamping is counted and flagged (in this
        frame if it has flags, else in the next StateAux)."""
        data, clamped = self.sender.frame_clamped(frame_id, values)
        if clamped:
            self.clamped += 1
            for name in clamped:
                self._sticky_flags |= CLAMP_FLAGS.get(name, 0)
        self.send(frame_id, data)

    def _on_frame(self, msg: can.Message, result: Accepted, now: float) -> None:
        fid = msg.arbitration_id
        v = result.value
        if fid == ids.REFERENCE_ID:
            if self.nmt_state != NmtState.OPERATIONAL:  # an RPDO only counts in operational
                return
            self.ref = Reference(v.angle_rad, v.speed_rad_s, v.counter, msg.timestamp)
            self.rx_log.append(v.counter, msg.timestamp, now)
        elif fid == ids.NMT_ID:
            self.handle_nmt(v, msg.timestamp, now)
        else:  # a neighbour's state (flocking / coupling)
            kind, node = ids.classify(fid)
            # anything else got in before the acceptance filter was set (SocketCAN queues
            # frames from the moment the socket is bound) or through a bus without filters
            if kind in (ids.FrameKind.STATE, ids.FrameKind.STATE_FD) and node in self.neighbours:
                self._theta[node], self._omega[node] = v.angle_rad, v.speed_rad_s

    def handle_nmt(self, value: Any, at: float, now: float) -> NmtCommand | None:
        """NMT as every node takes it, and the drive's part: NMT start auto-enables the CiA
        402 machine (unless a master drives the controlword), a reset resets it."""
        command = super().handle_nmt(value, at, now)
        if command == NmtCommand.START:
            self.power.nmt_start()
        elif command in (NmtCommand.RESET_NODE, NmtCommand.RESET_COMMUNICATION):
            self.power.reset()
        return command

    def start(self, at: float) -> None:
        """The first NMT start: t0 is the start frame's time (every node takes the same)."""
        if self.t0 is None:
            self.t0 = at
            self.origin_s = at + self.phase_s

    # --- results -------------------------------------------------------------------------------
    def statistics(self, loop: dict[str, Any] | None) -> dict[str, Any]:
        """The node's statistics (written to the run folder at exit)."""
        return {
            "name": self.name,
            "index": self.index,
            "t0": self.t0,
            "periods": self.period,
            "final_status": self.status.name,
            "safe_stops": self.safe_stops,
            "law_not_finite": self.law_not_finite,
            "plant_not_finite": self.plant_not_finite,
            "missed_periods": self.missed_periods,
            "emcy_sent": self.emcy_sent,
            "frames_clamped": self.clamped,
            "frames": self.counters(),
            "sdo": self.sdo.statistics(),
            "cia402": self.power.state.value,
            "loop": loop,
        }

    def report(self, loop: LoopStats | None) -> str:
        """The summary line: periods, final status and the loop's timing."""
        fault = ", stopped: the law gave NaN or inf" if self.law_not_finite else ""
        if self.plant_not_finite:
            fault = ", stopped: the plant's state turned NaN or inf"
        return (
            f"{self.name}: {self.period} periods, status {self.status.name}{fault}; "
            f"{loop_line(loop)}"
        )

    def sample_logs(self) -> dict[str, SampleLog]:
        """Samples (per period) and received references (per frame) for the run folder."""
        return {"sample": self.samples, "rx": self.rx_log}

    def sample_constants(self) -> dict[str, np.ndarray]:
        return {"t0": np.array([self.t0 if self.t0 is not None else math.nan])}


def main(args: argparse.Namespace) -> int:
    """``canflock motor``: run follower ``--id`` until STOP, SIGINT or SIGTERM."""

    def check(rig: Rig) -> None:
        if not 1 <= args.id <= rig.scenario.n:
            raise SetupError(f"--id {args.id}: the scenario has followers 1..{rig.scenario.n}")

    return run_node(
        args,
        f"motor-{args.id}",
        lambda p: MotorNode(p.rig, args.id, p.bus, p.clock.now()),
        ticks,
        rig=lambda: load_rig(args.scenario, args.overrides),
        check=check,
        bus_url=args.bus,
        realtime=True,
    )
