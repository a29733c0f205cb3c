"""The camera-defined input frame: known geometry lands on known rows for any beam table."""

from __future__ import annotations

import numpy as np
import pytest

from lc2_core.config import CameraConfig
from lc2_core.frame import InputFrame, camera_from_config, disparity_input, range_inputs
from lc2_core.projection import row_elevations
from lc2_core.sensors import LidarModel, preset

FRAME = InputFrame(32, 128, (22.5, -22.5))
# the camera at the LiDAR's origin, looking along its x axis
CAM = camera_from_config(CameraConfig(width=320, height=256, hfov_deg=90.0,
                                      extrinsic_xyz_m=[0.0, 0.0, 0.0]))
TABLES = {"os1-64": preset("os1-64"), "vlp-16": preset("vlp-16"),
          "hdl-64e": preset("hdl-64e"),
          "custom-32": LidarModel.from_table("custom", np.linspace(10.0, -20.0, 32) ** 1,
                                             1024, 120.0)}


def _wall(lidar: LidarModel, columns: int, top_deg: float, near_box: bool = False
          ) -> np.ndarray:
    """Range image of a wall x = 10 m whose top edge is at elevation ``top_deg`` seen
    straight ahead (z = 10 tan(top)); optionally a box x = 5 m over |y| < 1, |z| < 0.5."""
    el = row_elevations(lidar)[:, None]
    az = np.pi * (1.0 - (2.0 * np.arange(columns) + 1.0) / columns)[None, :]
    dx = np.cos(el) * np.cos(az)
    dy = np.cos(el) * np.sin(az)
    dz = np.sin(el) * np.ones_like(az)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(dx > 1e-6, 10.0 / dx, 0.0)
        rng = np.where((dx > 1e-6) & (t * dz <= 10 * np.tan(np.radians(top_deg))), t, 0.0)
        if near_box:
            tb = np.where(dx > 1e-6, 5.0 / dx, 0.0)
            hit = (dx > 1e-6) & (np.abs(tb * dy) < 1.0) & (np.abs(tb * dz) < 0.5)
            rng = np.where(hit, tb, rng)
    return rng.astype(np.float32)


def _row_of(elev_deg: float) -> float:
    top, bottom = np.tan(np.radians(FRAME.band_deg))
    return (top - np.tan(np.radians(elev_deg))) / (top - bottom) * FRAME.height


@pytest.mark.parametrize("name", sorted(TABLES))
def test_wall_edge_lands_on_its_row_and_unseen_rows_are_invalid(name: str) -> None:
    lidar = TABLES[name]
    top_deg = -5.0  # the wall's top edge, inside every table's FoV
    x = range_inputs(_wall(lidar, lidar.columns, top_deg), lidar, CAM, FRAME, [0.0])[0]
    # the wall fills rows from its top edge (a horizontal line: the wall faces the camera)
    # down to the LiDAR's lowest beam; at the centre column that is the beam's elevation
    # (towards the image's sides the pinhole maps it lower). A beam gap of the sparsest
    # table is under 2 input rows.
    first = np.flatnonzero((x > 0).mean(axis=1) > 0.9).min()
    centre = np.flatnonzero(x[:, 63:65].all(axis=1))
    assert abs(first - _row_of(top_deg)) <= 1.5, (first, _row_of(top_deg))
    assert abs(centre.min() - _row_of(top_deg)) <= 1.5
    expect_last = min(_row_of(lidar.fov_down_deg), FRAME.height) - 1
    last = centre.max()
    assert abs(last - expect_last) <= 1.5, (last, expect_last)
    # above the edge is sky: nothing; below the LiDAR's FoV nothing either (invalid: the
    # input domain keeps 0 for "no return", never a zero depth as a value)
    assert not x[: int(np.floor(_row_of(top_deg))) - 1].any()
    assert not x[int(np.ceil(expect_last)) + 2:, 63:65].any()
    # a fronto-parallel wall has one z-depth: one normalised value
    np.testing.assert_allclose(x[first + 1:last], x[first + 1, 64], rtol=1e-3)


def test_two_lidars_agree_where_both_see() -> None:
    a, b = TABLES["os1-64"], TABLES["vlp-16"]
    xa = range_inputs(_wall(a, a.columns, 40.0, near_box=True), a, CAM, FRAME, [0.0])[0]
    xb = range_inputs(_wall(b, b.columns, 40.0, near_box=True), b, CAM, FRAME, [0.0])[0]
    both = (xa > 0) & (xb > 0)
    assert both.mean() > 0.5
    assert np.abs(xa[both] - xb[both]).mean() < 0.02
    # the box (nearer: larger normalised disparity) is where it should be in both
    assert xa[16, 64] > 1.5 * xa[16, 5] and xb[16, 64] > 1.5 * xb[16, 5]
    # VLP-16 sees +-15 deg: the band's outer rows stay invalid, the OS1-64 fills them
    assert not xb[0].any() and xa[1].all()


