"""``python -m canflock.rig.warm``: every kernel of the project compiled for a scenario."""

from __future__ import annotations

import pytest
from numba.core.registry import CPUDispatcher

from canflock.control import kernel, laws
from canflock.control.compiled import kernels_for
from canflock.control.warmup import compile_kernels
from canflock.rig import warm
from canflock.rig.scenario_file import load_rig

# the kernels canflock and its tests call from Python: each is an entry of numba's cache. The
# generated kernel module of the built-in laws and plants (canflock.control.compiled), with the
# plant step of a motor process ...
ENTRIES = {"law_one", "law_all", "run_batch", "run_network", "plant_advance"}
# ... and the compiled parts of the built-in laws (canflock.control.laws)
LAW_ENTRIES = {"apf_force", "apf_part"}


def compiled(module: object) -> set[str]:
    return {
        name for name, f in vars(module).items() if isinstance(f, CPUDispatcher) and f.signatures
    }


def not_inlined(module: object) -> set[str]:
    return {
        name
        for name, f in vars(module).items()
        if isinstance(f, CPUDispatcher) and f.targetoptions.get("inline") != "always"
    }


def test_every_kernel_called_from_python_is_compiled() -> None:
    assert warm.main(["set-a"]) == 0
    module = kernels_for(()).module
    assert compiled(module) >= ENTRIES
    assert compiled(laws) >= LAW_ENTRIES
    assert not compiled(kernel)  # the template runs nothing itself
    # a new kernel that is not inlined needs its place here and in the warm-up
    assert not_inlined(module) <= ENTRIES
    assert not_inlined(laws) <= LAW_ENTRIES


@pytest.mark.parametrize("argv", [["a", "b"], ["no-such-preset"], ["--part", "all"]])
def test_bad_arguments_exit_2_with_a_message(
    argv: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    assert warm.main(argv) == 2
    assert "canflock.rig.warm" in capsys.readouterr().err


def test_help_and_the_parts(capsys: pytest.CaptureFixture[str]) -> None:
    assert warm.main(["-h"]) == 0
    assert "--part {batch,others}" in capsys.readouterr().out
    with pytest.raises(ValueError, match="no kernel part 'all'"):
        compile_kernels(load_rig("set-a").scenario, ("all",))
