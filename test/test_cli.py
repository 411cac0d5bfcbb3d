"""The command line's contract (``target-protection``, the node executables and ``scripts/demo``):
options checked before anything is written, ``--force`` and ``DIR/bag``, exit statuses, help texts.

Ground truth: the documented rules (module docstring of :mod:`target_protection.cli` and the help).
Nothing here starts ROS: the ROS launches (``swarm``, ``replay``, ``bench --ros``) are replaced by
fakes that record a short headless run into ``DIR/bag`` the way the real ones do, so what is tested
is the command line around them. Every run is a fraction of a second of sim time.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from target_protection import cli
from target_protection.io.bag import BagError, BagRecorder

REPO = Path(__file__).resolve().parents[1]
TINY = {"duration_s": 0.2, "intruder.attack_start_s": 0.1}
BASE = [f"--param={key}={value}" for key, value in TINY.items()]  # a cheap valid run


def _main(capsys: pytest.CaptureFixture[str], argv: list[str]) -> tuple[int, str]:
    """``cli.main`` in-process: (exit status, stderr); never a traceback."""
    status = cli.main(argv)
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err + captured.out
    return status, captured.err


# ============================================================================================ --force and DIR/bag


def test_a_bag_recorder_overwrites_only_when_asked(tmp_path: Path) -> None:
    path = tmp_path / "bag"
    BagRecorder(path, ["d1"], "unit", 5).close()
    with pytest.raises(BagError, match="exists"):
        BagRecorder(path, ["d1"], "unit", 6)
    with BagRecorder(path, ["d1"], "unit", 7, overwrite=True):
        pass
    metadata = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert metadata["custom_data"]["target_protection.seed"] == "7"
    assert len(list(path.glob("*.mcap"))) == 1


# ============================================================================================ NaN in --param

@pytest.mark.parametrize("value", ["nan", "NaN", "inf", "-Infinity"])
def test_nan_and_inf_are_refused_with_their_yaml_spelling(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                                          value: str) -> None:
    status, err = _main(capsys, ["simulate", *BASE, "--param", f"sensors.noise_std={value}", "--no-figures",
                                 "--out", str(tmp_path / "o")])
    assert status == 2 and "sensors.noise_std" in err and ".nan" in err and ".inf" in err, err
    assert not (tmp_path / "o").exists()


def test_other_strings_get_no_nan_hint(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    status, err = _main(capsys, ["simulate", *BASE, "--param", "sensors.noise_std=fast", "--no-figures",
                                 "--out", str(tmp_path / "o")])
    assert status == 2 and "must be a number" in err and ".nan" not in err
