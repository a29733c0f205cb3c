"""Sensor presets as data and custom beam tables."""

from __future__ import annotations

import numpy as np
import pytest

from lc2_core.config import SensorConfig
from lc2_core.errors import ConfigError
from lc2_core.sensors import LidarModel, lidar_from_config, load_presets, preset


@pytest.mark.parametrize(("name", "beams", "up", "down", "cols"), [
    ("os1-64", 64, 22.5, -22.5, 1024), ("os1-128", 128, 22.5, -22.5, 1024),
    ("hdl-64e", 64, 2.0, -24.8, 2048), ("vlp-16", 16, 15.0, -15.0, 1800),
])
def test_presets(name: str, beams: int, up: float, down: float, cols: int) -> None:
    lidar = preset(name)
    assert lidar.beams == beams and lidar.columns == cols and lidar.uniform
    assert lidar.fov_up_deg == pytest.approx(up) and lidar.fov_down_deg == pytest.approx(down)


def test_every_preset_loads() -> None:
    for name in load_presets():
        assert preset(name).beams > 0


def test_custom_table_sorted_top_first_and_nonuniform() -> None:
    lidar = lidar_from_config(SensorConfig(preset="custom", beam_elevations_deg=[-10, 5, 0, 2],
                                           columns=512, max_range_m=50.0))
    np.testing.assert_allclose(lidar.elevations_deg, [5, 2, 0, -10])
    assert not lidar.uniform and lidar.columns == 512


def test_errors() -> None:
    with pytest.raises(ConfigError, match="unknown preset 'os2'"):
        preset("os2")
    with pytest.raises(ConfigError, match=r"required when sensor\.preset is custom"):
        lidar_from_config(SensorConfig(preset="custom"))
    with pytest.raises(ConfigError, match=r"in \(-90, 90\)"):
        LidarModel.from_table("x", [95.0], 10, 10.0)
