"""Scenarios: every parameter of the simulated world, plus the Defenders' brain parameters.

A scenario file is YAML whose keys mirror :class:`Scenario` (nested mappings for the nested
dataclasses). Defaults live in the dataclasses; a file states only what differs, and may start with
``base: NAME`` (or a path) to inherit another scenario, deep-merged (mappings merge key by key,
anything else, lists included, replaces). A bare name resolves to ``config/scenarios/NAME.yaml``,
looked up in the installed package data and, for a source checkout, in the repository.

Everything is validated on load; a bad value raises :class:`ParameterError` naming the dotted key
(``sensors.noise_std``, ``defender.mission.r_safe``). Overrides use the same dotted keys.

**Scaling to large swarms** (``scaling.enabled``; the ``swarm-N`` scenarios). A rule applied at load time,
after inheritance and overrides, sizes the scenario for its ``n_defenders`` (so ``--param n_defenders=50``
on a swarm scenario rescales it); see :func:`apply_scaling`. Without it (``paper`` and its variants) nothing
is derived. Each Defender still gets only its own configured parameters: the rule is a deployment-time
choice from the planned swarm size, not something a Defender learns from the others.
"""

from __future__ import annotations

import math
import os
import re
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from target_protection.core.brain import ODOMETRY_HISTORY_S
from target_protection.core.params import DefenderParams
from target_protection.core.validation import (
    ParameterError,
    deep_merge,
    dotted_to_nested,
    from_mapping,
    require_bool,
    require_int_at_least,
    require_non_negative,
    require_positive,
)
from target_protection.sim.sensors import OdometryParams, SensorParams
from target_protection.sim.targets import GroundTargetParams, IntruderParams
from target_protection.sim.vehicles import VehicleParams, step_is_stable

SIM_DT = 0.01
"""The world's fixed step, s (100 Hz): one brain tick per world step."""

PACKING_FRACTION = 0.35
"""Random sequential placement of discs jams near 0.55 of the area; stay well below it."""


@dataclass(frozen=True)
class LayoutParams:
    """Where the Defenders start: on the ground, uniformly within ``spawn_radius_m`` (horizontal)
    of Target 1, at least ``min_separation_m`` from each other and from Target 1; random yaw."""

    spawn_radius_m: float = 1.5
    min_separation_m: float = 0.3

    def validate(self) -> None:
        require_positive("spawn_radius_m", self.spawn_radius_m)
        require_non_negative("min_separation_m", self.min_separation_m)
        if self.min_separation_m >= self.spawn_radius_m:
            raise ParameterError("min_separation_m", f"must be < spawn_radius_m ({self.spawn_radius_m})")

    def capacity(self) -> int:
        """How many Defenders can be placed reliably (plus Target 1's own spot)."""
        if self.min_separation_m == 0.0:
            return sys.maxsize
        return int(PACKING_FRACTION * (2.0 * self.spawn_radius_m / self.min_separation_m + 1.0) ** 2) - 1


@dataclass(frozen=True)
class LossParams:
    """Defenders removed from the world (``loss`` scenario): ``names[i]`` disappears at ``times_s[i]``."""

    names: tuple[str, ...] = ()
    times_s: tuple[float, ...] = ()

    def validate(self) -> None:
        if not isinstance(self.names, tuple) or not all(isinstance(n, str) for n in self.names):
            raise ParameterError("names", f"must be a list of Defender names, got {self.names!r}")
        if not isinstance(self.times_s, tuple) or len(self.times_s) != len(self.names):
            raise ParameterError("times_s", f"must list one time per name ({len(self.names)}), got {self.times_s!r}")
        for index, time in enumerate(self.times_s):
            require_non_negative(f"times_s[{index}]", time)
        if len(set(self.names)) != len(self.names):
            raise ParameterError("names", f"must not repeat a Defender, got {self.names!r}")


