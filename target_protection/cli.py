"""``target-protection``: the package's command line (one entry point, a subcommand per job).

Exit status (:data:`EXIT_STATUSES`): 0 success; 2 invalid input (an unknown scenario, a bad parameter
or option, a missing, unreadable or damaged input, an unusable ``--out``), reported on stderr as
``target-protection CMD: error: ...`` naming the offending key, option or file, with no traceback,
before anything is written; 1 a failure while running (``--wall-timeout`` reached, a ROS process that
died, a write that failed midway), reported as ``target-protection CMD: failed: ...``.

``--out`` rule: ``simulate``, ``swarm``, ``metrics`` and ``replay`` refuse an ``--out DIR`` that already
holds this command's results (``DIR/metrics.json``; ``DIR/bag`` for the commands that record one:
``simulate --record``, ``swarm``, ``replay`` without ``--offline``) unless ``--force`` is given, which
replaces what this run writes and leaves every other file of DIR alone: result files are replaced
atomically (an interrupted run leaves the earlier file whole); a previous ``DIR/bag`` folder is removed
when the new recording starts. ``campaign`` resumes a used ``--out`` instead (see its help).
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

EXIT_FAILURE = 1
EXIT_USAGE = 2
EXIT_STATUSES = ("exit status: 0 success; 2 invalid input (a bad option, scenario or parameter, a missing, "
                 "unreadable or damaged input, an unusable --out), reported before anything is written; "
                 "1 a failure while running (--wall-timeout reached, a ROS process that died, a failed write)")

# Invalid input: exit 2. OSError subclasses here are a path given on the command line that is missing,
# unreadable or unwritable; any other OSError (TimeoutError, a full disk, ...) is a runtime failure.
_INPUT_ERRORS = (FileNotFoundError, PermissionError, NotADirectoryError, IsADirectoryError, FileExistsError)
_RUNTIME_ERRORS = (OSError, RuntimeError)
_RESULTS = ("metrics.json",)
_RECORDED = ("metrics.json", "bag")


class UsageError(Exception):
    """Bad input from the user: printed without a traceback, exit status 2."""


def _write_json(path: Path, document: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    partial.write_text(json.dumps(document, indent=2, allow_nan=False) + "\n")
    os.replace(partial, path)


def _writable(option: str, path: Path) -> None:
    """UsageError unless ``path`` can be written: an existing writable file or folder, or a path whose
    nearest existing ancestor is a writable folder."""
    ancestor = path
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if ancestor.is_dir():
        writable = os.access(ancestor, os.W_OK | os.X_OK)
    elif ancestor == path:  # an existing file, to be replaced
        writable = os.access(path, os.W_OK)
    else:
        raise UsageError(f"{option} {path}: {ancestor} is not a folder")
    if not writable:
        raise UsageError(f"{option} {path}: {ancestor} is not writable")


def _out_folder(option: str, out: str) -> Path:
    """``option``'s value as a folder that exists or can be created, and written: UsageError otherwise."""
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise UsageError(f"{option} {out}: exists and is not a folder")
    _writable(option, path)
    return path


def _fresh_out(out: str, force: bool, results: tuple[str, ...] = _RESULTS) -> Path:
    """``--out`` as a writable folder that holds none of ``results`` (or ``force``): UsageError otherwise."""
    path = _out_folder("--out", out)
    held = [name for name in results if (path / name).exists() or (path / name).is_symlink()]
    if held and not force:
        raise UsageError(f"--out {out}: already holds results ({held[0]}); choose a new folder, "
                         "or pass --force to replace them")
    return path


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def _seed_option(name: str, value: int) -> None:
    if value < 0:
        raise UsageError(f"{name} must be >= 0, got {value}")


def _finite_option(name: str, value: float | None, low: float = 0.0) -> None:
    if value is not None and not (math.isfinite(value) and value >= low):
        raise UsageError(f"{name} must be a finite number >= {low:g}, got {value!r}")


def _load(args: argparse.Namespace) -> Any:
    from target_protection.sim.scenario import load_scenario, parse_overrides

    return load_scenario(args.scenario, parse_overrides(args.param))


