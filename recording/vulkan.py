"""Is there a Vulkan adapter for rerun's viewer here? A cheap look that loads no driver.

rerun's viewer (wgpu) renders with Vulkan on Linux; an OpenGL adapter alone is not enough
(seen here: with Mesa's llvmpipe GL only, rerun 0.41's headless viewer panics with "Failed
to get render context"). Vulkan needs two things, both looked for here as the Vulkan loader
itself would find them:

- the loader, ``libvulkan.so.1`` (Debian: libvulkan1), loadable by ctypes;
- at least one driver (ICD) manifest, ``*.json`` naming its library: the files or folders
  in ``VK_DRIVER_FILES`` (or the older ``VK_ICD_FILENAMES``) if set, else the ``vulkan/icd.d``
  folders under ``XDG_CONFIG_HOME``, ``XDG_CONFIG_DIRS`` (/etc/xdg), /etc, /usr/local/etc,
  ``XDG_DATA_HOME``, ``XDG_DATA_DIRS`` (/usr/local/share, /usr/share), plus
  ``VK_ADD_DRIVER_FILES``. Debian's mesa-vulkan-drivers puts lavapipe's, a CPU adapter, in
  /usr/share/vulkan/icd.d.

A manifest whose driver has no GPU to drive still counts: the snapshot then falls back when
the viewer fails. On other systems (Metal, DirectX) the answer is always yes.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import os
import sys
from collections.abc import Mapping
from pathlib import Path

LOADER = "libvulkan.so.1"
HINT = "Debian: apt-get install mesa-vulkan-drivers gives a CPU one, lavapipe"


def icd_folders(env: Mapping[str, str]) -> list[Path]:
    """The folders the Vulkan loader searches for driver manifests, in its order."""
    home = Path(env.get("HOME") or "~").expanduser()
    config_home = env.get("XDG_CONFIG_HOME") or str(home / ".config")
    config_dirs = (env.get("XDG_CONFIG_DIRS") or "/etc/xdg").split(os.pathsep)
    data_home = env.get("XDG_DATA_HOME") or str(home / ".local" / "share")
    data_dirs = (env.get("XDG_DATA_DIRS") or "/usr/local/share:/usr/share").split(os.pathsep)
    bases = [config_home, *config_dirs, "/etc", "/usr/local/etc", data_home, *data_dirs]
    return [Path(b) / "vulkan" / "icd.d" for b in bases if b]


def _listed(value: str) -> list[Path]:
    """Manifests named by a VK_* variable: files, or every *.json of the folders."""
    out: list[Path] = []
    for item in filter(None, value.split(os.pathsep)):
        p = Path(item)
        out += sorted(p.glob("*.json")) if p.is_dir() else [p]
    return out


def manifests(env: Mapping[str, str] | None = None) -> list[Path]:
    """The driver manifests that name a library which exists (a bare library name counts:
    the dynamic linker finds it)."""
    env = os.environ if env is None else env
    override = env.get("VK_DRIVER_FILES") or env.get("VK_ICD_FILENAMES")
    if override:
        found = _listed(override)
    else:
        found = [m for d in icd_folders(env) if d.is_dir() for m in sorted(d.glob("*.json"))]
    found += _listed(env.get("VK_ADD_DRIVER_FILES", ""))
    return [m for m in found if _names_a_driver(m)]


def _names_a_driver(manifest: Path) -> bool:
    try:
        icd = json.loads(manifest.read_text())["ICD"]
        library = icd["library_path"]
    except (OSError, ValueError, KeyError, TypeError):
        return False
    if not isinstance(library, str) or not library:
        return False
    if "/" not in library:
        return True
    return (manifest.parent / library).is_file()  # an absolute path stays itself


def loader_found() -> bool:
    """The Vulkan loader can be loaded (it loads no driver by itself)."""
    try:
        ctypes.CDLL(LOADER)
    except OSError:
        return ctypes.util.find_library("vulkan") is not None
    return True


def missing(env: Mapping[str, str] | None = None) -> str | None:
    """Why there is no Vulkan adapter here (one phrase), None if there seems to be one."""
    if not sys.platform.startswith("linux"):
        return None
    if not loader_found():
        return f"no Vulkan adapter, no {LOADER}"
    if not manifests(env):
        return "no Vulkan adapter, no driver in vulkan/icd.d"
    return None


def available(env: Mapping[str, str] | None = None) -> bool:
    """A Vulkan adapter seems to be there (see ``missing``)."""
    return missing(env) is None
