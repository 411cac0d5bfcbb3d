"""Scenario files, inheritance, overrides and validation (every refusal names its dotted key)."""

from __future__ import annotations

import pickle
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path

import pytest

from target_protection.core.params import DefenderParams
from target_protection.core.validation import ParameterError
from target_protection.sim.scenario import Scenario, available_scenarios, load_scenario, resolve_scenario
from target_protection.sim.world import World

REPO_SCENARIOS = Path(__file__).resolve().parents[1] / "config" / "scenarios"


def refused(key: str, overrides: Mapping[str, object] | None = None, name: str = "paper") -> ParameterError:
    with pytest.raises(ParameterError) as info:
        load_scenario(name, overrides)
    assert info.value.key == key, str(info.value)
    return info.value


@pytest.mark.parametrize("path", sorted(REPO_SCENARIOS.glob("*.yaml")), ids=lambda p: p.stem)
def test_every_scenario_file_loads_and_builds_a_world(path: Path) -> None:
    scenario = load_scenario(path.stem)
    assert scenario.name == path.stem
    assert load_scenario(str(path)) == scenario  # by path too
    world = World(scenario, 0)
    world.step({})
    assert world.outcome is None


def test_scenarios_are_found_by_name() -> None:
    names = available_scenarios()
    assert {"paper", "paper-noiseless", "retreat", "stops"} <= set(names)
    assert resolve_scenario("paper").read_text() == (REPO_SCENARIOS / "paper.yaml").read_text()
    with pytest.raises(FileNotFoundError, match=r"known: .*paper"):
        load_scenario("no-such-scenario")
    with pytest.raises(FileNotFoundError):
        load_scenario("missing/file.yaml")


def test_paper_scenario_is_spec_section_9() -> None:
    s = load_scenario("paper")
    assert s.n_defenders == 3 and s.duration_s == 180.0 and s.dt == 0.01
    assert s.sensors.noise_std == 0.02 and s.sensors.rate_hz == 10.0
    e = s.defender.encirclement
    assert (e.r_min, e.k_phi, e.k_r, e.k_omega) == (0.5, 2.1, 15.0, 1.1)
    assert (s.defender.mission.r_detec, s.defender.mission.r_safe) == (3.5, 1.0)
    assert s.intruder.attack_start_s == 33.0 and not s.intruder.retreat
    v = s.vehicle
    assert (v.natural_frequency, v.damping_ratio, v.command_lag_s) == (4.0, 0.9, 0.02)
    assert (v.max_speed, v.max_accel) == (1.0, 3.0)
    assert s.intruder.vehicle.max_accel == 1.0 and s.intruder.vehicle.max_speed == 1.0
    g = s.target_ground
    assert (g.stop_probability, g.speed, g.yaw_rate_max, g.smoothing_tau_s) == (0.2, (0.05, 0.36), 1.6, 0.3)
    assert s.sensors.range_m is None and s.sensors.horizontal_fov is None
    assert s.sensors.dropout_probability == s.sensors.outlier_probability == s.sensors.latency_s == 0.0
    assert s.odometry.drift_position_std == s.odometry.drift_yaw_std == 0.0
    assert s.defender_names == ("d1", "d2", "d3")


def test_variants_differ_from_paper_only_where_they_say() -> None:
    paper = load_scenario("paper")
    assert load_scenario("paper-noiseless") == replace(paper, name="paper-noiseless",
                                                       sensors=replace(paper.sensors, noise_std=0.0))
    assert load_scenario("retreat") == replace(paper, name="retreat", intruder=replace(paper.intruder, retreat=True))
    stops = load_scenario("stops")
    assert stops == replace(paper, name="stops", target_ground=replace(paper.target_ground, stop_probability=0.5,
                                                                       stop_hold_s=(3.0, 8.0)))
    assert stops.target_ground.stop_hold_s[0] > paper.target_ground.stop_hold_s[0]
    loss = load_scenario("loss")
    assert loss.n_defenders == 5 and loss.loss.names == ("d2", "d4") and loss.loss.times_s == (40.0, 40.0)


