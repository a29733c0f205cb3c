"""The whole simulator on a tiny town: determinism, revisits, geometry, bags, PNGs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from lc2_core.camera import project_to_image
from lc2_core.config import Config, config_from_dict, unflatten
from lc2_core.dataset import open_dataset
from lc2_core.errors import SimError
from lc2_core.geodesy import geodetic_to_enu
from lc2_core.geometry import se3_inverse, yaw_matrix
from lc2_core.sim import build_world, simulate
from lc2_core.sim.bag import BAG_TOPICS
from lc2_core.trajectory import Trajectory, write_tum

TINY = {"sim.blocks_x": 2, "sim.blocks_y": 2, "sim.block_min_m": 40.0,
        "sim.block_max_m": 50.0, "sim.route_length_m": 150.0, "sim.scan_spacing_m": 2.0,
        "sim.image_spacing_m": 10.0, "sim.examples": 2}


def _cfg(**extra: object) -> Config:
    # built from the defaults, not the shipped YAML (the tests pin their own settings)
    return config_from_dict(unflatten({**TINY, **extra}))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "ds"
    res = simulate(_cfg(), out, progress=False)
    assert res.path == out and set(res.scans) == {"day1", "day2", "night"}
    return out


def test_dataset_layout(tiny: Path) -> None:
    ds = open_dataset(tiny)
    assert ds.sessions == ["day1", "day2", "night"] and ds.seed == 0
    assert ds.lidar.beams == 64 and ds.camera.width == 320 and ds.camera.height == 256
    assert ds.info["database_session"] == "day2"
    assert (tiny / "overview.png").stat().st_size > 10000
    assert (tiny / "examples.png").stat().st_size > 10000
    for name in ds.sessions:
        s = ds.session(name)
        assert s.condition == ("night" if name == "night" else "day")
        n = len(s)
        assert 60 <= n <= 90 and s.range_images.shape == (n, 64, 1024)
        assert s.range_images.dtype == np.float16 and s.disparity.dtype == np.float16
        assert 10 <= len(s.image_stamps) <= 20
        assert np.all(np.diff(s.scan_stamps) > 0)
        np.testing.assert_array_equal(s.image_stamps, s.scan_stamps[s.image_scan_index])
        fill = (np.asarray(s.range_images) > 0).mean()
        assert 0.4 < fill < 0.95
        # steps of ~2 m of travel between scans
        step = np.linalg.norm(np.diff(s.gt.positions, axis=0), axis=1)
        assert np.median(step) == pytest.approx(2.0, abs=0.05)
        # geotags: noisy camera positions (sigma 2 m) and consistent lat/lon
        tags = s.geotags
        err = np.linalg.norm(tags.xyz[:, :2] - s.camera_gt.positions[:, :2], axis=1)
        assert np.median(err) < 6.0
        enu = geodetic_to_enu(tags.latlonalt[:, 0], tags.latlonalt[:, 1],
                              tags.latlonalt[:, 2], ds.origin)
        np.testing.assert_allclose(enu, tags.xyz, atol=1e-3)
        assert s.bag_path is not None


def test_revisits_of_the_database(tiny: Path) -> None:
    ds = open_dataset(tiny)
    db = cKDTree(ds.session("day2").camera_gt.positions[:, :2])
    for name in ("day1", "night"):
        d, _ = db.query(ds.session(name).gt.positions[:, :2])
        # every query keyframe of the tiny town has a database image within 10 m (the
        # default 1 km dataset: 1.00 as well, see the README)
        assert (d < 10.0).mean() >= 0.95, name


def test_lidar_agrees_with_camera_depth(tiny: Path) -> None:
    ds = open_dataset(tiny)
    s = ds.session("day2")
    cam = ds.camera
    lidar_to_image = cam.K @ se3_inverse(cam.T_lidar_camera)[:3]
    rel = []
    for j in range(0, len(s.image_stamps), 3):
        xyz, _ = s.scan_points(int(s.image_scan_index[j]))
        proj = project_to_image(xyz, lidar_to_image, cam.width, cam.height)
        uv = proj.uv[proj.inside].astype(int)
        gt = np.asarray(s.depth_gt[j], np.float32)[uv[:, 1], uv[:, 0]]
        ok = gt > 0
        rel.append(np.abs(proj.depth[proj.inside][ok] - gt[ok]) / gt[ok])
    r = np.concatenate(rel)
    assert r.size > 5000
    # same surfaces: agreement to the LiDAR noise and float16 storage, except at edges
    assert np.median(r) < 0.005
    assert (r < 0.05).mean() > 0.9


def test_deterministic_and_seed_dependent(tiny: Path, tmp_path: Path) -> None:
    # the fixture rendered its sessions in parallel processes; one process gives the same
    again = simulate(_cfg(**{"sim.write_bags": False, "sim.write_png": False,
                             "sim.workers": 1}), tmp_path / "again", progress=False).path
    a, b = open_dataset(tiny), open_dataset(again)
    for name in b.sessions:
        sa, sb = a.session(name), b.session(name)
        np.testing.assert_array_equal(sa.range_images, sb.range_images)
        np.testing.assert_array_equal(sa.intensity, sb.intensity)
        np.testing.assert_array_equal(sa.disparity, sb.disparity)
        np.testing.assert_array_equal(sa.odom.poses, sb.odom.poses)
        np.testing.assert_array_equal(sa.geotags.xyz, sb.geotags.xyz)
    other = _cfg(**{"sim.seed": 1, "sim.write_bags": False, "sim.write_png": False,
                    "sim.sessions": ["day2"], "sim.database_session": "none"})
    c = open_dataset(simulate(other, tmp_path / "other", progress=False).path)
    sc = c.session("day2")
    sa = a.session("day1")
    n = min(len(sa), len(sc))
    assert not np.array_equal(sa.range_images[:n], sc.range_images[:n])
    assert not np.allclose(sa.gt.positions[:n], sc.gt.positions[:n])


def test_bags_hold_the_stated_topics(tiny: Path) -> None:
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    from lc2_core.msgs import cloud_to_points, image_to_depth, pose_to_matrix

    ds = open_dataset(tiny)
    s = ds.session("night")
    n, m = len(s), len(s.image_stamps)
    store = get_typestore(Stores.ROS2_JAZZY)
    with Reader(s.bag_path) as reader:
        assert "storage_identifier: mcap" in (s.bag_path / "metadata.yaml").read_text()
        assert [p.name for p in s.bag_path.iterdir()] == ["bag.mcap", "metadata.yaml"] or \
            sorted(p.name for p in s.bag_path.iterdir()) == ["bag.mcap", "metadata.yaml"]
        types = {c.topic: c.msgtype for c in reader.connections}
        assert types == BAG_TOPICS
        counts = {c.topic: c.msgcount for c in reader.connections}
        assert counts == {"/points": n, "/odom": n, "/odom_gt": n, "/clock": n,
                          "/camera/disparity": m, "/camera/camera_info": m, "/gnss/fix": m,
                          "/tf_static": 1}
        seen: dict[str, int] = {}
        for conn, stamp, raw in reader.messages():
            k = seen.get(conn.topic, 0)
            seen[conn.topic] = k + 1
            if k not in (0, 4):
                continue
            msg = store.deserialize_cdr(raw, conn.msgtype)
            if conn.topic == "/points":
                xyz, extra = cloud_to_points(msg)
                ref, ref_extra = s.scan_points(k)
                np.testing.assert_allclose(xyz, ref, atol=1e-6)
                np.testing.assert_array_equal(extra["ring"], ref_extra["ring"])
                assert msg.header.frame_id == "base_link"
                assert stamp == round(s.scan_stamps[k] * 1e9)
            elif conn.topic == "/odom":
                assert msg.header.frame_id == "odom" and msg.child_frame_id == "base_link"
                np.testing.assert_allclose(pose_to_matrix(msg.pose.pose), s.odom.poses[k],
                                           atol=1e-5)
            elif conn.topic == "/odom_gt":
                assert msg.header.frame_id == "map"
                np.testing.assert_allclose(pose_to_matrix(msg.pose.pose), s.gt.poses[k],
                                           atol=1e-5)
            elif conn.topic == "/camera/disparity":
                assert msg.encoding == "32FC1"
                np.testing.assert_array_equal(image_to_depth(msg),
                                              np.asarray(s.disparity[k], np.float32))
            elif conn.topic == "/gnss/fix":
                assert msg.latitude == pytest.approx(s.geotags.latlonalt[k, 0], abs=1e-9)
            elif conn.topic == "/camera/camera_info":
                np.testing.assert_allclose(np.reshape(msg.k, (3, 3)), ds.camera.K)
    assert seen == counts


def test_ten_hz_session(tmp_path: Path) -> None:
    cfg = _cfg(**{"sim.scan_rate_hz": 10.0, "sim.route_length_m": 60.0,
                  "sim.sessions": ["day2"], "sim.write_bags": False, "sim.write_png": False,
                  "sim.image_spacing_m": 5.0})
    s = open_dataset(simulate(cfg, tmp_path / "hz", progress=False).path).session("day2")
    np.testing.assert_allclose(np.diff(s.scan_stamps), 0.1, atol=1e-6)
    step = np.linalg.norm(np.diff(s.gt.positions, axis=0), axis=1)
    assert 0.3 < np.median(step) < 0.9  # 6 m/s +- speed variation, at 10 Hz
    dist = np.r_[0, np.cumsum(step)][s.image_scan_index]
    assert np.median(np.diff(dist)) == pytest.approx(5.0, abs=1.0)


def test_trajectory_file_is_driven(tmp_path: Path) -> None:
    # an S-shaped path that no street grid has; the town is carved around it
    u = np.linspace(0, 1, 400)
    xy = np.stack([u * 160.0, 30.0 * np.sin(u * 2 * np.pi)], 1)
    yaw = np.arctan2(np.gradient(xy[:, 1]), np.gradient(xy[:, 0]))
    poses = np.stack([yaw_matrix(a, (x, y, 0.0)) for a, (x, y) in zip(yaw, xy, strict=True)])
    write_tum(tmp_path / "path.tum", Trajectory(u * 60, poses))
    cfg = _cfg(**{"sim.trajectory_file": str(tmp_path / "path.tum"),
                  "sim.sessions": ["day2", "night"], "sim.route_length_m": 250.0,
                  "sim.scan_spacing_m": 4.0, "sim.image_spacing_m": 8.0,
                  "sim.write_bags": False, "sim.write_png": False})
    world = build_world(cfg)
    length = np.linalg.norm(np.diff(xy, axis=0), axis=1).sum()
    assert not world.base.closed and world.base.length == pytest.approx(length, rel=0.02)
    ds = open_dataset(simulate(cfg, tmp_path / "traj", progress=False).path)
    day = ds.session("day2")
    p = day.gt.positions[:, :2]
    # the path keeps its shape (re-centred): its x-extent and the sine's amplitude
    assert np.ptp(p[:, 1]) == pytest.approx(60, abs=4)
    # nothing blocks the path: no return closer than 1.5 m in any scan
    r = np.asarray(day.range_images, np.float32)
    assert r[r > 0].min() > 1.5
    night = ds.session("night")
    d, _ = cKDTree(day.camera_gt.positions[:, :2]).query(night.gt.positions[:, :2])
    assert (d < 10).mean() > 0.9


def test_bad_settings() -> None:
    with pytest.raises(SimError, match="distinct"):
        simulate(_cfg(**{"sim.sessions": ["day1", "day1"]}), "/nonexistent/x", progress=False)
    with pytest.raises(SimError, match="block_max_m"):
        build_world(_cfg(**{"sim.block_min_m": 60.0, "sim.block_max_m": 50.0}))


def test_worker_failure_is_reported(tmp_path: Path) -> None:
    from lc2_core.sim.generate import _run_workers

    with pytest.raises(SimError, match="session worker 0 failed"):
        _run_workers(_cfg(), [tmp_path / "missing"], 1, False)
    assert list(tmp_path.iterdir()) == []  # its log is removed


def test_kitti_trajectory_shape(tmp_path: Path) -> None:
    # KITTI poses are camera poses: x right, y down, z forward, so the ground is x-z
    u = np.linspace(0, 1, 300)
    fwd, right = u * 120.0, 20.0 * np.sin(u * np.pi)
    lines = [f"1 0 0 {-r:.6f} 0 1 0 0 0 0 1 {f:.6f}" for f, r in zip(fwd, right, strict=True)]
    (tmp_path / "poses.txt").write_text("\n".join(lines) + "\n")
    world = build_world(_cfg(**{"sim.trajectory_file": str(tmp_path / "poses.txt")}))
    xy = world.base.xy
    assert np.ptp(xy[:, 0]) == pytest.approx(120, abs=2)  # forward -> map x
    assert np.ptp(xy[:, 1]) == pytest.approx(20, abs=1.5)  # left (-x_cam) -> map y
    assert xy[len(xy) // 2, 1] > xy[0, 1] + 15  # bulges to the left
