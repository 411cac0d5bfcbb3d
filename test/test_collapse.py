"""The neutralization collapse (SPEC §5.3): the constant rate and the adaptive, time-to-breach one."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from target_protection.analysis.metrics import count_collisions
from target_protection.core.encirclement import collapse_rate, time_to_breach
from target_protection.core.params import NeutralizationParams
from target_protection.core.validation import ParameterError
from target_protection.sim.runner import run
from target_protection.sim.scenario import SIM_DT, load_scenario

ADAPTIVE = NeutralizationParams(adaptive=True)


def test_time_to_breach_hand_computed() -> None:
    """Target 2 at (3, 4) m (5 m out) flies at 0.5 m/s straight at Target 1, which drives 0.1 m/s toward it:
    closing at 0.6 m/s, 5 − 0.2 m to go → 8 s. A sideways velocity does not close in; moving apart is inf;
    already within the breach distance is 0."""
    assert time_to_breach((3.0, 4.0), (-0.3, -0.4), (0.0, 0.0), (0.06, 0.08), 0.2) == pytest.approx(8.0)
    # Target 1 moving with Target 2 (same velocity): no closing at all.
    assert time_to_breach((3.0, 4.0), (-0.3, -0.4), (0.0, 0.0), (-0.3, -0.4), 0.2) == math.inf
    # Purely tangential relative motion: the distance is stationary now.
    assert time_to_breach((3.0, 4.0), (0.4, -0.3), (0.0, 0.0), (0.0, 0.0), 0.2) == math.inf
    assert time_to_breach((3.0, 4.0), (0.3, 0.4), (0.0, 0.0), (0.0, 0.0), 0.2) == math.inf
    assert time_to_breach((0.1, 0.1), (0.3, 0.4), (0.0, 0.0), (0.0, 0.0), 0.2) == 0.0


def test_time_to_breach_is_the_remaining_distance_over_the_finite_difference_closing_speed() -> None:
    """Ground truth: c = −d|Δp|/dt by central differences of straight-line motion; T c = d − b, and T is the
    same in every Defender's odom frame (a yaw and a translation apart: decentralized estimates agree)."""
    rng = np.random.default_rng(1000)
    h = 1e-6
    checked = 0
    for _ in range(200):
        p2, p1 = rng.uniform(-3.0, 3.0, 2), rng.uniform(-3.0, 3.0, 2)
        v2, v1 = rng.uniform(-0.4, 0.4, 2), rng.uniform(-0.4, 0.4, 2)
        b = 0.3
        T = time_to_breach((p2[0], p2[1]), (v2[0], v2[1]), (p1[0], p1[1]), (v1[0], v1[1]), b)
        distance = float(np.linalg.norm(p2 - p1))
        closing = -(np.linalg.norm(p2 + h * v2 - p1 - h * v1) - np.linalg.norm(p2 - h * v2 - p1 + h * v1)) / (2 * h)
        if distance <= b:
            assert T == 0.0
            continue
        if closing <= 0.0:
            assert math.isinf(T)
            continue
        assert T * closing == pytest.approx(distance - b, rel=1e-6)
        yaw = rng.uniform(-math.pi, math.pi)
        R = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        shift = rng.uniform(-10.0, 10.0, 2)
        q2, q1, w2, w1 = R @ p2 + shift, R @ p1 + shift, R @ v2, R @ v1
        assert time_to_breach((q2[0], q2[1]), (w2[0], w2[1]), (q1[0], q1[1]), (w1[0], w1[1]), b) == pytest.approx(T)
        checked += 1
    assert checked > 50


def test_collapse_rate_hand_computed() -> None:
    """r = 0.5 m, r_stop = 0.02 m, f = 0.5: 0.48 m within 0.5 T. T = 1.6 s → 0.6 m/s; T = 3.2 s → 0.3 m/s;
    T = 8 s → 0.12 m/s, below the floor 0.25 m/s; T = 1.0 s → 0.96, capped at 0.6 m/s."""
    assert collapse_rate(0.5, 1.6, ADAPTIVE) == pytest.approx(0.6)
    assert collapse_rate(0.5, 3.2, ADAPTIVE) == pytest.approx(0.3)
    assert collapse_rate(0.5, 8.0, ADAPTIVE) == 0.25
    assert collapse_rate(0.5, 1.0, ADAPTIVE) == 0.6
    assert collapse_rate(0.5, 1.0, replace(ADAPTIVE, max_shrink_rate=2.0)) == pytest.approx(0.96)
    assert collapse_rate(0.5, 0.0, ADAPTIVE) == 0.6  # inside the breach distance already: as fast as allowed
    assert collapse_rate(0.5, math.inf, ADAPTIVE) == 0.25  # not closing in: the SPEC rate
    assert collapse_rate(0.02, 0.1, ADAPTIVE) == 0.25  # at r_stop nothing is left to hurry
    assert collapse_rate(0.5, 3.2, ADAPTIVE, floor=0.4) == 0.4  # the ratchet: never slower than so far
    # The constant rule (SPEC default): shrink_rate whatever the threat, and whatever came before.
    constant = NeutralizationParams(adaptive=False)
    for T in (0.0, 0.5, 1.6, math.inf):
        assert collapse_rate(0.5, T, constant, floor=0.6) == 0.25


