"""Olfati-Saber (2006) flocking, Algorithm 2: an α-lattice with γ-agent navigational feedback (SPEC §5.2).

One Defender flies TRANSITION with this law toward a goal point (Target 2's estimate at the encirclement
height, or Target 1 on the way back). Everything is in the Defender's own ``odom`` frame: relative positions
``R m`` (m), velocities (m/s), accelerations (m/s²).

The control of agent i is Olfati-Saber's Algorithm 2 (eq. 59 with the γ-agent feedback of eq. 24)::

    u_i = c1α Σ_j φ_α(‖q_j − q_i‖_σ) n_ij + c2α Σ_j a_ij (p_j − p_i) − c1γ σ₁(q_i − q_r) − c2γ (p_i − p_r)

with the σ-norm ‖z‖_σ = (√(1 + ε‖z‖²) − 1)/ε, n_ij = σ_ε(q_j − q_i) = (q_j − q_i)/√(1 + ε‖q_j − q_i‖²),
the bump function ρ_h, the action function φ_α(z) = ρ_h(z/r_α) φ(z − d_α),
φ(z) = ½[(a + b) σ₁(z + c) + (a − b)], c = |a − b|/√(4ab), adjacency a_ij = ρ_h(‖q_j − q_i‖_σ / r_α),
r_α = ‖r‖_σ, d_α = ‖d‖_σ, and σ₁(z) = z/√(1 + ‖z‖²) (scalar in φ, vector in the γ term).
The gradient term is −c1α ∇_{q_i} Σ_j ψ_α(‖q_j − q_i‖_σ) with ψ_α(z) = ∫_{d_α}^z φ_α(s) ds.

Decisions (ours, beyond the paper):

* **Planar lattice.** The α-terms (gradient and velocity consensus) act on the horizontal components only;
  the vertical axis is driven by the γ feedback alone. The flock flies at the goal's altitude: a 3-D lattice
  around the goal point would push some Defenders below it, toward the floor. Horizontal separation bounds
  the 3-D separation from below, so the 0.5 m guarantee is kept.
* **Neighbour velocities without labels or communication.** The consensus term needs p_j. Between
  consecutive scans the seen points are associated label-free: each track is predicted to the new stamp
  (with its velocity estimate, minus the Defender's own displacement integrated from the odometry velocities
  given to :meth:`Flocking.command`), then pairs are taken greedily by increasing distance inside a gate
  (``association_gate``, m; neighbours are ≥ 0.5 m apart, predictions move < 0.1 m per scan). A matched
  neighbour gets a velocity estimate in ``odom`` (the raw difference on its first match, then an exponential
  smoothing of the raw differences with weight ``velocity_gain``: σ ≈ 0.09 m/s per axis at σ = 0.02 m,
  10 Hz). An unmatched one is assumed to move with the Defender: no consensus term, relative position held.
  Only the points of the latest scan are neighbours; one no longer seen is dropped at once. Without the
  consensus the lattice modes are damped by c2γ alone, which the vehicle's lag erodes as the lattice
  stiffens; with it the damping of every mode grows with its stiffness.
* **Between scans** (10 Hz scans, 100 Hz commands) a tracked neighbour's relative position is propagated
  with its velocity and the Defender's own displacement, so that the lattice does not act on data up to
  0.1 s old (at the lattice's stiffness that staleness pumps energy into the flock).
* **Velocity set-point.** The brain sends a waypoint p + v dt with the velocity feed-forward v to a position
  loop that tracks velocity with a lag (≈ 1/(2ζω_n) = 0.14 s for the default vehicle). Re-integrating u over
  one control period from the *measured* velocity would realize only dt/0.14 ≈ 7 % of u. So the set-point
  integrates u from the previous set-point (Olfati-Saber's double integrator), seeded from the measured
  velocity at the first command after :meth:`Flocking.reset`, kept within ``max_velocity_lead`` of the
  measured velocity (anti-windup when the vehicle cannot follow) and saturated at ``max_speed``; the command
  adds the acceleration feed-forward ``response_time·u``, which cancels the loop's first-order lag (a
  mismatched value degrades gracefully: see the tests).
* **Goal on the circle, spread around it** (:meth:`Flocking.rim_goal`). The γ-agent is not Target 2's centre
  but a point of the r_min circle around it, turned from the Defender's own bearing toward the middle of
  the free arc between its seen neighbours. With the goal on the own bearing, Defenders arriving from one
  side stall: the α-repulsion of the first one on the circle balances the pull of the others toward
  their points just behind it (1.2 m from Target 2 for 5–9 s in the ``paper`` scenario).
* **Large swarms** (``rim_rank``, the ``swarm-N`` scenarios). A swarm of n arrives from one side: seen from
  Target 2, a ring of 30 around Target 1 spans ~40°. The free-arc turn moves only its two ends (every inner
  Defender has close neighbours on both sides), and once Phase 2 begins the phase law's 1/d terms spread a
  crowd like a diffusion with coefficient k_φ, in a time ∝ n²/κ (minutes at n = 30), so the Defenders
  entered Phase 2 packed on one side and collided there (measured: 43–134 collision events per run at
  n = 30). With ``rim_rank`` each Defender takes the slot of its rank among all seen bearings
  (:meth:`Flocking._rank_turn`, order kept, the whole circle used) and stays on a holding circle outside
  the arrival radius until it is at its slot: the same runs had 0–2 events and a Phase-2 formation error
  of ~1° instead of 11–27°. The slots turn with the encirclement's nominal rate so that late arrivals meet
  the Defenders already there. :meth:`Flocking.separation` gives the encirclement a push away from
  neighbours closer than a distance (a safety margin under the angle-only phase law), and
  :meth:`Flocking.join_floor` a radius a newcomer keeps above a Defender already on the circle beneath it
  (``encirclement.join_clearance``): the rank slots and the ring drift apart while the ring fills (its
  members spread over the free circle), so newcomers entered Phase 2 a median 0.34 m of arc from a ring
  member (a quarter of them within 0.18 m), descended next to it at the approach speed and squeezed it
  against its neighbour (swarm-100, tuning seeds 1000–1001: pairs down to 0.25 m in Phase 2; evaluation
  seeds 0–19: 3 collision events).
  With ``rim_gap`` (:func:`_gap_slot`) a newcomer's rank slot is moved into the free gap of the ring (the
  Defenders already within the arrival radius) that the slot falls in, the newcomers of one gap spread
  evenly inside it: it no longer comes down a fraction of a gap from a ring member. (The remaining Phase-2
  squeezes were the phase law's: see ``encirclement.closing_time``.)
* **Association cost.** Beyond a few neighbours the scan-to-scan matching sweeps points sorted by x
  instead of building the k × k distance matrix (O(k log k): 100 Defenders 51 µs per scan instead of 300).

**Tuning.** At sub-metre spacings the σ-norm is ≈ ‖z‖²/2, so φ works in its linear range and the pair force
is ≈ c1α (a+b)/2 ρ_h (‖z‖² − d²)/2 ‖z‖: bounded, strongest near d/√3. The pull toward the goal (up to c1γ)
compresses the lattice; the repulsion must carry that load above 0.5 m. Spacing d = 0.95 m, c1α = 5 (repulsion
peak 3.77 m/s² at 0.54 m; one full pull c1γ = 2.5 m/s² is balanced at 0.74 m), c2α = 1.5, a = b = 5, h = 0.2,
ε = 0.1, c2γ = 1.5 keep 3- and 10-Defender flocks that all fly to one goal ≥ 0.6 m apart from 0.6 m starts
with σ = 0.02 m noise (c1γ = 2 with d = 0.85 m, c1α = 4: 0.49 m). The pull sets the speed: c1γ/c2γ
= 1.7 m/s exceeds max_speed, so the cruise is at full speed (c1γ = 1 cruised at 0.67 m/s and made Phase 2
entry 7 s after detection). The three settle into an equilateral triangle of side 0.879 m (or, after a
head-on approach, a line at the lattice spacing).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from target_protection.core.params import FlockingParams
from target_protection.core.types import Counters, Vector

MAX_SCAN_GAP_S = 0.5  # s: scans further apart than this are not associated (velocities restart)
SCALAR_MAX_NEIGHBOURS = 40  # up to this many neighbours the per-tick α-terms run on plain floats (faster)
_MATRIX_MAX_PAIRS = 400  # association: up to this many (new, old) pairs the full distance matrix is cheaper


class FlockingCommand(NamedTuple):
    """Output of one flocking step, in ``odom``."""

    velocity: Vector  # (3,) commanded velocity, m/s (saturated at max_speed)
    acceleration: Vector  # (3,) the Olfati-Saber control u_i, m/s²


def sigma_norm(z: Vector, epsilon: float) -> Vector:
    """σ-norm ‖z‖_σ = (√(1 + ε‖z‖²) − 1)/ε of each row of ``z`` (..., m); ε in 1/m, result in m."""
    squared = np.sum(np.asarray(z, dtype=float) ** 2, axis=-1)
    return np.asarray((np.sqrt(1.0 + epsilon * squared) - 1.0) / epsilon, dtype=float)


def sigma_gradient(z: Vector, epsilon: float) -> Vector:
    """σ_ε(z) = z/√(1 + ε‖z‖²), the gradient of the σ-norm, row-wise (dimensionless)."""
    z = np.asarray(z, dtype=float)
    squared = np.sum(z**2, axis=-1, keepdims=True)
    return np.asarray(z / np.sqrt(1.0 + epsilon * squared), dtype=float)


def bump(z: Vector, h: float) -> Vector:
    """Bump function ρ_h: 1 on [0, h), ½[1 + cos(π (z − h)/(1 − h))] on [h, 1], 0 beyond 1."""
    z = np.asarray(z, dtype=float)
    ramp = 0.5 * (1.0 + np.cos(math.pi * (z - h) / (1.0 - h)))
    return np.asarray(np.where(z < h, 1.0, np.where(z <= 1.0, ramp, 0.0)), dtype=float)


def action(z: Vector, a: float, b: float) -> Vector:
    """Uneven sigmoid φ(z) = ½[(a + b) σ₁(z + c) + (a − b)], c = |a − b|/√(4ab), so that φ(0) = 0."""
    c = abs(a - b) / math.sqrt(4.0 * a * b)
    w = np.asarray(z, dtype=float) + c
    return np.asarray(0.5 * ((a + b) * w / np.sqrt(1.0 + w * w) + (a - b)), dtype=float)


class Lattice(NamedTuple):
    """Constants of the α-lattice derived once from :class:`FlockingParams` (σ-norm values in m)."""

    epsilon: float
    h: float
    a: float
    b: float
    c: float
    r_alpha: float  # ‖r‖_σ
    d_alpha: float  # ‖d‖_σ
    range_squared: float  # r², m²: beyond this a neighbour contributes nothing
    c1: float  # c1α, 1/s²
    c2: float  # c2α, 1/s

    @classmethod
    def from_params(cls, params: FlockingParams) -> Lattice:
        epsilon = params.sigma_epsilon
        interaction = params.interaction_ratio * params.spacing
        return cls(
            epsilon=epsilon,
            h=params.bump_h,
            a=params.action_a,
            b=params.action_b,
            c=abs(params.action_a - params.action_b) / math.sqrt(4.0 * params.action_a * params.action_b),
            r_alpha=(math.sqrt(1.0 + epsilon * interaction**2) - 1.0) / epsilon,
            d_alpha=(math.sqrt(1.0 + epsilon * params.spacing**2) - 1.0) / epsilon,
            range_squared=interaction**2,
            c1=params.c1_alpha,
            c2=params.c2_alpha,
        )

    def phi_alpha(self, z: Vector) -> Vector:
        """Action function φ_α(z) = ρ_h(z/r_α) φ(z − d_α) of σ-norm distances ``z`` (m); > 0 attracts."""
        z = np.asarray(z, dtype=float)
        return np.asarray(bump(z / self.r_alpha, self.h) * action(z - self.d_alpha, self.a, self.b), dtype=float)

    def adjacency(self, rel: Vector) -> Vector:
        """a_ij = ρ_h(‖q_j − q_i‖_σ / r_α) of relative positions ``rel`` (k, m), m."""
        return bump(sigma_norm(rel, self.epsilon) / self.r_alpha, self.h)

    def alpha_terms(self, rel: Vector, rel_velocity: Vector) -> Vector:
        """α-part of u_i, vectorized over neighbours: c1α Σ φ_α(‖q_j − q_i‖_σ) n_ij + c2α Σ a_ij (p_j − p_i).

        rel: (k, m) q_j − q_i, m. rel_velocity: (k, m) p_j − p_i, m/s (a zero row adds no consensus).
        Returns (m,), m/s².
        """
        rel = np.asarray(rel, dtype=float)
        squared = np.sum(rel * rel, axis=1)
        root = np.sqrt(1.0 + self.epsilon * squared)
        distance = (root - 1.0) / self.epsilon
        weight = bump(distance / self.r_alpha, self.h)
        gradient = weight * action(distance - self.d_alpha, self.a, self.b) / root
        return np.asarray(self.c1 * (gradient @ rel) + self.c2 * (weight @ np.asarray(rel_velocity, float)), float)


class Flocking:
    """Olfati-Saber flocking of one Defender toward a moving goal, from its own scans and odometry.

    Call :meth:`reset` on entering TRANSITION, :meth:`observe` at every sensor scan and :meth:`command` at
    every control tick (within a tick, observe first). Keyword arguments are the tracker and set-point
    settings described in the module docstring. ``counters`` counts refused inputs: ``non_finite`` (scan
    rows) and ``out_of_order`` (a scan not newer than the previous one).
    """

    def __init__(self, params: FlockingParams) -> None:
        params.validate()
        self.params = params
        self.lattice = Lattice.from_params(params)
        self._gate = params.association_gate
        self._velocity_gain = params.velocity_gain
        self._max_lead = params.max_velocity_lead
        self._response_time = params.response_time
        self.counters = Counters()
        self._stamp = -math.inf
        # Neighbours of the latest scan: horizontal relative positions at its stamp (k, 2), m; their
        # velocities in odom (k, 2), m/s; whether the velocity is known (k,). ``_rows`` mirrors them as floats
        # (empty when there are more than SCALAR_MAX_NEIGHBOURS); ``_near_rows`` holds those the α-terms can
        # reach before the next scan as floats for the scalar path, and, beyond that many, ``_near`` as arrays.
        self._positions = np.zeros((0, 2))
        self._velocities = np.zeros((0, 2))
        self._known = np.zeros(0, dtype=bool)
        self._rows: list[tuple[float, float, float, float, bool]] = []
        self._near: tuple[Vector, Vector, NDArray[np.bool_]] = (self._positions, self._velocities, self._known)
        self._near_rows: list[tuple[float, float, float, float, bool]] = []
        self._near_scalar = True  # the α-terms run on ``_near_rows`` (``_near`` is then not kept up to date)
        self._near_reach2 = (math.sqrt(self.lattice.range_squared) + 2.0 * params.max_speed * MAX_SCAN_GAP_S) ** 2
        self._push: tuple[float, float, float] | None = None  # (distance, push x, push y) of the latest scan
        self._floor: tuple[float, float] | None = None  # (clearance, floor radius) of the latest scan
        self.reset()

    def reset(self) -> None:
        """Start a new flight: forget the velocity set-point and the neighbours' velocities.

        The latest scan's neighbours are kept as untracked points (their positions are current).
        """
        self._velocities = np.zeros_like(self._positions)
        self._known = np.zeros(self._positions.shape[0], dtype=bool)
        self._index_rows()
        # Own horizontal displacement (m) and time (s) accumulated by command() since the latest scan.
        self._shift_x = 0.0
        self._shift_y = 0.0
        self._elapsed = 0.0
        self._reference: tuple[float, float, float] | None = None
        self._rank_bearing: float | None = None  # rad in odom: the swarm's bearing from the goal, latched
        self._rank: tuple[float, float, float] | None = None  # (scan stamp s, own slot rad, its span rad)
        self._rank_radius = math.nan  # m: the radius of the latest rim_goal

    @property
    def neighbour_count(self) -> int:
        """Neighbours of the latest scan."""
        return int(self._positions.shape[0])

    def neighbour_velocities(self) -> Vector:
        """(k, 2) estimated horizontal velocities (``odom``, m/s) of the latest scan's neighbours, in the
        scan's order; NaN rows where unknown."""
        out = self._velocities.copy()
        out[~self._known] = np.nan
        return out

    def observe(self, stamp: float, neighbours_rel: Vector) -> None:
        """Take one scan's relative positions of the seen Defenders.

        stamp: capture time, s. neighbours_rel: (k, 3) q_j − q_i in the ``odom`` orientation (R m), m,
        unlabelled. Non-finite rows are dropped and counted; a scan not newer than the previous is refused.
        """
        if not stamp > self._stamp:
            self.counters.add("out_of_order")
            return
        points = np.asarray(neighbours_rel, dtype=float).reshape(-1, 3)
        if not np.isfinite(points).all():
            finite = np.isfinite(points).all(axis=1)
            self.counters.add("non_finite", int(np.count_nonzero(~finite)))
            points = points[finite]
        measured = np.ascontiguousarray(points[:, :2])
        interval = stamp - self._stamp
        velocities = np.zeros_like(measured)
        known = np.zeros(measured.shape[0], dtype=bool)
        # Associate only with a recent scan, and only if command() integrated our motion over most of the gap.
        if self._positions.shape[0] and measured.shape[0] and interval <= MAX_SCAN_GAP_S \
                and self._elapsed >= 0.5 * interval:
            shift = np.array([self._shift_x, self._shift_y]) * (interval / self._elapsed)
            carried = np.where(self._known[:, None], self._velocities * interval, shift)
            predicted = self._positions + carried - shift
            new, old = _greedy_pairs(measured, predicted, self._gate)
            raw = (measured[new] - self._positions[old] + shift) / interval
            previous = self._velocities[old]
            velocities[new] = np.where(self._known[old, None], previous + self._velocity_gain * (raw - previous), raw)
            known[new] = True
        self._stamp = stamp
        self._push = None
        self._floor = None
        self._positions = measured
        self._velocities = velocities
        self._known = known
        self._index_rows()
        self._shift_x = self._shift_y = 0.0
        self._elapsed = 0.0

    def separation(self, distance: float) -> tuple[float, float]:
        """Push (x, y), m in ``odom``, away from the latest scan's neighbours closer than ``distance`` (m,
        horizontal): Σ (distance − ρ_j) (−q_j/ρ_j) over those at ρ_j = ‖q_j‖ < distance; (0, 0) for
        ``distance`` ≤ 0. Computed once per scan: between scans the offsets are the scan's."""
        if distance <= 0.0 or not self._positions.shape[0]:
            return 0.0, 0.0
        cached = self._push
        if cached is not None and cached[0] == distance:
            return cached[1], cached[2]
        q = self._positions
        rho = np.sqrt(np.einsum("ij,ij->i", q, q))
        close = (rho < distance) & (rho > 1e-9)
        if close.any():
            weight = (distance - rho[close]) / rho[close]
            x, y = (-(weight @ q[close])).tolist()
        else:
            x = y = 0.0
        self._push = (distance, x, y)
        return x, y

    def join_floor(self, own_xy: Vector, centre_xy: Vector, clearance: float) -> float:
        """Smallest distance (m) from ``centre_xy`` at which this Defender, moving along its own radial, stays
        ``clearance`` (m, horizontal) from every latest-scan neighbour that is nearer the centre by more than
        clearance/2; 0 if none constrains it, or for ``clearance`` ≤ 0.

        own_xy, centre_xy: (2,) m in ``odom``. A neighbour j at radial coordinate a_j = ê·c_j (ê the own radial
        unit vector, c_j its offset from the centre) and tangential offset τ_j = |ê × q_j| < clearance sets
        the floor a_j + √(clearance² − τ_j²): the own radial leaves the disc of radius ``clearance`` around
        it there. A newcomer thus waits above an occupied spot of the circle until the phase law has moved it
        (or its neighbour) aside, instead of descending into the ring next to it. Neighbours at about the
        own radius (ring-mates) are left to the phase law. Computed once per scan, at the centre of the
        first call after it.
        """
        if clearance <= 0.0 or not self._positions.shape[0]:
            return 0.0
        cached = self._floor
        if cached is not None and cached[0] == clearance:
            return cached[1]
        ox, oy = float(own_xy[0]) - float(centre_xy[0]), float(own_xy[1]) - float(centre_xy[1])
        own = math.hypot(ox, oy)
        floor = 0.0
        if own > 1e-9:
            ex, ey = ox / own, oy / own
            # Columns: the radial offset a_j − ρ and the signed tangential offset, in one product.
            along, across = (self._positions @ np.array([[ex, -ey], [ey, ex]])).T
            room = clearance * clearance - across * across  # > 0 where τ_j < clearance
            below = (along < -0.5 * clearance) & (room > 0.0)
            if below.any():
                floor = own + float(np.max(along[below] + np.sqrt(room[below])))
        self._floor = (clearance, floor)
        return floor

    def rim_goal(self, own_xy: Vector, centre_xy: Vector, radius: float) -> tuple[float, float]:
        """The γ-agent's goal on the circle of ``radius`` (m) around ``centre_xy``, away from seen neighbours.

        own_xy, centre_xy: (2,) m in ``odom``. Returns the goal (x, y), m.

        Its bearing from the centre is the own bearing φ_i turned by (a⁺ − a⁻)/2, where a⁺ and a⁻ are the
        angles around the centre, in (0, 2π), from φ_i to the nearest neighbour counter-clockwise and clockwise:
        the middle of the free arc this Defender is in (the opposite side of a single neighbour; the own
        bearing without one). Each Defender thereby heads for the middle between its two neighbours, the
        cyclic averaging whose fixed point is equal spacing, and the pull gets a tangential part that slides it
        around a Defender already on the circle instead of stalling against that Defender's α-repulsion (an
        equilibrium of pull and repulsion, Olfati-Saber's local minimum). The turn is limited to
        max(rim_max_turn, arccos(r/ρ)) at distance ρ from the centre: within arccos(r/ρ) the straight line
        to the goal stays outside the circle, so far away the Defenders fan out toward its two sides, and
        close by the goal stays ahead along the circle instead of across it (through Target 2).
        ``rim_max_turn`` = 0 disables the turn. Neighbours are the latest scan's, propagated to now like the
        α-terms. A Defender on the centre gets the centre.
        """
        cx, cy = float(centre_xy[0]), float(centre_xy[1])
        dx, dy = float(own_xy[0]) - cx, float(own_xy[1]) - cy
        self._rank_radius = radius
        squared = dx * dx + dy * dy
        if squared < 1e-12:
            return cx, cy
        own_bearing = math.atan2(dy, dx)
        bearing = own_bearing
        floor = self.params.rim_max_turn
        goal_radius = radius
        if floor > 0.0:
            turn = None
            if self.params.rim_rank:
                slot = self._rank_turn(dx, dy, own_bearing)
                if slot is not None:
                    turn, width = slot
                    # Off its slot, the goal lies on a holding circle whose chords to goals up to rim_max_turn
                    # ahead stay a lattice spacing outside the arrival radius (Phase 2 would begin wherever the
                    # Defender first came within it); it closes in as it reaches its slot.
                    hold = (self.params.arrival_factor * radius + self.params.spacing) / math.cos(0.5 * floor)
                    goal_radius = radius + (hold - radius) * min(1.0, abs(turn) / width)
            else:
                turn = self._arc_turn(dx, dy, own_bearing)
            if turn is not None:
                distance = math.sqrt(squared)
                limit = max(floor, math.acos(goal_radius / distance)) if distance > goal_radius else floor
                bearing += max(-limit, min(limit, turn))
        return cx + goal_radius * math.cos(bearing), cy + goal_radius * math.sin(bearing)

    def _arc_turn(self, dx: float, dy: float, own_bearing: float) -> float | None:
        """(a⁺ − a⁻)/2, rad: the turn to the middle of the free arc (see :meth:`rim_goal`); None alone."""
        ahead = behind = math.inf
        for qx, qy in self._offsets_now():
            nx, ny = dx + qx, dy + qy
            if nx * nx + ny * ny < 1e-12:
                continue  # a neighbour on the centre has no bearing
            angle = (math.atan2(ny, nx) - own_bearing) % math.tau
            ahead = min(ahead, angle)
            behind = min(behind, math.tau - angle)
        return None if ahead == math.inf else 0.5 * (ahead - behind)

    def _rank_turn(self, dx: float, dy: float, own_bearing: float) -> tuple[float, float] | None:
        """The turn, rad, to this Defender's slot when the m seen Defenders (itself included) are spread
        evenly around the centre in the order of their bearings (``rim_rank``); None alone.

        Bearings are measured from β, the bearing of the swarm's centroid from the centre, latched at the
        first call after :meth:`reset` (the start of the flight) and then turned by :meth:`command` at
        ``rim_rank_turn_gain``·‖goal velocity‖/radius: the rate at which the Defenders that already
        encircle the goal turn (ω_d), so that the slots stay where they are. Rank k (0 … m − 1, counter-clockwise
        from β − π) goes to β − π + (k + ½) 2π/m: the middle of the swarm to the side it comes from, its
        two ends around to the far side, the order (and so every neighbour relation) kept, so the
        Defenders fan out over the whole circle without crossing paths. The local free-arc rule only
        moves the ends of a swarm that approaches from one side (each inner Defender sees its neighbours
        close on both sides), which spreads m Defenders in a time that grows like m²; this spreads all at
        once. Every Defender sees the same points (within noise), so the ranks agree. The rank is taken once
        per scan (bearings change little in 0.1 s), so a tick costs O(1) after the first.
        """
        if self._rank is None or self._rank[0] != self._stamp:
            offsets = self._offset_array_now()
            count = offsets.shape[0]
            if count == 0:
                return None
            if self._rank_bearing is None:
                # The centroid of the m Defenders relative to the centre (the own offset from it is (dx, dy)).
                mx = dx + float(offsets[:, 0].sum()) / (count + 1)
                my = dy + float(offsets[:, 1].sum()) / (count + 1)
                self._rank_bearing = math.atan2(my, mx) if mx * mx + my * my > 1e-12 else own_bearing
            own = (own_bearing - self._rank_bearing + math.pi) % math.tau  # in [0, 2π), counted from β − π
            cx, cy = offsets[:, 0] + dx, offsets[:, 1] + dy
            others = (np.arctan2(cy, cx) - self._rank_bearing + math.pi) % math.tau
            rank = int(np.count_nonzero(others < own))
            width = math.tau / (count + 1)
            slot, span = (rank + 0.5) * width, width
            if self.params.rim_gap:
                ring = cx * cx + cy * cy < (self.params.arrival_factor * self._rank_radius) ** 2
                if ring.any():
                    slot, span = _gap_slot(others, ring, rank, width)
            self._rank = (self._stamp, slot, span)
        assert self._rank_bearing is not None
        _, slot, span = self._rank
        own = (own_bearing - self._rank_bearing + math.pi) % math.tau
        return (slot - own + math.pi) % math.tau - math.pi, span

    def _offset_array_now(self) -> Vector:
        """(k, 2) horizontal relative positions (m, ``odom``) of the latest scan's neighbours, propagated to now."""
        shift = np.array([self._shift_x, self._shift_y])
        moved = self._positions + self._velocities * self._elapsed - shift
        return np.where(self._known[:, None], moved, self._positions)

    def _offsets_now(self) -> list[tuple[float, float]]:
        """Horizontal relative positions (m, ``odom``) of the latest scan's neighbours, propagated to now."""
        elapsed, sx, sy = self._elapsed, self._shift_x, self._shift_y
        if self._rows or not self._positions.shape[0]:
            return [(px + nvx * elapsed - sx, py + nvy * elapsed - sy) if known else (px, py)
                    for px, py, nvx, nvy, known in self._rows]
        known = self._known[:, None]
        rel = np.where(known, self._positions + self._velocities * elapsed - np.array([sx, sy]), self._positions)
        return [(float(x), float(y)) for x, y in rel]

    def command(self, dt: float, own_velocity: Vector, goal_rel: Vector, goal_velocity: Vector) -> FlockingCommand:
        """One control step: Olfati-Saber's u_i and the velocity set-point that integrates it over ``dt``.

        dt: control period, s. own_velocity: (3,) measured velocity in ``odom``, m/s. goal_rel: (3,) goal
        point minus own position in ``odom``, m. goal_velocity: (3,) goal velocity in ``odom``, m/s.
        """
        p = self.params
        vx, vy, vz = float(own_velocity[0]), float(own_velocity[1]), float(own_velocity[2])
        ax, ay = self._alpha_scalar(vx, vy) if self._near_scalar else self._alpha_vector(vx, vy)
        # γ-agent feedback, q_i − q_r = −goal_rel.
        ex, ey, ez = -float(goal_rel[0]), -float(goal_rel[1]), -float(goal_rel[2])
        pull = p.c1_gamma / math.sqrt(1.0 + ex * ex + ey * ey + ez * ez)
        ux = ax - pull * ex - p.c2_gamma * (vx - float(goal_velocity[0]))
        uy = ay - pull * ey - p.c2_gamma * (vy - float(goal_velocity[1]))
        uz = -pull * ez - p.c2_gamma * (vz - float(goal_velocity[2]))

        rx, ry, rz = self._reference if self._reference is not None else (vx, vy, vz)
        rx, ry, rz = _leash(rx + ux * dt, ry + uy * dt, rz + uz * dt, vx, vy, vz, self._max_lead)
        rx, ry, rz = _saturate(rx, ry, rz, p.max_speed)
        self._reference = (rx, ry, rz)
        T = self._response_time
        cx, cy, cz = _saturate(rx + T * ux, ry + T * uy, rz + T * uz, p.max_speed)

        self._shift_x += vx * dt
        self._shift_y += vy * dt
        self._elapsed += dt
        if self._rank_bearing is not None:
            speed = math.hypot(float(goal_velocity[0]), float(goal_velocity[1]))
            self._rank_bearing += p.rim_rank_turn_gain * speed / self._rank_radius * dt
        return FlockingCommand(np.array([cx, cy, cz]), np.array([ux, uy, uz]))

    def _index_rows(self) -> None:
        """Float rows of the latest scan's neighbours, and the subset within the α-range plus the distance two
        Defenders at full speed close in MAX_SCAN_GAP_S: only those can enter the range before the next scan
        (scans further apart are not associated), so the per-tick α-terms need look at no other and cost
        O(neighbours nearby), not O(n)."""
        q = self._positions
        if q.shape[0] <= SCALAR_MAX_NEIGHBOURS:  # few: the near ones are picked from the float rows
            self._rows = _float_rows(q, self._velocities, self._known)
            reach2 = self._near_reach2
            self._near_rows = [row for row in self._rows if row[0] * row[0] + row[1] * row[1] < reach2]
            self._near_scalar = True
            return
        self._rows = []
        near = np.einsum("ij,ij->i", q, q) < self._near_reach2
        self._near = (q[near], self._velocities[near], self._known[near])
        self._near_scalar = int(np.count_nonzero(near)) <= SCALAR_MAX_NEIGHBOURS
        self._near_rows = _float_rows(*self._near) if self._near_scalar else []

    def _alpha_scalar(self, vx: float, vy: float) -> tuple[float, float]:
        """α-terms on plain floats (few neighbours), positions propagated to now; m/s²."""
        lat = self.lattice
        elapsed, sx, sy = self._elapsed, self._shift_x, self._shift_y
        gx = gy = cx = cy = 0.0
        for px, py, nvx, nvy, known in self._near_rows:
            if known:
                qx, qy = px + nvx * elapsed - sx, py + nvy * elapsed - sy
            else:
                qx, qy = px, py
            squared = qx * qx + qy * qy
            if squared >= lat.range_squared:
                continue
            root = math.sqrt(1.0 + lat.epsilon * squared)
            z = (root - 1.0) / lat.epsilon
            ratio = z / lat.r_alpha
            weight = 1.0 if ratio < lat.h else 0.5 * (1.0 + math.cos(math.pi * (ratio - lat.h) / (1.0 - lat.h)))
            w = z - lat.d_alpha + lat.c
            force = weight * 0.5 * ((lat.a + lat.b) * w / math.sqrt(1.0 + w * w) + (lat.a - lat.b)) / root
            gx += force * qx
            gy += force * qy
            if known:
                cx += weight * (nvx - vx)
                cy += weight * (nvy - vy)
        return lat.c1 * gx + lat.c2 * cx, lat.c1 * gy + lat.c2 * cy

    def _alpha_vector(self, vx: float, vy: float) -> tuple[float, float]:
        """α-terms vectorized over many neighbours nearby; m/s²."""
        positions, velocities, known_rows = self._near
        known = known_rows[:, None]
        shift = np.array([self._shift_x, self._shift_y])
        rel = np.where(known, positions + velocities * self._elapsed - shift, positions)
        rel_velocity = np.where(known, velocities - np.array([vx, vy]), 0.0)
        total = self.lattice.alpha_terms(rel, rel_velocity)
        return float(total[0]), float(total[1])


