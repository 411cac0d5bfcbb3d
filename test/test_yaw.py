"""Yaw control end to end: the vehicle's yaw loop, sensing in the current body frame, the field of view
about the current heading, the brain's heading policy, the messages and bags that carry the heading,
and a short run of the ``fov`` scenario."""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from target_protection.analysis.runlog import PHASE_CODE
from target_protection.analysis.runlog import world_to_odom as to_odom
from target_protection.core.brain import DefenderBrain
from target_protection.core.params import DefenderParams, YawParams
from target_protection.core.types import Command, Odometry, Phase, SensorScan
from target_protection.io import messages as msgs
from target_protection.io.bag import BagRecorder, RunRecorder, read_inputs
from target_protection.sim.runner import run
from target_protection.sim.scenario import SIM_DT, load_scenario
from target_protection.sim.vehicles import Vehicle, VehicleParams, lag_ticks
from target_protection.sim.world import World

FloatArray = NDArray[np.float64]
FOV = 2.0 * math.pi / 3.0  # the fov scenario's 120°


def wrap(angle: float) -> float:
    return math.remainder(angle, math.tau)


def rz(yaw: float) -> FloatArray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array(((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0)))


# ------------------------------------------------------------------------------------------ vehicle

def yaw_response(params: VehicleParams, start: float, setpoint: float, ticks: int) -> list[float]:
    """Headings after each step of a vehicle given ``setpoint`` (rad) on every tick."""
    vehicle = Vehicle(params, SIM_DT, (0.0, 0.0, 0.0), yaw=start)
    out = []
    for _ in range(ticks):
        effect = vehicle.delay_yaw(setpoint)
        if effect is not None:
            vehicle.advance_yaw(effect)
        out.append(vehicle.yaw)
    return out


def test_yaw_turns_at_the_rate_limit_then_converges_first_order() -> None:
    params = VehicleParams()
    lag = lag_ticks(params.command_lag_s, SIM_DT)
    headings = yaw_response(params, 0.0, 2.5, 400)
    assert headings[:lag] == [0.0] * lag  # the command delay line: nothing moves before the set-point arrives
    steps = np.diff([0.0, *headings])
    assert np.all(np.abs(steps) <= params.max_yaw_rate * SIM_DT * (1 + 1e-12))
    saturated = steps[lag:lag + 100]
    np.testing.assert_allclose(saturated, params.max_yaw_rate * SIM_DT, rtol=1e-12)  # 2 rad/s while far off
    # Below the rate limit the error decays as exp(−t/τ): check against the closed form.
    errors = 2.5 - np.array(headings)
    linear = np.flatnonzero(np.abs(steps) < 0.999 * params.max_yaw_rate * SIM_DT)
    first = int(linear[linear > lag][0])
    ticks = np.arange(first, first + 50)
    expected = errors[first] * np.exp(-(ticks - first) * SIM_DT / params.yaw_time_constant_s)
    np.testing.assert_allclose(errors[ticks], expected, rtol=1e-9, atol=1e-15)
    assert abs(errors[-1]) < 1e-6


def test_yaw_takes_the_short_way_round_and_stays_wrapped() -> None:
    params = VehicleParams()
    headings = np.array(yaw_response(params, 3.0, -3.0, 300))  # 0.28 rad apart through ±π, 5.7 the long way
    assert np.all(np.abs(headings) <= math.pi)
    assert np.all((headings >= 3.0) | (headings <= -3.0))  # never through 0
    assert abs(wrap(headings[-1] + 3.0)) < 1e-9
    # From just below +π, a set-point just above −π: the turn crosses the cut and keeps going counter-clockwise.
    crossing = np.array(yaw_response(params, math.pi - 0.01, -math.pi + 0.05, 300))
    unwrapped = np.unwrap(np.concatenate(([math.pi - 0.01], crossing)))
    assert np.all(np.diff(unwrapped) >= 0.0) and abs(unwrapped[-1] - (math.pi + 0.05)) < 1e-6


