# Base of the swarm-N scenarios: "paper" sized for its n_defenders by the load-time scaling rule
# (target_protection.sim.scenario.apply_scaling), so `--param n_defenders=50` rescales it. The rule
# derives r_min (neighbours scaling.spacing_m apart at equal gaps: 0.81 m at n = 10, 2.39 m at 30,
# 7.96 m at 100), k_phi = kappa (2π/n)², the arc-length angles, the zones, the attacker's start,
# the arrival radius and the spawn disc; the paper scenario itself is never scaled.
base: paper
scaling:
  enabled: true
  spacing_m: 0.5          # d_min of SPEC §5.1
  kappa: 1.0              # 1/s; the closed-loop bound is 4.6 (encirclement.stable_kappa, lag 0.08 s)
defender:
  # The large-swarm options of the core, off in "paper" (whose runs they leave bit-identical):
  encirclement:
    approach_limit: 0.2   # m: close in on the circle at ~0.4 m/s so the phase law can spread first
    separation: 0.7       # m: waypoint pushed off neighbours nearer than this (the phase law sees angles)
    join_clearance: 0.45  # m: a newcomer waits this far above a Defender already on the circle beneath it
    closing_time: 0.5     # s: the phase law closes a gap at most at (gap − 0.3 m/r)/this beyond ω_d (crowds)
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
