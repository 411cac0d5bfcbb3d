"""Faults (issue 4): Defender loss and re-spacing, spoofed reports, degraded sensing."""

from __future__ import annotations

import itertools
import math
import os
import signal
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from target_protection.analysis.metrics import (
    RESPACING_HOLD_S,
    compute_metrics,
    formation_error_series,
    respacing_time,
    settling_time,
)
from target_protection.analysis.pcrb import initial_covariance, position_bound, transition_matrices
from target_protection.analysis.runlog import ABSENT, PHASE_CODE, RunLog, allocate
from target_protection.core.brain import DefenderBrain
from target_protection.core.params import DefenderParams, TargetFilterParams
from target_protection.core.types import Odometry, Phase
from target_protection.core.validation import ParameterError
from target_protection.sim.runner import run
from target_protection.sim.scenario import Scenario, load_scenario
from target_protection.sim.sensors import RelativeSensor, SensorParams, SpoofParams
from target_protection.sim.world import World

LOSS_S = 2.0
DETECTION_S = 9.0


def _x_deg(t: np.ndarray, excursion: tuple[float, float] | None) -> np.ndarray:
    """Spacing defect x (deg) of the remaining three: 30° at the loss, linearly to 0 at LOSS_S + 4 s,
    plus an 8/√2° excursion (formation error 8°) over ``excursion`` (s)."""
    x = 30.0 * np.clip(1.0 - (t - LOSS_S) / 4.0, 0.0, 1.0)
    if excursion is not None:
        x = np.where((t >= excursion[0]) & (t < excursion[1]), 8.0 / math.sqrt(2.0), x)
    return x


def loss_log(excursion: tuple[float, float] | None = None) -> RunLog:
    """Five Defenders evenly spaced around a static Target 1 in PHASE1; d4 and d5 vanish at LOSS_S.
    From then on the other three sit at 0°, 120° + x, 240° − x (gaps 120 + x, 120 − 2x, 120 + x: a
    formation error of √2·x). At DETECTION_S, d1 leaves PHASE1 (the attack's detection)."""
    samples = 1200
    log = allocate("loss-test", 0, [f"d{i + 1}" for i in range(5)], samples, 0.01)
    log.ground_position[:] = (0.5, -1.0, 0.2)
    log.phase[:] = PHASE_CODE[Phase.PHASE1]
    t = log.t
    x = np.radians(_x_deg(t, excursion))
    spin = 0.3 * t  # the formation turns rigidly: gaps are what counts
    before = t < LOSS_S - 1e-9
    angles = np.empty((samples, 5))
    angles[:] = 2.0 * np.pi * np.arange(5) / 5.0
    angles[~before, 0] = 0.0
    angles[~before, 1] = 2.0 * np.pi / 3.0 + x[~before]
    angles[~before, 2] = 4.0 * np.pi / 3.0 - x[~before]
    angles += spin[:, None]
    log.defender_position[..., 0] = 0.5 + 0.5 * np.cos(angles)
    log.defender_position[..., 1] = -1.0 + 0.5 * np.sin(angles)
    log.defender_position[..., 2] = 0.7
    for i in (3, 4):
        log.defender_position[~before, i] = np.nan
        log.phase[~before, i] = ABSENT
    log.phase[t >= DETECTION_S - 1e-9, 0] = PHASE_CODE[Phase.TRANSITION]
    log.events = {"removed:d4": LOSS_S, "removed:d5": LOSS_S}
    return log


def test_formation_error_series_of_a_known_formation() -> None:
    log = loss_log()
    error = formation_error_series(log)
    t = log.t
    after = (t >= LOSS_S) & (t < DETECTION_S - 1e-9)
    np.testing.assert_allclose(error[after], math.sqrt(2.0) * _x_deg(t[after], None), atol=1e-9)
    assert np.allclose(error[t < LOSS_S - 1e-9], 0.0, atol=1e-9)  # five evenly spaced
    assert np.isnan(error[t >= DETECTION_S - 1e-9]).all()  # not every active Defender in PHASE1