def test_no_yaw_setpoint_holds_the_heading() -> None:
    vehicle = Vehicle(VehicleParams(), SIM_DT, (0.0, 0.0, 0.0), yaw=1.0)
    for _ in range(50):
        assert vehicle.delay_yaw(None) is None
    assert vehicle.yaw == 1.0
    vehicle.delay_yaw(0.5)
    for k in range(200):  # the last set-point stays in effect once through the delay line
        effect = vehicle.delay_yaw(None)
        assert effect == (None if k + 1 < lag_ticks(VehicleParams().command_lag_s, SIM_DT) else 0.5)
        if effect is not None:
            vehicle.advance_yaw(effect)
    assert abs(vehicle.yaw - 0.5) < 1e-6


# ------------------------------------------------------------------------------------------ world

def spin(w: World, rate: float) -> dict[str, Command]:
    """Hover over the start and turn: each Defender's yaw set-point leads its heading by ``rate`` (rad)."""
    out = {}
    for name in w.active_defenders():
        odometry = w.odometry(name)
        heading = math.atan2(odometry.rotation[1, 0], odometry.rotation[0, 0])
        out[name] = Command(w.t, np.array([0.0, 0.0, 0.5]), np.zeros(3), wrap(heading + rate))
    return out


def test_scans_are_in_the_body_frame_of_the_capture_instant() -> None:
    w = World(load_scenario("paper", {"sensors.noise_std": 0.0, "odometry.drift_yaw_std": 0.05,
                                      "odometry.drift_position_std": 0.01, "intruder.attack_start_s": 0.5}), 4)
    checked = 0
    turned = 0.0
    for _ in range(400):
        truth = w.truth
        for i, name in enumerate(w.defender_names):
            yaw = float(truth.defender_yaws[i])
            own = truth.defender_positions[i]
            odometry = w.odometry(name)
            # Odometry reports the current heading: body yaw in odom = world yaw + the frame's yaw.
            np.testing.assert_allclose(odometry.rotation, rz(yaw + truth.odom_from_world[i, 3]), atol=1e-12)
            for scan in w.scans(name):
                assert scan.stamp == w.t and scan.target_ground is not None
                # Measured = the world vector rotated into the body as it is now ...
                expected = rz(yaw).T @ (truth.ground_position - own)
                np.testing.assert_allclose(scan.target_ground, expected, atol=1e-12)
                if scan.intruder is not None:
                    np.testing.assert_allclose(scan.intruder, rz(yaw).T @ (truth.intruder_position - own), atol=1e-12)
                # ... and the brain's mapping with the odometry at the stamp gives the truth in its odom frame.
                np.testing.assert_allclose(odometry.rotation @ scan.target_ground + odometry.position,
                                           to_odom(truth.odom_from_world[i], truth.ground_position), atol=1e-12)
                checked += 1
        turned += abs(float(truth.defender_yaws[0]))
        w.step(spin(w, 1.0))
    assert checked > 100 and turned > 10.0


def in_view(relative: FloatArray, yaw: float) -> bool:
    """Brute force: the horizontal bearing of a world-frame relative vector within ±FOV/2 of ``yaw``."""
    return abs(wrap(math.atan2(relative[1], relative[0]) - yaw)) <= 0.5 * FOV


def test_field_of_view_is_about_the_current_heading() -> None:
    w = World(load_scenario("fov", {"sensors.noise_std": 0.0, "sensors.range_m": None}), 2)
    seen = {True: 0, False: 0}
    for _ in range(800):
        truth = w.truth
        positions = truth.defender_positions
        for i, name in enumerate(w.defender_names):
            yaw = float(truth.defender_yaws[i])
            for scan in w.scans(name):
                expected = in_view(truth.ground_position - positions[i], yaw)
                assert (scan.target_ground is not None) == expected
                seen[expected] += 1
                others = [in_view(positions[k] - positions[i], yaw) for k in range(len(positions)) if k != i]
                assert len(scan.friendlies) == sum(others)
        w.step(spin(w, 1.0))
    assert seen[True] > 50 and seen[False] > 50  # the spin sweeps Target 1 in and out of view


