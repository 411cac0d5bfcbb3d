"""Phase-gap measurement and filter (SPEC §4): geometry, association, noise model, filtering."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
from scipy.linalg import expm

from target_protection.core.encirclement import phase_law
from target_protection.core.params import PhaseFilterParams
from target_protection.core.phase_gaps import (
    MOTION_HISTORY_S,
    GapMeasurement,
    PhaseGapFilter,
    gap_centre,
    measure_gaps,
    own_angular_rate,
)
from target_protection.core.types import Odometry, TargetEstimate

TWO_PI = 2.0 * math.pi
SIGMA = 0.02
MIN_R = 0.05


def wrapped(angle: float) -> float:
    return (angle + math.pi) % TWO_PI - math.pi


def on_circle(phases: np.ndarray, radius: float | np.ndarray, centre: np.ndarray, z: float = 0.5) -> np.ndarray:
    """(n, 3) positions at ``phases`` around ``centre`` (world and odom orientation coincide here)."""
    return np.column_stack([centre[0] + radius * np.cos(phases), centre[1] + radius * np.sin(phases),
                            np.full(len(phases), z)])


def scan(positions: np.ndarray, target: np.ndarray, ego: int) -> tuple[np.ndarray, np.ndarray]:
    """Relative vectors seen by Defender ``ego``: (target − ego, others − ego)."""
    return target - positions[ego], np.delete(positions, ego, axis=0) - positions[ego]


def reference_gaps(positions: np.ndarray, target: np.ndarray, ego: int) -> tuple[float, float]:
    """Brute force: absolute phases of everyone around the target, nearest CCW and CW."""
    phases = np.arctan2(positions[:, 1] - target[1], positions[:, 0] - target[0])
    ccw = [(phases[j] - phases[ego]) % TWO_PI for j in range(len(positions)) if j != ego]
    return min(ccw), TWO_PI - max(ccw)


def numeric_covariance(target_rel: np.ndarray, friendlies_rel: np.ndarray, sigma: float) -> np.ndarray:
    """σ² J Jᵀ with J the central-difference Jacobian of z w.r.t. all raw measurement coordinates."""
    raw = np.concatenate([target_rel, friendlies_rel.ravel()])
    step = 1e-6

    def z_of(vector: np.ndarray) -> np.ndarray:
        m = measure_gaps(vector[:3], vector[3:].reshape(-1, 3), sigma, MIN_R)
        assert m is not None
        return np.array(m.z)

    jac = np.empty((2, raw.size))
    for index in range(raw.size):
        bump = np.zeros(raw.size)
        bump[index] = step
        jac[:, index] = [wrapped(v) for v in (z_of(raw + bump) - z_of(raw - bump))]
        jac[:, index] /= 2 * step
    return sigma**2 * jac @ jac.T


def as_matrix(cov: tuple[float, float, float]) -> np.ndarray:
    return np.array([[cov[0], cov[1]], [cov[1], cov[2]]])


# --- measure_gaps: geometry and association ---------------------------------------------------

@pytest.mark.parametrize("n", [2, 3, 5, 10, 40])
def test_gaps_match_true_geometry_with_shuffled_friendlies(n: int) -> None:
    rng = np.random.default_rng(n)
    for _ in range(20):
        target = np.array([*rng.uniform(-5, 5, 2), rng.uniform(-0.5, 0.5)])
        phases = np.sort(rng.uniform(-math.pi, math.pi, n))
        positions = on_circle(phases, rng.uniform(0.3, 2.0, n), target, z=rng.uniform(0, 2))
        for ego in range(n):
            target_rel, friendlies_rel = scan(positions, target, ego)
            expected = reference_gaps(positions, target, ego)
            for order in (np.arange(n - 1), rng.permutation(n - 1)):
                m = measure_gaps(target_rel, friendlies_rel[order], SIGMA, MIN_R)
                assert m is not None
                assert m.n_neighbours == n - 1
                assert m.z == pytest.approx(expected, abs=1e-9)
                if n == 2:
                    assert m.z[0] + m.z[1] == pytest.approx(TWO_PI, abs=1e-12)


def test_known_positions_give_exact_gaps() -> None:
    target = np.array([1.0, -2.0, 0.0])
    positions = on_circle(np.radians([10.0, 100.0, 250.0]), 0.5, target)
    m = measure_gaps(*scan(positions, target, 0), SIGMA, MIN_R)
    assert m is not None
    assert np.degrees(m.z) == pytest.approx([90.0, 120.0])
    m = measure_gaps(*scan(positions, target, 2), SIGMA, MIN_R)
    assert m is not None
    assert np.degrees(m.z) == pytest.approx([120.0, 150.0])


@pytest.mark.parametrize("n", [3, 4, 40])
def test_covariance_equals_linearization(n: int) -> None:
    """Closed-form R against σ² J Jᵀ from finite differences (float loop and numpy paths)."""
    rng = np.random.default_rng(100 + n)
    target = np.array([0.3, -0.2, 0.1])
    phases = TWO_PI * np.arange(n) / n + rng.uniform(-0.2, 0.2, n)
    positions = on_circle(phases, rng.uniform(0.4, 1.5, n), target)
    target_rel, friendlies_rel = scan(positions, target, 0)
    m = measure_gaps(target_rel, friendlies_rel, SIGMA, MIN_R)
    assert m is not None
    expected = numeric_covariance(target_rel, friendlies_rel, SIGMA)
    assert as_matrix(m.covariance) == pytest.approx(expected, rel=1e-5, abs=1e-12)


def test_covariance_closed_form_on_circle() -> None:
    """σ²(3 − 2 cos d)/r² per gap and correlation −0.375 at n = 3 (SPEC §4)."""
    target = np.zeros(3)
    positions = on_circle(TWO_PI * np.arange(3) / 3, 0.5, target)
    m = measure_gaps(*scan(positions, target, 0), SIGMA, MIN_R)
    assert m is not None
    var_a, cov, var_b = m.covariance
    expected = SIGMA**2 * (3 - 2 * math.cos(TWO_PI / 3)) / 0.25
    assert var_a == pytest.approx(expected)
    assert var_b == pytest.approx(expected)
    assert math.degrees(math.sqrt(var_a)) == pytest.approx(4.58, abs=0.01)
    assert cov / math.sqrt(var_a * var_b) == pytest.approx(-0.375)


@pytest.mark.parametrize("phases_deg", [(0.0, 120.0, 240.0), (0.0, 70.0, 200.0), (0.0, 150.0)])
def test_covariance_against_monte_carlo_of_raw_noise(phases_deg: tuple[float, ...]) -> None:
    rng = np.random.default_rng(7)
    target = np.array([2.0, 1.0, 0.0])
    positions = on_circle(np.radians(phases_deg), np.array([0.5, 0.6, 0.45][: len(phases_deg)]), target)
    target_rel, friendlies_rel = scan(positions, target, 0)
    nominal = measure_gaps(target_rel, friendlies_rel, SIGMA, MIN_R)
    assert nominal is not None
    samples = 20000
    errors = np.empty((samples, 2))
    for index in range(samples):
        m = measure_gaps(target_rel + rng.normal(0, SIGMA, 3),
                         friendlies_rel + rng.normal(0, SIGMA, friendlies_rel.shape), SIGMA, MIN_R)
        assert m is not None and m.n_neighbours == len(phases_deg) - 1
        errors[index] = [wrapped(m.z[0] - nominal.z[0]), wrapped(m.z[1] - nominal.z[1])]
    empirical = np.cov(errors.T)
    predicted = as_matrix(nominal.covariance)
    # Sample (co)variances of 20000 draws: ~1 % relative error; 5 % leaves room for the curvature.
    assert np.diag(empirical) == pytest.approx(np.diag(predicted), rel=0.05)
    scale = math.sqrt(predicted[0, 0] * predicted[1, 1])
    assert empirical[0, 1] / scale == pytest.approx(predicted[0, 1] / scale, abs=0.03)
    assert (np.abs(errors.mean(axis=0)) < 3 * np.sqrt(np.diag(predicted) / samples) + 1e-4).all()


def test_blended_centre_covariance_against_monte_carlo() -> None:
    """Gaps about α·(raw target vector) + (1 − α)·(a target estimate with its own independent error σ_e):
    the covariance measure_gaps predicts with gap_centre's σ matches the errors against the true gaps (brute
    force), and the default blend beats both the raw vector alone and the estimate alone."""
    rng = np.random.default_rng(8)
    target = np.array([1.0, -2.0, 0.0])
    positions = on_circle(np.radians([10.0, 135.0, 250.0]), np.array([0.5, 0.55, 0.45]), target)
    target_rel, friendlies_rel = scan(positions, target, 0)
    truth = reference_gaps(positions, target, 0)
    defaults = PhaseFilterParams()
    samples = 20000
    variances = {}
    for alpha in (1.0, defaults.raw_centre_weight, 0.0):
        params = PhaseFilterParams(raw_centre_weight=alpha)
        errors = np.empty((samples, 2))
        for index in range(samples):
            centre, std = gap_centre(target_rel + rng.normal(0, SIGMA, 3),
                                     target_rel + rng.normal(0, params.estimate_std, 3), params)
            m = measure_gaps(centre, friendlies_rel + rng.normal(0, SIGMA, friendlies_rel.shape), SIGMA, MIN_R,
                             target_std=std)
            assert m is not None
            errors[index] = [wrapped(m.z[0] - truth[0]), wrapped(m.z[1] - truth[1])]
        nominal = measure_gaps(target_rel, friendlies_rel, SIGMA, MIN_R, target_std=std)
        assert nominal is not None
        empirical, predicted = np.cov(errors.T), as_matrix(nominal.covariance)
        assert np.diag(empirical) == pytest.approx(np.diag(predicted), rel=0.05)
        scale = math.sqrt(predicted[0, 0] * predicted[1, 1])
        assert empirical[0, 1] / scale == pytest.approx(predicted[0, 1] / scale, abs=0.03)
        variances[alpha] = float(empirical[0, 0])
    blend = variances[defaults.raw_centre_weight]
    print("d_ahead σ, deg: " + ", ".join(f"α = {a}: {math.degrees(math.sqrt(v)):.2f}" for a, v in variances.items()))
    assert blend < 0.8 * variances[1.0] and blend < variances[0.0]
    # Without an estimate at the scan's stamp (a delayed scan) the centre is the raw vector.
    raw = target_rel + 0.01
    centre, std = gap_centre(raw, None, defaults)
    assert centre is raw and std == defaults.measurement_std


def test_each_target_has_its_own_centre_weight() -> None:
    """Target 1's and Target 2's centres blend with their own weights (Target 2's filter error decorrelates
    about twice as fast, so the gap filter averages it like the raw noise and needs less of the raw vector):
    the centre is α m + (1 − α) ê with that target's α, and its error σ per axis is what gap_centre says
    (Monte Carlo over the raw and the estimate errors, against the true target)."""
    rng = np.random.default_rng(21)
    params = PhaseFilterParams(raw_centre_weight=0.6, raw_centre_weight_intruder=0.15, estimate_std=0.012)
    truth = np.array([0.3, -0.4, 0.1])
    samples = 20000
    for intruder, alpha in ((False, 0.6), (True, 0.15)):
        errors = np.empty((samples, 3))
        for index in range(samples):
            raw = truth + rng.normal(0.0, params.measurement_std, 3)
            estimated = truth + rng.normal(0.0, params.estimate_std, 3)
            centre, std = gap_centre(raw, estimated, params, intruder)
            assert centre == pytest.approx(alpha * raw + (1.0 - alpha) * estimated, abs=1e-15)
            errors[index] = centre - truth
        assert std == pytest.approx(math.hypot(alpha * params.measurement_std, (1.0 - alpha) * params.estimate_std))
        assert errors.std(axis=0) == pytest.approx(np.full(3, std), rel=0.03)
    # The defaults weigh the raw vector less around Target 2 than around Target 1 (closed loop, seeds >= 1000).
    defaults = PhaseFilterParams()
    assert defaults.raw_centre_weight_intruder < defaults.raw_centre_weight


def test_a_refused_target_point_does_not_move_the_gaps() -> None:
    """A target point the target filter's gate refused (an outlier, 1 m off) leaves the centre at the
    estimate: the gaps stay within the noise of the true ones (brute force), where blending it in would
    move them by tens of degrees."""
    rng = np.random.default_rng(22)
    target = np.array([1.0, -2.0, 0.0])
    positions = on_circle(np.radians([10.0, 135.0, 250.0]), 0.5, target)
    target_rel, friendlies_rel = scan(positions, target, 0)
    truth = reference_gaps(positions, target, 0)
    params = PhaseFilterParams()
    errors: list[float] = []
    blended_errors: list[float] = []
    for _ in range(200):
        outlier = target_rel + np.array([0.8, 0.6, 0.0])
        estimated = target_rel + rng.normal(0.0, params.estimate_std, 3)
        noisy = friendlies_rel + rng.normal(0.0, SIGMA, friendlies_rel.shape)
        for refused, out in ((True, errors), (False, blended_errors)):
            centre, std = gap_centre(outlier, estimated, params, refused=refused)
            m = measure_gaps(centre, noisy, SIGMA, MIN_R, target_std=std)
            assert m is not None
            out.append(wrapped(m.z[0] - truth[0]))
        assert std == math.hypot(params.raw_centre_weight * SIGMA, (1 - params.raw_centre_weight) * params.estimate_std)
    centre, std = gap_centre(target_rel, estimated, params, intruder=True, refused=True)
    np.testing.assert_array_equal(centre, estimated)
    assert std == params.estimate_std
    # No estimate at the stamp (every scan under latency): a refused point gives no centre, not the outlier.
    assert gap_centre(outlier, None, params, refused=True) is None
    assert gap_centre(target_rel, None, params) == (target_rel, params.measurement_std)
    nominal = measure_gaps(target_rel, friendlies_rel, SIGMA, MIN_R, target_std=params.estimate_std)
    assert nominal is not None
    predicted = math.sqrt(nominal.covariance[0])
    rms = float(np.sqrt(np.mean(np.square(errors))))
    assert rms == pytest.approx(predicted, rel=0.15)
    assert abs(float(np.mean(blended_errors))) > math.radians(20.0)


def test_one_neighbour_measurement_is_one_dimensional() -> None:
    target = np.zeros(3)
    positions = on_circle(np.radians([30.0, 160.0]), 0.5, target)
    m = measure_gaps(*scan(positions, target, 0), SIGMA, MIN_R)
    assert m is not None
    assert m.n_neighbours == 1
    assert math.degrees(m.z[0]) == pytest.approx(130.0)
    assert m.z[0] + m.z[1] == pytest.approx(TWO_PI)
    var_a, cov, var_b = m.covariance
    assert cov == -var_a and var_b == var_a
    assert var_a == pytest.approx(SIGMA**2 * (3 - 2 * math.cos(math.radians(130.0))) / 0.25)


def test_invalid_or_degenerate_scans_give_none() -> None:
    target = np.zeros(3)
    positions = on_circle(TWO_PI * np.arange(3) / 3, 0.5, target)
    target_rel, friendlies_rel = scan(positions, target, 0)
    assert measure_gaps(target_rel, friendlies_rel[:0], SIGMA, MIN_R) is None
    for bad in (math.nan, math.inf):
        for index in range(3):
            broken = target_rel.copy()
            broken[index] = bad
            assert measure_gaps(broken, friendlies_rel, SIGMA, MIN_R) is None
            many = np.tile(friendlies_rel, (15, 1))  # 30 friendlies: the numpy path
            for rows in (friendlies_rel.copy(), many):
                rows[1, index] = bad
                assert measure_gaps(target_rel, rows, SIGMA, MIN_R) is None
    # Ego at the target: no phase.
    assert measure_gaps(np.array([0.01, 0.0, -0.5]), friendlies_rel, SIGMA, MIN_R) is None
    # Leader at the target.
    near = friendlies_rel.copy()
    near[0] = target_rel + np.array([0.0, 0.02, 0.3])
    assert measure_gaps(target_rel, near, SIGMA, MIN_R) is None
    # A friendly exactly on the ego's radial ray (farther out): no ordering.
    on_ray = np.vstack([friendlies_rel, [[0.5, 0.0, 0.0]]])
    assert measure_gaps(target_rel, on_ray, SIGMA, MIN_R) is None


def test_own_angular_rate_is_the_phase_derivative() -> None:
    """ω from positions and velocities against a central difference of the measured phase, for a
    Defender and a target both moving (and the target held: its velocity then counts as zero)."""
    rng = np.random.default_rng(8)
    h = 1e-6
    for _ in range(50):
        p0, v, a = rng.uniform(-2, 2, 3), rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3)
        c0, heading, speed = rng.uniform(-2, 2, 3), rng.uniform(-math.pi, math.pi), rng.uniform(0, 0.4)
        vc = speed * np.array([math.cos(heading), math.sin(heading), 0.0])
        for stopped in (False, True):
            moving = 0.0 if stopped else 1.0

            def phase(t: float, p0: np.ndarray = p0, v: np.ndarray = v, a: np.ndarray = a,
                      c0: np.ndarray = c0, vc: np.ndarray = vc, moving: float = moving) -> float:
                rel = p0 + v * t + 0.5 * a * t * t - (c0 + moving * vc * t)
                return math.atan2(rel[1], rel[0])

            expected = wrapped(phase(h) - phase(-h)) / (2 * h)
            own = Odometry(0.0, p0, np.eye(3), v)
            centre = TargetEstimate(0.0, c0, heading, 0.3, speed, np.eye(6), stopped=stopped)
            if np.hypot(*(p0 - c0)[:2]) > 0.1:
                assert own_angular_rate(own, centre, 9.0, 0.05) == pytest.approx(expected, rel=1e-6, abs=1e-8)
    own = Odometry(0.0, np.array([1.0, 0.0, 0.5]), np.eye(3), np.array([0.0, 0.5, 0.0]))
    centre = TargetEstimate(0.0, np.zeros(3), 0.0, 0.0, 0.0, np.eye(6))
    assert own_angular_rate(own, centre, 9.0, 0.05) == pytest.approx(0.5)
    assert own_angular_rate(own, None, 9.0, 0.05) == 9.0  # no target estimate: the fallback
    near = TargetEstimate(0.0, np.array([0.97, 0.02, 0.0]), 0.0, 0.0, 0.0, np.eye(6))
    assert own_angular_rate(own, near, 9.0, 0.05) == 9.0  # at the target: no phase
    bad = Odometry(0.0, np.array([1.0, 0.0, 0.5]), np.eye(3), np.array([math.nan, 0.5, 0.0]))
    assert own_angular_rate(bad, centre, 9.0, 0.05) == 9.0


# --- PhaseGapFilter ------------------------------------------------------------------------------

def measurement(d_ahead: float, d_behind: float | None = None, n: int = 2,
                var: float = 0.0064, cov: float = -0.0024) -> GapMeasurement:
    if n == 1:
        return GapMeasurement((d_ahead, TWO_PI - d_ahead), (var, -var, var), 1)
    assert d_behind is not None
    return GapMeasurement((d_ahead, d_behind), (var, cov, var), n)


def test_initialization_reset_and_guard() -> None:
    params = PhaseFilterParams()
    f = PhaseGapFilter(params)
    assert not f.initialized and f.gaps == (math.pi, math.pi)
    f.predict(0.01, 1.0, 0.0)
    assert f.gaps == (math.pi, math.pi)
    assert f.update(measurement(2.0, 2.2))
    assert f.initialized and f.n_neighbours == 2 and f.gaps == (2.0, 2.2)
    assert f.covariance == (params.initial_std**2, 0.0, params.initial_std**2)
    f.reset()
    assert not f.initialized and f.n_neighbours == 0
    f.update(measurement(0.001, 6.28))
    assert f.gaps == (params.gap_guard, TWO_PI - params.gap_guard)
    assert f.counters["initialized"] == 2


def model_matrices(params: PhaseFilterParams, T: float, one: bool) -> tuple[np.ndarray, np.ndarray]:
    """Reference Φ(T) and Q_d(T) of the continuous model by Van Loan's method (scipy expm).

    State [d_ahead, d_behind, β_k, β_j, c]: ḋ_ahead = β_k + c (+ inputs), ḋ_behind = −β_j − c,
    β̇ = −β/τ + w_β with density 2σ²/τ, ċ = w_c with density offset_drift_std², and white gap noise
    q per gap with correlation −½. With one neighbour the model is 3-D in [d_ahead, β_k, c].
    """
    tau, sigma2, q = params.rate_time_constant, params.rate_std**2, params.process_std**2
    rate_density, offset_density = 2.0 * sigma2 / tau, params.offset_drift_std**2
    if one:
        F = np.array([[0.0, 1.0, 1.0], [0.0, -1.0 / tau, 0.0], [0.0, 0.0, 0.0]])
        Qc = np.diag([q, rate_density, offset_density])
    else:
        F = np.zeros((5, 5))
        F[0, 2] = F[0, 4] = 1.0
        F[1, 3] = F[1, 4] = -1.0
        F[2, 2] = F[3, 3] = -1.0 / tau
        Qc = np.diag([0.0, 0.0, rate_density, rate_density, offset_density])
        Qc[:2, :2] = q * np.array([[1.0, -0.5], [-0.5, 1.0]])
    m = len(F)
    block = np.zeros((2 * m, 2 * m))
    block[:m, :m], block[:m, m:], block[m:, m:] = -F, Qc, F.T
    van_loan = expm(block * T)
    Phi = van_loan[m:, m:].T
    return Phi, Phi @ van_loan[:m, m:]


# (d_ahead, β_k, c) → the full state with one neighbour: d_behind = −d_ahead (+ 2π), β_j = β_k.
ONE_NEIGHBOUR = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


def exercised(params: PhaseFilterParams, n: int, seed: int) -> PhaseGapFilter:
    """A filter with a generic (fully correlated) covariance: a few random predicts and updates."""
    rng = np.random.default_rng(seed)
    f = PhaseGapFilter(params)
    for step in range(6):
        d_ahead = 2.0 + rng.normal(0.0, 0.05)
        f.update(measurement(d_ahead, None if n == 1 else 2.1 + rng.normal(0.0, 0.05), n=n,
                             var=0.004 + 0.002 * step, cov=-0.0015))
        for _ in range(7):
            f.predict(0.013, rng.normal(0.5, 0.2), 0.5)
    return f


@pytest.mark.parametrize("n", [1, 2])
@pytest.mark.parametrize("elapsed", [0.01, 0.1, 1.7])
def test_covariance_propagation_is_van_loan(n: int, elapsed: float) -> None:
    """The lazy closed-form P ← Φ P Φᵀ + Q_d against scipy's matrix exponential, ticks of any size."""
    params = PhaseFilterParams(process_std=0.1, rate_std=0.3, rate_time_constant=0.7, offset_drift_std=0.2)
    f = exercised(params, n, seed=n)
    P0 = f.state_covariance()
    assert abs(P0[0, 2]) > 1e-5 and abs(P0[0, 4]) > 1e-5 and np.all(np.linalg.eigvalsh(P0) > -1e-15)
    ticks = 7
    for _ in range(ticks):
        f.predict(elapsed / ticks, 0.3, 0.5)
    Phi, Q = model_matrices(params, elapsed, one=n == 1)
    if n == 1:
        reduced = P0[np.ix_([0, 2, 4], [0, 2, 4])]
        dependent = ONE_NEIGHBOUR @ reduced @ ONE_NEIGHBOUR.T
        assert np.abs(P0 - dependent).max() < 1e-15
        expected = ONE_NEIGHBOUR @ (Phi @ reduced @ Phi.T + Q) @ ONE_NEIGHBOUR.T
    else:
        expected = Phi @ P0 @ Phi.T + Q
    assert f.state_covariance() == pytest.approx(expected, rel=1e-9, abs=1e-14)


