"""Metrics of one run (SPEC §9), from ground truth sampled at 100 Hz, from phase entry on.

Per Defender, over the samples that Defender spends in a phase (repeated visits pooled): 3D RMSE of
the target it tracks there (Target 1 in PHASE1 and in a ``return`` TRANSITION, Target 2 otherwise),
with the truth expressed in that Defender's odometry frame as its odometry defines it at that sample;
max |ε_z|; RMSE of its d_ahead against the true CCW angle (around the true target) to its true
nearest-ahead neighbour; the mean of that true gap. Swarm metrics use the samples at which every
active Defender is in the phase. ``None`` (JSON null) marks a metric that does not apply.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import numpy as np
from numpy.typing import NDArray

from target_protection.analysis.runlog import (
    ABSENT,
    EST_Z,
    PHASE_CODE,
    FloatArray,
    RunLog,
    world_to_odom,
)
from target_protection.core.mission import transition_kind
from target_protection.core.types import Phase

BoolArray = NDArray[np.bool_]
COLLISION_DISTANCE_M = 0.17  # Crazyflie-to-Crazyflie contact distance (paper §V)
AHEAD_MIN_SPEED = 0.05  # m/s: below this Target 2 has no direction of travel for the ahead test
PHASE_KEYS = {"phase1": Phase.PHASE1, "transition": Phase.TRANSITION, "phase2": Phase.PHASE2,
              "neutralization": Phase.NEUTRALIZATION}
_CHUNK_ELEMENTS = 4_000_000  # bound on (samples × n × n) handled at once


def returning_mask(log: RunLog) -> BoolArray:
    """(K, n): True where a Defender is in a TRANSITION back to Target 1 (entered with a ``return`` cause)."""
    mask = np.zeros(log.phase.shape, dtype=bool)
    for i, name in enumerate(log.defenders):
        own = sorted((tr for tr in log.transitions if tr["defender"] == name), key=lambda tr: tr["t"])
        for current, following in zip(own, [*own[1:], None], strict=False):
            if current["to"] != Phase.TRANSITION.value or transition_kind(current["cause"]) != "return":
                continue
            start = int(np.searchsorted(log.t, current["t"] - 1e-9))
            stop = len(log.t) if following is None else int(np.searchsorted(log.t, following["t"] - 1e-9))
            mask[start:stop, i] = True
    return mask


def _chunks(samples: int, n: int) -> Iterator[slice]:
    step = max(1, _CHUNK_ELEMENTS // max(1, n * n))
    for start in range(0, samples, step):
        yield slice(start, min(samples, start + step))


def true_ahead_gaps(
    centre: FloatArray, positions: FloatArray, active: BoolArray
) -> tuple[FloatArray, NDArray[np.intp]]:
    """(K, n) true CCW angle (rad) from each active Defender to its nearest-ahead active neighbour,
    around ``centre`` (K, 3), and that neighbour's index; NaN (index -1) for inactive Defenders or
    with fewer than two active."""
    K, n = active.shape
    out = np.full((K, n), np.nan)
    leader = np.full((K, n), -1, dtype=np.intp)
    phi = np.arctan2(positions[..., 1] - centre[:, None, 1], positions[..., 0] - centre[:, None, 0])
    for part in _chunks(K, n):
        p = phi[part]
        diff = np.mod(p[:, None, :] - p[:, :, None], 2.0 * np.pi)  # [k, i, j] angle from i to j
        valid = active[part][:, None, :] & active[part][:, :, None] & ~np.eye(n, dtype=bool)[None]
        diff = np.where(valid & (diff > 0.0), diff, np.inf)
        best = diff.min(axis=2)
        found = np.isfinite(best) & active[part]
        out[part] = np.where(found, best, np.nan)
        leader[part] = np.where(found, diff.argmin(axis=2), -1)
    return out, leader


def pairwise_min_distance(positions: FloatArray, active: BoolArray) -> FloatArray:
    """(K,) smallest 3D distance between two active Defenders (NaN with fewer than two)."""
    K, n = active.shape
    out = np.full(K, np.nan)
    for part in _chunks(K, n):
        d = np.linalg.norm(positions[part][:, :, None, :] - positions[part][:, None, :, :], axis=-1)
        valid = active[part][:, None, :] & active[part][:, :, None] & ~np.eye(n, dtype=bool)[None]
        d = np.where(valid, d, np.inf).min(axis=(1, 2))
        out[part] = np.where(np.isfinite(d), d, np.nan)
    return out


def count_collisions(log: RunLog) -> int:
    """Events of a Defender pair coming closer than 0.17 m while neither is in NEUTRALIZATION/DONE."""
    exempt = (log.phase == PHASE_CODE[Phase.NEUTRALIZATION]) | (log.phase == PHASE_CODE[Phase.DONE])
    eligible = (log.phase != ABSENT) & ~exempt
    K, n = eligible.shape
    events = 0
    previous = np.zeros((n, n), dtype=bool)
    for part in _chunks(K, n):
        pos = log.defender_position[part]
        close = np.linalg.norm(pos[:, :, None, :] - pos[:, None, :, :], axis=-1) < COLLISION_DISTANCE_M
        close &= eligible[part][:, None, :] & eligible[part][:, :, None]
        close &= np.triu(np.ones((n, n), dtype=bool), 1)[None]
        stacked = np.concatenate([previous[None], close], axis=0)
        events += int((stacked[1:] & ~stacked[:-1]).sum())
        previous = close[-1]
    return events


MISSION_PHASES = (Phase.PHASE1, Phase.TRANSITION, Phase.PHASE2)  # airborne, and not collapsing on purpose


def mission_min_defender_distance(log: RunLog) -> float | None:
    """Smallest 3D distance (m) between two active Defenders over the instants at which every active one is in
    PHASE1, TRANSITION or PHASE2, whatever the mix: the SPEC §9 target "≥ 0.5 m outside Neutralization",
    which the per-phase minima (instants with the whole swarm in one phase) do not cover while Defenders
    detect and arrive at different times. TAKEOFF is left out (the Defenders start on the ground, unspaced),
    and so are NEUTRALIZATION and DONE (the collapse brings them together on purpose). None without any."""
    active = log.phase != ABSENT
    in_mission = np.isin(log.phase, [PHASE_CODE[p] for p in MISSION_PHASES])
    rows = (in_mission | ~active).all(axis=1) & (active.sum(axis=1) >= 2)
    if not rows.any():
        return None
    return _extreme(pairwise_min_distance(log.defender_position[rows], active[rows]), np.min)


RESPACING_TOLERANCE_DEG = 5.0  # formation error that counts as re-spaced after a Defender loss
RESPACING_HOLD_S = 1.0  # ... once it has held that long (see respacing_time)


def formation_error_series(log: RunLog, phase: Phase = Phase.PHASE1) -> FloatArray:
    """(K,) formation error, deg: RMS over the active Defenders of (true CCW gap to the nearest-ahead
    neighbour − 360°/n_active), around the true centre of ``phase`` (Target 1 in PHASE1, else Target 2).
    NaN where not every active Defender is in ``phase`` or fewer than two are active."""
    active = log.phase != ABSENT
    in_phase = log.phase == PHASE_CODE[phase]
    swarm = in_phase.any(axis=1) & np.all(in_phase | ~active, axis=1)
    centre = log.ground_position if phase is Phase.PHASE1 else log.intruder_position
    gaps = true_ahead_gaps(centre, log.defender_position, active)[0]
    n_active = np.maximum(active.sum(axis=1), 1)
    squared = np.where(active, (gaps - 2.0 * np.pi / n_active[:, None]) ** 2, 0.0)
    rms = np.degrees(np.sqrt(squared.sum(axis=1) / n_active))
    return np.where(swarm & (active.sum(axis=1) >= 2), rms, np.nan)


def settling_time(t: FloatArray, error: FloatArray, threshold: float, start: float,
                  hold_s: float = math.inf) -> float | None:
    """Seconds from ``start`` until ``error`` (samples at times ``t``, s) is ``<= threshold`` and stays
    there for ``hold_s`` seconds (default: for good).

    The window is the stretch of finite errors that begins at the first finite sample at or after
    ``start`` and ends before the next non-finite one (the quantity stops being defined: for
    :func:`formation_error_series`, the swarm leaves the phase, e.g. at the first detection of an attack)
    or at the end of the log. A run of samples within ``threshold`` qualifies if it lasts ``hold_s``
    (from its first sample to the next sample above) or reaches the end of the window. The result is
    the time of the first qualifying run's first sample minus ``start`` (0 when the error is defined and
    within bounds from ``start`` on); None if the window is empty or no run qualifies.
    """
    after = np.flatnonzero((t >= start - 1e-9) & np.isfinite(error))
    if after.size == 0:
        return None
    first = int(after[0])
    undefined = np.flatnonzero(~np.isfinite(error[first:]))
    stop = first + (int(undefined[0]) if undefined.size else len(error) - first)
    times, window = t[first:stop], error[first:stop]
    above = np.flatnonzero(window > threshold)
    starts = np.concatenate(([0], above + 1))
    ends = np.concatenate((above, [len(window)]))  # exclusive: the next sample above, or the window's end
    at_end = ends == len(window)
    held = np.zeros(len(starts), dtype=bool)
    held[~at_end] = times[ends[~at_end]] - times[starts[~at_end]] >= hold_s - 1e-9
    qualifies = np.flatnonzero((ends > starts) & (held | at_end))
    if qualifies.size == 0:
        return None
    return max(0.0, float(times[starts[qualifies[0]]]) - start)


def respacing_time(log: RunLog) -> float | None:
    """Seconds from the first Defender loss (``removed:<name>`` event) until the Phase-1 formation error
    of the remaining Defenders is within :data:`RESPACING_TOLERANCE_DEG` and holds there for
    :data:`RESPACING_HOLD_S` (or until the swarm leaves Phase 1, whichever comes first; see
    :func:`settling_time`). None without a loss, or if that never happens before the swarm leaves Phase 1.

    Why a hold and not "for the rest of Phase 1": a 3-Defender encirclement of a manoeuvring Target 1
    fluctuates by about 5° RMS in steady state (the ``paper`` scenario's Phase-1 formation error), so
    "never above 5° again" would time the last steady-state excursion before the attack, not the
    re-spacing; the hold rejects a mere crossing of 5° during the transient.
    """
    losses = [t for key, t in log.events.items() if key.startswith("removed:") and t is not None]
    if not losses:
        return None
    return settling_time(log.t, formation_error_series(log, Phase.PHASE1), RESPACING_TOLERANCE_DEG, min(losses),
                         RESPACING_HOLD_S)


def phase1_spacing_time(log: RunLog, tolerance_deg: float = RESPACING_TOLERANCE_DEG,
                        window_s: float = 1.0) -> float | None:
    """Seconds from the start of the run until the Phase-1 formation error, as an RMS over trailing
    ``window_s`` windows (the mean error, not one sample's), is within ``tolerance_deg`` and stays there
    until the swarm leaves Phase 1 (see :func:`settling_time`); None if it never does. The scale target
    (issue "Scale"): within 30 s for every swarm size."""
    squared = formation_error_series(log, Phase.PHASE1) ** 2
    width = max(1, round(window_s / log.dt))
    rolling = np.full(len(squared), np.nan)
    if len(squared) >= width:
        rolling[width - 1:] = np.sqrt(np.convolve(squared, np.ones(width), "valid") / width)
    return settling_time(log.t, rolling, tolerance_deg, 0.0)


def _first_transition(log: RunLog, to: Phase, from_: Phase | None = None) -> float | None:
    times = [tr["t"] for tr in log.transitions if tr["to"] == to.value and (from_ is None or tr["from"] == from_.value)]
    return float(min(times)) if times else None


def _rms(values: FloatArray) -> float | None:
    values = values[np.isfinite(values)]
    return float(np.sqrt(np.mean(values**2))) if values.size else None


def _mean(values: FloatArray) -> float | None:
    values = values[np.isfinite(values)]
    return float(np.mean(values)) if values.size else None


def _extreme(values: FloatArray, fn: Any) -> float | None:
    values = values[np.isfinite(values)]
    return float(fn(values)) if values.size else None


def _wrap(angle: FloatArray) -> FloatArray:
    return np.asarray((angle + np.pi) % (2.0 * np.pi) - np.pi)


def _phase_metrics(log: RunLog, key: str, phase: Phase, returning: BoolArray) -> dict[str, Any]:
    code = PHASE_CODE[phase]
    in_phase = log.phase == code
    active = log.phase != ABSENT
    names = log.defenders
    # Target tracked per (sample, Defender): Target 1 in PHASE1 and return transitions, else Target 2.
    tracks_ground = (phase is Phase.PHASE1) | (returning & in_phase)
    truth_world = np.where(tracks_ground[..., None], log.ground_position[:, None, :], log.intruder_position[:, None, :])
    estimate = np.where(tracks_ground[..., None], log.est_ground[..., :3], log.est_intruder[..., :3])
    truth_odom = world_to_odom(log.odom_from_world, truth_world)
    error = estimate - truth_odom

    swarm = in_phase.any(axis=1) & np.all(in_phase | ~active, axis=1)
    result: dict[str, Any] = {
        "duration_s": float(swarm.sum() * log.dt),
        "target_rmse_m": {},
        "z_error_max_m": {},
        "phase_gap_rmse_deg": {},
        "true_gap_mean_deg": {},
    }
    encircles = phase in (Phase.PHASE1, Phase.PHASE2, Phase.NEUTRALIZATION)
    centre = log.ground_position if phase is Phase.PHASE1 else log.intruder_position
    true_gap = true_ahead_gaps(centre, log.defender_position, active)[0] if encircles else None
    for i, name in enumerate(names):
        rows = in_phase[:, i]
        err = error[rows, i]
        result["target_rmse_m"][name] = _rms(np.linalg.norm(err, axis=1)) if rows.any() else None
        result["z_error_max_m"][name] = _extreme(np.abs(err[:, 2]), np.max) if rows.any() else None
        if true_gap is not None and rows.any():
            gap_error = _wrap(log.gaps[rows, i, 0] - true_gap[rows, i])
            result["phase_gap_rmse_deg"][name] = None if (r := _rms(gap_error)) is None else math.degrees(r)
            result["true_gap_mean_deg"][name] = None if (m := _mean(true_gap[rows, i])) is None else math.degrees(m)
        else:
            result["phase_gap_rmse_deg"][name] = None
            result["true_gap_mean_deg"][name] = None

    positions = log.defender_position[swarm]
    distance = pairwise_min_distance(positions, active[swarm]) if swarm.any() else np.zeros(0)
    result["min_defender_distance_m"] = _extreme(distance, np.min)
    nulls = ("true_gap_min_deg", "true_gap_max_deg", "formation_error_deg", "containment_fraction",
             "radius_min_m", "radius_max_m", "ahead_fraction")
    if true_gap is None or not swarm.any():
        result.update(dict.fromkeys(nulls))
        return result
    gaps = true_gap[swarm]
    n_active = active[swarm].sum(axis=1)
    nominal = 2.0 * np.pi / n_active
    result["true_gap_min_deg"] = _extreme(np.degrees(gaps), np.min)
    result["true_gap_max_deg"] = _extreme(np.degrees(gaps), np.max)
    result["formation_error_deg"] = _rms(np.degrees(gaps - nominal[:, None]))
    largest = np.nanmax(np.where(np.isfinite(gaps), gaps, -np.inf), axis=1)
    # Contained only where shown: two gaps at least (a lone Defender surrounds nothing), none reaching π.
    shown = np.isfinite(gaps).sum(axis=1) >= 2
    result["containment_fraction"] = float(np.mean(shown & (largest < np.pi)))
    radial = np.linalg.norm(positions[..., :2] - centre[swarm][:, None, :2], axis=-1)
    radial = np.where(active[swarm], radial, np.nan)
    result["radius_min_m"] = _extreme(radial, np.min)
    result["radius_max_m"] = _extreme(radial, np.max)
    result["ahead_fraction"] = _ahead_fraction(log, phase, swarm, active)
    return result


def _ahead_fraction(log: RunLog, phase: Phase, swarm: BoolArray, active: BoolArray) -> float | None:
    """Share of samples with at least one Defender ahead (x > 0 in the target's frame)."""
    if phase is Phase.PHASE1:
        heading = log.ground_heading[swarm]
        centre = log.ground_position[swarm]
        moving = np.ones(len(heading), dtype=bool)
    else:
        velocity = log.intruder_velocity[swarm]
        heading = np.arctan2(velocity[:, 1], velocity[:, 0])
        centre = log.intruder_position[swarm]
        moving = np.linalg.norm(velocity[:, :2], axis=1) > AHEAD_MIN_SPEED
    if not moving.any():
        return None
    rel = log.defender_position[swarm][..., :2] - centre[:, None, :2]
    forward = rel[..., 0] * np.cos(heading)[:, None] + rel[..., 1] * np.sin(heading)[:, None]
    ahead: BoolArray = np.asarray(((forward > 0.0) & active[swarm]).any(axis=1))
    return float(np.mean(ahead[moving]))


def compute_metrics(log: RunLog) -> dict[str, Any]:
    """The ``metrics.json`` document of one run (schema in the README)."""
    returning = returning_mask(log)
    detection = _first_transition(log, Phase.TRANSITION, Phase.PHASE1)
    entered_yellow = log.events.get("intruder_entered_yellow")
    sim_time = float(log.t[-1] + log.dt) if len(log.t) else 0.0
    wall = log.wall_time_s
    consistency = log.consistency
    return {
        "scenario": log.scenario,
        "seed": log.seed,
        "defenders": list(log.defenders),
        "outcome": log.outcome,
        "event_times_s": {
            "attack_start": log.events.get("attack_start"),
            "detection": detection,
            "phase2_start": _first_transition(log, Phase.PHASE2),
            "neutralization_start": _first_transition(log, Phase.NEUTRALIZATION),
            "intercept": log.events.get("intercept"),
        },
        "detection_latency_s": None if detection is None or entered_yellow is None else detection - entered_yellow,
        "transitions": sorted(log.transitions, key=lambda tr: (tr["t"], tr["defender"])),
        "collisions": count_collisions(log),
        "min_defender_distance_m": mission_min_defender_distance(log),
        "sim_time_s": sim_time,
        "wall_time_s": wall if math.isfinite(wall) else None,
        "realtime_factor": sim_time / wall if math.isfinite(wall) and wall > 0 else None,
        "consistency": {
            "updates": len(consistency),
            "nees_mean": _mean(consistency[:, 2]) if len(consistency) else None,
            "nis_mean": _mean(consistency[:, 3]) if len(consistency) else None,
        },
        "rejected_inputs": log.counters,
        "rejected_inputs_total": _totals(log.counters),
        "respacing_time_s": respacing_time(log),
        "phase1_spacing_time_s": phase1_spacing_time(log),
        "phases": {key: _phase_metrics(log, key, phase, returning) for key, phase in PHASE_KEYS.items()},
    }


def _totals(counters: dict[str, dict[str, int]]) -> dict[str, int]:
    """Rejected-input counts summed over Defenders, by reason (numeric, so campaigns summarize them)."""
    totals: dict[str, int] = {}
    for counts in counters.values():
        for reason, count in counts.items():
            totals[reason] = totals.get(reason, 0) + count
    return dict(sorted(totals.items()))


def z_error(log: RunLog, i: int, ground: bool = True) -> FloatArray:
    """(K,) Defender i's z estimate error of Target 1 (or 2), m, truth in its odom frame."""
    truth = log.ground_position if ground else log.intruder_position
    est = log.est_ground if ground else log.est_intruder
    return np.asarray(est[:, i, EST_Z] - (truth[:, 2] + log.odom_from_world[:, i, 2]))
