"""Core types ↔ ROS 2 messages, written once against a message factory.

Each conversion is written once, in two layers: a *content* function maps a core type to the numbers
of its message (a small NamedTuple in the message's field order, frames aside: :func:`odometry_content`,
:func:`estimate_content` …), and :class:`Messages` turns contents into message objects of one
:class:`MessageTypes` — rosbags' classes (:class:`RosbagsTypes`) or rclpy's (:class:`RclpyTypes`, for
the nodes): both build by keyword. The bag recorder packs the same contents straight into CDR bytes.
Reading (``to_odometry`` …) needs no factory: messages of either library are read by attribute, and
fixed-size float arrays (numpy in both) through ``np.asarray``.

What each message carries (frames as in :mod:`target_protection.io.topics`; SI units):

* **Time**: a stamp ``t`` (s) is ``ns = round(t·1e9)`` integer nanoseconds, ``sec = ns // 10⁹``,
  ``nanosec = ns % 10⁹``; back, ``t = ns / 1e9``. At 100 Hz ticks (``t = k/100``) this round-trips
  bit for bit.
* **Odometry** (``odom``): pose = own position and orientation in ``<ns>/odom``; twist.linear = own
  velocity **in the body frame** ``<ns>/base_link`` (nav_msgs convention: twist in child_frame_id),
  twist.angular = 0 (not measured by the core's odometry); covariances 0 (unknown). Decoded, it is a
  :class:`WireOdometry`, which keeps the quaternion and body velocity it came from and re-encodes to
  them exactly (a rotation matrix does not survive a float round trip through a quaternion, nor a
  velocity one through the body frame). The simulator's odometry is made the same way
  (:func:`odometry_from_wire`), and for its gravity-aligned frames that decoding is the bag reader's
  bit for bit, so a recorded run replays to exactly what its brains saw, whatever their headings.
* **Scan**: the three sensing topics of one scan carry its capture stamp. ``sensing/friendlies`` is
  published for every scan (an empty PoseArray when no friendly is seen: it marks the scan);
  ``sensing/target_ground`` and ``sensing/intruder`` only when sensed. Poses' orientation = identity.
* **Command**: cmd/position = waypoint, orientation = yaw quaternion of the yaw set-point in
  ``<ns>/odom``, or all zeros when the command carries none (no new heading: the controller keeps the
  one in effect; an all-zero quaternion is no rotation, so it cannot be mistaken for a heading);
  cmd/velocity = feed-forward velocity in ``<ns>/odom`` (angular 0).
* **Target estimate** (nav_msgs/Odometry, frame ``<ns>/odom``, child ``<ns>/<target>``): pose
  position = (x̂, ŷ, ẑ_g); orientation = yaw quaternion of θ̂; twist.linear.x = v̂ (forward, in the
  target's body frame); twist.angular.z = ω̂. Covariance (first order): the error state
  e = [ξx, ξy, ξθ, ξω, ξv, ξz] (left-invariant: ξx, ξy in the target's body frame) maps to

  - pose covariance (x, y, z, roll, pitch, yaw) in ``<ns>/odom``: the block over (ξx, ξy, ξz, ξθ)
    rotated by G = blockdiag(R(θ̂), 1, 1) into rows/columns (x, y, z, yaw), i.e. ``G P_sub Gᵀ``
    (position rotated into odom, as ROS tools expect); roll/pitch rows 0 (fixed by the planar model);
  - twist covariance (vx, vy, vz, wx, wy, wz): (vx, wz) ← (ξv, ξω); the rest 0.

  The cross-covariance between the pose block and (ξω, ξv) has no place in nav_msgs/Odometry and is
  dropped (set to 0 when read back); ``stopped`` is not carried (read back as False; ``velocity_xy``
  is unaffected, the filter holds v̂ = 0 while stopped).
* **Phase gaps** (Vector3Stamped): x = d_ahead, y = d_behind (rad), z = neighbours seen; x = y = NaN
  while the Defender has no gap estimate (so a reader never carries a stale gap over).
* **Phase / transition** (std_msgs/String): the phase name; JSON ``{"t", "from", "to", "cause"}``.
* **Truth**: Target 1 as nav_msgs/Odometry like an estimate (heading, speed, yaw rate; no
  covariance); Target 2 with identity orientation and twist.linear = its world velocity; a Defender's
  true pose as PoseStamped in ``world``; ``odom_from_world`` as TransformStamped with header frame
  ``<ns>/odom`` and child ``world`` (tf2 semantics: it maps world points into that odometry frame,
  ``p_odom = Rz(yaw) p_world + t``); events as JSON strings; ``/clock`` as rosgraph_msgs/Clock.

Quaternions: :func:`quaternion_from_rotation` (Shepperd) and :func:`rotation_from_quaternion` (the
standard formula, normalising) round-trip the identity exactly; other rotations to within rounding
(hence :class:`WireOdometry`).
"""

