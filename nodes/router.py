"""``canflock zenoh-router``: a zenoh router session as a process (zenohd is not on the
registries). It listens where it is told (``canflock.nodes.zsession``: tcp/127.0.0.1 only
without a configuration file, never multicast scouting) until SIGINT or SIGTERM."""

from __future__ import annotations

import logging
from collections.abc import Sequence

from canflock.nodes.clock import Clock, WallClock
from canflock.nodes.stop import Stop

log = logging.getLogger(__name__)

POLL_S = 0.1  # how often the router looks at its stop flag


def run_router(
    listen: Sequence[str],
    connect: Sequence[str],
    config_file: str | None,
    where: str,
    clock: Clock | None = None,
) -> int:
    """Route until stopped; ``where`` names the endpoints in the start line. ZenohSetupError
    when the session cannot be opened."""
    from canflock.nodes.zsession import open_session

    clock = clock or WallClock(spin_s=0.0)
    session = open_session("router", connect, listen, config_file)
    stop = Stop().install()
    log.info("listening on %s (zid %s)", where, session.zid())
    try:
        while not stop():
            clock.sleep_until(clock.now() + POLL_S)
    finally:
        session.close()
    return 0
