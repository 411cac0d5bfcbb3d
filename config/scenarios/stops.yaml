# Target 1 stop-and-go: half the operator's commands are stops, held longer (tests ZUPT and the
# encirclement of a stationary or rotating-in-place vehicle).
base: paper
target_ground:
  stop_probability: 0.5
  stop_hold_s: [3.0, 8.0]
