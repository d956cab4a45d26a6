"""What a long run keeps: its newest span whole, one sample in ``stride`` before it.

A day of the default rig (1 kHz, four followers, every service) written losslessly is about
26 GB: per hour some 660 MB of node samples (float64 states of a simulated plant, close to
incompressible), 240 MB of gzipped bus log and 190 MB of recording (bench_soak, 40 min). So
a run keeps (``Retention``, ``canflock demo --keep-full`` and ``--thin``), and grows by about
150 MB an hour, under 4 GB a day:

- the newest ``full_s`` of the run (15 minutes by default) whole: every tick, frame and
  recorded sample;
- everything older one in ``stride`` (10 by default: 100 Hz of a 1 kHz rig):
  - the node sample parts (``nodes/<name>/part-*.npz``, ``samples.thin_part``): every table
    keeps rows 0, stride, 2 stride, ... and the part says ``stride``;
  - the bus log's closed segments (``buslog.thin_segment``): the periodic process data (the
    Reference and the motors' State frames) one in stride per identifier, every other frame
    (NMT, EMCY, SDO, heartbeats, error frames) kept;
  - the recording's finished parts (``canflock.recording.thin``): every entity one row in
    stride, its static data and the recorder's counters whole.

Nothing of the summary is lost to it: a ``LiveSummary`` reads every sample part as it lands,
and a part is thinned only once every reader of it has read it (and once the summary has
folded the window it lies in), so J, J per window, the convergence times and the latency
histograms still see every tick and every frame. A run no longer than ``full_s`` is never
thinned: its folder is what it always was. ``Retention.KEEP_ALL`` (``--keep-full all``)
thins nothing.

The demo's ``Keeper`` does it, in a thread of the demo process at the lowest priority, one
pass every ``PASS_S``: the summary's reading, then the sample parts, then, in a subprocess
of its own (nice 19; the demo process imports neither python-can's readers for this nor
rerun), the closed bus log segments and finished recording parts older than ``full_s`` by
their last write. ``retention.json`` in the run folder says what was thinned (per kind: files,
bytes before and after) and what failed; a file that cannot be thinned (cut short by a
kill -9) is left as it is, counted.

``python -m canflock.nodes.retention bus --stride N SEGMENT...`` is the subprocess's entry for
bus log segments (one JSON line per segment).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, ClassVar, Final

from canflock.nodes import runfolder
from canflock.nodes.samples import SamplesError, thin_part

if TYPE_CHECKING:
    from canflock.nodes.summary import LiveSummary
    from canflock.rig.rig import Rig

#: the newest span of a run kept whole (s), by default
FULL_S: Final = 900.0
#: one row or frame in STRIDE is kept of what is older, by default
STRIDE: Final = 10
#: a run that thins rotates its bus log and splits its recording this often (bus time, s)
ROTATE_S: Final = 300.0
#: the keeper's pass (s)
PASS_S: Final = 10.0
#: how long the end of a run waits for a thinning subprocess before it stops it (s)
STOP_WAIT_S: Final = 60.0
REPORT: Final = "retention.json"


@dataclass(frozen=True)
class Retention:
    """The newest ``full_s`` seconds kept whole, one in ``stride`` of what is older."""

    full_s: float = FULL_S
    stride: int = STRIDE
    KEEP_ALL: ClassVar[Retention]

    def __post_init__(self) -> None:
        if not self.full_s > 0:
            raise ValueError(f"the span kept whole must be > 0 s (got {self.full_s})")
        if self.stride < 1:
            raise ValueError(f"the thinning stride must be >= 1 (got {self.stride})")

    @property
    def thins(self) -> bool:
        return math.isfinite(self.full_s) and self.stride > 1

    def thins_run(self, duration_s: float) -> bool:
        """Whether a run of ``duration_s`` (inf: until stopped) is thinned at all."""
        return self.thins and duration_s > self.full_s

    def describe(self) -> str:
        if not self.thins:
            return "everything kept whole"
        return f"the newest {_span(self.full_s)} whole, 1 in {self.stride} before"


Retention.KEEP_ALL = Retention(math.inf, 1)
#: the default retention
DEFAULT: Final = Retention()


def _span(seconds: float) -> str:
    for unit, size in (("h", 3600.0), ("min", 60.0)):
        if seconds >= size and (seconds / size).is_integer():
            return f"{int(seconds / size)} {unit}"
    return f"{seconds:g} s"


def parse_keep_full(spec: str) -> float:
    """--keep-full: a span such as ``15min``, ``1h``, ``900s`` or ``900``, or ``all`` (inf);
    ValueError saying what is wrong."""
    from canflock.recording.parts import parse_period

    if spec.strip().lower() in ("all", "inf", "forever"):
        return math.inf
    seconds = parse_period(spec)
    if not seconds > 0:
        raise ValueError(f"{spec!r}: the span kept whole must be > 0 (or 'all')")
    return seconds


@dataclass
class _Kind:
    """What was thinned of one kind of file."""

    files: int = 0
    bytes_before: int = 0
    bytes_after: int = 0
    failed: int = 0
    errors: list[str] = field(default_factory=list)

    def add(self, before: int, after: int) -> None:
        self.files += 1
        self.bytes_before += before
        self.bytes_after += after

    def fail(self, why: str) -> None:
        self.failed += 1
        if len(self.errors) < 20:
            self.errors.append(why)


class Keeper:
    """Thins a running demo's run folder as ``Retention`` says (the module docstring).

    ``step()`` is one pass (tests call it with their own ``wall`` clock); ``start()`` runs
    passes every ``PASS_S`` in a thread until ``stop()``, which also ends a thinning
    subprocess still at work. ``live`` is the summary read so far, for ``summarize_run``.
    ``ended(name)`` tells it a node stopped (its parts end where they end)."""

    def __init__(
        self,
        run: Path,
        rig: Rig,
        retention: Retention,
        bus_stems: Sequence[str] = ("bus",),
        recording: Path | None = None,
        wall: Callable[[], float] = time.time,
        window_s: float | None = None,
    ) -> None:
        from canflock.nodes.summary import WINDOW_S, LiveSummary

        self.run, self.retention, self.wall = run, retention, wall
        window = window_s or min(WINDOW_S, retention.full_s)  # a short span: short windows
        self.live: LiveSummary = LiveSummary(run / "nodes", rig, window)
        self.bus_stems, self.recording = tuple(bus_stems), recording
        self.kinds = {"samples": _Kind(), "bus_log": _Kind(), "recording": _Kind()}
        self.thinned_parts: dict[str, int] = {}  # per node: how many of its parts were read
        self.done: set[Path] = set()  # segments and recording parts thinned (or failed)
        self.error: str | None = None  # the pass that failed: no more thinning
        self._jobs: dict[str, _Job] = {}  # one a kind at a time
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def ended(self, name: str) -> None:
        self.live.ended(name)

    # -- the passes -----------------------------------------------------------------------
    def step(self) -> None:
        """One pass: read on, thin what is old enough and read."""
        if self.error is not None:
            return
        try:
            self.live.advance()
            self._samples()
            self._files()
        except (SamplesError, OSError, ValueError) as exc:
            self.error = f"{type(exc).__name__}: {exc}"
            runfolder.say(f"retention: stopped thinning: {self.error}")
        self.write_report()

    def _samples(self) -> None:
        """The sample parts every reader has read, older than the newest by full_s and
        within the windows the summary folded."""
        kind = self.kinds["samples"]
        consumed = {name: self.live.consumed(name) for name in self.live.readers}
        ends = [e for parts in consumed.values() for _, e in parts if math.isfinite(e)]
        if not ends:
            return
        before = min(max(ends) - self.retention.full_s, self.live.folded_s)
        for name, parts in consumed.items():
            k = self.thinned_parts.get(name, 0)
            while k < len(parts) and parts[k][1] < before:
                path = parts[k][0]
                size = path.stat().st_size
                try:
                    thin_part(path, self.retention.stride)
                    kind.add(size, path.stat().st_size)
                except SamplesError as exc:
                    kind.fail(str(exc))
                k += 1
            self.thinned_parts[name] = k

    def _files(self) -> None:
        """The closed bus log segments and recording parts older than full_s, in a
        subprocess, one batch of each kind at a time."""
        for kind, job in list(self._jobs.items()):
            if job.proc.poll() is not None:
                self._collect(kind)
        old = self.wall() - self.retention.full_s
        for kind, files, argv in self._candidates():
            todo = [p for p in files[:-1] if p not in self.done and _mtime(p) < old]
            if todo and kind not in self._jobs:
                self._jobs[kind] = _Job(todo, argv)

    def _candidates(self) -> list[tuple[str, list[Path], list[str]]]:
        from canflock.nodes.buslog import bus_log_files

        stride = ["--stride", str(self.retention.stride)]
        out = [
            ("bus_log", bus_log_files(self.run, stem), ["-m", "canflock.nodes.retention", "bus"])
            for stem in self.bus_stems
        ]
        if self.recording is not None:
            from canflock.recording.parts import of_stem

            out.append(("recording", of_stem(self.recording), ["-m", "canflock.recording.thin"]))
        return [(kind, files, [*argv, *stride]) for kind, files, argv in out]

    def _collect(self, kind_name: str) -> None:
        """What the finished subprocess of a kind thinned (one JSON line per file)."""
        job = self._jobs.pop(kind_name)
        kind = self.kinds[kind_name]
        out, err = job.output()
        seen = set()
        for line in out.splitlines():
            with contextlib.suppress(ValueError, KeyError, TypeError):
                got = json.loads(line)
                path = Path(got["path"] if "path" in got else got["part"])
                seen.add(path)
                if got.get("error"):
                    kind.fail(f"{path.name}: {got['error']}")
                else:
                    kind.add(int(got["bytes_in"]), int(got["bytes_out"]))
        for path in job.todo:
            if path not in seen:
                why = err or f"exit {job.proc.returncode}"
                kind.fail(f"{path.name}: not thinned ({why})")
            self.done.add(path)

    # -- the thread -----------------------------------------------------------------------
    def start(self) -> None:
        def work() -> None:
            with contextlib.suppress(OSError):  # this thread only, on Linux
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
            while not self._stop.wait(PASS_S):
                self.step()

        self._thread = threading.Thread(target=work, name="retention", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """End the passes; a subprocess still thinning gets STOP_WAIT_S, then is stopped
        (its files are whole either way: each is replaced in one rename)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        deadline = time.monotonic() + STOP_WAIT_S
        for kind, job in list(self._jobs.items()):
            try:
                job.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                job.proc.kill()
                job.proc.wait()
            self._collect(kind)
        self.write_report()

    def report(self) -> dict[str, Any]:
        r = self.retention
        return {
            "full_s": r.full_s if math.isfinite(r.full_s) else None,
            "stride": r.stride,
            "kept": r.describe(),
            "parts_read": dict(self.thinned_parts),
            **{name: asdict(kind) for name, kind in self.kinds.items()},
            "error": self.error,
        }

    def write_report(self) -> None:
        with contextlib.suppress(OSError):  # a full disk: the next pass tries again
            runfolder.write_text(self.run / REPORT, json.dumps(self.report(), indent=1))


