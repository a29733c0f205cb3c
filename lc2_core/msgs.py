"""ROS message payloads <-> numpy, without importing ROS.

The decoders are duck-typed: they read the attributes of a ``sensor_msgs/PointCloud2``,
``sensor_msgs/Image``, ``geometry_msgs/Pose`` ... and work on rclpy messages and on the
message classes of ``rosbags`` alike, so the offline pipeline (bags, no ROS graph) and the
nodes share one implementation. Encoders that need message classes live beside their
users (the ROS nodes' conversions for rclpy, the simulator's bag writer for rosbags);
this module gives them the byte layout.

Every malformed message raises :class:`~lc2_core.errors.MessageError` saying what is wrong.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from lc2_core.errors import MessageError
from lc2_core.geometry import matrix_to_quaternion, pose_matrix

__all__ = [
    "DISPARITY_IMAGE",
    "IMAGE",
    "IMAGE_ENCODINGS",
    "NAVSATFIX",
    "ODOMETRY",
    "POINTCLOUD2",
    "POINTFIELD_DTYPES",
    "POSE_TYPES",
    "CloudLayout",
    "ImageLayout",
    "cloud_layout",
    "cloud_to_array",
    "cloud_to_points",
    "image_layout",
    "image_to_array",
    "image_to_depth",
    "matrix_to_pose_fields",
    "path_cdr",
    "pose_to_matrix",
    "stamp_to_ns",
    "transform_to_matrix",
]

#: ROS type names of the messages lc2 decodes (bag topics are checked against them).
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"
IMAGE = "sensor_msgs/msg/Image"
DISPARITY_IMAGE = "stereo_msgs/msg/DisparityImage"
NAVSATFIX = "sensor_msgs/msg/NavSatFix"
#: the pose-carrying types :func:`pose_to_matrix` reads (through ``.pose`` nesting).
POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped",
              ODOMETRY)

#: sensor_msgs/PointField datatype constant -> numpy type character.
POINTFIELD_DTYPES: dict[int, str] = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4",
                                     7: "f4", 8: "f8"}
_DTYPE_TO_POINTFIELD = {np.dtype(v).newbyteorder("<").str[1:]: k
                        for k, v in POINTFIELD_DTYPES.items()}

#: Image encoding -> (numpy type, channels).
IMAGE_ENCODINGS: dict[str, tuple[str, int]] = {
    "32FC1": ("f4", 1), "64FC1": ("f8", 1), "16UC1": ("u2", 1), "mono16": ("u2", 1),
    "mono8": ("u1", 1), "8UC1": ("u1", 1), "bgr8": ("u1", 3), "rgb8": ("u1", 3),
}


def _buffer(data: Any) -> np.ndarray:
    """Zero-copy uint8 view of a message's ``data`` (bytes, array.array, numpy, list)."""
    if isinstance(data, np.ndarray):
        return data.view(np.uint8).ravel()
    if isinstance(data, list):
        return np.asarray(data, dtype=np.uint8)
    return np.frombuffer(memoryview(data).cast("B"), dtype=np.uint8)