def test_respacing_time_known_answers() -> None:
    # √2·x <= 5° from t = LOSS_S + 4·(1 − 5/(30√2)) = LOSS_S + 3.5286 s: the next 10 ms sample.
    settle = 4.0 * (1.0 - 5.0 / (30.0 * math.sqrt(2.0)))
    assert respacing_time(loss_log()) == pytest.approx(math.ceil(settle * 100.0) / 100.0, abs=1e-9)
    # An 8° excursion 1.47 s after settling: the hold was met, the answer stands.
    assert respacing_time(loss_log((7.0, 7.3))) == pytest.approx(3.53, abs=1e-9)
    # An excursion 0.67 s after settling breaks the hold: re-spaced when it ends (6.5 s).
    assert respacing_time(loss_log((6.2, 6.5))) == pytest.approx(6.5 - LOSS_S, abs=1e-9)
    # An excursion that ends too close to the detection still counts: the window ends there.
    assert respacing_time(loss_log((5.8, DETECTION_S - 0.3))) == pytest.approx(DETECTION_S - 0.3 - LOSS_S, abs=1e-9)
    # Never re-spaced before the swarm leaves Phase 1.
    assert respacing_time(loss_log((5.8, DETECTION_S + 1.0))) is None
    no_loss = loss_log()
    no_loss.events = {}
    assert respacing_time(no_loss) is None
    assert RESPACING_HOLD_S == 1.0


def test_settling_time_windows() -> None:
    t = np.arange(10, dtype=np.float64)
    error = np.array([np.nan, 9.0, 2.0, 9.0, 2.0, 2.0, 2.0, np.nan, 9.0, 9.0])
    assert settling_time(t, error, 5.0, 0.0) == 4.0  # "for good": the window ends at t = 7 (NaN)
    assert settling_time(t, error, 5.0, 0.0, hold_s=1.0) == 2.0  # 2 → 3 lasts 1 s
    assert settling_time(t, error, 5.0, 0.0, hold_s=1.5) == 4.0
    assert settling_time(t, error, 5.0, 4.0) == 0.0  # within bounds from the start on
    assert settling_time(t, error, 5.0, 7.5) is None  # never within bounds
    assert settling_time(t, np.full(10, np.nan), 5.0, 0.0) is None


# ------------------------------------------------------------------------------------------ loss, headless

def test_loss_scenario_respaces_within_15_s_and_keeps_containment() -> None:
    scenario = load_scenario("loss", {"duration_s": 54.0, "intruder.enabled": False})
    assert scenario.n_defenders == 5 and scenario.loss.times_s == (40.0, 40.0)
    log = run(scenario, 0).log
    metrics = compute_metrics(log)
    assert log.events["removed:d2"] == log.events["removed:d4"] == 40.0
    for name in ("d2", "d4"):
        i = log.defenders.index(name)
        assert (log.phase[log.t >= 40.0, i] == ABSENT).all() and np.isnan(log.defender_position[-1, i]).all()
    respacing = metrics["respacing_time_s"]
    assert respacing is not None and 0.0 < respacing <= 15.0
    # Independent check of the claim: from then on three Defenders about 120° apart for >= the hold.
    error = formation_error_series(log)
    settled = (log.t >= 40.0 + respacing) & (log.t < 40.0 + respacing + RESPACING_HOLD_S)
    assert (error[settled] <= 5.0).all()
    phase1 = metrics["phases"]["phase1"]
    # Until a lost neighbour is confirmed (phase_filter.missing_scans scans, ~0.8 s) the Defender next to
    # it steers by the old gap: seed 0 keeps 0.978; the >= 0.99 target holds over seeds 0-19 (0.9925).
    assert phase1["containment_fraction"] >= 0.97
    assert metrics["collisions"] == 0


# ------------------------------------------------------------------------------------------ spoofing

def _sensor(spoof: SpoofParams, noise: float = 0.0) -> RelativeSensor:
    params = SensorParams(noise_std=noise, spoof=spoof)
    params.validate()
    rng = [np.random.default_rng(k) for k in range(4)]
    return RelativeSensor(params, 0.01, rng[0], rng[1], rng[2], rng[3])