def test_predict_moves_gaps_with_the_rates() -> None:
    params = PhaseFilterParams(rate_time_constant=0.5)
    f = PhaseGapFilter(params)
    f.update(measurement(2.0, 2.2))
    for _ in range(100):
        f.predict(0.01, own_rate=1.3, nominal_rate=1.0)
    assert f.gaps == pytest.approx((2.0 - 0.3, 2.2 + 0.3))
    assert f.rates == (0.0, 0.0)
    # Rate states, as an update would leave them: the gaps integrate β e^{−t/τ} + c.
    f._rk, f._rj, f._c = 0.2, -0.1, 0.05
    before = f.gaps
    for _ in range(50):
        f.predict(0.01, own_rate=1.0, nominal_rate=1.0)
    integral = 0.5 * (1.0 - math.exp(-1.0))
    assert f.gaps == pytest.approx((before[0] + 0.2 * integral + 0.025, before[1] + 0.1 * integral - 0.025), abs=1e-12)
    assert f.rates == pytest.approx((0.2 * math.exp(-1.0) + 0.05, -0.1 * math.exp(-1.0) + 0.05), abs=1e-12)
    one = PhaseGapFilter(params)
    one.update(measurement(1.0, n=1))
    for _ in range(100):
        one.predict(0.01, own_rate=0.5, nominal_rate=1.0)
    assert one.gaps == pytest.approx((1.5, TWO_PI - 1.5))
    P = one.state_covariance()
    assert P[1] == pytest.approx(-P[0]) and P[3] == pytest.approx(P[2])  # d_b = −d_a, β_j = β_k
    with pytest.raises(ValueError):
        f.predict(-0.01, 0.0, 0.0)
    with pytest.raises(ValueError):
        f.predict(0.01, math.nan, 0.0)