def cloud_to_array(msg: Any) -> np.ndarray:
    """PointCloud2 -> structured array with one named field per PointField.

    Handles any field layout: padding inside ``point_step`` and at the end of rows
    (``row_step``), big-endian data, fields with ``count > 1`` (sub-arrays), organised
    clouds. Values are converted to native byte order.

    Returns:
        Shape ``(height, width)`` for an organised cloud (height > 1), else ``(width,)``.

    Raises:
        MessageError: a field that overruns ``point_step`` (also by a huge ``count``), a
            ``point_step`` of 0 for a non-empty cloud, an unknown datatype, duplicate
            names, ``row_step < width * point_step``, or data whose length is not
            ``height * row_step``.
    """
    h, w, step, row = int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step)
    if h * w > 0 and step <= 0:
        raise MessageError(f"PointCloud2 point_step {step} with {h * w} points (each point "
                           f"needs at least one byte)")
    order = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for f in msg.fields:
        if f.datatype not in POINTFIELD_DTYPES:
            raise MessageError(f"PointCloud2 field {f.name!r} has unknown datatype {f.datatype}")
        if f.name in names:
            raise MessageError(f"PointCloud2 has duplicate field {f.name!r}")
        count = max(int(f.count), 1)
        base = np.dtype(order + POINTFIELD_DTYPES[f.datatype])
        size = count * base.itemsize  # in Python ints: a huge count must not reach numpy
        if int(f.offset) + size > step:
            raise MessageError(f"PointCloud2 point_step {step} is smaller than field "
                               f"{f.name!r} (offset {f.offset} + {count} x {base.itemsize} "
                               f"bytes)")
        fmt = base if count == 1 else np.dtype((base, (count,)))
        names.append(f.name)
        formats.append(fmt)
        offsets.append(int(f.offset))
    if h * w > 0 and row < w * step:
        raise MessageError(f"PointCloud2 row_step {row} < width {w} x point_step {step}")
    buf = _buffer(msg.data)
    if buf.size != h * row:
        raise MessageError(f"PointCloud2 data has {buf.size} bytes, expected height {h} x "
                           f"row_step {row} = {h * row}")
    try:
        dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets,
                          "itemsize": max(step, 1)})
    except ValueError as exc:
        raise MessageError(f"PointCloud2 fields overlap or are invalid: {exc}") from exc
    arr: np.ndarray
    if h * w == 0:
        arr = np.zeros(0, dtype=dtype)
    else:
        rows = buf.reshape(h, row)[:, : w * step]
        arr = np.ascontiguousarray(rows).view(dtype).reshape(h, w)
    native = arr.astype(dtype.newbyteorder("="), copy=False) if order == ">" else arr
    return native if h > 1 else native.reshape(-1)