def cmd_simulate(args: argparse.Namespace) -> int:
    from target_protection.sim.runner import run

    _seed_option("--seed", args.seed)
    out = _fresh_out(args.out, args.force, _RECORDED if args.record else _RESULTS)
    scenario = _load(args)
    if args.record:
        from target_protection.io.bag import record_run

        result = record_run(out / "bag", scenario, args.seed, overwrite=args.force)
        print(f"recorded {out / 'bag'}")
    else:
        result = run(scenario, args.seed)
    return _report(result.log, out, args.no_figures)


def cmd_campaign(args: argparse.Namespace) -> int:
    from target_protection.campaign import CampaignError, expand_grid, parse_sweep, run_sweep
    from target_protection.sim.scenario import parse_overrides

    if args.seeds < 1:
        raise UsageError(f"--seeds must be >= 1, got {args.seeds}")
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
    print(f"{_count(result.executed, 'run')} executed{stale}, {result.resumed} resumed")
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
    _seed_option("--seed", args.seed)
    if not args.ros:
        given = [option for option, value in (("--scenario", args.scenario), ("--param", args.param),
                                              ("--ros-out", args.ros_out)) if value]
        if given:
            raise UsageError(f"{given[0]} applies to --ros only: pass --ros RATES, or leave {given[0]} out")
    if args.out:
        if Path(args.out).is_dir():
            raise UsageError(f"--out {args.out}: is a folder (--out names the JSON file)")
        _writable("--out", Path(args.out))
    if args.ros:
        from target_protection.ros.swarm_bench import run_ros_bench
        from target_protection.sim.scenario import load_scenario, parse_overrides

        rates = [_finite_rate(item) for item in args.ros.split(",")]
        ros_out = _out_folder("--ros-out", args.ros_out) if args.ros_out else None
        if ros_out is not None:
            held = [f"rate-{rate:g}/bag" for rate in rates if (ros_out / f"rate-{rate:g}" / "bag").exists()]
            if held:
                raise UsageError(f"--ros-out {args.ros_out}: already holds {held[0]}; choose a new folder")
        scenario_name = args.scenario or "paper"
        load_scenario(scenario_name, parse_overrides(args.param))  # invalid input before any run
        report = run_ros_bench(rates, scenario_name=scenario_name, overrides=args.param, seed=args.seed,
                               out=ros_out)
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

    _finite_option("--wall-timeout", args.wall_timeout)
    out = _fresh_out(args.out, args.force, _RESULTS if args.offline else _RECORDED)
    if args.offline:
        return _report(replay_offline(Path(args.bag)), out, args.no_figures)
    source, recorded = Path(args.bag).resolve(), (out / "bag").resolve()
    if source == recorded or recorded in source.parents:
        raise UsageError(f"--out {args.out}: its bag would be the input bag {args.bag}; choose another --out")
    from target_protection.ros.replay import run_replay

    record = run_replay(Path(args.bag), out, wall_timeout_s=args.wall_timeout, overwrite=args.force)
    _write_json(out / "launch.json", record)
    extra = {"ros": {key: record.get(key) for key in ("mode", "pids", "ticks", "late_ticks", "wall_time_s",
                                                       "messages")}}
    print(f"wrote {out / 'bag'}")
    return _report(read_log(out / "bag"), out, args.no_figures, extra)


def cmd_swarm(args: argparse.Namespace) -> int:
    from target_protection.io.bag import read_log
    from target_protection.ros.swarm import run_swarm

    _seed_option("--seed", args.seed)
    _finite_option("--rate", args.rate)
    _finite_option("--wall-timeout", args.wall_timeout)
    out = _fresh_out(args.out, args.force, _RECORDED)
    scenario = _load(args)
    record = run_swarm(args.scenario, args.param, scenario, args.seed, out, args.rate, args.wall_timeout,
                       overwrite=args.force)
    _write_json(out / "launch.json", record)
    ros = {key: record.get(key) for key in ("rate", "pids", "tick_stats", "cpu", "wall_time_s", "messages")}
    return _report(read_log(out / "bag"), out, args.no_figures, {"ros": ros})


