"""Benchmark helpers: queries split by their direction against the database session."""

from __future__ import annotations

import numpy as np

from lc2_core.evaluation.benchmark import direction_masks
from lc2_core.train.data import Places


def _places(xy: list[tuple[float, float]], yaw_deg: list[float]) -> Places:
    n = len(xy)
    z = np.zeros(n)
    return Places(session=np.array(["s"] * n), image=np.arange(n), scan=np.arange(n),
                  cam_xy=np.asarray(xy, float), cam_yaw=z, lidar_xy=np.asarray(xy, float),
                  lidar_yaw=np.radians(yaw_deg), disparity_variants=np.zeros((n, 1, 2, 2)),
                  variants=np.zeros((n, 1, 1, 2, 2)), crop_yaw_deg=np.zeros(1),
                  camera_yaw_deg=0.0, hfov_deg=90.0)


def test_direction_masks_compare_with_the_nearest_database_place() -> None:
    # database: eastwards along y = 0, then northwards along x = 100
    db = _places([(0, 0), (50, 0), (100, 0), (100, 50)], [0, 0, 90, 90])
    q = _places([(48, 3), (52, -3), (101, 49), (99, 51), (2, 0)], [10, 175, 80, -100, -179])
    masks = direction_masks(q, db)
    np.testing.assert_array_equal(masks["same"], [True, False, True, False, False])
    np.testing.assert_array_equal(masks["opposite"], ~masks["same"])
