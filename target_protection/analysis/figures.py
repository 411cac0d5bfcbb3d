"""Figures like the paper's (§V), as PNG files, from a :class:`RunLog`.

Estimates live in each Defender's own odometry frame; for trajectory plots they are mapped back
into the world frame with the inverse of that Defender's ``odom_from_world`` at the same sample.
Time series are shaded by the phase of the first Defender.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from target_protection.analysis.metrics import true_ahead_gaps, z_error
from target_protection.analysis.runlog import ABSENT, PHASE_CODE, PHASES, FloatArray, RunLog
from target_protection.core.types import Phase

_PHASE_COLOURS = {Phase.TAKEOFF: "#eeeeee", Phase.PHASE1: "#e3f2fd", Phase.TRANSITION: "#fff3e0",
                  Phase.PHASE2: "#e8f5e9", Phase.NEUTRALIZATION: "#fce4ec", Phase.DONE: "#f3e5f5"}


def odom_to_world(transform: FloatArray, points: FloatArray) -> FloatArray:
    """Inverse of :func:`~target_protection.analysis.runlog.world_to_odom` (broadcasting)."""
    c, s = np.cos(transform[..., 3]), np.sin(transform[..., 3])
    x, y = points[..., 0] - transform[..., 0], points[..., 1] - transform[..., 1]
    return np.stack([c * x + s * y, -s * x + c * y, points[..., 2] - transform[..., 2]], axis=-1)


def _shade_phases(ax: Axes, log: RunLog) -> None:
    codes = log.phase[:, 0]
    start = 0
    for k in range(1, len(codes) + 1):
        if k == len(codes) or codes[k] != codes[start]:
            if codes[start] != ABSENT:
                phase = PHASES[codes[start]]
                ax.axvspan(log.t[start], log.t[k - 1], color=_PHASE_COLOURS[phase], zorder=0, lw=0)
            start = k


def _series(ax: Axes, log: RunLog, values: FloatArray, ylabel: str, mask: np.ndarray | None = None) -> None:
    _shade_phases(ax, log)
    for i, name in enumerate(log.defenders):
        y = values[:, i].astype(float).copy()
        if mask is not None:
            y[~mask[:, i]] = np.nan
        ax.plot(log.t, y, lw=0.9, label=name)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    if log.n <= 10:
        ax.legend(loc="best", fontsize=7)


def _trajectory(path: Path, log: RunLog, phase: Phase, ground: bool, title: str) -> None:
    mask = log.phase == PHASE_CODE[phase]
    if not mask.any():
        return
    fig, ax = plt.subplots(figsize=(6, 5))
    truth = log.ground_position if ground else log.intruder_position
    rows = mask.any(axis=1)
    ax.plot(truth[rows, 0], truth[rows, 1], "k--", lw=1.5, label="ground truth")
    estimate = (log.est_ground if ground else log.est_intruder)[..., :3]
    world = odom_to_world(log.odom_from_world, estimate)
    for i, name in enumerate(log.defenders):
        xy = np.where(mask[:, i, None], world[:, i, :2], np.nan)
        ax.plot(xy[:, 0], xy[:, 1], lw=0.9, label=f"{name} estimate")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _save(fig: Figure, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_figures(log: RunLog, out: Path) -> list[Path]:
    """Write every figure into ``out`` and return their paths."""
    out.mkdir(parents=True, exist_ok=True)
    active = log.phase != ABSENT
    in_phase1 = log.phase == PHASE_CODE[Phase.PHASE1]
    around_intruder = (log.phase == PHASE_CODE[Phase.PHASE2]) | (log.phase == PHASE_CODE[Phase.NEUTRALIZATION])
    _trajectory(out / "trajectory_phase1.png", log, Phase.PHASE1, True, "Target 1 in Phase 1")
    _trajectory(out / "trajectory_transition.png", log, Phase.TRANSITION, False, "Target 2 in Transition")
    _trajectory(out / "trajectory_phase2.png", log, Phase.PHASE2, False, "Target 2 in Phase 2")

    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    ground_z = np.stack([z_error(log, i, True) for i in range(log.n)], axis=1)
    intruder_z = np.stack([z_error(log, i, False) for i in range(log.n)], axis=1)
    _series(axes[0], log, ground_z, "ε_z Target 1 (m)", in_phase1)
    _series(axes[1], log, intruder_z, "ε_z Target 2 (m)", around_intruder)
    _save(fig, out / "z_error.png")

    # True geometry around the target of each Defender's phase.
    centre = np.where(around_intruder.any(axis=1, keepdims=True), log.intruder_position, log.ground_position)
    gaps, leader = true_ahead_gaps(centre, log.defender_position, active)
    encircling = in_phase1 | around_intruder
    gap_error = np.degrees((log.gaps[..., 0] - gaps + np.pi) % (2 * np.pi) - np.pi)
    fig, ax = plt.subplots(figsize=(8, 3.5))
    _series(ax, log, gap_error, "d_ahead estimate error (deg)", encircling)
    _save(fig, out / "phase_gap_error.png")

    fig, ax = plt.subplots(figsize=(8, 3.5))
    _series(ax, log, np.degrees(gaps), "true gap to leader (deg)", encircling)
    ax.axhline(360.0 / log.n, color="k", ls=":", lw=1)
    _save(fig, out / "true_gaps.png")

    rows = np.arange(len(log.t))[:, None]
    leader_position = log.defender_position[rows, np.maximum(leader, 0)]
    distance = np.where(leader >= 0, np.linalg.norm(log.defender_position - leader_position, axis=-1), np.nan)
    fig, ax = plt.subplots(figsize=(8, 3.5))
    _series(ax, log, distance, "distance to leader (m)", encircling)
    ax.axhline(0.5, color="k", ls=":", lw=1)
    ax.axhline(0.17, color="r", ls=":", lw=1)
    _save(fig, out / "distance_to_leader.png")

    radial = np.linalg.norm(log.defender_position[..., :2] - centre[:, None, :2], axis=-1)
    fig, ax = plt.subplots(figsize=(8, 3.5))
    _series(ax, log, radial, "encirclement radius (m)", encircling)
    _save(fig, out / "radii.png")

    heading = log.ground_heading[:, None]
    rel = log.defender_position[..., :2] - log.ground_position[:, None, :2]
    forward = rel[..., 0] * np.cos(heading) + rel[..., 1] * np.sin(heading)
    fig, ax = plt.subplots(figsize=(8, 3.5))
    _series(ax, log, forward, "x in Target 1's body frame (m)", in_phase1)
    ax.axhline(0.0, color="k", lw=0.8)
    _save(fig, out / "x_body.png")

    to_intruder = np.linalg.norm(log.defender_position - log.intruder_position[:, None, :], axis=-1)
    fig, ax = plt.subplots(figsize=(8, 3.5))
    _series(ax, log, to_intruder, "distance to Target 2 (m)")
    _save(fig, out / "distance_to_intruder.png")
    return sorted(out.glob("*.png"))
