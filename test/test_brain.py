"""The Defender brain: decentralized by construction, and blind to its odometry frame's placement."""

from __future__ import annotations

import ast
import inspect
import math
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import get_type_hints

import numpy as np
import pytest
from stepping import commands, step_brains

import target_protection.core as core
from target_protection.core.brain import DefenderBrain
from target_protection.core.params import DefenderParams
from target_protection.core.phase_gaps import GapMeasurement, gap_centre, measure_gaps
from target_protection.core.types import Command, Odometry, Phase, SensorScan
from target_protection.sim.scenario import load_scenario
from target_protection.sim.world import World

CORE_DIR = Path(core.__file__).parent


def test_brain_inputs_are_only_own_odometry_and_own_scans() -> None:
    """Every public method takes only own odometry, own relative scans, a time or its own configuration."""
    allowed = {Odometry, SensorScan, float, DefenderParams}
    for name, method in inspect.getmembers(DefenderBrain, inspect.isfunction):
        if name.startswith("_"):
            continue
        hints = get_type_hints(method)
        hints.pop("return", None)
        assert set(hints.values()) <= allowed, f"DefenderBrain.{name} takes {hints}"


def test_core_imports_no_ros_no_simulator_and_no_clock() -> None:
    forbidden_modules = ("rclpy", "target_protection.sim", "target_protection.analysis", "target_protection.ros",
                         "time", "datetime")
    for path in CORE_DIR.glob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            for module in names:
                assert not module.startswith(forbidden_modules), f"{path.name} imports {module}"


def _transform_odometry(odometry: Odometry, yaw: float, shift: np.ndarray) -> Odometry:
    c, s = math.cos(yaw), math.sin(yaw)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return Odometry(odometry.stamp, Rz @ odometry.position + shift, Rz @ odometry.rotation, Rz @ odometry.velocity)


def test_commands_follow_a_moved_odometry_frame() -> None:
    """The same experience in an odometry frame yawed by 1.1 rad and shifted by (3, -2, 0.4) m gives
    the correspondingly transformed commands (the brain has no preferred frame)."""
    scenario = load_scenario("paper")
    world = World(scenario, seed=3)
    name = world.defender_names[0]
    yaw, shift = 1.1, np.array([3.0, -2.0, 0.4])
    c, s = math.cos(yaw), math.sin(yaw)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    original, moved = DefenderBrain(scenario.defender), DefenderBrain(scenario.defender)
    compared = 0
    for _ in range(800):  # 8 s: takeoff and encirclement
        odometry = world.odometry(name)
        scans = world.scans(name)
        original.on_odometry(odometry)
        moved.on_odometry(_transform_odometry(odometry, yaw, shift))
        for scan in scans:
            original.on_scan(scan)
            moved.on_scan(scan)
        a, b = original.step(world.t), moved.step(world.t)
        assert (a is None) == (b is None)
        if a is not None and b is not None:
            np.testing.assert_allclose(b.position, Rz @ a.position + shift, atol=1e-6)
            np.testing.assert_allclose(b.velocity, Rz @ a.velocity, atol=1e-6)
            compared += 1
        assert original.phase == moved.phase
        world.step({name: a} if a is not None else {})
    assert compared > 700
    assert original.phase is Phase.PHASE1


def _shadowed_ticks(world: World, brains: dict[str, DefenderBrain], name: str, shadow: DefenderBrain,
                    ticks: int) -> Iterator[tuple[float, Command | None, Command | None]]:
    """``ticks`` world steps under the commands of ``brains``, with ``shadow`` fed Defender ``name``'s own inputs
    alongside (its commands go nowhere). Yields (t, the shadow's command, ``name``'s command) before each step;
    a change the caller makes to the shadow then acts from the next tick."""
    for _ in range(ticks):
        ticked = step_brains(world, brains)
        odometry, scans, command = ticked[name]
        shadow.on_odometry(odometry)
        for scan in scans:
            shadow.on_scan(scan)
        yield world.t, shadow.step(world.t), command
        world.step(commands(ticked))


