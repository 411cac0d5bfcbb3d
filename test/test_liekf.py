"""Target LIEKF (SPEC §3) against finite differences, dense references and Monte Carlo ground truth."""

from __future__ import annotations

import itertools
import math
from copy import deepcopy
from dataclasses import replace

import numpy as np
import pytest
from reference import jacobian
from scipy.linalg import expm
from scipy.stats import chi2

from target_protection.core import fix_fits
from target_protection.core import liekf as liekf_module
from target_protection.core.liekf import TargetLIEKF, UpdateResult, discretize, error_state, nees
from target_protection.core.params import DefenderParams, TargetFilterParams
from target_protection.core.se2 import exp_se2, wrap_angle
from target_protection.core.types import TargetEstimate

SIGMA = 0.02  # m per axis, SPEC §7
# The ground profile's defaults were tuned on seeds >= 1000; the tests below use seeds 2000+.
PARAMS = TargetFilterParams()
N_ISO = SIGMA**2 * np.eye(3)


# ------------------------------------------------------------------------------------ helpers


def van_loan(A: np.ndarray, q: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    M = np.zeros((12, 12))
    M[:6, :6], M[:6, 6:], M[6:, 6:] = -A, np.diag(q), A.T
    E = expm(M * dt)
    Phi = E[6:, 6:].T
    return Phi, Phi @ E[:6, 6:]


def hat(vx: float, vy: float, omega: float) -> np.ndarray:
    return np.array([[0.0, -omega, vx], [omega, 0.0, vy], [0.0, 0.0, 0.0]])


def pose_matrix(x: float, y: float, theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def make_estimate(x: float, y: float, theta: float, omega: float, speed: float, z: float,
                  P: np.ndarray | None = None) -> TargetEstimate:
    return TargetEstimate(0.0, np.array([x, y, z]), theta, omega, speed, np.eye(6) if P is None else P)


def perturb(state: tuple[float, ...], xi: np.ndarray) -> tuple[float, ...]:
    """Truth = estimate ⊕ ξ: X = X̂ exp(ξ_pose^), the rest additive."""
    x, y, theta, omega, speed, z = state
    dx, dy, dtheta = exp_se2(*xi[:3])
    c, s = math.cos(theta), math.sin(theta)
    return (x + c * dx - s * dy, y + s * dx + c * dy, theta + dtheta, omega + xi[3], speed + xi[4], z + xi[5])


def flow(state: tuple[float, ...], dt: float) -> tuple[float, ...]:
    """Exact constant-velocity unicycle motion over dt (the model's noise-free dynamics)."""
    x, y, theta, omega, speed, z = state
    dx, dy, dtheta = exp_se2(speed * dt, 0.0, omega * dt)
    c, s = math.cos(theta), math.sin(theta)
    return (x + c * dx - s * dy, y + s * dx + c * dy, theta + dtheta, omega, speed, z)


def unicycle_truth(rng: np.random.Generator, duration: float, rotate_in_place: bool = True,
                   dt: float = 0.01) -> np.ndarray:
    """SPEC §7 Target 1: (t, x, y, θ, ω, v, z) at 100 Hz.

    Commands held U(1, 4) s; with probability 0.8 drive at v ~ U(0.05, 0.36) m/s, ω ~ U(−1.6, 1.6)
    rad/s, else stop (v = 0; half of the stops rotate in place at ω ~ U(−0.8, 0.8)); first-order
    smoothing τ = 0.3 s of (v, ω); exact integration over 4 substeps per tick; marker at z = 0.2 m.
    """
    n = round(duration / dt) + 1
    out = np.zeros((n, 7))
    x = y = 0.0
    theta = float(rng.uniform(-math.pi, math.pi))
    omega = speed = 0.0
    v_cmd = w_cmd = 0.0
    left = 0.0
    h = dt / 4
    alpha = 1.0 - math.exp(-h / 0.3)
    for k in range(n):
        out[k] = (k * dt, x, y, theta, omega, speed, 0.2)
        if left <= 0.0:
            if rng.random() < 0.2:
                v_cmd = 0.0
                w_cmd = float(rng.uniform(-0.8, 0.8)) if rotate_in_place and rng.random() < 0.5 else 0.0
            else:
                v_cmd, w_cmd = float(rng.uniform(0.05, 0.36)), float(rng.uniform(-1.6, 1.6))
            left = float(rng.uniform(1.0, 4.0))
        left -= dt
        for _ in range(4):
            speed += alpha * (v_cmd - speed)
            omega += alpha * (w_cmd - omega)
            mid = theta + 0.5 * omega * h
            x += speed * h * math.cos(mid)
            y += speed * h * math.sin(mid)
            theta += omega * h
        theta = wrap_angle(theta)
    return out


def scripted_truth(segments: list[tuple[float, float, float]], theta0: float = 0.4, dt: float = 0.01) -> np.ndarray:
    """Truth from (duration s, v command m/s, ω command rad/s) segments, smoothed like SPEC §7."""
    rows = []
    x = y = omega = speed = 0.0
    theta, t = theta0, 0.0
    alpha = 1.0 - math.exp(-dt / 0.3)
    for duration, v_cmd, w_cmd in segments:
        for _ in range(round(duration / dt)):
            rows.append((t, x, y, theta, omega, speed, 0.2))
            speed += alpha * (v_cmd - speed)
            omega += alpha * (w_cmd - omega)
            dx, dy, dtheta = exp_se2(speed * dt, 0.0, omega * dt)
            c, s = math.cos(theta), math.sin(theta)
            x, y, theta, t = x + c * dx - s * dy, y + s * dx + c * dy, wrap_angle(theta + dtheta), t + dt
    return np.array(rows)


def run_filter(truth: np.ndarray, rng: np.random.Generator, params: TargetFilterParams = PARAMS,
               every: int = 10) -> tuple[TargetLIEKF, list[tuple[int, TargetEstimate, UpdateResult]]]:
    """Predict at every truth tick (100 Hz), update every ``every`` ticks with σ = 2 cm fixes."""
    liekf = TargetLIEKF(params)
    log = []
    for k, row in enumerate(truth):
        liekf.predict(row[0])
        if k % every == 0:
            result = liekf.update(row[0], row[[1, 2, 6]] + rng.normal(0.0, SIGMA, 3), N_ISO)
            log.append((k, liekf.estimate(), result))
    return liekf, log


def moving_filter(seed: int = 11) -> tuple[TargetLIEKF, np.ndarray]:
    """A filter tracking a target that has been driving a gentle arc for 4 s (not held)."""
    truth = scripted_truth([(4.0, 0.25, 0.4)])
    liekf, _ = run_filter(truth, np.random.default_rng(seed))
    assert not liekf.estimate().stopped
    return liekf, truth[-1]


def assert_same_estimate(a: TargetEstimate, b: TargetEstimate, tol: float = 1e-12) -> None:
    np.testing.assert_allclose(a.position, b.position, rtol=0, atol=tol)
    assert abs(wrap_angle(a.heading - b.heading)) <= tol
    assert a.yaw_rate == pytest.approx(b.yaw_rate, abs=tol)
    assert a.speed == pytest.approx(b.speed, abs=tol)
    np.testing.assert_allclose(a.covariance, b.covariance, rtol=0, atol=tol * max(1.0, np.abs(a.covariance).max()))
    assert a.stopped == b.stopped


# ---------------------------------------------------------------------------------- the maths


def test_jacobian_matches_finite_differences_of_the_true_error_dynamics() -> None:
    """dξ/dt of ξ = log(X̂⁻¹X) etc. (truth and estimate both flowing) equals A ξ for small ξ."""
    rng = np.random.default_rng(1)
    for _ in range(50):
        estimate_state = (*rng.uniform(-3, 3, 2), rng.uniform(-math.pi, math.pi), rng.uniform(-1.6, 1.6),
                          rng.uniform(0.0, 0.4), rng.uniform(-1, 1))
        xi = rng.normal(0.0, 1e-5, 6)
        truth_state = perturb(estimate_state, xi)
        h = 1e-5
        derivative = []
        for sign in (1.0, -1.0):
            e = make_estimate(*flow(estimate_state, sign * h))
            derivative.append(error_state(e, *flow(truth_state, sign * h)))
        d_xi = (derivative[0] - derivative[1]) / (2 * h)
        A = jacobian(estimate_state[3], estimate_state[4])
        # Second-order terms are O(|ξ|²) = 1e-10 against A ξ ~ 1e-5.
        np.testing.assert_allclose(d_xi, A @ xi, rtol=0, atol=2e-9)
        # The paper's sign convention (ξ = estimate − truth, same A) would not match.
        assert np.abs(d_xi - A @ (-xi)).max() > 1e-6


def test_measurement_jacobian_matches_finite_differences_of_the_innovation() -> None:
    """z = [R̂ᵀ(y_xy − p̂); y_z − ẑ] of a noise-free fix of truth = estimate ⊕ ξ has dz/dξ = rows (0,1,5) of I₆."""
    rng = np.random.default_rng(2)
    for _ in range(20):
        state = (*rng.uniform(-3, 3, 2), rng.uniform(-math.pi, math.pi), *rng.uniform(-1, 1, 3))
        c, s = math.cos(state[2]), math.sin(state[2])

        def innovation(xi: np.ndarray, state: tuple[float, ...] = state, c: float = c, s: float = s) -> np.ndarray:
            tx, ty, _, _, _, tz = perturb(state, xi)
            ex, ey = tx - state[0], ty - state[1]
            return np.array([c * ex + s * ey, -s * ex + c * ey, tz - state[5]])

        h = 1e-6
        H = np.column_stack([(innovation(h * e) - innovation(-h * e)) / (2 * h) for e in np.eye(6)])
        np.testing.assert_allclose(H, np.eye(6)[[0, 1, 5]], atol=1e-9)


@pytest.mark.parametrize("coupled", [True, False])
def test_discretize_matches_expm_and_van_loan(coupled: bool) -> None:
    rng = np.random.default_rng(3)
    cases = [(0.01, 0.0, 0.0), (0.01, 1e-9, 0.3), (0.01, 1.6, 0.36), (0.1, -1.6, 0.2), (0.5, 3.0, 0.1),
             (1.0, 1.999, 0.2), (1.0, 2.001, 0.2), (2.0, -1.6, 0.3), (1e-6, 0.5, 0.1), (0.2, 40.0, 1.0)]
    cases += [(float(10 ** rng.uniform(-4, 0.3)), float(rng.uniform(-3, 3)), float(rng.uniform(0, 0.5)))
              for _ in range(40)]
    for dt, omega, speed in cases:
        q = rng.uniform(0.005, 0.5, 6) ** 2
        Phi, Qd = discretize(dt, omega, speed, q, coupled)
        A = jacobian(omega, speed)
        if not coupled:
            A[0, 4] = 0.0
        _, Q_ref = van_loan(A, q, dt)
        np.testing.assert_allclose(Phi, expm(A * dt), rtol=0, atol=1e-13)
        np.testing.assert_allclose(Qd, Q_ref, rtol=0, atol=1e-13 * np.abs(Q_ref).max())
        np.testing.assert_array_equal(Qd, Qd.T)


def test_predict_matches_dense_reference() -> None:
    """Mean by expm of the body twist, covariance Φ P Φᵀ + Q_d from expm/Van Loan."""
    liekf, _ = moving_filter()
    before = liekf.estimate()
    dt = 0.037
    liekf.predict(liekf.time + dt)
    after = liekf.estimate()
    X = pose_matrix(before.position[0], before.position[1], before.heading) @ expm(
        hat(before.speed * dt, 0.0, before.yaw_rate * dt))
    Phi, Q = van_loan(jacobian(before.yaw_rate, before.speed), np.square(PARAMS.process_std), dt)
    np.testing.assert_allclose(after.position[:2], X[:2, 2], atol=1e-13)
    assert after.heading == pytest.approx(math.atan2(X[1, 0], X[0, 0]), abs=1e-13)
    assert (after.yaw_rate, after.speed, after.position[2]) == (before.yaw_rate, before.speed, before.position[2])
    np.testing.assert_allclose(after.covariance, Phi @ before.covariance @ Phi.T + Q, atol=1e-15)
    liekf.predict(liekf.time - 0.05)  # earlier than the state: a no-op
    assert_same_estimate(liekf.estimate(), after, tol=0.0)



@pytest.mark.parametrize("coupled", [True, False])
def test_one_step_over_an_interval_equals_the_composed_ticks(coupled: bool) -> None:
    """What the lazy covariance rests on (A constant between updates): Φ(nΔt) = Φ(Δt)ⁿ, and one step
    Φ(nΔt) P₀ Φ(nΔt)ᵀ + Q_d(nΔt) equals n composed Δt steps, to 1e-12 (n up to 50 ticks)."""
    rng = np.random.default_rng(21)
    for _ in range(25):
        dt, n = 0.01, int(rng.integers(2, 51))
        # speed 0 half of the time: the held model's Jacobian
        omega, speed = float(rng.uniform(-2.5, 2.5)), float(rng.uniform(0.0, 0.5)) * int(rng.integers(0, 2))
        q = rng.uniform(0.005, 0.5, 6) ** 2
        L = rng.normal(size=(6, 6))
        P0 = 0.01 * (L @ L.T) + 1e-4 * np.eye(6)
        Phi, Qd = discretize(dt, omega, speed, q, coupled)
        P, Phi_n = P0.copy(), np.eye(6)
        for _ in range(n):
            P = Phi @ P @ Phi.T + Qd
            Phi_n = Phi @ Phi_n
        Phi_total, Q_total = discretize(n * dt, omega, speed, q, coupled)
        np.testing.assert_allclose(Phi_total, Phi_n, rtol=0, atol=1e-12)
        np.testing.assert_allclose(Phi_total @ P0 @ Phi_total.T + Q_total, P, rtol=0, atol=1e-12 * np.abs(P).max())


def test_reading_the_covariance_never_changes_the_filter() -> None:
    """A filter whose covariance is read at every tick (a node publishing it) and one read only after
    its updates stay the same filter bit for bit, through stops (held model), restarts and late
    measurements (the lazy propagation always starts from the last written covariance; one step over
    an interval equals composed ticks mathematically: test above)."""
    rng = np.random.default_rng(22)
    truth = unicycle_truth(rng, 40.0)
    eager, lazy = TargetLIEKF(PARAMS), TargetLIEKF(PARAMS)
    fixes = {k: truth[k, [1, 2, 6]] + rng.normal(0.0, SIGMA, 3) for k in range(0, len(truth), 10)}
    delays = {k: int(rng.integers(0, 30)) if rng.random() < 0.3 else 0 for k in fixes}  # up to 0.3 s late
    arrivals: dict[int, list[int]] = {}
    for k, delay in delays.items():
        arrivals.setdefault(k + delay, []).append(k)
    held = late = 0
    for k, row in enumerate(truth):
        for liekf in (eager, lazy):
            liekf.predict(row[0])
        eager.estimate()
        for captured in arrivals.get(k, []):
            results = [liekf.update(truth[captured, 0], fixes[captured], N_ISO) for liekf in (eager, lazy)]
            assert results[0].accepted == results[1].accepted
            assert results[0].nis == results[1].nis or (math.isnan(results[0].nis) and math.isnan(results[1].nis))
            assert_same_estimate(lazy.estimate(), eager.estimate(), tol=0.0)
            held += lazy.estimate().stopped
            late += captured < k
        # The mean-only view between updates (the lazy filter's covariance is not touched here).
        mean, reference = lazy.mean(), eager.estimate()
        assert mean.stamp == reference.stamp and mean.stopped == reference.stopped
        np.testing.assert_allclose(mean.position, reference.position, rtol=0, atol=0)
        np.testing.assert_allclose((mean.heading, mean.yaw_rate, mean.speed),
                                   (reference.heading, reference.yaw_rate, reference.speed), rtol=0, atol=0)
        np.testing.assert_allclose(mean.velocity_xy, reference.velocity_xy, rtol=0, atol=0)
    assert held > 10 and late > 50  # the run exercises the held model and the re-application of history
    assert eager.counters.counts == lazy.counters.counts
    lazy.predict(lazy.time + 0.37)
    eager.predict(eager.time + 0.37)
    assert_same_estimate(lazy.estimate(), eager.estimate(), tol=0.0)  # a read between updates
    mean, estimate = lazy.mean(), lazy.estimate()
    np.testing.assert_array_equal(mean.position, estimate.position)
    assert (mean.stamp, mean.heading, mean.yaw_rate, mean.speed, mean.stopped) == (
        estimate.stamp, estimate.heading, estimate.yaw_rate, estimate.speed, estimate.stopped)
    np.testing.assert_array_equal(mean.velocity_xy, estimate.velocity_xy)


def test_update_matches_dense_reference() -> None:
    """Joseph-form update with S = H P Hᵀ + T N Tᵀ and X̂ ← X̂ exp(δ^), all with dense matrices."""
    liekf, _ = moving_filter()
    before = liekf.estimate()
    rng = np.random.default_rng(4)
    L = rng.normal(size=(3, 3))
    N = 0.02**2 * (L @ L.T + 0.5 * np.eye(3))  # anisotropic, correlated
    y = before.position + np.array([0.015, -0.01, 0.008])
    result = liekf.update(liekf.time, y, N)
    after = liekf.estimate()
    assert result.accepted and result.reason is None and not result.reinitialized

    theta = before.heading
    c, s = math.cos(theta), math.sin(theta)
    T = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    z = T @ (y - before.position)
    H = np.eye(6)[[0, 1, 5]]
    P = before.covariance
    S = H @ P @ H.T + T @ N @ T.T
    K = P @ H.T @ np.linalg.inv(S)
    delta = K @ z
    IKH = np.eye(6) - K @ H
    P_ref = IKH @ P @ IKH.T + K @ T @ N @ T.T @ K.T
    X = pose_matrix(before.position[0], before.position[1], theta) @ expm(hat(*delta[:3]))
    assert result.nis == pytest.approx(float(z @ np.linalg.solve(S, z)), rel=1e-12)
    np.testing.assert_allclose(after.position, [X[0, 2], X[1, 2], before.position[2] + delta[5]], atol=1e-14)
    assert after.heading == pytest.approx(math.atan2(X[1, 0], X[0, 0]), abs=1e-14)
    assert after.yaw_rate == pytest.approx(before.yaw_rate + delta[3], abs=1e-14)
    assert after.speed == pytest.approx(max(0.0, before.speed + delta[4]), abs=1e-14)
    np.testing.assert_allclose(after.covariance, P_ref, atol=1e-16)
    assert np.linalg.eigvalsh(after.covariance).min() > 0.0


def test_error_state_and_nees() -> None:
    rng = np.random.default_rng(5)
    L = rng.normal(size=(6, 6))
    P = L @ L.T + np.eye(6)
    state = (1.0, -2.0, 3.0, 0.3, 0.2, 0.1)
    estimate = make_estimate(*state, P=P)
    np.testing.assert_allclose(error_state(estimate, *state), np.zeros(6), atol=1e-15)
    xi = np.array([0.3, -0.2, 2.5, 0.1, -0.05, 0.02])
    np.testing.assert_allclose(error_state(estimate, *perturb(state, xi)), xi, atol=1e-12)
    assert nees(estimate, *perturb(state, xi)) == pytest.approx(float(xi @ np.linalg.solve(P, xi)), rel=1e-10)


# ---------------------------------------------------------------------------- behaviour


def test_first_fix_starts_a_held_track_with_unknown_heading() -> None:
    liekf = TargetLIEKF(PARAMS)
    assert not liekf.initialized
    N = np.diag([0.03**2, 0.02**2, 0.1**2])
    result = liekf.update(3.0, np.array([1.0, 2.0, 0.3]), N)
    assert result == UpdateResult(True, result.nis, None, True) and math.isnan(result.nis)
    e = liekf.estimate()
    assert liekf.initialized and liekf.time == 3.0 and e.stopped
    np.testing.assert_array_equal(e.position, [1.0, 2.0, 0.3])
    assert e.speed == 0.0 and e.yaw_rate == 0.0
    assert e.covariance[2, 2] == pytest.approx(PARAMS.initial_std[2] ** 2)
    assert e.covariance[5, 5] >= max(N[2, 2], PARAMS.initial_std[5] ** 2)
    assert e.covariance[0, 0] >= N[0, 0] and e.covariance[1, 1] >= N[1, 1]
    np.testing.assert_array_equal(e.velocity_xy, [0.0, 0.0])


@pytest.mark.parametrize("heading", [2.0, -2.9, 0.1])
def test_heading_comes_from_the_first_displacement(heading: float) -> None:
    """From rest, whatever its heading (even opposite the θ̂ = 0 a lone fix starts with, which a
    v̂ ≥ 0 filter could never turn around), the track leaves the hold on motion with the right heading
    (within 1.2 s of the start: the held position, whose noise covers a start, follows it a little)."""
    truth = scripted_truth([(0.5, 0.0, 0.0), (3.5, 0.2, 0.0)], theta0=heading)
    for seed in range(5):
        liekf, log = run_filter(truth, np.random.default_rng(100 + seed))
        first = next(i for i, (_, e, _) in enumerate(log) if not e.stopped)
        assert first * 0.1 < 0.5 + 1.2
        for _, e, _ in log[first:]:
            assert abs(wrap_angle(e.heading - heading)) < 3.0 * math.sqrt(e.covariance[2, 2])
            assert e.speed >= 0.0
        e = liekf.estimate()
        assert abs(wrap_angle(e.heading - heading)) < math.radians(30.0)
        assert e.speed == pytest.approx(0.2, abs=0.06)


def stop_and_go(rotation: float) -> np.ndarray:
    """6 s driving an arc, a 10 s stop (turning in place at ``rotation`` rad/s), 6 s driving."""
    return scripted_truth([(6.0, 0.25, 0.3), (10.0, 0.0, rotation), (6.0, 0.25, -0.2)])


def assert_reacquired(truth: np.ndarray, log: list[tuple[int, TargetEstimate, UpdateResult]], go: int) -> None:
    """Within 3 s of driving again the heading error falls below 10°, and stays within 3σ after."""
    after = [(k, e) for k, e, _ in log if k >= go]
    first = next(k for k, e in after if not e.stopped and abs(wrap_angle(e.heading - truth[k, 3])) < math.radians(10))
    assert first - go < 300
    for k, e in after:
        if k >= first:
            assert abs(wrap_angle(e.heading - truth[k, 3])) < 3.0 * math.sqrt(e.covariance[2, 2])


@pytest.mark.parametrize("pin", [0.01, PARAMS.zupt_yaw_rate_std])
def test_zupt_through_a_10_s_stop(pin: float) -> None:
    """ZUPT holds the track through a 10 s stop and the held model bounds the heading variance.

    While held, nothing but the heading noise, the yaw-rate prior (the pin at entry) and the start
    hazard's yaw-rate noise q_ω,s reach θ (the held Jacobian has v̂ = 0: fixes carry no heading), so
    from a held state (var θ₀, cov c₀, var ω₀) it grows by at most 2 c₀ t + var ω₀ t² + q_θ t +
    q_ω,s t³/3, the information-free propagation; without ZUPT it grows through the yaw-rate random
    walk (> 0.7 rad by the end, SPEC §3 says ~2 rad with its settings). The heading is back within
    10° within 3 s of driving again.
    """
    params = replace(PARAMS, zupt_yaw_rate_std=pin)
    truth = stop_and_go(0.0)
    stop_start, go_start = 600, 1600
    q_theta, q_start = params.process_std[2] ** 2, params.zupt_start_yaw_rate_std**2
    for seed in range(8):
        _, log = run_filter(truth, np.random.default_rng(200 + seed), params)
        settled = [(k, e) for k, e, _ in log if stop_start + 150 <= k < go_start]  # v has decayed
        assert np.mean([e.stopped for _, e in settled]) >= 0.9
        assert all(not e.velocity_xy.any() for _, e in settled if e.stopped)
        # Over every run of consecutive held updates (a rare false exit ends one), the heading
        # variance grows at most as the held model allows.
        run: list[tuple[int, TargetEstimate]] = []
        longest = 0.0
        for k, e in settled:
            run = [*run, (k, e)] if e.stopped else []
            if len(run) > 1:
                (k0, e0), (k1, e1) = run[0], run[-1]
                t = (k1 - k0) * 0.01
                longest = max(longest, t)
                var0, c0, w0 = e0.covariance[2, 2], e0.covariance[2, 3], e0.covariance[3, 3]
                bound = var0 + 2 * c0 * t + w0 * t * t + q_theta * t + q_start * t**3 / 3
                assert e1.covariance[2, 2] <= bound + 1e-12
        assert longest > 3.0
        assert_reacquired(truth, log, go_start)
    _, log = run_filter(truth, np.random.default_rng(200), replace(params, zupt_enabled=False))
    assert math.sqrt(next(e for k, e, _ in log if k >= go_start - 10).covariance[2, 2]) > 0.7


@pytest.mark.parametrize("pin", [0.01, PARAMS.zupt_yaw_rate_std])
def test_heading_is_reacquired_after_turning_in_place(pin: float) -> None:
    """A stop that turns in place by 2.4 rad (unobservable while stopped): re-acquired on driving off."""
    params = replace(PARAMS, zupt_yaw_rate_std=pin)
    truth = scripted_truth([(6.0, 0.25, 0.3), (4.0, 0.0, 0.6), (6.0, 0.25, 0.0)])
    for seed in range(8):
        _, log = run_filter(truth, np.random.default_rng(300 + seed), params)
        assert_reacquired(truth, log, 1000)


def test_a_slow_tight_drive_is_not_held() -> None:
    """A target driving on at 0.08 m/s in a tight turn (SPEC §7 drive commands go down to 0.05 m/s) is
    not judged stopped: v̂ (σ ≈ 0.05 m/s) dips below zupt_enter_speed, but the fixes of the entry
    window fit a significant velocity. On v̂ alone (before) it was held at 38 % of its updates."""
    truth = scripted_truth([(2.0, 0.25, 0.0), (8.0, 0.08, 1.0)])
    held = []
    for seed in range(10):
        _, log = run_filter(truth, np.random.default_rng(400 + seed))
        held += [e.stopped for k, e, _ in log if k >= 400]
    assert np.mean(held) < 0.1


def test_a_start_from_a_stop_is_covered_by_the_held_covariance() -> None:
    """Monte Carlo (M = 40) over the 1.5 s after a stopped target drives off: the start hazard in the
    held model keeps the per-instant average NEES under the χ²(6M)/M 99.9 % bound at every update,
    while the track is still held and after. Without it (v decoupled and ω constant while held) the
    average reached 45 about 0.5 s after the start."""
    truth = scripted_truth([(3.0, 0.25, 0.3), (3.0, 0.0, 0.0), (3.0, 0.2, 0.0)])
    go, runs = 600, 40
    values = []
    for seed in range(runs):
        _, log = run_filter(truth, np.random.default_rng(500 + seed))
        values.append([nees(e, *truth[k, 1:]) for k, e, _ in log if go <= k < go + 150])
    average = np.mean(values, axis=0)
    assert average.max() <= chi2.ppf(0.999, 6 * runs) / runs


def test_a_start_before_the_heading_is_known_is_covered_with_zupt_unresolved_lateral() -> None:
    """Monte Carlo (M = 40): a target standing still from its first fix (heading never resolved) drives
    off after 3 s. With the lateral start noise at its uniform-heading limit (zupt_unresolved_lateral)
    the per-instant average NEES over the 1.5 s after the start stays, on average over that window,
    within the χ²(6M)/M 99.9 % bound (peak ≈ 11 at the exit, 0.6 s after the start). Without it (the
    default) the held position narrows to σ ≈ 4 mm: window average ≈ 13, peak ≈ 44 (5.3 and 11 with it)."""
    params = replace(PARAMS, zupt_unresolved_lateral=True)
    truth = scripted_truth([(3.0, 0.0, 0.0), (3.0, 0.2, 0.0)])
    go, runs = 300, 40
    values = []
    for seed in range(runs):
        _, log = run_filter(truth, np.random.default_rng(700 + seed), params)
        assert log[go // 10 - 1][1].stopped  # still held at the start
        values.append([nees(e, *truth[k, 1:]) for k, e, _ in log if go <= k < go + 150])
    average = np.mean(values, axis=0)
    assert average.mean() <= chi2.ppf(0.999, 6 * runs) / runs
    assert average.max() <= 15.0


def test_the_heading_at_hold_entry_is_not_overconfident() -> None:
    """Monte Carlo (M = 40) of a drive ending in a SPEC §7 stop that turns in place at U(−0.8, 0.8) rad/s:
    over the first second of the hold the per-instant average of the heading's ξ_θ²/P_θ stays under the
    χ²(M)/M 99.9 % bound. The entry window's motionless fixes inform the moving model's heading only
    through a v̂ of noise size; without zupt_entry_heading_std the average was 2.7–3.2."""
    runs, values = 40, []
    for seed in range(runs):
        rng = np.random.default_rng(800 + seed)
        rotation = float(rng.uniform(-0.8, 0.8))
        truth = scripted_truth([(4.0, 0.25, float(rng.uniform(-1.0, 1.0))), (4.0, 0.0, rotation)],
                               theta0=float(rng.uniform(-3.0, 3.0)))
        _, log = run_filter(truth, rng)
        entry = next(i for i, (k, e, _) in enumerate(log) if k > 400 and e.stopped)
        values.append([error_state(e, *truth[k, 1:])[2] ** 2 / e.covariance[2, 2] for k, e, _ in log[entry:entry + 10]])
    average = np.mean(values, axis=0)
    assert average.max() <= chi2.ppf(0.999, runs) / runs
    assert average.min() >= chi2.ppf(0.001, runs) / runs


def ghost(rng: np.random.Generator, point: np.ndarray) -> np.ndarray:
    """A report 1–2 m from ``point`` in a uniformly random direction (SPEC §7 outliers, spoofed ghosts):
    3D for a (3,) point, horizontal for a (2,) one."""
    direction = rng.standard_normal(len(point))
    return point + direction * (rng.uniform(1.0, 2.0) / np.linalg.norm(direction))


@pytest.mark.parametrize("hostile", [False, True])
def test_delayed_measurements_give_the_in_order_result(hostile: bool) -> None:
    """Out-of-order delivery within max_lag (stamps kept) ends in the in-order estimate to 1e-9 — also
    with 15 % outliers and a 1 m jump of the target at 15 s (gated runs, a lost-track restart and
    robust hold exits are all rolled back and re-applied)."""
    rng = np.random.default_rng(6)
    truth = unicycle_truth(rng, 30.0)
    fixes = [(row[0], row[[1, 2, 6]] + rng.normal(0.0, SIGMA, 3)) for row in truth[::10]]
    if hostile:
        fixes = [(stamp, y + np.array([1.0, 0.0, 0.0]) if stamp >= 15.0 else y) for stamp, y in fixes]
        fixes = [(stamp, ghost(rng, y) if rng.random() < 0.15 else y) for stamp, y in fixes]
    delays = rng.uniform(0.0, 0.45, len(fixes))  # < max_lag_s = 0.5
    in_order, late = TargetLIEKF(PARAMS), TargetLIEKF(PARAMS)
    arrivals = sorted(((stamp + delay, stamp, y) for (stamp, y), delay in zip(fixes, delays, strict=True)),
                      key=lambda item: item[0])
    out_of_order = sum(1 for a, b in itertools.pairwise(arrivals) if b[1] < a[1])
    assert out_of_order > 20
    pending = iter(arrivals)
    upcoming = next(pending, None)
    fix_iter = iter(fixes)
    next_fix = next(fix_iter, None)
    t = 0.0
    held_in_order = 0
    for k in range(int(31.0 / 0.01)):
        t = k * 0.01
        in_order.predict(t)
        late.predict(t)
        while next_fix is not None and next_fix[0] <= t + 1e-12:
            in_order.update(next_fix[0], next_fix[1], N_ISO)
            held_in_order += in_order.estimate().stopped
            next_fix = next(fix_iter, None)
        while upcoming is not None and upcoming[0] <= t + 1e-12:
            assert late.update(upcoming[1], upcoming[2], N_ISO).reason != "too_old"
            upcoming = next(pending, None)
    assert held_in_order > 10  # the sequence exercises ZUPT entries and exits
    assert late.counters.counts.get("too_old", 0) == 0
    if hostile:
        assert in_order.counters["gated"] > 20 and in_order.counters["reinitialized"] >= 1
    assert in_order.time == late.time == t
    assert_same_estimate(late.estimate(), in_order.estimate(), tol=1e-9)


def test_the_mean_at_a_past_stamp_is_the_mean_the_filter_had_then() -> None:
    """mean_at(s) of a filter that has run on is the mean of a copy stopped at s: to the bit at an update's
    stamp (its posterior) and at the current time (mean()), to rounding between updates (one prediction
    step from the last posterior against the copy's tick-by-tick ones); None before the start, beyond the
    history (max_lag_s), after the current time and without a track."""
    rng = np.random.default_rng(11)
    truth = unicycle_truth(rng, 6.0)
    fixes = [(row[0], row[[1, 2, 6]] + rng.normal(0.0, SIGMA, 3)) for row in truth[10::10]]
    running = TargetLIEKF(PARAMS)
    assert running.mean_at(0.0) is None
    stopped_at: dict[float, TargetLIEKF] = {}
    fix_iter = iter(fixes)
    next_fix = next(fix_iter, None)
    for k in range(1, 601):
        t = k * 0.01
        running.predict(t)
        if next_fix is not None and next_fix[0] <= t + 1e-12:
            running.update(next_fix[0], next_fix[1], N_ISO)
            next_fix = next(fix_iter, None)
        stopped_at[t] = deepcopy(running)
    now = running.time
    assert running.mean_at(now) is running.mean()
    for ago, exact in ((0.1, True), (0.3, True), (0.13, False), (0.47, False)):  # updates are 0.1 s apart
        stamp = min(stopped_at, key=lambda t: abs(t - (now - ago)))
        past, expected = running.mean_at(stamp), stopped_at[stamp].mean()
        assert past is not None and (past.stamp, past.stopped) == (expected.stamp, expected.stopped)
        got = (*past.position, past.heading, past.yaw_rate, past.speed)
        want = (*expected.position, expected.heading, expected.yaw_rate, expected.speed)
        assert got == want if exact else got == pytest.approx(want, abs=1e-12)
    assert running.mean_at(now - 0.5 * PARAMS.max_lag_s) is not None
    assert running.mean_at(now - 2.0 * PARAMS.max_lag_s) is None  # before the history kept
    assert running.mean_at(now + 0.01) is None
    assert running.mean_at(math.nan) is None
    first = TargetLIEKF(PARAMS)
    first.update(1.0, fixes[0][1], N_ISO)
    assert first.mean_at(0.99) is None and first.mean_at(1.0) is first.mean()


def test_refused_measurements_are_counted_and_leave_the_state_untouched() -> None:
    liekf, row = moving_filter()
    before = liekf.estimate()
    y = row[[1, 2, 6]]
    now = liekf.time
    asymmetric = np.array([[1e-4, 5e-5, 0], [0, 1e-4, 0], [0, 0, 1e-4]])
    bad_N = [np.full((3, 3), np.nan), np.diag([1e-4, -1e-4, 1e-4]), asymmetric]
    cases = [
        (now - PARAMS.max_lag_s - 0.01, y, N_ISO, "too_old"),
        (now + PARAMS.future_tolerance_s + 0.01, y, N_ISO, "future"),
        (now, np.array([np.nan, 0.0, 0.0]), N_ISO, "non_finite"),
        (now, np.array([np.inf, 0.0, 0.0]), N_ISO, "non_finite"),
        (math.nan, y, N_ISO, "non_finite"),
        (now, y, bad_N[0], "non_finite"),
        (now, y, bad_N[1], "bad_covariance"),
        (now, y, bad_N[2], "bad_covariance"),
    ]
    for stamp, yy, N, reason in cases:
        result = liekf.update(stamp, yy, N)
        assert result.accepted is False and result.reason == reason and not result.reinitialized
        assert_same_estimate(liekf.estimate(), before, tol=0.0)
        assert liekf.time == now
    counts = liekf.counters.counts
    assert (counts["too_old"], counts["future"], counts["non_finite"], counts["bad_covariance"]) == (1, 1, 4, 2)
    with pytest.raises(ValueError):
        liekf.update(now, np.zeros(2), N_ISO)


def test_outlier_is_gated_and_a_run_of_them_restarts_the_track() -> None:
    liekf, _ = moving_filter()
    before = liekf.estimate()
    gate = chi2.ppf(PARAMS.gate_probability, 3)
    jump = before.position + np.array([1.0, 0.0, 0.0])
    result = liekf.update(liekf.time, jump, N_ISO)
    assert result.reason == "gated" and not result.accepted and result.nis > gate
    assert_same_estimate(liekf.estimate(), before, tol=0.0)
    for i in range(1, PARAMS.lost_after_rejections):
        liekf.predict(liekf.time + 0.1)
        result = liekf.update(liekf.time, jump, N_ISO)
        if i < PARAMS.lost_after_rejections - 1:
            assert result.reason == "gated"
    assert result.accepted and result.reinitialized
    e = liekf.estimate()
    np.testing.assert_array_equal(e.position, jump)
    assert e.stopped
    assert liekf.counters["gated"] == PARAMS.lost_after_rejections - 1 and liekf.counters["reinitialized"] == 1


def test_outlier_during_a_stop_is_gated_and_rarely_ends_the_hold() -> None:
    """A lone 1 m outlier while held is gated; the motion test clips it, so holds end after it
    hardly more often than after a normal fix (the test's own false-alarm rate), and the track
    stays on the target either way."""
    truth = scripted_truth([(4.0, 0.25, 0.3), (6.0, 0.0, 0.0)])
    exits = {True: 0, False: 0}
    trials = 0
    for seed in range(40):
        rng = np.random.default_rng(400 + seed)
        held, _ = run_filter(truth, rng)
        if not held.estimate().stopped:  # a false exit just now (the test's 5 % false alarms)
            continue
        trials += 1
        target = truth[-1, [1, 2, 6]]
        direction = rng.uniform(-math.pi, math.pi)
        noise = rng.normal(0.0, SIGMA, (4, 3))
        for with_outlier in (True, False):
            liekf = deepcopy(held)
            liekf.predict(liekf.time + 0.1)
            first = target + (np.array([math.cos(direction), math.sin(direction), 0.0]) if with_outlier else noise[0])
            result = liekf.update(liekf.time, first, N_ISO)
            assert (result.reason == "gated") == with_outlier
            ended = False
            for row in noise[1:]:
                liekf.predict(liekf.time + 0.1)
                liekf.update(liekf.time, target + row, N_ISO)
                ended = ended or not liekf.estimate().stopped
            exits[with_outlier] += ended
            assert np.linalg.norm(liekf.estimate().position - target) < 0.05
            assert liekf.counters["reinitialized"] == 0
    assert trials >= 30 and exits[True] <= exits[False] + 4


def line_fixes(rng: np.random.Generator, n: int, speed: float) -> list[tuple[float, float, float, float]]:
    """n fixes (t, x, y, σ²) at 10 Hz, ~20 % of the slots dropped, of a point moving at ``speed`` m/s in a
    random direction, with σ = 2 cm noise."""
    heading = rng.uniform(-math.pi, math.pi)
    stamps = np.sort(rng.choice(np.arange(round(1.25 * n)), n, replace=False)) * 0.1 + 10.0
    start = rng.uniform(-2.0, 2.0, 2)
    return [(float(t), float(start[0] + speed * math.cos(heading) * (t - 10.0) + rng.normal(0.0, SIGMA)),
             float(start[1] + speed * math.sin(heading) * (t - 10.0) + rng.normal(0.0, SIGMA)), SIGMA**2)
            for t in stamps]


@pytest.mark.parametrize("ghosts", [0, 1, 2, 3, 4, 5])
def test_line_fit_rests_on_exactly_the_true_fixes(ghosts: int) -> None:
    """Up to 5 of 9 fixes (more than half) teleported 1–2 m, at random places in the window (the newest
    too): the fit uses exactly the true fixes, and equals their least-squares line (numpy reference)."""
    rng = np.random.default_rng(700 + ghosts)
    for _ in range(25):
        true = line_fixes(rng, 9, rng.uniform(0.0, 0.36))
        fixes = list(true)
        for k in rng.choice(9, ghosts, replace=False):
            t, x, y, var = fixes[k]
            gx, gy = ghost(rng, np.array([x, y]))
            fixes[k] = (t, float(gx), float(gy), var)
        fit = fix_fits.line_fit(tuple(fixes), fixes[0][0], PARAMS.max_speed)
        assert fit is not None
        ux, uy, var_u, px, py, _, used = fit
        kept = [f for f in fixes if f in true]
        assert used == kept
        t = np.array([f[0] for f in kept])
        (vx, x0), (vy, y0) = np.polyfit(t, [f[1] for f in kept], 1), np.polyfit(t, [f[2] for f in kept], 1)
        t_end = fixes[-1][0]
        assert (ux, uy) == (pytest.approx(vx, abs=1e-9), pytest.approx(vy, abs=1e-9))
        assert (px, py) == (pytest.approx(x0 + vx * t_end, abs=1e-9), pytest.approx(y0 + vy * t_end, abs=1e-9))
        assert var_u == pytest.approx(SIGMA**2 / float(((t - t.mean()) ** 2).sum()), rel=1e-9)


def test_line_fit_needs_four_consistent_fixes_and_a_plausible_speed() -> None:
    rng = np.random.default_rng(710)
    for _ in range(20):
        fixes = line_fixes(rng, 9, 0.2)
        for k in range(6):  # 3 true fixes left: too few to tell the line from the ghosts
            t, x, y, var = fixes[k]
            gx, gy = ghost(rng, np.array([x, y]))
            fixes[k] = (t, float(gx), float(gy), var)
        assert fix_fits.line_fit(tuple(fixes), fixes[0][0], PARAMS.max_speed) is None
        fast = line_fixes(rng, 6, 1.3)  # consistent, but faster than any Target 1
        assert fix_fits.line_fit(tuple(fast), fast[0][0], PARAMS.max_speed) is None
        fit = fix_fits.line_fit(tuple(fast), fast[0][0], 2.0)
        assert fit is not None and math.hypot(fit[0], fit[1]) == pytest.approx(1.3, abs=0.15)


def test_a_hold_left_among_outliers_restarts_at_the_true_speed() -> None:
    """A 4 s stop, then 0.25 m/s straight on; two of the first eight fixes after the start are 1–2 m
    outliers (before, two bad fixes in the exit window restarted the track at 1.5–17 m/s): the track
    leaves the hold within 1.2 s with a speed near the truth, stays on the target, never re-initializes."""
    truth = scripted_truth([(4.0, 0.25, 0.3), (4.0, 0.0, 0.0), (4.0, 0.25, 0.0)])
    go = 800
    for seed in range(12):
        rng = np.random.default_rng(720 + seed)
        bad = {go + 10 * int(k) for k in rng.choice(8, 2, replace=False)}
        liekf = TargetLIEKF(PARAMS)
        exit_tick = None
        for k, row in enumerate(truth):
            liekf.predict(row[0])
            if k % 10:
                continue
            y = row[[1, 2, 6]] + rng.normal(0.0, SIGMA, 3)
            liekf.update(row[0], ghost(rng, row[[1, 2, 6]]) if k in bad else y, N_ISO)
            e = liekf.estimate()
            if k > go and exit_tick is None and not e.stopped:
                exit_tick = k
                assert e.speed == pytest.approx(truth[k, 5], abs=0.2)
            if k > go + 150:
                assert not e.stopped and np.linalg.norm(e.position - row[[1, 2, 6]]) < 0.06
        assert exit_tick is not None and exit_tick - go <= 120
        assert liekf.counters["reinitialized"] == 0 and liekf.counters["gated"] >= 2


def test_a_teleporting_ghost_stream_never_restarts_the_track() -> None:
    """Every report replaced for 2 s by a ghost 1–2 m from the target at a fresh place each time: all
    gated, no restart (the track coasts on its prediction); once true fixes return the track is on
    the target, at worst after a restart on three of them (when it coasted beyond their gate)."""
    truth = scripted_truth([(9.0, 0.25, 0.4)])
    restarts = 0
    for seed in range(6):
        rng = np.random.default_rng(730 + seed)
        liekf = TargetLIEKF(PARAMS)
        for k, row in enumerate(truth):
            liekf.predict(row[0])
            if k % 10:
                continue
            point = row[[1, 2, 6]]
            spoofed = 400 <= k < 600
            result = liekf.update(row[0], ghost(rng, point) if spoofed else point + rng.normal(0.0, SIGMA, 3), N_ISO)
            if spoofed:
                assert result.reason == "gated"
            if result.reinitialized and k > 0:
                assert 600 <= k <= 600 + 10 * PARAMS.lost_after_rejections
                restarts += 1
        assert liekf.counters["gated"] >= 20
        assert np.linalg.norm(liekf.estimate().position - truth[-1, [1, 2, 6]]) < 0.05
    assert restarts <= 3


def test_a_lost_track_restarts_on_the_targets_own_fixes_among_ghosts() -> None:
    """The target's reports jump 1 m (the track is truly lost) while every other report is a ghost: the
    track restarts once, on the target's own fixes (three that agree, ghosts skipped), within 1 s."""
    truth = scripted_truth([(8.0, 0.2, 0.3)])
    jump = np.array([0.0, 1.0, 0.0])
    for seed in range(8):
        rng = np.random.default_rng(740 + seed)
        liekf = TargetLIEKF(PARAMS)
        restarted = None
        for k, row in enumerate(truth):
            liekf.predict(row[0])
            if k % 10:
                continue
            point = row[[1, 2, 6]] + (jump if k >= 400 else 0.0)
            spoofed = k >= 400 and (k // 10) % 2 == 0
            result = liekf.update(row[0], ghost(rng, point) if spoofed else point + rng.normal(0.0, SIGMA, 3), N_ISO)
            if result.reinitialized and k > 0:
                assert restarted is None and not spoofed
                restarted = k
        assert restarted is not None and restarted - 400 <= 100
        assert liekf.counters["reinitialized"] == 1
        assert np.linalg.norm(liekf.estimate().position - (truth[-1, [1, 2, 6]] + jump)) < 0.05


def test_consistent_chain_agrees_pairwise_and_skips_ghosts() -> None:
    """The chain holds the newest fix and agreeing earlier ones only (checked against the distance rule
    written out here); with the newest a ghost there is none; a target at the speed bound agrees."""
    gate = chi2.ppf(liekf_module.REINIT_CONSISTENCY_PROBABILITY, 3)
    var = SIGMA**2

    def agree(a: tuple[float, ...], b: tuple[float, ...]) -> bool:
        gap = float(np.linalg.norm(np.subtract(a[1:4], b[1:4]))) - PARAMS.max_speed * abs(a[0] - b[0])
        return gap <= 0.0 or gap * gap <= gate * (a[4] + b[4])

    rng = np.random.default_rng(750)
    for _ in range(200):
        velocity = rng.normal(0.0, 0.2, 3)
        fixes = []
        for k in range(8):
            t = 0.1 * k
            point = velocity * t + rng.normal(0.0, SIGMA, 3)
            if rng.random() < 0.5 and k < 7:
                point = ghost(rng, point)
            fixes.append((t, *point.tolist(), var))
        chain = fix_fits.consistent_chain(tuple(fixes), 3, PARAMS.max_speed, gate)
        if chain is not None:
            assert chain[-1] == fixes[-1] and len(chain) == 3
            assert all(agree(a, b) for a, b in itertools.combinations(chain, 2))
            assert [f[0] for f in chain] == sorted(f[0] for f in chain)
        true = [f for f in fixes if np.linalg.norm(np.subtract(f[1:4], velocity * f[0])) < 0.2]
        if len(true) >= 3:  # the newest is true: three of the target's own fixes always make a chain
            assert chain is not None and all(f in true for f in chain)
        newest_ghost = (*ghost(rng, velocity * 0.8)[:3].tolist(),)
        assert fix_fits.consistent_chain((*fixes, (0.8, *newest_ghost, var)), 3, PARAMS.max_speed, gate) is None
    at_limit = tuple((0.2 * k, PARAMS.max_speed * 0.2 * k, 0.0, 0.0, var) for k in range(3))
    assert fix_fits.consistent_chain(at_limit, 3, PARAMS.max_speed, gate) == list(at_limit)
    too_fast = tuple((0.2 * k, 1.5 * PARAMS.max_speed * 0.2 * k, 0.0, 0.0, var) for k in range(3))
    assert fix_fits.consistent_chain(too_fast, 3, PARAMS.max_speed, gate) is None


def test_frame_invariance() -> None:
    """The same fixes in an odom frame yawed by ψ and shifted: estimates map by that transform, the
    body-frame covariance is equal (once the heading is resolved; before, it is in the odom axes)."""
    rng = np.random.default_rng(8)
    truth = unicycle_truth(rng, 30.0)
    psi = 2.3
    shift = np.array([4.0, -7.0, 1.5])
    c, s = math.cos(psi), math.sin(psi)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    G = np.eye(6)
    G[:2, :2] = R[:2, :2]
    a, b = TargetLIEKF(PARAMS), TargetLIEKF(PARAMS)
    resolved = False
    checked = 0
    for k, row in enumerate(truth):
        a.predict(row[0])
        b.predict(row[0])
        if k % 10:
            continue
        yaw = rng.uniform(-math.pi, math.pi)  # the Defender's attitude: N = R_i N_r R_iᵀ
        Ri = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
        N_a = Ri @ np.diag([0.02, 0.03, 0.015]) ** 2 @ Ri.T
        y_a = row[[1, 2, 6]] + rng.multivariate_normal(np.zeros(3), N_a)
        ra = a.update(row[0], y_a, N_a)
        rb = b.update(row[0], R @ y_a + shift, R @ N_a @ R.T)
        assert ra.accepted == rb.accepted and ra.nis == pytest.approx(rb.nis, rel=1e-9, nan_ok=True)
        ea, eb = a.estimate(), b.estimate()
        resolved = resolved or not ea.stopped
        np.testing.assert_allclose(eb.position, R @ ea.position + shift, atol=1e-9)
        assert (eb.stopped, eb.speed) == (ea.stopped, pytest.approx(ea.speed, abs=1e-9))
        assert eb.yaw_rate == pytest.approx(ea.yaw_rate, abs=1e-9)
        if resolved:
            assert abs(wrap_angle(eb.heading - ea.heading - psi)) < 1e-9
            np.testing.assert_allclose(eb.covariance, ea.covariance, rtol=0, atol=1e-9 * np.abs(ea.covariance).max())
            checked += 1
        else:
            np.testing.assert_allclose(eb.covariance, G @ ea.covariance @ G.T, rtol=0,
                                       atol=1e-9 * np.abs(ea.covariance).max())
    assert checked > 250 and a.counters["reinitialized"] == 0


def test_aerial_profile_never_holds_once_moving() -> None:
    """zupt_enabled False (Target 2): only the initial hold, left on motion, never re-entered."""
    params = DefenderParams().target_aerial
    truth = scripted_truth([(3.0, 0.25, 0.5), (3.0, 0.0, 0.0), (3.0, 0.2, 0.0)])
    _, log = run_filter(truth, np.random.default_rng(9), params)
    first_moving = next(i for i, (_, e, _) in enumerate(log) if not e.stopped)
    assert first_moving < 15
    assert not any(e.stopped for _, e, _ in log[first_moving:])


# ----------------------------------------------------------------------- Monte Carlo consistency

MC_RUNS = 20
MC_DURATION_S = 40.0


@pytest.fixture(scope="module")
def monte_carlo() -> dict[str, float]:
    """M = 20 runs (seeds 2000–2019, not used for tuning) of the SPEC §7 Target 1 profile.

    Per-instant averages of NEES (6 dof) and NIS (3 dof) over the runs at each 10 Hz update, from
    the first fix (no transient excluded, as SPEC §9's metric) and after 2 s.
    """
    nees_runs, nis_runs, squared, speeds, min_eig = [], [], [], [], math.inf
    for seed in range(2000, 2000 + MC_RUNS):
        rng = np.random.default_rng(seed)
        truth = unicycle_truth(rng, MC_DURATION_S)
        _, log = run_filter(truth, rng)
        nees_runs.append([nees(e, *truth[k, 1:]) for k, e, _ in log])
        nis_runs.append([r.nis for _, _, r in log])
        for k, e, _ in log:
            xi = error_state(e, *truth[k, 1:])
            squared.append(xi[0] ** 2 + xi[1] ** 2 + xi[5] ** 2)
            speeds.append(e.speed)
            min_eig = min(min_eig, float(np.linalg.eigvalsh(e.covariance).min()))
    nees_avg = np.mean(nees_runs, axis=0)
    nis_avg = np.nanmean(np.array(nis_runs, dtype=float)[:, 1:], axis=0)  # the first fix has no NIS
    low6, high6 = chi2.ppf([0.025, 0.975], MC_RUNS * 6) / MC_RUNS
    low3, high3 = chi2.ppf([0.025, 0.975], MC_RUNS * 3) / MC_RUNS
    nees_in = (nees_avg >= low6) & (nees_avg <= high6)
    nis_in = (nis_avg >= low3) & (nis_avg <= high3)
    return {
        "nees_in_band": float(nees_in.mean()),
        "nees_in_band_after_2s": float(nees_in[20:].mean()),
        "nis_in_band": float(nis_in.mean()),
        "nees_mean": float(np.mean(nees_runs)),
        "nis_mean": float(np.nanmean(np.array(nis_runs, dtype=float))),
        "rmse_3d": math.sqrt(float(np.mean(squared))),
        "min_speed": float(min(speeds)),
        "min_eigenvalue": min_eig,
    }


def test_monte_carlo_nis_is_consistent_and_rmse_meets_the_target(monte_carlo: dict[str, float]) -> None:
    print(monte_carlo)
    assert monte_carlo["nis_in_band"] >= 0.90
    assert 2.7 <= monte_carlo["nis_mean"] <= 3.3
    assert monte_carlo["rmse_3d"] <= 0.026  # project target; the raw fix error is 0.035 m
    assert monte_carlo["min_speed"] >= 0.0 and monte_carlo["min_eigenvalue"] > 0.0


def test_monte_carlo_nees_level(monte_carlo: dict[str, float]) -> None:
    """Guard on the NEES level reached (0.82 of instants in band, mean 5.8; 0.6 and 6.7 before the start
    hazard and the entry test; 0.82 and 5.9 before zupt_entry_heading_std and x, y noise 0.01)."""
    assert 5.0 <= monte_carlo["nees_mean"] <= 7.0
    assert monte_carlo["nees_in_band"] >= 0.75


@pytest.mark.xfail(strict=True, reason="NEES in band at ~82 % of instants, not 90 %: the per-instant mean is ≈ 6 but "
                   "the NEES samples are overdispersed (variance ≈ 30 against χ²(6)'s 12): SPEC §7's command "
                   "steps, starts and stops are jumps the fixes resolve only after 0.3–0.6 s, so a single "
                   "Gaussian is pessimistic before and overconfident after each; switched-noise models (triggered "
                   "by NIS or innovation bias, even by the true command times) did not raise the fraction")
def test_monte_carlo_nees_in_band_at_90_percent(monte_carlo: dict[str, float]) -> None:
    assert monte_carlo["nees_in_band"] >= 0.90


def test_a_hold_whose_fixes_share_one_stamp_but_the_last_does_not_crash() -> None:
    """Fixes at stamps 0, 0, 0 then 0.25: the line through them passes exactly through the last (leverage 1),
    whose outlier score was 0/0 and raised ZeroDivisionError out of the hold's exit test."""
    liekf = TargetLIEKF(PARAMS)
    N = 0.02**2 * np.eye(3)
    for y in ([1.0, 0.5, 0.2], [1.01, 0.49, 0.2], [0.99, 0.51, 0.2]):
        liekf.update(0.0, np.array(y), N)
    liekf.predict(0.25)
    result = liekf.update(0.25, np.array([1.2, 0.5, 0.2]), N)
    assert np.isfinite(result.nis) and np.all(np.isfinite(liekf.estimate().covariance))


def test_predicting_to_a_non_finite_time_changes_nothing() -> None:
    liekf = TargetLIEKF(PARAMS)
    liekf.update(0.0, np.array([1.0, 0.5, 0.2]), 0.02**2 * np.eye(3))
    before = liekf.estimate()
    for t in (math.inf, math.nan):
        liekf.predict(t)
    after = liekf.estimate()
    assert liekf.time == 0.0
    np.testing.assert_array_equal(after.position, before.position)
    np.testing.assert_array_equal(after.covariance, before.covariance)
