"""Mission phase manager of one Defender (SPEC §6): a pure state machine on local evidence only.

Phases: TAKEOFF → PHASE1 → TRANSITION (attack) → PHASE2 → NEUTRALIZATION → DONE, and
TRANSITION (return) → PHASE1. Inputs are this Defender's own: its odometry position, its Target 1 estimate,
this scan's intruder point as accepted by its Target 2 filter and that filter's estimate, all in its ``odom``
frame (m), at time ``t`` (s). No clock is read; no other Defender is consulted.

The intruder point is evidence only if the Target 2 track accepted it (the brain passes None otherwise):
the first fix of a track, or one inside the track's χ² gate against its own prediction. So persistence
counts *consistent* reports: a single fake report, a burst, or a stream of fakes that teleport, is gated by
a track following the real attacker (tracked from where it is first seen; sensing range is unlimited by
default) and never counts; without a track, a lone fake starts one but the fakes after it do not agree
with it, and the track re-initializes only on fixes that agree with each other
(:mod:`target_protection.core.liekf`). A real attacker's reports are accepted as they come, so the
detection latency is unchanged. What still pulls the swarm away is a fake that behaves like a target: a
steady one of ``detect_scans`` scans if no track is running (a first detection), of
``lost_after_rejections + detect_scans − 1`` scans (7 by default) against a running track, which it must
first take over.

Zones are horizontal (cylindrical) distances of Target 2 from the *estimated* Target 1, so an attacker at
altitude cannot slip over them: yellow ``r_detec``, red ``r_safe``.

Rules, evaluated at every :meth:`PhaseManager.update` (at most one transition per update):

* TAKEOFF → PHASE1 when the brain reports the hover height reached.
* Detection (PHASE1, and TRANSITION while returning): on the *accepted* intruder points of the scans.
  ``detect_scans`` in-zone scans with no out-of-zone point between them, the last ``detect_scans`` of
  them spanning at most ``detect_window_s``. A scan without an accepted intruder point neither counts nor
  breaks the run (dropouts, gated reports), so one noisy or spoofed point — or a burst shorter than the
  persistence — never pulls the swarm away.
* TRANSITION (attack) → PHASE2 once the Defender is within ``arrival_factor·r_min`` (horizontal) of Target
  2's estimate.
* Red zone (TRANSITION attack, PHASE2) → NEUTRALIZATION, latched: decided on Target 2's *estimate* (its
  filter gates outliers, so one spoofed point cannot trigger it); without an estimate, no decision. On the
  flight back (TRANSITION return; SPEC §6 names TRANSITION without its kind) Target 2 must first be detected
  again, with persistence: the track was usually dropped as lost, and one fake report inside r_safe would
  restart it there and neutralize at once. An attacker already inside the red zone costs ``detect_scans``
  scans (0.2–0.3 s). Latched means also when Target 2 is lost afterwards: the Defender holds its last
  set-point and turns to search for it.
* Leaving (TRANSITION attack, PHASE2): Target 2 beyond ``r_detec + zone_hysteresis`` for the same
  persistence as detection — per scan, on the accepted point, or on the estimate when the scan has none; a
  point inside ``r_detec + zone_hysteresis`` resets the run. Lost: no accepted intruder point for
  ``intruder_lost_timeout_s``. Either → TRANSITION (return).
* TRANSITION (return) → PHASE1 once within ``arrival_factor·r_min`` (horizontal) of estimated Target 1.
  A later attack is detected again, also during the flight back (→ TRANSITION attack).
* NEUTRALIZATION → DONE when the collapse reached r_stop. DONE is final.

Transition causes (``Transition.cause``, also :attr:`PhaseManager.cause`): a TRANSITION is entered with
``"attack:intruder_detected"``, ``"return:intruder_left"`` or ``"return:intruder_lost"`` — the part before
the colon is what the transition flies to (see :func:`transition_kind`); the other phases are entered with
``"takeoff_complete"``, ``"arrived"``, ``"red_zone"``, ``"returned"`` and ``"collapse_complete"``.
"""

from __future__ import annotations

import math
from collections import deque
from typing import NamedTuple

from target_protection.core.params import MissionParams
from target_protection.core.types import Phase, Transition, Vector
from target_protection.core.validation import require_positive

START = "start"
TAKEOFF_COMPLETE = "takeoff_complete"
ATTACK = "attack:intruder_detected"
ARRIVED = "arrived"
RED_ZONE = "red_zone"
COLLAPSE_COMPLETE = "collapse_complete"
RETURN_LEFT = "return:intruder_left"
RETURN_LOST = "return:intruder_lost"
RETURNED = "returned"


def transition_kind(cause: str) -> str | None:
    """``"attack"`` or ``"return"`` for a cause that enters TRANSITION, else None."""
    kind, separator, _ = cause.partition(":")
    return kind if separator and kind in ("attack", "return") else None


class MissionInputs(NamedTuple):
    """What one Defender knows at time ``t``, all in its ``odom`` frame (m)."""

    t: float  # s: when the evidence was taken (a scan's capture stamp), what persistence and timeouts count
    scan: bool  # True at a sensor scan (persistence counts scans)
    target_ground_xy: Vector | None  # estimated Target 1 horizontal position, m
    intruder_measured: Vector | None  # this scan's intruder point (R m + p), m, if the Target 2 track accepted it
    intruder_estimate: Vector | None  # Target 2 filter position, m; None without a track
    own_position: Vector  # (3,), m
    takeoff_complete: bool  # the brain's judgement (altitude reached)
    collapse_complete: bool  # neutralization radius reached r_stop
    # A scan's Target 2 point that arrived after the rest of that scan (its topics travel apart), which the
    # manager had already: it adds the point (detection, last sighting), not a second scan of leaving evidence.
    late_part: bool = False
    # s: when a decision on this input takes effect, the time its transition records (a scan that reached the
    # Defender after its stamp, under sensor latency, changes the phase on arrival); None: ``t``.
    now: float | None = None