def test_a_runtime_change_acts_as_if_the_brain_had_started_with_it() -> None:
    """reconfigure() with a new k_φ gives exactly the commands of a brain built with it (derived state, such
    as the gain the gap filter predicts the neighbours' phase law with, follows the parameters)."""
    scenario = load_scenario("paper")
    changed = replace(scenario.defender, encirclement=replace(scenario.defender.encirclement, k_phi=1.2))
    world = World(scenario, seed=1)
    brains = {name: DefenderBrain(changed) for name in world.defender_names}
    shadow = DefenderBrain(scenario.defender)
    shadow.reconfigure(changed)
    with_two_neighbours = 0
    # 15 s: takeoff and encirclement of Target 1
    for _, mirrored, original in _shadowed_ticks(world, brains, world.defender_names[0], shadow, 1500):
        assert (mirrored is None) == (original is None)
        if mirrored is not None and original is not None:
            np.testing.assert_array_equal(mirrored.position, original.position)
        with_two_neighbours += shadow.gap_filter.n_neighbours == 2
    assert with_two_neighbours > 500


def test_the_acceleration_lead_switched_off_and_on_at_run_time_starts_afresh() -> None:
    """A shadow of one Defender with the lead differs from it (lead off, driving the world) by exactly the lead:
    on for the first 8 s, off for 3 s (the offset is 0), then on again without a jump (no derivative against
    the velocity of 3 s before)."""
    scenario = load_scenario("paper")
    off = replace(scenario.defender, encirclement=replace(scenario.defender.encirclement, acceleration_lead=0.0))
    on = replace(off, encirclement=replace(off.encirclement, acceleration_lead=0.15))
    world = World(scenario, seed=2)
    brains = {name: DefenderBrain(off) for name in world.defender_names}
    shadow = DefenderBrain(on)
    offsets: list[tuple[float, float]] = []  # (t, horizontal distance of the shadow's waypoint from the brain's)
    for t, mirrored, original in _shadowed_ticks(world, brains, world.defender_names[0], shadow, 1300):
        if mirrored is not None and original is not None and shadow.phase is Phase.PHASE1:
            offsets.append((t, float(np.hypot(*(mirrored.position - original.position)[:2]))))
        if t == pytest.approx(7.99):  # from the 8 s tick on
            shadow.reconfigure(off)
        if t == pytest.approx(10.99):
            shadow.reconfigure(on)
    table = np.array(offsets)
    t, offset = table[:, 0], table[:, 1]
    assert offset[(t > 3.0) & (t < 7.9)].max() > 0.005  # the lead acts
    assert offset[(t > 8.05) & (t < 10.95)].max() == 0.0  # off: the paper's waypoint
    after = offset[(t > 10.995) & (t < 11.5)]
    # On again: from zero, and no jump beyond the lead's own step at a scan (≤ 0.05 m here; a stale low-pass,
    # 3 s old, jumped 1.2 m).
    assert after[0] == 0.0 and np.abs(np.diff(after)).max() < 0.1


def test_bad_inputs_are_counted_not_used() -> None:
    brain = DefenderBrain(DefenderParams())
    eye = np.eye(3)
    brain.on_odometry(Odometry(1.0, np.zeros(3), eye, np.zeros(3)))
    brain.on_odometry(Odometry(0.5, np.zeros(3), eye, np.zeros(3)))  # out of order
    brain.on_odometry(Odometry(1.01, np.array([np.nan, 0, 0]), eye, np.zeros(3)))
    brain.on_scan(SensorScan(1.0, np.array([np.inf, 0.0, 0.0]), None, np.zeros((0, 3))))
    brain.on_scan(SensorScan(5.0, np.array([1.0, 0.0, 0.0]), None, np.zeros((0, 3))))  # from the future
    # a scan of its own stamp (1.0 was the first scan's: a repeat would be refused as a duplicate)
    brain.on_scan(SensorScan(1.0005, np.array([1.0, 0.0, -0.5]), None, np.array([[np.nan, 0.0, 0.0]])))
    assert brain.counters["odometry_out_of_order"] == 1
    assert brain.counters["odometry_non_finite"] == 1
    assert brain.counters["target_ground_non_finite"] == 1
    assert brain.counters["scan_from_future"] == 1
    assert brain.counters["friendly_non_finite"] == 1
    assert brain.ground.initialized
    np.testing.assert_allclose(brain.ground.estimate().position, [1.0, 0.0, -0.5], atol=1e-9)