from __future__ import annotations

import functools
import importlib
import json
import math
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from target_protection.core.types import Command, Odometry, Phase, SensorScan, TargetEstimate, Transition
from target_protection.io import topics

FloatArray = NDArray[np.float64]
NS_PER_S = 1_000_000_000
NO_FRIENDLIES: FloatArray = np.zeros((0, 3))
NO_FRIENDLIES.flags.writeable = False

# ---------------------------------------------------------------------------------------------- maths

def to_nanoseconds(t: float) -> int:
    """A stamp in seconds as integer nanoseconds (ValueError if not finite)."""
    if not math.isfinite(t):
        raise ValueError(f"stamp must be finite, got {t!r}")
    return round(t * 1e9)


def from_nanoseconds(ns: int) -> float:
    """Integer nanoseconds as seconds (the inverse of :func:`to_nanoseconds` on 100 Hz ticks)."""
    return ns / 1e9


def quaternion_from_rotation(R: ArrayLike) -> tuple[float, float, float, float]:
    """(x, y, z, w), w ≥ 0, of a rotation matrix (Shepperd's method, stable for every rotation)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = np.asarray(R, dtype=float).tolist()
    trace = r00 + r11 + r22
    if trace > 0.0:
        s = 2.0 * math.sqrt(1.0 + trace)
        x, y, z, w = (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s, 0.25 * s
    elif r00 >= r11 and r00 >= r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        x, y, z, w = 0.25 * s, (r01 + r10) / s, (r02 + r20) / s, (r21 - r12) / s
    elif r11 >= r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        x, y, z, w = (r01 + r10) / s, 0.25 * s, (r12 + r21) / s, (r02 - r20) / s
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        x, y, z, w = (r02 + r20) / s, (r12 + r21) / s, 0.25 * s, (r10 - r01) / s
    if w < 0.0:
        return -x, -y, -z, -w
    return x, y, z, w


def rotation_from_quaternion(x: ArrayLike, y: ArrayLike, z: ArrayLike, w: ArrayLike) -> FloatArray:
    """Rotation matrices (..., 3, 3) of quaternions given component-wise (broadcast), normalised first.

    ValueError for a zero or non-finite quaternion.
    """
    qx, qy, qz, qw = (np.asarray(v, dtype=float) for v in (x, y, z, w))
    n = qx * qx + qy * qy + qz * qz + qw * qw
    if not (np.isfinite(n).all() and (n > 0.0).all()):
        raise ValueError("quaternion must be finite and non-zero")
    s = 2.0 / n
    R = np.empty((*np.shape(n), 3, 3))
    R[..., 0, 0] = 1.0 - s * (qy * qy + qz * qz)
    R[..., 0, 1] = s * (qx * qy - qz * qw)
    R[..., 0, 2] = s * (qx * qz + qy * qw)
    R[..., 1, 0] = s * (qx * qy + qz * qw)
    R[..., 1, 1] = 1.0 - s * (qx * qx + qz * qz)
    R[..., 1, 2] = s * (qy * qz - qx * qw)
    R[..., 2, 0] = s * (qx * qz - qy * qw)
    R[..., 2, 1] = s * (qy * qz + qx * qw)
    R[..., 2, 2] = 1.0 - s * (qx * qx + qy * qy)
    return R


def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by ``yaw`` rad about z."""
    half = 0.5 * yaw
    return 0.0, 0.0, math.sin(half), math.cos(half)


