"""Scale (swarm-N): the load-time scaling rule against its geometry and time budget, the stability bound
of the normalized phase law against a brute-force delay recursion, the large-swarm pieces of the core
(rank spreading, sweep association, radial band, separation, radial approach) against references, and
short headless runs at n = 10, 30 and 100 that spread without a collision."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import numpy as np
import pytest

from target_protection.analysis.metrics import (
    count_collisions,
    formation_error_series,
    pairwise_min_distance,
    phase1_spacing_time,
)
from target_protection.analysis.runlog import PHASE_CODE
from target_protection.core import flocking as flocking_module
from target_protection.core.encirclement import encircle, phase_law, stable_k_phi_bound, stable_kappa
from target_protection.core.flocking import Flocking, _greedy_pairs
from target_protection.core.params import EncirclementParams, FlockingParams
from target_protection.core.phase_gaps import measure_gaps
from target_protection.core.types import Phase
from target_protection.core.validation import ParameterError
from target_protection.sim.runner import run
from target_protection.sim.scenario import (
    ScalingParams,
    Scenario,
    apply_scaling,
    load_scenario,
    ring_radius,
    spawn_radius,
)
from target_protection.sim.world import World

TWO_PI = 2.0 * math.pi


# ---------------------------------------------------------------- the scaling rule
@pytest.mark.parametrize(("n", "expected"), [(10, 0.809), (30, 2.392), (100, 7.959)])
def test_ring_radius_puts_equally_spaced_neighbours_d_min_apart(n: int, expected: float) -> None:
    r = ring_radius(n, 0.5, 0.5)
    assert r == pytest.approx(expected, abs=1e-3)  # SPEC §5.1: 0.8 m, 2.4 m, 7.96 m
    phases = TWO_PI * np.arange(n) / n
    points = r * np.c_[np.cos(phases), np.sin(phases)]
    chords = np.linalg.norm(points[:, None] - points[None], axis=-1) + np.diag(np.full(n, np.inf))
    assert chords.min() == pytest.approx(0.5, rel=1e-12)
    assert ring_radius(3, 0.5, 0.5) == 0.5  # 3 Defenders on the paper's circle are already 0.87 m apart


def test_paper_is_not_scaled_and_swarm_n_derives_everything_from_n() -> None:
    paper = load_scenario("paper")
    assert not paper.scaling.enabled and apply_scaling(paper) is paper
    for n in (10, 30, 100):
        s = load_scenario(f"swarm-{n}")
        enc, gaps, mission = s.defender.encirclement, s.defender.phase_filter, s.defender.mission
        r = ring_radius(n, s.scaling.spacing_m + s.scaling.spacing_margin_m, paper.defender.encirclement.r_min)
        assert s.n_defenders == n and enc.r_min == pytest.approx(r)
        assert enc.k_phi == pytest.approx(s.scaling.kappa * (TWO_PI / n) ** 2)
        # Angles that stand for lengths keep their length in metres on the bigger circle.
        base_enc, base_gaps = paper.defender.encirclement, paper.defender.phase_filter
        assert enc.phase_servo_limit * r == pytest.approx(base_enc.phase_servo_limit * base_enc.r_min)
        assert enc.omega_max * r == pytest.approx(base_enc.omega_max * base_enc.r_min)
        for key in ("initial_std", "process_std", "rate_std", "offset_drift_std", "gap_guard"):
            assert getattr(gaps, key) * r == pytest.approx(getattr(base_gaps, key) * base_enc.r_min), key
        assert gaps.measurement_std == base_gaps.measurement_std and gaps.min_radius == base_gaps.min_radius
        assert mission.r_safe < mission.r_detec < s.intruder.start_distance_m
        # The attacker's start keeps its distance to the yellow zone; the spawn disc reaches the circle.
        assert s.intruder.start_distance_m - mission.r_detec == pytest.approx(
            paper.intruder.start_distance_m - paper.defender.mission.r_detec)
        assert s.layout.spawn_radius_m >= min(r, paper.layout.spawn_radius_m)
        assert s.layout.capacity() >= n
        assert apply_scaling(s) == s  # idempotent: the rule derives from the configured values


def slack(rule: ScalingParams, r_detec: float, r_safe: float, r: float, arrival: float) -> float:
    """s: the attacker's time from r_detec to r_safe minus the farthest Defender's flight (from r_detec + r
    to the arrival radius)."""
    return (r_detec - r_safe) / rule.threat_speed_m_s - (r_detec + r - arrival) / rule.transit_speed_m_s


def test_red_zone_covers_the_longer_collapse_and_yellow_zone_the_longer_flight() -> None:
    """Kinematics: during the extra collapse time Δr/s the attacker (threat speed) closes at most
    v_a Δr/s, which the red-zone growth covers with the margin; the yellow-zone growth keeps at least the
    paper's slack between the attacker's time from r_detec to r_safe and the farthest Defender's flight."""
    paper = load_scenario("paper")
    for n in (10, 30, 100):
        s = load_scenario(f"swarm-{n}")
        rule, d = s.scaling, s.defender
        growth = d.encirclement.r_min - paper.defender.encirclement.r_min
        collapse_extra = growth / d.neutralization.shrink_rate
        grow_safe = d.mission.r_safe - paper.defender.mission.r_safe
        assert grow_safe == pytest.approx((1.0 + rule.margin) * rule.threat_speed_m_s * collapse_extra)
        assert grow_safe > rule.threat_speed_m_s * collapse_extra

        p_enc, p_mission = paper.defender.encirclement, paper.defender.mission
        base = slack(rule, p_mission.r_detec, p_mission.r_safe, p_enc.r_min,
                     paper.defender.flocking.arrival_factor * p_enc.r_min)
        scaled = slack(rule, d.mission.r_detec, d.mission.r_safe, d.encirclement.r_min,
                       d.flocking.arrival_factor * d.encirclement.r_min)
        # Equal where the flight sets the growth, more where the red zone's own growth or the ring's
        # clearance does (r_detec − r_safe never shrinks below the paper's 2.5 m).
        assert scaled >= base - 1e-9
        assert d.mission.r_detec - d.mission.r_safe >= p_mission.r_detec - p_mission.r_safe - 1e-9
        arrival = d.flocking.arrival_factor * d.encirclement.r_min
        near_side = d.mission.r_detec - d.encirclement.r_min  # the Phase-1 ring's nearest point to the attacker
        assert near_side >= arrival + 2.0 * d.flocking.spacing - 1e-9
        # Arrival at least one lattice spacing outside the circle (else those on it hold newcomers off).
        assert (d.flocking.arrival_factor - 1.0) * d.encirclement.r_min >= d.flocking.spacing - 1e-12


