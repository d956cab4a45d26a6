"""Figures of the reproduction (matplotlib, headless): the paper's Figs. 4-12 and a few more.

Every figure function takes trajectories of the lockstep simulator, draws with the paper's axes
(time in s, angles and errors in rad) and returns the ``matplotlib.figure.Figure``; ``save``
writes it as a PNG. No pyplot: the figures hold no global state and importing this module
selects no backend (``Figure.savefig`` renders with the Agg canvas). Errors use canflock's
sign, e = theta_0 - theta_i (the paper's equations); Fig. 6 of the paper plots the opposite.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from canflock.control.metrics import sync_errors, tracking_errors
from canflock.control.simulate import Trajectory

COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2")
DPI = 110


MAX_POINTS = 2500  # lines are decimated to about this many points (figures, not data)


def _dec(t: np.ndarray, *ys: np.ndarray) -> tuple[np.ndarray, ...]:
    """Every k-th sample so that a line has at most about MAX_POINTS points."""
    step = max(1, t.size // MAX_POINTS)
    return (t[::step], *(y[..., ::step] for y in ys))


def _figure(width: float, height: float, left: float = 0.13) -> Figure:
    """A figure of its own (no pyplot) with the margins of every figure here (inches)."""
    fig = Figure(figsize=(width, height))
    # fixed margins: constrained layout costs about half of the drawing time here
    fig.subplots_adjust(left=left, right=0.98, bottom=0.11, top=0.87, hspace=0.45, wspace=0.08)
    return fig


def save(fig: Figure, path: Path) -> Path:
    """Write ``fig`` as a PNG at DPI to ``path`` (its folder created); ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    return path


def _finish(ax: Axes, title: str, ylabel: str, t_end: float) -> None:
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("t (s)")
    ax.set_ylabel(ylabel)
    ax.set_xlim(0, t_end)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="upper right")


def _subtitle(traj: Trajectory) -> str:
    s = traj.scenario
    return f"{s.name}: {s.controller.kind}, reading {s.variation.reading}, b form {s.b_form}"


def position_tracking(traj: Trajectory, followers: Sequence[int], title: str) -> Figure:
    """theta_0 and theta_i over time (Figs. 4, 8, 9, 12)."""
    fig = _figure(6.4, 3.8)
    ax = fig.subplots()
    t, theta = _dec(traj.t, traj.theta)
    ax.plot(t, theta[0], "k--", lw=1.4, label=r"$\theta_0$ (leader)")
    for i in followers:
        ax.plot(
            t, theta[i], color=COLORS[(i - 1) % len(COLORS)], lw=1.1, label=rf"$\theta_{i}$ (M{i})"
        )
    _finish(ax, f"{title}\n{_subtitle(traj)}", r"$\theta$ (rad)", traj.t[-1])
    return fig


def tracking_with_error(traj: Trajectory, title: str) -> Figure:
    """M1's position and its tracking error in two panels (Figs. 8, 9)."""
    fig = _figure(6.4, 5.2)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    t, theta = _dec(traj.t, traj.theta)
    ax1.plot(t, theta[0], "k--", lw=1.4, label=r"$\theta_0$")
    ax1.plot(t, theta[1], color=COLORS[0], lw=1.1, label=r"$\theta_1$")
    _finish(ax1, f"{title}\n{_subtitle(traj)}", r"$\theta$ (rad)", traj.t[-1])
    ax1.set_xlabel("")
    e = tracking_errors(theta)
    ax2.plot(t, e[0], color=COLORS[0], lw=1.1, label=r"$e_1 = \theta_0 - \theta_1$")
    _finish(ax2, "tracking error of M1", r"$e_1$ (rad)", traj.t[-1])
    return fig


def errors(traj: Trajectory, title: str, kind: str = "tracking") -> Figure:
    """Tracking errors e_i (Figs. 5, 6, 10) or sync errors E_i (Figs. 7, 11) of every follower."""
    fig = _figure(6.4, 3.8)
    ax = fig.subplots()
    _error_lines(ax, traj, kind)
    _finish(ax, f"{title}\n{_subtitle(traj)}", _error_label(traj, kind), traj.t[-1])
    return fig


def _error_label(traj: Trajectory, kind: str) -> str:
    if kind == "tracking":
        return r"$e_i = \theta_0 - \theta_i$ (rad)"
    return f"$E_i$ (rad), reading {traj.scenario.metrics.sync_reading}"


def _error_lines(ax: Axes, traj: Trajectory, kind: str) -> None:
    if kind == "tracking":
        series = tracking_errors(traj.theta)
        names = [rf"$e_{i + 1}$" for i in range(series.shape[0])]
    else:
        reading = traj.scenario.metrics.sync_reading
        series = sync_errors(traj.theta, reading)
        n = traj.scenario.n
        names = [rf"$E_{i + 1}$" for i in range(series.shape[0])]
        if reading == "stop":
            names = [rf"$E_{i} = \theta_{i} - \theta_{i + 1}$" for i in range(1, n)]
    t, series = _dec(traj.t, series)
    for k, (row, name) in enumerate(zip(series, names, strict=True)):
        ax.plot(t, row, color=COLORS[k % len(COLORS)], lw=1.0, label=name)


