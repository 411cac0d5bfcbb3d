"""The simulated world against ground truth: plant dynamics, target models, sensors, frames, events."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest
from scipy import stats

from target_protection.analysis.runlog import world_to_odom as to_odom
from target_protection.core.types import Command, SensorScan
from target_protection.sim.scenario import SIM_DT, load_scenario
from target_protection.sim.targets import GroundTarget, GroundTargetParams, Intruder, IntruderParams
from target_protection.sim.vehicles import Vehicle, VehicleParams, step_is_stable
from target_protection.sim.world import World, WorldTruth

Commander = Callable[[World], dict[str, Command]]


def world(seed: int = 0, name: str = "paper", **overrides: object) -> World:
    """A World of scenario ``name`` with dotted overrides (``sensors__noise_std`` → ``sensors.noise_std``)."""
    return World(load_scenario(name, {k.replace("__", "."): v for k, v in overrides.items()}), seed)


def hover(z: float = 0.5) -> Commander:
    """Every active Defender holds (0, 0, z) in its own odom frame: straight above its start."""

    def commands(w: World) -> dict[str, Command]:
        return {n: Command(w.t, np.array([0.0, 0.0, z]), np.zeros(3)) for n in w.active_defenders()}

    return commands


def run(w: World, ticks: int, commander: Commander | None = None,
        on_tick: Callable[[World], None] | None = None) -> None:
    for _ in range(ticks):
        if on_tick is not None:
            on_tick(w)
        w.step(commander(w) if commander is not None else {})


def all_scans(w: World) -> dict[str, list[SensorScan]]:
    return {n: list(w.scans(n)) for n in w.active_defenders()}


# ------------------------------------------------------------------------------------------- Target 1

def test_ground_target_statistics() -> None:
    params = GroundTargetParams()
    target = GroundTarget(params, SIM_DT, np.random.default_rng(11))
    steps = 300_000  # 3000 s
    stop_ticks = rotate_ticks = 0
    segments: list[tuple[int, float]] = []  # (ticks, commanded speed)
    length = 0
    previous = (target.speed_command, target.yaw_rate_command)
    min_forward = math.inf
    max_speed = 0.0
    for _ in range(steps):
        x, y, heading = target.x, target.y, target.heading
        target.step()
        command = (target.speed_command, target.yaw_rate_command)
        if command != previous:
            segments.append((length, previous[0]))
            length = 0
            previous = command
        length += 1
        if target.speed_command == 0.0:
            stop_ticks += 1
            rotate_ticks += target.yaw_rate_command != 0.0
            assert abs(target.yaw_rate_command) <= params.rotate_yaw_rate_max
        else:
            assert params.speed[0] <= target.speed_command <= params.speed[1]
            assert abs(target.yaw_rate_command) <= params.yaw_rate_max
        # forward only: each step's displacement lies ahead of the heading
        forward = (target.x - x) * math.cos(heading) + (target.y - y) * math.sin(heading)
        min_forward = min(min_forward, forward)
        max_speed = max(max_speed, target.speed)
        assert target.z == params.marker_height
    assert min_forward >= -1e-12
    assert max_speed <= params.speed[1]
    stop_fraction = stop_ticks / steps
    assert stop_fraction == pytest.approx(params.stop_probability, abs=0.03)
    assert rotate_ticks / stop_ticks == pytest.approx(params.rotate_probability, abs=0.08)
    # drive commands are continuous draws, so each segment is one command (two still stops may merge)
    held = np.array([ticks for ticks, speed in segments[1:] if speed > 0.0]) * SIM_DT
    assert held.min() >= params.drive_hold_s[0] - SIM_DT and held.max() <= params.drive_hold_s[1] + SIM_DT
    assert held.mean() == pytest.approx(2.5, abs=0.1)


def test_ground_target_smoothing_and_kinematics() -> None:
    tau = 0.3
    hold = (6.0, 6.0)
    params = GroundTargetParams(smoothing_tau_s=tau, drive_hold_s=hold, stop_hold_s=hold, stop_probability=0.0)
    target = GroundTarget(params, SIM_DT, np.random.default_rng(2))
    v_cmd, w_cmd = target.speed_command, target.yaw_rate_command
    heading0 = target.heading
    # first-order lag from rest: v(t) = v_cmd (1 − e^{−t/τ}), sampled exactly at the steps
    for k in range(1, 301):
        target.step()
        t = k * SIM_DT
        assert target.speed == pytest.approx(v_cmd * (1.0 - math.exp(-t / tau)), rel=1e-9)
        assert target.yaw_rate == pytest.approx(w_cmd * (1.0 - math.exp(-t / tau)), rel=1e-9)
    # after the lag has died out, the path is a circular arc of radius v/ω (up to e^{-10} of lag)
    x0, y0, th0 = target.x, target.y, target.heading
    for _ in range(200):
        target.step()
    t = 2.0
    radius = v_cmd / w_cmd
    x = x0 + radius * (math.sin(th0 + w_cmd * t) - math.sin(th0))
    y = y0 - radius * (math.cos(th0 + w_cmd * t) - math.cos(th0))
    assert math.hypot(target.x - x, target.y - y) < 2e-4
    assert math.remainder(target.heading - th0 - w_cmd * t, math.tau) == pytest.approx(0.0, abs=1e-4)
    assert heading0 != th0


# ------------------------------------------------------------------------------------------- Defender plant

def analytic_step(t: np.ndarray, amplitude: float, wn: float, zeta: float) -> np.ndarray:
    """Continuous underdamped second-order step response (zero before t = 0)."""
    wd = wn * math.sqrt(1.0 - zeta**2)
    tc = np.maximum(t, 0.0)
    decay = np.exp(-zeta * wn * tc)
    y = amplitude * (1.0 - decay * (np.cos(wd * tc) + zeta / math.sqrt(1.0 - zeta**2) * np.sin(wd * tc)))
    return np.where(t > 0.0, y, 0.0)


def settling_time(t: np.ndarray, y: np.ndarray, amplitude: float, band: float = 0.02) -> float:
    outside = np.nonzero(np.abs(y - amplitude) > band * amplitude)[0]
    return float(t[outside[-1] + 1])


@pytest.mark.parametrize("zeta", [0.9, 0.5])
def test_vehicle_step_response_matches_second_order_loop(zeta: float) -> None:
    params = VehicleParams(damping_ratio=zeta)
    amplitude = 0.1  # small enough to stay linear (peak acceleration ω_n² A = 1.6 m/s²)
    vehicle = Vehicle(params, SIM_DT, (0.0, 0.0, 1.0), setpoint=(0.0, 0.0, 1.0, 0.0, 0.0, 0.0))
    ticks = 500
    xs = np.empty(ticks)
    for k in range(ticks):
        setpoint = vehicle.delay((amplitude, 0.0, 1.0, 0.0, 0.0, 0.0) if k == 0 else None)
        assert setpoint is not None
        vehicle.advance(*setpoint)
        xs[k] = vehicle.x
        assert vehicle.y == 0.0 and vehicle.z == pytest.approx(1.0, abs=1e-12)
    t = (np.arange(ticks) + 1) * SIM_DT  # time after each step
    lag = params.command_lag_s
    # the command lag: nothing moves while the set-point is in the delay line
    assert np.all(xs[: round(lag / SIM_DT)] == 0.0)
    assert xs[round(lag / SIM_DT)] > 0.0
    # the response follows the continuous loop delayed by the lag (up to the O(ω_n dt) integration error)
    expected = analytic_step(t - lag, amplitude, params.natural_frequency, zeta)
    assert np.max(np.abs(xs - expected)) < 0.02 * amplitude
    theory_overshoot = math.exp(-zeta * math.pi / math.sqrt(1.0 - zeta**2))
    assert xs.max() / amplitude - 1.0 == pytest.approx(theory_overshoot, abs=0.01)
    fine_t = np.linspace(0.0, 5.0, 50_001)
    theory_settle = settling_time(fine_t, analytic_step(fine_t, amplitude, params.natural_frequency, zeta), amplitude)
    measured_settle = settling_time(t, xs, amplitude) - lag
    assert measured_settle == pytest.approx(theory_settle, abs=0.05)


def test_vehicle_limits_floor_and_hold() -> None:
    params = VehicleParams()
    vehicle = Vehicle(params, SIM_DT, (0.0, 0.0, 0.0))
    assert vehicle.delay(None) is None  # never commanded: motors off, stays on the ground
    speeds, accels = [], []
    previous = np.zeros(3)
    target = (5.0, -3.0, 2.0, 0.0, 0.0, 0.0)
    for k in range(1200):
        setpoint = vehicle.delay(target if k == 0 else None)  # a missing command holds the last one
        if setpoint is not None:
            vehicle.advance(*setpoint)
        velocity = np.array([vehicle.vx, vehicle.vy, vehicle.vz])
        speeds.append(np.linalg.norm(velocity))
        accels.append(np.linalg.norm(velocity - previous) / SIM_DT)
        previous = velocity
    assert max(speeds) <= params.max_speed + 1e-12
    assert max(speeds) == pytest.approx(params.max_speed)  # the limit is reached on a 6 m step
    assert max(accels) <= params.max_accel + 1e-9
    assert max(accels) == pytest.approx(params.max_accel, rel=1e-6)
    assert (vehicle.x, vehicle.y, vehicle.z) == pytest.approx((5.0, -3.0, 2.0), abs=1e-3)
    # a set-point under the ground: the vehicle lands and stays on the floor
    for _ in range(600):
        vehicle.advance(0.0, 0.0, -1.0, 0.0, 0.0, 0.0)
        assert vehicle.z >= 0.0
    assert vehicle.z == 0.0 and vehicle.vz >= 0.0


# ------------------------------------------------------------------------------------------- sensors, frames

def stacked_scans(w: World, ticks: int, commander: Commander) -> list[tuple[str, SensorScan]]:
    out: list[tuple[str, SensorScan]] = []

    def collect(w: World) -> None:
        out.extend((name, scan) for name, scans in all_scans(w).items() for scan in scans)

    run(w, ticks, commander, collect)
    return out


def test_sensor_noise_is_zero_mean_gaussian_with_the_configured_sigma() -> None:
    noisy = world(5, intruder__attack_start_s=10.0)
    clean = world(5, "paper-noiseless", intruder__attack_start_s=10.0)
    a = stacked_scans(noisy, 4000, hover())
    b = stacked_scans(clean, 4000, hover())
    np.testing.assert_array_equal(noisy.truth.defender_positions, clean.truth.defender_positions)
    assert len(a) == len(b) > 1000
    errors = []
    for (na, sa), (nb, sb) in zip(a, b, strict=True):
        assert na == nb and sa.stamp == sb.stamp
        assert sa.target_ground is not None and sb.target_ground is not None
        errors.append(sa.target_ground - sb.target_ground)
        if sa.intruder is not None and sb.intruder is not None:
            errors.append(sa.intruder - sb.intruder)
        errors.extend(sa.friendlies - sb.friendlies)  # same shuffle stream: rows correspond
    e = np.array(errors)
    sigma = 0.02
    n = len(e)
    assert n > 4000
    assert np.all(np.abs(e.mean(axis=0)) < 4.0 * sigma / math.sqrt(n))
    assert np.all(np.abs(e.std(axis=0) / sigma - 1.0) < 0.05)
    correlation = np.asarray(np.corrcoef(e.T))
    assert np.all(np.abs(correlation[np.triu_indices(3, 1)]) < 0.06)
    assert stats.kstest(e.ravel() / sigma, "norm").pvalue > 1e-3


def body_to_odom(w: World, name: str, scan: SensorScan) -> dict[str, np.ndarray]:
    odometry = w.odometry(name)
    assert odometry.stamp == scan.stamp
    out = {"friendlies": scan.friendlies @ odometry.rotation.T + odometry.position}
    if scan.target_ground is not None:
        out["target"] = odometry.rotation @ scan.target_ground + odometry.position
    if scan.intruder is not None:
        out["intruder"] = odometry.rotation @ scan.intruder + odometry.position
    return out


def check_frames(w: World) -> int:
    """At this tick: odometry vs truth, and every noise-free scan mapped with the odometry pose
    equals the truth in that Defender's odom frame. Returns the number of scans checked."""
    truth = w.truth
    checked = 0
    for name in w.active_defenders():
        i = w.defender_names.index(name)
        row = truth.odom_from_world[i]
        odometry = w.odometry(name)
        np.testing.assert_allclose(odometry.position, to_odom(row, truth.defender_positions[i]), atol=1e-12)
        c, s = math.cos(row[3]), math.sin(row[3])
        vw = truth.defender_velocities[i]
        np.testing.assert_allclose(odometry.velocity, [c * vw[0] - s * vw[1], s * vw[0] + c * vw[1], vw[2]],
                                   atol=1e-12)
        rotation = odometry.rotation
        np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
        assert rotation[2, 2] == pytest.approx(1.0) and np.linalg.det(rotation) == pytest.approx(1.0)
        for scan in w.scans(name):
            mapped = body_to_odom(w, name, scan)
            np.testing.assert_allclose(mapped["target"], to_odom(row, truth.ground_position), atol=1e-12)
            if truth.intruder_present:
                np.testing.assert_allclose(mapped["intruder"], to_odom(row, truth.intruder_position), atol=1e-12)
            else:
                assert "intruder" not in mapped
            others = [j for j, n in enumerate(w.defender_names) if n != name and n in w.active_defenders()]
            expected = to_odom(row, truth.defender_positions[others])
            assert len(mapped["friendlies"]) == len(expected)
            for point in mapped["friendlies"]:  # unlabelled: match each to its nearest true Defender
                assert np.min(np.linalg.norm(expected - point, axis=1)) < 1e-12
            checked += 1
    return checked


