"""A rig: the control scenario plus the bus it runs on and how often each frame is sent.

``Rig`` is what a scenario file describes as a whole: the control core's ``Scenario``, the
``[bus]`` table (``canflock.sim_bus.config.BusConfig``) and the ``[network]`` table below.
``frame_set`` turns it into the frames on the wire, for the response-time analysis.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Literal

from canflock.control.controllers import Controller, MasterSlavePID
from canflock.control.plants import TABLE1, MotorParams, PlantModel
from canflock.control.scenario import Initial, Rates, Scenario
from canflock.control.topology import Topology
from canflock.control.variation import Variation
from canflock.protocol import ids
from canflock.protocol.codec import codec
from canflock.sim_bus.analysis import FrameSpec
from canflock.sim_bus.config import STRICT_DATA, BusConfig

Layout = Literal["classic", "fd"]


class NetworkError(ValueError):
    """A network setting that cannot be used: ``key: reason``."""

    def __init__(self, key: str, reason: str) -> None:
        super().__init__(f"{key}: {reason}")
        self.key = key
        self.reason = reason


@dataclass(frozen=True)
class Network:
    """Frame rates of the rig.

    reference_hz: the leader's reference broadcast (None: the control rate); state_divider:
    a motor sends its State frame every k control periods; aux_divider: StateAux every k
    periods; heartbeat_ms: every node's heartbeat period; layout: "classic" (State + StateAux)
    or "fd" (one StateFD frame per period, needs bus.fd); extrapolate_s: how long a motor
    extrapolates from its last reference before it brings its motor to a safe stop;
    stop_gain: the safe stop's speed decay rate (1/s); start_timeout_s: how long the supervisor
    waits for every node's first heartbeat; spin_us: each node's scheduler sleeps until this
    long before a deadline, then spins (more: less lateness, more CPU); drive_hold_periods:
    a motor's drive holds the last command for this many missed control periods, then applies
    u = 0 until the controller is back (a servo drive's command watchdog; 0: hold forever);
    rt_priority: run leader and motors under SCHED_FIFO at this priority (1..99; 0: normal
    scheduling; needs root or CAP_SYS_NICE, ignored where not allowed); stagger: motor i ticks
    at phase i/(n+1) of the control period (the leader at 0), so the processes of one machine
    do not all wake at once; gateway_hop: the followers sit on a second simulated segment that
    two ``canflock gateway`` processes join to the leader's over zenoh (``canflock demo`` and
    the realtime experiments; needs zenoh and the simulated bus), so the gateway hop is part of
    every reference's path.
    """

    reference_hz: float | None = None
    state_divider: int = 1
    aux_divider: int = 10
    heartbeat_ms: float = 100.0
    layout: Layout = "classic"
    extrapolate_s: float = 0.05
    stop_gain: float = 20.0
    start_timeout_s: float = 60.0
    spin_us: float = 0.0
    drive_hold_periods: int = 2
    rt_priority: int = 0
    stagger: bool = True
    gateway_hop: bool = False

    __pydantic_config__: ClassVar = STRICT_DATA

    def __post_init__(self) -> None:
        if self.reference_hz is not None and not 0 < self.reference_hz <= 10_000:
            raise NetworkError("reference_hz", f"must be in (0, 10000] (got {self.reference_hz})")
        for key in ("state_divider", "aux_divider"):
            if getattr(self, key) < 1:
                raise NetworkError(key, f"must be >= 1 (got {getattr(self, key)})")
        if not 10 <= self.heartbeat_ms <= 10_000:
            raise NetworkError("heartbeat_ms", f"must be 10..10000 ms (got {self.heartbeat_ms})")
        if self.layout not in ("classic", "fd"):
            raise NetworkError("layout", f"must be classic or fd (got {self.layout!r})")
        if not 0 < self.extrapolate_s <= 10:
            raise NetworkError("extrapolate_s", f"must be in (0, 10] s (got {self.extrapolate_s})")
        if not 0 < self.stop_gain <= 1000:
            raise NetworkError("stop_gain", f"must be in (0, 1000] 1/s (got {self.stop_gain})")
        if not 1 <= self.start_timeout_s <= 3600:
            raise NetworkError("start_timeout_s", "must be 1..3600 s")
        if not 0 <= self.spin_us <= 1000:
            raise NetworkError("spin_us", "must be 0..1000 us")
        if not 0 <= self.drive_hold_periods <= 1000:
            raise NetworkError("drive_hold_periods", "must be 0..1000")
        if not 0 <= self.rt_priority <= 99:
            raise NetworkError("rt_priority", "must be 0..99")


LeaderKind = Literal["ideal", "motor"]


@dataclass(frozen=True)
class Leader:
    """The leader: ``ideal`` broadcasts f(t) of the scenario's reference; ``motor`` (the paper's
    M0) runs its own plant (fixed parameters) and ``controller`` tracking f(t), and broadcasts
    its measured angle and speed.

    kind: ideal or motor; theta0_rad: the initial angle of a motor leader, rad.
    """

    kind: LeaderKind = "ideal"
    motor: MotorParams = TABLE1[0]
    controller: Controller = field(default_factory=MasterSlavePID)
    theta0_rad: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in ("ideal", "motor"):
            raise NetworkError("kind", f"must be ideal or motor (got {self.kind!r})")


@dataclass(frozen=True)
class Rig:
    """Everything a scenario file describes."""

    scenario: Scenario
    bus: BusConfig = field(default_factory=BusConfig)
    network: Network = field(default_factory=Network)
    leader: Leader = field(default_factory=Leader)

    def __post_init__(self) -> None:
        if self.network.layout == "fd" and not self.bus.fd:
            raise NetworkError("network.layout", "the fd layout needs bus.fd = true")
        if self.scenario.n > ids.MAX_MOTORS:
            raise NetworkError(
                "motors",
                f"the DBC has identifiers for {ids.MAX_MOTORS} motors (got {self.scenario.n})",
            )

    @property
    def reference_hz(self) -> float:
        """Reference broadcast rate in Hz."""
        return self.network.reference_hz or self.scenario.rates.control_hz

    def frame_set(self) -> list[FrameSpec]:
        """Every periodic frame of the rig with its period (for ``canflock bus analyze``)."""
        c = codec()
        ctrl_period = 1.0 / self.scenario.rates.control_hz
        hb = self.network.heartbeat_ms / 1000.0

        def spec(frame_id: int, period: float) -> FrameSpec:
            m = c.by_id(frame_id)
            return FrameSpec(m.name, frame_id, m.length, period, fd=m.is_fd)

        frames = [spec(ids.REFERENCE_ID, 1.0 / self.reference_hz)]
        for n in range(1, self.scenario.n + 1):
            if self.network.layout == "fd":
                frames.append(spec(ids.state_fd_id(n), ctrl_period * self.network.state_divider))
            else:
                frames.append(spec(ids.state_id(n), ctrl_period * self.network.state_divider))
                frames.append(spec(ids.aux_id(n), ctrl_period * self.network.aux_divider))
            frames.append(spec(ids.heartbeat_id(n), hb))
        frames.append(spec(ids.heartbeat_id(ids.LEADER_NODE), hb))
        return sorted(frames, key=lambda f: f.arbitration_id)


def leader_scenario(rig: Rig) -> Scenario:
    """The one-motor scenario of a motor leader: M0 with fixed parameters tracking f(t), on the
    rig's plant (the DC motor in the rig's b form)."""
    s = rig.scenario
    return Scenario(
        name="leader", duration_s=s.duration_s, motors=(rig.leader.motor,),
        plant=(
            PlantModel(s.plant.model, s.b_form, s.plant.inductance_h)
            if isinstance(s.plant, PlantModel)
            else s.plant
        ),
        variation=Variation(), reference=s.reference, topology=Topology(),
        controller=rig.leader.controller,
        rates=Rates(control_hz=rig.reference_hz, substeps=s.rates.substeps),
        initial=Initial((rig.leader.theta0_rad,)),
    )  # fmt: skip
