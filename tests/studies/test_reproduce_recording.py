"""A lockstep run recorded as the rig's rerun recording, read back from the .rrd; the
reproduction report's section on it, with and without a screenshot."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from canflock.control.metrics import cost_J, sync_errors
from canflock.control.simulate import Trajectory, simulate
from canflock.nodes.recorder import COUNTERS
from canflock.recording import snapshot as snap
from canflock.recording.layout import bus_time_ns, reading_names
from canflock.recording.read import read_rrd
from canflock.rig import scenario_file as sf
from canflock.studies.reproduce import report as rr
from canflock.studies.reproduce import runs as rp
from canflock.studies.reproduce.recording import record_trajectory, sample_indices

# one worker runs this module: its module-scoped fixtures are made once
pytestmark = pytest.mark.xdist_group("test_reproduce_recording")

RATE_HZ = 100.0


@pytest.fixture(scope="module")
def traj() -> Trajectory:
    """Set A (Experiment 2, b1, APF+SMC, 4 followers on a star) for 0.5 s at 1 kHz."""
    return simulate(sf.load("set-a", ["scenario.duration_s=0.5"]))


@pytest.fixture(scope="module")
def recorded(
    traj: Trajectory, tmp_path_factory: pytest.TempPathFactory
) -> tuple[np.ndarray, dict[str, dict[str, list[Any]]]]:
    """(sampled indices of the control grid, the .rrd read back)."""
    out = tmp_path_factory.mktemp("recording") / "run.rrd"
    assert record_trajectory(traj, "test", out, RATE_HZ) == out
    return sample_indices(traj.t, RATE_HZ), read_rrd(out)


def series(data: dict[str, dict[str, list[Any]]], entity: str) -> np.ndarray:
    return np.array(data[entity]["Scalars:scalars"])


def test_samples_are_every_tenth_control_instant_on_the_bus_time_timeline(
    traj: Trajectory, recorded: tuple[np.ndarray, dict[str, dict[str, list[Any]]]]
) -> None:
    idx, data = recorded
    np.testing.assert_array_equal(idx, np.arange(0, 501, 10))
    ns = bus_time_ns(traj.t[idx]).astype(np.int64).tolist()
    for entity in ("/angles/theta_0", "/angles/theta_4", "/effort/u_1", "/matrix/D", "/cost/J"):
        assert data[entity]["bus_time"] == ns


def test_angles_efforts_and_errors_are_the_trajectory_at_those_instants(
    traj: Trajectory, recorded: tuple[np.ndarray, dict[str, dict[str, list[Any]]]]
) -> None:
    idx, data = recorded
    n = traj.scenario.n
    th = traj.theta[:, idx]
    for i in range(n + 1):
        np.testing.assert_array_equal(series(data, f"/angles/theta_{i}")[:, 0], th[i])
    for i in range(1, n + 1):
        np.testing.assert_array_equal(series(data, f"/effort/u_{i}")[:, 0], traj.u[i - 1, idx])
    np.testing.assert_array_equal(series(data, "/tracking/e"), (th[:1] - th[1:]).T)
    np.testing.assert_array_equal(series(data, "/sync/E"), sync_errors(th, "stop").T)
    assert data["/sync/E"]["static:SeriesLines:names"] == [reading_names("stop", n)]


def test_D_and_the_graph_error_follow_eq_4_and_5_for_the_scenarios_graph(
    traj: Trajectory, recorded: tuple[np.ndarray, dict[str, dict[str, list[Any]]]]
) -> None:
    idx, data = recorded
    n = traj.scenario.n
    A = traj.scenario.adjacency
    assert A.shape == (n + 1, n + 1) and A[1:, 0].all()  # the followers see the leader
    buffers = data["/matrix/D"]["DepthImage:buffer"]
    graph = series(data, "/graph/E")
    assert len(buffers) == len(graph) == idx.size
    for j, k in enumerate(idx):
        th = traj.theta[:, k]
        D = np.frombuffer(bytes(buffers[j][0]), dtype="<f8").reshape(n + 1, n + 1)
        np.testing.assert_array_equal(D, th[:, None] - th[None, :])  # D_ij = theta_i - theta_j
        np.testing.assert_allclose(graph[j], (A * D) @ np.ones(n + 1), rtol=0, atol=1e-15)
    assert np.abs(graph[0]).max() > 0.1  # the followers start off the leader


def test_J_is_the_bridges_right_rectangle_sum_at_the_sampled_instants(
    traj: Trajectory, recorded: tuple[np.ndarray, dict[str, dict[str, list[Any]]]]
) -> None:
    idx, data = recorded
    s = traj.scenario
    w = s.metrics.weight_for(s.n)
    t = traj.t[idx]
    size = np.abs(sync_errors(traj.theta[:, idx], "stop")).sum(axis=0)  # sum_i |E_i(t_k)|
    expected, J = [0.0], 0.0  # J from the start command at t_0, each step w |E(t_k)|_1 dt_k
    for k in range(1, idx.size):
        J += w * float(size[k]) * (float(t[k]) - float(t[k - 1]))
        expected.append(J)
    recorded_J = series(data, "/cost/J")[:, 0]
    np.testing.assert_array_equal(recorded_J, expected)
    # on a uniform grid the right rectangles are the trapezoid plus half a step of the ends
    dt = t[1] - t[0]
    trapezoid = float(cost_J(sync_errors(traj.theta[:, idx], "stop"), t, w))
    assert recorded_J[-1] == pytest.approx(trapezoid + w * dt / 2 * (size[-1] - size[0]), rel=1e-12)


def test_there_is_no_bus_and_the_recorder_lost_nothing(
    recorded: tuple[np.ndarray, dict[str, dict[str, list[Any]]]],
) -> None:
    _, data = recorded
    for entity in ("/bus/load", "/bus/reference_age"):
        assert "bus_time" not in data[entity]  # the view exists, empty: no bus stats
    counters = series(data, "/recorder/counters")  # after the first tick and at the end
    assert counters.shape == (2, len(COUNTERS)) and not counters.any()
    assert data["/recorder/counters"]["bus_time"] == [0, 500_000_000]
    assert data["/__properties"]["static:RecordingInfo:name"] == [["canflock rig test"]]


def test_sample_indices_keep_the_last_instant_and_refuse_a_rate_of_zero() -> None:
    t = np.arange(501) * 0.001
    np.testing.assert_array_equal(sample_indices(t, 30.0), [*range(0, 500, 33), 500])
    np.testing.assert_array_equal(sample_indices(t, 5000.0), np.arange(501))
    np.testing.assert_array_equal(sample_indices(t[:1], 100.0), [0])
    with pytest.raises(ValueError, match="rate_hz"):
        sample_indices(t, 0.0)


# -- the reproduction report ------------------------------------------------------------------


def short_headline(out: Path) -> rp.Reproduction:
    """A Reproduction holding only the headline run, shortened to 0.5 s and simulated."""
    run = rp.Reproduction(rp.plan(), out).on_set_a("b1", "apf_smc")
    short = dataclasses.replace(run, scenario=run.scenario.replace(duration_s=0.5))
    short.traj = simulate(short.scenario)
    return rp.Reproduction([short], out)


def test_a_failed_snapshot_is_said_in_the_report_and_the_rrd_is_kept(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def no_vulkan(rrd: Path, png: Path, **_: Any) -> None:
        raise snap.SnapshotError("the headless viewer exited (code 1): no Vulkan adapter")

    monkeypatch.setattr(snap, "take_snapshot", no_vulkan)
    stale = tmp_path / "figures" / "recording.png"
    stale.parent.mkdir()
    stale.write_bytes(snap.PNG_MAGIC)  # from an earlier run: not to be shown as this one's
    rec = rp.record_headline(short_headline(tmp_path))
    assert rec.rrd == tmp_path / "recording.rrd" and rec.png is None
    assert len(read_rrd(rec.rrd)["/angles/theta_1"]["bus_time"]) == 51
    text = rr.recording_section(rec)
    assert text.startswith("## The same run in the rig's rerun view\n")
    assert "no Vulkan adapter" in text and "demo.rrd" in text and "![" not in text
    assert not (tmp_path / "figures" / "recording.png").exists()

    def oserror(rrd: Path, png: Path, **_: Any) -> None:
        raise OSError(8, "Exec format error")

    monkeypatch.setattr(snap, "take_snapshot", oserror)
    assert "Exec format error" in str(rp.record_headline(short_headline(tmp_path)).problem)


def test_a_snapshot_is_linked_from_the_report(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def fake(renderer: str, why: str | None) -> Any:
        def take(rrd: Path, png: Path, **_: Any) -> snap.Snapshot:
            assert rrd.is_file()
            png.write_bytes(snap.PNG_MAGIC)
            return snap.Snapshot(renderer, why)

        return take

    monkeypatch.setattr(snap, "take_snapshot", fake(snap.VIEWER, None))
    rec = rp.record_headline(short_headline(tmp_path))
    assert rec.png == tmp_path / "figures" / "recording.png" and rec.problem is None
    shown = "![Experiment 2, set A, b1, APF+SMC in the rig's rerun view](figures/recording.png)"
    assert f"\n{shown}\n" in rr.recording_section(rec)
    assert "matplotlib" not in rr.recording_section(rec)
    monkeypatch.setattr(snap, "take_snapshot", fake(snap.PLOT, "no Vulkan adapter"))
    text = rr.recording_section(rp.record_headline(short_headline(tmp_path)))
    assert f"\n{shown}\n" in text
    assert "drawn from the recording's data with matplotlib (rendered by matplotlib: no " in text


@pytest.mark.slow
def test_reproduce_goes_on_without_a_snapshot_and_skips_the_recording_on_request(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def fail(rrd: Path, png: Path, **_: Any) -> None:
        raise snap.SnapshotError("no viewer here")

    monkeypatch.setattr(snap, "take_snapshot", fail)
    rep = rp.reproduce(tmp_path / "with", figures=False)
    report = (tmp_path / "with" / "report.md").read_text()
    assert "## The same run in the rig's rerun view" in report and "no viewer here" in report
    assert rep.recording is not None and rep.recording.rrd in rep.files
    assert (tmp_path / "with" / "recording.rrd").stat().st_size > 100_000  # the whole 10 s

    rp.reproduce(tmp_path / "without", figures=False, recording=False)
    assert "rerun view" not in (tmp_path / "without" / "report.md").read_text()
    assert not (tmp_path / "without" / "recording.rrd").exists()
