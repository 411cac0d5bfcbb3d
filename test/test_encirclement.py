"""Adaptive encirclement controller (SPEC §5.1): laws, kinematic loops and the stability bound."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from target_protection.analysis.metrics import formation_error_series
from target_protection.core.brain import DefenderBrain
from target_protection.core.encirclement import acceleration_lead, encircle, low_passed, phase_law, stable_k_phi_bound
from target_protection.core.params import EncirclementParams
from target_protection.core.phase_gaps import measure_gaps
from target_protection.core.types import Command, Phase
from target_protection.sim.runner import run
from target_protection.sim.scenario import load_scenario
from target_protection.sim.world import World

TWO_PI = 2.0 * math.pi
DT = 0.01
PAPER = EncirclementParams()  # r_min 0.5, k_φ 2.1, k_r 15, k_ω 1.1


def wrapped(angle: float) -> float:
    return (angle + math.pi) % TWO_PI - math.pi


def paper_eq1(omega_d: float, k_phi: float, phi_i: float, phi_k: float, phi_j: float) -> float:
    """The paper's eq. 1 literally: φ^{ki} = φ_i − φ_k, φ^{ji} = φ_i − φ_j wrapped to [−π, π]."""
    return omega_d + k_phi * (1.0 / wrapped(phi_i - phi_k) + 1.0 / wrapped(phi_i - phi_j))


# --- phase law -------------------------------------------------------------------------------------

def test_phase_law_equals_paper_eq1_while_gaps_are_at_most_pi() -> None:
    rng = np.random.default_rng(0)
    for _ in range(500):
        phi_i = rng.uniform(-math.pi, math.pi)
        d_ahead, d_behind = rng.uniform(0.1, math.pi - 1e-3, 2)
        ours = phase_law(0.4, (d_ahead, d_behind), 2.1, 1e9, 0.05)
        assert ours == pytest.approx(paper_eq1(0.4, 2.1, phi_i, phi_i + d_ahead, phi_i - d_behind), rel=1e-9)


def test_paper_wrapping_flips_the_sign_beyond_pi() -> None:
    """A far leader (d_ahead > π) reads as a close follower in eq. 1: −1/d becomes +1/(2π − d)."""
    d_ahead, d_behind = 4.0, 1.5
    ours = phase_law(0.0, (d_ahead, d_behind), 1.0, 1e9, 0.05)
    paper = paper_eq1(0.0, 1.0, 0.0, d_ahead, -d_behind)
    assert ours == pytest.approx(1 / d_behind - 1 / d_ahead)
    assert paper == pytest.approx(1 / d_behind + 1 / (TWO_PI - d_ahead))
    # n = 2 at its equilibrium (both gaps π): ours is continuous, eq. 1 jumps by 2/π·k_φ... twice.
    below = phase_law(0.0, (math.pi - 1e-6, math.pi + 1e-6), 1.0, 1e9, 0.05)
    above = phase_law(0.0, (math.pi + 1e-6, math.pi - 1e-6), 1.0, 1e9, 0.05)
    assert abs(below - above) < 1e-5
    jump = paper_eq1(0.0, 1.0, 0.0, math.pi + 1e-6, -(math.pi - 1e-6)) - paper_eq1(0.0, 1.0, 0.0, math.pi - 1e-6,
                                                                                   -(math.pi + 1e-6))
    assert abs(jump) == pytest.approx(4 / math.pi, rel=1e-4)


def test_phase_correction_sign_guard_and_saturation() -> None:
    omega_d = 0.5
    assert phase_law(omega_d, (2.5, 1.5), 2.1, 3.0, 0.05) > omega_d  # more room ahead: speed up
    assert phase_law(omega_d, (1.5, 2.5), 2.1, 3.0, 0.05) < omega_d
    assert phase_law(omega_d, (2.0, 2.0), 2.1, 3.0, 0.05) == omega_d
    assert phase_law(omega_d, None, 2.1, 3.0, 0.05) == omega_d
    assert phase_law(omega_d, (1e-9, 3.0), 2.1, 3.0, 0.05) == -3.0
    assert phase_law(omega_d, (3.0, 0.0), 2.1, 3.0, 0.05) == 3.0
    assert phase_law(5.0, None, 2.1, 3.0, 0.05) == 3.0
    # The guard: below it a gap counts as the guard, not as ~0.
    assert phase_law(0.0, (0.01, 3.0), 0.01, 1e9, 0.05) == pytest.approx(0.01 * (1 / 3.0 - 1 / 0.05))
    with pytest.raises(ValueError):
        phase_law(0.0, (math.nan, 1.0), 2.1, 3.0, 0.05)


