"""PointCloud2 / Image / Odometry <-> numpy with real rclpy messages and odd layouts."""

from __future__ import annotations

import numpy as np
import pytest
from sensor_msgs.msg import Image, PointCloud2, PointField
from std_msgs.msg import Header

from lc2_core.errors import MessageError
from lc2_core.geometry import yaw_matrix
from lc2_ros.conversions import (
    array_to_cloud,
    array_to_image,
    cloud_to_array,
    cloud_to_points,
    image_to_array,
    image_to_depth,
    make_header,
    matrix_to_odometry,
    matrix_to_pose,
    matrix_to_transform,
    ns_to_stamp,
    odometry_to_matrix,
    stamp_to_ns,
    transform_to_matrix,
)

F32, U16, U8, F64 = PointField.FLOAT32, PointField.UINT16, PointField.UINT8, PointField.FLOAT64


def _cloud(points: np.ndarray, fields: list[tuple[str, int, int]], point_step: int,
           big_endian: bool = False, row_pad: int = 0, height: int = 1) -> PointCloud2:
    """Hand-build a PointCloud2 with an arbitrary layout (what a driver might send)."""
    n = len(points)
    width = n // height
    order = ">" if big_endian else "<"
    codes = {F32: "f4", U16: "u2", U8: "u1", F64: "f8"}
    row_step = width * point_step + row_pad
    buf = bytearray(height * row_step)
    for i, p in enumerate(points):
        r, c = divmod(i, width)
        base = r * row_step + c * point_step
        for (_name, off, dt), v in zip(fields, p, strict=True):
            b = np.array(v, dtype=order + codes[dt]).tobytes()
            buf[base + off: base + off + len(b)] = b
    msg = PointCloud2(header=Header(frame_id="lidar"), height=height, width=width,
                      is_bigendian=big_endian, point_step=point_step, row_step=row_step)
    msg.fields = [PointField(name=nm, offset=o, datatype=d, count=1) for nm, o, d in fields]
    msg.data = bytes(buf)
    return msg


XYZIR = [("x", 0, F32), ("y", 4, F32), ("z", 8, F32), ("intensity", 16, F32), ("ring", 20, U16)]
PTS = [(1.0, 2.0, 3.0, 10.0, 5), (-4.5, 0.25, 8.0, 0.0, 63), (7.0, -1.0, 0.5, 3.5, 0)]


@pytest.mark.parametrize("big_endian", [False, True])
@pytest.mark.parametrize("row_pad", [0, 7])
def test_padded_layouts_decode(big_endian: bool, row_pad: int) -> None:
    # Ouster-like: 4 bytes padding after z, 32-byte point_step
    msg = _cloud(np.array(PTS, dtype=object), XYZIR, 32, big_endian, row_pad)
    arr = cloud_to_array(msg)
    assert arr.dtype.names == ("x", "y", "z", "intensity", "ring")
    np.testing.assert_allclose(arr["x"], [1.0, -4.5, 7.0])
    np.testing.assert_array_equal(arr["ring"], [5, 63, 0])
    xyz, extras = cloud_to_points(msg)
    np.testing.assert_allclose(xyz[1], [-4.5, 0.25, 8.0])
    np.testing.assert_array_equal(extras["ring"], [5, 63, 0])


def test_organised_cloud_with_nan_and_extra_fields() -> None:
    fields = [("x", 0, F32), ("y", 4, F32), ("z", 8, F32), ("t", 12, F64), ("reflectivity", 20, U8)]
    pts = [(1.0, 0.0, 0.0, 0.1, 9), (np.nan, np.nan, np.nan, 0.2, 0),
           (2.0, 1.0, 0.0, 0.3, 4), (np.inf, 0.0, 0.0, 0.4, 1)]
    msg = _cloud(np.array(pts, dtype=object), fields, 24, height=2)
    arr = cloud_to_array(msg)
    assert arr.shape == (2, 2)
    np.testing.assert_allclose(arr["t"], [[0.1, 0.2], [0.3, 0.4]])
    xyz, extras = cloud_to_points(msg, extra=("reflectivity",))
    assert xyz.shape == (2, 3)
    np.testing.assert_array_equal(extras["reflectivity"], [9, 4])


def test_round_trip_structured_array() -> None:
    dt = np.dtype({"names": ["x", "y", "z", "intensity", "ring"],
                   "formats": ["<f4", "<f4", "<f4", "<f4", "<u2"],
                   "offsets": [0, 4, 8, 16, 20], "itemsize": 24})
    arr = np.zeros(100, dtype=dt)
    rng = np.random.default_rng(0)
    for k in "xyz":
        arr[k] = rng.normal(size=100)
    arr["ring"] = rng.integers(0, 128, 100)
    msg = array_to_cloud(arr, make_header(123_456_789_012, "os_lidar"))
    assert msg.point_step == 24 and msg.row_step == 2400 and msg.is_dense
    back = cloud_to_array(msg)
    for k in dt.names:
        np.testing.assert_array_equal(back[k], arr[k])
    big = arr.astype(dt.newbyteorder(">"))
    back_big = cloud_to_array(array_to_cloud(big, Header()))
    np.testing.assert_array_equal(back_big["x"], arr["x"])
    organised = array_to_cloud(arr.reshape(10, 10), Header())
    assert (organised.height, organised.width) == (10, 10)
    assert cloud_to_array(organised).shape == (10, 10)


