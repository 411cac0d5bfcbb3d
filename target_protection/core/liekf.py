"""Left-invariant EKF of a target on SE(2) × R³ (SPEC §3), in the Defender's own ``odom`` frame.

State: planar pose X = (R(θ), p) ∈ SE(2) of the target in ``odom`` (m, rad), yaw rate ω (rad/s),
forward speed v ≥ 0 (m/s) and ground height z_g (m, ``odom`` z of the tracked point).
Error state (true minus estimate, body frame of the estimate):
ξ = [log(X̂⁻¹X)^∨; ω − ω̂; v − v̂; z_g − ẑ_g], corrected by X̂ ← X̂ exp(δ_{0:3}^), the rest additive.

Discretization (exact for the constant A between two updates):
* mean: the exact SE(2) exponential of the body twist (v̂ dt, 0, ω̂ dt), at every predict;
* Φ = exp(A dt) and Q_d = ∫₀^dt exp(Aτ) Q_c exp(Aτ)ᵀ dτ (the Van Loan integral) both in closed form,
  entries dt^k g(ω̂ dt) with Taylor series where the closed forms cancel (see :func:`discretize`);
  Q_c = diag(process_std²): x, y in m²/s, θ in rad²/s, ω in rad²/s³, v in m²/s³, z_g in m²/s;
  Q_d then carries the units of ξ's entries squared (m², rad², rad²/s², m²/s², m²).
* The covariance is propagated lazily: only when it is read (an update, :meth:`TargetLIEKF.estimate`),
  in one step from the time it was last brought up to date. A (ω̂, v̂ and the held flag) changes only
  at updates, so one step Φ(Σdt) equals the composition of the per-tick steps (to ~1e-15) and the
  100 Hz ticks cost only the mean; :meth:`TargetLIEKF.mean` is the covariance-free view for them.

Measurement: a virtual global position y = R_i m + p_i (m, ``odom``) with covariance N = R_i N_r R_iᵀ;
innovation z = [R̂ᵀ(y_xy − p̂); y_z − ẑ_g], H = rows (0, 1, 5) of I₆, S = H P Hᵀ + T N Tᵀ with
T = blockdiag(R̂ᵀ, 1); Joseph-form covariance update.

Decisions beyond the paper (evidence: Monte Carlo on tuning seeds >= 1000, SPEC §7 Target 1):
* Initialization. One fix carries no heading: the track starts *held* (as if stopped) with its
  heading unresolved (θ̂ = 0, σ_θ = initial_std[2]); heading, speed and position come from the
  first displacement, when the motion test below fires. This keeps the filter equivariant under a
  change of ``odom`` frame and avoids the v̂ ≥ 0 dead-lock of a heading off by more than 90° (v̂
  would be clamped at 0 and the heading never corrected).
* ZUPT. Enter when v̂ < zupt_enter_speed after an update *and* the fixes of the last
  zupt_entry_window_s fit no significant velocity (χ²(2) ZUPT_ENTRY_PROBABILITY; hysteresis: v̂
  alone, σ_v ≈ 0.05 m/s, stopped a target still driving at 0.05–0.2 m/s, mostly right after a
  hold exit, half of all entries on seeds >= 1000). While held: v̂ = 0 at entry, ω̂ re-anchored
  at 0 with σ = zupt_yaw_rate_std (the in-place rotation rate), position process noise scaled by
  zupt_position_noise_scale, heading noise active, and the *start hazard* modelled: v and ω keep
  process noise (zupt_start_speed_std, zupt_start_yaw_rate_std) and v stays coupled to the
  position (v̂ ≥ 0 estimated), so that a target driving off is followed, and honestly uncertain,
  before the hold ends; the position gets zupt_lateral_std² (1 − e^{−2σ_θ²})/2 more noise on
  both axes (with the heading uncertain a start goes sideways or backwards, which v̂ ≥ 0 cannot
  follow, as often as forward; isotropic, so frame-invariant). A track whose heading was never
  resolved has no forward direction: v stays decoupled, and the lateral noise is off or, with
  zupt_unresolved_lateral, at its limit for a uniform heading, zupt_lateral_std²/2 (off, a
  track held since its first fix narrows to σ ≈ 4 mm and a start puts NEES at 100–300: a fifth
  of all NEES excess on seeds 1000–1029, in the first seconds, where every run starts alike; on,
  NEES in band +0.006 there but Phase 1 RMSE +0.5 %, so off by default). At entry the
  heading variance grows by zupt_entry_heading_std²: the entry window's fixes showed no
  significant motion, so the heading information the moving model drew from them (through a
  v̂ of noise size) is spurious, and the target may have been turning in place meanwhile
  (RMS heading error at entry 0.85 rad against σ_θ 0.42 before). The held Jacobian is
  taken at v̂ = 0: a stopped target's fixes carry no heading (linearized at the small v̂ of a
  hold, the noise made σ_θ collapse: heading NEES 3 while held). Leave when v̂ is significant
  (χ²(1) ZUPT_EXIT_SPEED_PROBABILITY, heading resolved), when the newest fixes are displaced
  from the held position, or their fitted velocity is significant (χ²(2) tests; see
  :meth:`TargetLIEKF._leave_hold_if_moving`), the last two restarting position, speed, yaw rate
  and, when needed, heading from a line fitted to the recent fixes (a target that turned in
  place drives off sideways or backwards relative to θ̂, which v̂ ≥ 0 cannot follow). A tight
  pin (the SPEC's 0.01 rad/s) is overconfident whenever the target turns in place or still
  turns while it stops. Before the start hazard (v decoupled and ω constant while held), a
  start was invisible to the covariance until the exit (~0.6 s): 8 % of PHASE1 updates at NEES
  ≈ 32, 39 % of all NEES; per-instant NEES in band 0.49 → 0.80 with the retuned Q (standalone
  Monte Carlo of the SPEC §7 target, 50 runs, seeds 1000–1049).
* Robust restart. The hold's fixes include gated ones (a target that drives off is what the held
  model rejects), so outliers and spoofed reports are among them: the line is fitted robustly
  (consensus over pairs of fixes, then least squares on the consistent ones, :func:`.fix_fits.line_fit`),
  needs fix_fits.LINE_FIT_MIN_FIXES consistent fixes within ZUPT_FIT_WINDOW_S — or, failing that (dropout,
  ghosts), within ZUPT_FIT_LONG_WINDOW_S — and a line faster than max_speed, or farther from the
  held position than max_speed allows, is refused (the track stays held). Before (one outlier
  dropped from a 0.5 s window), two bad fixes restarted the track at 1.5–17 m/s; the true fixes
  were then gated and the track re-initialized, often onto a fake (``outliers``/``spoof`` Phase 1
  RMSE 3.9×/12× the clean one; 1.03×/1.08× now, seeds 1000–1015).
* Lost track. After lost_after_rejections gated updates in a row the track restarts at the newest
  fix only if reinit_consistent_fixes of the newest gated fixes (itself included) describe one
  plausible motion: pairwise no faster than max_speed, and on a constant-velocity line up to
  fix_fits.REINIT_MAX_ACCELERATION, within the χ²(3) REINIT_CONSISTENCY_PROBABILITY gate of their noise
  (:func:`.fix_fits.consistent_chain`). The target's own fixes do; a ghost that teleports at every report
  does not, so the filter cannot lock onto it (it coasts until true fixes return). The agreeing
  fixes seed the restarted hold's motion test.
* Delayed measurements. The posterior after every measurement of the last max_lag_s is kept; a
  late one is processed at its stamp and the later ones re-applied. Between two updates the state
  is a deterministic function of the last posterior and the elapsed time (A is constant), so this
  reproduces in-order processing to rounding. Counters record each measurement's outcome when it
  arrives (re-applications are not counted again).
"""

