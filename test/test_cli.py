"""The command line's contract (``target-protection``, the node executables and ``scripts/demo``):
options checked before anything is written, ``--force`` and ``DIR/bag``, exit statuses, help texts.

Ground truth: the documented rules (module docstring of :mod:`target_protection.cli` and the help).
Nothing here starts ROS: the ROS launches (``swarm``, ``replay``, ``bench --ros``) are replaced by
fakes that record a short headless run into ``DIR/bag`` the way the real ones do, so what is tested
is the command line around them. Every run is a fraction of a second of sim time.
"""

from __future__ import annotations

import errno
import os
import shutil
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml

from target_protection import cli
from target_protection.io.bag import BagError, BagRecorder, read_log, record_run
from target_protection.sim.scenario import load_scenario

REPO = Path(__file__).resolve().parents[1]
TINY = {"duration_s": 0.2, "intruder.attack_start_s": 0.1}
BASE = [f"--param={key}={value}" for key, value in TINY.items()]  # a cheap valid run


def _main(capsys: pytest.CaptureFixture[str], argv: list[str]) -> tuple[int, str]:
    """``cli.main`` in-process: (exit status, stderr); never a traceback."""
    status = cli.main(argv)
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err + captured.out
    return status, captured.err


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _bag_seed(bag: Path) -> int:
    return read_log(bag).seed


@pytest.fixture
def fake_ros(monkeypatch: pytest.MonkeyPatch) -> dict[str, list[dict[str, Any]]]:
    """``run_swarm``, ``run_replay`` and ``run_ros_bench`` replaced by headless stand-ins that write
    ``DIR/bag`` like the real ones (``record_run``, honouring ``overwrite``); their calls are logged."""
    from target_protection.ros import replay, swarm, swarm_bench

    calls: dict[str, list[dict[str, Any]]] = {"swarm": [], "replay": [], "bench": []}

    def run_swarm(scenario_name: str, overrides: Any, scenario: Any, seed: int, out: Path, rate: float,
                  wall_timeout_s: float | None = None, *, overwrite: bool = False) -> dict[str, Any]:
        calls["swarm"].append({"seed": seed, "out": out, "overwrite": overwrite})
        out.mkdir(parents=True, exist_ok=True)
        (out / "logs").mkdir(exist_ok=True)
        record_run(out / "bag", scenario, seed, overwrite=overwrite)
        return {"rate": rate}

    def run_replay(bag_path: Path, out: Path, *, wall_timeout_s: float | None = None,
                   overwrite: bool = False, **_: Any) -> dict[str, Any]:
        calls["replay"].append({"bag": bag_path, "out": out, "overwrite": overwrite})
        source = read_log(bag_path)  # verifies the input first, as the real one does
        out.mkdir(parents=True, exist_ok=True)
        record_run(out / "bag", load_scenario("paper", TINY), source.seed, overwrite=overwrite)
        return {"mode": "ros-lockstep"}

    def run_ros_bench(rates: Any, *, out: Path | None = None, seed: int = 0, **_: Any) -> dict[str, Any]:
        calls["bench"].append({"rates": rates, "out": out, "seed": seed})
        for rate in rates:
            if out is not None:
                run_swarm("paper", [], load_scenario("paper", TINY), seed, out / f"rate-{rate:g}", rate)
        return {"rates": {}}

    monkeypatch.setattr(swarm, "run_swarm", run_swarm)
    monkeypatch.setattr(replay, "run_replay", run_replay)
    monkeypatch.setattr(swarm_bench, "run_ros_bench", run_ros_bench)
    return calls


@pytest.fixture
def no_bench(monkeypatch: pytest.MonkeyPatch) -> None:
    """The headless ``bench`` must not start: the command line refuses first."""
    import target_protection.bench

    def refuse(**_: Any) -> dict[str, Any]:
        raise AssertionError("bench ran")

    monkeypatch.setattr(target_protection.bench, "run_bench", refuse)


# ============================================================================================ options first

