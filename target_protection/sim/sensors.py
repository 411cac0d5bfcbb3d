"""A Defender's sensors: odometry in its own frame, and the relative scanner.

**Odometry frame.** ``odom`` is gravity-aligned; ``p_odom = Rz(yaw) p_world + t`` with (t, yaw) the
row ``(tx, ty, tz, yaw)`` of ``WorldTruth.odom_from_world``. At start it is the Defender's start
pose (origin at its start position, x along its start yaw). With drift, the frame random-walks the
way visual-inertial odometry does: every step the reported position takes an increment
N(0, σ_p² dt) per axis, and the frame turns by N(0, σ_ψ² dt) *about the vehicle's current position*,
so the reported pose stays continuous while later motion is reported rotated.

**Scanner.** One scan at ``rate_hz`` holds Target 1's tracked point, Target 2 (when it exists and is
within range and field of view) and the other active Defenders (unlabelled, shuffled), each as a
body-frame vector with zero-mean Gaussian noise σ per axis. Body frame = the Defender's heading at
the capture instant (gravity-aligned, x along its current yaw). Degradations, each per measurement:
dropout, outliers (displaced 1–2 m in a uniform random 3D direction), range limit (3D distance) and
horizontal field of view (bearing from the current body x axis), and delivery latency (the stamp
stays the capture time).

**Spoofing** (``sensors.spoof``, scenario ``spoof``): fake reports injected into the scans of chosen
Defenders, after the degradations (a spoofer's emission is neither dropped nor cut by the field of
view), with the sensor's noise: a fake Target 2 for single scans or bursts, and a stream of fake
Target 1 points that teleport to a fresh random place at every report (see :class:`SpoofParams`).

Random streams are separate per purpose (noise; dropout/outliers/latency; shuffling; spoofing), so
switching a degradation on does not change the noise samples, and noise-free and noisy runs share the
truth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from target_protection.core.types import SensorScan
from target_protection.core.validation import (
    ParameterError,
    require_int_at_least,
    require_non_negative,
    require_positive,
    require_range,
)
from target_protection.sim.targets import require_interval

FloatArray = NDArray[np.float64]

_NO_FRIENDLIES = np.zeros((0, 3))
_NO_FRIENDLIES.flags.writeable = False


@dataclass(frozen=True)
class SpoofParams:
    """Fake reports injected into the scans of the ``defenders`` named (empty: every Defender).

    Fake Target 2: from each time ``intruder_starts_s[i]`` (s) on, the victim's next
    ``intruder_scans[i]`` scans report Target 2 at ``intruder_offset_m`` (world x, y, z, m) from
    Target 1's tracked point — a single report or a burst. Inside the yellow zone and shorter than the
    detection persistence (``defender.mission.detect_scans``), it must never move the swarm out of
    Phase 1.
    Fake Target 1 stream: while ``ground_stream_s[0] <= stamp < ground_stream_s[1]`` (s), the first and
    then every ``ground_every``-th scan of the victim reports Target 1 displaced by U(``ground_jump_m``)
    (m) in a fresh uniformly random 3D direction: a ghost teleporting at every report, which Target 1's
    χ² gate must reject (counted as ``gated``). ``ground_every: 1`` replaces every report: after
    ``lost_after_rejections`` gated ones in a row the filter re-initializes on a ghost (by design: a
    lost track restarts on the measurements it gets).
    """

    defenders: tuple[str, ...] = ()
    intruder_starts_s: tuple[float, ...] = ()
    intruder_scans: tuple[int, ...] = ()
    intruder_offset_m: tuple[float, float, float] = (1.5, 0.0, 0.6)
    ground_stream_s: tuple[float, float] | None = None
    ground_every: int = 2
    ground_jump_m: tuple[float, float] = (1.0, 2.0)

    def validate(self) -> None:
        if not isinstance(self.defenders, tuple) or not all(isinstance(n, str) for n in self.defenders):
            raise ParameterError("defenders", f"must be a list of Defender names, got {self.defenders!r}")
        if not isinstance(self.intruder_starts_s, tuple):
            raise ParameterError("intruder_starts_s", f"must be a list of times, got {self.intruder_starts_s!r}")
        for index, start in enumerate(self.intruder_starts_s):
            require_non_negative(f"intruder_starts_s[{index}]", start)
        if not isinstance(self.intruder_scans, tuple) or len(self.intruder_scans) != len(self.intruder_starts_s):
            raise ParameterError("intruder_scans", f"must list one scan count per start "
                                 f"({len(self.intruder_starts_s)}), got {self.intruder_scans!r}")
        for index, scans in enumerate(self.intruder_scans):
            require_int_at_least(f"intruder_scans[{index}]", scans, 1)
        if not isinstance(self.intruder_offset_m, tuple) or len(self.intruder_offset_m) != 3:
            raise ParameterError("intruder_offset_m", f"must be [x, y, z], got {self.intruder_offset_m!r}")
        for index, value in enumerate(self.intruder_offset_m):
            require_range(f"intruder_offset_m[{index}]", value, -1e3, 1e3)
        if self.ground_stream_s is not None:
            require_interval("ground_stream_s", self.ground_stream_s)
        require_int_at_least("ground_every", self.ground_every, 1)
        require_interval("ground_jump_m", self.ground_jump_m)

    @property
    def active(self) -> bool:
        """True if anything is injected."""
        return bool(self.intruder_starts_s) or self.ground_stream_s is not None


@dataclass(frozen=True)
class SensorParams:
    """Relative scanner of every Defender (SPEC §7). Metres, seconds, radians."""

    rate_hz: float = 10.0  # one scan per 1/rate (rounded to whole world steps)
    noise_std: float = 0.02  # m per axis, body frame
    range_m: float | None = None  # 3D range limit; None = unlimited
    horizontal_fov: float | None = None  # rad, full angle about body x; None = all around
    dropout_probability: float = 0.0  # per measurement
    outlier_probability: float = 0.0  # per measurement
    outlier_displacement_m: tuple[float, float] = (1.0, 2.0)  # U(a, b), uniform random direction
    latency_s: float = 0.0  # delivery delay (whole world steps)
    latency_jitter_s: float = 0.0  # + U{0 … jitter} extra steps, per scan (may reorder deliveries)
    spoof: SpoofParams = field(default_factory=SpoofParams)

    def validate(self) -> None:
        require_positive("rate_hz", self.rate_hz)
        require_non_negative("noise_std", self.noise_std)
        if self.range_m is not None:
            require_positive("range_m", self.range_m)
        if self.horizontal_fov is not None:
            require_range("horizontal_fov", self.horizontal_fov, 1e-3, 2.0 * math.pi)
        require_range("dropout_probability", self.dropout_probability, 0.0, 1.0)
        require_range("outlier_probability", self.outlier_probability, 0.0, 1.0)
        require_interval("outlier_displacement_m", self.outlier_displacement_m)
        require_non_negative("latency_s", self.latency_s)
        require_non_negative("latency_jitter_s", self.latency_jitter_s)
        if self.latency_s + self.latency_jitter_s > 5.0:
            raise ParameterError("latency_s", "latency_s + latency_jitter_s must be <= 5 s")
        try:
            self.spoof.validate()
        except ParameterError as error:
            raise ParameterError(f"spoof.{error.key}", error.message) from None


@dataclass(frozen=True)
class OdometryParams:
    """Odometry drift (a random walk of the ``odom`` frame); zero = perfect odometry."""

    drift_position_std: float = 0.0  # m/√s, per axis
    drift_yaw_std: float = 0.0  # rad/√s

    def validate(self) -> None:
        require_non_negative("drift_position_std", self.drift_position_std)
        require_non_negative("drift_yaw_std", self.drift_yaw_std)

    @property
    def drifts(self) -> bool:
        return self.drift_position_std > 0.0 or self.drift_yaw_std > 0.0


class OdometryFrame:
    """The world→odom transform of one Defender: ``p_odom = Rz(yaw) p_world + (tx, ty, tz)``."""

    __slots__ = ("_block", "_c", "_dt", "_index", "_params", "_rng", "_s", "tx", "ty", "tz", "yaw")

    _BLOCK = 1024  # drift increments drawn per Generator call

    def __init__(self, start: tuple[float, float, float], start_yaw: float, params: OdometryParams, dt: float,
                 rng: np.random.Generator) -> None:
        self._params = params
        self._dt = dt
        self._rng = rng
        self.yaw = -start_yaw
        self._c, self._s = math.cos(self.yaw), math.sin(self.yaw)
        self.tx = -(self._c * start[0] - self._s * start[1])
        self.ty = -(self._s * start[0] + self._c * start[1])
        self.tz = -start[2]
        self._block: list[list[float]] = []  # standard normal increments, as floats (cheap to index)
        self._index = 0

    def to_odom(self, x: float, y: float, z: float) -> tuple[float, float, float]:
        """A world point (m) in this odom frame."""
        c, s = self._c, self._s
        return (c * x - s * y + self.tx, s * x + c * y + self.ty, z + self.tz)

    def rotate_to_odom(self, x: float, y: float, z: float) -> tuple[float, float, float]:
        """A world vector (velocity, m/s) in this odom frame."""
        c, s = self._c, self._s
        return (c * x - s * y, s * x + c * y, z)

    def setpoint_to_world(self, sp: tuple[float, float, float, float, float, float]
                          ) -> tuple[float, float, float, float, float, float]:
        """An odom-frame set-point (x, y, z m; vx, vy, vz m/s) in ``world`` with the current transform."""
        c, s = self._c, self._s
        x, y = sp[0] - self.tx, sp[1] - self.ty
        return (c * x + s * y, -s * x + c * y, sp[2] - self.tz, c * sp[3] + s * sp[4], -s * sp[3] + c * sp[4], sp[5])

    def drift(self, x: float, y: float, z: float) -> None:
        """One step of random walk, with the vehicle at world point (x, y, z)."""
        if self._index == len(self._block):
            self._block = self._rng.standard_normal((self._BLOCK, 4)).tolist()
            self._index = 0
        n = self._block[self._index]
        self._index += 1
        root_dt = math.sqrt(self._dt)
        p = self._params
        dpsi = p.drift_yaw_std * root_dt * n[3]
        step = p.drift_position_std * root_dt
        cx, cy, _ = self.to_odom(x, y, z)  # the vehicle's reported position: the pivot of the turn
        cd, sd = math.cos(dpsi), math.sin(dpsi)
        rx, ry = self.tx - cx, self.ty - cy
        self.tx = cd * rx - sd * ry + cx + step * n[0]
        self.ty = sd * rx + cd * ry + cy + step * n[1]
        self.tz += step * n[2]
        self.yaw = math.remainder(self.yaw + dpsi, math.tau)
        self._c, self._s = math.cos(self.yaw), math.sin(self.yaw)


class RelativeSensor:
    """The scanner of one Defender, with its own random streams.

    ``spoof_rng`` makes this Defender a victim of ``params.spoof`` (None: it is not one); :attr:`injected`
    counts the fake reports delivered, by kind (``intruder``, ``target_ground``).
    """

    __slots__ = ("_aux", "_bursts", "_half_fov", "_jitter_ticks", "_noise", "_params", "_range2", "_shuffle",
                 "_spoof", "_stream_scans", "injected", "latency_ticks")

    def __init__(self, params: SensorParams, dt: float, noise_rng: np.random.Generator,
                 aux_rng: np.random.Generator, shuffle_rng: np.random.Generator,
                 spoof_rng: np.random.Generator | None = None) -> None:
        self._params = params
        self._noise = noise_rng
        self._aux = aux_rng
        self._shuffle = shuffle_rng
        self._range2 = math.inf if params.range_m is None else params.range_m**2
        self._half_fov = math.pi if params.horizontal_fov is None else 0.5 * params.horizontal_fov
        self.latency_ticks = round(params.latency_s / dt)
        self._jitter_ticks = round(params.latency_jitter_s / dt)
        self._spoof = spoof_rng if params.spoof.active else None
        # Fake Target 2 bursts still to deliver: [start s, scans left], in start order.
        self._bursts = sorted([start, scans] for start, scans in zip(params.spoof.intruder_starts_s,
                                                                      params.spoof.intruder_scans, strict=True))
        self._stream_scans = 0  # scans captured inside the fake Target 1 stream's window
        self.injected = {"intruder": 0, "target_ground": 0}

    def delivery_delay_ticks(self) -> int:
        """World steps between capture and delivery of the next scan."""
        if self._jitter_ticks == 0:
            return self.latency_ticks
        return self.latency_ticks + int(self._aux.integers(0, self._jitter_ticks + 1))

    def capture(self, stamp: float, relative_world: FloatArray, cos_yaw: float, sin_yaw: float,
                has_intruder: bool) -> SensorScan:
        """Build one scan from true world-frame relative vectors (object − self), m.

        ``relative_world`` rows: Target 1, then Target 2 if ``has_intruder``, then the other active
        Defenders; (cos_yaw, sin_yaw) of the Defender's body yaw in ``world`` at capture.
        """
        p = self._params
        m = len(relative_world)
        body = np.empty((m, 3))
        body[:, 0] = cos_yaw * relative_world[:, 0] + sin_yaw * relative_world[:, 1]
        body[:, 1] = -sin_yaw * relative_world[:, 0] + cos_yaw * relative_world[:, 1]
        body[:, 2] = relative_world[:, 2]
        keep = np.ones(m, dtype=bool)
        if self._range2 < math.inf:
            keep &= np.einsum("ij,ij->i", body, body) <= self._range2
        if self._half_fov < math.pi:
            keep &= np.abs(np.arctan2(body[:, 1], body[:, 0])) <= self._half_fov
        if p.noise_std > 0.0:
            body += self._noise.normal(0.0, p.noise_std, (m, 3))
        if p.dropout_probability > 0.0:
            keep &= self._aux.random(m) >= p.dropout_probability
        if p.outlier_probability > 0.0:
            hit = self._aux.random(m) < p.outlier_probability
            direction = self._aux.standard_normal((m, 3))
            direction /= np.linalg.norm(direction, axis=1, keepdims=True)
            size = self._aux.uniform(*p.outlier_displacement_m, m)
            body[hit] += direction[hit] * size[hit, None]
        first_friend = 2 if has_intruder else 1
        target = body[0] if keep[0] else None
        intruder = body[1] if has_intruder and keep[1] else None
        if self._spoof is not None:
            target, intruder = self._inject(stamp, relative_world[0], cos_yaw, sin_yaw, target, intruder)
        friends = body[first_friend:][keep[first_friend:]]
        if len(friends) > 1:
            friends = friends[self._shuffle.permutation(len(friends))]
        elif len(friends) == 0:
            friends = _NO_FRIENDLIES
        return SensorScan(stamp=stamp, target_ground=target, intruder=intruder, friendlies=friends)

    def _inject(self, stamp: float, ground_world: FloatArray, cos_yaw: float, sin_yaw: float,
                target: FloatArray | None, intruder: FloatArray | None) -> tuple[FloatArray | None, FloatArray | None]:
        """Replace this scan's Target 2 / Target 1 report by a fake where the spoof schedule says so.
        ``ground_world``: true Target 1 − self, world frame, m. Returns (target, intruder), body frame."""
        spoof, rng = self._params.spoof, self._spoof
        assert rng is not None
        due = False
        for burst in self._bursts:
            if burst[0] <= stamp + 1e-9 and burst[1] > 0:
                burst[1] -= 1
                due = True
        if due:
            ox, oy, oz = spoof.intruder_offset_m
            intruder = self._body(ground_world[0] + ox, ground_world[1] + oy, ground_world[2] + oz, cos_yaw, sin_yaw)
            self.injected["intruder"] += 1
        window = spoof.ground_stream_s
        if window is not None and window[0] <= stamp + 1e-9 < window[1]:
            self._stream_scans += 1
            if (self._stream_scans - 1) % spoof.ground_every == 0:
                direction = rng.standard_normal(3)
                jump = direction * (rng.uniform(*spoof.ground_jump_m) / float(np.linalg.norm(direction)))
                target = self._body(ground_world[0] + jump[0], ground_world[1] + jump[1], ground_world[2] + jump[2],
                                    cos_yaw, sin_yaw)
                self.injected["target_ground"] += 1
        return target, intruder

    def _body(self, x: float, y: float, z: float, cos_yaw: float, sin_yaw: float) -> FloatArray:
        """A world-frame relative point (m) as the sensor reports it: body frame, with its noise."""
        point = np.array((cos_yaw * x + sin_yaw * y, -sin_yaw * x + cos_yaw * y, z))
        if self._params.noise_std > 0.0:
            assert self._spoof is not None
            point += self._spoof.normal(0.0, self._params.noise_std, 3)
        return point
