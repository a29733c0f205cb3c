"""The straight-street point cloud: where its points lie, determinism."""

from __future__ import annotations

import numpy as np

from lc2_core.sim.street import street_points


def test_street_points_lie_on_the_ground_or_the_roadside() -> None:
    pts = street_points(100.0, seed=3, ground_points=5000)
    assert pts.dtype == np.float32 and pts.shape[1] == 3
    ground = pts[:, 2] == 0.0
    assert ground.sum() >= 5000
    walls = pts[~ground]
    # buildings stand 7-14 m off the axis, up to 3.5 m deep either way, 12 m tall at most
    assert np.abs(walls[:, 1]).min() >= 7.0 - 3.0 - 1e-4
    assert np.abs(walls[:, 1]).max() <= 14.0 + 3.0 + 1e-4
    assert walls[:, 2].max() <= 12.0 and walls[:, 0].max() <= 100.0 + 6 + 4
    np.testing.assert_array_equal(pts, street_points(100.0, seed=3, ground_points=5000))

