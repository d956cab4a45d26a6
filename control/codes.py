"""The numbers the compiled kernel and the Python side share: which plant a scenario runs, and
the layout of the built-in controllers' packed parameters.

``canflock.control.kernel`` and ``canflock.control.laws`` compile them into their functions as
constants (numba freezes a global's value at compile time). The kernels of
``canflock.control.compiled`` are named after a hash of the files they are compiled from, this
one included, so a change here rebuilds them. They live apart from the kernel so that the
scenario's data classes (controllers, plants) import without numba. A controller's kernel code
is its place in ``canflock.control.compiled.BUILTIN_STEPS`` (or after them, for a plugin).
"""

from __future__ import annotations

PLANT_REDUCED = 0
PLANT_ELECTRICAL = 1

N_PARAMS = 12  # length of the built-in controllers' packed parameter vectors
P_UMAX = 0  # packed layout: p[0] = u_max (inf = no limit), then per kind
