"""zenoh sessions of canflock nodes, safe by default.

Without a configuration file a session listens on nothing or on explicit
``tcp/127.0.0.1:<port>`` endpoints only, never scouts by multicast, and (as a client or peer)
connects to the given endpoints, waiting for a router that is not up yet instead of failing.
A standard zenoh JSON5 file (``--zenoh-config FILE`` or the ZENOH_CONFIG variable) takes over
completely, for rigs spread over several machines (and TLS).

zenoh is an optional dependency (``canflock[zenoh]``): it is imported where a session is
configured or opened, so that the errors and helpers here import without it.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from canflock.recording.viewer import free_port  # one helper for every loopback port

if TYPE_CHECKING:
    import zenoh

Mode = Literal["client", "peer", "router"]
ENV = "ZENOH_CONFIG"
__all__ = [
    "ENV",
    "Mode",
    "ZenohSetupError",
    "config",
    "free_port",
    "loopback",
    "open_session",
    "rig_key",
]
RETRY = '{"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}'


class ZenohSetupError(Exception):
    """A zenoh session that cannot be opened, with what to do about it."""


def loopback(port: int) -> str:
    """The endpoint ``tcp/127.0.0.1:<port>``."""
    return f"tcp/127.0.0.1:{port}"


def config(
    mode: Mode = "client",
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config_file: str | Path | None = None,
) -> zenoh.Config:
    """A zenoh configuration: the file's (``config_file`` or $ZENOH_CONFIG) if there is one,
    else the safe defaults of the module docstring."""
    import zenoh  # the zenoh extra (canflock[zenoh]): only where a session is opened

    path = config_file or os.environ.get(ENV)
    if path:
        try:
            return zenoh.Config.from_file(str(path))
        except Exception as exc:
            raise ZenohSetupError(f"cannot read the zenoh configuration {path}: {exc}") from None
    for endpoint in listen:
        if not endpoint.startswith(("tcp/127.0.0.1:", "tcp/localhost:")):
            raise ZenohSetupError(
                f"refusing to listen on {endpoint!r} without a configuration file: canflock "
                "listens on tcp/127.0.0.1 only unless --zenoh-config says otherwise"
            )
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    for key, endpoints in (("listen", listen), ("connect", connect)):
        try:
            c.insert_json5(f"{key}/endpoints", json.dumps(list(endpoints)))
        except Exception:  # zenoh.ZError: an endpoint that is not protocol/address
            raise ZenohSetupError(
                f"bad zenoh {key} endpoint among {', '.join(endpoints)}: write "
                "<protocol>/<address>, e.g. tcp/127.0.0.1:7447"
            ) from None
    if mode != "router":
        # a client whose router is not up yet keeps trying instead of failing at once
        c.insert_json5("connect/timeout_ms", "-1")
        c.insert_json5("connect/exit_on_failure", "false")
        # and, once it lost its router, tries again every 0.25-1 s (zenoh: 1-4 s), so a rig
        # whose router restarts is whole again within about a second of its return
        c.insert_json5("connect/retry", RETRY)
    return c


def open_session(
    mode: Mode = "client",
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config_file: str | Path | None = None,
) -> zenoh.Session:
    """Open a session (see ``config``); ZenohSetupError with one sentence on failure."""
    import zenoh

    cfg = config(mode, connect, listen, config_file)
    try:
        return zenoh.open(cfg)
    except Exception as exc:
        where = ", ".join(listen or connect) or "the configured endpoints"
        reason = str(exc)
        if config_file or os.environ.get(ENV):
            reason = _reason_with_hint(cfg, reason)
        raise ZenohSetupError(f"cannot open a zenoh {mode} session on {where}: {reason}") from None


def _reason_with_hint(cfg: zenoh.Config, reason: str) -> str:
    """zenoh's reason without its Rust source location and, for tls/ endpoints, what to check
    (zenoh logs why a handshake failed, e.g. UnknownCA or CertificateRequired, only where its
    log is enabled; its error says "Unable to connect" and no more)."""
    reason = re.sub(r"\s+at \S+\.rs:\d+\.?$", "", reason.strip())
    endpoints = cfg.get_json("connect/endpoints") + cfg.get_json("listen/endpoints")
    if "tls/" not in endpoints:
        return reason
    return (
        f"{reason.rstrip('!. ')} (is the router up? does its certificate verify against "
        "transport.link.tls.root_ca_certificate, and, if it requires mTLS, is enable_mtls true "
        "with a connect_certificate and connect_private_key signed by its CA?)"
    )


def rig_key(rig: str, *parts: str) -> str:
    """``canflock/<rig>/<parts...>``: every key of a rig lives under this prefix."""
    if not rig or any(c in rig for c in "/*$#?"):
        raise ZenohSetupError(f"invalid rig name {rig!r} (no / * $ # ?)")
    return "/".join(("canflock", rig, *parts))
