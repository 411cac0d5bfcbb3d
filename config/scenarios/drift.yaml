# "paper" with drifting odometry: each Defender's odom frame random-walks by 0.01 m/√s per axis and
# 0.002 rad/√s in yaw (about its current position), as visual-inertial odometry does.
base: paper
odometry:
  drift_position_std: 0.01
  drift_yaw_std: 0.002
# The Defenders are configured for that odometry: the Target 1 filter's z_g process noise (default
# 1e-4 m/√s, for drift-free odometry over flat ground) is raised to the vertical drift rate, since the
# ground height seen in a drifting odom frame random-walks with it (the other entries are the defaults).
defender:
  target_ground:
    process_std: [0.015, 0.015, 0.1, 0.9, 0.1, 0.01]
