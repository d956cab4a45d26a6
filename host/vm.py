"""Run a command in a small VM whose kernel has SocketCAN: ``canflock vcan-vm -- COMMAND``.

For machines whose own kernel has no CAN (``socket(AF_CAN)`` fails): virtme-ng boots a
distribution kernel (Debian's ``linux-image-amd64`` ships vcan.ko, can.ko, can-raw.ko) under
qemu over a read-only view of the host's filesystem, so the guest sees this project and its
venv at the same paths. The guest script loads vcan, creates and raises the interfaces,
runs the command as root with the venv first on PATH, and hands back its exit code.

Two things make Python usable in there (measured on a 2-core host, software emulation):

- The venv and the standard library are attached as squashfs images and mounted over their
  own paths: imports over virtme's 9p root cost 5.4 s for ``python -c pass`` and 38 s for a
  motor's imports, over the images 1.1 s and 10 s. The images are built once with
  ``mksquashfs`` and kept in the cache directory until the trees change.
- numba's cache is keyed on the CPU: the guest's CPU is qemu's, so every kernel would compile
  again, under emulation. The host compiles them for ``NUMBA_CPU_NAME=generic`` into the
  cache directory ahead of the run and the guest loads them from a copy; the generated kernel
  modules (``canflock.control.compiled``) are read from where the host wrote them.

Exit codes: the command's own; 2 a prerequisite is missing (each is named with how to
install it); 124 the VM ran past ``timeout_s``; 125 the VM failed before the command
finished (its console output is shown).
"""

from __future__ import annotations

import codecs
import hashlib
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import sysconfig
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import IO, Final

EXIT_MISSING: Final = 2
EXIT_TIMEOUT: Final = 124
EXIT_VM_FAILED: Final = 125
#: the kernel modules the guest loads (vcan needs can and can-dev; raw sockets need can-raw)
MODULES: Final = ("vcan", "can-raw")


class VmError(Exception):
    """The VM could not be prepared (an image, the numba cache); one sentence."""


@dataclass(frozen=True)
class Kernel:
    """A bootable kernel image with the vcan module beside it."""

    image: Path
    release: str


@dataclass(frozen=True)
class Missing:
    """A prerequisite that is not there, and how to get it."""

    what: str
    install: str

    def __str__(self) -> str:
        return f"{self.what}: {self.install}"


@dataclass(frozen=True)
class VmConfig:
    """What to boot and how. kernel None: the newest kernel under /boot with vcan."""

    kernel: Path | None = None
    memory: str = "2G"
    cpus: int = 2
    interfaces: tuple[str, ...] = ("vcan0",)
    rwdirs: tuple[Path, ...] = ()
    timeout_s: float = 1800.0
    kvm: bool = False
    images: bool = True
    cache_dir: Path | None = None
    cwd: Path = field(default_factory=Path.cwd)
    verbose: bool = False
    numba: bool = True  # compile the project's kernels for the guest's CPU ahead of the boot
    boot: Path = Path("/boot")
    modules: Path = Path("/lib/modules")


def _version_key(release: str) -> tuple[int, ...]:
    return tuple(int(x) for x in re.findall(r"\d+", release))


def has_vcan(release: str, modules: Path = Path("/lib/modules")) -> bool:
    """True if /lib/modules/<release> holds vcan (as a module, any compression)."""
    base = modules / release / "kernel" / "drivers" / "net" / "can"
    return any(base.glob("vcan.ko*"))


def find_kernels(boot: Path = Path("/boot"), modules: Path = Path("/lib/modules")) -> list[Kernel]:
    """Kernels under ``boot`` whose modules include vcan, newest first."""
    found = [
        Kernel(image, image.name.removeprefix("vmlinuz-"))
        for image in boot.glob("vmlinuz-*")
        if image.is_file() and has_vcan(image.name.removeprefix("vmlinuz-"), modules)
    ]
    return sorted(found, key=lambda k: _version_key(k.release), reverse=True)


def find_vng(which: Callable[[str], str | None] = shutil.which) -> str | None:
    """virtme-ng's ``vng``: on PATH, or beside this Python (a venv not activated)."""
    beside = Path(sys.executable).parent / "vng"
    return which("vng") or (str(beside) if beside.exists() else None)


