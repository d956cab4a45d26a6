"""``canflock bus serve``: the broker of a simulated CAN segment as a process of its own.

It serves ``canflock.sim_bus.broker.Broker`` on the segment's Unix socket (nodes join it as
``simbus:<name>``), writes every frame to the bus log (``canflock.nodes.buslog``: the format of
its suffix, .log candump by default, whole records even on a full disk or a kill -9; the
channel column the segment's name; rotated into segments by bus time or size with
``log_rotate``) and, when it stops (SIGINT, SIGTERM or
its duration), its statistics (JSON, written whole or not at all).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from canflock.nodes import runfolder
from canflock.nodes.buslog import NEVER, BusLog, BusLogError, Rotation, log_format
from canflock.nodes.clock import Clock, WallClock
from canflock.nodes.errors import SetupError
from canflock.nodes.stop import Stop
from canflock.sim_bus import mf4
from canflock.sim_bus.broker import Broker
from canflock.sim_bus.config import BusConfig
from canflock.sim_bus.url import parse_url

WHO = "canflock bus serve"  # the bus log's writer (its header)
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BrokerConfig:
    """What ``serve`` runs: the segment (name and socket), its bus, the files it writes (the
    log's rotation ``log_rotate``) and how long it runs (None: until stopped)."""

    name: str
    path: Path
    bus: BusConfig
    log: Path | None = None
    stats_out: Path | None = None
    duration_s: float | None = None
    log_rotate: Rotation = NEVER


def serve(cfg: BrokerConfig, clock: Clock | None = None) -> int:
    """Run the segment until SIGINT, SIGTERM or the duration; its exit code (SetupError when
    the log cannot be written)."""
    clock = clock or WallClock(spin_s=0.0)
    writer = _open_log(cfg.log, parse_url(f"simbus:{cfg.name}").segment, cfg.log_rotate)
    try:
        broker = Broker(cfg.path, cfg.bus, on_frame=writer.on_message_received if writer else None)
    except OSError as exc:
        if writer:
            writer.stop()
        log.error("cannot serve %s: %s", cfg.path, exc.strerror or exc)
        return 1
    stop = Stop().install()
    end = None if cfg.duration_s is None else clock.now() + cfg.duration_s
    log.info("simbus:%s at %s, %d bit/s (%s stuffing); Ctrl-C stops", cfg.name, cfg.path,
             cfg.bus.bitrate, cfg.bus.stuffing)  # fmt: skip
    try:
        broker.serve(lambda: stop() or (end is not None and clock.now() >= end))
    finally:
        snapshot = _close(broker, writer, cfg.stats_out)
    b = snapshot["bus"]
    log.info("stopped; %d frames, load %.1f %%, %d error frames, %d lost", b["frames"],
             100 * b["load"], b["error_frames"], b["lost_frames"])  # fmt: skip
    return 0


def _open_log(path: Path | None, segment: str, rotate: Rotation) -> BusLog | None:
    if path is None:
        return None
    try:
        if log_format(path) == ".mf4":
            mf4.load()  # python-can's .mf4 writer, deferred in the rig's processes
        path.parent.mkdir(parents=True, exist_ok=True)
        return BusLog(path, channel=segment, who=WHO, rotate=rotate)
    except (OSError, BusLogError) as exc:
        raise SetupError(f"cannot write the log {path}: {exc}") from None


def _close(broker: Broker, writer: BusLog | None, stats_out: Path | None) -> dict[str, Any]:
    """Stop the log, close the segment, write the statistics; the statistics."""
    snapshot = broker.control({"op": "stats"})
    if writer:
        writer.stop()
        snapshot["log"] = writer.stats()
    broker.close()
    if stats_out is not None:
        try:
            stats_out.parent.mkdir(parents=True, exist_ok=True)
            runfolder.write_text(stats_out, json.dumps(snapshot, indent=1, default=str))
        except OSError as exc:
            log.error("cannot write %s: %s", stats_out, exc)
    return snapshot
