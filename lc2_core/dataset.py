"""The lc2 dataset folder: reader and atomic writer.

One format for every source (the simulator, real-data loaders): a ``dataset.json`` with the
sensors and the geodetic origin, and per session plain ``.npy`` arrays (loaded with
``allow_pickle=False``, memory-mapped), TUM trajectories and a geotag CSV::

    DATASET/
      dataset.json
      <session>/
        session.json  scan_stamps.npy  range.npy (N,H,W) f16  intensity.npy (N,H,W) u8
        gt.tum  odom.tum  image_stamps.npy  image_scan_index.npy  disparity.npy (M,h,w) f16
        depth_gt.npy (M,h,w) f16 (optional)  camera_gt.tum  geotags.csv  bag/ (optional)

The world frame is the local ENU ``map`` frame; the LiDAR frame is the body frame. A range
image holds one return per pixel at the beam's elevation and the column's azimuth (the
projection convention of :mod:`lc2_core.projection`), so :meth:`Session.scan_points`
recovers the scan's points exactly.

Writing goes to a temporary sibling directory that is renamed into place by
:meth:`DatasetWriter.commit`, so a half-written dataset never appears under its name.
"""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from lc2_core.errors import DatasetError, TrajectoryError
from lc2_core.io import (
    atomic_save_npy,
    atomic_write_json,
    atomic_write_text,
    clean_stale_staging,
    staging_prefix,
)
from lc2_core.sensors import LidarModel
from lc2_core.trajectory import Trajectory, read_tum, write_tum

__all__ = [
    "FORMAT",
    "VERSION",
    "CameraModel",
    "Dataset",
    "DatasetError",
    "DatasetWriter",
    "Geotags",
    "Session",
    "SessionWriter",
    "beam_directions",
    "open_dataset",
    "pixel_rays",
    "range_image_points",
]

FORMAT = "lc2-dataset"
VERSION = 1
GEOTAG_HEADER = "stamp,lat,lon,alt,x,y,z,yaw"


