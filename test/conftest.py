"""Shared fixtures: the real recordings (``LC2_REAL_DATA``) and an isolated ROS 2 graph per
test session."""

from __future__ import annotations

import itertools
import os
from pathlib import Path

import numpy as np
import pytest

from lc2_core.geometry import se3_inverse, yaw_matrix
from lc2_core.realdata import MISSING_REAL_DATA, real_data_dir

# Keep ROS discovery on this host and give this test session its own domain, so parallel
# runs never hear each other. Set before rclpy is imported anywhere.
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")


@pytest.fixture(scope="session")
def real_data() -> Path:
    """The folder of the real recordings (:func:`lc2_core.realdata.real_data_dir`); tests
    that need it skip, saying how to set it, when it is not given."""
    real = real_data_dir()
    if real is None:
        pytest.skip(MISSING_REAL_DATA)
    return real


@pytest.fixture
def rclpy_context():
    """One rclpy context per test, always shut down."""
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    from lc2_ros.middleware import use_shipped_profile

    use_shipped_profile()  # as lc2's own processes: one profile on both ends
    ctx = Context()
    # no rclpy signal handlers in the test process (they would take its SIGINT over)
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    try:
        yield ctx
    finally:
        ctx.try_shutdown()


def _self_database(dataset: Path, session: str, cfg, out: Path) -> Path:
    """A database of ``session``'s own *range* descriptors at its image instants, geotagged
    with its (noisy) GNSS geotags and labelled as the model's disparity encoder; its images'
    registration structure is stored too (used when ``registration.enabled``).

    Retrieval then finds the revisited places whatever the shipped model's training, so
    pipeline tests exercise loops, rejection and correction for real, independently of the
    cross-modal model's quality.
    """
    import numpy as np

    from lc2_core.database import EncoderInfo, PartData, create_database
    from lc2_core.dataset import open_dataset
    from lc2_core.model import load_model
    from lc2_core.pipeline import configured_model_path
    from lc2_core.registration import stored_structure

    ds = open_dataset(dataset)
    s = ds.session(session)
    # the model the pipeline will load for this config (model.weights, by default auto)
    model = load_model(configured_model_path(cfg), cfg.model)
    rot = ds.camera.T_lidar_camera[:3, :3]
    structure = np.stack([stored_structure(np.asarray(d, np.float32), ds.camera.K,
                                           cfg.registration, rot) for d in s.disparity])
    x = np.stack([model.prepare_range(np.asarray(s.range_images[i], np.float32), ds.lidar,
                                      ds.camera) for i in s.image_scan_index])
    g = s.geotags
    part = PartData(session, f"range descriptors of {session}",
                    model.range_encoder.encode(x).astype(np.float32),
                    np.column_stack([g.stamps, g.latlonalt, g.xyz, g.yaw]),
                    [f"{session}/{j:06d}" for j in range(len(s.image_scan_index))],
                    structure, {"camera_height_m": cfg.registration.camera_height_m})
    create_database(out, part, EncoderInfo.of(model, "disparity"), tuple(ds.origin))
    return out


@pytest.fixture(scope="session")
def self_database():
    """The :func:`_self_database` builder (a fixture: test modules cannot import siblings)."""
    return _self_database


_DOMAINS = itertools.count()


@pytest.fixture
def own_ros_domain(monkeypatch: pytest.MonkeyPatch) -> int:
    """A ROS domain of this test's own (101-200, apart from the session's 1-100), so the
    processes a live test starts cannot meet those of another test."""
    domain = 101 + (os.getpid() + next(_DOMAINS)) % 100
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    return domain



