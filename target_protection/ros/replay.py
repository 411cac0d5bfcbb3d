"""``target-protection replay BAG --out DIR``: a bag's inputs played into fresh Defender processes.

The bag's odometry and sensing (raw CDR, as recorded) and its ground truth are published on their
topics, with ``/clock`` from bag time, to one ``defender_node`` process per Defender of the bag (the
parameters recorded in the bag, else the defaults) in an isolated DDS domain; a
:class:`~target_protection.ros.swarm.RecorderNode` records everything into ``DIR/bag``. The bag's own
estimates, commands and mission topics are never played.

Lock-step: the messages of one tick (one bag time, at most one odometry per Defender: ``/clock``
first, then truth and sensing, odometry last) are published together, then the player waits until
every Defender that got odometry has published its ``cmd/position`` stamped with that odometry's
stamp, or ``tick_timeout_s`` of wall time (counted as a late tick), before the next tick. Nothing is
dropped for being slow.

Not bit-identical to the headless run (use ``replay --offline`` for that): the node hands a scan to
its brain at the odometry of the scan's tick if the scan's last message (friendlies) came before it,
else at the next odometry (see :mod:`~target_protection.ros.defender_node`), one tick after the headless
runner; the brain processes it at its capture stamp either way, so a late scan moves the target
estimates only at its own tick, while the phase-gap filter and the mission (which take a scan when it
is handed over) see it one tick late. A bag recorded
by ``swarm`` replays to the swarm's own estimates (the same node code on the same inputs).
"""

from __future__ import annotations

import functools
import json
import struct
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import yaml
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rosbags.rosbag2 import Reader

from target_protection.core.params import DefenderParams
from target_protection.core.validation import ParameterError, from_mapping
from target_protection.io import messages as msgconv
from target_protection.io import topics
from target_protection.io.bag import FORMAT, BagError, BagRecorder, read_inputs
from target_protection.io.messages import Messages, RclpyTypes
from target_protection.io.params_file import write_params_file
from target_protection.ros.swarm import Children, RecorderNode, drain, isolated_graph

_PLAYED = {topics.ODOM, topics.SENSING_TARGET_GROUND, topics.SENSING_INTRUDER, topics.SENSING_FRIENDLIES}
_STAMP = struct.Struct("<iI")  # std_msgs/Header.stamp right after the 4-byte CDR (little-endian) header
_CUSTOM = "target_protection."

Tick = tuple[int, list[tuple[str, bytes]]]


def _stamp_ns(data: bytes) -> int:
    """Header stamp (ns) of a little-endian CDR message whose first field is a std_msgs/Header."""
    if data[1] != 1:
        raise BagError("odometry is not little-endian CDR")
    sec, nanosec = _STAMP.unpack_from(data, 4)
    return int(sec) * msgconv.NS_PER_S + int(nanosec)


