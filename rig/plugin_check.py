"""The check of a rig's plugins before anything starts: ``check_plugins(rig)``, the scenario's
and its motor leader's (``canflock.control.check`` for what is checked)."""

from __future__ import annotations

from canflock.control.check import check_scenario
from canflock.rig.rig import Rig, leader_scenario

__all__ = ["check_plugins", "check_scenario"]


def check_plugins(rig: Rig) -> None:
    """PluginError (one sentence) when a plugin of the rig, or of its motor leader, does not
    compile, raises or gives values that are not finite."""
    runs = [rig.scenario]
    if rig.leader.kind == "motor":
        runs.append(leader_scenario(rig))
    for s in runs:
        check_scenario(s)
