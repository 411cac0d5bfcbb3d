"""Olfati-Saber flocking (SPEC §5.2): σ-norm maths, the α-lattice against its potential, the label-free
neighbour tracker against ground truth, the set-point integration, and closed-loop flocks of 3 and 10
Defenders with noisy relative measurements that converge on a moving goal and never come closer than 0.5 m."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.optimize import brentq

import target_protection.core.flocking as flocking
from target_protection.core.flocking import Flocking, Lattice, action, bump, sigma_gradient, sigma_norm
from target_protection.core.params import FlockingParams
from target_protection.core.validation import ParameterError

# The lattice this module is tuned for (proposed FlockingParams defaults; see the module docstring).
PARAMS = FlockingParams()
DT = 0.01


def rot(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ---------------------------------------------------------------- σ-norm, bump, action function
def test_sigma_norm_and_its_gradient() -> None:
    rng = np.random.default_rng(1)
    eps = 0.1
    for z in rng.normal(0.0, 2.0, (20, 3)):
        step = 1e-6
        numeric = np.array([(sigma_norm(z + step * e, eps) - sigma_norm(z - step * e, eps)) / (2 * step)
                            for e in np.eye(3)])
        np.testing.assert_allclose(sigma_gradient(z, eps), numeric, atol=1e-8)
    # Small z: ‖z‖²/2; large z: ‖z‖/√ε − 1/ε.
    assert float(sigma_norm(np.array([1e-3, 0.0]), eps)) == pytest.approx(0.5e-6, rel=1e-6)
    assert float(sigma_norm(np.array([1e4, 0.0]), eps)) == pytest.approx(1e4 / math.sqrt(eps) - 1 / eps, rel=1e-6)


def test_bump_function_is_c1_and_has_the_right_plateau() -> None:
    h = 0.2
    z = np.array([0.0, 0.1, h, 0.6, 1.0, 1.5])
    np.testing.assert_allclose(bump(z, h), [1.0, 1.0, 1.0, 0.5, 0.0, 0.0], atol=1e-12)
    step = 1e-6
    for knot in (h, 1.0):  # the derivative vanishes on both sides of each knot
        left = (bump(np.array(knot), h) - bump(np.array(knot - step), h)) / step
        right = (bump(np.array(knot + step), h) - bump(np.array(knot), h)) / step
        assert abs(float(left)) < 1e-4 and abs(float(right)) < 1e-4


def test_action_function_zero_limits_and_monotone() -> None:
    for a, b in ((5.0, 5.0), (1.0, 9.0), (2.0, 3.0)):
        assert float(action(np.array(0.0), a, b)) == pytest.approx(0.0, abs=1e-12)
        assert float(action(np.array(1e6), a, b)) == pytest.approx(a, rel=1e-6)
        assert float(action(np.array(-1e6), a, b)) == pytest.approx(-b, rel=1e-6)
        values = action(np.linspace(-20, 20, 2001), a, b)
        assert np.all(np.diff(values) > 0)


def test_phi_alpha_repels_below_d_attracts_up_to_r_and_vanishes_beyond() -> None:
    lattice = Lattice.from_params(PARAMS)
    d, r = PARAMS.spacing, PARAMS.spacing * PARAMS.interaction_ratio
    distances = np.array([0.1, 0.3, 0.5, 0.8, d, 0.9, 1.0, r, 1.2, 3.0])
    z = sigma_norm(distances[:, None], PARAMS.sigma_epsilon)
    values = lattice.phi_alpha(z)
    assert np.all(values[distances < d] < 0) and values[distances == d][0] == pytest.approx(0.0, abs=1e-12)
    assert np.all(values[(distances > d) & (distances < r)] > 0)
    assert np.all(values[distances >= r] == 0.0)
    np.testing.assert_allclose(lattice.adjacency(distances[:, None]), bump(z / lattice.r_alpha, PARAMS.bump_h))


def test_gradient_term_is_minus_the_gradient_of_the_lattice_potential() -> None:
    """u_i's α-gradient part equals −c1α ∇_{q_i} Σ_j ψ_α(‖q_j − q_i‖_σ), ψ_α(z) = ∫_{d_α}^z φ_α."""
    lattice = Lattice.from_params(PARAMS)

    def psi(z: float) -> float:
        return float(quad(lambda s: float(lattice.phi_alpha(np.array(s))), lattice.d_alpha, z, epsabs=1e-13)[0])

    def potential(q_i: np.ndarray, others: np.ndarray) -> float:
        return sum(psi(float(sigma_norm(q_j - q_i, lattice.epsilon))) for q_j in others)

    rng = np.random.default_rng(7)
    for _ in range(5):
        others = rng.uniform(-0.9, 0.9, (4, 2))
        q_i = rng.uniform(-0.2, 0.2, 2)
        step = 1e-5
        gradient = np.array([(potential(q_i + step * e, others) - potential(q_i - step * e, others)) / (2 * step)
                             for e in np.eye(2)])
        got = lattice.alpha_terms(others - q_i, np.zeros_like(others))
        np.testing.assert_allclose(got, -PARAMS.c1_alpha * gradient, atol=2e-5)


