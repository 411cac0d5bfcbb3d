"""rosbag2/MCAP recording and reading (target_protection.io): topics, message conversions, bags.

Ground truth: the headless runner's own RunLog (read_log and the offline replay must reproduce it),
rosbags' CDR serializer and rclpy's C typesupport (our struct-packed bytes must decode to the same
message), numpy reference formulas for the covariance mapping, and byte-level damage to real bags.
"""

from __future__ import annotations

import itertools
import json
import math
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from target_protection.analysis.runlog import ABSENT, PHASE_CODE, RunLog
from target_protection.core.brain import DefenderBrain
from target_protection.core.types import Command, Odometry, Phase, SensorScan, TargetEstimate, Transition
from target_protection.io import messages as msgs
from target_protection.io import topics as tp
from target_protection.io.bag import (
    BagError,
    BagRecorder,
    RunRecorder,
    _columns,
    _Packer,
    _Writer,
    read_inputs,
    read_log,
    record_run,
    replay_offline,
)
from target_protection.sim.runner import RunResult
from target_protection.sim.scenario import load_scenario
from target_protection.sim.world import World

SHORT = {"duration_s": 45.0, "intruder.attack_start_s": 8.0}  # the whole mission, shortened
TINY = {"duration_s": 3.0, "intruder.attack_start_s": 1.0}
TYPESTORE = msgs.jazzy_typestore()