# --- encircle --------------------------------------------------------------------------------------

def test_stationary_target_equal_gaps_is_a_circle_at_r_min() -> None:
    params = replace(PAPER, omega_min=0.8)
    target = np.array([1.0, 2.0, 0.1])
    still = np.zeros(2)
    own = np.array([1.0 + 0.5 * math.cos(0.3), 2.0 + 0.5 * math.sin(0.3), 0.6])
    for step in range(700):  # more than a full turn (2π/0.8 ≈ 7.9 s)
        cmd = encircle(own, target, still, (TWO_PI / 3, TWO_PI / 3), params, DT, height=0.5)
        assert cmd.omega == cmd.nominal_omega == 0.8
        assert cmd.radius == params.r_min
        assert cmd.phase == pytest.approx(wrapped(0.3 + 0.8 * DT * step), abs=1e-9)
        assert np.linalg.norm(cmd.position[:2] - target[:2]) == pytest.approx(0.5)
        assert cmd.position[2] == pytest.approx(0.6)
        # Feed-forward: the circle's tangent velocity at the waypoint.
        radial = (cmd.position[:2] - target[:2]) / 0.5
        assert cmd.velocity == pytest.approx([-0.4 * radial[1], 0.4 * radial[0], 0.0])
        own = cmd.position  # perfect tracking


def test_nominal_rate_outruns_the_target() -> None:
    v_t = np.array([0.3, -0.1])
    cmd = encircle(np.array([0.0, 0.5, 0.5]), np.zeros(3), v_t, None, PAPER, DT, height=0.5)
    assert cmd.nominal_omega == pytest.approx(1.1 * math.hypot(0.3, 0.1) / 0.5)
    assert cmd.omega == cmd.nominal_omega
    floored = encircle(np.array([0.0, 0.5, 0.5]), np.zeros(3), np.zeros(2), None,
                       replace(PAPER, omega_min=0.2), DT, height=0.5)
    assert floored.nominal_omega == 0.2


def test_nominal_rate_from_a_given_speed_keeps_the_feed_forward() -> None:
    v_t = np.array([0.3, -0.1])
    own = np.array([0.0, 0.5, 0.5])
    slow = encircle(own, np.zeros(3), v_t, None, PAPER, DT, height=0.5, nominal_speed=0.1)
    assert slow.nominal_omega == pytest.approx(1.1 * 0.1 / 0.5)
    # The feed-forward still carries the target's velocity: only the rate about it changes.
    ux, uy = math.cos(slow.reference_phase), math.sin(slow.reference_phase)
    tangential = slow.omega * slow.radius
    assert slow.velocity == pytest.approx([0.3 - tangential * uy, -0.1 + tangential * ux, 0.0], abs=1e-12)


def test_low_pass_step_response_is_exact() -> None:
    value = 0.0
    for _ in range(100):  # 1 s of 0.01 s steps toward 1 with τ = 0.5 s
        value = low_passed(value, 1.0, 0.01, 0.5)
    assert value == pytest.approx(1.0 - math.exp(-2.0), rel=1e-12)
    assert low_passed(0.3, 0.7, 0.01, 0.0) == 0.7


def _nominal_rate_spread(time_constant: float) -> float:
    """RMS difference (rad/s) of the Defenders' ω_d over a paper run's Phase 1 (seed 1000, after 8 s)."""
    scenario = load_scenario("paper", {"defender.encirclement.nominal_speed_time_constant": time_constant,
                                       "intruder.attack_start_s": 25.0})
    rates: list[list[float]] = []

    def on_tick(world: World, brains: dict[str, DefenderBrain], commands: dict[str, Command]) -> None:
        if world.t > 8.0 and all(brain.phase is Phase.PHASE1 for brain in brains.values()):
            rates.append([brain.nominal_rate for brain in brains.values()])

    run(scenario, 1000, on_tick=on_tick)
    table = np.array(rates)
    differences = [table[:, i] - table[:, j] for i, j in ((0, 1), (0, 2), (1, 2))]
    return float(np.sqrt(np.mean(np.square(differences))))


