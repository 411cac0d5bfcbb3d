"""Campaigns: sweep grids, labels, validation before running, resume, atomic files, the sweep table."""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import pytest

from target_protection import campaign
from target_protection.analysis.sweep import HEADLINE
from target_protection.campaign import (
    CampaignError,
    GridPoint,
    code_hash,
    expand_grid,
    parse_sweep,
    point_label,
    run_campaign,
    run_sweep,
    scenario_hash,
)
from target_protection.cli import main
from target_protection.core.validation import ParameterError
from target_protection.sim.scenario import load_scenario

# A few seconds of simulated time: Phase 1 starts after takeoff, the attack at 2.5 s.
TINY = {"duration_s": 4.0, "intruder.attack_start_s": 2.5}
TINY_ARGS = [arg for key, value in TINY.items() for arg in ("--param", f"{key}={value}")]


def tiny(**overrides: object) -> GridPoint:
    return GridPoint("", {}, load_scenario("paper", {**TINY, **overrides}))


def run_files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((folder / "runs").iterdir())}


# ---------------------------------------------------------------------------------------- grids


def test_parse_sweep_reads_yaml_values() -> None:
    sweep = parse_sweep(["sensors.noise_std=0.01,0.02", "a.b=[1, 2],[3, 4]", "c=true,'x,y',null"])
    assert sweep == {"sensors.noise_std": [0.01, 0.02], "a.b": [[1, 2], [3, 4]], "c": [True, "x,y", None]}


@pytest.mark.parametrize("item, key", [("noequals", "noequals"), ("k=", "k"), ("k=1,1", "k"),
                                       ("scenario=paper,stops", "scenario"), ("k=[1,", "k")])
def test_parse_sweep_refuses_bad_items(item: str, key: str) -> None:
    with pytest.raises(ParameterError) as error:
        parse_sweep([item])
    assert error.value.key == key


def test_parse_sweep_refuses_a_key_swept_twice() -> None:
    with pytest.raises(ParameterError, match="swept twice"):
        parse_sweep(["k=1", "k=2"])


def test_grid_is_the_cartesian_product_with_scenarios_last() -> None:
    sweep = parse_sweep(["sensors.noise_std=0.01,0.03", "defender.encirclement.k_phi=1.5,2.1,2.5"])
    points = expand_grid(["paper", "stops"], TINY, sweep)
    assert len(points) == 2 * 3 * 2
    assert [list(p.values) for p in points[:1]] == [["sensors.noise_std", "defender.encirclement.k_phi", "scenario"]]
    combos = [tuple(p.values.values()) for p in points]
    assert combos[:3] == [(0.01, 1.5, "paper"), (0.01, 1.5, "stops"), (0.01, 2.1, "paper")]
    assert len(set(combos)) == len(combos)
    for p in points:
        assert p.scenario.sensors.noise_std == p.values["sensors.noise_std"]
        assert p.scenario.defender.encirclement.k_phi == p.values["defender.encirclement.k_phi"]
        assert p.scenario.name == p.values["scenario"]
        assert p.scenario.duration_s == TINY["duration_s"]  # the fixed overrides apply to every point
    assert points[0].label == "sensors.noise_std=0.01__defender.encirclement.k_phi=1.5__scenario=paper"
    assert len({p.hash for p in points}) == len(points)


def test_one_scenario_without_sweep_is_one_unlabelled_point() -> None:
    (point,) = expand_grid(["paper"], TINY, {})
    assert point.label == "" and point.values == {}
    assert point.hash == scenario_hash(load_scenario("paper", TINY))


def test_labels_are_filesystem_safe_and_short() -> None:
    label = point_label({"loss.names": ["d1", "d2"], "sensors.range_m": None, "x": "a b/c"})
    assert label == "loss.names=__d1___d2____sensors.range_m=null__x=a_b_c"
    assert all(ch.isalnum() or ch in "._=+-" for ch in label)
    long = point_label({"k" * 80: "v" * 80})
    other = point_label({"k" * 80: "v" * 79 + "w"})
    assert len(long) <= 120 and long != other


def test_every_point_is_validated_before_anything_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ParameterError) as error:
        expand_grid(["paper"], TINY, parse_sweep(["sensors.noise_std=0.01,0.02,-1"]))
    assert error.value.key == "sensors.noise_std" and "grid point sensors.noise_std=-1" in error.value.message
    out = tmp_path / "grid"
    code = main(["campaign", "--scenario", "paper", *TINY_ARGS, "--set", "sensors.noise_std=0.01,-1",
                 "--set", "defender.encirclement.k_phi=2.1", "--seeds", "1", "--jobs", "1", "--out", str(out)])
    assert code == 2
    assert "sensors.noise_std" in capsys.readouterr().err
    assert not out.exists()
    assert main(["campaign", "--scenario", "paper,nosuchscenario", *TINY_ARGS, "--seeds", "1", "--out",
                 str(out)]) == 2
    assert main(["campaign", "--scenario", "paper", "--param", "duration_s=5", "--set", "duration_s=4,6",
                 "--seeds", "1", "--out", str(out)]) == 2
    assert main(["campaign", "--scenario", "paper", "--set", "no.such_key=1,2", "--seeds", "1", "--out",
                 str(out)]) == 2
    assert not out.exists()


