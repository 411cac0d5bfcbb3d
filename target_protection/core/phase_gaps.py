"""Phase gaps to the neighbours on the encirclement circle (SPEC §4, paper §III-B).

A Defender sees the target and its fellow Defenders as unlabelled relative points. From one scan
:func:`measure_gaps` derives the counter-clockwise phase gap to the nearest Defender ahead
(``d_ahead``, to the leader) and behind (``d_behind``, to the follower), both around the target, with
the full measurement covariance of the two gaps; :class:`PhaseGapFilter` is the Kalman filter on
x = [d_ahead, d_behind, β_k, β_j, c] (the gaps and the neighbours' rate deviations) that
smooths them between 10 Hz scans and predicts them at 100 Hz; :func:`own_angular_rate` gives the
Defender's own measured rate about the target that the prediction uses.

Frames: every input vector is a relative position in the Defender's ``odom`` *orientation* (the
brain passes ``R m``, the body-frame measurement rotated by its odometry attitude) and relative to
the Defender itself, in m. Only horizontal components enter: the gaps are angles about the vertical
through the target. Angles are in rad, rates in rad/s, times in s.

Decisions (beyond the paper):

* **Association.** No labels: each scan, every friendly is projected on the circle around the target
  and its CCW angle ``a`` from the ego's radial vector is taken; the leader has the smallest ``a``,
  the follower the largest (smallest CW angle). A lost or added Defender changes them at once.
  Large swarms may restrict the neighbours to a radial band around the own radius
  (``radial_band``, see :func:`measure_gaps`): when a swarm of 100 gathers round Target 2, those
  still flying to their places outside the circle would otherwise crowd the gaps of those on it.
  The association is one pass over the friendlies, O(k) per scan.
* **Measurement noise.** z is linearized in the three raw vectors it uses (each σ² I₃): with
  g(v) = perp(v)/|v|² the gradient of a vector's angle, δd_ahead = g_k·δf_k + (g_i − g_k)·δt and
  δd_behind = −g_j·δf_j + (g_j − g_i)·δt, δt the shared target-vector noise. Hence
  var = σ²(1/r_k² + |g_i − g_k|²) → σ²(3 − 2 cos d)/r² on a circle, and the two gaps correlate
  through δt (−0.375 at n = 3).
* **Centre (decision; SPEC §4 measures about the raw target vector).** Three quarters of a raw gap's
  variance is the target vector's (σ²·2(1 − cos d)/r² of σ²(3 − 2 cos d)/r²), and the target filter
  knows the target better than one scan does, but its error is correlated over ~0.3 s and, horizontally,
  still ~15 mm per axis (Phase 1): gaps about it alone are no better in Phase 1 (its error alone gives
  ≈ 3.0° of d_ahead error, checked on seeds 1000–1001), though better in Phase 2. :func:`gap_centre`
  measures about a blend, weight ``raw_centre_weight`` α on the raw vector and 1 − α on the filter's
  position at the scan's stamp (the filter has just taken the scan; for a delayed one, its mean at that
  stamp: :meth:`~target_protection.core.liekf.TargetLIEKF.mean_at`), with variance α²σ² + (1 − α)²``estimate_std``² in R
  (the two errors taken independent; ``estimate_std`` is an effective σ, tuned with α). The own phase
  of the controller is about the filtered target too (SPEC §2). Replayed on seeds 1000–1003 (gaps
  against the truth, the recorded closed-loop inputs): α = 1 (raw), 0 (filter only), 0.5, 0.35 gave
  Phase 1 3.45°, 3.38°, 3.30°, 3.28° and Phase 2 3.25°, 2.86°, 3.06°, 2.99°. Closed loop with
  α = 0.35 and ``rate_std`` 0.15 (seeds 1000–1019): Phase 1 3.31° → 3.13°, Phase 2 3.25° → 2.95°.
  Re-tuned with the neighbours' phase law (closed loop, seeds 1000–1039): α = 0.2, 0.35, 0.5, 0.65, 0.8 gave
  Phase 1 3.153°, 3.091°, 3.070°, 3.074°, 3.087° but Phase 2 2.710°, 2.770°, 2.881°, 2.941°, 3.027°, so each
  target has its own weight (``raw_centre_weight`` 0.5, now 0.6, about Target 1,
  ``raw_centre_weight_intruder`` 0.0 about Target 2; Phase 2 with 0.2, 0.1, 0.0: 2.759°, 2.727°, 2.704°;
  seeds 0–49: Phase 1 3.033° → 3.026°, Phase 2 2.672° → 2.542°). Why they differ, as far as measured:
  Target 2's filter error decorrelates twice as fast (horizontal autocorrelation 0.56 / 0.27 at 0.1 / 0.2 s,
  against Target 1's 0.73 / 0.53; 13.5 and 14.6 mm per axis, seeds 1000–1007), so the gap filter, which
  averages over a few scans only, averages it down as it does the raw noise, which is larger (20 mm): there
  the raw vector only adds noise. Tried without gain: the
  filter's *prior* at the stamp instead of its posterior (Phase 1 3.31° at α 0.35, 3.16° at 0.5: the
  prior lacks the scan), R from the filter's actual covariance, (1 − α²)P + α²σ², P the posterior's, whose
  cross-covariance with the scan's noise is P itself (3.093°), and shifting the gap state by the jump of the
  filter's position at each update (3.13°). **Outliers**: a target point far outside its filter's gate
  (NIS > ``centre_outlier_nis``, brain) is left out of the centre (α = 0 for that scan): with α = 0.5 an
  outlying point would move the gaps by half its offset (``outliers`` scenario, Phase 1 11.5° at α 0.35,
  14.5° at 0.5, 6.9° with the rule; seeds 1000–1009). Not every refused point: the filter's 0.999 gate also refuses
  true points of a lagging track (NIS 17–20 in ``paper``, against 1600–8400 for the 1–2 m outliers), and
  leaving those out too cost 0.02° in Phase 1. Then ``estimate_std`` 0.019 → 0.03 m with α 0.5 → 0.6 (a
  grid over both, closed loop, seeds 1000–1039, in params.py): Phase 1 3.070° → 3.058°, Phase 2 2.704° → 2.640°.
* **Prediction with carried rates** (SPEC §4 allows "carry gap rates in the state"):
  ḋ_ahead = ω_k − ω_i = ω_d + c + β_k − ω_i and ḋ_behind = ω_i − ω_j = ω_i − ω_d − c − β_j, with
  ω_i the Defender's *measured* own rate about the target (odometry velocity against the target
  filter's velocity, :func:`own_angular_rate`), ω_d the nominal rate, and the neighbours'
  deviations from it split into β_k, β_j, first-order Gauss–Markov (stationary σ ``rate_std``,
  correlation time ``rate_time_constant`` τ: the formation's own, mean-reverting wobble), and c, a
  slow random walk common to both (``offset_drift_std``: the swarm turning at another rate than
  the nominal one, which a Markov state alone would pull back to ω_d and so bias the gaps). Why: the
  earlier model (own *commanded* rate, neighbours at exactly ω_d) is wrong whenever the vehicles do
  not realize those rates (lag, a turning or accelerating target, the neighbours' own phase-law
  corrections); with a small process noise that model error became a bias of up to ±10° for
  minutes, with a large one the filter stopped filtering. White gap-rate noise ``process_std²`` per
  gap (residual own-rate error, shared by both gaps with opposite signs: correlation −½) remains.
  The mean is predicted every tick; the covariance lazily at the next update, in closed form over
  the elapsed time (the model is linear time-invariant, so this equals tick-by-tick propagation).
  Tuned by replaying recorded closed-loop runs (seeds 1000–1009; a random walk for β instead of
  the Markov model was 0.2° worse in Phase 1, the tuning is flat within ±0.05° around the
  defaults) and checked in closed loop: d_ahead RMSE over seeds 1000–1039, Phase 1 4.64° → 3.30°,
  Phase 2 4.69° → 3.15°. Re-tuned later (replays of seeds 1000–1003, then closed loop):
  ``rate_std`` 0.25 → 0.15 rad/s (Phase 1 −0.08°; smaller process noise throughout was worse). What
  remains is steady, not transient (the error is flat over the time since phase entry, and yaw
  control has no part in it: the measurement is rotation-invariant under all-round view): the
  neighbours' rates wander off nominal by ≈ 0.2 rad/s RMS, correlated over only ≈ 0.25 s, mostly
  because every Defender feeds its own target-velocity error forward (nominal rates of two
  Defenders differ by ≈ 0.1 rad/s RMS), and the own measured rate is off the true one by ≈ 0.1
  rad/s for the same reason. The rate states cannot follow that from 10 Hz gaps (their estimate
  leaves the rate error as it is); replayed with the true gap rate instead, d_ahead RMSE would be
  1.6° (Phase 1), so the filter is rate-limited, not noise-limited.
* **Neighbours' phase law** (``law_gain``, ``neighbour_law_limit``). The leader and the follower run the
  same phase law as the ego, and with two neighbours (n = 3) the ego knows their gaps: the leader's are
  (2π − d_ahead − d_behind, d_ahead), the follower's (d_behind, 2π − d_ahead − d_behind). The prediction
  adds their corrections u_k = k_φ(1/d_ahead − 1/d_far), u_j = k_φ(1/d_far − 1/d_behind) from the
  estimated gaps, each clipped to ±``neighbour_law_limit``: unclipped, the entry into Phase 2 (a
  neighbour still arriving runs no law; a far-off one saturates at ω_max) cost 2° of Phase-2 RMSE in
  replays. Only the mean takes it; the covariance keeps the linear model (the law's Jacobian, about
  −1/s on the gap, would only shrink P: conservative). Why: before, the neighbours' corrections were
  left to β, which 10 Hz gaps cannot estimate. Replayed on recorded closed-loop runs (seeds 1000–1015),
  limit 0.1/0.3/0.5/0.7/1.0 rad/s and unclipped: 0.5 is best in Phase 2 and flat in Phase 1; modelling
  the neighbours' lag (a low-pass on u, τ 0.05–0.4 s) or another gain was no better. Closed loop,
  seeds 1000–1029: Phase 1 3.14° → 3.06°, Phase 2 3.02° → 2.79°. It is left out while a gap has gone
  unmeasured for more than :data:`_LAW_MISSING_SCANS` scans (its estimate is stale then). Phase-1 RMSE,
  seeds from 1000, law off / always / up to 2 scans missed / none missed: ``dropout`` 5.60° / 4.41° /
  4.48° / 5.12° (10 seeds), ``fov`` 5.96° / 6.88° / 6.16° / 6.15° (20 seeds; dominated by a few
  Defenders at 12–22°, in every variant).
* **What still limits the gaps** (checked by replays of seeds 1000–1015). The error grows
  from 2.8° right after a scan to 3.4° before the next: the predicted gap rate is off by 0.25 rad/s RMS
  per gap (correlation −0.23 between the two gaps; it oscillates, autocorrelation 0 at 0.5 s and −0.24
  at 1 s). Its own part (≈ 0.1 rad/s) is the own target filter's velocity error seen tangentially;
  those of the neighbours (≈ 0.11 rad/s each) are theirs, two-thirds of it common to all three (the
  target filters lag the same target). Neither is visible to the Defender: the own rate from a
  commanded rate, a low-passed target velocity (τ 0.05–0.4 s), a low-passed ω_d (0.3–3 s), a damped
  second-order rate model fitted to that oscillation, or the circumcentre of the three Defenders as a
  gap centre were all no better (the last much worse: their radii differ), and Q, R, τ, α, the gate are
  flat within ±0.03°. (Those were models of the prediction, replayed. In the controller, a low-passed speed
  for ω_d does help: it makes the neighbours' nominal rates agree, 0.084 → 0.030 rad/s RMS
  apart, so there is less of that rate error to predict; EncirclementParams.nominal_speed_time_constant.)
  A run's gap RMSE follows its target-filter RMSE (2.8° at 20 mm, 3.3° at 22–23 mm):
  the target estimate is the lever. Per-sample errors of closed-loop runs (seeds 1000–1039,
  Phase 1): the error is spread evenly, not in transients: 2.8–3.2° RMS in every bin of the time since the
  start (1–5 s after take-off included) and of the time since the last (re-)initialization, with the true
  leader never changing, two neighbours and no missed scan throughout. It is the own Target 1 filter's
  error: the true gap differs from the gap about the Defender's own estimate ĉ (what the prediction, with
  ω_i about ĉ, follows) by (g_i − g_k)·(c − ĉ), 2.94° RMS, while the estimate is 1.84° from the gap about ĉ;
  and binned by the filter's horizontal error the gap error rises from 1.9° (< 10 mm) to 4.7° (30–50 mm),
  e.g. 3.6° at 25 mm in the second after Target 1 starts to drive. Nothing the Defender has predicts it:
  a least-squares fit on the predicted gap rate, the rate states, the own rate's and the commanded
  rate's deviations and the gap's deviation takes 3.07° to 3.05°; its strongest correlate is the own rate
  error (−0.54), i.e. the target filter's velocity error. That is also why the estimate looks late (it
  matches the true gap 80 ms earlier best, 2.86° against 3.10°: the filter's position and velocity
  errors are correlated), not a lag of this filter.
* **One neighbour** (one friendly seen, or n = 2): d_behind ≡ 2π − d_ahead and β_j ≡ β_k (the
  leader is the follower). The filter then runs on (d_ahead, β_k, c) alone (1-D updates with
  H = [1, 0, 0, 0, 0]) and keeps the other entries and the covariance exactly dependent.
* **Neighbour-set changes.** More friendlies than the filter's neighbours (one → two or more, or a
  gated measurement with a larger count) re-initialize at once: sensing faults lose friendlies,
  they do not make new ones. *Fewer* do not, by themselves: with 30 % dropout or a limited view
  "one seen" or "none seen" mostly means "not seen this scan", and re-initializing then (the one-
  neighbour structure makes the far Defender the leader, ≈ 240° at n = 3) cost 58° of Phase-1 RMSE.
  Such a scan updates only the gap it measures, if the association is unambiguous: the single
  friendly seen, or the leader or follower of a gated scan, fits exactly one of the predicted gaps
  within its 1-dof gate (an update with H = e_ahead or e_behind); otherwise it is skipped and the
  filter keeps predicting. Each gap counts the consecutive scans it went unmeasured (no friendly
  seen: :meth:`PhaseGapFilter.miss`); when one reaches ``missing_scans`` the neighbour is taken as
  lost: the filter re-initializes at that scan (or resets, if none is seen). With independent
  dropout p the false alarm rate is p^missing_scans per gap and scan, the delay after a real loss
  ``missing_scans`` scans. A scan with two or more friendlies of which neither fits is a
  rejection instead (dropout explains it only if both neighbours went unseen at once): both
  neighbours lost re-initialize after ``reinit_after_rejections`` scans. Otherwise each
  measurement is gated on its NIS (χ², 2 dof, or 1 dof with one neighbour) and re-initializes
  after ``reinit_after_rejections`` consecutive rejections (a swap, or a transient the prediction
  cannot follow); a lone gated measurement is rejected as an outlier. A count change within the
  gate (a far friendly appearing or unseen) is an ordinary update.
* **Late scans** (sensor latency): a scan stamped before the filter's last timed predict is brought
  forward by the gap motion the filter predicted since its stamp (interpolated within the step that spans
  it), and its gaps measured about the target filter's mean at the stamp, then taken as a measurement of
  the current gaps with the scan's R. That leaves out the predicted motion's own uncertainty over the lag
  (β and c over 50 ms: small beside R) and its correlation with the state. ``latency`` (50 ms), seeds 0–19:
  gap RMSE Phase 1 / 2 3.53° / 3.43° → 3.34° / 2.89° (``paper`` 2.93° / 2.53°).
* **Initialization** at the measurement, each gap with variance ``initial_std²`` (wider than the
  measurement's own: right after a start or a neighbour change the rates are unknown and the next
  scans must be able to move the gaps), β and c at (0, ``rate_std²``).
* The state wraps to [0, 2π); :attr:`PhaseGapFilter.gaps` clamps its output to
  [gap_guard, 2π − gap_guard] so that the phase law never divides by ~0.
"""