def test_overrides_use_dotted_keys_and_keep_their_siblings() -> None:
    paper = load_scenario("paper")
    s = load_scenario("paper", {"sensors.noise_std": 0.0, "defender.encirclement.k_phi": 1.5, "n_defenders": 5,
                                "intruder.vehicle.max_speed": 0.8})
    assert s.sensors.noise_std == 0.0 and s.sensors.rate_hz == paper.sensors.rate_hz
    assert s.defender.encirclement.k_phi == 1.5 and s.defender.encirclement.k_r == 15.0
    assert s.n_defenders == 5 and s.name == "paper"
    assert s.intruder.vehicle.max_speed == 0.8 and s.intruder.vehicle.max_accel == 1.0  # its own defaults kept
    assert s.defender.mission == paper.defender.mission
    # a nested block keeps its own non-class defaults (the aerial filter profile is not the ground one)
    aerial = load_scenario("paper", {"defender.target_aerial.gate_probability": 0.99}).defender.target_aerial
    assert aerial == replace(paper.defender.target_aerial, gate_probability=0.99)
    assert aerial != replace(paper.defender.target_ground, gate_probability=0.99)


def test_unknown_keys_are_refused_with_the_dotted_key(tmp_path: Path) -> None:
    refused("sensors.noise_stdd", {"sensors.noise_stdd": 0.1})
    refused("defender.encirclement.kphi", {"defender.encirclement.kphi": 0.1})
    refused("colour", {"colour": "red"})
    path = tmp_path / "typo.yaml"
    path.write_text("base: paper\nintruder:\n  atack_start_s: 10.0\n")
    refused("intruder.atack_start_s", name=str(path))


@pytest.mark.parametrize(("key", "value"), [
    ("sensors.noise_std", -0.01),
    ("sensors.dropout_probability", 1.5),
    ("sensors.range_m", 0.0),
    ("vehicle.natural_frequency", -4.0),
    ("vehicle.damping_ratio", 0.0),
    ("vehicle.max_accel", -1.0),
    ("intruder.vehicle.max_accel", 0.0),
    ("intruder.capture_radius_m", -0.1),
    ("odometry.drift_yaw_std", -1e-3),
    ("target_ground.smoothing_tau_s", 0.0),
    ("target_ground.stop_probability", -0.2),
    ("defender.encirclement.k_phi", -2.1),
    ("defender.encirclement.k_omega", 0.9),
    ("duration_s", 0.0),
])
def test_bad_values_are_refused_with_their_key(key: str, value: float) -> None:
    refused(key, {key: value})


def test_structural_rules() -> None:
    refused("n_defenders", {"n_defenders": 1})
    refused("n_defenders", {"n_defenders": 2.5})
    refused("defender.mission.r_safe", {"defender.mission.r_safe": 3.5})
    refused("defender.mission.r_safe", {"defender.mission.r_safe": 4.0})
    refused("defender.control_rate_hz", {"defender.control_rate_hz": 50.0})
    refused("target_ground.drive_hold_s", {"target_ground.drive_hold_s": [4.0, 1.0]})
    refused("target_ground.speed", {"target_ground.speed": [0.1]})
    refused("intruder.retreat", {"intruder.retreat": "yes"})
    refused("intruder.attack_start_s", {"duration_s": 30.0})
    assert not load_scenario("paper", {"duration_s": 30.0, "intruder.enabled": False}).intruder.enabled
    refused("intruder.retreat_trigger_m", {"intruder.retreat_trigger_m": 3.6}, "retreat")
    refused("intruder.retreat_trigger_m", {"intruder.retreat_trigger_m": 0.8}, "retreat")
    refused("intruder.retreat_to_m", {"intruder.retreat_to_m": 3.7}, "retreat")
    refused("loss.names", {"loss.names": ["d4"], "loss.times_s": [1.0]})
    refused("loss.names", {"loss.names": ["d1", "d2", "d3"], "loss.times_s": [1.0, 2.0, 3.0]})
    refused("loss.times_s", {"loss.names": ["d1"], "loss.times_s": []})
    refused("layout.spawn_radius_m", {"n_defenders": 100})
    assert load_scenario("paper", {"n_defenders": 100, "layout.spawn_radius_m": 3.0}).n_defenders == 100
    # A Defender told it sees more than its sensor does would turn its neighbours out of view.
    refused("defender.yaw.field_of_view", {"sensors.horizontal_fov": 2.0})
    refused("defender.yaw.field_of_view", {"defender.yaw.field_of_view": 2.1}, "fov")
    assert load_scenario("fov", {"defender.yaw.field_of_view": 1.5}).defender.yaw.field_of_view == 1.5