from __future__ import annotations

import bisect
import math
from typing import NamedTuple

import numpy as np
from scipy.stats import chi2

from target_protection.core.fix_fits import LINE_FIT_MIN_FIXES, Fix, Fix3, consistent_chain, line_fit
from target_protection.core.params import TargetFilterParams
from target_protection.core.se2 import between_se2, exp_se2, log_se2, wrap_angle
from target_protection.core.types import Counters, TargetEstimate, Vector, planar_velocity

_MEAS = [0, 1, 5]  # H: rows x, y, z_g of I₆
_EYE6 = np.eye(6)
_H = _EYE6[_MEAS]
# G = [I − KH | K] = _JOSEPH_LEFT − K _JOSEPH_RIGHT (see TargetLIEKF._correct).
_JOSEPH_LEFT = np.hstack((_EYE6, np.zeros((6, 3))))
_JOSEPH_RIGHT = np.hstack((_H, -np.eye(3)))


class TargetMean(NamedTuple):
    """A filter's mean at ``stamp`` (s) without its covariance, in the Defender's ``odom`` frame.

    position (3,) m = (x, y, z_g), read-only; heading rad; yaw_rate rad/s; speed m/s (forward);
    stopped: held (ZUPT, or heading not yet resolved). The fields mean what
    :class:`~target_protection.core.types.TargetEstimate`'s do.
    """

    stamp: float
    position: Vector
    heading: float
    yaw_rate: float
    speed: float
    stopped: bool

    @property
    def velocity_xy(self) -> Vector:
        """Horizontal velocity in ``odom`` (m/s); zero when judged stopped (:func:`planar_velocity`)."""
        return planar_velocity(self.speed, self.heading, self.stopped)


class UpdateResult(NamedTuple):
    """Outcome of one :meth:`TargetLIEKF.update`.

    nis: normalized innovation squared (3 dof), NaN when not computed; reason: None if accepted,
    else ``"non_finite"``, ``"bad_covariance"``, ``"too_old"``, ``"before_init"``, ``"future"`` or
    ``"gated"``; reinitialized: the measurement restarted the track (first fix or lost track).
    """

    accepted: bool
    nis: float
    reason: str | None
    reinitialized: bool


def error_state(estimate: TargetEstimate, x: float, y: float, theta: float, omega: float, v: float,
                z: float) -> Vector:
    """ξ of a truth against an estimate, both in the same ``odom`` frame: (6,) float array.

    Truth: position (x, y) m, heading θ rad, yaw rate ω rad/s, forward speed v m/s, height z m.
    ξ = [log(X̂⁻¹X)^∨ (m, m, rad); ω − ω̂; v − v̂; z − ẑ_g], the error the covariance describes.
    """
    px, py, pz = (float(value) for value in estimate.position)
    dx, dy, dtheta = between_se2(px, py, estimate.heading, x, y, theta)
    rho_x, rho_y, phi = log_se2(dx, dy, dtheta)
    return np.array([rho_x, rho_y, phi, omega - estimate.yaw_rate, v - estimate.speed, z - pz])


def nees(estimate: TargetEstimate, x: float, y: float, theta: float, omega: float, v: float, z: float) -> float:
    """Normalized estimation error squared ξᵀ P⁻¹ ξ (6 dof) of a truth (see :func:`error_state`)."""
    xi = error_state(estimate, x, y, theta, omega, v, z)
    return float(xi @ np.linalg.solve(estimate.covariance, xi))


# Taylor coefficients in θ² of the functions g(θ) below (odd ones carry an extra factor θ), used
# for |θ| < _SERIES_LIMIT where the closed forms cancel; both are accurate to ~3e-16 relative.
_SERIES_LIMIT = 2.0
_G_F3 = (0.041666666666666664, -0.001388888888888889, 2.48015873015873e-05, -2.755731922398589e-07,
         2.08767569878681e-09, -1.1470745597729725e-11, 4.779477332387385e-14, -1.5619206968586225e-16,
         4.110317623312165e-19, -8.896791392450574e-22, 1.6117375710961184e-24, -2.4795962632247976e-27,
         3.279889237069838e-30, -3.7699876288159054e-33)
_G_F4 = (0.16666666666666666, -0.008333333333333333, 0.0001984126984126984, -2.7557319223985893e-06,
         2.505210838544172e-08, -1.6059043836821613e-10, 7.647163731819816e-13, -2.8114572543455206e-15,
         8.22063524662433e-18, -1.9572941063391263e-20, 3.868170170630684e-23, -6.446950284384474e-26,
         9.183689863795546e-29, -1.1309962886447716e-31)
_G_TF3 = (0.03333333333333333, -0.0011904761904761906, 2.2045855379188714e-05, -2.505210838544172e-07,
          1.9270852604185937e-09, -1.0706029224547743e-11, 4.498331606952833e-14, -1.4797143443923793e-16,
          3.9145882126782523e-19, -8.509974375387505e-22, 1.5472680682522736e-24, -2.387759364586842e-27,
          3.166789608205361e-30, -3.6483751246605535e-33)