from __future__ import annotations

import math
from collections import deque
from typing import NamedTuple

import numpy as np
from scipy.stats import chi2

from target_protection.core.liekf import TargetMean
from target_protection.core.params import PhaseFilterParams
from target_protection.core.types import Counters, Odometry, TargetEstimate, Vector

TWO_PI = 2.0 * math.pi
# Friendlies up to this many are associated with a float loop; beyond, numpy's per-call overhead
# is repaid (measured crossover on this machine: about 25, ~7 µs).
_LOOP_MAX_FRIENDLIES = 24
# The neighbours' phase law is predicted while neither gap has gone unmeasured for more scans than this: a
# gap unseen for long is stale, and the laws predicted from it pull both gaps (and, with a limited view, the
# yaw set-point that follows them) off; a scan or two unseen, as with dropout, is harmless (module doc).
_LAW_MISSING_SCANS = 2
# Index of P[i][j] in the filter's upper-triangle list, and the (i, j) of each entry.
_UPPER = [(i, j) for i in range(5) for j in range(i, 5)]
_INDEX = [[_UPPER.index((min(i, j), max(i, j))) for j in range(5)] for i in range(5)]


class GapMeasurement(NamedTuple):
    """Gaps measured from one scan.

    z: (d_ahead, d_behind) in [0, 2π), rad. covariance: (var_ahead, cov, var_behind), rad².
    n_neighbours: friendlies seen in the scan (1 means d_behind = 2π − d_ahead exactly).
    """

    z: tuple[float, float]
    covariance: tuple[float, float, float]
    n_neighbours: int