@pytest.mark.parametrize("drift", [0.0, 0.05])
def test_noise_free_scans_and_odometry_reproduce_truth_in_the_odom_frame(drift: float) -> None:
    w = world(1, "paper-noiseless", intruder__attack_start_s=2.0, odometry__drift_position_std=drift,
              odometry__drift_yaw_std=drift)
    checked = [0]

    def check(w: World) -> None:
        checked[0] += check_frames(w)

    run(w, 600, hover(), check)
    assert checked[0] == 3 * 60
    # at start the odom frame is the start pose: origin at the start position, x along the start yaw
    start = world(1)
    np.testing.assert_allclose(to_odom(start.truth.odom_from_world, start.truth.defender_positions), 0.0, atol=1e-12)


def test_commands_are_tracked_in_the_defenders_own_frame() -> None:
    w = world(4, intruder__enabled=False)
    goal = {"d1": (1.0, 0.0, 0.5), "d2": (0.0, -0.7, 1.0), "d3": (-0.3, 0.4, 0.8)}

    def commands(w: World) -> dict[str, Command]:
        return {n: Command(w.t, np.array(goal[n]), np.zeros(3)) for n in w.active_defenders()}

    run(w, 800, commands)
    truth = w.truth
    for i, name in enumerate(w.defender_names):
        np.testing.assert_allclose(to_odom(truth.odom_from_world[i], truth.defender_positions[i]), goal[name],
                                   atol=1e-4)
        np.testing.assert_allclose(w.odometry(name).position, goal[name], atol=1e-4)