_G_TF4 = (0.125, -0.006944444444444444, 0.00017361111111111112, -2.48015873015873e-06, 2.296443268665491e-08,
          -1.4911969277048643e-10, 7.169215998581078e-13, -2.6552651846596585e-15, 7.809603484293113e-18,
          -1.8683261924146203e-20, 3.706996413521072e-23, -6.198990658061994e-26, 8.855700940088562e-29,
          -1.0932964123566126e-31)
_G_F33 = (0.0, 0.003968253968253968, -0.00030864197530864197, 1.2325637325637326e-05, -3.2503504725726946e-07,
          6.243144470657698e-09, -9.203586467825497e-11, 1.0771991601766658e-12, -1.0261075206600742e-14,
          8.111970610190972e-17, -5.408062927757621e-19, 3.08153019491944e-21, -1.517996889025413e-23,
          6.529020871973726e-26)
_G_F34 = (0.013888888888888888, -0.001388888888888889, 6.779100529100529e-05, -2.1127278071722516e-06,
          4.6823583529932736e-08, -7.823048497651672e-10, 1.0233392021678324e-11, -1.0774128966930779e-13,
          9.32876620171962e-16, -6.7600786596970275e-18, 4.160065763141244e-20, -2.201095489086849e-22,
          1.0119982351559275e-24, -4.0806383794179654e-27)
_G_F44 = (0.05, -0.005952380952380952, 0.00034722222222222224, -1.2776575276575277e-05, 3.285680369013702e-07,
          -6.26302709636043e-09, 9.212020839588534e-11, -1.077478661775051e-12, 1.026181897836115e-14,
          -8.112133073338138e-17, 5.40809258372893e-19, -3.0815347867643718e-21, 1.517997499763409e-23,
          -6.52902157732625e-26)


# The seven series as rows (F3, F4, TF3, TF4, F33, F34, F44), and the powers of θ² they multiply: one
# matrix-vector product evaluates them all (3× cheaper than seven Python Horner loops, same accuracy).
_G_SERIES = np.array((_G_F3, _G_F4, _G_TF3, _G_TF4, _G_F33, _G_F34, _G_F44))
_G_POWERS = np.arange(_G_SERIES.shape[1], dtype=float)


def _sinc(x: float) -> float:
    """sin x / x, 1 at 0."""
    return math.sin(x) / x if abs(x) > 1e-4 else 1.0 - x * x / 6.0


def discretize(dt: float, omega: float, speed: float, q: Vector, coupled: bool = True) -> tuple[Vector, Vector]:
    """Φ = exp(A dt) and Q_d = ∫₀^dt exp(Aτ) diag(q) exp(Aτ)ᵀ dτ for the Jacobian A at (ω̂, v̂), in closed form.

    dt s, ω̂ rad/s, v̂ m/s, q (6,) continuous spectral densities (units in the module docstring);
    ``coupled`` False drops A's v column (a held track without a heading: no forward direction for v). With
    θ = ω̂ dt, every entry is dt^k g(θ) for a few functions g (integrals of products of sin, cos and
    polynomials in τ), evaluated by closed forms or, for |θ| < 2 where those cancel, by their Taylor
    series: exact to rounding for any dt, no matrix exponential. Returns new (6, 6) arrays.
    """
    T, v = dt, speed
    th = omega * dt
    t2 = th * th
    c, s = math.cos(th), math.sin(th)
    sinc_half = _sinc(0.5 * th)
    g_f1 = 0.5 * sinc_half * sinc_half  # (1 − cos θ)/θ²
    g_f12 = 0.125 * th * sinc_half**4  # (1 − cos θ)²/(2θ³)
    g_cc = 0.5 + 0.5 * _sinc(2.0 * th)  # ∫cos²/T
    g_sc = 0.5 * th * _sinc(th) ** 2  # ∫sin cos/T
    if abs(th) < _SERIES_LIMIT:
        s_f3, g_f4, s_tf3, g_tf4, g_f33, s_f34, g_f44 = _G_SERIES.dot(t2**_G_POWERS).tolist()
        g_f3, g_tf3, g_f34 = th * s_f3, th * s_tf3, th * s_f34
    else:
        g_f3 = (0.5 * t2 + c - 1.0) / (t2 * th)
        g_f4 = (th - s) / (t2 * th)
        g_tf3 = (t2 * th / 3.0 + th * c - s) / (t2 * t2)
        g_tf4 = (0.5 * t2 - th * s - c + 1.0) / (t2 * t2)
        g_f33 = (t2 * th / 3.0 + 2.0 * th * c + 0.5 * th - 2.0 * s - 0.5 * s * c) / (t2 * t2 * th)
        g_f34 = 0.5 * (th - s) ** 2 / (t2 * t2 * th)
        g_f44 = (6.0 * th - 8.0 * s + 2.0 * s * c) / (4.0 * t2 * t2 * th)
    T2 = T * T
    T3 = T2 * T
    T5 = T3 * T2
    # Φ: sin θ/ω̂, (1 − cos θ)/ω̂, (θ − sin θ)/ω̂², (1 − cos θ)/ω̂².
    f1, f2, f3, f4 = T * _sinc(th), T * th * g_f1, T2 * th * g_f4, T2 * g_f1
    cv = 1.0 if coupled else 0.0
    Phi = np.array(((c, s, v * f2, v * f3, cv * f1, 0.0),
                    (-s, c, v * f1, v * f4, -cv * f2, 0.0),
                    (0.0, 0.0, 1.0, T, 0.0, 0.0),
                    (0.0, 0.0, 0.0, 1.0, 0.0, 0.0),
                    (0.0, 0.0, 0.0, 0.0, 1.0, 0.0),
                    (0.0, 0.0, 0.0, 0.0, 0.0, 1.0)))
    # ∫₀^T of the products that Φ(τ) diag(q) Φ(τ)ᵀ is made of.
    i_cc = T * g_cc
    i_ss = T - i_cc
    i_sc = T * g_sc
    i_1, i_2 = T2 * g_f1, T2 * th * g_f4
    i_3, i_4 = T3 * g_f3, T3 * g_f4
    i_t3, i_t4 = T2 * T2 * g_tf3, T2 * T2 * g_tf4
    i_22 = T3 * t2 * g_f44
    i_11 = T3 * 2.0 * g_f4 - i_22
    i_12 = T3 * g_f12
    i_33, i_34, i_44 = T5 * g_f33, T5 * g_f34, T5 * g_f44
    qx, qy, qt, qw, qv, qz = q.tolist()
    qv_c = qv * cv
    v2 = v * v
    q00 = qx * i_cc + qy * i_ss + v2 * (qt * i_22 + qw * i_33) + qv_c * i_11
    q01 = (qy - qx) * i_sc + v2 * (qt * i_12 + qw * i_34) - qv_c * i_12
    q11 = qx * i_ss + qy * i_cc + v2 * (qt * i_11 + qw * i_44) + qv_c * i_22
    q02 = v * (qt * i_2 + qw * i_t3)
    q12 = v * (qt * i_1 + qw * i_t4)
    q03, q13 = qw * v * i_3, qw * v * i_4
    q04, q14 = qv_c * i_1, -qv_c * i_2
    q22, q23, q33 = qt * T + qw * T3 / 3.0, 0.5 * qw * T2, qw * T
    Qd = np.array(((q00, q01, q02, q03, q04, 0.0),
                   (q01, q11, q12, q13, q14, 0.0),
                   (q02, q12, q22, q23, 0.0, 0.0),
                   (q03, q13, q23, q33, 0.0, 0.0),
                   (q04, q14, 0.0, 0.0, qv * T, 0.0),
                   (0.0, 0.0, 0.0, 0.0, 0.0, qz * T)))
    return Phi, Qd


