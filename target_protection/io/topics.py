"""The ROS 2 topics of the system (SPEC §8): one table, read by the bag layer and by the nodes.

Defender topics are relative to the Defender's namespace ``/<ns>`` (``odom`` is ``/d1/odom`` for
Defender ``d1``); emulator ground truth lives under ``/truth`` (outside every Defender namespace) and
is for recording and metrics only. Frame ids follow tf2 (no leading slash): ``<ns>/odom`` is the
Defender's own odometry frame, ``<ns>/base_link`` its body, ``world`` the emulator's frame.

====================================  ==============================  =====  ===========  ============================
topic                                 type                            dir    QoS          frame → child
====================================  ==============================  =====  ===========  ============================
``odom``                              nav_msgs/Odometry               in     sensor data  <ns>/odom → <ns>/base_link
``sensing/target_ground``             geometry_msgs/PointStamped      in     sensor data  <ns>/base_link
``sensing/intruder``                  geometry_msgs/PointStamped      in     sensor data  <ns>/base_link (when sensed)
``sensing/friendlies``                geometry_msgs/PoseArray         in     sensor data  <ns>/base_link (every scan)
``cmd/position``                      geometry_msgs/PoseStamped       out    reliable     <ns>/odom
``cmd/velocity``                      geometry_msgs/TwistStamped      out    reliable     <ns>/odom
``estimate/target_ground``            nav_msgs/Odometry               out    reliable     <ns>/odom → <ns>/target_ground
``estimate/intruder``                 nav_msgs/Odometry               out    reliable     <ns>/odom → <ns>/intruder
``estimate/phase_gaps``               geometry_msgs/Vector3Stamped    out    reliable     <ns>/odom
``mission/phase``                     std_msgs/String                 out    latched      —
``mission/transition``                std_msgs/String (JSON)          out    reliable     —
``/truth/target_ground``              nav_msgs/Odometry               truth  reliable     world → target_ground
``/truth/intruder``                   nav_msgs/Odometry               truth  reliable     world → intruder (present)
``/truth/<ns>/pose``                  geometry_msgs/PoseStamped       truth  reliable     world
``/truth/<ns>/odom_from_world``       geometry_msgs/TransformStamped  truth  reliable     <ns>/odom → world
``/truth/events``                     std_msgs/String (JSON)          truth  reliable     —
``/clock``                            rosgraph_msgs/Clock             truth  clock        —
====================================  ==============================  =====  ===========  ============================

The message contents (which field carries what) are documented in :mod:`target_protection.io.messages`.
QoS kinds: *sensor data* = best effort, volatile, keep last 5 (rclpy's ``qos_profile_sensor_data``);
*reliable* = reliable, volatile, keep last 10; *latched* = reliable, transient local, keep last 1;
*clock* = best effort, volatile, keep last 1 (ROS's ``ClockQoS``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from enum import Enum
from typing import Any


class Direction(str, Enum):
    """Who publishes a topic: the Defender's inputs, its outputs, or the emulator's ground truth."""

    IN = "in"
    OUT = "out"
    TRUTH = "truth"


class QosKind(str, Enum):
    """The QoS profile a topic is offered with (see the module docstring)."""

    SENSOR_DATA = "sensor_data"
    RELIABLE = "reliable"
    LATCHED = "latched"
    CLOCK = "clock"


@dataclass(frozen=True)
class QosProfile:
    """ROS-free QoS settings; names are rclpy's policy members, lower case."""

    reliability: str  # "reliable" | "best_effort"
    durability: str  # "volatile" | "transient_local"
    depth: int  # keep-last history depth
    history: str = "keep_last"


QOS_PROFILES: dict[QosKind, QosProfile] = {
    QosKind.SENSOR_DATA: QosProfile("best_effort", "volatile", 5),
    QosKind.RELIABLE: QosProfile("reliable", "volatile", 10),
    QosKind.LATCHED: QosProfile("reliable", "transient_local", 1),
    QosKind.CLOCK: QosProfile("best_effort", "volatile", 1),
}