def test_empty_cloud() -> None:
    arr = np.zeros(0, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    xyz, _ = cloud_to_points(array_to_cloud(arr, Header()))
    assert xyz.shape == (0, 3)


@pytest.mark.parametrize(("mutate", "pattern"), [
    (lambda m: setattr(m, "point_step", 12), r"point_step 12 is smaller than field 'intensity'"),
    (lambda m: setattr(m, "data", bytes(m.data)[:-3]), r"data has \d+ bytes, expected height 1"),
    (lambda m: setattr(m, "fields", [f for f in m.fields if f.name != "z"]), r"no z field"),
    (lambda m: setattr(m, "row_step", 10), r"row_step 10 < width 3 x point_step 32"),
    (lambda m: m.fields.append(PointField(name="q", offset=0, datatype=42, count=1)),
     r"unknown datatype 42"),
    (lambda m: setattr(m.fields[0], "count", 2**31),
     r"point_step 32 is smaller than field 'x' \(offset 0 \+ 2147483648 x 4 bytes\)"),
    (lambda m: (setattr(m, "fields", []), setattr(m, "point_step", 0),
                setattr(m, "row_step", 0), setattr(m, "data", b"")),
     r"point_step 0 with 3 points"),
])
def test_malformed_clouds_raise_message_error(mutate, pattern: str) -> None:
    msg = _cloud(np.array(PTS, dtype=object), XYZIR, 32)
    mutate(msg)
    with pytest.raises(MessageError, match=pattern):
        cloud_to_points(msg)


@pytest.mark.parametrize(("array", "encoding"), [
    (np.random.default_rng(0).uniform(0, 50, (5, 7)).astype(np.float32), "32FC1"),
    (np.arange(35, dtype=np.uint16).reshape(5, 7) * 100, "16UC1"),
    (np.arange(35, dtype=np.uint8).reshape(5, 7), "mono8"),
    (np.arange(105, dtype=np.uint8).reshape(5, 7, 3), "bgr8"),
])
def test_image_round_trips(array: np.ndarray, encoding: str) -> None:
    msg = array_to_image(array, Header())
    assert msg.encoding == encoding
    np.testing.assert_array_equal(image_to_array(msg), array)


def test_image_padding_big_endian_and_depth_units() -> None:
    depth_mm = np.array([[1000, 2500], [0, 65535]], dtype=">u2")
    msg = Image(height=2, width=2, encoding="16UC1", is_bigendian=1, step=6)
    msg.data = b"".join(row.tobytes() + b"\x00\x00" for row in depth_mm)
    np.testing.assert_allclose(image_to_depth(msg), [[1.0, 2.5], [0.0, 65.535]])
    with pytest.raises(MessageError, match="expected a 32FC1 or 16UC1 depth"):
        image_to_depth(array_to_image(np.zeros((2, 2), np.uint8), Header()))
    bad = Image(height=2, width=2, encoding="yuv422", step=4)
    with pytest.raises(MessageError, match="encoding 'yuv422' is not supported"):
        image_to_array(bad)
    short = array_to_image(np.zeros((3, 3), np.float32), Header())
    short.data = bytes(short.data)[:-1]
    with pytest.raises(MessageError, match="Image data has 35 bytes"):
        image_to_array(short)


def test_odometry_and_transform_round_trip() -> None:
    from lc2_core.geometry import pose_matrix

    t = pose_matrix([1.0, -2.0, 0.5], [0.1, 0.2, 0.3, 0.9])
    odom = matrix_to_odometry(t, make_header(5, "odom"), "base_link", covariance=np.eye(6))
    np.testing.assert_allclose(odometry_to_matrix(odom), t, atol=1e-12)
    assert odom.pose.covariance[7] == 1.0 and odom.child_frame_id == "base_link"
    tf = matrix_to_transform(t, make_header(5, "map"), "odom")
    np.testing.assert_allclose(transform_to_matrix(tf.transform), t, atol=1e-12)
    assert stamp_to_ns(ns_to_stamp(1_700_000_000_123_456_789)) == 1_700_000_000_123_456_789


@pytest.mark.parametrize("frame", ["map", "m", "world_frame"])
@pytest.mark.parametrize("n", [0, 1, 2, 5])
def test_a_path_serialized_in_bulk_is_the_message_rclpy_builds(frame: str, n: int) -> None:
    """lc2_core.msgs.path_cdr: the bytes deserialize (rclpy) to the Path built from message
    objects, for frame names whose lengths put the first pose at each alignment (the bytes
    differ only in padding, which rclpy leaves uninitialised, and in the quaternions' last
    bit), and are as long."""
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Path as PathMsg
    from rclpy.serialization import deserialize_message, serialize_message

    from lc2_core.msgs import path_cdr

    rng = np.random.default_rng(n)
    poses = np.array([yaw_matrix(rng.uniform(-3, 3), tuple(rng.normal(0, 50, 3)))
                      for _ in range(n)]).reshape(-1, 4, 4)
    stamps = 5 * 10**9 + np.arange(n, dtype=np.int64) * 123_456_789
    ref = PathMsg(header=make_header(7 * 10**9 + 42, frame))
    for s, p in zip(stamps, poses, strict=True):
        ref.poses.append(PoseStamped(header=make_header(int(s), frame), pose=matrix_to_pose(p)))
    raw = path_cdr(7 * 10**9 + 42, frame, stamps, poses)
    assert len(raw) == len(serialize_message(ref))
    back = deserialize_message(raw, PathMsg)
    assert back.header == ref.header and len(back.poses) == n
    for got, want in zip(back.poses, ref.poses, strict=True):
        assert got.header == want.header
        got_p, want_p = got.pose, want.pose
        assert (got_p.position.x, got_p.position.y, got_p.position.z) == (
            want_p.position.x, want_p.position.y, want_p.position.z)
        np.testing.assert_allclose(
            [got_p.orientation.x, got_p.orientation.y, got_p.orientation.z, got_p.orientation.w],
            [want_p.orientation.x, want_p.orientation.y, want_p.orientation.z,
             want_p.orientation.w], atol=1e-15)