def test_an_override_the_rule_would_replace_is_refused() -> None:
    """k_phi is derived (kappa (2π/n)²): set on a scaled scenario it was silently replaced; now it is refused
    with its key, and it is taken as given with the rule off."""
    with pytest.raises(ParameterError) as info:
        load_scenario("swarm-10", {"defender.encirclement.k_phi": 1.5})
    assert info.value.key == "defender.encirclement.k_phi" and "scaling.kappa" in str(info.value)
    with pytest.raises(ParameterError):
        load_scenario("swarm-10", {"defender.encirclement": {"k_phi": 1.5}})
    assert load_scenario("swarm-10", {"defender.encirclement.k_phi": 1.5, "scaling.enabled": False}
                         ).defender.encirclement.k_phi == 1.5
    assert load_scenario("paper", {"defender.encirclement.k_phi": 1.5}).defender.encirclement.k_phi == 1.5


def test_any_n_by_parameter_rescales_and_bad_rules_are_refused() -> None:
    fifty = load_scenario("swarm-10", {"n_defenders": 50})
    assert fifty.n_defenders == 50
    assert fifty.defender.encirclement.r_min == pytest.approx(ring_radius(50, 0.5 + 0.1, 0.5))  # swarm.yaml's margin
    assert fifty == replace(load_scenario("swarm-100", {"n_defenders": 50}), name="swarm-10")  # one rule
    wide = load_scenario("swarm-30", {"scaling.spacing_m": 0.75, "scaling.spacing_margin_m": 0.0})
    assert wide.defender.encirclement.r_min == pytest.approx(0.75 / (2.0 * math.sin(math.pi / 30)))
    # The margin sizes the circle for equal gaps d_min + margin apart, the layout keeps d_min.
    margin = load_scenario("swarm-30", {"scaling.spacing_margin_m": 0.25})
    assert margin.defender.encirclement == wide.defender.encirclement
    assert margin.layout.min_separation_m == 0.5 and apply_scaling(margin) == margin
    with pytest.raises(ParameterError) as info:
        load_scenario("swarm-30", {"scaling.spacing_margin_m": -0.1})
    assert info.value.key == "scaling.spacing_margin_m"
    with pytest.raises(ParameterError) as info:
        load_scenario("swarm-30", {"scaling.transit_speed_m_s": 0.2})
    assert info.value.key == "scaling.transit_speed_m_s"
    with pytest.raises(ParameterError) as info:
        load_scenario("swarm-30", {"scaling.kappa": 0.0})
    assert info.value.key == "scaling.kappa"
    assert ScalingParams().enabled is False


