"""ROS 2 nodes on a live graph: a private rclpy Context, a unique domain id, localhost discovery."""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter

from target_protection.analysis.metrics import compute_metrics
from target_protection.analysis.runlog import world_to_odom
from target_protection.io.bag import read_log
from target_protection.ros.defender_node import DefenderNode
from target_protection.ros.emulator_node import EmulatorNode, spin_until_finished
from target_protection.ros.swarm import isolated_graph
from target_protection.sim.scenario import load_scenario, parse_overrides

# A quick attack: Target 2 starts 4.2 m out at t = 6 s (the yellow zone is 3.5 m).
SHORT = {"duration_s": 40.0, "intruder.attack_start_s": 6.0, "intruder.start_distance_m": 4.2}
SEED = 1003
ALLOWED_OUTSIDE = {"/clock", "/parameter_events"}


@pytest.fixture
def context() -> Iterator[Context]:
    with isolated_graph() as (_, ctx):
        yield ctx


def _graph(context: Context) -> tuple[EmulatorNode, list[DefenderNode], SingleThreadedExecutor]:
    scenario = load_scenario("paper", SHORT)
    emulator = EmulatorNode(scenario, SEED, rate=0, context=context)
    defenders = [DefenderNode(name, context=context, parameter_overrides=[Parameter("use_sim_time", value=True)])
                 for name in emulator.world.defender_names]
    executor = SingleThreadedExecutor(context=context)
    for node in (emulator, *defenders):
        executor.add_node(node)
    return emulator, defenders, executor


def test_in_process_swarm_neutralizes_with_accurate_estimates(context: Context) -> None:
    emulator, defenders, executor = _graph(context)
    try:
        spin_until_finished(emulator, executor, wall_timeout_s=240)
        assert emulator.world.outcome == "neutralized"
        for node in defenders:
            phases = [tr.to_phase.value for tr in node.brain.mission.transitions]
            # In order; a Defender still arriving when the collapse begins goes from TRANSITION straight to it.
            collapse = phases.index("NEUTRALIZATION")
            assert phases[:2] == ["PHASE1", "TRANSITION"] and phases[2:collapse] in ([], ["PHASE2"]), phases
            assert phases[collapse + 1:] in ([], ["DONE"]), phases
        stats = emulator.stats.summary()
        assert all(s["on_time_fraction"] > 0.99 for s in stats.values())
        # Target 1 estimate in each Defender's own frame against the truth there, at the end of Phase 1.
        truth = emulator.world.truth
        for i, node in enumerate(defenders):
            expected = world_to_odom(truth.odom_from_world[i], truth.ground_position)
            assert np.linalg.norm(node.brain.ground.estimate().position - expected) < 0.1
    finally:
        executor.shutdown()


def test_defenders_subscribe_only_inside_their_namespace(context: Context) -> None:
    emulator, defenders, executor = _graph(context)
    try:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and emulator.world.t < 0.5:
            executor.spin_once(timeout_sec=0.05)
        for node in defenders:
            subscriptions = node.get_subscriber_names_and_types_by_node("defender", f"/{node.defender}")
            names = {name for name, _ in subscriptions}
            assert f"/{node.defender}/odom" in names and f"/{node.defender}/sensing/friendlies" in names
            outside = {n for n in names if not n.startswith(f"/{node.defender}/")} - ALLOWED_OUTSIDE
            assert not outside, f"{node.defender} subscribes outside its namespace: {outside}"
    finally:
        executor.shutdown()


def test_parameters_are_validated_on_change(context: Context) -> None:
    node = DefenderNode("d1", context=context)
    bad = node.set_parameters([Parameter("encirclement.k_phi", value=-2.0)])[0]
    assert not bad.successful and "encirclement.k_phi" in bad.reason
    assert node.get_parameter("encirclement.k_phi").value == pytest.approx(2.1)
    good = node.set_parameters([Parameter("encirclement.k_phi", value=1.5)])[0]
    assert good.successful and node.brain.params.encirclement.k_phi == pytest.approx(1.5)
    assert not node.set_parameters([Parameter("mission.r_detec", value=9.0)])[0].successful
    node.destroy_node()


