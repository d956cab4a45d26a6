"""``canflock nmt``: one CiA 301 NMT frame on the bus, as the rig's master sends it; a wrong
node or bus is one line and exit code 2."""

from __future__ import annotations

import uuid

import can
import pytest

from canflock.cli.main import main
from canflock.protocol import ids


@pytest.mark.parametrize(
    ("word", "node", "data"),
    [("start", None, b"\x01\x00"), ("pre-operational", "3", b"\x80\x03"),
     ("stop", "64", b"\x02\x40"), ("reset-communication", None, b"\x82\x00")],
)  # fmt: skip
def test_the_frame_on_the_bus(word: str, node: str | None, data: bytes) -> None:
    channel = f"nmt-{uuid.uuid4().hex}"
    with can.Bus(interface="virtual", channel=channel) as listener:
        argv = ["nmt", word, "--bus", f"virtual:{channel}", *(["--node", node] if node else [])]
        assert main(argv) == 0
        msg = listener.recv(1.0)
    assert msg is not None and (msg.arbitration_id, bytes(msg.data)) == (ids.NMT_ID, data)


def test_bad_input_is_one_line_and_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["nmt", "start", "--bus", "virtual:x", "--node", "128"]) == 2
    assert "--node 128" in capsys.readouterr().err
    assert main(["nmt", "start", "--bus", "nosuch:x"]) == 2
    assert "nosuch" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["nmt", "go", "--bus", "virtual:x"])
    assert exc.value.code == 2
