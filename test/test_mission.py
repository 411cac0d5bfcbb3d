"""Mission phase manager (SPEC §6): persistence, window, spoofing, hysteresis, zones, latching, returns."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from target_protection.core import mission as m
from target_protection.core.brain import DefenderBrain
from target_protection.core.mission import MissionInputs, PhaseManager, transition_kind
from target_protection.core.params import DefenderParams, MissionParams
from target_protection.core.types import Odometry, Phase, SensorScan
from target_protection.core.validation import ParameterError

R_MIN = 0.5
ARRIVAL = 1.5  # arrival radius 0.75 m
SCAN = 0.1  # s between scans
T1 = np.array([0.0, 0.0])  # estimated Target 1 (odom), m


def at(distance: float, z: float = 0.8, bearing: float = 0.3) -> np.ndarray:
    """A point at a horizontal ``distance`` (m) from Target 1 and altitude ``z``."""
    return np.array([distance * math.cos(bearing), distance * math.sin(bearing), z])


def inputs(
    t: float,
    *,
    scan: bool = True,
    measured: np.ndarray | None = None,
    estimate: np.ndarray | None = None,
    own: np.ndarray | None = None,
    target: np.ndarray | None = T1,
    takeoff: bool = True,
    collapse: bool = False,
    late_part: bool = False,
) -> MissionInputs:
    return MissionInputs(
        t=t,
        scan=scan,
        target_ground_xy=target,
        intruder_measured=measured,
        intruder_estimate=estimate,
        own_position=np.array([0.5, 0.0, 0.7]) if own is None else own,
        takeoff_complete=takeoff,
        collapse_complete=collapse,
        late_part=late_part,
    )


def in_phase1(params: MissionParams | None = None) -> PhaseManager:
    manager = PhaseManager(params or MissionParams(), R_MIN, ARRIVAL)
    assert manager.update(inputs(0.0)) is not None
    assert manager.phase is Phase.PHASE1
    return manager


def detect(manager: PhaseManager, t0: float, distance: float = 3.0, own: np.ndarray | None = None) -> float:
    """Feed in-zone scans until TRANSITION (attack); return the time of the detecting scan."""
    t = t0
    for _ in range(manager.mission.detect_scans):
        t += SCAN
        result = manager.update(inputs(t, measured=at(distance), estimate=at(distance), own=own))
    assert result is not None and manager.attacking
    return t


def test_takeoff_then_phase1() -> None:
    manager = PhaseManager(MissionParams(), R_MIN, ARRIVAL)
    assert manager.phase is Phase.TAKEOFF and manager.cause == m.START
    # An intruder deep in the red zone during takeoff changes nothing: TAKEOFF only ends on altitude.
    for k in range(5):
        assert manager.update(inputs(0.1 * k, measured=at(0.5), estimate=at(0.5), takeoff=False)) is None
    transition = manager.update(inputs(0.7))
    assert transition is not None
    assert (transition.t, transition.from_phase, transition.to_phase, transition.cause) == (
        0.7, Phase.TAKEOFF, Phase.PHASE1, m.TAKEOFF_COMPLETE)


def test_persistence_two_scans_then_out_is_not_a_detection() -> None:
    manager = in_phase1()
    t = 0.0
    for distance in (3.0, 3.0, 4.5, 3.0, 3.0, 4.5):
        t += SCAN
        assert manager.update(inputs(t, measured=at(distance))) is None
    assert manager.phase is Phase.PHASE1
    t += SCAN
    manager.update(inputs(t, measured=at(3.0)))
    t += SCAN
    manager.update(inputs(t, measured=at(3.0)))
    t += SCAN
    transition = manager.update(inputs(t, measured=at(3.0)))
    assert transition is not None and transition.to_phase is Phase.TRANSITION
    assert transition.t == pytest.approx(t) and transition.cause == m.ATTACK
    assert transition_kind(transition.cause) == "attack" and manager.attacking and not manager.returning


def test_window_three_scans_too_spread_out() -> None:
    manager = in_phase1()
    # In-zone points every 0.3 s, scans without a measurement in between: any 3 span 0.6 s > 0.5 s.
    for k in range(1, 10):
        seen = k % 3 == 0
        assert manager.update(inputs(0.1 * k, measured=at(3.0) if seen else None)) is None
    # The next in-zone point comes sooner: the last three (0.6, 0.9, 1.0 s) span 0.4 s.
    transition = manager.update(inputs(1.0, measured=at(3.0)))
    assert transition is not None and transition.t == pytest.approx(1.0)


def test_ticks_between_scans_do_not_count() -> None:
    manager = in_phase1()
    # Ten control ticks carrying the same point but no scan flag are not ten scans.
    for k in range(10):
        assert manager.update(inputs(0.01 * k, scan=False, measured=at(3.0))) is None
    assert manager.phase is Phase.PHASE1


def test_spoofed_single_scan_and_short_burst() -> None:
    manager = in_phase1()
    t = 0.0
    pattern = [None, 0.4, None, 5.0, 0.4, 0.4, 5.0, None, 0.4, 0.4, 6.0, 0.4, 5.5]  # spoofed points near T1
    for distance in pattern:
        t += SCAN
        measured = None if distance is None else at(distance)
        assert manager.update(inputs(t, measured=measured, estimate=at(5.0))) is None
    assert manager.phase is Phase.PHASE1 and manager.transitions[-1].cause == m.TAKEOFF_COMPLETE


def test_detection_matches_brute_force_reference() -> None:
    """Random scan sequences: the transition time equals that of a direct reading of the rule."""
    params = MissionParams()
    rng = np.random.default_rng(20240613)
    for _ in range(300):
        manager = in_phase1(params)
        stamps = np.cumsum(rng.choice([0.1, 0.1, 0.2, 0.3], size=25))
        kinds = rng.choice(["in", "out", "none"], size=25, p=[0.55, 0.2, 0.25])
        expected = None
        run: list[float] = []
        for stamp, kind in zip(stamps, kinds, strict=True):
            if kind == "out":
                run = []
            elif kind == "in":
                run.append(float(stamp))
                if len(run) >= params.detect_scans and run[-1] - run[-params.detect_scans] <= params.detect_window_s:
                    expected = float(stamp)
                    break
        got = None
        for stamp, kind in zip(stamps, kinds, strict=True):
            measured = {"in": at(rng.uniform(0.0, 3.49)), "out": at(rng.uniform(3.51, 9.0)), "none": None}[kind]
            if manager.update(inputs(float(stamp), measured=measured)) is not None:
                got = float(stamp)
                break
        assert got == expected


def test_hysteresis_at_the_yellow_boundary() -> None:
    manager = in_phase1()
    t = detect(manager, 0.0)
    # Jitter across r_detec = 3.5 m but inside r_detec + hysteresis = 3.8 m: no return, no flapping.
    for k in range(60):
        t += SCAN
        distance = 3.5 + (0.25 if k % 2 else -0.25)
        assert manager.update(inputs(t, measured=at(distance), estimate=at(3.5), own=at(1.0))) is None
    assert manager.phase is Phase.TRANSITION and len(manager.transitions) == 2
    # Beyond 3.8 m, interrupted by a point inside it before persistence: still no return.
    for distance in (3.9, 3.9, 3.7, 3.9, 3.9):
        t += SCAN
        assert manager.update(inputs(t, measured=at(distance), estimate=at(3.9), own=at(1.0))) is None
    t += SCAN
    transition = manager.update(inputs(t, measured=at(3.9), estimate=at(3.9), own=at(1.0)))
    assert transition is not None and transition.cause == m.RETURN_LEFT and manager.returning
    # Back in the return flight, jitter across r_detec with alternating scans never re-detects.
    for k in range(40):
        t += SCAN
        distance = 3.5 + (0.1 if k % 2 else -0.1)
        assert manager.update(inputs(t, measured=at(distance), own=at(2.0))) is None


def test_red_zone_from_transition_and_phase2_not_phase1() -> None:
    # PHASE1: an intruder estimate inside r_safe does not neutralize; detection persistence still applies.
    manager = in_phase1()
    assert manager.update(inputs(0.1, measured=at(0.6), estimate=at(0.6))) is None
    assert manager.update(inputs(0.2, measured=at(0.6), estimate=at(0.6))) is None
    transition = manager.update(inputs(0.3, measured=at(0.6), estimate=at(0.6)))
    assert transition is not None and transition.to_phase is Phase.TRANSITION
    # TRANSITION (attack) → NEUTRALIZATION at the next tick (a control tick, no scan needed).
    transition = manager.update(inputs(0.31, scan=False, estimate=at(0.6), own=at(2.0)))
    assert transition is not None and transition.to_phase is Phase.NEUTRALIZATION
    assert transition.from_phase is Phase.TRANSITION and transition.cause == m.RED_ZONE

    manager = in_phase1()
    t = detect(manager, 0.0, distance=3.0)
    t += 0.01
    transition = manager.update(inputs(t, scan=False, estimate=at(2.9), own=at(2.6)))
    assert transition is not None and transition.to_phase is Phase.PHASE2 and transition.cause == m.ARRIVED
    # Just outside r_safe: nothing; just inside: NEUTRALIZATION from PHASE2.
    t += SCAN
    assert manager.update(inputs(t, measured=at(1.02), estimate=at(1.02), own=at(1.3))) is None
    t += SCAN
    transition = manager.update(inputs(t, measured=at(0.98), estimate=at(0.98), own=at(1.3)))
    assert transition is not None and transition.from_phase is Phase.PHASE2
    assert transition.to_phase is Phase.NEUTRALIZATION


def test_red_zone_needs_the_estimate_not_a_single_spoofed_point() -> None:
    manager = in_phase1()
    t = detect(manager, 0.0)
    t += SCAN
    assert manager.update(inputs(t, measured=at(0.2), estimate=at(2.9), own=at(1.5))) is None
    t += SCAN
    assert manager.update(inputs(t, measured=at(0.2), estimate=None, own=at(1.5))) is None
    assert manager.attacking


def test_neutralization_is_latched_then_done() -> None:
    manager = in_phase1()
    t = detect(manager, 0.0, distance=0.8)
    t += 0.01
    assert manager.update(inputs(t, scan=False, estimate=at(0.8))) is not None
    assert manager.phase is Phase.NEUTRALIZATION
    # The intruder leaves, then is lost for long: latched.
    for _ in range(10):
        t += SCAN
        assert manager.update(inputs(t, measured=at(8.0), estimate=at(8.0), own=at(0.0))) is None
    for _ in range(40):
        t += SCAN
        assert manager.update(inputs(t, own=at(0.0))) is None
    assert manager.phase is Phase.NEUTRALIZATION
    t += SCAN
    transition = manager.update(inputs(t, collapse=True))
    assert transition is not None and transition.to_phase is Phase.DONE and transition.cause == m.COLLAPSE_COMPLETE
    for k in range(20):
        t += SCAN
        assert manager.update(inputs(t, measured=at(3.0), estimate=at(0.5), collapse=k % 2 == 0)) is None
    assert manager.phase.value == "DONE" and len(manager.transitions) == 4


def test_return_on_leave_then_phase1_by_horizontal_arrival() -> None:
    manager = in_phase1()
    t = detect(manager, 0.0)
    t += 0.01
    assert manager.update(inputs(t, scan=False, estimate=at(3.0), own=at(2.5))) is not None  # PHASE2
    for _ in range(2):
        t += SCAN
        assert manager.update(inputs(t, measured=at(4.0), estimate=at(3.7), own=at(3.5))) is None
    t += SCAN
    transition = manager.update(inputs(t, measured=at(4.0), estimate=at(3.9), own=at(3.5)))
    assert transition is not None and transition.from_phase is Phase.PHASE2
    assert transition.to_phase is Phase.TRANSITION and transition.cause == m.RETURN_LEFT
    assert transition_kind(transition.cause) == "return"
    # Flying back: at 0.80 m of Target 1 horizontally not yet; at 0.70 m (but 3 m higher) arrived.
    t += 0.01
    assert manager.update(inputs(t, scan=False, own=at(0.80, z=0.7))) is None
    t += 0.01
    transition = manager.update(inputs(t, scan=False, own=at(0.70, z=3.7)))
    assert transition is not None and transition.to_phase is Phase.PHASE1 and transition.cause == m.RETURNED


def test_leaving_uses_the_estimate_when_the_scan_has_no_measurement() -> None:
    manager = in_phase1()
    t = detect(manager, 0.0)
    for _ in range(2):
        t += SCAN
        assert manager.update(inputs(t, estimate=at(4.2), own=at(3.0))) is None
    t += SCAN
    transition = manager.update(inputs(t, estimate=at(4.2), own=at(3.0)))
    assert transition is not None and transition.cause == m.RETURN_LEFT


def test_a_late_target_2_point_is_no_second_scan_of_leaving_evidence() -> None:
    """Each scan judged on its estimate, then its Target 2 point arriving late: three scans leave, not two and a
    half (counted twice, the late parts would end the attack a scan early)."""
    manager = in_phase1()
    t = detect(manager, 0.0)
    for _ in range(2):
        t += SCAN
        assert manager.update(inputs(t, estimate=at(4.2), own=at(3.0))) is None
        assert manager.update(inputs(t, measured=at(4.2), estimate=at(4.2), own=at(3.0), late_part=True)) is None
    t += SCAN
    transition = manager.update(inputs(t, estimate=at(4.2), own=at(3.0)))
    assert transition is not None and transition.cause == m.RETURN_LEFT


def test_a_late_target_2_point_counts_for_detection() -> None:
    manager = in_phase1()
    t = 0.0
    for _ in range(manager.mission.detect_scans - 1):
        t += SCAN
        assert manager.update(inputs(t, estimate=at(3.0))) is None
        assert manager.update(inputs(t, measured=at(3.0), estimate=at(3.0), late_part=True)) is None
    t += SCAN
    assert manager.update(inputs(t, measured=at(3.0), estimate=at(3.0))) is not None and manager.attacking


def test_return_on_loss_after_the_timeout() -> None:
    params = MissionParams()
    manager = in_phase1(params)
    t = detect(manager, 0.0)
    last_seen = t
    # Measurements stop; the estimate alone keeps no track alive.
    while True:
        t = round(t + 0.01, 10)
        transition = manager.update(inputs(t, scan=False, estimate=at(2.0), own=at(3.0)))
        if transition is not None:
            break
    assert transition.cause == m.RETURN_LOST and transition.from_phase is Phase.TRANSITION
    assert t - last_seen > params.intruder_lost_timeout_s
    assert t - last_seen == pytest.approx(params.intruder_lost_timeout_s, abs=0.011)


def returning_after_a_detection(distance: float = 4.5) -> tuple[PhaseManager, float]:
    """A manager that detected an attack, then saw Target 2 ``distance`` m out for three scans: flying back."""
    manager = in_phase1()
    t = detect(manager, 0.0)
    for _ in range(3):
        t += SCAN
        manager.update(inputs(t, measured=at(distance), estimate=at(distance), own=at(3.0)))
    assert manager.returning
    return manager, t


def test_second_detection_after_a_return() -> None:
    manager, t = returning_after_a_detection()
    t += 0.01
    assert manager.update(inputs(t, scan=False, own=at(0.5))) is not None
    assert manager.phase is Phase.PHASE1
    t = detect(manager, t, distance=2.5)
    assert [tr.cause for tr in manager.transitions] == [
        m.TAKEOFF_COMPLETE, m.ATTACK, m.RETURN_LEFT, m.RETURNED, m.ATTACK]


def test_on_the_flight_back_the_red_zone_waits_for_a_new_detection() -> None:
    """Returning, one report inside r_safe (a fake that restarted a dropped track) does not neutralize; a real
    attacker there is detected with persistence, then the red zone applies at the next tick."""
    manager, t = returning_after_a_detection()
    t += SCAN
    assert manager.update(inputs(t, measured=at(0.5), estimate=at(0.5), own=at(2.0))) is None
    t += SCAN
    assert manager.update(inputs(t, estimate=at(0.5), own=at(2.0))) is None and manager.returning
    t += SCAN
    assert manager.update(inputs(t, measured=at(0.5), estimate=at(0.5), own=at(2.0))) is None
    t += SCAN
    transition = manager.update(inputs(t, measured=at(0.5), estimate=at(0.5), own=at(2.0)))
    assert transition is not None and transition.cause == m.ATTACK  # the third report in the zone
    transition = manager.update(inputs(t + 0.01, scan=False, estimate=at(0.5), own=at(2.0)))
    assert transition is not None and transition.to_phase is Phase.NEUTRALIZATION and transition.cause == m.RED_ZONE


def test_detection_during_the_flight_back() -> None:
    manager, t = returning_after_a_detection(5.0)
    t = detect(manager, t, distance=3.2, own=at(2.0))
    assert manager.transitions[-1].from_phase is Phase.TRANSITION and manager.attacking


def test_zones_are_horizontal() -> None:
    # Detection: 3 m horizontally but 10 m up (3-D distance 10.4 m > r_detec) is in the yellow zone.
    manager = in_phase1()
    for k in range(1, 4):
        result = manager.update(inputs(0.1 * k, measured=at(3.0, z=10.0)))
    assert result is not None and result.to_phase is Phase.TRANSITION
    # Red zone: an attacker right above Target 1 at altitude is in it.
    transition = manager.update(inputs(0.31, scan=False, estimate=np.array([0.3, -0.2, 6.0]), own=at(2.0)))
    assert transition is not None and transition.to_phase is Phase.NEUTRALIZATION
    # And the horizontal zone is measured from the *estimated* Target 1, wherever it is in odom.
    manager = in_phase1()
    target = np.array([10.0, -4.0])
    for k in range(1, 4):
        result = manager.update(inputs(0.1 * k, measured=np.array([10.0, -1.0, 0.8]), target=target))
    assert result is not None
    manager = in_phase1()
    for k in range(1, 4):
        assert manager.update(inputs(0.1 * k, measured=at(1.0), target=None)) is None


def test_every_transition_is_logged_with_time_and_cause() -> None:
    manager = PhaseManager(MissionParams(), R_MIN, ARRIVAL)
    returned = []
    timeline = [
        inputs(0.0, takeoff=False),
        inputs(1.0),  # takeoff complete
        inputs(1.1, measured=at(3.2)), inputs(1.2, measured=at(3.1)), inputs(1.3, measured=at(3.0)),
        inputs(1.31, scan=False, estimate=at(2.9), own=at(2.4)),  # arrived
        inputs(1.4, measured=at(4.0)), inputs(1.5, measured=at(4.0)), inputs(1.6, measured=at(4.0)),  # left
        inputs(1.61, scan=False, own=at(0.3)),  # returned
        inputs(2.0, measured=at(3.0)), inputs(2.1, measured=at(2.9)), inputs(2.2, measured=at(2.8)),
        inputs(2.21, scan=False, estimate=at(2.7), own=at(2.0)),  # arrived
        inputs(4.0, scan=False, estimate=at(2.7), own=at(2.0)),  # still seen 1.8 s ago
        inputs(4.3, scan=False, estimate=at(2.7), own=at(2.0)),  # lost (2.1 s)
        inputs(4.31, scan=False, own=at(0.1)),  # returned
        inputs(5.0, measured=at(2.0)), inputs(5.1, measured=at(1.5)), inputs(5.2, measured=at(1.2)),
        inputs(5.21, scan=False, estimate=at(0.9), own=at(1.5)),  # red zone from TRANSITION
        inputs(6.0, scan=False, collapse=True),
    ]
    for item in timeline:
        result = manager.update(item)
        if result is not None:
            returned.append(result)
    expected = [
        (1.0, "TAKEOFF", "PHASE1", "takeoff_complete"),
        (1.3, "PHASE1", "TRANSITION", "attack:intruder_detected"),
        (1.31, "TRANSITION", "PHASE2", "arrived"),
        (1.6, "PHASE2", "TRANSITION", "return:intruder_left"),
        (1.61, "TRANSITION", "PHASE1", "returned"),
        (2.2, "PHASE1", "TRANSITION", "attack:intruder_detected"),
        (2.21, "TRANSITION", "PHASE2", "arrived"),
        (4.3, "PHASE2", "TRANSITION", "return:intruder_lost"),
        (4.31, "TRANSITION", "PHASE1", "returned"),
        (5.2, "PHASE1", "TRANSITION", "attack:intruder_detected"),
        (5.21, "TRANSITION", "NEUTRALIZATION", "red_zone"),
        (6.0, "NEUTRALIZATION", "DONE", "collapse_complete"),
    ]
    assert returned == manager.transitions
    assert [tuple(tr.as_dict().values()) for tr in manager.transitions] == expected
    assert manager.phase is Phase.DONE and manager.cause == m.COLLAPSE_COMPLETE


def test_transition_kind_vocabulary() -> None:
    assert transition_kind(m.ATTACK) == "attack"
    assert transition_kind(m.RETURN_LEFT) == transition_kind(m.RETURN_LOST) == "return"
    for cause in (m.START, m.TAKEOFF_COMPLETE, m.ARRIVED, m.RED_ZONE, m.RETURNED, m.COLLAPSE_COMPLETE):
        assert transition_kind(cause) is None


def test_invalid_configuration_is_refused() -> None:
    with pytest.raises(ParameterError, match="r_min"):
        PhaseManager(MissionParams(), 0.0, ARRIVAL)
    with pytest.raises(ParameterError, match="arrival_factor"):
        PhaseManager(MissionParams(), R_MIN, -1.0)
    with pytest.raises(ParameterError, match="r_safe"):
        PhaseManager(MissionParams(r_safe=4.0), R_MIN, ARRIVAL)


# ------------------------------------------------------- the brain counts only the reports the Target 2 track accepts

SIGMA = 0.02  # m per axis, SPEC §7
OWN = np.array([0.0, 0.0, 0.7])  # a hovering Defender (odom = body orientation)
GROUND = np.array([0.5, 0.0, 0.2])  # static Target 1 (odom), m: the hover height is reached at once


def hover_run(intruder_at: Callable[[float, np.random.Generator], np.ndarray | None], duration: float,
              seed: int) -> DefenderBrain:
    """Feed a brain 100 Hz odometry of the hover and 10 Hz scans (σ = 2 cm) of Target 1 and of the
    intruder point ``intruder_at(t, rng)`` (odom, m; None: not in the scan)."""
    brain = DefenderBrain(DefenderParams())
    rng = np.random.default_rng(seed)
    for k in range(round(duration / 0.01) + 1):
        t = k * 0.01
        brain.on_odometry(Odometry(t, OWN, np.eye(3), np.zeros(3)))
        if k % 10 == 0:
            point = intruder_at(t, rng)
            intruder = None if point is None else point - OWN + rng.normal(0.0, SIGMA, 3)
            brain.on_scan(SensorScan(t, GROUND - OWN + rng.normal(0.0, SIGMA, 3), intruder, np.zeros((0, 3))))
        brain.step(t)
    return brain


def detections(brain: DefenderBrain) -> list[float]:
    return [tr.t for tr in brain.mission.transitions if tr.cause == m.ATTACK]


FAKE = GROUND + np.array([1.5, 0.0, 0.6])  # spoofed reports inside the yellow zone (as scenario "spoof"), m


def hovering(t: float) -> np.ndarray:
    """A real attacker holding 5 m out (outside the yellow zone), tracked from t = 0 (a held track)."""
    return GROUND + np.array([5.0, 0.0, 0.6])


def circling(t: float) -> np.ndarray:
    """A real attacker circling Target 1 5 m out at 0.25 m/s (a moving track)."""
    angle = 0.05 * t
    return GROUND + np.array([5.0 * math.cos(angle), 5.0 * math.sin(angle), 0.6])


@pytest.mark.parametrize(("attacker", "burst", "pulled_at"), [(hovering, 6, None), (hovering, 7, 7),
                                                              (circling, 6, None), (circling, 7, 7)])
def test_a_steady_fake_counts_only_once_the_track_took_it(attacker: Callable[[float], np.ndarray], burst: int,
                                                           pulled_at: int | None) -> None:
    """A steady fake replacing the real reports for ``burst`` scans is gated by the track following the real
    attacker, so it does not pull the Defender away at its 3rd scan (by raw points it did). It counts once
    the track took it: the track restarts on it at the 5th gated fake (4 agreeing), which counts, so 7 pull,
    at the 7th. A held track (hovering attacker) does not leave its hold for the fakes either: they are
    farther than the attacker could have flown."""
    start = 3.0

    def report(t: float, rng: np.random.Generator) -> np.ndarray:
        return FAKE if start - 1e-9 <= t < start + SCAN * burst - 1e-9 else attacker(t)

    brain = hover_run(report, 6.0, 1)
    if pulled_at is None:
        assert detections(brain) == [] and brain.phase is Phase.PHASE1
        assert brain.intruder.counters["gated"] >= burst
    else:
        assert detections(brain) == [pytest.approx(start + SCAN * (pulled_at - 1))]


def test_a_teleporting_intruder_ghost_never_counts_three_times() -> None:
    """No real attacker; for 10 s every scan reports one at a fresh random place inside the yellow zone: the
    first starts a track, which gates the ones after it (they never agree with it, nor with each other, so it
    never restarts on them), and the Defender stays in Phase 1. With nothing accepted for the lost timeout
    (2 s) the brain drops the track and the next ghost starts one afresh: one accepted report per 2 s, never
    the three in a row a detection needs."""
    def ghost(t: float, rng: np.random.Generator) -> np.ndarray:
        radius, bearing = 3.2 * math.sqrt(rng.random()), rng.uniform(-math.pi, math.pi)
        return GROUND + np.array([radius * math.cos(bearing), radius * math.sin(bearing), 0.6])

    brain = hover_run(lambda t, rng: ghost(t, rng) if t >= 2.0 - 1e-9 else None, 12.0, 2)
    assert detections(brain) == [] and brain.phase is Phase.PHASE1
    counts = brain.intruder.counters
    timeout = DefenderParams().mission.intruder_lost_timeout_s
    assert counts["reinitialized"] == 0 and counts["gated"] >= 90
    assert 2 <= counts["initialized"] <= 1 + math.ceil(10.0 / timeout)


def test_a_real_attackers_reports_are_accepted_and_detected_three_scans_in() -> None:
    """An attacker flying in at 0.3 m/s from 5.6 m: its reports are accepted (up to the gate's 0.1 %
    false alarms) and TRANSITION comes at the third scan inside the yellow zone (a reading of the rule on
    the noise-free entry time, ± one scan for noise), as it did when raw points counted."""
    bearing, speed, r0 = 0.7, 0.3, 5.6

    def attacker(t: float, rng: np.random.Generator) -> np.ndarray:
        r = r0 - speed * t
        return GROUND + np.array([r * math.cos(bearing), r * math.sin(bearing), 0.6])

    for seed in range(4):
        brain = hover_run(attacker, 8.0, 10 + seed)
        assert brain.intruder.counters["gated"] <= 1
        entry = (r0 - MissionParams().r_detec) / speed  # s
        third = (math.ceil(entry / SCAN - 1e-9) + 2) * SCAN
        assert detections(brain) == [pytest.approx(third, abs=SCAN + 1e-6)]
