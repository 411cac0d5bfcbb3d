"""Posterior Cramér–Rao bound (PCRB) of a target filter's position estimate along a run's true trajectory.

**What is bounded.** The bound is that of the filter's *own* model (SPEC §3, :mod:`target_protection.core.liekf`):
the constant-velocity unicycle on SE(2) × R³ with white process noise of spectral densities
``process_std²`` (random-walk ω, v, z_g; pose noise in the body frame), observed in position (x, y, z_g)
at every scan with the sensor's noise. For a target that moved that way, no estimator that sees the
same scans can have a smaller mean squared error; for the simulated operator (piecewise-constant
commands, smoothed) the model is only an approximation, and the true trajectory is where the bound's
Jacobians are evaluated. It is the relevant yardstick for the filter because it removes model mismatch
from the comparison: RMSE / bound measures what the filter's implementation (one-fix initialization,
linearization at the estimate instead of the truth, gating) loses against what its model allows. It is
*not* a bound for the true teleop process, and a filter that knows more than the model (the ZUPT hold
knows the target is stopped) can beat it on stretches: the efficiency is ≥ 1 only on average and for
targets that follow the model.

**Recursion** (Tichavský, Muravchik & Nehorai 1998, additive Gaussian noise): in the LIEKF's error
coordinates ξ (true minus estimate, body frame), linearized along the truth,
ξ_{k+1} = Φ_k ξ_k + w_k, w_k ~ N(0, Q_k), and at a scan z = H ξ + r, r ~ N(0, R). With
D11 = Φᵀ Q⁻¹ Φ, D12 = D21ᵀ = −Φᵀ Q⁻¹, D22 = Q⁻¹ + Hᵀ R⁻¹ H (the last term at scans only),
J_{k+1} = D22 − D21 (J_k + D11)⁻¹ D12, which by the matrix inversion lemma is
J_{k+1}⁻¹ = P with P⁻ = Φ P Φᵀ + Q, P = P⁻ − P⁻Hᵀ (H P⁻ Hᵀ + R)⁻¹ H P⁻: the Riccati recursion of a
Kalman filter linearized at the true states. It is run in this covariance form, which also holds for
noise-free sensing (R = 0), where J is unbounded. Φ_k and Q_k are exp(A dt) and the Van Loan integral
for A at the *true* (ω_k, v_k) (:func:`transition_matrices`); A does not depend on the pose, and with
noise σ² per axis the body-frame rotation T R_i N_r R_iᵀ Tᵀ of the measurement noise is σ² I in every
frame, so the bound needs only the true yaw rate and speed and is the same in every Defender's odom
frame. J_0⁻¹ is the covariance the filter starts from at its first fix (which that start consumes).

**Measurement schedule.** Every scan of the Defender from its first fix on, at the capture stamps,
with the scenario's sensor σ (not the filter's assumed one: the bound is about the data). Dropouts,
field-of-view and range limits, outliers and latency only remove information, and odometry drift only
adds process noise, so under them the bound stays valid and becomes looser.

**Per run** (:func:`run_pcrb`): the bound on the 3D position RMSE over the instants the SPEC §9 metric
uses, sqrt(mean over the Defender's samples in the phase of tr P_pos) with P_pos = P at (x, y, z_g)
(the first-order covariance of the odom-frame position), for Target 1 in PHASE1 and Target 2 in PHASE2
(its unicycle description: heading = direction of the horizontal velocity, v = horizontal speed,
ω = the heading's rate), and the efficiency = measured RMSE / bound; also over the samples where the
target truly moves only (``moving_efficiency``): on ``paper`` seeds 0–49 the efficiency is 0.96 overall
and 0.995 while Target 1 moves (the ZUPT hold beats the moving model's bound while it stands: 0.73 on seed 0).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from target_protection.analysis.runlog import PHASE_CODE, FloatArray, RunLog, world_to_odom
from target_protection.core.params import TargetFilterParams
from target_protection.core.types import Phase

if TYPE_CHECKING:
    from target_protection.sim.scenario import Scenario

_NODES, _WEIGHTS = np.polynomial.legendre.leggauss(4)  # Gauss–Legendre on [−1, 1]
_SERIES_ANGLE = 0.1  # below this |ωτ|, (θ − sin θ)/θ² by its Taylor series (the closed form loses < 1e-13 above)
_SPEED_FLOOR = 1e-9  # m/s: below this Target 2's heading (velocity direction) is held
MOVING_SPEED = 0.02  # m/s: the ground filter's default ZUPT entry speed; slower, the filter may hold the target

PCRB_PHASES: dict[str, tuple[Phase, str]] = {"phase1": (Phase.PHASE1, "ground"), "phase2": (Phase.PHASE2, "intruder")}
"""Phases the bound is reported for: the phase's key in ``metrics.json`` → (phase, target tracked)."""