@dataclass(frozen=True)
class ScalingParams:
    """The load-time rule that sizes a scenario for its swarm size n (:func:`apply_scaling`).

    Off by default. Distances m, speeds m/s, ``kappa`` 1/s.
    """

    enabled: bool = False
    spacing_m: float = 0.5  # d_min: the least neighbour distance the rule is to keep
    # m added to d_min when sizing the circle (equal gaps d_min + margin apart), for the formation's spread
    # of gaps about equal (SPEC §5.1 asks r_min ≥ d_min / (2 sin(π/n)), the bound at margin 0)
    spacing_margin_m: float = 0.0
    kappa: float = 1.0  # 1/s: k_phi = kappa (2π/n)² (stable_kappa: 4.6 with the 0.08 s effective lag)
    threat_speed_m_s: float = 0.3  # fastest attacker the zones are sized for (SPEC §7: U(0.15, 0.30))
    transit_speed_m_s: float = 0.8  # Defenders' mean speed on the flight to Target 2 (vehicle limit 1 m/s)
    margin: float = 0.25  # share added to the attacker's extra travel during the longer collapse

    def validate(self) -> None:
        require_bool("enabled", self.enabled)
        require_positive("spacing_m", self.spacing_m)
        require_non_negative("spacing_margin_m", self.spacing_margin_m)
        require_positive("kappa", self.kappa)
        require_positive("threat_speed_m_s", self.threat_speed_m_s)
        if not self.transit_speed_m_s > self.threat_speed_m_s:
            raise ParameterError("transit_speed_m_s", f"must be > threat_speed_m_s ({self.threat_speed_m_s}): "
                                 f"the Defenders must outrun the attacker, got {self.transit_speed_m_s}")
        require_non_negative("margin", self.margin)