def test_scans_every_tenth_step_with_a_fixed_phase_per_defender_and_shuffled_friendlies() -> None:
    w = world(2, "paper-noiseless")
    stamps: dict[str, list[float]] = {n: [] for n in w.defender_names}
    orders: set[tuple[int, ...]] = set()

    def collect(w: World) -> None:
        truth = w.truth
        for name, scans in all_scans(w).items():
            for scan in scans:
                stamps[name].append(scan.stamp)
                assert scan.intruder is None  # Target 2 does not exist before attack_start
                if name == "d1":
                    # which true Defender each friendly row is, by distance to the truth
                    row = truth.odom_from_world[0]
                    mapped = body_to_odom(w, name, scan)["friendlies"]
                    expected = to_odom(row, truth.defender_positions[1:])
                    orders.add(tuple(int(np.argmin(np.linalg.norm(expected - p, axis=1))) for p in mapped))

    run(w, 1000, hover(), collect)
    for name, series in stamps.items():
        ticks = np.round(np.array(series) / SIM_DT).astype(int)
        assert len(ticks) == 100, name
        assert np.all(np.diff(ticks) == 10)
    assert orders == {(0, 1), (1, 0)}  # unlabelled and in no fixed order


def chaser() -> Commander:
    """Closed loop on the world's own outputs: fly 0.5 m above (and 0.3 m off) the last measured Target 1."""
    goals: dict[str, np.ndarray] = {}

    def commands(w: World) -> dict[str, Command]:
        out = {}
        for name in w.active_defenders():
            odometry = w.odometry(name)
            scans = w.scans(name)
            if scans and scans[-1].target_ground is not None:
                seen = odometry.rotation @ scans[-1].target_ground + odometry.position
                goals[name] = seen + np.array([0.3, 0.0, 0.5])
            if name in goals:
                out[name] = Command(w.t, goals[name], np.zeros(3))
        return out

    return commands


