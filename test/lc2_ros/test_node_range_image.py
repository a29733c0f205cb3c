"""range_image_node against a live graph: good scans, every kind of bad input."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from nav_msgs.msg import Odometry
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Image, PointCloud2, PointField

from lc2_core.geometry import yaw_matrix
from lc2_core.msgs import image_to_array
from lc2_ros.conversions import array_to_cloud, make_header, matrix_to_odometry
from lc2_ros.range_image_node import RangeImageNode

S = 1_000_000_000
XYZ = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4")])


def _points(n: int = 3000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    az = rng.uniform(-np.pi, np.pi, n)
    el = np.radians(rng.uniform(-20, 20, n))
    r = rng.uniform(2, 40, n)
    pts = np.zeros(n, XYZ)
    pts["x"], pts["y"] = r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az)
    pts["z"] = r * np.sin(el)
    return pts


def _odom(stamp: int, x: float) -> Odometry:
    return matrix_to_odometry(yaw_matrix(0.0, (x, 0.0, 0.0)), make_header(stamp, "odom"),
                              "base_link")


def _start(ros: Any, **over: Any) -> tuple[RangeImageNode, list[Image], Any, Any]:
    params = {"nodes.points_sensor_qos": False, "keyframe.distance_m": 0.0,
              "keyframe.query_distance_m": 0.0, "nodes.log_throttle_s": 60.0, **over}
    node = ros.add(RangeImageNode(context=ros.context, namespace=ros.ns,
        parameter_overrides=[
        Parameter(k, value=v) for k, v in params.items()]))
    out = ros.collect(Image, "lc2/range_image")
    return node, out, ros.publisher(PointCloud2, "points"), ros.publisher(Odometry, "odom")


def test_scans_at_keyframes_become_range_images(ros: Any) -> None:
    node, out, pc, od = _start(ros, **{"keyframe.distance_m": 1.0,
                                       "keyframe.query_distance_m": 2.0})
    pts = _points()
    for i in range(9):
        stamp = 10 * S + i * S // 10
        pc.publish(array_to_cloud(pts, make_header(stamp, "os_lidar")))
        od.publish(_odom(stamp, 0.6 * i))
        assert ros.spin_until(lambda i=i: node.diag.snapshot()["inputs"].get("odom", 0) > i)
    assert ros.spin_until(lambda: len(out) == 3)
    ros.spin_for(0.2)
    assert len(out) == 3  # queries at x = 0, 2.4, 4.8 m
    assert [m.header.stamp.nanosec for m in out] == [0, 4 * S // 10, 8 * S // 10]
    assert {m.header.frame_id for m in out} == {"os_lidar"}
    img = image_to_array(out[0])
    assert out[0].encoding == "32FC1" and img.shape == (64, 1024)
    xyz = np.stack([pts[c] for c in "xyz"], 1)
    np.testing.assert_array_equal(img, node.stage.project(xyz))
    snap = node.diag.snapshot()
    assert snap["drops"] == {} and snap["outputs"] == {"lc2/range_image": 3}
    assert snap["latency_ms"]["n"] == 18


def _raw_cloud(n: int, fields: list[tuple[str, int]], step: int, data: bytes,
               dense: bool = True) -> PointCloud2:
    msg = PointCloud2(header=make_header(0, "os_lidar"), height=1, width=n, point_step=step,
                      row_step=n * step, is_dense=dense)
    msg.fields = [PointField(name=nm, offset=off, datatype=PointField.FLOAT32, count=1)
                  for nm, off in fields]
    msg.data = data
    return msg


XYZF = [("x", 0), ("y", 4), ("z", 8)]


def _bad_clouds() -> dict[str, PointCloud2]:
    good = _points(100)
    nan = good.copy()
    nan["x"][:10] = np.nan
    nan["y"][10:12] = np.inf
    all_nan = good.copy()
    all_nan["z"][:] = np.nan
    return {
        "point_step_too_small": ("malformed_cloud",
                                 _raw_cloud(100, XYZF, 8, bytes(800))),
        "data_length_mismatch": ("malformed_cloud",
                                 _raw_cloud(100, XYZF, 12, bytes(1199))),
        "no_xyz": ("malformed_cloud", _raw_cloud(100, [("a", 0), ("b", 4), ("c", 8)], 12,
                                                 bytes(1200))),
        "empty": ("empty_cloud", _raw_cloud(0, XYZF, 12, b"")),
        "all_nan": ("no_finite_points", array_to_cloud(all_nan, make_header(0, "l"))),
        "some_nan_in_dense": ("nonfinite_points",
                              _raw_cloud(100, XYZF, 12, nan.tobytes(), dense=True)),
    }


@pytest.mark.parametrize("case", list(_bad_clouds()))
def test_malformed_clouds_are_dropped_and_node_recovers(ros: Any, case: str) -> None:
    reason, bad = _bad_clouds()[case]
    node, out, pc, od = _start(ros)
    for _ in range(3):  # repeated: counted each time, logged once (rate limit)
        pc.publish(bad)
    assert ros.spin_until(lambda: node.diag.snapshot()["drops"].get(reason, 0) == 3)
    snap = node.diag.snapshot()
    assert snap["last_error"].startswith(reason)
    # later good input is processed normally
    pc.publish(array_to_cloud(_points(), make_header(S, "os_lidar")))
    od.publish(_odom(S, 0.0))
    assert ros.spin_until(lambda: len(out) == 1)
    if case == "some_nan_in_dense":
        assert len(out) == 1


def test_ten_million_point_cloud_refused_before_decoding(ros: Any) -> None:
    node, out, pc, od = _start(ros)
    n = 10_000_000
    big = _raw_cloud(n, XYZF, 12, bytes(n * 12))
    pc.publish(big)
    del big
    assert ros.spin_until(lambda: node.diag.snapshot()["drops"].get("cloud_too_large") == 1,
                          timeout=30.0)
    assert "10000000 points" in node.diag.snapshot()["last_error"]
    pc.publish(array_to_cloud(_points(), make_header(S, "os_lidar")))
    od.publish(_odom(S, 0.0))
    assert ros.spin_until(lambda: len(out) == 1)


def test_odometry_backwards_and_jumping_is_dropped(ros: Any) -> None:
    node, _out, _pc, od = _start(ros, **{"keyframe.max_gap_s": 1.0,
                                       "keyframe.max_speed_mps": 30.0})
    seq = [(5 * S, 0.0, None), (4 * S, 0.0, "stamp_backwards"), (5 * S, 0.0, "stamp_backwards"),
           (500 * S, 0.0, "stamp_jump"), (5 * S + S // 10, 1.0, None),
           (5 * S + 2 * S // 10, 90.0, "odom_jump"), (5 * S + 3 * S // 10, 2.0, None),
           # two stamps a day ahead (a clock glitch) cost two samples, not the run
           (86_405 * S + 4 * S // 10, 3.0, "stamp_jump"),
           (86_405 * S + 5 * S // 10, 4.0, "stamp_jump"), (5 * S + 6 * S // 10, 5.0, None)]
    for i, (stamp, x, _) in enumerate(seq):
        od.publish(_odom(stamp, x))
        assert ros.spin_until(lambda i=i: node.diag.snapshot()["inputs"].get("odom", 0) > i)
    drops = node.diag.snapshot()["drops"]
    assert drops == {"stamp_backwards": 2, "stamp_jump": 3, "odom_jump": 1}
    assert node.stage.selector.count == 4  # the four good samples are keyframes
    bad = _odom(6 * S, 0.0)
    bad.pose.pose.orientation.w = math.nan
    od.publish(bad)
    assert ros.spin_until(lambda: node.diag.snapshot()["drops"].get("bad_odometry") == 1)


def test_sensor_data_qos_subscription_takes_best_effort_clouds(ros: Any) -> None:
    ros.add(RangeImageNode(context=ros.context, namespace=ros.ns,
        parameter_overrides=[
        Parameter("keyframe.query_distance_m", value=0.0)]))
    out = ros.collect(Image, "lc2/range_image")
    pc = ros.publisher(PointCloud2, "points", qos_profile_sensor_data)
    od = ros.publisher(Odometry, "odom")
    od.publish(_odom(S, 0.0))
    cloud = array_to_cloud(_points(), make_header(S, "os_lidar"))
    # best effort: publish until one arrives (never assume best-effort delivery)
    for _ in range(50):
        pc.publish(cloud)
        if ros.spin_until(lambda: len(out) == 1, timeout=0.2):
            break
    assert len(out) == 1