def missing_prerequisites(
    cfg: VmConfig, which: Callable[[str], str | None] = shutil.which
) -> list[Missing]:
    """Everything the VM needs that is not here (empty: ready)."""
    boot, modules = cfg.boot, cfg.modules
    out = []
    if which("qemu-system-x86_64") is None:
        out.append(Missing("qemu (qemu-system-x86_64)", "apt-get install qemu-system-x86"))
    if which("busybox") is None:
        out.append(Missing("busybox (virtme-ng's guest tools)", "apt-get install busybox-static"))
    if find_vng(which) is None:
        out.append(Missing("virtme-ng (vng)", "pip install virtme-ng (or canflock[vm])"))
    if cfg.kernel is None:
        if not find_kernels(boot, modules):
            out.append(
                Missing(
                    f"a kernel with the vcan module under {boot}",
                    "apt-get install linux-image-amd64 (does not touch the running kernel)",
                )
            )
    elif not cfg.kernel.is_file():
        out.append(Missing(f"the kernel {cfg.kernel}", "give the path of a vmlinuz file"))
    elif not has_vcan(cfg.kernel.name.removeprefix("vmlinuz-"), modules):
        out.append(
            Missing(
                f"the vcan module for {cfg.kernel.name}",
                f"its modules in {modules}/<release>/ (the kernel's package ships them)",
            )
        )
    if cfg.images and which("mksquashfs") is None:
        out.append(
            Missing(
                "mksquashfs (images of the venv)", "apt-get install squashfs-tools, or --no-images"
            )
        )
    if not sys.platform.startswith("linux"):
        out.append(Missing("a Linux host", "virtme-ng runs on Linux only"))
    return out


def check_interfaces(names: Sequence[str]) -> None:
    """VmError for a name ``canflock vcan`` would refuse (sim_bus.vcan.check_ifname)."""
    from canflock.sim_bus.vcan import VcanPrerequisiteError, check_ifname

    for name in names:
        try:
            check_ifname(name)
        except VcanPrerequisiteError:
            raise VmError(
                f"invalid network interface name {name!r}: 1-15 of A-Z a-z 0-9 _ . -"
            ) from None


def boot_kernel(cfg: VmConfig) -> Path:
    """The kernel to boot: --kernel, else the newest with vcan (prerequisites checked)."""
    return cfg.kernel or find_kernels(cfg.boot, cfg.modules)[0].image


def default_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "canflock" / "vm"


# -- images of the Python trees ------------------------------------------------------------


def python_trees() -> list[Path]:
    """The directories Python imports from that are worth an image: the venv (when this
    Python runs in one) and the standard library. Nested trees are left to the outer one."""
    trees = [Path(sys.prefix)] if sys.prefix != sys.base_prefix else []
    trees.append(Path(sysconfig.get_paths()["stdlib"]))
    out: list[Path] = []
    for t in (p.resolve() for p in trees):
        if t.is_dir() and not any(t.is_relative_to(o) or o.is_relative_to(t) for o in out):
            out.append(t)
    return out


def tree_stamp(tree: Path) -> str:
    """A key that changes when files are added, removed or replaced under ``tree`` (every
    directory's mtime moves then; pip replaces files rather than rewriting them)."""
    newest = tree.stat().st_mtime_ns
    count = 0
    for root, dirs, _files in os.walk(tree):
        count += 1
        for d in dirs:
            try:
                newest = max(newest, os.stat(os.path.join(root, d)).st_mtime_ns)
            except OSError:
                continue
    digest = hashlib.sha1(f"{tree}\0{newest}\0{count}".encode()).hexdigest()[:16]
    return digest


def ensure_image(tree: Path, cache_dir: Path, log: Callable[[str], None]) -> Path:
    """The squashfs image of ``tree`` in ``cache_dir``, built if missing or stale."""
    stamp = tree_stamp(tree)
    name = re.sub(r"[^A-Za-z0-9]+", "-", str(tree)).strip("-")
    image = cache_dir / f"{name}-{stamp}.sqfs"
    if image.exists():
        return image
    cache_dir.mkdir(parents=True, exist_ok=True)
    for old in cache_dir.glob(f"{name}-*.sqfs"):
        old.unlink(missing_ok=True)
    log(f"vcan-vm: building an image of {tree} (once, until it changes)")
    partial = image.with_suffix(".partial")
    done = subprocess.run(
        ["mksquashfs", str(tree), str(partial), "-comp", "lz4", "-noappend", "-quiet",
         "-no-progress"],
        capture_output=True,
        text=True,
        check=False,
    )  # fmt: skip
    if done.returncode != 0:
        partial.unlink(missing_ok=True)
        raise VmError(f"mksquashfs of {tree} failed: {done.stderr.strip()[-300:]}")
    partial.rename(image)
    return image


