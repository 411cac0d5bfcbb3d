"""The record of one run at 100 Hz: ground truth plus what every Defender believed.

A :class:`RunLog` is what the metrics and figures read. The headless simulator fills one directly;
a rosbag2 recording (ours, or one taken on real drones) is converted into one, so that both paths
are measured by the same code.

Frames: truth arrays are in the simulator's ``world`` frame; estimates are in each Defender's own
``odom`` frame, and ``odom_from_world[k, i] = (tx, ty, tz, yaw)`` maps world points into Defender i's
odometry frame *as its odometry defines it at sample k*: ``p_odom = Rz(yaw) p_world + t``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from target_protection.core.types import Phase

if TYPE_CHECKING:
    from target_protection.core.brain import DefenderBrain

FloatArray = NDArray[np.float64]
PHASES: tuple[Phase, ...] = tuple(Phase)
PHASE_CODE = {phase: code for code, phase in enumerate(PHASES)}
ABSENT = -1  # phase code of a Defender that is not (or no longer) in the run

# Columns of the estimate arrays (``est_ground``/``est_intruder``), odom frame.
EST_X, EST_Y, EST_Z, EST_HEADING, EST_YAW_RATE, EST_SPEED = range(6)

EstimateRow = tuple[float, float, float, float, float, float]  # the columns above
DefenderSample = tuple[int, EstimateRow | None, EstimateRow | None, tuple[float, float] | None, float]
"""(phase code, Target 1 row, Target 2 row, (d_ahead, d_behind) rad, commanded radius m)."""


def sample_defender(brain: DefenderBrain) -> DefenderSample:
    """What the log keeps of one Defender at one tick (its own ``odom`` frame; None = not initialized):
    the filters' means only — no covariance is materialized — so recording stays cheap. The headless
    runner and the offline bag replay both log through this."""
    rows: list[EstimateRow | None] = []
    for target_filter in (brain.ground, brain.intruder):
        if target_filter.initialized:
            mean = target_filter.mean()
            x, y, z = mean.position.tolist()
            rows.append((x, y, z, mean.heading, mean.yaw_rate, mean.speed))
        else:
            rows.append(None)
    gaps = brain.gap_filter.gaps if brain.gap_filter.initialized else None
    return PHASE_CODE[brain.phase], rows[0], rows[1], gaps, brain.radius


@dataclass
class RunLog:
    """Samples k = 0..K-1 at ``t[k]`` (s) for Defenders i = 0..n-1 named ``defenders[i]``."""

    scenario: str
    seed: int
    defenders: list[str]
    t: FloatArray  # (K,) s
    ground_position: FloatArray  # (K, 3) world, m: Target 1's tracked point
    ground_heading: FloatArray  # (K,) rad
    ground_speed: FloatArray  # (K,) m/s
    ground_yaw_rate: FloatArray  # (K,) rad/s
    intruder_position: FloatArray  # (K, 3) world, m; NaN while Target 2 is absent
    intruder_velocity: FloatArray  # (K, 3) world, m/s; NaN while absent
    defender_position: FloatArray  # (K, n, 3) world, m; NaN once removed
    odom_from_world: FloatArray  # (K, n, 4) (tx, ty, tz, yaw)
    phase: NDArray[np.int8]  # (K, n) PHASE_CODE, ABSENT when removed
    est_ground: FloatArray  # (K, n, 6) EST_* columns, NaN before the filter starts
    est_intruder: FloatArray  # (K, n, 6)
    gaps: FloatArray  # (K, n, 2) estimated (d_ahead, d_behind), rad; NaN without an estimate
    radius: FloatArray  # (K, n) commanded encirclement radius, m; NaN outside encirclement
    # Per Defender i: the capture stamps (s, increasing) of its scans that delivered a Target 1 (Target 2)
    # point, and when each reached the Defender (s, same order; later than its stamp under sensor latency):
    # the measurement schedule of the PCRB (analysis.pcrb).
    ground_fix_stamps: list[FloatArray]
    intruder_fix_stamps: list[FloatArray]
    ground_fix_delivered: list[FloatArray]
    intruder_fix_delivered: list[FloatArray]
    transitions: list[dict[str, Any]] = field(default_factory=list)  # {t, defender, from, to, cause}
    outcome: str | None = None
    events: dict[str, float | None] = field(default_factory=dict)  # attack_start, intercept, ...
    # Target 1 filter consistency at its accepted PHASE1 updates: rows (t, defender index, NEES, NIS).
    consistency: FloatArray = field(default_factory=lambda: np.zeros((0, 4)))
    wall_time_s: float = float("nan")
    counters: dict[str, dict[str, int]] = field(default_factory=dict)  # per Defender: rejected inputs

    @property
    def dt(self) -> float:
        """Sample period, s: the median interval (a bag's lost samples must not stretch it), 0.01 s before two."""
        return float(np.median(np.diff(self.t))) if len(self.t) > 1 else 0.01

    @property
    def n(self) -> int:
        return len(self.defenders)


def allocate(scenario: str, seed: int, defenders: list[str], samples: int, dt: float) -> RunLog:
    """An empty log for up to ``samples`` samples, to be filled in place and then :func:`truncate`d."""
    n = len(defenders)

    def nan(*shape: int) -> FloatArray:
        return np.full(shape, np.nan)

    return RunLog(
        scenario=scenario,
        seed=seed,
        defenders=list(defenders),
        t=np.arange(samples, dtype=np.float64) * dt,
        ground_position=nan(samples, 3),
        ground_heading=nan(samples),
        ground_speed=nan(samples),
        ground_yaw_rate=nan(samples),
        intruder_position=nan(samples, 3),
        intruder_velocity=nan(samples, 3),
        defender_position=nan(samples, n, 3),
        odom_from_world=nan(samples, n, 4),
        phase=np.full((samples, n), ABSENT, dtype=np.int8),
        est_ground=nan(samples, n, 6),
        est_intruder=nan(samples, n, 6),
        gaps=nan(samples, n, 2),
        radius=nan(samples, n),
        ground_fix_stamps=[np.zeros(0) for _ in range(n)],
        intruder_fix_stamps=[np.zeros(0) for _ in range(n)],
        ground_fix_delivered=[np.zeros(0) for _ in range(n)],
        intruder_fix_delivered=[np.zeros(0) for _ in range(n)],
    )


def truncate(log: RunLog, samples: int) -> RunLog:
    """Keep the first ``samples`` samples of every per-sample array."""
    for name in ("t", "ground_position", "ground_heading", "ground_speed", "ground_yaw_rate", "intruder_position",
                 "intruder_velocity", "defender_position", "odom_from_world", "phase", "est_ground", "est_intruder",
                 "gaps", "radius"):
        setattr(log, name, getattr(log, name)[:samples])
    return log


def world_to_odom(transform: FloatArray, points: FloatArray) -> FloatArray:
    """Map world points into odom frames: ``transform`` (..., 4) and ``points`` (..., 3) broadcast."""
    c, s = np.cos(transform[..., 3]), np.sin(transform[..., 3])
    x, y = points[..., 0], points[..., 1]
    return np.stack(
        [c * x - s * y + transform[..., 0], s * x + c * y + transform[..., 1], points[..., 2] + transform[..., 2]],
        axis=-1,
    )
