"""The VM runner (canflock vcan-vm) without booting: prerequisites, kernel choice, the guest
script, and run_in_vm's exit codes against a stand-in for virtme-ng's vng. The real boot runs
the vcan-marked tests (./dev test-vcan)."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from canflock.host import vm

CLI = [sys.executable, "-m", "canflock.cli"]


def kernel_tree(root: Path, releases: dict[str, bool]) -> tuple[Path, Path]:
    """/boot and /lib/modules with a vmlinuz per release; True: its modules have vcan."""
    boot, modules = root / "boot", root / "modules"
    boot.mkdir()
    for rel, vcan in releases.items():
        (boot / f"vmlinuz-{rel}").write_bytes(b"\x00")
        can = modules / rel / "kernel" / "drivers" / "net" / "can"
        can.mkdir(parents=True)
        (can / ("vcan.ko.xz" if vcan else "slcan.ko.xz")).write_bytes(b"\x00")
    return boot, modules


def test_the_newest_kernel_with_vcan_is_chosen(tmp_path: Path) -> None:
    boot, modules = kernel_tree(
        tmp_path, {"6.1.0-9-amd64": True, "6.10.0-1-amd64": True, "6.12.0-1-amd64": False}
    )
    found = vm.find_kernels(boot, modules)
    assert [k.release for k in found] == ["6.10.0-1-amd64", "6.1.0-9-amd64"]  # 6.10 > 6.9
    assert found[0].image == boot / "vmlinuz-6.10.0-1-amd64"


def test_every_missing_prerequisite_is_named_with_its_install(tmp_path: Path) -> None:
    boot, modules = kernel_tree(tmp_path, {"6.1.0-9-amd64": False})
    cfg = vm.VmConfig(boot=boot, modules=modules)
    missing = vm.missing_prerequisites(cfg, which=lambda _name: None)
    text = "\n".join(map(str, missing))
    for hint in (
        "apt-get install qemu-system-x86",
        "apt-get install busybox-static",
        "apt-get install linux-image-amd64",
        "apt-get install squashfs-tools",
    ):
        assert hint in text
    if not (Path(sys.executable).parent / "vng").exists():
        assert "pip install virtme-ng" in text
    ready = vm.missing_prerequisites(
        vm.VmConfig(boot=boot, modules=modules, kernel=None, images=False),
        which=lambda name: f"/usr/bin/{name}",
    )
    assert [m.what for m in ready] == [f"a kernel with the vcan module under {boot}"]


def test_a_given_kernel_without_vcan_is_refused(tmp_path: Path) -> None:
    boot, modules = kernel_tree(tmp_path, {"6.1.0-9-amd64": False})
    cfg = vm.VmConfig(kernel=boot / "vmlinuz-6.1.0-9-amd64", boot=boot, modules=modules)
    missing = vm.missing_prerequisites(cfg, which=lambda name: f"/usr/bin/{name}")
    assert [m.what for m in missing] == ["the vcan module for vmlinuz-6.1.0-9-amd64"]


COMMAND = ["python", "-c", 'print("it\'s $HOME")', "a b"]


def test_the_guest_script_sets_up_can_and_quotes_the_command(tmp_path: Path) -> None:
    cfg = vm.VmConfig(interfaces=("vcan0", "vcan1"), cwd=Path("/work/a b"))
    script = vm.guest_script(
        COMMAND,
        cfg,
        [Path("/opt/venv"), Path("/usr/lib/python3.11")],
        tmp_path / "status",
        tmp_path / "numba",
    )
    lines = script.splitlines()
    assert lines.index("modprobe vcan") < lines.index("ip link add dev vcan0 type vcan")
    assert "ip link set up vcan1" in lines
    assert "mount -t squashfs -o ro /dev/vda /run/canflock-img/0" in lines
    assert "mount --bind /run/canflock-img/1 /usr/lib/python3.11" in lines
    assert "export NUMBA_CPU_NAME=generic" in lines
    assert "cd '/work/a b'" in lines
    cmd = next(line for line in lines if line.startswith("python "))
    assert cmd.endswith(" 2>&1") and shlex.split(cmd.removesuffix(" 2>&1")) == COMMAND
    assert lines[-2:] == [f"echo $rc > {tmp_path / 'status'}", "exit $rc"]


def test_bad_interface_names_are_refused() -> None:
    with pytest.raises(vm.VmError, match="invalid network interface name"):
        vm.check_interfaces(["vcan0", "a/b"])


FAKE_VNG = """#!/bin/sh
# stands in for virtme-ng: reads the guest script given with --exec and acts per $FAKE_MODE
while [ $# -gt 0 ]; do [ "$1" = --exec ] && script=${2#sh }; shift; done
status=$(sed -n 's/^echo \\$rc > //p' "$script")
echo "$@" > /dev/null
case "$FAKE_MODE" in
  ok) echo "guest says hi" > /proc/self/fd/1; echo 7 > "$status"; exit 7 ;;  # as qemu: reopen
  crash) echo "Kernel panic - not syncing" >&2; exit 1 ;;
  hang) sleep 30 ;;
esac
"""


@pytest.mark.parametrize(
    ("mode", "code", "said"),
    [
        ("ok", 7, "the command exited with 7"),
        ("crash", vm.EXIT_VM_FAILED, "Kernel panic"),
        ("hang", vm.EXIT_TIMEOUT, "timed out after"),
    ],
)
def test_run_in_vm_returns_the_command_code_or_says_what_failed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, mode: str, code: int, said: str
) -> None:
    boot, modules = kernel_tree(tmp_path, {"6.1.0-9-amd64": True})
    fake = tmp_path / "bin" / "vng"
    fake.parent.mkdir()
    fake.write_text(FAKE_VNG)
    fake.chmod(0o755)
    monkeypatch.setenv("FAKE_MODE", mode)
    cfg = vm.VmConfig(
        boot=boot, modules=modules, images=False, numba=False, timeout_s=2.0,
        rwdirs=(tmp_path / "out",), cache_dir=tmp_path / "cache",
    )  # fmt: skip
    out, err = tmp_path / "stdout", tmp_path / "stderr"
    with out.open("w") as o, err.open("w") as e:
        o.write("before the VM\n")
        o.flush()
        got = vm.run_in_vm(
            ["true"], cfg, stdout=o, stderr=e, which=lambda n: str(fake) if n == "vng" else n
        )
    assert got == code
    assert said in err.read_text()
    assert (tmp_path / "out").is_dir()  # rwdirs are created for the guest
    if mode == "ok":
        assert out.read_text() == "before the VM\nguest says hi\n"  # nothing truncated


def test_the_command_line_checks_and_explains(tmp_path: Path) -> None:
    env = {**os.environ, "PATH": str(tmp_path)}  # nothing to find
    done = subprocess.run(
        [*CLI, "vcan-vm", "--check"], capture_output=True, text=True, env=env, check=False
    )
    assert done.returncode == vm.EXIT_MISSING
    assert "missing: qemu (qemu-system-x86_64): apt-get install qemu-system-x86" in done.stdout
    empty = subprocess.run([*CLI, "vcan-vm"], capture_output=True, text=True, check=False)
    assert empty.returncode == vm.EXIT_MISSING and "give the command after --" in empty.stderr
    helped = subprocess.run(
        [*CLI, "vcan-vm", "--help"], capture_output=True, text=True, check=False
    )
    assert re.search(
        r"apt-get install qemu-system-x86 busybox-static linux-image-amd64", helped.stdout
    )
