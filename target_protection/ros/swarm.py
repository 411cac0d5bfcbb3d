"""``target-protection swarm``: the emulator and one OS process per Defender, recorded to a bag.

The children run in an isolated DDS domain on localhost (a fresh ``ROS_DOMAIN_ID``,
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``). This process records every topic of the table from raw
CDR subscriptions (the offered QoS profiles go into the bag's metadata), waits for the emulator's
outcome event, then stops every child: SIGINT, then SIGTERM, then SIGKILL, each after a grace period.
Children also get ``PR_SET_PDEATHSIG`` so that none outlives a crashed launcher. Metrics and figures
are then computed from the bag with the same code as ``simulate``.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

from target_protection.io import messages as msgconv
from target_protection.io import topics
from target_protection.io.bag import BagRecorder
from target_protection.io.messages import RclpyTypes
from target_protection.sim.scenario import Scenario

_GRACE_S = 3.0


class RecorderNode(Node):  # type: ignore[misc]
    """Writes every message of the topic table, raw, into a :class:`BagRecorder`, at sim time."""

    def __init__(self, recorder: BagRecorder, context: Context | None = None) -> None:
        super().__init__("recorder", context=context)
        self.recorder = recorder
        self.outcome: str | None = None
        self.messages = 0
        self._now_ns = 0
        types = RclpyTypes()
        for name, topic, _ in topics.bag_topics(recorder.defenders):
            self.create_subscription(types.get(topic.type_name), name, functools.partial(self._on_message, name),
                                     topics.rclpy_qos(topic.qos), raw=True)
        # The outcome event is also read decoded, to know when the run has ended.
        self.create_subscription(types.get(topics.STRING), topics.TRUTH_EVENTS.name, self._on_event,
                                 topics.rclpy_qos(topics.TRUTH_EVENTS.qos))
        self.create_subscription(types.get(topics.CLOCK), topics.CLOCK_TOPIC.name, self._on_clock,
                                 topics.rclpy_qos(topics.CLOCK_TOPIC.qos))

    def _on_clock(self, message: Any) -> None:
        self._now_ns = max(self._now_ns, message.clock.sec * msgconv.NS_PER_S + message.clock.nanosec)

    def _on_message(self, topic: str, data: bytes) -> None:
        self.recorder.write_raw(topic, data, self._now_ns)
        self.messages += 1

    def _on_event(self, message: Any) -> None:
        document = json.loads(message.data)
        if document.get("event") == "outcome":
            self.outcome = str(document["outcome"])


def _die_with_parent() -> None:
    """In the child, before exec: get SIGTERM when the launcher dies (Linux prctl PR_SET_PDEATHSIG)."""
    libc = ctypes.CDLL(None)
    libc.prctl(1, signal.SIGTERM)


def _stop(processes: Sequence[subprocess.Popen[bytes]]) -> None:
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        alive = [p for p in processes if p.poll() is None]
        if not alive:
            return
        for process in alive:
            process.send_signal(sig)
        deadline = time.monotonic() + _GRACE_S
        for process in alive:
            with contextlib.suppress(subprocess.TimeoutExpired):
                process.wait(timeout=max(0.0, deadline - time.monotonic()))


def run_swarm(scenario_name: str, overrides: Sequence[str], scenario: Scenario, seed: int, out: Path, rate: float,
              wall_timeout_s: float | None = None) -> dict[str, Any]:
    """Run the scenario as separate processes; returns the launch record (PIDs, stats, outcome)."""
    domain = 100 + os.getpid() % 100
    env = {**os.environ, "ROS_DOMAIN_ID": str(domain), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    out.mkdir(parents=True, exist_ok=True)
    stats_file = out / "tick_stats.json"
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    python = sys.executable
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    processes: list[subprocess.Popen[bytes]] = []
    record: dict[str, Any] = {"domain_id": domain, "rate": rate}
    try:
        with BagRecorder(out / "bag", scenario.defender_names, scenario.name, seed,
                         params=scenario.defender) as bag:
            recorder = RecorderNode(bag, context=context)
            executor = SingleThreadedExecutor(context=context)
            executor.add_node(recorder)

            def spawn(label: str, argv: list[str]) -> None:
                log = (logs / f"{label}.log").open("wb")
                processes.append(subprocess.Popen(argv, env=env, stdout=log, stderr=subprocess.STDOUT,
                                                  preexec_fn=_die_with_parent))

            for name in scenario.defender_names:
                spawn(name, [python, "-m", "target_protection.ros.defender_node", "--name", name,
                             "--ros-args", "-p", "use_sim_time:=true"])
            spawn("emulator", [python, "-m", "target_protection.ros.emulator_node", "--scenario", scenario_name,
                               "--seed", str(seed), "--rate", str(rate), "--stats", str(stats_file),
                               *[arg for item in overrides for arg in ("--param", item)]])
            record["pids"] = {label: p.pid for label, p in zip([*scenario.defender_names, "emulator"], processes,
                                                               strict=True)}
            started = time.monotonic()
            emulator = processes[-1]
            while recorder.outcome is None and emulator.poll() is None:
                executor.spin_once(timeout_sec=0.1)
                crashed = [p for p in processes[:-1] if p.poll() is not None]
                if crashed:
                    raise RuntimeError(f"a Defender process exited early (pid {crashed[0].pid}); see {logs}")
                if wall_timeout_s is not None and time.monotonic() - started > wall_timeout_s:
                    raise TimeoutError(f"no outcome after {wall_timeout_s} s of wall time")
            for _ in range(50):  # the last messages in flight
                executor.spin_once(timeout_sec=0.02)
            record["outcome"] = recorder.outcome
            record["messages"] = recorder.messages
            record["wall_time_s"] = time.monotonic() - started
            executor.shutdown()
            recorder.destroy_node()  # type: ignore[no-untyped-call]
    finally:
        _stop(processes)
        rclpy.try_shutdown(context=context)  # type: ignore[attr-defined]
    record["exit_codes"] = {str(p.pid): p.returncode for p in processes}
    if stats_file.exists():
        record["tick_stats"] = json.loads(stats_file.read_text())
    return record