def test_fake_intruder_reports_sit_at_the_offset_from_target_1() -> None:
    spoof = SpoofParams(intruder_starts_s=(1.0, 2.0), intruder_scans=(1, 2), intruder_offset_m=(1.5, -0.5, 0.6))
    sensor = _sensor(spoof)
    relative = np.array([[2.0, 1.0, -0.5], [0.3, 0.4, 0.0]])  # Target 1, one friendly (world, − self)
    yaw = 0.7
    c, s = math.cos(yaw), math.sin(yaw)
    seen = []
    for stamp in np.arange(0.0, 3.01, 0.1):
        scan = sensor.capture(float(stamp), relative, c, s, has_intruder=False)
        if scan.intruder is not None:
            seen.append(round(float(stamp), 1))
            fake_world = relative[0] + (1.5, -0.5, 0.6)
            expected = (c * fake_world[0] + s * fake_world[1], -s * fake_world[0] + c * fake_world[1], fake_world[2])
            np.testing.assert_allclose(scan.intruder, expected, atol=1e-12)
        assert scan.target_ground is not None and len(scan.friendlies) == 1
    assert seen == [1.0, 2.0, 2.1]
    assert sensor.injected == {"intruder": 3, "target_ground": 0}


def test_fake_target_1_stream_replaces_every_kth_report_with_a_teleporting_ghost() -> None:
    sensor = _sensor(SpoofParams(ground_stream_s=(1.0, 2.0), ground_every=3, ground_jump_m=(1.0, 2.0)))
    relative = np.array([[2.0, 1.0, -0.5]])
    jumps, stamps = [], []
    for stamp in np.arange(0.0, 3.0, 0.1):
        scan = sensor.capture(float(stamp), relative, 1.0, 0.0, has_intruder=False)
        assert scan.target_ground is not None
        jump = scan.target_ground - relative[0]
        if np.linalg.norm(jump) > 1e-12:
            jumps.append(jump)
            stamps.append(round(float(stamp), 1))
    assert stamps == [1.0, 1.3, 1.6, 1.9]
    sizes = np.linalg.norm(jumps, axis=1)
    assert ((sizes >= 1.0) & (sizes <= 2.0)).all()
    assert min(np.linalg.norm(a - b) for a, b in itertools.pairwise(jumps)) > 0.1  # a new place each time
    assert sensor.injected["target_ground"] == 4


def test_spoof_parameters_are_validated() -> None:
    with pytest.raises(ParameterError, match=r"sensors\.spoof\.intruder_scans"):
        load_scenario("paper", {"sensors.spoof.intruder_starts_s": [1.0], "sensors.spoof.intruder_scans": [1, 2]})
    with pytest.raises(ParameterError, match=r"sensors\.spoof\.intruder_scans\[0\]"):
        load_scenario("paper", {"sensors.spoof.intruder_starts_s": [1.0], "sensors.spoof.intruder_scans": [0]})
    with pytest.raises(ParameterError, match=r"sensors\.spoof\.ground_every"):
        load_scenario("paper", {"sensors.spoof.ground_every": 0})
    with pytest.raises(ParameterError, match=r"sensors\.spoof\.defenders"):
        World(load_scenario("paper", {"sensors.spoof.defenders": ["d9"]}), 0)


def _spoof_run(overrides: dict[str, object]) -> tuple[RunLog, dict[str, dict[str, int]]]:
    scenario = load_scenario("spoof", {"duration_s": 31.0, "intruder.enabled": False, **overrides})
    worlds: list[World] = []
    log = run(scenario, 3, on_tick=lambda world, brains, commands: worlds.append(world) if not worlds else None).log
    return log, worlds[0].spoof_injected()


def test_spoofed_target_2_single_and_bursts_never_leave_phase_1_and_the_stream_is_gated() -> None:
    """The ghost stream is gated and never restarts Target 1's track, which stays on the target (before,
    two ghosts in a hold's exit window restarted it at 1.5–17 m/s and it re-initialized onto ghosts)."""
    log, injected = _spoof_run({})
    assert all(counts == {"intruder": 5, "target_ground": 30} for counts in injected.values())
    assert {tr["to"] for tr in log.transitions} == {"PHASE1"}  # takeoff only: never pulled away
    assert (log.phase[log.t > 5.0] == PHASE_CODE[Phase.PHASE1]).all()
    metrics = compute_metrics(log)
    rejected = metrics["rejected_inputs"]
    gated = {name: counts.get("target_ground.gated", 0) for name, counts in rejected.items()}
    assert all(count >= 15 for count in gated.values())  # most of the 30 ghosts of each, at least
    assert metrics["rejected_inputs_total"]["target_ground.gated"] == sum(gated.values())
    assert all(counts.get("target_ground.reinitialized", 0) == 0 for counts in rejected.values())
    assert all(rmse < 0.03 for rmse in metrics["phases"]["phase1"]["target_rmse_m"].values())
    # The fake Target 2 reports (no real one here) reach the Target 2 filter's own, namespaced counters: the
    # three bursts (10, 15, 20 s) lie more than the lost timeout apart, so each starts a track afresh.
    assert all(counts["intruder.initialized"] == 3 for counts in rejected.values())
    assert metrics["respacing_time_s"] is None  # no loss
    # The same schedule without the stream: (almost) nothing gated, so the counts are the ghosts'.
    clean, _ = _spoof_run({"sensors.spoof.ground_stream_s": None})
    assert compute_metrics(clean)["rejected_inputs_total"].get("target_ground.gated", 0) <= 5


