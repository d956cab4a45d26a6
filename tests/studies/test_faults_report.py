"""faults.md from synthetic rows: detections seen, over their bound and not seen, failures,
a fault without detections, against the text it had before it was a template
(``report_fixtures/faults.md``)."""

from __future__ import annotations

from pathlib import Path

from canflock.studies.faults.check import Detection, Row
from canflock.studies.faults.report import markdown

FIXTURES = Path(__file__).parent / "report_fixtures"


def rows() -> list[Row]:
    return [
        Row(
            "kill-leader",
            "kill -9 leader",
            [
                Detection("heartbeat lost:leader", 0.37, 0.3214),
                Detection("reference timeout:motor-1", 0.0105, 0.0117),  # over
                Detection("reference timeout:motor-2", 0.0105, None),  # not seen
            ],
            "every follower brought its motor to a safe stop",
            ["not detected: reference timeout:motor-2"],
            "refs missed: 0 in the fault, 0 outside; bus.log 100/100",
        ),
        Row(
            "loss-burst",
            "bus: every frame lost for 0.2 s",
            [Detection("reference timeout:motor-1", 0.0105, 0.0)],
            "detected, then every node recovered and ran to the end",
            [],
            "refs missed: 198 in the fault, 0 outside",
        ),
        Row(
            "disk-full",
            "run folder on a full disk (8 MiB tmpfs)",
            [],
            "the rig ran to the end; writes refused with a clear error",
            ["nothing says the disk is full", "bus.log: the last line is cut"],
            "",
        ),
        Row("kill-broker", "kill -9 bus broker", [], "", [], "bus dropped 3"),
    ]


def test_faults_md_is_the_text_it_was() -> None:
    expected = (FIXTURES / "faults.md").read_text(encoding="utf-8")
    assert markdown(rows(), "set-a", 2, 0.1) == expected


def test_an_empty_campaign_is_the_header_and_the_table_head() -> None:
    text = markdown([], "x", 1, 0.05)
    assert text.splitlines() == [
        "# Fault campaign: x, 1 followers, heartbeat T = 50 ms",
        "",
        "| fault | detected by | bound | measured | outcome | data lost |",
        "|---|---|---|---|---|---|",
    ]
    assert text.endswith("|\n")
