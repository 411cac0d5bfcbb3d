"""ament_python package that also installs with plain pip (console scripts on PATH)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "target_protection"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
        (f"share/{PACKAGE}/config/scenarios", glob("config/scenarios/*.yaml")),
    ],
    # ROS 2 (rclpy, message packages) is deliberately absent: on a ROS machine it comes from apt;
    # here requirements-ros.txt brings the PyPI wheels.
    # mcap: the MCAP reference reader verifies our bags (truncation, CRCs) in io/bag.py.
    install_requires=["numpy>=1.24", "scipy>=1.10", "matplotlib>=3.7", "PyYAML>=6", "rosbags>=0.10", "mcap>=1.2",
                      "tqdm>=4.60"],
    python_requires=">=3.11",
    zip_safe=True,
    maintainer="target_protection developers",
    maintainer_email="target-protection@example.org",
    description="Decentralized UAV swarm protection of a ground target without GPS or communication.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "target-protection = target_protection.cli:main",
            "defender_node = target_protection.ros.defender_node:main",
            "emulator_node = target_protection.ros.emulator_node:main",
        ],
    },
)
