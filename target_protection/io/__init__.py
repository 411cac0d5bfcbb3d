"""ROS-free I/O of the system's ROS 2 interface.

* :mod:`~target_protection.io.topics`: the single table of topics, types, QoS and frames (SPEC §8).
* :mod:`~target_protection.io.messages`: core types ↔ messages, for rosbags' and rclpy's classes alike.
* :mod:`~target_protection.io.bag`: rosbag2/MCAP recording of headless runs, and reading any bag with
  our topics back into a RunLog, into Defender inputs, or through an offline replay.

The submodules are imported explicitly (``from target_protection.io.bag import read_log``) so that
reading the topic table pulls in neither rosbags nor the simulator.
"""
