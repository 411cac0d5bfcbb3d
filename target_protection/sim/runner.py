"""Headless run: the simulated world and one independent :class:`DefenderBrain` per Defender.

Each brain gets only what its ROS node would get: its own odometry every tick and its own sensor
scans when they are delivered. The runner records ground truth, every brain's telemetry and the capture
stamps of the scans that delivered each target to each Defender into a
:class:`~target_protection.analysis.runlog.RunLog`, and optionally times each Defender's tick.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from target_protection.analysis.consistency import consistency_sample
from target_protection.analysis.runlog import RunLog, allocate, sample_defender, truncate
from target_protection.core.brain import DefenderBrain
from target_protection.core.types import Command, Phase
from target_protection.sim.scenario import Scenario
from target_protection.sim.world import World, WorldTruth


@dataclass
class RunResult:
    log: RunLog
    step_ns: list[int] = field(default_factory=list)  # one Defender's whole tick, when timed


def run(
    scenario: Scenario,
    seed: int,
    *,
    time_steps: bool = False,
    on_tick: Callable[[World, dict[str, DefenderBrain], dict[str, Command]], None] | None = None,
) -> RunResult:
    """Run ``scenario`` with ``seed`` to its outcome. ``on_tick`` sees the world, the brains and their
    commands each tick (recording a bag, say) after the brains have stepped and before the world
    advances."""
    world = World(scenario, seed)
    brains = {name: DefenderBrain(scenario.defender) for name in world.defender_names}
    samples = math.ceil(scenario.duration_s / world.dt) + 2
    log = allocate(scenario.name, seed, world.defender_names, samples, world.dt)
    index = {name: i for i, name in enumerate(world.defender_names)}
    consistency: list[tuple[float, int, float, float]] = []
    # Per Defender: (capture stamp, delivery time) of each scan that delivered Target 1, Target 2.
    fixes: dict[str, tuple[list[tuple[float, float]], list[tuple[float, float]]]] = {
        name: ([], []) for name in world.defender_names}
    step_ns: list[int] = []
    clock = time.perf_counter_ns
    wall_start = time.perf_counter()
    k = 0
    while world.outcome is None and k < samples:
        t = world.t
        commands: dict[str, Command] = {}
        truth = world.truth
        active = world.active_defenders()
        for name in active:
            brain = brains[name]
            started = clock() if time_steps else 0
            brain.on_odometry(world.odometry(name))
            updated = False
            scans = world.scans(name)
            for scan in scans:
                brain.on_scan(scan)
                updated |= brain.last_ground_update is not None and brain.last_ground_update.accepted
            command = brain.step(t)
            if time_steps:
                step_ns.append(clock() - started)
            ground_fixes, intruder_fixes = fixes[name]
            for scan in scans:  # outside the timed tick
                if scan.target_ground is not None:
                    ground_fixes.append((scan.stamp, t))
                if scan.intruder is not None:
                    intruder_fixes.append((scan.stamp, t))
            if command is not None:
                commands[name] = command
            if updated and brain.phase is Phase.PHASE1:
                consistency.append(consistency_sample(
                    t, index[name], brain, truth.odom_from_world[index[name]], truth.ground_position,
                    truth.ground_heading, truth.ground_yaw_rate, truth.ground_speed))
        _record(log, k, truth, [(index[name], brains[name]) for name in active], t)
        if on_tick is not None:
            on_tick(world, brains, commands)
        world.step(commands)
        k += 1
    log = truncate(log, k)
    log.wall_time_s = time.perf_counter() - wall_start
    log.outcome = world.outcome or "timeout"
    log.events = world.events()
    log.transitions = [
        {**transition.as_dict(), "defender": name}
        for name, brain in brains.items()
        for transition in brain.mission.transitions
    ]
    log.consistency = np.array(consistency, dtype=float).reshape(-1, 4)
    # In capture order (delivery order is capture order but for latency jitter).
    for i, name in enumerate(world.defender_names):
        ground, intruder = (np.array(sorted(pairs), dtype=float).reshape(-1, 2) for pairs in fixes[name])
        log.ground_fix_stamps[i], log.ground_fix_delivered[i] = ground[:, 0].copy(), ground[:, 1].copy()
        log.intruder_fix_stamps[i], log.intruder_fix_delivered[i] = intruder[:, 0].copy(), intruder[:, 1].copy()
    log.counters = {name: brain.rejections() for name, brain in brains.items()}
    return RunResult(log, step_ns)


def _record(log: RunLog, k: int, truth: WorldTruth, active: list[tuple[int, DefenderBrain]], t: float) -> None:
    """Sample k: the truth, and each active Defender's (log index, brain) phase, filter means (no
    covariance), gaps and radius; a removed Defender's row keeps the log's ABSENT and NaN."""
    log.t[k] = t
    log.ground_position[k] = truth.ground_position
    log.ground_heading[k] = truth.ground_heading
    log.ground_speed[k] = truth.ground_speed
    log.ground_yaw_rate[k] = truth.ground_yaw_rate
    log.intruder_position[k] = truth.intruder_position
    log.intruder_velocity[k] = truth.intruder_velocity
    log.defender_position[k] = truth.defender_positions
    log.odom_from_world[k] = truth.odom_from_world
    phase, gaps, radius = log.phase[k], log.gaps[k], log.radius[k]
    est_ground, est_intruder = log.est_ground[k], log.est_intruder[k]
    for i, brain in active:
        phase[i], ground_row, intruder_row, defender_gaps, radius[i] = sample_defender(brain)
        if ground_row is not None:
            est_ground[i] = ground_row
        if intruder_row is not None:
            est_intruder[i] = intruder_row
        if defender_gaps is not None:
            gaps[i] = defender_gaps