def test_world_refuses_a_non_finite_yaw_before_moving() -> None:
    w = World(load_scenario("paper"), 0)
    before = w.truth.defender_yaws.copy()
    with pytest.raises(ValueError, match="yaw"):
        w.step({"d1": Command(0.0, np.zeros(3), np.zeros(3), math.nan)})
    assert w.tick == 0 and np.array_equal(w.truth.defender_yaws, before)


def test_body_frame_noise_is_isotropic_in_odom_whatever_the_heading() -> None:
    """All-round sensing with a turning body is statistically the same as with a fixed one: the odom-frame
    error R m + p − truth of Target 1 has covariance σ² I (Monte Carlo over the scans of a spinning swarm)."""
    w = World(load_scenario("paper", {"intruder.enabled": False}), 9)
    errors = []
    for _ in range(3000):
        truth = w.truth
        for i, name in enumerate(w.defender_names):
            odometry = w.odometry(name)
            for scan in w.scans(name):
                assert scan.target_ground is not None
                errors.append(odometry.rotation @ scan.target_ground + odometry.position
                              - to_odom(truth.odom_from_world[i], truth.ground_position))
        w.step(spin(w, 0.7))
    e = np.array(errors)
    sigma = 0.02
    assert len(e) > 800
    np.testing.assert_allclose(np.cov(e.T), sigma**2 * np.eye(3), atol=0.15 * sigma**2)
    assert np.all(np.abs(e.mean(axis=0)) < 4 * sigma / math.sqrt(len(e)))


# ------------------------------------------------------------------------------------------ brain

def brain_with(yaw: YawParams) -> DefenderBrain:
    return DefenderBrain(DefenderParams(yaw=yaw))


def feed(brain: DefenderBrain, t: float, position: FloatArray, heading: float, target_world: FloatArray | None,
         friends_world: list[FloatArray]) -> Command | None:
    """One tick of a Defender whose odom frame is the world, hovering at ``position`` with ``heading``,
    seeing (all round, noise-free) ``target_world`` and ``friends_world``; a scan every 10th tick."""
    R = rz(heading)
    brain.on_odometry(Odometry(t, position, R, np.zeros(3)))
    if round(t * 100) % 10 == 0:
        body = [R.T @ (f - position) for f in friends_world]
        brain.on_scan(SensorScan(t, None if target_world is None else R.T @ (target_world - position), None,
                                 np.array(body).reshape(-1, 3)))
    return brain.step(t)


def test_yaw_points_at_target_1_with_all_round_vision() -> None:
    brain = brain_with(YawParams())
    position, target = np.array([1.2, -0.4, 0.5]), np.array([0.3, 0.5, 0.0])
    command = None
    for k in range(30):
        command = feed(brain, k / 100, position, 2.0, target, [])
    assert command is not None and command.yaw is not None and brain.phase in (Phase.TAKEOFF, Phase.PHASE1)
    expected = math.atan2(target[1] - position[1], target[0] - position[0])
    assert abs(wrap(command.yaw - expected)) < 1e-3


def test_without_target_1_the_defender_turns_to_search() -> None:
    params = YawParams(field_of_view=FOV)
    brain = brain_with(params)
    command = feed(brain, 0.0, np.zeros(3), 0.4, None, [])
    assert command is not None and command.yaw == pytest.approx(0.4 + params.search_lead)
    np.testing.assert_array_equal(command.position, np.zeros(3))  # and holds where it is


