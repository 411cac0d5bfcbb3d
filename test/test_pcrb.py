"""Posterior Cramér–Rao bound (analysis.pcrb) against independent references and Monte Carlo ground truth."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from reference import jacobian
from scipy.linalg import expm

from target_protection.analysis.pcrb import (
    MOVING_SPEED,
    fix_schedule,
    initial_covariance,
    known_fixes,
    position_bound,
    run_pcrb,
    scheduled_bound,
    summarize_pcrb,
    transition_matrices,
)
from target_protection.analysis.runlog import PHASE_CODE, RunLog, world_to_odom
from target_protection.core.liekf import TargetLIEKF, discretize
from target_protection.core.params import TargetFilterParams
from target_protection.core.se2 import exp_se2, log_se2, wrap_angle
from target_protection.core.types import Phase
from target_protection.sim.scenario import Scenario, load_scenario
from target_protection.sim.world import World

DT = 0.01
SIGMA = 0.02
GROUND = TargetFilterParams()
POSITION = [0, 1, 5]


def smooth_motion(rng: np.random.Generator, samples: int) -> tuple[np.ndarray, np.ndarray]:
    """A teleop-like true (yaw rate rad/s, speed m/s) at 100 Hz: held commands, smoothed with τ = 0.3 s."""
    omega = np.zeros(samples)
    speed = np.zeros(samples)
    w = v = w_cmd = v_cmd = 0.0
    alpha = 1.0 - math.exp(-DT / 0.3)
    for k in range(samples):
        if k % 150 == 0:
            w_cmd, v_cmd = float(rng.uniform(-1.6, 1.6)), float(rng.uniform(0.0, 0.36))
        w += alpha * (w_cmd - w)
        v += alpha * (v_cmd - v)
        omega[k], speed[k] = w, v
    return omega, speed


# --------------------------------------------------------------------------------- Jacobians


@pytest.mark.parametrize("dt", [0.01, 0.1])
def test_transition_matrices_match_van_loan_and_the_filters_closed_forms(dt: float) -> None:
    rng = np.random.default_rng(3)
    omega, speed = rng.uniform(-3.0, 3.0, 40), rng.uniform(0.0, 1.0, 40)
    omega[:2] = (0.0, 1e-7)  # the series branches
    q = np.square(GROUND.process_std)
    Phi, Q = transition_matrices(dt, omega, speed, GROUND.process_std)
    for k in range(len(omega)):
        A = jacobian(omega[k], speed[k])
        M = np.zeros((12, 12))
        M[:6, :6], M[:6, 6:], M[6:, 6:] = -A, np.diag(q), A.T
        E = expm(M * dt)
        phi_ref = E[6:, 6:].T
        np.testing.assert_allclose(Phi[k], phi_ref, rtol=0, atol=1e-13)
        np.testing.assert_allclose(Q[k], phi_ref @ E[:6, 6:], rtol=0, atol=1e-12 * np.abs(Q[k]).max())
        phi_filter, q_filter = discretize(dt, omega[k], speed[k], q)
        np.testing.assert_allclose(Phi[k], phi_filter, rtol=0, atol=1e-14)
        np.testing.assert_allclose(Q[k], q_filter, rtol=0, atol=1e-12 * np.abs(Q[k]).max())


def test_phi_is_the_jacobian_of_the_true_flow_in_error_coordinates() -> None:
    """Central finite differences of ξ_{k+1}(ξ_k) under the exact noise-free unicycle flow over dt,
    the truth being the reference state ⊕ ξ_k: equals Φ(ω, v) of the truth."""
    rng = np.random.default_rng(4)

    def step(state: np.ndarray, dt: float) -> np.ndarray:
        x, y, theta, omega, speed, z = state
        dx, dy, dtheta = exp_se2(speed * dt, 0.0, omega * dt)
        c, s = math.cos(theta), math.sin(theta)
        return np.array([x + c * dx - s * dy, y + s * dx + c * dy, theta + dtheta, omega, speed, z])

    def plus(state: np.ndarray, xi: np.ndarray) -> np.ndarray:
        dx, dy, dtheta = exp_se2(*xi[:3])
        c, s = math.cos(state[2]), math.sin(state[2])
        return np.array([state[0] + c * dx - s * dy, state[1] + s * dx + c * dy, state[2] + dtheta,
                         *(state[3:] + xi[3:])])

    def minus(truth: np.ndarray, reference: np.ndarray) -> np.ndarray:
        c, s = math.cos(reference[2]), math.sin(reference[2])
        ex, ey = truth[0] - reference[0], truth[1] - reference[1]
        pose = log_se2(c * ex + s * ey, -s * ex + c * ey, wrap_angle(truth[2] - reference[2]))
        return np.array([*pose, *(truth[3:] - reference[3:])])

    for dt in (0.01, 0.1, 1.0):
        for _ in range(10):
            state = np.array([*rng.uniform(-2, 2, 2), rng.uniform(-math.pi, math.pi), rng.uniform(-1.6, 1.6),
                              rng.uniform(0.0, 0.4), rng.uniform(-1, 1)])
            h = 1e-6
            columns = []
            for e in np.eye(6):
                ahead = minus(step(plus(state, h * e), dt), step(state, dt))
                behind = minus(step(plus(state, -h * e), dt), step(state, dt))
                columns.append((ahead - behind) / (2 * h))
            Phi, _ = transition_matrices(dt, state[3:4], state[4:5], GROUND.process_std)
            np.testing.assert_allclose(np.column_stack(columns), Phi[0], rtol=0, atol=1e-8)


# --------------------------------------------------------------------------------- recursion


def tichavsky_reference(omega: np.ndarray, speed: np.ndarray, fixes: np.ndarray, params: TargetFilterParams,
                        sigma: float) -> np.ndarray:
    """Literal information-form recursion, tick by tick, with the filter's closed-form Φ and Q_d, from the first
    of ``fixes`` (K,) bool: J_{k+1} = D22 − D21 (J_k + D11)⁻¹ D12; D11 = Φᵀ Q⁻¹ Φ, D12 = −Φᵀ Q⁻¹,
    D22 = Q⁻¹ (+ Hᵀ R⁻¹ H at fixes)."""
    K = len(omega)
    start = int(np.argmax(fixes))
    out = np.full(K, np.nan)
    H = np.eye(6)[POSITION]
    info_meas = H.T @ H / sigma**2
    J = np.linalg.inv(initial_covariance(params, sigma))
    out[start] = np.trace(np.linalg.inv(J)[np.ix_(POSITION, POSITION)])
    q = np.square(params.process_std)
    for k in range(start, K - 1):
        Phi, Q = discretize(DT, omega[k], speed[k], q)
        Qi = np.linalg.inv(Q)
        D11, D12 = Phi.T @ Qi @ Phi, -Phi.T @ Qi
        D22 = Qi + (info_meas if fixes[k + 1] else 0.0)
        J = D22 - D12.T @ np.linalg.solve(J + D11, D12)
        out[k + 1] = np.trace(np.linalg.inv(J)[np.ix_(POSITION, POSITION)])
    return out


@pytest.mark.parametrize("period", [1, 7, 10])
def test_recursion_equals_the_information_form_tick_by_tick(period: int) -> None:
    rng = np.random.default_rng(5)
    omega, speed = smooth_motion(rng, 260)
    starts = [0, 3, 300, 3]  # the third never starts; the fourth shares the second's scans
    bound = position_bound(DT, omega, speed, starts, period, GROUND, SIGMA)
    assert np.isnan(bound[:, 2]).all()
    assert np.isnan(bound[:3, 1]).all()
    np.testing.assert_array_equal(bound[:, 3], bound[:, 1])
    for i, start in enumerate(starts[:2]):
        fixes = np.zeros(len(omega), dtype=bool)
        fixes[start::period] = True
        reference = tichavsky_reference(omega, speed, fixes, GROUND, SIGMA)
        np.testing.assert_allclose(bound[start:, i], reference[start:], rtol=1e-7)


def test_noise_free_sensing_gives_a_finite_bound_zero_at_scans() -> None:
    omega, speed = smooth_motion(np.random.default_rng(6), 100)
    bound = position_bound(DT, omega, speed, [0, 7], 10, GROUND, 0.0)
    assert np.allclose(bound[10::10, 0], 0.0, atol=1e-12)
    assert np.allclose(bound[17::10, 1], 0.0, atol=1e-12)
    assert (bound[11:20, 0] > 0).all() and np.isfinite(bound[7:]).all()


def test_straight_line_without_heading_uncertainty_equals_a_textbook_kalman_filter() -> None:
    """ω = 0, heading known: along-track (x, v) is a white-noise-acceleration double integrator with
    position noise, cross-track y and z_g random walks; their Kalman covariances, written by hand."""
    tiny = 1e-9
    params = replace(GROUND, initial_std=(0.05, 0.05, tiny, tiny, 0.2, 0.05),
                     process_std=(0.015, 0.02, tiny, tiny, 0.1, 1e-3))
    K, period = 400, 10
    speed = np.full(K, 0.3)
    bound = position_bound(DT, np.zeros(K), speed, [0], period, params, SIGMA)[:, 0]
    qx, qy, _, _, qv, qz = np.square(params.process_std)
    r = SIGMA**2
    F = np.array([[1.0, DT], [0.0, 1.0]])
    Qa = np.array([[qx * DT + qv * DT**3 / 3, qv * DT**2 / 2], [qv * DT**2 / 2, qv * DT]])
    Pa = np.diag([0.05**2, 0.2**2])
    py, pz = 0.05**2, 0.05**2
    expected = [Pa[0, 0] + py + pz]
    for k in range(1, K):
        Pa = F @ Pa @ F.T + Qa
        py += qy * DT
        pz += qz * DT
        if k % period == 0:
            gain = Pa[:, 0] / (Pa[0, 0] + r)
            Pa = Pa - np.outer(gain, Pa[0])
            py, pz = py * r / (py + r), pz * r / (pz + r)
        expected.append(Pa[0, 0] + py + pz)
    np.testing.assert_allclose(bound, expected, rtol=1e-6)


def kalman_reference(omega: np.ndarray, speed: np.ndarray, fixes: np.ndarray, params: TargetFilterParams,
                     sigma: float) -> np.ndarray:
    """tr P_pos (K,) of a covariance-form Kalman filter in ξ's own order (x, y, θ, ω, v, z_g) along the true
    (ω, v), with the filter's closed-form Φ and Q_d and a Joseph-form update at each of ``fixes`` (K,) bool
    after the first, where it starts from initial_covariance; NaN before it."""
    K = len(omega)
    out = np.full(K, np.nan)
    start = int(np.argmax(fixes))
    H = np.eye(6)[POSITION]
    R = sigma**2 * np.eye(3)
    q = np.square(params.process_std)
    P = initial_covariance(params, sigma)
    out[start] = np.trace(P[np.ix_(POSITION, POSITION)])
    for k in range(start + 1, K):
        Phi, Q = discretize(DT, omega[k - 1], speed[k - 1], q)
        P = Phi @ P @ Phi.T + Q
        if fixes[k]:
            gain = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
            keep = np.eye(6) - gain @ H
            P = keep @ P @ keep.T + gain @ R @ gain.T
        out[k] = np.trace(P[np.ix_(POSITION, POSITION)])
    return out


def test_bound_on_a_dropped_schedule_equals_a_kalman_riccati_recursion_on_it() -> None:
    """Schedules with 30 % of the 10 Hz scans dropped, a 1.5 s burst of drops, irregular fixes (a real
    sensor's) and none at all: each column is the Riccati recursion of a Kalman filter on exactly its fixes
    (and the information form agrees); identical schedules share a result."""
    rng = np.random.default_rng(8)
    K, period = 500, 10
    omega, speed = smooth_motion(rng, K)
    fixes = np.zeros((K, 5), dtype=bool)
    fixes[::period, 0] = rng.random(K // period) >= 0.3
    fixes[0, 0] = True
    fixes[4::period, 1] = True
    fixes[104:254, 1] = False
    fixes[17:, 2] = rng.random(K - 17) < 0.08
    fixes[17, 2] = True
    fixes[:, 4] = fixes[:, 0]
    bound = scheduled_bound(DT, omega, speed, fixes, GROUND, SIGMA)
    assert np.isnan(bound[:, 3]).all()
    np.testing.assert_array_equal(bound[:, 4], bound[:, 0])
    for i in range(3):
        start = int(np.argmax(fixes[:, i]))
        assert np.isnan(bound[:start, i]).all()
        reference = kalman_reference(omega, speed, fixes[:, i], GROUND, SIGMA)
        np.testing.assert_allclose(bound[start:, i], reference[start:], rtol=1e-8)
    information = tichavsky_reference(omega, speed, fixes[:, 2], GROUND, SIGMA)
    np.testing.assert_allclose(bound[17:, 2], information[17:], rtol=1e-7)
    with pytest.raises(ValueError, match="samples"):
        scheduled_bound(DT, omega[:-1], speed[:-1], fixes, GROUND, SIGMA)


def test_known_fixes_are_the_newest_capture_delivered_by_each_sample() -> None:
    """Each sample knows the newest fix (by capture) delivered at or before it; one overtaken in delivery (latency
    jitter) counts as known with the later one; a delivery after the log is never known; without latency the
    known fix is the newest fix at or before the sample."""
    t = np.arange(60) * DT
    stamps = [np.array([0.1, 0.2, 0.3, 0.4]), np.array([0.1, 0.2, 0.3]), np.array([0.05, 0.25])]
    delivered = [np.array([0.15, 0.25, 0.32, 0.6]), np.array([0.3, 0.22, 0.31]), np.array([0.05, 0.25])]
    known = known_fixes(t, stamps, delivered)
    expected = np.full((60, 3), -1)
    expected[15:, 0], expected[25:, 0], expected[32:, 0] = 10, 20, 30  # 0.4 arrives at 0.6 s: after the log
    expected[22:, 1], expected[31:, 1] = 20, 30  # 0.1 (arriving at 0.3 s) is overtaken by 0.2 (at 0.22 s)
    expected[5:, 2], expected[25:, 2] = 5, 25  # delivered at capture
    np.testing.assert_array_equal(known, expected)
    np.testing.assert_array_equal(known[:, 2], _newest(fix_schedule(t, stamps[2:]))[:, 0])
    # A delivery time before its capture (a drifting receive clock): known from the capture on, not earlier.
    early = known_fixes(t, [np.array([0.1, 0.2])], [np.array([0.09, 0.13])])
    assert early[:, 0].tolist() == [-1] * 10 + [10] * 10 + [20] * 40
    with pytest.raises(ValueError, match="4 fix stamps but 3 delivery times"):
        known_fixes(t, stamps[:1], [delivered[0][:3]])


def _newest(fixes: np.ndarray) -> np.ndarray:
    return np.maximum.accumulate(np.where(fixes, np.arange(len(fixes))[:, None], -1), axis=0)


@pytest.mark.parametrize("delay", ["constant", "longer_than_a_scan", "jittered"])
def test_the_bound_under_latency_is_the_recursion_on_the_fixes_known_by_then(delay: str) -> None:
    """With fixes reaching the estimator after their capture, the bound at each sample is that of a Kalman
    filter given exactly the fixes known by then (kalman_reference on that prefix, read there): 5 samples late,
    25 (three fixes in flight at once) or 0–15 at random (reordering deliveries). It is higher than the
    capture-time bound once fixes lag, and with no lag at all it is that bound exactly."""
    rng = np.random.default_rng(12)
    K, period = 400, 10
    omega, speed = smooth_motion(rng, K)
    fixes = np.zeros((K, 3), dtype=bool)
    fixes[::period, 0] = True
    fixes[3::period, 1] = rng.random(len(fixes[3::period, 1])) >= 0.3
    fixes[3, 1] = True
    fixes[:, 2] = fixes[:, 0]  # a duplicate schedule
    lag = {"constant": lambda n: np.full(n, 5), "longer_than_a_scan": lambda n: np.full(n, 25),
           "jittered": lambda n: rng.integers(0, 16, n)}[delay]
    stamps = [np.flatnonzero(fixes[:, i]) * DT for i in range(3)]
    delivered = [s + lag(len(s)) * DT for s in stamps[:2]]
    delivered.append(delivered[0])
    known = known_fixes(np.arange(K) * DT, stamps, delivered)
    bound = scheduled_bound(DT, omega, speed, fixes, GROUND, SIGMA, known)
    plain = scheduled_bound(DT, omega, speed, fixes, GROUND, SIGMA)
    np.testing.assert_array_equal(bound[:, 2], bound[:, 0])
    for i in range(2):
        cache: dict[int, np.ndarray] = {}
        for k in range(K):
            h = int(known[k, i])
            if h < 0:
                assert np.isnan(bound[k, i])
                continue
            if h not in cache:
                prefix = fixes[:, i].copy()
                prefix[h + 1:] = False
                cache[h] = kalman_reference(omega, speed, prefix, GROUND, SIGMA)
            assert bound[k, i] == pytest.approx(cache[h][k], rel=1e-8), (k, h)
        lagging = (known[:, i] >= 0) & (known[:, i] != _newest(fixes[:, i:i + 1])[:, 0])
        assert lagging.any() and (bound[lagging, i] > plain[lagging, i]).all()
    on_time = known_fixes(np.arange(K) * DT, stamps, stamps)
    np.testing.assert_array_equal(scheduled_bound(DT, omega, speed, fixes, GROUND, SIGMA, on_time), plain)


def test_dropping_fixes_never_lowers_the_bound() -> None:
    """Nested schedules (each drops more of the previous one's scans, the first fix kept): the bound is
    higher at every sample, strictly after the first drop; 30 % dropped costs most of the expected √(1/0.7)
    in RMSE once the prior is forgotten."""
    rng = np.random.default_rng(9)
    K, period = 800, 10
    omega, speed = smooth_motion(rng, K)
    kept = np.zeros((K, 4), dtype=bool)
    kept[::period, 0] = True
    for j, drop in enumerate((0.1, 0.3, 0.6), start=1):
        kept[:, j] = kept[:, j - 1] & (rng.random(K) >= drop)
        kept[0, j] = True
    bound = scheduled_bound(DT, omega, speed, kept, GROUND, SIGMA)
    for j in range(1, 4):
        assert (bound[:, j] >= bound[:, j - 1] * (1.0 - 1e-12)).all()
        first_drop = int(np.argmax(kept[:, j - 1] & ~kept[:, j]))
        assert (bound[first_drop:, j] > bound[first_drop:, j - 1]).all()
    window = slice(200, None)
    ratio = math.sqrt(bound[window, 2].mean() / bound[window, 0].mean())
    assert 1.1 < ratio < 1.4, ratio


def test_fix_schedule_takes_each_stamp_to_its_nearest_sample() -> None:
    t: np.ndarray = 1700.0 + 0.01 * np.arange(50)  # a bag's clock
    stamps = [np.array([1700.0, 1700.104, 1699.9952, 1700.4952, 1700.2, 1700.2039]), np.zeros(0)]
    fixes = fix_schedule(t, stamps)
    assert fixes.shape == (50, 2) and not fixes[:, 1].any()
    # 1699.9952 is 0.48 samples before the first; 1700.4952 0.52 after the last (dropped).
    np.testing.assert_array_equal(np.flatnonzero(fixes[:, 0]), [0, 10, 20])


# -------------------------------------------------------------------------------- Monte Carlo


def simulate_model(rng: np.random.Generator, M: int, K: int, params: TargetFilterParams,
                   P0: np.ndarray) -> np.ndarray:
    """M trajectories of the filter's own model at 100 Hz, (M, K, 6) (x, y, θ, ω, v, z): body-frame pose
    noise and random-walk ω, v, z_g, Euler–Maruyama over 10 substeps per tick (pose by the exact SE(2)
    exponential of each substep's twist). Initial states ⊕ N(0, P0) around (0, 0, 0.3, 0.2, 0.3, 0.2)."""
    q = np.square(params.process_std)
    h = DT / 10
    xi0 = rng.multivariate_normal(np.zeros(6), P0, M)
    a, b = _v_terms(xi0[:, 2])
    rho_x, rho_y = a * xi0[:, 0] - b * xi0[:, 1], b * xi0[:, 0] + a * xi0[:, 1]
    c, s = math.cos(0.3), math.sin(0.3)
    state = np.column_stack([c * rho_x - s * rho_y, s * rho_x + c * rho_y, 0.3 + xi0[:, 2],
                             0.2 + xi0[:, 3], 0.3 + xi0[:, 4], 0.2 + xi0[:, 5]])
    out = np.empty((M, K, 6))
    for k in range(K):
        out[:, k] = state
        for _ in range(10):
            n = rng.standard_normal((M, 6)) * np.sqrt(q * h)
            vx = state[:, 4] * h + n[:, 0]
            vy = n[:, 1]
            w = state[:, 3] * h + n[:, 2]
            a, b = _v_terms(w)
            dx, dy = a * vx - b * vy, b * vx + a * vy
            c, s = np.cos(state[:, 2]), np.sin(state[:, 2])
            state[:, 0] += c * dx - s * dy
            state[:, 1] += s * dx + c * dy
            state[:, 2] += w
            state[:, 3:] += n[:, 3:]
    return out


def _v_terms(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(sin w / w, (1 − cos w)/w) of the SE(2) exponential's V, elementwise."""
    return np.sinc(w / np.pi), w * 0.5 * np.sinc(w / (2 * np.pi)) ** 2


def oracle_ekf_errors(truth: np.ndarray, fixes: np.ndarray, params: TargetFilterParams, scheduled: np.ndarray,
                      P0: np.ndarray) -> np.ndarray:
    """Squared 3D position error (M, K) of an EKF on the LIEKF's equations whose Jacobians (Φ, Q) come from
    the true (ω, v), updated with ``fixes`` where ``scheduled`` (M, K) after sample 0; its mean starts at the
    nominal state, its covariance at P0. Vectorised over runs."""
    M, K, _ = truth.shape
    est = np.tile([0.0, 0.0, 0.3, 0.2, 0.3, 0.2], (M, 1))
    P = np.broadcast_to(P0, (M, 6, 6)).copy()
    H = np.eye(6)[POSITION]
    errors = np.empty((M, K))
    for k in range(K):
        runs = np.flatnonzero(scheduled[:, k]) if k else np.zeros(0, dtype=np.intp)
        if runs.size:
            e, Pm = est[runs], P[runs]
            c, s = np.cos(e[:, 2]), np.sin(e[:, 2])
            ex, ey = fixes[runs, k, 0] - e[:, 0], fixes[runs, k, 1] - e[:, 1]
            z = np.column_stack([c * ex + s * ey, -s * ex + c * ey, fixes[runs, k, 2] - e[:, 5]])
            S = Pm[:, POSITION][:, :, POSITION] + SIGMA**2 * np.eye(3)
            gain = Pm @ H.T @ np.linalg.inv(S)
            delta = np.einsum("mij,mj->mi", gain, z)
            P[runs] = Pm - gain @ H @ Pm
            a, b = _v_terms(delta[:, 2])
            dx, dy = a * delta[:, 0] - b * delta[:, 1], b * delta[:, 0] + a * delta[:, 1]
            e[:, 0] += c * dx - s * dy
            e[:, 1] += s * dx + c * dy
            e[:, 2] += delta[:, 2]
            e[:, 3:] += delta[:, 3:]
            est[runs] = e
        errors[:, k] = ((est[:, [0, 1, 5]] - truth[:, k, [0, 1, 5]]) ** 2).sum(axis=1)
        if k < K - 1:
            Phi, Q = transition_matrices(DT, truth[:, k, 3], truth[:, k, 4], params.process_std)
            P = Phi @ P @ Phi.transpose(0, 2, 1) + Q
            w = est[:, 3] * DT
            a, b = _v_terms(w)
            c, s = np.cos(est[:, 2]), np.sin(est[:, 2])
            dx, dy = a * est[:, 4] * DT, b * est[:, 4] * DT
            est[:, 0] += c * dx - s * dy
            est[:, 1] += s * dx + c * dy
            est[:, 2] += w
    return errors


def test_monte_carlo_oracle_ekf_attains_the_bound_and_the_filter_stays_above_it() -> None:
    """Trajectories drawn from the filter's own model: an EKF linearized at the truth has an MSE equal
    to the bound averaged over the trajectories (within Monte Carlo error), and the real LIEKF (which
    knows neither truth nor prior mean) an MSE at or above it."""
    rng = np.random.default_rng(7)
    params = replace(GROUND, process_std=(0.015, 0.015, 0.1, 0.9, 0.05, 1e-3), zupt_enabled=False)
    M, K, period = 300, 600, 10
    oracle_params = replace(params, initial_std=(0.05, 0.05, 0.1, 0.3, 0.1, 0.05))
    P0 = initial_covariance(oracle_params, SIGMA)
    truth = simulate_model(rng, M, K, params, P0)
    fixes = truth[:, :, [0, 1, 5]] + rng.normal(0.0, SIGMA, (M, K, 3))
    bound = np.empty((M, K))
    for m in range(M):
        bound[m] = position_bound(DT, truth[m, :, 3], truth[m, :, 4], [0], period, oracle_params, SIGMA)[:, 0]
    every_scan = np.zeros((M, K), dtype=bool)
    every_scan[:, ::period] = True
    mse = oracle_ekf_errors(truth, fixes, params, every_scan, P0)
    window = slice(100, K)  # after the prior has been forgotten
    ratio = mse[:, window].mean() / bound[:, window].mean()
    assert 0.93 < ratio < 1.08, ratio  # measured 1.03
    per_second = mse[:, window].reshape(M, -1, 100).mean(axis=(0, 2)) / bound[:, window].reshape(M, -1, 100).mean(
        axis=(0, 2))
    assert (per_second > 0.85).all() and (per_second < 1.2).all(), per_second
    # The real filter, from its first fix (held, heading unknown), against the bound of its own start.
    filter_bound = np.empty((M, K))
    liekf_mse = np.empty((M, K))
    for m in range(M):
        filter_bound[m] = position_bound(DT, truth[m, :, 3], truth[m, :, 4], [0], period, params, SIGMA)[:, 0]
        liekf = TargetLIEKF(params)
        for k in range(K):
            liekf.predict(k * DT)
            if k % period == 0:
                liekf.update(k * DT, fixes[m, k], SIGMA**2 * np.eye(3))
            e = liekf.estimate()
            liekf_mse[m, k] = ((e.position - truth[m, k, [0, 1, 5]]) ** 2).sum()
    assert liekf_mse[:, window].mean() / filter_bound[:, window].mean() > 0.97  # measured 1.08


def test_monte_carlo_oracle_ekf_attains_the_scheduled_bound_under_dropout() -> None:
    """Trajectories of the filter's own model, each with its own 30 % of the scans dropped: the oracle EKF
    updated at the surviving fixes has (to within its linearization at the estimate) the MSE of the bound
    on that schedule, which the every-scan bound understates by ~1.3× in RMSE."""
    rng = np.random.default_rng(10)
    params = replace(GROUND, process_std=(0.015, 0.015, 0.1, 0.9, 0.05, 1e-3), zupt_enabled=False,
                     initial_std=(0.05, 0.05, 0.1, 0.3, 0.1, 0.05))
    M, K, period = 300, 600, 10
    P0 = initial_covariance(params, SIGMA)
    truth = simulate_model(rng, M, K, params, P0)
    fixes = truth[:, :, [0, 1, 5]] + rng.normal(0.0, SIGMA, (M, K, 3))
    every_scan = np.zeros((M, K), dtype=bool)
    every_scan[:, ::period] = True
    kept = every_scan & (rng.random((M, K)) >= 0.3)
    kept[:, 0] = True
    bound = np.empty((M, K))
    full = np.empty((M, K))
    for m in range(M):
        both = scheduled_bound(DT, truth[m, :, 3], truth[m, :, 4], np.column_stack([kept[m], every_scan[m]]),
                               params, SIGMA)
        bound[m], full[m] = both[:, 0], both[:, 1]
    mse = oracle_ekf_errors(truth, fixes, params, kept, P0)
    window = slice(100, K)
    ratio = mse[:, window].mean() / bound[:, window].mean()
    # Measured 1.08 (1.04–1.08 over seeds, 1.01–1.06 without drops, ±0.02 Monte Carlo): the oracle still
    # rotates its innovations by its estimated heading, which the sparser fixes leave less certain.
    assert 0.95 < ratio < 1.12, ratio
    loss = math.sqrt(bound[:, window].mean() / full[:, window].mean())
    assert 1.2 < loss < 1.4, loss


# ------------------------------------------------------------------------------------ per run


SHORT = {"duration_s": 22.0, "intruder.attack_start_s": 6.0, "intruder.start_distance_m": 4.2}  # Phase 2 from ~12 s
Scans = dict[str, tuple[list[float], list[float], list[float]]]


def _recorded_run(name: str, seed: int) -> tuple[RunLog, Scenario, Scans]:
    """A short run, and what each Defender's scans delivered as the world handed them out (per Defender:
    the capture stamps of all its scans, of those with a Target 1 point, of those with a Target 2 point)."""
    from target_protection.sim.runner import run

    scenario = load_scenario(name, SHORT)
    seen: Scans = {}

    def on_tick(world: World, brains: object, commands: object) -> None:
        for defender in world.active_defenders():
            every, ground, intruder = seen.setdefault(defender, ([], [], []))
            for scan in world.scans(defender):
                every.append(scan.stamp)
                if scan.target_ground is not None:
                    ground.append(scan.stamp)
                if scan.intruder is not None:
                    intruder.append(scan.stamp)

    return run(scenario, seed, on_tick=on_tick).log, scenario, seen


@pytest.fixture(scope="module")
def paper_run() -> tuple[RunLog, Scenario, Scans]:
    return _recorded_run("paper", 3)


@pytest.fixture(scope="module")
def dropout_run() -> tuple[RunLog, Scenario, Scans]:
    return _recorded_run("dropout", 1003)


def _phase1_rows(log: RunLog) -> np.ndarray:
    return np.asarray(log.phase == PHASE_CODE[Phase.PHASE1])


def test_the_runner_records_the_scans_that_delivered_each_target(dropout_run: tuple[RunLog, Scenario, Scans]
                                                                ) -> None:
    """Under 30 % dropout: each Defender's fix stamps are exactly its delivered points' capture stamps, on
    its 10 Hz scan grid, ~70 % of its scans; Target 2's only while it exists."""
    log, _, seen = dropout_run
    appeared = log.t[np.argmax(np.isfinite(log.intruder_position[:, 0]))]
    for i, name in enumerate(log.defenders):
        every, ground, intruder = (np.array(stamps) for stamps in seen[name])
        np.testing.assert_array_equal(log.ground_fix_stamps[i], ground)
        np.testing.assert_array_equal(log.intruder_fix_stamps[i], intruder)
        np.testing.assert_allclose(np.diff(every), 0.1, atol=1e-9)
        assert np.isin(ground, every).all() and np.isin(intruder, every).all()
        assert 0.6 < len(ground) / len(every) < 0.8, len(ground) / len(every)
        present = every[every >= appeared]
        assert len(intruder) and intruder[0] >= appeared
        assert 0.5 < len(intruder) / len(present) < 0.9


def test_run_pcrb_updates_only_at_the_scans_that_delivered(dropout_run: tuple[RunLog, Scenario, Scans]) -> None:
    """The Phase 1 bound of a dropout run is the Kalman Riccati recursion on each Defender's own surviving
    Target 1 fixes, averaged over its PHASE1 samples, and the Phase 2 bound that of Target 2 on its surviving
    Target 2 fixes; with every scan counted instead it is lower, in both phases."""
    from target_protection.analysis.metrics import compute_metrics

    log, scenario, seen = dropout_run
    metrics = compute_metrics(log)
    doc = run_pcrb(log, scenario, metrics)
    rows = _phase1_rows(log)
    params = scenario.defender.target_ground
    for i, name in enumerate(log.defenders):
        fixes = np.zeros(len(log.t), dtype=bool)
        fixes[np.rint(log.ground_fix_stamps[i] / DT).astype(int)] = True
        reference = kalman_reference(log.ground_yaw_rate, log.ground_speed, fixes, params, SIGMA)
        expected = math.sqrt(float(np.mean(reference[rows[:, i]])))
        assert doc["phase1"]["bound_rmse_m"][name] == pytest.approx(expected, rel=1e-8)
        measured = metrics["phases"]["phase1"]["target_rmse_m"][name]
        assert doc["phase1"]["efficiency"][name] == pytest.approx(measured / expected, rel=1e-8)
    # Phase 2: Target 2's bound along its own unicycle motion (heading = horizontal velocity direction), with
    # the aerial profile, on each Defender's surviving Target 2 fixes, from Target 2's appearance.
    present = np.flatnonzero(np.isfinite(log.intruder_position[:, 0]))
    velocity = log.intruder_velocity[present, :2]
    speed = np.hypot(velocity[:, 0], velocity[:, 1])
    moves = speed > 0.0
    assert 0 < np.argmax(moves) < 100  # Target 2 appears at rest, then moves
    held = np.maximum.accumulate(np.where(moves, np.arange(len(speed)), -1))  # the heading held at rest
    held[held < 0] = np.argmax(moves)  # before it first moves: the direction it sets off in
    yaw_rate = np.gradient(np.unwrap(np.arctan2(velocity[held, 1], velocity[held, 0])), DT)
    phase2 = np.asarray(log.phase == PHASE_CODE[Phase.PHASE2])
    for i, name in enumerate(log.defenders):
        fixes = np.zeros(len(log.t), dtype=bool)
        fixes[np.rint(log.intruder_fix_stamps[i] / DT).astype(int)] = True
        reference = kalman_reference(yaw_rate, speed, fixes[present], scenario.defender.target_aerial, SIGMA)
        rows2 = np.flatnonzero(phase2[:, i]) - present[0]
        assert rows2.size > 500
        expected = math.sqrt(float(np.mean(reference[rows2])))
        assert doc["phase2"]["bound_rmse_m"][name] == pytest.approx(expected, rel=1e-8)
        measured = metrics["phases"]["phase2"]["target_rmse_m"][name]
        assert doc["phase2"]["efficiency"][name] == pytest.approx(measured / expected, rel=1e-8)
    every = [np.array(seen[name][0]) for name in log.defenders]
    full = run_pcrb(replace(log, ground_fix_stamps=every, intruder_fix_stamps=every, ground_fix_delivered=every,
                            intruder_fix_delivered=every), scenario, metrics)  # no latency: delivered at capture
    for key in ("phase1", "phase2"):
        for name in log.defenders:
            dropped, kept = doc[key]["bound_rmse_m"][name], full[key]["bound_rmse_m"][name]
            assert dropped is not None and kept is not None
            assert dropped > 1.05 * kept, (key, name, dropped, kept)


def test_a_latency_run_is_bounded_with_the_fixes_delivered_by_each_sample() -> None:
    """Scans delivered 50 ms after capture: the runner records when, and the bound at a sample uses the fixes
    delivered by then, higher in both phases than one crediting each fix at its capture (the same log with
    delivery at capture)."""
    from target_protection.analysis.metrics import compute_metrics

    log, scenario, _ = _recorded_run("latency", 4)
    for stamps, delivered in zip(log.ground_fix_stamps, log.ground_fix_delivered, strict=True):
        np.testing.assert_allclose(delivered - stamps, 0.05, atol=1e-9)
    metrics = compute_metrics(log)
    doc = run_pcrb(log, scenario, metrics)
    at_capture = run_pcrb(replace(log, ground_fix_delivered=log.ground_fix_stamps,
                                  intruder_fix_delivered=log.intruder_fix_stamps), scenario, metrics)
    for key in ("phase1", "phase2"):
        for name in log.defenders:
            assert doc[key]["bound_rmse_m"][name] > 1.05 * at_capture[key]["bound_rmse_m"][name], (key, name)


def test_a_clean_run_counts_every_scan(paper_run: tuple[RunLog, Scenario, Scans]) -> None:
    """Without losses every scan delivers Target 1 (and Target 2 once it exists): the bound is the every-scan
    one, from each Defender's first scan."""
    from target_protection.analysis.metrics import compute_metrics

    log, scenario, seen = paper_run
    doc = run_pcrb(log, scenario, compute_metrics(log))
    rows = _phase1_rows(log)
    appeared = log.t[np.argmax(np.isfinite(log.intruder_position[:, 0]))]
    for i, name in enumerate(log.defenders):
        every = np.array(seen[name][0])
        np.testing.assert_array_equal(log.ground_fix_stamps[i], every)
        assert len(log.intruder_fix_stamps[i])
        np.testing.assert_array_equal(log.intruder_fix_stamps[i], every[every >= appeared])
        first = round(every[0] / DT)
        bound = position_bound(DT, log.ground_yaw_rate, log.ground_speed, [first], 10, scenario.defender.target_ground,
                               SIGMA)[:, 0]
        assert doc["phase1"]["bound_rmse_m"][name] == pytest.approx(math.sqrt(np.mean(bound[rows[:, i]])), rel=1e-12)


def test_run_pcrb_on_a_short_run(paper_run: tuple[RunLog, Scenario, Scans]) -> None:
    from target_protection.analysis.metrics import compute_metrics

    log, scenario, _ = paper_run
    metrics = compute_metrics(log)
    doc = run_pcrb(log, scenario, metrics)
    assert doc["measurement_std_m"] == SIGMA
    for name in log.defenders:
        bound = doc["phase1"]["bound_rmse_m"][name]
        # Between the fix's own σ√3 and what 10 Hz fixes of a moving target with this model allow.
        assert 0.01 < bound < SIGMA * math.sqrt(3)
        measured = metrics["phases"]["phase1"]["target_rmse_m"][name]
        assert doc["phase1"]["efficiency"][name] == pytest.approx(measured / bound)
    # The moving efficiency: RMSE over bound, each over the Defender's PHASE1 samples where Target 1 moves
    # (a clean run: the every-scan bound, as test_a_clean_run_counts_every_scan shows).
    rows = _phase1_rows(log)
    moving = log.ground_speed >= MOVING_SPEED
    assert 0.2 < moving[rows.any(axis=1)].mean() < 0.95  # both kinds of samples
    error = log.est_ground[..., :3] - world_to_odom(log.odom_from_world, log.ground_position[:, None, :])
    for i, name in enumerate(log.defenders):
        mse = position_bound(DT, log.ground_yaw_rate, log.ground_speed, [round(log.ground_fix_stamps[i][0] / DT)],
                             10, scenario.defender.target_ground, SIGMA)[:, 0]
        samples = rows[:, i] & moving & np.isfinite(error[:, i, 0])
        expected = math.sqrt(np.square(error[samples, i]).sum(axis=1).mean() / mse[samples].mean())
        assert doc["phase1"]["moving_efficiency"][name] == pytest.approx(expected, rel=1e-9)
        assert doc["phase1"]["moving_efficiency"][name] != pytest.approx(doc["phase1"]["efficiency"][name], rel=1e-3)
    for name in log.defenders:  # every Defender reached Phase 2, and it has a bound there
        assert metrics["phases"]["phase2"]["target_rmse_m"][name] is not None
        assert doc["phase2"]["bound_rmse_m"][name] is not None
    summary = summarize_pcrb([doc, doc])
    mean_bound = float(np.mean(list(doc["phase1"]["bound_rmse_m"].values())))
    assert summary["phase1"]["bound_rmse_m"]["mean"] == pytest.approx(mean_bound)
    assert summary["phase1"]["bound_rmse_m"]["runs"] == 2