@dataclass(frozen=True)
class Scenario:
    """One simulated experiment (SPEC §7, §9). Frames: ``world`` (REP-103, z up); SI units."""

    name: str = "default"
    n_defenders: int = 3
    duration_s: float = 180.0  # timeout
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    layout: LayoutParams = field(default_factory=LayoutParams)
    target_ground: GroundTargetParams = field(default_factory=GroundTargetParams)
    intruder: IntruderParams = field(default_factory=IntruderParams)
    sensors: SensorParams = field(default_factory=SensorParams)
    odometry: OdometryParams = field(default_factory=OdometryParams)
    loss: LossParams = field(default_factory=LossParams)
    scaling: ScalingParams = field(default_factory=ScalingParams)
    defender: DefenderParams = field(default_factory=DefenderParams)

    @property
    def dt(self) -> float:
        """World step, s."""
        return SIM_DT

    @property
    def scan_period_ticks(self) -> int:
        """World steps between a Defender's scans: 1/``sensors.rate_hz`` rounded to whole steps (at least one)."""
        return max(1, round(1.0 / (self.sensors.rate_hz * SIM_DT)))

    @property
    def defender_names(self) -> tuple[str, ...]:
        """``d1`` … ``dn``."""
        return tuple(f"d{i + 1}" for i in range(self.n_defenders))

    def validate(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ParameterError("name", f"must be a non-empty string, got {self.name!r}")
        require_int_at_least("n_defenders", self.n_defenders, 2)
        require_positive("duration_s", self.duration_s)
        for key in ("vehicle", "layout", "target_ground", "intruder", "sensors", "odometry", "loss", "scaling",
                    "defender"):
            try:
                getattr(self, key).validate()
            except ParameterError as error:
                raise ParameterError(f"{key}.{error.key}", error.message) from None
        if not math.isclose(self.defender.control_rate_hz * SIM_DT, 1.0):
            rate = self.defender.control_rate_hz
            raise ParameterError("defender.control_rate_hz",
                                 f"must equal the simulator rate {1.0 / SIM_DT:g} Hz, got {rate!r}")
        if self.sensors.rate_hz * SIM_DT > 1.0:
            raise ParameterError("sensors.rate_hz", f"must be <= {1.0 / SIM_DT:g} Hz, got {self.sensors.rate_hz!r}")
        mission = self.defender.mission
        span = (mission.detect_scans - 1) * self.scan_period_ticks * SIM_DT  # scans as the world schedules them
        if span > mission.detect_window_s + 1e-9:
            # Persistence needs detect_scans scans within the window: at this rate no attack is ever detected.
            raise ParameterError("sensors.rate_hz", f"{self.sensors.rate_hz!r} Hz puts {mission.detect_scans} scans "
                                 f"{span:.3g} s apart, beyond defender.mission.detect_window_s "
                                 f"({mission.detect_window_s!r} s): no attack would ever be detected")
        delay = self.sensors.latency_s + self.sensors.latency_jitter_s
        oldest = min(self.defender.target_ground.max_lag_s, self.defender.target_aerial.max_lag_s,
                     ODOMETRY_HISTORY_S)
        if delay >= oldest:
            # Every scan would arrive older than the Defenders take (counted too_old): no target is ever tracked.
            raise ParameterError("sensors.latency_s", f"latency_s + latency_jitter_s ({delay!r} s) must be below "
                                 f"the oldest scan a Defender processes ({oldest!r} s: the target filters' "
                                 "max_lag_s, the odometry it keeps)")
        for key, vehicle in (("vehicle", self.vehicle), ("intruder.vehicle", self.intruder.vehicle)):
            if not step_is_stable(vehicle, SIM_DT):
                raise ParameterError(f"{key}.natural_frequency",
                                     f"{vehicle.natural_frequency!r} rad/s with damping_ratio {vehicle.damping_ratio!r}"
                                     f" makes the {1.0 / SIM_DT:g} Hz vehicle step unstable")
        sensor_fov = self.sensors.horizontal_fov
        believed_fov = self.defender.yaw.field_of_view
        if sensor_fov is not None and believed_fov > sensor_fov * (1.0 + 1e-12):
            # A Defender that believes it sees more than its sensor does turns its neighbours out of view.
            raise ParameterError("defender.yaw.field_of_view",
                                 f"must be <= sensors.horizontal_fov ({sensor_fov!r} rad), got {believed_fov!r}")
        layout = self.layout
        if self.scaling.enabled:  # the rule sizes the spawn disc for n (apply_scaling)
            radius = ring_radius(self.n_defenders, self.scaling.spacing_m + self.scaling.spacing_margin_m,
                                 self.defender.encirclement.r_min)
            layout = replace(layout, min_separation_m=max(layout.min_separation_m, self.scaling.spacing_m))
            layout = replace(layout, spawn_radius_m=spawn_radius(self.n_defenders, layout, radius))
        if self.n_defenders > layout.capacity():
            gap = layout.min_separation_m  # the separation checked (raised to spacing_m by scaling)
            raise ParameterError("layout.spawn_radius_m",
                                 f"too small to place {self.n_defenders} Defenders {gap} m apart")
        unknown = sorted(set(self.loss.names) - set(self.defender_names))
        if unknown:
            have = ", ".join(self.defender_names)
            raise ParameterError("loss.names", f"unknown Defender {unknown[0]!r} (have {have})")
        if len(self.loss.names) >= self.n_defenders:
            raise ParameterError("loss.names", "must leave at least one Defender")
        intruder = self.intruder
        if intruder.enabled and intruder.attack_start_s >= self.duration_s:
            raise ParameterError("intruder.attack_start_s", f"must be < duration_s ({self.duration_s}) "
                                 "(set intruder.enabled: false for a run without attack)")
        if intruder.retreat:
            if not mission.r_safe < intruder.retreat_trigger_m < mission.r_detec:
                raise ParameterError("intruder.retreat_trigger_m",
                                     f"must lie between r_safe ({mission.r_safe}) and r_detec ({mission.r_detec}), "
                                     f"got {intruder.retreat_trigger_m}")
            leave = mission.r_detec + mission.zone_hysteresis
            if intruder.retreat_to_m <= leave:
                raise ParameterError("intruder.retreat_to_m",
                                     f"must be > r_detec + zone_hysteresis ({leave:g}) so the swarm returns, "
                                     f"got {intruder.retreat_to_m}")


# ---------------------------------------------------------------------------------------------- scaling

def ring_radius(n: int, spacing: float, floor: float) -> float:
    """Smallest circle radius (m), at least ``floor``, on which n equally spaced Defenders are ``spacing``
    (m) apart: max(floor, d_min / (2 sin(π/n))) (SPEC §5.1: 0.8 m at n = 10, 2.4 m at 30, 7.96 m at 100)."""
    return max(floor, spacing / (2.0 * math.sin(math.pi / n)))


def spawn_radius(n: int, layout: LayoutParams, radius: float) -> float:
    """Spawn-disc radius (m) of the scaling rule: the configured one, widened to the encirclement radius
    (so that the flight out to the circle stays shorter than r_min) and to what n Defenders need at the
    layout's separation (:meth:`LayoutParams.capacity`)."""
    gap = layout.min_separation_m
    needed = 0.5 * gap * (math.sqrt((n + 1) / PACKING_FRACTION) - 1.0) * (1.0 + 1e-9)
    return max(layout.spawn_radius_m, radius, needed)


DERIVED_BY_SCALING = ("defender.encirclement.k_phi",)
"""Keys the scaling rule replaces outright: an override of one is refused while the rule is on (the lengths it
grows, r_min and the zones, and the angles it shrinks are taken as the configured bases)."""


def apply_scaling(scenario: Scenario) -> Scenario:
    """The scenario sized for its n Defenders by its ``scaling`` rule (unchanged if the rule is off).

    Geometry. r_min grows to r = :func:`ring_radius` (n, spacing_m + spacing_margin_m, r_min) so that
    neighbours at equal gaps are ``spacing_m`` plus the margin apart (the gaps spread about equal: with no
    margin, pairs came 0.30–0.40 m close in Phase 1 at n = 100, tuning seeds 1000–1001, 0.41–0.47 m at
    n = 10); Δ = r − r_min (configured) drives every other length, so the rule is
    idempotent (a second application sees Δ = 0 and changes nothing but recomputing k_phi).

    Phase law. k_phi = κ (2π/n)²: the linearized gap dynamics are k_phi/D² times the ring Laplacian
    (eigenvalues in (0, 4]), so with D = 2π/n normalized out every swarm size has the same fastest
    mode (rate 4κ) and the same margin to the sampled/lagged stability bound
    (:func:`~target_protection.core.encirclement.stable_kappa`).

    Angles that stand for lengths on the circle shrink by r_min/r so that they keep their length in
    metres: the phase servo limit (0.1 m of lead at the paper's 0.2 rad × 0.5 m), ω_max and ω_min
    (tangential speed), and the phase-gap filter's angle-valued noise (initial, process, rate and
    offset-drift σ: the residual speed errors they model are speeds, not angular rates) and its gap guard.

    Arrival (TRANSITION → PHASE2) within r + a of the attacker, a = max((f − 1) r_min, flocking spacing)
    (f = flocking.arrival_factor as configured): a newcomer must be able to arrive while the α-repulsion
    of those already on the circle holds it about a lattice spacing outside (at n = 10 the paper's 1.5 r
    is 0.4 m outside the circle: half the swarm never arrived).

    Zones (additive margins over the configured ones, from the time budget, with v_a = threat speed,
    v_d = transit speed, s = neutralization.shrink_rate):

    * red zone r_safe += Δ_s = (1 + margin) (v_a/s) Δ: the collapse from r to the capture radius takes
      Δ/s longer, during which the attacker must not cover the zone;
    * yellow zone r_detec += max(Δ_s, G, C), G (1/v_a − 1/v_d) = Δ_s/v_a − (a − (f − 1) r_min)/v_d: the
      attacker's extra time from r_detec to r_safe covers the farthest Defender's extra flight (from
      r_detec + r to the arrival radius), so the configured slack between them is kept (or grows: the
      zones' gap never shrinks); C makes r_detec ≥ r + (r + a) + 2 × flocking spacing, so that the near
      side of the Phase-1 ring starts outside the arrival radius (else it enters Phase 2 at once, packed
      on the side it comes from);
    * the attacker's start distance and its feint distances (retreat_trigger_m, retreat_to_m) grow as
      r_detec.

    Layout: the Defenders start at least ``spacing_m`` apart (a pair spawned 0.35 m apart met during the
    take-off spreading at n = 10, seed 1011), in a disc widened to :func:`spawn_radius`. The timeout is
    not changed (180 s also covers the slowest attack at n = 100: 33 s + (start − r_safe)/0.15 m/s + the
    collapse ≈ 140 s). Raises :class:`ParameterError` if the scaled scenario is invalid.
    """
    rule = scenario.scaling
    if not rule.enabled:
        return scenario
    n = scenario.n_defenders
    defender = scenario.defender
    enc = defender.encirclement
    radius = ring_radius(n, rule.spacing_m + rule.spacing_margin_m, enc.r_min)
    growth = radius - enc.r_min
    ratio = enc.r_min / radius
    spacing = 2.0 * math.pi / n
    gaps = defender.phase_filter
    mission = defender.mission
    flocking = defender.flocking
    threat, transit = rule.threat_speed_m_s, rule.transit_speed_m_s
    grow_safe = (1.0 + rule.margin) * threat / defender.neutralization.shrink_rate * growth
    # Arrival (TRANSITION → PHASE2) within r + a of the attacker, a at least one lattice spacing: closer in,
    # the α-repulsion of the Defenders already on the circle would hold a newcomer outside for good.
    reach = (flocking.arrival_factor - 1.0) * enc.r_min
    margin = max(reach, flocking.spacing)
    flight = (grow_safe / threat - (margin - reach) / transit) / (1.0 / threat - 1.0 / transit)
    # The near side of the Phase-1 ring must start two lattice spacings outside the arrival radius around an
    # attacker at r_detec, or it would enter Phase 2 at once, on the side it comes from.
    clear = radius + radius + margin + 2.0 * flocking.spacing - mission.r_detec
    grow_detec = max(grow_safe, flight, clear)
    if abs(grow_detec) < 1e-9:  # a scaled scenario's own rounding (≈ 1e-15 m): keeps the rule idempotent
        grow_detec = 0.0
    intruder = scenario.intruder
    layout = replace(scenario.layout, min_separation_m=max(scenario.layout.min_separation_m, rule.spacing_m))
    scaled = replace(
        scenario,
        layout=replace(layout, spawn_radius_m=spawn_radius(n, layout, radius)),
        intruder=replace(intruder, start_distance_m=intruder.start_distance_m + grow_detec,
                         retreat_trigger_m=intruder.retreat_trigger_m + grow_detec,
                         retreat_to_m=intruder.retreat_to_m + grow_detec),
        defender=replace(
            defender,
            encirclement=replace(enc, r_min=radius, k_phi=rule.kappa * spacing * spacing,
                                 phase_servo_limit=enc.phase_servo_limit * ratio,
                                 omega_min=enc.omega_min * ratio, omega_max=enc.omega_max * ratio),
            phase_filter=replace(gaps, initial_std=gaps.initial_std * ratio, process_std=gaps.process_std * ratio,
                                 rate_std=gaps.rate_std * ratio, offset_drift_std=gaps.offset_drift_std * ratio,
                                 gap_guard=gaps.gap_guard * ratio),
            flocking=replace(flocking, arrival_factor=1.0 + margin / radius),
            mission=replace(mission, r_safe=mission.r_safe + grow_safe, r_detec=mission.r_detec + grow_detec),
        ),
    )
    scaled.validate()
    return scaled


# ---------------------------------------------------------------------------------------------- loading

class ScenarioLoader(yaml.SafeLoader):
    """PyYAML's safe loader with YAML 1.2 floats: ``1e-3`` and ``2E5`` are numbers (YAML 1.1, which
    PyYAML implements, needs a dot and a signed exponent and would read them as strings)."""


ScenarioLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)