def _mtime(path: Path) -> float:
    try:
        return path.stat().st_mtime
    except OSError:
        return math.inf


def _last_line(text: str) -> str:
    lines = [line for line in text.splitlines() if line.strip()]
    return lines[-1].strip() if lines else ""


@dataclass
class _Job:
    """A niced subprocess thinning ``todo``: stdout a pipe (one short line per file), stderr a
    temporary file (whatever it says cannot fill a pipe and stall it)."""

    todo: list[Path]
    argv: list[str]
    err: IO[bytes] = field(default_factory=tempfile.TemporaryFile)
    proc: subprocess.Popen[str] = field(init=False)

    def __post_init__(self) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, *self.argv, *map(str, self.todo)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=self.err,
            text=True,
            preexec_fn=lambda: os.nice(19),  # noqa: PLW1509 (nothing but nice before exec)
        )

    def output(self) -> tuple[str, str]:
        """Its stdout and the last line of its stderr, once it ended."""
        out, _ = self.proc.communicate()
        with contextlib.suppress(OSError, ValueError), self.err:
            self.err.seek(0)
            return out, _last_line(self.err.read().decode(errors="replace"))
        return out, ""


# -- the subprocess entry for bus log segments ----------------------------------------------
def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m canflock.nodes.retention",
        description="Thin closed bus log segments in place: the periodic process data one "
        "frame in STRIDE per identifier, every other frame kept (canflock.nodes.retention). "
        "One JSON line per segment: path, frames_in, frames_kept, bytes_in, bytes_out, or "
        "error.",
    )
    sub = parser.add_subparsers(dest="what", required=True)
    bus = sub.add_parser("bus", help="thin bus log segments (any format the bus log writes)")
    bus.add_argument("segments", nargs="+", type=Path, metavar="SEGMENT")
    bus.add_argument("--stride", type=int, default=STRIDE, help=f"default {STRIDE}")
    args = parser.parse_args(argv)
    if args.stride < 1:
        parser.error(f"--stride must be >= 1 (got {args.stride})")
    from canflock.nodes.buslog import BusLogError, ThinError, thin_segment

    failed = 0
    for path in args.segments:
        line: dict[str, Any] = {"path": str(path)}
        try:
            line |= asdict(thin_segment(path, args.stride))
        except (BusLogError, ThinError, OSError) as exc:
            line["error"] = str(exc)
            failed += 1
        print(json.dumps(line), flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
