"""Emulator node: the simulated lab (SPEC §7) on ROS 2, standing in for Vicon and the vehicles.

It runs :class:`~target_protection.sim.world.World`, publishes ``/clock`` (the emulator *is* the
clock: a wall timer paces it at ``rate`` sim seconds per wall second), every Defender's ``odom`` and
``sensing/*`` (sensor-data QoS), the ground truth on ``/truth/*`` (for recording and metrics only;
no Defender subscribes to it) and a ``/truth/markers`` MarkerArray of the scene for RViz/Foxglove,
and consumes every Defender's ``cmd/position`` + ``cmd/velocity``: the waypoint, its orientation's
yaw as the heading set-point (an all-zero orientation keeps the heading in effect) and the
feed-forward velocity. Odometry carries each body's current heading.

Tick k at sim time t: step the world with the commands stamped t that have arrived (a Defender
whose command is late holds its previous one, and the tick counts as *late*), then publish the new
state. Ticks follow a fixed wall-clock schedule at ``rate`` (the node's timer); a tick that itself
came more than half a period late restarts the schedule, so that the next one is a whole period later
instead of a catch-up burst. With ``rate == 0`` the emulator runs in
lock-step: it steps as soon as every active Defender's command for t has arrived (or after
``lockstep_timeout_s`` of wall time), which is as fast as the Defenders allow and makes ROS runs
comparable with headless ones.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.node import Node

from target_protection.core.types import Command
from target_protection.io import messages as msgconv
from target_protection.io import topics
from target_protection.io.messages import Messages, RclpyTypes
from target_protection.ros.process import die_with_launcher, spin_and_shut_down, split_ros_args
from target_protection.sim.scenario import Scenario
from target_protection.sim.world import World

MARKER_PERIOD_TICKS = 10  # 10 Hz scene markers


class TickStats:
    """Per Defender: on-time ticks, and the latency from its odometry's publication to the arrival of
    the last of its two commands for that stamp (wall seconds; late answers included)."""

    HISTORY = 100  # stamps remembered per Defender for answers that come late

    def __init__(self, names: Sequence[str]) -> None:
        self.on_time = dict.fromkeys(names, 0)
        self.late = dict.fromkeys(names, 0)
        self.latency: dict[str, list[float]] = {name: [] for name in names}
        self._sent: dict[str, dict[int, float]] = {name: {} for name in names}  # stamp ns → wall s
        self._halves: dict[str, set[int]] = {name: set() for name in names}  # stamps with one command in

    def sent(self, name: str, stamp: int, wall: float) -> None:
        """Defender ``name``'s odometry stamped ``stamp`` (ns) was published at ``wall``."""
        sent = self._sent[name]
        sent[stamp] = wall
        if len(sent) > self.HISTORY:
            oldest = next(iter(sent))  # insertion order is stamp order
            del sent[oldest]
            self._halves[name].discard(oldest)

    def command(self, name: str, stamp: int, wall: float) -> None:
        """One of Defender ``name``'s two commands for ``stamp`` arrived at ``wall``."""
        halves = self._halves[name]
        if stamp not in halves:
            halves.add(stamp)
        elif stamp in self._sent[name]:
            halves.discard(stamp)
            self.latency[name].append(wall - self._sent[name][stamp])

    def summary(self) -> dict[str, Any]:
        result: dict[str, Any] = {}
        for name in self.on_time:
            ticks = self.on_time[name] + self.late[name]
            latency = np.asarray(self.latency[name]) * 1e3
            result[name] = {
                "ticks": ticks,
                "on_time_fraction": self.on_time[name] / ticks if ticks else None,
                "latency_median_ms": float(np.median(latency)) if latency.size else None,
                "latency_p99_ms": float(np.percentile(latency, 99)) if latency.size else None,
                "latency_max_ms": float(latency.max()) if latency.size else None,
            }
        return result