def _phi_entries(tau: FloatArray, omega: FloatArray, speed: FloatArray) -> tuple[FloatArray, ...]:
    """The non-trivial entries of exp(A τ) for A at (ω, v), broadcast: (Φ00 = cos θ, Φ01 = sin θ, Φ02, Φ03, Φ04,
    Φ12, Φ13, Φ14) with θ = ωτ; Φ10 = −Φ01, Φ11 = Φ00, Φ23 = τ, the rest of the identity.

    Φ02 = v(1 − cos θ)/ω, Φ03 = v(θ − sin θ)/ω², Φ04 = sin θ/ω, Φ12 = v sin θ/ω, Φ13 = v(1 − cos θ)/ω²,
    Φ14 = −(1 − cos θ)/ω (SPEC §3's A, integrated), evaluated without cancellation near θ = 0.
    """
    theta = omega * tau
    sinc = np.sinc(theta / np.pi)  # sin θ / θ
    g1 = 0.5 * np.sinc(theta / (2.0 * np.pi)) ** 2  # (1 − cos θ)/θ²
    small = np.abs(theta) < _SERIES_ANGLE
    th = np.where(small, 1.0, theta)
    t2 = theta * theta
    h_series = theta * (1.0 / 6.0 - t2 * (1.0 / 120.0 - t2 * (1.0 / 5040.0 - t2 * (1.0 / 362880.0 - t2 / 39916800.0))))
    h = np.where(small, h_series, (th - np.sin(th)) / (th * th))  # (θ − sin θ)/θ²
    f1, f2 = tau * sinc, tau * theta * g1
    return (np.cos(theta), np.sin(theta), speed * f2, speed * tau * tau * h, f1, speed * f1,
            speed * tau * tau * g1, -f2)


