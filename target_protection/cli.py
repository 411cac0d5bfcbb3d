"""``target-protection``: the package's command line (one entry point, a subcommand per job).

Invalid input (an unknown scenario, a bad parameter) is reported on stderr with the offending key
and exit status 2, before anything is written.
"""

from __future__ import annotations

import argparse
import json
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
    path.write_text(json.dumps(document, indent=2, allow_nan=False) + "\n")


def _load(args: argparse.Namespace) -> Any:
    from target_protection.sim.scenario import load_scenario, parse_overrides

    return load_scenario(args.scenario, parse_overrides(args.param))


def cmd_simulate(args: argparse.Namespace) -> int:
    from target_protection.sim.runner import run

    scenario = _load(args)
    out = Path(args.out)
    if args.record:
        from target_protection.io.bag import record_run

        if (out / "bag").exists():
            raise UsageError(f"{out / 'bag'} exists: choose a new --out")
        result = record_run(out / "bag", scenario, args.seed)
    else:
        result = run(scenario, args.seed)
    return _report(result.log, out, args.no_figures)


def cmd_campaign(args: argparse.Namespace) -> int:
    from target_protection.campaign import run_campaign

    scenario = _load(args)
    if args.seeds < 1:
        raise UsageError("--seeds must be >= 1")
    summary = run_campaign(scenario, range(args.first_seed, args.first_seed + args.seeds), args.jobs, Path(args.out))
    print(json.dumps({k: summary[k] for k in ("runs", "success_rate", "consistency")}, indent=2))
    print(f"wrote {Path(args.out) / 'summary.json'}")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from target_protection.bench import run_bench

    report = run_bench(seed=args.seed)
    text = json.dumps(report, indent=2)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    print(text)
    return 0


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

    return _report(read_log(Path(args.bag)), Path(args.out), args.no_figures)


def cmd_replay(args: argparse.Namespace) -> int:
    from target_protection.io.bag import read_log, replay_offline

    out = Path(args.out)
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
    if args.rate < 0:
        raise UsageError("--rate must be >= 0")
    out = Path(args.out)
    if (out / "bag").exists():
        raise UsageError(f"{out / 'bag'} exists: choose a new --out")
    record = run_swarm(args.scenario, args.param, scenario, args.seed, out, args.rate, args.wall_timeout)
    _write_json(out / "launch.json", record)
    ros = {key: record.get(key) for key in ("rate", "pids", "tick_stats", "wall_time_s", "messages")}
    return _report(read_log(out / "bag"), out, args.no_figures, {"ros": ros})


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="target-protection",
        description="Decentralized UAV swarm protection of a ground target (no GPS, no communication).",
    )
    sub = parser.add_subparsers(dest="command", required=True)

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
    p.set_defaults(handler=cmd_simulate)

    p = sub.add_parser("campaign", help="Monte Carlo over seeds, in parallel: summary.json")
    scenario_args(p)
    p.add_argument("--seeds", type=int, required=True, help="number of seeds")
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=0, help="worker processes (0: one per core)")
    p.add_argument("--out", required=True)
    p.set_defaults(handler=cmd_campaign)

    p = sub.add_parser("swarm", help="the emulator and one ROS 2 process per Defender, recorded to DIR/bag")
    scenario_args(p)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True)
    p.add_argument("--rate", type=float, default=1.0, help="sim seconds per wall second (0: lock-step, fastest)")
    p.add_argument("--wall-timeout", type=float, default=None, help="give up after this many wall seconds")
    p.add_argument("--no-figures", action="store_true")
    p.set_defaults(handler=cmd_swarm)

    p = sub.add_parser("metrics", help="metrics.json and figures from any bag with our topics")
    p.add_argument("bag", help="rosbag2 directory (metadata.yaml + .mcap)")
    p.add_argument("--out", required=True)
    p.add_argument("--no-figures", action="store_true")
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
    p.set_defaults(handler=cmd_replay)

    p = sub.add_parser("bench", help="timings of the core and the headless simulator, as JSON")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", help="also write the JSON here")
    p.set_defaults(handler=cmd_bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.handler(args))
    except (ParameterError, UsageError, FileNotFoundError, BagError) as error:
        print(f"target-protection {args.command}: error: {error}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