# ---------------------------------------------------------------------------------------- resume


def test_resume_skips_finished_runs_and_the_summary_covers_all(tmp_path: Path) -> None:
    point = tiny()
    first = run_sweep([point], range(2), 1, tmp_path / "a", progress=False)
    assert (first.executed, first.resumed) == (2, 0)
    before = run_files(tmp_path / "a")
    second = run_sweep([point], range(3), 1, tmp_path / "a", progress=False)
    assert (second.executed, second.resumed) == (1, 2)
    after = run_files(tmp_path / "a")
    assert {k: after[k] for k in before} == before  # the finished runs were not rewritten
    again = run_sweep([point], range(3), 1, tmp_path / "a", progress=False)
    assert (again.executed, again.resumed) == (0, 3)
    fresh = run_sweep([point], range(3), 1, tmp_path / "b", progress=False).summaries[0]
    resumed = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert resumed["seeds"] == [0, 1, 2] and resumed["runs"] == 3
    # Everything but wall-clock timings equals a campaign run in one go (consistency samples included).
    for key in ("consistency", "pcrb", "outcomes", "success_rate", "scenario_hash"):
        assert resumed[key] == fresh[key]
    timing = ("wall_time_s", "realtime_factor")
    assert ({k: v for k, v in resumed["metrics"].items() if not k.startswith(timing)}
            == {k: v for k, v in fresh["metrics"].items() if not k.startswith(timing)})
    assert resumed["consistency"]["instants"] > 0


def test_runs_made_by_other_code_are_run_again(tmp_path: Path) -> None:
    out = tmp_path / "stale"
    run_sweep([tiny()], range(2), 1, out, progress=False)
    path = out / "runs" / "seed-0001.json"
    record = json.loads(path.read_text())
    assert record["code_hash"] == code_hash()
    fresh_metrics = record["metrics"]["phases"]
    record["code_hash"] = "0" * 64  # as if the package had changed since this run
    record["metrics"]["phases"] = "stale"
    path.write_text(json.dumps(record))
    result = run_sweep([tiny()], range(2), 1, out, progress=False)
    assert (result.executed, result.stale, result.resumed) == (1, 1, 1)
    rerun = json.loads(path.read_text())
    assert rerun["code_hash"] == code_hash() and rerun["metrics"]["phases"] == fresh_metrics


