"""Posterior Cramér–Rao bound (PCRB) of a target filter's position estimate along a run's true trajectory.

**What is bounded.** The bound is that of the filter's *own* model (SPEC §3, :mod:`target_protection.core.liekf`):
the constant-velocity unicycle on SE(2) × R³ with white process noise of spectral densities
``process_std²`` (random-walk ω, v, z_g; pose noise in the body frame), observed in position (x, y, z_g)
at the scans that delivered it, with the sensor's noise. For a target that moved that way, no estimator
that sees the same scans can have a smaller mean squared error; for the simulated operator (piecewise-constant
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

**Measurement schedule.** The realized one: an update at the capture stamp of every scan that delivered
that target's point to that Defender (the run log's ``ground_fix_stamps`` / ``intruder_fix_stamps``), from
the first such scan on, with the scenario's sensor σ (not the filter's assumed one: the bound is about the
data), read at each sample with the fixes *delivered* by then (``ground_fix_delivered`` /
``intruder_fix_delivered``; :func:`known_fixes`): under sensor latency the estimate at a sample can have
used only those, so the bound there is the posterior at the newest of them predicted to the sample.
Campaign, seeds 0–19, ``latency`` (50 ms), Target 1 in PHASE1: bound 0.0231 m (0.0202 m crediting each fix
at its capture), RMSE 0.0239 m, efficiency 1.04 (1.19 against the capture-time bound; ``paper`` 1.04): the
latency costs the information it withholds and no more. Dropouts lose points independently of the state and
the noise, so the bound conditioned on which scans delivered stays valid, and it charges their information
loss to the data, not to the filter (every-scan updates would credit the filter with fixes it never got).
Field-of-view and range losses depend on the geometry, so weakly on past estimates through the Defenders'
flight; conditioning on them is the usual detection-sequence bound (exact for the flight taken as given).
Outliers (counted as fixes), latency jitter (a fix overtaken in delivery counts from the later one's
arrival) and odometry drift (process noise the model leaves out) make the bound looser, never invalid.

**Per run** (:func:`run_pcrb`): the bound on the 3D position RMSE over the instants the SPEC §9 metric
uses, sqrt(mean over the Defender's samples in the phase of tr P_pos) with P_pos = P at (x, y, z_g)
(the first-order covariance of the odom-frame position), for Target 1 in PHASE1 and Target 2 in PHASE2
(its unicycle description: heading = direction of the horizontal velocity, v = horizontal speed,
ω = the heading's rate), and the efficiency = measured RMSE / bound; also over the samples where the
target truly moves only (``moving_efficiency``). Campaign, seeds 0–19, Target 1 in PHASE1: ``paper`` bound
0.0209 m (the every-scan one to rounding: no scan loses Target 1), RMSE 0.0211 m, efficiency 1.01 (1.02
while it moves); ``dropout`` bound 0.0266 m (1.27× the every-scan one, 1.21–1.44 over runs), RMSE
0.0280 m, efficiency 1.06 (1.07; 1.34 against every scan). Target 2 in PHASE2: efficiency 0.77 in both
(the aerial profile's inflated process noise makes its model's bound loose for the smooth attacker).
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


def scheduled_bound(dt: float, yaw_rate: FloatArray, speed: FloatArray, fixes: NDArray[np.bool_],
                    params: TargetFilterParams, measurement_std: float,
                    known: NDArray[np.intp] | None = None) -> FloatArray:
    """(K, n) PCRB of the position MSE, tr P_pos (m²), at every sample k for each of n measurement schedules.

    The truth's yaw rate (rad/s) and forward speed (m/s) are sampled every dt s, (K,); ``fixes`` (K, n)
    marks the samples at which schedule i has a position fix (a scan captured then that delivered the
    target's point). Schedule i starts at its first fix from :func:`initial_covariance` (that start
    consumes the fix), then is predicted every sample and updated at each later fix; a sample is read
    after its fix. NaN before the first fix and in schedules without one. ``params`` gives the model
    (process_std, initial_std); ``measurement_std`` the sensor's σ per axis, m.

    ``known`` (K, n): at each sample, the fix sample of the newest fix that has reached the estimator by then
    (−1: none yet; :func:`known_fixes`). Sensor latency delivers a fix after its capture: the estimate at
    sample k can then use the fixes up to ``known[k]`` only, and the bound at k is the posterior at
    ``known[k]`` predicted to k (NaN while none is known). None: every fix is known at its capture.

    Cost: one vectorised pass for the transition matrices, then one loop over the samples from the
    earliest first fix, all distinct schedules at once (the truth, hence Φ and Q, is shared); under latency
    also the posteriors of the fixes in flight, predicted alongside.
    """
    omega = np.asarray(yaw_rate, dtype=float)
    v = np.asarray(speed, dtype=float)
    fixes = np.asarray(fixes, dtype=bool)
    K, n = fixes.shape
    if len(omega) != K or len(v) != K:
        raise ValueError(f"yaw_rate and speed need the schedule's {K} samples, have {len(omega)} and {len(v)}")
    if known is not None and np.array_equal(known, _newest_fixes(fixes)):
        known = None  # every fix known at its capture: the plain recursion
    bound = np.full((K, n), np.nan)
    live = np.flatnonzero(fixes.any(axis=0))
    if not live.size:
        return bound
    # Identical schedules share one recursion.
    stacked = fixes[:, live].astype(np.intp) if known is None else np.vstack((fixes[:, live], known[:, live]))
    unique_columns, inverse = np.unique(stacked, axis=1, return_inverse=True)
    schedules = unique_columns[:K].astype(bool)
    first = np.argmax(schedules, axis=0)
    begin = int(first.min())
    first_fix = first.tolist()
    # State reordered to (x, y, z_g, θ, ω, v): the measured block is the leading 3×3 (slices are views).
    Phi, Q = transition_matrices(dt, omega[begin:-1], v[begin:-1], params.process_std)
    Phi, Q = Phi[:, _ORDER][:, :, _ORDER], Q[:, _ORDER][:, :, _ORDER]
    Phi_t = np.ascontiguousarray(Phi.transpose(0, 2, 1))
    P0 = initial_covariance(params, measurement_std)[_ORDER][:, _ORDER]
    R = measurement_std * measurement_std * np.eye(3)
    # Per sample with a fix somewhere: the schedules that start there, and those updated there.
    events: dict[int, tuple[list[int], list[int]]] = {}
    samples, columns = np.nonzero(schedules)
    for k, c in zip(samples.tolist(), columns.tolist(), strict=True):
        events.setdefault(k, ([], []))[0 if k == first_fix[c] else 1].append(c)
    count = schedules.shape[1]
    P = np.broadcast_to(P0, (count, 6, 6)).copy()
    flight = None if known is None else _InFlight(schedules, unique_columns[K:].astype(np.intp))
    position = np.empty((K - begin, count, 3, 3))
    for k in range(begin, K):
        if k > begin:
            j = k - 1 - begin
            P = Phi[j] @ P @ Phi_t[j] + Q[j]
            if flight is not None:
                flight.predict(Phi[j], Phi_t[j], Q[j])
        event = events.get(k)
        if event is not None:
            started, updated = event
            if started:
                P[started] = P0  # schedules not started yet were predicted from P0 too: reset them
            if updated:
                # P ← P − C S⁻¹ Cᵀ with C = P Hᵀ = P[:, :3]; symmetrized, as the subtraction is not exactly.
                C = P[updated, :, :3]
                posterior = P[updated] - C @ np.linalg.solve(C[:, :3] + R, C.transpose(0, 2, 1))
                P[updated] = 0.5 * (posterior + posterior.transpose(0, 2, 1))
            if flight is not None:
                flight.capture(k, started + updated, P)
        position[k - begin] = (P if flight is None else flight.read(k))[:, :3, :3]
    unique = np.trace(position, axis1=2, axis2=3)
    unique[np.arange(K - begin)[:, None] < (first - begin)[None, :]] = np.nan
    bound[begin:, live] = unique[:, inverse]
    return bound


def _newest_fixes(fixes: NDArray[np.bool_]) -> NDArray[np.intp]:
    """(K, n): at each sample the newest fix sample at or before it (−1: none), i.e. every fix known at capture."""
    K = fixes.shape[0]
    newest = np.where(fixes, np.arange(K)[:, None], -1)
    return np.maximum.accumulate(newest, axis=0)


class _InFlight:
    """The posteriors of the fixes captured but not yet known (sensor latency), predicted every sample, and
    each schedule's readout: the posterior at its newest known fix, predicted to the current sample."""

    def __init__(self, schedules: NDArray[np.bool_], known: NDArray[np.intp]) -> None:
        count = schedules.shape[1]
        # Room for every fix captured after the newest known one, and that one.
        captured = np.cumsum(schedules, axis=0)
        known_count = np.where(known >= 0, captured[np.maximum(known, 0), np.arange(count)], 0)
        self._depth = int((captured - known_count).max()) + 1
        self._known: NDArray[np.intp] = known
        self._posterior: FloatArray = np.full((count, self._depth, 6, 6), np.nan)
        self._sample: NDArray[np.intp] = np.full((count, self._depth), -1, dtype=np.intp)
        self._slot: NDArray[np.intp] = np.zeros(count, dtype=np.intp)
        self._readout: FloatArray = np.full((count, 6, 6), np.nan)
        self._shown: NDArray[np.intp] = np.full(count, -1, dtype=np.intp)

    def predict(self, Phi: FloatArray, Phi_t: FloatArray, Q: FloatArray) -> None:
        self._posterior = Phi @ self._posterior @ Phi_t + Q
        self._readout = Phi @ self._readout @ Phi_t + Q

    def capture(self, k: int, columns: list[int], P: FloatArray) -> None:
        """The schedules ``columns`` took a fix at sample k: keep their posteriors ``P[columns]``."""
        slots = self._slot[columns]
        self._posterior[columns, slots] = P[columns]
        self._sample[columns, slots] = k
        self._slot[columns] = (slots + 1) % self._depth

    def read(self, k: int) -> FloatArray:
        """(count, 6, 6): each schedule's covariance given the fixes known at sample k (NaN before the first)."""
        newest = self._known[k]
        for c in np.flatnonzero(newest != self._shown).tolist():
            slot = np.flatnonzero(self._sample[c] == newest[c])
            if newest[c] >= 0 and not slot.size:
                raise ValueError(f"schedule {c}: fix at sample {newest[c]} known at {k} but not kept")
            self._readout[c] = self._posterior[c, slot[0]] if newest[c] >= 0 else np.nan
        self._shown = newest.copy()
        return self._readout


