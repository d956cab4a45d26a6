"""How the rig starts its processes: ``Launcher(mode).start(argv, log)`` runs
``canflock <argv>`` as a process of its own, its stdout and stderr in ``log``.

Two modes, the same processes, arguments, logs, exit codes and signals:

- ``fork`` (the default): a fork server (python's ``multiprocessing`` "forkserver" start
  method) is started once, imports what the node processes import (``canflock.nodes.preload``:
  numpy, python-can, numba with the nodes' kernels loaded, pydantic's scenario models, zenoh;
  not rerun, which the recorder imports after its fork) and forks every node from that state.
  It is itself started by fork and exec, so nothing of the caller (its threads, its zenoh
  session, its bus) reaches a node, and it forks before any thread of its own has started.
  A node then starts in about 0.1 s of CPU instead of 1-2 s: the imports and numba's cache
  are not read again by every process.
- ``exec``: every process is a new interpreter (``python -m canflock.cli <argv>``), as a
  shell would start it.

Either way a process shows ``python -m canflock.cli <argv>`` in ``ps`` (a forked one through
``setproctitle``: its ``/proc/<pid>/cmdline`` is that line as one string), runs in the
caller's working directory with the caller's environment as it is at ``start``, gets SIGINT
and SIGTERM like any process, and is waited for with the ``subprocess.Popen`` methods the rig
uses (``NodeProcess``).

A module a node reads its environment with at import time (numba's ``NUMBA_*``) reads the
fork server's, which is the caller's when the server was started.
"""

from __future__ import annotations

import atexit
import contextlib
import io
import logging
import multiprocessing
import multiprocessing.forkserver
import os
import runpy
import shlex
import signal
import subprocess
import sys
from collections.abc import Iterator, Mapping
from typing import IO, Literal, Protocol

MODES = ("fork", "exec")
Mode = Literal["fork", "exec"]
PRELOAD = "canflock.nodes.preload"


class NodeProcess(Protocol):
    """What the rig does with a process it started (``subprocess.Popen`` has all of it)."""

    @property
    def pid(self) -> int: ...

    @property
    def returncode(self) -> int | None: ...

    def poll(self) -> int | None: ...

    def wait(self, timeout: float | None = None) -> int: ...

    def send_signal(self, sig: int) -> None: ...

    def kill(self) -> None: ...


def command(argv: list[str]) -> list[str]:
    """The command line of ``canflock <argv>`` as the rig starts it."""
    return [sys.executable, "-m", "canflock.cli", *argv]


def verbosity_flags() -> list[str]:
    """The ``-v``/``-q`` that give a process the log level this one runs at (set up by the
    command line's ``main()``): the canflock loggers' level, and -vv where every library
    logs at DEBUG too. None at the default level (INFO), and where no ``main()`` set one (a
    library caller: its children log as a command line would by default)."""
    level = logging.getLogger("canflock").level
    if level == logging.NOTSET:
        return []
    if logging.getLogger().level == logging.DEBUG:
        return ["-vv"]
    if level <= logging.DEBUG:
        return ["-v"]
    quiet = {logging.WARNING: "-q", logging.ERROR: "-qq"}
    return [quiet.get(level, "-qqq")] if level > logging.INFO else []


