"""Hostile input (issue 4): bad parameters and scenario files through the CLI, bad measurements into
a Defender's brain, and damaged bags through ``metrics`` and ``replay --offline``.

Ground truth: for the CLI, the documented contract (exit 0 or exit 2 with a message naming the key,
never a traceback, an earlier ``--out`` left byte for byte); for the brain, an independent oracle of
the documented rejection rules that predicts every counter exactly, and the covariance invariants
(finite, symmetric, positive definite) checked after every tick; for bags, the run's own metrics.

Hypothesis runs derandomized with bounded examples so that the suite is deterministic.
"""

from __future__ import annotations

import functools
import itertools
import json
import math
import shutil
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from stepping import commands, step_brains

from target_protection import cli
from target_protection.core import brain as brain_module
from target_protection.core.brain import DefenderBrain
from target_protection.core.params import DefenderParams
from target_protection.core.types import Odometry, SensorScan
from target_protection.core.validation import flatten_dataclass
from target_protection.io.bag import record_run
from target_protection.sim.scenario import Scenario, load_scenario
from target_protection.sim.world import World

SETTINGS = settings(max_examples=40, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


# ============================================================================================ brain

NOMINAL_TICKS = 500  # 5 s of one Defender's inputs: take-off, Phase 1, the attacker in the scans from 1.5 s


@dataclass(frozen=True)
class Tick:
    t: float
    odometry: Odometry
    scans: tuple[SensorScan, ...]


@functools.cache
def _nominal() -> list[Tick]:
    """d1's inputs from a headless ``paper`` world driven by real brains (the runner's loop)."""
    scenario = load_scenario("paper", {"duration_s": 10.0, "intruder.attack_start_s": 1.5,
                                       "intruder.start_distance_m": 4.0})
    world = World(scenario, seed=5)
    brains = {name: DefenderBrain(scenario.defender) for name in world.defender_names}
    ticks = []
    for _ in range(NOMINAL_TICKS):
        ticked = step_brains(world, brains)
        odometry, scans, _ = ticked["d1"]
        ticks.append(Tick(world.t, odometry, scans))
        world.step(commands(ticked))
    assert sum(len(tick.scans) for tick in ticks) >= 45
    assert any(scan.intruder is not None for tick in ticks for scan in tick.scans)
    return ticks


BOUND = brain_module.INPUT_BOUND
GAP = brain_module.MAX_ODOMETRY_GAP_S
HISTORY = brain_module.ODOMETRY_HISTORY_S
FUTURE = DefenderParams().target_ground.future_tolerance_s

ODOMETRY_FAULTS: dict[str, str | None] = {  # fault → the counter it must land in (None: decided by its stamp)
    "nan_position": "odometry_non_finite", "inf_velocity": "odometry_non_finite",
    "nan_rotation": "odometry_non_finite", "nan_stamp": "odometry_non_finite", "inf_stamp": "odometry_non_finite",
    "huge_position": "odometry_out_of_range", "huge_velocity": "odometry_out_of_range",
    "overflowing_position": "odometry_out_of_range",
    "scaled_rotation": "odometry_not_rotation", "reflection": "odometry_not_rotation",
    "zero_rotation": "odometry_not_rotation", "sheared_rotation": "odometry_not_rotation",
    "back_in_time": None, "repeat_stamp": None, "far_future": None, "drop": None,
}
SCAN_FAULTS = ("nan_stamp", "inf_stamp", "future", "old", "repeat", "split", "nan_ground", "inf_intruder",
               "huge_ground", "huge_intruder", "nan_friendly", "huge_friendly", "no_ground", "no_friendlies", "drop",
               "huge_stamp")


def _odometry_fault(odometry: Odometry, fault: str, last_stamp: float | None) -> Odometry | None:
    p, R, v, t = odometry.position.copy(), odometry.rotation.copy(), odometry.velocity.copy(), odometry.stamp
    if fault == "drop":
        return None
    if fault == "nan_position":
        p[1] = math.nan
    elif fault == "inf_velocity":
        v[2] = -math.inf
    elif fault == "nan_rotation":
        R[2, 0] = math.nan
    elif fault in ("nan_stamp", "inf_stamp"):
        t = math.nan if fault == "nan_stamp" else math.inf
    elif fault == "huge_position":
        p[0] = 2.0 * BOUND
    elif fault == "huge_velocity":
        v[0] = -1e300
    elif fault == "overflowing_position":
        p[:] = 1e200  # finite, but its square overflows
    elif fault == "scaled_rotation":
        R = 1.01 * R
    elif fault == "reflection":
        R[:, 2] = -R[:, 2]
    elif fault == "zero_rotation":
        R[:] = 0.0
    elif fault == "sheared_rotation":
        R[0, 1] += 0.01
    elif fault == "back_in_time":
        t -= 0.5
    elif fault == "repeat_stamp":
        t = last_stamp if last_stamp is not None else t
    elif fault == "far_future":
        t += 1e6
    return Odometry(t, p, R, v)


def _scan_fault(scan: SensorScan, fault: str, last_odometry: float) -> list[SensorScan]:
    ground = None if scan.target_ground is None else scan.target_ground.copy()
    intruder = None if scan.intruder is None else scan.intruder.copy()
    friends, stamp = scan.friendlies.copy(), scan.stamp
    if fault == "drop":
        return []
    if fault == "repeat":
        return [scan, scan]
    if fault == "split":  # its sensing topics raced: the Target 1 point arrives after the rest of the scan
        return [SensorScan(stamp, None, intruder, friends), SensorScan(stamp, ground, None, np.zeros((0, 3)))]
    if fault in ("nan_stamp", "inf_stamp", "huge_stamp"):
        stamp = {"nan_stamp": math.nan, "inf_stamp": -math.inf, "huge_stamp": 1e300}[fault]
    elif fault == "future":
        stamp = last_odometry + 0.5
    elif fault == "old":
        stamp = last_odometry - 3.0 * HISTORY
    elif fault == "nan_ground" and ground is not None:
        ground[0] = math.nan
    elif fault == "inf_intruder" and intruder is not None:
        intruder[1] = math.inf
    elif fault == "huge_ground" and ground is not None:
        ground[2] = -3.0 * BOUND
    elif fault == "huge_intruder" and intruder is not None:
        intruder[0] = 1e250
    elif fault == "nan_friendly" and len(friends):
        friends[0, 2] = math.nan
    elif fault == "huge_friendly" and len(friends):
        friends[-1, 0] = 5.0 * BOUND
    elif fault == "no_ground":
        ground = None
    elif fault == "no_friendlies":
        friends = np.zeros((0, 3))
    return [SensorScan(stamp, ground, intruder, friends)]


class Oracle:
    """The documented rejection rules of DefenderBrain.on_odometry / on_scan, restated independently:
    the counters they must produce."""

    def __init__(self) -> None:
        self.counts: dict[str, int] = {}
        self.accepted: list[float] = []  # accepted odometry stamps
        self.pending_jump: float | None = None
        self.scans_taken: dict[float, tuple[bool, bool]] = {}  # per scan stamp: (Target 1, Target 2 point taken)

    def add(self, reason: str, amount: int = 1) -> None:
        if amount:
            self.counts[reason] = self.counts.get(reason, 0) + amount

    def odometry(self, sample: Odometry, fault: str | None) -> bool:
        """Whether the sample is accepted (counting the reason if not)."""
        reason = ODOMETRY_FAULTS.get(fault) if fault else None
        if reason is not None:
            self.add(reason)
            return False
        last = self.accepted[-1] if self.accepted else None
        t = sample.stamp
        if last is not None and t < last:
            self.add("odometry_out_of_order")
        elif last is not None and t == last:
            self.add("odometry_duplicate_stamp")
        elif (last is not None and t - last > GAP
              and not (self.pending_jump is not None and 0.0 < t - self.pending_jump <= GAP)):
            self.add("odometry_time_jump")
            self.pending_jump = t
        else:
            self.accepted.append(t)
            self.pending_jump = None
            return True
        return False

    def scan(self, scan: SensorScan) -> None:
        t = scan.stamp
        if not math.isfinite(t):
            self.add("scan_non_finite_stamp")
            return
        if not self.accepted:
            self.add("scan_without_odometry")
            return
        last = self.accepted[-1]
        if t > last + FUTURE:
            self.add("scan_from_future")
            return
        if not any(last - HISTORY <= s <= t + 1e-9 for s in self.accepted):
            self.add("scan_too_old")
            return
        # A repeated stamp is a late part of that scan: only the target points not taken then count.
        ground_taken, intruder_taken = self.scans_taken.get(t, (False, False))
        ground = None if ground_taken else scan.target_ground
        intruder = None if intruder_taken else scan.intruder
        late_part = t in self.scans_taken
        if late_part and ground is None and intruder is None:
            self.add("scan_duplicate_stamp")
            return
        if late_part:
            self.add("scan_late_part")
        self.scans_taken[t] = (ground_taken or ground is not None, intruder_taken or intruder is not None)
        for name, point in (("target_ground", ground), ("intruder", intruder)):
            if point is None:
                continue
            if not np.isfinite(point).all():
                self.add(f"{name}_non_finite")
            elif np.abs(point).max() > BOUND:
                self.add(f"{name}_out_of_range")
        if late_part:
            return
        finite = np.isfinite(scan.friendlies).all(axis=1)
        self.add("friendly_non_finite", int((~finite).sum()))
        self.add("friendly_out_of_range", int((finite & (np.abs(scan.friendlies) > BOUND).any(axis=1)).sum()))


def _check_covariances(brain: DefenderBrain) -> None:
    for target_filter in (brain.ground, brain.intruder):
        if target_filter.initialized:
            P = target_filter.estimate().covariance
            assert np.isfinite(P).all()
            assert np.allclose(P, P.T, rtol=1e-9, atol=1e-15)
            assert np.linalg.eigvalsh(P).min() > 0.0
    if brain.gap_filter.initialized:
        G = brain.gap_filter.state_covariance()
        assert np.isfinite(G).all()
        assert np.allclose(G, G.T, rtol=1e-9, atol=1e-15)
        assert np.linalg.eigvalsh(G).min() >= -1e-9 * np.abs(G).max()  # one neighbour: rank-deficient


def _scans() -> list[SensorScan]:
    return [scan for tick in _nominal() for scan in tick.scans]


# Scan fault → the counter it must raise on a scan holding what it damages (None: none, it only removes input).
SCAN_FAULT_COUNTERS: dict[str, str | None] = {
    "nan_stamp": "scan_non_finite_stamp", "inf_stamp": "scan_non_finite_stamp", "huge_stamp": "scan_from_future",
    "future": "scan_from_future", "old": "scan_too_old", "repeat": "scan_duplicate_stamp", "split": "scan_late_part",
    "nan_ground": "target_ground_non_finite", "huge_ground": "target_ground_out_of_range",
    "inf_intruder": "intruder_non_finite", "huge_intruder": "intruder_out_of_range",
    "nan_friendly": "friendly_non_finite", "huge_friendly": "friendly_out_of_range",
    "no_ground": None, "no_friendlies": None, "drop": None,
}
assert set(SCAN_FAULT_COUNTERS) == set(SCAN_FAULTS)


def _run_stream(blind_scans: int, odometry_faults: Mapping[int, str], scan_faults: Mapping[int, str]) -> DefenderBrain:
    """d1's nominal inputs with faults (odometry ones by tick, scan ones by the scan's index) into a brain, checked
    against the oracle at every input and for sound filters at every tick."""
    brain = DefenderBrain(DefenderParams())
    oracle = Oracle()
    seen_scans = 0
    for k, tick in enumerate(_nominal()):
        fault = odometry_faults.get(k)
        last = oracle.accepted[-1] if oracle.accepted else None
        odometry = tick.odometry if fault is None else _odometry_fault(tick.odometry, fault, last)
        if odometry is not None:
            assert brain.on_odometry(odometry) == oracle.odometry(odometry, fault)
        for scan in tick.scans:
            if seen_scans < blind_scans:  # a Defender that starts without seeing Target 1
                scan = SensorScan(scan.stamp, None, scan.intruder, scan.friendlies)
            last_odometry = oracle.accepted[-1] if oracle.accepted else tick.t
            scan_fault = scan_faults.get(seen_scans)
            seen_scans += 1
            for delivered in [scan] if scan_fault is None else _scan_fault(scan, scan_fault, last_odometry):
                oracle.scan(delivered)
                brain.on_scan(delivered)
                _check_covariances(brain)
        command = brain.step(tick.t)
        if command is not None:
            assert np.isfinite(command.position).all() and np.isfinite(command.velocity).all()
        _check_covariances(brain)
    assert brain.counters.counts == oracle.counts
    return brain


@st.composite
def _faults(draw: st.DrawFn) -> tuple[int, dict[int, str], dict[int, str]]:
    blind_scans = draw(st.integers(0, 30))
    odometry = draw(st.dictionaries(st.integers(0, NOMINAL_TICKS - 1), st.sampled_from(sorted(ODOMETRY_FAULTS)),
                                    max_size=40))
    scans = draw(st.dictionaries(st.integers(0, len(_scans()) - 1), st.sampled_from(SCAN_FAULTS), max_size=25))
    return blind_scans, odometry, scans


@pytest.mark.filterwarnings("error")  # no overflow or invalid-value warning from numpy either
@SETTINGS
@given(_faults())
def test_hostile_streams_are_counted_and_keep_the_filters_sound(case: tuple[int, dict[int, str], dict[int, str]]
                                                                ) -> None:
    _run_stream(*case)


@pytest.mark.filterwarnings("error")
@pytest.mark.parametrize("fault", SCAN_FAULTS)
def test_each_scan_fault_lands_in_its_counter(fault: str) -> None:
    """Every kind of scan fault, on the first scan after take-off that holds what it damages (both targets and a
    friendly), raises its own counter (the oracle agrees on all of them) or, for one that only removes input,
    none."""
    index = next(i for i, scan in enumerate(_scans()) if i >= 20 and scan.target_ground is not None
                 and scan.intruder is not None and len(scan.friendlies))
    brain = _run_stream(0, {}, {index: fault})
    expected = SCAN_FAULT_COUNTERS[fault]
    assert brain.counters.counts == ({} if expected is None else {expected: 1})


def test_a_defender_that_never_sees_target_1_holds_its_position() -> None:
    brain = DefenderBrain(DefenderParams())
    for tick in _nominal()[:200]:
        brain.on_odometry(tick.odometry)
        for scan in tick.scans:
            brain.on_scan(SensorScan(scan.stamp, None, scan.intruder, scan.friendlies))
        command = brain.step(tick.t)
        assert command is not None
        np.testing.assert_array_equal(command.position, _nominal()[0].odometry.position)
        np.testing.assert_array_equal(command.velocity, np.zeros(3))
    assert not brain.ground.initialized
    assert brain.counters.counts == {}  # an unseen target is no bad input


def test_a_real_odometry_gap_is_accepted_after_one_confirming_sample() -> None:
    """A single far-future stamp is refused; a source that really resumed later is followed after
    its second sample; the filters predict across the gap and stay positive definite."""
    brain = DefenderBrain(DefenderParams())
    for tick in _nominal()[:300]:
        brain.on_odometry(tick.odometry)
        for scan in tick.scans:
            brain.on_scan(scan)
        brain.step(tick.t)
    last = _nominal()[299].odometry
    later = [Odometry(last.stamp + 120.0 + 0.01 * k, last.position, last.rotation, last.velocity) for k in range(3)]
    brain.on_odometry(later[0])
    assert brain.counters["odometry_time_jump"] == 1
    brain.on_scan(SensorScan(later[0].stamp, np.array([0.5, 0.0, -0.5]), None, np.zeros((0, 3))))
    assert brain.counters["scan_from_future"] == 1  # the jumped sample is not a pose to place scans at
    for sample in later[1:]:
        brain.on_odometry(sample)
        brain.step(sample.stamp)
        _check_covariances(brain)
    assert brain.counters["odometry_time_jump"] == 1
    assert brain.ground.time == later[-1].stamp


# ============================================================================================ CLI: parameters

BASE = ["--param", "duration_s=0.2", "--param", "intruder.attack_start_s=0.1"]  # a cheap valid run
SENTINEL = b'{"earlier": "results"}\n'
LEAVES = flatten_dataclass(Scenario())
OPTIONAL = {key for key, value in LEAVES.items() if value is None}
SECTIONS = sorted({key.rsplit(".", 1)[0] for key in LEAVES if "." in key})


def _yaml(value: object) -> str:
    """A value as YAML text for ``--param KEY=TEXT`` (``1.0e+300``: PyYAML's YAML 1.1 needs the sign)."""
    return yaml.safe_dump(value, default_flow_style=True).removesuffix("...\n").strip()


@pytest.fixture
def earlier(tmp_path: Path) -> Path:
    """An ``--out`` folder holding an earlier run's results."""
    out = tmp_path / "out"
    (out / "figures").mkdir(parents=True)
    (out / "metrics.json").write_bytes(SENTINEL)
    (out / "figures" / "phase_gaps.png").write_bytes(b"png")
    return out


def _snapshot(folder: Path) -> dict[str, bytes]:
    """The folder's files, after (re)writing the earlier results that each example starts from."""
    (folder / "metrics.json").write_bytes(SENTINEL)
    return _files(folder)


def _files(folder: Path) -> dict[str, bytes]:
    return {str(path.relative_to(folder)): path.read_bytes() for path in sorted(folder.rglob("*")) if path.is_file()}


def _main(capsys: pytest.CaptureFixture[str], argv: list[str]) -> tuple[int, str]:
    """``cli.main`` in-process: (exit status, stderr). An exception escaping main fails the test."""
    status = cli.main(argv)
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err + captured.out
    if status != 0:
        assert status == 2, captured.err
        assert captured.err.startswith(f"target-protection {argv[0]}: error: "), captured.err
    return status, captured.err


def _invalid_values(key: str) -> st.SearchStrategy[object]:
    """Values that no leaf of the key's kind accepts."""
    default = LEAVES[key]
    always: list[object] = [math.nan, math.inf, -math.inf, {"nested": 1}]
    if isinstance(default, bool):
        return st.sampled_from([*always, 1, 0.5, "maybe", [True]])
    if isinstance(default, (int, float)):
        return st.sampled_from([*always, "fast", True, [1.0, 2.0], None])
    if isinstance(default, str):
        return st.sampled_from([*always, 7, "", [default]])
    if isinstance(default, tuple):
        return st.sampled_from([*always, "fast", 5, True])
    assert key in OPTIONAL
    return st.sampled_from([*always, "fast", [1.0], True])


def _edge_values(key: str) -> st.SearchStrategy[object]:
    """Valid-looking extremes: each is accepted or refused, never a crash."""
    default = LEAVES[key]
    if key == "duration_s":  # a long valid run is not what this test is about
        return st.sampled_from([1e-300, 0.011, 0.05, 0.5, 0.0, -1.0])
    numbers = st.sampled_from([0, 0.0, -0.0, -1, 1, 1e-300, 5e-324, 1e-9, 1e9, 1e300, -1e300, 2**31, 2**63, 10**30])
    if isinstance(default, bool):
        return st.booleans()
    if isinstance(default, tuple):
        return st.one_of(st.lists(numbers, max_size=7), st.lists(st.sampled_from(["d1", "d2", "d3", "x"]), max_size=4),
                         st.just([]))
    if isinstance(default, (int, float)) and default != 0:
        scaled = st.sampled_from([1e-12, 1e-3, 0.5, 2.0, 1e3, 1e12, -1.0]).map(lambda f: type(default)(default * f))
        return st.one_of(numbers, scaled)
    return numbers


KEYS = sorted(LEAVES)


PER_KEY = settings(SETTINGS, max_examples=4)


@pytest.mark.parametrize("key", KEYS)
@PER_KEY
@given(data=st.data())
def test_an_invalid_parameter_is_refused_naming_its_key(capsys: pytest.CaptureFixture[str], earlier: Path,
                                                        key: str, data: st.DataObject) -> None:
    before = _snapshot(earlier)
    value = data.draw(_invalid_values(key))
    status, err = _main(capsys, ["simulate", *BASE, "--param", f"{key}={_yaml(value)}", "--no-figures", "--force",
                                 "--out", str(earlier)])
    assert status == 2 and key in err, (key, value, err)
    assert _files(earlier) == before


@pytest.mark.parametrize("key", KEYS)
@PER_KEY
@given(data=st.data())
def test_edge_parameter_values_run_or_are_refused(capsys: pytest.CaptureFixture[str], earlier: Path, key: str,
                                                  data: st.DataObject) -> None:
    before = _snapshot(earlier)
    value = data.draw(_edge_values(key))
    status, _ = _main(capsys, ["simulate", *BASE, "--param", f"{key}={_yaml(value)}", "--no-figures", "--force",
                               "--out", str(earlier)])
    after = _files(earlier)
    if status == 2:
        assert after == before
    else:
        assert after["metrics.json"] != SENTINEL  # --force: this run's results replace the earlier ones


_NAME = st.from_regex(r"[a-z][a-z0-9_]{0,8}", fullmatch=True)


@SETTINGS
@given(section=st.sampled_from(["", *SECTIONS]), name=_NAME, value=st.sampled_from(["1", "x", "[1, 2]", "{a: 1}"]))
def test_unknown_keys_are_refused_with_their_dotted_name(capsys: pytest.CaptureFixture[str], earlier: Path,
                                                         section: str, name: str, value: str) -> None:
    key = f"{section}.{name}" if section else name
    if key in LEAVES or any(leaf.startswith(key + ".") for leaf in LEAVES):
        return
    status, err = _main(capsys, ["simulate", *BASE, "--param", f"{key}={value}", "--no-figures", "--force",
                                 "--out", str(earlier)])
    assert status == 2 and key in err and "unknown key" in err


@SETTINGS
@given(key=st.sampled_from([*KEYS, *SECTIONS]), nest=st.booleans())
def test_bad_nesting_is_refused(capsys: pytest.CaptureFixture[str], earlier: Path, key: str, nest: bool) -> None:
    """A leaf given a mapping (``KEY.sub=1``) or a section given a scalar (``SECTION=3``)."""
    if key in LEAVES and not nest:
        return
    argument = f"{key}.sub=1" if key in LEAVES else f"{key}={'3' if not nest else '[1]'}"
    status, err = _main(capsys, ["simulate", *BASE, "--param", argument, "--no-figures", "--force",
                                 "--out", str(earlier)])
    assert status == 2 and key in err


@pytest.mark.parametrize("argument", ["noequals", "=1", ".a=1", "a..b=1", "duration_s=[unclosed", "duration_s=: x",
                                      "duration_s=\x00"])
def test_malformed_overrides_are_refused(capsys: pytest.CaptureFixture[str], earlier: Path, argument: str) -> None:
    before = _snapshot(earlier)
    status, _ = _main(capsys, ["simulate", "--param", argument, "--no-figures", "--force", "--out", str(earlier)])
    assert status == 2
    assert _files(earlier) == before


# ============================================================================================ CLI: scenario files

_KEY = st.sampled_from(KEYS)
_SCALAR = st.one_of(st.none(), st.booleans(), st.integers(-10**20, 10**20), st.floats(allow_nan=True),
                    st.text(max_size=6))


def _nest(flat: Mapping[str, object]) -> dict[str, Any]:
    document: dict[str, Any] = {}
    for key, value in flat.items():
        node = document
        parts = key.split(".")
        for part in parts[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                break
            node = child
        else:
            node[parts[-1]] = value
    return document


_DOCUMENTS = st.one_of(
    st.dictionaries(_KEY, _SCALAR, min_size=1, max_size=4).map(_nest),  # real keys, arbitrary values
    st.dictionaries(st.one_of(_NAME, st.integers(), st.none(), st.booleans()),
                    st.recursive(_SCALAR, lambda inner: st.lists(inner, max_size=3)
                                 | st.dictionaries(_NAME, inner, max_size=3), max_leaves=6), max_size=3),
    st.lists(_SCALAR, max_size=3),  # not a mapping
    _SCALAR,
)


@SETTINGS
@given(document=_DOCUMENTS)
def test_generated_scenario_files_run_or_are_refused(capsys: pytest.CaptureFixture[str], earlier: Path,
                                                     document: object) -> None:
    path = earlier.parent / "generated.yaml"
    path.write_text(yaml.safe_dump(document, sort_keys=False))
    before = _snapshot(earlier)
    status, err = _main(capsys, ["simulate", "--scenario", str(path), *BASE, "--no-figures", "--force",
                                 "--out", str(earlier)])
    if status == 2:
        assert _files(earlier) == before
        if not isinstance(document, dict):
            assert "<root>" in err and "must be a mapping" in err


_YAML_BITS = st.sampled_from(["{", "}", "[", "]", ":", "- ", "&a", "*a", "!!python/object:os.system", "\t", "\n",
                              "  ", "'", '"', "%YAML 1.1", "---", "...", "base: paper", "duration_s:", "? ", "\x00",
                              "\ufeff", "é", "1e-3", "~", "<<: *a"])
_GARBAGE = st.one_of(st.lists(_YAML_BITS, max_size=12).map("".join), st.text(max_size=40))


@SETTINGS
@given(content=_GARBAGE)
def test_garbage_scenario_files_run_or_are_refused(capsys: pytest.CaptureFixture[str], earlier: Path,
                                                   content: str) -> None:
    path = earlier.parent / "garbage.yaml"
    path.write_text(content)
    before = _snapshot(earlier)
    status, err = _main(capsys, ["simulate", "--scenario", str(path), *BASE, "--no-figures", "--force",
                                 "--out", str(earlier)])
    if status == 2:
        assert _files(earlier) == before
        assert any(words in err for words in (str(path), "<root>", "base", ": must ", "unknown key", "parameter name"))


def test_a_scenario_file_that_is_not_utf8_is_refused(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    path = tmp_path / "binary.yaml"
    path.write_bytes(b"\x80\xffduration_s: 1\n")
    status, err = _main(capsys, ["simulate", "--scenario", str(path), "--no-figures", "--out", str(tmp_path / "o")])
    assert status == 2 and str(path) in err


def test_exponent_notation_is_a_number(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    status, _ = _main(capsys, ["simulate", *BASE, "--param", "sensors.noise_std=2e-2", "--no-figures",
                               "--out", str(tmp_path / "o")])
    assert status == 0


@pytest.mark.parametrize("chain", [["self"], ["b", "a"], ["b", "c", "a"]])
def test_base_cycles_are_refused(capsys: pytest.CaptureFixture[str], earlier: Path, chain: list[str]) -> None:
    folder = earlier.parent
    names = ["a", *chain]
    for name, base in itertools.pairwise(names):
        (folder / f"{name}.yaml").write_text(f"base: {'a' if base == 'self' else base}.yaml\n")
    status, err = _main(capsys, ["simulate", "--scenario", str(folder / "a.yaml"), *BASE, "--no-figures",
                                 "--out", str(folder / "new")])
    assert status == 2 and "base" in err and "cycle" in err
    assert not (folder / "new").exists()


@pytest.mark.parametrize(("content", "words"), [
    ("base: 5\n", "base"), ("base: nowhere.yaml\n", "nowhere.yaml"), ("base: [paper]\n", "base"),
    ("- 1\n- 2\n", "<root>"), ("duration_s: [unclosed\n", "invalid YAML"), ("\tduration_s: 1\n", "invalid YAML"),
])
def test_bad_scenario_files_are_refused(capsys: pytest.CaptureFixture[str], tmp_path: Path, content: str,
                                        words: str) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(content)
    status, err = _main(capsys, ["simulate", "--scenario", str(path), "--no-figures", "--out", str(tmp_path / "o")])
    assert status == 2 and words in err
    assert not (tmp_path / "o").exists()


# ============================================================================================ CLI: --out and options

def test_an_out_holding_results_is_refused_without_force(capsys: pytest.CaptureFixture[str], earlier: Path) -> None:
    before = _snapshot(earlier)
    status, err = _main(capsys, ["simulate", *BASE, "--no-figures", "--out", str(earlier)])
    assert status == 2 and "--force" in err and "metrics.json" in err
    assert _files(earlier) == before
    status, _ = _main(capsys, ["simulate", *BASE, "--no-figures", "--force", "--out", str(earlier)])
    assert status == 0
    metrics = (earlier / "metrics.json").read_text()
    assert '"outcome"' in metrics
    assert (earlier / "figures" / "phase_gaps.png").read_bytes() == b"png"  # not this run's: left alone
    assert not list(earlier.glob("*.partial"))


def test_an_out_that_is_a_file_is_refused(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    target = tmp_path / "file"
    target.write_bytes(b"keep")
    for argv in (["simulate", *BASE, "--no-figures"], ["campaign", *BASE, "--seeds", "1", "--jobs", "1"]):
        status, err = _main(capsys, [*argv, "--force", "--out", str(target)])
        assert status == 2 and str(target) in err
    assert target.read_bytes() == b"keep"


@pytest.mark.parametrize("argv", [
    ["simulate", "--seed", "abc", "--out", "o"], ["simulate", "--seed", "-1", "--out", "o"], ["simulate"],
    ["nosuchcommand"], ["simulate", "--scenario", "nosuchscenario", "--out", "o"],
    ["campaign", "--seeds", "0", "--out", "o"], ["campaign", "--seeds", "1", "--first-seed", "-3", "--out", "o"],
    ["swarm", "--rate", "nan", "--out", "o"], ["swarm", "--rate", "-1", "--out", "o"],
    ["swarm", "--wall-timeout", "-inf", "--out", "o"], ["replay", "nobag", "--wall-timeout", "nan", "--out", "o"],
    ["metrics", "nobag", "--out", "o"], ["replay", "nobag", "--offline", "--out", "o"],
])
def test_bad_options_exit_2_before_writing(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                           monkeypatch: pytest.MonkeyPatch, argv: list[str]) -> None:
    monkeypatch.chdir(tmp_path)
    status = cli.main(argv)
    captured = capsys.readouterr()
    assert status == 2 and "Traceback" not in captured.err and "error" in captured.err
    assert not (tmp_path / "o").exists()


# ============================================================================================ bags

WALL_CLOCK = ("wall_time_s", "realtime_factor")  # the only metrics that depend on the machine


@pytest.fixture(scope="module")
def bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("hostile_bags") / "run"
    record_run(path, load_scenario("paper", {"duration_s": 2.0, "intruder.attack_start_s": 0.5}), 2)
    return path


@pytest.fixture(scope="module")
def reference(bag: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, Any]]:
    """The metrics of the undamaged bag, as ``metrics`` and ``replay --offline`` report them."""
    results = {}
    for command in ("metrics", "replay"):
        out = tmp_path_factory.mktemp("reference") / command
        argv = [command, str(bag), "--no-figures", "--out", str(out)] + (["--offline"] if command == "replay" else [])
        assert cli.main(argv) == 0
        results[command] = _comparable(out / "metrics.json")
    return results


def _comparable(path: Path) -> dict[str, Any]:
    document = json.loads(path.read_text())
    for key in WALL_CLOCK:
        document.pop(key, None)
    return dict(document)


def _damaged(bag: Path, folder: Path, name: str, damage: Callable[[bytes], bytes]) -> Path:
    copy = folder / "bag"
    if copy.exists():
        shutil.rmtree(copy)
    shutil.copytree(bag, copy)
    target = next(copy.glob("*.mcap")) if name == "mcap" else copy / "metadata.yaml"
    target.write_bytes(damage(target.read_bytes()))
    return copy


def _read_damaged(capsys: pytest.CaptureFixture[str], command: str, copy: Path, out: Path) -> tuple[int, str]:
    """``metrics``/``replay --offline`` of a damaged bag into an ``--out`` that holds earlier results:
    exit 2 leaves them byte for byte."""
    out.mkdir(exist_ok=True)
    (out / "metrics.json").write_bytes(SENTINEL)
    argv = [command, str(copy), "--no-figures", "--force", "--out", str(out)]
    status, err = _main(capsys, argv + (["--offline"] if command == "replay" else []))
    if status == 2:
        assert (out / "metrics.json").read_bytes() == SENTINEL
        assert str(copy) in err  # the message names the bag
    return status, err


BAG_SETTINGS = settings(SETTINGS, max_examples=25)


@BAG_SETTINGS
@given(fraction=st.floats(0.0, 1.0, exclude_max=True), command=st.sampled_from(["metrics", "replay"]))
def test_a_truncated_mcap_is_refused(capsys: pytest.CaptureFixture[str], tmp_path: Path, bag: Path,
                                     fraction: float, command: str) -> None:
    def cut(data: bytes) -> bytes:
        return data[:int(fraction * len(data))]

    status, err = _read_damaged(capsys, command, _damaged(bag, tmp_path, "mcap", cut), tmp_path / "out")
    assert status == 2 and "MCAP" in err


@BAG_SETTINGS
@given(fraction=st.floats(0.0, 1.0, exclude_max=True), bit=st.integers(0, 7),
       command=st.sampled_from(["metrics", "replay"]))
def test_a_bit_flip_anywhere_in_the_mcap_is_refused(capsys: pytest.CaptureFixture[str], tmp_path: Path, bag: Path,
                                                    fraction: float, bit: int, command: str) -> None:
    """Every byte of our MCAP is covered by a CRC (chunk, data section, summary) or is structure
    (magic, opcodes, lengths): a single flipped bit is always detected."""
    def flip(data: bytes) -> bytes:
        damaged = bytearray(data)
        damaged[int(fraction * len(data))] ^= 1 << bit
        return bytes(damaged)

    status, err = _read_damaged(capsys, command, _damaged(bag, tmp_path, "mcap", flip), tmp_path / "out")
    assert status == 2 and "MCAP" in err


@BAG_SETTINGS
@given(fraction=st.floats(0.0, 1.0, exclude_max=True), bit=st.integers(0, 7), truncate=st.booleans(),
       command=st.sampled_from(["metrics", "replay"]))
def test_damaged_metadata_is_refused_or_harmless(capsys: pytest.CaptureFixture[str], tmp_path: Path, bag: Path,
                                                 reference: dict[str, dict[str, Any]], fraction: float, bit: int,
                                                 truncate: bool, command: str) -> None:
    """metadata.yaml carries no CRC: a flip or a cut is either refused (it no longer parses, or
    disagrees with the MCAP and its embedded copy) or touched nothing the reader uses, and then the
    results are exactly the undamaged bag's."""
    def damage(data: bytes) -> bytes:
        at = int(fraction * len(data))
        if truncate:
            return data[:at]
        damaged = bytearray(data)
        damaged[at] ^= 1 << bit
        return bytes(damaged)

    out = tmp_path / "out"
    status, _ = _read_damaged(capsys, command, _damaged(bag, tmp_path, "metadata", damage), out)
    if status == 0:
        assert _comparable(out / "metrics.json") == reference[command]