def test_worlds_are_bit_reproducible_and_seed_dependent() -> None:
    def degraded(seed: int) -> World:
        return world(seed, "retreat", intruder__attack_start_s=3.0, sensors__dropout_probability=0.1,
                     sensors__outlier_probability=0.05, sensors__latency_jitter_s=0.05,
                     odometry__drift_yaw_std=0.01, odometry__drift_position_std=0.01)

    fields = ("ground_position", "intruder_position", "defender_positions", "defender_velocities", "odom_from_world")
    first, second, other = degraded(7), degraded(7), degraded(8)
    commanders = [chaser(), chaser(), chaser()]
    for _ in range(1500):  # interleaved: no state shared between Worlds
        scans = [all_scans(w) for w in (first, second)]
        for name in first.active_defenders():
            for a, b in zip(scans[0][name], scans[1][name], strict=True):
                assert a.stamp == b.stamp
                np.testing.assert_array_equal(a.friendlies, b.friendlies)
                for point_a, point_b in ((a.target_ground, b.target_ground), (a.intruder, b.intruder)):
                    assert (point_a is None) == (point_b is None)
                    if point_a is not None:
                        np.testing.assert_array_equal(point_a, point_b)
        for w, commander in zip((first, second, other), commanders, strict=True):
            w.step(commander(w))
        for field in fields:
            np.testing.assert_array_equal(getattr(first.truth, field), getattr(second.truth, field))
    assert first.truth.intruder_present
    assert not np.array_equal(first.truth.ground_position, other.truth.ground_position)
    assert not np.array_equal(first.truth.defender_positions, other.truth.defender_positions)


# ------------------------------------------------------------------------------------------- Target 2, events

def horizontal(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.hypot(a[0] - b[0], a[1] - b[1]))


