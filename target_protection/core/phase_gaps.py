"""Phase gaps to the neighbours on the encirclement circle (SPEC §4, paper §III-B).

A Defender sees the target and its fellow Defenders as unlabelled relative points. From one scan
:func:`measure_gaps` derives the counter-clockwise phase gap to the nearest Defender ahead
(``d_ahead``, to the leader) and behind (``d_behind``, to the follower), both around the target, with
the full measurement covariance of the two gaps; :class:`PhaseGapFilter` is the Kalman filter on
x = [d_ahead, d_behind] ∈ [0, 2π)² that smooths them between 10 Hz scans and predicts them at 100 Hz.

Frames: every input vector is a relative position in the Defender's ``odom`` *orientation* (the
brain passes ``R m``, the body-frame measurement rotated by its odometry attitude) and relative to
the Defender itself, in m. Only horizontal components enter: the gaps are angles about the vertical
through the target. Angles are in rad, rates in rad/s, times in s.

Decisions (beyond the paper):

* **Association.** No labels: each scan, every friendly is projected on the circle around the target
  and its CCW angle ``a`` from the ego's radial vector is taken; the leader has the smallest ``a``,
  the follower the largest (smallest CW angle). A lost or added Defender changes them at once.
* **Measurement noise.** z is linearized in the three raw vectors it uses (each σ² I₃): with
  g(v) = perp(v)/|v|² the gradient of a vector's angle, δd_ahead = g_k·δf_k + (g_i − g_k)·δt and
  δd_behind = −g_j·δf_j + (g_j − g_i)·δt, δt the shared target-vector noise. Hence
  var = σ²(1/r_k² + |g_i − g_k|²) → σ²(3 − 2 cos d)/r² on a circle, and the two gaps correlate
  through δt (−0.375 at n = 3).
* **One neighbour** (one friendly seen, or n = 2): d_behind ≡ 2π − d_ahead. The filter then runs
  on d_ahead alone (1-D update with H = [1, 0]) and keeps d_behind and the covariance exactly
  dependent: P = p [[1, −1], [−1, 1]]. Its process noise has that same form.
* **Prediction** with the own commanded rate ω_i and the neighbours' nominal rate ω_d:
  ḋ_ahead = ω_d − ω_i, ḋ_behind = ω_i − ω_d. Process noise per gap ``process_std² dt``; half of it
  is modelled as the own-rate error, which both gaps share with opposite signs (correlation −½);
  with one neighbour both gaps are one (correlation −1).
* **Neighbour-set changes.** A change between "one" and "two or more" neighbours re-initializes
  (the state's structure changes). Otherwise each measurement is gated on its NIS (χ², 2 dof, or
  1 dof with one neighbour). A gated measurement re-initializes at once when the number of
  friendlies seen changed too (a Defender lost or added next to us), and after
  ``reinit_after_rejections`` consecutive rejections otherwise (a swap, or a transient the
  nominal-rate prediction cannot follow); a lone gated measurement is rejected as an outlier. A
  count change within the gate (a far friendly appearing) is an ordinary update.
* **Initialization** at the measurement, each gap with variance ``initial_std²``.
* The state wraps to [0, 2π); :attr:`PhaseGapFilter.gaps` clamps its output to
  [gap_guard, 2π − gap_guard] so that the phase law never divides by ~0.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from scipy.stats import chi2

from target_protection.core.params import PhaseFilterParams
from target_protection.core.types import Counters, Vector
from target_protection.core.validation import require_int_at_least, require_range

TWO_PI = 2.0 * math.pi
# Friendlies up to this many are associated with a float loop; beyond, numpy's per-call overhead
# is repaid (measured crossover on this machine: about 25, ~7 µs).
_LOOP_MAX_FRIENDLIES = 24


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
                 min_radius: float) -> GapMeasurement | None:
    """Gaps to the leader and the follower from one scan (SPEC §4).

    target_rel: (3,) m, R m_it (the target relative to the ego, odom orientation).
    friendlies_rel: (k, 3) m, R m_if of every friendly seen, unlabelled, any order.
    measurement_std: σ of each raw relative measurement per axis, m. min_radius: m.

    Returns None when no friendly is seen, when any input is non-finite, when the ego, the leader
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
    if count == 0:
        return None
    # CCW angle a ∈ [0, 2π] of each v_f = R m_if − R m_it from v_i, as π + atan2(−cross, −dot):
    # no branch; a friendly exactly on the ego's ray gets 0 or 2π (the sign of a zero), rejected below.
    if count <= _LOOP_MAX_FRIENDLIES:
        a_k, a_j = 7.0, -1.0
        kx = ky = jx = jy = total = 0.0
        for row in friendlies_rel.tolist():
            fx, fy = row[0] - tx, row[1] - ty
            total += row[0] + row[1] + row[2]
            a = math.pi + math.atan2(iy * fx - ix * fy, -(ix * fx + iy * fy))
            if a < a_k:
                a_k, kx, ky = a, fx, fy
            if a > a_j:
                a_j, jx, jy = a, fx, fy
        if not math.isfinite(total):
            return None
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
    # Angle gradients g = perp(v)/|v|² of the ego (i), leader (k) and follower (j) radial vectors.
    gix, giy = -iy / ri2, ix / ri2
    dkx, dky = gix + ky / rk2, giy - kx / rk2  # g_i − g_k
    var_ahead = var * (1.0 / rk2 + dkx * dkx + dky * dky)
    if count == 1:
        return GapMeasurement((a_k, TWO_PI - a_k), (var_ahead, -var_ahead, var_ahead), 1)
    djx, djy = -jy / rj2 - gix, jx / rj2 - giy  # g_j − g_i
    var_behind = var * (1.0 / rj2 + djx * djx + djy * djy)
    cov = var * (dkx * djx + dky * djy)
    return GapMeasurement((a_k, TWO_PI - a_j), (var_ahead, cov, var_behind), count)