def errors_pair(a: Trajectory, b: Trajectory, title: str, kind: str) -> Figure:
    """(a) and (b) panels side by side, as Figs. 10 and 11 of the paper."""
    fig = _figure(11.0, 3.9, left=0.07)
    axes = fig.subplots(1, 2, sharey=True)
    for ax, traj, tag in zip(axes, (a, b), ("(a)", "(b)"), strict=True):
        _error_lines(ax, traj, kind)
        _finish(ax, f"{tag} {traj.scenario.controller.kind}", _error_label(traj, kind), traj.t[-1])
    fig.suptitle(
        f"{title} - {a.scenario.name}, reading {a.scenario.variation.reading}", fontsize=10
    )
    return fig


def parameter_b(trajs: Sequence[Trajectory]) -> Figure:
    """b(t) of M1 under each reading, with the b <= 0 region marked."""
    fig = _figure(6.4, 3.8)
    ax = fig.subplots()
    for k, traj in enumerate(trajs):
        t, b = _dec(traj.t, traj.b)
        ax.plot(
            t,
            b[0],
            color=COLORS[k % len(COLORS)],
            lw=1.2,
            label=f"{traj.scenario.variation.reading} ({traj.scenario.b_form} form)",
        )
    ax.axhline(0.0, color="k", lw=0.8)
    ax.axhspan(ax.get_ylim()[0], 0.0, color="red", alpha=0.08, label="b <= 0: control flips")
    _finish(ax, "b(t) of M1 under each reading of Delta_b", r"$b_1(t)$", trajs[0].t[-1])
    return fig


def horizon_growth(horizons: np.ndarray, curves: Mapping[str, np.ndarray]) -> Figure:
    """J over the horizon H (s): a bounded J levels off, a persistent error makes it grow."""
    fig = _figure(6.4, 3.8)
    ax = fig.subplots()
    for k, (name, J) in enumerate(curves.items()):
        ax.plot(horizons, J, color=COLORS[k % len(COLORS)], lw=1.4, label=name)
    ax.set_yscale("log")
    ax.set_title("J = 0.25 integral_0^H sum |E_i| dt against the horizon H", fontsize=10)
    ax.set_xlabel("H (s)")
    ax.set_ylabel("J")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return fig


def control_effort(trajs: Sequence[Trajectory], window: tuple[float, float]) -> Figure:
    """u of M1 for several controllers, whole run and a zoomed window (s) (chattering)."""
    fig = _figure(6.4, 5.4)
    ax1, ax2 = fig.subplots(2, 1)
    for k, traj in enumerate(trajs):
        label: str = traj.scenario.controller.kind
        sw = getattr(traj.scenario.controller, "switching", None)
        if sw:
            label += f" ({sw})"
        ax1.plot(traj.t, traj.u[0], color=COLORS[k % len(COLORS)], lw=0.8, label=label)
        sel = (traj.t >= window[0]) & (traj.t <= window[1])
        ax2.step(
            traj.t[sel],
            traj.u[0, sel],
            where="post",
            color=COLORS[k % len(COLORS)],
            lw=0.9,
            label=label,
        )
    _finish(ax1, "control output u of M1", "u", trajs[0].t[-1])
    ax2.set_xlim(*window)
    ax2.set_title(f"zoom {window[0]}-{window[1]} s: sgn switches every sample", fontsize=10)
    ax2.set_xlabel("t (s)")
    ax2.set_ylabel("u")
    ax2.grid(True, alpha=0.3)
    return fig


def divergence(traj: Trajectory) -> Figure:
    """Tracking errors under a reading where b(t) crosses zero, with the b <= 0 spans shaded."""
    fig = _figure(6.4, 3.8)
    ax = fig.subplots()
    _error_lines(ax, traj, "tracking")
    neg = (traj.b <= 0).any(axis=0)
    edges = np.flatnonzero(np.diff(np.concatenate(([0], neg.astype(int), [0]))))
    for start, stop in zip(edges[::2], edges[1::2], strict=True):
        ax.axvspan(traj.t[start], traj.t[min(stop, traj.t.size - 1)], color="red", alpha=0.1)
    ax.set_yscale("symlog", linthresh=0.01)
    _finish(
        ax,
        f"tracking errors while b(t) <= 0 (shaded)\n{_subtitle(traj)}",
        r"$e_i$ (rad, symlog)",
        traj.t[-1],
    )
    return fig


def bars(
    labels: Sequence[str],
    groups: Mapping[str, Sequence[float]],
    title: str,
    ylabel: str,
) -> Figure:
    """Grouped bars on a log axis (J per controller and condition)."""
    fig = _figure(7.4, 3.9)
    ax = fig.subplots()
    width = 0.8 / max(1, len(groups))
    x = np.arange(len(labels))
    for k, (name, vals) in enumerate(groups.items()):
        ax.bar(x + k * width, vals, width, color=COLORS[k % len(COLORS)], label=name)
    ax.set_xticks(x + width * (len(groups) - 1) / 2, labels, rotation=15, fontsize=8)
    ax.set_yscale("log")
    ax.set_title(title, fontsize=10)
    ax.set_ylabel(ylabel)
    ax.grid(True, axis="y", which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return fig