@pytest.mark.parametrize("argv", [
    ["simulate", "--seed", "-1", "--record"], ["simulate", "--seed", "-1"],
    ["swarm", "--seed", "-1"], ["swarm", "--seed", "-5", "--rate", "0"],
    ["bench", "--ros", "1", "--seed", "-1", "--ros-out", "{out}"],
])
def test_an_invalid_seed_is_refused_before_anything_is_written(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                                               fake_ros: dict[str, list[Any]],
                                                               argv: list[str]) -> None:
    out = tmp_path / "o"
    argv = [item.replace("{out}", str(out)) for item in argv]
    if argv[0] != "bench":
        argv += [*BASE, "--no-figures", "--out", str(out)]
    status, err = _main(capsys, argv)
    assert status == 2 and "--seed" in err and ">= 0" in err, err
    assert err.startswith(f"target-protection {argv[0]}: error: ")
    assert not out.exists()
    assert fake_ros == {"swarm": [], "replay": [], "bench": []}


@pytest.mark.parametrize("argv", [["simulate", "--bogus"], ["simulate", "extra", "a=1"], ["--bogus", "simulate"],
                                  ["campaign", "--seeds", "1", "--jobz", "2"]])
def test_unknown_arguments_are_reported_by_their_subcommand(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                                            argv: list[str]) -> None:
    out = tmp_path / "o"
    status, err = _main(capsys, [*argv, "--out", str(out)])
    assert status == 2 and not out.exists()
    command = next(a for a in argv if not a.startswith("-"))
    assert err.splitlines()[0].startswith(f"usage: target-protection {command} ")
    assert err.splitlines()[-1].startswith(f"target-protection {command}: error: unrecognized arguments: "), err


def test_bench_refuses_a_negative_seed_before_running(capsys: pytest.CaptureFixture[str], no_bench: None) -> None:
    status, err = _main(capsys, ["bench", "--seed", "-1"])
    assert status == 2 and "--seed" in err


def test_the_emulator_node_refuses_a_negative_seed(capsys: pytest.CaptureFixture[str]) -> None:
    from target_protection.ros import emulator_node

    for argv, option in ((["--seed", "-1"], "--seed"), (["--rate", "nan"], "--rate")):
        assert emulator_node.main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith("emulator_node: error: ") and option in err, err


@pytest.mark.parametrize("argv", [["bench", "--out", "{dir}"], ["bench", "--out", "{file}/x.json"],
                                  ["simulate", *BASE, "--out", "{file}/sub"]])
def test_an_unusable_out_is_refused_before_running(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                                   no_bench: None, monkeypatch: pytest.MonkeyPatch,
                                                   argv: list[str]) -> None:
    import target_protection.sim.runner

    def refuse(*_: Any, **__: Any) -> Any:
        raise AssertionError("the run started")

    monkeypatch.setattr(target_protection.sim.runner, "run", refuse)
    (tmp_path / "file").write_bytes(b"keep")
    argv = [item.replace("{dir}", str(tmp_path)).replace("{file}", str(tmp_path / "file")) for item in argv]
    status, err = _main(capsys, argv)
    assert status == 2 and "--out" in err, err
    assert (tmp_path / "file").read_bytes() == b"keep"


def test_bench_ros_refuses_a_ros_out_holding_a_bag(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                                   fake_ros: dict[str, list[Any]]) -> None:
    (tmp_path / "rate-2" / "bag").mkdir(parents=True)
    status, err = _main(capsys, ["bench", "--ros", "1,2", "--ros-out", str(tmp_path)])
    assert status == 2 and "rate-2/bag" in err and "--ros-out" in err
    assert fake_ros["bench"] == [] and not (tmp_path / "rate-1").exists()


# ============================================================================================ --force and DIR/bag

def _twice(capsys: pytest.CaptureFixture[str], out: Path, argv: Callable[[int], list[str]]) -> None:
    """Run ``argv(1)`` into a fresh ``out``; then ``argv(2)`` is refused without --force (nothing
    changed) and replaces the bag with --force (a file of someone else's in DIR left alone)."""
    assert _main(capsys, [*argv(1), "--no-figures", "--out", str(out)])[0] == 0
    assert _bag_seed(out / "bag") == 1
    (out / "notes.txt").write_text("mine")
    before = _files(out)
    status, err = _main(capsys, [*argv(2), "--no-figures", "--out", str(out)])
    assert status == 2 and "--force" in err, err
    assert _files(out) == before
    (out / "metrics.json").unlink()  # a bag alone (a crashed run's) is refused as well
    status, err = _main(capsys, [*argv(2), "--no-figures", "--out", str(out)])
    assert status == 2 and "bag" in err and "--force" in err, err
    status, err = _main(capsys, [*argv(2), "--no-figures", "--force", "--out", str(out)])
    assert status == 0, err
    assert _bag_seed(out / "bag") == 2  # this run's bag, not the earlier one
    assert (out / "metrics.json").exists()
    assert (out / "notes.txt").read_text() == "mine"