def test_a_scan_arriving_in_parts_gives_the_whole_scans_target_estimate() -> None:
    """A node sees a scan's sensing topics in any order: a copy of a Defender fed each scan's Target 1 point
    after the rest of it (same stamp) tracks Target 1 exactly as the Defender fed whole scans, counting each
    late part; a third copy of a part already taken is refused as a duplicate."""
    world = World(load_scenario("paper", {"duration_s": 8.0, "intruder.enabled": False}), 3)
    brains = {name: DefenderBrain(world.scenario.defender) for name in world.defender_names}
    split = DefenderBrain(world.scenario.defender)
    compared = parts = 0
    while world.t < 7.0:
        ticked = step_brains(world, brains)
        odometry, scans, _ = ticked["d1"]
        split.on_odometry(odometry)
        for scan in scans:
            split.on_scan(SensorScan(scan.stamp, None, scan.intruder, scan.friendlies))
            split.on_scan(SensorScan(scan.stamp, scan.target_ground, None, np.zeros((0, 3))))
            split.on_scan(SensorScan(scan.stamp, scan.target_ground, None, np.zeros((0, 3))))
            parts += scan.target_ground is not None
        split.step(world.t)
        whole = brains["d1"].ground
        if whole.initialized:
            np.testing.assert_array_equal(split.ground.estimate().position, whole.estimate().position)
            np.testing.assert_array_equal(split.ground.estimate().covariance, whole.estimate().covariance)
            compared += 1
        world.step(commands(ticked))
    assert compared > 600 and parts > 60
    assert split.counters["scan_late_part"] == parts and split.counters["scan_duplicate_stamp"] == parts
    assert split.phase is brains["d1"].phase is Phase.PHASE1


def test_a_late_target_2_point_still_counts_for_detection() -> None:
    """A copy of a Defender fed each scan's Target 2 point after the rest of that scan detects the attack at the
    same scan as the Defender fed whole scans (the late point is detection evidence; a brain that took it into
    the Target 2 filter only never left PHASE1)."""
    quick = {"duration_s": 30.0, "intruder.attack_start_s": 6.0, "intruder.start_distance_m": 4.2}
    world = World(load_scenario("paper", quick), 1003)
    brains = {name: DefenderBrain(world.scenario.defender) for name in world.defender_names}
    split = DefenderBrain(world.scenario.defender)
    while world.t < 20.0 and brains["d1"].phase is not Phase.TRANSITION:
        ticked = step_brains(world, brains)
        odometry, scans, _ = ticked["d1"]
        split.on_odometry(odometry)
        for scan in scans:
            split.on_scan(SensorScan(scan.stamp, scan.target_ground, None, scan.friendlies))
            if scan.intruder is not None:
                split.on_scan(SensorScan(scan.stamp, None, scan.intruder, np.zeros((0, 3))))
        split.step(world.t)
        world.step(commands(ticked))
    detected = [(t.t, t.cause) for t in brains["d1"].mission.transitions if t.to_phase is Phase.TRANSITION]
    assert detected and detected[0][0] > 6.0
    assert [(t.t, t.cause) for t in split.mission.transitions if t.to_phase is Phase.TRANSITION] == detected
    assert split.counters["scan_late_part"] > 3


def test_a_delayed_scan_is_placed_with_the_pose_at_its_capture_stamp() -> None:
    """A copy of a moving Defender fed every scan 50 ms late (five odometry samples on) has, once it has them all,
    the Target 1 estimate of the Defender fed them on time: each is rotated and shifted with the odometry at its
    capture stamp, not the latest, and taken by the filter at that stamp."""
    world = World(load_scenario("paper", {"duration_s": 8.0, "intruder.enabled": False}), 4)
    brains = {name: DefenderBrain(world.scenario.defender) for name in world.defender_names}
    late = DefenderBrain(world.scenario.defender)
    queue: list[tuple[int, SensorScan]] = []
    compared = k = 0
    moved = 0.0
    while world.t < 7.0:
        ticked = step_brains(world, brains)
        odometry, scans, _ = ticked["d1"]
        late.on_odometry(odometry)
        queue += [(k + 5, scan) for scan in scans]
        for _, scan in [item for item in queue if item[0] == k]:
            late.on_scan(scan)
            moved = max(moved, float(np.linalg.norm(odometry.position - late._pose_at(scan.stamp).position)))
        queue = [item for item in queue if item[0] > k]
        late.step(world.t)
        on_time = brains["d1"].ground
        if on_time.initialized and not queue:  # both have taken the same scans
            np.testing.assert_allclose(late.ground.estimate().position, on_time.estimate().position, rtol=0,
                                       atol=1e-9)
            compared += 1
        world.step(commands(ticked))
        k += 1
    assert compared > 250 and moved > 0.02  # the Defender moved > 2 cm between capture and delivery