def _typed_bag(path: Path, n: int = 5) -> Path:
    """A tiny mcap bag with lc2's input topics, each of its own type: ``/points``
    (PointCloud2, 4 points), ``/odom`` (Odometry, moving 1 m per message),
    ``/camera/disparity`` (Image 32FC1), ``/gnss/fix`` (NavSatFix); ``n`` of each."""
    import numpy as np
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    t = store.types

    def header(ns: int, frame: str):
        return t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](
            sec=ns // 10**9, nanosec=ns % 10**9), frame_id=frame)

    def vec(*v: float):
        return t["geometry_msgs/msg/Vector3"](x=v[0], y=v[1], z=v[2])

    fields = [t["sensor_msgs/msg/PointField"](name=c, offset=4 * k, datatype=7, count=1)
              for k, c in enumerate("xyz")]
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    try:
        topics = {"/points": "sensor_msgs/msg/PointCloud2", "/odom": "nav_msgs/msg/Odometry",
                  "/camera/disparity": "sensor_msgs/msg/Image",
                  "/gnss/fix": "sensor_msgs/msg/NavSatFix"}
        conns = {k: writer.add_connection(k, v, typestore=store) for k, v in topics.items()}
        for i in range(n):
            ns = 10**9 + i * 10**8
            pts = np.array([[5, 0, 0], [0, 5, 0], [-5, 0, 1], [0, -5, -1]], np.float32)
            msgs = {
                "/points": t["sensor_msgs/msg/PointCloud2"](
                    header=header(ns, "base_link"), height=1, width=4, fields=fields,
                    is_bigendian=False, point_step=12, row_step=48,
                    data=pts.view(np.uint8).ravel(), is_dense=True),
                "/odom": t["nav_msgs/msg/Odometry"](
                    header=header(ns, "odom"), child_frame_id="base_link",
                    pose=t["geometry_msgs/msg/PoseWithCovariance"](
                        pose=t["geometry_msgs/msg/Pose"](
                            position=t["geometry_msgs/msg/Point"](x=float(i), y=0.0, z=0.0),
                            orientation=t["geometry_msgs/msg/Quaternion"](
                                x=0.0, y=0.0, z=0.0, w=1.0)),
                        covariance=np.zeros(36)),
                    twist=t["geometry_msgs/msg/TwistWithCovariance"](
                        twist=t["geometry_msgs/msg/Twist"](linear=vec(10, 0, 0),
                                                           angular=vec(0, 0, 0)),
                        covariance=np.zeros(36))),
                "/camera/disparity": t["sensor_msgs/msg/Image"](
                    header=header(ns, "camera"), height=2, width=2, encoding="32FC1",
                    is_bigendian=0, step=8, data=np.ones(4, np.float32).view(np.uint8)),
                "/gnss/fix": t["sensor_msgs/msg/NavSatFix"](
                    header=header(ns, "camera"), status=t["sensor_msgs/msg/NavSatStatus"](
                        status=0, service=1), latitude=48.1, longitude=11.5 + 1e-5 * i,
                    altitude=500.0, position_covariance=np.zeros(9),
                    position_covariance_type=0),
            }
            for topic, msg in msgs.items():
                writer.write(conns[topic], ns, store.serialize_cdr(msg, topics[topic]))
    finally:
        writer.close()
    return path


@pytest.fixture(scope="session")
def typed_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """:func:`_typed_bag` written once per test session."""
    return _typed_bag(tmp_path_factory.mktemp("typed") / "bag")


def _staircase(n: int, seed: int = 0, drift_deg: float = 0.3, bias_deg: float = 0.01,
               drift_seed: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth in 1 m steps along legs of 40-70 m, turning left or right (a drive whose
    loops pin a rigid fit, so the odometry-consistency gate judges them), and an odometry
    starting 20 deg and (5, -3) m off with a yaw random walk of ``drift_deg`` per sqrt(m)
    and a bias of ``bias_deg`` per m (the walk drawn after the route from the same
    generator, or from ``drift_seed``'s own)."""
    rng = np.random.default_rng(seed)
    poses, yaw, p, turn = [], 0.0, np.zeros(3), 1.0
    while len(poses) < n:
        for _ in range(int(rng.uniform(40, 70))):
            poses.append(yaw_matrix(yaw, tuple(p)))
            p = p + np.array([np.cos(yaw), np.sin(yaw), 0.0])
        yaw += turn * np.pi / 2
        turn = -turn if rng.random() < 0.7 else turn
    gt = np.stack(poses[:n])
    rel = se3_inverse(gt[:-1]) @ gt[1:]
    walk = rng if drift_seed is None else np.random.default_rng(drift_seed)
    odom = [yaw_matrix(np.radians(20.0), (5.0, -3.0, 0.0)) @ gt[0]]
    for r in rel:
        odom.append(odom[-1] @ yaw_matrix(np.radians(bias_deg)
                                          + walk.normal(0, np.radians(drift_deg))) @ r)
    return gt, np.stack(odom)


@pytest.fixture(scope="session")
def staircase():
    """The :func:`_staircase` drive generator (a fixture: test modules cannot import
    siblings)."""
    return _staircase
