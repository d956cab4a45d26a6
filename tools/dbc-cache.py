#!/usr/bin/env python3
"""Write what is generated from protocol/ and committed: protocol/canflock.dbc.json, the parse
cache of protocol/canflock.dbc (run it after every change of the DBC: tests/protocol/
test_codec.py fails until it is current; a node whose cache does not match the DBC parses the
DBC itself, so a stale cache is slow, never wrong), protocol/canflock_motor.eds, the EDS of
the default scenario's motors, and the object dictionary table of docs/canopen.md (both from
protocol/motor_od.py: tests/rig/test_device.py fails until they are current)."""

from __future__ import annotations

import json
from pathlib import Path

from canflock.protocol.codec import DBC_CACHE, database, dbc_table, dbc_text
from canflock.rig import device

root = Path(__file__).resolve().parents[1]
path = root / "protocol" / DBC_CACHE
path.write_text(json.dumps(dbc_table(database(), dbc_text()), indent=1) + "\n", encoding="utf-8")
print(f"wrote {path}")
rig = device.default_rig()
eds = root / "protocol" / device.EDS_FILE
eds.write_text(device.eds_text(rig), encoding="utf-8")
print(f"wrote {eds}")
page = root / "docs" / "canopen.md"
page.write_text(device.with_table(page.read_text(encoding="utf-8"), rig), encoding="utf-8")
print(f"wrote {page}")