def test_spawn_disc_holds_a_hundred_defenders_apart() -> None:
    s = load_scenario("swarm-100")
    radius = spawn_radius(100, replace(s.layout, spawn_radius_m=1.5), 0.5)
    assert replace(s.layout, spawn_radius_m=radius).capacity() >= 100 > replace(
        s.layout, spawn_radius_m=0.9 * radius).capacity()
    world = World(s, 7)
    start = world.truth.defender_positions[:, :2]
    distance = np.linalg.norm(start[:, None] - start[None], axis=-1) + np.diag(np.full(100, np.inf))
    assert distance.min() >= s.layout.min_separation_m
    assert np.linalg.norm(start, axis=1).max() <= s.layout.spawn_radius_m


# ---------------------------------------------------------------- stability of the normalized phase law
def delayed_ring_mode(gain: float, lag_ticks: int) -> float:
    """|x| after many steps of x_{k+1} = x_k − gain x_{k−L}, from x = 1 (the fastest ring mode)."""
    history = [1.0] * (lag_ticks + 1)
    for _ in range(4000 + 1000 * lag_ticks):  # near the bound the mode changes by ~3 % per period 4L + 2
        history.append(history[-1] - gain * history[-1 - lag_ticks])
    return abs(history[-1])


@pytest.mark.parametrize("lag_ticks", [0, 3, 8, 20])
def test_stable_kappa_is_the_delay_recursion_s_boundary(lag_ticks: int) -> None:
    period = 0.01
    bound = stable_kappa(period, lag_ticks * period)
    # The fastest mode of the gap ring: λ = 4 times κ T_u.
    assert delayed_ring_mode(4.0 * 0.97 * bound * period, lag_ticks) < 1e-3
    assert delayed_ring_mode(4.0 * 1.03 * bound * period, lag_ticks) > 1e3


def test_stable_kappa_without_lag_is_the_normalized_k_phi_bound() -> None:
    for n in (3, 10, 100):
        assert stable_kappa(0.1) * (TWO_PI / n) ** 2 == pytest.approx(stable_k_phi_bound(n, 0.1))
    # Long lags: the continuous-time bound of ẋ = −4κ x(t − τ), τ = the lag plus half an update period.
    assert stable_kappa(0.01, 1.0) == pytest.approx(math.pi / (8.0 * 1.005), rel=1e-4)
    with pytest.raises(ValueError):
        stable_kappa(0.0)
    with pytest.raises(ValueError):
        stable_kappa(0.01, -0.1)


# ---------------------------------------------------------------- large-swarm pieces of the core
def brute_greedy(measured: np.ndarray, predicted: np.ndarray, gate: float) -> set[tuple[int, int]]:
    candidates = sorted((float(np.linalg.norm(measured[a] - predicted[b])), a, b)
                        for a in range(len(measured)) for b in range(len(predicted)))
    used_a: set[int] = set()
    used_b: set[int] = set()
    pairs = set()
    for distance, a, b in candidates:
        if distance <= gate and a not in used_a and b not in used_b:
            used_a.add(a)
            used_b.add(b)
            pairs.add((a, b))
    return pairs


@pytest.mark.parametrize("k", [3, 15, 60])
def test_sweep_association_is_the_greedy_matrix_association(k: int) -> None:
    rng = np.random.default_rng(k)
    for _ in range(20):
        predicted = rng.uniform(-3.0, 3.0, (k, 2))
        measured = predicted[rng.permutation(k)][: k - 1] + rng.normal(0.0, 0.12, (k - 1, 2))
        measured = np.vstack([measured, predicted[:2] + 0.05])  # conflicts: two points near one old point
        new, old = _greedy_pairs(measured, predicted, 0.2)
        assert set(zip(new.tolist(), old.tolist(), strict=True)) == brute_greedy(measured, predicted, 0.2)


