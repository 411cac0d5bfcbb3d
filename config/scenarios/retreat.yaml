# Target 2 feints: it enters the yellow zone, turns away at 2.5 m (outside the 1 m red zone), flies
# out beyond 6.5 m (past r_detec + hysteresis, so the swarm returns to Phase 1), waits 5 s and then
# attacks for real: the swarm must detect the second attack and neutralize it.
base: paper
intruder:
  retreat: true
