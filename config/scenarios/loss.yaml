# A Defender disappears in Phase 1 (d3 at 20 s): the two others must re-spread to 180° at once
# and still neutralize the attack that starts at 33 s.
base: paper
loss:
  names: [d3]
  times_s: [20.0]