def test_a_burst_as_long_as_the_persistence_does_pull_the_swarm_away() -> None:
    """With no Target 2 track to gate them (no real attacker seen yet), 3 agreeing fake reports are a
    first detection: the first starts the track, the next two agree with it."""
    log, _ = _spoof_run({"sensors.spoof.intruder_starts_s": [10.0], "sensors.spoof.intruder_scans": [3],
                         "sensors.spoof.ground_stream_s": None})
    detections = [tr for tr in log.transitions if tr["cause"] == "attack:intruder_detected"]
    assert sorted(tr["defender"] for tr in detections) == sorted(log.defenders)  # each once
    assert all(10.0 <= tr["t"] <= 10.4 for tr in detections)  # at its third fake scan


def test_bursts_against_the_real_attackers_track_never_pull_and_the_attack_is_still_detected() -> None:
    """Once the real attacker is tracked (it appears 6 m out at 10 s), two 6-scan bursts of fakes (twice the
    persistence) are gated by its track and never move the swarm; the real attack is detected within SPEC
    §9's 0.6 s."""
    scenario = load_scenario("spoof", {"duration_s": 29.0, "intruder.attack_start_s": 10.0,
                                       "sensors.spoof.intruder_starts_s": [11.0, 14.0],
                                       "sensors.spoof.intruder_scans": [6, 6], "sensors.spoof.ground_stream_s": None})
    metrics = compute_metrics(run(scenario, 4).log)
    assert metrics["event_times_s"]["detection"] > 16.0
    # Zones are decided on estimates (a few cm off): one scan (0.1 s) before the true entry is still right.
    assert -0.15 <= metrics["detection_latency_s"] <= 0.6
    assert all(counts["intruder.gated"] >= 12 for counts in metrics["rejected_inputs"].values())


def _brain_in_phase1() -> tuple[DefenderBrain, float]:
    """d1's brain after 2 s of ``paper`` (its own loop), and the last tick's time (s)."""
    world = World(load_scenario("paper", {"intruder.enabled": False}), 2)
    brain = DefenderBrain(world.scenario.defender)
    for _ in range(200):
        brain.on_odometry(world.odometry("d1"))
        for scan in world.scans("d1"):
            brain.on_scan(scan)
        command = brain.step(world.t)
        world.step({"d1": command} if command is not None else {})
    return brain, world.t - world.dt


def test_a_step_at_an_impossible_time_is_counted_and_returns_the_last_command() -> None:
    """step(inf) raised ValueError and step(1e300) OverflowError; a time that is not finite or more than
    MAX_ODOMETRY_GAP_S from the last odometry stamp now changes nothing and returns the last command."""
    brain, t = _brain_in_phase1()
    last = brain.step(t)
    assert last is not None
    def state() -> tuple[object, ...]:
        mean = brain.ground.mean()
        return (brain.ground.time, brain.intruder.time, *mean.position.tolist(), mean.heading, mean.speed,
                brain.phase, brain.gap_filter.gaps)

    before = state()
    for bad in (math.inf, -math.inf, math.nan, 1e300, t + 1.5, t - 1.5):
        assert brain.step(bad) is last
    assert state() == before
    counts = brain.rejections()
    assert counts["step_non_finite_time"] == 3 and counts["step_time_jump"] == 3
    command = brain.step(t + 0.5)  # within the gap: a real tick
    assert command is not None and command.stamp == t + 0.5 and brain.ground.time == t + 0.5
    assert DefenderBrain(DefenderParams()).step(math.inf) is None  # no odometry yet: nothing to return


