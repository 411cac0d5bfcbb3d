"""``target-protection``: the package's command line (one entry point, a subcommand per job).

Invalid input (an unknown scenario, a bad parameter or option, an unreadable or damaged bag, an
unusable ``--out``) is reported on stderr as ``target-protection CMD: error: ...`` naming the offending
key, option or file, with exit status 2 and no traceback, before anything is written.

``--out`` rule: ``simulate``, ``swarm``, ``metrics`` and ``replay`` refuse an ``--out`` that already
holds results (``metrics.json``) unless ``--force`` is given, which overwrites the files this run
writes (others are left); an existing ``DIR/bag`` is never overwritten. ``campaign`` resumes a used
``--out`` instead (see its help). Result files are replaced atomically: an interrupted run leaves the
earlier file whole.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from target_protection.core.validation import ParameterError
from target_protection.io.bag import BagError

EXIT_USAGE = 2


class UsageError(Exception):
    """Bad input from the user: printed without a traceback, exit status 2."""


def _write_json(path: Path, document: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    partial.write_text(json.dumps(document, indent=2, allow_nan=False) + "\n")
    os.replace(partial, path)


def _fresh_out(out: str, force: bool, results: tuple[str, ...] = ("metrics.json",)) -> Path:
    """``--out`` as a folder that holds none of ``results`` (or ``force``): UsageError otherwise."""
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise UsageError(f"--out {out}: exists and is not a folder")
    held = [name for name in results if (path / name).exists()]
    if held and not force:
        raise UsageError(f"--out {out}: already holds results ({held[0]}); choose a new folder, "
                         "or pass --force to overwrite them")
    return path


def _finite_option(name: str, value: float | None, low: float = 0.0) -> None:
    if value is not None and not (math.isfinite(value) and value >= low):
        raise UsageError(f"{name} must be a finite number >= {low:g}, got {value!r}")


def _load(args: argparse.Namespace) -> Any:
    from target_protection.sim.scenario import load_scenario, parse_overrides

    return load_scenario(args.scenario, parse_overrides(args.param))


def cmd_simulate(args: argparse.Namespace) -> int:
    from target_protection.sim.runner import run

    scenario = _load(args)
    out = _fresh_out(args.out, args.force)
    if args.record:
        from target_protection.io.bag import record_run

        if (out / "bag").exists():
            raise UsageError(f"{out / 'bag'} exists: choose a new --out")
        result = record_run(out / "bag", scenario, args.seed)
    else:
        result = run(scenario, args.seed)
    return _report(result.log, out, args.no_figures)


def cmd_campaign(args: argparse.Namespace) -> int:
    from target_protection.campaign import CampaignError, expand_grid, parse_sweep, run_sweep
    from target_protection.sim.scenario import parse_overrides

    if args.seeds < 1:
        raise UsageError("--seeds must be >= 1")
    if args.first_seed < 0:
        raise UsageError(f"--first-seed must be >= 0, got {args.first_seed}")
    if args.jobs < 0:
        raise UsageError(f"--jobs must be >= 0, got {args.jobs}")
    # A used --out is resumed, not refused (finished runs are kept; another configuration is refused).
    out = _fresh_out(args.out, True)
    points = expand_grid([name.strip() for name in args.scenario.split(",")], parse_overrides(args.param),
                         parse_sweep(args.set))
    try:
        result = run_sweep(points, range(args.first_seed, args.first_seed + args.seeds), args.jobs, out,
                           resume=not args.force)
    except CampaignError as error:
        raise UsageError(str(error)) from None
    stale = f" ({result.stale} of them stale: made by other code)" if result.stale else ""
    print(f"{result.executed} runs executed{stale}, {result.resumed} resumed")
    if len(points) == 1 and not points[0].label:
        summary = result.summaries[0]
        print(json.dumps({k: summary[k] for k in ("runs", "success_rate", "consistency", "pcrb")}, indent=2))
        print(f"wrote {out / 'summary.json'}")
        return 0
    for point, summary in zip(points, result.summaries, strict=True):
        bound = summary["pcrb"]["phase1"]["bound_rmse_m"]
        rmse = summary["metrics"].get("phase1.target_rmse_m")
        print(f"{point.label}: runs {summary['runs']}, success {summary['success_rate']:.2f}, Phase 1 RMSE "
              + ("-" if rmse is None else f"{rmse['mean']:.4f}") + " m, PCRB "
              + ("-" if bound is None else f"{bound['mean']:.4f}") + " m")
    print(f"wrote {out / 'sweep.csv'}, {out / 'sweep.png'} and a summary.json per grid point")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    if args.ros:
        from target_protection.ros.swarm_bench import run_ros_bench

        rates = [_finite_rate(item) for item in args.ros.split(",")]
        report = run_ros_bench(rates, scenario_name=args.scenario, overrides=args.param, seed=args.seed,
                               out=Path(args.ros_out) if args.ros_out else None)
    else:
        from target_protection.bench import run_bench

        report = run_bench(seed=args.seed)
    text = json.dumps(report, indent=2)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    print(text)
    return 0


def _finite_rate(text: str) -> float:
    try:
        rate = float(text)
    except ValueError:
        raise UsageError(f"--ros: not a rate: {text!r}") from None
    if not (math.isfinite(rate) and rate > 0.0):
        raise UsageError(f"--ros: rates must be finite and > 0, got {text!r}")
    return rate


def _report(log: Any, out: Path, no_figures: bool, extra: dict[str, Any] | None = None) -> int:
    """metrics.json (+ figures) of a log, and the summary on stdout."""
    from target_protection.analysis.figures import write_figures
    from target_protection.analysis.metrics import compute_metrics
    from target_protection.analysis.summary import format_run_summary

    metrics = compute_metrics(log)
    metrics.update(extra or {})
    _write_json(out / "metrics.json", metrics)
    if not no_figures:
        write_figures(log, out / "figures")
    print(format_run_summary(metrics))
    print(f"wrote {out / 'metrics.json'}" + ("" if no_figures else f" and {out / 'figures'}/"))
    return 0


def cmd_metrics(args: argparse.Namespace) -> int:
    from target_protection.io.bag import read_log

    out = _fresh_out(args.out, args.force)
    return _report(read_log(Path(args.bag)), out, args.no_figures)


def cmd_replay(args: argparse.Namespace) -> int:
    from target_protection.io.bag import read_log, replay_offline

    out = _fresh_out(args.out, args.force)
    _finite_option("--wall-timeout", args.wall_timeout)
    if args.offline:
        return _report(replay_offline(Path(args.bag)), out, args.no_figures)
    from target_protection.ros.replay import run_replay

    if (out / "bag").exists():
        raise UsageError(f"{out / 'bag'} exists: choose a new --out")
    record = run_replay(Path(args.bag), out, wall_timeout_s=args.wall_timeout)
    _write_json(out / "launch.json", record)
    extra = {"ros": {key: record.get(key) for key in ("mode", "pids", "ticks", "late_ticks", "wall_time_s",
                                                       "messages")}}
    print(f"wrote {out / 'bag'}")
    return _report(read_log(out / "bag"), out, args.no_figures, extra)


def cmd_swarm(args: argparse.Namespace) -> int:
    from target_protection.io.bag import read_log
    from target_protection.ros.swarm import run_swarm

    scenario = _load(args)
    _finite_option("--rate", args.rate)
    _finite_option("--wall-timeout", args.wall_timeout)
    out = _fresh_out(args.out, args.force)
    if (out / "bag").exists():
        raise UsageError(f"{out / 'bag'} exists: choose a new --out")
    record = run_swarm(args.scenario, args.param, scenario, args.seed, out, args.rate, args.wall_timeout)
    _write_json(out / "launch.json", record)
    ros = {key: record.get(key) for key in ("rate", "pids", "tick_stats", "cpu", "wall_time_s", "messages")}
    return _report(read_log(out / "bag"), out, args.no_figures, {"ros": ros})


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="target-protection",
        description="Decentralized UAV swarm protection of a ground target (no GPS, no communication).",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    def force_arg(p: argparse.ArgumentParser, results: str = "DIR/metrics.json and DIR/figures/") -> None:
        p.add_argument("--force", action="store_true",
                       help=f"overwrite the results already in --out DIR ({results}); without it such a DIR is "
                            "refused (exit 2). An existing DIR/bag is never overwritten")

    def scenario_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--scenario", default="paper", help="scenario name (config/scenarios/NAME.yaml) or a path")
        p.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                       help="override a scenario parameter by dotted key, e.g. defender.encirclement.k_phi=1.5")

    p = sub.add_parser("simulate", help="one headless run: metrics.json, figures and a summary")
    scenario_args(p)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--record", action="store_true", help="also record the run to DIR/bag (rosbag2, MCAP)")
    force_arg(p)
    p.set_defaults(handler=cmd_simulate)

    p = sub.add_parser("campaign", help="Monte Carlo over seeds and parameter sweeps, in parallel, resumable",
                       description="Monte Carlo over seeds, optionally over a grid of parameter values "
                                   "(--set, and --scenario a,b,c): DIR/runs/ and DIR/summary.json, or one such "
                                   "folder per grid point plus DIR/sweep.csv and DIR/sweep.png. Rerun into the "
                                   "same DIR to resume: finished runs are kept (those made by other code of the "
                                   "package are run again), a DIR of another configuration is refused.")
    scenario_args(p)
    p.add_argument("--set", action="append", default=[], metavar="KEY=V1,V2,...",
                   help="sweep a scenario parameter over values (a YAML list without brackets); repeat for a grid "
                        "over several keys. --scenario a,b,c sweeps scenarios")
    p.add_argument("--seeds", type=int, required=True, help="number of seeds")
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=0, help="worker processes (0: one per core; 1: in this process)")
    p.add_argument("--out", required=True)
    p.add_argument("--force", action="store_true",
                   help="run every seed again, overwriting its files, even in a DIR of another configuration")
    p.set_defaults(handler=cmd_campaign)

    p = sub.add_parser("swarm", help="the emulator and one ROS 2 process per Defender, recorded to DIR/bag")
    scenario_args(p)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True)
    p.add_argument("--rate", type=float, default=1.0, help="sim seconds per wall second (0: lock-step, fastest)")
    p.add_argument("--wall-timeout", type=float, default=None, help="give up after this many wall seconds")
    p.add_argument("--no-figures", action="store_true")
    force_arg(p)
    p.set_defaults(handler=cmd_swarm)

    p = sub.add_parser("metrics", help="metrics.json and figures from any bag with our topics")
    p.add_argument("bag", help="rosbag2 directory (metadata.yaml + .mcap)")
    p.add_argument("--out", required=True)
    p.add_argument("--no-figures", action="store_true")
    force_arg(p)
    p.set_defaults(handler=cmd_metrics)

    p = sub.add_parser("replay", help="feed a bag's odometry and sensing into fresh Defenders; metrics",
                       description="Feed a bag's odometry and sensing (never its estimates) into fresh Defenders. "
                                   "Default: one defender_node process per Defender, lock-step on /clock from bag "
                                   "time, outputs recorded to DIR/bag. --offline: straight into the core, no ROS.")
    p.add_argument("bag", help="rosbag2 directory (metadata.yaml + .mcap)")
    p.add_argument("--out", required=True)
    p.add_argument("--offline", action="store_true",
                   help="straight into DefenderBrain, no ROS: reproduces a headless run's estimates exactly")
    p.add_argument("--wall-timeout", type=float, default=None, help="ROS replay: give up after this many wall seconds")
    p.add_argument("--no-figures", action="store_true")
    force_arg(p)
    p.set_defaults(handler=cmd_replay)

    p = sub.add_parser("bench", help="timings of the core and the headless simulator, as JSON",
                       description="Timings of the core and the headless simulator, as JSON. With --ros RATES: "
                                   "the swarm (one process per Defender) once per rate instead — on-time ticks, "
                                   "latency, CPU per process, and the highest rate meeting the on-time target "
                                   "(--scenario and --param apply to --ros only).")
    scenario_args(p)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ros", metavar="RATES", help="comma-separated swarm rates (sim s per wall s), e.g. 1,2,4")
    p.add_argument("--ros-out", metavar="DIR", help="keep each --ros run's bag and logs in DIR/rate-R")
    p.add_argument("--out", help="also write the JSON here")
    p.set_defaults(handler=cmd_bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one subcommand; its exit status (0, or 2 for invalid input: argparse's usage errors too)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:  # argparse has printed the usage error (or the help)
        return exit_.code if isinstance(exit_.code, int) else EXIT_USAGE
    try:
        return int(args.handler(args))
    except (ParameterError, UsageError, BagError, OSError) as error:  # OSError: a missing or unwritable path
        print(f"target-protection {args.command}: error: {error}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
