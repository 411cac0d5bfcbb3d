"""ROS-free core: estimation, control and mission logic of one Defender.

Nothing in this package imports ROS, reads a clock or knows about other Defenders' internals:
every function takes arrays and times (seconds) and returns arrays.
"""
