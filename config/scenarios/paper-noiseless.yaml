# "paper" with perfect relative sensing, to separate estimation error from control behaviour.
# The brains keep their nominal 0.02 m noise model.
base: paper
sensors:
  noise_std: 0.0