def test_rank_goals_spread_a_one_sided_swarm_evenly_in_order() -> None:
    """m Defenders in a 60° sector seen from the goal: each one's slot is its rank's even share of the
    circle, counted from the far side of the swarm's centroid, so the slots are ordered like the bearings
    and 2π/m apart."""
    rng = np.random.default_rng(3)
    m = 12
    centre = np.array([1.0, -2.0])
    bearings = np.sort(rng.uniform(-0.5, 0.5, m)) + 2.0
    points = centre + rng.uniform(4.0, 6.0, (m, 1)) * np.c_[np.cos(bearings), np.sin(bearings)]
    params = replace(FlockingParams(), rim_rank=True, rim_max_turn=math.pi)
    centroid = points.mean(axis=0) - centre
    beta = math.atan2(centroid[1], centroid[0])
    slots = []
    for i in range(m):
        agent = Flocking(params)
        agent.observe(0.0, np.c_[np.delete(points, i, axis=0) - points[i], np.zeros(m - 1)])
        dx, dy = points[i] - centre
        rank = agent._rank_turn(float(dx), float(dy), math.atan2(dy, dx))
        assert rank is not None
        turn, width = rank
        assert width == pytest.approx(TWO_PI / m)
        assert agent._rank_bearing == pytest.approx(beta)
        slots.append(bearings[i] + turn)
    expected = beta - math.pi + (np.arange(m) + 0.5) * TWO_PI / m
    np.testing.assert_allclose(np.unwrap(slots), expected + TWO_PI * np.round((slots[0] - expected[0]) / TWO_PI),
                               atol=1e-9)


def test_rank_goal_holds_off_the_arrival_radius_until_the_slot_and_turns_with_the_goal() -> None:
    params = replace(FlockingParams(), rim_rank=True)
    radius = 2.0
    agent = Flocking(params)
    # The clockwise end of nine Defenders in a 16° sector: its slot is 160° round, far beyond one slot.
    own, centre = np.array([5.0, 0.0]), np.zeros(2)
    others = 5.0 * np.c_[np.cos(a := np.radians(np.arange(1, 9) * 2.0)), np.sin(a)]
    agent.observe(0.0, np.c_[others - own, np.zeros(8)])
    gx, gy = agent.rim_goal(own, centre, radius)
    hold = (params.arrival_factor * radius + params.spacing) / math.cos(0.5 * params.rim_max_turn)
    assert math.hypot(gx, gy) == pytest.approx(hold)
    # The chord to that goal stays outside the arrival radius.
    t = np.linspace(0.0, 1.0, 201)[:, None]
    chord = own + t * (np.array([gx, gy]) - own)
    assert np.linalg.norm(chord, axis=1).min() > params.arrival_factor * radius
    # The slot frame turns at rim_rank_turn_gain·‖v_goal‖/r per command.
    before = agent._rank_bearing
    assert before is not None
    agent.command(0.01, np.zeros(3), np.array([1.0, 0.0, 0.0]), np.array([0.3, 0.4, 0.0]))
    after = agent._rank_bearing
    assert after is not None
    assert after - before == pytest.approx(params.rim_rank_turn_gain * 0.5 / radius * 0.01)


def test_radial_band_ignores_friendlies_off_the_own_circle() -> None:
    rng = np.random.default_rng(8)
    target = np.array([2.0, 0.5, -0.5])  # relative to the ego: the ego is 2.06 m from the target
    on = target + 2.06 * np.c_[np.cos(a := rng.uniform(0, TWO_PI, 6)), np.sin(a), np.zeros(6)]
    off = target + 3.5 * np.c_[np.cos(b := rng.uniform(0, TWO_PI, 4)), np.sin(b), np.zeros(4)]
    banded = measure_gaps(target, np.vstack([on, off]), 0.02, 0.05, radial_band=0.5)
    assert banded == measure_gaps(target, on, 0.02, 0.05)
    assert measure_gaps(target, np.vstack([on, off]), 0.02, 0.05) != banded
    assert measure_gaps(target, off, 0.02, 0.05, radial_band=0.5) is None
    assert measure_gaps(target, np.vstack([on, [np.nan] * 3]), 0.02, 0.05, radial_band=0.5) is None


def test_separation_pushes_by_the_shortfall_and_only_outside_a_collapse() -> None:
    agent = Flocking(FlockingParams())
    agent.observe(0.0, np.array([[0.3, 0.0, 0.1], [0.0, -0.6, 0.0], [-2.0, 0.0, 0.0]]))
    assert agent.separation(0.7) == pytest.approx((-0.4, 0.1))  # 0.4 m away from the first, 0.1 from the second
    assert agent.separation(0.0) == (0.0, 0.0)
    params = replace(EncirclementParams(), separation=0.7)
    own, target = np.array([0.5, 0.0, 0.7]), np.array([0.0, 0.0, 0.2])
    plain = encircle(own, target, np.zeros(2), None, params, 0.01, 0.5)
    pushed = encircle(own, target, np.zeros(2), None, params, 0.01, 0.5, push=(-0.4, 0.1))
    np.testing.assert_allclose(pushed.position - plain.position, [-0.4, 0.1, 0.0], atol=1e-15)
    collapse = encircle(own, target, np.zeros(2), None, params, 0.01, 0.0, radius=0.3, push=(-0.4, 0.1))
    np.testing.assert_array_equal(collapse.position, encircle(own, target, np.zeros(2), None, params, 0.01, 0.0,
                                                              radius=0.3).position)