def scenario_dirs() -> list[Path]:
    """Folders searched for ``NAME.yaml``, in order: package data, ament/pip ``share``, the source tree."""
    candidates = [Path(str(resources.files("target_protection"))) / "config" / "scenarios"]
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p] + [sys.prefix]
    candidates += [Path(p) / "share" / "target_protection" / "config" / "scenarios" for p in prefixes]
    candidates.append(Path(__file__).resolve().parents[2] / "config" / "scenarios")
    unique: list[Path] = []
    for path in candidates:
        if path.is_dir() and path not in unique:
            unique.append(path)
    return unique


def available_scenarios() -> list[str]:
    """Names of every scenario file found."""
    return sorted({p.stem for folder in scenario_dirs() for p in folder.glob("*.yaml")})


def resolve_scenario(name_or_path: str, relative_to: Path | None = None) -> Path:
    """The file of a scenario: a path (absolute, or relative to ``relative_to`` then the working
    directory) if it looks like one, else ``NAME.yaml`` in :func:`scenario_dirs`."""
    if name_or_path.endswith((".yaml", ".yml")) or os.sep in name_or_path or "/" in name_or_path:
        path = Path(name_or_path).expanduser()
        if not path.is_absolute() and relative_to is not None and (relative_to / path).is_file():
            return relative_to / path
        if path.is_file():
            return path
        raise FileNotFoundError(f"scenario file not found: {name_or_path}")
    if relative_to is not None and (relative_to / f"{name_or_path}.yaml").is_file():
        return relative_to / f"{name_or_path}.yaml"
    for folder in scenario_dirs():
        path = folder / f"{name_or_path}.yaml"
        if path.is_file():
            return path
    raise FileNotFoundError(f"unknown scenario {name_or_path!r} (known: {', '.join(available_scenarios())})")