def test_adaptive_collapse_ends_within_the_fraction_of_the_breach_time() -> None:
    """Brute force: an attacker closing at a constant speed (T falls at 1 s/s), the radius integrated at
    100 Hz with the rule. With the ratchet it reaches r_stop by f T₀ (the closed form (r₀ − r_stop)/s₀);
    re-planned every tick without it, (r − r_stop) ∝ T^{1/f}: still short of r_stop 0.1 s before the breach."""
    params = replace(ADAPTIVE, shrink_rate=1e-3, max_shrink_rate=5.0)  # a floor that plays no part
    dt, T0, r0 = 0.01, 2.0, 0.5
    for fraction in (0.3, 0.5, 0.8):
        p = replace(params, breach_time_fraction=fraction)
        for ratchet in (True, False):
            radius, rate, t = r0, 0.0, 0.0
            while radius > p.r_stop and t < T0 - 0.1 - 0.5 * dt:
                rate = collapse_rate(radius, T0 - t, p, rate if ratchet else 0.0)
                radius = max(p.r_stop, radius - rate * dt)
                t += dt
            if ratchet:
                assert radius == p.r_stop
                assert t == pytest.approx(fraction * T0, abs=1.5 * dt)
            else:
                expected = p.r_stop + (r0 - p.r_stop) * ((T0 - t) / T0) ** (1.0 / fraction)
                assert radius > p.r_stop
                assert radius == pytest.approx(expected, rel=0.05, abs=1e-4)


def test_parameters_are_validated() -> None:
    NeutralizationParams(adaptive=True, shrink_rate=0.5, max_shrink_rate=0.5).validate()
    NeutralizationParams(adaptive=False, shrink_rate=0.8).validate()  # constant rule: the ceiling plays no part
    assert NeutralizationParams().adaptive  # the default (evidence: encirclement's module docstring)
    for bad in ({"shrink_rate": 0.7}, {"breach_time_fraction": 0.0},
                {"breach_time_fraction": 1.5}, {"breach_distance": -0.1}, {"max_shrink_rate": 0.0},
                {"adaptive": 1}):
        with pytest.raises(ParameterError):
            NeutralizationParams(**bad).validate()


def test_adaptive_collapse_intercepts_a_fast_attacker_the_constant_one_lets_through() -> None:
    """A low (0.35 m, no evasive steps: a breach needs ≤ 0.3 m in 3D to Target 1's 0.2 m marker), fast
    (0.3 m/s) attacker from 4 m, seed 1011 (chosen ≥ 1000): Target 1 drives toward it, the closing speed
    exceeds what 0.25 m/s from r_min = 0.5 m allows, and the constant collapse is too late. The adaptive one,
    from the same NEUTRALIZATION entry (identical runs up to it), intercepts, without a collision."""
    scenario = load_scenario("paper", {"intruder.attack_start_s": 6.0, "intruder.start_distance_m": 4.0,
                                       "intruder.speed": [0.3, 0.3], "intruder.altitude_step_max_m": 0.0,
                                       "intruder.base_altitude_m": 0.35, "duration_s": 40.0})
    logs = {}
    for adaptive in (False, True):
        defender = replace(scenario.defender, neutralization=replace(scenario.defender.neutralization,
                                                                     adaptive=adaptive))
        logs[adaptive] = run(replace(scenario, defender=defender), 1011).log
    constant, adaptive_log = logs[False], logs[True]
    assert constant.outcome == "breached"
    assert adaptive_log.outcome == "neutralized"
    entries = [sorted(t["t"] for t in log.transitions if t["to"] == "NEUTRALIZATION") for log in logs.values()]
    assert entries[0] == entries[1] and len(entries[0]) == 3
    intercept, breach = adaptive_log.events["intercept"], constant.events["breach"]
    assert intercept is not None and breach is not None and intercept < breach
    # Before the collapse the two runs are the same run.
    before = round(entries[0][0] / SIM_DT)
    np.testing.assert_array_equal(adaptive_log.defender_position[:before], constant.defender_position[:before])
    assert count_collisions(adaptive_log) == 0