def transition_matrices(dt: float, yaw_rate: FloatArray, speed: FloatArray,
                        process_std: Sequence[float]) -> tuple[FloatArray, FloatArray]:
    """Φ_k = exp(A_k dt) and Q_k = ∫₀^dt exp(A_k τ) Q_c exp(A_k τ)ᵀ dτ for each (ω_k, v_k): two (K, 6, 6) arrays.

    dt s; yaw_rate rad/s and speed m/s, (K,); process_std (6,) as :class:`TargetFilterParams` (Q_c =
    diag(process_std²)). Φ in closed form; the integral by 4-node Gauss–Legendre quadrature of the
    integrand's entries, exact for its polynomial part and within ~1e-9 θ⁸ relative for θ = ω dt
    (rounding at 100 Hz): an independent evaluation of what :func:`~target_protection.core.liekf.discretize`
    computes by closed forms.
    """
    omega = np.asarray(yaw_rate, dtype=float).reshape(-1)
    v = np.asarray(speed, dtype=float).reshape(-1)
    qx, qy, qt, qw, qv, qz = np.square(np.asarray(process_std, dtype=float)).tolist()
    K = len(omega)
    Phi = np.zeros((K, 6, 6))
    c, s, a02, a03, a04, a12, a13, a14 = _phi_entries(np.asarray(dt), omega, v)
    Phi[:, 0, 0] = Phi[:, 1, 1] = c
    Phi[:, 0, 1] = s
    Phi[:, 1, 0] = -s
    Phi[:, 0, 2], Phi[:, 0, 3], Phi[:, 0, 4] = a02, a03, a04
    Phi[:, 1, 2], Phi[:, 1, 3], Phi[:, 1, 4] = a12, a13, a14
    Phi[:, 2, 2] = Phi[:, 3, 3] = Phi[:, 4, 4] = Phi[:, 5, 5] = 1.0
    Phi[:, 2, 3] = dt
    # Φ(τ) Q_c Φ(τ)ᵀ entry by entry at the nodes τ_j (columns), then Σ_j w_j (dt/2) (...)_j.
    tau = 0.5 * dt * (_NODES + 1.0)
    c, s, a02, a03, a04, a12, a13, a14 = _phi_entries(tau[None, :], omega[:, None], v[:, None])
    weights = 0.5 * dt * _WEIGHTS

    def integral(values: FloatArray) -> FloatArray:
        return np.asarray(values @ weights)

    Qd = np.zeros((K, 6, 6))
    Qd[:, 0, 0] = integral(qx * c * c + qy * s * s + qt * a02 * a02 + qw * a03 * a03 + qv * a04 * a04)
    Qd[:, 1, 1] = integral(qx * s * s + qy * c * c + qt * a12 * a12 + qw * a13 * a13 + qv * a14 * a14)
    Qd[:, 0, 1] = Qd[:, 1, 0] = integral((qy - qx) * c * s + qt * a02 * a12 + qw * a03 * a13 + qv * a04 * a14)
    Qd[:, 0, 2] = Qd[:, 2, 0] = integral(qt * a02 + qw * a03 * tau)
    Qd[:, 1, 2] = Qd[:, 2, 1] = integral(qt * a12 + qw * a13 * tau)
    Qd[:, 0, 3] = Qd[:, 3, 0] = integral(qw * a03)
    Qd[:, 1, 3] = Qd[:, 3, 1] = integral(qw * a13)
    Qd[:, 0, 4] = Qd[:, 4, 0] = integral(qv * a04)
    Qd[:, 1, 4] = Qd[:, 4, 1] = integral(qv * a14)
    Qd[:, 2, 2] = qt * dt + qw * dt**3 / 3.0
    Qd[:, 2, 3] = Qd[:, 3, 2] = 0.5 * qw * dt * dt
    Qd[:, 3, 3], Qd[:, 4, 4], Qd[:, 5, 5] = qw * dt, qv * dt, qz * dt
    return Phi, Qd


def initial_covariance(params: TargetFilterParams, measurement_std: float) -> FloatArray:
    """(6, 6) covariance the filter starts from at its first fix (``TargetLIEKF._start``): the fix's own
    variance σ² per axis, raised to initial_std² for x, y (isotropically) and z_g; θ, ω, v from initial_std."""
    p0 = np.square(np.asarray(params.initial_std, dtype=float))
    var = measurement_std * measurement_std
    diagonal = p0.copy()
    diagonal[0] = diagonal[1] = max(var, p0[0], p0[1])
    diagonal[5] = max(var, p0[5])
    return np.diag(diagonal)