def test_rejections_namespace_every_filters_counters() -> None:
    brain, _ = _brain_in_phase1()
    brain.ground.counters.add("gated", 2)
    brain.intruder.counters.add("gated", 3)
    brain.counters.add("scan_too_old")
    counts = brain.rejections()
    assert counts["target_ground.gated"] == 2 and counts["intruder.gated"] == 3 and counts["scan_too_old"] == 1
    assert counts["target_ground.initialized"] == 1 and "gated" not in counts
    expected = sum(c.counts.get(k, 0) for c in (brain.counters, brain.ground.counters, brain.intruder.counters,
                                                 brain.gap_filter.counters, brain.flocking.counters)
                   for k in c.counts)
    assert sum(counts.values()) == expected


class _RecordingNode:
    """A DefenderNode called directly (no graph: a private context, no discovery), its commands recorded."""

    def __init__(self, node: Any) -> None:
        from target_protection.io import messages as msgconv

        self.node = node
        self.published: list[tuple[str, Any]] = []
        for topic in ("cmd/position", "cmd/velocity"):
            node._pub[topic] = type("Recorder", (), {"publish": lambda _, m, k=topic: self.published.append((k, m))})()
        self.steps: list[float] = []
        step = node.brain.step
        node.brain.step = lambda t: self.steps.append(t) or step(t)
        self.messages = msgconv.Messages(msgconv.RclpyTypes())
        self.position = np.array([0.2, -0.3, 0.0])

    def odometry(self, t: float, quaternion: tuple[float, float, float, float] | None = None) -> None:
        message = self.messages.odometry(Odometry(t, self.position, np.eye(3), np.zeros(3)), "d1/odom", "d1/base_link")
        if quaternion is not None:
            o = message.pose.pose.orientation
            o.x, o.y, o.z, o.w = quaternion
        self.node._on_odometry(message)

    def commands(self) -> list[Any]:
        from target_protection.io import messages as msgconv

        pairs = zip(self.published[::2], self.published[1::2], strict=True)
        return [msgconv.to_command(p, v) for (_, p), (_, v) in pairs]


@pytest.fixture
def recording_node() -> Iterator[_RecordingNode]:
    from target_protection.ros.defender_node import DefenderNode
    from target_protection.ros.swarm import isolated_graph

    with isolated_graph() as (_, context):  # direct calls need no discovery, but the node's topics must not leak
        node = DefenderNode("d1", context=context)
        yield _RecordingNode(node)
        node.destroy_node()


def test_defender_node_republishes_the_last_command_at_a_refused_odometry_stamp(recording_node: _RecordingNode) -> None:
    """A refused odometry sample (out of order, a far time jump, a zero orientation) steps nothing, but the node
    still answers it with the last set-point at its stamp (a lock-stepped emulator waits for one per sample)."""
    r = recording_node
    for t in (1.0, 1.01, 1.005, 1.02, 5.0, 1.03):
        r.odometry(t)
    r.odometry(1.04, quaternion=(0.0, 0.0, 0.0, 0.0))  # a driver before it has an attitude: no exception
    r.odometry(1.05, quaternion=(0.0, 0.0, math.nan, 1.0))
    r.odometry(1.06)
    assert r.steps == [1.0, 1.01, 1.02, 1.03, 1.06]
    counters = r.node.brain.counters
    assert counters["odometry_out_of_order"] == 1 and counters["odometry_time_jump"] == 1
    assert counters["odometry_bad_orientation"] == 2
    commands = r.commands()
    assert [c.stamp for c in commands] == [pytest.approx(t) for t in (1.0, 1.01, 1.005, 1.02, 5.0, 1.03, 1.04, 1.05,
                                                                       1.06)]
    for republished, last in ((2, 1), (4, 3), (6, 5), (7, 5)):
        np.testing.assert_allclose(commands[republished].position, commands[last].position, atol=1e-12)
        np.testing.assert_allclose(commands[republished].velocity, commands[last].velocity, atol=1e-12)