def _float_rows(positions: Vector, velocities: Vector, known: NDArray[np.bool_]
                ) -> list[tuple[float, float, float, float, bool]]:
    """(px, py, vx, vy, known) per neighbour as plain floats (the scalar per-tick paths)."""
    return [(px, py, vx, vy, flag) for (px, py), (vx, vy), flag in
            zip(positions.tolist(), velocities.tolist(), known.tolist(), strict=True)]


def _gap_slot(others: Vector, ring: NDArray[np.bool_], rank: int, width: float) -> tuple[float, float]:
    """A newcomer's slot (rad, counted like ``others``) inside the ring's free gap its rank slot falls in,
    and the spacing there (rad).

    others: (k,) bearings of the seen Defenders in [0, 2π), counted from β − π; ring: (k,) which of them are
    on the ring (at least one). rank: the own rank among all k + 1, whose rank slots are (rank + ½) width.
    The newcomers' rank slots (every Defender not on the ring, this one included) are sorted into the gaps
    between consecutive ring bearings (order kept); the m newcomers of a gap from bearing a to b go to
    a + (i + 1)(b − a)/(m + 1), i their order in it, so with one newcomer the middle of the gap.
    """
    members = np.sort(others[ring])
    # Rank slots of the newcomers: the own rank among the k + 1, the others' ranks from the sorted bearings.
    order = np.argsort(others, kind="stable")
    ranks = np.empty(others.shape[0], dtype=np.intp)
    ranks[order] = np.arange(others.shape[0])
    ranks += ranks >= rank  # this Defender sits at ``rank`` in the order of all k + 1
    slots = (ranks[~ring] + 0.5) * width
    own_slot = (rank + 0.5) * width
    # Gap g lies between members[g − 1] and members[g]; gap 0 wraps round from the last member to the first.
    last = members.shape[0]
    gaps = np.searchsorted(members, slots) % last
    gap = int(np.searchsorted(members, own_slot)) % last
    start = float(members[gap - 1]) - (math.tau if gap == 0 else 0.0)
    end = float(members[gap])
    same = slots[gaps == gap]
    if gap == 0:
        # Unwrap into (start, end): slots past the last member count from below the first.
        same = np.where(same > end, same - math.tau, same)
        own_slot = own_slot - math.tau if own_slot > end else own_slot
    index = int(np.count_nonzero(same < own_slot))
    spacing = (end - start) / (same.shape[0] + 2)
    return (start + (index + 1) * spacing) % math.tau, spacing


