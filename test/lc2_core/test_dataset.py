"""Dataset folder: write, read back, recover points exactly, refuse broken folders."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lc2_core.dataset import (
    CameraModel,
    DatasetError,
    DatasetWriter,
    Geotags,
    beam_directions,
    open_dataset,
)
from lc2_core.depth import pinhole_intrinsics
from lc2_core.geometry import yaw_matrix
from lc2_core.projection import project
from lc2_core.sensors import preset
from lc2_core.trajectory import Trajectory

ORIGIN = (36.37, 127.36, 60.0)


def _camera() -> CameraModel:
    t = np.eye(4)
    t[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]  # optical z = lidar x
    return CameraModel(32, 24, pinhole_intrinsics(32, 24, 90.0), t, 90.0)


def _write(path: Path, n: int = 5, m: int = 2, seed: int = 0) -> dict[str, np.ndarray]:
    lidar = preset("vlp-16")
    rng = np.random.default_rng(seed)
    rimg = rng.uniform(1, 60, (n, lidar.beams, lidar.columns)).astype(np.float16)
    rimg[rng.random(rimg.shape) < 0.3] = 0
    inten = rng.integers(0, 255, rimg.shape, dtype=np.uint8)
    disp = rng.random((m, 24, 32)).astype(np.float16)
    depth = rng.uniform(1, 50, (m, 24, 32)).astype(np.float16)
    stamps = np.arange(n) * 0.1 + 100.0
    gt = Trajectory(stamps, np.stack([yaw_matrix(0.1 * i, (i, 2 * i, 1.8)) for i in range(n)]))
    odom = Trajectory(stamps, np.stack([yaw_matrix(0.0, (i, 0, 0)) for i in range(n)]))
    idx = np.array([0, 3])[:m]
    tags = Geotags(stamps[idx], np.tile(ORIGIN, (m, 1)), gt.positions[idx],
                   np.array([0.5, np.nan])[:m])
    cam_gt = Trajectory(stamps[idx], gt.poses[idx])
    with DatasetWriter(path, lidar=lidar, camera=_camera(), origin=ORIGIN, seed=seed) as w:
        w.write_session("day2", "day", range_images=rimg, intensity=inten, disparity=disp,
                        depth_gt=depth, scan_stamps=stamps, gt=gt, odom=odom,
                        image_stamps=stamps[idx], image_scan_index=idx, camera_gt=cam_gt,
                        geotags=tags, info={"speed_mps": 5.0})
    return {"range": rimg, "intensity": inten, "disp": disp, "depth": depth, "stamps": stamps}


def test_round_trip(tmp_path: Path) -> None:
    ref = _write(tmp_path / "ds")
    ds = open_dataset(tmp_path / "ds")
    assert ds.sessions == ["day2"] and ds.seed == 0 and ds.source == "lc2-sim"
    assert ds.origin == ORIGIN
    assert ds.lidar.beams == 16 and ds.lidar.columns == 1800
    assert ds.camera.width == 32 and ds.camera.K.shape == (3, 3)
    s = ds.session("day2")
    assert len(s) == 5 and s.condition == "day" and s.info["speed_mps"] == 5.0
    assert s.range_images.dtype == np.float16
    np.testing.assert_array_equal(s.range_images, ref["range"])
    np.testing.assert_array_equal(s.intensity, ref["intensity"])
    np.testing.assert_array_equal(s.disparity, ref["disp"])
    np.testing.assert_array_equal(s.depth_gt, ref["depth"])
    np.testing.assert_array_equal(s.scan_stamps, ref["stamps"])
    np.testing.assert_allclose(s.gt.positions[4], [4, 8, 1.8])
    assert s.length_m == pytest.approx(4 * np.sqrt(5), rel=1e-4)
    assert list(s.image_scan_index) == [0, 3]
    assert s.geotags.xyz.shape == (2, 3) and np.isnan(s.geotags.yaw[1])
    assert s.geotags.yaw[0] == pytest.approx(0.5)
    assert len(s.camera_gt) == 2 and s.bag_path is None
    # no temporary directory left behind
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]


def test_scan_points_reproject_exactly(tmp_path: Path) -> None:
    ref = _write(tmp_path / "ds")
    s = open_dataset(tmp_path / "ds").session("day2")
    xyz, extra = s.scan_points(2)
    assert xyz.dtype == np.float32 and extra["ring"].dtype == np.uint16
    assert len(xyz) == int((ref["range"][2] > 0).sum())
    lidar = preset("vlp-16")
    for ring in (extra["ring"], None):  # with the ring, and from the elevation alone
        img = project(xyz, lidar, ring=ring)
        np.testing.assert_allclose(img.range, ref["range"][2].astype(np.float32), rtol=1e-5)
    az, el = beam_directions(lidar)
    assert az[lidar.columns // 2] == pytest.approx(-np.pi / lidar.columns)
    assert el[0] == pytest.approx(np.radians(lidar.elevations_deg[0]))
    with pytest.raises(IndexError):
        s.scan_points(5)


def test_failed_write_leaves_nothing(tmp_path: Path) -> None:
    lidar = preset("vlp-16")
    with pytest.raises(RuntimeError), DatasetWriter(tmp_path / "ds", lidar=lidar,
                                                    camera=_camera(), origin=ORIGIN) as w:
        w.session("day1", "day", 3, 1, (24, 32))
        raise RuntimeError("crash mid-write")
    assert list(tmp_path.iterdir()) == []
    w = DatasetWriter(tmp_path / "ds", lidar=lidar, camera=_camera(), origin=ORIGIN)
    w.session("day1", "day", 3, 1, (24, 32))
    with pytest.raises(DatasetError, match="not finished"):
        w.commit()
    assert list(tmp_path.iterdir()) == []


def test_overwrite_replaces_atomically(tmp_path: Path) -> None:
    _write(tmp_path / "ds", seed=0)
    with pytest.raises(DatasetError, match="exists"):
        DatasetWriter(tmp_path / "ds", lidar=preset("vlp-16"), camera=_camera(), origin=ORIGIN)
    lidar = preset("vlp-16")
    n = 2
    stamps = np.arange(n, dtype=float)
    traj = Trajectory(stamps, np.stack([np.eye(4)] * n))
    empty = Trajectory(np.zeros(0), np.zeros((0, 4, 4)))
    tags = Geotags(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
    with DatasetWriter(tmp_path / "ds", lidar=lidar, camera=_camera(), origin=ORIGIN,
                       seed=7, overwrite=True) as w:
        sw = w.session("night", "night", n, 0, (24, 32), with_depth_gt=False)
        sw.range[:] = 3.0
        sw.finish(scan_stamps=stamps, gt=traj, odom=traj, image_stamps=np.zeros(0),
                  image_scan_index=np.zeros(0, np.int64), camera_gt=empty, geotags=tags)
    ds = open_dataset(tmp_path / "ds")
    assert ds.sessions == ["night"] and ds.seed == 7
    s = ds.session("night")
    assert s.depth_gt is None and len(s.geotags) == 0
    assert float(s.range_images[1, 0, 0]) == 3.0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_broken_folders_are_refused(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=r"no dataset\.json"):
        open_dataset(tmp_path)
    _write(tmp_path / "ds")
    meta = tmp_path / "ds" / "dataset.json"
    info = json.loads(meta.read_text())
    meta.write_text(json.dumps({**info, "version": 99}))
    with pytest.raises(DatasetError, match="version 99"):
        open_dataset(tmp_path / "ds")
    meta.write_text(json.dumps(info))
    ds = open_dataset(tmp_path / "ds")
    with pytest.raises(DatasetError, match="no session 'day9'"):
        ds.session("day9")
    np.save(tmp_path / "ds" / "day2" / "range.npy", np.zeros((4, 16, 1800), np.float16))
    with pytest.raises(DatasetError, match="shape"):
        _ = ds.session("day2").range_images
    np.save(tmp_path / "ds" / "day2" / "range.npy", np.zeros(3, dtype=object), allow_pickle=True)
    with pytest.raises(DatasetError, match="cannot load"):
        _ = open_dataset(tmp_path / "ds").session("day2").range_images
    (tmp_path / "ds" / "day2" / "geotags.csv").write_text("a,b\n1,2\n")
    with pytest.raises(DatasetError, match="header"):
        _ = open_dataset(tmp_path / "ds").session("day2").geotags