def test_consensus_term_matches_a_direct_sum() -> None:
    lattice = Lattice.from_params(PARAMS)
    rng = np.random.default_rng(3)
    rel = rng.uniform(-1.2, 1.2, (8, 2))
    rel_velocity = rng.normal(0.0, 0.5, (8, 2))
    expected = np.zeros(2)
    for q, p in zip(rel, rel_velocity, strict=True):
        z = (math.sqrt(1 + PARAMS.sigma_epsilon * (q @ q)) - 1) / PARAMS.sigma_epsilon
        expected += PARAMS.c2_alpha * float(bump(np.array(z / lattice.r_alpha), PARAMS.bump_h)) * p
    gradient_only = lattice.alpha_terms(rel, np.zeros_like(rel))
    np.testing.assert_allclose(lattice.alpha_terms(rel, rel_velocity) - gradient_only, expected, atol=1e-12)


# ---------------------------------------------------------------- Flocking.command
def reference_u(rel: np.ndarray, rel_velocity: np.ndarray, own_velocity: np.ndarray, goal_rel: np.ndarray,
                goal_velocity: np.ndarray) -> np.ndarray:
    """Algorithm 2 written out, planar α-terms, 3-D γ-terms."""
    u = np.zeros(3)
    u[:2] = Lattice.from_params(PARAMS).alpha_terms(rel, rel_velocity)
    e = -goal_rel
    u -= PARAMS.c1_gamma * e / math.sqrt(1 + e @ e) + PARAMS.c2_gamma * (own_velocity - goal_velocity)
    return u