@dataclass(frozen=True)
class Topic:
    """One row of the table. ``name`` is relative (Defender topics) or an absolute template with
    ``{ns}`` for the Defender (truth topics); ``frame_id``/``child_frame_id`` are templates with
    ``{ns}`` (empty: the message has no such field)."""

    name: str
    type_name: str
    direction: Direction
    qos: QosKind
    frame_id: str = ""
    child_frame_id: str = ""

    @property
    def per_defender(self) -> bool:
        """True for a Defender topic or a per-Defender truth topic."""
        return self.direction is not Direction.TRUTH or "{ns}" in self.name


ODOMETRY = "nav_msgs/msg/Odometry"
POINT_STAMPED = "geometry_msgs/msg/PointStamped"
POSE_ARRAY = "geometry_msgs/msg/PoseArray"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
VECTOR3_STAMPED = "geometry_msgs/msg/Vector3Stamped"
TRANSFORM_STAMPED = "geometry_msgs/msg/TransformStamped"
STRING = "std_msgs/msg/String"
CLOCK = "rosgraph_msgs/msg/Clock"

_IN, _OUT, _TRUTH = Direction.IN, Direction.OUT, Direction.TRUTH
_SENSOR, _RELIABLE, _LATCHED = QosKind.SENSOR_DATA, QosKind.RELIABLE, QosKind.LATCHED

ODOM = Topic("odom", ODOMETRY, _IN, _SENSOR, "{ns}/odom", "{ns}/base_link")
SENSING_TARGET_GROUND = Topic("sensing/target_ground", POINT_STAMPED, _IN, _SENSOR, "{ns}/base_link")
SENSING_INTRUDER = Topic("sensing/intruder", POINT_STAMPED, _IN, _SENSOR, "{ns}/base_link")
SENSING_FRIENDLIES = Topic("sensing/friendlies", POSE_ARRAY, _IN, _SENSOR, "{ns}/base_link")
CMD_POSITION = Topic("cmd/position", POSE_STAMPED, _OUT, _RELIABLE, "{ns}/odom")
CMD_VELOCITY = Topic("cmd/velocity", TWIST_STAMPED, _OUT, _RELIABLE, "{ns}/odom")
ESTIMATE_TARGET_GROUND = Topic("estimate/target_ground", ODOMETRY, _OUT, _RELIABLE, "{ns}/odom", "{ns}/target_ground")
ESTIMATE_INTRUDER = Topic("estimate/intruder", ODOMETRY, _OUT, _RELIABLE, "{ns}/odom", "{ns}/intruder")
ESTIMATE_PHASE_GAPS = Topic("estimate/phase_gaps", VECTOR3_STAMPED, _OUT, _RELIABLE, "{ns}/odom")
MISSION_PHASE = Topic("mission/phase", STRING, _OUT, _LATCHED)
MISSION_TRANSITION = Topic("mission/transition", STRING, _OUT, _RELIABLE)

TRUTH_TARGET_GROUND = Topic("/truth/target_ground", ODOMETRY, _TRUTH, _RELIABLE, "world", "target_ground")
TRUTH_INTRUDER = Topic("/truth/intruder", ODOMETRY, _TRUTH, _RELIABLE, "world", "intruder")
TRUTH_POSE = Topic("/truth/{ns}/pose", POSE_STAMPED, _TRUTH, _RELIABLE, "world")
TRUTH_ODOM_FROM_WORLD = Topic("/truth/{ns}/odom_from_world", TRANSFORM_STAMPED, _TRUTH, _RELIABLE, "{ns}/odom",
                              "world")
TRUTH_EVENTS = Topic("/truth/events", STRING, _TRUTH, _RELIABLE)
CLOCK_TOPIC = Topic("/clock", CLOCK, _TRUTH, QosKind.CLOCK)

