"""Posterior Cramér–Rao bound (analysis.pcrb) against independent references and Monte Carlo ground truth."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from reference import jacobian
from scipy.linalg import expm

from target_protection.analysis.pcrb import (
    initial_covariance,
    position_bound,
    run_pcrb,
    summarize_pcrb,
    transition_matrices,
)
from target_protection.core.liekf import TargetLIEKF, discretize
from target_protection.core.params import TargetFilterParams
from target_protection.core.se2 import exp_se2, log_se2, wrap_angle
from target_protection.sim.scenario import load_scenario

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


def tichavsky_reference(omega: np.ndarray, speed: np.ndarray, start: int, period: int, params: TargetFilterParams,
                        sigma: float) -> np.ndarray:
    """Literal information-form recursion, tick by tick, with the filter's closed-form Φ and Q_d:
    J_{k+1} = D22 − D21 (J_k + D11)⁻¹ D12; D11 = Φᵀ Q⁻¹ Φ, D12 = −Φᵀ Q⁻¹, D22 = Q⁻¹ (+ Hᵀ R⁻¹ H at scans)."""
    K = len(omega)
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
        D22 = Qi + (info_meas if (k + 1 - start) % period == 0 else 0.0)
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
        reference = tichavsky_reference(omega, speed, start, period, GROUND, SIGMA)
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


def oracle_ekf_errors(truth: np.ndarray, fixes: np.ndarray, params: TargetFilterParams, period: int,
                      P0: np.ndarray) -> np.ndarray:
    """Squared 3D position error (M, K) of an EKF on the LIEKF's equations whose Jacobians (Φ, Q) come from
    the true (ω, v); its mean starts at the nominal state, its covariance at P0. Vectorised over runs."""
    M, K, _ = truth.shape
    est = np.tile([0.0, 0.0, 0.3, 0.2, 0.3, 0.2], (M, 1))
    P = np.broadcast_to(P0, (M, 6, 6)).copy()
    H = np.eye(6)[POSITION]
    errors = np.empty((M, K))
    for k in range(K):
        if k and k % period == 0:
            c, s = np.cos(est[:, 2]), np.sin(est[:, 2])
            ex, ey = fixes[:, k, 0] - est[:, 0], fixes[:, k, 1] - est[:, 1]
            z = np.column_stack([c * ex + s * ey, -s * ex + c * ey, fixes[:, k, 2] - est[:, 5]])
            S = P[:, POSITION][:, :, POSITION] + SIGMA**2 * np.eye(3)
            gain = P @ H.T @ np.linalg.inv(S)
            delta = np.einsum("mij,mj->mi", gain, z)
            P = P - gain @ H @ P
            a, b = _v_terms(delta[:, 2])
            dx, dy = a * delta[:, 0] - b * delta[:, 1], b * delta[:, 0] + a * delta[:, 1]
            est[:, 0] += c * dx - s * dy
            est[:, 1] += s * dx + c * dy
            est[:, 2] += delta[:, 2]
            est[:, 3:] += delta[:, 3:]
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
    mse = oracle_ekf_errors(truth, fixes, params, period, P0)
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


# ------------------------------------------------------------------------------------ per run


def test_run_pcrb_on_a_short_run() -> None:
    from target_protection.analysis.metrics import compute_metrics
    from target_protection.sim.runner import run

    scenario = load_scenario("paper", {"duration_s": 12.0, "intruder.attack_start_s": 8.0})
    log = run(scenario, 3).log
    metrics = compute_metrics(log)
    doc = run_pcrb(log, scenario, metrics)
    assert doc["measurement_std_m"] == SIGMA
    for name in log.defenders:
        bound = doc["phase1"]["bound_rmse_m"][name]
        # Between the fix's own σ√3 and what 10 Hz fixes of a moving target with this model allow.
        assert 0.01 < bound < SIGMA * math.sqrt(3)
        measured = metrics["phases"]["phase1"]["target_rmse_m"][name]
        assert doc["phase1"]["efficiency"][name] == pytest.approx(measured / bound)
        assert 0.5 < doc["phase1"]["moving_efficiency"][name] < 2.0
    phase2 = doc["phase2"]
    reached = {name: metrics["phases"]["phase2"]["target_rmse_m"][name] is not None for name in log.defenders}
    for name in log.defenders:
        assert (phase2["bound_rmse_m"][name] is not None) == reached[name]
    summary = summarize_pcrb([doc, doc])
    mean_bound = float(np.mean(list(doc["phase1"]["bound_rmse_m"].values())))
    assert summary["phase1"]["bound_rmse_m"]["mean"] == pytest.approx(mean_bound)
    assert summary["phase1"]["bound_rmse_m"]["runs"] == 2