class Launcher:
    """Starts ``canflock <argv>`` processes in ``mode`` (see the module docstring)."""

    def __init__(self, mode: Mode = "fork") -> None:
        if mode not in MODES:
            raise ValueError(f"launch mode {mode!r}: one of {', '.join(MODES)}")
        self.mode = mode
        if mode == "fork":
            self._ctx = multiprocessing.get_context("forkserver")
            # start it now: it imports while the caller gets on with its own start-up
            multiprocessing.forkserver.set_forkserver_preload([PRELOAD])
            multiprocessing.forkserver.ensure_running()

    def start(
        self, argv: list[str], log: IO[bytes], env: Mapping[str, str] | None = None
    ) -> NodeProcess:
        """Start ``canflock <argv>``, stdout and stderr appended to ``log`` (a file opened by
        name), with the environment ``env`` (default: this process's, as it is now), at this
        process's log level (``verbosity_flags``)."""
        argv = [*verbosity_flags(), *argv]
        if self.mode == "exec":
            return subprocess.Popen(command(argv), stdout=log, stderr=subprocess.STDOUT, env=env)
        log.flush()
        proc = self._ctx.Process(
            target=_child,
            args=(argv, str(log.name), dict(os.environ if env is None else env)),
            name=next(a for a in argv if not a.startswith("-")),
            daemon=True,  # the caller's exit terminates what it left running
        )
        with _main_left_alone():
            proc.start()
        return ForkedProcess(proc, argv)


@contextlib.contextmanager
def _main_left_alone() -> Iterator[None]:
    """Keep multiprocessing from importing the caller's main module again in the node.

    multiprocessing hands a child the caller's ``__main__`` to import (its rule of "safe
    importing of the main module"), so a script without an ``if __name__ == "__main__"``
    guard would run again in every node it starts. A node needs nothing of it (its target is
    ``_child``, here), so the main module's name and file are hidden while the child's
    preparation data is taken, and put back at once."""
    main = sys.modules["__main__"]
    saved: dict[str, object] = {
        k: main.__dict__[k] for k in ("__spec__", "__file__") if k in main.__dict__
    }
    main.__spec__ = None
    main.__dict__.pop("__file__", None)
    try:
        yield
    finally:
        for key in ("__spec__", "__file__"):
            main.__dict__.pop(key, None)
        main.__dict__.update(saved)


class ForkedProcess:
    """A node forked by the fork server, with ``subprocess.Popen``'s methods."""

    def __init__(self, proc: multiprocessing.process.BaseProcess, argv: list[str]) -> None:
        self._proc = proc
        self.args = command(argv)

    @property
    def pid(self) -> int:
        pid = self._proc.pid
        assert pid is not None, "started in __init__"
        return pid

    @property
    def returncode(self) -> int | None:
        """The exit code; -N for the signal N that ended it; None while it runs."""
        return self._proc.exitcode

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        self._proc.join(timeout)
        code = self._proc.exitcode
        if code is None:
            raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
        return code

    def send_signal(self, sig: int) -> None:
        if self._proc.exitcode is None:
            os.kill(self.pid, sig)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


def _stdio(fd: int, unbuffered: bool, line: bool) -> io.TextIOWrapper:
    """The text stream an interpreter makes for ``fd`` when it is a file: block-buffered (stderr
    line-buffered), or written through with PYTHONUNBUFFERED (the variable: python's -u cannot
    be read back)."""
    raw = io.FileIO(fd, "w", closefd=False)
    return io.TextIOWrapper(
        raw if unbuffered else io.BufferedWriter(raw),
        encoding="utf-8",
        errors="backslashreplace",
        line_buffering=line,
        write_through=unbuffered,
    )


def _child(argv: list[str], log_path: str, env: dict[str, str]) -> None:
    """In the forked process: become ``python -m canflock.cli <argv>``."""
    import setproctitle  # first: it finds the room for the title in the original environment

    setproctitle.setproctitle(shlex.join(command(argv)))
    os.environ.clear()
    os.environ.update(env)
    fd = os.open(log_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    unbuffered = bool(env.get("PYTHONUNBUFFERED"))
    sys.stdout = _stdio(1, unbuffered, line=False)
    sys.stderr = _stdio(2, unbuffered, line=True)
    sys.argv = ["canflock", *argv]
    try:
        runpy.run_module("canflock.cli", run_name="__main__", alter_sys=True)
    finally:
        # what an interpreter does as it exits (multiprocessing's child skips it): rerun's
        # and numba's exit handlers, the streams flushed
        atexit._run_exitfuncs()
        sys.stdout.flush()
        sys.stderr.flush()
