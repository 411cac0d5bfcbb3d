"""Defender parameters as a ROS 2 ``--params-file`` (``/**: ros__parameters:``), without ROS."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from target_protection.core.params import DefenderParams
from target_protection.core.validation import dotted_to_nested, flatten_dataclass


def ros_value(value: Any) -> Any:
    """A parameter value as ROS holds it (tuples become lists)."""
    return list(value) if isinstance(value, tuple) else value


def params_file_text(params: DefenderParams | None = None) -> str:
    """A ``--params-file`` for all Defenders holding ``params`` (default: every default, i.e.
    ``config/defender.yaml``)."""
    values = {key: ros_value(value) for key, value in flatten_dataclass(params or DefenderParams()).items()}
    header = (
        "# Parameters of every Defender node: defender_node --name d1 --ros-args --params-file config/defender.yaml\n"
        "# Generated from the defaults in target_protection/core/params.py (units and meaning documented there)\n"
        "# by `defender_node --dump-params`; test_ros.py checks that the two agree.\n"
        if params is None else "# Defender parameters of a launch (see target_protection/core/params.py)\n")
    return header + yaml.safe_dump({"/**": {"ros__parameters": dotted_to_nested(values)}}, sort_keys=False,
                                   default_flow_style=None)


def write_params_file(params: DefenderParams, path: Path) -> Path:
    """Write ``params`` as a ``--params-file`` at ``path``; returns ``path``."""
    path.write_text(params_file_text(params))
    return path