def position_bound(dt: float, yaw_rate: FloatArray, speed: FloatArray, starts: Sequence[int], period: int,
                   params: TargetFilterParams, measurement_std: float) -> FloatArray:
    """:func:`scheduled_bound` on the every-scan schedule: Defender i's fixes at sample ``starts[i]``
    (negative or >= K: none) and every ``period`` samples after it — the bound of a Defender that loses
    no scan, the reference a realized schedule's information loss is measured against."""
    K = len(yaw_rate)
    fixes = np.zeros((K, len(starts)), dtype=bool)
    for i, start in enumerate(starts):
        if 0 <= start < K:
            fixes[start::period, i] = True
    return scheduled_bound(dt, yaw_rate, speed, fixes, params, measurement_std)


_ORDER = [0, 1, 5, 2, 3, 4]  # ξ's entries with the measured ones first


def fix_schedule(t: FloatArray, stamps: Sequence[FloatArray]) -> NDArray[np.bool_]:
    """(K, n) schedule of :func:`scheduled_bound` from n Defenders' fix capture stamps (s): True at the
    sample of ``t`` (K,) (s, increasing, uniform) nearest each stamp, if within half a sample period
    (stamps outside the log are dropped)."""
    fixes = np.zeros((len(t), len(stamps)), dtype=bool)
    for i, defender_stamps in enumerate(stamps):
        fixes[_nearest_samples(t, np.asarray(defender_stamps, dtype=float))[0], i] = True
    return fixes