def test_attacker_breaches_an_undefended_target() -> None:
    w = world(3, intruder__attack_start_s=1.0, duration_s=600.0)
    params = w.scenario.intruder
    assert not w.truth.intruder_present
    speeds: list[float] = []
    while w.outcome is None:
        was_present = w.truth.intruder_present
        w.step({})
        truth = w.truth
        if truth.intruder_present and not was_present:
            assert w.t == pytest.approx(1.0)
            assert horizontal(truth.intruder_position, truth.ground_position) == pytest.approx(6.0)
            assert truth.intruder_position[2] == pytest.approx(0.8)
        if truth.intruder_present:
            speeds.append(float(np.hypot(*truth.intruder_velocity[:2])))
            # the evasive set-point stays in [floor, ceiling]; the vehicle follows it with a small overshoot
            assert params.min_altitude_m - 0.03 <= truth.intruder_position[2] <= params.max_altitude_m + 0.03
    truth = w.truth
    events = w.events()
    assert w.outcome == "breached"
    assert np.linalg.norm(truth.intruder_position - truth.ground_position) <= 0.3
    assert events["attack_start"] == pytest.approx(1.0)
    assert events["attack_start"] < events["intruder_entered_yellow"] < events["breach"] == w.t  # type: ignore[operator]
    assert events["intercept"] is None and truth.intercepted_by is None
    assert max(speeds) <= 0.30 + 0.02  # pursuit speed U(0.15, 0.30) plus transients


def test_undefended_target_is_breached_by_most_attacks() -> None:
    """Without the dive Target 2 breaches only when its altitude walk takes it low (set-point ≤ 0.5 m) while
    over Target 1: later than with the dive, but nearly every undefended attack still gets through."""
    times: dict[bool, list[float]] = {}
    for dive in (False, True):
        times[dive] = []
        for seed in range(2000, 2020):
            w = world(seed, intruder__attack_start_s=1.0, intruder__dive=dive, duration_s=600.0)
            while w.outcome is None:
                w.step({})
            if w.outcome == "breached":
                times[dive].append(w.t - 1.0)
    assert len(times[False]) >= 18 and len(times[True]) == 20
    # pursuit from 6 m at <= 0.3 m/s takes >= 19 s; the walk adds tens of seconds over the target
    assert 19.0 < np.median(times[True]) < np.median(times[False]) < 300.0


def test_the_attacker_settles_over_a_target_it_has_caught_up_with() -> None:
    """Pursuit at 0.3 m/s of a target driving straight at 0.1 m/s: once the carrot is on it, the attacker
    moves with it, horizontally over it (feed-forward at the pursuit speed held it 9 cm ahead)."""
    intruder = Intruder(IntruderParams(speed=(0.3, 0.3)), SIM_DT, np.random.default_rng(1), (0.0, 0.0))
    tx = 0.0
    for _ in range(9000):  # 90 s: 6 m at a 0.2 m/s closing speed takes 30 s
        tx += 0.1 * SIM_DT
        intruder.step(tx, 0.0, 0.2)
    vehicle = intruder.vehicle
    assert math.hypot(vehicle.x - tx, vehicle.y) < 0.005
    assert vehicle.vx == pytest.approx(0.1, abs=1e-3) and abs(vehicle.vy) < 1e-3


def test_evasive_altitude_is_a_clamped_random_walk() -> None:
    """The set-point starts at the base altitude and steps U(−0.3, 0.3) m every U(2, 4) s, each step from the
    previous set-point (a walk, not a redraw around the base), clamped to [floor, ceiling]."""
    dt = SIM_DT
    wide = replace(IntruderParams(), base_altitude_m=50.0, min_altitude_m=0.0, max_altitude_m=100.0)
    intruder = Intruder(wide, dt, np.random.default_rng(4), (0.0, 0.0))
    values = [intruder.altitude_setpoint]
    holds: list[int] = []
    ticks = 0
    for _ in range(400_000):  # 4000 s, ~1300 steps, none clamped
        intruder.step(0.0, 0.0, 0.2)
        ticks += 1
        if intruder.altitude_setpoint != values[-1]:
            values.append(intruder.altitude_setpoint)
            holds.append(ticks)
            ticks = 0
    assert values[0] == 50.0
    steps = np.diff(values)
    assert stats.kstest(steps, stats.uniform(-0.3, 0.6).cdf).pvalue > 0.01
    assert stats.kstest(np.array(holds) * dt, stats.uniform(2.0, 2.0).cdf).pvalue > 0.01
    assert abs(stats.pearsonr(steps[:-1], steps[1:]).statistic) < 0.1  # independent increments
    # a walk: the displacement after k steps has variance k·0.3²/3 (a redraw would keep it at 0.03)
    k = 25
    walk = np.array(values)
    displacement = walk[k::k] - walk[:-k:k]  # ~50 disjoint windows
    assert 0.6 * k * 0.03 < float(np.mean(displacement**2)) < 1.5 * k * 0.03

    params = IntruderParams()
    intruder = Intruder(params, dt, np.random.default_rng(5), (0.0, 0.0))
    setpoints = []
    for _ in range(200_000):
        intruder.step(0.0, 0.0, 0.2)
        setpoints.append(intruder.altitude_setpoint)
    setpoints_array = np.array(setpoints)
    assert setpoints_array.min() == params.min_altitude_m and setpoints_array.max() == params.max_altitude_m
    assert 0.05 < float(np.mean(setpoints_array <= 0.5)) < 0.5  # low enough to breach for a real share of time


