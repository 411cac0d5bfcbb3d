"""Adaptive encirclement of a moving target (SPEC §5.1, paper §III-A), closed-loop radius variant.

The brain calls :func:`encircle` once per control tick with its own position, the filtered target
state and the filtered phase gaps, all in its own ``odom`` frame (m, m/s, rad, rad/s, s). Rotation
about the target is counter-clockwise (ω > 0 ahead), matching the gaps of
:mod:`target_protection.core.phase_gaps`. The only state is the phase reference, which the caller
carries from one command (``reference_phase``) to the next call.

Phase reference (decision, beyond SPEC §5.1's closed-loop placement). Placing each waypoint at the
*measured* phase φ_i + ω_i Δt makes the tangential position unservoed: whatever the vehicle loses
tangentially while it lags the target (a start after a stop, a turn, a jump of the target estimate)
becomes a permanent phase shift, with opposite signs on the two sides of the target, which only
the (slow, k_φ-limited) phase law undoes. The waypoint therefore advances an integrated reference
φ_ref ← φ_ref + ω_i Δt, clipped to within ``phase_servo_limit`` of the measured phase (anti-windup:
a saturated or blocked vehicle cannot run up a debt). With the limit at 0 this is the closed-loop
placement again. Evidence (paper scenario, seeds 1000–1039, the reference passed back by the
caller vs. not): Phase-1 formation error 13.0° → 12.2° (6.5° → 5.5° after the first 3 s, whose
start-up spreading dominates the rest), Phase-2 11.4° → 9.1° (duration-weighted); the Phase-1
gap-estimate RMSE rises 3.30° → 3.41° (the servo makes the neighbours' rates livelier). It also
removes the extra ω Δt/τ of rate that the one-tick lead of the measured-phase placement adds
through the position loop.

Acceleration lead (decision, beyond SPEC §5.1). The vehicle's position loop, fed the waypoint and
the velocity feed-forward, lags a reference that accelerates at a by about a/ω_n² (0.06 s² here): 7 cm while
Target 1 starts at 1.2 m/s², the same for every Defender, since they all follow the one target. A common
shift moves each Defender's phase about the target differently (by its tangential component over r), so the
gaps open and close with every start, stop and turn, and the phase law, which takes that for spacing error,
overshoots once the loops catch up: the 3-Defender ring's formation error is ~5° RMS in steady state, ~30 %
less with vehicles 2.5× stiffer (ω_n 10 rad/s) and 3× the acceleration. The brain therefore moves the
waypoint by ``acceleration_lead`` times the target's acceleration, estimated from its filtered velocity
(:func:`acceleration_lead`; numbers in EncirclementParams). Only v_t's derivative: the derivative of the
whole feed-forward would turn every phase-law correction into a position kick (Phase-2 gap RMSE 2.52° → 2.72°).

Phase law (decision, SPEC §5.1):

    ω_i = ω_d + k_φ (1/d_behind − 1/d_ahead),   d_ahead, d_behind ∈ (0, 2π) unwrapped.

The paper's eq. 1 is ω_i = ω_d + k_φ (1/φ^{ki} + 1/φ^{ji}) with φ^{ki} = φ_i − φ_k and
φ^{ji} = φ_i − φ_j wrapped to [−π, π]. The leader is ahead by d_ahead, so φ^{ki} = −d_ahead, and
the follower behind by d_behind, so φ^{ji} = +d_behind: both laws agree while both gaps are ≤ π.
Beyond π the wrap turns φ^{ki} = −d_ahead into 2π − d_ahead > 0 (and φ^{ji} into d_behind − 2π < 0):
a far leader is read as a close follower, its term flips sign (−1/d → +1/(2π − d)) and jumps by
2/π at d = π. That happens with n = 2 (whose equilibrium d = π sits exactly on the jump), with one
neighbour seen, at start-up and after a loss; the unwrapped law stays smooth there.

Stability (linearized about equal gaps D = 2π/n, gaps held for T_u): the gap dynamics are
k_φ/D² times the ring Laplacian, whose eigenvalues reach −4, so forward stepping is stable only for
k_φ < D²/(2 T_u) (:func:`stable_k_phi_bound`); acting L updates late, only for
k_φ/D² < sin(π/(4L + 2))/(2 T_u) (:func:`stable_kappa`).

Scale (decision, SPEC §5.1). With k_φ = κ (2π/n)² (the ``swarm-N`` scenarios derive k_φ so from
``scaling.kappa``, :func:`~target_protection.sim.scenario.apply_scaling`) the bound on κ is the same for
every n. In closed loop (100 Hz gap prediction, the vehicle's lag, 10 Hz measurements through the gap
filter) the formation of 10 and of 30 Defenders breaks up between κ = 4 and 5 (seed 1000, Phase 1 only:
formation error 3.5° → 14° at n = 10, 1.1° → 2.6° at n = 30): :func:`stable_kappa` with an effective
lag of 0.08 s. κ = 1 s⁻¹ keeps a factor 4.5 below it, which the 1/d law needs: a gap at half its
nominal size has four times the local gain (start-up). The paper's k_φ = 2.1 at n = 3 is κ = 0.48.

Neutralization collapse (decision, SPEC §5.3). The SPEC's constant 0.25 m/s needs (r_min − capture radius)/s
≈ 1.6 s from r_min = 0.5 m, plus the vehicle's lag (1.76 s from NEUTRALIZATION to interception, mean of paper
seeds 1000–1099), while an attacker that Target 1 drives toward closes the 0.7 m between the red zone and the
breach at up to ≈ 0.45 m/s: 1.55 s. :func:`collapse_rate` (``neutralization.adaptive``) keeps that rate as a
floor and speeds up from this Defender's own time to breach (:func:`time_to_breach`), so that the collapse
ends within ``breach_time_fraction`` of it. Nothing changes before NEUTRALIZATION. Evidence (seeds ≥ 1000):
paper 1000–1099, 99 → 100 neutralized (seed 1026 breached), NEUTRALIZATION → interception 1.76 → 1.09 s, 0
collisions both; a low (0.35 m), fast (0.25–0.30 m/s) attacker from 4 m, seeds 1000–1039: 39 → 40 of 40, the
smallest margin at interception (Target 2's 3D distance to Target 1 minus 0.3 m) 0.005 → 0.33 m. A fraction
of 0.7 left 0.25 m (first 15 of those seeds). Hence on by default; ``adaptive: false`` is the SPEC's constant rule.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from target_protection.core.params import EncirclementParams, NeutralizationParams
from target_protection.core.types import Vector

TWO_PI = 2.0 * math.pi


class EncircleCommand(NamedTuple):
    """One encirclement set-point, in the Defender's ``odom`` frame.

    position: (3,) waypoint, m. velocity: (3,) feed-forward, m/s (z = 0).
    omega: commanded angular rate ω_i about the target, rad/s. nominal_omega: ω_d saturated at ±omega_max, rad/s:
    the rate at which neighbours at equal gaps turn (what the gap filter predicts them with; ω_d itself grows
    as 1/r in the collapse).
    radius: r_i, m. phase: measured own phase φ_i about the filtered target, rad.
    reference_phase: phase of the waypoint, rad: pass it back as the next call's ``reference_phase``.
    """

    position: Vector
    velocity: Vector
    omega: float
    nominal_omega: float
    radius: float
    phase: float
    reference_phase: float


def stable_k_phi_bound(n: int, update_period: float) -> float:
    """Largest stable phase-law gain k_φ (rad²/s) for ``n`` Defenders whose gap estimates change
    every ``update_period`` s: (2π/n)² / (2 T_u) (SPEC §5.1)."""
    if n < 2:
        raise ValueError(f"n must be >= 2, got {n!r}")
    if not update_period > 0.0:
        raise ValueError(f"update_period must be > 0, got {update_period!r}")
    spacing = TWO_PI / n
    return spacing * spacing / (2.0 * update_period)


def stable_kappa(update_period: float, lag: float = 0.0) -> float:
    """Largest stable normalized gain κ = k_φ / (2π/n)² (1/s), for any n, when the gap estimates change
    every ``update_period`` s and act ``lag`` s late (vehicle response, estimation): sin(π/(4L + 2))/(2 T_u)
    with L = lag/T_u.

    Linearized about equal gaps D = 2π/n, each ring mode of the gaps obeys x_{k+1} = x_k − λ κ T_u x_{k−L}
    with λ ∈ (0, 4] the ring Laplacian's eigenvalue (k_φ/D² = κ). That delay recursion is stable exactly for
    λ κ T_u < 2 sin(π/(2(2L + 1))); the fastest mode (λ = 4) sets the bound. Without lag it is 1/(2 T_u),
    :func:`stable_k_phi_bound` normalized; for L ≫ 1 it tends to π/(8 τ), the continuous-time bound of
    ẋ = −4κ x(t − τ) with τ = lag + T_u/2 (the hold adds half a period). L need not be whole.
    """
    if not update_period > 0.0:
        raise ValueError(f"update_period must be > 0, got {update_period!r}")
    if not lag >= 0.0:
        raise ValueError(f"lag must be >= 0, got {lag!r}")
    return math.sin(math.pi / (4.0 * lag / update_period + 2.0)) / (2.0 * update_period)


def phase_law(omega_d: float, gaps: tuple[float, float] | None, k_phi: float, omega_max: float,
              gap_guard: float) -> float:
    """ω_i = ω_d + k_φ (1/d_behind − 1/d_ahead), saturated at ±omega_max (rad/s).

    gaps: (d_ahead, d_behind) in rad, each clamped to [gap_guard, 2π − gap_guard]; None (no
    neighbour known) gives ω_d. A bigger gap ahead than behind speeds the Defender up.
    """
    if gaps is None:
        omega = omega_d
    else:
        d_ahead, d_behind = gaps
        if not (math.isfinite(d_ahead) and math.isfinite(d_behind)):
            raise ValueError(f"gaps must be finite, got {gaps!r}")
        high = TWO_PI - gap_guard
        d_ahead = min(max(d_ahead, gap_guard), high)
        d_behind = min(max(d_behind, gap_guard), high)
        omega = omega_d + k_phi * (1.0 / d_behind - 1.0 / d_ahead)
    return max(-omega_max, min(omega_max, omega))


def closing_limit(omega: float, omega_d: float, gaps: tuple[float, float], floor: float, time: float) -> float:
    """ω (rad/s) limited so that this Defender closes neither gap faster than it leaves room for.

    gaps: (d_ahead, d_behind), rad; floor: the gap kept, rad; time: s. Relative to ω_d (the rate the
    neighbours turn at too), ω − ω_d ≤ max(0, d_ahead − floor)/time and ≥ −max(0, d_behind − floor)/time.
    The 1/d phase law pushes hardest from the nearer side, so in a crowd (the ring filling round Target 2, the
    first formation) a Defender squeezed from behind ran at ω_max into the one ahead; with the limit it
    stops a floor short of it and the gaps even out as the crowd spreads.
    """
    d_ahead, d_behind = gaps
    high = omega_d + max(0.0, d_ahead - floor) / time
    low = omega_d - max(0.0, d_behind - floor) / time
    return min(max(omega, low), high)


def low_passed(previous: float, value: float, dt: float, time_constant: float) -> float:
    """One exact step of the first-order low-pass ẏ = (value − y)/time_constant over ``dt`` (both s) from
    ``previous``, ``value`` held over the step; time_constant 0 passes ``value`` through."""
    if time_constant <= 0.0:
        return value
    return previous + (1.0 - math.exp(-dt / time_constant)) * (value - previous)


def acceleration_lead(velocity: tuple[float, float], smoothed: tuple[float, float], dt: float, time_constant: float,
                      lead: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """Waypoint lead (m) for the encircled target's acceleration, and the new low-passed velocity.

    velocity: v_t this tick, m/s; smoothed: v̄, its low-pass up to the last tick (:func:`low_passed`,
    ``time_constant`` τ s); dt: control period, s; lead: s². After v̄ ← low_passed(v̄, v_t), the acceleration
    estimate is â = (v_t − v̄)(e^{Δt/τ} − 1)/Δt, the first-order filtered derivative of v_t, scaled so that it
    is exact for a steady ramp (v_t = a t gives â = a), and the lead is ``lead`` · â: the offset by which a
    position loop with velocity feed-forward lags a reference accelerating at â (1/ω_n² for an ideal PD,
    more with the delays of â and the vehicle). Returns ((lead x, lead y), new v̄), both horizontal.
    """
    vx, vy = velocity
    sx, sy = low_passed(smoothed[0], vx, dt, time_constant), low_passed(smoothed[1], vy, dt, time_constant)
    gain = lead * math.expm1(dt / time_constant) / dt
    return (gain * (vx - sx), gain * (vy - sy)), (sx, sy)


def encircle(own_position: Vector, target_position: Vector, target_velocity_xy: Vector,
             gaps: tuple[float, float] | None, params: EncirclementParams, dt: float, height: float,
             radius: float | None = None, n_defenders: int | None = None,
             gap_guard: float = 0.05, reference_phase: float | None = None,
             push: tuple[float, float] = (0.0, 0.0), radius_floor: float = 0.0,
             nominal_speed: float | None = None) -> EncircleCommand:
    """Next encirclement waypoint and feed-forward velocity (SPEC §5.1).

    own_position: (3,) m, own position in ``odom``. target_position: (3,) m, filtered target
    (x, y, ẑ_g or altitude). target_velocity_xy: (2,) m/s, v_t (zero under ZUPT). gaps:
    (d_ahead, d_behind) rad or None. dt: control period, s. height: h, m above the target's z.
    radius: overrides r_i, m (neutralization collapse). n_defenders: swarm size n for
    k_φ = κ (2π/n)² when ``params.kappa`` > 0. gap_guard: rad, see :func:`phase_law`.
    reference_phase: rad, the previous command's ``reference_phase`` (None: none yet, e.g. at phase
    entry). push: (2,) m, horizontal offset added to the waypoint (the separation from too close
    neighbours, :meth:`~target_protection.core.flocking.Flocking.separation`); ignored with a ``radius``
    override (the collapse brings the Defenders together on purpose). radius_floor: m, the placement radius
    is at least this (:meth:`~target_protection.core.flocking.Flocking.join_floor`: a newcomer waits above
    a Defender on the circle), raised by at most ``approach_limit`` per tick beyond the measured radius when
    that is set; ignored with a ``radius`` override. nominal_speed: m/s, the target speed ω_d is computed
    from (the brain's low-passed ‖v_t‖, EncirclementParams.nominal_speed_time_constant); None: ‖v_t‖.

    * φ_i = atan2 of own minus target (horizontal).
    * Base phase φ_b = φ_i + clip(wrap(reference_phase − φ_i), ±phase_servo_limit), or φ_i without
      a reference: the waypoint advances an integrated phase reference, so a tangential tracking
      error (the vehicle lagging the target's acceleration, say) is servoed out instead of being
      accepted as a phase shift; the clip (anti-windup) keeps the placement within
      ``phase_servo_limit`` of the measured phase, the closed-loop placement of SPEC §5.1.
    * ω_d = max(k_ω s / r, ω_min) with s = nominal_speed or ‖v_t‖ and r the un-stretched radius (``radius``
      or r_min): the stretch needs ω_i, which needs ω_d, and is at most k_r ‖v_t‖ Δt (0.054 m with the
      paper's gains).
    * ω_i from :func:`phase_law`, with ``closing_time`` > 0 (and gaps, no ``radius`` override) bounded by
      :func:`closing_limit` with the floor ``closing_floor``/r_min rad, then saturated at ±omega_max again.
    * r_i = r_min + max(0, k_r d_r cos α), d_r = ‖v_t‖ Δt, α between the next radial unit vector
      u = [cos(φ_b + ω_i Δt), sin(φ_b + ω_i Δt)] and v_t, i.e. d_r cos α = Δt (u · v_t).
    * Placement radius ρ = r_i, or, with ``approach_limit`` a > 0 (and no ``radius`` override),
      clip(r_i, ρ_i − a, ρ_i + a) with ρ_i the measured distance from the target: far off the circle
      (start-up, arrival from a transition) the Defender closes in at a bounded radial speed
      (≈ ω_n a/(2ζ) through its position loop) instead of at full speed, so that the speed limit leaves
      room for the phase law's tangential spreading; two Defenders on one ray, arriving at full speed,
      would otherwise meet on the circle before the phase law has separated them.
    * p_des = p̂ + v_t Δt + ρ u + push, z_des = target z + h; velocity = v_t + ω_i ρ u⊥, z = 0 (the
      same angular rate at the placement radius); reference_phase = φ_b + ω_i Δt, wrapped to [−π, π).
      ``radius`` in the result is r_i.
    """
    if not dt > 0.0:
        raise ValueError(f"dt must be > 0, got {dt!r}")
    if radius is not None and not radius > 0.0:
        raise ValueError(f"radius must be > 0, got {radius!r}")
    ox, oy = own_position[0], own_position[1]
    tx, ty, tz = target_position.tolist()
    vx, vy = target_velocity_xy.tolist()
    phase = math.atan2(oy - ty, ox - tx)
    base_radius = params.r_min if radius is None else radius
    speed = math.hypot(vx, vy) if nominal_speed is None else nominal_speed
    omega_d = max(params.k_omega * speed / base_radius, params.omega_min)
    k_phi = params.k_phi
    if params.kappa > 0.0 and n_defenders is not None:
        if n_defenders < 1:
            raise ValueError(f"n_defenders must be >= 1, got {n_defenders!r}")
        spacing = TWO_PI / n_defenders
        k_phi = params.kappa * spacing * spacing
    omega = phase_law(omega_d, gaps, k_phi, params.omega_max, gap_guard)
    omega_max = params.omega_max
    if params.closing_time > 0.0 and gaps is not None and radius is None:
        omega = closing_limit(omega, omega_d, gaps, params.closing_floor / base_radius, params.closing_time)
        omega = max(-omega_max, min(omega_max, omega))  # the limit is relative to ω_d, which may exceed ω_max
    base = phase
    if reference_phase is not None:
        if not math.isfinite(reference_phase):
            raise ValueError(f"reference_phase must be finite, got {reference_phase!r}")
        limit = params.phase_servo_limit
        base += max(-limit, min(limit, (reference_phase - phase + math.pi) % TWO_PI - math.pi))
    next_phase = base + omega * dt
    ux, uy = math.cos(next_phase), math.sin(next_phase)
    px = py = 0.0
    if radius is not None:
        placed = radius
    else:
        radius = placed = params.r_min + max(0.0, params.k_r * dt * (ux * vx + uy * vy))
        if params.approach_limit > 0.0:
            measured = math.hypot(ox - tx, oy - ty)
            placed = min(max(radius, measured - params.approach_limit), measured + params.approach_limit)
            radius_floor = min(radius_floor, measured + params.approach_limit)
        placed = max(placed, radius_floor)
        px, py = push
    tangential = omega * placed
    return EncircleCommand(
        position=np.array((tx + vx * dt + placed * ux + px, ty + vy * dt + placed * uy + py, tz + height)),
        velocity=np.array((vx - tangential * uy, vy + tangential * ux, 0.0)),
        omega=omega,
        nominal_omega=max(-omega_max, min(omega_max, omega_d)),
        radius=radius,
        phase=phase,
        reference_phase=(next_phase + math.pi) % TWO_PI - math.pi,
    )


def time_to_breach(intruder: Sequence[float], intruder_velocity: Sequence[float], ground: Sequence[float],
                   ground_velocity: Sequence[float], breach_distance: float) -> float:
    """Estimated time (s) until Target 2 breaches Target 1, from one Defender's own estimates.

    intruder, ground: horizontal positions (m) of Target 2 and Target 1; *_velocity: their horizontal
    velocities (m/s); all in the Defender's ``odom`` frame. breach_distance: b, m.

    T = (d − b) / c with d the horizontal distance and c = −ḋ = −(Δp · Δv)/d its closing speed at the
    current velocities (Δ = Target 2 − Target 1): 0 once d ≤ b, inf while the two do not close in (c ≤ 0).
    Horizontal, not 3D (decision): a breach in 3D needs d ≤ √(b² − Δz²) ≤ b, so this T is a lower bound
    whatever the attacker's altitude does next (its evasive steps change Δz by 0.3 m within a second).
    """
    dx, dy = intruder[0] - ground[0], intruder[1] - ground[1]
    distance = math.hypot(dx, dy)
    remaining = distance - breach_distance
    if remaining <= 0.0:
        return 0.0
    closing = -(dx * (intruder_velocity[0] - ground_velocity[0]) + dy * (intruder_velocity[1] - ground_velocity[1]))
    if closing <= 0.0:  # c d, m²/s
        return math.inf
    return remaining * distance / closing


def collapse_rate(radius: float, breach_time: float, params: NeutralizationParams, floor: float = 0.0) -> float:
    """Rate (m/s) at which the neutralization radius shrinks now (SPEC §5.3).

    radius: the current collapse radius, m. breach_time: :func:`time_to_breach`, s. floor: m/s, the
    rate used so far in this collapse.

    Constant (``params.adaptive`` False): ``shrink_rate``. Adaptive: fast enough to reach r_stop within
    a share f = ``breach_time_fraction`` of the time to breach,

        s = max(floor, shrink_rate, min(max_shrink_rate, (radius − r_stop) / (f T))).

    The floor (the rate so far) makes the rate a ratchet. Without it the rule re-plans every tick to end
    f T from *now*: (r − r_stop) ∝ T^{1/f}, which reaches r_stop only as T → 0, at the breach. With it, a
    rate chosen at time 0 stays ahead of what the rule asks later, (r₀ − r_stop − s t)/(f (T₀ − t)) < s for
    f < 1, so the collapse ends by f T₀ unless the attacker speeds up, which raises the rate again. The
    margin 1 − f covers the vehicle's lag behind the commanded radius and the capture at a finite radius.
    """
    if not params.adaptive:
        return params.shrink_rate
    rate = max(floor, params.shrink_rate)
    if breach_time == math.inf:
        return rate
    remaining = radius - params.r_stop
    if remaining <= 0.0:
        return rate
    fraction_time = params.breach_time_fraction * breach_time
    needed = params.max_shrink_rate if fraction_time <= 0.0 else min(params.max_shrink_rate,
                                                                      remaining / fraction_time)
    return max(rate, needed)
