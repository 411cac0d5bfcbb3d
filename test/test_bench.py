"""The benchmark times the paths it names (its numbers are printed by `bench`, never asserted here)."""

from __future__ import annotations

import pytest

from target_protection.bench import DRIVE_SPEED_M_S, DRIVE_YAW_RATE, _update_us
from target_protection.sim.scenario import load_scenario


@pytest.mark.parametrize(("speed", "yaw_rate"), [(DRIVE_SPEED_M_S, DRIVE_YAW_RATE), (0.0, 0.0)])
def test_update_timing_follows_its_target(speed: float, yaw_rate: float) -> None:
    assert _update_us(load_scenario("paper").defender, speed, yaw_rate, calls=40) > 0.0


def test_update_timing_refuses_a_track_it_lost() -> None:
    # 3 m/s is beyond the filter's max_speed (1 m/s): its fixes are gated and the track re-initialized.
    with pytest.raises(RuntimeError, match="lost the driving target"):
        _update_us(load_scenario("paper").defender, 3.0, DRIVE_YAW_RATE, calls=40)
