"""One module of controller plugins for the tests, written where a test wants it: the same
source everywhere, so every test that runs these plugins shares their compiled kernels."""

from __future__ import annotations

import textwrap

MODULE = "canflock_test_laws"
SOURCE = textwrap.dedent(
    """
    import math
    from dataclasses import dataclass

    from canflock.control.errors import require_positive
    from canflock.control.plugins import ControllerPlugin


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
    """
)
