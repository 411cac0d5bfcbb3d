# "paper" with drifting odometry: each Defender's odom frame random-walks by 0.01 m/√s per axis and
# 0.002 rad/√s in yaw (about its current position), as visual-inertial odometry does.
base: paper
odometry:
  drift_position_std: 0.01
  drift_yaw_std: 0.002
# The Defenders are configured for that odometry: seen in a drifting odom frame, Target 1 moves by the
# frame's random walk on top of its own motion, so the Target 1 filter's x, y and z_g process noise is the
# default's (0.01, 0.01, 1e-4 m/√s) combined with the drift's 0.01 m/√s: hypot(0.01, 0.01) = 0.0141 and
# 0.01; θ, ω, v are the defaults (0.1, 0.6, 0.07; the yaw drift's 0.002 rad/√s is negligible beside 0.1).
# Tuning seeds 1000–1019: Phase-1 RMSE 0.0232 m, NEES in band 0.825 (z_g alone raised: 0.0232 m, 0.782;
# the values of an older default, (0.015, 0.015, 0.1, 0.9, 0.1, 0.01): 0.0232 m, 0.753).
defender:
  target_ground:
    process_std: [0.0141, 0.0141, 0.1, 0.6, 0.07, 0.01]
