# 30 Defenders: the paper scenario sized by the scaling rule of swarm.yaml.
base: swarm
n_defenders: 30