class _Persistence:
    """Persistence of a zone condition over scans: ``count`` positive scans, no negative one between them,
    the last ``count`` within ``window`` seconds."""

    def __init__(self, count: int, window: float) -> None:
        self._window = window
        self._stamps: deque[float] = deque(maxlen=count)

    def clear(self) -> None:
        self._stamps.clear()

    def add(self, t: float, positive: bool) -> bool:
        """Record one scan's evidence; True once the condition has persisted."""
        if not positive:
            self._stamps.clear()
            return False
        self._stamps.append(t)
        full = len(self._stamps) == self._stamps.maxlen
        return full and self._stamps[-1] - self._stamps[0] <= self._window


def _horizontal_distance(a: Vector, b: Vector) -> float:
    return math.hypot(float(a[0]) - float(b[0]), float(a[1]) - float(b[1]))


class PhaseManager:
    """Phase state machine of one Defender (see the module docstring for the rules and causes).

    mission: zone radii and persistence; r_min: encirclement radius, m; arrival_factor: arrival within
    ``arrival_factor·r_min`` (horizontal) ends a TRANSITION.
    """

    def __init__(self, mission: MissionParams, r_min: float, arrival_factor: float) -> None:
        mission.validate()
        require_positive("r_min", r_min)
        require_positive("arrival_factor", arrival_factor)
        self.mission = mission
        self.arrival_radius = arrival_factor * r_min  # m
        self.phase = Phase.TAKEOFF
        self.cause = START
        self.transitions: list[Transition] = []
        self._detection = _Persistence(mission.detect_scans, mission.detect_window_s)
        self._leaving = _Persistence(mission.detect_scans, mission.detect_window_s)
        self._last_seen = -math.inf  # s: time of the latest (accepted) intruder point

    @property
    def returning(self) -> bool:
        """True in a TRANSITION that flies back to Target 1."""
        return self.phase is Phase.TRANSITION and transition_kind(self.cause) == "return"

    @property
    def attacking(self) -> bool:
        """True in a TRANSITION that flies to Target 2."""
        return self.phase is Phase.TRANSITION and transition_kind(self.cause) == "attack"

    def update(self, inputs: MissionInputs) -> Transition | None:
        """Advance the state machine by one tick; return the transition taken, if any."""
        if inputs.scan and inputs.intruder_measured is not None:
            self._last_seen = max(self._last_seen, inputs.t)  # a late scan's stamp must not make it older
        phase = self.phase
        if phase is Phase.TAKEOFF:
            return self._go(inputs, Phase.PHASE1, TAKEOFF_COMPLETE) if inputs.takeoff_complete else None
        if phase is Phase.NEUTRALIZATION:
            return self._go(inputs, Phase.DONE, COLLAPSE_COMPLETE) if inputs.collapse_complete else None
        if phase is Phase.DONE:
            return None
        if phase is Phase.PHASE1 or self.returning:
            if self._detected(inputs):
                return self._go(inputs, Phase.TRANSITION, ATTACK)
            if phase is Phase.TRANSITION and inputs.target_ground_xy is not None \
                    and _horizontal_distance(inputs.own_position, inputs.target_ground_xy) <= self.arrival_radius:
                return self._go(inputs, Phase.PHASE1, RETURNED)
            return None
        # TRANSITION (attack) or PHASE2.
        if self._in_red_zone(inputs):
            return self._go(inputs, Phase.NEUTRALIZATION, RED_ZONE)
        if self._left(inputs):
            return self._go(inputs, Phase.TRANSITION, RETURN_LEFT)
        if inputs.t - self._last_seen > self.mission.intruder_lost_timeout_s:
            return self._go(inputs, Phase.TRANSITION, RETURN_LOST)
        if phase is Phase.TRANSITION and inputs.intruder_estimate is not None \
                and _horizontal_distance(inputs.own_position, inputs.intruder_estimate) <= self.arrival_radius:
            return self._go(inputs, Phase.PHASE2, ARRIVED)
        return None

    def _detected(self, inputs: MissionInputs) -> bool:
        if not inputs.scan or inputs.intruder_measured is None or inputs.target_ground_xy is None:
            return False
        distance = _horizontal_distance(inputs.intruder_measured, inputs.target_ground_xy)
        return self._detection.add(inputs.t, distance <= self.mission.r_detec)

    def _left(self, inputs: MissionInputs) -> bool:
        if not inputs.scan or inputs.late_part or inputs.target_ground_xy is None:
            return False
        point = inputs.intruder_measured if inputs.intruder_measured is not None else inputs.intruder_estimate
        if point is None:
            return False
        distance = _horizontal_distance(point, inputs.target_ground_xy)
        return self._leaving.add(inputs.t, distance > self.mission.r_detec + self.mission.zone_hysteresis)

    def _in_red_zone(self, inputs: MissionInputs) -> bool:
        if inputs.intruder_estimate is None or inputs.target_ground_xy is None:
            return False
        return _horizontal_distance(inputs.intruder_estimate, inputs.target_ground_xy) <= self.mission.r_safe

    def _go(self, inputs: MissionInputs, to_phase: Phase, cause: str) -> Transition:
        t = inputs.t if inputs.now is None else inputs.now
        transition = Transition(t=t, from_phase=self.phase, to_phase=to_phase, cause=cause)
        self.transitions.append(transition)
        self.phase = to_phase
        self.cause = cause
        self._detection.clear()
        self._leaving.clear()
        return transition
