"""What the kernels need of a scenario's plant, from its plant plugin's hooks.

A scenario's ``plant`` is the parameter instance of a plant plugin (``canflock.control.plugins``
``PlantPlugin``; the DC motor's is ``PlantModel``). The lockstep simulator, the virtual network
engine and the motor processes all read it through here: the model the kernel integrates (its
state dimension and derivative function), each follower's constants, the initial state, the
input gain the safe stop divides by, and the channel tables on the RK4 half-step grid.

States are stored ``width(dim)`` floats wide, at least 3: x[0] the angle, x[1] the speed, x[2]
what the run records as the current (the DC motor's armature current; 0 for a plant without
a third state).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from canflock.control.plugins import Dynamics, PlantPlugin, plant_of
from canflock.control.scenario import Scenario


def width(dim: int) -> int:
    """Floats per stored state: the plant's dim, at least 3."""
    return max(3, dim)


@dataclass(frozen=True)
class PlantData:
    """One scenario's plant as the kernels take it.

    model: the dynamics (dim, channels, derivative); constants (n, Q); x0 (n, W) the
    initial state padded with zeros to W = width(dim); gain (n,) the input gain.
    """

    plugin: PlantPlugin
    model: Dynamics
    constants: np.ndarray
    x0: np.ndarray
    gain: np.ndarray

    @property
    def channels(self) -> tuple[str, ...]:
        """The names of the plant's time-varying channels (the last axis of its tables)."""
        return self.plugin.channels


def plant_data(s: Scenario) -> PlantData:
    """The plant of ``s`` through its plugin's hooks (PluginError for a hook's bad output)."""
    plugin = plant_of(s.plant)
    model = plugin.model(s.plant)
    dim = model.dim
    x0 = np.zeros((s.n, width(dim)))
    x0[:, :dim] = plugin.initial(s.plant, s)
    return PlantData(plugin, model, plugin.constants(s.plant, s), x0, plugin.input_gain(s.plant, s))


def tables(s: Scenario, t: np.ndarray) -> np.ndarray:
    """(n, len(t), C): the plant's channels at the times t (its parameter-variation hook)."""
    return plant_of(s.plant).tables(s.plant, s, t)


def channel(s: Scenario, tab: np.ndarray, name: str) -> np.ndarray | None:
    """(n, T) the channel ``name`` of tables ``tab`` (n, T, C), or None if the plant has none."""
    names = plant_of(s.plant).channels
    return tab[:, :, names.index(name)] if name in names else None
