"""python-can's .mf4 support on demand: ``defer()`` before a process first imports can,
``load()`` where it reads or writes an .mf4.

python-can imports asammdf as it loads (``can.io.mf4``, for its MF4 reader and writer), and
asammdf imports pandas, lxml and canmatrix: where the mf4 extra is installed, every process
that imports can grows by about 100 MB resident (53 MB of it private), whether or not it ever
touches an .mf4. The rig's node processes never do (only a bus log is .mf4, and only the
broker, the demo and ``canflock supervise`` write one), so they defer it:

- ``defer()`` makes ``import asammdf`` fail (python-can then loads with its MF4 support off,
  as on an install without asammdf) while ``importlib.util.find_spec("asammdf")`` still finds
  it, so that a check of whether .mf4 can be written answers as before;
- ``load()`` ends that and imports ``can.io.mf4`` again, now with asammdf: its reader and
  writer (the classes python-can's tables hold, whose methods read the module's globals) work
  from then on. Without ``defer()`` before it, or without asammdf, it changes nothing.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
from collections.abc import Sequence
from types import ModuleType
from typing import Any

LIBRARY = "asammdf"


class _Refused(importlib.abc.Loader):
    """The loader of a deferred asammdf: its import fails as if it were not installed."""

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType | None:
        raise ImportError(
            f"{spec.name} is deferred in this process (canflock.sim_bus.mf4.load() imports it)",
            name=spec.name,
        )

    def exec_module(self, module: ModuleType) -> None:  # never reached: create_module raises
        raise ImportError(module.__name__)


class _Deferred(importlib.abc.MetaPathFinder):
    """Finds asammdf where it is installed, with a loader that refuses to import it."""

    def find_spec(
        self, name: str, path: Sequence[str] | None = None, target: ModuleType | None = None
    ) -> importlib.machinery.ModuleSpec | None:
        if name.partition(".")[0] != LIBRARY:
            return None
        found = importlib.machinery.PathFinder.find_spec(name, path)
        if found is None:
            return None
        return importlib.machinery.ModuleSpec(name, _Refused(), origin=found.origin)


def deferred() -> bool:
    """Whether ``defer()`` is in force in this process."""
    return any(isinstance(f, _Deferred) for f in sys.meta_path)


def defer() -> None:
    """Let python-can load without asammdf in this process (see the module docstring); call
    it before the first ``import can``. Nothing if asammdf is imported already."""
    if LIBRARY not in sys.modules and not deferred():
        sys.meta_path.insert(0, _Deferred())


def load() -> None:
    """python-can's .mf4 reader and writer with asammdf, from now on in this process."""
    if not deferred():
        return
    sys.meta_path[:] = [f for f in sys.meta_path if not isinstance(f, _Deferred)]
    mf4: Any = sys.modules.get("can.io.mf4")
    if mf4 is not None and mf4.asammdf is None:
        importlib.reload(mf4)