_Point = tuple[float, float, float]  # a measured position (m, odom)
_Cov = tuple[float, float, float, float, float, float]  # N's entries 00, 01, 02, 11, 12, 22 (m²)


class _Snapshot(NamedTuple):
    """The whole filter state at ``time`` (s): what a delayed measurement rolls back to."""

    time: float
    x: float
    y: float
    theta: float
    omega: float
    speed: float
    z: float
    P: Vector
    stopped: bool
    resolved: bool
    rejections: int
    hold_fixes: tuple[Fix, ...]
    lost_fixes: tuple[Fix3, ...]


class _Entry(NamedTuple):
    """A measurement kept for re-application, and the posterior right after it."""

    stamp: float
    point: _Point
    cov: _Cov
    posterior: _Snapshot


class TargetLIEKF:
    """Left-invariant EKF of one target in the Defender's ``odom`` frame (module docstring).

    Call :meth:`predict` at the control rate and :meth:`update` with each virtual measurement;
    read :meth:`estimate`, or :meth:`mean` where the covariance is not needed (it then stays
    unpropagated until the next read or update). Times are stamps in seconds; nothing here reads a clock.
    """

    def __init__(self, params: TargetFilterParams) -> None:
        params.validate()
        self._params = params
        self._gate = math.inf if params.gate_probability >= 1.0 else float(chi2.ppf(params.gate_probability, 3))
        self._exit_chi2 = float(chi2.ppf(ZUPT_EXIT_PROBABILITY, 2))
        self._exit_velocity_chi2 = float(chi2.ppf(ZUPT_EXIT_VELOCITY_PROBABILITY, 2))
        self._reinit_chi2 = float(chi2.ppf(REINIT_CONSISTENCY_PROBABILITY, 3))
        q = np.square(np.asarray(params.process_std, dtype=float))
        self._q_moving = q
        q_held = q.copy()
        q_held[0:2] *= params.zupt_position_noise_scale
        q_held[3] = params.zupt_start_yaw_rate_std**2  # the start hazard (TargetFilterParams)
        q_held[4] = params.zupt_start_speed_std**2
        self._q_held = q_held
        self._q_held_now = q_held.copy()  # with the lateral start noise of the current hold (_materialize)
        self._q_lateral = params.zupt_lateral_std**2
        self._unresolved_lateral = 0.5 if params.zupt_unresolved_lateral else 0.0  # (1 − e^{−2σ²})/2 as σ_θ → ∞
        self._entry_chi2 = float(chi2.ppf(ZUPT_ENTRY_PROBABILITY, 2))
        self._exit_speed_chi2 = float(chi2.ppf(ZUPT_EXIT_SPEED_PROBABILITY, 1))
        self._P0 = np.square(np.asarray(params.initial_std, dtype=float))
        self.counters = Counters()
        # Φ and Q_d depend only on (dt, ω̂, v̂, held noise): computed once per update interval.
        self._cache: dict[float, tuple[Vector, Vector]] = {}
        self._cache_key: tuple[float, float, float, bool] | None = None
        self._tmp = np.empty((6, 6))
        self._tmp69 = np.empty((6, 9))
        self._joseph_block = np.zeros((9, 9))  # blockdiag(P, R) of the Joseph update
        self._P = np.zeros((6, 6))  # the covariance at self._P_time (s), <= self._time
        # The covariance as last written (update, restart, restore) at self._P_post_time. P at a later
        # time is always propagated from it in one step, so that reading the covariance (a node
        # publishing it every tick) never changes, even by rounding, what the filter computes.
        self._P_post = np.zeros((6, 6))
        self.reset()

    # ----------------------------------------------------------------------------------------- API

    @property
    def initialized(self) -> bool:
        """True once a first measurement has started the track."""
        return self._initialized

    @property
    def time(self) -> float:
        """Time (s) of the current state: the latest predict time or accepted stamp (-inf before any)."""
        return self._time

    def reset(self) -> None:
        """Forget the track and its history (the counters are kept)."""
        self._initialized = False
        self._time = self._P_time = self._P_post_time = -math.inf
        self._x = self._y = self._theta = self._omega = self._speed = self._z = 0.0
        self._P[...] = np.diag(self._P0)
        self._P_post[...] = self._P
        self._stopped = True
        self._resolved = False
        self._rejections = 0
        self._hold_fixes: tuple[Fix, ...] = ()  # the recent fixes (a hold's own since its entry): motion tests
        self._lost_fixes: tuple[Fix3, ...] = ()  # the gated fixes since the last accepted one (newest last)
        self._history: list[_Entry] = []
        self._base: _Snapshot | None = None
        self._estimate: TargetEstimate | None = None
        self._mean: TargetMean | None = None

    def predict(self, t: float) -> None:
        """Propagate the mean to time ``t`` (s), the covariance when next read (module docstring); a
        ``t`` not after :attr:`time`, or not finite, is a no-op (an inf would leave the mean NaN for good)."""
        if not self._time < t < math.inf:
            return
        if self._initialized:
            self._advance_mean(t - self._time)
            self._estimate = self._mean = None
        self._time = t

    def update(self, stamp: float, y: Vector, N: Vector) -> UpdateResult:
        """Process the virtual measurement ``y`` (3,) m in ``odom``, covariance ``N`` (3, 3) m², taken at ``stamp`` s.

        Refused (and counted) when non-finite, when N is not symmetric positive definite, when
        older than max_lag_s behind :attr:`time` or later than future_tolerance_s ahead of it. A late
        measurement within the lag is processed at its stamp and the later ones re-applied; the
        state ends at max(:attr:`time`, stamp).
        """
        checked = _checked_measurement(stamp, y, N)
        if isinstance(checked, str):
            return self._reject(checked)
        point, cov = checked
        p = self._params
        if stamp > self._time + p.future_tolerance_s and self._time > -math.inf:
            return self._reject("future")
        if stamp < self._time - p.max_lag_s:
            return self._reject("too_old")
        now = max(self._time, stamp)
        if not self._initialized:
            self._time = stamp
            self._start(point, cov)
            self._base = self._snapshot()
            self._history = []
            self._propagate_to(now)
            self.counters.add("initialized")
            return UpdateResult(True, math.nan, None, True)
        assert self._base is not None
        if stamp < self._base.time:
            return self._reject("before_init")
        history = self._history
        index = len(history)
        if index and stamp < history[-1].stamp:
            index = bisect.bisect_right([entry.stamp for entry in history], stamp)
        if index < len(history) or stamp < self._time:
            # Late: restart from the posterior just before its stamp.
            self._restore(history[index - 1].posterior if index else self._base)
        self._propagate_to(stamp)
        result = self._correct(point, cov)
        history.insert(index, _Entry(stamp, point, cov, self._snapshot()))
        for later in range(index + 1, len(history)):
            entry = history[later]
            self._propagate_to(entry.stamp)
            self._correct(entry.point, entry.cov)
            history[later] = entry._replace(posterior=self._snapshot())
        self._propagate_to(now)
        self._prune()
        if not result.accepted:
            self.counters.add(result.reason or "rejected")
        elif result.reinitialized:
            self.counters.add("reinitialized")
        return result

    def estimate(self) -> TargetEstimate:
        """Mean and 6×6 error-state covariance at :attr:`time` (``odom`` frame; see TargetEstimate).

        ``stopped`` is True while the track is held (ZUPT, or heading not yet resolved). The same
        object is returned until the state changes: treat its arrays as read-only. Brings the
        covariance up to date: a caller that needs only the mean should read :meth:`mean`.
        """
        if self._estimate is None:
            self._materialize()
            mean = self.mean()
            self._estimate = TargetEstimate(mean.stamp, mean.position, mean.heading, mean.yaw_rate, mean.speed,
                                            self._P.copy(), mean.stopped)
        return self._estimate

    def mean(self) -> TargetMean:
        """The mean at :attr:`time` without the covariance (no propagation of P; see :meth:`estimate`).

        The same object is returned until the state changes: treat its position as read-only.
        """
        if self._mean is None:
            self._mean = TargetMean(self._time, np.array((self._x, self._y, self._z)), self._theta, self._omega,
                                    self._speed, self._stopped)
        return self._mean

    def mean_at(self, stamp: float) -> TargetMean | None:
        """The mean the track had at a past ``stamp`` (s) given every measurement up to it: the posterior of
        the latest one at or before ``stamp`` (the start, if none), predicted to ``stamp`` (mean only). The
        current :meth:`mean` at :attr:`time`; None before the track's start, or of its history (max_lag_s),
        and after :attr:`time`."""
        if not self._initialized or not stamp <= self._time:
            return None
        if stamp == self._time:
            return self.mean()
        history = self._history
        index = bisect.bisect_right([entry.stamp for entry in history], stamp)
        posterior = history[index - 1].posterior if index else self._base
        if posterior is None or stamp < posterior.time:
            return None
        x, y, theta = _advanced(posterior.x, posterior.y, posterior.theta, posterior.omega, posterior.speed,
                                stamp - posterior.time)
        return TargetMean(stamp, np.array((x, y, posterior.z)), theta, posterior.omega, posterior.speed,
                          posterior.stopped)

    # ---------------------------------------------------------------------------- bookkeeping

    def _reject(self, reason: str) -> UpdateResult:
        self.counters.add(reason)
        return UpdateResult(False, math.nan, reason, False)

    def _snapshot(self) -> _Snapshot:
        self._materialize()  # a no-op where called now (just after an update); a snapshot must never hold a stale P
        return _Snapshot(self._time, self._x, self._y, self._theta, self._omega, self._speed, self._z,
                         self._P.copy(), self._stopped, self._resolved, self._rejections, self._hold_fixes,
                         self._lost_fixes)

    def _restore(self, s: _Snapshot) -> None:
        self._time = self._P_time = self._P_post_time = s.time
        self._x, self._y, self._theta = s.x, s.y, s.theta
        self._omega, self._speed, self._z = s.omega, s.speed, s.z
        self._P[...] = s.P
        self._P_post[...] = s.P
        self._stopped, self._resolved, self._rejections = s.stopped, s.resolved, s.rejections
        self._hold_fixes, self._lost_fixes = s.hold_fixes, s.lost_fixes

    def _prune(self) -> None:
        """Drop history older than max_lag_s; the newest dropped posterior becomes the base."""
        horizon = self._time - self._params.max_lag_s
        history = self._history
        drop = 0
        while drop < len(history) and history[drop].stamp < horizon:
            drop += 1
        if drop:
            self._base = history[drop - 1].posterior
            del history[:drop]

    # ------------------------------------------------------------------------------ prediction

    def _propagate_to(self, t: float) -> None:
        if t > self._time:
            self._advance_mean(t - self._time)
            self._time = t
        self._estimate = self._mean = None

    def _advance_mean(self, dt: float) -> None:
        self._x, self._y, self._theta = _advanced(self._x, self._y, self._theta, self._omega, self._speed, dt)

    def _materialize(self) -> None:
        """Bring P up to :attr:`time` from the last written covariance: P ← Φ P_post Φᵀ + Q_d over the
        whole interval (exact: A is constant between writes)."""
        if self._P_time == self._time or not self._initialized:
            return
        dt = self._time - self._P_post_time
        if not dt > 0.0:
            self._P[...] = self._P_post
            self._P_time = self._time
            return
        omega, speed = self._omega, self._speed
        # Held: A at v̂ = 0 (fixes of a stopped target carry no heading), v decoupled while there is no
        # heading, and the start noise off the heading, which grows with the heading variance last
        # written (-1 marks the moving model).
        resolved = self._resolved
        lateral = -1.0
        if self._stopped:
            lateral = 0.5 * (1.0 - math.exp(-2.0 * self._P_post[2, 2])) if resolved else self._unresolved_lateral
        key = (omega, speed, lateral, resolved)
        if key != self._cache_key:
            self._cache.clear()
            self._cache_key = key
            if lateral >= 0.0:
                self._q_held_now = self._q_held.copy()
                self._q_held_now[0:2] += self._q_lateral * lateral
        # Keyed on the exact interval: reusing Φ, Q_d for a merely close one would make the result
        # depend on which intervals were computed before (on who read the covariance when).
        cached = self._cache.get(dt)
        if cached is None:
            if len(self._cache) >= 4:  # odd intervals (late measurements, irregular reads): keep it small
                self._cache.clear()
            cached = (discretize(dt, omega, 0.0, self._q_held_now, coupled=resolved) if lateral >= 0.0
                      else discretize(dt, omega, speed, self._q_moving))
            self._cache[dt] = cached
        Phi, Qd = cached
        P = self._P
        Phi.dot(self._P_post, out=self._tmp).dot(Phi.T, out=P)
        P += Qd
        self._P_time = self._time

    def _commit(self) -> None:
        """P (at :attr:`time`, just written) becomes the covariance later times are propagated from."""
        self._P_post[...] = self._P
        self._P_post_time = self._P_time = self._time

    # ---------------------------------------------------------------------------------- update

    def _start(self, point: _Point, cov: _Cov) -> None:
        """(Re)start the track at the current time from one fix: held, heading unresolved.

        Position and z_g from the fix with its own covariance (θ̂ = 0, so T = I), the horizontal
        block's smallest eigenvalue and z_g's variance raised to at least initial_std²; θ, ω, v
        from initial_std, uncorrelated; v̂ = ω̂ = 0.
        """
        self._initialized = True
        self._P_time = self._time
        self._x, self._y, self._z = point
        self._theta = self._omega = self._speed = 0.0
        n00, n01, n02, n11, n12, n22 = cov
        P, P0 = self._P, self._P0
        P[...] = 0.0
        # Inflated isotropically until no horizontal direction is known better than initial_std
        # (a floor along the odom axes would not survive a change of frame).
        smallest = 0.5 * (n00 + n11) - math.hypot(0.5 * (n00 - n11), n01)
        lift = max(0.0, max(P0[0], P0[1]) - smallest)
        P[0, 0], P[0, 1], P[0, 5], P[1, 1], P[1, 5], P[5, 5] = n00 + lift, n01, n02, n11 + lift, n12, max(n22, P0[5])
        P[1, 0], P[5, 0], P[5, 1] = n01, n02, n12
        for i in (2, 3, 4):
            P[i, i] = P0[i]
        self._stopped = True
        self._resolved = False
        self._rejections = 0
        self._lost_fixes = ()
        self._hold_fixes = ((self._time, point[0], point[1], 0.5 * (n00 + n11)),)
        self._commit()

    def _correct(self, point: _Point, cov: _Cov) -> UpdateResult:
        """Process one measurement at the current time (the state is the prior at its stamp); whatever
        it wrote to P (update, hold entry or exit, restart) is committed."""
        result = self._measure(point, cov)
        self._commit()
        return result

    def _measure(self, point: _Point, cov: _Cov) -> UpdateResult:
        """The body of :meth:`_correct`."""
        self._materialize()
        # Every fix counts for the motion tests, gated ones included: a target that drives off is
        # exactly what the held model rejects.
        fix = (self._time, point[0], point[1], 0.5 * (cov[0] + cov[3]))
        self._hold_fixes = (*self._hold_fixes[1 - ZUPT_FIXES_KEPT:], fix)
        if self._stopped:
            self._leave_hold_if_moving()
        c, s = math.cos(self._theta), math.sin(self._theta)
        ex, ey = point[0] - self._x, point[1] - self._y
        z0, z1, z2 = c * ex + s * ey, -s * ex + c * ey, point[2] - self._z
        # T N Tᵀ with T = blockdiag(R̂ᵀ, 1): the noise in the target's body frame, cross terms kept.
        n00, n01, n02, n11, n12, n22 = cov
        r00 = c * c * n00 + 2.0 * c * s * n01 + s * s * n11
        r01 = (c * c - s * s) * n01 + c * s * (n11 - n00)
        r11 = s * s * n00 - 2.0 * c * s * n01 + c * c * n11
        r02 = c * n02 + s * n12
        r12 = c * n12 - s * n02
        P = self._P
        C = P.take(_MEAS, axis=1)  # P Hᵀ (6, 3)
        rows = C.tolist()
        (p00, p01, p05), p11, p15, p55 = rows[0], rows[1][1], rows[1][2], rows[5][2]
        a, b, e = p00 + r00, p01 + r01, p05 + r02
        d, f, g = p11 + r11, p15 + r12, p55 + n22
        # S⁻¹ from the cofactors of the symmetric S = [[a, b, e], [b, d, f], [e, f, g]].
        c00, c01, c02 = d * g - f * f, e * f - b * g, b * f - d * e
        c11, c12, c22 = a * g - e * e, b * e - a * f, a * d - b * b
        det = a * c00 + b * c01 + e * c02
        if not (det > 0.0 and a > 0.0 and c22 > 0.0):
            return UpdateResult(False, math.nan, "bad_covariance", False)
        w0 = (c00 * z0 + c01 * z1 + c02 * z2) / det
        w1 = (c01 * z0 + c11 * z1 + c12 * z2) / det
        w2 = (c02 * z0 + c12 * z1 + c22 * z2) / det
        nis = z0 * w0 + z1 * w1 + z2 * w2
        if nis > self._gate:
            self._rejections += 1
            gated = (self._time, point[0], point[1], point[2], (cov[0] + cov[3] + cov[5]) / 3.0)
            self._lost_fixes = (*self._lost_fixes[1 - LOST_FIXES_KEPT:], gated)
            if self._rejections < self._params.lost_after_rejections:
                return UpdateResult(False, nis, "gated", False)
            # Lost: restart only on fixes that agree with each other, never on a teleporting ghost.
            chain = consistent_chain(self._lost_fixes, self._params.reinit_consistent_fixes,
                                      self._params.max_speed, self._reinit_chi2)
            if chain is None:
                return UpdateResult(False, nis, "gated", False)
            self._start(point, cov)
            # The agreeing fixes seed the motion test: a target that drove off is followed at once.
            self._hold_fixes = tuple((t, x, y, var) for t, x, y, _, var in chain)
            return UpdateResult(True, nis, None, True)
        self._rejections = 0
        self._lost_fixes = ()
        # K = P Hᵀ S⁻¹, δ = K z = P Hᵀ (S⁻¹ z); Joseph form (I − KH) P (I − KH)ᵀ + K R Kᵀ, computed
        # as G B Gᵀ with G = [I − KH | K], B = blockdiag(P, R). ndarray.dot: numpy's matmul costs
        # ~3× more per call on 6×6 operands.
        inv = 1.0 / det
        K = C.dot(np.array(((c00 * inv, c01 * inv, c02 * inv), (c01 * inv, c11 * inv, c12 * inv),
                            (c02 * inv, c12 * inv, c22 * inv))))
        delta = [r0 * w0 + r1 * w1 + r2 * w2 for r0, r1, r2 in rows]
        G = _JOSEPH_LEFT - K.dot(_JOSEPH_RIGHT)
        B = self._joseph_block
        B[:6, :6] = P
        B[6:, 6:] = ((r00, r01, r02), (r01, r11, r12), (r02, r12, n22))
        G.dot(B, out=self._tmp69).dot(G.T, out=P)
        tmp = self._tmp
        np.add(P, P.T, out=tmp)
        np.multiply(tmp, 0.5, out=P)
        self._apply(delta)
        speed = self._speed = max(self._speed, 0.0)  # forward-only vehicle
        if self._stopped:
            if self._resolved and speed * speed > self._exit_speed_chi2 * P[4, 4]:
                self._stopped = False  # driving off along the heading: the state already follows it
        elif self._params.zupt_enabled and speed < self._params.zupt_enter_speed and self._stationary():
            self._enter_hold()
        return UpdateResult(True, nis, None, False)

    def _stationary(self) -> bool:
        """No significant velocity in a robust line fit to the fixes of the last zupt_entry_window_s
        (χ²(2) ZUPT_ENTRY_PROBABILITY); True without a fit (too few consistent fixes: v̂ decides)."""
        fit = line_fit(self._hold_fixes, self._time - self._params.zupt_entry_window_s, self._params.max_speed)
        if fit is None:
            return True
        ux, uy, var_u = fit[0], fit[1], fit[2]
        return ux * ux + uy * uy <= self._entry_chi2 * var_u

    def _apply(self, delta: list[float]) -> None:
        """X̂ ← X̂ exp(δ_{0:3}^); ω̂, v̂, ẑ_g additive."""
        dx, dy, dtheta = exp_se2(delta[0], delta[1], delta[2])
        c, s = math.cos(self._theta), math.sin(self._theta)
        self._x += c * dx - s * dy
        self._y += s * dx + c * dy
        self._theta = wrap_angle(self._theta + dtheta)
        self._omega += delta[3]
        self._speed += delta[4]
        self._z += delta[5]

    # ---------------------------------------------------------------------------------- ZUPT

    def _enter_hold(self) -> None:
        """Stopped: v̂ = 0; ω̂ re-anchored at 0 with σ = zupt_yaw_rate_std; heading variance + zupt_entry_heading_std².

        The re-anchoring is a zero pseudo-measurement of the stop's yaw rate, a new variable (the
        driving yaw rate ends with the stop), so it informs no other state. v keeps its variance
        and correlations (v̂ < zupt_enter_speed ≪ σ_v: setting it to 0 is a shift within its noise).
        The heading's added variance undoes what the moving model drew from the motionless fixes of
        the entry window (module docstring); P stays SPD.
        """
        self._stopped = True
        self._speed = self._omega = 0.0
        pin = self._params.zupt_yaw_rate_std
        P = self._P
        _isolate(P, 3, pin * pin)
        P[2, 2] += self._params.zupt_entry_heading_std ** 2
        self._hold_fixes = ()

    def _leave_hold_if_moving(self) -> None:
        """Motion test of a held track; on motion, restart heading, speed, yaw rate and position.

        A line is fitted robustly to the fixes of the last ZUPT_FIT_WINDOW_S, or if they are too few
        of the last ZUPT_FIT_LONG_WINDOW_S (:func:`.fix_fits.line_fit`: the fixes inconsistent with it left
        out, no line faster than max_speed); without one, the track stays held. Motion is declared
        when the mean displacement of the newest ZUPT_EXIT_FIXES of the line's fixes from the held
        position (each clipped at ZUPT_EXIT_CLIP_SIGMAS σ) exceeds the χ²(2) quantile
        ZUPT_EXIT_PROBABILITY, or when the line's velocity is significant at
        ZUPT_EXIT_VELOCITY_PROBABILITY (a held position with large process noise follows a slow
        start). The fit gives the new velocity and the current position; its heading replaces the
        filter's when the filter has none, when the fit is the more certain, or when the two
        disagree beyond 3σ (an in-place rotation during the stop). No exit to a line the target
        could not have reached from the held position at max_speed within the fitted span (with
        the χ²(2) ZUPT_EXIT_VELOCITY_PROBABILITY margin of the two positions' noise).
        """
        fixes = self._hold_fixes
        if len(fixes) < ZUPT_EXIT_FIXES:
            return
        fit = line_fit(fixes, self._time - ZUPT_FIT_WINDOW_S, self._params.max_speed)
        if fit is None and len(fixes) > LINE_FIT_MIN_FIXES:
            fit = line_fit(fixes, self._time - ZUPT_FIT_LONG_WINDOW_S, self._params.max_speed)
        if fit is None:
            return
        ux, uy, var_u, px, py, var_c, used = fit
        P = self._P
        var_p = 0.5 * (P[0, 0] + P[1, 1])
        # A target that drove off left the held position at most max_speed ago over the fitted span: a line
        # farther off is a majority of fakes (a steady spoof) or a loss, for the gate and re-initialization.
        jump = math.hypot(px - self._x, py - self._y) - self._params.max_speed * (self._time - used[0][0])
        if jump > 0.0 and jump * jump > self._exit_velocity_chi2 * (var_c + var_p):
            return
        sx = sy = s_var = 0.0
        for _, x, y, var in used[-ZUPT_EXIT_FIXES:]:
            ex, ey = x - self._x, y - self._y
            norm = math.hypot(ex, ey)
            limit = ZUPT_EXIT_CLIP_SIGMAS * math.sqrt(var + var_p)
            if norm > limit:
                ex, ey = ex * limit / norm, ey * limit / norm
            sx += ex
            sy += ey
            s_var += var
        k = ZUPT_EXIT_FIXES
        displaced = (sx * sx + sy * sy) / (k * k) > self._exit_chi2 * (s_var / (k * k) + var_p)
        speed2 = ux * ux + uy * uy
        moving = displaced or speed2 > self._exit_velocity_chi2 * var_u
        if not moving or speed2 <= 0.0:
            return
        heading = math.atan2(uy, ux)
        var_heading = min(var_u / speed2, self._P0[2])
        if (not self._resolved or var_heading < P[2, 2]
                or wrap_angle(heading - self._theta) ** 2 > 9.0 * (P[2, 2] + var_heading)):
            self._theta = heading
            _isolate(P, 2, var_heading)
            self._resolved = True
        self._speed = max(0.0, ux * math.cos(self._theta) + uy * math.sin(self._theta))
        _isolate(P, 4, max(var_u, self._P0[4]))
        self._omega = 0.0
        _isolate(P, 3, self._P0[3])
        # The held position lags a target that drove off: take the fit's, uncorrelated (which also
        # makes the body-frame position block indifferent to a heading just replaced).
        self._x, self._y = px, py
        for i in (0, 1):
            P[i, :] = 0.0
            P[:, i] = 0.0
        P[0, 0] = P[1, 1] = var_c
        self._stopped = False  # the fixes are kept: the entry test needs the recent ones