def test_approach_limit_bounds_the_waypoint_radius_and_keeps_the_angular_rate() -> None:
    params = replace(EncirclementParams(), r_min=8.0, approach_limit=0.2, k_r=0.0)
    target = np.zeros(3)
    for rho in (2.0, 7.9, 8.1, 12.0):
        own = np.array([rho * math.cos(0.3), rho * math.sin(0.3), 0.7])
        cmd = encircle(own, target, np.zeros(2), (0.05, 0.07), params, 0.01, 0.7)
        placed = math.hypot(cmd.position[0], cmd.position[1])
        assert placed == pytest.approx(min(max(8.0, rho - 0.2), rho + 0.2))
        assert cmd.radius == 8.0
        assert math.hypot(cmd.velocity[0], cmd.velocity[1]) == pytest.approx(abs(cmd.omega) * placed)
    unlimited = replace(params, approach_limit=0.0)
    own = np.array([2.0, 0.0, 0.7])
    assert math.hypot(*encircle(own, target, np.zeros(2), None, unlimited, 0.01, 0.7).position[:2]) == 8.0



def test_join_floor_is_the_lowest_radius_clear_of_every_lower_neighbour() -> None:
    """Brute force along the own radial: at every radius from the floor outward the own point is at least
    the clearance from each neighbour more than half a clearance nearer the centre, and just below the
    floor some such neighbour is nearer than the clearance; ring-mates and far neighbours set no floor."""
    rng = np.random.default_rng(11)
    clearance = 0.45
    centre = np.array([1.0, -3.0])
    for _ in range(200):
        bearing = rng.uniform(-math.pi, math.pi)
        own = centre + 8.9 * np.array([math.cos(bearing), math.sin(bearing)])
        k = int(rng.integers(1, 8))
        angles = bearing + rng.normal(0.0, 0.08, k)
        points = centre + rng.uniform(7.6, 9.2, (k, 1)) * np.c_[np.cos(angles), np.sin(angles)]
        agent = Flocking(FlockingParams())
        agent.observe(0.0, np.c_[points - own, np.zeros(k)])
        floor = agent.join_floor(own, centre, clearance)
        unit = (own - centre) / np.linalg.norm(own - centre)
        lower = (points - centre) @ unit < 8.9 - 0.5 * clearance
        radii = np.linspace(0.0, 12.0, 24001)
        line = centre + radii[:, None] * unit
        distance = np.linalg.norm(line[:, None, :] - points[None, lower], axis=2).min(axis=1, initial=np.inf)
        inside = distance < clearance
        expected = float(radii[inside].max()) if inside.any() else 0.0
        assert floor == pytest.approx(expected, abs=1e-3)
        assert agent.join_floor(own, centre, 0.0) == 0.0
    # A ring-mate at the own radius and 0.3 m beside it does not lift the floor; one 0.6 m below does.
    agent = Flocking(FlockingParams())
    agent.observe(0.0, np.array([[0.0, 0.3, 0.0], [-0.6, 0.1, 0.0]]))
    assert agent.join_floor(np.array([8.0, 0.0]), np.zeros(2), clearance) == pytest.approx(
        7.4 + math.sqrt(clearance**2 - 0.01))


def test_radius_floor_holds_a_newcomer_above_the_ring_within_the_approach_limit() -> None:
    params = replace(EncirclementParams(), r_min=8.0, approach_limit=0.2, k_r=0.0)
    target = np.zeros(3)
    for rho, floor, expected in ((8.9, 8.4, 8.7), (8.9, 9.2, 9.1), (8.9, 0.0, 8.7), (8.9, 8.8, 8.8)):
        own = np.array([rho * math.cos(0.3), rho * math.sin(0.3), 0.7])
        cmd = encircle(own, target, np.zeros(2), (0.05, 0.07), params, 0.01, 0.7, radius_floor=floor)
        assert math.hypot(cmd.position[0], cmd.position[1]) == pytest.approx(expected)
        assert cmd.radius == 8.0
    own = np.array([8.9, 0.0, 0.7])  # the collapse ignores the floor
    collapse = encircle(own, target, np.zeros(2), None, params, 0.01, 0.0, radius=3.0, radius_floor=9.0)
    assert math.hypot(collapse.position[0], collapse.position[1]) == pytest.approx(3.0)

