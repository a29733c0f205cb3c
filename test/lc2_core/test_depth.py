"""The shared disparity domain: scale invariance, invalid handling, masked resize."""

from __future__ import annotations

import numpy as np
import pytest

from lc2_core.config import DepthConfig
from lc2_core.depth import normalised_disparity, pinhole_intrinsics, resize_masked, zdepth_to_range


def test_scale_free_and_near_is_large() -> None:
    rng = np.random.default_rng(1)
    depth = rng.uniform(2, 60, (32, 64)).astype(np.float32)
    depth[0, :5] = 0  # no return
    a = normalised_disparity(depth)
    b = normalised_disparity(depth * 1.37, DepthConfig(max_depth_m=200))
    np.testing.assert_allclose(a, b, rtol=1e-5)
    assert np.all(a[0, :5] == 0) and np.all(a[depth > 0] > 0) and a.max() <= 1.0
    # nearer pixel -> larger value (until the clip)
    flat = depth.ravel()
    i, j = np.argsort(flat)[10], np.argsort(flat)[-10]
    assert a.ravel()[i] > a.ravel()[j]


def test_median_maps_to_one_over_clip_and_range_limits() -> None:
    depth = np.array([[10.0, 20.0, 40.0, 0.1, np.nan, 500.0]], np.float32)
    out = normalised_disparity(depth, DepthConfig(clip=4.0))
    # valid inverse depths 0.1, 0.05, 0.025 -> median 0.05
    np.testing.assert_allclose(out[0, :3], [2 / 4, 1 / 4, 0.5 / 4], rtol=1e-6)
    assert np.all(out[0, 3:] == 0)


def test_unscaled_disparity_input_matches_depth_input() -> None:
    depth = np.linspace(3, 50, 200, dtype=np.float32).reshape(10, 20)
    disp = 7.0 / depth  # a monocular network's disparity: unknown scale
    np.testing.assert_allclose(normalised_disparity(disp, already_inverse=True),
                               normalised_disparity(depth), rtol=1e-5)


def test_batch_normalised_per_image() -> None:
    imgs = np.stack([np.full((4, 4), 5.0), np.full((4, 4), 50.0)]).astype(np.float32)
    out = normalised_disparity(imgs)
    np.testing.assert_allclose(out, 0.25)


def test_zdepth_to_range_on_the_optical_axis_and_edge() -> None:
    k = pinhole_intrinsics(640, 480, 90.0)
    z = np.full((480, 640), 10.0, np.float32)
    r = zdepth_to_range(z, k)
    assert r[240, 320] == pytest.approx(10.0, rel=1e-3)
    # the right edge of a 90-deg camera is 45 deg off axis: range = z * sqrt(2)
    assert r[240, 639] == pytest.approx(10.0 * np.sqrt(2), rel=5e-3)


def test_resize_masked_ignores_holes() -> None:
    img = np.zeros((4, 4), np.float32)
    img[:, :2] = 2.0
    img[0, 0] = 0.0  # a hole inside the valid block
    out = resize_masked(img, 2, 2)
    np.testing.assert_allclose(out, [[2.0, 0.0], [2.0, 0.0]])
    up = resize_masked(np.array([[1.0, 3.0]], np.float32), 1, 4)
    assert up.shape == (1, 4) and np.all(up > 0)
