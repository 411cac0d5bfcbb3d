"""Filter consistency across a Monte Carlo campaign (SPEC §9).

NEES (6 dof) and NIS (3 dof) of the Target 1 filter at its PHASE1 updates are averaged across the M
runs at each instant (runs aligned by time since start, per Defender index, on the 0.1 s scan grid).
An instant is *in band* when that average lies in [χ²₀.₀₂₅(M·dof), χ²₀.₉₇₅(M·dof)] / M. An instant is a
scan period (:func:`scan_instant`), holding at most one update of each run.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.stats import chi2

from target_protection.analysis.runlog import FloatArray, world_to_odom
from target_protection.core.brain import DefenderBrain
from target_protection.core.liekf import nees

NEES_DOF = 6
NIS_DOF = 3
SCAN_PERIOD_S = 0.1


def scan_instant(t: float) -> int:
    """Index of the scan period [k T, (k + 1) T) holding the update time ``t`` (s), T = SCAN_PERIOD_S.

    Each Defender's scans come at its own offset within the period (0–9 control ticks), so the instant
    is the period, not the nearest multiple of T: rounding put an offset of half a period into either
    neighbour by the float error of t / T, two updates of one run into one instant. The 1e-6 absorbs
    that error of the tick times k/100."""
    return math.floor(t / SCAN_PERIOD_S + 1e-6)


def consistency_sample(t: float, i: int, brain: DefenderBrain, odom_from_world: FloatArray,
                       ground_position: FloatArray, heading: float, yaw_rate: float,
                       speed: float) -> tuple[float, int, float, float]:
    """Row (t, i, NEES, NIS) of Defender i's Target 1 filter just after an update: the truth (world frame:
    position m, heading rad, yaw rate rad/s, speed m/s) is taken into the Defender's odom frame
    ``odom_from_world`` (tx, ty, tz, yaw) as its odometry defines it."""
    position = world_to_odom(odom_from_world, ground_position)
    value = nees(brain.ground.estimate(), float(position[0]), float(position[1]), heading + float(odom_from_world[3]),
                 yaw_rate, speed, float(position[2]))
    update = brain.last_ground_update
    return (t, i, value, update.nis if update is not None else math.nan)


def chi2_band(runs: int, dof: int, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided band of the average of ``runs`` χ²(dof) variables."""
    tail = (1.0 - confidence) / 2.0
    total = runs * dof
    return float(chi2.ppf(tail, total)) / runs, float(chi2.ppf(1.0 - tail, total)) / runs


def consistency_summary(samples: Sequence[FloatArray], min_runs: int = 2) -> dict[str, Any]:
    """``samples``: per run, rows (t, defender index, NEES, NIS). Instants seen in fewer than
    ``min_runs`` runs are left out (no average to test)."""
    groups: dict[tuple[int, int], list[tuple[float, float]]] = defaultdict(list)
    for run in samples:
        taken: set[tuple[int, int]] = set()
        for t, defender, nees_value, nis_value in np.asarray(run).reshape(-1, 4):
            key = (scan_instant(t), int(defender))
            if key not in taken:  # one value per run at each instant (latency jitter can bunch two updates)
                taken.add(key)
                groups[key].append((nees_value, nis_value))
    nees_in = nis_in = instants = 0
    all_nees: list[float] = []
    all_nis: list[float] = []
    for values in groups.values():
        m = len(values)
        if m < min_runs:
            continue
        instants += 1
        nees_avg = float(np.mean([v[0] for v in values]))
        nis_avg = float(np.mean([v[1] for v in values]))
        low, high = chi2_band(m, NEES_DOF)
        nees_in += low <= nees_avg <= high
        low, high = chi2_band(m, NIS_DOF)
        nis_in += low <= nis_avg <= high
        all_nees.extend(v[0] for v in values)
        all_nis.extend(v[1] for v in values)
    return {
        "instants": instants,
        "nees_in_band_fraction": nees_in / instants if instants else None,
        "nis_in_band_fraction": nis_in / instants if instants else None,
        "nees_mean": float(np.mean(all_nees)) if all_nees else None,
        "nis_mean": float(np.mean(all_nis)) if all_nis else None,
    }