def test_gap_slots_send_newcomers_evenly_into_the_ring_gaps_their_rank_slots_fall_in() -> None:
    """rim_gap: a partly filled ring round the goal (members within the arrival radius) and a one-sided
    swarm of newcomers outside it. Each newcomer's goal bearing is checked against a brute-force reference
    (rank slots of all Defenders, the ring interval each newcomer's slot lies in, even shares of it), and
    no goal lies within a fifth of the equal spacing of a ring member (the join next to a member)."""
    rng = np.random.default_rng(11)
    centre = np.array([0.5, -1.0])
    radius, params = 8.0, replace(FlockingParams(), rim_rank=True, rim_gap=True, rim_max_turn=math.pi)
    ring_bearings = np.sort(rng.uniform(-math.pi, math.pi, 9))
    new_bearings = np.sort(rng.uniform(-0.6, 0.6, 14)) + 1.0
    bearings = np.r_[ring_bearings, new_bearings]
    distances = np.r_[np.full(9, radius), rng.uniform(12.5, 14.0, 14)]  # arrival radius 1.5 r = 12 m
    points = centre + distances[:, None] * np.c_[np.cos(bearings), np.sin(bearings)]
    m = points.shape[0]
    centroid = points.mean(axis=0) - centre
    beta = math.atan2(centroid[1], centroid[0])
    # Reference: bearings counted from β − π, rank slots of all m, ring intervals by plain loops.
    frame = [(b - beta + math.pi) % TWO_PI for b in bearings]
    order = sorted(range(m), key=lambda k: frame[k])
    slot = {k: (order.index(k) + 0.5) * TWO_PI / m for k in range(m)}
    members = sorted(frame[k] for k in range(9))

    def interval(angle: float) -> tuple[float, float]:
        for lo, hi in itertools.pairwise(members):
            if lo < angle <= hi:
                return lo, hi
        return members[-1] - TWO_PI, members[0]  # the gap across 0

    def unwrap(angle: float, lo: float) -> float:
        return angle - TWO_PI if angle > lo + TWO_PI else angle

    expected = {}
    for k in range(9, m):
        lo, hi = interval(slot[k])
        mates = sorted(unwrap(slot[j], lo) for j in range(9, m) if interval(slot[j]) == (lo, hi))
        expected[k] = lo + (mates.index(unwrap(slot[k], lo)) + 1) * (hi - lo) / (len(mates) + 1)
    goals = []
    for k in range(9, m):
        agent = Flocking(params)
        agent.observe(0.0, np.c_[np.delete(points, k, axis=0) - points[k], np.zeros(m - 1)])
        gx, gy = agent.rim_goal(points[k], centre, radius)
        goal = (math.atan2(gy - centre[1], gx - centre[0]) - beta + math.pi) % TWO_PI
        assert goal == pytest.approx(expected[k] % TWO_PI, abs=1e-9)
        goals.append(goal)
    apart = np.abs((np.array(goals)[:, None] - np.array(members)[None] + math.pi) % TWO_PI - math.pi)
    assert apart.min() > 0.2 * TWO_PI / m
    # Without ring members (nobody within the arrival radius) the goals are the plain rank slots'.
    outside = points[9:]
    for k in range(14):
        goals_by_rule = []
        for rule in (params, replace(params, rim_gap=False)):
            agent = Flocking(rule)
            agent.observe(0.0, np.c_[np.delete(outside, k, axis=0) - outside[k], np.zeros(13)])
            goals_by_rule.append(agent.rim_goal(outside[k], centre, radius))
        assert goals_by_rule[0] == goals_by_rule[1]