def test_a_low_passed_nominal_speed_brings_the_defenders_nominal_rates_together() -> None:
    # Each Defender's speed estimate has its own noise: raw, two nominal rates differ by ~0.08 rad/s RMS.
    raw, smoothed = _nominal_rate_spread(0.0), _nominal_rate_spread(1.0)
    assert raw > 0.05
    assert smoothed < 0.5 * raw


# --- acceleration lead --------------------------------------------------------------------------------

def test_acceleration_lead_is_exact_for_a_steady_ramp_and_zero_at_constant_velocity() -> None:
    acceleration = (0.8, -0.3)  # m/s²
    velocity = (0.1, 0.2)
    smoothed = velocity
    for k in range(1, 301):  # 3 s: 43 time constants of 0.07 s
        velocity = (0.1 + acceleration[0] * k * DT, 0.2 + acceleration[1] * k * DT)
        lead, smoothed = acceleration_lead(velocity, smoothed, DT, 0.07, 0.15)
    assert lead == pytest.approx((0.15 * acceleration[0], 0.15 * acceleration[1]), rel=1e-9)
    # A constant velocity has no lead, and the low-pass follows it exactly.
    assert acceleration_lead((0.3, -0.1), (0.3, -0.1), DT, 0.07, 0.15) == ((0.0, 0.0), (0.3, -0.1))


def _steady_formation_error(lead: float, seed: int) -> float:
    """RMS Phase-1 formation error (deg) of a paper run without attack, from 10 s to 30 s."""
    scenario = load_scenario("paper", {"intruder.enabled": False, "duration_s": 30.0,
                                       "defender.encirclement.acceleration_lead": lead})
    log = run(scenario, seed).log
    error = formation_error_series(log, Phase.PHASE1)[log.t >= 10.0]
    return float(np.sqrt(np.nanmean(error**2)))


def test_the_acceleration_lead_keeps_the_formation_closer_to_equal_spacing() -> None:
    # Every Defender's position loop lags the target's starts, stops and turns alike, which shifts each one's
    # phase differently; leading the waypoint by the target's acceleration removes most of that (measured,
    # seeds 1000–1005: 12–16 % lower on each).
    seeds = (1000, 1001)
    without = np.mean([_steady_formation_error(0.0, seed) for seed in seeds])
    with_lead = np.mean([_steady_formation_error(EncirclementParams().acceleration_lead, seed) for seed in seeds])
    assert with_lead < 0.93 * without


def test_radius_stretches_ahead_of_a_moving_target_only() -> None:
    v_t = np.array([0.36, 0.0])  # the paper's top speed, along +x
    target = np.zeros(3)
    ahead = encircle(np.array([0.5, 0.0, 0.5]), target, v_t, None, PAPER, DT, height=0.5)
    behind = encircle(np.array([-0.5, 0.0, 0.5]), target, v_t, None, PAPER, DT, height=0.5)
    side = encircle(np.array([0.0, 0.5, 0.5]), target, v_t, None, PAPER, DT, height=0.5)
    next_phase = ahead.omega * DT
    assert ahead.radius == pytest.approx(0.5 + 15.0 * 0.36 * DT * math.cos(next_phase))
    assert ahead.radius == pytest.approx(0.554, abs=1e-3)  # SPEC §5.1: at most 0.054 m of stretch
    assert behind.radius == 0.5
    # At the side the next radial vector has turned (CCW) slightly behind: no stretch either.
    assert side.radius == 0.5
    # Waypoint: p̂ + v_t Δt + r_i u.
    u = np.array([math.cos(next_phase), math.sin(next_phase)])
    assert ahead.position[:2] == pytest.approx(v_t * DT + ahead.radius * u)