def test_disabled_yaw_commands_no_heading() -> None:
    brain = brain_with(YawParams(enabled=False))
    for k in range(20):
        command = feed(brain, k / 100, np.array([0.5, 0.0, 0.5]), 0.0, np.zeros(3), [])
        assert command is not None and command.yaw is None


@pytest.mark.parametrize(("d_ahead", "d_behind"), [(60.0, 150.0), (120.0, 120.0), (150.0, 80.0)])
def test_limited_view_is_centred_on_target_and_neighbours(d_ahead: float, d_behind: float) -> None:
    """On the circle around Target 1 with two neighbours at the given gaps (degrees), the heading is the
    middle of the span of the three bearings, computed here by brute force from the positions."""
    r = 0.5
    phase = 0.3
    target = np.array([0.0, 0.0, 0.0])

    def on_circle(angle: float) -> FloatArray:
        return np.array([r * math.cos(angle), r * math.sin(angle), 0.5])

    own = on_circle(phase)
    leader, follower = on_circle(phase + math.radians(d_ahead)), on_circle(phase - math.radians(d_behind))
    params = YawParams(field_of_view=FOV)
    brain = brain_with(params)
    command = None
    for k in range(300):  # the gap filter converges on the static geometry
        command = feed(brain, k / 100, own, 0.0, target, [leader, follower])
    assert brain.phase is Phase.PHASE1 and brain.gap_filter.n_neighbours == 2
    assert command is not None and command.yaw is not None
    centre = math.atan2(-own[1], -own[0])
    offsets = [0.0] + [wrap(math.atan2(p[1] - own[1], p[0] - own[0]) - centre) for p in (leader, follower)]
    expected = centre + 0.5 * (min(offsets) + max(offsets))
    assert max(offsets) - min(offsets) <= FOV - 2 * params.fov_margin  # these cases fit in the view
    assert abs(wrap(command.yaw - expected)) < math.radians(1.0)


# ------------------------------------------------------------------------------------------ messages, bags

def test_command_yaw_round_trips_through_pose_stamped() -> None:
    factory = msgs.Messages(msgs.RosbagsTypes())
    rng = np.random.default_rng(1)
    for yaw in [None, 0.0, *rng.uniform(-math.pi, math.pi, 20).tolist()]:
        command = Command(3.21, rng.normal(size=3), rng.normal(size=3), yaw)
        position, velocity = factory.command(command, "d1/odom")
        back = msgs.to_command(position, velocity)
        if yaw is None:
            assert back.yaw is None
            assert (position.pose.orientation.x, position.pose.orientation.w) == (0.0, 0.0)
        else:
            assert back.yaw is not None and abs(wrap(back.yaw - yaw)) < 1e-12


def test_decoded_odometry_matches_the_bag_reader_and_re_encodes_exactly() -> None:
    rng = np.random.default_rng(2)
    yaws = rng.uniform(-math.pi, math.pi, 2000)
    quaternions = np.array([msgs.yaw_quaternion(y) for y in yaws])
    body = rng.normal(size=(2000, 3))
    body[:20] = 0.0
    rotations = msgs.rotation_from_quaternion(*quaternions.T)
    velocities = np.einsum("kij,kj->ki", rotations, body)  # what read_inputs computes
    factory = msgs.Messages(msgs.RosbagsTypes())
    for k in range(len(yaws)):
        q, b = tuple(quaternions[k].tolist()), tuple(body[k].tolist())
        odometry = msgs.odometry_from_wire(1.0, rng.normal(size=3), q, b)
        assert np.array_equal(odometry.rotation, rotations[k]) and np.array_equal(odometry.velocity, velocities[k])
        content = msgs.odometry_content(odometry)
        assert content.orientation == q and content.linear == b
        back = msgs.to_odometry(factory.odometry(odometry, "d1/odom", "d1/base_link"))
        assert np.array_equal(back.rotation, odometry.rotation) and np.array_equal(back.velocity, odometry.velocity)
    with pytest.raises(ValueError):
        msgs.odometry_from_wire(0.0, np.zeros(3), (0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))