def timed_predicts(f: PhaseGapFilter, ticks: range, timed: bool = True) -> PhaseGapFilter:
    """``f`` predicted at 100 Hz through ``ticks`` (tick k reaches t = k/100 s) with ω_d − ω_i = 0.4 rad/s
    and the neighbours' law on; untimed (no ``t``) if not ``timed``."""
    for k in ticks:
        f.predict(0.01, own_rate=0.6, nominal_rate=1.0, law_gain=1.5, t=k / 100 if timed else None)
    return f


def gaps_measurement(gaps: tuple[float, ...], n: int) -> GapMeasurement:
    return measurement(*gaps[:2], n=2) if n == 2 else measurement(gaps[0], n=1)


@pytest.mark.parametrize("n", [1, 2])
def test_a_late_scan_is_brought_forward_by_the_motion_predicted_since_its_stamp(n: int) -> None:
    """A scan of the gaps as they were at a stamp 4 ticks before the filter's last timed predict (sensor
    latency), given that stamp, updates as a scan of the gaps now would (to rounding); without it, it is
    read as current and is off by the motion since. A stamp at or after the last timed predict, or an
    untimed filter, changes nothing; a stamp older than the motion remembered is brought forward by all
    of it (from the oldest step kept)."""
    params = PhaseFilterParams()

    def fresh() -> PhaseGapFilter:
        return exercised(params, n, seed=3)  # rate states and a correlated covariance

    then = timed_predicts(fresh(), range(1, 7)).state()[:2]  # the gaps at t = 0.06 s
    now = timed_predicts(fresh(), range(1, 11)).state()[:2]  # at t = 0.10 s
    assert abs(now[0] - then[0]) > 0.01
    late, current = timed_predicts(fresh(), range(1, 11)), timed_predicts(fresh(), range(1, 11))
    assert late.update(gaps_measurement(then, n), stamp=0.06) and current.update(gaps_measurement(now, n))
    assert late.state() == pytest.approx(current.state(), abs=1e-12)
    assert late.state_covariance() == pytest.approx(current.state_covariance(), abs=1e-15)
    as_current = timed_predicts(fresh(), range(1, 11))
    as_current.update(gaps_measurement(then, n))
    assert abs(as_current.state()[0] - current.state()[0]) > 1e-3
    for stamp, timed in ((0.1, True), (0.2, True), (0.06, False)):  # nothing to bring it forward by
        given, without = timed_predicts(fresh(), range(1, 11), timed), timed_predicts(fresh(), range(1, 11), timed)
        given.update(gaps_measurement(then, n), stamp=stamp)
        without.update(gaps_measurement(then, n))
        assert given.state() == without.state()
    # A stamp between two ticks: that step's motion in proportion (its rates hold over it).
    halfway = timed_predicts(fresh(), range(1, 11))
    before, after = timed_predicts(fresh(), range(1, 6)).state()[:2], timed_predicts(fresh(), range(1, 7)).state()[:2]
    at_stamp = tuple(0.5 * (a + b) for a, b in zip(before, after, strict=True))
    halfway.update(gaps_measurement(at_stamp, n), stamp=0.055)
    assert halfway.state() == pytest.approx(current.state(), abs=1e-12)
    # Older than the history: brought forward by all the motion remembered (MOTION_HISTORY_S), the oldest
    # step's included, whatever the tick rate.
    for per_second in (100, 250):
        ticks = range(1, round(1.5 * MOTION_HISTORY_S * per_second) + 1)
        old = fresh()
        for k in ticks:
            old.predict(1.0 / per_second, own_rate=0.6, nominal_rate=1.0, law_gain=1.5, t=k / per_second)
        oldest = round(old._motion[0][0] * per_second)  # the oldest step kept
        assert oldest / per_second == pytest.approx(ticks[-1] / per_second - MOTION_HISTORY_S, abs=1.01 / per_second)
        reference = copy.deepcopy(old)
        replay = fresh()
        for k in range(1, oldest):
            replay.predict(1.0 / per_second, own_rate=0.6, nominal_rate=1.0, law_gain=1.5, t=k / per_second)
        shifted = tuple(z + (b - a) for z, a, b in zip(then, replay.state()[:2], old.state()[:2], strict=True))
        old.update(gaps_measurement(then, n), stamp=0.0)
        reference.update(gaps_measurement(shifted, n))
        assert old.state() == pytest.approx(reference.state(), abs=1e-12)


