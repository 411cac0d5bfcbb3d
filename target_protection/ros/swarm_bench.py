"""``target-protection bench --ros RATES``: how the ROS swarm keeps up with the clock, measured here.

For each rate (sim seconds per wall second) the scenario runs as separate processes with
:func:`~target_protection.ros.swarm.run_swarm`, and the launch record is reduced to what the real-time
targets are about: the worst Defender's share of on-time ticks (its command published before the
emulator's next tick), the sensor-to-command latency (median and p99, worst Defender), and the CPU
share of one core per process over the simulated run. ``highest_on_time_rate`` is the highest rate
tried at which every Defender still had at least :data:`ON_TIME_TARGET` of its ticks on time and the run
kept its rate (``achieved_rate``: sim seconds per wall second from the first ``/clock``).
"""

from __future__ import annotations

import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from target_protection.ros.swarm import run_swarm
from target_protection.sim.scenario import load_scenario, parse_overrides

ON_TIME_TARGET = 0.99
KEPT_RATE = 0.95  # share of the requested rate a run must achieve to count


def launch_summary(record: Mapping[str, Any], defenders: Sequence[str]) -> dict[str, Any]:
    """The real-time figures of one launch record (see :func:`run_swarm`); None where not measured."""
    ticks = record.get("tick_stats") or {}
    stats = [ticks[name] for name in defenders if name in ticks]

    def worst(key: str, pick: Any) -> float | None:
        values = [s[key] for s in stats if s.get(key) is not None]
        return float(pick(values)) if values else None

    cpu = record.get("cpu") or {}
    defender_cpu = [cpu[name] for name in defenders if cpu.get(name) is not None]
    return {
        "outcome": record.get("outcome"),
        "wall_time_s": record.get("wall_time_s"),
        "achieved_rate": record.get("achieved_rate"),
        "on_time_fraction_min": worst("on_time_fraction", min),
        "latency_median_ms_max": worst("latency_median_ms", max),
        "latency_p99_ms_max": worst("latency_p99_ms", max),
        "defender_cpu_max": max(defender_cpu) if defender_cpu else None,
        "defender_cpu_mean": sum(defender_cpu) / len(defender_cpu) if defender_cpu else None,
        "emulator_cpu": cpu.get("emulator"),
        "recorder_cpu": cpu.get("launcher"),
    }


def highest_on_time_rate(rows: Mapping[float, Mapping[str, Any]]) -> float | None:
    """The highest rate whose worst Defender met :data:`ON_TIME_TARGET` while the run kept that rate
    (achieved ≥ :data:`KEPT_RATE` of it: a late emulator tick restarts the schedule, so an overloaded
    run slows down instead of missing ticks); None if none did."""
    good = [rate for rate, row in rows.items()
            if row["on_time_fraction_min"] is not None and row["on_time_fraction_min"] >= ON_TIME_TARGET
            and row["achieved_rate"] is not None and row["achieved_rate"] >= KEPT_RATE * rate]
    return max(good) if good else None


def run_ros_bench(rates: Sequence[float], *, scenario_name: str = "paper", overrides: Sequence[str] = (),
                  seed: int = 0, out: Path | None = None) -> dict[str, Any]:
    """Run the swarm once per rate (each in ``out/rate-R``, or a temporary folder) and summarize."""
    scenario = load_scenario(scenario_name, parse_overrides(overrides))
    rows: dict[float, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory(prefix="tp-ros-bench-") as scratch:
        base = out if out is not None else Path(scratch)
        for rate in rates:
            record = run_swarm(scenario_name, overrides, scenario, seed, base / f"rate-{rate:g}", rate)
            rows[rate] = launch_summary(record, scenario.defender_names)
    return {
        "scenario": scenario.name,
        "seed": seed,
        "rates": {f"{rate:g}": row for rate, row in rows.items()},
        "on_time_target": ON_TIME_TARGET,
        "highest_on_time_rate": highest_on_time_rate(rows),
    }