def test_a_bag_holds_exactly_the_odometry_and_scans_of_a_yawing_run() -> None:
    scenario = load_scenario("fov", {"duration_s": 3.0, "intruder.attack_start_s": 1.0,
                                     "odometry.drift_yaw_std": 0.02})
    fed: dict[str, list[Odometry | SensorScan]] = {n: [] for n in scenario.defender_names}
    turned = []
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "bag"
        with BagRecorder(path, scenario.defender_names, scenario.name, 1, params=scenario.defender) as bag:
            hook = RunRecorder(bag)

            def record(world: World, brains: dict[str, DefenderBrain], commands: dict[str, Command]) -> None:
                hook(world, brains, commands)
                turned.append(world.truth.defender_yaws.copy())
                for name in world.active_defenders():
                    fed[name].append(world.odometry(name))
                    fed[name] += world.scans(name)

            run(scenario, 1, on_tick=record)
            hook.finish()
        inputs = read_inputs(path)
    assert np.ptp(np.unwrap(np.array(turned), axis=0), axis=0).min() > 0.3  # every Defender turned
    for name, items in fed.items():
        assert len(inputs[name]) == len(items)
        for got, want in zip(inputs[name], items, strict=True):
            assert got.stamp == want.stamp
            if isinstance(want, Odometry):
                assert isinstance(got, Odometry)
                for field in ("position", "rotation", "velocity"):
                    assert np.array_equal(getattr(got, field), getattr(want, field)), (name, want.stamp, field)
            else:
                assert isinstance(got, SensorScan)
                assert np.array_equal(got.friendlies, want.friendlies)
                for part in ("target_ground", "intruder"):
                    a, b = getattr(got, part), getattr(want, part)
                    assert (a is None) == (b is None) and (a is None or np.array_equal(a, b))


# ------------------------------------------------------------------------------------------ closed loop

def test_fov_run_keeps_the_targets_in_view() -> None:
    """A short ``fov`` mission: Target 1 in most Phase 1 scans (6.5 % without yaw control), the heading
    within the usable view of the phase's target, and the attack met."""
    scenario = load_scenario("fov", {"duration_s": 60.0, "intruder.attack_start_s": 12.0})
    usable = 0.5 * FOV - scenario.defender.yaw.fov_margin
    slack = math.radians(10.0)  # the yaw loop's lag behind a moving bearing
    counts = {"phase1": 0, "phase1_seen": 0, "phase2": 0, "off": 0}

    def check(world: World, brains: dict[str, DefenderBrain], commands: dict[str, Command]) -> None:
        truth = world.truth
        for i, name in enumerate(world.defender_names):
            brain = brains[name]
            phase = brain.phase
            if phase not in (Phase.PHASE1, Phase.PHASE2):
                continue
            entered = brain.mission.transitions[-1].t
            target = truth.ground_position if phase is Phase.PHASE1 else truth.intruder_position
            own = truth.defender_positions[i]
            if world.t > entered + 1.0:
                counts["phase1" if phase is Phase.PHASE1 else "phase2"] += 1
                bearing = math.atan2(target[1] - own[1], target[0] - own[0])
                counts["off"] += abs(wrap(bearing - float(truth.defender_yaws[i]))) > usable + slack
            if phase is Phase.PHASE1:
                for scan in world.scans(name):
                    counts["phase1_seen"] += scan.target_ground is not None

    result = run(scenario, 0, on_tick=check)
    log = result.log
    phase1_scans = int(np.sum(log.phase == PHASE_CODE[Phase.PHASE1]))  # PHASE1 samples; one scan per 10 of them
    assert counts["phase1"] > 1500 and counts["phase2"] > 100
    assert counts["off"] == 0
    assert counts["phase1_seen"] >= 0.95 * phase1_scans / 10
    assert log.outcome == "neutralized"
