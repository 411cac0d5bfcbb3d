"""ROS replay (``target-protection replay BAG --out DIR``): a headless run's bag played into fresh
``defender_node`` processes, lock-step, agrees with the run's own estimates.

Ground truth: the estimates the headless run recorded. A node hands a scan to its brain at the odometry of
the scan's tick when the scan's last message (friendlies) came before that odometry, as it normally does,
else at the next odometry, one tick after the headless runner (the brain processes it at its capture stamp
either way), so:

* at every tick in which no scan arrived, the replayed estimates equal the recorded ones (1e-9);
* in a tick in which a scan arrived, they differ by that one update at most: Target 1 position
  < 0.1 m, Target 2 position < 0.15 m (the largest single-scan corrections of this run, with
  margin: measured 0.067 m and 0.091 m);
* the gap estimates are within 0.25 rad of the recorded ones, and more than 90 % of them equal (1e-9):
  the gap filter takes a scan when it is handed over, so only a scan handed over late moves them apart.
  A node whose scan came apart under load (a target point after the rest: counted ``scan_late_part``), or
  reached it after a later odometry sample (``scan_delayed``), took that scan after a later tick, so for
  it only the tolerance holds;
* an estimate starts at most one tick later, and the Phase 1 metrics agree to 2 mm.

All of it on a replay in which every Defender answered every tick (tried up to three times: a loaded
machine can make one tick late, and a late tick is a missed odometry sample).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

from rosbags.rosbag2 import Reader

from target_protection.analysis.metrics import compute_metrics
from target_protection.io import topics as tp
from target_protection.io.bag import read_log, record_run
from target_protection.sim.scenario import load_scenario

SHORT = {"duration_s": 10.0, "intruder.attack_start_s": 6.0, "intruder.start_distance_m": 4.2}
SEED = 5
TOLERANCE = {"est_ground": 0.1, "est_intruder": 0.15}
GAP_TOLERANCE = 0.25
LOCKSTEP_ATTEMPTS = 3


def _scan_ticks(bag: Path, defenders: list[str]) -> dict[str, set[int]]:
    """Per Defender, the bag times (ns) at which a scan arrived (every scan has a friendlies message)."""
    names = {tp.topic_name(tp.SENSING_FRIENDLIES, ns): ns for ns in defenders}
    ticks: dict[str, set[int]] = {ns: set() for ns in defenders}
    with Reader(bag) as reader:
        for connection, timestamp, _ in reader.messages([c for c in reader.connections if c.topic in names]):
            ticks[names[connection.topic]].add(timestamp)
    return ticks


def test_ros_replay_agrees_with_the_headless_estimates(tmp_path: Path) -> None:
    from target_protection.cli import main

    source = tmp_path / "run" / "bag"
    record_run(source, load_scenario("paper", SHORT), SEED)
    # Lock-step is exact only if every Defender answered every tick (a late one, which waited out the 2 s tick
    # timeout, misses odometry): on a loaded machine a stall or a lost best-effort message can make one tick
    # late, so the replay is tried up to LOCKSTEP_ATTEMPTS times for a run with none, which the rest checks.
    for attempt in range(LOCKSTEP_ATTEMPTS):
        out = tmp_path / f"replay-{attempt}"
        assert main(["replay", str(source), "--out", str(out), "--no-figures", "--wall-timeout", "240"]) == 0
        record = json.loads((out / "launch.json").read_text())
        assert record["ticks"] == 1001  # every bag time of a 10 s run at 100 Hz, t = 0 included
        if record["late_ticks"] == 0:
            break
    assert record["late_ticks"] == 0, f"a late tick in each of {LOCKSTEP_ATTEMPTS} replays"
    for pid in record["pids"].values():
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)

    # What each node refused or counted (its shutdown log line): a lost or late sensing message shows here.
    logged = {log.stem: next(line for line in log.read_text().splitlines() if "rejected inputs" in line)
              for log in sorted((out / "logs").glob("*.log"))}
    counts = "; ".join(logged.values())
    original, replayed = read_log(source), read_log(out / "bag")
    np.testing.assert_array_equal(original.t, replayed.t)
    grid = np.round(original.t * 1e9).astype(np.int64)
    scans = _scan_ticks(source, original.defenders)
    assert all(len(s) >= 95 for s in scans.values())
    compared = 0
    for i, ns in enumerate(original.defenders):
        at_scan = np.isin(grid, np.fromiter(scans[ns], dtype=np.int64))
        for name, tolerance in TOLERANCE.items():
            a, b = getattr(original, name)[:, i], getattr(replayed, name)[:, i]
            started_a = int(np.argmax(np.isfinite(a[:, 0])))
            started_b = int(np.argmax(np.isfinite(b[:, 0])))
            assert started_a <= started_b <= started_a + 1, (ns, name)
            both = np.isfinite(a[:, 0]) & np.isfinite(b[:, 0])
            assert both.sum() >= 0.9 * np.isfinite(a[:, 0]).sum() > 0, (ns, name)
            quiet = both & ~at_scan
            np.testing.assert_allclose(b[quiet], a[quiet], rtol=0, atol=1e-9, err_msg=f"{ns} {name}; {counts}")
            error = np.linalg.norm(b[both, :3] - a[both, :3], axis=1)
            assert error.max() < tolerance, (ns, name, float(error.max()))
            compared += int(quiet.sum())
        a, b = original.gaps[:, i], replayed.gaps[:, i]
        both = np.isfinite(a).all(axis=1) & np.isfinite(b).all(axis=1)
        assert both.sum() > 0.5 * len(grid)
        assert np.abs(b[both] - a[both]).max() < GAP_TOLERANCE
        # Scans are published before the odometry of their tick, so a Defender node normally steps with
        # them exactly like the headless brain: most gap samples are equal, not merely close. Unless one
        # of its scans came apart (a target point after the rest, counted scan_late_part) or came after a
        # later odometry sample (counted scan_delayed), both seen under load: the gap filter took that scan
        # after a later tick, and its gaps stay within the tolerance above from then on.
        diff = np.abs(b[both] - a[both]).max(axis=1)
        exact = diff < 1e-9
        delayed = "scan_late_part" in logged[ns] or "scan_delayed" in logged[ns]
        assert delayed or exact.mean() > 0.9, (ns, float(exact.mean()), counts)
    assert compared > 3000

    expected, got = compute_metrics(original)["phases"]["phase1"], compute_metrics(replayed)["phases"]["phase1"]
    for ns, rmse in expected["target_rmse_m"].items():
        assert got["target_rmse_m"][ns] == pytest.approx(rmse, abs=0.002)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["ros"]["mode"] == "ros-lockstep"
    assert metrics["phases"]["phase1"]["target_rmse_m"] == pytest.approx(got["target_rmse_m"])


def test_ros_replay_of_a_damaged_bag_fails_before_writing(tmp_path: Path) -> None:
    from target_protection.cli import main

    source = tmp_path / "bag"
    record_run(source, load_scenario("paper", {"duration_s": 2.0, "intruder.attack_start_s": 1.0}), SEED)
    (mcap,) = source.glob("*.mcap")
    data = bytearray(mcap.read_bytes())
    data[len(data) // 2] ^= 0xFF
    mcap.write_bytes(bytes(data))
    out = tmp_path / "out"
    assert main(["replay", str(source), "--out", str(out)]) == 2
    assert not out.exists()
