"""The data a Defender receives and produces: its whole world, as the core sees it.

A Defender's brain takes only :class:`Odometry` (its own pose in its own odometry frame) and
:class:`SensorScan` (relative points in its own body frame). Nothing here carries a world frame, a
label of another Defender or a wall-clock time: times are stamps in seconds (sim or ROS time).

Frames: ``odom`` is the Defender's own gravity-aligned odometry frame (origin and yaw where it
started); ``body`` is its ``base_link`` (x forward, y left, z up, REP-103). Units are SI.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum

import numpy as np
from numpy.typing import NDArray

Vector = NDArray[np.float64]


class Phase(str, Enum):
    """Mission phase of one Defender (SPEC §6)."""

    TAKEOFF = "TAKEOFF"
    PHASE1 = "PHASE1"
    TRANSITION = "TRANSITION"
    PHASE2 = "PHASE2"
    NEUTRALIZATION = "NEUTRALIZATION"
    DONE = "DONE"


@dataclass(frozen=True, slots=True)
class Odometry:
    """Own pose and velocity in the Defender's own ``odom`` frame.

    stamp: s. position: (3,) m. rotation: (3, 3) body→odom. velocity: (3,) m/s in ``odom``.
    """

    stamp: float
    position: Vector
    rotation: Vector
    velocity: Vector


@dataclass(frozen=True, slots=True)
class SensorScan:
    """One sensor scan: every relative point seen at one capture ``stamp`` (s), in ``body`` (m).

    ``target_ground``/``intruder`` are (3,) or None when not sensed; ``friendlies`` is (k, 3),
    unlabelled and in no particular order (k may be 0).
    """

    stamp: float
    target_ground: Vector | None
    intruder: Vector | None
    friendlies: Vector


@dataclass(frozen=True, slots=True)
class Command:
    """Set-point for the low-level position controller, in ``odom``.

    position: (3,) m waypoint; velocity: (3,) m/s feed-forward; yaw: heading set-point of the body x
    axis, rad about ``odom`` z (None: no new yaw set-point, the one in effect is kept).
    """

    stamp: float
    position: Vector
    velocity: Vector
    yaw: float | None = None


@dataclass(frozen=True, slots=True)
class TargetEstimate:
    """A target filter's state in the Defender's ``odom`` frame.

    position (3,) m = (x, y, z_g); heading rad; yaw_rate rad/s; speed m/s (forward);
    covariance (6, 6) of the error state [ξx, ξy, ξθ, ξω, ξv, ξz] (left-invariant, body frame).
    """

    stamp: float
    position: Vector
    heading: float
    yaw_rate: float
    speed: float
    covariance: Vector
    stopped: bool = False

    @property
    def velocity_xy(self) -> Vector:
        """Horizontal velocity in ``odom`` (m/s); zero when judged stopped (:func:`planar_velocity`)."""
        return planar_velocity(self.speed, self.heading, self.stopped)


def planar_velocity(speed: float, heading: float, stopped: bool) -> Vector:
    """(2,) horizontal velocity (m/s) of a target moving forward at ``speed`` m/s along ``heading`` rad, in the
    frame the heading is measured in; zeros when ``stopped``."""
    if stopped:
        return np.zeros(2)
    return np.array((speed * math.cos(heading), speed * math.sin(heading)))


@dataclass(frozen=True, slots=True)
class Transition:
    """One phase change of one Defender: time (s), from, to and why."""

    t: float
    from_phase: Phase
    to_phase: Phase
    cause: str

    def as_dict(self) -> dict[str, object]:
        return {"t": self.t, "from": self.from_phase.value, "to": self.to_phase.value, "cause": self.cause}


@dataclass(slots=True)
class Counters:
    """Rejected inputs, by reason (never silently dropped)."""

    counts: dict[str, int] = field(default_factory=dict)

    def add(self, reason: str, amount: int = 1) -> None:
        self.counts[reason] = self.counts.get(reason, 0) + amount

    def __getitem__(self, reason: str) -> int:
        return self.counts.get(reason, 0)