# ZUPT motion test and restart (chosen from Monte Carlo evidence on seeds >= 1000, SPEC §7 profile).
ZUPT_EXIT_FIXES = 3  # newest fixes whose mean displacement decides "moving"
ZUPT_EXIT_PROBABILITY = 0.95  # χ²(2) quantile of that displacement (5.99)
ZUPT_EXIT_CLIP_SIGMAS = 2.5  # each fix's displacement is clipped at this many σ
# s of fixes fitted by a line to restart the motion states; the longer window only when the shorter has
# too few consistent fixes (30 % dropout, one report in two spoofed): it lags an accelerating start
# (restart speed bias −0.09 m/s against −0.02 m/s over 40 starts from rest), so it is not the first choice.
ZUPT_FIT_WINDOW_S = 0.5
ZUPT_FIT_LONG_WINDOW_S = 0.8
ZUPT_EXIT_VELOCITY_PROBABILITY = 0.999  # χ²(2) quantile of the fitted velocity (13.8)
ZUPT_EXIT_SPEED_PROBABILITY = 0.99  # χ²(1) quantile of a held v̂ (6.63) that ends the hold
ZUPT_ENTRY_PROBABILITY = 0.95  # χ²(2) quantile the entry window's fitted velocity must stay under (5.99)
ZUPT_FIXES_KEPT = 12  # fixes of a hold remembered (>= the fit window at 10 Hz, with room for faster sensors)
# Re-initialization of a lost track (TargetFilterParams.reinit_consistent_fixes, max_speed).
LOST_FIXES_KEPT = 8  # gated fixes remembered for the consistency test
REINIT_CONSISTENCY_PROBABILITY = 0.999  # χ²(3) quantile of the fixes' disagreement beyond plausible motion


