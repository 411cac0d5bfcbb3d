"""``target-protection swarm``: the emulator and one OS process per Defender, recorded to a bag.

The children run in an isolated DDS domain on localhost (a fresh ``ROS_DOMAIN_ID``,
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``). This process records every topic of the table from raw
CDR subscriptions (the offered QoS profiles go into the bag's metadata), waits for the emulator's
outcome event, then stops every child: SIGINT, then SIGTERM, then SIGKILL, each after a grace period.
Children set ``PR_SET_PDEATHSIG`` (:func:`~target_protection.ros.process.die_with_launcher`) so that none
outlives a crashed launcher. Metrics and figures are then computed from the bag with the same code as
``simulate``.

Defender loss (scenario ``loss``): the emulator removes a lost Defender's vehicle at its loss time (sim
time) and announces it on ``/truth/events`` (``removed:<name>``); on that event the launcher kills the
Defender's process with SIGKILL, as an abrupt crash, and no longer expects it to run. The others learn
of the loss only by no longer seeing it.

CPU per process (``cpu`` in the launch record) is measured over the simulated run only — from the
first ``/clock`` message to the outcome — as the share of one core each child used (user + system
time from ``/proc/<pid>/stat``), so process start-up (imports, DDS discovery) does not count.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import domain_coordinator
import rclpy
from rclpy.context import Context
from rclpy.executors import Executor
from rclpy.experimental.events_executor import EventsExecutor
from rclpy.node import Node

from target_protection.io import messages as msgconv
from target_protection.io import topics
from target_protection.io.bag import BagRecorder
from target_protection.io.messages import RclpyTypes
from target_protection.io.params_file import write_params_file
from target_protection.ros.process import LAUNCHER_PID_ENV
from target_protection.sim.scenario import Scenario

_GRACE_S = 3.0


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of a live process, s (Linux ``/proc``); None once it is gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat.rsplit(")", 1)[1].split()  # after "pid (comm)": fields 3 … of proc(5)
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class CpuMeter:
    """Share of one core used by each of a set of processes between :meth:`start` and :meth:`stop`."""

    def __init__(self, pids: dict[str, int]) -> None:
        self.pids = pids
        self._start: dict[str, float | None] = {}
        self._started_wall = 0.0

    @property
    def started(self) -> bool:
        return bool(self._start)

    def start(self) -> None:
        self._started_wall = time.monotonic()
        self._start = {label: cpu_seconds(pid) for label, pid in self.pids.items()}

    def stop(self) -> dict[str, float | None]:
        """{label: CPU fraction of one core}; None for a process that ended in between (a lost Defender)."""
        wall = time.monotonic() - self._started_wall
        shares: dict[str, float | None] = {}
        for label, pid in self.pids.items():
            before, after = self._start.get(label), cpu_seconds(pid)
            shares[label] = (after - before) / wall if before is not None and after is not None and wall > 0 else None
        return shares


class RecorderNode(Node):  # type: ignore[misc]
    """Writes every message of the topic table, raw, into a :class:`BagRecorder`, at sim time."""

    def __init__(self, recorder: BagRecorder, context: Context | None = None) -> None:
        super().__init__("recorder", context=context)
        self.recorder = recorder
        self.outcome: str | None = None
        self.removed: list[tuple[str, float]] = []  # (Defender, sim time s) from removed:<name> events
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

    @property
    def now_s(self) -> float:
        """The latest sim time seen on ``/clock``, s."""
        return self._now_ns / msgconv.NS_PER_S

    def _on_clock(self, message: Any) -> None:
        self._now_ns = max(self._now_ns, message.clock.sec * msgconv.NS_PER_S + message.clock.nanosec)

    def _on_message(self, topic: str, data: bytes) -> None:
        self.recorder.write_raw(topic, data, self._now_ns)
        self.messages += 1

    def _on_event(self, message: Any) -> None:
        document = json.loads(message.data)
        event = str(document.get("event"))
        if event == "outcome":
            self.outcome = str(document["outcome"])
        elif event.startswith("removed:"):
            self.removed.append((event.removeprefix("removed:"), float(document["t"])))


def drain(executor: Executor, recorder: RecorderNode, quiet_s: float = 0.3, limit_s: float = 10.0) -> None:
    """Spin until the recorder has taken no message for ``quiet_s`` (the last ones in flight: a large swarm's
    final tick is many messages), at most ``limit_s`` of wall time."""
    deadline = time.monotonic() + limit_s
    count, quiet_since = recorder.messages, time.monotonic()
    while time.monotonic() - quiet_since < quiet_s and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.02)
        if recorder.messages != count:
            count, quiet_since = recorder.messages, time.monotonic()


@contextlib.contextmanager
def isolated_graph() -> Iterator[tuple[int, Context]]:
    """A DDS domain id for one launch and a private rclpy context in it, discovering on localhost only, as the
    children do; the context is shut down at the end.

    The id comes from ROS's own ``domain_coordinator`` (the one launch_testing uses): 1–100, within the range
    whose DDS ports stay clear of Linux's ephemeral ports, reserved until the end by a socket bound to a port
    of its own, so that launches and tests running side by side (parallel replays) never share a domain and mix
    their traffic."""
    error: OSError | None = None
    with domain_coordinator.domain_id() as domain:
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"  # rcl reads it at init
        context = Context()
        rclpy.init(context=context, domain_id=domain)
        try:
            yield domain, context
        except OSError as raised:  # domain_id() would take it for a taken port and try the next id
            error = raised
        finally:
            rclpy.try_shutdown(context=context)  # type: ignore[attr-defined]
    if error is not None:
        raise error


class Children:
    """The OS processes of one launch: each child in DDS domain ``domain`` on localhost only, its
    stdout and stderr in ``logs/<label>.log``, killed with the launcher (the node's own
    ``PR_SET_PDEATHSIG``, :data:`~target_protection.ros.process.LAUNCHER_PID_ENV`).
    :meth:`stop` ends them all: SIGINT, then SIGTERM, then SIGKILL, each after a grace period."""

    def __init__(self, logs: Path, domain: int) -> None:
        self.logs = logs
        self.env = {**os.environ, "ROS_DOMAIN_ID": str(domain), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
                    LAUNCHER_PID_ENV: str(os.getpid())}
        self.processes: dict[str, subprocess.Popen[bytes]] = {}
        logs.mkdir(parents=True, exist_ok=True)

    def spawn(self, label: str, argv: list[str]) -> None:
        with (self.logs / f"{label}.log").open("wb") as log:
            self.processes[label] = subprocess.Popen(argv, env=self.env, stdout=log, stderr=subprocess.STDOUT)

    def spawn_defender(self, name: str, params_file: Path | None = None) -> None:
        """A ``defender_node`` for Defender ``name`` on sim time, with ``params_file`` if given."""
        ros_args = ["--ros-args", "-p", "use_sim_time:=true"]
        if params_file is not None:
            ros_args += ["--params-file", str(params_file)]
        self.spawn(name, [sys.executable, "-m", "target_protection.ros.defender_node", "--name", name, *ros_args])

    def kill(self, label: str) -> int:
        """SIGKILL one child and reap it; returns its PID."""
        process = self.processes[label]
        process.kill()
        process.wait()
        return process.pid

    def check_running(self, labels: Sequence[str]) -> None:
        """RuntimeError if one of these children has exited."""
        for label in labels:
            process = self.processes[label]
            if process.poll() is not None:
                raise RuntimeError(f"{label} (pid {process.pid}) exited early with status {process.returncode}; "
                                   f"see {self.logs / (label + '.log')}")

    @property
    def pids(self) -> dict[str, int]:
        return {label: p.pid for label, p in self.processes.items()}

    @property
    def exit_codes(self) -> dict[str, int | None]:
        """Exit status per PID (negative: the signal that ended it)."""
        return {str(p.pid): p.returncode for p in self.processes.values()}

    def stop(self) -> None:
        processes = list(self.processes.values())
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
              wall_timeout_s: float | None = None, *, overwrite: bool = False) -> dict[str, Any]:
    """Run the scenario as separate processes, recorded into ``out/bag`` (which must not exist unless
    ``overwrite``: a previous bag there is replaced); returns the launch record (PIDs, stats, outcome, and
    ``killed``: {Defender: {pid, sim_time_s: its loss time, killed_at_sim_s: /clock when killed}})."""
    with isolated_graph() as (domain, context):
        out.mkdir(parents=True, exist_ok=True)
        stats_file = out / "tick_stats.json"
        stats_file.unlink(missing_ok=True)  # a run that fails before writing it must not report the last one's
        children = Children(out / "logs", domain)
        record: dict[str, Any] = {"domain_id": domain, "rate": rate, "killed": {}}
        try:
            with BagRecorder(out / "bag", scenario.defender_names, scenario.name, seed,
                             params=scenario.defender, overwrite=overwrite) as bag:
                recorder = RecorderNode(bag, context=context)
                # The C++ events executor: the recorder takes every message of the run (5× less CPU than
                # the Python executor, measured), leaving the cores to the Defenders and the emulator.
                executor = EventsExecutor(context=context)
                executor.add_node(recorder)
                params_file = write_params_file(scenario.defender, out / "defender_params.yaml")
                for name in scenario.defender_names:
                    children.spawn_defender(name, params_file)
                children.spawn("emulator", [sys.executable, "-m", "target_protection.ros.emulator_node",
                                            "--scenario", scenario_name, "--seed", str(seed), "--rate", str(rate),
                                            "--stats", str(stats_file),
                                            *[arg for item in overrides for arg in ("--param", item)]])
                record["pids"] = children.pids
                cpu = CpuMeter({**children.pids, "launcher": os.getpid()})
                started = time.monotonic()
                emulator = children.processes["emulator"]
                running = list(scenario.defender_names)
                checked = clock_started = 0.0
                while recorder.outcome is None:
                    executor.spin_once(timeout_sec=0.1)
                    if time.monotonic() - checked < 0.1:
                        continue  # the recorder's callbacks first; the children are checked at 10 Hz
                    checked = time.monotonic()
                    if emulator.poll() is not None:
                        break
                    if not cpu.started and recorder.now_s > 0.0:
                        cpu.start()
                        clock_started = time.monotonic()
                    for name, t in recorder.removed:
                        if name in running:
                            running.remove(name)
                            record["killed"][name] = {"pid": children.kill(name), "sim_time_s": t,
                                                      "killed_at_sim_s": recorder.now_s}
                    children.check_running(running)
                    if wall_timeout_s is not None and time.monotonic() - started > wall_timeout_s:
                        raise TimeoutError(f"no outcome after {wall_timeout_s} s of wall time")
                record["cpu"] = cpu.stop() if cpu.started else None
                # The rate the run really had: sim seconds per wall second from the first /clock on.
                record["achieved_rate"] = recorder.now_s / (time.monotonic() - clock_started) if cpu.started else None
                drain(executor, recorder)
                if recorder.outcome is None:
                    raise RuntimeError(f"the emulator exited (code {emulator.poll()}) without an outcome: see "
                                       f"{children.logs / 'emulator.log'}")
                record["outcome"] = recorder.outcome
                record["messages"] = recorder.messages
                record["wall_time_s"] = time.monotonic() - started
                executor.shutdown()
                recorder.destroy_node()  # type: ignore[no-untyped-call]
        finally:
            children.stop()
        record["exit_codes"] = children.exit_codes
        if stats_file.exists():
            record["tick_stats"] = json.loads(stats_file.read_text())
        return record