def position_bound(dt: float, yaw_rate: FloatArray, speed: FloatArray, starts: Sequence[int], period: int,
                   params: TargetFilterParams, measurement_std: float) -> FloatArray:
    """(K, n) PCRB of the position MSE, tr P_pos (m²), at every sample k for each of n Defenders.

    The truth's yaw rate (rad/s) and forward speed (m/s) are sampled every dt s, (K,); Defender i's
    first fix is at sample ``starts[i]`` (negative or >= K: none) and its scans every ``period`` samples
    after it; a sample is read after that sample's scan (the posterior at scans, the prediction
    between). NaN before the first fix. ``params`` gives the model (process_std, initial_std);
    ``measurement_std`` the sensor's σ per axis, m.

    Cost: one vectorised pass for the transition matrices, a loop over scan intervals (all distinct first
    fixes at once) for the Riccati recursion, and a vectorised pass for the samples between scans.
    """
    omega = np.asarray(yaw_rate, dtype=float)
    v = np.asarray(speed, dtype=float)
    K, n = len(omega), len(starts)
    bound = np.full((K, n), np.nan)
    live = [i for i, s in enumerate(starts) if 0 <= s < K]
    if not live or period < 1:
        return bound
    # State reordered to (x, y, z_g, θ, ω, v): the measured block is the leading 3×3 (views, no copies).
    # Transitions k → k + 1 for k < K − 1, and at index K − 1 a pad (Φ = I, Q = 0) for samples past the end.
    Phi = np.empty((K, 6, 6))
    Q = np.zeros((K, 6, 6))
    Phi_k, Q_k = transition_matrices(dt, omega[:-1], v[:-1], params.process_std)
    Phi[:-1], Q[:-1] = Phi_k[:, _ORDER][:, :, _ORDER], Q_k[:, _ORDER][:, :, _ORDER]
    Phi[-1] = np.eye(6)
    # Defenders with the same first fix have the same bound (it depends on the truth and the scan times only).
    first, inverse = np.unique(np.array([starts[i] for i in live]), return_inverse=True)
    u = len(first)
    intervals = int(np.max(-(-(K - 1 - first) // period)))  # scans after the first, past the end included
    # ticks[d, m, j]: the transition index of step j of interval m from first fix d (clipped to the pad).
    ticks = (first[:, None, None] + period * np.arange(intervals)[None, :, None] + np.arange(period)[None, None, :])
    ticks = np.minimum(ticks, K - 1)
    P0 = initial_covariance(params, measurement_std)[_ORDER][:, _ORDER]
    P = np.broadcast_to(P0, (u, 6, 6)).copy()
    posterior = np.empty((u, intervals + 1, 6, 6))
    posterior[:, 0] = P
    if intervals:
        Phi_agg, Q_agg = _compose(Phi, Q, ticks, period)
        # The closing scan of these intervals lies past the end: their posterior is never read, and a
        # positive definite Q keeps S invertible there under noise-free sensing (R = 0).
        Q_agg[first[:, None] + period * np.arange(1, intervals + 1)[None, :] >= K] += np.eye(6)
        Phi_agg_t = Phi_agg.transpose(0, 1, 3, 2)
        R = measurement_std * measurement_std * np.eye(3)
        for m in range(intervals):
            P = Phi_agg[:, m] @ P @ Phi_agg_t[:, m] + Q_agg[:, m]
            # P ← P − P Hᵀ S⁻¹ H P with H P = P[:3] (S symmetric).
            P -= P[:, :, :3] @ np.linalg.solve(P[:, :3, :3] + R, P[:, :3, :])
            posterior[:, m + 1] = P
    # Each sample first + m·period + j (0 <= j < period) from the posterior of scan m, predicted j steps.
    unique = np.full((K, u), np.nan)
    columns = np.arange(u)
    _write(unique, columns, first, period, 0, np.trace(posterior[:, :, :3, :3], axis1=2, axis2=3))
    if intervals:
        P = posterior[:, :intervals].copy()
        for j in range(1, period):
            step = Phi[ticks[:, :, j - 1]]
            P = step @ P @ step.transpose(0, 1, 3, 2) + Q[ticks[:, :, j - 1]]
            _write(unique, columns, first, period, j, np.trace(P[:, :, :3, :3], axis1=2, axis2=3))
    bound[:, live] = unique[:, inverse]
    return bound


_ORDER = [0, 1, 5, 2, 3, 4]  # ξ's entries with the measured ones first


def _compose(Phi: FloatArray, Q: FloatArray, ticks: NDArray[np.intp], steps: int) -> tuple[FloatArray, FloatArray]:
    """Φ and Q of the ``steps`` steps of each scan interval composed: (d, m, 6, 6) each."""
    d, m, _ = ticks.shape
    total = np.broadcast_to(np.eye(6), (d, m, 6, 6)).copy()
    total_q = np.zeros((d, m, 6, 6))
    for j in range(steps):
        step = Phi[ticks[:, :, j]]
        total = step @ total
        total_q = step @ total_q @ step.transpose(0, 1, 3, 2) + Q[ticks[:, :, j]]
    return total, total_q


def _write(bound: FloatArray, columns: NDArray[np.intp], first: NDArray[np.intp], period: int, j: int,
           values: FloatArray) -> None:
    """bound[first[d] + m·period + j, columns[d]] = values[d, m] wherever that sample exists."""
    K = bound.shape[0]
    samples = first[:, None] + period * np.arange(values.shape[1])[None, :] + j
    keep = samples < K
    bound[samples[keep], np.broadcast_to(columns[:, None], samples.shape)[keep]] = values[keep]


def scan_period_ticks(scenario: Scenario, dt: float) -> int:
    """Samples between two scans of one Defender: the world's rounding of 1 / (rate_hz dt) (sim.world)."""
    return max(1, round(1.0 / (scenario.sensors.rate_hz * dt)))


def _first_fixes(estimates: FloatArray, latency_ticks: int) -> list[int]:
    """Per Defender: the sample of its filter's first fix (first finite estimate, less the delivery
    latency: the fix is processed at its capture stamp); −1 if the filter never starts."""
    finite = np.isfinite(estimates[..., 0])
    found = np.asarray(finite.any(axis=0)).tolist()
    first = np.argmax(finite, axis=0).tolist()
    return [max(0, k - latency_ticks) if ok else -1 for k, ok in zip(first, found, strict=True)]


def _first_scan_from(first: int, begin: int, period: int) -> int:
    """The first fix at ``first`` relative to the truth's first sample ``begin``: a filter started before the
    truth exists (on a spoofed report) counts from its first scan at or after ``begin``; −1 stays −1."""
    if first < 0:
        return -1
    if first < begin:
        first += -(-(begin - first) // period) * period
    return first - begin


def _intruder_motion(log: RunLog) -> tuple[FloatArray, FloatArray]:
    """Target 2 as a unicycle: (yaw rate rad/s, horizontal speed m/s) per sample, NaN while absent.

    The heading is the horizontal velocity's direction, held through (near-)zero speed."""
    velocity = log.intruder_velocity[:, :2]
    speed = np.hypot(velocity[:, 0], velocity[:, 1])
    present = np.isfinite(speed)
    heading = np.full(len(speed), np.nan)
    moving = present & (speed > _SPEED_FLOOR)
    if moving.any():
        index = np.where(moving, np.arange(len(speed)), -1)
        np.maximum.accumulate(index, out=index)
        valid = index >= 0
        raw = np.arctan2(velocity[:, 1], velocity[:, 0])
        heading[valid] = raw[index[valid]]
        heading[present & ~valid] = raw[moving][0]
    heading[present] = np.unwrap(heading[present])
    rate = np.full(len(speed), np.nan)
    if present.sum() >= 2:
        rate[present] = np.gradient(heading[present], log.dt)
    return rate, speed


def _phase_bound(log: RunLog, scenario: Scenario, rows: NDArray[np.bool_], target: str
                 ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(bound MSE m², squared 3D error m², true speed m/s) of one target, (K, n), (K, n), (K,), over the
    samples from the truth's first to the last of ``rows`` (NaN elsewhere)."""
    sigma = float(scenario.sensors.noise_std)
    period = scan_period_ticks(scenario, log.dt)
    latency = round(scenario.sensors.latency_s / log.dt)
    if target == "ground":
        params, estimates, position = scenario.defender.target_ground, log.est_ground, log.ground_position
        yaw_rate, speed = log.ground_yaw_rate, log.ground_speed
    else:
        params, estimates, position = scenario.defender.target_aerial, log.est_intruder, log.intruder_position
        yaw_rate, speed = _intruder_motion(log)
    mse = np.full(rows.shape, np.nan)
    # From the truth's first sample to the phase's last one (the bound is causal).
    present = np.flatnonzero(np.isfinite(yaw_rate) & np.isfinite(speed))
    if present.size:
        begin = int(present[0])
        end = min(int(present[-1]), int(np.flatnonzero(rows.any(axis=1))[-1])) + 1
        starts = [_first_scan_from(s, begin, period) for s in _first_fixes(estimates, latency)]
        mse[begin:end] = position_bound(log.dt, yaw_rate[begin:end], speed[begin:end], starts, period, params, sigma)
    error = estimates[..., :3] - world_to_odom(log.odom_from_world, position[:, None, :])
    return mse, np.einsum("kij,kij->ki", error, error), speed


def _ratio(numerator: float | None, denominator: float | None) -> float | None:
    if numerator is None or denominator is None or not denominator > 0.0:
        return None
    return numerator / denominator


def _root_mean(values: FloatArray) -> float | None:
    values = values[np.isfinite(values)]
    return math.sqrt(float(values.mean())) if values.size else None


def run_pcrb(log: RunLog, scenario: Scenario, metrics: Mapping[str, Any]) -> dict[str, Any]:
    """The PCRB document of one run: per phase of :data:`PCRB_PHASES`, per Defender (None where it does not
    apply), the bound on the target 3D RMSE over that Defender's samples in the phase (``bound_rmse_m``,
    m), the ``efficiency`` = the measured ``target_rmse_m`` of ``metrics`` (its ``metrics.json``) over
    the bound, and ``moving_efficiency``, the same over the samples where the target truly moves at
    >= MOVING_SPEED (where the filter, like the model, cannot know it is stopped).

    The model is the scenario's Defender filter profile for that target (``defender.target_ground`` or
    ``defender.target_aerial``), the noise the scenario's ``sensors.noise_std``.
    """
    result: dict[str, Any] = {"measurement_std_m": float(scenario.sensors.noise_std)}
    for key, (phase, target) in PCRB_PHASES.items():
        rows = log.phase == PHASE_CODE[phase]
        measured = metrics["phases"][key]["target_rmse_m"]
        doc: dict[str, dict[str, float | None]] = {
            field: dict.fromkeys(log.defenders) for field in ("bound_rmse_m", "efficiency", "moving_efficiency")}
        if rows.any():
            mse, squared_error, speed = _phase_bound(log, scenario, rows, target)
            moving = speed >= MOVING_SPEED
            for i, name in enumerate(log.defenders):
                bound = _root_mean(mse[rows[:, i], i])
                doc["bound_rmse_m"][name] = bound
                doc["efficiency"][name] = _ratio(measured.get(name), bound)
                both = rows[:, i] & moving & np.isfinite(mse[:, i]) & np.isfinite(squared_error[:, i])
                doc["moving_efficiency"][name] = _ratio(_root_mean(squared_error[both, i]),
                                                        _root_mean(mse[both, i]))
        result[key] = doc
    return result


def summarize_pcrb(runs: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Across runs' :func:`run_pcrb` documents, per phase: mean, min, max of the per-run mean over
    Defenders of the bound (m) and of the efficiencies, and the number of runs that have them."""
    summary: dict[str, Any] = {}
    for key in PCRB_PHASES:
        phase: dict[str, Any] = {}
        for field in ("bound_rmse_m", "efficiency", "moving_efficiency"):
            per_run = [float(np.mean(values)) for run in runs
                       if (values := [v for v in run[key][field].values() if v is not None])]
            phase[field] = ({"mean": float(np.mean(per_run)), "min": float(np.min(per_run)),
                             "max": float(np.max(per_run)), "runs": len(per_run)} if per_run else None)
        summary[key] = phase
    return summary