def test_base_inheritance_deep_merges(tmp_path: Path) -> None:
    (tmp_path / "parent.yaml").write_text(
        "base: paper\ndefender:\n  mission:\n    r_detec: 4.0\nsensors:\n  dropout_probability: 0.1\n")
    (tmp_path / "child.yaml").write_text(
        "# relative base path, then a nested change next to the parent's\n"
        "base: parent.yaml\ndefender:\n  mission:\n    detect_scans: 5\n"
        "target_ground:\n  speed: [0.1, 0.2]\n")
    paper = load_scenario("paper")
    child = load_scenario(str(tmp_path / "child.yaml"))
    assert child.name == "child"
    assert child.defender.mission.r_detec == 4.0 and child.defender.mission.detect_scans == 5
    assert child.defender.mission.r_safe == paper.defender.mission.r_safe
    assert child.defender.encirclement == paper.defender.encirclement
    assert child.sensors.dropout_probability == 0.1 and child.sensors.noise_std == 0.02
    assert child.target_ground.speed == (0.1, 0.2)  # lists replace
    overridden = load_scenario(str(tmp_path / "child.yaml"), {"defender.mission.r_detec": 5.0})
    assert overridden.defender.mission.r_detec == 5.0 and overridden.defender.mission.detect_scans == 5


def test_inheritance_cycles_and_bad_files_are_refused(tmp_path: Path) -> None:
    (tmp_path / "a.yaml").write_text("base: b.yaml\n")
    (tmp_path / "b.yaml").write_text("base: a.yaml\n")
    error = refused("base", name=str(tmp_path / "a.yaml"))
    assert "cycle" in error.message
    (tmp_path / "bad.yaml").write_text("sensors: [unclosed\n")
    refused("<file>", name=str(tmp_path / "bad.yaml"))
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    refused("<root>", name=str(tmp_path / "list.yaml"))
    (tmp_path / "empty.yaml").write_text("# nothing: every default\n")
    assert load_scenario(str(tmp_path / "empty.yaml")) == replace(Scenario(), name="empty")


def test_scenarios_are_values() -> None:
    s = load_scenario("retreat")
    assert pickle.loads(pickle.dumps(s)) == s  # campaign workers receive it by pickling
    assert hash(s.sensors) == hash(load_scenario("retreat").sensors)
    assert isinstance(s.defender, DefenderParams)
    with pytest.raises(ParameterError) as info:
        replace(s, n_defenders=1).validate()
    assert info.value.key == "n_defenders"


def test_combinations_that_leave_a_run_meaningless_are_refused() -> None:
    """A latency beyond what the Defenders process (no target ever tracked), a scan rate too slow for the
    detection persistence (no attack ever detected), a vehicle loop the 100 Hz step cannot integrate; the
    limits themselves are accepted."""
    error = refused("sensors.latency_s", {"sensors.latency_s": 0.45, "sensors.latency_jitter_s": 0.05})
    assert "0.5" in str(error)
    load_scenario("paper", {"sensors.latency_s": 0.4, "sensors.latency_jitter_s": 0.05})
    refused("sensors.latency_s", {"sensors.latency_s": 0.3, "defender.target_aerial.max_lag_s": 0.3})
    refused("sensors.latency_s", {"sensors.latency_s": 1.0, "defender.target_ground.max_lag_s": 2.0,
                                  "defender.target_aerial.max_lag_s": 2.0})  # the odometry kept: 1 s
    assert "detect_window_s" in str(refused("sensors.rate_hz", {"sensors.rate_hz": 3.0}))
    load_scenario("paper", {"sensors.rate_hz": 4.0})  # 3 scans exactly 0.5 s apart
    load_scenario("paper", {"sensors.rate_hz": 3.0, "defender.mission.detect_window_s": 0.7})
    refused("vehicle.natural_frequency", {"vehicle.natural_frequency": 100.0})
    refused("intruder.vehicle.natural_frequency", {"intruder.vehicle.natural_frequency": 95.0})
    load_scenario("paper", {"vehicle.natural_frequency": 80.0})
