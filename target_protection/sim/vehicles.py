"""Low-level position-controlled multirotor: the Crazyflie-like plant of the Defenders and Target 2.

The vehicle tracks a set-point (p_des, v_ff) in the ``world`` frame with a second-order loop

    a = ω_n² (p_des − p) + 2 ζ ω_n (v_ff − v),   |a| ≤ a_max,   |v| ≤ v_max   (Euclidean norms),

behind a command delay line (the radio/firmware lag). Integration is semi-implicit Euler at the world
step, which respects the speed limit exactly and is stable for ω_n·dt ≪ 1 (0.04 at the defaults).
The ground is a floor at z = 0. A vehicle that has never received a set-point stays where it is
(on the ground, motors off) unless it is created with one (hovering).

Yaw ψ (rad, about ``world`` z) is a first-order loop behind the same delay line,

    ψ̇ = wrap(ψ_des − ψ) / τ_ψ,   |ψ̇| ≤ ψ̇_max,

discretized exactly for the linear part (the step is wrap(ψ_des − ψ)·(1 − e^(−dt/τ_ψ))) and then
clamped to ψ̇_max·dt, taking the short way round. A vehicle that has never received a yaw set-point
keeps its heading.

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
    yaw_time_constant_s: float = 0.1  # τ_ψ of the first-order yaw loop
    max_yaw_rate: float = 2.0  # rad/s (a Crazyflie's commander-level yaw rate)

    def validate(self) -> None:
        require_positive("natural_frequency", self.natural_frequency)
        require_positive("damping_ratio", self.damping_ratio)
        require_non_negative("command_lag_s", self.command_lag_s)
        if self.command_lag_s > 1.0:
            raise ParameterError("command_lag_s", f"must be <= 1 s, got {self.command_lag_s!r}")
        require_positive("max_speed", self.max_speed)
        require_positive("max_accel", self.max_accel)
        require_positive("yaw_time_constant_s", self.yaw_time_constant_s)
        require_positive("max_yaw_rate", self.max_yaw_rate)


@dataclass(frozen=True)
class IntruderVehicleParams(VehicleParams):
    """Target 2's controller: as the Defenders', but gentler (|a| ≤ 1 m/s²)."""

    max_accel: float = 1.0


def step_is_stable(params: VehicleParams, dt: float) -> bool:
    """Whether :meth:`Vehicle.advance`'s semi-implicit Euler step of the linear loop is stable at ``dt`` s.

    The step maps (x, v) by [[1 − k_p dt², dt (1 − k_d dt)], [−k_p dt, 1 − k_d dt]] (k_p = ω_n², k_d = 2ζω_n):
    determinant 1 − k_d dt and trace 2 − k_p dt² − k_d dt, so its eigenvalues lie inside the unit circle
    exactly when ζ ω_n dt < 1 and ω_n dt < 2(√(ζ² + 1) − ζ) (at 100 Hz and ζ = 0.9: ω_n < 89 rad/s).
    Near that bound the discrete loop's own ω_n and ζ already differ from the continuous ones (by 2 % at
    the default 4 rad/s: 4.075 rad/s, 0.917)."""
    x, zeta = params.natural_frequency * dt, params.damping_ratio
    return zeta * x < 1.0 and x < 2.0 * (math.sqrt(zeta * zeta + 1.0) - zeta)


def lag_ticks(lag_s: float, dt: float) -> int:
    """Whole world steps of a delay of ``lag_s`` seconds (nearest, ≥ 0)."""
    return max(0, round(lag_s / dt))


class Vehicle:
    """One position-controlled multirotor in the ``world`` frame (m, m/s; heading ``yaw`` rad).

    Per step: :meth:`delay` pushes this tick's set-point (or ``None``: hold the last one) into the
    delay line and returns the set-point in effect; the owner converts it to ``world`` if needed and
    calls :meth:`advance`. Yaw likewise: :meth:`delay_yaw`, then :meth:`advance_yaw`.
    """

    __slots__ = ("_amax", "_dt", "_kd", "_kp", "_last_in", "_last_yaw_in", "_line", "_vmax", "_yaw_gain",
                 "_yaw_line", "_yaw_step", "in_effect", "vx", "vy", "vz", "x", "y", "yaw", "yaw_in_effect", "z")

    def __init__(self, params: VehicleParams, dt: float, position: tuple[float, float, float],
                 setpoint: Setpoint | None = None, yaw: float = 0.0) -> None:
        self.x, self.y, self.z = (float(c) for c in position)
        self.vx = self.vy = self.vz = 0.0
        self.yaw = math.remainder(float(yaw), math.tau)
        self._kp = params.natural_frequency**2
        self._kd = 2.0 * params.damping_ratio * params.natural_frequency
        self._amax = params.max_accel
        self._vmax = params.max_speed
        self._yaw_gain = -math.expm1(-dt / params.yaw_time_constant_s)  # exact first-order step fraction
        self._yaw_step = params.max_yaw_rate * dt
        self._dt = dt
        ticks = lag_ticks(params.command_lag_s, dt)
        self._line: deque[Setpoint | None] = deque([None] * ticks)
        self._last_in: Setpoint | None = None
        self.in_effect = setpoint  # tracked until the first command leaves the delay line; None: motors off
        self._yaw_line: deque[float | None] = deque([None] * ticks)
        self._last_yaw_in: float | None = None
        self.yaw_in_effect: float | None = None  # None: no yaw set-point yet, the heading is held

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

    def delay_yaw(self, yaw: float | None) -> float | None:
        """Feed this tick's yaw set-point (rad; ``None``: repeat the last received one) through the
        delay line; returns the one in effect (None before the first leaves the line)."""
        if yaw is not None:
            self._last_yaw_in = yaw
        line = self._yaw_line
        if line:
            line.append(self._last_yaw_in)
            out = line.popleft()
        else:
            out = self._last_yaw_in
        if out is not None:
            self.yaw_in_effect = out
        return self.yaw_in_effect

    def advance_yaw(self, setpoint: float) -> None:
        """One step of the yaw loop toward ``setpoint`` (rad, ``world``), the short way round."""
        step = math.remainder(setpoint - self.yaw, math.tau) * self._yaw_gain
        limit = self._yaw_step
        if step > limit:
            step = limit
        elif step < -limit:
            step = -limit
        self.yaw = math.remainder(self.yaw + step, math.tau)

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
