"""The numbers the compiled kernel and the Python side share: which plant and which law a
scenario runs, and the layout of a controller's packed parameters and memory.

``canflock.control.kernel`` compiles them into its functions as constants (numba freezes a
global's value at compile time, and its on-disk cache is keyed on kernel.py alone): change a
value here only together with kernel.py, so that the cache is rebuilt. They live apart from the
kernel so that the scenario's data classes (controllers, plants) import without numba.
"""

from __future__ import annotations

PLANT_REDUCED = 0
PLANT_ELECTRICAL = 1

N_PARAMS = 12  # length of every packed controller parameter vector
N_MEMORY = 2  # controller memory per follower (PID: integral of e1)

CODE_OPEN_LOOP = 0
CODE_APF = 1
CODE_APF_SMC = 2
CODE_PID = 3  # master-slave PID and both coupling schemes (they differ by gains and graph)
P_UMAX = 0  # packed layout: p[0] = u_max (inf = no limit), then per kind