class _Bag:
    """The parts of a bag a replay needs, read with rosbags' Reader (raw CDR)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        custom = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"].get(
            "custom_data") or {}
        self.custom: dict[str, str] = {str(k): str(v) for k, v in custom.items()}
        with Reader(path) as reader:
            names = [c.topic for c in reader.connections]
        found = [row for row in (topics.classify(name) for name in names) if row is not None]
        listed = self.custom.get(_CUSTOM + "defenders")
        self.defenders = listed.split(",") if listed else sorted({ns for ns, t in found if ns and t in _PLAYED})
        if not self.defenders:
            raise BagError(f"{path}: no Defender odometry or sensing topics")
        self.params: DefenderParams | None = None
        text = self.custom.get(_CUSTOM + "defender_params")
        if text is not None:
            try:
                self.params = from_mapping(DefenderParams, json.loads(text))
            except (json.JSONDecodeError, ParameterError) as error:
                raise BagError(f"{path}: recorded defender_params are invalid: {error}") from None
        self.scenario = self.custom.get(_CUSTOM + "scenario", path.name)
        try:
            self.seed = int(self.custom.get(_CUSTOM + "seed", "-1"))
        except ValueError:
            raise BagError(f"{path}: custom_data seed is not an integer") from None
        self.namespace: dict[str, str] = {}  # played topic → its Defender namespace ("" for global truth)
        for name in names:
            row = topics.classify(name)
            if row is not None and row[1] is not topics.CLOCK_TOPIC and (
                    row[1] in _PLAYED or row[1].direction is topics.Direction.TRUTH):
                self.namespace[name] = row[0]
        self.topics = list(self.namespace)
        # A node steps at each odometry: within a tick it is published last, after the scans.
        self.is_odometry = {name: topics.classify(name) == (ns, topics.ODOM) for name, ns in self.namespace.items()}

    def ticks(self) -> Iterator[Tick]:
        """(clock ns, [(topic, CDR)]) per tick, in bag order, odometry last; at most one odometry per
        Defender in a tick. A tick is the messages of one bag time, split where a Defender's next
        odometry comes (a live recorder may log two ticks' odometry at one /clock time). The clock is
        the bag time, or the tick's odometry stamp if later, never going back."""
        clock = -1
        group: list[tuple[str, bytes]] = []
        seen: set[str] = set()

        def flush() -> Tick:
            nonlocal clock, group, seen
            stamps = [_stamp_ns(data) for name, data in group if self.is_odometry[name]]
            clock = max(clock, current, *stamps)
            tick = clock, sorted(group, key=lambda item: self.is_odometry[item[0]])
            group, seen = [], set()
            return tick

        current = -1
        with Reader(self.path) as reader:
            connections = [c for c in reader.connections if c.topic in self.namespace]
            for connection, timestamp, data in reader.messages(connections=connections):
                name = connection.topic
                if group and (timestamp != current or (self.is_odometry[name] and name in seen)):
                    yield flush()
                current = timestamp
                group.append((name, bytes(data)))
                if self.is_odometry[name]:
                    seen.add(name)
            if group:
                yield flush()


class PlayerNode(Node):  # type: ignore[misc]
    """Publishes a bag's input and truth topics raw and watches the Defenders' ``cmd/position`` stamps."""

    def __init__(self, bag: _Bag, context: Context) -> None:
        super().__init__("player", context=context)
        types = RclpyTypes()
        self._messages = Messages(types)
        self._outputs: dict[str, Any] = {}
        for name in bag.topics:
            row = topics.classify(name)
            assert row is not None
            topic = row[1]
            self._outputs[name] = self.create_publisher(types.get(topic.type_name), name,
                                                           topics.rclpy_qos(topic.qos))
        self._clock_output = self.create_publisher(types.get(topics.CLOCK), topics.CLOCK_TOPIC.name,
                                            topics.rclpy_qos(topics.CLOCK_TOPIC.qos))
        self.commanded: dict[str, int] = dict.fromkeys(bag.defenders, -1)  # latest cmd/position stamp (ns)
        self._commands = [self.create_subscription(types.get(topics.CMD_POSITION.type_name),
                                                   topics.topic_name(topics.CMD_POSITION, ns),
                                                   functools.partial(self._on_command, ns),
                                                   topics.rclpy_qos(topics.CMD_POSITION.qos))
                          for ns in bag.defenders]

    def _on_command(self, ns: str, message: Any) -> None:
        self.commanded[ns] = max(self.commanded[ns], msgconv.to_nanoseconds(msgconv.stamp_of(message)))

    def play(self, time_ns: int, messages: list[tuple[str, bytes]]) -> None:
        self._clock_output.publish(self._messages.clock(msgconv.from_nanoseconds(time_ns)))
        for name, data in messages:
            self._outputs[name].publish(data)

    def ready(self, defenders: list[str]) -> bool:
        """Every played input of every Defender matched to its subscription (and to this process's recorder's:
        two readers), and every ``cmd/position`` subscription to its Defender's publisher: from now on nothing
        is lost to discovery (graph discovery alone comes before the endpoints match)."""
        inputs = (self._outputs[name] for ns in defenders for t in _PLAYED
                  if (name := topics.topic_name(t, ns)) in self._outputs)
        return all(output.get_subscription_count() >= 2 for output in inputs) and all(
            command.get_publisher_count() > 0 for command in self._commands)


def _params_file(bag: _Bag, out: Path) -> Path | None:
    """A ``--params-file`` with the bag's recorded Defender parameters (None: the nodes' defaults)."""
    return None if bag.params is None else write_params_file(bag.params, out / "defender_params.yaml")


def run_replay(bag_path: Path, out: Path, *, tick_timeout_s: float = 2.0, startup_timeout_s: float = 60.0,
               wall_timeout_s: float | None = None, overwrite: bool = False) -> dict[str, Any]:
    """Replay ``bag_path`` into fresh Defender processes, recording into ``out/bag``; returns the
    launch record (PIDs, ticks played, late ticks, wall time). ``out/bag`` must not exist, unless
    ``overwrite``: a previous bag there is replaced (after ``bag_path`` is verified).

    The whole bag is verified first (structure, CRCs, metadata; :func:`read_inputs`): a damaged bag
    is a BagError before anything is written or started."""
    read_inputs(bag_path)
    bag = _Bag(bag_path)
    if bag.custom.get(_CUSTOM + "format", FORMAT) != FORMAT:
        raise BagError(f"{bag_path}: custom_data format {bag.custom[_CUSTOM + 'format']!r} is not {FORMAT!r}")
    with isolated_graph() as (domain, context):
        out.mkdir(parents=True, exist_ok=True)
        params_file = _params_file(bag, out)
        children = Children(out / "logs", domain)
        record: dict[str, Any] = {"domain_id": domain, "source": str(bag_path), "mode": "ros-lockstep"}
        try:
            with BagRecorder(out / "bag", bag.defenders, bag.scenario, bag.seed, params=bag.params,
                             overwrite=overwrite) as recorder_bag:
                recorder = RecorderNode(recorder_bag, context=context)
                player = PlayerNode(bag, context)
                executor = SingleThreadedExecutor(context=context)
                executor.add_node(recorder)
                executor.add_node(player)
                for ns in bag.defenders:
                    children.spawn_defender(ns, params_file)
                record["pids"] = children.pids
                deadline = time.monotonic() + startup_timeout_s
                while not player.ready(bag.defenders):
                    executor.spin_once(timeout_sec=0.05)
                    children.check_running(bag.defenders)
                    if time.monotonic() > deadline:
                        raise TimeoutError(f"Defender nodes not discovered after {startup_timeout_s} s")
                started = time.monotonic()
                ticks = late = 0
                for time_ns, messages in bag.ticks():
                    player.play(time_ns, messages)
                    waiting = {bag.namespace[name]: _stamp_ns(data) for name, data in messages if bag.is_odometry[name]}
                    tick_deadline = time.monotonic() + tick_timeout_s
                    while any(player.commanded[ns] < stamp for ns, stamp in waiting.items()):
                        executor.spin_once(timeout_sec=0.01)
                        if time.monotonic() > tick_deadline:
                            late += 1
                            children.check_running(bag.defenders)
                            break
                    ticks += 1
                    if wall_timeout_s is not None and time.monotonic() - started > wall_timeout_s:
                        raise TimeoutError(f"replay not finished after {wall_timeout_s} s of wall time")
                drain(executor, recorder)
                record.update(ticks=ticks, late_ticks=late, messages=recorder.messages,
                              wall_time_s=time.monotonic() - started)
                executor.shutdown()
                player.destroy_node()  # type: ignore[no-untyped-call]
                recorder.destroy_node()  # type: ignore[no-untyped-call]
        finally:
            children.stop()
        record["exit_codes"] = children.exit_codes
        return record
