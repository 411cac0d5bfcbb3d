"""Monte Carlo campaign: one headless run per seed, in parallel worker processes.

``DIR/runs/seed-NNNN.json`` holds each run's metrics; ``DIR/summary.json`` the statistics over runs
(every numeric metric under its flattened key) and the filter consistency across runs (SPEC §9).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from target_protection.analysis.consistency import consistency_summary
from target_protection.analysis.metrics import compute_metrics
from target_protection.analysis.summary import flatten, statistics
from target_protection.sim.runner import run
from target_protection.sim.scenario import Scenario


def _one_run(job: tuple[Scenario, int]) -> tuple[int, dict[str, Any], list[list[float]]]:
    scenario, seed = job
    log = run(scenario, seed).log
    return seed, compute_metrics(log), log.consistency.tolist()


def run_campaign(scenario: Scenario, seeds: Iterable[int], jobs: int, out: Path) -> dict[str, Any]:
    """Run every seed (``jobs`` processes; 0 = one per core), write and return the summary."""
    seeds = list(seeds)
    workers = jobs if jobs > 0 else (os.cpu_count() or 1)
    runs_dir = out / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    results: dict[int, dict[str, Any]] = {}
    consistency: list[np.ndarray] = []
    tasks = [(scenario, seed) for seed in seeds]
    with get_context("fork").Pool(min(workers, len(tasks))) as pool:
        progress = tqdm(pool.imap_unordered(_one_run, tasks), total=len(tasks), desc=scenario.name, unit="run")
        for seed, metrics, samples in progress:
            results[seed] = metrics
            consistency.append(np.asarray(samples, dtype=float).reshape(-1, 4))
            (runs_dir / f"seed-{seed:04d}.json").write_text(json.dumps(metrics, indent=2) + "\n")
    ordered = [results[seed] for seed in sorted(results)]
    summary = {
        "scenario": scenario.name,
        "seeds": sorted(results),
        "runs": len(ordered),
        "success_rate": float(np.mean([m["outcome"] == "neutralized" for m in ordered])) if ordered else None,
        "outcomes": {o: sum(m["outcome"] == o for m in ordered) for o in ("neutralized", "breached", "timeout")},
        "metrics": statistics([flatten(m) for m in ordered]),
        "consistency": consistency_summary(consistency),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
