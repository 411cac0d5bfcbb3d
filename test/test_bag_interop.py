"""Our bags read by independent tools: the ``mcap`` reference reader with ``mcap-ros2-support``'s
decoder (its own .msg parser and CDR decoder, not rosbags'), and the type hashes of a live rclpy graph.

Ground truth: rosbags' Reader for counts and deserialized fields, the headless run's own RunLog for
the truth positions, rclpy's C typesupport (``topic_type_hash`` of the live publishers) for RIHS01.
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import mcap.reader as mcap_reader
import mcap_ros2.decoder as mcap_ros2_decoder
import numpy as np
import pytest
import yaml
from rosbags.rosbag2 import Reader

from target_protection.io import messages as msgs
from target_protection.io import topics as tp
from target_protection.io.bag import record_run
from target_protection.sim.runner import RunResult
from target_protection.sim.scenario import load_scenario

SHORT = {"duration_s": 10.0, "intruder.attack_start_s": 6.0}
SEED = 11
TYPESTORE = msgs.jazzy_typestore()


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[RunResult, Path]:
    path = tmp_path_factory.mktemp("interop") / "bag"
    return record_run(path, load_scenario("paper", SHORT), SEED), path


def _mcap_messages(bag: Path) -> tuple[Any, dict[str, list[tuple[int, Any]]]]:
    """The MCAP summary and, per topic, (log time ns, message decoded by mcap_ros2) in file order.
    CRCs are validated (the seal our recorder writes)."""
    (path,) = bag.glob("*.mcap")
    decoded: dict[str, list[tuple[int, Any]]] = defaultdict(list)
    with path.open("rb") as stream:
        reader = mcap_reader.make_reader(stream, validate_crcs=True,
                                         decoder_factories=[mcap_ros2_decoder.DecoderFactory()])
        summary = reader.get_summary()
        for _, channel, message, value in reader.iter_decoded_messages(log_time_order=False):
            decoded[channel.topic].append((message.log_time, value))
    return summary, decoded


def _stamp_ns(message: Any) -> int:
    return int(message.header.stamp.sec) * msgs.NS_PER_S + int(message.header.stamp.nanosec)


def test_metadata_is_rosbag2_version_9_and_lists_every_topic(recorded: tuple[RunResult, Path]) -> None:
    _, bag = recorded
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] == 9
    assert info["storage_identifier"] == "mcap"
    names = {row["topic_metadata"]["name"] for row in info["topics_with_message_count"]}
    assert names == {name for name, _, _ in tp.bag_topics(["d1", "d2", "d3"])}
    for row in info["topics_with_message_count"]:
        assert row["topic_metadata"]["type_description_hash"].startswith("RIHS01_")
        assert row["topic_metadata"]["serialization_format"] == "cdr"


def test_mcap_reader_counts_and_fields_agree_with_rosbags(recorded: tuple[RunResult, Path]) -> None:
    result, bag = recorded
    summary, decoded = _mcap_messages(bag)
    with Reader(bag) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        schema_names = {c.topic: c.msgtype for c in reader.connections}
        ours: dict[str, list[tuple[int, Any]]] = defaultdict(list)
        for connection, timestamp, data in reader.messages():
            ours[connection.topic].append((timestamp, TYPESTORE.deserialize_cdr(data, connection.msgtype)))
    assert sum(counts.values()) > 20_000
    # Per topic, the MCAP summary's statistics, mcap's decoded stream and rosbags' counts agree.
    by_channel = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
    assert by_channel == counts
    assert {topic: len(rows) for topic, rows in decoded.items()} == {t: n for t, n in counts.items() if n}
    for channel in summary.channels.values():
        assert summary.schemas[channel.schema_id].name == schema_names[channel.topic]
        assert summary.schemas[channel.schema_id].encoding == "ros2msg"

    # Fields decoded by mcap_ros2 equal rosbags' deserialization, message by message, on one topic of each type.
    checks = {
        "/d1/odom": lambda m: (_stamp_ns(m), m.header.frame_id, m.child_frame_id, m.pose.pose.position.x,
                               m.pose.pose.orientation.w, m.twist.twist.linear.x, tuple(m.pose.covariance)),
        "/d2/sensing/target_ground": lambda m: (_stamp_ns(m), m.header.frame_id, m.point.x, m.point.y, m.point.z),
        "/d3/sensing/friendlies": lambda m: (_stamp_ns(m), tuple((p.position.x, p.position.y) for p in m.poses)),
        "/d1/cmd/velocity": lambda m: (_stamp_ns(m), m.twist.linear.x, m.twist.linear.y, m.twist.angular.z),
        "/d2/estimate/phase_gaps": lambda m: (_stamp_ns(m), m.vector.x, m.vector.y, m.vector.z),
        "/d1/mission/transition": lambda m: m.data,
        "/truth/d1/odom_from_world": lambda m: (_stamp_ns(m), m.child_frame_id, m.transform.rotation.z),
        "/clock": lambda m: (m.clock.sec, m.clock.nanosec),
    }
    for topic, fields in checks.items():
        assert decoded[topic], topic
        # assert_equal: NaN equals NaN (a gap message with no neighbour seen carries NaN).
        np.testing.assert_equal([(t, fields(m)) for t, m in decoded[topic]], [(t, fields(m)) for t, m in ours[topic]],
                                err_msg=topic)
    assert any(m.poses for _, m in decoded["/d3/sensing/friendlies"])
    assert decoded["/d1/mission/transition"]  # TAKEOFF -> PHASE1 at least

    # Against the run itself: Target 1's true position, decoded by mcap_ros2, at the run's sample times.
    log = result.log
    truth = decoded["/truth/target_ground"]
    stamps = np.array([_stamp_ns(m) for _, m in truth])
    positions = np.array([(m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z) for _, m in truth])
    index = {round(float(t) * 1e9): k for k, t in enumerate(log.t)}
    rows = [index[int(s)] for s in stamps]
    assert len(rows) >= 0.99 * len(log.t)
    np.testing.assert_allclose(positions, log.ground_position[rows], rtol=0, atol=1e-12)


# ---------------------------------------------------------------------------------------------- live graph

@pytest.fixture
def ros_context() -> Iterator[Any]:
    from target_protection.ros.swarm import isolated_graph

    with isolated_graph() as (_, ctx):
        yield ctx


def test_bag_type_hashes_equal_the_live_publishers(recorded: tuple[RunResult, Path], ros_context: Any) -> None:
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from target_protection.ros.defender_node import DefenderNode
    from target_protection.ros.emulator_node import EmulatorNode

    _, bag = recorded
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    expected = {row["topic_metadata"]["name"]: row["topic_metadata"]["type_description_hash"]
                for row in info["topics_with_message_count"]}
    emulator = EmulatorNode(load_scenario("paper", SHORT), SEED, rate=0, context=ros_context)
    defenders = [DefenderNode(name, context=ros_context,
                              parameter_overrides=[Parameter("use_sim_time", value=True)])
                 for name in emulator.world.defender_names]
    executor = SingleThreadedExecutor(context=ros_context)
    for node in (emulator, *defenders):
        executor.add_node(node)
    try:
        live: dict[str, set[str]] = {}
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
            live = {name: {str(p.topic_type_hash) for p in emulator.get_publishers_info_by_topic(name)}
                    for name in expected}
            if all(live.values()):
                break
        missing = sorted(name for name, hashes in live.items() if not hashes)
        assert not missing, f"no live publisher seen for {missing}"
        for name, hashes in live.items():
            assert hashes == {expected[name]}, name
    finally:
        executor.shutdown()
        for node in (emulator, *defenders):
            node.destroy_node()