@pytest.mark.parametrize("scalar_max", [40, 0])  # the float path and the vectorized path
def test_command_acceleration_matches_the_algorithm(scalar_max: int, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(flocking, "SCALAR_MAX_NEIGHBOURS", scalar_max)
    rng = np.random.default_rng(11)
    for k in (0, 1, 3, 9):
        agent = Flocking(PARAMS)
        rel = rng.uniform(-1.0, 1.0, (k, 3))
        own_velocity, goal_velocity = rng.normal(0, 0.4, 3), rng.normal(0, 0.2, 3)
        goal_rel = rng.normal(0, 3.0, 3)
        agent.observe(0.0, rel)
        out = agent.command(DT, own_velocity, goal_rel, goal_velocity)
        # Untracked neighbours: no consensus term.
        expected = reference_u(rel[:, :2], np.zeros((k, 2)), own_velocity, goal_rel, goal_velocity)
        np.testing.assert_allclose(out.acceleration, expected, atol=1e-12)


@pytest.mark.parametrize("scalar_max", [40, 0])
def test_tracked_neighbours_are_propagated_between_scans(scalar_max: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """Noise-free neighbours at constant velocity, own constant velocity: after two scans the tracker knows
    every velocity exactly, and between scans u uses the true current relative positions and velocities."""
    monkeypatch.setattr(flocking, "SCALAR_MAX_NEIGHBOURS", scalar_max)
    rng = np.random.default_rng(5)
    q0 = np.array([[0.7, 0.1, 0.0], [-0.3, 0.7, 0.1], [-0.4, -0.6, 0.0], [1.5, 1.5, 0.0]])
    p_neighbours = rng.normal(0.0, 0.3, (4, 3))
    own_velocity = np.array([0.25, -0.1, 0.05])
    goal_rel, goal_velocity = np.array([3.0, 1.0, 0.2]), np.array([0.1, 0.2, 0.0])
    agent = Flocking(PARAMS)
    for tick in range(16):
        t = tick * DT
        rel_true = q0 + (p_neighbours - own_velocity) * t
        if tick % 10 == 0:
            order = rng.permutation(4)
            agent.observe(t, rel_true[order])
        out = agent.command(DT, own_velocity, goal_rel, goal_velocity)
        if tick >= 10:
            rel_velocity = (p_neighbours - own_velocity)[:, :2]
            expected = reference_u(rel_true[:, :2], rel_velocity, own_velocity, goal_rel, goal_velocity)
            np.testing.assert_allclose(out.acceleration, expected, atol=1e-9)
    velocities = agent.neighbour_velocities()
    np.testing.assert_allclose(velocities, p_neighbours[order, :2], atol=1e-9)


def test_velocity_estimate_noise_matches_the_smoother_theory() -> None:
    """σ = 0.02 m per axis at 10 Hz: the smoothed velocity error has σ_v = (β/Δt) σ √(2/(2 − β))."""
    rng = np.random.default_rng(2024)
    sigma, gain, interval = 0.02, PARAMS.velocity_gain, 0.1
    agent = Flocking(PARAMS)
    truth = np.array([0.3, -0.2])
    own = np.array([0.1, 0.05, 0.0])
    errors = []
    for scan in range(6000):
        t = scan * interval
        rel = np.array([[0.6, 0.2, 0.0]]) + np.r_[(truth - own[:2]) * t, 0.0] + rng.normal(0, sigma, (1, 3))
        agent.observe(t, rel)
        if scan > 20:
            errors.append(agent.neighbour_velocities()[0] - truth)
        for _ in range(10):
            agent.command(DT, own, np.array([2.0, 0.0, 0.0]), np.zeros(3))
    errors_array = np.array(errors)
    expected = gain / interval * sigma * math.sqrt(2 / (2 - gain))
    assert np.abs(errors_array.mean(axis=0)).max() < 0.01
    np.testing.assert_allclose(errors_array.std(axis=0), expected, rtol=0.08)


def test_association_gate_lost_and_new_neighbours() -> None:
    agent = Flocking(PARAMS)
    still = np.zeros(3)
    agent.observe(0.0, np.array([[0.7, 0.0, 0.0], [0.0, 0.8, 0.0]]))
    for _ in range(10):
        agent.command(DT, still, np.array([1.0, 0.0, 0.0]), still)
    # The first stays, the second jumps 0.3 m (beyond the 0.2 m gate), a third appears.
    agent.observe(0.1, np.array([[0.0, 1.1, 0.0], [0.72, 0.0, 0.0], [-0.9, 0.0, 0.0]]))
    velocities = agent.neighbour_velocities()
    assert agent.neighbour_count == 3
    np.testing.assert_allclose(velocities[1], [0.2, 0.0], atol=1e-9)
    assert np.isnan(velocities[0]).all() and np.isnan(velocities[2]).all()
    # A scan without the first: it is gone at once.
    for _ in range(10):
        agent.command(DT, still, np.array([1.0, 0.0, 0.0]), still)
    agent.observe(0.2, np.array([[0.0, 1.1, 0.0]]))
    assert agent.neighbour_count == 1
    np.testing.assert_allclose(agent.neighbour_velocities()[0], [0.0, 0.0], atol=1e-9)


def test_no_velocity_without_own_motion_over_the_gap() -> None:
    """Scans observed while command() was not called (another phase) cannot be differenced."""
    agent = Flocking(PARAMS)
    agent.observe(0.0, np.array([[0.7, 0.0, 0.0]]))
    agent.observe(0.1, np.array([[0.7, 0.0, 0.0]]))
    assert np.isnan(agent.neighbour_velocities()).all()
    agent.command(DT, np.zeros(3), np.ones(3), np.zeros(3))
    agent.observe(0.8, np.array([[0.7, 0.0, 0.0]]))  # too long a gap
    assert np.isnan(agent.neighbour_velocities()).all()


def test_set_point_integrates_u_with_feed_forward_leash_and_saturation() -> None:
    agent = Flocking(replace(PARAMS, response_time=0.0))
    own = np.array([0.2, 0.0, 0.0])
    goal_rel, goal_velocity = np.array([2.0, -1.0, 0.3]), np.zeros(3)
    first = agent.command(DT, own, goal_rel, goal_velocity)
    np.testing.assert_allclose(first.velocity, own + first.acceleration * DT, atol=1e-12)
    # The vehicle lags (own velocity unchanged): the set-point keeps integrating from itself...
    second = agent.command(DT, own, goal_rel, goal_velocity)
    np.testing.assert_allclose(second.velocity, first.velocity + second.acceleration * DT, atol=1e-12)
    # ...but never more than max_velocity_lead ahead of the measured velocity.
    for _ in range(500):
        out = agent.command(DT, own, goal_rel, goal_velocity)
    assert np.linalg.norm(out.velocity - own) == pytest.approx(PARAMS.max_velocity_lead, rel=1e-9)
    # With feed-forward the command leads the set-point by response_time·u; always ≤ max_speed.
    agent = Flocking(replace(PARAMS, response_time=0.14))
    out = agent.command(DT, own, goal_rel, goal_velocity)
    np.testing.assert_allclose(out.velocity, own + out.acceleration * (DT + 0.14), atol=1e-12)
    for _ in range(300):
        fast = agent.command(DT, np.array([0.9, 0.0, 0.0]), np.array([50.0, 0.0, 0.0]), np.array([2.0, 0.0, 0.0]))
        assert np.linalg.norm(fast.velocity) <= PARAMS.max_speed + 1e-12
    assert np.linalg.norm(fast.velocity) == pytest.approx(PARAMS.max_speed)
    # reset(): the next set-point starts again from the measured velocity.
    agent.reset()
    again = agent.command(DT, own, goal_rel, goal_velocity)
    np.testing.assert_allclose(again.velocity, own + again.acceleration * (DT + 0.14), atol=1e-12)


def test_reset_keeps_the_latest_points_but_not_their_velocities() -> None:
    agent = Flocking(PARAMS)
    agent.observe(0.0, np.array([[0.6, 0.0, 0.0]]))
    for _ in range(10):
        agent.command(DT, np.zeros(3), np.ones(3), np.zeros(3))
    agent.observe(0.1, np.array([[0.61, 0.0, 0.0]]))
    assert not np.isnan(agent.neighbour_velocities()).any()
    agent.reset()
    assert agent.neighbour_count == 1 and np.isnan(agent.neighbour_velocities()).all()
    out = agent.command(DT, np.zeros(3), np.zeros(3), np.zeros(3))
    assert out.acceleration[0] < 0  # still repelled by the neighbour at 0.61 m


def test_frame_equivariance() -> None:
    """The law is the same in every odom frame: rotating all inputs by a yaw rotates the outputs."""
    rng = np.random.default_rng(9)
    rel = rng.uniform(-0.9, 0.9, (3, 3))
    velocities = rng.normal(0, 0.3, (3, 3))
    own, goal_rel, goal_velocity = rng.normal(0, 0.3, 3), rng.normal(0, 2, 3), rng.normal(0, 0.2, 3)
    outputs = []
    for yaw in (0.0, 2.1):
        R = rot(yaw)
        agent = Flocking(PARAMS)
        agent.observe(0.0, rel @ R.T)
        for _ in range(10):
            agent.command(DT, R @ own, R @ goal_rel, R @ goal_velocity)
        agent.observe(0.1, (rel + (velocities - own) * 0.1) @ R.T)
        out = agent.command(DT, R @ own, R @ goal_rel, R @ goal_velocity)
        outputs.append((R.T @ out.velocity, R.T @ out.acceleration))
    np.testing.assert_allclose(outputs[0][0], outputs[1][0], atol=1e-12)
    np.testing.assert_allclose(outputs[0][1], outputs[1][1], atol=1e-12)


def test_bad_inputs_are_refused_and_counted() -> None:
    agent = Flocking(PARAMS)
    agent.observe(1.0, np.array([[0.7, 0.0, 0.0], [np.nan, 0.0, 0.0], [0.0, np.inf, 0.0]]))
    assert agent.counters["non_finite"] == 2 and agent.neighbour_count == 1
    agent.observe(0.9, np.zeros((0, 3)))
    agent.observe(1.0, np.zeros((0, 3)))
    assert agent.counters["out_of_order"] == 2 and agent.neighbour_count == 1
    agent.observe(1.1, np.zeros((0, 3)))
    assert agent.neighbour_count == 0
    for kwargs in ({"association_gate": 0.0}, {"velocity_gain": 1.5}, {"max_velocity_lead": -1.0},
                   {"response_time": -0.1}):
        with pytest.raises(ParameterError, match=next(iter(kwargs))):
            Flocking(replace(PARAMS, **kwargs))


# ---------------------------------------------------------------- γ goal on the circle
def bearing_of(v: np.ndarray) -> float:
    return math.atan2(float(v[1]), float(v[0]))


def agent_seeing(neighbours_rel: np.ndarray, params: FlockingParams = PARAMS) -> Flocking:
    """A Flocking whose latest scan (t = 0, nothing propagated yet) holds these horizontal offsets."""
    agent = Flocking(params)
    agent.observe(0.0, np.column_stack([neighbours_rel, np.zeros(len(neighbours_rel))]))
    return agent


@pytest.mark.parametrize("scalar_max", [40, 0])
def test_rim_goal_is_the_middle_of_the_free_arc_within_the_turn_limit(scalar_max: int,
                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """Against a sort-based reference: the goal is on the circle, in this Defender's free arc (no neighbour's
    bearing between its own and the goal's), equidistant in angle from the two neighbours bounding that arc
    when unclamped, else turned by exactly the limit max(rim_max_turn, arccos(r/ρ)) toward that middle."""
    monkeypatch.setattr(flocking, "SCALAR_MAX_NEIGHBOURS", scalar_max)
    rng = np.random.default_rng(21)
    radius = 0.5
    clamped = unclamped = 0
    for _ in range(300):
        centre = rng.uniform(-3, 3, 2)
        rho = rng.uniform(0.2, 4.0)
        own_bearing = rng.uniform(-math.pi, math.pi)
        own = centre + rho * np.array([math.cos(own_bearing), math.sin(own_bearing)])
        k = int(rng.integers(1, 6))
        angles = rng.uniform(-math.pi, math.pi, k)
        neighbours = centre + rng.uniform(0.2, 3.0, (k, 1)) * np.column_stack([np.cos(angles), np.sin(angles)])
        gx, gy = agent_seeing(neighbours - own).rim_goal(own, centre, radius)
        goal = np.array([gx, gy]) - centre
        assert np.linalg.norm(goal) == pytest.approx(radius, abs=1e-12)
        offsets = np.sort((np.arctan2(neighbours[:, 1] - centre[1], neighbours[:, 0] - centre[0]) - own_bearing)
                          % (2 * math.pi))
        successor, predecessor = offsets[0], offsets[-1] - 2 * math.pi  # the free arc is (predecessor, successor)
        middle = 0.5 * (successor + predecessor)
        limit = max(PARAMS.rim_max_turn, math.acos(radius / rho) if rho > radius else 0.0)
        turn = (bearing_of(goal) - own_bearing + math.pi) % (2 * math.pi) - math.pi
        assert predecessor < turn < successor
        if abs(middle) <= limit:
            unclamped += 1
            assert turn == pytest.approx(middle, abs=1e-9)
            assert turn - predecessor == pytest.approx(successor - turn, abs=1e-9)
        else:
            clamped += 1
            assert turn == pytest.approx(math.copysign(limit, middle), abs=1e-9)
    assert clamped > 50 and unclamped > 50


def test_rim_goal_without_neighbours_or_turn_and_on_the_centre() -> None:
    centre, own = np.array([1.0, -2.0]), np.array([3.0, -1.0])
    on_own_bearing = centre + 0.5 * (own - centre) / np.linalg.norm(own - centre)
    np.testing.assert_allclose(agent_seeing(np.zeros((0, 2))).rim_goal(own, centre, 0.5), on_own_bearing, atol=1e-12)
    no_turn = replace(PARAMS, rim_max_turn=0.0)
    np.testing.assert_allclose(agent_seeing(np.array([[0.1, 0.3]]), no_turn).rim_goal(own, centre, 0.5),
                               on_own_bearing, atol=1e-12)
    assert agent_seeing(np.array([[0.1, 0.3]])).rim_goal(centre, centre, 0.5) == (1.0, -2.0)
    # one neighbour straight ahead CCW by 90° on the circle, own point on the circle (ρ = r): turn by the floor
    agent = agent_seeing(np.array([[-0.5, 0.5]]))  # own (0.5, 0), neighbour (0, 0.5), centre 0
    gx, gy = agent.rim_goal(np.array([0.5, 0.0]), np.zeros(2), 0.5)
    assert bearing_of(np.array([gx, gy])) == pytest.approx(-PARAMS.rim_max_turn, abs=1e-12)


def test_rim_goal_is_frame_equivariant_and_label_free() -> None:
    rng = np.random.default_rng(8)
    own, centre = rng.normal(0, 1, 2), rng.normal(0, 1, 2)
    neighbours = rng.normal(0, 1, (4, 2))
    reference = np.array(agent_seeing(neighbours - own).rim_goal(own, centre, 0.7))
    for yaw, shift in ((1.3, np.array([2.0, -5.0])), (-2.9, np.array([0.1, 0.4]))):
        R = rot(yaw)[:2, :2]
        order = rng.permutation(4)
        moved = agent_seeing((neighbours[order] - own) @ R.T).rim_goal(R @ own + shift, R @ centre + shift, 0.7)
        np.testing.assert_allclose(moved, R @ reference + shift, atol=1e-12)


def test_rim_goal_uses_neighbours_propagated_to_now() -> None:
    """Between scans the neighbours used are the tracked ones, propagated exactly like the α-terms: the same
    goal as from a scan taken now."""
    own_velocity = np.array([0.3, -0.1, 0.0])
    q0 = np.array([[0.8, 0.2, 0.0], [-0.5, 0.9, 0.0]])
    velocities = np.array([[-0.2, 0.1, 0.0], [0.25, 0.3, 0.0]])
    agent = Flocking(PARAMS)
    own0, centre = np.array([1.0, 1.0]), np.array([2.5, 2.0])
    for tick in range(17):
        t = tick * DT
        if tick % 10 == 0:
            agent.observe(t, q0 + (velocities - own_velocity) * t)
        if tick < 16:
            agent.command(DT, own_velocity, np.array([1.0, 0.0, 0.0]), np.zeros(3))
    t = 16 * DT
    own = own0 + own_velocity[:2] * t
    rel_now = (q0 + (velocities - own_velocity) * t)[:, :2]
    np.testing.assert_allclose(agent.rim_goal(own, centre, 0.5), agent_seeing(rel_now).rim_goal(own, centre, 0.5),
                               atol=1e-9)


def test_rim_goals_converge_to_equal_spacing() -> None:
    """Each Defender stepping toward its goal is the cyclic averaging whose fixed point is equal spacing."""
    rng = np.random.default_rng(3)
    radius = 0.5
    for n in (2, 3, 5, 8):
        bearings = rng.uniform(-0.4, 0.4, n)  # all bunched on one side
        for _ in range(4000):
            points = radius * np.column_stack([np.cos(bearings), np.sin(bearings)])
            goals = [bearing_of(np.array(agent_seeing(np.delete(points, i, axis=0) - points[i]).rim_goal(
                points[i], np.zeros(2), radius))) for i in range(n)]
            bearings = bearings + 0.05 * ((np.array(goals) - bearings + math.pi) % (2 * math.pi) - math.pi)
        gaps = np.diff(np.sort(bearings % (2 * math.pi)), append=np.sort(bearings % (2 * math.pi))[0] + 2 * math.pi)
        np.testing.assert_allclose(gaps, 2 * math.pi / n, atol=1e-3)


# ---------------------------------------------------------------- closed loop
def start_positions(rng: np.random.Generator, n: int, low: float = 0.6, high: float = 1.5) -> np.ndarray:
    """n points, each 0.6–1.5 m from an earlier one and ≥ 0.6 m from all."""
    points = [np.zeros(2)]
    while len(points) < n:
        base = points[rng.integers(len(points))]
        angle, distance = rng.uniform(0, 2 * math.pi), rng.uniform(low, high)
        candidate = base + distance * np.array([math.cos(angle), math.sin(angle)])
        if all(np.linalg.norm(candidate - q) >= low for q in points):
            points.append(candidate)
    centred: np.ndarray = np.array(points) - np.mean(points, axis=0)
    return centred


def _tracking_acceleration(q: np.ndarray, v: np.ndarray, velocity_cmd: np.ndarray,
                           delay_line: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """SPEC §7's position loop (ω_n = 4 rad/s, ζ = 0.9) on the waypoint q + v dt and feed-forward v sent
    ``len(delay_line)`` ticks ago (the 20 ms command lag); ``delay_line`` is advanced in place."""
    delay_line.append((q + velocity_cmd * DT, velocity_cmd))
    waypoint, feed_forward = delay_line.pop(0)
    return 16.0 * (waypoint - q) + 7.2 * (feed_forward - v)


def _limited_step(q: np.ndarray, v: np.ndarray, acceleration: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One DT step with |a| ≤ 3 m/s² and |v| ≤ 1 m/s (the Crazyflie-like limits): (q, v) after it."""
    norm = np.maximum(np.linalg.norm(acceleration, axis=1), 1e-12)
    acceleration = acceleration * np.minimum(1.0, 3.0 / norm)[:, None]
    v = v + acceleration * DT
    v = v * np.minimum(1.0, 1.0 / np.maximum(np.linalg.norm(v, axis=1), 1e-12))[:, None]
    return q + v * DT, v


def fly(n: int, seed: int, model: str, response_time: float = PARAMS.response_time, duration: float = 16.0,
        noise: float = 0.02) -> dict[str, Any]:
    """Flock of n Defenders toward a goal 5 m away moving at 0.3 m/s; each Defender in its own odom frame.

    ``vehicle``: the SPEC §7 position loop (ω_n = 4 rad/s, ζ = 0.9, 20 ms command lag, |v| ≤ 1 m/s,
    |a| ≤ 3 m/s²) tracking the waypoint p + v dt and feed-forward v. ``double_integrator``: q̈ = u with the
    same limits. Returns the minimum separation (m) over the run, the first time a Defender is within
    0.75 m of the goal (s), the final pairwise distances (m), and over the last 3 s the largest centroid
    error (m), horizontal distance of a Defender to the goal (m) and velocity error (m/s).
    """
    rng = np.random.default_rng(seed)
    q = np.zeros((n, 3))
    q[:, :2] = start_positions(rng, n)
    q[:, 2] = 0.7
    v = np.zeros((n, 3))
    bearing = rng.uniform(0, 2 * math.pi)
    goal = np.array([5.0 * math.cos(bearing), 5.0 * math.sin(bearing), 0.8])
    heading = bearing + math.pi if seed % 2 else rng.uniform(0, 2 * math.pi)  # head-on or any direction
    goal_velocity = 0.3 * np.array([math.cos(heading), math.sin(heading), 0.0])
    frames = [rot(rng.uniform(-math.pi, math.pi)) for _ in range(n)]
    agents = [Flocking(replace(PARAMS, response_time=response_time)) for _ in range(n)]
    delay_line = [(q.copy(), np.zeros((n, 3)))] * 2  # 20 ms at 100 Hz
    separation = math.inf
    late = {"centroid": 0.0, "spread": 0.0, "velocity": 0.0}
    arrival = math.inf
    steps = round(duration / DT)
    for step in range(steps):
        t = step * DT
        if step % 10 == 0:
            for i, (agent, R) in enumerate(zip(agents, frames, strict=True)):
                rel = np.delete(q - q[i], i, axis=0) @ R + rng.normal(0.0, noise, (n - 1, 3))
                agent.observe(t, rel[rng.permutation(n - 1)])
        velocity_cmd = np.zeros((n, 3))
        acceleration = np.zeros((n, 3))
        for i, (agent, R) in enumerate(zip(agents, frames, strict=True)):
            out = agent.command(DT, R.T @ v[i], R.T @ (goal - q[i]), R.T @ goal_velocity)
            velocity_cmd[i], acceleration[i] = R @ out.velocity, R @ out.acceleration
        if model == "vehicle":
            acceleration = _tracking_acceleration(q, v, velocity_cmd, delay_line)
        q, v = _limited_step(q, v, acceleration)
        goal = goal + goal_velocity * DT
        distances = np.linalg.norm(q[:, None, :] - q[None, :, :], axis=2) + np.eye(n) * 1e9
        separation = min(separation, float(distances.min()))
        if arrival == math.inf and np.linalg.norm(q[:, :2] - goal[:2], axis=1).min() <= 0.75:
            arrival = t
        if t >= duration - 3.0:  # the last 3 s
            late["centroid"] = max(late["centroid"], float(np.linalg.norm(q.mean(axis=0) - goal)))
            late["spread"] = max(late["spread"], float(np.linalg.norm(q[:, :2] - goal[:2], axis=1).max()))
            late["velocity"] = max(late["velocity"], float(np.linalg.norm(v - goal_velocity, axis=1).max()))
    return {"separation": separation, "arrival": arrival, "final_distances": distances, **late}


@pytest.mark.parametrize("model", ["vehicle", "double_integrator"])
@pytest.mark.parametrize(("n", "seed", "spread", "centroid", "velocity"), [
    # Three: a triangle (circumradius < 0.55 m) or, after a head-on approach, a line at the lattice spacing.
    (3, 0, PARAMS.spacing + 0.1, 0.15, 0.3), (3, 1, PARAMS.spacing + 0.1, 0.15, 0.3),
    # Ten: a lattice with 0.95 m spacing around the goal.
    (10, 2, 1.8, 0.2, 0.35), (10, 3, 1.8, 0.2, 0.35),
])
def test_defenders_converge_without_coming_closer_than_half_a_metre(model: str, n: int, seed: int, spread: float,
                                                                      centroid: float, velocity: float) -> None:
    result = fly(n, seed, model)
    assert result["separation"] >= 0.5
    assert result["arrival"] <= 8.0  # 5 m away: someone is within the Phase-2 arrival radius 1.5 r_min
    assert result["spread"] <= spread
    assert result["centroid"] <= centroid
    assert result["velocity"] <= velocity


@pytest.mark.parametrize("response_time", [0.07, 0.25])
def test_mismatched_feed_forward_keeps_the_separation(response_time: float) -> None:
    """The vehicle's lag is 0.14 s; half or nearly twice that in the feed-forward still flocks safely."""
    result = fly(10, 4, "vehicle", response_time=response_time)
    assert result["separation"] >= 0.5
    assert result["centroid"] <= 0.2 and result["velocity"] <= 0.35


def test_noise_free_flock_settles_on_the_force_balance() -> None:
    """Noise-free, the three settle into the equilateral triangle where, in the goal's moving frame, the
    lattice repulsion balances the γ pull: 2 F(s) cos 30° = c1γ ρ/√(1 + ρ²), ρ = s/√3."""
    lattice = Lattice.from_params(PARAMS)

    def imbalance(side: float) -> float:
        repulsion = -float(lattice.alpha_terms(np.array([[side, 0.0]]), np.zeros((1, 2)))[0])
        rho = side / math.sqrt(3.0)
        return 2.0 * repulsion * math.cos(math.pi / 6) - PARAMS.c1_gamma * rho / math.sqrt(1.0 + rho * rho)

    side = float(brentq(imbalance, 0.5, PARAMS.spacing))
    result = fly(3, 4, "vehicle", noise=0.0, duration=30.0)
    assert result["separation"] >= 0.5 and result["velocity"] <= 1e-3
    pairs = result["final_distances"][np.triu_indices(3, 1)]
    np.testing.assert_allclose(pairs, side, atol=1e-4)


def approach(params: FlockingParams, seed: int, duration: float = 15.0) -> tuple[float, float]:
    """Two Defenders 3 m from Target 2 (at rest), 0.3 rad apart, fly to their rim goals (r = 0.5 m) past a
    third that already sits on the circle on their side (it hovers; it is seen, unlabelled, like any other).
    SPEC §7 vehicle loop, σ = 0.02 m, own odom frames. Returns the minimum separation of all three (m) and
    the time both movers are within the Phase-2 arrival radius 0.75 m (s; inf if not within ``duration``)."""
    rng = np.random.default_rng(seed)
    radius, centre = 0.5, np.array([0.0, 0.0, 0.8])
    approach_bearing = math.pi + rng.uniform(-0.2, 0.2)
    sitter = centre + radius * np.array([-1.0, 0.0, 0.0])
    q = np.array([centre + 3.0 * np.array([math.cos(b), math.sin(b), 0.0])
                  for b in (approach_bearing - 0.15, approach_bearing + 0.15)])
    v = np.zeros((2, 3))
    frames = [rot(rng.uniform(-math.pi, math.pi)) for _ in range(2)]
    agents = [Flocking(params) for _ in range(2)]
    delay_line = [(q.copy(), np.zeros((2, 3)))] * 2
    separation, arrival = math.inf, [math.inf, math.inf]
    for step in range(round(duration / DT)):
        t = step * DT
        if step % 10 == 0:
            everyone = np.vstack([q, sitter])
            for i, (agent, R) in enumerate(zip(agents, frames, strict=True)):
                rel = np.delete(everyone - q[i], i, axis=0) @ R + rng.normal(0.0, 0.02, (2, 3))
                agent.observe(t, rel[rng.permutation(2)])
        velocity_cmd = np.zeros((2, 3))
        for i, (agent, R) in enumerate(zip(agents, frames, strict=True)):
            own, target = R.T @ q[i], R.T @ centre
            gx, gy = agent.rim_goal(own[:2], target[:2], radius)
            out = agent.command(DT, R.T @ v[i], np.array([gx, gy, target[2]]) - own, np.zeros(3))
            velocity_cmd[i] = R @ out.velocity
        acceleration = _tracking_acceleration(q, v, velocity_cmd, delay_line)
        q, v = _limited_step(q, v, acceleration)
        everyone = np.vstack([q, sitter])
        distances = np.linalg.norm(everyone[:, None, :] - everyone[None, :, :], axis=2) + np.eye(3) * 1e9
        separation = min(separation, float(distances.min()))
        for i in range(2):
            if arrival[i] == math.inf and math.hypot(*(q[i, :2] - centre[:2])) <= 0.75:
                arrival[i] = t
    return separation, max(arrival)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_spread_goals_lead_past_a_defender_already_on_the_circle(seed: int) -> None:
    separation, arrival = approach(PARAMS, seed)
    assert separation >= 0.6
    assert arrival <= 6.5  # 2.25 m at ≤ 1 m/s, then around the sitter


def test_goals_on_the_own_bearing_stall_behind_a_defender_on_the_circle() -> None:
    """The local minimum this goal choice removes: with the goal on the own bearing and the earlier gains
    (c1γ = 1, d = 0.85 m, c1α = 4) the sitter's repulsion holds both movers outside the arrival radius."""
    stalled = replace(PARAMS, rim_max_turn=0.0, c1_gamma=1.0, spacing=0.85, c1_alpha=4.0)
    separation, arrival = approach(stalled, 0)
    assert separation >= 0.6 and arrival == math.inf