def yaw_from_quaternion(x: ArrayLike, y: ArrayLike, z: ArrayLike, w: ArrayLike) -> FloatArray:
    """Yaw (rad, in [−π, π]) of quaternions (broadcast; scale-invariant, so unnormalised is fine)."""
    qx, qy, qz, qw = (np.asarray(v, dtype=float) for v in (x, y, z, w))
    return np.asarray(np.arctan2(2.0 * (qw * qz + qx * qy), qw * qw + qx * qx - qy * qy - qz * qz))


_ZERO24 = (0.0,) * 24


def _rotate_block(xx: float, xy: float, yy: float, xz: float, yz: float, xt: float, yt: float, c: float,
                  s: float) -> tuple[float, float, float, float, float, float, float]:
    """G B Gᵀ for G = blockdiag([[c, −s], [s, c]], 1, 1) over (x, y, z, θ), for the entries that change:
    (xx, xy, yy, xz, yz, xθ, yθ); zz, zθ and θθ are unchanged."""
    cc, ss, cs = c * c, s * s, c * s
    return (cc * xx - 2.0 * cs * xy + ss * yy, cs * (xx - yy) + (cc - ss) * xy, ss * xx + 2.0 * cs * xy + cc * yy,
            c * xz - s * yz, s * xz + c * yz, c * xt - s * yt, s * xt + c * yt)


def _symmetric(M: list[list[float]], i: int, j: int) -> float:
    return 0.5 * (M[i][j] + M[j][i])


