# "paper" with 30 % of the relative measurements lost (each point of each scan dropped independently).
base: paper
sensors:
  dropout_probability: 0.3
