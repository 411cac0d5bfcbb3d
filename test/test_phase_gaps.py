"""Phase-gap measurement and filter (SPEC §4): geometry, association, noise model, filtering."""

from __future__ import annotations

import math

import numpy as np
import pytest

from target_protection.core.encirclement import phase_law
from target_protection.core.params import PhaseFilterParams
from target_protection.core.phase_gaps import GapMeasurement, PhaseGapFilter, measure_gaps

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


def test_predict_uses_rates_and_process_noise() -> None:
    params = PhaseFilterParams(process_std=0.1)
    f = PhaseGapFilter(params)
    f.update(measurement(2.0, 2.2))
    p0 = f.covariance
    for _ in range(100):
        f.predict(0.01, own_rate=1.3, neighbour_rate=1.0)
    assert f.gaps == pytest.approx((2.0 - 0.3, 2.2 + 0.3))
    q = 0.1**2 * 1.0
    assert f.covariance == pytest.approx((p0[0] + q, p0[1] - q / 2, p0[2] + q))
    one = PhaseGapFilter(params)
    one.update(measurement(1.0, n=1))
    for _ in range(100):
        one.predict(0.01, own_rate=0.5, neighbour_rate=1.0)
    assert one.gaps == pytest.approx((1.5, TWO_PI - 1.5))
    var_a, cov, var_b = one.covariance
    assert cov == pytest.approx(-var_a) and var_b == pytest.approx(var_a)
    with pytest.raises(ValueError):
        f.predict(-0.01, 0.0, 0.0)
    with pytest.raises(ValueError):
        f.predict(0.01, math.nan, 0.0)


def test_update_is_the_kalman_update() -> None:
    """One 2-D update against the matrix form K = P S⁻¹, x⁺ = x + K y, P⁺ = (I − K) P."""
    f = PhaseGapFilter(PhaseFilterParams(initial_std=0.1))
    f.update(measurement(2.0, 2.1))
    for _ in range(10):
        f.predict(0.01, 0.9, 1.0)
    x = np.array(f.gaps)
    P = as_matrix(f.covariance)
    m = measurement(2.05, 2.0, var=0.005, cov=-0.002)
    R = as_matrix(m.covariance)
    K = P @ np.linalg.inv(P + R)
    assert f.update(m)
    assert np.array(f.gaps) == pytest.approx(x + K @ (np.array(m.z) - x), abs=1e-12)
    assert as_matrix(f.covariance) == pytest.approx((np.eye(2) - K) @ P, abs=1e-15)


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
        f.predict(0.01, own_rate=1.5, neighbour_rate=1.0)  # we gain 0.5 rad/s: 0.6 rad → 0 at 1.2 s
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


def test_neighbour_loss_and_gain_reinitialize_at_once() -> None:
    four, three = formation(4), formation(4)[[0, 2, 3]]
    f = settled_filter(four)
    assert f.gaps == pytest.approx((math.pi / 2, math.pi / 2), abs=1e-6)
    # The leader is lost: three friendlies → two, gap ahead 90° → 180°.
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
    # It comes back, into a settled filter: re-initialized at once.
    assert f.update(measured(four))
    assert f.counters["reinit_neighbour_change"] == 3
    assert f.gaps == pytest.approx((math.pi / 2, math.pi / 2), abs=1e-12) and f.n_neighbours == 3
    # Three Defenders → two: the one-neighbour structure.
    g = settled_filter(formation(3))
    assert g.update(measured(formation(3)[:2]))
    assert g.counters["reinit_neighbour_mode"] == 1 and g.n_neighbours == 1
    assert g.gaps == pytest.approx((TWO_PI / 3, TWO_PI * 2 / 3), abs=1e-9)
    assert g.covariance[1] == -g.covariance[0]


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