def _wrap(a: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.asarray((a + np.pi) % (2.0 * np.pi) - np.pi)


def _mcap(bag: Path) -> Path:
    (path,) = bag.glob("*.mcap")
    return path


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[RunResult, Path]:
    scenario = load_scenario("paper", SHORT)
    path = tmp_path_factory.mktemp("bags") / "short"
    return record_run(path, scenario, 3), path


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("bags") / "tiny"
    record_run(path, load_scenario("paper", TINY), 1)
    return path


# ---------------------------------------------------------------------------------------------- topics

def test_topic_table_classifies_every_recorded_name() -> None:
    names = ["d1", "d2", "swarm/d10"]
    rows = tp.bag_topics(names)
    assert len({name for name, _, _ in rows}) == len(rows) == len(names) * (11 + 2) + 4
    for name, topic, ns in rows:
        assert tp.classify(name) == (ns, topic)
    assert tp.classify("/d1/unknown") is None
    assert tp.classify("/truth/d1/odom") is None
    assert tp.classify("/rosout") is None
    for bad in ("", "/d1", "1d", "truth", "d1/", "d-1"):
        with pytest.raises(ValueError, match="namespace"):
            tp.check_namespace(bad)


def test_qos_profiles_follow_the_spec() -> None:
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    sensor = tp.rclpy_qos(tp.QosKind.SENSOR_DATA)
    assert (sensor.reliability, sensor.durability, sensor.depth) == (
        ReliabilityPolicy.BEST_EFFORT, DurabilityPolicy.VOLATILE, 5)
    latched = tp.rclpy_qos(tp.QosKind.LATCHED)
    assert (latched.reliability, latched.durability, latched.depth) == (
        ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL, 1)
    assert tp.ODOM.qos is tp.QosKind.SENSOR_DATA and tp.MISSION_PHASE.qos is tp.QosKind.LATCHED
    assert tp.ESTIMATE_TARGET_GROUND.qos is tp.CMD_POSITION.qos is tp.QosKind.RELIABLE


# ---------------------------------------------------------------------------------------------- messages

FACTORIES = [pytest.param(msgs.RosbagsTypes(), id="rosbags"), pytest.param(msgs.RclpyTypes(), id="rclpy")]


def test_stamps_round_trip_exactly_at_100_hz() -> None:
    factory = msgs.Messages(msgs.RosbagsTypes())
    for k in range(0, 2_000_000, 997):
        t = k / 100
        assert msgs.from_nanoseconds(msgs.to_nanoseconds(t)) == t
        header = factory.header(t, "f")
        assert msgs.stamp_of(type("M", (), {"header": header})) == t
    with pytest.raises(ValueError):
        msgs.to_nanoseconds(math.nan)


def test_quaternions_match_scipy_and_keep_the_identity_exact() -> None:
    rng = np.random.default_rng(7)
    for R in Rotation.random(200, random_state=11).as_matrix():
        q = msgs.quaternion_from_rotation(R)
        reference = Rotation.from_matrix(R).as_quat()  # x, y, z, w
        assert np.allclose(np.abs(np.dot(q, reference)), 1.0, atol=1e-12)
        assert q[3] >= 0.0
        assert np.allclose(msgs.rotation_from_quaternion(*q), R, atol=1e-12)
        scale = rng.uniform(0.5, 2.0)  # reading normalises
        assert np.allclose(msgs.rotation_from_quaternion(*(scale * np.array(q))), R, atol=1e-12)
    assert np.array_equal(msgs.rotation_from_quaternion(*msgs.quaternion_from_rotation(np.eye(3))), np.eye(3))
    yaws = rng.uniform(-np.pi, np.pi, 50)
    assert np.allclose(msgs.yaw_from_quaternion(*np.array([msgs.yaw_quaternion(y) for y in yaws]).T), yaws,
                       atol=1e-12)
    with pytest.raises(ValueError):
        msgs.rotation_from_quaternion(0.0, 0.0, 0.0, 0.0)


def _random_covariance(rng: np.random.Generator) -> NDArray[np.float64]:
    A = rng.normal(size=(6, 6))
    return A @ A.T + 0.1 * np.eye(6)


def test_covariance_mapping_matches_a_numpy_reference() -> None:
    rng = np.random.default_rng(3)
    source, target = [0, 1, 5, 2], [0, 1, 2, 5]  # (ξx, ξy, ξz, ξθ) → (x, y, z, yaw)
    for _ in range(20):
        P, heading = _random_covariance(rng), rng.uniform(-4, 4)
        c, s = math.cos(heading), math.sin(heading)
        G = np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
        pose_ref = np.zeros((6, 6))
        pose_ref[np.ix_(target, target)] = G @ P[np.ix_(source, source)] @ G.T
        twist_ref = np.zeros((6, 6))
        twist_ref[np.ix_([0, 5], [0, 5])] = P[np.ix_([4, 3], [4, 3])]
        pose, twist = msgs.estimate_covariances(P, heading)
        assert np.allclose(np.reshape(pose, (6, 6)), pose_ref, atol=1e-12)
        assert np.allclose(np.reshape(twist, (6, 6)), twist_ref, atol=1e-15)
        assert np.all(np.linalg.eigvalsh(np.reshape(pose, (6, 6))) > -1e-12)  # still a covariance
        back = msgs.error_covariance(pose, twist, heading)
        kept = P.copy()
        kept[np.ix_([0, 1, 2, 5], [3, 4])] = 0.0  # pose–twist cross terms have no slot
        kept[np.ix_([3, 4], [0, 1, 2, 5])] = 0.0
        assert np.allclose(back, kept, atol=1e-12)


@pytest.mark.parametrize("types", FACTORIES)
def test_core_to_message_to_core(types: msgs.MessageTypes) -> None:
    factory = msgs.Messages(types)
    rng = np.random.default_rng(5)
    for R in [np.eye(3), *Rotation.random(5, random_state=2).as_matrix()]:
        odometry = Odometry(12.34, rng.normal(size=3), R, rng.normal(size=3))
        back = msgs.to_odometry(factory.odometry(odometry, "d1/odom", "d1/base_link"))
        assert back.stamp == odometry.stamp and np.array_equal(back.position, odometry.position)
        assert np.allclose(back.rotation, R, atol=1e-12) and np.allclose(back.velocity, odometry.velocity, atol=1e-12)
    exact = Odometry(0.01, rng.normal(size=3), np.eye(3), rng.normal(size=3))
    back = msgs.to_odometry(factory.odometry(exact, "o", "b"))  # the simulator's odometry survives bit for bit
    assert np.array_equal(back.rotation, exact.rotation) and np.array_equal(back.velocity, exact.velocity)

    for intruder, friends in ((rng.normal(size=3), rng.normal(size=(2, 3))), (None, np.zeros((0, 3)))):
        scan = SensorScan(3.2, rng.normal(size=3), intruder, friends)
        parts = factory.scan(scan, "d1/base_link")
        assert (parts[1] is None) == (intruder is None)
        back_scan = msgs.to_scan(msgs.stamp_of(parts[2]), *parts)
        assert back_scan.stamp == 3.2 and back_scan.target_ground is not None and scan.target_ground is not None
        assert np.array_equal(back_scan.target_ground, scan.target_ground)
        assert back_scan.friendlies.shape == friends.shape and np.array_equal(back_scan.friendlies, friends)
        if intruder is None:
            assert back_scan.intruder is None
        else:
            assert back_scan.intruder is not None and np.array_equal(back_scan.intruder, intruder)

    command = Command(7.77, rng.normal(size=3), rng.normal(size=3))
    back_command = msgs.to_command(*factory.command(command, "d1/odom"))
    assert back_command.stamp == command.stamp
    assert np.array_equal(back_command.position, command.position)
    assert np.array_equal(back_command.velocity, command.velocity)

    P = _random_covariance(rng)
    estimate = TargetEstimate(4.5, rng.normal(size=3), 2.9, -0.3, 0.25, P)
    back_estimate = msgs.to_estimate(factory.estimate(estimate, "d1/odom", "d1/target_ground"))
    assert np.array_equal(back_estimate.position, estimate.position)
    assert abs(_wrap(np.array(back_estimate.heading - estimate.heading))) < 1e-12
    assert (back_estimate.yaw_rate, back_estimate.speed) == (estimate.yaw_rate, estimate.speed)
    assert np.allclose(back_estimate.covariance[:3, :3], P[:3, :3], atol=1e-12)
    assert back_estimate.covariance[3, 4] == P[3, 4] and back_estimate.covariance[0, 3] == 0.0

    for gaps, n in (((2.0, 4.28), 2), (None, 0)):
        assert msgs.to_gaps(factory.gaps(1.0, gaps, n, "d1/odom")) == (gaps, n)
    transition = Transition(21.66, Phase.PHASE1, Phase.TRANSITION, "attack:intruder_detected")
    assert msgs.to_transition(factory.transition(transition)) == transition
    assert msgs.to_phase(factory.phase(Phase.PHASE2)) is Phase.PHASE2
    with pytest.raises(ValueError):
        msgs.to_transition(factory.string("{}"))


def _contents(rng: np.random.Generator) -> list[tuple[str, msgs.Content]]:
    t = float(rng.integers(0, 10**6)) / 100
    estimate = TargetEstimate(t, rng.normal(size=3), rng.uniform(-3, 3), 0.1, 0.2, _random_covariance(rng))
    odometry = Odometry(t, rng.normal(size=3), Rotation.random(random_state=int(rng.integers(99))).as_matrix(),
                        rng.normal(size=3))
    pose, twist = msgs.command_contents(Command(t, rng.normal(size=3), rng.normal(size=3)))
    return [
        (tp.ODOMETRY, msgs.odometry_content(odometry)),
        (tp.ODOMETRY, msgs.estimate_content(estimate)),
        (tp.ODOMETRY, msgs.moving_point_content(t, rng.normal(size=3), rng.normal(size=3))),
        (tp.POSE_STAMPED, pose),
        (tp.TWIST_STAMPED, twist),
        (tp.POINT_STAMPED, msgs.PointContent(t, msgs.as_vec3(rng.normal(size=3)))),
        (tp.VECTOR3_STAMPED, msgs.gaps_content(t, (rng.uniform(0, 6), rng.uniform(0, 6)), 2)),
        (tp.TRANSFORM_STAMPED, msgs.transform_content(t, rng.normal(size=4))),
        (tp.CLOCK, msgs.ClockContent(t)),
    ]


def _materialize(factory: msgs.Messages, type_name: str, content: msgs.Content, frame: str) -> object:
    builders = {tp.ODOMETRY: lambda: factory.nav_odometry(content, frame, frame + "/child"),  # type: ignore[arg-type]
                tp.POSE_STAMPED: lambda: factory.pose_stamped(content, frame),  # type: ignore[arg-type]
                tp.TWIST_STAMPED: lambda: factory.twist_stamped(content, frame),  # type: ignore[arg-type]
                tp.POINT_STAMPED: lambda: factory.point_stamped(content, frame),  # type: ignore[arg-type]
                tp.VECTOR3_STAMPED: lambda: factory.vector3_stamped(content, frame),  # type: ignore[arg-type]
                tp.TRANSFORM_STAMPED: lambda: factory.transform_stamped(content, frame, "world"),  # type: ignore[arg-type]
                tp.CLOCK: lambda: factory.clock(content.stamp)}
    return builders[type_name]()


def test_struct_packing_is_rosbags_cdr_and_decodes_in_rclpy() -> None:
    """The recorder's fast path: bytes equal rosbags' serializer, and rclpy's C typesupport reads them
    back to the same message as one built with rclpy's classes (the bytes ``ros2 bag play`` sends)."""
    from rclpy.serialization import deserialize_message

    rosbags, rclpy_factory = msgs.Messages(msgs.RosbagsTypes()), msgs.Messages(msgs.RclpyTypes())
    rng = np.random.default_rng(9)
    for frame in ("d1/odom", "swarm/d12/base_link"):  # two frame-id lengths: two paddings
        samples = [_contents(rng) for _ in range(4)]
        for index, (type_name, first) in enumerate(samples[0]):
            reference = bytes(TYPESTORE.serialize_cdr(_materialize(rosbags, type_name, first, frame), type_name))
            packer = _Packer(TYPESTORE, type_name, reference)
            for sample in samples:
                content = sample[index][1]
                packed = packer.pack(content)
                assert packed == bytes(TYPESTORE.serialize_cdr(_materialize(rosbags, type_name, content, frame),
                                                               type_name))
                expected = _materialize(rclpy_factory, type_name, content, frame)
                assert deserialize_message(packed, type(expected)) == expected
    no_gaps = msgs.gaps_content(1.0, None, 0)  # NaN gaps: same bytes as rosbags' (NaN != NaN for objects)
    reference = bytes(TYPESTORE.serialize_cdr(rosbags.gaps(1.0, None, 0, "d1/odom"), tp.VECTOR3_STAMPED))
    assert _Packer(TYPESTORE, tp.VECTOR3_STAMPED, reference).pack(no_gaps) == reference


def test_columns_decode_what_rosbags_decodes() -> None:
    rosbags = msgs.Messages(msgs.RosbagsTypes())
    rng = np.random.default_rng(4)
    raws, objects = [], []
    for k in range(30):  # frame ids of varying length: several layouts in one topic
        estimate = TargetEstimate(k / 100, rng.normal(size=3), rng.uniform(-3, 3), rng.normal(), rng.uniform(0, 1),
                                  _random_covariance(rng))
        message = rosbags.estimate(estimate, "d" * (1 + k % 5) + "/odom", "t")
        objects.append(message)
        raws.append(bytes(TYPESTORE.serialize_cdr(message, tp.ODOMETRY)))
    columns = _columns(TYPESTORE, tp.ODOMETRY, raws)
    assert np.array_equal(columns["pose.pose.position.y"], [m.pose.pose.position.y for m in objects])
    assert np.array_equal(columns["header.stamp.nanosec"], [m.header.stamp.nanosec for m in objects])
    assert np.array_equal(columns["pose.covariance"], np.array([m.pose.covariance for m in objects]))
    assert np.array_equal(columns["twist.twist.angular.z"], [m.twist.twist.angular.z for m in objects])


# ---------------------------------------------------------------------------------------------- writing

def test_fast_writer_writes_the_stock_writers_bytes(tmp_path: Path) -> None:
    from rosbags.rosbag2 import Writer
    from rosbags.rosbag2.enums import CompressionFormat, CompressionMode, StoragePlugin

    rng = np.random.default_rng(1)
    payloads = [bytes(rng.integers(0, 256, int(rng.integers(4, 3000)), dtype=np.uint8)) for _ in range(1500)]
    stamps = (1000 * np.arange(1500) + rng.integers(0, 5000, 1500)).tolist()  # not in order
    cuts = sorted(set(rng.integers(0, 1500, 40).tolist()) | {0, 1500})  # batches of all sizes
    outputs = []
    for name, cls in (("stock", Writer), ("fast", _Writer)):
        bag = tmp_path / name / "bag"
        writer = cls(bag, version=9, storage_plugin=StoragePlugin.MCAP)
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        with writer:
            connections = [writer.add_connection(f"/t{i}", tp.STRING, typestore=TYPESTORE) for i in range(3)]
            messages = [(connections[k % 3], stamps[k], payload) for k, payload in enumerate(payloads)]
            for start, stop in itertools.pairwise(cuts):
                if isinstance(writer, _Writer):
                    writer.write_many(messages[start:stop])
                else:
                    for message in messages[start:stop]:
                        writer.write(*message)
        outputs.append((_mcap(bag).read_bytes(), (bag / "metadata.yaml").read_text()))
    assert outputs[0] == outputs[1]


def test_recorder_refuses_bad_use_and_closes_on_error(tmp_path: Path) -> None:
    path = tmp_path / "bag"
    with pytest.raises(RuntimeError, match="crash"), BagRecorder(path, ["d1"], "unit", 5) as bag:
        bag.write_content("/clock", msgs.ClockContent(0.5), 500_000_000)
        with pytest.raises(BagError, match="not a topic"):
            bag.write_content("/d9/odom", msgs.ClockContent(0.5), 0)
        with pytest.raises(BagError, match="takes a OdometryContent"):
            bag.write_content("/d1/odom", msgs.ClockContent(0.5), 0)
        with pytest.raises(BagError, match="CDR"):
            bag.write_raw("/clock", b"\x07\x07\x00\x00", 0)
        raise RuntimeError("crash")
    with pytest.raises(BagError, match="closed"):
        bag.write_content("/clock", msgs.ClockContent(0.6), 600_000_000)
    metadata = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert metadata["message_count"] == 1  # the partial bag was closed properly
    assert read_inputs(path) == {"d1": []}
    with pytest.raises(BagError, match="exists"):
        BagRecorder(path, ["d1"], "unit", 5)
    with pytest.raises(BagError, match="namespace"):
        BagRecorder(tmp_path / "other", ["truth"], "unit", 5)


def test_recorder_records_commands_and_scans_as_delivered(tmp_path: Path) -> None:
    """A hand-driven headless loop (the runner's order) that hands the commands to the hook."""
    scenario = load_scenario("paper", TINY)
    world = World(scenario, 2)
    brains = {name: DefenderBrain(scenario.defender) for name in world.defender_names}
    sent: dict[str, list[Command]] = {name: [] for name in brains}
    delivered: dict[str, list[SensorScan]] = {name: [] for name in brains}
    with BagRecorder(tmp_path / "bag", world.defender_names, scenario.name, 2) as bag:
        hook = RunRecorder(bag)
        for _ in range(150):
            commands = {}
            for name in world.active_defenders():
                brains[name].on_odometry(world.odometry(name))
                for scan in world.scans(name):
                    brains[name].on_scan(scan)
                    delivered[name].append(scan)
                command = brains[name].step(world.t)
                if command is not None:
                    commands[name] = command
                    sent[name].append(command)
            hook(world, brains, commands)
            world.step(commands)
        hook.finish()
    from rosbags.rosbag2 import Reader

    with Reader(tmp_path / "bag") as reader:
        for name in brains:
            pairs = {}
            for topic in ("cmd/position", "cmd/velocity"):
                connections = [c for c in reader.connections if c.topic == f"/{name}/{topic}"]
                pairs[topic] = [TYPESTORE.deserialize_cdr(raw, c.msgtype)
                                for c, _, raw in reader.messages(connections=connections)]
            recorded = [msgs.to_command(position, velocity)
                        for position, velocity in zip(pairs["cmd/position"], pairs["cmd/velocity"], strict=True)]
            assert len(recorded) == len(sent[name]) > 100
            for got, want in zip(recorded, sent[name], strict=True):
                assert got.stamp == want.stamp and np.array_equal(got.position, want.position)
                assert np.array_equal(got.velocity, want.velocity)
    inputs = read_inputs(tmp_path / "bag")
    for name, stream in inputs.items():
        scans = [item for item in stream if isinstance(item, SensorScan)]
        assert len(scans) == len(delivered[name]) > 10
        for scan, original in zip(scans, delivered[name], strict=True):
            assert scan.stamp == original.stamp and np.array_equal(scan.friendlies, original.friendlies)
            for part, expected in ((scan.target_ground, original.target_ground), (scan.intruder, original.intruder)):
                assert (part is None) == (expected is None)
                if part is not None and expected is not None:
                    assert np.array_equal(part, expected)


# ---------------------------------------------------------------------------------------------- a recorded run

def test_bag_is_a_standard_rosbag2(recorded: tuple[RunResult, Path]) -> None:
    from rosbags.rosbag2 import Reader

    result, path = recorded
    log = result.log
    K = len(log.t)
    metadata = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert metadata["version"] == 9 and metadata["storage_identifier"] == "mcap"
    custom = metadata["custom_data"]
    assert custom["target_protection.scenario"] == "paper" and custom["target_protection.seed"] == "3"
    with Reader(path) as reader:  # rosbags' own reader (it checks the CRCs we sealed in)
        counts = {c.topic: c.msgcount for c in reader.connections}
        for connection in reader.connections:
            assert connection.digest == TYPESTORE.hash_rihs01(connection.msgtype)
            (qos,) = connection.ext.offered_qos_profiles  # type: ignore[union-attr]
            found = tp.classify(connection.topic)
            assert found is not None
            profile = tp.QOS_PROFILES[found[1].qos]
            assert (qos.reliability.name.lower(), qos.durability.name.lower(), qos.depth) == (
                profile.reliability, profile.durability, profile.depth)
        odometry = [c for c in reader.connections if c.topic == "/d2/odom"]
        positions = np.array([TYPESTORE.deserialize_cdr(raw, tp.ODOMETRY).pose.pose.position.x
                              for _, _, raw in reader.messages(connections=odometry)])
    assert counts["/clock"] == counts["/truth/target_ground"] == K
    assert counts["/truth/intruder"] == np.isfinite(log.intruder_position[:, 0]).sum()
    for i, name in enumerate(log.defenders):
        assert counts[f"/{name}/odom"] == counts[f"/{name}/estimate/phase_gaps"] == counts[f"/truth/{name}/pose"] == K
        assert counts[f"/{name}/estimate/target_ground"] == np.isfinite(log.est_ground[:, i, 0]).sum()
        assert counts[f"/{name}/estimate/intruder"] == np.isfinite(log.est_intruder[:, i, 0]).sum()
        assert counts[f"/{name}/mission/phase"] == 1 + np.count_nonzero(np.diff(log.phase[:, i]))
        assert counts[f"/{name}/mission/transition"] == sum(tr["defender"] == name for tr in log.transitions)
        assert abs(counts[f"/{name}/sensing/friendlies"] - K / 10) <= 1  # 10 Hz scans
        assert counts[f"/{name}/sensing/target_ground"] == counts[f"/{name}/sensing/friendlies"]
    # The odometry is the Defender's true position in its own odometry frame.
    truth = log.odom_from_world[:, 1]
    expected = np.cos(truth[:, 3]) * log.defender_position[:, 1, 0] - np.sin(truth[:, 3]) * \
        log.defender_position[:, 1, 1] + truth[:, 0]
    assert np.allclose(positions, expected, atol=1e-12)


def assert_same_fixes(got: RunLog, want: RunLog) -> None:
    """The PCRB's schedule: each Defender's fix capture stamps and delivery times (to the bag's ns)."""
    for name in ("ground_fix_stamps", "intruder_fix_stamps", "ground_fix_delivered", "intruder_fix_delivered"):
        for a, b in zip(getattr(got, name), getattr(want, name), strict=True):
            assert len(a) == len(b) and np.abs(a - b).max(initial=0.0) < 1e-9, name
    assert all(len(stamps) for stamps in want.ground_fix_stamps)


def test_a_latency_bag_keeps_when_each_fix_was_delivered(tmp_path: Path) -> None:
    """Under sensor latency the sensing messages are received 50 ms after their stamps, and read_log gives the
    PCRB both: the runner's capture stamps and delivery times."""
    result = record_run(tmp_path / "latency", load_scenario("latency", TINY), 1)
    got = read_log(tmp_path / "latency")
    assert_same_fixes(got, result.log)
    for stamps, delivered in zip(got.ground_fix_stamps, got.ground_fix_delivered, strict=True):
        np.testing.assert_allclose(delivered - stamps, 0.05, atol=1e-9)


def test_read_log_equals_the_runners_log(recorded: tuple[RunResult, Path]) -> None:
    result, path = recorded
    want, got = result.log, read_log(path)
    assert got.defenders == want.defenders and got.scenario == want.scenario and got.seed == want.seed
    assert np.array_equal(got.t, want.t)
    for name in ("ground_position", "ground_speed", "ground_yaw_rate", "intruder_position", "intruder_velocity",
                 "defender_position", "gaps"):
        assert np.array_equal(getattr(got, name), getattr(want, name), equal_nan=True), name
    assert np.array_equal(got.phase, want.phase)
    assert np.abs(_wrap(got.ground_heading - want.ground_heading)).max() < 1e-12
    assert np.array_equal(got.odom_from_world[..., :3], want.odom_from_world[..., :3])
    assert np.abs(_wrap(got.odom_from_world[..., 3] - want.odom_from_world[..., 3])).max() < 1e-12
    for name in ("est_ground", "est_intruder"):
        a, b = getattr(got, name), getattr(want, name)
        assert np.array_equal(np.isnan(a), np.isnan(b)), name
        seen = ~np.isnan(b[..., 0])
        assert seen.any()
        assert np.array_equal(a[seen][:, [0, 1, 2, 4, 5]], b[seen][:, [0, 1, 2, 4, 5]]), name
        assert np.abs(_wrap(a[seen][:, 3] - b[seen][:, 3])).max() < 1e-12
    assert got.transitions == want.transitions and got.outcome == want.outcome and got.events == want.events
    assert_same_fixes(got, want)
    assert len(want.transitions) > 6  # the shortened mission goes through its phases
    phases = set(np.unique(want.phase).tolist())
    assert {PHASE_CODE[Phase.PHASE1], PHASE_CODE[Phase.TRANSITION], PHASE_CODE[Phase.PHASE2]} <= phases


def test_offline_replay_reproduces_the_run_exactly(recorded: tuple[RunResult, Path]) -> None:
    result, path = recorded
    want = result.log
    for params in (None, load_scenario("paper", SHORT).defender):
        got = replay_offline(path, params)
        for name in ("est_ground", "est_intruder", "gaps", "radius", "phase"):
            assert np.array_equal(getattr(got, name), getattr(want, name), equal_nan=True), name
        assert got.transitions == want.transitions and got.counters == want.counters
        assert got.outcome == want.outcome and got.events == want.events
        assert got.consistency.shape == want.consistency.shape and len(want.consistency)
        assert np.array_equal(got.consistency[:, [0, 1, 3]], want.consistency[:, [0, 1, 3]])
        assert np.allclose(got.consistency[:, 2], want.consistency[:, 2], rtol=1e-9)  # truth heading via quaternion


def test_inputs_are_delivered_in_the_runners_order(recorded: tuple[RunResult, Path]) -> None:
    result, path = recorded
    inputs = read_inputs(path)
    assert list(inputs) == result.log.defenders
    for stream in inputs.values():
        odometry = [item for item in stream if isinstance(item, Odometry)]
        assert [o.stamp for o in odometry] == result.log.t.tolist()
        last = None
        for item in stream:
            if isinstance(item, Odometry):
                last = item.stamp
            else:  # without latency a scan is captured and delivered at its tick, after its odometry
                assert item.stamp == last and item.friendlies.shape[1] == 3


# ---------------------------------------------------------------------------------------------- damage

def _copy(source: Path, target: Path) -> Path:
    shutil.copytree(source, target)
    return target


def test_missing_or_foreign_paths(tmp_path: Path) -> None:
    with pytest.raises(BagError, match="no such bag"):
        read_log(tmp_path / "nothing")
    (tmp_path / "plain").mkdir()
    with pytest.raises(BagError, match="not a rosbag2 directory"):
        read_inputs(tmp_path / "plain")


def test_truncated_bags_raise_bag_error(tiny: Path, tmp_path: Path) -> None:
    size = _mcap(tiny).stat().st_size
    for cut in (0, 1, 8, 30, size // 4, size // 2, size - 200, size - 37, size - 8, size - 1):
        bag = _copy(tiny, tmp_path / f"cut{cut}")
        data = _mcap(bag).read_bytes()
        _mcap(bag).write_bytes(data[:cut])
        with pytest.raises(BagError, match=r"MCAP|truncated"):
            read_log(bag)


def test_bit_flips_in_the_mcap_raise_bag_error(tiny: Path, tmp_path: Path) -> None:
    size = _mcap(tiny).stat().st_size
    rng = np.random.default_rng(12)
    offsets = [0, 9, 40, 200, size // 2, size - 300, size - 30, size - 12, size - 2,
               *rng.integers(0, size, 30).tolist()]
    for n, offset in enumerate(offsets):
        bag = _copy(tiny, tmp_path / f"flip{n}")
        data = bytearray(_mcap(bag).read_bytes())
        data[offset] ^= 1 << int(rng.integers(8))
        _mcap(bag).write_bytes(bytes(data))
        with pytest.raises(BagError):
            read_log(bag)


def _rewrite(source: Path, target: Path, **options: Any) -> Path:
    """The bag with its MCAP rewritten, record for record, by the MCAP reference writer."""
    from mcap.reader import make_reader
    from mcap.writer import Writer as McapReferenceWriter

    bag = _copy(source, target)
    mcap_path = _mcap(bag)
    with mcap_path.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None
        messages = list(reader.iter_messages(log_time_order=False))
        metadata = list(reader.iter_metadata())
    with mcap_path.open("wb") as stream:
        writer = McapReferenceWriter(stream, enable_data_crcs=True, **options)
        writer.start(profile="ros2")
        schemas = {sid: writer.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        channels = {cid: writer.register_channel(c.topic, c.message_encoding, schemas[c.schema_id], c.metadata)
                    for cid, c in summary.channels.items()}
        for _, channel, message in messages:
            writer.add_message(channels[channel.id], message.log_time, message.data, message.publish_time)
        for record in metadata:
            writer.add_metadata(record.name, record.metadata)
        writer.finish()  # type: ignore[no-untyped-call]
    return bag


@pytest.mark.parametrize("options", [{"use_chunking": False}, {"compression": "lz4"}, {"compression": ""}],
                         ids=["unchunked", "lz4", "uncompressed"])
def test_mcaps_of_the_reference_writer_read_the_same(tiny: Path, tmp_path: Path, options: dict[str, Any]) -> None:
    """The reader does not depend on rosbags' layout: the same records as another writer lays them
    out (no chunks, other compressions, its own CRCs) give the same log and inputs."""
    from mcap.writer import CompressionType

    if "compression" in options:
        options = {"compression": CompressionType.LZ4 if options["compression"] else CompressionType.NONE}
    bag = _rewrite(tiny, tmp_path / "bag", **options)
    assert _mcap(bag).read_bytes() != _mcap(tiny).read_bytes()
    want, got = read_log(tiny), read_log(bag)
    for name in ("t", "ground_position", "est_ground", "est_intruder", "gaps", "phase", "defender_position"):
        assert np.array_equal(getattr(got, name), getattr(want, name), equal_nan=True), name
    assert (got.transitions, got.events, got.outcome) == (want.transitions, want.events, want.outcome)
    assert [[type(i).__name__ for i in s] for s in read_inputs(bag).values()] == [
        [type(i).__name__ for i in s] for s in read_inputs(tiny).values()]


def test_an_mcap_without_summary_reads_the_same_and_trailing_bytes_are_refused(tiny: Path, tmp_path: Path) -> None:
    """The data section alone carries everything (its CRC covers it): an MCAP whose writer left out
    the summary reads the same. Bytes after the closing magic are refused."""
    import struct

    data = _mcap(tiny).read_bytes()
    (summary_start,) = struct.unpack_from("<Q", data, len(data) - 8 - 20)
    bare = _copy(tiny, tmp_path / "bare")
    footer = struct.pack("<BQQQI", 0x02, 20, 0, 0, 0)
    _mcap(bare).write_bytes(data[:summary_start] + footer + data[:8])
    want, got = read_log(tiny), read_log(bare)
    assert np.array_equal(got.est_ground, want.est_ground, equal_nan=True) and got.transitions == want.transitions
    trailing = _copy(tiny, tmp_path / "trailing")
    _mcap(trailing).write_bytes(data + b"\x00")
    with pytest.raises(BagError, match="after its closing magic"):
        read_log(trailing)


def _edit_metadata(bag: Path, edit: Callable[[Any], object]) -> None:
    path = bag / "metadata.yaml"
    document = yaml.safe_load(path.read_text())
    edit(document["rosbag2_bagfile_information"])
    path.write_text(yaml.safe_dump(document))


def _topic(info: Any, name: str) -> Any:
    for entry in info["topics_with_message_count"]:
        if entry["topic_metadata"]["name"] == name:
            return entry
    raise KeyError(name)


LIES: dict[str, tuple[Callable[[Any], object], str]] = {
    "count": (lambda i: _topic(i, "/d1/odom").update(message_count=5), "declares 5 messages on /d1/odom"),
    "type": (lambda i: _topic(i, "/d1/odom")["topic_metadata"].update(type=tp.POSE_STAMPED), "type"),
    "hash": (lambda i: _topic(i, "/clock")["topic_metadata"].update(type_description_hash="RIHS01_" + "0" * 64),
             "hash"),
    "dropped topic": (lambda i: i["topics_with_message_count"].remove(_topic(i, "/truth/events")), "declares 0"),
    "missing file": (lambda i: i.update(relative_file_paths=["other.mcap"]), "missing"),
    "seed": (lambda i: i["custom_data"].update({"target_protection.seed": "4"}), "custom_data"),
    "start": (lambda i: i["starting_time"].update(nanoseconds_since_epoch=7), "starting_time"),
    "total": (lambda i: i.update(message_count=1), "declares 1 messages"),
    "version": (lambda i: i.update(version=99), "version"),
    "storage": (lambda i: i.update(storage_identifier="sqlite3"), "MCAP"),
    "key": (lambda i: i.pop("relative_file_paths"), "malformed"),
}


@pytest.mark.parametrize("lie", sorted(LIES))
def test_lying_metadata_raises_bag_error(tiny: Path, tmp_path: Path, lie: str) -> None:
    edit, reason = LIES[lie]
    bag = _copy(tiny, tmp_path / "bag")
    _edit_metadata(bag, edit)
    with pytest.raises(BagError, match=reason):
        read_log(bag)


def test_damaged_metadata_text_is_refused_or_harmless(tiny: Path, tmp_path: Path) -> None:
    reference = read_log(tiny)
    text = (tiny / "metadata.yaml").read_bytes()
    rng = np.random.default_rng(8)
    refused = 0
    for n, offset in enumerate(rng.integers(0, len(text), 25).tolist()):
        bag = _copy(tiny, tmp_path / f"meta{n}")
        data = bytearray(text)
        data[offset] ^= 1 << int(rng.integers(7))
        (bag / "metadata.yaml").write_bytes(bytes(data))
        try:
            log = read_log(bag)
        except BagError:
            refused += 1
            continue
        for name in ("t", "ground_position", "est_ground", "gaps", "phase", "defender_position"):
            assert np.array_equal(getattr(log, name), getattr(reference, name), equal_nan=True)
        assert (log.scenario, log.seed, log.transitions, log.events) == (
            reference.scenario, reference.seed, reference.transitions, reference.events)
    assert refused > 0
    bad = _copy(tiny, tmp_path / "garbage")
    (bad / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed")
    with pytest.raises(BagError, match=r"metadata\.yaml"):
        read_log(bad)


# ---------------------------------------------------------------------------------------------- alignment

def test_read_log_aligns_streams_by_stamp_with_a_staleness_limit(tmp_path: Path) -> None:
    """A bag with our topics from elsewhere: unsynchronised rates, a Defender that disappears, and
    received on the wall clock while stamped in sim time (``ros2 bag record`` without sim time)."""
    path = tmp_path / "bag"
    wall = 1_700_000_000 * 10**9
    rng = np.random.default_rng(6)
    estimates = []
    with BagRecorder(path, ["a1", "a2"], "field", 0) as bag:
        for k in range(100):  # truth at 100 Hz
            t = k / 100
            received = wall + msgs.to_nanoseconds(t) + int(rng.integers(0, 2_000_000))  # transport delay
            bag.write_content("/truth/target_ground", msgs.planar_body_content(t, (k, 0.0, 0.0), 0.1, 0.2, 0.0),
                              received)
            for name in ("a1", "a2"):
                if name == "a1" or k < 60:
                    bag.write_content(f"/truth/{name}/pose", msgs.pose_content(t, (0.0, k, 1.0), 0.0), received)
        for k in range(20):  # a1's estimates at 40 Hz, offset, stopping at 0.4875 s
            t = 0.0125 + k / 40
            estimate = TargetEstimate(t, rng.normal(size=3), 0.5, 0.0, 0.1, np.eye(6))
            estimates.append(estimate)
            bag.write_content("/a1/estimate/target_ground", msgs.estimate_content(estimate),
                              wall + msgs.to_nanoseconds(t))
        bag.write("/a1/mission/phase", bag.messages.phase(Phase.PHASE1), wall + msgs.to_nanoseconds(0.3) + 5_000_000)
        # A change received 30 ms late: it holds from the time its transition carries.
        late = wall + msgs.to_nanoseconds(0.7) + 30_000_000
        bag.write("/a1/mission/phase", bag.messages.phase(Phase.TRANSITION), late)
        bag.write("/a1/mission/transition", bag.messages.transition(
            Transition(0.7, Phase.PHASE1, Phase.TRANSITION, "attack:intruder_detected")), late)
        bag.write("/truth/events", bag.messages.string(json.dumps({"event": "removed:a2", "t": 0.5})),
                  wall + msgs.to_nanoseconds(0.5))
    log = read_log(path, max_age_s=0.05)
    assert log.defenders == ["a1", "a2"] and log.seed == 0 and log.events["removed:a2"] == 0.5
    stamps = np.array([e.stamp for e in estimates])
    for k, t in enumerate(log.t):
        before = np.nonzero(stamps <= t + 1e-12)[0]
        if len(before) and t - stamps[before[-1]] <= 0.05 + 1e-12:
            assert np.array_equal(log.est_ground[k, 0, :3], estimates[before[-1]].position)
        else:
            assert np.isnan(log.est_ground[k, 0]).all()
    assert np.isnan(log.est_ground[:, 1]).all()
    early = log.t < 0.305  # received 5 ms late, less the truth's median transport delay (0–2 ms)
    changed = log.t >= 0.7 - 1e-9
    assert (log.phase[early, 0] == ABSENT).all()
    assert (log.phase[~early & ~changed, 0] == PHASE_CODE[Phase.PHASE1]).all()
    assert (log.phase[changed, 0] == PHASE_CODE[Phase.TRANSITION]).all() and changed.sum() == 30
    assert (log.phase[:, 1] == ABSENT).all()  # no phase ever published
    removed = log.t >= 0.5
    assert np.isfinite(log.defender_position[~removed, 1]).all() and np.isnan(log.defender_position[removed, 1]).all()
    with pytest.raises(BagError, match="truth"):
        empty = tmp_path / "empty"
        with BagRecorder(empty, ["a1"], "field", 0):
            pass
        read_log(empty)
