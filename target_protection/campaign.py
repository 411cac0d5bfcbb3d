"""Monte Carlo campaigns and parameter sweeps: one headless run per seed, in worker processes, resumable.

A *grid point* is one resolved scenario (a named scenario, the fixed ``--param`` overrides and one
value of every swept key); a campaign runs it for every seed. Layout of the output folder DIR:

* one point (no sweep): ``DIR/config.json``, ``DIR/runs/seed-NNNN.json``, ``DIR/summary.json``;
* a sweep: the same in ``DIR/<label>/`` for every point (label: ``key=value`` pairs, filesystem-safe),
  and the grid-level table ``DIR/sweep.csv`` and figure ``DIR/sweep.png`` (:mod:`analysis.sweep`).

A run file holds ``{format, seed, scenario_hash, code_hash, metrics, pcrb, consistency}``: the run's
``metrics.json`` document, its posterior Cramér–Rao bound (:mod:`analysis.pcrb`) and its Target 1
consistency samples (rows t, Defender index, NEES, NIS; JSON null for a NaN). ``config.json`` holds the
resolved scenario and its hash (SHA-256 of its canonical JSON); ``code_hash`` is that of the package's
source (:func:`code_hash`). **Resume**: a seed whose run file parses, with the same seed, scenario hash,
code hash and file layout (``RUN_FORMAT``), is not run again; a folder holding another configuration is
refused as a whole (:class:`CampaignError`), never mixed (``--force`` runs every seed again and removes
the run files of another configuration); a file that does not parse, of an older layout,
or made by other code (*stale*: the package changed since) is run again. Every file is written to a
temporary name and renamed, so an interrupted campaign leaves whole files only. A summary covers the
seeds asked for, run now or earlier.
"""

from __future__ import annotations

import functools
import hashlib
import itertools
import json
import math
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from tqdm import tqdm

from target_protection.analysis.consistency import consistency_summary
from target_protection.analysis.metrics import compute_metrics
from target_protection.analysis.pcrb import run_pcrb, summarize_pcrb
from target_protection.analysis.summary import flatten, statistics
from target_protection.analysis.sweep import sweep_csv, sweep_figure, sweep_rows
from target_protection.core.validation import ParameterError
from target_protection.sim.runner import run
from target_protection.sim.scenario import Scenario, load_scenario

SCENARIO_AXIS = "scenario"  # the sweep axis of ``--scenario a,b,c``
RUN_FORMAT = 1  # layout of a run file; a file of another layout is run again
_LABEL_UNSAFE = re.compile(r"[^A-Za-z0-9._=+-]")
_LABEL_MAX = 120  # characters of a point label before it is shortened with a hash


class CampaignError(Exception):
    """A campaign that must not run as asked (an output folder holding another configuration)."""


@dataclass(frozen=True)
class GridPoint:
    """One point of a sweep: ``values`` maps each swept key (``scenario`` for the scenario axis) to its
    value here; ``label`` names its folder ("" for a campaign without sweep: DIR itself)."""

    label: str
    values: dict[str, Any]
    scenario: Scenario
    hash: str = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "hash", scenario_hash(self.scenario))


@dataclass
class CampaignResult:
    """What a campaign did: the summary of every point (grid order), and the runs executed now or kept."""

    summaries: list[dict[str, Any]]
    executed: int
    resumed: int
    stale: int = 0  # of the executed: runs on file made by other code, run again


