"""Defender node: one drone's :class:`~target_protection.core.brain.DefenderBrain` on ROS 2.

The node only converts messages and calls the brain. It subscribes to nothing but its own
namespace's ``odom`` and ``sensing/*`` (and ``/clock`` through ``use_sim_time``), and publishes
``cmd/*``, ``estimate/*`` and ``mission/*`` (topic table: :mod:`target_protection.io.topics`).

Timing: every accepted odometry message is one control tick at its stamp (a refused one — out of
order, a time jump, not finite, a zero orientation: counted — steps nothing and republishes the last
set-point at its stamp, since a lock-stepped emulator waits for one per sample). Before stepping, the node hands
the brain every complete buffered scan: the three sensing topics of a scan share its capture stamp
and may arrive in any order; the emulator publishes ``sensing/friendlies`` last (and for every
scan), so a scan is complete when its friendlies message is in, or at the latest when newer
odometry arrives (the brain processes it at its capture stamp either way). A target point that comes after
its scan was handed over (the topics raced) goes to the brain at the next odometry as a late part, which it
adds at that stamp. A scan stamped more than
:data:`~target_protection.core.brain.MAX_ODOMETRY_GAP_S` ahead of the odometry is handed over at once, and
refused by the brain as from the future. No wall-clock timer drives any logic. The brain's counts of
refused inputs are logged at shutdown.

Parameters: every field of :class:`~target_protection.core.params.DefenderParams` under its dotted
name (``encirclement.k_phi``), declared with a descriptor, loadable from ``config/defender.yaml``
with ``--params-file``. The set is validated at startup (a bad value: a message and exit status 2)
and on every change (refused with the reason, old value kept). Only the controller's sections
(``encirclement.*``, ``neutralization.*``) change at runtime; the others are read-only.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import rclpy
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.context import Context
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node
from rclpy.parameter import Parameter

from target_protection.core.brain import MAX_ODOMETRY_GAP_S, RUNTIME_SECTIONS, DefenderBrain
from target_protection.core.params import DefenderParams
from target_protection.core.types import Command, Phase
from target_protection.core.validation import ParameterError, dotted_to_nested, flatten_dataclass, from_mapping
from target_protection.io import messages as msgconv
from target_protection.io import topics
from target_protection.io.messages import Messages, RclpyTypes
from target_protection.io.params_file import params_file_text, ros_value
from target_protection.ros.process import die_with_launcher, spin_and_shut_down, split_ros_args

_SCAN_WAIT_NS = round(MAX_ODOMETRY_GAP_S * 1e9)
"""A scan stamped this far (ns) past the newest odometry is not waited for: the brain refuses it as from the future."""


def _core_value(value: Any) -> Any:
    return tuple(value) if isinstance(value, (list, tuple)) or hasattr(value, "tolist") else value


class DefenderNode(Node):  # type: ignore[misc]
    """Wraps one DefenderBrain; ``name`` is the Defender (and its namespace)."""

    def __init__(self, name: str, *, context: Context | None = None,
                 parameter_overrides: Sequence[Parameter] | None = None) -> None:
        super().__init__("defender", namespace=topics.check_namespace(name), context=context,
                         parameter_overrides=list(parameter_overrides or []))
        self.defender = name
        defaults = flatten_dataclass(DefenderParams())
        self._keys = frozenset(defaults)  # the brain's parameters (not rclpy's own)
        self._declare_parameters(defaults)
        self.brain = DefenderBrain(self._parameters_from_ros({}))
        changed = {k: v for k, v in flatten_dataclass(self.brain.params).items() if v != defaults[k]}
        self.get_logger().info("parameters differing from the defaults: "
                               + (", ".join(f"{k}={v}" for k, v in changed.items()) or "none"))
        self._messages = Messages(RclpyTypes())
        self._frames = {t: (topics.frame(t.frame_id, name), topics.frame(t.child_frame_id, name))
                        for t in topics.DEFENDER_TOPICS}
        self._pending: dict[int, dict[str, Any]] = {}  # scan stamp (ns) → its sensing messages
        self._published_phase: Phase | None = None
        self._published_transitions = 0
        self._last_command: Command | None = None  # republished at refused odometry (lock-step)
        types = RclpyTypes()
        self._pub = {t.name: self.create_publisher(types.get(t.type_name), t.name, topics.rclpy_qos(t.qos))
                     for t in topics.DEFENDER_TOPICS if t.direction is topics.Direction.OUT}
        sensor = topics.rclpy_qos(topics.QosKind.SENSOR_DATA)
        # Sensing first: the executor serves ready subscriptions in creation order, so a scan that
        # arrived with its tick's odometry is buffered before that odometry steps the brain.
        for topic in (topics.SENSING_TARGET_GROUND, topics.SENSING_INTRUDER, topics.SENSING_FRIENDLIES):
            self.create_subscription(types.get(topic.type_name), topic.name,
                                     lambda message, key=topic.name: self._on_sensing(key, message), sensor)
        self.create_subscription(types.get(topics.ODOM.type_name), topics.ODOM.name, self._on_odometry, sensor)
        self.add_on_set_parameters_callback(self._on_set_parameters)

    # ---------------------------------------------------------------- parameters
    def _declare_parameters(self, defaults: dict[str, Any]) -> None:
        for key, value in defaults.items():
            read_only = key.split(".")[0] not in RUNTIME_SECTIONS
            descriptor = ParameterDescriptor(description=f"DefenderParams.{key} (SI units; see core/params.py)",
                                             read_only=read_only)
            self.declare_parameter(key, ros_value(value), descriptor)

    def _parameters_from_ros(self, changes: dict[str, Any]) -> DefenderParams:
        current = {key: _core_value(self.get_parameter(key).value) for key in self._keys}
        current.update(changes)
        return from_mapping(DefenderParams, dotted_to_nested(current))

    def _on_set_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        changes = {p.name: _core_value(p.value) for p in parameters if p.name in self._keys}
        if not changes:  # rclpy's own (use_sim_time, ...): not the brain's to judge
            return SetParametersResult(successful=True)
        try:
            self.brain.reconfigure(self._parameters_from_ros(changes))
        except ParameterError as error:
            return SetParametersResult(successful=False, reason=str(error))
        return SetParametersResult(successful=True)

    # ---------------------------------------------------------------- inputs
    def _on_sensing(self, key: str, message: Any) -> None:
        stamp = msgconv.to_nanoseconds(msgconv.stamp_of(message))
        self._pending.setdefault(stamp, {})[key] = message

    def _on_odometry(self, message: Any) -> None:
        try:
            odometry = msgconv.to_odometry(message)
        except ValueError:  # a zero or non-finite orientation (a driver not yet initialized): no pose
            self.brain.counters.add("odometry_bad_orientation")
            odometry = None
        if odometry is None or not self.brain.on_odometry(odometry):
            # Refused (counted by the brain): its stamp is no tick to step the brain at, nor evidence
            # that a buffered scan is complete. A lock-stepped world still waits for one set-point per
            # odometry sample: the last one again, at this stamp.
            if self._last_command is not None:
                self._publish_command(replace(self._last_command, stamp=msgconv.stamp_of(message)))
            return
        now = msgconv.to_nanoseconds(odometry.stamp)
        # A scan is complete once its friendlies message (published last, every scan) is in, or once
        # newer odometry shows that nothing more of it can be on the way. One stamped far ahead of the
        # odometry is handed over too, for the brain to refuse (and count) instead of piling up here.
        ready = [s for s, parts in self._pending.items()
                 if s < now or (s == now and "sensing/friendlies" in parts) or s > now + _SCAN_WAIT_NS]
        for stamp in sorted(ready):
            parts = self._pending.pop(stamp)
            self.brain.on_scan(msgconv.to_scan(msgconv.from_nanoseconds(stamp), parts.get("sensing/target_ground"),
                                               parts.get("sensing/intruder"), parts.get("sensing/friendlies")))
        command = self.brain.step(odometry.stamp)
        if command is not None:
            self._last_command = command
            self._publish_command(command)
        self._publish_telemetry(odometry.stamp)

    def log_rejections(self) -> None:
        """Log every input the brain refused and every event it counted, by reason (at shutdown: to the
        console only, /rosout may be gone with the context)."""
        counts = self.brain.rejections()
        rclpy.logging.get_logger(self.get_logger().name).info("rejected inputs and counted events: "
                               + (", ".join(f"{k}={v}" for k, v in sorted(counts.items())) or "none"))

    # ---------------------------------------------------------------- outputs
    def _publish_command(self, command: Command) -> None:
        position, velocity = self._messages.command(command, self._frames[topics.CMD_POSITION][0])
        self._pub["cmd/position"].publish(position)
        self._pub["cmd/velocity"].publish(velocity)

    def _publish_telemetry(self, t: float) -> None:
        telemetry = self.brain.telemetry(t)
        for topic, estimate in ((topics.ESTIMATE_TARGET_GROUND, telemetry.target_ground),
                                (topics.ESTIMATE_INTRUDER, telemetry.intruder)):
            if estimate is not None:
                self._pub[topic.name].publish(self._messages.estimate(estimate, *self._frames[topic]))
        gaps_frame = self._frames[topics.ESTIMATE_PHASE_GAPS][0]
        self._pub[topics.ESTIMATE_PHASE_GAPS.name].publish(
            self._messages.gaps(t, telemetry.gaps, telemetry.n_neighbours, gaps_frame))
        transitions = self.brain.mission.transitions
        for transition in transitions[self._published_transitions:]:
            self._pub[topics.MISSION_TRANSITION.name].publish(self._messages.transition(transition))
            self.get_logger().info(f"{transition.from_phase.value} -> {transition.to_phase.value} "
                                   f"({transition.cause}) at t={transition.t:.2f} s")
        self._published_transitions = len(transitions)
        if telemetry.phase is not self._published_phase:
            self._pub[topics.MISSION_PHASE.name].publish(self._messages.phase(telemetry.phase))
            self._published_phase = telemetry.phase


def main(argv: Sequence[str] | None = None) -> int:
    """``defender_node --name d1 [--ros-args --params-file config/defender.yaml ...]``."""
    import argparse

    die_with_launcher()
    own, ros_args = split_ros_args(argv)
    parser = argparse.ArgumentParser(prog="defender_node", description="One Defender's node (its own namespace).")
    parser.add_argument("--name", help="Defender name and namespace, e.g. d1")
    parser.add_argument("--dump-params", action="store_true", help="print the default --params-file and exit")
    options = parser.parse_args(own)
    if options.dump_params:
        print(params_file_text(), end="")
        return 0
    if not options.name:
        parser.error("--name is required")
    rclpy.init(args=["defender", *ros_args])
    try:
        node = DefenderNode(options.name, parameter_overrides=[Parameter("use_sim_time", value=True)])
    except (ParameterError, InvalidParameterTypeException, InvalidParameterValueException) as error:
        print(f"defender_node {options.name}: invalid parameter: {error}", file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    spin_and_shut_down(node, lambda executor: executor.spin(), node.log_rejections)
    return 0


if __name__ == "__main__":
    sys.exit(main())