def _read(path: Path, chain: tuple[Path, ...]) -> dict[str, Any]:
    """One file with its ``base:`` chain resolved (not yet validated)."""
    resolved = path.resolve()
    if resolved in chain:
        cycle = " -> ".join(p.name for p in (*chain, resolved))
        raise ParameterError("base", f"inheritance cycle: {cycle}")
    try:
        data = yaml.load(path.read_text(encoding="utf-8"), Loader=ScenarioLoader)  # a SafeLoader
    except UnicodeDecodeError as error:
        raise ParameterError("<file>", f"{path}: not UTF-8 text: {error}") from None
    except yaml.YAMLError as error:
        raise ParameterError("<file>", f"{path}: invalid YAML: {error}") from None
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ParameterError("<root>", f"{path}: must be a mapping, got {type(data).__name__}")
    data = dict(data)
    base = data.pop("base", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ParameterError("base", f"{path}: must be a scenario name or path, got {base!r}")
    parent = _read(resolve_scenario(base, relative_to=path.parent), (*chain, resolved))
    parent.pop("name", None)  # a derived file is named after itself unless it says otherwise
    return deep_merge(parent, data)


def parse_overrides(items: Sequence[str]) -> dict[str, object]:
    """``["defender.encirclement.k_phi=1.5", ...]`` → ``{"defender.encirclement.k_phi": 1.5}`` (YAML values)."""
    overrides: dict[str, object] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ParameterError(item, "an override must be KEY=VALUE")
        try:
            overrides[key] = yaml.load(text, Loader=ScenarioLoader)  # a SafeLoader
        except yaml.YAMLError as error:
            raise ParameterError(key, f"invalid value {text!r}: {error}") from None
    return overrides


def load_scenario(name_or_path: str, overrides: Mapping[str, object] | None = None) -> Scenario:
    """Load, inherit, override and validate a scenario.

    ``name_or_path``: a bare name (``paper``) or a YAML path. ``overrides``: dotted keys applied last, before
    the scaling rule (:func:`apply_scaling`), which refuses those it would replace (:data:`DERIVED_BY_SCALING`).
    The scenario is named after its file unless the file sets ``name``.
    Raises :class:`FileNotFoundError` for an unknown scenario, :class:`ParameterError` for bad content.
    """
    path = resolve_scenario(name_or_path)
    data = _read(path, ())
    data.setdefault("name", path.stem)
    nested = dotted_to_nested(overrides) if overrides else {}
    scenario = from_mapping(Scenario, deep_merge(data, nested))
    if scenario.scaling.enabled:
        for key in DERIVED_BY_SCALING:
            node: Any = nested
            for part in key.split("."):
                node = node.get(part) if isinstance(node, Mapping) else None
            if node is not None:
                raise ParameterError(key, "is derived by the scaling rule (kappa (2π/n)²) and would be replaced: "
                                          "set scaling.kappa, or scaling.enabled=false")
    return apply_scaling(scenario)