class EmulatorNode(Node):  # type: ignore[misc]
    def __init__(self, scenario: Scenario, seed: int, *, rate: float = 1.0, lockstep_timeout_s: float = 2.0,
                 context: Context | None = None) -> None:
        super().__init__("emulator", context=context)
        self.world = World(scenario, seed)
        self.rate = rate
        self.finished = False
        self.stats = TickStats(self.world.defender_names)
        self._lockstep_timeout = lockstep_timeout_s
        self._messages = Messages(RclpyTypes())
        types = RclpyTypes()
        self._types = types

        def publisher(topic: topics.Topic, ns: str = "") -> Any:
            return self.create_publisher(types.get(topic.type_name), topics.topic_name(topic, ns),
                                         topics.rclpy_qos(topic.qos))

        self._truth = {t.name: publisher(t) for t in topics.TRUTH_TOPICS if not t.per_defender}
        self._markers = self.create_publisher(types.get("visualization_msgs/msg/MarkerArray"), "/truth/markers",
                                              topics.rclpy_qos(topics.QosKind.RELIABLE))
        self._out: dict[str, dict[str, Any]] = {}
        self._positions: dict[str, dict[int, Any]] = {}
        self._velocities: dict[str, dict[int, Any]] = {}
        for name in self.world.defender_names:
            own = [t for t in topics.DEFENDER_TOPICS if t.direction is topics.Direction.IN]
            own += [t for t in topics.TRUTH_TOPICS if t.per_defender]
            self._out[name] = {t.name: publisher(t, name) for t in own}
            self._positions[name], self._velocities[name] = {}, {}
            for topic, store in ((topics.CMD_POSITION, self._positions[name]),
                                 (topics.CMD_VELOCITY, self._velocities[name])):
                self.create_subscription(types.get(topic.type_name), topics.topic_name(topic, name),
                                         lambda m, s=store, n=name: self._on_command(n, s, m),
                                         topics.rclpy_qos(topic.qos))
        self._published_at = 0.0
        self._active = set(self.world.active_defenders())
        self._events = 0
        self._started = False
        # At rate > 0 the timer is the tick schedule itself (rcl timers keep a fixed phase and skip
        # missed periods); in lock-step it only polls the start and the timeout.
        self._period = 0.0 if rate == 0 else self.world.dt / rate
        self._due = 0.0  # wall time the next scheduled tick is due, s
        self._timer = self.create_timer(0.001 if rate == 0 else self._period, self._on_timer)

    # ---------------------------------------------------------------- commands
    def _on_command(self, name: str, store: dict[int, Any], message: Any) -> None:
        if name not in self._active:
            return  # a lost Defender whose process still runs: nothing would ever consume its commands
        stamp = msgconv.to_nanoseconds(msgconv.stamp_of(message))
        store[stamp] = message
        self.stats.command(name, stamp, time.perf_counter())
        now = msgconv.to_nanoseconds(self.world.t)
        if self.rate == 0 and self._started and stamp == now and self._all_commands_in(now):
            self._tick()

    def _all_commands_in(self, now: int) -> bool:
        return all(now in self._positions[n] and now in self._velocities[n] for n in self.world.active_defenders())

    def _ready(self) -> bool:
        """Every Defender subscribes to its odometry and publishes commands (DDS matched)."""
        return all(self.count_subscribers(topics.topic_name(topics.ODOM, n)) > 0
                   and self.count_publishers(topics.topic_name(topics.CMD_POSITION, n)) > 0
                   for n in self.world.defender_names)

    def _on_timer(self) -> None:
        now = time.perf_counter()
        if not self._started:
            # The world starts once every Defender is there, so that none misses its first samples.
            if self._ready():
                self._started = True
                self._publish_state()
                self._timer.reset()  # the first tick a whole period after the first state
                self._due = now + self._period
            return
        if self.rate == 0:
            if now - self._published_at >= self._lockstep_timeout:
                self._tick()
            return
        self._tick()
        if now - self._due > 0.5 * self._period:
            # This tick came late (a busy machine): restart the schedule from now, so that the
            # Defenders get a whole period for their answer instead of a catch-up tick right away.
            self._timer.reset()
            self._due = now
        self._due += self._period

    def _tick(self) -> None:
        if self.finished:
            return
        now = msgconv.to_nanoseconds(self.world.t)
        commands: dict[str, Command] = {}
        for name in self.world.active_defenders():
            positions, velocities = self._positions[name], self._velocities[name]
            if now in positions and now in velocities:
                commands[name] = msgconv.to_command(positions[now], velocities[now])
                self.stats.on_time[name] += 1
            else:
                self.stats.late[name] += 1
            for store in (positions, velocities):
                for stamp in [s for s in store if s <= now]:
                    del store[stamp]
        self.world.step(commands)
        self._active = set(self.world.active_defenders())
        self._publish_state()
        if self.world.outcome is not None:
            self.finished = True
            document = {"event": "outcome", "outcome": self.world.outcome, "t": self.world.t}
            self._truth[topics.TRUTH_EVENTS.name].publish(self._messages.string(json.dumps(document)))

    # ---------------------------------------------------------------- state
    def _publish_state(self) -> None:
        """``/clock``, then every Defender's inputs (the time-critical part: each Defender's deadline is
        the next tick), then the ground truth and the scene."""
        world, m = self.world, self._messages
        t = world.t
        self._truth[topics.CLOCK_TOPIC.name].publish(m.clock(t))
        stamp = msgconv.to_nanoseconds(t)
        for name in world.active_defenders():
            out = self._out[name]
            # Scans before odometry, friendlies last: the Defender then steps this tick with this tick's scan.
            for scan in world.scans(name):
                ground, intruder, friendlies = m.scan(scan, f"{name}/base_link")
                if ground is not None:
                    out[topics.SENSING_TARGET_GROUND.name].publish(ground)
                if intruder is not None:
                    out[topics.SENSING_INTRUDER.name].publish(intruder)
                out[topics.SENSING_FRIENDLIES.name].publish(friendlies)
            out[topics.ODOM.name].publish(m.odometry(world.odometry(name), f"{name}/odom", f"{name}/base_link"))
            self.stats.sent(name, stamp, time.perf_counter())
        truth = world.truth
        self._truth[topics.TRUTH_TARGET_GROUND.name].publish(m.nav_odometry(
            msgconv.planar_body_content(t, truth.ground_position, truth.ground_heading, truth.ground_speed,
                                        truth.ground_yaw_rate), "world", "target_ground"))
        if truth.intruder_present:
            self._truth[topics.TRUTH_INTRUDER.name].publish(m.nav_odometry(
                msgconv.moving_point_content(t, truth.intruder_position, truth.intruder_velocity), "world",
                "intruder"))
        for event_t, event in world.event_log[self._events:]:
            document = {"event": event, "t": event_t}
            self._truth[topics.TRUTH_EVENTS.name].publish(m.string(json.dumps(document)))
        self._events = len(world.event_log)
        index = {name: i for i, name in enumerate(world.defender_names)}
        for name in world.active_defenders():
            out, i = self._out[name], index[name]
            out[topics.TRUTH_POSE.name].publish(m.pose_stamped(
                msgconv.pose_content(t, truth.defender_positions[i], float(truth.defender_yaws[i])), "world"))
            out[topics.TRUTH_ODOM_FROM_WORLD.name].publish(m.transform_stamped(
                msgconv.transform_content(t, truth.odom_from_world[i]), topics.frame("{ns}/odom", name), "world"))
        if world.tick % MARKER_PERIOD_TICKS == 0:
            self._markers.publish(self._scene_markers(truth))
        self._published_at = time.perf_counter()

    def _scene_markers(self, truth: Any) -> Any:
        Marker = self._types.get("visualization_msgs/msg/Marker")
        MarkerArray = self._types.get("visualization_msgs/msg/MarkerArray")
        header = self._messages.header(truth.t, "world")
        bodies = [("target_ground", truth.ground_position, (0.1, 0.8, 0.1), 0.3)]
        if truth.intruder_present:
            bodies.append(("intruder", truth.intruder_position, (0.9, 0.1, 0.1), 0.15))
        for name, position in zip(self.world.defender_names, truth.defender_positions, strict=True):
            if np.isfinite(position).all():
                bodies.append((name, position, (0.1, 0.3, 0.9), 0.12))
        markers = []
        for ident, (name, position, colour, size) in enumerate(bodies):
            marker = Marker()
            marker.header = header
            marker.ns = name
            marker.id = ident
            marker.type = Marker.SPHERE
            marker.action = Marker.ADD
            marker.pose.position.x, marker.pose.position.y, marker.pose.position.z = (float(v) for v in position)
            marker.pose.orientation.w = 1.0
            marker.scale.x = marker.scale.y = marker.scale.z = size
            marker.color.r, marker.color.g, marker.color.b = colour
            marker.color.a = 1.0
            markers.append(marker)
        return MarkerArray(markers=markers)


