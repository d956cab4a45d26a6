"""Benchmark: what a controller or plant plugin costs the first time, and every time after.

A plugin's step is compiled into canflock's kernels (``canflock.control.compiled``) on its
first use and loaded from numba's cache afterwards. This runs, in fresh processes with an empty
kernel directory and numba cache: (1) the first call (compile), (2) a second process (cache
load), for the law alone (what a motor process compiles) and for a lockstep simulation (the
parallel batch kernel too), and the same for a plant plugin: its RK4 step alone (what a motor
process compiles) and a lockstep simulation. The baseline, measured in the same run: the same
calls for the built-in apf_smc law on the DC motor, whose kernels are compiled the same way.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

PLUGIN = textwrap.dedent(
    """
    import math
    from dataclasses import dataclass
    from canflock.control.plugins import ControllerPlugin, PlantPlugin

    @dataclass(frozen=True)
    class Gains:
        kp: float = 400.0
        kd: float = 40.0

    def pd(p, i, theta, omega, w, mem, dt):
        return p[0] * (theta[0] - theta[i]) + p[1] * (omega[0] - omega[i])

    PD = ControllerPlugin("pd", Gains, pd)


    @dataclass(frozen=True)
    class Friction:
        inertia_kgm2: float = 0.6
        viscous_nms: float = 0.9
        coulomb_nm: float = 0.05
        gain_nm: float = 1.4

        def input_gain(self, scenario):
            return self.gain_nm / self.inertia_kgm2


    def friction(p, x, u, c):
        drag = p[1] * x[1] + p[2] * math.tanh(x[1] / 0.01)
        return x[1], (p[3] * u - drag) / p[0] + c[0]


    FRICTION = PlantPlugin("friction", Friction, 2, friction)
    """
)
CALL = {
    "law": (
        "import numpy as np\n"
        "from canflock.control.law import Law\n"
        "from canflock.rig import scenario_file\n"
        "s = scenario_file.load('set-a', OVERRIDES)\n"
        "Law(s.controller, s.adjacency, s.n, s.dt).warm_up(1, np.zeros(5), np.zeros(5))\n"
    ),
    "plant": (
        "from canflock.control.plant_runner import PlantRunner\n"
        "from canflock.rig import scenario_file\n"
        "PlantRunner(scenario_file.load('set-a', OVERRIDES), 1).warm_up()\n"
    ),
    "simulate": (
        "from canflock.control.simulate import simulate\n"
        "from canflock.rig import scenario_file\n"
        "simulate(scenario_file.load('set-a', OVERRIDES).replace(duration_s=0.01))\n"
    ),
}


def timed_process(code: str, env: dict[str, str]) -> float:
    """Seconds of one fresh Python process running ``code`` (imports included)."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", code], env=env, check=True)
    return time.perf_counter() - t0


def measure(kind: str, overrides: list[str], extra_path: Path, repeat: int) -> dict[str, float]:
    """First call and cached call of CALL[kind] for a controller, each in a new cache."""
    firsts, cached = [], []
    for _ in range(repeat):
        with tempfile.TemporaryDirectory() as tmp:
            env = dict(
                os.environ,
                CANFLOCK_KERNEL_DIR=str(Path(tmp) / "kernels"),
                NUMBA_CACHE_DIR=str(Path(tmp) / "numba"),
                PYTHONPATH=os.pathsep.join(
                    p for p in (str(extra_path), os.environ.get("PYTHONPATH")) if p
                ),
            )
            code = f"OVERRIDES = {overrides!r}\n" + CALL[kind]
            firsts.append(timed_process(code, env))
            cached.append(timed_process(code, env))
    return {"first": statistics.median(firsts), "cached": statistics.median(cached)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=3, help="fresh caches per case")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "bench_pd_plugin.py").write_text(PLUGIN)
        cases = {
            "built-in apf_smc": [],
            "plugin pd": ["controller.kind=bench_pd_plugin:PD"],
            "plant friction": ["plant.kind=bench_pd_plugin:FRICTION"],
        }
        print(
            f"plugin compile benchmark: medians of {args.repeat} fresh caches, seconds per process"
        )
        print(f"{'controller':18s} {'call':9s} {'first (compile)':>16s} {'cached':>8s}")
        rows = {}
        for name, overrides in cases.items():
            for kind in CALL:
                r = measure(kind, overrides, Path(tmp), args.repeat)
                rows[(name, kind)] = r
                print(f"{name:18s} {kind:9s} {r['first']:16.2f} {r['cached']:8.2f}")
    for plugin in ("plugin pd", "plant friction"):
        for kind in CALL:
            b, p = rows[("built-in apf_smc", kind)], rows[(plugin, kind)]
            print(
                f"{plugin}, {kind}: first call {p['first']:.1f} s ({p['first'] / b['first']:.2f}x "
                f"the built-in's {b['first']:.1f} s); cached {p['cached']:.2f} s "
                f"({p['cached'] / b['cached']:.2f}x)"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
