#!/usr/bin/env python3
"""Write protocol/canflock.dbc.json, the parse cache of protocol/canflock.dbc: run it after
every change of the DBC (tests/protocol/test_codec.py fails until it is current; a node whose
cache does not match the DBC parses the DBC itself, so a stale cache is slow, never wrong)."""

from __future__ import annotations

import json
from pathlib import Path

from canflock.protocol.codec import DBC_CACHE, database, dbc_table, dbc_text

path = Path(__file__).resolve().parents[1] / "protocol" / DBC_CACHE
path.write_text(json.dumps(dbc_table(database(), dbc_text()), indent=1) + "\n", encoding="utf-8")
print(f"wrote {path}")