DEFENDER_TOPICS: tuple[Topic, ...] = (
    ODOM, SENSING_TARGET_GROUND, SENSING_INTRUDER, SENSING_FRIENDLIES, CMD_POSITION, CMD_VELOCITY,
    ESTIMATE_TARGET_GROUND, ESTIMATE_INTRUDER, ESTIMATE_PHASE_GAPS, MISSION_PHASE, MISSION_TRANSITION,
)
"""Every topic a Defender node publishes or subscribes to, relative to its namespace."""

TRUTH_TOPICS: tuple[Topic, ...] = (
    TRUTH_TARGET_GROUND, TRUTH_INTRUDER, TRUTH_POSE, TRUTH_ODOM_FROM_WORLD, TRUTH_EVENTS, CLOCK_TOPIC,
)
"""The emulator's topics (absolute names; ``{ns}`` stands for a Defender)."""

_SEGMENT = re.compile(r"[A-Za-z][A-Za-z0-9_]*")
_RESERVED = {"truth", "clock"}


def check_namespace(ns: str) -> str:
    """``ns`` if it is a valid Defender namespace (one or more ROS name tokens joined by ``/``, no
    leading slash, not under ``truth``); ValueError otherwise."""
    parts = ns.split("/") if isinstance(ns, str) else [""]
    if not all(_SEGMENT.fullmatch(part) for part in parts) or parts[0] in _RESERVED:
        raise ValueError(f"invalid Defender namespace {ns!r}: ROS name tokens joined by '/', not 'truth' or 'clock'")
    return ns


def topic_name(topic: Topic, ns: str = "") -> str:
    """The absolute topic name of ``topic`` for Defender namespace ``ns`` (ignored for global topics)."""
    if topic.direction is Direction.TRUTH:
        return topic.name.format(ns=ns) if topic.per_defender else topic.name
    return f"/{ns}/{topic.name}"


def frame(template: str, ns: str = "") -> str:
    """A frame id template filled for namespace ``ns``."""
    return template.format(ns=ns)


def bag_topics(defenders: list[str] | tuple[str, ...]) -> list[tuple[str, Topic, str]]:
    """(absolute name, topic, namespace or "") of everything a headless run records for these Defenders."""
    rows: list[tuple[str, Topic, str]] = []
    for ns in defenders:
        rows += [(topic_name(topic, ns), topic, ns) for topic in DEFENDER_TOPICS]
    for topic in TRUTH_TOPICS:
        if topic.per_defender:
            rows += [(topic_name(topic, ns), topic, ns) for ns in defenders]
        else:
            rows.append((topic_name(topic), topic, ""))
    return rows


def classify(name: str) -> tuple[str, Topic] | None:
    """(Defender namespace, topic) of an absolute topic name of the table, ``("", topic)`` for a
    global truth topic, None for a topic that is not ours."""
    for topic in TRUTH_TOPICS:
        if not topic.per_defender:
            if name == topic.name:
                return "", topic
            continue
        prefix, suffix = topic.name.split("{ns}")
        if name.startswith(prefix) and name.endswith(suffix) and len(name) > len(prefix) + len(suffix):
            ns = name[len(prefix):len(name) - len(suffix)]
            if _valid(ns):
                return ns, topic
    for topic in DEFENDER_TOPICS:
        suffix = "/" + topic.name
        if name.startswith("/") and name.endswith(suffix):
            ns = name[1:len(name) - len(suffix)]
            if _valid(ns):
                return ns, topic
    return None


def _valid(ns: str) -> bool:
    try:
        check_namespace(ns)
    except ValueError:
        return False
    return True


def rclpy_qos(kind: QosKind) -> Any:
    """The ``rclpy.qos.QoSProfile`` of a QoS kind (imports rclpy: for the nodes, not the core)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    profile = QOS_PROFILES[kind]
    return QoSProfile(  # type: ignore[no-untyped-call]
        history=HistoryPolicy[profile.history.upper()],
        depth=profile.depth,
        reliability=ReliabilityPolicy[profile.reliability.upper()],
        durability=DurabilityPolicy[profile.durability.upper()],
    )
