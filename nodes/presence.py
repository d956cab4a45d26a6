"""A node's presence on zenoh: the liveliness token ``canflock/<rig>/nodes/<name>``."""

from __future__ import annotations

import contextlib
from typing import Any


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