def test_closing_limit_never_closes_a_gap_below_the_floor() -> None:
    """Ring kinematics φ̇_i = ω_i of 30 Defenders crowded into part of the circle (start gaps 0.3–1.5 floors)
    under the normalized phase law near its bound (κ = 4). With the limit ḋ ≥ −2 max(0, d − floor)/τ for
    every gap d (both ends are limited relative to the same ω_d), so gaps above the floor stay above it and
    those below it never shrink (dt ≪ τ); the crowd still spreads. The plain law closes gaps from above
    the floor to below it."""
    rng = np.random.default_rng(21)
    n, r, dt = 30, 2.39, 0.01
    base = replace(EncirclementParams(), r_min=r, kappa=4.0, omega_max=0.3, closing_floor=0.3)
    floor = base.closing_floor / r
    start = np.cumsum(rng.uniform(0.3, 1.5, n) * floor)
    k_phi = base.kappa * (TWO_PI / n) ** 2
    start_gaps = (np.roll(start, -1) - start) % TWO_PI
    results = {}
    for limit in (0.0, 0.5):
        params = replace(base, closing_time=limit)
        phases = start.copy()
        gaps = start_gaps
        lowest = start_gaps.copy()
        for _ in range(1000):
            behind = np.roll(gaps, 1)
            omega = np.empty(n)
            for i in range(n):
                own = np.array([r * math.cos(phases[i]), r * math.sin(phases[i]), 0.0])
                cmd = encircle(own, np.zeros(3), np.zeros(2), (float(gaps[i]), float(behind[i])), params, dt, 0.0,
                               n_defenders=n)
                omega[i] = cmd.omega
                if limit == 0.0:
                    assert cmd.omega == phase_law(0.0, (float(gaps[i]), float(behind[i])), k_phi, 0.3, 0.05)
            phases = phases + omega * dt
            gaps = (np.roll(phases, -1) - phases) % TWO_PI  # ahead (counter-clockwise)
            lowest = np.minimum(lowest, gaps)
        results[limit] = (lowest, float(np.std(gaps)))
    lowest, spread = results[0.5]
    assert np.all(lowest >= np.minimum(start_gaps, floor) * (1.0 - 1e-9))
    assert np.any((start_gaps > floor) & (results[0.0][0] < floor))  # the plain law crosses the floor
    assert spread < 0.5 * float(np.std(start_gaps))
    # The collapse (a radius override) is not limited: its angles stay, the floor in metres would not.
    own = np.array([1.0, 0.0, 0.0])
    squeezed = encircle(own, np.zeros(3), np.zeros(2), (0.01, 0.5), replace(base, closing_time=0.5), dt, 0.0,
                        radius=1.0, n_defenders=n)
    assert squeezed.omega == phase_law(0.0, (0.01, 0.5), k_phi, 0.3, 0.05)


# ---------------------------------------------------------------- short headless runs
@pytest.mark.parametrize(("n", "seconds"), [(10, 20.0), (30, 20.0), (100, 12.0)])
def test_a_swarm_spreads_stably_without_collisions(n: int, seconds: float) -> None:
    scenario = load_scenario(f"swarm-{n}", {"intruder.enabled": False, "duration_s": seconds})
    log = run(scenario, 1000 + n).log
    assert count_collisions(log) == 0
    spacing = phase1_spacing_time(log)
    assert spacing is not None and spacing < seconds - 2.0
    error = formation_error_series(log, Phase.PHASE1)
    assert np.nanmax(error[log.t > seconds - 2.0]) < 5.0  # degrees, the tolerance
    assert np.isfinite(error[-1])


# An earlier swarm.yaml: no spacing margin, the faster approach and the shorter push; and its ω_d, on the raw
# target speed (the brain now low-passes it, which alone lifts seed 1000's n = 30 pair from 0.495 to 0.509 m).
UNSPACED: dict[str, object] = {"scaling.spacing_margin_m": 0.0, "defender.encirclement.approach_limit": 0.2,
                               "defender.encirclement.separation": 0.7,
                               "defender.encirclement.nominal_speed_time_constant": 0.0}


@pytest.mark.parametrize(("n", "seed", "seconds"), [(10, 1005, 8.0), (30, 1000, 8.0)])
def test_phase1_neighbours_stay_d_min_apart_through_the_first_formation(n: int, seed: int, seconds: float) -> None:
    """SPEC §5.1's d_min = 0.5 m between true positions (3D) whenever the whole swarm is in PHASE1: from the
    take-off spreading through the first formation onto the ring. The earlier, unspaced settings put these runs' pairs
    0.44 / 0.45 m apart then, 0.473 / 0.495 m on today's core (Defenders spawned beyond the circle at a small
    angular gap descend onto it before the phase law has spread them, and the equal spacing is d_min itself)."""
    overrides: dict[str, object] = {"intruder.enabled": False, "duration_s": seconds}
    closest = {}
    for label, extra in (("now", {}), ("unspaced", UNSPACED)):
        closest[label], together = phase1_closest_pair(load_scenario(f"swarm-{n}", {**overrides, **extra}), seed)
        assert together > seconds - 2.5  # the take-off ends within 2.5 s
    assert closest["now"] >= 0.5 > closest["unspaced"]