def cloud_to_points(msg: Any, extra: tuple[str, ...] = ("intensity", "ring")
                    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """PointCloud2 -> finite N x 3 float32 points plus the named extra fields present.

    Points with a NaN or infinite coordinate (organised clouds mark missing returns so) are
    dropped, and the extras are filtered alike.

    Raises:
        MessageError: malformed cloud (see :func:`cloud_to_array`) or no x / y / z fields.
    """
    arr = cloud_to_array(msg).reshape(-1)
    names = arr.dtype.names or ()
    missing = [c for c in "xyz" if c not in names]
    if missing:
        raise MessageError(f"PointCloud2 has no {'/'.join(missing)} field(s); fields: "
                           f"{', '.join(names) or 'none'}")
    # per column, then one stack: a row-wise isfinite(...).all(axis=1) and a boolean copy of
    # a cloud that is all finite cost ~1.4 ms of the ~1.9 ms of a 51k-point scan
    cols = [arr[c].astype(np.float32) for c in "xyz"]
    keep = np.isfinite(cols[0]) & np.isfinite(cols[1]) & np.isfinite(cols[2])
    xyz = np.stack(cols, axis=1)
    if keep.all():
        return xyz, {k: np.array(arr[k]) for k in extra if k in names}
    return xyz[keep], {k: np.asarray(arr[k])[keep] for k in extra if k in names}


@dataclass(frozen=True)
class CloudLayout:
    """The PointCloud2 fields of a structured array: ``(name, offset, datatype, count)``."""

    fields: list[tuple[str, int, int, int]]
    point_step: int
    data: bytes


def cloud_layout(points: np.ndarray) -> CloudLayout:
    """Structured array -> PointCloud2 layout (little-endian), the inverse of decoding.

    Raises:
        MessageError: a field type PointCloud2 cannot carry (e.g. int64, objects).
    """
    arr = np.ascontiguousarray(points.reshape(-1))
    if arr.dtype.names is None or arr.dtype.fields is None:
        raise MessageError("expected a structured array with named fields")
    fields = []
    le_dtype = []
    for name in arr.dtype.names:
        sub, offset = arr.dtype.fields[name][:2]
        base, shape = (sub.subdtype if sub.subdtype else (sub, ()))
        key = base.newbyteorder("<").str[1:]
        if key not in _DTYPE_TO_POINTFIELD:
            raise MessageError(f"field {name!r} of type {base} cannot go into a PointCloud2")
        count = int(np.prod(shape)) if shape else 1
        fields.append((name, int(offset), _DTYPE_TO_POINTFIELD[key], count))
        le = base.newbyteorder("<")
        le_dtype.append((name, le if not shape else (le, shape)))
    target = np.dtype({"names": [n for n, _ in le_dtype], "formats": [f for _, f in le_dtype],
                       "offsets": [f[1] for f in fields], "itemsize": arr.dtype.itemsize})
    return CloudLayout(fields, arr.dtype.itemsize, arr.astype(target).tobytes())


def image_to_array(msg: Any) -> np.ndarray:
    """sensor_msgs/Image -> (H, W) or (H, W, 3) array in the encoding's own type.

    Handles row padding (``step``) and big-endian data.

    Raises:
        MessageError: unknown encoding, ``step`` too small, or a data length that is not
            ``height * step``.
    """
    enc = msg.encoding
    if enc not in IMAGE_ENCODINGS:
        raise MessageError(f"Image encoding {enc!r} is not supported; supported: "
                           f"{', '.join(IMAGE_ENCODINGS)}")
    code, ch = IMAGE_ENCODINGS[enc]
    dtype = np.dtype((">" if msg.is_bigendian else "<") + code)
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    row = w * ch * dtype.itemsize
    if step < row:
        raise MessageError(f"Image step {step} < width {w} x {ch * dtype.itemsize} bytes")
    buf = _buffer(msg.data)
    if buf.size != h * step:
        raise MessageError(f"Image data has {buf.size} bytes, expected height {h} x step "
                           f"{step} = {h * step}")
    rows = np.ascontiguousarray(buf.reshape(h, step)[:, :row]) if h else buf[:0]
    img = rows.view(dtype).reshape(h, w, ch) if h else np.zeros((0, w, ch), dtype)
    img = img.astype(dtype.newbyteorder("="), copy=False)
    return img[..., 0] if ch == 1 else img


def image_to_depth(msg: Any) -> np.ndarray:
    """A depth / disparity Image -> float32 (H, W): ``32FC1`` as is, ``16UC1`` mm -> metres.

    Raises:
        MessageError: an encoding that is not a single-channel depth.
    """
    if msg.encoding not in ("32FC1", "64FC1", "16UC1", "mono16"):
        raise MessageError(f"expected a 32FC1 or 16UC1 depth image, got {msg.encoding!r}")
    img = image_to_array(msg)
    if img.dtype == np.uint16:
        return img.astype(np.float32) / np.float32(1000.0)
    return img.astype(np.float32, copy=False)


@dataclass(frozen=True)
class ImageLayout:
    """Fields of a sensor_msgs/Image for an array."""

    height: int
    width: int
    encoding: str
    step: int
    data: bytes


def image_layout(image: np.ndarray, encoding: str | None = None) -> ImageLayout:
    """Array -> Image fields (little-endian). The encoding is inferred when not given:
    float32 -> 32FC1, uint16 -> 16UC1, uint8 -> mono8, (H, W, 3) uint8 -> bgr8.

    Raises:
        MessageError: an array that does not match the encoding.
    """
    img = np.asarray(image)
    if encoding is None:
        encoding = {("f4", 1): "32FC1", ("f8", 1): "64FC1", ("u2", 1): "16UC1",
                    ("u1", 1): "mono8", ("u1", 3): "bgr8"}.get(
            (img.dtype.str[1:], img.shape[2] if img.ndim == 3 else 1), "")
    if encoding not in IMAGE_ENCODINGS:
        raise MessageError(f"no Image encoding for a {img.dtype} array of shape {img.shape}")
    code, ch = IMAGE_ENCODINGS[encoding]
    if (img.ndim == 2 and ch != 1) or (img.ndim == 3 and img.shape[2] != ch) or img.ndim > 3:
        raise MessageError(f"array of shape {img.shape} does not fit encoding {encoding}")
    arr = np.ascontiguousarray(img, dtype=np.dtype("<" + code))
    return ImageLayout(arr.shape[0], arr.shape[1], encoding, arr.shape[1] * ch * arr.itemsize,
                       arr.tobytes())


def stamp_to_ns(stamp: Any) -> int:
    """builtin_interfaces/Time -> integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def pose_to_matrix(pose: Any) -> np.ndarray:
    """geometry_msgs/Pose -> 4 x 4 matrix.

    Raises:
        MessageError: non-finite position or a zero / non-finite quaternion.
    """
    p, q = pose.position, pose.orientation
    t = np.array([p.x, p.y, p.z], dtype=np.float64)
    quat = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(quat)) and np.linalg.norm(quat) > 1e-9):
        raise MessageError("pose has a non-finite position or an invalid quaternion")
    return pose_matrix(t, quat)


def transform_to_matrix(tf: Any) -> np.ndarray:
    """geometry_msgs/Transform -> 4 x 4 matrix (raises MessageError like pose_to_matrix)."""
    t, q = tf.translation, tf.rotation
    trans = np.array([t.x, t.y, t.z], dtype=np.float64)
    quat = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
    if not (np.all(np.isfinite(trans)) and np.all(np.isfinite(quat))
            and np.linalg.norm(quat) > 1e-9):
        raise MessageError("transform has a non-finite translation or an invalid quaternion")
    return pose_matrix(trans, quat)


def matrix_to_pose_fields(t: np.ndarray) -> tuple[tuple[float, float, float],
                                                   tuple[float, float, float, float]]:
    """4 x 4 matrix -> ``((x, y, z), (qx, qy, qz, qw))`` as Python floats."""
    t = np.asarray(t, dtype=np.float64)
    q = matrix_to_quaternion(t[:3, :3])
    return ((float(t[0, 3]), float(t[1, 3]), float(t[2, 3])),
            (float(q[0]), float(q[1]), float(q[2]), float(q[3])))


def _cdr_string(text: str) -> bytes:
    """A CDR string: uint32 length with the NUL, the UTF-8 bytes, the NUL."""
    raw = text.encode() + b"\0"
    return np.uint32(len(raw)).tobytes() + raw


def path_cdr(stamp_ns: int, frame: str, stamps_ns: np.ndarray, poses: np.ndarray) -> bytes:
    """A ``nav_msgs/Path`` as its serialized CDR message (little-endian, with the 4-byte
    encapsulation header, what ``rclpy`` publishes from bytes), built with numpy in one go:
    a path of 10 000 poses built as rclpy messages takes ~0.4 s of the node's thread (40 us
    per pose), this ~10 ms.

    Args:
        stamp_ns: the path's header stamp (ns); each pose's header has its own stamp.
        frame: the frame of the path and of every pose.
        stamps_ns: (N,) stamps of the poses (ns).
        poses: (N, 4, 4) the poses.
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    if len(stamps) != len(poses):
        raise MessageError(f"path: {len(stamps)} stamps for {len(poses)} poses")
    name = _cdr_string(frame)
    head = np.array(divmod(int(stamp_ns), 10**9), dtype="<i4").astype("<u4").tobytes() + name
    head += b"\0" * (-len(head) % 4) + np.uint32(len(poses)).tobytes()
    n = len(poses)
    if n == 0:
        return b"\0\1\0\0" + head
    # one PoseStamped: stamp (int32 sec, uint32 nanosec), frame_id, padding to 8, then the
    # 7 doubles; each element ends 8-aligned, so all but the first start 8-aligned (the first
    # starts where the head ends, offsets counted after the encapsulation header)
    def layout(start: int) -> np.dtype:
        pad = -(start + 8 + len(name)) % 8
        return np.dtype([("sec", "<i4"), ("nsec", "<u4"), ("frame", f"V{len(name)}"),
                         *([("pad", f"V{pad}")] if pad else []), ("pose", "<f8", (7,))])

    sec, nsec = np.divmod(stamps, 10**9)
    fields = np.concatenate([poses[:, :3, 3], matrix_to_quaternion(poses[:, :3, :3])], axis=1)
    first = np.zeros(1, layout(len(head)))
    rest = np.zeros(n - 1, layout(0))
    for arr, sl in ((first, slice(0, 1)), (rest, slice(1, n))):
        arr["sec"], arr["nsec"], arr["pose"] = sec[sl], nsec[sl], fields[sl]
        arr["frame"] = np.frombuffer(name, dtype=f"V{len(name)}")[0]
    return b"\0\1\0\0" + head + first.tobytes() + rest.tobytes()
