# Spoofing in Phase 1, aimed at every Defender: a fake Target 2 1.5 m from Target 1 (inside
# the yellow zone) for one scan at 10 s and for bursts of 2 scans (< the 3-scan detection persistence)
# at 15 s and 20 s, which must never move the swarm out of Phase 1; then 24-30 s a fake Target 1
# stream teleporting 1-2 m at every other scan, which the χ² gate must reject (rejected_inputs*.gated).
# The real attack starts at 33 s as in "paper" and must still be neutralized.
base: paper
sensors:
  spoof:
    intruder_starts_s: [10.0, 15.0, 20.0]
    intruder_scans: [1, 2, 2]
    intruder_offset_m: [1.5, 0.0, 0.6]
    ground_stream_s: [24.0, 30.0]
    ground_every: 2
    ground_jump_m: [1.0, 2.0]
