"""``target-protection bench``: what the core and the headless simulator cost, measured here.

Micro-benchmarks time the filters on realistic inputs with :mod:`timeit` (best of 5 repeats, per
call): ``liekf_update_us`` on a driving target (Φ, Q_d recomputed at every update, as in the runs),
``liekf_update_held_us`` on a standing one (the hold's track, with its motion test's line fit).
``defender_step_us`` is one Defender's whole 100 Hz tick (odometry, any scan, predict, decide, command)
over every tick of a headless paper run, update ticks included; the real-time factor
``realtime_factor["3"]`` comes from a separate untimed run of the same scenario and seed.

Scale: ``defender_step_us_at[n]`` (and its median, ``defender_step_p50_us_at``) is the same tick over
the first :data:`SCALE_WINDOW_S` of the ``swarm`` scenario sized for n (``swarm-N``: start-up, Phase 1,
the attack's detection and the flight to Target 2), the same window for every n so that the costs
compare; ``realtime_factor[n]`` (n = 10, 30, 100) is that run's simulated over wall time, the whole
simulator with n independent brains on this one machine (the per-tick clock reads cost < 1 % of it).
"""

from __future__ import annotations

import resource
import timeit
from collections.abc import Sequence
from typing import Any

import numpy as np

from target_protection.core.liekf import TargetLIEKF
from target_protection.core.params import DefenderParams
from target_protection.core.phase_gaps import PhaseGapFilter, measure_gaps
from target_protection.sim.runner import run
from target_protection.sim.scenario import load_scenario

TIMEIT_REPEATS = 5  # best of this many rounds


def _per_call_us(statement: Any, number: int) -> float:
    return min(timeit.repeat(statement, number=number, repeat=TIMEIT_REPEATS)) / number * 1e6


DRIVE_SPEED_M_S = 0.25  # the driving target of the update timing: a circle at this speed ...
DRIVE_YAW_RATE = 0.3  # rad/s ... and yaw rate (within Target 1's teleop commands)


def _update_us(params: DefenderParams, speed: float, yaw_rate: float, calls: int) -> float:
    """µs per 10 Hz scan (LIEKF predict to the stamp + update) on a target driving a circle at ``speed`` m/s
    and ``yaw_rate`` rad/s (0, 0: standing, the held track), fixes with σ = 0.02 m drawn along the true path
    beforehand (every timed call takes the next one, so the track stays consistent)."""
    rng = np.random.default_rng(0)
    warm_up = 64  # updates past the filter's start-up (heading resolved, or the hold entered)
    total = calls * TIMEIT_REPEATS + warm_up
    t = 0.1 * np.arange(total)
    heading = yaw_rate * t
    if yaw_rate:
        x, y = speed / yaw_rate * np.sin(heading), speed / yaw_rate * (1.0 - np.cos(heading))
    else:
        x, y = speed * t, np.zeros(total)
    fixes = np.column_stack((1.0 + x, 0.5 + y, np.full(total, 0.2))) + rng.normal(0.0, 0.02, (total, 3))
    N = 0.02**2 * np.eye(3)
    liekf = TargetLIEKF(params.target_ground)
    index = iter(range(total))

    def update() -> None:
        k = next(index)
        liekf.predict(t[k])
        liekf.update(t[k], fixes[k], N)

    for _ in range(warm_up):
        update()
    per_call = _per_call_us(update, calls)
    # What was timed is the path named: held or driving throughout, one track (χ² gating drops ~0.1 %).
    counts = liekf.counters
    if liekf.estimate().stopped != (speed == 0.0) or counts["initialized"] != 1 or counts["reinitialized"]:
        raise RuntimeError(f"bench: the filter lost the {'standing' if speed == 0.0 else 'driving'} target")
    return per_call


def _filter_timings(params: DefenderParams) -> dict[str, float]:
    liekf = TargetLIEKF(params.target_ground)
    liekf.update(0.0, np.array([1.0, 0.5, 0.2]), 0.02**2 * np.eye(3))
    clock = {"t": 0.0}

    def predict() -> None:
        clock["t"] += 0.01
        liekf.predict(clock["t"])

    predict_us = _per_call_us(predict, 20000)
    gaps = PhaseGapFilter(params.phase_filter)
    target = np.array([0.5, 0.0, -0.5])
    friendlies = np.array([[0.5 + 0.5 * np.cos(a), 0.5 * np.sin(a), 0.0] for a in (2.1, 4.2)])

    def gap_update() -> None:
        measurement = measure_gaps(target, friendlies, 0.02, params.phase_filter.min_radius)
        assert measurement is not None
        gaps.update(measurement)

    return {
        "liekf_predict_us": predict_us,
        "liekf_update_us": _update_us(params, DRIVE_SPEED_M_S, DRIVE_YAW_RATE, 2000) - predict_us,
        "liekf_update_held_us": _update_us(params, 0.0, 0.0, 2000) - predict_us,
        "phase_filter_update_us": _per_call_us(gap_update, 20000),
    }


SCALE_SIZES = (3, 10, 30, 100)
SCALE_WINDOW_S = 60.0  # s of each swarm run timed (the attack starts at 33 s)


def _scale_timings(seed: int, sizes: Sequence[int]) -> dict[str, dict[str, float]]:
    """``defender_step_us_at`` (mean), ``defender_step_p50_us_at`` (median: robust to the preemptions of a
    shared machine) and ``realtime_factor`` by swarm size, keys ``str(n)``."""
    report: dict[str, dict[str, float]] = {"defender_step_us_at": {}, "defender_step_p50_us_at": {},
                                           "realtime_factor": {}}
    for n in sizes:
        scenario = load_scenario("swarm", {"n_defenders": n, "duration_s": SCALE_WINDOW_S})
        result = run(scenario, seed, time_steps=True)
        steps = np.asarray(result.step_ns, dtype=float) / 1e3
        report["defender_step_us_at"][str(n)] = float(steps.mean())
        report["defender_step_p50_us_at"][str(n)] = float(np.median(steps))
        log = result.log
        report["realtime_factor"][str(n)] = float((log.t[-1] + log.dt) / log.wall_time_s)
    return report


def run_bench(seed: int = 0, sizes: Sequence[int] = SCALE_SIZES) -> dict[str, Any]:
    """The timings (µs, real-time factors, MB) as one JSON-ready mapping; ``sizes``: swarm sizes timed."""
    scenario = load_scenario("paper")
    report: dict[str, Any] = _filter_timings(scenario.defender)
    timed = run(scenario, seed, time_steps=True)
    steps = np.asarray(timed.step_ns, dtype=float) / 1e3
    report["defender_step_us"] = float(steps.mean())
    report["defender_step_p99_us"] = float(np.percentile(steps, 99))
    report["defender_ticks"] = int(steps.size)
    untimed = run(scenario, seed).log
    report["realtime_factor"] = {"3": float((untimed.t[-1] + untimed.dt) / untimed.wall_time_s)}
    scale = _scale_timings(seed, sizes)
    report["defender_step_us_at"] = scale["defender_step_us_at"]
    report["defender_step_p50_us_at"] = scale["defender_step_p50_us_at"]
    report["realtime_factor"].update({n: factor for n, factor in scale["realtime_factor"].items() if n != "3"})
    report["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return report
