"""The check of a scenario's plugins before a run: ``check_scenario(s)``.

A scenario that names a controller, plant or reference plugin has already been validated (the
plugin imports, its step or derivative has the documented signature, its parameters pass their
class's checks). What validation cannot see is whether the compiled functions compile and run:
here the controller's law is compiled (or loaded from numba's cache) and called once, the
plant's RK4 step is compiled and run for one period, and the reference is evaluated over the
whole run. Any failure is one ``PluginError`` sentence naming the plugin, which the command
line turns into exit 2 and the Python API raises, before a process or a simulation starts.
The built-in laws, the DC motor and the shipped profiles are tested, and are not run here.
``canflock.rig.plugin_check`` checks every scenario of a rig (its motor leader's too).
"""

from __future__ import annotations

import numpy as np

from canflock.control import plugins
from canflock.control.plugins import PluginError
from canflock.control.reference import ProfileError, evaluate_reference
from canflock.control.scenario import Scenario


def check_scenario(s: Scenario) -> None:
    """``check_plugins`` for one scenario: its controller, plant and reference. Only a
    plugin's law and plant are compiled here, so a rig of built-ins is checked without
    importing numba (the demo's own process then needs it only for its summary)."""
    _check_reference(s)
    if plugins.plant_of(s.plant) not in plugins.PLANTS.builtin.values():
        _check_plant(s)
    if plugins.plugin_of(s.controller) not in plugins.BUILTIN.values():
        from canflock.control.law import check

        check(s.controller, s.adjacency, np.array([0.0, *s.initial.theta_rad]), s.dt)


def _check_reference(s: Scenario) -> None:
    ref = plugins.REFERENCES.plugin_of(s.reference)
    if ref in plugins.REFERENCES.builtin.values():
        return
    t = np.arange(s.steps + 1) * s.dt
    try:
        values = evaluate_reference(s.reference, t)
    except ProfileError as exc:
        raise PluginError(f"reference {ref.name!r}: {exc}") from None
    bad = np.nonzero(~np.isfinite(values).all(axis=0))[0]
    if bad.size:
        raise PluginError(
            f"reference {ref.name!r}: evaluate gives a value that is not finite at "
            f"t = {t[bad[0]]:.6g} s"
        )


def _check_plant(s: Scenario) -> None:
    from numba.core.errors import NumbaError

    from canflock.control.law import _numba_reason
    from canflock.control.plant_runner import PlantRunner

    plant = plugins.plant_of(s.plant)
    try:
        runner = PlantRunner(s, 1)
        x = runner.advance(0.0, 0).x
    except PluginError:
        raise
    except NumbaError as exc:
        raise PluginError(
            f"plant {plant.name!r}: its derivative does not compile: {_numba_reason(exc)}"
        ) from None
    except Exception as exc:  # the plugin's own code raised: one sentence, not a traceback
        raise PluginError(f"plant {plant.name!r}: {type(exc).__name__}: {exc}") from None
    if not np.isfinite(x).all():
        raise PluginError(
            f"plant {plant.name!r}: one period from the initial state at u = 0 gives a state "
            f"that is not finite ({x.tolist()})"
        )