def test_swarm_runs_one_process_per_defender_and_leaves_none(tmp_path: Path) -> None:
    from target_protection.ros.swarm import run_swarm

    overrides = ["duration_s=8", "intruder.attack_start_s=6", "defender.encirclement.k_omega=1.3"]
    scenario = load_scenario("paper", parse_overrides(overrides))
    record = run_swarm("paper", overrides, scenario, 7, tmp_path, rate=0, wall_timeout_s=120)
    pids = record["pids"]
    # The scenario's Defender parameters reach every Defender process (its startup log lists them).
    for name in scenario.defender_names:
        log_text = (tmp_path / "logs" / f"{name}.log").read_text()
        assert "parameters differing from the defaults:" in log_text and "encirclement.k_omega=1.3" in log_text
        assert "rejected inputs and counted events: " in log_text  # logged as the process shuts down
    assert len(set(pids.values())) == len(pids) == 4 and os.getpid() not in pids.values()
    for pid in pids.values():
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    assert record["outcome"] == "timeout"
    # Lock-step: every Defender worked (CPU > 0) and no process can use more than one core's worth
    # plus measurement slack (it is single-threaded Python plus the DDS threads).
    assert set(record["cpu"]) == {*pids, "launcher"}
    assert all(0.0 < share < 1.5 for share in record["cpu"].values())
    log = read_log(tmp_path / "bag")
    metrics = compute_metrics(log)
    assert metrics["phases"]["phase1"]["duration_s"] > 5.0
    assert all(v is not None and v < 0.06 for v in metrics["phases"]["phase1"]["target_rmse_m"].values())


def test_the_end_of_run_drain_waits_for_the_recorder_to_go_quiet() -> None:
    """drain spins while messages still come in (a big swarm's last tick) and stops once none came for quiet_s;
    a stream that never ends is cut at limit_s."""
    from types import SimpleNamespace

    from target_protection.ros.swarm import drain

    def executor(recorder: SimpleNamespace, arriving: int) -> SimpleNamespace:
        def spin_once(timeout_sec: float) -> None:
            time.sleep(0.001)
            if recorder.spins < arriving:
                recorder.messages += 1
            recorder.spins += 1
        return SimpleNamespace(spin_once=spin_once)

    recorder = SimpleNamespace(messages=0, spins=0)
    started = time.monotonic()
    drain(executor(recorder, 200), recorder, quiet_s=0.05, limit_s=5.0)  # type: ignore[arg-type]
    assert recorder.messages == 200 and time.monotonic() - started < 2.0
    endless = SimpleNamespace(messages=0, spins=0)
    started = time.monotonic()
    drain(executor(endless, 10**9), endless, quiet_s=0.05, limit_s=0.3)  # type: ignore[arg-type]
    assert 0.3 <= time.monotonic() - started < 1.0


def test_launches_side_by_side_get_their_own_domains() -> None:
    """isolated_graph reserves its domain id until the end: a second launch meanwhile (a parallel replay) gets
    another, and the id is free again afterwards; each context is localhost-only and shut down at the end."""
    with isolated_graph() as (first, context):
        assert context.ok() and 1 <= first <= 100  # ROS's safe range: DDS ports below Linux's ephemeral ones
        assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
        with isolated_graph() as (second, _):
            assert second != first
    assert not context.ok()
    with isolated_graph() as (again, _):
        assert again == first


def test_an_os_error_inside_a_launch_is_raised_as_itself() -> None:
    """domain_coordinator takes an OSError at its yield for a port already taken and tries the next id (a
    RuntimeError "generator didn't stop after throw()"); a launch's own OSError (a full disk, a bag path) must
    reach the caller as it is."""
    with pytest.raises(FileNotFoundError, match="no bag here"), isolated_graph() as (_, context):
        assert context.ok()
        raise FileNotFoundError("no bag here")