def estimate_covariances(covariance: ArrayLike, heading: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(pose, twist) row-major 36-element covariances of a 6×6 error-state covariance (module doc)."""
    (p0, p1, p2, p3, p4, p5) = np.asarray(covariance, dtype=float).reshape(6, 6).tolist()  # rows ξx … ξz
    xx, xy, yy, xz, yz, xt, yt = _rotate_block(
        p0[0], 0.5 * (p0[1] + p1[0]), p1[1], 0.5 * (p0[5] + p5[0]), 0.5 * (p1[5] + p5[1]), 0.5 * (p0[2] + p2[0]),
        0.5 * (p1[2] + p2[1]), math.cos(heading), math.sin(heading))
    zz, zt, tt = p5[5], 0.5 * (p5[2] + p2[5]), p2[2]
    vw = 0.5 * (p4[3] + p3[4])
    # Rows x, y, z, roll, pitch, yaw (row-major 6×6).
    pose = (xx, xy, xz, 0.0, 0.0, xt,
            xy, yy, yz, 0.0, 0.0, yt,
            xz, yz, zz, 0.0, 0.0, zt,
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
            xt, yt, zt, 0.0, 0.0, tt)
    twist = (p4[4], 0.0, 0.0, 0.0, 0.0, vw, *_ZERO24, vw, 0.0, 0.0, 0.0, 0.0, p3[3])
    return pose, twist


def error_covariance(pose: ArrayLike, twist: ArrayLike, heading: float) -> FloatArray:
    """The 6×6 error-state covariance back from (pose, twist) covariances; pose–twist cross terms 0."""
    B = np.asarray(pose, dtype=float).reshape(6, 6).tolist()
    T = np.asarray(twist, dtype=float).reshape(6, 6).tolist()
    X, Y, TH, OM, V, Z = range(6)
    xx, xy, yy, xz, yz, xt, yt = _rotate_block(
        B[0][0], _symmetric(B, 0, 1), B[1][1], _symmetric(B, 0, 2), _symmetric(B, 1, 2), _symmetric(B, 0, 5),
        _symmetric(B, 1, 5), math.cos(heading), -math.sin(heading))
    P = np.zeros((6, 6))
    for (i, j), value in (((X, X), xx), ((X, Y), xy), ((Y, Y), yy), ((X, Z), xz), ((Y, Z), yz), ((X, TH), xt),
                          ((Y, TH), yt), ((Z, Z), B[2][2]), ((Z, TH), _symmetric(B, 2, 5)), ((TH, TH), B[5][5]),
                          ((V, V), T[0][0]), ((OM, OM), T[5][5]), ((V, OM), _symmetric(T, 0, 5))):
        P[i, j] = P[j, i] = value
    return P


# ---------------------------------------------------------------------------------------------- contents

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
ZERO3: Vec3 = (0.0, 0.0, 0.0)
IDENTITY: Quat = (0.0, 0.0, 0.0, 1.0)
ZERO36: tuple[float, ...] = (0.0,) * 36
NO_ORIENTATION: Quat = (0.0, 0.0, 0.0, 0.0)
"""cmd/position orientation of a command without a yaw set-point."""


class OdometryContent(NamedTuple):
    """The numbers of a nav_msgs/Odometry, frames aside, in the message's field order."""

    stamp: float
    position: Vec3
    orientation: Quat
    pose_covariance: tuple[float, ...]
    linear: Vec3
    angular: Vec3
    twist_covariance: tuple[float, ...]


class PoseContent(NamedTuple):
    """geometry_msgs/PoseStamped."""

    stamp: float
    position: Vec3
    orientation: Quat


class TwistContent(NamedTuple):
    """geometry_msgs/TwistStamped."""

    stamp: float
    linear: Vec3
    angular: Vec3


class PointContent(NamedTuple):
    """geometry_msgs/PointStamped, and geometry_msgs/Vector3Stamped (same layout)."""

    stamp: float
    point: Vec3


class TransformContent(NamedTuple):
    """geometry_msgs/TransformStamped (child frame aside)."""

    stamp: float
    translation: Vec3
    rotation: Quat


class ClockContent(NamedTuple):
    """rosgraph_msgs/Clock."""

    stamp: float


Content = OdometryContent | PoseContent | TwistContent | PointContent | TransformContent | ClockContent
"""The numbers of a fixed-layout message: a stamp, then tuples of floats in the message's field order."""


def as_vec3(v: Any) -> Vec3:
    """Three floats of a (3,) array or sequence."""
    x, y, z = v.tolist() if isinstance(v, np.ndarray) else v
    return float(x), float(y), float(z)


@dataclass(frozen=True, slots=True)
class WireOdometry(Odometry):
    """:class:`Odometry` decoded from the numbers a nav_msgs/Odometry carries, which it keeps:
    ``orientation`` (x, y, z, w) and ``body_velocity`` (m/s, ``<ns>/base_link``).
    :func:`odometry_content` re-encodes it to exactly those (see the module doc)."""

    orientation: Quat
    body_velocity: Vec3


def odometry_from_wire(stamp: float, position: FloatArray, orientation: Quat, body_velocity: Vec3) -> WireOdometry:
    """Decode odometry numbers: rotation = :func:`rotation_from_quaternion` (normalising), velocity =
    R · body velocity, in plain floats. The rotation is the bag reader's (``rotation_from_quaternion`` on
    columns: the same operations in the same order) bit for bit; so is the velocity of its
    ``einsum("kij,kj->ki")`` for a gravity-aligned (yaw-only) quaternion, where one of the three products
    of each row is a zero and the summation order cannot matter (other rotations: to rounding).
    ``position`` (3,) m is kept as given. ValueError for a zero or non-finite quaternion."""
    qx, qy, qz, qw = orientation
    n = qx * qx + qy * qy + qz * qz + qw * qw
    if not (math.isfinite(n) and n > 0.0):
        raise ValueError("quaternion must be finite and non-zero")
    s = 2.0 / n
    r00 = 1.0 - s * (qy * qy + qz * qz)
    r01 = s * (qx * qy - qz * qw)
    r02 = s * (qx * qz + qy * qw)
    r10 = s * (qx * qy + qz * qw)
    r11 = 1.0 - s * (qx * qx + qz * qz)
    r12 = s * (qy * qz - qx * qw)
    r20 = s * (qx * qz - qy * qw)
    r21 = s * (qy * qz + qx * qw)
    r22 = 1.0 - s * (qx * qx + qy * qy)
    bx, by, bz = body_velocity
    velocity = np.array((r00 * bx + r01 * by + r02 * bz, r10 * bx + r11 * by + r12 * bz,
                         r20 * bx + r21 * by + r22 * bz))
    rotation = np.array((r00, r01, r02, r10, r11, r12, r20, r21, r22)).reshape(3, 3)  # flat: half the cost
    return WireOdometry(stamp, position, rotation, velocity, orientation, body_velocity)


def odometry_content(odometry: Odometry) -> OdometryContent:
    """Own odometry: pose in odom, twist.linear = velocity in the body frame (Rᵀ v); a
    :class:`WireOdometry` as the numbers it was decoded from."""
    if isinstance(odometry, WireOdometry):
        return OdometryContent(odometry.stamp, as_vec3(odometry.position), odometry.orientation, ZERO36,
                               odometry.body_velocity, ZERO3, ZERO36)
    R = np.asarray(odometry.rotation, dtype=float)
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()
    vx, vy, vz = as_vec3(odometry.velocity)
    body = (r00 * vx + r10 * vy + r20 * vz, r01 * vx + r11 * vy + r21 * vz, r02 * vx + r12 * vy + r22 * vz)
    return OdometryContent(odometry.stamp, as_vec3(odometry.position), quaternion_from_rotation(R), ZERO36, body,
                           ZERO3, ZERO36)


def estimate_content(estimate: TargetEstimate) -> OdometryContent:
    """A target filter's state and covariance (mapping in the module doc)."""
    pose, twist = estimate_covariances(estimate.covariance, estimate.heading)
    return OdometryContent(estimate.stamp, as_vec3(estimate.position), yaw_quaternion(estimate.heading), pose,
                           (float(estimate.speed), 0.0, 0.0), (0.0, 0.0, float(estimate.yaw_rate)), twist)


def planar_body_content(t: float, position: Any, heading: float, speed: float, yaw_rate: float) -> OdometryContent:
    """A planar body (truth of Target 1): yaw, forward speed, yaw rate; no covariance."""
    return OdometryContent(t, as_vec3(position), yaw_quaternion(heading), ZERO36, (float(speed), 0.0, 0.0),
                           (0.0, 0.0, float(yaw_rate)), ZERO36)


def moving_point_content(t: float, position: Any, velocity: Any) -> OdometryContent:
    """A body without heading (truth of Target 2): identity orientation, so twist.linear is its
    velocity in the parent frame."""
    return OdometryContent(t, as_vec3(position), IDENTITY, ZERO36, as_vec3(velocity), ZERO3, ZERO36)


def command_contents(command: Command) -> tuple[PoseContent, TwistContent]:
    """(cmd/position, cmd/velocity): the waypoint with the yaw set-point's quaternion (all zeros
    without one) and the feed-forward velocity."""
    orientation = NO_ORIENTATION if command.yaw is None else yaw_quaternion(command.yaw)
    return (PoseContent(command.stamp, as_vec3(command.position), orientation),
            TwistContent(command.stamp, as_vec3(command.velocity), ZERO3))


def gaps_content(t: float, gaps: tuple[float, float] | None, n_neighbours: int) -> PointContent:
    """estimate/phase_gaps: (d_ahead, d_behind, neighbours); NaN gaps when there are none."""
    ahead, behind = (math.nan, math.nan) if gaps is None else gaps
    return PointContent(t, (float(ahead), float(behind), float(n_neighbours)))


def pose_content(t: float, position: Any, yaw: float) -> PoseContent:
    """A pose with a yaw-only orientation."""
    return PoseContent(t, as_vec3(position), yaw_quaternion(yaw))


def transform_content(t: float, row: Any) -> TransformContent:
    """A row (tx, ty, tz, yaw) as a transform: ``p_parent = Rz(yaw) p_child + t``."""
    tx, ty, tz, yaw = (float(v) for v in row)
    return TransformContent(t, (tx, ty, tz), yaw_quaternion(yaw))


def transition_text(transition: Transition) -> str:
    """mission/transition JSON ``{"t", "from", "to", "cause"}``."""
    return json.dumps(transition.as_dict())


# ---------------------------------------------------------------------------------------------- factories

class MessageTypes(Protocol):
    """Where message classes come from: ``get("geometry_msgs/msg/Point")`` → the class."""

    def get(self, type_name: str) -> Any: ...


@functools.cache
def jazzy_typestore() -> Any:
    """rosbags' typestore of ROS 2 Jazzy's message definitions (built once: it generates ~500 classes)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


class RosbagsTypes:
    """Message classes of a rosbags typestore (default: ROS 2 Jazzy's)."""

    def __init__(self, typestore: Any = None) -> None:
        self.typestore = jazzy_typestore() if typestore is None else typestore

    def get(self, type_name: str) -> Any:
        return self.typestore.types[type_name]


class RclpyTypes:
    """Message classes of the installed ROS 2 Python packages (``geometry_msgs.msg`` …)."""

    def get(self, type_name: str) -> Any:
        package, kind, name = type_name.split("/")
        return getattr(importlib.import_module(f"{package}.{kind}"), name)


class Messages:
    """Builds and reads our messages with the classes of one :class:`MessageTypes` (module doc)."""

    def __init__(self, types: MessageTypes) -> None:
        self.types = types
        get = types.get
        self._Time = get("builtin_interfaces/msg/Time")
        self._Header = get("std_msgs/msg/Header")
        self._Point = get("geometry_msgs/msg/Point")
        self._Quaternion = get("geometry_msgs/msg/Quaternion")
        self._Vector3 = get("geometry_msgs/msg/Vector3")
        self._Pose = get("geometry_msgs/msg/Pose")
        self._Twist = get("geometry_msgs/msg/Twist")
        self._Transform = get("geometry_msgs/msg/Transform")
        self._PoseWithCovariance = get("geometry_msgs/msg/PoseWithCovariance")
        self._TwistWithCovariance = get("geometry_msgs/msg/TwistWithCovariance")
        self._Odometry = get(topics.ODOMETRY)
        self._PointStamped = get(topics.POINT_STAMPED)
        self._PoseArray = get(topics.POSE_ARRAY)
        self._PoseStamped = get(topics.POSE_STAMPED)
        self._TwistStamped = get(topics.TWIST_STAMPED)
        self._Vector3Stamped = get(topics.VECTOR3_STAMPED)
        self._TransformStamped = get(topics.TRANSFORM_STAMPED)
        self._String = get(topics.STRING)
        self._Clock = get(topics.CLOCK)

    # ------------------------------------------------------------------------------ contents → message

    def time(self, t: float) -> Any:
        sec, nanosec = divmod(to_nanoseconds(t), NS_PER_S)
        return self._Time(sec=sec, nanosec=nanosec)

    def header(self, t: float, frame_id: str) -> Any:
        return self._Header(stamp=self.time(t), frame_id=frame_id)

    def _point(self, p: Vec3) -> Any:
        return self._Point(x=p[0], y=p[1], z=p[2])

    def _vector(self, v: Vec3) -> Any:
        return self._Vector3(x=v[0], y=v[1], z=v[2])

    def _quaternion(self, q: Quat) -> Any:
        return self._Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])

    def _pose(self, p: Vec3, q: Quat) -> Any:
        return self._Pose(position=self._point(p), orientation=self._quaternion(q))

    def nav_odometry(self, c: OdometryContent, frame_id: str, child_frame_id: str) -> Any:
        return self._Odometry(
            header=self.header(c.stamp, frame_id),
            child_frame_id=child_frame_id,
            pose=self._PoseWithCovariance(pose=self._pose(c.position, c.orientation),
                                          covariance=np.array(c.pose_covariance)),
            twist=self._TwistWithCovariance(
                twist=self._Twist(linear=self._vector(c.linear), angular=self._vector(c.angular)),
                covariance=np.array(c.twist_covariance)),
        )

    def pose_stamped(self, c: PoseContent, frame_id: str) -> Any:
        return self._PoseStamped(header=self.header(c.stamp, frame_id), pose=self._pose(c.position, c.orientation))

    def twist_stamped(self, c: TwistContent, frame_id: str) -> Any:
        return self._TwistStamped(header=self.header(c.stamp, frame_id),
                                  twist=self._Twist(linear=self._vector(c.linear), angular=self._vector(c.angular)))

    def point_stamped(self, c: PointContent, frame_id: str) -> Any:
        return self._PointStamped(header=self.header(c.stamp, frame_id), point=self._point(c.point))

    def vector3_stamped(self, c: PointContent, frame_id: str) -> Any:
        return self._Vector3Stamped(header=self.header(c.stamp, frame_id), vector=self._vector(c.point))

    def transform_stamped(self, c: TransformContent, frame_id: str, child_frame_id: str) -> Any:
        return self._TransformStamped(
            header=self.header(c.stamp, frame_id), child_frame_id=child_frame_id,
            transform=self._Transform(translation=self._vector(c.translation), rotation=self._quaternion(c.rotation)))

    def pose_array(self, t: float, points: Any, frame_id: str) -> Any:
        """geometry_msgs/PoseArray of (k, 3) points (identity orientations)."""
        rows = np.asarray(points, dtype=float).reshape(-1, 3).tolist()
        return self._PoseArray(header=self.header(t, frame_id), poses=[self._pose(tuple(row), IDENTITY)
                                                                        for row in rows])

    def string(self, text: str) -> Any:
        return self._String(data=text)

    def clock(self, t: float) -> Any:
        return self._Clock(clock=self.time(t))

    # ------------------------------------------------------------------------------ core → message

    def odometry(self, odometry: Odometry, frame_id: str, child_frame_id: str) -> Any:
        """nav_msgs/Odometry of own odometry (twist in the body frame)."""
        return self.nav_odometry(odometry_content(odometry), frame_id, child_frame_id)

    def scan(self, scan: SensorScan, frame_id: str) -> tuple[Any | None, Any | None, Any]:
        """(target_ground or None, intruder or None, friendlies) messages of one scan."""
        ground = None if scan.target_ground is None else self.point_stamped(
            PointContent(scan.stamp, as_vec3(scan.target_ground)), frame_id)
        intruder = None if scan.intruder is None else self.point_stamped(
            PointContent(scan.stamp, as_vec3(scan.intruder)), frame_id)
        return ground, intruder, self.pose_array(scan.stamp, scan.friendlies, frame_id)

    def command(self, command: Command, frame_id: str) -> tuple[Any, Any]:
        """(cmd/position PoseStamped, cmd/velocity TwistStamped)."""
        position, velocity = command_contents(command)
        return self.pose_stamped(position, frame_id), self.twist_stamped(velocity, frame_id)

    def estimate(self, estimate: TargetEstimate, frame_id: str, child_frame_id: str) -> Any:
        """nav_msgs/Odometry of a target filter's state and covariance (mapping in the module doc)."""
        return self.nav_odometry(estimate_content(estimate), frame_id, child_frame_id)

    def gaps(self, t: float, gaps: tuple[float, float] | None, n_neighbours: int, frame_id: str) -> Any:
        """geometry_msgs/Vector3Stamped (d_ahead, d_behind, neighbours); NaN gaps when there are none."""
        return self.vector3_stamped(gaps_content(t, gaps, n_neighbours), frame_id)

    def phase(self, phase: Phase) -> Any:
        return self._String(data=phase.value)

    def transition(self, transition: Transition) -> Any:
        return self._String(data=transition_text(transition))