def kernel_dir(cache_dir: Path) -> Path:
    """Where the host writes the generated kernel modules for the guest: the same path in both
    (numba's cache is keyed on the source file's path and time stamp)."""
    return cache_dir / "kernels"


def warm_numba(cache_dir: Path, log: Callable[[str], None]) -> Path:
    """Compile the project's kernels for a generic x86-64 CPU into ``cache_dir/numba``."""
    target = cache_dir / "numba"
    target.mkdir(parents=True, exist_ok=True)
    env = dict(
        os.environ,
        NUMBA_CPU_NAME="generic",
        NUMBA_CACHE_DIR=str(target),
        CANFLOCK_KERNEL_DIR=str(kernel_dir(cache_dir)),
    )
    log("vcan-vm: loading the compiled kernels for the guest's CPU (compiled once)")
    done = subprocess.run(
        [sys.executable, "-m", "canflock.rig.warm"],
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    if done.returncode != 0:
        raise VmError(f"compiling the kernels failed: {done.stderr.strip()[-300:]}")
    return target


# -- the guest ---------------------------------------------------------------------------------


def guest_script(
    command: Sequence[str],
    cfg: VmConfig,
    mounts: Sequence[Path],
    status_file: Path,
    numba_cache: Path | None,
) -> str:
    """The shell script the guest runs: modules, interfaces, images, environment, command.
    ``mounts[i]`` is mounted from the i-th attached disk (/dev/vda, /dev/vdb, ...)."""
    q = shlex.quote
    lines = [
        "set -e",
        'say() { echo "vcan-vm: $*" >&2; }',
        *(f"modprobe {m}" for m in MODULES),
    ]
    for name in cfg.interfaces:
        lines += [f"ip link add dev {q(name)} type vcan", f"ip link set up {q(name)}"]
    for i, tree in enumerate(mounts):
        dev, at = f"/dev/vd{chr(ord('a') + i)}", f"/run/canflock-img/{i}"
        lines += [
            "modprobe squashfs 2>/dev/null || true",
            f"mkdir -p {at}",
            f"mount -t squashfs -o ro {dev} {at}",
            f"mount --bind {at} {q(str(tree))}",
        ]
    venv_bin = Path(sys.prefix) / "bin"
    env = {
        "PATH": f"{venv_bin}:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
        "VIRTUAL_ENV": sys.prefix if sys.prefix != sys.base_prefix else "",
        "HOME": "/tmp/canflock-home",
        "PYTHONUNBUFFERED": "1",
        "CANFLOCK_IN_VM": "1",
        "CANFLOCK_RUN_DIR": "/tmp/canflock-run",
        "NUMBA_CPU_NAME": "generic",
        "NUMBA_CACHE_DIR": "/tmp/canflock-numba",
    }
    if numba_cache is not None:  # the kernels the host generated, read where it wrote them
        env["CANFLOCK_KERNEL_DIR"] = str(kernel_dir(numba_cache.parent))
    lines += ["mkdir -p /tmp/canflock-home /tmp/canflock-run /tmp/canflock-numba"]
    if numba_cache is not None:
        lines += [f"cp -r {q(str(numba_cache))}/. /tmp/canflock-numba/ 2>/dev/null || true"]
    lines += [f"export {k}={q(v)}" for k, v in env.items()]
    lines += [
        f"cd {q(str(cfg.cwd))}",
        "set +e",
        # the guest's stderr is virtme's log channel: the command's goes to the output
        " ".join(q(c) for c in command) + " 2>&1",
        "rc=$?",
        f"echo $rc > {q(str(status_file))}",
        "exit $rc",
    ]
    return "\n".join(lines) + "\n"


def vng_argv(
    vng: str, kernel: Path, cfg: VmConfig, script: Path, disks: Sequence[Path]
) -> list[str]:
    argv = [vng, "--run", str(kernel), "--user", "root", "--memory", cfg.memory]
    argv += ["--cpus", str(cfg.cpus)]
    if not cfg.kvm:
        argv.append("--disable-kvm")
    for d in disks:
        argv += ["--disk", str(d)]
    for d in cfg.rwdirs:
        argv.append(f"--rwdir={d}")
    argv += ["--exec", f"sh {shlex.quote(str(script))}"]
    return argv


def _forward(src: IO[bytes], sinks: Sequence[IO[str]]) -> threading.Thread:
    """Copy ``src`` to every sink as it comes (a thread; ends at EOF)."""

    def copy() -> None:
        decoder = codecs.getincrementaldecoder("utf-8")(errors="replace")
        while chunk := os.read(src.fileno(), 65536):
            text = decoder.decode(chunk).replace("\r\n", "\n")
            for sink in sinks:
                sink.write(text)
                sink.flush()

    thread = threading.Thread(target=copy, daemon=True)
    thread.start()
    return thread


def run_in_vm(
    command: Sequence[str],
    cfg: VmConfig,
    stdout: IO[str] = sys.stdout,
    stderr: IO[str] = sys.stderr,
    which: Callable[[str], str | None] = shutil.which,
) -> int:
    """Boot, run ``command`` in the guest, return its exit code (see the module docstring)."""

    def log(text: str) -> None:
        print(text, file=stderr, flush=True)

    missing = missing_prerequisites(cfg, which)
    if missing:
        log("vcan-vm: missing prerequisites:")
        for m in missing:
            log(f"  - {m}")
        return EXIT_MISSING
    try:
        check_interfaces(cfg.interfaces)
        kernel = boot_kernel(cfg)
        cache = cfg.cache_dir or default_cache_dir()
        trees = python_trees() if cfg.images else []
        disks = [ensure_image(t, cache, log) for t in trees]
        numba = warm_numba(cache, log) if cfg.numba else None
    except VmError as exc:
        log(f"vcan-vm: {exc}")
        return EXIT_MISSING
    vng = find_vng(which)
    assert vng is not None  # checked above
    for d in cfg.rwdirs:
        d.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="canflock-vm-") as tmp:
        status = Path(tmp) / "status"
        script = Path(tmp) / "guest.sh"
        script.write_text(guest_script(command, cfg, trees, status, numba))
        run_cfg = replace(cfg, rwdirs=(*cfg.rwdirs, Path(tmp)))
        argv = vng_argv(vng, kernel, run_cfg, script, disks)
        how = "kvm" if cfg.kvm else "emulated"
        ifs = ", ".join(cfg.interfaces) or "none"
        log(f"vcan-vm: booting {kernel.name} ({how}, {cfg.cpus} CPUs, {cfg.memory}); {ifs}")
        console = Path(tmp) / "console"
        start = time.monotonic()
        vng_code = _boot(argv, vng, cfg, console, stdout, stderr)
        if vng_code is None:
            log(f"vcan-vm: timed out after {cfg.timeout_s:.0f} s; the VM was stopped")
            return EXIT_TIMEOUT
        took = time.monotonic() - start
        if status.exists():
            code = int(status.read_text().strip() or EXIT_VM_FAILED)
            log(f"vcan-vm: the command exited with {code} after {took:.0f} s in the VM")
            return code
        log(f"vcan-vm: the VM stopped (vng exit {vng_code}) before the command finished:")
        tail = console.read_text(errors="replace").strip().splitlines()[-20:]
        for line in tail:
            log(f"  | {line}")
        return EXIT_VM_FAILED


def _boot(
    argv: list[str], vng: str, cfg: VmConfig, console: Path, stdout: IO[str], stderr: IO[str]
) -> int | None:
    """Run the VM to its end; vng's exit code, None when it timed out (and was killed)."""
    env = dict(os.environ)
    env["PATH"] = f"{Path(vng).parent}:{env.get('PATH', '')}"  # vng runs virtme-run
    with console.open("w") as err:
        # through pipes, never our own descriptors: qemu reopens its stdout and truncates
        # a file behind it (a CI log would lose everything before the VM)
        proc = subprocess.Popen(
            argv,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            env=env,
            start_new_session=True,
        )
        assert proc.stdout is not None and proc.stderr is not None
        copies = [
            _forward(proc.stdout, [stdout]),
            _forward(proc.stderr, [err, stderr] if cfg.verbose else [err]),
        ]
        try:
            proc.wait(timeout=cfg.timeout_s)
            for c in copies:
                c.join(timeout=10.0)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            return None
        except KeyboardInterrupt:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            raise
    return proc.returncode
