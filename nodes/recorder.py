"""A rig's zenoh stream recorded with rerun: into an .rrd file, a live viewer, or both.

``Recorder`` subscribes to ``canflock/<rig>/**`` (payloads and keys:
``canflock.protocol.telemetry``), decodes every sample, counts and ignores the malformed ones,
and logs the rest on ONE timeline, ``bus_time`` (``canflock.recording.layout``: a rerun
*timestamp* timeline, the payload's bus time, epoch seconds, as nanoseconds). Entities, and
the keys and columns they come from (n followers, m sync errors)::

    angles/theta_0       leader/state[0]         rad     the leader's reference theta_0
    angles/theta_<i>     motor/<i>/state[0]      rad     follower i's angle
    effort/u_<i>         motor/<i>/state[2]              follower i's control effort u_i
    tracking/e           sync/tracking           rad     e_i = theta_0 - theta_i, n series
    sync/E               sync/errors             rad     E in the scenario's reading, m series
    graph/E              sync/graph_error        rad     E = (A o D) 1, n+1 series
    matrix/D             sync/matrix             rad     D_ij = theta_i - theta_j, a heatmap
    cost/J               sync/J[0]                       the running J
    bus/load             bus/stats[0]                    bus load (fraction of the bitrate)
    bus/reference_age    bus/stats[5:5+n]        s       each follower's reference age p50
    recorder/counters    (the recorder)                  gaps, drops, malformed, per flush
    recorder/stats       (the recorder, at the end)      the final counters (markdown)

The heatmap of D is a ``DepthImage`` (float64, (n+1) x (n+1)) with the diverging CyanToYellow
colormap over the FIXED range ``[-matrix_range_rad, +matrix_range_rad]`` (default 0.5 rad):
cyan theta_i < theta_j, dark grey equal, yellow theta_i > theta_j; values beyond the range are
clamped, so colours mean the same angle difference in every frame and every run. The layout
(blueprint) is sent from code; the viewer follows the newest data.

Batching: a sample costs a header check and an append (on zenoh's callback thread, ~3 us);
every ``flush_s`` the main loop decodes each key's batch at once and hands each entity's rows
to the writer (``canflock.recording.writer``), which sends them to a viewer at once (ONE
``rr.send_columns`` per entity) and to the file in chunks of ``chunk_s`` of bus time (each
chunk of each entity costs about 0.7 kB of the file, so ``canflock record`` writes 5 s
chunks), split into parts of ``split_s`` of bus time when asked (``--split-every``). The
file of ``canflock record`` has no rerun footer (``write_footer=False``): its manifest of
every chunk would grow in memory until the file closes. What the recorder itself keeps is
bounded: the samples of one flush, the file's rows of one chunk, a counter set per key and
the last LAG_WINDOW arrival lags.

Sequence accounting, per key: the first sample sets the baseline (a recorder that joins late
counts nothing); a forward jump of k > 1 is a gap of k - 1 missed samples (the samples are
logged); the same seq again is a duplicate and an older seq an out-of-order sample (both
dropped), unless its bus_time is newer than the last one, which is a publisher restart (the
new numbering is taken). ``Recorder.stats()`` has the counters; they are logged when the
recorder closes, which flushes what is buffered and closes the sinks (the file gets them as
its closing document, the last thing in it; so does every part as it ends, with the counters
of that moment). ``run_recorder`` is the command-line entry: SIGINT and SIGTERM only set a
flag, the main loop then finishes, so a stopped recorder always leaves a complete file.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import logging
import math
import subprocess
import sys
import threading
import time
import tomllib
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import zenoh

from canflock.nodes.clock import Clock, WallClock
from canflock.nodes.runfolder import disk_full
from canflock.nodes.stop import Stop
from canflock.nodes.zsession import ZenohSetupError, open_session, rig_key
from canflock.protocol import telemetry
from canflock.protocol.sequence import SequenceTracker, Verdict
from canflock.protocol.telemetry import HEADER, Kind
from canflock.recording.layout import blueprint, bus_time_ns, reading_names
from canflock.recording.parts import format_period, parse_period, part_path
from canflock.recording.viewer import ViewerError, check_display, check_viewer_url, spawn_viewer
from canflock.recording.writer import Rows, Writer, WriterError, send_blueprint

log = logging.getLogger(__name__)
LAG_WINDOW = 65536  # arrival lags kept for the percentiles of stats()
STOP_POLL_S = 0.05  # run() looks at its stop this often between flushes
MAX_BUS_TIME_S = 9.2e9  # |bus_time| beyond this (or NaN/inf) does not fit datetime64[ns]


class RecorderSetupError(Exception):
    """A recorder that cannot start (no zenoh, output not writable, bad viewer URL): one
    sentence, exit code 2 on the command line."""


@contextlib.contextmanager
def viewer_errors() -> Iterator[None]:
    """A viewer that cannot be used is a recorder that cannot start."""
    try:
        yield
    except ViewerError as exc:
        raise RecorderSetupError(str(exc)) from None


@dataclass
class KeyStats:
    """What arrived on one key (see the module docstring for the sequence rules)."""

    received: int = 0
    logged: int = 0
    malformed: int = 0
    mismatched: int = 0
    wrong_encoding: int = 0  # put with another zenoh encoding than telemetry.ENCODING
    gaps: int = 0
    missed: int = 0
    duplicates: int = 0
    out_of_order: int = 0
    restarts: int = 0
    tracker: SequenceTracker = field(default_factory=SequenceTracker)

    @property
    def last_seq(self) -> int | None:
        """The sequence number of the last sample taken."""
        return self.tracker.last

    def sequence(self, seq: int, t: float) -> bool:
        """Account for ``seq`` at bus time ``t``; False if the sample is to be dropped."""
        verdict, missed = self.tracker.feed(seq, t)
        if verdict is Verdict.GAP:
            self.gaps += 1
            self.missed += missed
        elif verdict is Verdict.RESTART:
            self.restarts += 1
        elif verdict is Verdict.DUPLICATE:
            self.duplicates += 1
        elif verdict is Verdict.OLD:
            self.out_of_order += 1
        return verdict.accepted


@dataclass(frozen=True)
class _Series:
    """One entity fed by a key: the columns of its payload it takes (None: all), as scalars
    or (image) as the frames of a depth image."""

    entity: str
    column: int | slice | None = None
    image: bool = False

    def rows(self, t_ns: np.ndarray, values: np.ndarray) -> Rows:
        if self.image:
            return Rows(self.entity, t_ns, values, image=True)
        v = values if self.column is None else values[:, self.column]
        return Rows(self.entity, t_ns, v.reshape(len(v), -1))


@dataclass(frozen=True)
class _Route:
    """Where the samples of one key go: the kind and shape they must have, and the emitters."""

    kind: Kind
    shape: tuple[int, ...]
    emit: tuple[_Series, ...]
    header: tuple[int, int, int, int] = field(init=False)  # (version, kind, rows, cols)
    size: int = field(init=False)  # bytes of such a sample

    def __post_init__(self) -> None:
        rows, cols = self.shape if len(self.shape) == 2 else (1, self.shape[0])
        object.__setattr__(self, "header", (telemetry.VERSION, int(self.kind), rows, cols))
        object.__setattr__(self, "size", HEADER.size + 8 * rows * cols)


@dataclass
class _Totals:
    received: int = 0
    unknown_key: int = 0
    rows_sent: int = 0
    flushes: int = 0
    lags: collections.deque[float] = field(
        default_factory=lambda: collections.deque(maxlen=LAG_WINDOW)
    )


class Recorder:
    """Record ``canflock/<rig>/**`` into rerun (see the module docstring).

    rig: the rig name; n: followers; reading_names: names of the m sync errors of sync/errors
    (``reading_names(reading, n)``); session: an open zenoh session to subscribe with (None: feed
    samples with ``ingest``, as tests do); out: the .rrd file to write, or with split_s the name
    of its parts (None: none); viewer: None, ``"spawn"`` (start a viewer bound to 127.0.0.1) or a
    URL ``rerun+http://127.0.0.1:9876/proxy`` of a running one; flush_s: how often buffered rows
    are sent; matrix_range_rad: the fixed colour range of D; split_s, keep, chunk_s,
    write_footer: how the file is written (``canflock.recording.writer``: parts of split_s
    seconds of bus time, the newest keep of them, chunks of chunk_s; rerun's footer, whose
    manifest grows in memory until the file closes).

    Use as a context manager, or call ``close()``: it flushes, logs the final counters and
    closes the sinks. ``run(stop)`` flushes every flush_s until ``stop`` is set.
    """

    def __init__(
        self,
        rig: str,
        n: int,
        reading_names: Sequence[str],
        session: zenoh.Session | None,
        out: Path | None,
        viewer: str | None,
        *,
        flush_s: float = 0.25,
        matrix_range_rad: float = 0.5,
        write_footer: bool = True,
        recording_id: str | None = None,
        split_s: float = 0.0,
        keep: int | None = None,
        chunk_s: float = 0.0,
    ) -> None:
        if n < 1:
            raise RecorderSetupError(f"a rig needs at least one follower (got n = {n})")
        if not flush_s > 0 or not matrix_range_rad > 0:
            raise RecorderSetupError("flush_s and matrix_range_rad must be positive")
        if out is None and viewer is None:
            raise RecorderSetupError("nothing to record to: give an output file or a viewer")
        if not split_s >= 0 or not chunk_s >= 0 or (keep is not None and keep < 1):
            raise RecorderSetupError("split_s and chunk_s must be >= 0, keep >= 1")
        if keep is not None and not split_s > 0:
            raise RecorderSetupError("keep: only with parts (a split period)")
        try:
            self.prefix = rig_key(rig) + "/"
        except ZenohSetupError as exc:
            raise RecorderSetupError(str(exc)) from None
        self.rig = rig
        self.n = n
        self.names = tuple(reading_names)
        self.flush_s = flush_s
        self.matrix_range_rad = matrix_range_rad
        self.out = out
        self.viewer_url: str | None = None
        self.viewer_process: subprocess.Popen[bytes] | None = None
        self._lock = threading.Lock()
        self._pending: dict[str, tuple[list[float], list[bytes]]] = {}
        self._keys: dict[str, KeyStats] = {}
        self._totals = _Totals()
        self._latest = -math.inf
        self._closed = False
        self._subscriber: Any = None
        self._routes = self._make_routes()
        if out is not None:
            check_writable(part_path(out, 0) if split_s > 0 else out)
        with viewer_errors():
            if viewer == "spawn":
                self.viewer_process, self.viewer_url = spawn_viewer()
            elif viewer is not None:
                self.viewer_url = check_viewer_url(viewer)
        try:
            self.writer = Writer(
                recording_id or f"{rig}-{uuid.uuid4().hex[:12]}",
                self._setup,
                lambda: stats_markdown(self.stats()),
                out,
                self.viewer_url,
                split_s=split_s,
                keep=keep,
                chunk_s=chunk_s,
                write_footer=write_footer,
                continues=recording_id is None,
            )
        except WriterError as exc:
            raise RecorderSetupError(str(exc)) from None
        if session is not None:
            self._subscriber = session.declare_subscriber(self.prefix + "**", self._on_sample)

    # -- static data ----------------------------------------------------------------------

    def _setup(self, rec: rr.RecordingStream) -> None:
        """A new stream's (the viewer's, a file's, a part's) name, blueprint and static data."""
        rec.send_recording_name(f"canflock rig {self.rig}")
        send_blueprint(rec, blueprint(self.matrix_range_rad))
        log = rec.log
        n = self.n
        log("angles/theta_0", rr.SeriesLines(names="theta_0 (leader)"), static=True)
        for i in range(1, n + 1):
            log(f"angles/theta_{i}", rr.SeriesLines(names=f"theta_{i}"), static=True)
            log(f"effort/u_{i}", rr.SeriesLines(names=f"u_{i}"), static=True)
        tracking = [f"e_{i} = theta_0 - theta_{i}" for i in range(1, n + 1)]
        log("tracking/e", rr.SeriesLines(names=tracking), static=True)
        log("sync/E", rr.SeriesLines(names=list(self.names)), static=True)
        log("graph/E", rr.SeriesLines(names=[f"E_{i}" for i in range(n + 1)]), static=True)
        log("cost/J", rr.SeriesLines(names="J"), static=True)
        log("bus/load", rr.SeriesLines(names="load (fraction of the bitrate)"), static=True)
        ages = [f"follower {i}" for i in range(1, n + 1)]
        log("bus/reference_age", rr.SeriesLines(names=ages), static=True)
        log("recorder/counters", rr.SeriesLines(names=list(COUNTERS)), static=True)
        fmt = rr.components.ImageFormat(width=n + 1, height=n + 1, channel_datatype="F64")
        r = self.matrix_range_rad
        depth = rr.DepthImage.from_fields(
            format=fmt, colormap="cyantoyellow", depth_range=[-r, r], meter=1.0
        )
        log("matrix/D", depth, static=True)

    def _make_routes(self) -> dict[str, _Route]:
        """Every key of ``telemetry.SCHEMA`` with the shape it must have and its entities."""
        n, m = self.n, len(self.names)
        by = telemetry.BY_KIND
        ages = len(by[Kind.BUS].columns)
        emit: dict[Kind, tuple[_Series, ...]] = {
            Kind.LEADER: (_Series("angles/theta_0", by[Kind.LEADER].column("theta")),),
            Kind.TRACKING: (_Series("tracking/e"),),
            Kind.SYNC: (_Series("sync/E"),),
            Kind.GRAPH: (_Series("graph/E"),),
            Kind.MATRIX: (_Series("matrix/D", image=True),),
            Kind.COST: (_Series("cost/J", by[Kind.COST].column("J")),),
            Kind.BUS: (
                _Series("bus/load", by[Kind.BUS].column("load")),
                _Series("bus/reference_age", slice(ages, ages + n)),
            ),
        }
        motor = by[Kind.MOTOR]
        out: dict[str, _Route] = {}
        for channel in telemetry.SCHEMA:
            shape = channel.dims(n, m)
            if not channel.per_follower:
                out[channel.key] = _Route(channel.kind, shape, emit[channel.kind])
                continue
            for i, key in enumerate(channel.keys(n), start=1):
                follower = (
                    _Series(f"angles/theta_{i}", motor.column("theta")),
                    _Series(f"effort/u_{i}", motor.column("u")),
                )
                out[key] = _Route(channel.kind, shape, follower)
        return out

    # -- samples ----------------------------------------------------------------------------

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self.ingest(str(sample.key_expr), sample.payload.to_bytes(), encoding=str(sample.encoding))

    def ingest(
        self,
        key: str,
        data: bytes,
        arrival: float | None = None,
        encoding: str = telemetry.ENCODING,
    ) -> bool:
        """Check and buffer one sample of ``key`` (the full zenoh key); False if it was
        dropped (put with another zenoh encoding, malformed, unknown key, wrong kind or shape,
        duplicate, out of order).
        ``arrival`` (epoch s, default now) gives the lag behind bus_time in stats().

        Only the header is read here (the values are decoded per batch in flush); a sample
        that is not exactly what its key carries goes through ``telemetry.decode``, which
        tells a malformed payload (PayloadError) from a valid one of the wrong kind or shape.
        """
        arrival = time.time() if arrival is None else arrival
        sub = key[len(self.prefix) :] if key.startswith(self.prefix) else None
        with self._lock:
            if self._closed:  # arrived while closing: the file is being finished without it
                return False
            totals = self._totals
            totals.received += 1
            route = self._routes.get(sub) if sub is not None else None
            if sub is None or route is None:
                totals.unknown_key += 1
                return False
            ks = self._keys.get(sub)
            if ks is None:
                ks = self._keys[sub] = KeyStats()
            ks.received += 1
            if encoding != telemetry.ENCODING:
                ks.wrong_encoding += 1
                return False
            header = HEADER.unpack_from(data) if len(data) >= HEADER.size else None
            if header is None or header[:4] != route.header or len(data) != route.size:
                try:
                    telemetry.decode(data)
                except telemetry.PayloadError:
                    ks.malformed += 1
                else:
                    ks.mismatched += 1
                return False
            seq, t = header[4], header[5]
            if not -MAX_BUS_TIME_S < t < MAX_BUS_TIME_S:  # NaN and inf included
                ks.malformed += 1
                return False
            if not ks.sequence(seq, t):
                return False
            ks.logged += 1
            pending = self._pending.get(sub)
            if pending is None:
                pending = self._pending[sub] = ([], [])
            pending[0].append(t)
            pending[1].append(data)
            self._latest = max(self._latest, t)
            totals.lags.append(arrival - t)
            return True

    def flush(self) -> int:
        """Send every buffered row (one send_columns per entity to the viewer; to the file, as
        the writer holds and splits them); the number of samples sent."""
        with self._lock:
            pending, self._pending = self._pending, {}
            latest = self._latest
        batch: list[Rows] = []
        rows = 0
        for sub, (times, datas) in pending.items():
            route = self._routes[sub]
            body = b"".join([d[HEADER.size :] for d in datas])
            values = np.frombuffer(body, dtype="<f8").reshape(len(datas), *route.shape)
            t_ns = bus_time_ns(np.array(times)).astype(np.int64)
            batch.extend(series.rows(t_ns, values) for series in route.emit)
            rows += len(datas)
        if rows:
            s = self.stats()
            counts = np.array([[float(s[k]) for k in COUNTERS]])
            t = bus_time_ns(np.array([latest])).astype(np.int64)
            batch.append(Rows("recorder/counters", t, counts))
            self.writer.send(batch)
        else:  # nothing came since the last flush: what the file's chunk holds goes out now
            self.writer.drain()
        with self._lock:
            self._totals.rows_sent += rows
            self._totals.flushes += 1
        return rows

    def sync(self) -> None:
        """Block until every row sent so far is in the file (held rows written) and on its way
        to the viewer: what a test does before it kills the process."""
        self.writer.sync()

    def stats(self) -> dict[str, Any]:
        """Counters: totals over every key, the arrival lag behind bus_time, and per key."""
        with self._lock:
            keys = {k: _key_dict(v) for k, v in sorted(self._keys.items())}
            t = self._totals
            lags = np.array(t.lags)
            out: dict[str, Any] = {
                "received": t.received,
                "logged": sum(v["logged"] for v in keys.values()),
                "rows_sent": t.rows_sent,
                "flushes": t.flushes,
                "unknown_key": t.unknown_key,
            }
        for name in (
            "malformed",
            "mismatched",
            "wrong_encoding",
            "gaps",
            "missed",
            "duplicates",
            "out_of_order",
            "restarts",
        ):
            out[name] = sum(v[name] for v in keys.values())
        out["lag_s"] = (
            {
                "p50": float(np.percentile(lags, 50)),
                "p99": float(np.percentile(lags, 99)),
                "max": float(lags.max()),
                "samples": int(lags.size),
            }
            if lags.size
            else None
        )
        out["keys"] = keys
        writer = getattr(self, "writer", None)  # stats() of a recorder still being built
        out["parts"] = writer.info() if writer is not None else []
        out["parts_deleted"] = writer.deleted if writer is not None else 0
        return out

    # -- running and closing ----------------------------------------------------------------

    def run(
        self,
        stop: Callable[[], bool],
        duration_s: float | None = None,
        clock: Clock | None = None,
    ) -> dict[str, Any]:
        """Flush every flush_s on ``clock`` (the wall clock by default) until ``stop()`` (or
        duration_s has passed), then close; the final stats."""
        clock = clock or WallClock(spin_s=0.0)
        deadline = math.inf if duration_s is None else clock.now() + duration_s
        try:
            while not stop():
                left = deadline - clock.now()
                if left <= 0:
                    break
                until = clock.now() + min(self.flush_s, left)
                while not stop() and (now := clock.now()) < until:
                    clock.sleep_until(min(until, now + STOP_POLL_S))
                self.flush()
        finally:
            stats = self.close()
        return stats

    def close(self) -> dict[str, Any]:
        """Stop receiving, flush, close the file (the final counters last in it) and the
        viewer's stream; the final stats."""
        with self._lock:  # from here on no sample is taken: all that was is in the file
            was, self._closed = self._closed, True
        if was:
            return self.stats()
        if self._subscriber is not None:
            with contextlib.suppress(Exception):
                self._subscriber.undeclare()
        try:
            self.flush()
        finally:
            self.writer.close()
        return self.stats()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


COUNTERS = (
    "gaps",
    "missed",
    "duplicates",
    "out_of_order",
    "restarts",
    "malformed",
    "mismatched",
    "unknown_key",
)


def _key_dict(ks: KeyStats) -> dict[str, Any]:
    return {
        "received": ks.received,
        "logged": ks.logged,
        "malformed": ks.malformed,
        "mismatched": ks.mismatched,
        "wrong_encoding": ks.wrong_encoding,
        "gaps": ks.gaps,
        "missed": ks.missed,
        "duplicates": ks.duplicates,
        "out_of_order": ks.out_of_order,
        "restarts": ks.restarts,
        "last_seq": ks.last_seq,
    }


def stats_markdown(stats: dict[str, Any]) -> str:
    """The final counters as a markdown document (entity recorder/stats), JSON included."""
    rows = "\n".join(
        f"| {k} | {v['received']} | {v['logged']} | {v['gaps']} | {v['missed']} | "
        f"{v['duplicates']} | {v['out_of_order']} | "
        f"{v['malformed'] + v['mismatched'] + v['wrong_encoding']} |"
        for k, v in stats["keys"].items()
    )
    totals = ", ".join(f"{k} {stats[k]}" for k in ("received", "logged", *COUNTERS))
    parts = "\n".join(
        f"| {p['name']} | {p['rows']} | {p['bytes']} | {_span(p)} |" for p in stats["parts"]
    )
    deleted = f", {stats['parts_deleted']} older deleted" if stats["parts_deleted"] else ""
    return (
        f"# Recorder\n\n{totals}\n\n"
        "| key | received | logged | gaps | missed | duplicates | out of order | malformed |\n"
        f"|---|---|---|---|---|---|---|---|\n{rows}\n\n"
        f"Files ({len(stats['parts'])}{deleted}; this one still open, its bytes so far):\n\n"
        f"| file | rows | bytes | bus time |\n|---|---|---|---|\n{parts}\n\n"
        f"```json\n{json.dumps(stats, indent=1)}\n```\n"
    )


def _span(part: dict[str, Any]) -> str:
    a, b = part["first_bus_time"], part["last_bus_time"]
    return "-" if a is None else f"{a:.3f} .. {b:.3f} s ({b - a:.1f} s)"


# -- setup helpers ----------------------------------------------------------------------------


def check_writable(out: Path) -> None:
    """RecorderSetupError unless ``out`` can be written (its folder exists, it is no folder)."""
    if out.is_dir():
        raise RecorderSetupError(f"cannot write {out}: it is a folder")
    if not out.parent.is_dir():
        raise RecorderSetupError(f"cannot write {out}: no folder {out.parent}")
    existed = out.exists()
    try:
        with out.open("ab"):
            pass
    except OSError as exc:
        raise RecorderSetupError(f"cannot write {out}: {exc.strerror or exc}") from None
    if not existed:
        out.unlink(missing_ok=True)


def open_zenoh(connect: Sequence[str], config_file: str | None, timeout_s: float) -> zenoh.Session:
    """A client session, or RecorderSetupError if it is not open within timeout_s (canflock's
    clients wait for their router forever; a recorder says so and stops)."""
    box: dict[str, Any] = {}

    def target() -> None:
        try:
            box["session"] = open_session("client", connect, (), config_file)
        except ZenohSetupError as exc:
            box["error"] = exc

    thread = threading.Thread(target=target, name="zenoh-open", daemon=True)
    thread.start()
    thread.join(timeout_s)
    if "error" in box:
        raise RecorderSetupError(str(box["error"]))
    if "session" not in box:
        where = ", ".join(connect) or config_file or "the configured endpoints"
        raise RecorderSetupError(
            f"cannot reach zenoh at {where} within {timeout_s:g} s (is the bridge or router up?)"
        )
    session: zenoh.Session = box["session"]
    return session


def rig_config(session: zenoh.Session, rig: str, timeout_s: float) -> tuple[int, str]:
    """(n, sync reading) of the scenario the bridge answers on ``canflock/<rig>/config``."""
    from canflock.rig import scenario_file

    key = rig_key(rig, "config")
    for reply in session.get(key, timeout=timeout_s):
        if reply.ok is None:
            continue
        text = reply.ok.payload.to_string()
        try:
            parsed = scenario_file.rig_from_dict(tomllib.loads(text), label=key)
        except (tomllib.TOMLDecodeError, scenario_file.ScenarioFileError) as exc:
            raise RecorderSetupError(f"{key} answered an unusable scenario: {exc}") from None
        return parsed.scenario.n, parsed.scenario.metrics.sync_reading
    raise RecorderSetupError(
        f"no answer on {key} within {timeout_s:g} s: is the bridge running? "
        "(or give --followers N or a SCENARIO)"
    )


def _rig_shape(args: argparse.Namespace, session: zenoh.Session | None) -> tuple[int, str]:
    """(n, reading) from SCENARIO, else --followers/--reading, else the bridge's config."""
    if args.scenario:
        from canflock.rig import scenario_file

        try:
            s = scenario_file.load(args.scenario)
        except scenario_file.ScenarioFileError as exc:
            raise RecorderSetupError(str(exc)) from None
        if args.followers is not None and args.followers != s.n:
            raise RecorderSetupError(
                f"--followers {args.followers} disagrees with the scenario ({s.n} followers)"
            )
        return s.n, s.metrics.sync_reading
    if args.followers is not None:
        return args.followers, args.reading
    assert session is not None
    return rig_config(session, args.rig, args.connect_timeout)


def _check_args(args: argparse.Namespace) -> None:
    """RecorderSetupError for arguments that cannot work, before anything waits on zenoh."""
    if args.followers is not None and args.followers < 1:
        raise RecorderSetupError(f"--followers: at least 1 (got {args.followers})")
    for name in ("duration", "connect_timeout", "flush_s", "matrix_range"):
        value = getattr(args, name)
        if value is not None and not value > 0:
            option = "--" + {"flush_s": "flush"}.get(name, name).replace("_", "-")
            raise RecorderSetupError(f"{option}: must be positive (got {value})")
    split_s = split_period(args)
    if args.chunk_s is not None and not args.chunk_s >= 0:
        raise RecorderSetupError(f"--chunk: must be >= 0 (got {args.chunk_s})")
    if args.keep is not None and (args.keep < 1 or not split_s > 0):
        raise RecorderSetupError(
            f"--keep: at least 1 part (got {args.keep})" if args.keep < 1
            else "--keep: only with --split-every (parts to keep)"
        )  # fmt: skip
    if (args.split_every != "0" or args.keep is not None) and args.out is None:
        raise RecorderSetupError("--split-every and --keep: only with --out")
    if args.out is not None:
        check_writable(part_path(args.out, 0) if split_s > 0 else args.out)
    with viewer_errors():
        if args.viewer == "spawn":
            check_display()
        elif args.viewer is not None:
            check_viewer_url(args.viewer)
    try:
        rig_key(args.rig)
    except ZenohSetupError as exc:
        raise RecorderSetupError(str(exc)) from None


def split_period(args: argparse.Namespace) -> float:
    """--split-every in seconds (0: one file); RecorderSetupError if it is no period."""
    try:
        return parse_period(args.split_every)
    except ValueError as exc:
        raise RecorderSetupError(f"--split-every {exc}") from None


def run_recorder(args: argparse.Namespace) -> int:
    """``canflock record`` / ``canflock view``: record until SIGINT, SIGTERM or --duration.

    Arguments (``canflock.cli.record.add_recorder_args``): rig, followers, reading,
    scenario, connect, zenoh_config, connect_timeout, out, viewer, duration, flush_s,
    chunk_s, split_every, keep, matrix_range. The file has no rerun footer (see
    ``canflock.recording.writer``: the footer's manifest grows in memory until it closes).
    Prints the final stats as one JSON line on stdout. Exit codes: 0 done, 1 failed while
    running, 2 setup (zenoh unreachable, output not writable, bad arguments).
    """
    try:
        _check_args(args)
        given = args.scenario or args.followers is not None
        shape = _rig_shape(args, None) if given else None  # fail before waiting for zenoh
        connect = args.connect or ([] if args.zenoh_config else ["tcp/127.0.0.1:7447"])
        session = open_zenoh(connect, args.zenoh_config, args.connect_timeout)
    except RecorderSetupError as exc:
        print(f"canflock: {exc}", file=sys.stderr)
        return 2
    stop = Stop()  # a signal ends the main loop: flush, final counters, footer
    try:
        with stop.installed():
            try:
                recorder = _recorder(args, session, shape)
            except (RecorderSetupError, ValueError) as exc:
                print(f"canflock: {exc}", file=sys.stderr)
                return 2
            stats = _record(recorder, args, session, stop)
    finally:
        with contextlib.suppress(Exception):
            session.close()
    if stats is None:
        return 1
    _report(stats, recorder.prefix)
    return 0


def _recorder(args: argparse.Namespace, session: Any, shape: tuple[int, str] | None) -> Recorder:
    """The recorder of the arguments, on ``session`` (the rig's shape asked of the bridge
    when the arguments do not give it)."""
    n, reading = shape or _rig_shape(args, session)
    recorder = Recorder(
        args.rig,
        n,
        reading_names(reading, n),
        session,
        args.out,
        args.viewer,
        flush_s=args.flush_s,
        matrix_range_rad=args.matrix_range,
        write_footer=False,
        split_s=split_period(args),
        keep=args.keep,
        chunk_s=args.chunk_s,
    )
    split = recorder.writer.split_s
    out = args.out and (
        f"{args.out} in parts of {format_period(split)} of bus time"
        + (f" (the newest {args.keep} kept)" if args.keep else "")
        if split
        else str(args.out)
    )
    where = " and ".join(x for x in (out or "", recorder.viewer_url or "") if x)
    log.info("recording %s** (%d followers, reading %s) to %s", recorder.prefix, n, reading, where)
    return recorder


def _record(
    recorder: Recorder, args: argparse.Namespace, session: Any, stop: Stop
) -> dict[str, Any] | None:
    """Record until stopped, holding the recorder's presence token (the supervisor waits for
    it before it starts the rig); the final stats, None when recording failed (said why)."""
    from canflock.nodes.presence import clear_ready, mark_ready

    token = session.liveliness().declare_token(rig_key(args.rig, "nodes", "recorder"))
    ready = mark_ready("recorder")
    try:
        return recorder.run(stop, args.duration)
    except Exception as exc:  # the file is closed by run(); say what broke, in one line
        if args.out is not None and disk_full(args.out.parent):
            log.error(
                "the disk under %s is full (No space left on device): recording stopped; the "
                "file reads up to the last chunk written", args.out,
            )  # fmt: skip
        else:
            log.error("failed: %s: %s", type(exc).__name__, exc)
        return None
    finally:
        clear_ready(ready)
        with contextlib.suppress(Exception):
            token.undeclare()


def _report(stats: dict[str, Any], prefix: str) -> None:
    """The final stats: one JSON line on stdout, a summary line on stderr."""
    print(json.dumps(stats), flush=True)
    dropped = stats["duplicates"] + stats["out_of_order"]
    bad = stats["malformed"] + stats["mismatched"] + stats["wrong_encoding"]
    log.info(
        "%d samples logged, %d gaps (%d missed), %d dropped, %d malformed, %d on unknown keys",
        stats["logged"], stats["gaps"], stats["missed"], dropped, bad, stats["unknown_key"],
    )  # fmt: skip
    if stats["received"] == 0:
        log.warning("nothing arrived on %s**", prefix)
