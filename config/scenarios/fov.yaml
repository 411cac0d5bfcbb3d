# "paper" with a 120° horizontal field of view about the body x axis and a 5 m (3D) sensing range.
# The Defenders yaw (defender.yaw, on by default) to keep what they need in view; they are told their
# sensor's field of view so that they can fit a second target in it (core/brain.py, _yaw_setpoint).
base: paper
sensors:
  horizontal_fov: 2.0943951023931953   # 120°, rad
  range_m: 5.0
defender:
  yaw:
    field_of_view: 2.0943951023931953  # the same 120°
