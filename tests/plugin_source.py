"""One module of controller, plant and reference plugins for the tests, written where a test
wants it: the same source everywhere, so every test that runs these plugins shares their
compiled kernels. ``load_union_kernel()``, first in a process, loads the kernel module of the
PD and open-loop laws with the friction plant and the DC motor: the sets the tests simulate are
subsets of it, which a process serves from that module (``canflock.control.compiled``), so one
compile of each kernel covers them all. The tests run these plugins under those laws (the
built-in APF + SMC in a plugin's kernel would make it twice as slow to compile)."""

from __future__ import annotations

import sys
import textwrap
from collections.abc import Iterator

import pytest

MODULE = "canflock_test_plugins"
SOURCE = textwrap.dedent(
    """
    import math
    from dataclasses import dataclass

    import numpy as np

    from canflock.control.errors import ParamError, require_positive
    from canflock.control.plugins import ControllerPlugin, PlantPlugin, ReferencePlugin


    @dataclass(frozen=True)
    class Gains:
        kp: float = 400.0
        kd: float = 40.0
        u_max: float | None = None
        broken: int = 0  # this follower's law gives NaN once the reference passes 0.3 rad

        def __post_init__(self):
            require_positive("kp", self.kp)


    def pd(p, i, theta, omega, w, mem, dt):
        if i == p[3] and theta[0] > 0.3:
            return math.nan
        mem[0] += dt  # the follower's own clock, to see that memory is kept
        u = p[0] * (theta[0] - theta[i]) + p[1] * (omega[0] - omega[i])
        return min(max(u, -p[2]), p[2])


    PD = ControllerPlugin("pd", Gains, pd, memory=1)


    class Few(Gains):  # every plugin has a parameter class of its own
        pass


    def few(p, i, theta):
        return 0.0


    WRONG_SIGNATURE = ControllerPlugin("few", Few, few)


    class Untyped(Gains):
        pass


    def untyped(p, i, theta, omega, w, mem, dt):
        return p.no_such_attribute


    NO_COMPILE = ControllerPlugin("untyped", Untyped, untyped)


    class Nan(Gains):
        pass


    def nan(p, i, theta, omega, w, mem, dt):
        return (theta[0] - theta[0]) / (theta[0] - theta[0])


    NOT_FINITE = ControllerPlugin("nan", Nan, nan)
    NOT_A_PLUGIN = 3



    @dataclass(frozen=True)
    class Friction:
        # a motor with viscous and (smoothed) Coulomb friction, near set A's DC motors
        inertia_kgm2: float = 0.6
        viscous_nms: float = 0.9
        coulomb_nm: float = 0.05
        gain_nm: float = 1.4
        broken: int = 0  # this follower's plant gives NaN after 0.5 s

        def __post_init__(self):
            require_positive("inertia_kgm2", self.inertia_kgm2)
            require_positive("gain_nm", self.gain_nm)
            if self.coulomb_nm < 0:
                raise ParamError("coulomb_nm", f"must be >= 0 (got {self.coulomb_nm})")

        def constants(self, scenario):
            n = scenario.n
            p = np.tile(
                [self.inertia_kgm2, self.viscous_nms, self.coulomb_nm, self.gain_nm, 0.0], (n, 1)
            )
            if self.broken:
                p[self.broken - 1, 4] = 1.0
            return p

        def tables(self, scenario, t):
            # the loads as a torque (N m) and the time, for the broken follower
            torque = sum((load.torque(t, scenario.n) for load in scenario.load), np.zeros((1, t.size)))
            return torque, np.broadcast_to(t, (scenario.n, t.size))

        def input_gain(self, scenario):
            return self.gain_nm / self.inertia_kgm2


    def friction(p, x, u, c):
        if p[4] > 0.0 and c[1] > 0.5:
            return math.nan, math.nan
        drag = p[1] * x[1] + p[2] * math.tanh(x[1] / 0.01)
        return x[1], (p[3] * u - drag - c[0]) / p[0]


    FRICTION = PlantPlugin("friction", Friction, 2, friction, channels=("torque", "t"))


    @dataclass(frozen=True)
    class TwoMass:
        # a load on an elastic shaft: x = (load angle, load speed, motor angle, motor speed)
        stiffness: float = 400.0
        damping: float = 2.0
        gain: float = 2.0


    def two_mass(p, x, u, c):
        twist = p[0] * (x[2] - x[0]) + p[1] * (x[3] - x[1])
        return x[1], twist + c[0], x[3], p[2] * u - twist


    TWO_MASS = PlantPlugin("two_mass", TwoMass, 4, two_mass)


    class FewStates(TwoMass):
        pass


    def few_states(p, x, u):
        return x


    PLANT_WRONG_SIGNATURE = PlantPlugin("few", FewStates, 2, few_states)


    class UntypedPlant(TwoMass):
        pass


    def untyped_deriv(p, x, u, c):
        return x.no_such_attribute, 0.0


    PLANT_NO_COMPILE = PlantPlugin("untyped", UntypedPlant, 2, untyped_deriv)


    class Short(TwoMass):
        pass


    def short(p, x, u, c):
        return (x[1],)


    TOO_FEW_STATES = PlantPlugin("short", Short, 2, short)


    @dataclass(frozen=True)
    class Chirp:
        # x_d = amplitude sin(w0 t + rate t^2 / 2): the frequency rises linearly
        amplitude_rad: float = 0.5
        w0_rad_s: float = 1.0
        rate_rad_s2: float = 0.2
        nan_after_s: float = math.inf  # a broken profile: NaN from this time on

        def evaluate(self, t):
            w = self.w0_rad_s + self.rate_rad_s2 * t
            arg = self.w0_rad_s * t + 0.5 * self.rate_rad_s2 * t * t
            out = np.stack(
                (
                    self.amplitude_rad * np.sin(arg),
                    self.amplitude_rad * w * np.cos(arg),
                    self.amplitude_rad * (self.rate_rad_s2 * np.cos(arg) - w * w * np.sin(arg)),
                )
            )
            out[:, t >= self.nan_after_s] = math.nan
            return out


    CHIRP = ReferencePlugin("chirp", Chirp)


    @dataclass(frozen=True)
    class Flat:
        def evaluate(self, t):
            return np.zeros((2, t.size))


    WRONG_SHAPE = ReferencePlugin("flat", Flat)
    """
)


def load_union_kernel() -> None:
    """Load (not compile: numba compiles on the first call) the tests' union kernel module;
    MODULE must be importable."""
    from canflock.control import plugins
    from canflock.control.compiled import BUILTIN_DERIVS, kernels_for

    plant = plugins.PLANTS.resolve(f"{MODULE}:FRICTION")
    laws = [plugins.resolve(f"{MODULE}:PD"), plugins.resolve("open_loop")]
    kernels_for(laws, [plant.model(plant.params()), *BUILTIN_DERIVS])


def importable(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """For a module-scoped fixture: MODULE written to a fresh folder on sys.path, the union
    kernel loaded; yields MODULE and takes the folder and the module away afterwards."""
    folder = tmp_path_factory.mktemp("plugins")
    (folder / f"{MODULE}.py").write_text(SOURCE)
    sys.path.insert(0, str(folder))
    load_union_kernel()
    try:
        yield MODULE
    finally:
        sys.path.remove(str(folder))
        sys.modules.pop(MODULE, None)
