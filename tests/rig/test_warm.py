"""``python -m canflock.rig.warm``: every kernel of the project compiled for a scenario."""

from __future__ import annotations

import pytest
from numba.core.registry import CPUDispatcher

from canflock.control import kernel
from canflock.control.warmup import compile_kernels
from canflock.rig import warm
from canflock.rig.scenario_file import load_rig

# the kernels canflock and its tests call from Python: each is an entry of numba's cache
ENTRIES = {
    "plant_advance", "apf_force", "law_one", "law_all", "run_batch", "run_network", "apf_part",
}  # fmt: skip
# not inlined, called only from the entries: compiled (and cached) with them
CALLEES = {"rk4_reduced", "rk4_electrical"}


def test_every_kernel_called_from_python_is_compiled() -> None:
    assert warm.main(["set-a"]) == 0
    compiled = {
        name for name, f in vars(kernel).items() if isinstance(f, CPUDispatcher) and f.signatures
    }
    assert compiled >= ENTRIES
    # a new kernel that is not inlined needs its place here and in the warm-up
    not_inlined = {
        name
        for name, f in vars(kernel).items()
        if isinstance(f, CPUDispatcher) and f.targetoptions.get("inline") != "always"
    }
    assert not_inlined <= ENTRIES | CALLEES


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
