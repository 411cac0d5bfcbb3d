# "paper" with a 120° horizontal field of view about the body x axis (the Defender's fixed start
# heading: yaw is not commanded) and a 5 m (3D) sensing range.
base: paper
sensors:
  horizontal_fov: 2.0943951023931953   # 120°, rad
  range_m: 5.0
