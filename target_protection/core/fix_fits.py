"""Robust tests on a track's recent position fixes (``odom`` frame, m, s): what the target filter
(:mod:`target_protection.core.liekf`) decides motion and restarts on.

* :func:`line_fit`: a constant-velocity line through the fixes of a window, robust to outliers and
  spoofed reports (a consensus over pairs of fixes, then least squares on the consistent ones): the held
  track's motion test and the restart of its motion states.
* :func:`consistent_chain`: the newest fix and earlier ones that describe one plausible motion (no faster
  than max_speed, on a constant-velocity line up to REINIT_MAX_ACCELERATION): a lost track restarts
  only on those, so it cannot lock onto a ghost that teleports at every report.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

Fix = tuple[float, float, float, float]  # (t s, x m, y m, per-axis variance m²) of a fix in odom
Fix3 = tuple[float, float, float, float, float]  # (t s, x m, y m, z m, per-axis variance m²) of a gated fix

LINE_FIT_MIN_FIXES = 4  # consistent fixes a line needs (then one outlier among them stands out)
# A fix is inconsistent with a line when its squared 2D residual exceeds this many times its per-axis
# variance (over its share 1 − h of the noise for a fitted line): about 4σ per axis.
FIT_OUTLIER_SCORE = 32.0
LEVERAGE_ONE_TOLERANCE = 1e-9  # a fix's noise share 1 − h below this: the line passes through it (h = 1)
REINIT_WINDOW_S = 1.0  # s: the agreeing fixes lie within this of the newest (max_speed motion grows with it)
# m/s²: the agreeing fixes may bend off a straight line this much (SPEC §7: Target 1's teleop steps reach
# ~1.2 m/s², Target 2's controller 1 m/s²)
REINIT_MAX_ACCELERATION = 2.0


def line_fit(fixes: tuple[Fix, ...], since: float, max_speed: float
              ) -> tuple[float, float, float, float, float, float, list[Fix]] | None:
    """Robust least-squares constant-velocity line through the fixes at t >= since (odom, m and s).

    Returns (u_x, u_y, var_u, x, y, var_c, used): velocity m/s and its per-axis variance m²/s², the
    line's position at the newest fix's time with its per-axis variance m², and the fixes it rests
    on (time order). If a fix is inconsistent with the least-squares line (FIT_OUTLIER_SCORE), the
    line is found again by a consensus over all pairs of fixes (:func:`_consensus`: robust to half
    of them or more being outliers that do not agree with each other, a ghost teleporting at every
    report) and refitted on the consistent ones, the worst dropped while one is still inconsistent
    (several outliers pull a least-squares line, so that dropping only the worst one is not enough).
    None with fewer than LINE_FIT_MIN_FIXES consistent fixes, or for a line faster than
    ``max_speed`` m/s: a restart at an impossible speed would lose the track.
    """
    used = [f for f in fixes if f[0] >= since - 1e-9]
    if len(used) < LINE_FIT_MIN_FIXES:
        return None
    fit = _least_squares(used)
    if fit is not None and max(fit[-1]) > FIT_OUTLIER_SCORE * fit[-2]:
        used = _consensus(used, max_speed)
        fit = _least_squares(used) if len(used) >= LINE_FIT_MIN_FIXES else None
        while fit is not None:
            scores = fit[-1]
            worst = max(range(len(used)), key=scores.__getitem__)
            if scores[worst] <= FIT_OUTLIER_SCORE * fit[-2]:
                break
            del used[worst]
            fit = _least_squares(used) if len(used) >= LINE_FIT_MIN_FIXES else None
    if fit is None:
        return None
    t_mean, x_mean, y_mean, ux, uy, stt, var_fix, _ = fit
    if ux * ux + uy * uy > max_speed * max_speed:
        return None
    t_end = fixes[-1][0] - t_mean
    var_c = var_fix * (1.0 / len(used) + t_end * t_end / stt)
    return ux, uy, var_fix / stt, x_mean + ux * t_end, y_mean + uy * t_end, var_c, used


_PAIRS: dict[int, tuple[NDArray[np.intp], NDArray[np.intp]]] = {}  # n → index arrays (i < j) of all pairs


def _consensus(used: list[Fix], max_speed: float) -> list[Fix]:
    """The fixes consistent with the best line through two of them (MSAC), in time order.

    Every pair of fixes (i, j) at distinct times defines a line, unless it is faster than
    ``max_speed`` beyond the pair's noise; a fix's score is its squared 2D residual from the line
    over its per-axis variance, capped at FIT_OUTLIER_SCORE, and the pair of least total score wins
    (most consistent fixes, then the tightest). Its fixes within the cap are returned (the pair's
    own included); none when no pair is plausible. Vectorized over the pairs (n ≤ ZUPT_FIXES_KEPT).
    """
    n = len(used)
    pairs = _PAIRS.get(n)
    if pairs is None:
        pairs = _PAIRS[n] = np.triu_indices(n, 1)
    i, j = pairs
    t, x, y, var = np.array(used).T
    dt = t[j] - t[i]
    dx, dy = x[j] - x[i], y[j] - y[i]
    plausible = dt > 1e-9
    dt = np.where(plausible, dt, 1.0)
    excess = np.maximum(np.hypot(dx, dy) - max_speed * dt, 0.0)
    plausible &= excess * excess <= FIT_OUTLIER_SCORE * (var[i] + var[j])
    if not plausible.any():
        return []
    along = (t[None, :] - t[i, None]) / dt[:, None]  # (pairs, n): 0 at fix i, 1 at fix j
    rx = x[None, :] - x[i, None] - along * dx[:, None]
    ry = y[None, :] - y[i, None] - along * dy[:, None]
    score = np.minimum((rx * rx + ry * ry) / var[None, :], FIT_OUTLIER_SCORE)
    cost = np.where(plausible, score.sum(axis=1), np.inf)
    keep = score[int(np.argmin(cost))] < FIT_OUTLIER_SCORE
    return [fix for fix, kept in zip(used, keep.tolist(), strict=True) if kept]


def consistent_chain(fixes: tuple[Fix3, ...], count: int, max_speed: float, gate: float) -> list[Fix3] | None:
    """The newest fix and ``count`` − 1 earlier ones of one plausible motion (time order), or None.

    Collected greedily from the newest back within REINIT_WINDOW_S, skipping fixes that do not fit (a
    true fix between ghosts still counts): a fix joins if it agrees with every one taken
    (:func:`_agree`: no faster than ``max_speed`` m/s) and, from the third on, if the one taken before
    lies on the constant-velocity line between it and the next (:func:`_on_line`). The line test is what
    stops ghosts confined near the target, which a speed bound over up to a second does not separate;
    ``gate`` is the χ²(3) quantile both tests use.
    """
    newest = fixes[-1]
    chain = [newest]  # newest first
    for fix in reversed(fixes[:-1]):
        if len(chain) >= count or newest[0] - fix[0] > REINIT_WINDOW_S:
            break
        if (all(_agree(fix, other, max_speed, gate) for other in chain)
                and (len(chain) < 2 or _on_line(fix, chain[-1], chain[-2], gate))):
            chain.append(fix)
    return chain[::-1] if len(chain) >= count else None


def _on_line(a: Fix3, b: Fix3, c: Fix3, gate: float) -> bool:
    """Fix b (t_a < t_b < t_c) lies on the line from a to c, within the χ²(3) ``gate`` of the noise of its
    residual plus the chord deviation a_max T²/8 of a target accelerating at REINIT_MAX_ACCELERATION."""
    span = c[0] - a[0]
    if not span > 0.0:
        return False
    f = (b[0] - a[0]) / span
    rx, ry, rz = (b[i] - a[i] - f * (c[i] - a[i]) for i in (1, 2, 3))
    excess = max(0.0, math.sqrt(rx * rx + ry * ry + rz * rz) - 0.125 * REINIT_MAX_ACCELERATION * span * span)
    return excess * excess <= gate * (b[4] + (1.0 - f) ** 2 * a[4] + f * f * c[4])


def _agree(a: Fix3, b: Fix3, max_speed: float, gate: float) -> bool:
    """Two fixes (t, x, y, z, per-axis variance) could be of one target moving at <= max_speed (m/s)."""
    excess = max(0.0, math.sqrt((a[1] - b[1]) ** 2 + (a[2] - b[2]) ** 2 + (a[3] - b[3]) ** 2)
                 - max_speed * abs(a[0] - b[0]))
    return excess * excess <= gate * (a[4] + b[4])


def _least_squares(used: list[Fix]) -> tuple[float, float, float, float, float, float, float, list[float]] | None:
    """(t̄, x̄, ȳ, u_x, u_y, Σ(t − t̄)², mean variance, scores) of the line through ``used``; the
    scores are each fix's squared residual over its share 1 − h of the noise (h: leverage)."""
    n = len(used)
    if n < 3:
        return None
    t_mean = sum(f[0] for f in used) / n
    x_mean = sum(f[1] for f in used) / n
    y_mean = sum(f[2] for f in used) / n
    var_fix = sum(f[3] for f in used) / n
    stt = sxt = syt = 0.0
    for t, x, y, _ in used:
        dt = t - t_mean
        stt += dt * dt
        sxt += dt * (x - x_mean)
        syt += dt * (y - y_mean)
    if stt <= 0.0:
        return None
    ux, uy = sxt / stt, syt / stt
    scores = []
    for t, x, y, _ in used:
        share = 1.0 - 1.0 / n - (t - t_mean) ** 2 / stt
        # Leverage 1 (the only fix at its time, all others sharing one): the line passes through it, so its
        # residual tells nothing (0/0); it cannot be shown inconsistent.
        residual = (x - x_mean - ux * (t - t_mean)) ** 2 + (y - y_mean - uy * (t - t_mean)) ** 2
        scores.append(residual / share if share > LEVERAGE_ONE_TOLERANCE else 0.0)
    return t_mean, x_mean, y_mean, ux, uy, stt, var_fix, scores
