"""A node's presence on zenoh: the liveliness token ``canflock/<rig>/nodes/<name>``; and,
where ``$CANFLOCK_READY_DIR`` names a folder, the file ``<folder>/<name>`` while the node runs
(a container's healthcheck looks for it: docker/compose.yaml)."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Any

READY_DIR_ENV = "CANFLOCK_READY_DIR"


def mark_ready(name: str) -> Path | None:
    """Write ``$CANFLOCK_READY_DIR/<name>`` (its pid): the node is built, on its bus and
    announced. None where the variable is unset or the file cannot be written."""
    folder = os.environ.get(READY_DIR_ENV)
    if not folder:
        return None
    path = Path(folder) / name
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(f"{os.getpid()}\n")
    except OSError:
        return None
    return path


def clear_ready(path: Path | None) -> None:
    """Remove what ``mark_ready`` wrote (the node stops)."""
    if path is not None:
        with contextlib.suppress(OSError):
            path.unlink()


class Presence:
    """Holds the node's liveliness token while it runs: on a client session of its own through
    ``connect`` (or a configuration file); a no-op without either."""

    def __init__(self, rig: str, name: str, connect: list[str], config_file: str | None) -> None:
        self.session: Any = None
        self.token: Any = None
        self._own = True
        if not connect and not config_file:
            return
        from canflock.nodes.zsession import open_session, rig_key

        self.session = open_session("client", connect, (), config_file)
        self.token = self.session.liveliness().declare_token(rig_key(rig, "nodes", name))

    @classmethod
    def on(cls, session: Any, rig: str, name: str) -> Presence:
        """The token on a session the node already has (its closing is the node's)."""
        from canflock.nodes.zsession import rig_key

        self = cls(rig, name, [], None)
        self.session, self._own = session, False
        self.token = session.liveliness().declare_token(rig_key(rig, "nodes", name))
        return self

    def close(self) -> None:
        """Undeclare the token and close the session (if it is the presence's own)."""
        with contextlib.suppress(Exception):
            if self.token is not None:
                self.token.undeclare()
            if self.session is not None and self._own:
                self.session.close()
