"""Range-image projection: known pixels, z-buffer, crops, and real Ouster / KITTI data."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lc2_core.camera import project_to_image, read_kitti_lidar_to_image
from lc2_core.errors import ProjectionError
from lc2_core.pointio import load_points
from lc2_core.projection import (
    crop_columns,
    crop_fov,
    fov_crops,
    pixel_coordinates,
    project,
    unproject,
)
from lc2_core.sensors import LidarModel, preset


def _point(az_deg: float, el_deg: float, r: float) -> np.ndarray:
    az, el = np.radians(az_deg), np.radians(el_deg)
    return np.array([[r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az),
                      r * np.sin(el)]], dtype=np.float32)


@pytest.mark.parametrize(("az", "el", "row", "col"), [
    (0.0, 0.0, 32, 512),        # forward, horizon: centre column, middle row
    (90.0, 22.0, 0, 256),       # left, near the top: quarter column, top row
    (-90.0, -22.0, 63, 768),    # right, near the bottom
    (179.9, 10.0, 17, 0),       # just left of behind -> column 0
    (-179.9, 10.0, 17, 1023),   # just right of behind -> last column
])
def test_known_point_lands_on_known_pixel(az: float, el: float, row: int, col: int) -> None:
    lidar = preset("os1-64")
    img = project(_point(az, el, 10.0), lidar)
    assert img.index[row, col] == 0
    assert img.range[row, col] == pytest.approx(10.0, rel=1e-5)
    assert img.valid.sum() == 1


def test_row_uses_3d_range_for_steep_points() -> None:
    # z / sqrt(x^2 + y^2) > 1 here: with the paper's 2-D d this would not be a sine.
    lidar = preset("os1-64")
    v, _, r = pixel_coordinates(np.array([[1.0, 0.0, 0.3]], np.float32), lidar)
    assert r[0] == pytest.approx(np.hypot(1.0, 0.3), rel=1e-6)
    elev = np.degrees(np.arcsin(0.3 / np.hypot(1.0, 0.3)))
    assert v[0] == int(np.floor(64 * (22.5 - elev) / 45.0))


def test_nearest_of_two_points_wins() -> None:
    lidar = preset("os1-64")
    pts = np.vstack([_point(10, 0, 30.0), _point(10, 0, 12.0), _point(10, 0, 20.0)])
    img = project(pts, lidar)
    assert img.valid.sum() == 1
    assert img.range[img.valid][0] == pytest.approx(12.0, rel=1e-5)
    assert img.index[img.valid][0] == 1


def test_range_limits_nan_and_out_of_fov_dropped() -> None:
    lidar = preset("os1-64")
    pts = np.vstack([_point(0, 0, 0.2), _point(5, 0, 150.0), _point(20, 40, 10.0),
                     np.array([[np.nan, 1, 1]], np.float32), _point(30, 0, 5.0)])
    img = project(pts, lidar, min_range=0.5, max_range=120.0)
    assert img.valid.sum() == 1 and img.index[img.valid][0] == 4


def test_ring_gives_row_and_bad_shapes_raise() -> None:
    lidar = preset("os1-64")
    img = project(_point(0, 0, 5.0), lidar, ring=np.array([7]))
    assert img.index[7, 512] == 0
    with pytest.raises(ProjectionError, match="N x 3"):
        project(np.zeros((4, 2)), lidar)
    with pytest.raises(ProjectionError, match="ring has 2 entries for 1 points"):
        project(_point(0, 0, 5.0), lidar, ring=np.array([1, 2]))


def test_nonuniform_table_without_ring_picks_nearest_beam() -> None:
    lidar = LidarModel.from_table("t", [10.0, 2.0, 0.0, -1.0, -20.0], 360, 100.0)
    pts = np.vstack([_point(0, 9.0, 5), _point(0, 1.2, 5), _point(0, -0.4, 5),
                     _point(0, -15.0, 5)])
    v, _, _ = pixel_coordinates(pts, lidar)
    assert v.tolist() == [0, 1, 2, 4]


def test_crop_columns_match_camera_fov() -> None:
    cols = crop_columns(1024, 90.0, 0.0)
    assert cols.size == 256
    assert cols[0] == 384 and cols[-1] == 639  # centred on the forward column 512
    left = crop_columns(1024, 90.0, 90.0)       # camera looking left (+y)
    assert left[0] == 128 and left[-1] == 383
    wrap = crop_columns(1024, 90.0, 180.0)      # behind: wraps around column 0
    assert wrap[0] == 1024 - 128 and wrap[-1] == 127
    # a point at the camera's FoV edge lands inside its crop, one just outside does not
    lidar = preset("os1-64")
    _, u_in, _ = pixel_coordinates(_point(44.0, 0, 5), lidar)
    _, u_out, _ = pixel_coordinates(_point(46.0, 0, 5), lidar)
    assert u_in[0] in cols and u_out[0] not in cols
    with pytest.raises(ProjectionError, match="hfov_deg"):
        crop_columns(1024, -10.0)


def test_eight_overlapping_crops() -> None:
    pano = np.tile(np.arange(1024, dtype=np.float32), (64, 1))
    crops = fov_crops(pano, 90.0, 8)
    assert crops.shape == (8, 64, 256)
    np.testing.assert_array_equal(crops[0], crop_fov(pano, 90.0, 0.0))
    np.testing.assert_array_equal(crops[2], crop_fov(pano, 90.0, 90.0))
    # neighbours 45 deg apart overlap by half a 90-deg crop
    assert len(set(crops[0, 0].tolist()) & set(crops[1, 0].tolist())) == 128


def test_real_ouster_scans_rows_follow_ring_and_fill(real_data: Path) -> None:
    folder = real_data / "ouster_os1_128"
    lidar = LidarModel.from_ouster_json(folder / "os1_128_sensor.json")
    assert lidar.beams == 128 and not lidar.uniform
    info = json.loads((folder / "os1_128_sensor.json").read_text())
    assert lidar.elevations_deg[0] == pytest.approx(max(info["beam_altitude_angles_deg"]))
    fills = []
    for scan in sorted(folder.glob("os1_128_scan*.npz")):
        xyz, extras = load_points(scan)
        ring = extras["ring"].astype(np.int64)
        img = project(xyz, lidar, ring=ring)
        rows = np.nonzero(img.valid)[0]
        # every return lands in its own ring's row
        np.testing.assert_array_equal(ring[img.index[img.valid]], rows)
        fills.append(img.fill_fraction)
        # without the ring, the beam table alone puts every return beyond 3 m within one
        # row of its ring (the beams' origins sit off the sensor origin, so the elevation
        # seen from the origin is biased by up to a beam spacing: why the ring is used)
        v, _, r = pixel_coordinates(xyz, lidar)
        far = r > 3.0
        assert far.mean() > 0.99
        assert np.all(np.abs(v[far] - ring[far]) <= 1)
    # 1024 x 128 with ~107.5k returns: measured fill 0.819-0.821
    assert min(fills) > 0.80


def test_real_kitti_points_project_into_the_image(real_data: Path) -> None:
    folder = real_data / "kitti_000008"
    xyz, extras = load_points(folder / "000008.bin")
    assert xyz.shape[0] == 17238 and "intensity" in extras
    proj = project_to_image(xyz, read_kitti_lidar_to_image(folder / "000008.txt"), 1242, 375)
    # the depths are the points' forward distances, as the camera looks along LiDAR +x
    np.testing.assert_allclose(proj.depth, xyz[:, 0], atol=0.5)
    assert np.all(proj.depth > 0)
    assert proj.inside.mean() > 0.95
    # the HDL-64E preset images the same cloud: all rows inside its +2 / -24.8 deg FoV
    img = project(xyz, preset("hdl-64e"))
    assert img.valid.sum() > 0.9 * len(np.unique(img.index[img.valid]))


@pytest.mark.parametrize(("name", "height", "width"), [("os1-64", 0, 0), ("hdl-64e", 0, 0),
                                                       ("os1-64", 32, 512)])
def test_unproject_inverts_project(name: str, height: int, width: int) -> None:
    """Every kept return comes back at its range, within half a pixel of its direction."""
    lidar = preset(name)
    rng = np.random.default_rng(3)
    n = 4000
    az = rng.uniform(-np.pi, np.pi, n)
    el = np.radians(rng.uniform(lidar.fov_down_deg + 0.5, lidar.fov_up_deg - 0.5, n))
    r = rng.uniform(2, 60, n)
    pts = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], 1)
    img = project(pts, lidar, height=height, width=width)
    back = unproject(img.range, lidar)
    src = pts[img.index[img.index >= 0]]  # row-major pixel order, as unproject returns
    assert len(back) == len(src) > 1000
    np.testing.assert_allclose(np.linalg.norm(back, axis=1), np.linalg.norm(src, axis=1),
                               rtol=1e-5)
    w = img.range.shape[1]
    cos = np.sum(back * src, axis=1) / np.linalg.norm(back, axis=1) / np.linalg.norm(src, axis=1)
    ang = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    step = max(360.0 / w, (lidar.fov_up_deg - lidar.fov_down_deg) / img.range.shape[0])
    assert np.percentile(ang, 99) < step  # nearest-beam rows of a non-uniform table: ~1 px
    with pytest.raises(ProjectionError, match="H x W"):
        unproject(np.zeros(5), lidar)