@pytest.mark.parametrize("n", [1, 2])
def test_update_is_the_kalman_update(n: int) -> None:
    """One update against the matrix form K = P Hᵀ S⁻¹, x⁺ = x + K y, P⁺ = (I − K H) P, H = [I, 0]."""
    f = exercised(PhaseFilterParams(), n, seed=10 + n)
    x = np.array(f.state())
    P = f.state_covariance()
    m = measurement(2.05, 2.0, n=n, var=0.005, cov=-0.002) if n == 2 else measurement(2.05, n=1, var=0.005)
    if n == 2:
        H, R, y = np.eye(5)[:2], as_matrix(m.covariance), np.array(m.z) - x[:2]
    else:
        H, R, y = np.eye(5)[:1], np.array([[m.covariance[0]]]), np.array([m.z[0] - x[0]])
    K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
    assert f.update(m)
    expected = x + K @ y
    if n == 1:
        expected[1] = TWO_PI - expected[0]
    assert np.array(f.state()) == pytest.approx(expected, abs=1e-12)
    assert f.state_covariance() == pytest.approx((np.eye(5) - K @ H) @ P, abs=1e-15)


def test_wraparound_across_zero() -> None:
    """One neighbour (n = 2) drifting ahead of us through our own phase: the gap passes 0/2π."""
    rng = np.random.default_rng(3)
    f = PhaseGapFilter(PhaseFilterParams())
    target = np.zeros(3)
    errors = []
    ego_phase, other_phase = 0.0, 0.6
    for step in range(800):
        if step % 10 == 0:
            positions = on_circle(np.array([ego_phase, other_phase]), 0.5, target)
            target_rel, friendlies_rel = scan(positions, target, 0)
            m = measure_gaps(target_rel + rng.normal(0, SIGMA, 3),
                             friendlies_rel + rng.normal(0, SIGMA, (1, 3)), SIGMA, MIN_R)
            assert m is not None and f.update(m)
            truth = (other_phase - ego_phase) % TWO_PI
            d_ahead, d_behind = f.gaps
            assert 0.0 < d_ahead < TWO_PI and d_ahead + d_behind == pytest.approx(TWO_PI, abs=1e-9)
            if step > 50:
                errors.append(wrapped(f._da - truth))
        f.predict(0.01, own_rate=1.5, nominal_rate=1.0)  # we gain 0.5 rad/s: 0.6 rad → 0 at 1.2 s
        ego_phase += 1.5 * 0.01
        other_phase += 1.0 * 0.01
    assert f.counters["reinit_gated"] == 0 and f.counters["gated"] <= 1
    assert math.degrees(float(np.sqrt(np.mean(np.square(errors))))) < 3.0
    # The innovation wraps: state just below 2π, measurement just above 0.
    g = PhaseGapFilter(PhaseFilterParams())
    g.update(measurement(TWO_PI - 0.02, 2.0))
    g.update(measurement(0.02, 2.0))
    assert 0.0 < g._da < 0.02  # moved +0.04·K across 0, not −(2π − 0.04)·K
    assert g.gaps[0] == PhaseFilterParams().gap_guard