def test_a_late_target2_scan_does_not_make_the_last_sighting_older() -> None:
    """Scans arrive out of capture order under latency jitter: the accepted late one is evidence, but the
    last sighting (the intruder-lost timeout, the yaw policy) stays the newest capture stamp."""
    brain = DefenderBrain(DefenderParams())
    eye = np.eye(3)
    for k in range(1, 121):
        brain.on_odometry(Odometry(0.01 * k, np.zeros(3), eye, np.zeros(3)))
    target, intruder = np.array([1.0, 0.0, -0.5]), np.array([3.0, 0.0, 1.0])
    brain.on_scan(SensorScan(1.0, target, intruder, np.zeros((0, 3))))
    brain.on_scan(SensorScan(1.2, target, intruder, np.zeros((0, 3))))
    assert brain.intruder_last_seen == 1.2
    brain.on_scan(SensorScan(1.1, target, intruder + 0.01, np.zeros((0, 3))))  # captured earlier, arrives later
    assert brain.intruder.counters.counts == {"initialized": 1}  # all three accepted
    assert brain.intruder_last_seen == 1.2


def test_invalid_parameters_are_refused() -> None:

    from target_protection.core.validation import ParameterError

    params = DefenderParams()
    with pytest.raises(ParameterError, match=r"encirclement\.k_phi"):
        DefenderBrain(replace(params, encirclement=replace(params.encirclement, k_phi=-1.0)))


def test_the_control_period_is_the_time_since_the_last_tick() -> None:
    from target_protection.core.brain import MAX_CONTROL_STEP_S, control_period

    assert control_period(None, 3.0, 0.01) == 0.01
    assert control_period(0.34, 0.35, 0.01) == 0.01  # 0.35 − 0.34 = 0.010000000000000009: the simulator's tick
    assert control_period(1.0, 1.02, 0.01) == pytest.approx(0.02)  # a sample lost
    assert control_period(1.0, 1.5, 0.01) == MAX_CONTROL_STEP_S  # a pause integrates as one bounded step


def test_a_defender_stepped_at_half_the_rate_commands_the_same_waypoints() -> None:
    """Two copies of a Defender encircling Target 1 get the same odometry stream and scans for 1 s, but one
    only every other odometry sample (a node whose samples are lost): its integrators advance by the time
    that passed, so its waypoints stay where the full-rate copy's are: within 7.6 mm (with the nominal period
    per tick they fell up to 6.9 cm behind within that second)."""
    import copy

    scenario = load_scenario("paper")
    world = World(scenario, seed=1)
    brains = {name: DefenderBrain(scenario.defender) for name in world.defender_names}
    name = world.defender_names[0]
    full = half = None
    gaps: list[float] = []
    for k in range(1100):
        ticked = step_brains(world, brains)
        odometry, scans, _ = ticked[name]
        if k == 1000:  # 10 s in: Phase 1, ring formed
            full, half = copy.deepcopy(brains[name]), copy.deepcopy(brains[name])
        elif full is not None and half is not None:
            full.on_odometry(odometry)
            for scan in scans:
                full.on_scan(scan)
            mine = full.step(world.t)
            if k % 2 == 0:
                half.on_odometry(odometry)
                for scan in scans:
                    half.on_scan(scan)
                other_command = half.step(world.t)
                assert mine is not None and other_command is not None
                gaps.append(float(np.hypot(*(mine.position - other_command.position)[:2])))
        world.step(commands(ticked))
    assert half is not None and half.phase is Phase.PHASE1
    assert max(gaps) < 0.01, max(gaps)


def test_a_repeated_tick_integrates_nothing() -> None:
    brain = DefenderBrain(DefenderParams())
    brain.on_odometry(Odometry(1.0, np.zeros(3), np.eye(3), np.zeros(3)))
    brain.on_scan(SensorScan(1.0, np.array([1.0, 0.0, -0.5]), None, np.zeros((0, 3))))
    first = brain.step(1.0)
    assert brain.step(1.0) is first and brain.step(0.999) is first
    assert brain.counters["step_not_after_last"] == 2