def test_defender_node_hands_far_future_scans_to_the_brain_to_refuse(recording_node: _RecordingNode) -> None:
    """A scan stamped beyond MAX_ODOMETRY_GAP_S past the odometry is refused and counted at the next tick, not
    buffered for ever; one a tick ahead waits for the odometry that reaches its stamp."""
    from target_protection.core.types import SensorScan

    r = recording_node
    node = r.node
    r.odometry(1.0)
    for stamp in (1.01, 500.0, 501.0):
        ground, _, friendlies = r.messages.scan(SensorScan(stamp, np.array([0.5, 0.0, -0.3]), None,
                                                           np.zeros((0, 3))), "d1/base_link")
        node._on_sensing("sensing/target_ground", ground)
        node._on_sensing("sensing/friendlies", friendlies)
    r.odometry(1.005)
    assert list(node._pending) == [1_010_000_000] and not node.brain.ground.initialized
    assert node.brain.counters["scan_from_future"] == 2
    r.odometry(1.01)
    assert node._pending == {} and node.brain.ground.initialized


def test_defender_node_takes_a_target_point_that_arrives_after_its_scan(recording_node: _RecordingNode) -> None:
    """Topics race: a scan's friendlies and its tick's odometry come first, so the node hands the scan over without
    its Target 1 point; the point, arriving after, goes to the brain at the next odometry and is taken at its
    capture stamp (scan_late_part), not refused as a repeated scan."""
    from target_protection.core.types import SensorScan

    r = recording_node
    node = r.node
    ground, _, friendlies = r.messages.scan(SensorScan(1.0, np.array([0.5, 0.0, -0.3]), None, np.zeros((0, 3))),
                                            "d1/base_link")
    node._on_sensing("sensing/friendlies", friendlies)
    r.odometry(1.0)  # the scan is complete as far as the node can tell: handed over without the point
    assert not node.brain.ground.initialized
    node._on_sensing("sensing/target_ground", ground)
    r.odometry(1.01)
    assert node.brain.ground.initialized and node.brain.ground.mean().stamp == pytest.approx(1.01)
    assert node.brain.counters["scan_late_part"] == 1 and node.brain.counters["scan_duplicate_stamp"] == 0


def test_defender_node_accepts_rclpys_own_parameters(recording_node: _RecordingNode) -> None:
    """use_sim_time (and any parameter that is not the brain's) is rclpy's business: the brain does not refuse it."""
    from rclpy.parameter import Parameter

    node = recording_node.node
    assert node.set_parameters([Parameter("use_sim_time", value=True)])[0].successful
    assert node.get_parameter("use_sim_time").value is True
    refused = node.set_parameters([Parameter("encirclement.k_phi", value=-1.0)])[0]
    assert not refused.successful and "encirclement.k_phi" in refused.reason


# ------------------------------------------------------------------------------------------ degraded sensing

@pytest.mark.parametrize("name", ["dropout", "latency", "fov", "drift", "outliers"])
def test_degraded_scenario_loads_and_runs(name: str) -> None:
    scenario = load_scenario(name, {"duration_s": 6.0, "intruder.enabled": False})
    assert isinstance(scenario, Scenario) and scenario.name == name
    metrics = compute_metrics(run(scenario, 5).log)
    assert metrics["outcome"] == "timeout" and metrics["sim_time_s"] == pytest.approx(6.0, abs=0.02)
    # Better than a raw fix (σ√3 = 0.035 m) already in the first seconds, take-off included (measured on seed 5:
    # 0.021–0.026 m in each of the five).
    rmse = metrics["phases"]["phase1"]["target_rmse_m"]
    assert all(v is not None and v < 0.035 for v in rmse.values()), rmse


_NODE_STAND_IN = "from target_protection.ros.process import die_with_launcher; die_with_launcher(); " \
                 "import time; time.sleep(60)"


