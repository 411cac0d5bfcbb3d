"""ROS-free simulator of the lab: vehicles, targets, sensors, the world and scenario files.

Nothing here imports ROS or reads a clock; time is the world's own fixed-step time in seconds.
"""

from target_protection.sim.scenario import Scenario, available_scenarios, load_scenario
from target_protection.sim.world import BREACHED, NEUTRALIZED, TIMEOUT, World, WorldTruth

__all__ = [
    "BREACHED",
    "NEUTRALIZED",
    "TIMEOUT",
    "Scenario",
    "World",
    "WorldTruth",
    "available_scenarios",
    "load_scenario",
]
