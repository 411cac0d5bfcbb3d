"""Decentralized UAV swarm protection of a ground target (ROS-free core + thin ROS 2 nodes)."""