def known_fixes(t: FloatArray, stamps: Sequence[FloatArray], delivered: Sequence[FloatArray]) -> NDArray[np.intp]:
    """(K, n) ``known`` of :func:`scheduled_bound` from n Defenders' fix capture stamps and the times (s) each
    fix reached the Defender: at each sample of ``t``, the sample of the newest fix (by capture) delivered at
    or before it, −1 before any. Delivery order may differ from capture order (latency jitter): a fix counts
    as known once any later-captured one has arrived, which credits the estimator with fixes still in flight
    (a looser bound, never an invalid one)."""
    K = len(t)
    known = np.full((K, len(stamps)), -1, dtype=np.intp)
    for i, (defender_stamps, defender_delivered) in enumerate(zip(stamps, delivered, strict=True)):
        if len(defender_stamps) != len(defender_delivered):
            raise ValueError(f"Defender {i}: {len(defender_stamps)} fix stamps but {len(defender_delivered)} "
                             "delivery times")
        captured, inside = _nearest_samples(t, np.asarray(defender_stamps, dtype=float))
        # The first sample at or after the delivery (1 µs of rounding allowed): a sample's estimate holds the
        # fixes delivered by its time; never before the capture (a receive clock mapped onto the stamps' by
        # one offset, as a bag's, may drift ahead of them).
        arrived = np.searchsorted(t, np.asarray(defender_delivered, dtype=float)[inside] - 1e-6)
        arrived = np.maximum(arrived, captured)
        keep = arrived < K
        np.maximum.at(known[:, i], arrived[keep], captured[keep])
    return np.maximum.accumulate(known, axis=0)