def formation(n: int, radius: float = 0.5) -> np.ndarray:
    return on_circle(TWO_PI * np.arange(n) / n, radius, np.zeros(3))


def measured(positions: np.ndarray) -> GapMeasurement:
    """Noise-free measurement of Defender 0 around a target at the origin."""
    m = measure_gaps(*scan(positions, np.zeros(3), 0), SIGMA, MIN_R)
    assert m is not None
    return m


def settled_filter(positions: np.ndarray) -> PhaseGapFilter:
    f = PhaseGapFilter(PhaseFilterParams())
    for _ in range(30):
        f.update(measured(positions))
        f.predict(0.1, 0.0, 0.0)
    return f


def test_neighbour_loss_reinitializes_after_missing_scans_and_gain_at_once() -> None:
    four, three = formation(4), formation(4)[[0, 2, 3]]
    f = settled_filter(four)
    assert f.gaps == pytest.approx((math.pi / 2, math.pi / 2), abs=1e-6)
    # The leader is lost: three friendlies → two, measured gap ahead 90° → 180°. The follower still
    # fits d_behind: for missing_scans − 1 scans only d_behind is updated, then the filter re-initializes.
    for _ in range(PhaseFilterParams().missing_scans - 1):
        assert f.update(measured(three))
        assert f.counters["reinit_neighbour_change"] == 0 and f.n_neighbours == 3
        assert f.gaps == pytest.approx((math.pi / 2, math.pi / 2), abs=1e-6)
    assert f.counters["partial_update"] == PhaseFilterParams().missing_scans - 1
    assert f.update(measured(three))
    assert f.counters["reinit_neighbour_change"] == 1
    assert f.gaps == pytest.approx((math.pi, math.pi / 2), abs=1e-12) and f.n_neighbours == 2
    # Right after a re-initialization the gaps are uncertain (initial_std): a further change of
    # the same size is an ordinary update that jumps almost all the way.
    start_p = f.covariance[0]
    assert f.update(measured(four)) and f.counters["reinit_neighbour_change"] == 1
    assert f.gaps[0] == pytest.approx(math.pi / 2, abs=0.05) and f.covariance[0] < 0.1 * start_p
    for _ in range(10):
        f.update(measured(three))
    assert f.counters["reinit_neighbour_change"] == 2
    assert f.gaps == pytest.approx((math.pi, math.pi / 2), abs=1e-6)
    # It comes back, into a settled filter: more friendlies re-initialize at once.
    assert f.update(measured(four))
    assert f.counters["reinit_neighbour_change"] == 3
    assert f.gaps == pytest.approx((math.pi / 2, math.pi / 2), abs=1e-12) and f.n_neighbours == 3
    # Three Defenders → two: after missing_scans scans, the one-neighbour structure.
    g = settled_filter(formation(3))
    for _ in range(PhaseFilterParams().missing_scans):
        assert g.update(measured(formation(3)[:2]))
    assert g.counters["reinit_neighbour_mode"] == 1 and g.n_neighbours == 1
    assert g.gaps == pytest.approx((TWO_PI / 3, TWO_PI * 2 / 3), abs=1e-9)
    assert g.covariance[1] == -g.covariance[0]
    # And back: a second friendly seen re-initializes at once.
    assert g.update(measured(formation(3))) and g.counters["reinit_neighbour_mode"] == 2
    assert g.n_neighbours == 2


def test_unseen_neighbours_do_not_reinitialize_until_they_persist() -> None:
    """Dropout pattern: leader, follower or both unseen, never missing_scans scans in a row for one."""
    three = formation(3)
    f = settled_filter(three)
    settled = f.gaps
    leader_only, follower_only = three[:2], three[[0, 2]]
    for _ in range(5):
        for positions in (leader_only, follower_only, None, three):
            if positions is None:
                f.miss()
            else:
                assert f.update(measured(positions))
            f.predict(0.1, 0.0, 0.0)
    assert f.counters["reinit_neighbour_mode"] == 0 and f.counters["reset_unseen"] == 0
    assert f.n_neighbours == 2 and f.gaps == pytest.approx(settled, abs=1e-6)
    # Each unseen scan updated only the gap it measured: d_ahead from the leader alone.
    assert f.counters["partial_update"] == 10 and f.counters["unseen"] == 5
    # Nobody seen for missing_scans scans: alone on the circle.
    for _ in range(PhaseFilterParams().missing_scans):
        f.miss()
    assert not f.initialized and f.counters["reset_unseen"] == 1


def test_partial_update_is_the_scalar_kalman_update() -> None:
    """One friendly seen by a two-neighbour filter: the matrix form with H = e_ahead or e_behind."""
    for row, angle in ((0, 2.05), (1, TWO_PI - 2.0)):
        f = exercised(PhaseFilterParams(), 2, seed=30 + row)
        x = np.array(f.state())
        P = f.state_covariance()
        m = measurement(angle, n=1, var=0.005)
        H = np.eye(5)[row:row + 1]
        y = np.array([wrapped(m.z[row] - x[row])])
        K = P @ H.T / (P[row, row] + 0.005)
        assert f.update(m) and f.counters["partial_update"] == 1
        assert np.array(f.state()) == pytest.approx(x + K @ y, abs=1e-12)
        assert f.state_covariance() == pytest.approx((np.eye(5) - K @ H) @ P, abs=1e-15)
    # A friendly fitting neither gap is skipped: the state is untouched.
    f = exercised(PhaseFilterParams(), 2, seed=32)
    before = f.state()
    assert not f.update(measurement(math.pi, n=1)) and f.state() == before
    assert f.counters["partial_ambiguous"] == 1


