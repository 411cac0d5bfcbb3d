"""The simulated lab: true states in ``world`` (REP-103, z up), a fixed 100 Hz step, seeded noise.

A headless runner drives it tick by tick::

    world = World(scenario, seed)
    while world.outcome is None:
        for name in world.active_defenders():
            odometry = world.odometry(name)      # own pose in own odom frame, at world.t
            scans = world.scans(name)            # scans delivered at this tick
            ...                                  # the brain computes a Command (its odom frame)
        world.step(commands)                     # advance by dt; a missing command holds the last

Order inside :meth:`World.step`: each active Defender's command enters its delay line and the set-point in
effect (position and yaw) is converted to ``world`` with the **current** odom→world transform (with drift
the vehicle tracks in its drifted frame, as a VIO-based controller does) and tracked; odometry frames drift;
Target 1 moves; Target 2 moves toward Target 1's pre-step position. Then, at the new time: removals
(``loss``), Target 2's appearance, events, the outcome (interception is checked before the breach), and scan
captures, each in the Defender's body frame of that instant (its current heading).

Odometry is made the way a driver publishes it: position, the yaw quaternion of the body in ``odom`` and
the body-frame velocity, decoded by :func:`~target_protection.io.messages.odometry_from_wire`, so that a
bag of a run holds exactly what the brains saw.

Randomness: one Generator per (purpose, index) from ``SeedSequence(seed, spawn_key=(purpose, index))``, so
the same scenario and seed give bit-identical runs, each Defender has its own noise stream, and neither the
targets nor the layout depend on sensor options.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from numpy.typing import NDArray

from target_protection.core.types import Command, Odometry, SensorScan
from target_protection.core.validation import ParameterError
from target_protection.io.messages import odometry_from_wire
from target_protection.sim.scenario import SIM_DT, Scenario
from target_protection.sim.sensors import OdometryFrame, RelativeSensor
from target_protection.sim.targets import GroundTarget, Intruder, IntruderMode
from target_protection.sim.vehicles import Setpoint, Vehicle

FloatArray = NDArray[np.float64]

NEUTRALIZED = "neutralized"
BREACHED = "breached"
TIMEOUT = "timeout"

EVENT_NAMES = ("attack_start", "intruder_entered_yellow", "retreat_start", "retreat_hold", "retreat_end",
               "intercept", "breach")
"""Events reported by :meth:`World.events` (first occurrence, s; None if it never happened)."""


class Purpose(IntEnum):
    """Random stream purposes (the first element of the SeedSequence spawn key)."""

    LAYOUT = 0  # start positions, yaws, scan phase offsets
    TARGET_GROUND = 1
    INTRUDER = 2
    SENSOR_NOISE = 3  # per Defender
    SENSOR_DEGRADATION = 4  # per Defender: dropout, outliers, latency jitter
    SENSOR_SHUFFLE = 5  # per Defender: order of the friendlies
    ODOMETRY_DRIFT = 6  # per Defender
    SPOOF = 7  # per Defender: noise and jumps of the fake reports injected into its scans


def stream(seed: int, purpose: Purpose, index: int = 0) -> np.random.Generator:
    """The Generator of one purpose (and Defender index) for a run seed."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(int(purpose), index)))


@dataclass(frozen=True, slots=True)
class WorldTruth:
    """Ground truth at time ``t`` (s), ``world`` frame, SI.

    ground_*: Target 1's tracked point (marker, ``marker_height`` above the ground) (3,), heading rad,
    forward speed m/s, yaw rate rad/s, velocity (3,). intruder_*: Target 2 (3,), NaN while absent.
    defender_*: (n, 3) rows in ``Scenario.defender_names`` order, NaN once removed; defender_yaws (n,):
    each body's heading (rad, in ``world``), NaN once removed. odom_from_world (n, 4):
    rows (tx, ty, tz, yaw) with ``p_odom = Rz(yaw) p_world + t`` for each Defender's odom frame as its
    odometry defines it now (see :func:`~target_protection.analysis.runlog.world_to_odom`).
    intercepted_by: the Defender that caught Target 2.
    """

    t: float
    ground_position: FloatArray
    ground_heading: float
    ground_speed: float
    ground_yaw_rate: float
    ground_velocity: FloatArray
    intruder_present: bool
    intruder_position: FloatArray
    intruder_velocity: FloatArray
    defender_positions: FloatArray
    defender_velocities: FloatArray
    defender_yaws: FloatArray
    odom_from_world: FloatArray
    intercepted_by: str | None


