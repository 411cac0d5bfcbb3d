"""ROS 2 Jazzy nodes: thin rclpy wrappers over the core (the only package that imports rclpy)."""