def test_far_friendly_is_an_ordinary_update() -> None:
    three = formation(3)
    f = settled_filter(three)
    with_far = np.vstack([three, [[-3.0, -0.1, 0.5]]])  # at ~182°, beyond leader (120°) and follower (240°)
    assert f.update(measured(with_far))
    assert f.counters["reinit_neighbour_change"] == 0 and f.n_neighbours == 3


def test_outlier_is_gated_and_a_persistent_change_reinitializes() -> None:
    f = settled_filter(formation(3))
    before = f.gaps
    assert not f.update(measurement(2.9, 1.3, n=2))
    assert f.gaps == before and f.counters["gated"] == 1
    assert f.update(measurement(2.09, 2.1, n=2))  # back to normal: the run of rejections ends
    assert not f.update(measurement(2.9, 1.3, n=2))
    assert f.update(measurement(2.9, 1.3, n=2))  # second in a row: a real change
    assert f.counters["reinit_gated"] == 1 and f.gaps == (2.9, 1.3)
    assert not f.update(GapMeasurement((math.nan, 1.0), (0.01, 0.0, 0.01), 2))
    assert not f.update(GapMeasurement((1.0, 1.0), (0.01, 0.0, math.inf), 2))
    assert f.counters["invalid_gap_measurement"] == 2 and f.gaps == (2.9, 1.3)


Series = np.ndarray


def simulate(params: PhaseFilterParams, seed: int, duration: float = 30.0,
             offsets: tuple[float, float, float] = (0.0, 0.01, -0.01), markov: bool = False,
             dropout: float = 0.0, estimate: tuple[float, float] | None = None) -> tuple[Series, ...]:
    """Three Defenders on r = 0.5 m around a target; Defender 0's filter, fed its own true rate.

    The ego, its leader and its follower turn at ω_d + offsets[0, 1, 2] (ω_d = 1 rad/s), the ego
    feeding its true rate to its filter. With ``markov`` the truth follows the filter's own process
    model instead: the ego turns at ω_d + c and its neighbours at ω_d + c + β, β Gauss–Markov
    (rate_std, rate_time_constant, exact AR(1) steps), c a common random walk (offset_drift_std)
    from N(0, rate_std²), and every Defender's phase takes white noise of density process_std²/2 (so
    each gap gets process_std² with correlation −½). Scans at 10 Hz (σ = 0.02 m per axis), predictions at
    100 Hz. Returns, at each scan after 2 s: filtered and raw d_ahead errors (rad), the raw variance
    R_aa from measure_gaps, the gap NEES, and the errors of the leader's and follower's rate states.
    With ``dropout`` each friendly is unseen in a scan with that probability (a separate stream); the
    raw error is then NaN in scans without the leader. With ``estimate`` = (σ_e m, τ_e s) the gaps are
    measured about :func:`gap_centre` of the raw target vector and a target estimate whose error is an
    AR(1) process per axis (stationary σ_e, correlation time τ_e, its own stream), as the brain does.
    """
    rng = np.random.default_rng(seed)
    lost = np.random.default_rng(seed + 1000)
    nominal, dt = 1.0, 0.01
    phases = TWO_PI * np.arange(3) / 3 + rng.normal(0, 0.1, 3)
    target = np.array([0.4, -0.3, 0.0])
    deviation = np.array(offsets)
    beta, offset = rng.normal(0.0, params.rate_std, 2), rng.normal(0.0, params.rate_std)
    if markov:
        deviation = np.array([offset, *(beta + offset)])
    decay = math.exp(-dt / params.rate_time_constant)
    f = PhaseGapFilter(params)
    estimated = np.random.default_rng(seed + 2000)
    estimate_error = np.zeros(3) if estimate is None else estimated.normal(0.0, estimate[0], 3)
    filtered, raw, raw_var, nees, rate_errors = [], [], [], [], []
    for step in range(int(duration / dt)):
        if step % 10 == 0:
            positions = on_circle(phases, 0.5, target)
            target_rel, friendlies_rel = scan(positions, target, 0)
            noisy = friendlies_rel + rng.normal(0, SIGMA, (2, 3))
            seen = lost.random(2) >= dropout
            centre, centre_std = target_rel + rng.normal(0, SIGMA, 3), SIGMA
            if estimate is not None:
                step_decay = math.exp(-10 * dt / estimate[1])
                estimate_error = step_decay * estimate_error + estimated.normal(
                    0.0, estimate[0] * math.sqrt(1.0 - step_decay**2), 3)
                centre, centre_std = gap_centre(centre, target_rel + estimate_error, params)
            m = measure_gaps(centre, noisy[seen], SIGMA, MIN_R, target_std=centre_std)
            if m is None:
                f.miss()
            else:
                f.update(m)
            true_gaps = reference_gaps(positions, target, 0)
            if step * dt >= 2.0:
                error = np.array([wrapped(f.gaps[0] - true_gaps[0]), wrapped(f.gaps[1] - true_gaps[1])])
                filtered.append(error[0])
                raw.append(wrapped(m.z[0] - true_gaps[0]) if m is not None and seen[0] else math.nan)
                raw_var.append(m.covariance[0] if m is not None else math.nan)
                one = f.n_neighbours == 1  # singular P: d_behind = 2π − d_ahead
                nees.append(math.nan if one else float(error @ np.linalg.solve(as_matrix(f.covariance), error)))
                rate_errors.append(np.array(f.rates) - deviation[1:])  # β: neighbour rate − ω_d
        f.predict(dt, own_rate=nominal + deviation[0], nominal_rate=nominal)
        if markov:
            # The rates step as exact AR(1); a phase integrates its rate over the tick (the noise the
            # rate gathers within one tick moves the phase by ~σ τ (dt/τ)^1.5 ≈ 5e-4 rad²: neglected).
            gain = params.rate_time_constant * (1.0 - decay)
            phases[1:] += gain * beta
            white = params.process_std * math.sqrt(dt / 2.0) * rng.standard_normal(3)
            phases = phases + (nominal + offset) * dt + white
            beta = decay * beta + params.rate_std * math.sqrt(1.0 - decay * decay) * rng.standard_normal(2)
            offset += params.offset_drift_std * math.sqrt(dt) * rng.standard_normal()
            deviation = np.array([offset, *(beta + offset)])
        else:
            phases = phases + (nominal + deviation) * dt
    return (np.array(filtered), np.array(raw), np.array(raw_var), np.array(nees), np.array(rate_errors))


def test_filtered_gaps_beat_raw_measurements() -> None:
    filtered, raw, raw_var, _, _ = simulate(PhaseFilterParams(), seed=11)
    rmse_filtered = math.degrees(float(np.sqrt(np.mean(filtered**2))))
    rmse_raw = math.degrees(float(np.sqrt(np.mean(raw**2))))
    print(f"d_ahead RMSE: filtered {rmse_filtered:.2f} deg, raw {rmse_raw:.2f} deg")
    # The raw error is what the geometry predicts (≈ σ√(3 − 2 cos d)/r, 4.6° at 120°): 280 scans.
    assert rmse_raw == pytest.approx(math.degrees(math.sqrt(float(raw_var.mean()))), rel=0.12)
    # The defaults are tuned for closed-loop formations, whose neighbour rates wander by ~0.25 rad/s:
    # a quiet scene is filtered less than it could be.
    assert rmse_filtered < 0.6 * rmse_raw
    assert rmse_filtered < 3.0


