"""Flattening ``metrics.json`` into scalar keys, campaign statistics and the printed summary."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from target_protection.analysis.paper import PAPER, TARGETS


def flatten(metrics: Mapping[str, Any]) -> dict[str, float]:
    """Every numeric field under its dotted key; per-Defender maps averaged over Defenders.

    ``{"phases": {"phase1": {"target_rmse_m": {"d1": 0.02, "d2": 0.03}}}}`` → ``{"phase1.target_rmse_m": 0.025}``.
    """
    flat: dict[str, float] = {}
    defenders = set(metrics.get("defenders", []))

    def visit(prefix: str, value: Any) -> None:
        if isinstance(value, bool) or value is None:
            return
        if isinstance(value, (int, float)):
            flat[prefix] = float(value)
        elif isinstance(value, Mapping):
            if value and defenders and set(value) <= defenders:
                numbers = [float(v) for v in value.values() if isinstance(v, (int, float)) and not isinstance(v, bool)]
                if numbers:
                    flat[prefix] = float(np.mean(numbers))
                return
            for key, item in value.items():
                visit(f"{prefix}.{key}" if prefix else str(key), item)

    for key, value in metrics.items():
        if key in ("seed", "transitions", "rejected_inputs"):
            continue
        visit("" if key == "phases" else key, value)
    return flat


def statistics(runs: Sequence[Mapping[str, float]]) -> dict[str, dict[str, float]]:
    """{key: {mean, min, p5, p95, max}} over the runs that have that key."""
    keys = sorted({key for run in runs for key in run})
    result = {}
    for key in keys:
        values = np.array([run[key] for run in runs if key in run], dtype=float)
        result[key] = {
            "mean": float(values.mean()),
            "min": float(values.min()),
            "p5": float(np.percentile(values, 5)),
            "p95": float(np.percentile(values, 95)),
            "max": float(values.max()),
            "runs": int(values.size),
        }
    return result


def _per_defender(value: Any) -> str:
    if isinstance(value, Mapping):
        return "/".join("-" if v is None else f"{v:.3f}" for v in value.values())
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.3f}"
    return str(value)


def _delay(events: Mapping[str, float | None], start: str, end: str) -> float | None:
    """Seconds from event ``start`` to event ``end``; None unless both happened."""
    begin, finish = events.get(start), events.get(end)
    return None if begin is None or finish is None else finish - begin


def format_run_summary(metrics: Mapping[str, Any]) -> str:
    """A readable table of one run, our numbers beside the paper's and the project's targets."""
    events = metrics["event_times_s"]
    realtime = metrics["realtime_factor"]  # None for a bag (no wall time)
    lines = [
        f"scenario {metrics['scenario']}  seed {metrics['seed']}  outcome {metrics['outcome']}  "
        f"sim {metrics['sim_time_s']:.1f} s  realtime {'-' if realtime is None else f'x{_per_defender(realtime)}'}  "
        f"collisions {metrics['collisions']}  min Defender distance "
        f"{_per_defender(metrics['min_defender_distance_m'])} m (PHASE1, TRANSITION, PHASE2; target >= 0.5)",
        "events (s): " + ", ".join(
            f"{k} {'-' if v is None else f'{v:.2f}'}" for k, v in events.items()
        ) + f"; detection latency {_per_defender(metrics['detection_latency_s'])} s",
        f"phase 2 began {_per_defender(_delay(events, 'attack_start', 'phase2_start'))} s after the attack "
        f"(paper {PAPER['phase2_delay_s']}), neutralization at {_per_defender(events['neutralization_start'])} s "
        f"(paper {PAPER['event_times_s.neutralization_start']})",
        f"{'metric':34s} {'ours':28s} {'paper':20s} target",
    ]
    for phase, values in metrics["phases"].items():
        for name, value in values.items():
            key = f"{phase}.{name}"
            if value is None or (isinstance(value, Mapping) and all(v is None for v in value.values())):
                continue
            target = TARGETS.get(key)
            lines.append(
                f"{key:34s} {_per_defender(value):28s} {PAPER.get(key, ''):20s} "
                + (f"{target[0]} {target[1]}" if target else "")
            )
    return "\n".join(lines)