def test_dive_option_aims_at_the_marker() -> None:
    """The dive (not SPEC's, off by default) changes nothing beyond dive_distance_m and breaches sooner."""
    trajectories: dict[bool, np.ndarray] = {}
    for dive in (False, True):
        w = world(3, intruder__attack_start_s=1.0, intruder__dive=dive, duration_s=600.0)
        rows = []
        while w.outcome is None:
            w.step({})
            truth = w.truth
            if truth.intruder_present:
                rows.append((horizontal(truth.intruder_position, truth.ground_position), *truth.intruder_position))
        assert w.outcome == "breached"
        trajectories[dive] = np.array(rows)
    walk, diving = trajectories[False], trajectories[True]
    assert len(diving) < len(walk)
    first_inside = int(np.argmax(diving[:, 0] <= 1.0))
    # identical until the first time within dive_distance (+ the 20 ms command lag)
    np.testing.assert_array_equal(diving[: first_inside + 2], walk[: first_inside + 2])
    assert diving[-1, 3] <= 0.2 + 0.3  # came down to within breach distance of the marker height


def test_retreat_feint_then_real_attack() -> None:
    w = world(6, "retreat", intruder__attack_start_s=1.0, duration_s=600.0)
    marks: dict[str, float] = {}
    while w.outcome is None:
        w.step({})
        truth = w.truth
        distance = horizontal(truth.intruder_position, truth.ground_position) if truth.intruder_present else 0.0
        for key in ("retreat_start", "retreat_hold", "retreat_end"):
            if w.events()[key] == w.t:
                marks[key] = distance
    events = w.events()
    assert w.outcome == "breached"
    assert marks["retreat_start"] == pytest.approx(2.5, abs=0.01)  # turned away inside the yellow zone
    assert marks["retreat_hold"] >= 6.5
    times = [events[k] for k in ("intruder_entered_yellow", "retreat_start", "retreat_hold", "retreat_end", "breach")]
    assert times == sorted(times)  # type: ignore[type-var]
    assert events["retreat_end"] - events["retreat_hold"] == pytest.approx(5.0, abs=SIM_DT)  # type: ignore[operator]
    entries = [t for t, name in w.event_log if name == "intruder_entered_yellow"]
    # the feint's entry, then the real attack's (Target 1 may outrun Target 2 and re-open the zone)
    assert entries[0] < events["retreat_start"] < events["retreat_end"] < entries[1]  # type: ignore[operator]


def test_interception_is_detected_and_attributed() -> None:
    w = world(9, intruder__attack_start_s=1.0)

    def pursue(w: World) -> dict[str, Command]:
        """Test-only cheat: d2 flies at Target 2's true position, expressed in its odom frame."""
        truth = w.truth
        if not truth.intruder_present:
            return {}
        row = truth.odom_from_world[1]
        c, s = math.cos(row[3]), math.sin(row[3])
        v = truth.intruder_velocity
        feed = np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])
        return {"d2": Command(w.t, to_odom(row, truth.intruder_position), feed)}

    run(w, 3000, pursue)
    assert w.outcome == "neutralized"
    assert w.truth.intercepted_by == "d2"
    intercept = w.events()["intercept"]
    assert intercept is not None and 1.0 < intercept < 30.0
    assert w.events()["breach"] is None


def test_timeout_without_attack() -> None:
    w = world(0, intruder__enabled=False, duration_s=2.0)
    run(w, 199)
    assert w.outcome is None
    w.step({})
    assert w.outcome == "timeout" and w.t == pytest.approx(2.0)


def test_loss_removes_a_defender() -> None:
    w = world(0, "paper-noiseless", loss__names=["d2"], loss__times_s=[0.5])
    run(w, 49, hover())
    assert w.active_defenders() == ["d1", "d2", "d3"]
    w.step(hover()(w))
    assert w.t == pytest.approx(0.5)
    assert w.active_defenders() == ["d1", "d3"]
    assert w.defender_names == ["d1", "d2", "d3"]
    assert np.isnan(w.truth.defender_positions[1]).all() and np.isfinite(w.truth.defender_positions[[0, 2]]).all()
    assert w.events()["removed:d2"] == pytest.approx(0.5)
    with pytest.raises(KeyError, match="removed"):
        w.odometry("d2")
    with pytest.raises(KeyError, match="d2"):
        w.step({"d2": Command(w.t, np.zeros(3), np.zeros(3))})
    counts: list[int] = []
    checked: list[int] = []

    def check(w: World) -> None:
        counts.extend(len(s.friendlies) for s in w.scans("d1"))
        checked.append(check_frames(w))  # the remaining Defenders' scans still match the truth

    run(w, 100, hover(), check)
    assert counts == [1] * 10  # d1 now sees only d3
    assert sum(checked) == 20