def test_blended_centre_beats_the_raw_target_vector() -> None:
    """Against the truth, with a target estimate as good as Target 1's filter in Phase 1 (≈ 15 mm per
    horizontal axis, correlated over ≈ 0.3 s, checked on seeds 1000–1001) and neighbours wandering as in
    the closed loop (Gauss–Markov rates of the default σ): the default blend beats the raw vector alone.
    (The simulated estimate's error is independent of the raw noise; the real filter's is not quite.)"""
    def rmse_deg(alpha: float, markov: bool) -> float:
        errors = [simulate(PhaseFilterParams(raw_centre_weight=alpha), seed, duration=20.0, markov=markov,
                           estimate=(0.015, 0.3))[0] for seed in range(30, 36)]
        return math.degrees(float(np.sqrt(np.mean(np.concatenate(errors) ** 2))))

    blend = PhaseFilterParams().raw_centre_weight
    for markov in (False, True):
        raw, blended = rmse_deg(1.0, markov), rmse_deg(blend, markov)
        print(f"d_ahead RMSE ({'wandering' if markov else 'steady'} rates): raw centre {raw:.2f} deg, "
              f"blend {blended:.2f} deg")
        # Steady rates let the filter average the raw vector's white noise over many scans, which the
        # estimate's correlated error does not allow: no gain there (2.61° both), but no loss either.
        # Wandering rates shorten that average to a few scans: 3.00° → 2.67° (6 × 180 scans).
        assert blended < (0.93 if markov else 1.02) * raw


def test_dropout_costs_little_accuracy() -> None:
    """30 % of the friendlies unseen per scan (the `dropout` scenario), against the truth: missing_scans = 1
    is the former behaviour (each scan missing a neighbour re-initialized into the one-neighbour
    structure, making the far Defender the leader)."""
    def rmse_deg(params: PhaseFilterParams, dropout: float) -> float:
        errors = simulate(params, seed=12, duration=60.0, dropout=dropout)[0]
        return math.degrees(float(np.sqrt(np.mean(errors**2))))

    clean = rmse_deg(PhaseFilterParams(), 0.0)
    dropped = rmse_deg(PhaseFilterParams(), 0.3)
    immediate = rmse_deg(PhaseFilterParams(missing_scans=1), 0.3)
    print(f"d_ahead RMSE: clean {clean:.2f} deg, 30 % dropout {dropped:.2f} deg (at once: {immediate:.2f} deg)")
    assert immediate > 8.0 * clean  # the failure this guards against is real in this simulation
    assert dropped < 0.3 * immediate and dropped < 4.0 * clean


def test_constant_rate_offsets_leave_no_bias() -> None:
    """All three Defenders turn about 0.13–0.15 rad/s faster than nominal (the vehicles do not
    realize the nominal rate), for good: the carried rates converge to the offsets and d_ahead is
    unbiased, whereas the nominal-rate model (rate states pinned at 0 by vanishing rate_std and
    offset_drift_std, the old process noise 0.05) predicts the leader drifting back at 0.13 rad/s and lags behind it."""
    offsets = (0.13, 0.15, 0.12)  # ego, leader, follower: d_ahead grows 0.02 rad/s, d_behind 0.01
    new_errors, old_errors = [], []
    for seed in range(4):
        filtered, _, _, _, rates = simulate(PhaseFilterParams(), seed=20 + seed, duration=40.0, offsets=offsets)
        new_errors.append(filtered[100:])  # after 12 s
        assert np.mean(rates[100:], axis=0) == pytest.approx([0.0, 0.0], abs=0.02)
        old, _, _, _, _ = simulate(PhaseFilterParams(process_std=0.05, rate_std=1e-9, offset_drift_std=1e-9),
                                   seed=20 + seed,
                                   duration=40.0, offsets=offsets)
        old_errors.append(old[100:])
    new_bias = math.degrees(float(np.mean(np.concatenate(new_errors))))
    old_bias = math.degrees(float(np.mean(np.concatenate(old_errors))))
    print(f"d_ahead bias: carried rates {new_bias:.2f} deg, nominal-rate model {old_bias:.2f} deg")
    # 4 × 280 scans, correlated over a few scans: the new bias's standard error is about 0.1°. The
    # old one is a random-walk filter's lag behind a drift c: c·T(1 − K)/K ≈ 0.015·0.81/0.19 rad
    # ≈ 3.7° for c = 0.15 rad/s (steady gain K ≈ 0.19 at q = 0.05², R = 0.0064 rad², T = 0.1 s).
    assert abs(new_bias) < 0.4
    assert old_bias < -2.5


def test_gap_covariance_is_consistent() -> None:
    """When the truth follows the filter's own process model (Gauss–Markov neighbour rates, a common
    random-walk offset, white gap noise), the 2-dof NEES of the gaps averages to 2. The rates are
    smaller than the defaults so that no neighbour overtakes another within a run."""
    params = PhaseFilterParams(process_std=0.08, rate_std=0.1, offset_drift_std=0.02)
    runs = [simulate(params, seed, duration=20.0, markov=True) for seed in range(12)]
    nees = np.concatenate([run[3] for run in runs])
    print(f"gap NEES mean {nees.mean():.2f} (2 expected)")
    # 2160 samples correlated over ~5 scans: the mean's σ is about 0.1.
    assert 1.7 < float(nees.mean()) < 2.3
    assert float(np.mean(nees > 13.8)) < 0.01  # χ²(2) 99.9 % gate


def closed_loop(params: PhaseFilterParams, feed_commands: bool, seed: int = 5,
                law_gain: float = 0.0) -> tuple[float, float, list[float]]:
    """Three point Defenders from uneven phases (0°, 50°, 170°), each with its own filter driving
    the phase law (k_φ = 2.1, ω_d = 0.6 rad/s); actual rates lag the commands (τ = 0.3 s) and
    wander off them (Gauss–Markov, σ = 0.15 rad/s, 0.5 s: the vehicles' tracking of a manoeuvring
    target, of the order seen in the paper scenario). Each
    filter is fed its own actual rate (as odometry gives it) or, with ``feed_commands``, its command
    (the earlier model), the nominal rate and ``law_gain`` (the neighbours' k_φ, 0: unmodelled).
    Returns the filtered and raw d_ahead RMSE (deg) over the whole run, the spreading transient
    included, and the true gaps (deg) of the last 20 s."""
    rng = np.random.default_rng(seed)
    n, omega_d, dt = 3, 0.6, 0.01
    phases = np.radians([0.0, 50.0, 170.0])
    rates = np.full(n, omega_d)
    wander = np.zeros(n)
    decay = math.exp(-dt / 0.5)
    target = np.zeros(3)
    filters = [PhaseGapFilter(params) for _ in range(n)]
    filtered, raw, late = [], [], []
    for step in range(4000):
        if step % 10 == 0:
            positions = on_circle(phases, 0.5, target)
            for ego in range(n):
                target_rel, friendlies_rel = scan(positions, target, ego)
                m = measure_gaps(target_rel + rng.normal(0, SIGMA, 3),
                                 friendlies_rel + rng.normal(0, SIGMA, (n - 1, 3)), SIGMA, MIN_R)
                assert m is not None
                filters[ego].update(m)
                truth = reference_gaps(positions, target, ego)[0]
                filtered.append(wrapped(filters[ego].gaps[0] - truth))
                raw.append(wrapped(m.z[0] - truth))
                if step >= 2000:
                    late.append(math.degrees(truth))
        commands = np.array([phase_law(omega_d, f.gaps, 2.1, 3.0, 0.05) for f in filters])
        rates += (commands - rates) * (dt / 0.3)
        wander = decay * wander + 0.15 * math.sqrt(1.0 - decay * decay) * rng.standard_normal(n)
        for f, own in zip(filters, commands if feed_commands else rates + wander, strict=True):
            f.predict(dt, float(own), omega_d, law_gain)
        phases = phases + (rates + wander) * dt
    return (math.degrees(float(np.sqrt(np.mean(np.square(filtered))))),
            math.degrees(float(np.sqrt(np.mean(np.square(raw))))), late)


