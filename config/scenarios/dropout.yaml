# "paper" with 30 % of the relative measurements lost (each point of each scan dropped independently).
#
# What it costs (3 Defenders, Target 1 filter process_std (0.015, 0.015, 0.1, 0.6, 0.07, 1e-4)):
# the Phase 1 Target 1 RMSE is 1.29× the clean one on tuning seeds 1000–1019 (0.0273 m against 0.0212 m)
# and the PCRB of the filter's own model along the true trajectories, with each Defender's realized
# schedule (only the scans whose Target 1 point survived), rises 1.25× (0.0262 m against 0.0209 m; 1.22×
# on the seed where it rises least): no estimator with this model stays within 1.2× of clean. Against
# that bound the filter's efficiency is 1.04 here and 1.01 clean. The model's memory is a few scans,
# which hold fewer fixes, and a run of dropped scans while the target starts from rest gives the largest
# errors. The campaign's PCRB uses the same delivered schedule: seeds 0–19, bound 0.0266 m, RMSE 0.0280 m,
# efficiency 1.06 (paper: 0.0209 m, 0.0211 m, 1.01). With process_std x, y 0.01 (now): seeds 0–19, bound
# 0.0257 m (1.27× the paper's 0.0202 m), RMSE 0.0281 m (1.33× the paper's 0.0211 m), efficiency 1.10.
base: paper
sensors:
  dropout_probability: 0.3