def build_parser() -> argparse.ArgumentParser:
    from target_protection.sim.scenario import available_scenarios

    parser = argparse.ArgumentParser(
        prog="target-protection",
        description="Decentralized UAV swarm protection of a ground target (no GPS, no communication).",
        epilog=EXIT_STATUSES,
    )
    sub = parser.add_subparsers(dest="command", required=True)
    scenarios = ", ".join(available_scenarios())

    def command(name: str, summary: str, description: str | None = None) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=summary, epilog=EXIT_STATUSES,
                           description=description or summary[:1].upper() + summary[1:] + ".")
        p.set_defaults(command_parser=p)
        return p

    def out_arg(p: argparse.ArgumentParser, what: str = "output folder (created if missing)") -> None:
        p.add_argument("--out", metavar="DIR", required=True, help=what)

    def seed_arg(p: argparse.ArgumentParser) -> None:
        p.add_argument("--seed", type=int, default=0, metavar="N",
                       help="random seed of the run (an integer >= 0; default: %(default)s)")

    def figures_arg(p: argparse.ArgumentParser) -> None:
        p.add_argument("--no-figures", action="store_true", help="skip the PNG figures (DIR/figures/)")

    def wall_timeout_arg(p: argparse.ArgumentParser, what: str = "") -> None:
        p.add_argument("--wall-timeout", type=float, default=None, metavar="S",
                       help=f"{what}give up after this many wall seconds (exit 1; default: no limit)")

    def force_arg(p: argparse.ArgumentParser, results: str) -> None:
        p.add_argument("--force", action="store_true",
                       help=f"replace the results of an earlier run in --out DIR ({results}); other files in DIR "
                            "are left alone. Without --force such a DIR is refused (exit 2)")

    def scenario_args(p: argparse.ArgumentParser, ros_only: bool = False) -> None:
        p.add_argument("--scenario", default=None if ros_only else "paper", metavar="NAME_OR_PATH",
                       help=f"scenario name ({scenarios}: config/scenarios/NAME.yaml) or a YAML path ("
                            + ("--ros only; " if ros_only else "") + "default: paper)")
        p.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                       help="override a scenario parameter by dotted key, e.g. defender.encirclement.k_phi=1.5; "
                            "VALUE is parsed as YAML; repeatable" + (" (--ros only)" if ros_only else ""))

    p = command("simulate", "one headless run: metrics.json, figures and a summary")
    scenario_args(p)
    seed_arg(p)
    out_arg(p)
    figures_arg(p)
    p.add_argument("--record", action="store_true", help="also record the run to DIR/bag (rosbag2, MCAP)")
    force_arg(p, "DIR/metrics.json, DIR/figures/ files and, with --record, DIR/bag, which is removed and "
                 "recorded anew")
    p.set_defaults(handler=cmd_simulate)

    p = command("campaign", "Monte Carlo over seeds and parameter sweeps, in parallel, resumable",
                "Monte Carlo over seeds, optionally over a grid of parameter values "
                "(--set, and --scenario a,b,c): DIR/runs/ and DIR/summary.json, or one such "
                "folder per grid point plus DIR/sweep.csv and DIR/sweep.png. Rerun into the "
                "same DIR to resume: finished runs are kept (those made by other code of the "
                "package are run again), a DIR of another configuration is refused.")
    scenario_args(p)
    p.add_argument("--set", action="append", default=[], metavar="KEY=V1,V2,...",
                   help="sweep a scenario parameter over values (a YAML list without brackets); repeat for a grid "
                        "over several keys. --scenario a,b,c sweeps scenarios")
    p.add_argument("--seeds", type=int, required=True, metavar="N", help="number of seeds (>= 1)")
    p.add_argument("--first-seed", type=int, default=0, metavar="K",
                   help="the first seed: the runs use seeds K, K+1, ..., K+N-1 (>= 0; default: %(default)s)")
    p.add_argument("--jobs", type=int, default=0, metavar="J",
                   help="worker processes (0: one per core; 1: in this process; default: %(default)s)")
    out_arg(p, "output folder (created if missing; a used one is resumed)")
    p.add_argument("--force", action="store_true",
                   help="run every seed again, overwriting its files, even in a DIR of another configuration "
                        "(whose other run files are removed, so that DIR can be resumed afterwards)")
    p.set_defaults(handler=cmd_campaign)

    p = command("swarm", "the emulator and one ROS 2 process per Defender, recorded to DIR/bag")
    scenario_args(p)
    seed_arg(p)
    out_arg(p)
    p.add_argument("--rate", type=float, default=1.0, metavar="R",
                   help="sim seconds per wall second (0: lock-step, fastest; default: %(default)s)")
    wall_timeout_arg(p)
    figures_arg(p)
    force_arg(p, "DIR/metrics.json, DIR/figures/ files, DIR/launch.json, DIR/tick_stats.json, "
                 "DIR/defender_params.yaml, DIR/logs/ and DIR/bag, which is removed and recorded anew")
    p.set_defaults(handler=cmd_swarm)

    p = command("metrics", "metrics.json and figures from any bag with our topics",
                "DIR/metrics.json and DIR/figures/ from any bag with our topics (ours, or one recorded "
                "on real drones with a truth source).")
    p.add_argument("bag", help="rosbag2 directory (metadata.yaml + .mcap)")
    out_arg(p)
    figures_arg(p)
    force_arg(p, "DIR/metrics.json and DIR/figures/ files")
    p.set_defaults(handler=cmd_metrics)

    p = command("replay", "feed a bag's odometry and sensing into fresh Defenders; metrics",
                "Feed a bag's odometry and sensing (never its estimates) into fresh Defenders. "
                "Default: one defender_node process per Defender, lock-step on /clock from bag "
                "time, outputs recorded to DIR/bag. --offline: straight into the core, no ROS.")
    p.add_argument("bag", help="rosbag2 directory (metadata.yaml + .mcap)")
    out_arg(p)
    p.add_argument("--offline", action="store_true",
                   help="straight into DefenderBrain, no ROS: reproduces a headless run's estimates exactly")
    wall_timeout_arg(p, "ROS replay: ")
    figures_arg(p)
    force_arg(p, "DIR/metrics.json, DIR/figures/ files and, without --offline, DIR/launch.json, DIR/logs/, "
                 "DIR/defender_params.yaml (the bag's recorded parameters) and DIR/bag, which is removed and "
                 "recorded anew")
    p.set_defaults(handler=cmd_replay)

    p = command("bench", "timings of the core and the headless simulator, as JSON",
                "Timings of the core and the headless simulator, as JSON. With --ros RATES: "
                "the swarm (one process per Defender) once per rate instead — on-time ticks, "
                "latency, CPU per process, and the highest rate meeting the on-time target "
                "(--scenario, --param and --ros-out apply to --ros only: an error without it).")
    scenario_args(p, ros_only=True)
    seed_arg(p)
    p.add_argument("--ros", metavar="RATES", help="comma-separated swarm rates (sim s per wall s), e.g. 1,2,4")
    p.add_argument("--ros-out", metavar="DIR",
                   help="keep each --ros run's bag and logs in DIR/rate-R (default: a temporary folder)")
    p.add_argument("--out", metavar="FILE", help="also write the JSON to FILE (replaced if it exists)")
    p.set_defaults(handler=cmd_bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one subcommand and return its exit status:

    * 0: success;
    * 2: invalid input — argparse's usage errors, :class:`ParameterError`, :class:`UsageError`,
      :class:`BagError`, and a path given on the command line that is missing, unreadable or
      unwritable — reported before anything is written, with no traceback;
    * 1: a failure while running — ``--wall-timeout`` reached (TimeoutError), a ROS process that
      exited early (RuntimeError), any other OSError — as one line on stderr, no traceback.
    """
    parser = build_parser()
    try:
        args, unknown = parser.parse_known_args(argv)
        if unknown:  # reported by the subcommand's parser: its usage and name, not the top level's
            args.command_parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    except SystemExit as exit_:  # argparse has printed the usage error (or the help)
        return exit_.code if isinstance(exit_.code, int) else EXIT_USAGE
    try:
        return int(args.handler(args))
    except (ParameterError, UsageError, BagError, *_INPUT_ERRORS) as error:
        print(f"target-protection {args.command}: error: {error}", file=sys.stderr)
        return EXIT_USAGE
    except _RUNTIME_ERRORS as error:
        print(f"target-protection {args.command}: failed: {type(error).__name__}: {error}", file=sys.stderr)
        return EXIT_FAILURE


if __name__ == "__main__":
    sys.exit(main())
