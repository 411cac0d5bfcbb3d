# "paper" with every scan delivered 50 ms after its capture (stamps stay the capture time).
base: paper
sensors:
  latency_s: 0.05