def spin_until_finished(node: EmulatorNode, executor: Any, wall_timeout_s: float | None = None) -> None:
    """Spin until the scenario's outcome (or the wall timeout) and a last flush of its messages."""
    started = time.monotonic()
    while rclpy.ok(context=node.context) and not node.finished:
        executor.spin_once(timeout_sec=0.1)
        if wall_timeout_s is not None and time.monotonic() - started > wall_timeout_s:
            break
    for _ in range(20):
        executor.spin_once(timeout_sec=0.01)


def main(argv: Sequence[str] | None = None) -> int:
    """``emulator_node --scenario paper --seed 0 [--rate 1] [--stats FILE] [--param KEY=VALUE ...]``.

    Exit status 2 for invalid input (a bad option, scenario or parameter), before ROS is started."""
    import argparse
    import math

    from target_protection.core.validation import ParameterError
    from target_protection.sim.scenario import available_scenarios, load_scenario, parse_overrides

    die_with_launcher()
    own, ros_args = split_ros_args(argv)
    parser = argparse.ArgumentParser(prog="emulator_node", description="The simulated lab on ROS 2.")
    parser.add_argument("--scenario", default="paper", metavar="NAME_OR_PATH",
                        help=f"scenario name ({', '.join(available_scenarios())}: config/scenarios/NAME.yaml) "
                             "or a YAML path (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, metavar="N",
                        help="random seed of the run (an integer >= 0; default: %(default)s)")
    parser.add_argument("--rate", type=float, default=1.0, metavar="R",
                        help="sim seconds per wall second (0: lock-step; default: %(default)s)")
    parser.add_argument("--stats", metavar="FILE", help="write per-Defender tick statistics (JSON) here at the end")
    parser.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                        help="override a scenario parameter by dotted key (VALUE is YAML); repeatable")
    options = parser.parse_args(own)
    if options.seed < 0:
        print(f"emulator_node: error: --seed must be >= 0, got {options.seed}", file=sys.stderr)
        return 2
    if not (math.isfinite(options.rate) and options.rate >= 0):
        print(f"emulator_node: error: --rate must be a finite number >= 0, got {options.rate!r}", file=sys.stderr)
        return 2
    try:
        scenario = load_scenario(options.scenario, parse_overrides(options.param))
    except (ParameterError, FileNotFoundError) as error:
        print(f"emulator_node: error: {error}", file=sys.stderr)
        return 2
    rclpy.init(args=["emulator_node", *ros_args])
    node = EmulatorNode(scenario, options.seed, rate=options.rate)

    def write_stats() -> None:
        if options.stats:
            Path(options.stats).write_text(json.dumps(node.stats.summary(), indent=2) + "\n")

    spin_and_shut_down(node, lambda executor: spin_until_finished(node, executor), write_stats, events=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