def _wrap_2pi(angle: float) -> float:
    """``angle`` mod 2π in [0, 2π) (``%`` alone may round up to 2π for tiny negatives)."""
    if 0.0 <= angle < TWO_PI:
        return angle
    angle %= TWO_PI
    return 0.0 if angle >= TWO_PI else angle


def _wrap_pi(angle: float) -> float:
    """``angle`` wrapped to [−π, π)."""
    if -math.pi <= angle < math.pi:
        return angle
    return (angle + math.pi) % TWO_PI - math.pi


def measure_gaps(target_rel: Vector, friendlies_rel: Vector, measurement_std: float,
                 min_radius: float, radial_band: float = 0.0, target_std: float | None = None) -> GapMeasurement | None:
    """Gaps to the leader and the follower from one scan (SPEC §4).

    target_rel: (3,) m, R m_it (the target relative to the ego, odom orientation).
    friendlies_rel: (k, 3) m, R m_if of every friendly seen, unlabelled, any order.
    measurement_std: σ of each raw relative measurement per axis, m. min_radius: m.
    target_std: σ per axis of ``target_rel``, m, if it is not a raw measurement (:func:`gap_centre`);
    None: ``measurement_std``.
    radial_band: m; if > 0, only friendlies whose horizontal distance from the target is within this of
    the ego's count as neighbours (a large swarm: Defenders still flying round outside the circle to
    their places are not on it yet, and projecting them onto it would crowd the gaps of those that are).

    Returns None when no friendly is seen (in the band), when any input is non-finite, when the ego, the leader
    or the follower is within ``min_radius`` (horizontally) of the target (its phase is
    ill-defined), or when a friendly lies exactly on the ego's radial ray (no ordering).
    """
    t = target_rel.tolist()
    tx, ty = t[0], t[1]
    if not math.isfinite(tx + ty + t[2]):
        return None
    ix, iy = -tx, -ty  # v_i = −R m_it: target → ego
    ri2 = ix * ix + iy * iy
    count = len(friendlies_rel)
    # Squared radii (around the target) of the band of friendlies that count as neighbours.
    inner2, outer2 = 0.0, math.inf
    if radial_band > 0.0:
        own_radius = math.sqrt(ri2)
        inner2, outer2 = max(0.0, own_radius - radial_band) ** 2, (own_radius + radial_band) ** 2
        if count > _LOOP_MAX_FRIENDLIES:
            if not np.isfinite(friendlies_rel).all():
                return None
            dx, dy = friendlies_rel[:, 0] - tx, friendlies_rel[:, 1] - ty
            radii2 = dx * dx + dy * dy
            friendlies_rel = friendlies_rel[(radii2 >= inner2) & (radii2 <= outer2)]
            count = len(friendlies_rel)
    if count == 0:
        return None
    # CCW angle a ∈ [0, 2π] of each v_f = R m_if − R m_it from v_i, as π + atan2(−cross, −dot):
    # no branch; a friendly exactly on the ego's ray gets 0 or 2π (the sign of a zero), rejected below.
    if count <= _LOOP_MAX_FRIENDLIES:
        a_k, a_j = 7.0, -1.0
        kx = ky = jx = jy = total = 0.0
        kept = 0
        for row in friendlies_rel.tolist():
            fx, fy = row[0] - tx, row[1] - ty
            total += row[0] + row[1] + row[2]
            if not inner2 <= fx * fx + fy * fy <= outer2:
                continue  # off the band (a NaN row too: the total catches it)
            kept += 1
            a = math.pi + math.atan2(iy * fx - ix * fy, -(ix * fx + iy * fy))
            if a < a_k:
                a_k, kx, ky = a, fx, fy
            if a > a_j:
                a_j, jx, jy = a, fx, fy
        if not math.isfinite(total) or kept == 0:
            return None
        count = kept
    else:
        if not math.isfinite(friendlies_rel.sum()):
            return None
        # [−dot, −cross] for all friendlies in one product: dot = v_i·F + |v_i|², cross = v_i × F.
        minus = friendlies_rel[:, :2] @ np.array(((-ix, iy), (-iy, -ix)))
        minus[:, 0] -= ri2
        angles = np.arctan2(minus[:, 1], minus[:, 0])
        k, j = int(angles.argmin()), int(angles.argmax())
        a_k, a_j = math.pi + float(angles[k]), math.pi + float(angles[j])
        kx, ky = float(friendlies_rel[k, 0]) - tx, float(friendlies_rel[k, 1]) - ty
        jx, jy = float(friendlies_rel[j, 0]) - tx, float(friendlies_rel[j, 1]) - ty
    rk2, rj2 = kx * kx + ky * ky, jx * jx + jy * jy
    if min(ri2, rk2, rj2) < min_radius * min_radius or a_k <= 0.0 or a_j >= TWO_PI:
        return None
    var = measurement_std * measurement_std
    var_t = var if target_std is None else target_std * target_std
    # Angle gradients g = perp(v)/|v|² of the ego (i), leader (k) and follower (j) radial vectors.
    gix, giy = -iy / ri2, ix / ri2
    dkx, dky = gix + ky / rk2, giy - kx / rk2  # g_i − g_k
    var_ahead = var / rk2 + var_t * (dkx * dkx + dky * dky)
    if count == 1:
        return GapMeasurement((a_k, TWO_PI - a_k), (var_ahead, -var_ahead, var_ahead), 1)
    djx, djy = -jy / rj2 - gix, jx / rj2 - giy  # g_j − g_i
    var_behind = var / rj2 + var_t * (djx * djx + djy * djy)
    cov = var_t * (dkx * djx + dky * djy)
    return GapMeasurement((a_k, TWO_PI - a_j), (var_ahead, cov, var_behind), count)


