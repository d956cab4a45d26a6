"""What the rig's fork server holds before it forks a node (``canflock.nodes.launch``).

The fork server imports this module once, and nothing else imports it: importing it IS the
preload. It imports the modules of the processes the rig starts (the leader, the motors, the
bridge, the gateways, the broker, the zenoh router: numpy, python-can, numba, pydantic's
scenario models, zenoh) and loads the nodes' numba kernels (plant step, one-follower law) from
numba's cache, compiling them once if the cache is cold. It opens no bus, no session and no
file, and starts no thread of its own, so the forked processes begin clean. (numpy's OpenBLAS
keeps a worker thread; OpenBLAS stops it for a fork.)

What it imported is then frozen (``gc.freeze``): the forked nodes share those pages with the
server until they write to them, and a garbage collection in a node (``run_realtime`` runs one
before its loop) would otherwise write to the header of every object of the preload, copying
its pages into each node: about 25 MB more private memory in each of the leader, the motors and
the bridge (bench/bench_rss.py). Not asammdf either (``canflock.sim_bus.mf4``): where the mf4
extra is installed python-can would import it, and pandas with it, for a bus log's .mf4 that no
node writes (the broker imports it when its log is one).

Not rerun: importing it starts a tokio runtime and jemalloc's background thread, which a fork
would leave half there in every node. The recorder imports it itself, after the fork.

A failure here is printed and the server goes on: each node then imports and compiles what
it needs itself, as with ``--launch exec``.
"""

from __future__ import annotations

import gc
import sys


def _preload() -> None:
    import importlib.util

    from canflock.sim_bus import mf4

    mf4.defer()  # python-can without asammdf: a node writes no .mf4 (the broker loads it)

    if importlib.util.find_spec("zenoh") is not None:  # the zenoh extra, where installed
        import zenoh  # noqa: F401  (no thread until a session opens)

    import canflock.nodes.bridge
    import canflock.nodes.broker
    import canflock.nodes.gateway
    import canflock.nodes.leader
    import canflock.nodes.motor
    import canflock.nodes.router  # noqa: F401
    from canflock.control.warmup import node_kernels
    from canflock.rig.scenario_file import load_rig

    node_kernels(load_rig("set-a").scenario)
    gc.collect()
    gc.freeze()  # see the module docstring: a node's collections skip all of this


try:
    _preload()
except Exception as exc:  # the nodes still start, each on its own imports
    why = f"{type(exc).__name__}: {exc}"
    print(f"canflock: the fork server's preload failed: {why}", file=sys.stderr)