# ---------------------------------------------------------------------------------------------- message → core
# Reading needs no factory: messages of either library are read by attribute.

def stamp_of(message: Any) -> float:
    """The header stamp (s) of a stamped message."""
    stamp = message.header.stamp
    return from_nanoseconds(int(stamp.sec) * NS_PER_S + int(stamp.nanosec))


def _xyz(v: Any) -> FloatArray:
    return np.array((float(v.x), float(v.y), float(v.z)))


def to_odometry(message: Any) -> WireOdometry:
    """Core odometry of a nav_msgs/Odometry (twist read in the body frame; :func:`odometry_from_wire`).
    ValueError for a zero or non-finite orientation."""
    q = message.pose.pose.orientation
    v = message.twist.twist.linear
    return odometry_from_wire(stamp_of(message), _xyz(message.pose.pose.position),
                              (float(q.x), float(q.y), float(q.z), float(q.w)), (float(v.x), float(v.y), float(v.z)))


def to_scan(stamp: float, target_ground: Any | None, intruder: Any | None, friendlies: Any | None) -> SensorScan:
    """Core :class:`SensorScan` of one scan's messages (PointStamped, PointStamped, PoseArray; any None)."""
    points = NO_FRIENDLIES
    if friendlies is not None and len(friendlies.poses):
        points = np.array([(p.position.x, p.position.y, p.position.z) for p in friendlies.poses], dtype=float)
    return SensorScan(stamp=stamp, target_ground=None if target_ground is None else _xyz(target_ground.point),
                      intruder=None if intruder is None else _xyz(intruder.point), friendlies=points)


