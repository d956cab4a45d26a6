"""The telemetry schema is the one fact about what the bridge publishes: the docs' table is
made from it, the bridge's arrays have its shapes, the recorder accepts exactly its keys."""

from __future__ import annotations

import numpy as np
import pytest

from canflock.protocol import telemetry
from canflock.protocol.telemetry import SCHEMA, Kind, size
from tests.source import ROOT


def test_the_docs_table_is_the_schema() -> None:
    text = (ROOT / "docs" / "architecture.md").read_text()
    begin, end = "<!-- telemetry:begin -->\n", "<!-- telemetry:end -->"
    table = text[text.index(begin) + len(begin) : text.index(end)]
    assert table == telemetry.markdown_table(), "regenerate with telemetry.markdown_table()"


def test_every_kind_has_one_channel_and_shapes_follow_the_rig() -> None:
    assert sorted(c.kind for c in SCHEMA) == sorted(Kind)
    by = telemetry.BY_KIND
    assert by[Kind.MATRIX].dims(4, 3) == (5, 5)
    assert by[Kind.BUS].dims(4, 3) == (9,) and by[Kind.SYNC].dims(4, 3) == (3,)
    assert telemetry.motor_key(2) == "motor/2/state"
    assert by[Kind.MOTOR].keys(2) == ["motor/1/state", "motor/2/state"]
    assert by[Kind.BUS].column("references_per_s") == 4


@pytest.mark.parametrize(("dim", "want"), [("3", 3), ("n", 4), ("m", 2), ("n+1", 5), ("5+n", 9)])
def test_dimensions(dim: str, want: int) -> None:
    assert size(dim, 4, 2) == want


def test_a_bad_dimension_is_refused() -> None:
    with pytest.raises(ValueError, match="not a dimension"):
        size("2n", 4, 2)


def test_the_bridge_publishes_the_schema() -> None:
    from canflock.nodes.bridge import BusStats, SyncState
    from canflock.rig.scenario_file import load_rig

    rig = load_rig("set-a")  # sync reading "stop": m = n - 1
    state = SyncState(rig)
    n, m = rig.scenario.n, rig.scenario.n - 1
    samples = state.samples(0.0)
    bus = BusStats(rig.bus.bitrate, n).vector(0.0, 0, 0)
    assert bus.shape == telemetry.BY_KIND[Kind.BUS].dims(n, m)
    keys = {key for c in SCHEMA if c.kind != Kind.BUS for key in c.keys(n)}
    assert {key for key, _, _ in samples} == keys
    for key, kind, array in samples:
        channel = telemetry.BY_KIND[kind]
        assert key in channel.keys(n)
        assert np.asarray(array).shape == channel.dims(n, m), key