def _leash(x: float, y: float, z: float, vx: float, vy: float, vz: float, limit: float) -> tuple[float, float, float]:
    """(x, y, z) moved to within ``limit`` of (vx, vy, vz)."""
    lx, ly, lz = x - vx, y - vy, z - vz
    lead = math.sqrt(lx * lx + ly * ly + lz * lz)
    if lead <= limit:
        return x, y, z
    shrink = limit / lead
    return vx + lx * shrink, vy + ly * shrink, vz + lz * shrink


def _saturate(x: float, y: float, z: float, limit: float) -> tuple[float, float, float]:
    """(x, y, z) scaled down to norm ``limit`` if longer."""
    norm = math.sqrt(x * x + y * y + z * z)
    if norm <= limit:
        return x, y, z
    shrink = limit / norm
    return x * shrink, y * shrink, z * shrink


def _greedy_pairs(measured: Vector, predicted: Vector, gate: float) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Label-free association: (new, old) index arrays of pairs taken by increasing distance (ties by new,
    then old index), each point used once, within ``gate`` (m).

    Beyond a few neighbours the candidates come from a sweep over the predicted points sorted by x (only
    those within ``gate`` in x of a measured point are compared), so a scan costs O(k log k) plus the
    candidates instead of the k × k distance matrix: with neighbours ≥ 0.5 m apart and a 0.2 m gate a point
    has a handful of candidates at most. Below that the matrix is cheaper than the sweep's numpy calls.
    """
    if measured.shape[0] * predicted.shape[0] <= _MATRIX_MAX_PAIRS:
        difference = measured[:, None, :] - predicted[None, :, :]
        matrix = np.sqrt(np.sum(difference * difference, axis=2))
        new, old = np.nonzero(matrix <= gate)
        distance = matrix[new, old]
    else:
        order = np.argsort(predicted[:, 0], kind="stable")
        xs = predicted[order, 0]
        low = np.searchsorted(xs, measured[:, 0] - gate, side="left")
        counts = np.searchsorted(xs, measured[:, 0] + gate, side="right") - low
        total = int(counts.sum())
        starts = np.cumsum(counts) - counts
        new = np.repeat(np.arange(measured.shape[0]), counts)
        old = order[np.repeat(low - starts, counts) + np.arange(total)]
        difference = measured[new] - predicted[old]
        distance = np.sqrt(np.einsum("ij,ij->i", difference, difference))
        inside = distance <= gate
        new, old, distance = new[inside], old[inside], distance[inside]
    if np.unique(new).size == new.size and np.unique(old).size == old.size:
        return new, old  # no point has two candidates: nothing to choose
    used_new: set[int] = set()
    used_old: set[int] = set()
    keep: list[int] = []
    for position in np.lexsort((old, new, distance)).tolist():
        a, b = int(new[position]), int(old[position])
        if a not in used_new and b not in used_old:
            used_new.add(a)
            used_old.add(b)
            keep.append(position)
    chosen = np.array(keep, dtype=np.intp)
    return new[chosen], old[chosen]