def _advanced(x: float, y: float, theta: float, omega: float, speed: float, dt: float) -> tuple[float, float, float]:
    """Pose (x, y m, θ rad) after ``dt`` s at yaw rate ω (rad/s) and forward speed v (m/s): the exact SE(2)
    exponential of the body twist (v dt, 0, ω dt)."""
    dx, dy, dtheta = exp_se2(speed * dt, 0.0, omega * dt)
    c, s = math.cos(theta), math.sin(theta)
    return x + (c * dx - s * dy), y + (s * dx + c * dy), wrap_angle(theta + dtheta)


def _isolate(P: Vector, i: int, variance: float) -> None:
    """Make state ``i`` uncorrelated with the others, with the given variance (P stays SPD)."""
    P[i, :] = 0.0
    P[:, i] = 0.0
    P[i, i] = variance


def _checked_measurement(stamp: float, y: Vector, N: Vector) -> tuple[_Point, _Cov] | str:
    """The measurement as floats (N symmetrized), or the reason to refuse it.

    Raises ValueError on wrong shapes (a caller's bug); returns ``"non_finite"`` for NaN/inf in
    the stamp, y or N, ``"bad_covariance"`` for an N that is not symmetric positive definite.
    """
    y_arr = np.asarray(y, dtype=float)
    N_arr = np.asarray(N, dtype=float)
    if y_arr.shape != (3,) or N_arr.shape != (3, 3):
        raise ValueError(f"y must be (3,) and N (3, 3), got {y_arr.shape} and {N_arr.shape}")
    y0, y1, y2 = y_arr.tolist()
    (a, b, e), (b2, d, f), (e2, f2, g) = N_arr.tolist()
    # A sum is finite only if every term is (an overflow to inf is refused too).
    if not math.isfinite(stamp + y0 + y1 + y2 + a + b + e + b2 + d + f + e2 + f2 + g):
        return "non_finite"
    tolerance = 1e-9 * (abs(a) + abs(d) + abs(g))
    if abs(b - b2) > tolerance or abs(e - e2) > tolerance or abs(f - f2) > tolerance:
        return "bad_covariance"
    b, e, f = 0.5 * (b + b2), 0.5 * (e + e2), 0.5 * (f + f2)
    minor = a * d - b * b
    det = a * (d * g - f * f) - b * (b * g - f * e) + e * (b * f - d * e)
    if not (a > 0.0 and minor > 0.0 and det > 0.0):
        return "bad_covariance"
    return (y0, y1, y2), (a, b, e, d, f, g)