def test_code_hash_follows_the_package_source(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    package = tmp_path / "pkg"
    (package / "core").mkdir(parents=True)
    (package / "campaign.py").write_text("x = 1\n")
    (package / "core" / "a.py").write_text("y = 2\n")
    monkeypatch.setattr(campaign, "__file__", str(package / "campaign.py"))
    hashes = []
    for text in ("y = 2\n", "y = 3\n", "y = 2\n"):
        (package / "core" / "a.py").write_text(text)
        code_hash.cache_clear()
        hashes.append(code_hash())
    code_hash.cache_clear()
    assert hashes[0] != hashes[1] and hashes[0] == hashes[2]
    (package / "notes.txt").write_text("not source")
    assert code_hash() == hashes[0]
    code_hash.cache_clear()


def test_a_folder_of_another_configuration_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "c"
    run_campaign(tiny().scenario, range(1), 1, out, progress=False)
    before = run_files(out)
    with pytest.raises(CampaignError, match="another scenario configuration"):
        run_sweep([tiny(**{"sensors.noise_std": 0.03})], range(2), 1, out, progress=False)
    assert run_files(out) == before
    # A run file of another configuration under a matching config.json is refused too.
    record = json.loads((out / "runs" / "seed-0000.json").read_text())
    record["scenario_hash"] = "0" * 64
    (out / "runs" / "seed-0000.json").write_text(json.dumps(record))
    with pytest.raises(CampaignError, match=r"seed-0000\.json"):
        run_sweep([tiny()], range(1), 1, out, progress=False)
    config = (out / "config.json").read_text()
    (out / "config.json").write_text(config[:40])  # a damaged config.json is named as such
    with pytest.raises(CampaignError, match=r"config\.json does not parse"):
        run_sweep([tiny()], range(1), 1, out, progress=False)
    (out / "config.json").write_text(config)
    # --force runs every seed again, whatever the folder held, and removes the runs of another configuration
    # (seeds it does not run), so that the folder can be resumed with more seeds afterwards.
    run_campaign(tiny().scenario, range(3), 1, out, resume=False, progress=False)
    (out / "runs" / "seed-0009.json").write_text("{not json")
    result = run_sweep([tiny(**{"sensors.noise_std": 0.03})], range(1), 1, out, resume=False, progress=False)
    assert result.executed == 1
    assert json.loads((out / "config.json").read_text())["scenario"]["sensors"]["noise_std"] == 0.03
    assert [path.name for path in sorted((out / "runs").iterdir())] == ["seed-0000.json"]
    resumed = run_sweep([tiny(**{"sensors.noise_std": 0.03})], range(2), 1, out, progress=False)
    assert (resumed.executed, resumed.resumed) == (1, 1)
    kept = run_files(out)  # --force on the same configuration keeps its other seeds
    again = run_sweep([tiny(**{"sensors.noise_std": 0.03})], range(1), 1, out, resume=False, progress=False)
    assert again.executed == 1 and run_files(out).keys() == kept.keys()


def test_cli_resumes_in_a_used_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = ["campaign", "--scenario", "paper", *TINY_ARGS, "--jobs", "1", "--out", str(tmp_path / "cli")]
    assert main([*args, "--seeds", "1"]) == 0
    assert main([*args, "--seeds", "2"]) == 0
    assert "1 run executed, 1 resumed" in capsys.readouterr().out
    assert main([*args, "--seeds", "2", "--param", "sensors.noise_std=0.03"]) == 2
    assert "another scenario configuration" in capsys.readouterr().err
    assert main([*args, "--seeds", "2", "--param", "sensors.noise_std=0.03", "--force"]) == 0
    assert "2 runs executed, 0 resumed" in capsys.readouterr().out


# ------------------------------------------------------------------------------------------ files


def test_run_files_are_written_atomically(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "atomic"
    real_replace = os.replace

    def interrupted(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> None:
        if Path(dst).name.startswith("seed-"):
            raise KeyboardInterrupt  # killed between writing and renaming
        real_replace(src, dst)

    monkeypatch.setattr(campaign.os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_sweep([tiny()], range(1), 1, out, progress=False)
    assert list((out / "runs").iterdir()) == []  # neither a half run file nor the temporary
    monkeypatch.setattr(campaign.os, "replace", real_replace)
    assert run_sweep([tiny()], range(1), 1, out, progress=False).executed == 1
    # A damaged run file (not ours: we rename whole files) is run again.
    path = out / "runs" / "seed-0000.json"
    path.write_text(path.read_text()[:100])
    assert run_sweep([tiny()], range(1), 1, out, progress=False).executed == 1
    assert json.loads(path.read_text())["seed"] == 0
    assert [p.name for p in out.iterdir() if p.name.startswith(".")] == []


def test_run_file_holds_metrics_bound_and_consistency(tmp_path: Path) -> None:
    point = tiny()
    run_sweep([point], [5], 1, tmp_path, progress=False)
    record = json.loads((tmp_path / "runs" / "seed-0005.json").read_text())
    assert record["seed"] == 5 and record["scenario_hash"] == point.hash
    assert record["metrics"]["seed"] == 5
    assert set(record["pcrb"]) == {"measurement_std_m", "phase1", "phase2"}
    assert all(len(row) == 4 for row in record["consistency"]) and record["consistency"]
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["scenario_hash"] == point.hash and config["scenario"]["duration_s"] == TINY["duration_s"]


# ------------------------------------------------------------------------------------------ sweep


def test_sweep_writes_one_folder_per_point_a_table_and_a_figure(tmp_path: Path) -> None:
    sweep = parse_sweep(["sensors.noise_std=0.01,0.03"])
    points = expand_grid(["paper", "stops"], TINY, sweep)
    result = run_sweep(points, range(1), 2, tmp_path, progress=False)  # two worker processes
    assert result.executed == 4
    for p in points:
        summary = json.loads((tmp_path / p.label / "summary.json").read_text())
        assert summary["sweep"] == p.values and summary["runs"] == 1
        assert (tmp_path / p.label / "runs" / "seed-0000.json").exists()
    with (tmp_path / "sweep.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert list(rows[0]) == ["sensors.noise_std", "scenario", "label", *HEADLINE]
    assert [(r["sensors.noise_std"], r["scenario"]) for r in rows] == [("0.01", "paper"), ("0.01", "stops"),
                                                                       ("0.03", "paper"), ("0.03", "stops")]
    for row, summary in zip(rows, result.summaries, strict=True):
        assert row["label"] == point_label(summary["sweep"])
        assert float(row["phase1_target_rmse_m"]) == summary["metrics"]["phase1.target_rmse_m"]["mean"]
        assert float(row["phase1_pcrb_rmse_m"]) == summary["pcrb"]["phase1"]["bound_rmse_m"]["mean"]
        efficiency = float(row["phase1_target_rmse_m"]) / float(row["phase1_pcrb_rmse_m"])
        assert float(row["phase1_pcrb_efficiency"]) == pytest.approx(efficiency, rel=0.05)
        assert row["phase2_target_rmse_m"] == ""  # no run reaches Phase 2 in 4 s
        assert int(row["runs"]) == 1 and int(row["collisions_total"]) == summary["metrics"]["collisions"]["max"] == 0
    # A larger σ costs accuracy, and raises the bound with it.
    assert float(rows[2]["phase1_target_rmse_m"]) > float(rows[0]["phase1_target_rmse_m"])
    assert float(rows[2]["phase1_pcrb_rmse_m"]) > float(rows[0]["phase1_pcrb_rmse_m"])
    assert (tmp_path / "sweep.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