# ------------------------------------------------------------------------------------------- degradations

def measurement_slots(scans: list[tuple[str, SensorScan]]) -> tuple[int, int]:
    """(measurements present, measurement slots) over scans of a 3-Defender world before the attack."""
    present = sum((s.target_ground is not None) + len(s.friendlies) for _, s in scans)
    return present, 3 * len(scans)


def test_dropout_rate() -> None:
    scans = stacked_scans(world(0, sensors__dropout_probability=0.3), 3000, hover())
    present, slots = measurement_slots(scans)
    assert 1.0 - present / slots == pytest.approx(0.3, abs=0.03)
    assert all(s.friendlies.shape[1:] == (3,) for _, s in scans)


def test_latency_delivers_late_with_the_capture_stamp() -> None:
    w = world(0, "paper-noiseless", sensors__latency_s=0.05)
    history: dict[int, WorldTruth] = {}
    delays = []

    def check(w: World) -> None:
        history[w.tick] = w.truth
        for name, scans in all_scans(w).items():
            i = w.defender_names.index(name)
            for scan in scans:
                delays.append(round((w.t - scan.stamp) / SIM_DT))
                # content is the truth at capture, in the body frame of that moment
                then = history[round(scan.stamp / SIM_DT)]
                yaw = then.odom_from_world[i, 3]
                relative = then.ground_position - then.defender_positions[i]
                odom_now = w.odometry(name)  # no drift: body→odom rotation is constant
                assert scan.target_ground is not None
                np.testing.assert_allclose(odom_now.rotation @ scan.target_ground,
                                           [math.cos(yaw) * relative[0] - math.sin(yaw) * relative[1],
                                            math.sin(yaw) * relative[0] + math.cos(yaw) * relative[1],
                                            relative[2]], atol=1e-12)

    run(w, 500, hover(), check)
    assert set(delays) == {5}
    assert len(delays) >= 3 * 49


def test_latency_jitter_spreads_deliveries() -> None:
    delays: list[int] = []

    def collect(w: World) -> None:
        delays.extend(round((w.t - s.stamp) / SIM_DT) for scans in all_scans(w).values() for s in scans)

    run(world(0, sensors__latency_s=0.02, sensors__latency_jitter_s=0.05), 3000, hover(), collect)
    assert set(delays) == {2, 3, 4, 5, 6, 7}


@pytest.mark.parametrize(("key", "value"), [("range_m", 1.2), ("horizontal_fov", math.pi / 2)])
def test_range_and_field_of_view_limit_what_is_seen(key: str, value: float) -> None:
    told = {"defender__yaw__field_of_view": value} if key == "horizontal_fov" else {}  # the Defenders know it
    w = world(3, "paper-noiseless", intruder__attack_start_s=1.0, **{f"sensors__{key}": value}, **told)
    seen = expected = 0

    def check(w: World) -> None:
        nonlocal seen, expected
        truth = w.truth
        for name, scans in all_scans(w).items():
            i = w.defender_names.index(name)
            yaw = -truth.odom_from_world[i, 3]  # body yaw in world (no drift)
            c, s = math.cos(yaw), math.sin(yaw)
            others = [truth.ground_position, truth.intruder_position,
                      *(truth.defender_positions[j] for j in range(3) if j != i)]
            visible = 0
            for p in others:
                if not np.isfinite(p).all():
                    continue
                r = p - truth.defender_positions[i]
                body = np.array([c * r[0] + s * r[1], -s * r[0] + c * r[1], r[2]])
                inside = (np.linalg.norm(body) <= value if key == "range_m"
                          else abs(math.atan2(body[1], body[0])) <= value / 2)
                visible += int(inside)
            for scan in scans:
                points = [p for p in (scan.target_ground, scan.intruder) if p is not None] + list(scan.friendlies)
                for p in points:
                    if key == "range_m":
                        assert np.linalg.norm(p) <= value + 1e-12
                    else:
                        assert abs(math.atan2(p[1], p[0])) <= value / 2 + 1e-12
                seen += len(points)
                expected += visible

    run(w, 3000, hover(), check)
    assert seen == expected and 0 < seen < 3 * 300 * 4


def test_outliers_rate_and_displacement() -> None:
    noisy = stacked_scans(world(0, "paper-noiseless", sensors__outlier_probability=0.2), 3000, hover())
    clean = stacked_scans(world(0, "paper-noiseless"), 3000, hover())
    displacement = []
    for (_, a), (_, b) in zip(noisy, clean, strict=True):
        assert a.target_ground is not None and b.target_ground is not None
        displacement.append(np.linalg.norm(a.target_ground - b.target_ground))
        displacement.extend(np.linalg.norm(a.friendlies - b.friendlies, axis=1))  # same shuffle stream
    d = np.array(displacement)
    moved = d > 1e-9
    assert moved.mean() == pytest.approx(0.2, abs=0.03)
    assert d[moved].min() >= 1.0 - 1e-9 and d[moved].max() <= 2.0 + 1e-9


