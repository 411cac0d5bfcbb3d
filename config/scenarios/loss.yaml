# Defender loss: 5 Defenders, d2 and d4 disappear at 40 s in Phase 1; the other three must
# re-space to 120° within 15 s (metric respacing_time_s) and keep containment. The attack starts at
# 55 s, after that window: Target 2 starts 6 m out at <= 0.3 m/s, so it reaches the 3.5 m yellow zone
# (first detection, which ends the respacing window) no earlier than ~63 s.
base: paper
n_defenders: 5
loss:
  names: [d2, d4]
  times_s: [40.0, 40.0]
intruder:
  attack_start_s: 55.0