def gap_centre(measured_rel: Vector, estimated_rel: Vector | None, params: PhaseFilterParams,
               intruder: bool = False, refused: bool = False) -> tuple[Vector, float] | None:
    """The centre one scan's gaps are measured about, relative to the ego (m, odom orientation), and its
    σ per axis (m), for :func:`measure_gaps`'s ``target_rel`` and ``target_std`` (module doc, *Centre*).

    measured_rel: (3,) m, the scan's R m_it. estimated_rel: (3,) m, the target filter's position at the
    scan's stamp minus the own position there, or None (no estimate at that stamp): then the raw vector
    alone. intruder: the centre is Target 2 (its filter's error decorrelates faster than Target 1's).
    refused: ``measured_rel`` is an outlier (its NIS in the target filter above ``centre_outlier_nis``): then
    the estimate alone, and None (no centre: no gaps from this scan) without an estimate.
    With α = ``raw_centre_weight`` (``raw_centre_weight_intruder`` for Target 2): α m + (1 − α) ê,
    variance α²σ² + (1 − α)² ``estimate_std``².
    """
    if refused and estimated_rel is None:
        return None
    alpha = 0.0 if refused else params.raw_centre_weight_intruder if intruder else params.raw_centre_weight
    if estimated_rel is None or alpha >= 1.0:
        return measured_rel, params.measurement_std
    beta = 1.0 - alpha
    std = math.hypot(alpha * params.measurement_std, beta * params.estimate_std)
    return alpha * measured_rel + beta * estimated_rel, std