def test_kappa_normalizes_the_gain_and_radius_overrides() -> None:
    params = replace(PAPER, kappa=0.5)
    own, target, v_t, gaps = np.array([0.5, 0.0, 0.5]), np.zeros(3), np.zeros(2), (0.5, 0.8)
    for n in (3, 10, 30):
        cmd = encircle(own, target, v_t, gaps, params, DT, height=0.5, n_defenders=n)
        k_phi = 0.5 * (TWO_PI / n) ** 2
        assert cmd.omega == pytest.approx(max(-3.0, k_phi * (1 / 0.8 - 1 / 0.5)))
    unscaled = encircle(own, target, v_t, gaps, PAPER, DT, height=0.5, n_defenders=10)
    assert unscaled.omega == pytest.approx(2.1 * (1 / 0.8 - 1 / 0.5))
    collapse = encircle(own, target, np.array([0.2, 0.0]), None, PAPER, DT, height=0.0, radius=0.1)
    assert collapse.radius == 0.1
    assert collapse.nominal_omega == pytest.approx(1.1 * 0.2 / 0.1)
    assert np.linalg.norm(collapse.position[:2] - np.array([0.2 * DT, 0.0])) == pytest.approx(0.1)
    with pytest.raises(ValueError):
        encircle(own, target, v_t, None, PAPER, DT, height=0.5, radius=0.0)
    with pytest.raises(ValueError):
        encircle(own, target, v_t, None, PAPER, 0.0, height=0.5)


