"""``colcon build`` of the package as a ROS 2 user builds it (scripts/colcon-check), and that the
check fails when the install layout is incomplete (so a passing check means something)."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "scripts" / "colcon-check"

pytestmark = pytest.mark.skipif(shutil.which("colcon", path=str(REPO / ".venv" / "bin")) is None,
                                reason="colcon not installed in .venv (requirements-dev.txt)")


def _check(workspace: Path, script: Path = SCRIPT) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(script), str(workspace)], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "TMPDIR": str(workspace.parent)})


def test_colcon_build_installs_executables_config_and_ament_index(tmp_path: Path) -> None:
    result = _check(tmp_path / "ws")
    assert result.returncode == 0, result.stderr
    install = tmp_path / "ws" / "install" / "target_protection"
    for exe in ("defender_node", "emulator_node"):
        assert os.access(install / "lib" / "target_protection" / exe, os.X_OK)
    assert (install / "share" / "target_protection" / "config" / "defender.yaml").is_file()
    assert (install / "share" / "ament_index" / "resource_index" / "packages" / "target_protection").is_file()
    # Nothing was written into the repository (the sources are copied into the workspace).
    assert not (REPO / "build").exists() and not (REPO / "install").exists()


def test_colcon_check_fails_without_the_ament_index_marker(tmp_path: Path) -> None:
    # A copy of the repository's packaging files without resource/: setup.py's data_files entry
    # for the ament index then fails the build (or, were it skipped, the layout check).
    repo = tmp_path / "repo"
    (repo / "scripts").mkdir(parents=True)
    shutil.copy(SCRIPT, repo / "scripts" / "colcon-check")
    for name in ("setup.py", "setup.cfg", "package.xml"):
        shutil.copy(REPO / name, repo / name)
    shutil.copytree(REPO / "config", repo / "config")
    shutil.copytree(REPO / "target_protection", repo / "target_protection",
                    ignore=shutil.ignore_patterns("__pycache__"))
    (repo / "resource").mkdir()
    (repo / ".venv").symlink_to(REPO / ".venv")
    result = _check(tmp_path / "ws", repo / "scripts" / "colcon-check")
    assert result.returncode != 0
    assert "colcon-check:" in result.stderr