def _nearest_samples(t: FloatArray, stamps: FloatArray) -> tuple[NDArray[np.intp], NDArray[np.bool_]]:
    """The sample of ``t`` nearest each stamp within half a sample period, and which stamps have one."""
    K = len(t)
    half = 0.5 * (float(t[1] - t[0]) if K > 1 else 0.01)
    k = np.searchsorted(t, stamps - half)  # the first sample at or after s − half: the nearest, ties low
    inside = k < K
    inside[inside] = t[k[inside]] <= stamps[inside] + half
    return k[inside], inside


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
    if target == "ground":
        params, estimates, position = scenario.defender.target_ground, log.est_ground, log.ground_position
        yaw_rate, speed = log.ground_yaw_rate, log.ground_speed
        stamps, delivered = log.ground_fix_stamps, log.ground_fix_delivered
    else:
        params, estimates, position = scenario.defender.target_aerial, log.est_intruder, log.intruder_position
        yaw_rate, speed = _intruder_motion(log)
        stamps, delivered = log.intruder_fix_stamps, log.intruder_fix_delivered
    mse = np.full(rows.shape, np.nan)
    # From the truth's first sample to the phase's last one (the bound is causal); fixes before the truth
    # exists (spoofed reports) carry no information about it.
    present = np.flatnonzero(np.isfinite(yaw_rate) & np.isfinite(speed))
    if present.size:
        begin = int(present[0])
        end = min(int(present[-1]), int(np.flatnonzero(rows.any(axis=1))[-1])) + 1
        fixes, known = fix_schedule(log.t[begin:end], stamps), known_fixes(log.t[begin:end], stamps, delivered)
        mse[begin:end] = scheduled_bound(log.dt, yaw_rate[begin:end], speed[begin:end], fixes, params, sigma, known)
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