def phase1_closest_pair(scenario: Scenario, seed: int) -> tuple[float, float]:
    """(closest true 3D pair distance, m, while the whole swarm is in PHASE1; that time, s) of one run."""
    log = run(scenario, seed).log
    in_phase1 = log.phase == PHASE_CODE[Phase.PHASE1]
    swarm = np.all(in_phase1, axis=1)
    return float(np.min(pairwise_min_distance(log.defender_position[swarm], in_phase1[swarm]))), swarm.sum() * log.dt


def test_the_unnormalized_paper_gain_breaks_a_thirty_swarm_up() -> None:
    """κ = 2.1/(2π/30)² ≈ 48 is ten times the closed-loop bound; the rule's κ = 1 holds the formation.
    The plain phase law: the closing limit (on in the swarm scenarios) bounds the unstable law's swings."""
    seconds = 15.0
    overrides: dict[str, object] = {"intruder.enabled": False, "duration_s": seconds,
                                    "defender.encirclement.closing_time": 0.0}
    errors = {}
    for kappa in (1.0, 2.1 / (TWO_PI / 30) ** 2):
        log = run(load_scenario("swarm-30", {**overrides, "scaling.kappa": kappa}), 1003).log
        late = formation_error_series(log, Phase.PHASE1)[log.t > seconds - 5.0]
        errors[kappa] = float(np.sqrt(np.nanmean(late**2)))
    stable, paper_gain = errors.values()
    assert stable < 2.0 < 5.0 < paper_gain
    assert flocking_module.SCALAR_MAX_NEIGHBOURS >= 29  # a 30-swarm runs the per-tick α-terms on floats


@pytest.mark.parametrize("k", [12, 80])
def test_alpha_terms_over_the_nearby_subset_equal_those_over_all(k: int) -> None:
    """Per tick only the neighbours that can reach the α-range before the next scan are summed: the
    acceleration equals the lattice's α-terms over every neighbour (brute force), between scans too."""
    rng = np.random.default_rng(k)
    agent = Flocking(FlockingParams())
    start = np.vstack([[0.6, 0.1], [-0.2, -0.7], [0.9, 0.6], rng.uniform(-4.0, 4.0, (k - 3, 2))])
    velocity = rng.normal(0.0, 0.3, (k, 2))
    own_velocity = np.array([0.2, -0.1, 0.0])
    agent.observe(0.0, np.c_[start, np.zeros(k)])
    for _ in range(10):
        agent.command(0.01, own_velocity, np.zeros(3), own_velocity)
    # Second scan 0.1 s later: everyone moved; the own displacement is 0.1 s of own_velocity.
    moved = start + 0.1 * velocity - 0.1 * own_velocity[:2]
    agent.observe(0.1, np.c_[moved, np.zeros(k)])
    assert agent._near[0].shape[0] < k
    for tick in range(5):
        u = agent.command(0.01, own_velocity, np.zeros(3), own_velocity).acceleration
        elapsed = 0.01 * tick
        known = ~np.isnan(agent.neighbour_velocities()[:, 0])
        estimated = np.where(known[:, None], agent.neighbour_velocities(), 0.0)
        rel = np.where(known[:, None], moved + (estimated - own_velocity[:2]) * elapsed, moved)
        rel_velocity = np.where(known[:, None], estimated - own_velocity[:2], 0.0)
        np.testing.assert_allclose(u[:2], agent.lattice.alpha_terms(rel, rel_velocity), atol=1e-12)
        assert np.linalg.norm(u[:2]) > 0.1 and known[:3].all()


def test_the_closing_floor_keeps_the_first_formation_clear_of_d_min() -> None:
    """swarm.yaml's closing floor (0.55 m of arc): the phase law stops closing a gap that much short of
    a neighbour, so the first formation of swarm-30 seed 1004 keeps its pairs >= 0.55 m apart (3D, true positions,
    whole swarm in PHASE1); with the former 0.3 m a Defender squeezed from behind closed to 0.52 m at t = 10 s."""
    seconds = 14.0
    closest = {}
    for floor in (0.55, 0.3):
        scenario = load_scenario("swarm-30", {"intruder.enabled": False, "duration_s": seconds,
                                              "defender.encirclement.closing_floor": floor})
        closest[floor] = phase1_closest_pair(scenario, 1004)[0]
    assert load_scenario("swarm-30").defender.encirclement.closing_floor == 0.55
    assert closest[0.55] >= 0.55 > closest[0.3]