def test_a_delayed_scan_measures_the_gaps_about_the_estimate_at_its_stamp_and_brings_them_forward() -> None:
    """Under sensor latency (50 ms) a scan reaches the brain after its target filter and gap filter have
    moved past its stamp: the gaps are measured about the blend of the raw point with the filter's mean
    *at the stamp* (not the raw point alone) and brought forward by the gap motion predicted since (not
    read as current)."""
    import copy

    scenario = load_scenario("latency")
    world = World(scenario, seed=1)
    brains = {name: DefenderBrain(scenario.defender) for name in world.defender_names}
    name = world.defender_names[0]
    while world.t < 10.0 or not world.scans(name):
        world.step(commands(step_brains(world, brains)))
    brain, scan = brains[name], world.scans(name)[0]
    brain.on_odometry(world.odometry(name))
    assert brain.phase is Phase.PHASE1 and brain.gap_filter.initialized and len(scan.friendlies) == 2
    assert brain.ground.time > scan.stamp
    pose = brain._pose_at(scan.stamp)
    assert pose is not None
    params = brain.params.phase_filter
    friendlies = scan.friendlies @ pose.rotation.T
    raw = scan.target_ground @ pose.rotation.T

    def gaps_about(estimated: np.ndarray | None) -> GapMeasurement | None:
        centre, centre_std = gap_centre(raw, estimated, params)
        return measure_gaps(centre, friendlies, params.measurement_std, params.min_radius, params.radial_band,
                            centre_std)

    taken = copy.deepcopy(brain)
    taken.ground.update(scan.stamp, raw + pose.position, pose.rotation @ brain._measurement_cov @ pose.rotation.T)
    at_stamp = taken.ground.mean_at(scan.stamp)
    assert at_stamp is not None
    expected, as_before = copy.deepcopy(brain.gap_filter), copy.deepcopy(brain.gap_filter)
    expected.update(gaps_about(at_stamp.position - pose.position), scan.stamp)
    as_before.update(gaps_about(None))  # the raw point alone, read as current
    delayed = brain.counters.counts["scan_delayed"]  # every earlier scan came 50 ms late too
    brain.on_scan(scan)
    assert brain.gap_filter.state() == expected.state()
    assert abs(brain.gap_filter.state()[0] - as_before.state()[0]) > 1e-4
    assert brain.counters.counts["scan_delayed"] == delayed + 1 and delayed > 50


def test_a_scan_without_the_centre_point_still_measures_the_gaps_about_the_estimate() -> None:
    """A scan whose Target 1 point is missing (dropped, out of view) but which sees the neighbours updates
    the gaps about the Target 1 filter's estimate at its stamp; one that sees nobody leaves them alone."""
    import copy

    scenario = load_scenario("paper")
    world = World(scenario, seed=1)
    brains = {name: DefenderBrain(scenario.defender) for name in world.defender_names}
    name = world.defender_names[0]
    while world.t < 10.0 or not world.scans(name):  # Phase 1, ring formed; stop at a tick with a scan
        world.step(commands(step_brains(world, brains)))
    brain, scan = brains[name], world.scans(name)[0]
    brain.on_odometry(world.odometry(name))
    assert brain.phase is Phase.PHASE1 and brain.gap_filter.initialized and len(scan.friendlies) == 2
    assert "scan_delayed" not in brain.counters.counts  # no latency: every scan at its own tick
    blind = copy.deepcopy(brain)
    before = brain.gap_filter.state()
    # The expected update: the gaps about Target 1's estimate predicted to the scan's stamp, less the own position.
    expected = copy.deepcopy(brain)
    expected.ground.predict(scan.stamp)
    pose = expected._odometry[-1]
    params = expected.params.phase_filter
    centre, centre_std = gap_centre(expected.ground.mean().position - pose.position,
                                    expected.ground.mean().position - pose.position, params, refused=True)
    gaps = measure_gaps(centre, scan.friendlies @ pose.rotation.T, params.measurement_std, params.min_radius,
                        params.radial_band, centre_std)
    assert gaps is not None
    expected.gap_filter.update(gaps)
    brain.on_scan(replace(scan, target_ground=None))
    assert brain.gap_filter.state() != before and brain.gap_filter.counters.counts == blind.gap_filter.counters.counts
    np.testing.assert_array_equal(brain.gap_filter.state(), expected.gap_filter.state())
    blind.on_scan(replace(scan, target_ground=None, friendlies=np.zeros((0, 3))))
    assert blind.gap_filter.state() == before
