"""Brains stepped in a simulated world as the headless runner steps them, for tests that also need a
Defender's own inputs (shared by the brain and hostile-input tests)."""

from __future__ import annotations

from target_protection.core.brain import DefenderBrain
from target_protection.core.types import Command, Odometry, SensorScan
from target_protection.sim.world import World

Ticked = dict[str, tuple[Odometry, tuple[SensorScan, ...], Command | None]]


def step_brains(world: World, brains: dict[str, DefenderBrain]) -> Ticked:
    """One tick at ``world.t``: every brain takes its own odometry and delivered scans, then steps. Returns each
    Defender's (odometry, scans, command); the world is not advanced (:func:`commands`)."""
    ticked: Ticked = {}
    for name, brain in brains.items():
        odometry, scans = world.odometry(name), tuple(world.scans(name))
        brain.on_odometry(odometry)
        for scan in scans:
            brain.on_scan(scan)
        ticked[name] = (odometry, scans, brain.step(world.t))
    return ticked


def commands(ticked: Ticked) -> dict[str, Command]:
    """The set-points of a tick, for ``World.step``."""
    return {name: command for name, (_, _, command) in ticked.items() if command is not None}