def simulate_known_rates(process_std: float, seed: int, duration: float = 30.0, rate_noise: float = 0.0,
                         rates: tuple[float, float, float] = (1.0, 1.01, 0.99),
                         ) -> tuple[Series, Series, Series, Series]:
    """Three Defenders on r = 0.5 m at known, slightly different rates; Defender 0's filter.

    Scans at 10 Hz (σ = 0.02 m per axis), prediction at 100 Hz with the own rate and the
    neighbours' nominal rate (1 rad/s). ``rate_noise`` (rad/√s) adds white noise to every actual rate.
    Returns, at each scan, the filtered and raw d_ahead errors, the raw variance R_aa predicted
    by measure_gaps, and the NEES of the gap estimate.
    """
    rng = np.random.default_rng(seed)
    nominal = 1.0
    phases = TWO_PI * np.arange(3) / 3 + rng.normal(0, 0.1, 3)
    target = np.array([0.4, -0.3, 0.0])
    f = PhaseGapFilter(PhaseFilterParams(process_std=process_std))
    filtered, raw, raw_var, nees = [], [], [], []
    dt = 0.01
    for step in range(int(duration / dt)):
        if step % 10 == 0:
            positions = on_circle(phases, 0.5, target)
            target_rel, friendlies_rel = scan(positions, target, 0)
            m = measure_gaps(target_rel + rng.normal(0, SIGMA, 3),
                             friendlies_rel + rng.normal(0, SIGMA, (2, 3)), SIGMA, MIN_R)
            assert m is not None
            f.update(m)
            true_gaps = reference_gaps(positions, target, 0)
            if step * dt >= 2.0:
                error = np.array([wrapped(f.gaps[0] - true_gaps[0]), wrapped(f.gaps[1] - true_gaps[1])])
                filtered.append(error[0])
                raw.append(wrapped(m.z[0] - true_gaps[0]))
                raw_var.append(m.covariance[0])
                nees.append(float(error @ np.linalg.solve(as_matrix(f.covariance), error)))
        f.predict(dt, own_rate=rates[0], neighbour_rate=nominal)
        phases = phases + np.array(rates) * dt + rate_noise * math.sqrt(dt) * rng.standard_normal(3)
    return np.array(filtered), np.array(raw), np.array(raw_var), np.array(nees)


def test_filtered_gaps_beat_raw_measurements() -> None:
    filtered, raw, raw_var, _ = simulate_known_rates(PhaseFilterParams().process_std, seed=11)
    rmse_filtered = math.degrees(float(np.sqrt(np.mean(filtered**2))))
    rmse_raw = math.degrees(float(np.sqrt(np.mean(raw**2))))
    print(f"d_ahead RMSE: filtered {rmse_filtered:.2f} deg, raw {rmse_raw:.2f} deg")
    # The raw error is what the geometry predicts (≈ σ√(3 − 2 cos d)/r, 4.6° at 120°): 290 scans.
    assert rmse_raw == pytest.approx(math.degrees(math.sqrt(float(raw_var.mean()))), rel=0.12)
    assert rmse_filtered < 0.4 * rmse_raw
    assert rmse_filtered < 3.0


def test_gap_covariance_is_consistent() -> None:
    """When the truth follows the filter's own process model (each Defender's rate error white
    with density q/2, so each gap's is q with correlation −½), the NEES averages to 2."""
    process_std = 0.05
    nees = np.concatenate([simulate_known_rates(process_std, seed, duration=20.0, rate_noise=process_std / math.sqrt(2),
                                                rates=(1.0, 1.0, 1.0))[3]
                           for seed in range(12)])
    print(f"gap NEES mean {nees.mean():.2f} (2 expected)")
    # 2160 samples correlated over ~5 scans: the mean's σ is about 0.1 (60 seeds give 1.98).
    assert 1.7 < float(nees.mean()) < 2.3
    assert float(np.mean(nees > 13.8)) < 0.01  # χ²(2) 99.9 % gate


def test_closed_loop_with_the_phase_law() -> None:
    """Three point Defenders from uneven phases (0°, 50°, 170°), each with its own filter driving
    the phase law (k_φ = 2.1, ω_d = 0.6 rad/s); actual rates lag the commands (τ = 0.3 s), the
    filters are fed the commands and the nominal rate only. Filtered d_ahead RMSE over the whole
    run, the spreading transient included, ≤ 3°."""
    rng = np.random.default_rng(5)
    n, omega_d, dt = 3, 0.6, 0.01
    phases = np.radians([0.0, 50.0, 170.0])
    rates = np.full(n, omega_d)
    target = np.zeros(3)
    filters = [PhaseGapFilter(PhaseFilterParams()) for _ in range(n)]
    filtered, raw = [], []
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
        commands = [phase_law(omega_d, f.gaps, 2.1, 3.0, 0.05) for f in filters]
        for f, command in zip(filters, commands, strict=True):
            f.predict(dt, command, omega_d)
        rates += (np.array(commands) - rates) * (dt / 0.3)
        phases = phases + rates * dt
    rmse_filtered = math.degrees(float(np.sqrt(np.mean(np.square(filtered)))))
    rmse_raw = math.degrees(float(np.sqrt(np.mean(np.square(raw)))))
    print(f"closed loop d_ahead RMSE: filtered {rmse_filtered:.2f} deg, raw {rmse_raw:.2f} deg")
    assert rmse_filtered < 3.0 and rmse_filtered < 0.5 * rmse_raw
    final = [reference_gaps(on_circle(phases, 0.5, target), target, ego)[0] for ego in range(n)]
    assert np.degrees(final) == pytest.approx([120.0] * 3, abs=3.0)