@dataclass(frozen=True)
class CameraModel:
    """A pinhole camera rigidly mounted on the LiDAR.

    Attributes:
        width, height: image size, pixels.
        K: (3, 3) float64 intrinsics.
        T_lidar_camera: (4, 4) float64 pose of the camera OPTICAL frame (z forward, x right,
            y down) in the LiDAR frame.
        hfov_deg: horizontal field of view, degrees.
    """

    width: int
    height: int
    K: np.ndarray
    T_lidar_camera: np.ndarray
    hfov_deg: float

    def to_json(self) -> dict[str, Any]:
        """The ``camera`` entry of ``dataset.json``."""
        return {"width": int(self.width), "height": int(self.height),
                "K": np.asarray(self.K, float).tolist(), "hfov_deg": float(self.hfov_deg),
                "T_lidar_camera": np.asarray(self.T_lidar_camera, float).tolist()}

    @staticmethod
    def from_json(data: dict[str, Any]) -> CameraModel:
        """Parse the ``camera`` entry.

        Raises:
            DatasetError: missing keys or wrong matrix shapes.
        """
        try:
            k = np.asarray(data["K"], dtype=np.float64)
            t = np.asarray(data["T_lidar_camera"], dtype=np.float64)
            cam = CameraModel(int(data["width"]), int(data["height"]), k, t,
                              float(data["hfov_deg"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise DatasetError(f"dataset.json camera entry is incomplete: {exc!r}") from exc
        if k.shape != (3, 3) or t.shape != (4, 4) or cam.width <= 0 or cam.height <= 0:
            raise DatasetError(f"dataset.json camera: K must be 3x3 and T_lidar_camera 4x4, "
                               f"got {k.shape} and {t.shape}")
        return cam


@dataclass(frozen=True)
class Geotags:
    """GNSS geotags of a session's images (one row per image).

    Attributes:
        stamps: (M,) float64 seconds.
        latlonalt: (M, 3) float64 degrees, degrees, metres.
        xyz: (M, 3) float64 local ENU ``map`` coordinates of the same fix.
        yaw: (M,) float64 heading of the camera's forward direction (radians, ENU); NaN =
            unknown.
    """

    stamps: np.ndarray
    latlonalt: np.ndarray
    xyz: np.ndarray
    yaw: np.ndarray

    def __len__(self) -> int:
        return int(self.stamps.shape[0])

    def to_csv(self) -> str:
        """The ``geotags.csv`` text."""
        buf = io.StringIO()
        buf.write(GEOTAG_HEADER + "\n")
        for t, (la, lo, al), (x, y, z), yw in zip(self.stamps, self.latlonalt, self.xyz,
                                                  self.yaw, strict=True):
            buf.write(f"{t:.9f},{la:.10f},{lo:.10f},{al:.4f},{x:.4f},{y:.4f},{z:.4f},{yw:.6f}\n")
        return buf.getvalue()

    @staticmethod
    def read_csv(path: Path) -> Geotags:
        """Parse a ``geotags.csv``.

        Raises:
            DatasetError: wrong header or a malformed row (file and line named).
        """
        with path.open(newline="") as fh:
            rows = list(csv.reader(fh))
        if not rows or ",".join(c.strip() for c in rows[0]) != GEOTAG_HEADER:
            raise DatasetError(f"{path}: expected the header {GEOTAG_HEADER!r}")
        vals = []
        for lineno, row in enumerate(rows[1:], 2):
            if not row:
                continue
            try:
                vals.append([float(c) for c in row])
            except ValueError:
                raise DatasetError(f"{path}:{lineno}: not a number in {row!r}") from None
            if len(row) != 8:
                raise DatasetError(f"{path}:{lineno}: expected 8 columns, got {len(row)}")
        arr = np.asarray(vals, dtype=np.float64).reshape(-1, 8)
        return Geotags(arr[:, 0].copy(), arr[:, 1:4].copy(), arr[:, 4:7].copy(),
                       arr[:, 7].copy())


def beam_directions(lidar: LidarModel, width: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Azimuth of each range-image column and elevation of each row, radians.

    Column ``c`` holds the azimuth of its pixel centre under the projection convention
    ``u = W/2 (1 - az / pi)``: ``az = pi (1 - (2c + 1) / W)`` (centre column = forward, +y
    is left). Row ``r`` holds beam ``r`` (top first).

    Returns:
        ``(azimuth (W,), elevation (H,))`` float64.
    """
    w = width or lidar.columns
    az = np.pi * (1.0 - (2.0 * np.arange(w) + 1.0) / w)
    return az, np.radians(np.asarray(lidar.elevations_deg, dtype=np.float64))


def pixel_rays(lidar: LidarModel) -> np.ndarray:
    """(H, W, 3) float32 unit ray of every range-image pixel."""
    az, el = beam_directions(lidar)
    ce = np.cos(el)[:, None]
    return np.stack([ce * np.cos(az)[None], ce * np.sin(az)[None],
                     np.broadcast_to(np.sin(el)[:, None], (el.size, az.size))],
                    axis=-1).astype(np.float32)


def range_image_points(range_image: np.ndarray, intensity: np.ndarray | None,
                       lidar: LidarModel, rays: np.ndarray | None = None
                       ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Points of a one-return-per-pixel range image (the inverse of the projection).

    Args:
        range_image: (H, W) metres, 0 = no return.
        intensity: (H, W) or None (zeros).
        rays: precomputed unit rays (``(H, W, 3)``) to save time over many scans.

    Returns:
        ``(xyz (K, 3) float32, {"intensity": (K,) float32, "ring": (K,) uint16})`` in
        row-major pixel order.
    """
    rays = pixel_rays(lidar) if rays is None else rays
    rng = np.asarray(range_image, dtype=np.float32)
    rows, cols = np.nonzero(rng > 0)
    xyz = rays[rows, cols] * rng[rows, cols, None]
    inten = (np.zeros(rows.size, np.float32) if intensity is None
             else np.asarray(intensity)[rows, cols].astype(np.float32))
    return np.ascontiguousarray(xyz), {"intensity": inten, "ring": rows.astype(np.uint16)}


def _load_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise DatasetError(f"cannot read {path}: {exc.strerror or exc}") from exc
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path} is not valid JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: expected a JSON object")
    return data


def _load_npy(path: Path, mmap: bool = True) -> np.ndarray:
    if not path.is_file():
        raise DatasetError(f"missing array {path}")
    try:
        return np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (ValueError, OSError) as exc:
        raise DatasetError(f"cannot load {path}: {exc}") from exc


def _load_tum(path: Path) -> Trajectory:
    if not path.is_file():
        raise DatasetError(f"missing trajectory {path}")
    try:
        return read_tum(path)
    except TrajectoryError as exc:
        raise DatasetError(str(exc)) from exc


class Session:
    """One recording of a dataset: scans, images, trajectories and geotags.

    Arrays are loaded lazily (memory-mapped) on first access, and their shapes are checked
    against each other and ``session.json``.
    """

    def __init__(self, path: Path, lidar: LidarModel) -> None:
        self.path = Path(path)
        self.info: dict[str, Any] = _load_json(self.path / "session.json")
        self._lidar = lidar
        try:
            self.name: str = str(self.info["name"])
            self.condition: str = str(self.info["condition"])
            self._n_scans = int(self.info["n_scans"])
            self._n_images = int(self.info["n_images"])
        except (KeyError, TypeError, ValueError) as exc:
            raise DatasetError(f"{self.path / 'session.json'}: missing or bad key {exc}") from exc

    def __len__(self) -> int:
        return self._n_scans

    def __repr__(self) -> str:
        return (f"Session({self.name!r}, {self.condition}, {self._n_scans} scans, "
                f"{self._n_images} images)")

    def _check(self, arr: np.ndarray, name: str, shape: Sequence[int | None]) -> np.ndarray:
        if arr.ndim != len(shape) or any(s is not None and a != s
                                         for a, s in zip(arr.shape, shape, strict=True)):
            want = "x".join("?" if s is None else str(s) for s in shape)
            raise DatasetError(f"{self.path / name}: shape {arr.shape}, expected {want}")
        return arr

    @property
    def length_m(self) -> float:
        """Travelled distance of the ground truth, metres (from ``session.json``)."""
        return float(self.info.get("length_m", 0.0))

    @cached_property
    def scan_stamps(self) -> np.ndarray:
        """(N,) float64 scan times, seconds."""
        arr = _load_npy(self.path / "scan_stamps.npy", mmap=False)
        return self._check(arr, "scan_stamps.npy", (self._n_scans,))

    @cached_property
    def range_images(self) -> np.ndarray:
        """(N, H, W) float16 memory-mapped range images, metres (0 = no return)."""
        arr = _load_npy(self.path / "range.npy")
        return self._check(arr, "range.npy", (self._n_scans, self._lidar.beams,
                                              self._lidar.columns))

    @cached_property
    def intensity(self) -> np.ndarray:
        """(N, H, W) uint8 memory-mapped intensity images."""
        arr = _load_npy(self.path / "intensity.npy")
        return self._check(arr, "intensity.npy", self.range_images.shape)

    @cached_property
    def _directions(self) -> np.ndarray:
        return pixel_rays(self._lidar)

    def scan_points(self, i: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """The points of scan ``i`` in the LiDAR frame, recovered from its range image.

        Returns:
            ``(xyz (K, 3) float32, {"intensity": (K,) float32, "ring": (K,) uint16})``, one
            point per valid pixel in row-major order.

        Raises:
            IndexError: ``i`` out of range.
        """
        if not -self._n_scans <= i < self._n_scans:
            raise IndexError(f"scan {i} out of range for {self._n_scans} scans")
        return range_image_points(self.range_images[i], self.intensity[i], self._lidar,
                                  self._directions)

    @cached_property
    def gt(self) -> Trajectory:
        """Ground-truth ``T_map_lidar`` at the scan stamps."""
        traj = _load_tum(self.path / "gt.tum")
        if len(traj) != self._n_scans:
            raise DatasetError(f"{self.path / 'gt.tum'}: {len(traj)} poses for "
                               f"{self._n_scans} scans")
        return traj

    @cached_property
    def odom(self) -> Trajectory:
        """Drifting LiDAR odometry ``T_odom_lidar`` at the scan stamps."""
        traj = _load_tum(self.path / "odom.tum")
        if len(traj) != self._n_scans:
            raise DatasetError(f"{self.path / 'odom.tum'}: {len(traj)} poses for "
                               f"{self._n_scans} scans")
        return traj

    @cached_property
    def image_stamps(self) -> np.ndarray:
        """(M,) float64 image times (a subset of the scan instants)."""
        arr = _load_npy(self.path / "image_stamps.npy", mmap=False)
        return self._check(arr, "image_stamps.npy", (self._n_images,))

    @cached_property
    def image_scan_index(self) -> np.ndarray:
        """(M,) int64 index of the scan taken at the same instant as each image."""
        arr = _load_npy(self.path / "image_scan_index.npy", mmap=False)
        arr = self._check(arr, "image_scan_index.npy", (self._n_images,))
        if arr.size and (arr.min() < 0 or arr.max() >= self._n_scans):
            raise DatasetError(f"{self.path / 'image_scan_index.npy'}: index out of range")
        return arr

    @cached_property
    def disparity(self) -> np.ndarray:
        """(M, h, w) float16 memory-mapped monocular disparity (unknown scale; 0 = invalid)."""
        arr = _load_npy(self.path / "disparity.npy")
        return self._check(arr, "disparity.npy", (self._n_images, None, None))

    @cached_property
    def depth_gt(self) -> np.ndarray | None:
        """(M, h, w) float16 ground-truth camera z-depth (0 = sky), or None when absent."""
        if not (self.path / "depth_gt.npy").is_file():
            return None
        arr = _load_npy(self.path / "depth_gt.npy")
        return self._check(arr, "depth_gt.npy", self.disparity.shape)

    @cached_property
    def camera_gt(self) -> Trajectory:
        """Ground-truth camera optical-frame poses ``T_map_camera`` at the image stamps."""
        traj = _load_tum(self.path / "camera_gt.tum")
        if len(traj) != self._n_images:
            raise DatasetError(f"{self.path / 'camera_gt.tum'}: {len(traj)} poses for "
                               f"{self._n_images} images")
        return traj

    @cached_property
    def geotags(self) -> Geotags:
        """The images' GNSS geotags."""
        path = self.path / "geotags.csv"
        if not path.is_file():
            raise DatasetError(f"missing {path}")
        tags = Geotags.read_csv(path)
        if len(tags) != self._n_images:
            raise DatasetError(f"{path}: {len(tags)} rows for {self._n_images} images")
        return tags

    @property
    def bag_path(self) -> Path | None:
        """The session's rosbag2 directory, or None when it has none."""
        bag = self.path / "bag"
        return bag if (bag / "metadata.yaml").is_file() else None


class Dataset:
    """An opened dataset folder (see :func:`open_dataset`)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        info = _load_json(self.path / "dataset.json")
        if info.get("format") != FORMAT:
            raise DatasetError(f"{self.path / 'dataset.json'}: format is "
                               f"{info.get('format')!r}, expected {FORMAT!r}")
        if info.get("version") != VERSION:
            raise DatasetError(f"{self.path / 'dataset.json'}: version {info.get('version')!r}"
                               f" is not supported (this lc2 reads version {VERSION})")
        self.info = info
        try:
            lid = info["lidar"]
            self.lidar = LidarModel.from_table(str(lid["name"]), lid["elevations_deg"],
                                               int(lid["columns"]), float(lid["max_range_m"]))
            org = info["geodetic_origin"]
            self.origin: tuple[float, float, float] = (float(org["lat"]), float(org["lon"]),
                                                       float(org["alt"]))
            self.sessions: list[str] = [str(s) for s in info["sessions"]]
        except (KeyError, TypeError, ValueError) as exc:
            raise DatasetError(f"{self.path / 'dataset.json'}: missing or bad entry "
                               f"{exc!r}") from exc
        self.camera = CameraModel.from_json(info.get("camera") or {})
        self._cache: dict[str, Session] = {}

    @property
    def source(self) -> str:
        """Who produced the dataset (``lc2-sim``, a loader name, ...)."""
        return str(self.info.get("source", ""))

    @property
    def seed(self) -> int | None:
        """The simulator seed, or None for real data."""
        seed = self.info.get("seed")
        return None if seed is None else int(seed)

    def session(self, name: str) -> Session:
        """Open a session by name.

        Raises:
            DatasetError: an unknown name or a broken session folder.
        """
        if name not in self.sessions:
            raise DatasetError(f"{self.path}: no session {name!r}; sessions: "
                               f"{', '.join(self.sessions)}")
        if name not in self._cache:
            self._cache[name] = Session(self.path / name, self.lidar)
        return self._cache[name]

    def __repr__(self) -> str:
        return f"Dataset({str(self.path)!r}, sessions={self.sessions})"


def open_dataset(path: str | Path) -> Dataset:
    """Open and validate a dataset folder.

    Raises:
        DatasetError: no ``dataset.json``, another format or version, or bad entries.
    """
    path = Path(path)
    if not (path / "dataset.json").is_file():
        raise DatasetError(f"{path} is not an lc2 dataset (no dataset.json)")
    return Dataset(path)


@dataclass
class SessionWriter:
    """Fills one session folder; arrays are preallocated memory-mapped ``.npy`` files.

    Create it with :meth:`DatasetWriter.session`, fill ``range`` / ``intensity`` /
    ``disparity`` / ``depth_gt`` row by row (so a long session never sits in memory), then
    call :meth:`finish` with the trajectories and geotags.
    """

    path: Path
    name: str
    condition: str
    n_scans: int
    n_images: int
    range: np.ndarray
    intensity: np.ndarray
    disparity: np.ndarray
    depth_gt: np.ndarray | None
    done: bool = field(default=False)

    def finish(self, *, scan_stamps: np.ndarray, gt: Trajectory, odom: Trajectory,
               image_stamps: np.ndarray, image_scan_index: np.ndarray, camera_gt: Trajectory,
               geotags: Geotags, info: dict[str, Any] | None = None) -> None:
        """Write the small files and ``session.json``; flush the arrays.

        Raises:
            DatasetError: lengths that disagree with ``n_scans`` / ``n_images``.
        """
        n, m = self.n_scans, self.n_images
        checks = [("scan_stamps", len(scan_stamps), n), ("gt", len(gt), n),
                  ("odom", len(odom), n), ("image_stamps", len(image_stamps), m),
                  ("image_scan_index", len(image_scan_index), m),
                  ("camera_gt", len(camera_gt), m), ("geotags", len(geotags), m)]
        for what, got, want in checks:
            if got != want:
                raise DatasetError(f"session {self.name}: {what} has {got} rows, expected {want}")
        idx = np.asarray(image_scan_index, dtype=np.int64)
        if m and (idx.min() < 0 or idx.max() >= n):
            raise DatasetError(f"session {self.name}: image_scan_index out of range")
        for arr in (self.range, self.intensity, self.disparity, self.depth_gt):
            if isinstance(arr, np.memmap):
                arr.flush()
        atomic_save_npy(self.path / "scan_stamps.npy", np.asarray(scan_stamps, np.float64))
        atomic_save_npy(self.path / "image_stamps.npy", np.asarray(image_stamps, np.float64))
        atomic_save_npy(self.path / "image_scan_index.npy", idx)
        write_tum(self.path / "gt.tum", gt)
        write_tum(self.path / "odom.tum", odom)
        write_tum(self.path / "camera_gt.tum", camera_gt)
        atomic_write_text(self.path / "geotags.csv", geotags.to_csv())
        length = float(np.linalg.norm(np.diff(gt.positions, axis=0), axis=1).sum()) if n else 0.0
        meta = {**(info or {}), "name": self.name, "condition": self.condition,
                "n_scans": n, "n_images": m, "length_m": round(length, 3)}
        atomic_write_json(self.path / "session.json", meta)
        self.done = True


class DatasetWriter:
    """Writes a dataset folder atomically: everything goes to a temporary sibling
    directory, which :meth:`commit` renames to ``path``.

    Usable as a context manager: it commits when the block succeeds and removes the
    temporary directory when it raises.

    Args:
        path: the dataset folder to create.
        lidar, camera: the sensors (written to ``dataset.json``).
        origin: geodetic origin ``(lat, lon, alt)`` of the ``map`` frame.
        source: producer name; seed: the simulator seed (None for real data).
        overwrite: replace an existing dataset at ``path`` on commit.
        extra: more entries for ``dataset.json``.

    Raises:
        DatasetError: ``path`` exists and ``overwrite`` is false.
    """

    def __init__(self, path: str | Path, *, lidar: LidarModel, camera: CameraModel,
                 origin: Sequence[float], source: str = "lc2-sim", seed: int | None = None,
                 overwrite: bool = False, extra: dict[str, Any] | None = None) -> None:
        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise DatasetError(f"{self.path} exists (pass overwrite to replace it)")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        clean_stale_staging(self.path.parent)  # what a killed writer left
        self.tmp = Path(tempfile.mkdtemp(prefix=staging_prefix(self.path.name), suffix=".tmp",
                                         dir=self.path.parent))
        self.lidar, self.camera = lidar, camera
        lat, lon, alt = (float(v) for v in origin)
        self.origin = (lat, lon, alt)
        self.source, self.seed, self.overwrite = source, seed, overwrite
        self.extra = dict(extra or {})
        self.sessions: dict[str, SessionWriter] = {}

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()

    def session_dir(self, name: str) -> Path:
        """The (temporary) folder of a session, e.g. to write its ``bag/`` into."""
        return self.tmp / name

    def session(self, name: str, condition: str, n_scans: int, n_images: int,
                image_shape: tuple[int, int], *, with_depth_gt: bool = True) -> SessionWriter:
        """Start a session: preallocate its arrays as memory-mapped ``.npy`` files.

        Raises:
            DatasetError: a repeated or unsafe name, or negative counts.
        """
        if name in self.sessions or not name or "/" in name or name.startswith("."):
            raise DatasetError(f"bad or repeated session name {name!r}")
        if n_scans < 0 or n_images < 0:
            raise DatasetError(f"session {name}: negative counts")
        d = self.session_dir(name)
        d.mkdir(parents=True)
        hw = (self.lidar.beams, self.lidar.columns)

        def mm(fname: str, dtype: Any, shape: tuple[int, ...]) -> np.ndarray:
            return np.lib.format.open_memmap(d / fname, mode="w+", dtype=dtype, shape=shape)

        sw = SessionWriter(
            d, name, condition, n_scans, n_images,
            mm("range.npy", np.float16, (n_scans, *hw)),
            mm("intensity.npy", np.uint8, (n_scans, *hw)),
            mm("disparity.npy", np.float16, (n_images, *image_shape)),
            mm("depth_gt.npy", np.float16, (n_images, *image_shape)) if with_depth_gt else None)
        self.sessions[name] = sw
        return sw

    def write_session(self, name: str, condition: str, *, range_images: np.ndarray,
                      intensity: np.ndarray, disparity: np.ndarray,
                      depth_gt: np.ndarray | None, **finish: Any) -> None:
        """Write a whole session from in-memory arrays (see :meth:`SessionWriter.finish`
        for the keyword arguments)."""
        disp = np.asarray(disparity)
        sw = self.session(name, condition, len(range_images), len(disp), disp.shape[1:3],
                          with_depth_gt=depth_gt is not None)
        sw.range[:] = range_images
        sw.intensity[:] = intensity
        sw.disparity[:] = disp
        if sw.depth_gt is not None:
            sw.depth_gt[:] = depth_gt
        sw.finish(**finish)

    def commit(self) -> Path:
        """Write ``dataset.json`` and move the dataset into place.

        Raises:
            DatasetError: a session that was started but not finished.
        """
        unfinished = [n for n, s in self.sessions.items() if not s.done]
        if unfinished:
            self.abort()
            raise DatasetError(f"sessions not finished: {', '.join(unfinished)}")
        info = {**self.extra, "format": FORMAT, "version": VERSION, "source": self.source,
                "seed": self.seed,
                "lidar": {"name": self.lidar.name,
                          "elevations_deg": [float(e) for e in self.lidar.elevations_deg],
                          "columns": self.lidar.columns, "max_range_m": self.lidar.max_range_m},
                "camera": self.camera.to_json(),
                "geodetic_origin": dict(zip(("lat", "lon", "alt"), self.origin, strict=True)),
                "sessions": list(self.sessions)}
        for sw in self.sessions.values():  # drop the memmaps before renaming
            sw.range = sw.intensity = sw.disparity = np.zeros(0)
            sw.depth_gt = None
        atomic_write_json(self.tmp / "dataset.json", info)
        self.tmp.chmod(0o755)  # mkdtemp makes it private; a dataset is for everyone
        old = None
        if self.path.exists():
            old = self.path.with_name(f".{self.path.name}.old-{os.getpid()}")
            os.replace(self.path, old)
        os.replace(self.tmp, self.path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        return self.path

    def abort(self) -> None:
        """Remove the temporary directory (nothing appears at ``path``)."""
        shutil.rmtree(self.tmp, ignore_errors=True)