def test_simulate_record_force_replaces_the_bag(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    _twice(capsys, tmp_path / "o", lambda seed: ["simulate", *BASE, "--record", "--seed", str(seed)])


def test_swarm_force_replaces_the_bag(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                      fake_ros: dict[str, list[Any]]) -> None:
    _twice(capsys, tmp_path / "o", lambda seed: ["swarm", *BASE, "--seed", str(seed)])
    assert [call["overwrite"] for call in fake_ros["swarm"]] == [False, True]


def test_replay_force_replaces_the_bag(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                       fake_ros: dict[str, list[Any]]) -> None:
    for seed in (1, 2):
        record_run(tmp_path / f"input-{seed}", load_scenario("paper", TINY), seed)
    _twice(capsys, tmp_path / "o", lambda seed: ["replay", str(tmp_path / f"input-{seed}")])


def test_replay_force_never_removes_its_input(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                             fake_ros: dict[str, list[Any]]) -> None:
    source = tmp_path / "o" / "bag"
    record_run(source, load_scenario("paper", TINY), 3)
    before = _files(source)
    status, err = _main(capsys, ["replay", str(source), "--force", "--no-figures", "--out", str(tmp_path / "o")])
    assert status == 2 and "input bag" in err
    assert _files(source) == before and fake_ros["replay"] == []


def test_the_force_help_names_what_each_command_writes() -> None:
    helps = {name: _option(name, "--force").help or "" for name in ("simulate", "swarm", "metrics", "replay")}
    assert "DIR/bag" not in helps["metrics"]
    for name in ("simulate", "swarm", "replay"):
        assert "DIR/bag" in helps[name] and "never" not in helps[name]
    assert all("DIR/metrics.json" in text and "exit 2" in text for text in helps.values())


def test_a_bag_recorder_overwrites_only_when_asked(tmp_path: Path) -> None:
    path = tmp_path / "bag"
    BagRecorder(path, ["d1"], "unit", 5).close()
    with pytest.raises(BagError, match="exists"):
        BagRecorder(path, ["d1"], "unit", 6)
    with BagRecorder(path, ["d1"], "unit", 7, overwrite=True):
        pass
    metadata = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert metadata["custom_data"]["target_protection.seed"] == "7"
    assert len(list(path.glob("*.mcap"))) == 1


# ============================================================================================ exit status

@pytest.mark.parametrize(("error", "status"), [
    (TimeoutError("no outcome after 5 s of wall time"), 1), (RuntimeError("d2 (pid 7) exited early"), 1),
    (OSError(errno.ENOSPC, "No space left on device"), 1), (PermissionError(errno.EACCES, "Permission denied"), 2),
    (FileNotFoundError(errno.ENOENT, "No such file or directory"), 2),
])
def test_runtime_failures_exit_1_and_invalid_input_exits_2(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch, error: Exception,
                                                           status: int) -> None:
    import target_protection.sim.runner

    def fail(*_: Any, **__: Any) -> Any:
        raise error

    monkeypatch.setattr(target_protection.sim.runner, "run", fail)
    got, err = _main(capsys, ["simulate", *BASE, "--no-figures", "--out", str(tmp_path / "o")])
    assert got == status, err
    assert err.count("\n") == 1 and str(error) in err
    assert err.startswith("target-protection simulate: " + ("failed: " if status == 1 else "error: "))


def test_a_wall_timeout_exits_1(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                monkeypatch: pytest.MonkeyPatch) -> None:
    from target_protection.ros import swarm

    def timeout(*_: Any, **__: Any) -> Any:
        raise TimeoutError("no outcome after 0.5 s of wall time")

    monkeypatch.setattr(swarm, "run_swarm", timeout)
    status, err = _main(capsys, ["swarm", *BASE, "--wall-timeout", "0.5", "--out", str(tmp_path / "o")])
    assert status == 1
    assert err == "target-protection swarm: failed: TimeoutError: no outcome after 0.5 s of wall time\n"


def test_the_exit_statuses_are_documented() -> None:
    epilogs = [cli.build_parser().epilog or "", *(_sub(name).epilog or "" for name in _commands())]
    for text in [*epilogs, cli.main.__doc__ or ""]:
        assert "0" in text and "1" in text and "2" in text and "invalid input" in text, text
    assert "TimeoutError" in (cli.main.__doc__ or "")


# ============================================================================================ NaN in --param

@pytest.mark.parametrize("value", ["nan", "NaN", "inf", "-Infinity"])
def test_nan_and_inf_are_refused_with_their_yaml_spelling(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                                          value: str) -> None:
    status, err = _main(capsys, ["simulate", *BASE, "--param", f"sensors.noise_std={value}", "--no-figures",
                                 "--out", str(tmp_path / "o")])
    assert status == 2 and "sensors.noise_std" in err and ".nan" in err and ".inf" in err, err
    assert not (tmp_path / "o").exists()


def test_other_strings_get_no_nan_hint(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    status, err = _main(capsys, ["simulate", *BASE, "--param", "sensors.noise_std=fast", "--no-figures",
                                 "--out", str(tmp_path / "o")])
    assert status == 2 and "must be a number" in err and ".nan" not in err


# ============================================================================================ help texts

def _commands() -> list[str]:
    return ["simulate", "campaign", "swarm", "metrics", "replay", "bench"]


def _sub(name: str) -> Any:
    parser = cli.build_parser()
    subparsers = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    return subparsers.choices[name]


def _option(command: str, option: str) -> Any:
    return next(a for a in _sub(command)._actions if option in a.option_strings)


@pytest.mark.parametrize("command", _commands())
def test_every_option_has_help_and_out_is_dir(command: str) -> None:
    for action in _sub(command)._actions:
        assert action.help, (command, action.option_strings or action.dest)
    out = _option(command, "--out")
    assert out.metavar == ("FILE" if command == "bench" else "DIR")
    for option in ("--seed", "--first-seed", "--rate", "--jobs"):
        if any(option in a.option_strings for a in _sub(command)._actions):
            assert "default: " in _option(command, option).help, (command, option)


def test_the_scenario_help_lists_every_scenario() -> None:
    names = sorted(path.stem for path in (REPO / "config" / "scenarios").glob("*.yaml"))
    assert names
    for command in ("simulate", "campaign", "swarm", "bench"):
        text = _option(command, "--scenario").help
        assert all(name in text for name in names), (command, text)
        assert "default: paper" in text


@pytest.mark.parametrize("argv", [["bench", "--scenario", "paper"], ["bench", "--param", "duration_s=1"],
                                  ["bench", "--ros-out", "x"]])
def test_bench_refuses_ros_options_without_ros(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch, no_bench: None,
                                               argv: list[str]) -> None:
    monkeypatch.chdir(tmp_path)
    status, err = _main(capsys, argv)
    assert status == 2 and argv[1] in err and "--ros" in err, err
    assert not list(tmp_path.iterdir())


def test_node_executables_name_themselves_and_document_their_options(capsys: pytest.CaptureFixture[str]) -> None:
    from target_protection.ros import defender_node, emulator_node

    texts = {}
    for main, prog in ((defender_node.main, "defender_node"), (emulator_node.main, "emulator_node")):
        with pytest.raises(SystemExit) as exit_:
            main(["--help"])
        assert exit_.value.code == 0
        texts[prog] = capsys.readouterr().out
        assert texts[prog].startswith(f"usage: {prog} ")
    text = " ".join(texts["emulator_node"].split())
    assert "--seed N random seed" in text and "default: 0)" in text
    assert "--scenario NAME_OR_PATH scenario name" in text and "paper-noiseless" in text


# ============================================================================================ scripts/demo

@pytest.fixture
def demo(tmp_path: Path) -> tuple[Path, Path]:
    """A copy of scripts/demo in a fake repository whose scripts/setup and .venv/bin/target-protection
    only log their calls: (repository, log)."""
    repo = tmp_path / "repo"
    (repo / "scripts").mkdir(parents=True)
    (repo / ".venv" / "bin").mkdir(parents=True)
    shutil.copy(REPO / "scripts" / "demo", repo / "scripts" / "demo")
    log = tmp_path / "log"
    for path, text in ((repo / "scripts" / "setup", 'echo setup >> "$LOG"\n'),
                       (repo / ".venv" / "bin" / "target-protection", 'echo "$@" >> "$LOG"\n')):
        path.write_text("#!/usr/bin/env bash\n" + text)
        path.chmod(0o755)
    return repo, log


def _demo(demo: tuple[Path, Path], *args: str, cwd: Path | None = None) -> tuple[subprocess.CompletedProcess[str],
                                                                                list[str]]:
    repo, log = demo
    result = subprocess.run([str(repo / "scripts" / "demo"), *args], cwd=cwd or repo, capture_output=True,
                            text=True, env={**os.environ, "LOG": str(log)}, timeout=30)
    return result, log.read_text().splitlines() if log.exists() else []


@pytest.mark.parametrize("args", [["--bogus"], ["out/x", "--headles"], ["a", "b"], ["--headless", "a", "b"], [""],
                                  ["."], ["/"], [".."]])
def test_demo_refuses_bad_arguments_with_its_usage(demo: tuple[Path, Path], args: list[str]) -> None:
    repo, _ = demo
    before = sorted(str(p) for p in repo.rglob("*"))
    result, calls = _demo(demo, *args)
    assert result.returncode == 2, result
    assert "usage: scripts/demo [--headless] [OUT]" in result.stderr
    assert calls == []  # refused before setup, nothing run
    assert sorted(str(p) for p in repo.rglob("*")) == before


@pytest.mark.parametrize(("args", "command"), [([], "swarm"), (["--headless"], "simulate"),
                                               (["--headless", "mine"], "simulate"),
                                               (["mine", "--headless"], "simulate"), (["mine"], "swarm")])
def test_demo_runs_setup_then_the_chosen_command(demo: tuple[Path, Path], args: list[str], command: str) -> None:
    repo, _ = demo
    result, calls = _demo(demo, *args)
    assert result.returncode == 0, result
    out = repo / ("mine" if "mine" in args else "out/demo")
    assert calls[0] == "setup"
    assert calls[1].split()[0] == command and calls[1].endswith(f"--out {out}")


def test_demo_says_it_replaces_out(demo: tuple[Path, Path], tmp_path: Path) -> None:
    earlier = tmp_path / "earlier"
    (earlier / "figures").mkdir(parents=True)
    (earlier / "metrics.json").write_text("{}")
    result, calls = _demo(demo, "--headless", "earlier", cwd=tmp_path)  # relative to the current folder
    assert result.returncode == 0, result
    assert f"replacing {earlier}" in result.stdout
    assert not earlier.exists()  # the stand-in target-protection writes nothing
    assert calls[1].endswith(f"--out {earlier}")
    other = tmp_path / "other"
    other.mkdir()
    (other / "thesis.tex").write_text("keep")
    result, _ = _demo(demo, str(other))
    assert result.returncode == 2 and (other / "thesis.tex").read_text() == "keep"
    # Beside a run's output too: a user's notes (even hidden ones) are never deleted with it.
    for notes in ("thesis.tex", ".notes"):
        mixed = tmp_path / f"mixed{notes}"
        (mixed / "figures").mkdir(parents=True)
        (mixed / "metrics.json").write_text("{}")
        (mixed / notes).write_text("keep")
        result, calls = _demo(demo, str(mixed))
        assert result.returncode == 2 and notes in result.stderr, result
        assert (mixed / notes).read_text() == "keep" and (mixed / "metrics.json").exists()
    swarm_output = tmp_path / "swarm_output"  # everything a swarm demo writes is replaced
    for folder in ("figures", "bag", "logs"):
        (swarm_output / folder).mkdir(parents=True)
    for name in ("metrics.json", "launch.json", "tick_stats.json", "defender_params.yaml"):
        (swarm_output / name).write_text("{}")
    result, _ = _demo(demo, str(swarm_output))
    assert result.returncode == 0 and not swarm_output.exists(), result


def test_demo_header_states_usage_and_replacement() -> None:
    header = (REPO / "scripts" / "demo").read_text().split("set -euo", 1)[0]
    assert "scripts/demo [--headless] [OUT]" in header and "REPLACED" in header
    assert "scripts/setup" in header