def test_a_launchers_children_die_with_it(tmp_path: Path) -> None:
    """A child spawned by Children (as every node is) gets SIGTERM when its launcher is killed; one that finds its
    launcher already gone (parent pid differs) exits at once."""
    import subprocess
    import sys
    import time

    launcher = (f"import sys; from pathlib import Path; from target_protection.ros.swarm import Children; "
                f"c = Children(Path({str(tmp_path)!r}), 150); "
                f"c.spawn('node', [sys.executable, '-c', {_NODE_STAND_IN!r}]); "
                f"print(c.pids['node'], flush=True); import time; time.sleep(60)")
    parent = subprocess.Popen([sys.executable, "-c", launcher], stdout=subprocess.PIPE, text=True)
    assert parent.stdout is not None
    child = int(parent.stdout.readline())
    time.sleep(1.0)  # the child is past its prctl
    assert Path(f"/proc/{child}/stat").read_text().split()[2] != "Z"  # running, not exited
    parent.kill()
    parent.wait()
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        try:
            os.kill(child, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    else:
        os.kill(child, signal.SIGKILL)
        pytest.fail("the child outlived its launcher")
    orphaned = {**os.environ, "TARGET_PROTECTION_LAUNCHER_PID": "1"}  # not this child's parent
    orphan = subprocess.run([sys.executable, "-c", _NODE_STAND_IN], env=orphaned, timeout=30, capture_output=True)
    assert orphan.returncode == 1 and orphan.stderr == b""


# ------------------------------------------------------------------------------------------ ROS: loss kills

def test_swarm_kills_a_lost_defender_at_its_loss_time(tmp_path: Path) -> None:
    from target_protection.io.bag import read_log
    from target_protection.ros.swarm import run_swarm
    from target_protection.sim.scenario import parse_overrides

    overrides = ["duration_s=6", "intruder.attack_start_s=5", "loss.names=[d3]", "loss.times_s=[3.0]"]
    scenario = load_scenario("paper", parse_overrides(overrides))
    record = run_swarm("paper", overrides, scenario, 7, tmp_path, rate=0, wall_timeout_s=120)
    assert record["outcome"] == "timeout"
    killed = record["killed"]
    assert set(killed) == {"d3"}
    assert killed["d3"]["sim_time_s"] == pytest.approx(3.0)
    assert abs(killed["d3"]["killed_at_sim_s"] - 3.0) < 1.0  # /clock and the event race by a tick or so
    assert record["exit_codes"][str(killed["d3"]["pid"])] == -signal.SIGKILL
    for name, pid in record["pids"].items():
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
        if name not in ("d3", "emulator"):
            assert record["exit_codes"][str(pid)] != -signal.SIGKILL
    log = read_log(tmp_path / "bag")
    i = log.defenders.index("d3")
    assert (log.phase[log.t >= 3.01, i] == ABSENT).all() and (log.phase[log.t < 2.9, i] != ABSENT).any()
    others = [j for j, name in enumerate(log.defenders) if name != "d3"]
    assert (log.phase[-1, others] == PHASE_CODE[Phase.PHASE1]).all()
    assert compute_metrics(log)["event_times_s"] is not None


# ------------------------------------------------------------------------------ dropout: the bound itself

DROPOUT = 0.3  # the ``dropout`` scenario's per-measurement loss


def _scheduled_bound(truth: np.ndarray, measured: np.ndarray, params: TargetFilterParams, dt: float,
                     sigma: float) -> np.ndarray:
    """PCRB tr P_pos (m²) at every sample of every track, (M, K): analysis.pcrb's Riccati recursion along the
    true (ω, v) of ``truth`` (M, K, 6), with a position update (σ m per axis) only where ``measured`` (M, K)."""
    runs, samples, _ = truth.shape
    position = [0, 1, 5]
    P = np.broadcast_to(initial_covariance(params, sigma), (runs, 6, 6)).copy()
    bound = np.empty((runs, samples))
    for k in range(samples):
        if k:
            Phi, Q = transition_matrices(dt, truth[:, k - 1, 3], truth[:, k - 1, 4], params.process_std)
            P = Phi @ P @ Phi.transpose(0, 2, 1) + Q
            m = measured[:, k]
            C = P[m][:, :, position]
            P[m] -= C @ np.linalg.solve(C[:, position, :] + sigma**2 * np.eye(3), C.transpose(0, 2, 1))
            P = 0.5 * (P + P.transpose(0, 2, 1))  # the subtraction loses symmetry, which Φ then amplifies
        bound[:, k] = P[:, position, position].sum(axis=1)
    return bound


def test_dropout_raises_the_bound_itself_beyond_the_issues_1_2() -> None:
    """Issue 4 asked for a ``dropout`` Phase 1 RMSE within 1.2× the clean one. On tracks of the filter's own
    model (test_pcrb), the PCRB with only the fixes that survive 30 % dropout is ~1.3× the every-scan bound
    in RMSE: no estimator with this model reaches 1.2× (the campaign's PCRB, analysis.pcrb.scheduled_bound,
    uses each Defender's delivered fixes, so its ``efficiency`` measures the filter). This independent,
    batched-over-tracks recursion
    is checked against analysis.pcrb on the every-scan schedule first. On ``dropout`` seeds 1000–1019
    this bound along the true trajectories, with each Defender's realized schedule, rises 1.25× and the
    measured RMSE 1.29× (efficiency 1.01 clean, 1.04 dropout; config/scenarios/dropout.yaml)."""
    from test_pcrb import DT, GROUND, SIGMA, simulate_model

    rng = np.random.default_rng(21)
    params = replace(GROUND, process_std=(0.015, 0.015, 0.1, 0.9, 0.05, 1e-3), zupt_enabled=False)
    runs, samples, period = 120, 600, round(0.1 / DT)
    truth = simulate_model(rng, runs, samples, params, initial_covariance(params, SIGMA))
    every_scan = np.zeros((runs, samples), dtype=bool)
    every_scan[:, ::period] = True
    kept = every_scan & (rng.random((runs, samples)) >= DROPOUT)
    kept[:, 0] = True  # both bounds start at the first fix
    assert abs(kept[:, ::period].mean() - (1.0 - DROPOUT)) < 0.02
    full = _scheduled_bound(truth, every_scan, params, DT, SIGMA)
    for m in range(3):
        reference = position_bound(DT, truth[m, :, 3], truth[m, :, 4], [0], period, params, SIGMA)[:, 0]
        np.testing.assert_allclose(full[m], reference, rtol=1e-9)
    dropped = _scheduled_bound(truth, kept, params, DT, SIGMA)
    window = slice(100, None)  # after the prior is forgotten
    ratio = math.sqrt(dropped[:, window].mean() / full[:, window].mean())
    assert ratio > 1.2, ratio  # measured 1.30
    # Fewer fixes can only loosen the bound, at every sample.
    assert (dropped >= full * (1.0 - 1e-9)).all()


def test_under_latency_a_transition_is_recorded_when_it_takes_effect() -> None:
    """A scan delivered 50 ms after capture changes a Defender's phase on arrival: every transition records the
    sample at which the log first shows the new phase (the capture stamp it carried before is 5 samples
    earlier, so event times and the detection latency left the sensor's latency out); without latency the
    two coincide."""
    quick = {"duration_s": 14.0, "intruder.attack_start_s": 6.0, "intruder.start_distance_m": 4.2}
    for name in ("paper", "latency"):
        log = run(load_scenario(name, quick), 2).log
        attacks = [tr for tr in log.transitions if tr["to"] == Phase.TRANSITION.value]
        assert len(attacks) == log.n
        for tr in log.transitions:
            i, k = log.defenders.index(tr["defender"]), round(tr["t"] / log.dt)
            assert log.phase[k, i] == PHASE_CODE[Phase(tr["to"])] != log.phase[k - 1, i], (name, tr)


_STALLED_TEARDOWN = """
import os, time, rclpy
from rclpy.node import Node
from target_protection.ros.process import spin_and_shut_down
rclpy.init()
node = Node("stalled")
spin_and_shut_down(node, lambda executor: (print("spinning", flush=True), executor.spin()),
                   lambda: (print("finishing", flush=True), time.sleep(60)))
"""


@pytest.mark.parametrize("second", [signal.SIGTERM, signal.SIGINT])
def test_a_node_whose_shutdown_stalls_ends_at_the_next_signal(second: signal.Signals) -> None:
    """A launcher stops a node with SIGINT, then SIGTERM after a grace period, then SIGKILL. A node whose
    shutdown stalls after SIGINT (here its finish callback sleeps; on a loaded machine, DDS teardown) must end
    at the SIGTERM, or at a second Ctrl-C, not wait for the SIGKILL: rclpy's handlers, still installed, would
    swallow either."""
    import subprocess
    import sys

    import domain_coordinator

    with domain_coordinator.domain_id() as domain:
        env = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_DOMAIN_ID": str(domain)}
        child = subprocess.Popen([sys.executable, "-c", _STALLED_TEARDOWN], env=env, stdout=subprocess.PIPE,
                                 text=True)
        try:
            assert child.stdout is not None and child.stdout.readline().strip() == "spinning"
            child.send_signal(signal.SIGINT)
            assert child.stdout.readline().strip() == "finishing"
            child.send_signal(second)
            assert child.wait(timeout=10) == -second
        finally:
            if child.poll() is None:
                child.kill()
                child.wait()