@functools.cache
def code_hash() -> str:
    """SHA-256 of this package's Python source (every ``*.py`` under it, by relative path and content):
    a run made by other code is not resumed, whatever its configuration."""
    package = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for path in sorted(package.rglob("*.py")):
        digest.update(path.relative_to(package).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


def scenario_hash(scenario: Scenario) -> str:
    """SHA-256 (hex) of the resolved scenario's canonical JSON: equal exactly when every parameter is."""
    text = json.dumps(asdict(scenario), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def parse_sweep(items: Sequence[str]) -> dict[str, list[Any]]:
    """``["sensors.noise_std=0.01,0.02", ...]`` → ``{"sensors.noise_std": [0.01, 0.02]}``.

    The values are one YAML flow sequence (``a,b`` reads as ``[a, b]``: lists and quoted strings work,
    ``[1, 2],[3, 4]``); a key may be given once, with at least one value and no value twice.
    """
    sweep: dict[str, list[Any]] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ParameterError(item, "a sweep must be KEY=V1,V2,...")
        if key == SCENARIO_AXIS:
            raise ParameterError(key, "sweep scenarios with --scenario a,b,c")
        if key in sweep:
            raise ParameterError(key, "swept twice: give all its values in one --set")
        try:
            values = yaml.safe_load(f"[{text}]")
        except yaml.YAMLError as error:
            raise ParameterError(key, f"invalid values {text!r}: {error}") from None
        if not values:
            raise ParameterError(key, "needs at least one value")
        if len({json.dumps(v, sort_keys=True) for v in values}) != len(values):
            raise ParameterError(key, f"repeats a value: {text!r}")
        sweep[key] = values
    return sweep


def _format_value(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value, separators=(",", ":"))


def point_label(values: Mapping[str, Any]) -> str:
    """Folder name of a grid point: ``key=value`` pairs joined by ``__``, characters outside
    ``[A-Za-z0-9._=+-]`` replaced by ``_``, shortened with a hash of the whole beyond 120 characters."""
    text = "__".join(f"{key}={_format_value(value)}" for key, value in values.items())
    label = _LABEL_UNSAFE.sub("_", text)
    if len(label) > _LABEL_MAX:
        digest = hashlib.sha256(text.encode()).hexdigest()[:12]
        label = f"{label[: _LABEL_MAX - 13]}-{digest}"
    return label


def expand_grid(scenarios: Sequence[str], overrides: Mapping[str, object],
                sweep: Mapping[str, Sequence[object]]) -> list[GridPoint]:
    """Every grid point, each loaded and validated before anything runs.

    ``scenarios``: names or paths (more than one makes them the last axis, after the swept keys in
    order); ``overrides``: fixed dotted keys; ``sweep``: dotted key → values. The Cartesian product in
    that order, the first key varying slowest. Raises :class:`ParameterError` naming the key and the
    grid point of the first invalid value, :class:`FileNotFoundError` for an unknown scenario.
    """
    if not scenarios:
        raise ParameterError(SCENARIO_AXIS, "needs at least one scenario")
    if len(set(scenarios)) != len(scenarios):
        raise ParameterError(SCENARIO_AXIS, f"repeats a scenario: {','.join(scenarios)}")
    for key in sweep:
        if key in overrides:
            raise ParameterError(key, "is both a fixed --param and a swept --set key")
    axes: dict[str, Sequence[object]] = dict(sweep)
    if len(scenarios) > 1:
        axes[SCENARIO_AXIS] = list(scenarios)
    points: list[GridPoint] = []
    for combination in itertools.product(*axes.values()):
        values = dict(zip(axes, combination, strict=True))
        name = str(values.get(SCENARIO_AXIS, scenarios[0]))
        label = point_label(values) if axes else ""
        point_overrides = {**overrides, **{k: v for k, v in values.items() if k != SCENARIO_AXIS}}
        try:
            scenario = load_scenario(name, point_overrides)
        except ParameterError as error:
            where = f" (grid point {label})" if label else ""
            raise ParameterError(error.key, f"{error.message}{where}") from None
        points.append(GridPoint(label, values, scenario))
    labels = [p.label for p in points]
    if len(set(labels)) != len(labels):
        duplicate = next(label for label in labels if labels.count(label) > 1)
        raise ParameterError(SCENARIO_AXIS if SCENARIO_AXIS in axes else next(iter(axes)),
                             f"two grid points share the folder name {duplicate!r}")
    return points


# ------------------------------------------------------------------------------------------ files


def write_atomic(path: Path, content: str | bytes) -> None:
    """Write ``content`` to a temporary file beside ``path`` and rename it over ``path`` (atomic on POSIX)."""
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        if isinstance(content, str):
            temporary.write_text(content)
        else:
            temporary.write_bytes(content)
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)


def _run_path(folder: Path, seed: int) -> Path:
    return folder / "runs" / f"seed-{seed:04d}.json"


def _read_record(path: Path) -> dict[str, Any] | None:
    """The JSON object stored at ``path``; None if absent, unreadable or not an object."""
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) else None


def _load_run(path: Path, seed: int, expected_hash: str) -> dict[str, Any] | None:
    """The run stored at ``path`` (maybe stale: see its ``code_hash``), None if absent or unreadable;
    refuses another configuration."""
    record = _read_record(path)
    if record is None or record.get("seed") != seed or record.get("format") != RUN_FORMAT:
        return None
    if record.get("scenario_hash") != expected_hash:
        raise CampaignError(f"{path} is a run of another scenario configuration: choose a new --out")
    return record


def _check_folder(folder: Path, point: GridPoint) -> None:
    config = folder / "config.json"
    if not config.exists():
        return
    try:
        stored = json.loads(config.read_text()).get("scenario_hash")
    except (OSError, ValueError, AttributeError):
        raise CampaignError(f"{config} does not parse: choose a new --out, or pass --force to run every seed "
                            "again") from None
    if stored != point.hash:
        raise CampaignError(f"{folder} holds runs of another scenario configuration "
                            f"(hash {str(stored)[:12]}, now {point.hash[:12]}): choose a new --out")


def _remove_other_configurations(folder: Path, point: GridPoint) -> None:
    """Delete the run files in ``folder`` that are not of ``point``'s configuration (or do not parse)."""
    for path in sorted((folder / "runs").glob("seed-*.json")):
        record = _read_record(path)
        if record is None or record.get("scenario_hash") != point.hash:
            path.unlink()


# ------------------------------------------------------------------------------------------ runs