def track_moving_target(feed_forward: bool, reference: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Kinematic loop: a point Defender with a first-order position loop (τ = 0.2 s) plus, if asked,
    the feed-forward velocity, around a target at constant 0.32 m/s; with ``reference`` each
    command's reference phase is passed back. Returns the Defender's true distances to the target,
    the commanded radii and the (unwrapped) phases."""
    v_t = np.array([0.3, 0.1])
    target = np.array([0.0, 0.0, 0.0])
    own = np.array([0.0, 0.5, 0.5])
    distances, radii, phases = [], [], []
    reference_phase = None
    for _ in range(2000):
        cmd = encircle(own, target, v_t, None, PAPER, DT, height=0.5, reference_phase=reference_phase)
        reference_phase = cmd.reference_phase if reference else None
        velocity = (cmd.position - own) / 0.2 + (cmd.velocity if feed_forward else 0.0)
        own = own + velocity * DT
        target = target + np.array([*v_t, 0.0]) * DT
        distances.append(float(np.linalg.norm(own[:2] - target[:2])))
        phases.append(cmd.phase)
        radii.append(cmd.radius)
    return np.array(distances), np.array(radii), np.unwrap(phases)


def test_feed_forward_tracks_a_constant_velocity_target() -> None:
    distances, radii, phases = track_moving_target(feed_forward=True)
    error = np.abs(distances - radii)[300:]
    omega_d = 1.1 * math.hypot(0.3, 0.1) / 0.5
    print(f"radius error with feed-forward: max {error.max() * 1000:.1f} mm")
    assert error.max() < 0.01
    # The waypoint leads by one tick, so the loop's P-term adds ω Δt/τ to the feed-forward rate.
    assert (phases[-1] - phases[300]) / (1700 * DT) == pytest.approx(omega_d * (1 + DT / 0.2), rel=0.01)
    # Advancing a phase reference instead, the Defender turns at the commanded rate itself.
    distances, radii, phases = track_moving_target(feed_forward=True, reference=True)
    assert np.abs(distances - radii)[300:].max() < 0.01
    assert (phases[-1] - phases[300]) / (1700 * DT) == pytest.approx(omega_d, rel=1e-3)
    # Without it the position loop alone must carry target and tangential speed: it lags by
    # about τ·|v_t + ω r u⊥| (≈ 0.1 m here), pulled inside and outside the circle in turn.
    distances, radii, _ = track_moving_target(feed_forward=False)
    lag = np.abs(distances - radii)[300:]
    print(f"radius error without feed-forward: max {lag.max() * 1000:.1f} mm")
    assert lag.max() > 5 * error.max() and lag.max() > 0.03


def test_reference_phase_is_advanced_and_clipped() -> None:
    params = replace(PAPER, omega_min=0.5, phase_servo_limit=0.2)
    target, still = np.zeros(3), np.zeros(2)

    def placed(phi: float, reference: float | None, p: EncirclementParams = params) -> tuple[float, float]:
        own = np.array([0.5 * math.cos(phi), 0.5 * math.sin(phi), 0.5])
        cmd = encircle(own, target, still, None, p, DT, height=0.5, reference_phase=reference)
        return math.atan2(cmd.position[1], cmd.position[0]), cmd.reference_phase

    step = 0.5 * DT
    assert placed(0.3, None) == pytest.approx((0.3 + step, 0.3 + step))  # measured phase
    assert placed(0.3, 0.4) == pytest.approx((0.4 + step, 0.4 + step))  # within the limit: the reference
    assert placed(0.3, 1.5)[0] == pytest.approx(0.5 + step)  # clipped at +0.2
    assert placed(0.3, -2.0)[0] == pytest.approx(0.1 + step)  # clipped at −0.2
    # Across ±π: a reference 0.1 rad ahead of a phase just below π is 0.1 ahead, not 2π − 0.1 behind.
    phi = math.pi - 0.05
    position, reference = placed(phi, -math.pi + 0.05)
    assert wrapped(position - (phi + 0.1 + step)) == pytest.approx(0.0, abs=1e-9)
    assert -math.pi <= reference < math.pi and wrapped(reference - position) == pytest.approx(0.0, abs=1e-12)
    # A zero limit is the measured-phase placement.
    assert placed(0.3, 0.4, replace(params, phase_servo_limit=0.0))[0] == pytest.approx(0.3 + step)
    with pytest.raises(ValueError):
        placed(0.3, math.nan)


def track_accelerating_target(reference: bool) -> np.ndarray:
    """A second-order point vehicle (the simulator's loop: a = 16 (p_des − p) + 7.2 (v_ff − v)) on
    the right of a target at rest that starts at 0.5 s and reaches 0.3 m/s along +x in 0.3 s, so
    that ω_d and the target's speed rise together; there the Defender's tangent is +x, and lagging
    either puts it behind. Returns the slip: its true phase about the target minus the integral of
    its commands (rad)."""
    target, v_t = np.zeros(3), np.zeros(2)
    own, velocity = np.array([0.0, -0.5, 0.5]), np.zeros(3)
    integrated = -math.pi / 2
    reference_phase = None
    slip = []
    for step in range(400):
        v_t = np.array([min(0.3, max(0.0, (step * DT - 0.5) / 0.3 * 0.3)), 0.0])
        cmd = encircle(own, target, v_t, None, PAPER, DT, height=0.5, reference_phase=reference_phase)
        if reference:
            reference_phase = cmd.reference_phase
        velocity = velocity + (16.0 * (cmd.position - own) + 7.2 * (cmd.velocity - velocity)) * DT
        own = own + velocity * DT
        target = target + np.array([*v_t, 0.0]) * DT
        integrated += cmd.omega * DT
        slip.append(wrapped(math.atan2(own[1] - target[1], own[0] - target[0]) - integrated))
    return np.array(slip)


def test_phase_reference_servoes_out_the_lag_behind_an_accelerating_target() -> None:
    """Placed at the measured phase, the Defender keeps the phase it lost while lagging the target's
    start and its own tangential speed-up (each ≈ Δv/(7.2 r) ≈ 0.08 rad here); with the phase
    reference it returns to its commanded phase."""
    measured, servoed = track_accelerating_target(False), track_accelerating_target(True)
    print(f"phase slip after the start: measured placement {measured[-1]:.4f} rad, reference {servoed[-1]:.4f} rad")
    assert measured[-1] < -0.1  # fell back and stayed there
    assert abs(servoed[-1]) < 0.05 * abs(measured[-1])
    assert np.abs(servoed).max() < np.abs(measured).max()


# --- stability of the phase law (SPEC §5.1) ----------------------------------------------------------

def test_stable_k_phi_bound_values() -> None:
    assert stable_k_phi_bound(3, 0.01) == pytest.approx((TWO_PI / 3) ** 2 / 0.02)
    assert stable_k_phi_bound(10, 0.1) == pytest.approx(1.974, abs=1e-3)  # < 2.1: the paper's gain fails
    assert stable_k_phi_bound(10, 0.01) > 19.0
    with pytest.raises(ValueError):
        stable_k_phi_bound(1, 0.01)
    with pytest.raises(ValueError):
        stable_k_phi_bound(3, 0.0)


def ring(n: int, k_phi: float, hold_ticks: int, seconds: float, perturbation: float, seed: int = 1,
         omega_d: float = 0.5) -> tuple[np.ndarray, list[np.ndarray]]:
    """n point Defenders on a unit circle, φ̇_i = ω_i integrated at 100 Hz; each one's gaps come
    exact from measure_gaps on the true positions, refreshed every ``hold_ticks`` ticks (T_u).
    Returns the final phases and the ahead-gap vectors at every refresh."""
    rng = np.random.default_rng(seed)
    phases = TWO_PI * np.arange(n) / n + perturbation * rng.standard_normal(n)
    gaps: list[tuple[float, float]] = []
    history = []
    for step in range(round(seconds / DT)):
        if step % hold_ticks == 0:
            positions = np.c_[np.cos(phases), np.sin(phases), np.zeros(n)]
            gaps = []
            for ego in range(n):
                m = measure_gaps(-positions[ego], np.delete(positions, ego, 0) - positions[ego], 0.02, 0.05)
                assert m is not None
                gaps.append(m.z)
            history.append(np.array([g[0] for g in gaps]))
        omegas = np.array([phase_law(omega_d, g, k_phi, 3.0, 0.05) for g in gaps])
        phases = phases + omegas * DT
    return phases, history


@pytest.mark.parametrize("n", [3, 10])
def test_gaps_converge_when_predicted_at_100_hz(n: int) -> None:
    _, history = ring(n, 2.1, hold_ticks=1, seconds=20.0, perturbation=0.1)
    assert np.abs(history[0] - TWO_PI / n).max() > math.radians(2)
    assert np.abs(history[-1] - TWO_PI / n).max() < math.radians(0.01)


def test_held_gaps_converge_for_three_oscillate_for_ten() -> None:
    """T_u = 0.1 s (the paper's random walk): bound 21.9 for n = 3, 1.97 for n = 10 (k_φ = 2.1)."""
    _, three = ring(3, 2.1, hold_ticks=10, seconds=20.0, perturbation=0.1)
    assert np.abs(three[-1] - TWO_PI / 3).max() < math.radians(0.01)
    _, ten = ring(10, 2.1, hold_ticks=10, seconds=30.0, perturbation=0.1)
    late = np.array(ten[-50:]) - TWO_PI / 10  # the last 5 s
    assert np.abs(late).max() > math.radians(10)  # a sustained oscillation, not a decay
    alternating = late * (-1.0) ** np.arange(10)  # the unstable mode: neighbours out of step
    assert np.abs(alternating.mean(axis=1)).min() > math.radians(3)
    # Just below the bound the same swarm settles.
    _, settled = ring(10, 0.9 * stable_k_phi_bound(10, 0.1), hold_ticks=10, seconds=30.0, perturbation=0.1)
    assert np.abs(settled[-1] - TWO_PI / 10).max() < math.radians(0.01)


def test_unstable_mode_grows_at_the_predicted_rate() -> None:
    """Linearized, the alternating gap mode of n = 10 is multiplied by 1 − 4 k_φ T_u/D² per update."""
    k_phi, period, spacing = 2.1, 0.1, TWO_PI / 10
    _, history = ring(10, k_phi, hold_ticks=10, seconds=1.5, perturbation=1e-6, seed=4)
    signs = (-1.0) ** np.arange(10)
    mode = np.array([float(np.dot(g - spacing, signs)) for g in history])
    factor = 1.0 - 4.0 * k_phi * period / spacing**2
    assert factor < -1.0
    # After a few updates the fastest mode dominates the random start.
    assert mode[-1] / mode[-2] == pytest.approx(factor, rel=0.01)
    assert mode[-2] / mode[-3] == pytest.approx(factor, rel=0.01)


def test_the_rates_stay_within_omega_max_when_omega_d_exceeds_it() -> None:
    """ω_d = k_ω s / r exceeds ω_max in the collapse (r → r_stop) or for a fast target: the nominal rate the gap
    filter predicts the neighbours with is the rate they can turn at (saturated; 16.5 rad/s at r = 0.02 m had
    the gaps drift 1.35 rad per scan), and the closing limit, relative to ω_d, must not lift ω_i above ω_max."""
    params = replace(EncirclementParams(), closing_time=0.5)
    own, target = np.array([0.5, 0.0, 1.0]), np.array([0.0, 0.0, 0.2])
    collapse = encircle(own, target, np.array([0.3, 0.0]), (2.1, 2.1), params, 0.01, 0.5, radius=0.02)
    assert 0.0 < collapse.omega <= params.omega_max and collapse.nominal_omega == params.omega_max
    fast = encircle(own, target, np.array([0.3, 0.0]), (1.0, 0.1), params, 0.01, 0.5, nominal_speed=5.0)
    assert abs(fast.omega) <= params.omega_max and fast.nominal_omega == params.omega_max
    slow = encircle(own, target, np.array([0.3, 0.0]), (2.1, 2.1), params, 0.01, 0.5)
    assert slow.nominal_omega == pytest.approx(params.k_omega * 0.3 / params.r_min)