def test_swarm_fails_when_the_emulator_dies_without_an_outcome(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """An emulator that exits before the run's outcome fails the launch (a RuntimeError naming its log), instead
    of metrics from a partial bag; a tick_stats.json left by an earlier run is not reported as this one's."""
    import sys

    from target_protection.ros import swarm

    spawn = swarm.Children.spawn

    def crashing(self: swarm.Children, label: str, argv: list[str]) -> None:
        spawn(self, label, [sys.executable, "-c", "raise SystemExit(3)"] if label == "emulator" else argv)

    monkeypatch.setattr(swarm.Children, "spawn", crashing)
    (tmp_path / "tick_stats.json").write_text("{}")
    overrides = ["duration_s=4", "intruder.attack_start_s=3"]
    with pytest.raises(RuntimeError, match=r"emulator exited \(code 3\) without an outcome.*emulator.log"):
        swarm.run_swarm("paper", overrides, load_scenario("paper", parse_overrides(overrides)), 7, tmp_path, rate=0,
                        wall_timeout_s=60)
    assert not (tmp_path / "tick_stats.json").exists()


REPO = Path(__file__).resolve().parents[1]


def test_params_file_matches_the_defaults(context: Context) -> None:
    import subprocess
    import sys

    import yaml

    from target_protection.core.params import DefenderParams
    from target_protection.core.validation import from_mapping
    from target_protection.io.params_file import params_file_text

    text = (REPO / "config" / "defender.yaml").read_text()
    assert text == params_file_text(), "regenerate: defender_node --dump-params > config/defender.yaml"
    document = yaml.safe_load(text)["/**"]["ros__parameters"]
    assert from_mapping(DefenderParams, document) == DefenderParams()
    # A bad value in a params file: a clear message and exit status 2 at startup.
    bad = dict(document, encirclement={**document["encirclement"], "k_omega": 0.5})
    path = Path(os.environ.get("TMPDIR", "/tmp")) / f"bad-defender-{os.getpid()}.yaml"
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": bad}}))
    with isolated_graph() as (domain, _):
        result = subprocess.run([sys.executable, "-m", "target_protection.ros.defender_node", "--name", "d1",
                                 "--ros-args", "--params-file", str(path)], capture_output=True, text=True,
                                timeout=60, env={**os.environ, "ROS_DOMAIN_ID": str(domain)})
    path.unlink()
    assert result.returncode == 2
    assert "encirclement.k_omega" in result.stderr


def test_ros_bench_reduces_launch_records_to_the_worst_defender() -> None:
    from target_protection.ros.swarm_bench import highest_on_time_rate, launch_summary

    def record(on_time: tuple[float, float], cpu: tuple[float | None, float],
               achieved: float = 1.0) -> dict[str, object]:
        stats = {name: {"ticks": 100, "on_time_fraction": f, "latency_median_ms": 1.0 + i, "latency_p99_ms": 5.0 * f}
                 for i, (name, f) in enumerate(zip(("d1", "d2"), on_time, strict=True))}
        return {"outcome": "neutralized", "wall_time_s": 10.0, "tick_stats": stats, "achieved_rate": achieved,
                "cpu": {"d1": cpu[0], "d2": cpu[1], "emulator": 0.3, "launcher": 0.2}}

    row = launch_summary(record((0.995, 0.97), (0.2, 0.1)), ["d1", "d2"])
    assert row["on_time_fraction_min"] == 0.97 and row["latency_median_ms_max"] == 2.0
    assert row["latency_p99_ms_max"] == 5.0 * 0.995 and row["defender_cpu_max"] == 0.2
    assert row["defender_cpu_mean"] == pytest.approx(0.15) and row["emulator_cpu"] == 0.3
    lost = launch_summary(record((0.995, 0.999), (None, 0.1)), ["d1", "d2"])  # d1's process is gone
    assert lost["defender_cpu_max"] == lost["defender_cpu_mean"] == 0.1
    rows = {1.0: lost, 2.0: row, 4.0: launch_summary({"tick_stats": {}}, ["d1", "d2"])}
    assert highest_on_time_rate(rows) == 1.0
    assert highest_on_time_rate({2.0: row}) is None
    # On time, but only because the overloaded run slowed down to 1.2 of the 2 asked for: not kept.
    slowed = launch_summary(record((0.995, 0.999), (0.2, 0.1), achieved=1.2), ["d1", "d2"])
    assert slowed["achieved_rate"] == 1.2
    assert highest_on_time_rate({1.0: lost, 2.0: slowed}) == 1.0
