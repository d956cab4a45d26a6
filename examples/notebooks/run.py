"""Execute the example notebooks with nbclient, as CI does (``./dev notebook``).

Each notebook runs top to bottom in the ``python3`` kernel of this interpreter (ipykernel
installed beside nbclient: ``pip install -e '.[notebook]'``), in a fresh working directory
``OUT/<name>/`` (emptied first: what the notebook writes lands there), with a timeout per
cell. The executed copy, outputs and all, is written to ``OUT/<name>.ipynb``, also when a
cell fails (it then ends at the failing cell's traceback). The exit code is 1 when a notebook
failed, 2 for bad arguments or a missing kernel.

    python examples/notebooks/run.py [--out build/notebooks] [--timeout 600] [NOTEBOOK ...]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
KERNEL = "python3"
#: kernel commands jupyter_client replaces with this interpreter (sys.executable)
SAME_PYTHON = {
    "python",
    f"python{sys.version_info[0]}",
    f"python{sys.version_info[0]}.{sys.version_info[1]}",
}


def kernel_problem() -> str | None:
    """Why the ``python3`` kernel would not run this interpreter (None: it would)."""
    try:
        from jupyter_client.kernelspec import KernelSpecManager, NoSuchKernel
    except ImportError:
        return "nbclient is not installed here (pip install -e '.[notebook]')"
    try:
        spec = KernelSpecManager().get_kernel_spec(KERNEL)
    except NoSuchKernel:
        return f"no {KERNEL} kernel: install ipykernel beside nbclient (pip install ipykernel)"
    exe = spec.argv[0] if spec.argv else ""
    if exe in SAME_PYTHON or Path(exe).resolve() == Path(sys.executable).resolve():
        return None
    return (
        f"the {KERNEL} kernel of {spec.resource_dir} runs {exe}, not {sys.executable} "
        "(remove that kernel spec, or run this script with that interpreter)"
    )


def execute(path: Path, out: Path, timeout: float) -> str | None:
    """Execute the notebook ``path`` in ``out/<name>/``, its executed copy written to
    ``out/<name>.ipynb``; None when every cell ran, else what went wrong."""
    import nbformat
    import zmq
    from nbclient import NotebookClient
    from nbclient.exceptions import CellExecutionError, CellTimeoutError, DeadKernelError
    from traitlets.config import Config

    nb = nbformat.read(path, as_version=4)  # type: ignore[no-untyped-call]
    cwd = out / path.stem
    shutil.rmtree(cwd, ignore_errors=True)
    cwd.mkdir(parents=True)
    config = Config()
    # CurveZMQ keys for the kernel's sockets where pyzmq has them (the kernel warns without)
    config.KernelManager.transport_encryption = "auto" if zmq.has("curve") else "disabled"
    client = NotebookClient(
        nb, timeout=timeout, kernel_name=KERNEL, config=config,
        resources={"metadata": {"path": str(cwd)}},
    )  # fmt: skip
    try:
        client.execute()
    except CellExecutionError as exc:  # its text is the cell's source and traceback
        return str(exc)
    except (CellTimeoutError, DeadKernelError) as exc:
        return f"{type(exc).__name__}: {exc}"
    finally:
        nbformat.write(nb, out / path.name)  # type: ignore[no-untyped-call]
    return None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="examples/notebooks/run.py",
        description="Execute notebooks with nbclient: each in a fresh folder OUT/<name>/, the "
        "executed copy written to OUT/<name>.ipynb; exit code 1 if a cell failed.",
    )
    parser.add_argument(
        "notebooks", nargs="*", type=Path, metavar="NOTEBOOK",
        help=f"the notebooks to run (default: every *.ipynb in {HERE})",
    )  # fmt: skip
    parser.add_argument(
        "--out", type=Path, default=Path("build/notebooks"),
        help="where the executed copies and the working folders go (default: %(default)s)",
    )  # fmt: skip
    parser.add_argument(
        "--timeout", type=float, default=600.0,
        help="seconds a cell may take (default: %(default)s)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    paths: list[Path] = args.notebooks or sorted(HERE.glob("*.ipynb"))
    missing = [str(p) for p in paths if not p.is_file()]
    if missing or not paths:
        parser.error(f"no such notebook: {', '.join(missing)}" if missing else "no notebooks")
    if not args.timeout > 0:
        parser.error(f"--timeout: must be > 0 (got {args.timeout})")
    problem = kernel_problem()
    if problem is not None:
        print(f"run.py: {problem}", file=sys.stderr)
        return 2
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    failed = []
    for path in paths:
        start = time.monotonic()
        print(f"run.py: executing {path} (in {out / path.stem})", flush=True)
        error = execute(path.resolve(), out, args.timeout)
        took = time.monotonic() - start
        if error is None:
            print(f"run.py: {path.name} ran in {took:.1f} s -> {out / path.name}", flush=True)
        else:
            failed.append(path.name)
            print(f"run.py: {path.name} FAILED after {took:.1f} s -> {out / path.name}\n{error}")
    if failed:
        print(f"run.py: {len(failed)} of {len(paths)} failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