class PhaseGapFilter:
    """Kalman filter on x = [d_ahead, d_behind] ∈ [0, 2π)², rad (SPEC §4; decisions in the module doc).

    Call :meth:`predict` once per control tick and :meth:`update` with each scan's
    :func:`measure_gaps` result. Before the first measurement (and after :meth:`reset`)
    ``initialized`` is False and :attr:`gaps` is (π, π), for which the phase law is neutral.
    Rejected measurements and re-initializations are counted in ``counters`` by reason.

    gate_probability: χ² quantile of the NIS gate (1.0 disables gating).
    reinit_after_rejections: consecutive gated measurements that re-initialize the filter.
    """

    def __init__(self, params: PhaseFilterParams, *, gate_probability: float = 0.999,
                 reinit_after_rejections: int = 2) -> None:
        params.validate()
        require_range("gate_probability", gate_probability, 0.5, 1.0)
        require_int_at_least("reinit_after_rejections", reinit_after_rejections, 1)
        self._q = params.process_std**2
        self._p0 = params.initial_std**2
        self._guard = params.gap_guard
        self._gate_1 = math.inf if gate_probability >= 1.0 else float(chi2.ppf(gate_probability, 1))
        self._gate_2 = math.inf if gate_probability >= 1.0 else float(chi2.ppf(gate_probability, 2))
        self._reinit_after = reinit_after_rejections
        self.counters = Counters()
        self.initialized = False
        self.n_neighbours = 0
        self._da = self._db = math.pi
        self._paa = self._pbb = self._p0
        self._pab = 0.0
        self._rejections = 0

    def reset(self) -> None:
        """Forget the gaps (e.g. when no friendly is seen any more or the target changes)."""
        self.initialized = False
        self.n_neighbours = 0
        self._da = self._db = math.pi
        self._paa = self._pbb = self._p0
        self._pab = 0.0
        self._rejections = 0

    @property
    def gaps(self) -> tuple[float, float]:
        """(d_ahead, d_behind), rad, clamped to [gap_guard, 2π − gap_guard] ⊂ (0, 2π)."""
        low, high = self._guard, TWO_PI - self._guard
        return (min(max(self._da, low), high), min(max(self._db, low), high))

    @property
    def covariance(self) -> tuple[float, float, float]:
        """(var_ahead, cov, var_behind) of the gap estimate, rad²."""
        return (self._paa, self._pab, self._pbb)

    def predict(self, dt: float, own_rate: float, neighbour_rate: float) -> None:
        """Advance by ``dt`` s with the own commanded angular rate ω_i and the neighbours' nominal
        rate ω_d (rad/s, CCW about the target): ḋ_ahead = ω_d − ω_i = −ḋ_behind."""
        if not (0.0 <= dt < math.inf and math.isfinite(own_rate) and math.isfinite(neighbour_rate)):
            raise ValueError(f"predict needs finite dt >= 0 and rates, got {dt!r}, {own_rate!r}, {neighbour_rate!r}")
        if not self.initialized:
            return
        step = (neighbour_rate - own_rate) * dt
        self._da = _wrap_2pi(self._da + step)
        self._db = _wrap_2pi(self._db - step)
        qdt = self._q * dt
        self._paa += qdt
        self._pbb += qdt
        self._pab -= qdt if self.n_neighbours == 1 else 0.5 * qdt

    def _initialize(self, measurement: GapMeasurement, reason: str) -> None:
        self.counters.add(reason)
        self.initialized = True
        self.n_neighbours = measurement.n_neighbours
        self._da, self._db = measurement.z
        self._paa = self._pbb = self._p0
        self._pab = -self._p0 if measurement.n_neighbours == 1 else 0.0
        self._rejections = 0

    def update(self, measurement: GapMeasurement) -> bool:
        """Correct with one scan's gaps; True if the measurement was used (update or re-init)."""
        za, zb = measurement.z
        raa, rab, rbb = measurement.covariance
        n = measurement.n_neighbours
        if not (n >= 1 and math.isfinite(za + zb + raa + rab + rbb) and raa > 0.0 and rbb > 0.0):
            self.counters.add("invalid_gap_measurement")
            return False
        if not self.initialized:
            self._initialize(measurement, "initialized")
            return True
        if (n == 1) != (self.n_neighbours == 1):
            self._initialize(measurement, "reinit_neighbour_mode")
            return True
        ya = _wrap_pi(za - self._da)
        paa, pab, pbb = self._paa, self._pab, self._pbb
        if n == 1:
            s = paa + raa
            gated = ya * ya > self._gate_1 * s
        else:
            yb = _wrap_pi(zb - self._db)
            saa, sab, sbb = paa + raa, pab + rab, pbb + rbb
            det = saa * sbb - sab * sab
            gated = not det > 0.0 or sbb * ya * ya - 2.0 * sab * ya * yb + saa * yb * yb > self._gate_2 * det
        if gated:
            if n != self.n_neighbours:
                self._initialize(measurement, "reinit_neighbour_change")
                return True
            self._rejections += 1
            if self._rejections >= self._reinit_after:
                self._initialize(measurement, "reinit_gated")
                return True
            self.counters.add("gated")
            return False
        self._rejections = 0
        self.n_neighbours = n
        if n == 1:
            gain = paa / s
            self._da = _wrap_2pi(self._da + gain * ya)
            self._db = _wrap_2pi(TWO_PI - self._da)
            p = paa * raa / s
            self._paa, self._pab, self._pbb = p, -p, p
            return True
        inv = 1.0 / det
        k11 = (paa * sbb - pab * sab) * inv
        k12 = (pab * saa - paa * sab) * inv
        k21 = (pab * sbb - pbb * sab) * inv
        k22 = (pbb * saa - pab * sab) * inv
        self._da = _wrap_2pi(self._da + k11 * ya + k12 * yb)
        self._db = _wrap_2pi(self._db + k21 * ya + k22 * yb)
        # P⁺ = P − K P (= P − P S⁻¹ P), one off-diagonal kept so P stays exactly symmetric.
        self._paa = paa - (k11 * paa + k12 * pab)
        self._pab = pab - (k11 * pab + k12 * pbb)
        self._pbb = pbb - (k21 * pab + k22 * pbb)
        return True
