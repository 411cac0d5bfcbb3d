"""Low-level position-controlled multirotor: the Crazyflie-like plant of the Defenders and Target 2.

The vehicle tracks a set-point (p_des, v_ff) in the ``world`` frame with a second-order loop

    a = ω_n² (p_des − p) + 2 ζ ω_n (v_ff − v),   |a| ≤ a_max,   |v| ≤ v_max   (Euclidean norms),

behind a command delay line (the radio/firmware lag). Integration is semi-implicit Euler at the world
step, which respects the speed limit exactly and is stable for ω_n·dt ≪ 1 (0.04 at the defaults).
The ground is a floor at z = 0. A vehicle that has never received a set-point stays where it is
(on the ground, motors off) unless it is created with one (hovering). Yaw is not modelled: the
body keeps its initial heading.

State is kept in plain floats: at three to a hundred vehicles, per-tick numpy calls would cost more
than the arithmetic.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from target_protection.core.validation import ParameterError, require_non_negative, require_positive

Setpoint = tuple[float, float, float, float, float, float]
"""(x, y, z) m and feed-forward (vx, vy, vz) m/s, in whatever frame the owner uses."""


@dataclass(frozen=True)
class VehicleParams:
    """Closed-loop position controller of one multirotor (SPEC §7). SI units."""

    natural_frequency: float = 4.0  # ω_n, rad/s
    damping_ratio: float = 0.9  # ζ
    command_lag_s: float = 0.02  # delay line; rounded to whole world steps
    max_speed: float = 1.0  # m/s, Euclidean
    max_accel: float = 3.0  # m/s², Euclidean

    def validate(self) -> None:
        require_positive("natural_frequency", self.natural_frequency)
        require_positive("damping_ratio", self.damping_ratio)
        require_non_negative("command_lag_s", self.command_lag_s)
        if self.command_lag_s > 1.0:
            raise ParameterError("command_lag_s", f"must be <= 1 s, got {self.command_lag_s!r}")
        require_positive("max_speed", self.max_speed)
        require_positive("max_accel", self.max_accel)


@dataclass(frozen=True)
class IntruderVehicleParams(VehicleParams):
    """Target 2's controller: as the Defenders', but gentler (|a| ≤ 1 m/s²)."""

    max_accel: float = 1.0


def lag_ticks(lag_s: float, dt: float) -> int:
    """Whole world steps of a delay of ``lag_s`` seconds (nearest, ≥ 0)."""
    return max(0, round(lag_s / dt))


class Vehicle:
    """One position-controlled multirotor in the ``world`` frame (m, m/s).

    Per step: :meth:`delay` pushes this tick's set-point (or ``None``: hold the last one) into the
    delay line and returns the set-point in effect; the owner converts it to ``world`` if needed and
    calls :meth:`advance`.
    """

    __slots__ = ("_amax", "_dt", "_kd", "_kp", "_last_in", "_line", "_vmax", "in_effect", "vx", "vy", "vz", "x", "y",
                 "z")

    def __init__(self, params: VehicleParams, dt: float, position: tuple[float, float, float],
                 setpoint: Setpoint | None = None) -> None:
        self.x, self.y, self.z = (float(c) for c in position)
        self.vx = self.vy = self.vz = 0.0
        self._kp = params.natural_frequency**2
        self._kd = 2.0 * params.damping_ratio * params.natural_frequency
        self._amax = params.max_accel
        self._vmax = params.max_speed
        self._dt = dt
        self._line: deque[Setpoint | None] = deque([None] * lag_ticks(params.command_lag_s, dt))
        self._last_in: Setpoint | None = None
        self.in_effect = setpoint  # tracked until the first command leaves the delay line; None: motors off

    def delay(self, setpoint: Setpoint | None) -> Setpoint | None:
        """Feed this tick's set-point (``None``: repeat the last received one) through the delay line."""
        if setpoint is not None:
            self._last_in = setpoint
        line = self._line
        if line:
            line.append(self._last_in)
            out = line.popleft()
        else:
            out = self._last_in
        if out is not None:
            self.in_effect = out
        return self.in_effect

    def advance(self, px: float, py: float, pz: float, fx: float, fy: float, fz: float) -> None:
        """One step tracking world set-point (px, py, pz) m with feed-forward (fx, fy, fz) m/s."""
        kp, kd, dt = self._kp, self._kd, self._dt
        ax = kp * (px - self.x) + kd * (fx - self.vx)
        ay = kp * (py - self.y) + kd * (fy - self.vy)
        az = kp * (pz - self.z) + kd * (fz - self.vz)
        ax, ay, az = _limit_norm(ax, ay, az, self._amax)
        vx, vy, vz = _limit_norm(self.vx + ax * dt, self.vy + ay * dt, self.vz + az * dt, self._vmax)
        z = self.z + vz * dt
        if z < 0.0:  # the floor: landing stops vertical motion
            z = 0.0
            vz = max(vz, 0.0)
        self.x += vx * dt
        self.y += vy * dt
        self.z = z
        self.vx, self.vy, self.vz = vx, vy, vz


def _limit_norm(x: float, y: float, z: float, limit: float) -> tuple[float, float, float]:
    """The vector scaled down to Euclidean norm ``limit`` if it is longer (plain floats: per-tick path)."""
    n2 = x * x + y * y + z * z
    if n2 <= limit * limit:
        return x, y, z
    scale = limit / math.sqrt(n2)
    return x * scale, y * scale, z * scale
