"""``canflock vcan-vm -- COMMAND``: run a command where SocketCAN exists, in a small VM."""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

DESCRIPTION = """\
Run COMMAND as root inside a small VM whose kernel has SocketCAN, for machines whose own
kernel has none. virtme-ng boots a distribution kernel (the newest /boot/vmlinuz-* whose
modules include vcan, or --kernel) under qemu over a read-only view of this machine's
files; the guest loads vcan, creates and raises the interfaces (--interface, default vcan0),
and runs COMMAND in the current directory with this venv first on PATH. Output goes to this
terminal (with -v the VM's console too); files outside the guest's /tmp are read-only except
the --rwdir directories.
Python runs about 16x slower under emulation: use low rates (100-200 Hz) in there.

Prerequisites (each missing one is named with how to install it):
  apt-get install qemu-system-x86 busybox-static linux-image-amd64 squashfs-tools
  pip install virtme-ng          (or: pip install 'canflock[vm]')

Example:
  canflock vcan-vm -- canflock demo --bus socketcan:vcan0 --no-zenoh \\
      --set rates.control_hz=100 --set network.start_timeout_s=300 --duration 5
  canflock vcan-vm --rwdir runs -- python -m pytest -m vcan tests/vcan

Exit codes: COMMAND's own; 2 missing prerequisites or bad options; 124 timed out;
125 the VM failed before COMMAND finished."""


def add_subparser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "vcan-vm",
        help="run a command in a small VM with SocketCAN and vcan0 (virtme-ng + qemu)",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--kernel", type=Path, help="the kernel image to boot (default: newest with vcan)"
    )
    p.add_argument(
        "--interface",
        action="append",
        metavar="NAME",
        help="a vcan interface to create and raise (repeatable; default vcan0)",
    )
    p.add_argument(
        "--rwdir",
        action="append",
        type=Path,
        default=[],
        metavar="DIR",
        help="a directory the guest may write to (repeatable; created if missing)",
    )
    p.add_argument("--memory", default="2G", help="guest memory (default 2G)")
    p.add_argument("--cpus", type=int, default=2, help="guest CPUs (default 2)")
    p.add_argument(
        "--timeout", type=float, default=1800.0, metavar="S", help="stop the VM after S s (1800)"
    )
    p.add_argument(
        "--kvm",
        action="store_true",
        help="use hardware virtualization (a normal laptop; here /dev/kvm is a nested kind "
        "that hangs a stock kernel, so the default is software emulation)",
    )
    p.add_argument(
        "--no-images",
        action="store_true",
        help="import Python over virtme's 9p root instead of squashfs images (about 4x slower "
        "start-up; no mksquashfs needed)",
    )
    p.add_argument(
        "--cache-dir", type=Path, help="images and compiled kernels (~/.cache/canflock/vm)"
    )
    p.add_argument("--check", action="store_true", help="only check the prerequisites")
    p.add_argument("command", nargs=argparse.REMAINDER, metavar="-- COMMAND", help="what to run")
    p.set_defaults(func=_run)


def _check(args: argparse.Namespace) -> None:
    """UsageError for options that cannot work, before the prerequisites are looked at."""
    from canflock.cli.common import UsageError, check_output_dir
    from canflock.sim_bus.vcan import VcanPrerequisiteError, check_ifname

    if args.cpus < 1:
        raise UsageError(f"--cpus: must be >= 1 (got {args.cpus})")
    if not args.timeout > 0:
        raise UsageError(f"--timeout: must be > 0 (got {args.timeout})")
    if not re.fullmatch(r"[1-9][0-9]*[KMGTkmgt]?", args.memory):
        raise UsageError(f"--memory {args.memory!r}: expected a size such as 2G or 512M")
    for name in args.interface or ():
        try:
            check_ifname(name)
        except VcanPrerequisiteError as exc:
            raise UsageError(f"--interface: {exc}") from None
    for d in args.rwdir:
        check_output_dir(d, "--rwdir")
    if args.cache_dir is not None:
        check_output_dir(args.cache_dir, "--cache-dir")


def _run(args: argparse.Namespace) -> int:
    from canflock.cli.common import UsageError, fail_usage
    from canflock.cli.options import verbosity
    from canflock.host import vm

    try:
        _check(args)
    except UsageError as exc:
        return fail_usage(exc)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    cfg = vm.VmConfig(
        kernel=args.kernel,
        memory=args.memory,
        cpus=args.cpus,
        interfaces=tuple(args.interface or ["vcan0"]),
        rwdirs=tuple(d.resolve() for d in args.rwdir),
        timeout_s=args.timeout,
        kvm=args.kvm,
        images=not args.no_images,
        cache_dir=args.cache_dir,
        verbose=verbosity(args) > 0,
    )
    if args.check:
        missing = vm.missing_prerequisites(cfg)
        for m in missing:
            print(f"missing: {m}")
        if not missing:
            print(f"ready: {vm.boot_kernel(cfg)} has vcan; qemu, busybox and virtme-ng are here")
        return vm.EXIT_MISSING if missing else 0
    if not command:
        print(
            "canflock vcan-vm: give the command after --, e.g. canflock vcan-vm -- ip link",
            file=sys.stderr,
        )
        return vm.EXIT_MISSING
    return vm.run_in_vm(command, cfg)