def _one_run(job: tuple[int, Scenario, str, int]) -> tuple[int, int, dict[str, Any]]:
    """Worker: one seed of one grid point → (point index, seed, run record)."""
    index, scenario, digest, seed = job
    log = run(scenario, seed).log
    metrics = compute_metrics(log)
    samples = [[None if math.isnan(v) else v for v in row] for row in log.consistency.tolist()]
    record = {"format": RUN_FORMAT, "seed": seed, "scenario_hash": digest, "code_hash": code_hash(),
              "metrics": metrics, "pcrb": run_pcrb(log, scenario, metrics), "consistency": samples}
    return index, seed, record


def summarize(point: GridPoint, records: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The ``summary.json`` document of a grid point's run records (ordered by seed)."""
    metrics = [r["metrics"] for r in records]
    samples = [np.array(r["consistency"], dtype=float).reshape(-1, 4) for r in records]
    return {
        "scenario": point.scenario.name,
        "sweep": point.values,
        "scenario_hash": point.hash,
        "seeds": [r["seed"] for r in records],
        "runs": len(records),
        "success_rate": float(np.mean([m["outcome"] == "neutralized" for m in metrics])) if metrics else None,
        "outcomes": {o: sum(m["outcome"] == o for m in metrics) for o in ("neutralized", "breached", "timeout")},
        "metrics": statistics([flatten(m) for m in metrics]),
        "consistency": consistency_summary(samples),
        "pcrb": summarize_pcrb([r["pcrb"] for r in records]),
    }


def run_sweep(points: Sequence[GridPoint], seeds: Iterable[int], jobs: int, out: Path, resume: bool = True,
              progress: bool = True) -> CampaignResult:
    """Run every seed of every grid point (``jobs`` processes, 0 = one per core; 1 runs in this process)
    and write the run files, the summaries and, for a sweep, the table and figure.

    ``resume``: skip finished runs; every folder is checked before anything runs, and one holding another
    configuration raises :class:`CampaignError` with nothing written. Without it every seed runs again
    and its files are overwritten, whatever the folder held; run files of another configuration (other
    seeds of what the folder held before) are removed, so that the folder can be resumed afterwards.
    """
    seeds = sorted(set(seeds))
    folders = [out / p.label if p.label else out for p in points]
    for folder, point in zip(folders, points, strict=True):
        if resume:
            _check_folder(folder, point)
        else:
            _remove_other_configurations(folder, point)
    records: list[dict[int, dict[str, Any]]] = [{} for _ in points]
    tasks: list[tuple[int, Scenario, str, int]] = []
    stale = 0
    for index, (folder, point) in enumerate(zip(folders, points, strict=True)):
        for seed in seeds:
            record = _load_run(_run_path(folder, seed), seed, point.hash) if resume else None
            if record is not None and record.get("code_hash") == code_hash():
                records[index][seed] = record
                continue
            stale += record is not None
            tasks.append((index, point.scenario, point.hash, seed))
    for folder, point in zip(folders, points, strict=True):
        (folder / "runs").mkdir(parents=True, exist_ok=True)
        config = {"scenario_hash": point.hash, "sweep": point.values, "scenario": asdict(point.scenario)}
        write_atomic(folder / "config.json", json.dumps(config, indent=2) + "\n")
    name = points[0].scenario.name if len(points) == 1 else "sweep"
    bar = tqdm(total=len(tasks), desc=name, unit="run", disable=not progress or not tasks)
    workers = min(jobs if jobs > 0 else (os.cpu_count() or 1), len(tasks))

    def store(result: tuple[int, int, dict[str, Any]]) -> None:
        index, seed, record = result
        write_atomic(_run_path(folders[index], seed), json.dumps(record, allow_nan=False) + "\n")
        records[index][seed] = record
        bar.update()

    if workers <= 1:
        for task in tasks:
            store(_one_run(task))
    else:
        with get_context("fork").Pool(workers) as pool:
            for result in pool.imap_unordered(_one_run, tasks):
                store(result)
    bar.close()
    summaries = []
    for folder, point, done in zip(folders, points, records, strict=True):
        summary = summarize(point, [done[seed] for seed in seeds])
        write_atomic(folder / "summary.json", json.dumps(summary, indent=2, allow_nan=False) + "\n")
        summaries.append(summary)
    if any(p.label for p in points):
        keys = list(points[0].values)
        rows = sweep_rows(keys, [p.label for p in points], summaries)
        write_atomic(out / "sweep.csv", sweep_csv(rows))
        write_atomic(out / "sweep.png", sweep_figure(keys, rows))
    resumed = sum(len(r) for r in records) - len(tasks)
    return CampaignResult(summaries, executed=len(tasks), resumed=resumed, stale=stale)


def run_campaign(scenario: Scenario, seeds: Iterable[int], jobs: int, out: Path, resume: bool = True,
                 progress: bool = True) -> dict[str, Any]:
    """One scenario, every seed, into ``out`` (config.json, runs/, summary.json; see :func:`run_sweep`): the summary."""
    return run_sweep([GridPoint("", {}, scenario)], seeds, jobs, out, resume, progress).summaries[0]
