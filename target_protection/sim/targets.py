"""Target 1 (the protected ground vehicle) and Target 2 (the attacker), in the ``world`` frame.

Target 1 is a teleoperated unicycle (a Limo): piecewise-constant random commands, first-order
smoothing of (v, ω), forward only, on flat ground at z = 0; its tracked point (the marker the
sensors see, and the point the estimators' z_g refers to) is ``marker_height`` above the ground.

Target 2 is a multirotor with its own position controller (:class:`~target_protection.sim.vehicles.Vehicle`)
whose set-point is a "carrot" that moves toward Target 1's current position at the attacker's
pursuit speed, with an evasive altitude. Optionally it feints first: approach, retreat out of the
yellow zone, wait, then the real attack.

Evasive altitude (decision, SPEC §7 "set-point steps U(−0.3, 0.3) m every U(2, 4) s (floor 0.3 m)"):
a random walk of the altitude set-point, starting at ``base_altitude_m`` and clamped to
[``min_altitude_m``, ``max_altitude_m``]. It breaches only when it happens to be low (within 0.3 m 3D
of a marker 0.2 m above the ground: set-point ≤ 0.5 m) while over Target 1. Undefended, in the
``paper`` scenario, 198 of 200 attacks (seeds 1000–1199) still breach within 600 s, a median 57 s
after they start (80 % within the 180 s timeout). The terminal ``dive`` toward Target 1's marker height
within ``dive_distance_m`` is not SPEC's and is off by default; with it every attack breaches, a median
26 s after it starts.

Every random draw comes from the Generator handed in (one stream per target), so the targets do not
depend on how many Defenders there are or on the sensor options.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from target_protection.core.validation import (
    ParameterError,
    require_bool,
    require_non_negative,
    require_positive,
    require_range,
)
from target_protection.sim.vehicles import IntruderVehicleParams, Vehicle, VehicleParams


def require_interval(key: str, value: tuple[float, ...], low: float = 0.0) -> None:
    """``value`` is a pair (a, b) with low <= a <= b (an interval for uniform draws)."""
    if not isinstance(value, tuple) or len(value) != 2:
        raise ParameterError(key, f"must be a pair [low, high], got {value!r}")
    for index, item in enumerate(value):
        require_non_negative(f"{key}[{index}]", item)
        if item < low:
            raise ParameterError(f"{key}[{index}]", f"must be >= {low}, got {item!r}")
    if value[0] > value[1]:
        raise ParameterError(key, f"must have low <= high, got {value!r}")


@dataclass(frozen=True)
class GroundTargetParams:
    """Target 1 teleop model (SPEC §7). Durations s, speeds m/s, yaw rates rad/s, heights m."""

    drive_hold_s: tuple[float, float] = (1.0, 4.0)  # a drive command is held U(a, b)
    stop_hold_s: tuple[float, float] = (1.0, 4.0)  # a stop is held U(a, b)
    stop_probability: float = 0.2  # share of commands that are stops
    speed: tuple[float, float] = (0.05, 0.36)  # drive speed U(a, b)
    yaw_rate_max: float = 1.6  # drive yaw rate U(−max, max)
    rotate_probability: float = 0.5  # share of stops that rotate in place
    rotate_yaw_rate_max: float = 0.8  # in-place yaw rate U(−max, max)
    smoothing_tau_s: float = 0.3  # first-order lag of (v, ω)
    marker_height: float = 0.2  # tracked point above the ground

    def validate(self) -> None:
        require_interval("drive_hold_s", self.drive_hold_s, 1e-3)
        require_interval("stop_hold_s", self.stop_hold_s, 1e-3)
        require_range("stop_probability", self.stop_probability, 0.0, 1.0)
        require_interval("speed", self.speed)
        require_non_negative("yaw_rate_max", self.yaw_rate_max)
        require_range("rotate_probability", self.rotate_probability, 0.0, 1.0)
        require_non_negative("rotate_yaw_rate_max", self.rotate_yaw_rate_max)
        require_positive("smoothing_tau_s", self.smoothing_tau_s)
        require_non_negative("marker_height", self.marker_height)


class GroundTarget:
    """Target 1: unicycle at (x, y) m, heading rad, smoothed speed m/s and yaw rate rad/s."""

    __slots__ = ("_alpha", "_dt", "_p", "_rng", "_ticks_left", "heading", "speed", "speed_command", "x", "y",
                 "yaw_rate", "yaw_rate_command", "z")

    def __init__(self, params: GroundTargetParams, dt: float, rng: np.random.Generator) -> None:
        self._p = params
        self._dt = dt
        self._rng = rng
        self._alpha = 1.0 - math.exp(-dt / params.smoothing_tau_s)  # exact first-order step
        self.x = self.y = 0.0
        self.z = params.marker_height
        self.heading = float(rng.uniform(-math.pi, math.pi))
        self.speed = self.yaw_rate = 0.0
        self.speed_command = self.yaw_rate_command = 0.0
        self._ticks_left = 0
        self._next_command()

    def _next_command(self) -> None:
        p, rng = self._p, self._rng
        if rng.random() < p.stop_probability:
            self.speed_command = 0.0
            rotate = rng.random() < p.rotate_probability
            self.yaw_rate_command = float(rng.uniform(-p.rotate_yaw_rate_max, p.rotate_yaw_rate_max)) if rotate else 0.0
            hold = p.stop_hold_s
        else:
            self.speed_command = float(rng.uniform(*p.speed))
            self.yaw_rate_command = float(rng.uniform(-p.yaw_rate_max, p.yaw_rate_max))
            hold = p.drive_hold_s
        self._ticks_left = max(1, round(float(rng.uniform(*hold)) / self._dt))

    def step(self) -> None:
        """Advance by dt: command schedule, smoothing, then a midpoint-heading unicycle step."""
        if self._ticks_left == 0:
            self._next_command()
        self._ticks_left -= 1
        alpha, dt = self._alpha, self._dt
        self.speed += alpha * (self.speed_command - self.speed)
        self.yaw_rate += alpha * (self.yaw_rate_command - self.yaw_rate)
        mid = self.heading + 0.5 * self.yaw_rate * dt
        self.x += self.speed * dt * math.cos(mid)
        self.y += self.speed * dt * math.sin(mid)
        self.heading = math.remainder(self.heading + self.yaw_rate * dt, math.tau)


@dataclass(frozen=True)
class IntruderParams:
    """Target 2 (SPEC §7). Distances m (horizontal unless said), speeds m/s, times s."""

    enabled: bool = True
    attack_start_s: float = 33.0  # s: after >= 30 s of Phase 1 (the Defenders reach it by 1.5 s)
    start_distance_m: float = 6.0  # horizontal, from Target 1, at a random bearing
    base_altitude_m: float = 0.8
    speed: tuple[float, float] = (0.15, 0.30)  # pursuit speed U(a, b), drawn once
    altitude_step_max_m: float = 0.3  # evasive set-point random walk: steps U(−max, max) ...
    altitude_hold_s: tuple[float, float] = (2.0, 4.0)  # ... every U(a, b)
    min_altitude_m: float = 0.3  # floor of the evasive set-point
    max_altitude_m: float = 1.5  # ceiling of the evasive set-point
    dive: bool = False  # not SPEC: within dive_distance_m (horizontal) of Target 1, aim at its marker height
    dive_distance_m: float = 1.0
    breach_distance_m: float = 0.3  # 3D, to Target 1's tracked point
    capture_radius_m: float = 0.10  # 3D, to any Defender
    retreat: bool = False  # feint once: approach, retreat, wait, attack
    retreat_trigger_m: float = 2.5  # turn away at this distance (inside the yellow zone)
    retreat_to_m: float = 6.5  # ... fly away until at least this far
    retreat_hold_s: float = 5.0  # ... wait, then attack for real
    retreat_speed: float = 0.5  # m/s while flying away
    vehicle: VehicleParams = field(default_factory=IntruderVehicleParams)

    def validate(self) -> None:
        require_bool("enabled", self.enabled)
        require_non_negative("attack_start_s", self.attack_start_s)
        require_positive("start_distance_m", self.start_distance_m)
        require_positive("base_altitude_m", self.base_altitude_m)
        require_interval("speed", self.speed, 1e-3)
        require_non_negative("altitude_step_max_m", self.altitude_step_max_m)
        require_interval("altitude_hold_s", self.altitude_hold_s, 1e-3)
        require_non_negative("min_altitude_m", self.min_altitude_m)
        if not self.min_altitude_m <= self.base_altitude_m <= self.max_altitude_m:
            raise ParameterError("base_altitude_m", f"must lie in [min_altitude_m, max_altitude_m] = "
                                 f"[{self.min_altitude_m}, {self.max_altitude_m}], got {self.base_altitude_m}")
        require_bool("dive", self.dive)
        require_non_negative("dive_distance_m", self.dive_distance_m)
        require_positive("breach_distance_m", self.breach_distance_m)
        require_positive("capture_radius_m", self.capture_radius_m)
        require_bool("retreat", self.retreat)
        require_positive("retreat_trigger_m", self.retreat_trigger_m)
        require_positive("retreat_hold_s", self.retreat_hold_s)
        require_positive("retreat_speed", self.retreat_speed)
        if self.retreat_to_m <= self.retreat_trigger_m:
            raise ParameterError("retreat_to_m", f"must be > retreat_trigger_m ({self.retreat_trigger_m})")
        try:
            self.vehicle.validate()
        except ParameterError as error:
            raise ParameterError(f"vehicle.{error.key}", error.message) from None


class IntruderMode(str, Enum):
    """What Target 2 is doing."""

    APPROACH = "approach"  # feint: closing in until retreat_trigger_m
    RETREAT = "retreat"  # flying away until retreat_to_m
    HOLD = "hold"  # hovering before the real attack
    ATTACK = "attack"  # pursuit to the breach


class Intruder:
    """Target 2 after it has appeared: behaviour (carrot set-point) on top of a :class:`Vehicle`."""

    __slots__ = ("_alt_ticks", "_cx", "_cy", "_dt", "_hold_ticks", "_p", "_rng", "altitude_setpoint", "mode",
                 "pursuit_speed", "vehicle")

    def __init__(self, params: IntruderParams, dt: float, rng: np.random.Generator,
                 target_xy: tuple[float, float]) -> None:
        self._p = params
        self._dt = dt
        self._rng = rng
        bearing = float(rng.uniform(-math.pi, math.pi))
        x = target_xy[0] + params.start_distance_m * math.cos(bearing)
        y = target_xy[1] + params.start_distance_m * math.sin(bearing)
        z = params.base_altitude_m
        self.vehicle = Vehicle(params.vehicle, dt, (x, y, z), setpoint=(x, y, z, 0.0, 0.0, 0.0))  # appears hovering
        self.pursuit_speed = float(rng.uniform(*params.speed))
        self.mode = IntruderMode.APPROACH if params.retreat else IntruderMode.ATTACK
        self._cx, self._cy = x, y  # carrot (horizontal set-point), m
        self.altitude_setpoint = params.base_altitude_m  # evasive altitude set-point, m (world z)
        self._hold_ticks = 0
        self._alt_ticks = self._draw_hold()

    def _draw_hold(self) -> int:
        """Ticks until the next evasive altitude step."""
        return max(1, round(float(self._rng.uniform(*self._p.altitude_hold_s)) / self._dt))

    def _step_altitude(self) -> None:
        p = self._p
        step = float(self._rng.uniform(-p.altitude_step_max_m, p.altitude_step_max_m))
        self.altitude_setpoint = min(p.max_altitude_m, max(p.min_altitude_m, self.altitude_setpoint + step))
        self._alt_ticks = self._draw_hold()

    def step(self, tx: float, ty: float, tz: float) -> IntruderMode | None:
        """Advance by dt toward Target 1's tracked point (tx, ty, tz) m; returns the new mode on a change."""
        p, dt, veh = self._p, self._dt, self.vehicle
        if self._alt_ticks == 0:
            self._step_altitude()
        self._alt_ticks -= 1
        changed: IntruderMode | None = None
        horizontal = math.hypot(tx - veh.x, ty - veh.y)
        if self.mode is IntruderMode.APPROACH and horizontal <= p.retreat_trigger_m:
            self.mode = changed = IntruderMode.RETREAT
        elif self.mode is IntruderMode.RETREAT and horizontal >= p.retreat_to_m:
            self.mode = changed = IntruderMode.HOLD
            self._hold_ticks = max(1, round(p.retreat_hold_s / dt))
        elif self.mode is IntruderMode.HOLD:
            self._hold_ticks -= 1
            if self._hold_ticks <= 0:
                self.mode = changed = IntruderMode.ATTACK
        fx = fy = 0.0
        dx, dy = tx - self._cx, ty - self._cy
        gap = math.hypot(dx, dy)
        if self.mode is IntruderMode.RETREAT:
            if gap > 1e-9:
                fx, fy = -p.retreat_speed * dx / gap, -p.retreat_speed * dy / gap
                self._cx += fx * dt
                self._cy += fy * dt
        elif self.mode is not IntruderMode.HOLD and gap > 1e-9:
            advance = min(self.pursuit_speed * dt, gap)  # the carrot stops on Target 1, it does not overshoot
            self._cx += advance * dx / gap
            self._cy += advance * dy / gap
            # The carrot's own velocity: on Target 1 it moves with it. The pursuit speed there (the carrot
            # catching up a tick at a time) held the attacker kd/kp (v_pursuit − v_t) ≈ 9 cm ahead of Target 1.
            fx, fy = advance / dt * dx / gap, advance / dt * dy / gap
        z = tz if p.dive and horizontal <= p.dive_distance_m else self.altitude_setpoint
        setpoint = veh.delay((self._cx, self._cy, z, fx, fy, 0.0))
        assert setpoint is not None  # the intruder's own set-point is always present
        veh.advance(*setpoint)
        return changed
