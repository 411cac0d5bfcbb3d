# "paper" with 5 % of the relative measurements displaced 1–2 m in a uniformly random 3D direction.
base: paper
sensors:
  outlier_probability: 0.05
  outlier_displacement_m: [1.0, 2.0]
