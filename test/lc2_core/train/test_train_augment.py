"""Sensor augmentation: sparser LiDARs cut from a dense scan keep their exact rows."""

from __future__ import annotations

import numpy as np

from lc2_core.projection import row_elevations
from lc2_core.sensors import preset
from lc2_core.train.augment import SensorDraw, random_table, subsample


def test_vlp16_from_os1_128_keeps_the_nearest_rows() -> None:
    dense = preset("os1-128")
    img = np.arange(128 * 1024, dtype=np.float32).reshape(128, 1024)
    vlp = preset("vlp-16")
    sub, model = subsample(img, dense, SensorDraw("vlp-16", vlp.elevations_deg, 2))
    assert sub.shape == (16, 512) and model.beams == 16 and model.columns == 512
    # each kept row is the dense row nearest to a VLP-16 beam (0.35 deg apart: within 0.18)
    assert np.abs(model.elevations_deg - vlp.elevations_deg).max() <= 0.18
    src = np.degrees(row_elevations(dense))
    rows = [int(np.abs(src - e).argmin()) for e in model.elevations_deg]
    np.testing.assert_array_equal(sub, img[rows][:, ::2])
    # the rows' elevations are what the model says: no resampling error is introduced
    np.testing.assert_allclose(np.degrees(row_elevations(model)), src[rows], atol=1e-9)


def test_targets_outside_the_source_fov_are_lost() -> None:
    dense = preset("os1-64")  # +-22.5 deg
    img = np.ones((64, 1024), dtype=np.float32)
    _, model = subsample(img, dense, SensorDraw("os0-like", np.linspace(45, -45, 64), 1))
    assert model.fov_up_deg <= 23.0 and model.fov_down_deg >= -23.0
    assert 20 <= model.beams <= 33  # the part of the 1.4 deg table inside +-22.5 deg


def test_random_tables_cover_the_field() -> None:
    rng = np.random.default_rng(0)
    draws = [random_table(rng) for _ in range(200)]
    beams = [d.elevations_deg.size for d in draws]
    names = {d.name for d in draws}
    assert min(beams) <= 20 and max(beams) >= 100
    assert {"vlp-16", "hdl-64e", "custom"} <= names
    tops = [d.elevations_deg.max() for d in draws if d.name == "custom"]
    bottoms = [d.elevations_deg.min() for d in draws if d.name == "custom"]
    assert min(tops) < 8 and max(tops) > 20 and min(bottoms) < -20 and max(bottoms) > -10
    assert {d.column_step for d in draws} == {1, 2}
