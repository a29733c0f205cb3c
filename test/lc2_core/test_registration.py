"""Scan-to-image registration on a street rendered by the simulator's ray caster: the image
from a camera at the origin, the scan from a query pose a known offset away."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from lc2_core.config import CameraConfig, RegistrationConfig, SimConfig
from lc2_core.dataset import range_image_points
from lc2_core.errors import RegistrationError
from lc2_core.registration import (
    Registration,
    calibrate_disparity,
    image_structure,
    register_loop,
    register_structure,
    registered_target,
    scan_structure,
)
from lc2_core.sensors import preset
from lc2_core.sim.raycast import BOX, Prims
from lc2_core.sim.sensors import camera_model, camera_rig, render_depth, render_scan

SENSOR_H = 1.8  # LiDAR height; the camera sits 0.1 m lower (the default rig)


def _boxes(spec: list[tuple[float, float, float, float, float]]) -> Prims:
    """Axis-aligned boxes (cx, cy, half_x, half_y, height)."""
    a = np.asarray(spec, dtype=np.float64)
    n = len(a)
    return Prims(np.full(n, BOX, np.int8), a[:, :2], a[:, 2:4], np.zeros(n), np.zeros(n),
                 a[:, 4], np.full(n, 0.5, np.float32), np.zeros(n, np.int16))


# A street along x: facades at y = +7 and y = -6 with gaps (side streets), parked cars and a
# kiosk, so that the scene is not the same everywhere along the street.
STREET = _boxes([
    (-20.0, 7.5, 14.0, 0.5, 9.0), (22.0, 7.5, 12.0, 0.5, 12.0), (60.0, 7.5, 18.0, 0.5, 8.0),
    (-10.0, -6.5, 20.0, 0.5, 10.0), (30.0, -6.5, 10.0, 0.5, 7.0), (65.0, -6.5, 15.0, 0.5, 9.0),
    (6.0, 5.2, 2.2, 0.9, 1.5), (17.0, -4.2, 2.2, 0.9, 1.5), (28.0, 5.0, 1.0, 1.0, 2.5),
    (-4.0, -4.3, 2.2, 0.9, 1.5), (40.0, 5.3, 2.2, 0.9, 1.5),
])


def _pose(x: float, y: float, yaw: float, z: float = SENSOR_H) -> np.ndarray:
    t = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    t[:2, :2] = [[c, -s], [s, c]]
    t[:3, 3] = [x, y, z]
    return t


@pytest.fixture(scope="module")
def rig():
    return camera_rig(camera_model(CameraConfig(), 0.5))


@pytest.fixture(scope="module")
def lidar():
    return preset("os1-64")


def _disparity(rig, scale: float = 1.3, gamma: float = 0.08) -> np.ndarray:
    """Monocular-like disparity of the camera at the origin looking along +x: the true
    depth compressed (depth^(1 - gamma)) and scaled by an unknown factor."""
    depth = render_depth(STREET, _pose(0.0, 0.0, 0.0), rig, 150.0)
    out = np.zeros_like(depth)
    np.divide(1.0, scale * depth ** (1.0 - gamma), out=out, where=depth > 0)
    return out


def _scan(lidar, pose: np.ndarray) -> np.ndarray:
    rng_m, inten = render_scan(STREET, pose, lidar, SimConfig(), None)
    pts, _ = range_image_points(rng_m, inten, lidar)
    return pts


def test_calibration_recovers_scale_and_compression(rig):
    k = rig.model.K
    disp = _disparity(rig, scale=1.3, gamma=0.08)
    cal = calibrate_disparity(disp, k, 1.7)
    assert cal is not None and cal.residual < 0.01
    # log z = (log(1/disp) - log 1.3) / 0.92
    assert cal.a == pytest.approx(1 / 0.92, abs=0.01)
    assert cal.b == pytest.approx(-math.log(1.3) / 0.92, abs=0.03)
    truth = render_depth(STREET, _pose(0.0, 0.0, 0.0), rig, 150.0)
    ok = truth > 0
    est = np.exp(cal.a * -np.log(disp[ok]) + cal.b)
    assert np.median(np.abs(est / truth[ok] - 1)) < 0.02


def test_calibration_needs_road_pixels(rig):
    assert calibrate_disparity(np.zeros((256, 320)), rig.model.K, 1.7) is None


def test_structure_points_lie_on_the_facades(rig):
    cfg = RegistrationConfig()
    disp = _disparity(rig)
    cal = calibrate_disparity(disp, rig.model.K, cfg.camera_height_m)
    pts = image_structure(disp, rig.model.K, cal, cfg, rig.model.T_lidar_camera[:3, :3])
    assert len(pts) > 1000
    facade = np.abs(pts[:, 0] - 30) < 5  # 25-35 m ahead: the facades only (no cars there)
    ys = pts[facade, 1]
    assert np.median(ys[ys > 0]) == pytest.approx(7.0, abs=0.3)
    assert np.median(ys[ys < 0]) == pytest.approx(-6.0, abs=0.3)
    assert pts[:, 0].max() < cfg.max_depth_m


def test_scan_structure_finds_the_road_itself(lidar):
    cfg = RegistrationConfig()
    pts = _scan(lidar, _pose(0.0, 0.0, 0.0))
    low = scan_structure(pts, cfg)
    # the same structure whatever the mounting height: the road is estimated from the scan
    raised = scan_structure(pts + np.array([0.0, 0.0, 5.0]), cfg)
    assert len(low) > 1000 and len(raised) == len(low)
    assert not np.any(np.abs(low[:, 1]) < 3.25)  # nothing on the road (cars start at 3.3 m)
    assert len(scan_structure(np.zeros((0, 3)), cfg)) == 0


@pytest.mark.parametrize(("along", "across", "yaw_deg"), [(2.0, 1.5, 3.0), (-3.0, -2.0, -4.0),
                                                           (0.0, 0.0, 0.0)])
def test_register_loop_measures_the_offset(rig, lidar, along, across, yaw_deg):
    cfg = RegistrationConfig()
    scan = _scan(lidar, _pose(along, across, math.radians(yaw_deg)))
    reg = register_loop(_disparity(rig), rig.model.K, scan, [0.0, math.pi], cfg,
                        rig.model.T_lidar_camera[:3, :3])
    assert reg.ok, reg
    # the image's camera is at (0.1, 0): the query LiDAR is `across` to its left
    assert reg.across_m == pytest.approx(across, abs=0.3)
    assert math.degrees(reg.yaw_rad) == pytest.approx(-yaw_deg, abs=1.5)
    assert reg.score_m < 0.3


def test_register_loop_query_driving_the_other_way(rig, lidar):
    """The query faces the camera (it drives against the database): yaw prior pi."""
    cfg = RegistrationConfig()
    scan = _scan(lidar, _pose(6.0, -1.5, math.pi))
    reg = register_loop(_disparity(rig), rig.model.K, scan, [0.0, math.pi], cfg,
                        rig.model.T_lidar_camera[:3, :3])
    assert reg.ok and reg.across_m == pytest.approx(-1.5, abs=0.3)
    assert abs(math.degrees(reg.yaw_rad)) == pytest.approx(180.0, abs=1.5)


def test_register_loop_refuses_what_it_cannot_fit(rig, lidar):
    cfg = RegistrationConfig()
    k = rig.model.K
    disp = _disparity(rig)
    scan = _scan(lidar, _pose(0.0, 0.0, 0.0))
    assert register_loop(np.zeros_like(disp), k, scan, [0.0], cfg).reason == "calibration"
    assert register_loop(disp, k, scan[:10], [0.0], cfg).reason == "scan_points"
    # another street (facades elsewhere): the fit is poor and not used
    other = scan + np.array([0.0, 9.0, 0.0])
    strict = replace(cfg, across_search_m=0.5)
    bad = register_loop(disp, k, other, [0.0], strict)
    assert not bad.ok and bad.reason == "score"
    with pytest.raises(RegistrationError, match="principal point"):
        register_loop(disp[:100, :100], k, scan, [0.0], cfg)
    with pytest.raises(RegistrationError, match="3 x 3"):
        register_loop(disp, np.eye(2), scan, [0.0], cfg)
    with pytest.raises(RegistrationError, match="N x 3"):
        register_loop(disp, k, scan[:, :2], [0.0], cfg)


def test_search_respects_the_across_bound():
    cfg = replace(RegistrationConfig(), across_search_m=1.0, along_search_m=1.0)
    line = np.stack([np.linspace(2, 30, 200), np.full(200, 5.0)], axis=1)
    along, across, _, _ = register_structure(line, line + np.array([0.0, -3.0]), [0.0], cfg)
    assert abs(across) <= 1.0 + 1e-9 and abs(along) <= 1.0 + 1e-9
    with pytest.raises(RegistrationError, match="no image structure"):
        register_structure(np.zeros((0, 2)), line, [0.0], cfg)
    with pytest.raises(RegistrationError, match="N x 2"):
        register_structure(line, np.zeros((5, 3)), [0.0], cfg)


def test_registered_target_moves_across_the_view_only():
    reg = Registration(True, "ok", along_m=4.0, across_m=2.0, yaw_rad=0.0, score_m=0.1)
    geotag = np.array([10.0, 20.0, 1.0])
    # image heading +y (north): "left" is -x
    np.testing.assert_allclose(registered_target(geotag, math.pi / 2, reg), [8.0, 20.0, 1.0],
                               atol=1e-12)
    np.testing.assert_allclose(registered_target(geotag, 0.0, reg), [10.0, 22.0, 1.0])
    np.testing.assert_allclose(registered_target(geotag, math.nan, reg), geotag)
    np.testing.assert_allclose(registered_target(geotag, 0.0, replace(reg, ok=False)), geotag)