def test_odometry_drift_is_a_random_walk_with_the_configured_rates() -> None:
    sigma_yaw, sigma_p, seconds = 0.02, 0.01, 10.0
    yaw_changes: list[float] = []
    position_changes: list[np.ndarray] = []
    jumps: list[float] = []
    for seed in range(5):
        w = world(seed, n_defenders=20, intruder__enabled=False, odometry__drift_yaw_std=sigma_yaw,
                  odometry__drift_position_std=sigma_p)
        yaw0 = w.truth.odom_from_world[:, 3].copy()
        reported0 = np.array([w.odometry(n).position for n in w.defender_names])
        previous = reported0
        for _ in range(round(seconds / SIM_DT)):
            w.step({})  # on the ground: the true position is fixed, only the frame moves
            reported = np.array([w.odometry(n).position for n in w.defender_names])
            jumps.append(float(np.abs(reported - previous).max()))
            previous = reported
        yaw_changes.extend(np.remainder(w.truth.odom_from_world[:, 3] - yaw0 + math.pi, math.tau) - math.pi)
        position_changes.extend(previous - reported0)
    yaw_var = np.var(yaw_changes, mean=0.0)
    assert yaw_var / (sigma_yaw**2 * seconds) == pytest.approx(1.0, abs=0.35)
    position_var = np.var(np.array(position_changes), axis=0, mean=0.0)
    assert np.all(np.abs(position_var / (sigma_p**2 * seconds) - 1.0) < 0.3)
    # the frame turns about the vehicle: the reported position only moves by the position increments
    assert max(jumps) < 6.0 * sigma_p * math.sqrt(SIM_DT)


def test_world_rejects_bad_input() -> None:
    w = world(0)
    run(w, 300, hover())
    before = w.truth
    with pytest.raises(KeyError, match="d9"):
        w.odometry("d9")
    good = Command(0.0, np.array([1.0, 0.0, 0.5]), np.zeros(3))
    with pytest.raises(ValueError, match="finite"):
        w.step({"d1": good, "d2": Command(0.0, np.array([math.nan, 0.0, 0.0]), np.zeros(3))})
    with pytest.raises(KeyError, match="d9"):
        w.step({"d1": good, "d9": good})
    # a refused step changes nothing
    assert w.truth is before and w.tick == 300
    w.step({})
    np.testing.assert_allclose(w.truth.defender_positions, before.defender_positions, atol=1e-6)  # still hovering
    with pytest.raises(ValueError, match="seed"):
        World(load_scenario("paper"), -1)


def test_to_odom_broadcasts_and_inverts_the_start_pose() -> None:
    rng = np.random.default_rng(0)
    rows = np.column_stack([rng.normal(size=(5, 3)), rng.uniform(-math.pi, math.pi, 5)])
    points = rng.normal(size=(5, 3))
    mapped = to_odom(rows, points)
    for row, point, out in zip(rows, points, mapped, strict=True):
        c, s = math.cos(row[3]), math.sin(row[3])
        np.testing.assert_allclose(out, np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ point + row[:3], atol=1e-12)
    np.testing.assert_allclose(to_odom(rows[0], points), [to_odom(rows[0], p) for p in points], atol=1e-15)


@pytest.mark.parametrize("zeta", [0.9, 0.3, 2.0])
def test_the_vehicle_step_stability_bound_is_where_the_simulated_loop_diverges(zeta: float) -> None:
    """step_is_stable's closed form against the step itself: a small offset (no limit reached) decays just below
    the bound and grows just above it."""
    def final_error(wn: float) -> float:
        params = VehicleParams(natural_frequency=wn, damping_ratio=zeta, command_lag_s=0.0, max_speed=1e9,
                               max_accel=1e12)
        vehicle = Vehicle(params, SIM_DT, (1e-6, 0.0, 1.0), setpoint=(0.0, 0.0, 1.0, 0.0, 0.0, 0.0))
        for _ in range(3000):
            vehicle.advance(0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
        return abs(vehicle.x)

    x_bound = min(1.0 / zeta, 2.0 * (math.sqrt(zeta * zeta + 1.0) - zeta))
    below, above = 0.97 * x_bound / SIM_DT, 1.03 * x_bound / SIM_DT
    assert step_is_stable(VehicleParams(natural_frequency=below, damping_ratio=zeta), SIM_DT)
    assert not step_is_stable(VehicleParams(natural_frequency=above, damping_ratio=zeta), SIM_DT)
    assert final_error(below) < 1e-12 and final_error(above) > 1.0  # from 1e-6: decays, or grows
    assert step_is_stable(VehicleParams(), SIM_DT)