def test_closed_loop_with_the_phase_law() -> None:
    rmse, raw, late = closed_loop(PhaseFilterParams(), feed_commands=False)
    old, _, _ = closed_loop(PhaseFilterParams(process_std=0.05, rate_std=1e-9, offset_drift_std=1e-9),
                            feed_commands=True)
    print(f"closed loop d_ahead RMSE: filtered {rmse:.2f} deg (commands, nominal rates: {old:.2f}), raw {raw:.2f} deg")
    assert rmse < 3.0 and rmse < 0.65 * raw
    assert rmse < 0.8 * old
    # The wander keeps the formation breathing; the phase law holds it together.
    assert float(np.sqrt(np.mean(np.square(np.array(late) - 120.0)))) < 12.0
    assert min(late) > 60.0 and max(late) < 180.0


def test_neighbour_phase_law_prediction_follows_the_formation() -> None:
    """Three Defenders run the phase law on their true gaps (k_φ = 2.1, ω_d = 0.6 rad/s), noise-free,
    integrated finely (RK4, 1 ms) from uneven phases: a filter started at the ego's true gaps and fed
    its true rate predicts the gaps the ODE gives for 1.5 s when it adds the neighbours' laws (each well
    within a wide limit), and drifts off by the neighbours' corrections without them. With the default
    limit the faster neighbour's correction is clipped, so the prediction lies between the two."""
    k_phi, omega_d = 2.1, 0.6

    def rates_of(phases: np.ndarray) -> np.ndarray:
        order = np.argsort(phases % TWO_PI)
        out = np.empty(3)
        for position, ego in enumerate(order):
            leader, follower = order[(position + 1) % 3], order[(position - 1) % 3]
            ahead = (phases[leader] - phases[ego]) % TWO_PI
            behind = (phases[ego] - phases[follower]) % TWO_PI
            out[ego] = phase_law(omega_d, (ahead, behind), k_phi, 3.0, 0.05)
        return out

    start = np.array([0.0, 1.7, 3.9])  # gaps 1.7, 2.2, 2.38 rad: laws −0.32, +0.06, +0.26 rad/s
    truth = [start.copy()]
    phases, h = start.copy(), 0.001
    for step in range(1500):
        k1 = rates_of(phases)
        k2 = rates_of(phases + 0.5 * h * k1)
        k3 = rates_of(phases + 0.5 * h * k2)
        k4 = rates_of(phases + h * k3)
        phases = phases + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        if step % 10 == 9:
            truth.append(phases.copy())

    def predicted_error(limit: float, law_gain: float) -> float:
        f = PhaseGapFilter(PhaseFilterParams(neighbour_law_limit=limit))
        positions = on_circle(start, 0.5, np.zeros(3))
        target_rel, friendlies_rel = scan(positions, np.zeros(3), 0)
        m = measure_gaps(target_rel, friendlies_rel, SIGMA, MIN_R)
        assert m is not None
        f.update(m)
        worst = 0.0
        for tick in range(150):
            f.predict(0.01, float(rates_of(truth[tick])[0]), omega_d, law_gain)
            true_gaps = reference_gaps(on_circle(truth[tick + 1], 0.5, np.zeros(3)), np.zeros(3), 0)
            worst = max(worst, abs(wrapped(f.gaps[0] - true_gaps[0])), abs(wrapped(f.gaps[1] - true_gaps[1])))
        return worst

    modelled, unmodelled, clipped = predicted_error(5.0, k_phi), predicted_error(5.0, 0.0), predicted_error(0.1, k_phi)
    print(f"worst gap error over 1.5 s: neighbours' law {modelled:.4f} rad, clipped at 0.1 rad/s {clipped:.4f} rad, "
          f"none {unmodelled:.4f} rad")
    # Euler at 10 ms on rates that change by ~0.1 rad/s² leaves ~1e-3 rad; the unmodelled corrections ~0.15 rad.
    assert modelled < 5e-3
    assert unmodelled > 0.1 and modelled < 0.05 * unmodelled
    assert modelled < clipped < unmodelled
    # Off (limit 0), and with a neighbour count other than two, the law adds nothing.
    off = PhaseGapFilter(PhaseFilterParams(neighbour_law_limit=0.0))
    off.update(measurement(1.7, 2.38))
    off.predict(0.01, 0.6, 0.6, k_phi)
    assert off.gaps == pytest.approx((1.7, 2.38), abs=1e-12)
    one = PhaseGapFilter(PhaseFilterParams())
    one.update(measurement(1.7, n=1))
    one.predict(0.01, 0.6, 0.6, k_phi)
    assert one.gaps == pytest.approx((1.7, TWO_PI - 1.7), abs=1e-12)
    with pytest.raises(ValueError):
        one.predict(0.01, 0.6, 0.6, -1.0)
    # A gap unmeasured for more than two scans (the follower unseen, the leader's gap updated alone) is
    # stale: the law is left out then, and back with the next scan of both.
    stale = PhaseGapFilter(PhaseFilterParams())
    stale.update(measurement(1.7, 2.38))

    def law_step() -> float:
        before = stale.gaps[0]
        stale.predict(0.01, 0.6, 0.6, k_phi)
        return stale.gaps[0] - before

    far = TWO_PI - 1.7 - 2.38
    assert law_step() == pytest.approx(min(0.5, k_phi * (1 / 1.7 - 1 / far)) * 0.01, rel=1e-9)
    for scans in range(1, 5):
        assert stale.update(measurement(stale.gaps[0], n=1))  # fits d_ahead alone: a partial update
        assert (law_step() != 0.0) == (scans <= 2)
    assert stale.update(measurement(*stale.gaps))
    assert law_step() != 0.0


def test_neighbour_phase_law_helps_in_closed_loop() -> None:
    """The closed loop of :func:`closed_loop` (lagging, wandering vehicles spreading from 0°, 50°, 170°):
    predicting the neighbours' laws lowers the d_ahead RMSE against the truth (4 seeds)."""
    with_law = [closed_loop(PhaseFilterParams(), feed_commands=False, seed=s, law_gain=2.1)[0] for s in range(4)]
    without = [closed_loop(PhaseFilterParams(), feed_commands=False, seed=s)[0] for s in range(4)]
    print(f"closed loop d_ahead RMSE: neighbours' law {np.mean(with_law):.2f} deg, without {np.mean(without):.2f} deg")
    assert np.mean(with_law) < 0.98 * np.mean(without)  # 2.72° against 2.82°


@pytest.mark.parametrize(("reinit_after", "gate", "first", "second"),
                         [(2, 0.999, "gated", "reinit_gated"), (1, 0.999, "reinit_gated", None),
                          (2, 1.0, None, None)])
def test_the_gate_and_the_reinitialization_are_parameters(reinit_after: int, gate: float, first: str | None,
                                                          second: str | None) -> None:
    """A gap measurement 1 rad off a settled estimate is gated, and re-initializes the filter at the
    ``reinit_after_rejections``-th in a row (the filter is then at it: the next one is taken); with
    ``gate_probability`` 1 it is never gated."""
    f = PhaseGapFilter(PhaseFilterParams(gate_probability=gate, reinit_after_rejections=reinit_after))
    for _ in range(5):
        f.update(GapMeasurement((2.0, 2.2), (0.001, -0.0004, 0.001), 2))
    for expected in (first, second):
        before = dict(f.counters.counts)
        f.update(GapMeasurement((3.0, 1.2), (0.001, -0.0004, 0.001), 2))
        added = {key for key, count in f.counters.counts.items() if count != before.get(key, 0)}
        assert added == ({expected} if expected else set())


def test_bad_gate_parameters_are_refused_with_their_key() -> None:
    from target_protection.core.validation import ParameterError
    from target_protection.sim.scenario import load_scenario

    for key, value in (("gate_probability", 0.2), ("reinit_after_rejections", 0)):
        with pytest.raises(ParameterError) as info:
            load_scenario("paper", {f"defender.phase_filter.{key}": value})
        assert info.value.key.endswith(f"phase_filter.{key}")