def own_angular_rate(own: Odometry, centre: TargetEstimate | TargetMean | None, fallback: float,
                     min_radius: float) -> float:
    """The Defender's measured angular rate about the target, rad/s (CCW positive).

    ω = ((p − p̂) × (v − v̂))_z / |p − p̂|², horizontal components only: own position and velocity
    from odometry, target position and velocity from its filter (v̂ = 0 when held), all in the own
    ``odom`` frame. Returns ``fallback`` (the commanded rate) without a target estimate, within
    ``min_radius`` (m) of it, or for non-finite input.
    """
    if centre is None:
        return fallback
    px, py, _ = own.position.tolist()
    vx, vy, _ = own.velocity.tolist()
    cx, cy, _ = centre.position.tolist()
    if not centre.stopped:
        vx -= centre.speed * math.cos(centre.heading)
        vy -= centre.speed * math.sin(centre.heading)
    rx, ry = px - cx, py - cy
    r2 = rx * rx + ry * ry
    rate = (rx * vy - ry * vx) / r2 if r2 >= min_radius * min_radius else math.nan
    return rate if math.isfinite(rate) else fallback


MOTION_HISTORY_S = 1.0  # s of predicted gap motion remembered for late scans (the brain refuses older ones)


class PhaseGapFilter:
    """Kalman filter on x = [d_ahead, d_behind, β_k, β_j, c] (rad, rad, rad/s, rad/s, rad/s); SPEC §4
    and the module doc.

    Call :meth:`predict` once per control tick and :meth:`update` with each scan's
    :func:`measure_gaps` result. Before the first measurement (and after :meth:`reset`)
    ``initialized`` is False and :attr:`gaps` is (π, π), for which the phase law is neutral.
    Rejected measurements and re-initializations are counted in ``counters`` by reason; the gate and the
    re-initialization after gated measurements are ``params.gate_probability`` and
    ``params.reinit_after_rejections``.
    """

    def __init__(self, params: PhaseFilterParams) -> None:
        params.validate()
        gate_probability = params.gate_probability
        self._q = params.process_std**2
        self._p0 = params.initial_std**2
        self._rate_var = params.rate_std**2
        self._tau = params.rate_time_constant
        self._q_offset = params.offset_drift_std**2
        self._guard = params.gap_guard
        self._gate_1 = math.inf if gate_probability >= 1.0 else float(chi2.ppf(gate_probability, 1))
        self._gate_2 = math.inf if gate_probability >= 1.0 else float(chi2.ppf(gate_probability, 2))
        self._reinit_after = params.reinit_after_rejections
        self._missing_scans = params.missing_scans
        self._law_limit = params.neighbour_law_limit
        # Mean transition of the last predict step (dt, e^{−dt/τ}, τ(1 − e^{−dt/τ})), reused while dt repeats.
        self._step = (math.nan, 1.0, 0.0)
        self.counters = Counters()
        self.reset()

    def reset(self) -> None:
        """Forget the gaps (e.g. when no friendly is seen any more or the target changes)."""
        self.initialized = False
        self.n_neighbours = 0
        self._rejections = 0
        self._missing = [0, 0]  # consecutive scans without a measurement of d_ahead, d_behind
        # (time, Σ predicted Δd_ahead, Σ predicted Δd_behind) after each timed predict over the last
        # MOTION_HISTORY_S, and the sums before the oldest of them: a late scan's gaps are brought forward by
        # the motion predicted since its stamp (update's ``stamp``).
        self._motion: deque[tuple[float, float, float]] = deque()
        self._motion_before = (0.0, 0.0)
        self._set_prior(math.pi, math.pi, one=False)

    def _set_prior(self, d_ahead: float, d_behind: float, *, one: bool) -> None:
        """Gaps at a measurement with variance initial_std², rates at their prior (0, rate_std²
        each); with one neighbour both gaps, and both β, are one."""
        p0, rv = self._p0, self._rate_var
        self._da, self._db = d_ahead, d_behind
        self._rk = self._rj = self._c = 0.0
        if one:
            self._set_one([p0, 0.0, 0.0, rv, 0.0, rv])
        else:
            self._P = [p0, 0.0, 0.0, 0.0, 0.0, p0, 0.0, 0.0, 0.0, rv, 0.0, 0.0, rv, 0.0, rv]
        self._pending = 0.0

    @property
    def gaps(self) -> tuple[float, float]:
        """(d_ahead, d_behind), rad, clamped to [gap_guard, 2π − gap_guard] ⊂ (0, 2π)."""
        low, high = self._guard, TWO_PI - self._guard
        return (min(max(self._da, low), high), min(max(self._db, low), high))

    @property
    def rates(self) -> tuple[float, float]:
        """The leader's and the follower's angular rate minus the nominal rate, rad/s: (β_k + c, β_j + c)."""
        return (self._rk + self._c, self._rj + self._c)

    @property
    def covariance(self) -> tuple[float, float, float]:
        """(var_ahead, cov, var_behind) of the gap estimate, rad²."""
        self._propagate()
        P = self._P
        return (P[0], P[1], P[5])

    def state_covariance(self) -> Vector:
        """Full 5×5 covariance of [d_ahead, d_behind, β_k, β_j, c] (rad², rad²/s, rad²/s²)."""
        self._propagate()
        aa, ab, ak, aj, ac, bb, bk, bj, bc, kk, kj, kc, jj, jc, cc = self._P
        return np.array(((aa, ab, ak, aj, ac), (ab, bb, bk, bj, bc), (ak, bk, kk, kj, kc),
                         (aj, bj, kj, jj, jc), (ac, bc, kc, jc, cc)))

    def state(self) -> tuple[float, float, float, float, float]:
        """The mean [d_ahead, d_behind, β_k, β_j, c] (rad, rad, rad/s, rad/s, rad/s), gaps unclamped."""
        return (self._da, self._db, self._rk, self._rj, self._c)

    def predict(self, dt: float, own_rate: float, nominal_rate: float, law_gain: float = 0.0,
                t: float | None = None) -> None:
        """Advance the mean by ``dt`` s with the own measured angular rate ω_i and the nominal rate
        ω_d (rad/s, CCW about the target): ḋ_ahead = ω_d + c + β_k + u_k − ω_i,
        ḋ_behind = ω_i − ω_d − c − β_j − u_j.

        law_gain: k_φ of the neighbours' phase law, rad²/s (0: none). With exactly two neighbours (n = 3)
        u_k, u_j are the leader's and the follower's own phase-law corrections, predicted from the
        estimated gaps while both are measured (module doc, *Neighbours' phase law*); otherwise 0. "Exactly
        two" is the last scan's count: in a larger swarm a scan that misses all but two (a limited view,
        dropouts) would switch the law on about gaps that hold several Defenders; no shipped scenario combines
        n ≥ 4 with partial views, and the swarm-N scenarios run without the law (a radial band).
        t: the time (s) this step reaches, remembered with the predicted motion for :meth:`update`'s late
        scans (None: not timed).
        The covariance is propagated lazily (at the next update or read): the linear part of the model is
        time-invariant, so one closed-form step over the elapsed time equals the tick-by-tick one.
        """
        if not (0.0 <= dt < math.inf and math.isfinite(own_rate) and math.isfinite(nominal_rate)
                and 0.0 <= law_gain < math.inf):
            raise ValueError(f"predict needs finite dt >= 0, rates and law_gain >= 0, got {dt!r}, {own_rate!r}, "
                             f"{nominal_rate!r}, {law_gain!r}")
        if not self.initialized:
            return
        step_dt, decay, gain = self._step
        if dt != step_dt:
            gain = -self._tau * math.expm1(-dt / self._tau)
            decay = 1.0 - gain / self._tau
            self._step = (dt, decay, gain)
        drift = (nominal_rate + self._c - own_rate) * dt
        lead = follow = 0.0
        limit = self._law_limit
        missing = self._missing
        if (law_gain > 0.0 and limit > 0.0 and self.n_neighbours == 2 and missing[0] <= _LAW_MISSING_SCANS
                and missing[1] <= _LAW_MISSING_SCANS):
            # encirclement.phase_law's correction for each neighbour, inlined: calling it twice costs 1.4 µs
            # per tick (0.65 → 2.08 µs per predict), 3 % of the tick. Clamped as :attr:`gaps` (conditional
            # expressions: min/max calls cost ~3× as much per tick).
            low, high = self._guard, TWO_PI - self._guard
            d_ahead, d_behind = self._da, self._db
            d_ahead = low if d_ahead < low else high if d_ahead > high else d_ahead
            d_behind = low if d_behind < low else high if d_behind > high else d_behind
            far = TWO_PI - d_ahead - d_behind  # the leader's gap ahead, the follower's behind
            far = low if far < low else high if far > high else far
            lead = law_gain * (1.0 / d_ahead - 1.0 / far)
            follow = law_gain * (1.0 / far - 1.0 / d_behind)
            lead = (limit if lead > limit else -limit if lead < -limit else lead) * dt
            follow = (limit if follow > limit else -limit if follow < -limit else follow) * dt
        if t is not None:  # the step's sums again, not shared with the mean's: its rounding stays as it was
            motion = self._motion
            _, moved_ahead, moved_behind = motion[-1] if motion else (t, *self._motion_before)
            motion.append((t, moved_ahead + drift + gain * self._rk + lead,
                           moved_behind - drift - gain * self._rj - follow))
            while motion[0][0] < t - MOTION_HISTORY_S:
                _, before_ahead, before_behind = motion.popleft()
                self._motion_before = (before_ahead, before_behind)
        self._da = _wrap_2pi(self._da + drift + gain * self._rk + lead)
        self._db = _wrap_2pi(self._db - drift - gain * self._rj - follow)
        self._rk *= decay
        self._rj *= decay
        self._pending += dt

    def _brought_forward(self, measurement: GapMeasurement, stamp: float) -> GapMeasurement:
        """``measurement``, taken at ``stamp`` s, plus the gap motion the filter has predicted since: the timed
        predicts after ``stamp``, the one spanning it in proportion (each step's rates are constant over it);
        all that are remembered, for a stamp older than them."""
        motion = self._motion
        if not motion or stamp >= motion[-1][0]:
            return measurement
        _, now_ahead, now_behind = motion[-1]
        then_ahead, then_behind = self._motion_before
        later = None
        for entry in reversed(motion):
            if entry[0] <= stamp:
                _, then_ahead, then_behind = entry
                if later is not None:  # part of the step that spans the stamp happened before it
                    share = (stamp - entry[0]) / (later[0] - entry[0])
                    then_ahead += share * (later[1] - then_ahead)
                    then_behind += share * (later[2] - then_behind)
                break
            later = entry
        za, zb = measurement.z
        return measurement._replace(z=(_wrap_2pi(za + now_ahead - then_ahead),
                                       _wrap_2pi(zb + now_behind - then_behind)))

    def _propagate(self) -> None:
        """Apply the pending covariance propagation over T s: P ← Φ P Φᵀ + Q_d, in closed form.

        Φ: d_ahead += g β_k + T c, d_behind −= g β_j + T c, β *= h, with h = e^{−T/τ}, g = τ(1 − h).
        Q_d = ∫₀ᵀ Φ(s) Q_c Φ(s)ᵀ ds. Q_c: white gap noise q per gap (correlation −½: the own share),
        rate noise 2σ²/τ on each β, q_c on c. The β terms: Q_ββ = σ²(1 − h²), Q_dβ = ±σ²τ(1 − h)²,
        Q_dd = 2σ²τ²(x − 2(1 − h) + (1 − h²)/2), x = T/τ; the c terms: Q_cc = q_c T,
        Q_dc = ±q_c T²/2, Q_dd = q_c T³/3 (d_ahead and d_behind take c with opposite signs).
        """
        T = self._pending
        if T == 0.0:
            return
        self._pending = 0.0
        tau, sigma2, qc = self._tau, self._rate_var, self._q_offset
        x = T / tau
        one_h, one_h2 = -math.expm1(-x), -math.expm1(-2.0 * x)
        h, g = 1.0 - one_h, tau * one_h
        hh = h * h
        q_rr = sigma2 * one_h2
        q_dr = sigma2 * tau * one_h * one_h
        q_cc = qc * T
        q_dc = 0.5 * qc * T * T
        q_cubic = qc * T * T * T / 3.0
        q_dd = max(0.0, 2.0 * sigma2 * tau * tau * (x - 2.0 * one_h + 0.5 * one_h2)) + q_cubic
        gT = g * T
        if self.n_neighbours == 1:
            aa, _, ak, _, ac, _, _, _, _, kk, _, kc, _, _, cc = self._P
            self._set_one([
                aa + g * (2.0 * ak + g * kk) + T * (2.0 * ac + T * cc) + 2.0 * gT * kc + q_dd + self._q * T,
                h * (ak + g * kk + T * kc) + q_dr,
                ac + g * kc + T * cc + q_dc,
                hh * kk + q_rr,
                h * kc,
                cc + q_cc,
            ])
            return
        aa, ab, ak, aj, ac, bb, bk, bj, bc, kk, kj, kc, jj, jc, cc = self._P
        q_white = self._q * T
        self._P = [
            aa + g * (2.0 * ak + g * kk) + T * (2.0 * ac + T * cc) + 2.0 * gT * kc + q_dd + q_white,
            ab + g * (bk - aj - g * kj) + T * (bc - ac - T * cc) - gT * (kc + jc) - q_cubic - 0.5 * q_white,
            h * (ak + g * kk + T * kc) + q_dr,
            h * (aj + g * kj + T * jc),
            ac + g * kc + T * cc + q_dc,
            bb - g * (2.0 * bj - g * jj) - T * (2.0 * bc - T * cc) + 2.0 * gT * jc + q_dd + q_white,
            h * (bk - g * kj - T * kc),
            h * (bj - g * jj - T * jc) - q_dr,
            bc - g * jc - T * cc - q_dc,
            hh * kk + q_rr,
            hh * kj,
            h * kc,
            hh * jj + q_rr,
            h * jc,
            cc + q_cc,
        ]

    def _set_one(self, reduced: list[float]) -> None:
        """One neighbour: d_behind = 2π − d_ahead and β_j = β_k, so P is fixed by the covariance of
        (d_ahead, β_k, c): ``reduced`` = [aa, ak, ac, kk, kc, cc]."""
        aa, ak, ac, kk, kc, cc = reduced
        self._P = [aa, -aa, ak, ak, ac, aa, -ak, -ak, -ac, kk, kk, kc, kk, kc, cc]

    def _initialize(self, measurement: GapMeasurement, reason: str) -> None:
        self.counters.add(reason)
        self.initialized = True
        self.n_neighbours = measurement.n_neighbours
        self._set_prior(*measurement.z, one=measurement.n_neighbours == 1)
        self._rejections = 0
        self._missing = [0, 0]

    def miss(self) -> None:
        """A scan in which no friendly was seen: the filter keeps predicting, and resets once that (or
        a gap unmeasured) has lasted ``missing_scans`` scans (alone on the circle)."""
        if not self.initialized:
            return
        missing = self._missing
        missing[0] += 1
        missing[1] += 1
        if max(missing) >= self._missing_scans:
            self.counters.add("reset_unseen")
            self.reset()
        else:
            self.counters.add("unseen")

    def _partial_update(self, measurement: GapMeasurement) -> bool:
        """A scan missing some of the filter's neighbours (P propagated): update the one gap whose
        measurement fits it alone, if exactly one does; re-initialize once a gap has gone unmeasured
        for ``missing_scans`` scans. True if the measurement was used."""
        za, zb = measurement.z
        raa, _, rbb = measurement.covariance
        P = self._P
        ya, yb = _wrap_pi(za - self._da), _wrap_pi(zb - self._db)
        fits = (ya * ya <= self._gate_1 * (P[0] + raa), yb * yb <= self._gate_1 * (P[5] + rbb))
        missing = self._missing
        missing[0] += 1
        missing[1] += 1
        if fits[0] != fits[1]:
            row = 0 if fits[0] else 1
            missing[row] = 0
            self._rejections = 0
        elif not fits[0] and measurement.n_neighbours > 1:
            # Both gaps off: dropout alone cannot do that unless both neighbours went unseen at once,
            # so this counts as a rejection (both neighbours lost, or a swap).
            self._rejections += 1
        if max(missing) >= self._missing_scans or self._rejections >= self._reinit_after:
            mode_changed = (measurement.n_neighbours == 1) != (self.n_neighbours == 1)
            self._initialize(measurement, "reinit_neighbour_mode" if mode_changed else "reinit_neighbour_change")
            return True
        if fits[0] == fits[1]:
            self.counters.add("partial_ambiguous")
            return False
        self.counters.add("partial_update")
        self._update_one(row, ya if row == 0 else yb, raa if row == 0 else rbb)
        return True

    def _update_one(self, row: int, innovation: float, variance: float) -> None:
        """Kalman update with the scalar measurement of state ``row`` (0: d_ahead, 1: d_behind), its
        innovation (rad) and variance (rad²); P already propagated. Per scan only: plain loops."""
        P = self._P
        column = [P[_INDEX[row][j]] for j in range(5)]
        s = column[row] + variance
        gain = [value / s for value in column]
        self._da = _wrap_2pi(self._da + gain[0] * innovation)
        self._db = _wrap_2pi(self._db + gain[1] * innovation)
        self._rk += gain[2] * innovation
        self._rj += gain[3] * innovation
        self._c += gain[4] * innovation
        self._P = [P[k] - gain[i] * column[j] for k, (i, j) in enumerate(_UPPER)]

    def update(self, measurement: GapMeasurement, stamp: float | None = None) -> bool:
        """Correct with one scan's gaps; True if the measurement was used (update or re-init).

        stamp: the scan's capture time, s, on the clock of :meth:`predict`'s ``t``. A scan older than the last
        timed predict (sensor latency: the gaps have moved since) is first brought forward by the gap motion
        predicted after its stamp, so that it measures the current gaps; None: taken as current."""
        if stamp is not None:
            measurement = self._brought_forward(measurement, stamp)
        za, zb = measurement.z
        raa, rab, rbb = measurement.covariance
        n = measurement.n_neighbours
        if not (n >= 1 and math.isfinite(za + zb + raa + rab + rbb) and raa > 0.0 and rbb > 0.0):
            self.counters.add("invalid_gap_measurement")
            return False
        if not self.initialized:
            self._initialize(measurement, "initialized")
            return True
        if n > 1 and self.n_neighbours == 1:
            self._initialize(measurement, "reinit_neighbour_mode")
            return True
        self._propagate()
        if n == 1 and self.n_neighbours > 1:
            return self._partial_update(measurement)
        aa, ab, ak, aj, ac, bb, bk, bj, bc, kk, kj, kc, jj, jc, cc = self._P
        ya = _wrap_pi(za - self._da)
        if n == 1:
            s = aa + raa
            gated = ya * ya > self._gate_1 * s
        else:
            yb = _wrap_pi(zb - self._db)
            saa, sab, sbb = aa + raa, ab + rab, bb + rbb
            det = saa * sbb - sab * sab
            gated = not det > 0.0 or sbb * ya * ya - 2.0 * sab * ya * yb + saa * yb * yb > self._gate_2 * det
        if gated:
            if n > self.n_neighbours:
                self._initialize(measurement, "reinit_neighbour_change")
                return True
            if n < self.n_neighbours:
                return self._partial_update(measurement)
            self._rejections += 1
            if self._rejections >= self._reinit_after:
                self._initialize(measurement, "reinit_gated")
                return True
            self.counters.add("gated")
            return False
        self._rejections = 0
        self._missing = [0, 0]
        self.n_neighbours = n
        if n == 1:
            ka, kk1, kc1 = aa / s, ak / s, ac / s  # K = P Hᵀ / s on (d_ahead, β_k, c)
            self._da = _wrap_2pi(self._da + ka * ya)
            self._db = _wrap_2pi(TWO_PI - self._da)
            self._rk = self._rj = self._rk + kk1 * ya
            self._c += kc1 * ya
            self._set_one([aa - ka * aa, ak - ka * ak, ac - ka * ac, kk - kk1 * ak, kc - kk1 * ac, cc - kc1 * ac])
            return True
        inv = 1.0 / det
        # K = P Hᵀ S⁻¹ (5×2), row by row from the columns (P_xa, P_xb) of P.
        ka1, ka2 = (aa * sbb - ab * sab) * inv, (ab * saa - aa * sab) * inv
        kb1, kb2 = (ab * sbb - bb * sab) * inv, (bb * saa - ab * sab) * inv
        kk1, kk2 = (ak * sbb - bk * sab) * inv, (bk * saa - ak * sab) * inv
        kj1, kj2 = (aj * sbb - bj * sab) * inv, (bj * saa - aj * sab) * inv
        kc1, kc2 = (ac * sbb - bc * sab) * inv, (bc * saa - ac * sab) * inv
        self._da = _wrap_2pi(self._da + ka1 * ya + ka2 * yb)
        self._db = _wrap_2pi(self._db + kb1 * ya + kb2 * yb)
        self._rk += kk1 * ya + kk2 * yb
        self._rj += kj1 * ya + kj2 * yb
        self._c += kc1 * ya + kc2 * yb
        # P⁺ = P − K H P, the upper triangle from the old entries (P stays exactly symmetric).
        self._P = [
            aa - (ka1 * aa + ka2 * ab), ab - (ka1 * ab + ka2 * bb), ak - (ka1 * ak + ka2 * bk),
            aj - (ka1 * aj + ka2 * bj), ac - (ka1 * ac + ka2 * bc),
            bb - (kb1 * ab + kb2 * bb), bk - (kb1 * ak + kb2 * bk), bj - (kb1 * aj + kb2 * bj),
            bc - (kb1 * ac + kb2 * bc),
            kk - (kk1 * ak + kk2 * bk), kj - (kk1 * aj + kk2 * bj), kc - (kk1 * ac + kk2 * bc),
            jj - (kj1 * aj + kj2 * bj), jc - (kj1 * ac + kj2 * bc),
            cc - (kc1 * ac + kc2 * bc),
        ]
        return True
