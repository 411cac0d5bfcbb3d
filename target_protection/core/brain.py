"""One Defender's whole decision loop: its own odometry and relative scans in, a set-point out.

:class:`DefenderBrain` is what a Defender node wraps and what the headless simulator drives. Its
inputs are *only* :class:`~target_protection.core.types.Odometry` (own pose in own ``odom`` frame)
and :class:`~target_protection.core.types.SensorScan` (relative points in own ``body`` frame), so
decentralization is a property of the type signatures: nothing else can reach a Defender's logic.

Per sensor scan (10 Hz) it forms virtual global measurements ``y = R m + p`` with ``N = R N_r Rᵀ``
(SPEC §2), updates the target filters at the scan's capture stamp, measures the phase gaps around the
target of the current phase (a delayed scan about that target's estimate at its stamp, the gaps then
brought forward by the motion the gap filter predicted since) and feeds the phase manager. Per control
tick (100 Hz) it predicts every filter to the tick time and computes the command of the current phase:

======================  ==================================================================
TAKEOFF                 climb in place to ẑ_g(Target 1) + h; from 0.15 m up, already encircle
                        Target 1 while climbing (Defenders start unspaced)
PHASE1 / PHASE2         adaptive encirclement of Target 1 / Target 2 (SPEC §5.1)
TRANSITION              Olfati-Saber flocking toward Target 2 (``return``: toward Target 1)
NEUTRALIZATION          encirclement of Target 2 with a radius shrinking to r_stop (SPEC §5.3), at
                        ``collapse_rate``: at least shrink_rate, faster if the breach is near
DONE                    hold the collapse: stay at r_stop around Target 2 (a Defender that merely
                        stopped would let a not-yet-intercepted attacker through)
======================  ==================================================================

Every command also carries a heading set-point (``yaw`` parameters): the body x axis, and with it a
limited field of view, kept on what the phase needs to see (:meth:`DefenderBrain._yaw_setpoint`).
Measurements need no change for it: each is rotated with the odometry attitude at its own stamp.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, fields

import numpy as np

from target_protection.core.encirclement import acceleration_lead, collapse_rate, encircle, low_passed, time_to_breach
from target_protection.core.flocking import Flocking
from target_protection.core.liekf import TargetLIEKF, TargetMean, UpdateResult
from target_protection.core.mission import MissionInputs, PhaseManager
from target_protection.core.params import DefenderParams
from target_protection.core.phase_gaps import PhaseGapFilter, gap_centre, measure_gaps, own_angular_rate
from target_protection.core.types import Command, Counters, Odometry, Phase, SensorScan, TargetEstimate, Vector
from target_protection.core.validation import ParameterError

RUNTIME_SECTIONS = ("encirclement", "neutralization")  # parameter sections changeable while running
ODOMETRY_HISTORY_S = 1.0
"""s of odometry kept to place delayed scans at their capture pose (older scans are refused, ``scan_too_old``)."""
INPUT_BOUND = 1e6
"""m, m/s: odometry positions and velocities and relative points beyond this are refused as implausible
(and their products would overflow the filters' arithmetic long before float's range ends)."""
ROTATION_TOLERANCE = 1e-4
"""Odometry rotations must be orthonormal and right-handed to this (a quaternion's rounding is ~1e-16)."""
MAX_ODOMETRY_GAP_S = 1.0
"""s: an odometry stamp this far past the last accepted one is refused until a second sample confirms it."""
MAX_CONTROL_STEP_S = 0.1
"""s: the longest interval one tick integrates over (after a pause of the odometry); explicit steps stay stable."""
PERIOD_SNAP_S = 1e-6
"""s: an interval within this of the nominal control period is taken as exactly it (the rounding of k/f)."""
_SPREAD_ABOVE_M = 0.15  # m above the start: from here TAKEOFF already spreads on the circle
_ENCIRCLED = {Phase.TAKEOFF: "ground", Phase.PHASE1: "ground", Phase.PHASE2: "intruder",
              Phase.NEUTRALIZATION: "intruder", Phase.DONE: "intruder"}
_COLLAPSING = frozenset((Phase.NEUTRALIZATION, Phase.DONE))
_SPACED = frozenset((Phase.TAKEOFF, Phase.PHASE1, Phase.PHASE2))  # the yaw keeps the neighbours in view


@dataclass(frozen=True, slots=True)
class Telemetry:
    """What a Defender reports about itself at one tick (all in its own ``odom`` frame)."""

    stamp: float
    phase: Phase
    target_ground: TargetEstimate | None
    intruder: TargetEstimate | None
    gaps: tuple[float, float] | None  # (d_ahead, d_behind), rad
    n_neighbours: int
    radius: float  # commanded encirclement radius, m (NaN outside encirclement)
    omega: float  # commanded angular rate around the target, rad/s (0 before an encirclement command about it)


def control_period(last: float | None, t: float, nominal: float) -> float:
    """The interval (s) a tick at ``t`` integrates over after one at ``last`` (None: the first tick): the time
    between them, which a node stepping at each accepted odometry sample sees stretch when one is dropped
    or late; exactly ``nominal`` at the first tick and within :data:`PERIOD_SNAP_S` of it (the simulator's
    k/f ticks differ from it by rounding), at most :data:`MAX_CONTROL_STEP_S`."""
    if last is None:
        return nominal
    elapsed = t - last
    return nominal if abs(elapsed - nominal) <= PERIOD_SNAP_S else min(elapsed, MAX_CONTROL_STEP_S)


def _neighbour_law_gain(params: DefenderParams) -> float:
    """k_φ (rad²/s) the leader and follower run their phase law with, for the gap filter's prediction of it
    (two neighbours: n = 3). 0 with a radial band (large swarms): two friendlies in the band need not be all."""
    enc = params.encirclement
    if params.phase_filter.radial_band > 0.0:
        return 0.0
    return enc.kappa * (2.0 * math.pi / 3.0) ** 2 if enc.kappa > 0.0 else enc.k_phi


class DefenderBrain:
    """Estimation, control and mission logic of one Defender (no ROS, no clock, no world frame)."""

    def __init__(self, params: DefenderParams) -> None:
        params.validate()
        self.params = params
        self.ground = TargetLIEKF(params.target_ground)
        self.intruder = TargetLIEKF(params.target_aerial)
        self.gap_filter = PhaseGapFilter(params.phase_filter)
        self._neighbour_law_gain = _neighbour_law_gain(params)
        self.flocking = Flocking(params.flocking)
        self.mission = PhaseManager(params.mission, params.encirclement.r_min, params.flocking.arrival_factor)
        self.counters = Counters()
        self._measurement_cov = params.target_ground.measurement_std**2 * np.eye(3)
        self._intruder_measurement_cov = params.target_aerial.measurement_std**2 * np.eye(3)
        self._odometry: deque[Odometry] = deque()
        self._last_intruder_seen: float | None = None
        self._commanded_rate = 0.0  # rad/s: ω_i of the last encirclement command (0 before one about the centre)
        self._nominal_rate = 0.0
        self._radius = math.nan
        self._reference_phase: float | None = None  # integrated waypoint phase of the encirclement, rad
        self._nominal_speed: float | None = None  # m/s: the encircled target's low-passed speed, for ω_d
        self._smoothed_velocity: tuple[float, float] | None = None  # m/s: its low-passed velocity, for the lead
        self._start_height: float | None = None  # m: own z at the first odometry sample (on the ground)
        self._collapse_radius: float | None = None
        self._collapse_rate = 0.0  # m/s: the neutralization collapse's current rate
        self._last_command: Command | None = None
        self._last_step: float | None = None  # s: time of the last tick that computed a command
        self.last_ground_update: UpdateResult | None = None
        self._pending_jump: float | None = None  # stamp of an odometry sample refused as a time jump
        # Per capture stamp of a scan processed (arrival order): whether its Target 1, Target 2 point was taken.
        self._scans_taken: dict[float, tuple[bool, bool]] = {}

    # ------------------------------------------------------------------ inputs
    def on_odometry(self, odometry: Odometry) -> bool:
        """Own pose in own ``odom`` frame (100 Hz). Refused and counted by reason: a NaN or inf
        (``odometry_non_finite``); a position or velocity entry beyond :data:`INPUT_BOUND`
        (``odometry_out_of_range``); a rotation that is not one (``odometry_not_rotation``); a stamp
        before or at the last accepted one (``odometry_out_of_order``, ``odometry_duplicate_stamp``);
        a stamp more than :data:`MAX_ODOMETRY_GAP_S` after it (``odometry_time_jump``, a spoofed or
        corrupt stamp would otherwise lock out every later sample), unless the sample just before
        was refused for the same jump and this one follows it: the source really resumed later.
        True if accepted (a driver steps the brain at the stamps of accepted samples only).
        """
        stamp = odometry.stamp
        (a, b, c), (d, e, f), (g, h, i) = odometry.rotation.tolist()
        x, y, z = odometry.position.tolist()
        u, v, w = odometry.velocity.tolist()
        # Plain floats: cheaper at 100 Hz than numpy reductions. One sum propagates any NaN or inf.
        if not math.isfinite(stamp + a + b + c + d + e + f + g + h + i + x + y + z + u + v + w) or max(
                abs(x), abs(y), abs(z), abs(u), abs(v), abs(w)) > INPUT_BOUND:
            finite = all(math.isfinite(q) for q in (stamp, a, b, c, d, e, f, g, h, i, x, y, z, u, v, w))
            self.counters.add("odometry_non_finite" if not finite else "odometry_out_of_range")
            return False
        tol = ROTATION_TOLERANCE
        # Rows 0 and 1 orthonormal and row 2 their cross product: exactly the proper rotations.
        if (abs(a * a + b * b + c * c - 1.0) > tol or abs(d * d + e * e + f * f - 1.0) > tol
                or abs(a * d + b * e + c * f) > tol or abs(b * f - c * e - g) > tol
                or abs(c * d - a * f - h) > tol or abs(a * e - b * d - i) > tol):
            self.counters.add("odometry_not_rotation")
            return False
        history = self._odometry
        if history:
            last = history[-1].stamp
            if stamp <= last:
                self.counters.add("odometry_out_of_order" if stamp < last else "odometry_duplicate_stamp")
                return False
            if stamp - last > MAX_ODOMETRY_GAP_S:
                pending, self._pending_jump = self._pending_jump, stamp
                if pending is None or not 0.0 < stamp - pending <= MAX_ODOMETRY_GAP_S:
                    self.counters.add("odometry_time_jump")
                    return False
        self._pending_jump = None
        if self._start_height is None:
            self._start_height = z
        history.append(odometry)
        while history[0].stamp < stamp - ODOMETRY_HISTORY_S:
            history.popleft()
        return True

    def on_scan(self, scan: SensorScan) -> None:
        """One relative scan (10 Hz), processed at its capture stamp.

        A scan whose stamp was processed before is a late part of that scan (its messages travel on separate
        topics, which a node may see in any order): only the target points not taken then are processed
        (counted ``scan_late_part``), since the gaps, the flocking and the mission had that scan already; a
        late Target 2 point the track accepts still goes to the mission as that scan's detection evidence.
        One with nothing new is refused (``scan_duplicate_stamp``: its information would count twice). A scan
        stamped before the newest odometry sample (sensor latency, or a node that handed it over a tick late)
        is counted ``scan_delayed`` and taken at its stamp all the same."""
        self.last_ground_update = None
        pose = self._pose_at(scan.stamp)
        if pose is None:
            return
        taken = self._scans_taken.get(scan.stamp)
        late_part = taken is not None
        ground_taken, intruder_taken = taken or (False, False)
        ground_point = None if ground_taken else scan.target_ground
        intruder_point = None if intruder_taken else scan.intruder
        if late_part:
            if ground_point is None and intruder_point is None:
                self.counters.add("scan_duplicate_stamp")
                return
            self.counters.add("scan_late_part")
        self._scans_taken[scan.stamp] = (ground_taken or ground_point is not None,
                                         intruder_taken or intruder_point is not None)
        if scan.stamp < self._odometry[-1].stamp:
            self.counters.add("scan_delayed")
        R, p = pose.rotation, pose.position
        ground_rel = self._rotate_point(ground_point, R, "target_ground")
        intruder_rel = self._rotate_point(intruder_point, R, "intruder")
        N = R.dot(self._measurement_cov).dot(R.T)  # ndarray.dot: ~3× cheaper than @ on 3×3

        # A scan newer than the filters' last tick moves them forward to its stamp first; an older one
        # is placed in their history by the filters themselves.
        for target_filter in (self.ground, self.intruder):
            if scan.stamp > target_filter.time:
                target_filter.predict(scan.stamp)
        if ground_rel is not None:
            self.last_ground_update = self.ground.update(scan.stamp, ground_rel + p, N)
        # Only a report the Target 2 track accepted (its first fix, or one inside its χ² gate) is evidence
        # for the mission: a fake that disagrees with the track never counts toward detection.
        intruder_measured = intruder_update = None
        if intruder_rel is not None:
            measured = intruder_rel + p
            N_intruder = R.dot(self._intruder_measurement_cov).dot(R.T)  # each profile's own σ
            intruder_update = self.intruder.update(scan.stamp, measured, N_intruder)
            if intruder_update.accepted:
                intruder_measured = measured
                seen = self._last_intruder_seen  # a late scan must not make the last sighting older
                self._last_intruder_seen = scan.stamp if seen is None else max(seen, scan.stamp)
        if late_part:
            if intruder_measured is not None:  # the detection evidence the scan's first part lacked
                self._advance_mission(scan.stamp, True, intruder_measured, pose.position, *self._estimates(),
                                      late_part=True)
            return

        friendlies_rel = self._rotate_friendlies(scan.friendlies, R)
        encircled = _ENCIRCLED.get(self.mission.phase)
        centre_rel = ground_rel if encircled == "ground" else intruder_rel if encircled == "intruder" else None
        if centre_rel is not None and len(friendlies_rel) == 0:
            self.gap_filter.miss()  # unseen this scan, or alone on the circle once that persists
        elif encircled is not None and len(friendlies_rel):
            gap_params = self.params.phase_filter
            # The target filter is at the scan's stamp (predicted to it, and updated if it took the point):
            # its position there sharpens the centre, or stands in for a point this scan lacks (dropped, or
            # out of view) while the neighbours are seen.
            centre_filter = self.ground if encircled == "ground" else self.intruder
            at_stamp = centre_filter.mean_at(scan.stamp)
            estimated = None if at_stamp is None else at_stamp.position - p
            # A target point far outside its filter's gate (an outlier) must not move the gaps either.
            update = intruder_update if encircled == "intruder" else self.last_ground_update
            refused = update is not None and update.nis > gap_params.centre_outlier_nis  # NaN: not computed
            if centre_rel is None:
                centre_rel, refused = estimated, True
            centre = None if centre_rel is None else gap_centre(centre_rel, estimated, gap_params,
                                                                intruder=encircled == "intruder", refused=refused)
            if centre is not None:
                gaps = measure_gaps(centre[0], friendlies_rel, gap_params.measurement_std, gap_params.min_radius,
                                    gap_params.radial_band, centre[1])
                if gaps is not None:
                    self.gap_filter.update(gaps, scan.stamp)
        self.flocking.observe(scan.stamp, friendlies_rel)
        self._advance_mission(scan.stamp, True, intruder_measured, pose.position, *self._estimates())

    # ------------------------------------------------------------------ tick
    def step(self, t: float) -> Command | None:
        """Control tick at time ``t`` (s): predict, decide, command (every tick once odometry has
        arrived, so that a node publishes one set-point per odometry sample; None before).

        A ``t`` that is not finite (``step_non_finite_time``), more than :data:`MAX_ODOMETRY_GAP_S`
        from the last accepted odometry stamp (``step_time_jump``) or not after the last tick
        (``step_not_after_last``) is counted and changes nothing: the last command is returned (None if
        there is none yet). Integrators (gap prediction, low-passes, collapse, flocking) advance by the
        time since the last tick (:func:`control_period`).
        """
        if not self._odometry:
            return None
        own = self._odometry[-1]
        if not abs(t - own.stamp) <= MAX_ODOMETRY_GAP_S:  # also False for NaN
            self.counters.add("step_time_jump" if math.isfinite(t) else "step_non_finite_time")
            return self._last_command
        previous = self._last_step
        if previous is not None and not t > previous:
            self.counters.add("step_not_after_last")  # a repeated tick must not integrate twice
            return self._last_command
        dt = control_period(previous, t, self.params.dt)
        self._last_step = t
        self.ground.predict(t)
        self.intruder.predict(t)
        ground, intruder = self._estimates()
        if self.gap_filter.initialized:
            centre = ground if _ENCIRCLED.get(self.mission.phase) == "ground" else intruder
            own_rate = own_angular_rate(own, centre, self._commanded_rate, self.params.phase_filter.min_radius)
            self.gap_filter.predict(dt, own_rate, self._nominal_rate, self._neighbour_law_gain, t)
        self._advance_mission(t, False, None, own.position, ground, intruder)
        command = self._command(t, dt, own, ground, intruder)
        if command is None:
            # Nothing to steer by (no estimate yet, or a target lost): keep the last set-point, or
            # hold where the Defender is (on the ground before takeoff).
            last = self._last_command
            command = Command(t, last.position, np.zeros(3)) if last is not None else Command(
                t, own.position.copy(), np.zeros(3))
        self._last_command = command
        return command

    def telemetry(self, t: float) -> Telemetry:
        """The state at ``t`` with both filters' covariances (brought up to date: see
        :meth:`TargetLIEKF.estimate`); a recorder that needs only the means reads ``mean()``."""
        ground = self.ground.estimate() if self.ground.initialized else None
        intruder = self.intruder.estimate() if self.intruder.initialized else None
        gaps = self.gap_filter.gaps if self.gap_filter.initialized else None
        return Telemetry(t, self.mission.phase, ground, intruder, gaps, self.gap_filter.n_neighbours,
                         self._radius, self._commanded_rate)

    @property
    def phase(self) -> Phase:
        return self.mission.phase

    @property
    def nominal_rate(self) -> float:
        """ω_d (rad/s) of the last encirclement command, 0 before one about the current centre."""
        return self._nominal_rate

    @property
    def intruder_last_seen(self) -> float | None:
        """Capture stamp (s) of the latest Target 2 report its track accepted; None before the first."""
        return self._last_intruder_seen

    @property
    def radius(self) -> float:
        """The last commanded encirclement radius, m (NaN outside encirclement)."""
        return self._radius

    def rejections(self) -> dict[str, int]:
        """Every counted input and event of this Defender, by reason: the brain's own input checks, then
        those of its Target 1 and Target 2 filters, phase-gap filter and flocking, prefixed
        ``target_ground.``, ``intruder.``, ``phase_gaps.`` and ``flocking.`` (what a run records)."""
        counts = dict(self.counters.counts)
        for prefix, counters in (("target_ground", self.ground.counters), ("intruder", self.intruder.counters),
                                 ("phase_gaps", self.gap_filter.counters), ("flocking", self.flocking.counters)):
            counts.update((f"{prefix}.{reason}", count) for reason, count in counters.counts.items())
        return counts

    def reconfigure(self, params: DefenderParams) -> None:
        """Apply new parameters at runtime. Only the controller's sections (``RUNTIME_SECTIONS``) may
        change: filters, flocking and mission logic hold state built from theirs. Raises
        :class:`ParameterError` (naming the key) and keeps the old parameters otherwise."""
        params.validate()
        for section in fields(params):
            changed = getattr(params, section.name) != getattr(self.params, section.name)
            if changed and section.name not in RUNTIME_SECTIONS:
                raise ParameterError(section.name, "fixed at startup (restart the Defender to change it)")
        self.params = params
        self.mission.arrival_radius = params.flocking.arrival_factor * params.encirclement.r_min
        self._neighbour_law_gain = _neighbour_law_gain(params)

    # ------------------------------------------------------------------ internals
    def _pose_at(self, stamp: float) -> Odometry | None:
        """The odometry sample at or just before a scan's capture stamp; None (counted) for a stamp
        that is not finite, ahead of the latest odometry or older than the odometry kept."""
        if not math.isfinite(stamp):
            self.counters.add("scan_non_finite_stamp")
            return None
        history = self._odometry
        if not history:
            self.counters.add("scan_without_odometry")
            return None
        if stamp > history[-1].stamp + self.params.target_ground.future_tolerance_s:
            self.counters.add("scan_from_future")
            return None
        for sample in reversed(history):
            if sample.stamp <= stamp + 1e-9:
                break
        else:
            self.counters.add("scan_too_old")
            return None
        taken = self._scans_taken
        while taken and (oldest := next(iter(taken))) < history[0].stamp:  # refused as too old anyway
            del taken[oldest]
        return sample

    def _rotate_point(self, point: Vector | None, R: Vector, name: str) -> Vector | None:
        """``R point`` (body → odom orientation), or None (counted) for a NaN, inf or an entry
        beyond :data:`INPUT_BOUND`."""
        if point is None:
            return None
        x, y, z = point.tolist()
        if not math.isfinite(x + y + z) or max(abs(x), abs(y), abs(z)) > INPUT_BOUND:
            finite = math.isfinite(x) and math.isfinite(y) and math.isfinite(z)
            self.counters.add(f"{name}_non_finite" if not finite else f"{name}_out_of_range")
            return None
        return R @ point

    def _rotate_friendlies(self, friendlies: Vector, R: Vector) -> Vector:
        """The friendlies (k, 3) turned to odom orientation, without those with a NaN, inf or an
        entry beyond :data:`INPUT_BOUND` (each counted)."""
        points = np.asarray(friendlies, dtype=float).reshape(-1, 3)
        good = np.abs(points).max(axis=1) <= INPUT_BOUND  # False for NaN
        if not good.all():
            finite = np.isfinite(points).all(axis=1)
            for reason, refused in (("friendly_non_finite", ~finite), ("friendly_out_of_range", finite & ~good)):
                if refused.any():
                    self.counters.add(reason, int(refused.sum()))
            points = points[good]
        rotated: Vector = points @ R.T
        return rotated

    def _estimates(self) -> tuple[TargetMean | None, TargetMean | None]:
        """Current (Target 1, Target 2) means (no covariance: control never reads it); None for a filter
        that has not started."""
        ground = self.ground.mean() if self.ground.initialized else None
        intruder = self.intruder.mean() if self.intruder.initialized else None
        return ground, intruder

    def _advance_mission(self, t: float, scan: bool, intruder_measured: Vector | None, own_position: Vector,
                         ground: TargetMean | None, intruder: TargetMean | None, late_part: bool = False) -> None:
        """The phase manager on the input at ``t`` (s: a scan's capture stamp, or the tick); a transition takes
        effect, and is recorded, at the newest odometry stamp if that is later (a scan delayed in delivery)."""
        before = self.mission.phase
        if intruder is not None and (
            self._last_intruder_seen is None
            or t - self._last_intruder_seen > self.params.mission.intruder_lost_timeout_s
        ):
            # Lost: a track coasting on since would gate the fixes of a return (out of range or view, then
            # back), which would need a lost track's restart before they count; the next fix starts afresh.
            self.intruder.reset()
            intruder = None
        hover = self._hover_height(ground)
        inputs = MissionInputs(
            t=t,
            scan=scan,
            target_ground_xy=None if ground is None else ground.position[:2],
            intruder_measured=intruder_measured,
            intruder_estimate=None if intruder is None else intruder.position,
            own_position=own_position,
            takeoff_complete=hover is not None
            and abs(own_position[2] - hover) < self.params.mission.takeoff_tolerance,
            collapse_complete=self._collapse_radius is not None
            and self._collapse_radius <= self.params.neutralization.r_stop,
            late_part=late_part,
            now=max(t, self._odometry[-1].stamp),
        )
        transition = self.mission.update(inputs)
        if transition is None:
            return
        if _ENCIRCLED.get(transition.to_phase) != _ENCIRCLED.get(before):
            self.gap_filter.reset()  # gaps are measured around another centre now
            self._reference_phase = self._nominal_speed = self._smoothed_velocity = None
            self._commanded_rate = self._nominal_rate = 0.0
        if transition.to_phase in (Phase.TRANSITION, Phase.PHASE1):
            self.flocking.reset()
        if transition.to_phase is Phase.NEUTRALIZATION:
            # Collapse from the encirclement radius, or from nearer if the Defender is already inside it.
            start = self._radius if math.isfinite(self._radius) else self.params.encirclement.r_min
            if intruder is not None:
                start = min(start, math.hypot(own_position[0] - intruder.position[0],
                                              own_position[1] - intruder.position[1]))
            self._collapse_radius = max(start, self.params.neutralization.r_stop)
            self._collapse_rate = 0.0

    def _hover_height(self, ground: TargetMean | None) -> float | None:
        if ground is None:
            return None
        return float(ground.position[2]) + self.params.encirclement.height_over_ground

    def _command(self, t: float, dt: float, own: Odometry, ground: TargetMean | None,
                 intruder: TargetMean | None) -> Command | None:
        """The phase's set-point (:meth:`_position_command`) with the yaw set-point of :meth:`_yaw_setpoint`;
        with a yaw but no position set-point (turning to find Target 1), the position is held as
        :meth:`step` holds it."""
        yaw = self._yaw_setpoint(t, own, ground, intruder) if self.params.yaw.enabled else None
        command = self._position_command(t, dt, own, ground, intruder, yaw)
        if command is None and yaw is not None:
            last = self._last_command
            return Command(t, last.position if last is not None else own.position.copy(), np.zeros(3), yaw)
        return command

    def _yaw_setpoint(self, t: float, own: Odometry, ground: TargetMean | None,
                      intruder: TargetMean | None) -> float | None:
        """Heading set-point (rad, ``odom``) for a sensor that sees ``field_of_view`` about body x.

        The body x axis points at the target the phase needs — Target 1 in TAKEOFF and PHASE1 and on
        the flight back, Target 2 otherwise — turned by at most ``usable`` = ``field_of_view``/2 −
        ``fov_margin``, so that the target stays in view, toward what else should be seen: while
        encircling, the neighbours (:meth:`_neighbour_offset`); then, overriding them if it fits, Target 2
        in PHASE1 while it is being seen (the detection persistence counts consecutive scans) and Target 1
        on the way to and around Target 2 (the zones are measured from its estimate). All round vision
        looks straight at the target. With nothing to look at yet the set-point leads the heading by
        ``search_lead``: the Defender turns in place until its sensor finds Target 1. None (hold) within
        ``min_distance`` of the target, where its bearing is noise (the collapse onto Target 2).
        """
        params = self.params.yaw
        phase = self.mission.phase
        look: TargetMean | None
        also: TargetMean | None
        if phase in (Phase.TAKEOFF, Phase.PHASE1):
            seen = self._last_intruder_seen
            recent = seen is not None and t - seen <= self.params.mission.intruder_lost_timeout_s
            look, also = ground, intruder if recent else None
        elif phase is Phase.TRANSITION and self.mission.returning:
            look, also = ground, None
        else:
            look, also = intruder, ground
        if look is None:
            R = own.rotation
            return math.remainder(math.atan2(float(R[1, 0]), float(R[0, 0])) + params.search_lead, math.tau)
        x, y, _ = own.position.tolist()
        lx, ly, _ = look.position.tolist()
        lx, ly = lx - x, ly - y
        near = params.min_distance * params.min_distance
        if lx * lx + ly * ly < near:
            return None
        yaw = math.atan2(ly, lx)
        half = 0.5 * params.field_of_view
        if half >= math.pi:
            return yaw
        reach = half - params.fov_margin
        usable = max(0.0, reach)
        offset = self._neighbour_offset(t, reach, usable) if phase in _SPACED else 0.0
        if also is not None:
            ax, ay, _ = also.position.tolist()
            ax, ay = ax - x, ay - y
            if ax * ax + ay * ay >= near:
                bearing = math.remainder(math.atan2(ay, ax) - yaw, math.tau)
                low, high = max(-usable, bearing - usable), min(usable, bearing + usable)
                if low <= high:
                    offset = min(max(offset, low), high)
        return math.remainder(yaw + offset, math.tau)

    def _neighbour_offset(self, t: float, reach: float, usable: float) -> float:
        """View offset (rad, CCW from the bearing of the encircled target, within ±``usable``) that keeps
        the neighbours in view, the view reaching ``reach`` either side of its axis.

        On a circle, a neighbour a gap d away is seen (π − d)/2 off the direction of the centre (the
        inscribed angle): the leader to the right, the follower to the left, so at n = 3 and equal gaps both
        ±30° off, and a close one near ±90°, beyond a centred 120° view. With both gaps estimated the view
        is centred on the span of {target, leader, follower} (predicted between scans by the gap filter),
        or, if that is wider than the view, keeps the nearer neighbour (the smaller gap) in it. With fewer
        than two neighbours estimated, another may be hidden beside this Defender: the view sweeps
        sinusoidally over ±``usable`` with period ``sweep_period_s``.
        """
        gap_filter = self.gap_filter
        if not gap_filter.initialized or gap_filter.n_neighbours < 2:
            return usable * math.sin(math.tau * t / self.params.yaw.sweep_period_s)
        d_ahead, d_behind = gap_filter.gaps
        leader = -0.5 * (math.pi - d_ahead)
        follower = 0.5 * (math.pi - d_behind)
        low, high = min(leader, follower, 0.0), max(leader, follower, 0.0)
        if high - low <= 2.0 * reach:
            offset = 0.5 * (low + high)
        else:
            offset = leader + reach if d_ahead <= d_behind else follower - reach
        return min(max(offset, -usable), usable)

    def _low_passed_speed(self, speed: float, dt: float) -> float:
        """The encircled target's speed (m/s) low-passed for ω_d (encirclement.nominal_speed_time_constant),
        over the tick's period dt (s); restarted at ``speed`` when the encircled centre changes."""
        time_constant = self.params.encirclement.nominal_speed_time_constant
        if self._nominal_speed is not None:
            speed = low_passed(self._nominal_speed, speed, dt, time_constant)
        self._nominal_speed = speed
        return speed

    def _position_command(self, t: float, dt: float, own: Odometry, ground: TargetMean | None,
                          intruder: TargetMean | None, yaw: float | None) -> Command | None:
        """The current phase's waypoint and feed-forward (module doc) for a tick integrating over ``dt`` s,
        carrying ``yaw``; None without a target to steer by."""
        phase = self.mission.phase
        self._radius = math.nan
        if phase is Phase.TAKEOFF:
            hover = self._hover_height(ground)
            if hover is None or ground is None:
                return None
            if self._start_height is not None and own.position[2] - self._start_height < _SPREAD_ABOVE_M:
                # Clear the ground vertically first; above it, spread on the circle while climbing.
                return Command(t, np.array([own.position[0], own.position[1], hover]), np.zeros(3), yaw)
        if phase is Phase.TRANSITION:
            returning = self.mission.returning
            goal = ground if returning else intruder
            if goal is None:
                return None
            enc = self.params.encirclement
            height = enc.height_over_ground if returning else enc.height_over_intruder
            # Navigational feedback toward a point of the r_min circle, not the centre, turned from this
            # Defender's bearing toward the middle of its free arc between seen neighbours: Defenders
            # arriving from one side spread around the circle instead of stalling against the α-repulsion
            # of the first one there.
            rim_x, rim_y = self.flocking.rim_goal(own.position[:2], goal.position[:2], enc.r_min)
            goal_point = np.array([rim_x, rim_y, goal.position[2] + height])
            goal_velocity = np.array([*goal.velocity_xy, 0.0])
            flock = self.flocking.command(dt, own.velocity, goal_point - own.position, goal_velocity)
            return Command(t, own.position + flock.velocity * dt, flock.velocity, yaw)
        around_ground = _ENCIRCLED.get(phase) == "ground"
        centre = ground if around_ground else intruder
        if centre is None:
            return None
        enc = self.params.encirclement
        height = enc.height_over_ground if around_ground else enc.height_over_intruder
        radius = None
        if phase in _COLLAPSING and self._collapse_radius is not None:
            neutralization = self.params.neutralization
            breach_time = math.inf
            if neutralization.adaptive and ground is not None:
                # This Defender's own estimates of both targets: its time to breach (s).
                breach_time = time_to_breach(centre.position[:2].tolist(), centre.velocity_xy.tolist(),
                                             ground.position[:2].tolist(), ground.velocity_xy.tolist(),
                                             neutralization.breach_distance)
            self._collapse_rate = collapse_rate(self._collapse_radius, breach_time, neutralization,
                                                self._collapse_rate)
            self._collapse_radius = max(neutralization.r_stop,
                                        self._collapse_radius - self._collapse_rate * dt)
            radius = self._collapse_radius
        gaps = self.gap_filter.gaps if self.gap_filter.initialized and self.gap_filter.n_neighbours > 0 else None
        velocity_xy = centre.velocity_xy
        vx, vy = velocity_xy.tolist()  # m/s, once for ω_d's speed and the lead
        result = encircle(
            own.position,
            centre.position,
            velocity_xy,
            gaps,
            enc,
            dt,
            height,
            radius=radius,
            n_defenders=self.gap_filter.n_neighbours + 1 if gaps is not None else None,
            gap_guard=self.params.phase_filter.gap_guard,
            reference_phase=self._reference_phase,
            push=self.flocking.separation(enc.separation),  # scale (swarm-N): safety margin to neighbours
            radius_floor=self.flocking.join_floor(own.position[:2], centre.position[:2], enc.join_clearance),
            nominal_speed=self._low_passed_speed(math.hypot(vx, vy), dt),
        )
        self._commanded_rate, self._nominal_rate, self._radius = result.omega, result.nominal_omega, result.radius
        self._reference_phase = result.reference_phase
        position, velocity = result.position, result.velocity
        if enc.acceleration_lead > 0.0:
            (lead_x, lead_y), self._smoothed_velocity = acceleration_lead(
                (vx, vy), self._smoothed_velocity or (vx, vy), dt,
                enc.acceleration_time_constant, enc.acceleration_lead)
            position = position + np.array((lead_x, lead_y, 0.0))
        else:  # switched off at run time: a later switch-on must not differentiate against a stale velocity
            self._smoothed_velocity = None
        if radius is not None and radius > self.params.neutralization.r_stop:
            # Feed the collapse rate forward along the measured radial: a position loop tracking the
            # shrinking waypoint alone lags a ramp by 2ζ/ω_n · rate ≈ 0.11 m, which delays the capture.
            dx, dy = own.position[0] - centre.position[0], own.position[1] - centre.position[1]
            distance = math.hypot(dx, dy)
            if distance > 1e-6:
                inward = self._collapse_rate / distance
                velocity = velocity - np.array([inward * dx, inward * dy, 0.0])
        return Command(t, position, velocity, yaw)
