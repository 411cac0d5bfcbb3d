"""Parameters of one Defender's brain, grouped by module, with defaults and validation.

Every dataclass is frozen; build one from a YAML mapping with
:func:`target_protection.core.validation.from_mapping`, which refuses unknown keys and calls
``validate()`` (a :class:`ParameterError` names the dotted key). Units are SI, angles in radians.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from target_protection.core.validation import (
    ParameterError,
    require_all_positive,
    require_bool,
    require_int_at_least,
    require_non_negative,
    require_positive,
    require_range,
)


@dataclass(frozen=True)
class TargetFilterParams:
    """LIEKF of one target (SPEC §3). Standard deviations; squared in code.

    initial_std: P₀ for [x m, y m, θ rad, ω rad/s, v m/s, z_g m] (body-frame error state).
    process_std: continuous-time spectral densities' square roots for the same entries:
    [m/√s, m/√s, rad/√s, rad/s/√s, m/s/√s, m/√s].
    measurement_std: raw relative measurement noise per axis, m (body frame of the Defender).
    """

    # Tuned with per-instant NEES/NIS on seeds >= 1000 (liekf.py): ω's and v's densities cover the teleop
    # command steps while driving (ω: ~1.7 rad²/s² every ~2.5 s ≈ 0.8 rad/s/√s as white noise; 0.9 before,
    # 0.6 now: with stops and starts modelled by the hold, 0.9 and v's 0.1 left steady driving at NEES ≈ 3.7);
    # z_g is flat ground with a fixed marker. x, y 0.015 → 0.01 together with zupt_entry_heading_std: that
    # makes holds more uncertain, this the moving model less (NEES mean 5.7 → 6.0, in band 0.775 → 0.788 on
    # seeds 1000–1029; paper RMSE unchanged, ``stops`` Phase 1 RMSE +0.9 %).
    initial_std: tuple[float, ...] = (0.05, 0.05, math.pi, 0.5, 0.2, 0.05)
    process_std: tuple[float, ...] = (0.01, 0.01, 0.1, 0.6, 0.07, 1e-4)
    measurement_std: float = 0.02
    gate_probability: float = 0.999  # χ²(3) quantile for NIS gating; 1.0 disables gating
    # Consecutive gated updates before re-initialization, which then also needs reinit_consistent_fixes of
    # the newest gated fixes to agree with each other (within noise and max_speed motion), so that a
    # teleporting ghost never restarts the track (liekf.py). With that guard a short run is safe: 3 (was 5)
    # recovers sooner from a maneuver the filter lost (dropout Phase 1 RMSE −2 % on seeds 1000–1031).
    lost_after_rejections: int = 3
    reinit_consistent_fixes: int = 3
    # m/s: fastest plausible target (3D): a line fit leaving a hold faster than this is refused, and it
    # bounds the motion between the fixes that restart a lost track. SPEC §7 Target 1 drives <= 0.36 m/s.
    max_speed: float = 1.0
    max_lag_s: float = 0.5  # oldest measurement (relative to the filter's time) still processed
    future_tolerance_s: float = 1e-3  # stamps further ahead than this are refused
    zupt_enabled: bool = True
    zupt_enter_speed: float = 0.02  # m/s: v̂ below this → stopped (leaving is a displacement test, liekf.py)
    zupt_position_noise_scale: float = 0.1  # position process noise factor while stopped
    # rad/s: ω re-anchored at 0 with this σ while stopped: the RMS in-place yaw rate of SPEC §7 stops
    # (half of them turn at U(−0.8, 0.8)); a tighter pin makes heading overconfident (NEES ≫ 6).
    zupt_yaw_rate_std: float = 0.33
    # While stopped, the target may start at any time (SPEC §7: a stop lasts U(1, 4) s, then 4 in 5 commands
    # drive): densities of that start hazard λ E[command²], λ ≈ 0.32 /s of starts. v (m/s/√s; λ E[v_c²] ≈
    # 0.016 m²/s³ → 0.13, tuned 0.15) and ω (rad/s/√s; λ E[ω_c²] ≈ 0.27 rad²/s³ → 0.52) stay estimated;
    # the position (m/√s, both axes) gets zupt_lateral_std² (1 − e^{−2σ_θ²})/2 more per s: where the heading is
    # uncertain a start goes sideways or backwards as often as forward (0.03 tuned; q_v D²/3 ≈ 0.04 for the
    # ~0.5 s the line-fit exit takes to see such a start).
    zupt_start_speed_std: float = 0.15
    zupt_start_yaw_rate_std: float = 0.5
    zupt_lateral_std: float = 0.03
    zupt_entry_window_s: float = 1.0  # s: recent fixes whose fitted velocity must be insignificant to stop
    # rad: heading σ added at hold entry (liekf.py): the entry window's motionless fixes informed the moving
    # model's heading only through a v̂ of noise size, and the target may have turned in place meanwhile;
    # 2 zupt_yaw_rate_std zupt_entry_window_s (RMS heading error at entry 0.85 rad against σ_θ 0.42 without;
    # NEES in band 0.746 → 0.775 on seeds 1000–1029, Phase 1 RMSE unchanged; 3 × did no better).
    zupt_entry_heading_std: float = 0.66
    # A held track whose heading was never resolved gets the lateral start noise at its uniform-heading
    # limit zupt_lateral_std²/2 (liekf.py): NEES in band +0.006, Phase 1 RMSE +0.5 % (seeds 1000–1029).
    zupt_unresolved_lateral: bool = False

    def validate(self) -> None:
        require_all_positive("initial_std", self.initial_std, 6)
        require_all_positive("process_std", self.process_std, 6)
        require_positive("measurement_std", self.measurement_std)
        require_range("gate_probability", self.gate_probability, 0.5, 1.0)
        require_int_at_least("lost_after_rejections", self.lost_after_rejections, 1)
        require_int_at_least("reinit_consistent_fixes", self.reinit_consistent_fixes, 1)
        if self.reinit_consistent_fixes > self.lost_after_rejections:
            raise ParameterError("reinit_consistent_fixes", f"must be <= lost_after_rejections "
                                 f"({self.lost_after_rejections}), got {self.reinit_consistent_fixes}")
        require_positive("max_speed", self.max_speed)
        require_positive("max_lag_s", self.max_lag_s)
        require_non_negative("future_tolerance_s", self.future_tolerance_s)
        require_bool("zupt_enabled", self.zupt_enabled)
        require_non_negative("zupt_enter_speed", self.zupt_enter_speed)
        require_range("zupt_position_noise_scale", self.zupt_position_noise_scale, 0.0, 1.0)
        require_positive("zupt_yaw_rate_std", self.zupt_yaw_rate_std)
        require_non_negative("zupt_start_speed_std", self.zupt_start_speed_std)
        require_non_negative("zupt_start_yaw_rate_std", self.zupt_start_yaw_rate_std)
        require_non_negative("zupt_lateral_std", self.zupt_lateral_std)
        require_non_negative("zupt_entry_window_s", self.zupt_entry_window_s)
        require_non_negative("zupt_entry_heading_std", self.zupt_entry_heading_std)
        require_bool("zupt_unresolved_lateral", self.zupt_unresolved_lateral)


def _aerial_filter() -> TargetFilterParams:
    """Target 2 profile: covariance relaxation of x, y and z_g (SPEC §3, paper §III-C): position noise σ
    three times the ground profile's (0.03 against 0.01 m/√s) and z_g's 700× (the attacker's altitude steps),
    no ZUPT. Tuned on seeds
    1000–1015 of ``paper`` (Phase 2 RMSE 0.0325 m with (0.1, 0.1, 0.5, 0.5, 0.3, 0.2), 0.0259 m with
    these; max |ε_z| unchanged at 0.055 m) and checked on 1016–1049 (success 34/34). Plausible speed:
    twice the SPEC §7 vehicle limit (1 m/s, as the Defenders'). Re-initialized after 5 gated updates:
    the detection counts the track's accepted reports (mission.py), so that a steady fake replacing
    the attacker's reports pulls the swarm only from its 7th scan (the 5th restarts the track on it,
    the 6th and 7th agree with it)."""
    return TargetFilterParams(
        initial_std=(1.0, 1.0, math.pi, 0.5, 0.3, 0.2),
        process_std=(0.03, 0.03, 0.2, 0.3, 0.1, 0.07),
        zupt_enabled=False,
        max_speed=2.0,
        # A steady fake must persist longer to take over the track; 4 agreeing fixes for a restart: ghosts
        # confined to the yellow zone make a false 3-fix chain at ~1 % of attempts (a fix's 2 m/s motion
        # bound over a second hardly separates them), a 4-fix one at ~0.005 % (liekf.py)
        lost_after_rejections=5,
        reinit_consistent_fixes=4,
    )


@dataclass(frozen=True)
class PhaseFilterParams:
    """Phase-gap Kalman filter (SPEC §4). Angles in rad, rates in rad/s.

    State [d_ahead, d_behind, β_k, β_j, c]: the gaps; the leader's and follower's rate deviations
    from the nominal rate, β_k + c and β_j + c, with β first-order Gauss–Markov (``rate_std``,
    ``rate_time_constant``) and c a common random walk (``offset_drift_std``). Defaults tuned on
    closed-loop runs of seeds >= 1000 (see :mod:`target_protection.core.phase_gaps`).
    """

    initial_std: float = 0.5  # rad, of each gap at the first measurement
    process_std: float = 0.15  # rad/√s: white gap-rate noise per gap (residual own-rate error)
    rate_std: float = 0.15  # rad/s: stationary σ of a neighbour's rate deviation from nominal
    rate_time_constant: float = 0.5  # s: correlation time of that deviation
    offset_drift_std: float = 0.03  # rad/s/√s: random walk of the neighbours' common rate offset
    measurement_std: float = 0.02  # m per axis, raw relative measurements (builds R from geometry)
    # The centre the gaps are measured about: this weight on the scan's raw target vector, the rest on the
    # target filter's position at the scan's stamp (1.0: raw only, as SPEC §4 writes; phase_gaps.gap_centre),
    # around Target 1 and around Target 2: Target 2's filter error decorrelates twice as fast, and the gap
    # filter averages it as it would the raw noise, so the raw vector only adds noise there. Tuned with
    # estimate_std (closed loop, seeds 1000–1039; Phase 1 / Phase 2 gap RMSE): (0.5, 0.019 m) 3.070° / 2.704°,
    # (0.5, 0.025) 3.065 / 2.635, (0.6, 0.025) 3.062 / 2.693, (0.6, 0.03) 3.058 / 2.640, (0.7, 0.03) 3.066 /
    # 2.751, (0.4, 0.03) 3.102 / 2.643, (0.5, 0.04) 3.097 / 2.687
    raw_centre_weight: float = 0.6
    raw_centre_weight_intruder: float = 0.0
    # A scan's target point whose NIS in its target filter exceeds this (3 dof; 30 ≈ the χ² quantile at
    # 1 − 10⁻⁶) is an outlier and left out of the centre: the filter's 0.999 gate also refuses true points
    # of a lagging track (NIS 17–20 in the paper scenario), for which the raw vector is the better centre
    centre_outlier_nis: float = 30.0
    # m per axis: the target filter's position error as the gap measurement sees it (an effective σ, tuned with
    # the weights above: its error is correlated over scans, which R cannot say)
    estimate_std: float = 0.03
    min_radius: float = 0.05  # m: scans with a Defender closer than this to the target give no gap update
    gap_guard: float = 0.05  # rad: gaps are kept in [gap_guard, 2π − gap_guard]
    radial_band: float = 0.0  # m: if > 0, neighbours are the friendlies within this of the own radius (measure_gaps)
    # Consecutive scans a neighbour must stay unseen (or none be seen) before the filter re-initializes
    # (or resets): a dropped or out-of-view friendly is not a lost one.
    missing_scans: int = 8
    gate_probability: float = 0.999  # χ² quantile of the gap filter's NIS gate (1.0 disables gating)
    reinit_after_rejections: int = 2  # consecutive gated measurements that re-initialize the gap filter
    # rad/s: with two neighbours (n = 3) the prediction adds their own phase-law corrections, each clipped to
    # this (a neighbour still arriving, or saturated, does not run the law as predicted); 0 = off (phase_gaps)
    neighbour_law_limit: float = 0.5

    def validate(self) -> None:
        require_positive("initial_std", self.initial_std)
        require_positive("process_std", self.process_std)
        require_positive("rate_std", self.rate_std)
        require_range("rate_time_constant", self.rate_time_constant, 1e-3, 1e3)
        require_positive("offset_drift_std", self.offset_drift_std)
        require_positive("measurement_std", self.measurement_std)
        require_range("raw_centre_weight", self.raw_centre_weight, 0.0, 1.0)
        require_range("raw_centre_weight_intruder", self.raw_centre_weight_intruder, 0.0, 1.0)
        require_positive("centre_outlier_nis", self.centre_outlier_nis)
        require_positive("estimate_std", self.estimate_std)
        require_positive("min_radius", self.min_radius)
        require_range("gap_guard", self.gap_guard, 1e-6, 0.5)
        require_non_negative("radial_band", self.radial_band)
        require_int_at_least("missing_scans", self.missing_scans, 1)
        require_range("gate_probability", self.gate_probability, 0.5, 1.0)
        require_int_at_least("reinit_after_rejections", self.reinit_after_rejections, 1)
        require_non_negative("neighbour_law_limit", self.neighbour_law_limit)


@dataclass(frozen=True)
class EncirclementParams:
    """Adaptive encirclement (SPEC §5.1). r in m, ω in rad/s, heights in m."""

    r_min: float = 0.5
    k_phi: float = 2.1  # rad²/s: phase-law gain (used as is unless kappa is set)
    # if > 0: k_phi = kappa·(2π/n)² with n = seen Defenders + 1 (large swarms, all-round vision: a scan that misses
    # some raises k_phi by (n/n_seen)²; the swarm-N scenarios derive k_phi from their configured n instead)
    kappa: float = 0.0
    k_r: float = 15.0
    k_omega: float = 1.1
    # s: ω_d = k_ω ‖v_t‖/r uses the target filter's speed low-passed with this time constant (first order;
    # 0 = the filter's own speed, as the paper). Each Defender's speed estimate has its own noise, so the
    # nominal rates of two Defenders differed by 0.084 rad/s RMS (paper seed 1000, Phase 1; 0.030 low-passed):
    # a gap-rate disturbance no Defender sees (phase_gaps.py). Low-passed, a change of speed reaches ω_d
    # later, but for all Defenders alike. Closed loop, paper, seeds 1000–1049 / 1050–1099, Phase 1 gap RMSE:
    # 0 → 3.052° / 3.021°, 0.5 s → 3.019°, 1 s → 3.012° / 2.985°, 1.5 s → 3.014° / 2.986°, 3 s → 3.026°,
    # 6 s → 3.031° (Phase 2 with 1 s: 2.596° → 2.523° / 2.533° → 2.496°; target RMSE, containment, ahead
    # unchanged).
    nominal_speed_time_constant: float = 1.0
    omega_min: float = 0.0
    omega_max: float = 3.0
    phase_servo_limit: float = 0.2  # rad: waypoint phase at most this far from the measured phase
    # m: waypoint radius at most this far from the measured radius while the Defender is off the circle, so
    # that it closes in at a bounded radial speed and keeps speed for spreading (0 = off: straight to r_i)
    approach_limit: float = 0.0
    # m: the waypoint is pushed away from every seen Defender closer than this (horizontally) by the shortfall,
    # a safety margin under the phase law, which sees only angles (0 = off)
    separation: float = 0.0
    # m: while joining the circle from outside, the placement radius keeps this far from every seen Defender
    # nearer the target (radially inside by > half of it), so a newcomer waits above an occupied spot (0 = off)
    join_clearance: float = 0.0
    # s: the phase law may close a gap to a neighbour (ahead or behind) at most at (gap − closing_floor/r)/this
    # beyond ω_d, so a Defender pushed from one side slows before it meets the other (0 = off)
    closing_time: float = 0.0
    closing_floor: float = 0.3  # m of arc kept by the closing limit
    height_over_ground: float = 0.5  # h above ẑ_g of Target 1
    height_over_intruder: float = 0.0  # h above Target 2's estimated altitude
    # s²: the waypoint leads by this times the encircled target's acceleration, estimated from its filtered
    # velocity with a low-pass of ``acceleration_time_constant`` s (encirclement.acceleration_lead; 0 = off,
    # the paper's waypoint). A position loop lags an accelerating target by ~a/ω_n², alike for every Defender
    # (one target), which shifts them all the same way and so moves each one's phase differently: the
    # formation's gaps open and close with every start, stop and turn, and the phase law, which sees that as
    # spacing error, overshoots once the loop catches up. Closed loop, paper, seeds 1000–1049: Phase-1 formation
    # error 6.20° → 5.40°, Phase-1 gap RMSE 3.01° → 2.96°, Phase 2 2.52° → 2.56°, target RMSE, containment,
    # collisions unchanged; ``loss`` seeds 1040–1119: re-spacing mean 3.87 → 3.25 s, 90th percentile 6.73 →
    # 4.53 s, max 13.9 → 11.3 s. With an earlier form of the estimate (7 % less gain), lead 0.10 / 0.22 s²: 5.51° /
    # 5.53°; τ 0.15 s against 0.07 s (lead 0.25 s², seeds 1000–1003, steady state): 5.47° / 5.13°. Leading by the
    # derivative of the whole feed-forward (v_t plus the phase law's ω ρ) instead: Phase-2 gap RMSE 2.72°, the
    # neighbours' rate corrections become position kicks.
    acceleration_lead: float = 0.15
    acceleration_time_constant: float = 0.07

    def validate(self) -> None:
        require_positive("r_min", self.r_min)
        require_positive("k_phi", self.k_phi)
        require_non_negative("kappa", self.kappa)
        require_non_negative("k_r", self.k_r)
        if not self.k_omega > 1.0:
            raise ParameterError("k_omega", f"must be > 1 (Defenders must outrun the target), got {self.k_omega!r}")
        require_non_negative("nominal_speed_time_constant", self.nominal_speed_time_constant)
        require_non_negative("omega_min", self.omega_min)
        require_positive("omega_max", self.omega_max)
        require_range("phase_servo_limit", self.phase_servo_limit, 0.0, math.pi)
        require_non_negative("approach_limit", self.approach_limit)
        require_non_negative("separation", self.separation)
        require_non_negative("join_clearance", self.join_clearance)
        require_non_negative("closing_time", self.closing_time)
        require_non_negative("closing_floor", self.closing_floor)
        if self.omega_min > self.omega_max:
            raise ParameterError("omega_min", "must be <= omega_max")
        require_non_negative("height_over_ground", self.height_over_ground)
        require_range("height_over_intruder", self.height_over_intruder, -5.0, 5.0)
        require_non_negative("acceleration_lead", self.acceleration_lead)
        require_positive("acceleration_time_constant", self.acceleration_time_constant)


@dataclass(frozen=True)
class FlockingParams:
    """Olfati-Saber (2006) flocking, Algorithm 2 (SPEC §5.2). Distances m, speeds m/s.

    Defaults measured in closed loop with σ = 0.02 m noise (test_flocking): 10 Defenders flocking onto one
    goal keep ≥ 0.6 m apart with these (0.49 m with c1γ 2 on the earlier spacing 0.85 / c1α 4), and in the
    ``paper`` scenario every Defender reaches Phase 2 a median 3.3 s after detection (7 s or never before).
    """

    spacing: float = 0.95  # d: desired inter-Defender distance (≥ 0.5 m separation)
    interaction_ratio: float = 1.2  # r = ratio·d: interaction range
    sigma_epsilon: float = 0.1  # σ-norm parameter ε
    bump_h: float = 0.2  # bump function plateau h ∈ (0, 1)
    action_a: float = 5.0  # φ's a (0 < a ≤ b)
    action_b: float = 5.0
    c1_alpha: float = 5.0  # gradient gain among Defenders
    c2_alpha: float = 1.5  # velocity consensus gain
    c1_gamma: float = 2.5  # navigational feedback position gain toward the target
    c2_gamma: float = 1.5  # navigational feedback velocity gain
    max_speed: float = 1.0
    arrival_factor: float = 1.5  # leave TRANSITION within arrival_factor·r_min of Target 2
    association_gate: float = 0.2  # m: label-free scan-to-scan matching gate for neighbour velocities
    velocity_gain: float = 0.4  # weight of a new raw velocity difference in a neighbour's smoothed velocity
    max_velocity_lead: float = 0.5  # m/s: the integrated set-point stays within this of the measured velocity
    response_time: float = 0.14  # s: acceleration feed-forward ≈ 1/(2ζω_n) of the low-level position loop
    # rad: the γ goal's bearing turns toward the middle of the free arc by at most max(this, arccos(r/ρ));
    # 0 disables the spreading (goal on the own bearing)
    rim_max_turn: float = math.pi / 4
    # Spread by rank (large swarms): the goal bearing is this Defender's rank among the bearings of all seen
    # Defenders, mapped evenly onto the circle, instead of the middle of its local free arc (flocking.py)
    rim_rank: bool = False
    # ... whose slots turn at rim_rank_turn_gain·‖v_goal‖/r: with k_ω (encirclement) they keep up with the
    # Defenders already encircling the goal, which turn at ω_d = k_ω ‖v_t‖/r
    rim_rank_turn_gain: float = 1.1
    # ... and, with rim_gap, a newcomer's slot is moved into the free gap of the ring its rank slot falls in:
    # the newcomers of one gap spread evenly inside it (Defenders already within the arrival radius of the
    # goal are the ring), so none descends next to a ring member
    rim_gap: bool = False

    def validate(self) -> None:
        for key in ("spacing", "sigma_epsilon", "action_a", "action_b", "c1_alpha", "c2_alpha",
                    "c1_gamma", "c2_gamma", "max_speed", "arrival_factor", "association_gate",
                    "max_velocity_lead"):
            require_positive(key, getattr(self, key))
        if self.interaction_ratio <= 1.0:
            raise ParameterError("interaction_ratio", "must be > 1")
        require_range("bump_h", self.bump_h, 1e-6, 1.0 - 1e-6)
        if self.action_a > self.action_b:
            raise ParameterError("action_a", "must be <= action_b")
        require_range("velocity_gain", self.velocity_gain, 1e-6, 1.0)
        require_non_negative("response_time", self.response_time)
        require_range("rim_max_turn", self.rim_max_turn, 0.0, math.pi)
        require_bool("rim_rank", self.rim_rank)
        require_bool("rim_gap", self.rim_gap)
        require_non_negative("rim_rank_turn_gain", self.rim_rank_turn_gain)


@dataclass(frozen=True)
class NeutralizationParams:
    """Collapse onto Target 2 (SPEC §5.3). The rate: :func:`~target_protection.core.encirclement.collapse_rate`."""

    shrink_rate: float = 0.25  # m/s: the constant collapse rate (SPEC), and the adaptive rate's floor
    r_stop: float = 0.02  # m: DONE when the commanded radius reaches this
    adaptive: bool = True  # False: the SPEC's constant rate only; True: also fast enough for the time to breach
    breach_distance: float = 0.3  # m: how near Target 1 Target 2 must come to breach it (the threat model)
    breach_time_fraction: float = 0.5  # adaptive: finish the collapse within this share of the time to breach
    max_shrink_rate: float = 0.6  # m/s: adaptive rate ceiling (speed left beside tracking Target 2 and orbiting)

    def validate(self) -> None:
        require_positive("shrink_rate", self.shrink_rate)
        require_positive("r_stop", self.r_stop)
        require_bool("adaptive", self.adaptive)
        require_non_negative("breach_distance", self.breach_distance)
        require_range("breach_time_fraction", self.breach_time_fraction, 1e-3, 1.0)
        require_positive("max_shrink_rate", self.max_shrink_rate)
        if self.adaptive and self.max_shrink_rate < self.shrink_rate:
            raise ParameterError("max_shrink_rate", f"must be >= shrink_rate ({self.shrink_rate}) when adaptive, "
                                 f"got {self.max_shrink_rate}")


@dataclass(frozen=True)
class MissionParams:
    """Phase manager (SPEC §6). Zone radii are horizontal distances from estimated Target 1."""

    r_detec: float = 3.5
    r_safe: float = 1.0
    detect_scans: int = 3  # consecutive in-zone scans before TRANSITION
    detect_window_s: float = 0.5  # ... spanning at most this long
    zone_hysteresis: float = 0.3  # m: leave the yellow zone only beyond r_detec + this
    intruder_lost_timeout_s: float = 2.0  # no intruder measurement for this long → return
    takeoff_tolerance: float = 0.05  # m: TAKEOFF ends within this of the hover height

    def validate(self) -> None:
        require_positive("r_detec", self.r_detec)
        require_positive("r_safe", self.r_safe)
        if self.r_safe >= self.r_detec:
            raise ParameterError("r_safe", f"must be < r_detec ({self.r_detec}), got {self.r_safe}")
        require_int_at_least("detect_scans", self.detect_scans, 1)
        require_positive("detect_window_s", self.detect_window_s)
        require_non_negative("zone_hysteresis", self.zone_hysteresis)
        require_positive("intruder_lost_timeout_s", self.intruder_lost_timeout_s)
        require_positive("takeoff_tolerance", self.takeoff_tolerance)


@dataclass(frozen=True)
class YawParams:
    """Heading control (brain.py): where the body x axis, and with it a limited field of view, points.

    Angles rad, distances m. The turn itself is rate-limited by the vehicle (its yaw loop).
    """

    enabled: bool = True  # False: commands carry no yaw set-point and the heading stays where it started
    field_of_view: float = 2.0 * math.pi  # full horizontal angle the own sensor sees about body x (2π: all round)
    fov_margin: float = 0.26  # kept between a target that must stay in view and the field of view's edge (15°)
    min_distance: float = 0.1  # horizontally closer than this to what it looks at, the yaw set-point is held
    search_lead: float = 1.5  # with nothing to look at yet, the set-point leads the heading by this: it turns
    sweep_period_s: float = 2.0  # s: period of the view's sweep for hidden neighbours (brain._neighbour_offset)

    def validate(self) -> None:
        require_bool("enabled", self.enabled)
        require_range("field_of_view", self.field_of_view, 1e-3, 2.0 * math.pi)
        require_range("fov_margin", self.fov_margin, 0.0, 0.5 * self.field_of_view)
        require_positive("min_distance", self.min_distance)
        require_range("search_lead", self.search_lead, 1e-3, math.pi)
        require_positive("sweep_period_s", self.sweep_period_s)


@dataclass(frozen=True)
class DefenderParams:
    """Everything one Defender's brain is configured with."""

    control_rate_hz: float = 100.0
    target_ground: TargetFilterParams = field(default_factory=TargetFilterParams)
    target_aerial: TargetFilterParams = field(default_factory=_aerial_filter)
    phase_filter: PhaseFilterParams = field(default_factory=PhaseFilterParams)
    encirclement: EncirclementParams = field(default_factory=EncirclementParams)
    flocking: FlockingParams = field(default_factory=FlockingParams)
    neutralization: NeutralizationParams = field(default_factory=NeutralizationParams)
    mission: MissionParams = field(default_factory=MissionParams)
    yaw: YawParams = field(default_factory=YawParams)

    @property
    def dt(self) -> float:
        """Control period, s."""
        return 1.0 / self.control_rate_hz

    def validate(self) -> None:
        require_range("control_rate_hz", self.control_rate_hz, 1.0, 1000.0)
        for name in ("target_ground", "target_aerial", "phase_filter", "encirclement", "flocking",
                     "neutralization", "mission", "yaw"):
            try:
                getattr(self, name).validate()
            except ParameterError as error:
                raise ParameterError(f"{name}.{error.key}", error.message) from None
        if self.neutralization.r_stop >= self.encirclement.r_min:
            raise ParameterError("neutralization.r_stop", "must be < encirclement.r_min")