class _Defender:
    """One Defender's plant, frame, scanner and bookkeeping."""

    __slots__ = ("active", "frame", "index", "last_command", "last_setpoint", "last_yaw", "name", "scan_offset",
                 "sensor", "vehicle")

    def __init__(self, name: str, index: int, vehicle: Vehicle, frame: OdometryFrame, sensor: RelativeSensor,
                 scan_offset: int) -> None:
        self.name = name
        self.index = index
        self.vehicle = vehicle  # its yaw is the body's heading in world
        self.frame = frame
        self.sensor = sensor
        self.scan_offset = scan_offset
        self.active = True
        self.last_command: Command | None = None
        self.last_setpoint: Setpoint | None = None
        self.last_yaw: float | None = None  # yaw set-point (odom) of the last command; None: none given


SIM_RATE_HZ = round(1.0 / SIM_DT)


def _ticks(seconds: float) -> int:
    """First world step at or after ``seconds``."""
    return max(0, math.ceil(seconds / SIM_DT - 1e-9))


class World:
    """The simulated world of one run (see the module docstring for the tick contract)."""

    def __init__(self, scenario: Scenario, seed: int) -> None:
        scenario.validate()
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ParameterError("seed", f"must be a non-negative integer, got {seed!r}")
        self.scenario = scenario
        self.seed = seed
        self.dt = SIM_DT
        self.tick = 0
        self.t = 0.0
        self.outcome: str | None = None
        self.event_log: list[tuple[float, str]] = []  # every event, in order (yellow-zone entries repeat)
        self._events: dict[str, float] = {}
        self.defender_names: list[str] = list(scenario.defender_names)
        self._drift = scenario.odometry.drifts
        self._r_detec = scenario.defender.mission.r_detec
        self._scan_period = scenario.scan_period_ticks
        self._duration_ticks = _ticks(scenario.duration_s)
        self._attack_tick = _ticks(scenario.intruder.attack_start_s) if scenario.intruder.enabled else None
        self._removals = sorted((_ticks(t), name) for name, t in zip(scenario.loss.names, scenario.loss.times_s,
                                                                   strict=True))

        self.ground = GroundTarget(scenario.target_ground, SIM_DT, stream(seed, Purpose.TARGET_GROUND))
        self._intruder_rng = stream(seed, Purpose.INTRUDER)
        self.intruder: Intruder | None = None
        self._in_yellow = False
        self.intercepted_by: str | None = None

        spoof = scenario.sensors.spoof
        unknown = sorted(set(spoof.defenders) - set(self.defender_names))
        if unknown:
            have = ", ".join(self.defender_names)
            raise ParameterError("sensors.spoof.defenders", f"unknown Defender {unknown[0]!r} (have {have})")
        victims = set(spoof.defenders or self.defender_names)

        layout = stream(seed, Purpose.LAYOUT)
        starts = self._place_defenders(layout)
        offsets = layout.integers(0, self._scan_period, scenario.n_defenders)
        self._defenders: list[_Defender] = []
        for i, (name, (x, y, yaw)) in enumerate(zip(self.defender_names, starts, strict=True)):
            drift_rng = stream(seed, Purpose.ODOMETRY_DRIFT, i)
            frame = OdometryFrame((x, y, 0.0), yaw, scenario.odometry, SIM_DT, drift_rng)
            sensor = RelativeSensor(scenario.sensors, SIM_DT, stream(seed, Purpose.SENSOR_NOISE, i),
                                    stream(seed, Purpose.SENSOR_DEGRADATION, i),
                                    stream(seed, Purpose.SENSOR_SHUFFLE, i),
                                    stream(seed, Purpose.SPOOF, i) if name in victims else None)
            vehicle = Vehicle(scenario.vehicle, SIM_DT, (x, y, 0.0), yaw=yaw)
            self._defenders.append(_Defender(name, i, vehicle, frame, sensor, int(offsets[i])))
        self._by_name = {d.name: d for d in self._defenders}
        self._active: list[_Defender] = list(self._defenders)
        self._pending: dict[int, list[tuple[_Defender, SensorScan]]] = {}
        self._delivered: dict[str, list[SensorScan]] = {}
        self._truth: WorldTruth | None = None
        self._after_tick()

    # ------------------------------------------------------------------------------------ queries

    def active_defenders(self) -> list[str]:
        """Names of the Defenders still in the world."""
        return [d.name for d in self._active]

    def _defender(self, name: str) -> _Defender:
        defender = self._by_name.get(name)
        if defender is None:
            raise KeyError(f"no Defender {name!r} (have {', '.join(self.defender_names)})")
        if not defender.active:
            raise KeyError(f"Defender {name!r} has been removed")
        return defender

    def odometry(self, name: str) -> Odometry:
        """Defender ``name``'s pose and velocity in its own odom frame at :attr:`t` (a
        :class:`~target_protection.io.messages.WireOdometry`: see the module doc)."""
        d = self._defender(name)
        v, f = d.vehicle, d.frame
        yaw = math.remainder(v.yaw + f.yaw, math.tau)  # body heading in odom; in [−π, π], so w ≥ 0
        c, s = math.cos(yaw), math.sin(yaw)
        vx, vy, vz = f.rotate_to_odom(v.vx, v.vy, v.vz)
        return odometry_from_wire(self.t, np.array(f.to_odom(v.x, v.y, v.z)),
                                  (0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw)),
                                  (c * vx + s * vy, c * vy - s * vx, vz))

    def scans(self, name: str) -> list[SensorScan]:
        """Scans delivered to ``name`` at this tick (capture stamps may be earlier with latency)."""
        self._defender(name)
        return self._delivered.get(name, [])

    def events(self) -> dict[str, float | None]:
        """First occurrence (s) of each event of :data:`EVENT_NAMES`, plus ``removed:<name>`` entries."""
        result: dict[str, float | None] = {key: self._events.get(key) for key in EVENT_NAMES}
        result.update({k: v for k, v in self._events.items() if k not in result})
        return result

    def spoof_injected(self) -> dict[str, dict[str, int]]:
        """Fake reports captured so far in each Defender's scans, by kind (``intruder``,
        ``target_ground``); zeros for Defenders that are not victims (see ``sensors.spoof``)."""
        return {d.name: dict(d.sensor.injected) for d in self._defenders}

    @property
    def truth(self) -> WorldTruth:
        """Ground truth at :attr:`t` (built once per tick)."""
        if self._truth is None:
            self._truth = self._build_truth()
        return self._truth

    # ------------------------------------------------------------------------------------ stepping

    def step(self, commands: Mapping[str, Command]) -> None:
        """Advance by dt. ``commands``: this tick's set-points by Defender name, in each one's odom frame.

        Raises KeyError (unknown or removed Defender) or ValueError (non-finite command) before anything moves.
        """
        updates: list[tuple[_Defender, Command, Setpoint]] = []
        for name, command in commands.items():
            d = self._by_name.get(name)
            if d is None or not d.active:
                raise KeyError(f"command for an unknown or removed Defender: {name!r}")
            if command is not d.last_command:
                updates.append((d, command, self._setpoint(name, command)))
        for d, command, setpoint in updates:
            d.last_command, d.last_setpoint, d.last_yaw = command, setpoint, command.yaw
        for d in self._active:
            commanded = d.name in commands
            vehicle = d.vehicle
            in_effect = vehicle.delay(d.last_setpoint if commanded else None)
            if in_effect is not None:
                vehicle.advance(*d.frame.setpoint_to_world(in_effect))
            yaw = vehicle.delay_yaw(d.last_yaw if commanded else None)
            if yaw is not None:
                vehicle.advance_yaw(yaw - d.frame.yaw)  # odom → world heading
            if self._drift:
                d.frame.drift(d.vehicle.x, d.vehicle.y, d.vehicle.z)
        g = self.ground
        tx, ty, tz = g.x, g.y, g.z
        g.step()
        self.tick += 1
        self.t = self.tick / SIM_RATE_HZ  # correctly rounded k/100 (no accumulated or k·0.01 error)
        if self.intruder is not None:
            changed = self.intruder.step(tx, ty, tz)
            if changed is IntruderMode.RETREAT:
                self._event("retreat_start")
            elif changed is IntruderMode.HOLD:
                self._event("retreat_hold")
            elif changed is IntruderMode.ATTACK:
                self._event("retreat_end")
        self._after_tick()

    @staticmethod
    def _setpoint(name: str, command: Command) -> Setpoint:
        values = (*command.position.tolist(), *command.velocity.tolist())
        if len(values) != 6 or not all(math.isfinite(v) for v in values):
            raise ValueError(f"command of {name} must hold finite (3,) position and velocity, got {command!r}")
        if command.yaw is not None and not math.isfinite(command.yaw):
            raise ValueError(f"command of {name} must hold a finite yaw or None, got {command.yaw!r}")
        return values

    def _after_tick(self) -> None:
        """Everything that happens at the new time: removals, appearance, events, outcome, scans."""
        self._truth = None
        tick = self.tick
        while self._removals and self._removals[0][0] <= tick:
            _, name = self._removals.pop(0)
            d = self._by_name[name]
            d.active = False
            self._active.remove(d)
            self._event(f"removed:{name}")
        g = self.ground
        if self.intruder is None and self._attack_tick is not None and tick >= self._attack_tick:
            self.intruder = Intruder(self.scenario.intruder, SIM_DT, self._intruder_rng, (g.x, g.y))
            self._event("attack_start")
        intruder = self.intruder
        if intruder is not None:
            veh = intruder.vehicle
            inside = math.hypot(veh.x - g.x, veh.y - g.y) <= self._r_detec
            if inside and not self._in_yellow:
                self._event("intruder_entered_yellow")
            self._in_yellow = inside
            if self.outcome is None:
                capture = self.scenario.intruder.capture_radius_m
                for d in self._active:
                    v = d.vehicle
                    if math.dist((v.x, v.y, v.z), (veh.x, veh.y, veh.z)) <= capture:
                        self.intercepted_by = d.name
                        self.outcome = NEUTRALIZED
                        self._event("intercept")
                        break
            if self.outcome is None and (math.dist((g.x, g.y, g.z), (veh.x, veh.y, veh.z))
                                         <= self.scenario.intruder.breach_distance_m):
                self.outcome = BREACHED
                self._event("breach")
        if self.outcome is None and tick >= self._duration_ticks:
            self.outcome = TIMEOUT
        self._capture_scans()

    def _event(self, name: str) -> None:
        self.event_log.append((self.t, name))
        self._events.setdefault(name, self.t)

    def _capture_scans(self) -> None:
        tick = self.tick
        delivered: dict[str, list[SensorScan]] = {}
        for d, scan in self._pending.pop(tick, ()):
            if d.active:
                delivered.setdefault(d.name, []).append(scan)
        period = self._scan_period
        scanning = [d for d in self._active if (tick - d.scan_offset) % period == 0]
        if scanning:
            g, intruder = self.ground, self.intruder
            points = [(g.x, g.y, g.z)]
            if intruder is not None:
                v = intruder.vehicle
                points.append((v.x, v.y, v.z))
            first = len(points)
            points += [(d.vehicle.x, d.vehicle.y, d.vehicle.z) for d in self._active]
            world = np.array(points)
            rows = np.arange(len(points))
            for d in scanning:
                own = first + self._active.index(d)
                relative = world[rows != own] - world[own]
                yaw = d.vehicle.yaw
                scan = d.sensor.capture(self.t, relative, math.cos(yaw), math.sin(yaw), intruder is not None)
                delay = d.sensor.delivery_delay_ticks()
                if delay == 0:
                    delivered.setdefault(d.name, []).append(scan)
                else:
                    self._pending.setdefault(tick + delay, []).append((d, scan))
        self._delivered = delivered

    # ------------------------------------------------------------------------------------ set-up, truth

    def _place_defenders(self, rng: np.random.Generator) -> list[tuple[float, float, float]]:
        """(x, y, yaw) of each Defender: uniform in the spawn disc around Target 1 (at the origin),
        at least ``min_separation_m`` from each other and from Target 1, by rejection sampling."""
        layout = self.scenario.layout
        radius, gap = layout.spawn_radius_m, layout.min_separation_m
        placed: list[tuple[float, float, float]] = []
        attempts = 0
        while len(placed) < self.scenario.n_defenders:
            attempts += 1
            if attempts > 100_000:
                raise ParameterError("layout.spawn_radius_m", "could not place the Defenders; enlarge it")
            r = radius * math.sqrt(float(rng.random()))
            bearing = float(rng.uniform(-math.pi, math.pi))
            x, y = r * math.cos(bearing), r * math.sin(bearing)
            if math.hypot(x, y) < gap or any(math.hypot(x - px, y - py) < gap for px, py, _ in placed):
                continue
            placed.append((x, y, float(rng.uniform(-math.pi, math.pi))))
        return placed

    def _build_truth(self) -> WorldTruth:
        g = self.ground
        nan = math.nan
        # Two array constructions in all, the fields are views: the runner reads the truth every tick.
        rows = [(nan,) * 11] * len(self._defenders)
        for d in self._active:
            v, f = d.vehicle, d.frame
            rows[d.index] = (v.x, v.y, v.z, v.vx, v.vy, v.vz, f.tx, f.ty, f.tz, f.yaw, v.yaw)
        defenders = np.array(rows)
        intruder = self.intruder
        c, s = math.cos(g.heading), math.sin(g.heading)
        bodies = [(g.x, g.y, g.z), (g.speed * c, g.speed * s, 0.0)]
        if intruder is not None:
            iv = intruder.vehicle
            bodies += [(iv.x, iv.y, iv.z), (iv.vx, iv.vy, iv.vz)]
        else:
            bodies += [(nan, nan, nan)] * 2
        points = np.array(bodies)
        return WorldTruth(
            t=self.t,
            ground_position=points[0],
            ground_heading=g.heading,
            ground_speed=g.speed,
            ground_yaw_rate=g.yaw_rate,
            ground_velocity=points[1],
            intruder_present=intruder is not None,
            intruder_position=points[2],
            intruder_velocity=points[3],
            defender_positions=defenders[:, 0:3],
            defender_velocities=defenders[:, 3:6],
            defender_yaws=defenders[:, 10],
            odom_from_world=defenders[:, 6:10],
            intercepted_by=self.intercepted_by,
        )
