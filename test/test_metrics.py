"""Metrics against hand-built logs whose answers are known in closed form."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from target_protection.analysis.consistency import chi2_band, consistency_sample, consistency_summary, scan_instant
from target_protection.analysis.metrics import (
    compute_metrics,
    count_collisions,
    returning_mask,
    true_ahead_gaps,
)
from target_protection.analysis.runlog import ABSENT, PHASE_CODE, RunLog, allocate, world_to_odom
from target_protection.analysis.summary import flatten, format_run_summary, statistics
from target_protection.core.brain import DefenderBrain
from target_protection.core.liekf import nees
from target_protection.core.params import DefenderParams
from target_protection.core.types import Odometry, Phase, SensorScan


def circle_log(n: int = 3, samples: int = 200, radius: float = 0.5, offsets: list[float] | None = None) -> RunLog:
    """n Defenders on a circle around a static Target 1, all in PHASE1, with per-Defender odom frames."""
    log = allocate("test", 0, [f"d{i + 1}" for i in range(n)], samples, 0.01)
    angles = np.array(offsets if offsets is not None else [2 * math.pi * i / n for i in range(n)])
    log.ground_position[:] = (1.0, -2.0, 0.2)
    log.ground_heading[:] = 0.3
    log.ground_speed[:] = 0.0
    log.ground_yaw_rate[:] = 0.0
    spin = 0.2 * log.t  # the formation rotates rigidly
    for i, a in enumerate(angles):
        log.defender_position[:, i, 0] = 1.0 + radius * np.cos(a + spin)
        log.defender_position[:, i, 1] = -2.0 + radius * np.sin(a + spin)
        log.defender_position[:, i, 2] = 0.7
    rng = np.random.default_rng(1)
    log.odom_from_world[:] = np.concatenate([rng.uniform(-3, 3, (n, 3)), rng.uniform(-np.pi, np.pi, (n, 1))], axis=1)
    log.phase[:] = PHASE_CODE[Phase.PHASE1]
    truth_odom = world_to_odom(log.odom_from_world, log.ground_position[:, None, :])
    log.est_ground[..., :3] = truth_odom
    return log


def test_world_to_odom_is_the_frame_transform() -> None:
    """odom_from_world (x, y, z, yaw): p_odom = Rz(yaw) p_world + (x, y, z), against the matrix form."""
    rng = np.random.default_rng(0)
    transform = np.array([0.4, -1.0, 0.1, 1.2])
    points = rng.normal(size=(2, 3))
    c, s = math.cos(1.2), math.sin(1.2)
    expected = points @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T + transform[:3]
    np.testing.assert_allclose(world_to_odom(transform, points), expected, atol=1e-12)


def test_true_gaps_of_a_known_formation() -> None:
    offsets = [0.0, math.radians(100.0), math.radians(250.0)]
    log = circle_log(offsets=offsets)
    gaps, leader = true_ahead_gaps(log.ground_position, log.defender_position, log.phase >= 0)
    np.testing.assert_allclose(np.degrees(gaps[0]), [100.0, 150.0, 110.0], atol=1e-9)
    assert leader[0].tolist() == [1, 2, 0]


def test_perfect_estimates_give_zero_errors_and_exact_formation_metrics() -> None:
    log = circle_log(n=4)
    log.gaps[..., 0] = math.pi / 2
    log.gaps[..., 1] = math.pi / 2
    metrics = compute_metrics(log)
    phase1 = metrics["phases"]["phase1"]
    assert all(v == pytest.approx(0.0, abs=1e-12) for v in phase1["target_rmse_m"].values())
    assert all(v == pytest.approx(0.0, abs=1e-9) for v in phase1["phase_gap_rmse_deg"].values())
    assert phase1["formation_error_deg"] == pytest.approx(0.0, abs=1e-9)
    assert phase1["containment_fraction"] == 1.0
    assert phase1["min_defender_distance_m"] == pytest.approx(0.5 * math.sqrt(2))
    assert phase1["radius_min_m"] == pytest.approx(0.5) and phase1["radius_max_m"] == pytest.approx(0.5)
    assert phase1["true_gap_min_deg"] == pytest.approx(90.0) and phase1["true_gap_max_deg"] == pytest.approx(90.0)
    assert all(v == pytest.approx(90.0) for v in phase1["true_gap_mean_deg"].values())
    assert phase1["ahead_fraction"] == 1.0
    assert phase1["duration_s"] == pytest.approx(2.0)
    assert metrics["phases"]["phase2"]["target_rmse_m"] == {"d1": None, "d2": None, "d3": None, "d4": None}


def test_gap_errors_and_formation_error_of_known_offsets() -> None:
    """phase_gap_rmse_deg is the RMS of the wrapped d_ahead error: a Defender 0.1 rad off scores 5.73°, one
    off by 2π − 0.05 (across the wrap) 2.86°; formation_error_deg is RMS(true gap − 360°/n): the 0°/60°/120°
    layout (gaps 60°, 60°, 240°) scores √((60² + 60² + 120²)/3) = 84.85°, with containment 0."""
    log = circle_log(n=4)
    log.gaps[..., 0] = log.gaps[..., 1] = math.pi / 2
    log.gaps[:, 1, 0] += 0.1
    log.gaps[:, 2, 0] += 2.0 * math.pi - 0.05
    gaps = compute_metrics(log)["phases"]["phase1"]["phase_gap_rmse_deg"]
    assert gaps["d1"] == pytest.approx(0.0, abs=1e-9)
    assert gaps["d2"] == pytest.approx(math.degrees(0.1))
    assert gaps["d3"] == pytest.approx(math.degrees(0.05))
    layout = compute_metrics(circle_log(offsets=[0.0, math.radians(60.0), math.radians(120.0)]))["phases"]["phase1"]
    assert layout["formation_error_deg"] == pytest.approx(math.sqrt((60.0**2 + 60.0**2 + 120.0**2) / 3.0))
    assert layout["containment_fraction"] == 0.0


def test_the_mission_min_distance_covers_mixed_phases_and_leaves_out_takeoff_and_the_collapse() -> None:
    """Two Defenders 0.2 m apart while one is in TRANSITION and the others in PHASE1: no phase's swarm
    instants hold it, the run-level minimum does; the same closeness in TAKEOFF or with one of them in
    NEUTRALIZATION does not count."""
    log = circle_log(n=3)
    k = slice(50, 60)
    log.defender_position[k, 1] = log.defender_position[k, 0] + np.array([0.2, 0.0, 0.0])
    log.phase[k, 1] = PHASE_CODE[Phase.TRANSITION]
    metrics = compute_metrics(log)
    assert metrics["min_defender_distance_m"] == pytest.approx(0.2)
    assert metrics["phases"]["phase1"]["min_defender_distance_m"] == pytest.approx(0.5 * math.sqrt(3))
    for phase in (Phase.TAKEOFF, Phase.NEUTRALIZATION):
        log.phase[k, 1] = PHASE_CODE[phase]
        assert compute_metrics(log)["min_defender_distance_m"] == pytest.approx(0.5 * math.sqrt(3)), phase


def test_ahead_fraction_counts_samples_with_a_defender_ahead_of_target_1() -> None:
    """Ahead: x > 0 in Target 1's body frame (heading 0.3 rad). Three Defenders within ±35° of straight behind it
    (the ring turns by 0.4 rad over the 2 s) are never ahead; one of them moved to its front half is, always."""
    behind = [0.3 + math.pi + math.radians(a) for a in (-12.0, 0.0, 12.0)]
    assert compute_metrics(circle_log(offsets=behind))["phases"]["phase1"]["ahead_fraction"] == 0.0
    one_ahead = [*behind[:2], 0.3 - 0.2]
    assert compute_metrics(circle_log(offsets=one_ahead))["phases"]["phase1"]["ahead_fraction"] == 1.0


def test_target_rmse_follows_each_defenders_frame_as_it_drifts() -> None:
    """Truth is taken into each Defender's odom frame as that frame stands at each sample: with frames drifting
    (yaw 0.5 rad/s, 0.3 m/s), estimates exact in the drifting frames score 0, one 2 cm off along its own x 0.02 m."""
    log = circle_log()
    log.odom_from_world[..., 3] += 0.5 * log.t[:, None]
    log.odom_from_world[..., 0] += 0.3 * log.t[:, None]
    log.est_ground[..., :3] = world_to_odom(log.odom_from_world, log.ground_position[:, None, :])
    log.est_ground[:, 0, 0] += 0.02
    rmse = compute_metrics(log)["phases"]["phase1"]["target_rmse_m"]
    assert rmse["d1"] == pytest.approx(0.02) and rmse["d2"] == pytest.approx(0.0, abs=1e-12)


def test_target_rmse_uses_each_defenders_own_frame() -> None:
    log = circle_log()
    log.est_ground[:, 1, 0] += 0.03  # d2 is 3 cm off along its own odom x
    log.est_ground[:, 2, 2] -= 0.04  # d3 4 cm low
    phase1 = compute_metrics(log)["phases"]["phase1"]
    assert phase1["target_rmse_m"]["d1"] == pytest.approx(0.0, abs=1e-12)
    assert phase1["target_rmse_m"]["d2"] == pytest.approx(0.03)
    assert phase1["z_error_max_m"]["d3"] == pytest.approx(0.04)


def test_containment_fails_with_a_gap_over_180_degrees() -> None:
    log = circle_log(offsets=[0.0, math.radians(60.0), math.radians(120.0)])
    phase1 = compute_metrics(log)["phases"]["phase1"]
    assert phase1["containment_fraction"] == 0.0
    assert phase1["true_gap_max_deg"] == pytest.approx(240.0)


def test_a_lone_defender_contains_nothing() -> None:
    """Once two of three Defenders are gone (the log's ABSENT), no sample counts as contained: one Defender
    surrounds nothing, although it has no gap over 180° either."""
    log = circle_log()
    log.phase[100:, 1:] = ABSENT
    log.defender_position[100:, 1:] = np.nan
    assert compute_metrics(log)["phases"]["phase1"]["containment_fraction"] == pytest.approx(0.5)


def test_a_lost_sample_does_not_stretch_the_sample_period() -> None:
    """The period is the median interval: a bag that lost its second truth sample still has 10 ms, and Phase 1
    still lasts what its samples cover."""
    log = circle_log()
    samples = len(log.t)
    keep = np.r_[0, 2:samples]
    trimmed = dataclasses.replace(log, **{f.name: value[keep] for f in dataclasses.fields(log)
                                          if isinstance(value := getattr(log, f.name), np.ndarray)
                                          and value.shape[:1] == (samples,)})
    assert trimmed.dt == pytest.approx(0.01)
    assert compute_metrics(trimmed)["phases"]["phase1"]["duration_s"] == pytest.approx(1.99)


def test_collisions_are_counted_as_events_outside_neutralization() -> None:
    log = circle_log(n=2, offsets=[0.0, math.pi])
    log.defender_position[50:60, 1] = log.defender_position[50:60, 0] + [0.1, 0.0, 0.0]  # one close pass
    log.defender_position[100:110, 1] = log.defender_position[100:110, 0] + [0.1, 0.0, 0.0]  # a second one
    assert count_collisions(log) == 2
    log.phase[100:110] = PHASE_CODE[Phase.NEUTRALIZATION]
    assert count_collisions(log) == 1
    log.phase[50:60] = PHASE_CODE[Phase.DONE]  # the collapse held: no collision either
    assert count_collisions(log) == 0


def test_return_transitions_track_target_one() -> None:
    log = circle_log(n=2, offsets=[0.0, math.pi])
    log.phase[100:150] = PHASE_CODE[Phase.TRANSITION]
    log.transitions = [
        {"t": 1.0, "defender": "d1", "from": "PHASE2", "to": "TRANSITION", "cause": "return:intruder_left"},
        {"t": 1.0, "defender": "d2", "from": "PHASE1", "to": "TRANSITION", "cause": "attack:intruder_detected"},
        {"t": 1.5, "defender": "d1", "from": "TRANSITION", "to": "PHASE1", "cause": "returned"},
    ]
    mask = returning_mask(log)
    assert mask[100:150, 0].all() and not mask[150:, 0].any()
    assert not mask[:, 1].any()
    # Scored against the target each one flies to: d1 (returning) Target 1, d2 (attacking) Target 2.
    log.intruder_position[:] = (3.0, 1.0, 0.8)
    log.est_intruder[..., :3] = world_to_odom(log.odom_from_world, log.intruder_position[:, None, :])
    log.est_intruder[..., 1] += 0.05
    log.est_ground[100:150, 0, 0] += 0.03
    rmse = compute_metrics(log)["phases"]["transition"]["target_rmse_m"]
    assert rmse["d1"] == pytest.approx(0.03) and rmse["d2"] == pytest.approx(0.05)


def test_flatten_averages_per_defender_values() -> None:
    metrics = {"defenders": ["d1", "d2"], "seed": 3, "collisions": 0,
               "phases": {"phase1": {"target_rmse_m": {"d1": 0.02, "d2": 0.04}, "ahead_fraction": None}}}
    assert flatten(metrics) == {"collisions": 0.0, "phase1.target_rmse_m": pytest.approx(0.03)}
    stats = statistics([{"a": 1.0}, {"a": 3.0}])
    assert stats["a"]["mean"] == 2.0 and stats["a"]["max"] == 3.0


def test_consistency_band_accepts_chi2_samples_and_rejects_scaled_ones() -> None:
    rng = np.random.default_rng(5)
    low, high = chi2_band(50, 6)
    assert low < 6.0 < high

    def runs(scale: float) -> list[np.ndarray]:
        out = []
        for _ in range(50):
            t = np.arange(0, 30, 0.1)
            out.append(np.stack([t, np.zeros_like(t), scale * rng.chisquare(6, t.size),
                                 scale * rng.chisquare(3, t.size)], axis=1))
        return out

    good = consistency_summary(runs(1.0))
    assert good["nees_in_band_fraction"] > 0.9 and good["nis_in_band_fraction"] > 0.9
    bad = consistency_summary(runs(2.0))
    assert bad["nees_in_band_fraction"] < 0.1 and bad["nis_in_band_fraction"] < 0.1


def test_consistency_sample_takes_the_truth_into_the_defenders_frame() -> None:
    """NEES of a Defender's Target 1 estimate against a world truth: the truth goes into the Defender's odom frame
    (tx, ty, tz, yaw ψ: position rotated by ψ and shifted, heading + ψ), so it equals the NEES against that truth
    mapped by hand, and differs from one against the unmapped truth."""
    brain = DefenderBrain(DefenderParams())
    brain.on_odometry(Odometry(1.0, np.zeros(3), np.eye(3), np.zeros(3)))
    brain.on_scan(SensorScan(1.0, np.array([0.8, -0.4, -0.5]), None, np.zeros((0, 3))))
    frame = np.array([0.7, -1.2, 0.05, 0.9])
    world, heading, yaw_rate, speed = np.array([0.3, 0.1, 0.45]), 0.4, 0.1, 0.05
    c, s = math.cos(frame[3]), math.sin(frame[3])
    x, y, z = c * world[0] - s * world[1] + frame[0], s * world[0] + c * world[1] + frame[1], world[2] + frame[2]
    t, i, value, nis = consistency_sample(1.0, 2, brain, frame, world, heading, yaw_rate, speed)
    expected = nees(brain.ground.estimate(), x, y, heading + frame[3], yaw_rate, speed, z)
    assert (t, i) == (1.0, 2) and value == pytest.approx(expected, rel=1e-12) and math.isnan(nis)
    unmapped = nees(brain.ground.estimate(), *world[:2], heading, yaw_rate, speed, world[2])
    assert abs(value - unmapped) > 1.0


@pytest.mark.parametrize("offset_ticks", range(10))
def test_each_run_gives_one_value_per_instant_whatever_its_scan_offset(offset_ticks: int) -> None:
    """Updates at k/10 + offset/100 s (a Defender's scan phase, 0–9 ticks) fall one per scan period: a single
    run has no instant seen twice (min_runs=2 leaves it out), and 4 such runs make every instant an average of 4."""
    ticks = np.arange(300) * 10 + offset_ticks
    t = ticks / 100.0
    assert [scan_instant(x) for x in t] == list(range(300))
    run = np.stack([t, np.zeros_like(t), np.full_like(t, 6.0), np.full_like(t, 3.0)], axis=1)
    assert consistency_summary([run])["instants"] == 0
    four = consistency_summary([run] * 4)
    assert four["instants"] == 300 and four["nees_in_band_fraction"] == 1.0
    # A run whose updates bunch (two in one period) still counts once there.
    bunched = np.vstack([run, run[:1] + np.array([0.001, 0.0, 100.0, 100.0])])
    assert consistency_summary([bunched] * 4)["nees_in_band_fraction"] == 1.0


def test_the_run_summary_puts_the_papers_event_times_beside_ours() -> None:
    metrics = compute_metrics(circle_log())
    metrics["event_times_s"].update(attack_start=33.0, phase2_start=40.5, neutralization_start=61.25)
    text = format_run_summary(metrics)
    assert "phase 2 began 7.500 s after the attack (paper 4.1), neutralization at 61.250 s (paper 43.6)" in text
    metrics["event_times_s"].update(phase2_start=None)
    assert "phase 2 began - s after the attack" in format_run_summary(metrics)
    metrics.update(realtime_factor=12.5)
    assert "realtime x12.500 " in format_run_summary(metrics)
    metrics.update(realtime_factor=None)  # a bag's: no wall time
    assert "realtime - " in format_run_summary(metrics)