def test_camera_mount_height_is_followed() -> None:
    """A camera 0.5 m above the LiDAR sees the wall's edge lower in its image."""
    lidar = TABLES["os1-64"]
    high = camera_from_config(CameraConfig(width=320, height=256, hfov_deg=90.0,
                                           extrinsic_xyz_m=[0.0, 0.0, 0.5]))
    pano = _wall(lidar, lidar.columns, 0.0)  # edge at z = 0
    x = range_inputs(pano, lidar, high, FRAME, [0.0])[0]
    first = np.flatnonzero((x > 0).mean(axis=1) > 0.9).min()
    want = _row_of(np.degrees(np.arctan(-0.5 / 10.0)))  # 0.5 m below the eye at 10 m
    assert abs(first - want) <= 1.5, (first, want)


def test_sky_stays_invalid_for_a_wide_lidar_above_the_camera() -> None:
    """A +-45 deg LiDAR 0.1 m above and behind the camera sees the direction of the camera
    centre itself (45 deg down): a sky ray must stay without return, not take the range of
    the ground there (it did: the inputs of two LiDARs agreed at 0.85, not 0.99)."""
    wide = LidarModel.from_table("os0-like", np.linspace(45.0, -45.0, 64), 1024, 120.0)
    below = camera_from_config(CameraConfig(width=320, height=256, hfov_deg=90.0,
                                            extrinsic_xyz_m=[0.1, 0.0, -0.1]))
    pano = _wall(wide, wide.columns, -5.0)
    el = row_elevations(wide)
    pano[el < np.radians(-40.0)] = 1.5  # the ground right below the sensor
    x = range_inputs(pano, wide, below, FRAME, [0.0])[0]
    edge = _row_of(np.degrees(np.arctan((10 * np.tan(np.radians(-5.0)) + 0.1) / 9.9)))
    assert not x[: int(np.floor(edge)) - 1].any()  # sky above the wall's edge
    assert x[int(np.ceil(edge)) + 1:, 63:65].all()  # the wall below it


def test_turned_views_and_pitch() -> None:
    lidar = TABLES["os1-64"]
    pano = _wall(lidar, lidar.columns, -5.0)
    ahead, behind = range_inputs(pano, lidar, CAM, FRAME, [0.0, 180.0])
    assert ahead.any() and not behind.any()  # the wall is only in front
    up = camera_from_config(CameraConfig(width=320, height=256, hfov_deg=90.0, pitch_deg=5.0,
                                         extrinsic_xyz_m=[0.0, 0.0, 0.0]))
    x = range_inputs(pano, lidar, up, FRAME, [0.0])[0]
    first = np.flatnonzero((x > 0).mean(axis=1) > 0.9).min()
    # pitched up by 5 deg, the edge at -5 deg sits 10 deg below the optical axis (centre)
    assert abs(first - _row_of(-10.0)) <= 1.5


def test_disparity_band_rows_and_padding() -> None:
    disp = np.tile(np.linspace(1.0, 2.0, 256, dtype=np.float32)[:, None], (1, 320))
    x = disparity_input(disp, CAM, FRAME)
    assert x.shape == (32, 128) and (x > 0).all()  # +-22.5 deg lies inside +-38.7 deg
    # a narrow camera (vertical FoV +-14 deg): the band's outer rows are padding
    narrow = camera_from_config(CameraConfig(width=320, height=80, hfov_deg=90.0))
    y = disparity_input(disp[:80], narrow, FRAME)
    assert not y[0].any() and not y[-1].any() and y[16].all()
    # the band's rows in a half-size image of the same camera: the same fractions
    t_full, b_full = FRAME.band_rows(CAM, 256)
    t_half, b_half = FRAME.band_rows(CAM, 128)
    assert t_half == pytest.approx(t_full / 2) and b_half == pytest.approx(b_full / 2)


@pytest.mark.parametrize("name", ["os1-64", "vlp-16", "hdl-64e"])
def test_coverage_is_the_lidars_fov_and_cuts_the_camera_input(name: str) -> None:
    from lc2_core.frame import coverage

    lidar = TABLES[name]
    mask = coverage(lidar, CAM, FRAME)
    rows = np.flatnonzero(mask[:, 63:65].all(axis=1))  # the centre columns
    want_top = max(_row_of(lidar.fov_up_deg), 0.0)
    want_bottom = min(_row_of(lidar.fov_down_deg), FRAME.height)
    assert abs(rows.min() - want_top) <= 1.0 and abs(rows.max() + 1 - want_bottom) <= 1.0
    # the camera input keeps exactly the covered pixels of a fully valid image
    disp = np.ones((256, 320), dtype=np.float32)
    x = disparity_input(disp, CAM, FRAME, lidar=lidar)
    np.testing.assert_array_equal(x > 0, mask)
    # and the scan of a wall filling the view is valid where the mask says (the LiDAR's
    # own beams cover the same rows)
    wall = _wall(lidar, lidar.columns, 80.0)
    r = range_inputs(wall, lidar, CAM, FRAME, [0.0])[0]
    assert ((r > 0) == mask).mean() > 0.97
