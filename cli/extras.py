"""The optional parts of canflock and the extras that install them (pyproject.toml's
``[project.optional-dependencies]``): a core install runs the simulator, the scenarios, the
simulated bus and the CAN nodes; zenoh, the rerun viewer stack and matplotlib come with
``canflock[zenoh]``, ``canflock[rerun]``, ``canflock[plot]`` (all three: ``canflock[all]``).

Every import of an optional library is inside the function or the module that needs it
(``tests/test_layering.py`` holds it), so a missing one shows only where it is used:
``main()`` answers its ModuleNotFoundError with one line naming the extra (exit code 2),
and commands that start processes check first (``require``).
"""

from __future__ import annotations

import importlib.util

from canflock.nodes.errors import SetupError

#: an optional library's top-level module -> the extra that installs it
EXTRA_OF = {
    "zenoh": "zenoh",
    "rerun": "rerun",
    "rerun_bindings": "rerun",
    "pyarrow": "rerun",
    "matplotlib": "plot",
}
#: the extra -> its distribution (as pip names it)
DISTRIBUTION = {"zenoh": "eclipse-zenoh", "rerun": "rerun-sdk", "plot": "matplotlib"}


def hint(extra: str) -> str:
    """What to install: ``pip install 'canflock[rerun]'``."""
    return f"pip install 'canflock[{extra}]'"


def missing_extra(exc: ModuleNotFoundError) -> str | None:
    """The extra whose library ``exc`` did not find, None if it is not an optional one."""
    return EXTRA_OF.get((exc.name or "").split(".")[0])


def message(what: str, extra: str) -> str:
    """One line: ``<what> needs <distribution> (not installed): pip install ...``."""
    return f"{what} needs {DISTRIBUTION[extra]} (not installed): {hint(extra)}"


def installed(extra: str) -> bool:
    """Whether the libraries of ``extra`` can be imported (looked up, not imported)."""
    for module, e in EXTRA_OF.items():
        if e != extra or module == "rerun_bindings":
            continue
        try:
            if importlib.util.find_spec(module) is None:
                return False
        except ImportError:  # a finder that refuses it
            return False
    return True


def require(what: str, *extras: str, instead: str = "") -> None:
    """SetupError (one line, exit code 2) unless every extra is installed; ``instead``: what
    the user can do without it (``or run it with --no-zenoh``)."""
    for extra in extras:
        if not installed(extra):
            raise SetupError(message(what, extra) + (f" ({instead})" if instead else ""))