def to_command(position: Any, velocity: Any) -> Command:
    """Core :class:`Command` of (cmd/position, cmd/velocity); the stamp is the waypoint's. The yaw
    set-point is the orientation's yaw; None for an all-zero (or non-finite) orientation."""
    q = position.pose.orientation
    x, y, z, w = float(q.x), float(q.y), float(q.z), float(q.w)
    norm = x * x + y * y + z * z + w * w
    yaw = float(yaw_from_quaternion(x, y, z, w)) if math.isfinite(norm) and norm > 0.0 else None
    return Command(stamp=stamp_of(position), position=_xyz(position.pose.position),
                   velocity=_xyz(velocity.twist.linear), yaw=yaw)


def to_estimate(message: Any) -> TargetEstimate:
    """Core :class:`TargetEstimate` of an estimate nav_msgs/Odometry (covariance per the module doc)."""
    q = message.pose.pose.orientation
    heading = float(yaw_from_quaternion(float(q.x), float(q.y), float(q.z), float(q.w)))
    return TargetEstimate(
        stamp=stamp_of(message),
        position=_xyz(message.pose.pose.position),
        heading=heading,
        yaw_rate=float(message.twist.twist.angular.z),
        speed=float(message.twist.twist.linear.x),
        covariance=error_covariance(message.pose.covariance, message.twist.covariance, heading),
    )


def to_gaps(message: Any) -> tuple[tuple[float, float] | None, int]:
    """((d_ahead, d_behind) or None, neighbours) of an estimate/phase_gaps message."""
    v = message.vector
    ahead, behind = float(v.x), float(v.y)
    gaps = None if math.isnan(ahead) or math.isnan(behind) else (ahead, behind)
    return gaps, int(v.z)


def to_phase(message: Any) -> Phase:
    """The :class:`Phase` of a mission/phase message (ValueError for an unknown name)."""
    return Phase(message.data)


def to_transition(message: Any) -> Transition:
    """The :class:`Transition` of a mission/transition JSON message (ValueError if malformed)."""
    try:
        document = json.loads(message.data)
        return Transition(float(document["t"]), Phase(document["from"]), Phase(document["to"]),
                          str(document["cause"]))
    except (KeyError, TypeError, json.JSONDecodeError) as error:
        raise ValueError(f"malformed transition {message.data!r}: {error}") from None
