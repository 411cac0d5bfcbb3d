# Base of the swarm-N scenarios: "paper" sized for its n_defenders by the load-time scaling rule
# (target_protection.sim.scenario.apply_scaling), so `--param n_defenders=50` rescales it. The rule
# derives r_min (neighbours scaling.spacing_m + spacing_margin_m apart at equal gaps: 0.97 m at n = 10,
# 2.87 m at 30, 9.55 m at 100), k_phi = kappa (2π/n)², the arc-length angles, the zones, the attacker's start,
# the arrival radius and the spawn disc; the paper scenario itself is never scaled.
base: paper
scaling:
  enabled: true
  spacing_m: 0.5          # d_min of SPEC §5.1
  # m: the equal spacing is 0.6 m, not d_min: the ring spreads about equal gaps (±15 % while Target 1 turns,
  # n = 10), so at 0 every run had pairs at 0.39–0.47 m (tuning seeds 1000–1009, n = 10 and 30)
  spacing_margin_m: 0.1
  kappa: 1.0              # 1/s; the closed-loop bound is 4.6 (encirclement.stable_kappa, lag 0.08 s)
defender:
  # The large-swarm options of the core, off in "paper" (whose runs they leave bit-identical):
  encirclement:
    # m: close in on the circle at ~0.14 m/s so the phase law can spread first (0.2, ~0.4 m/s: Defenders spawned
    # beyond the circle at a small angular gap descended onto it, chord shrinking with the radius, to 0.46 m;
    # 0.1 → 0.07 on seeds 1000–1009: worst-run Phase-1 distance n = 10 / 30 0.557 / 0.507 → 0.579 / 0.520 m)
    approach_limit: 0.07
    # m: waypoint pushed off neighbours nearer than this (the phase law sees angles); 0.7 left pairs of the
    # first formation at 0.46–0.49 m with the 0.6 m spacing
    separation: 0.8
    join_clearance: 0.45  # m: a newcomer waits this far above a Defender already on the circle beneath it
    closing_time: 0.5     # s: the phase law closes a gap at most at (gap − closing_floor/r)/this beyond ω_d (crowds)
    # m of arc the closing limit keeps: the 0.6 m spacing less a margin (0.3 let the first formation squeeze pairs to
    # 0.50–0.52 m; 0.3 → 0.55 on seeds 1000–1009, worst-run Phase-1 distance n = 10 / 30 0.579 / 0.520 → 0.605 /
    # 0.569 m, formation error 1.90 / 2.29° → 2.17 / 2.44°; n = 100 seeds 1000–1001 0.511 / 0.529 → 0.560 / 0.565 m)
    closing_floor: 0.55
    # s²: off (paper: 0.15). The lead removes the phase shifts of a common lag of a few cm, which at the scaled radii
    # (0.97 m at n = 10, 2.87 m at 30) are a fraction of a degree, and adds each Defender's own velocity-noise
    # jitter: tuning seeds 1000–1009, with / without, Phase-1 formation error n = 10 / 30 2.16 / 2.43° against
    # 2.10 / 2.42°, worst-run Phase-1 distance 0.587 / 0.534 m against 0.602 / 0.549 m.
    acceleration_lead: 0.0
  phase_filter:
    radial_band: 0.95     # m: neighbours on the circle only (not those still flying round outside it)
  flocking:
    rim_rank: true        # spread round Target 2 by rank, held outside the arrival radius until in place
    rim_gap: true         # ... the rank slots of newcomers moved into the ring's free gaps (no join next to a member)
  neutralization:
    # m/s (paper 0.25): the collapse from r_min takes r_min/shrink_rate, the red zone grows with it; the
    # Defenders still have speed for it (ω_d r ≈ 0.33 m/s + Target 2's 0.3 m/s + this). Tuning seeds
    # 1000–1039 at n = 10: success 39/40 → 40/40, collapse to interception 3.0 s → 2.1 s.
    shrink_rate: 0.35
