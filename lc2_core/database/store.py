"""The on-disk geotagged descriptor database: format, atomic writes, checksums, append.

A database is a directory::

    DB/
      manifest.json               format, version, encoder identity, origin, parts, checksums
      p<k>-<tag>-descriptors.npy  (n, D) float32, L2-normalised descriptors of one part
      p<k>-<tag>-geotags.npy      (n, 8) float64: stamp, lat, lon, alt, x, y, z, yaw
      p<k>-<tag>-names.npy        (n,) bytes (UTF-8): where each entry came from
      p<k>-<tag>-structure.npy    optional (n, P, 2) float16: each image's bird's-eye
                                  structure points for scan-to-image registration
                                  (lc2_core.registration; NaN rows pad to P)
      index-<kind>-<tag>.faiss    optional ANN index over all parts (faiss serialisation)

A *part* is one appended image session. Array files are immutable once written and
``manifest.json`` is the commit point:

* a new database is staged in a temporary sibling directory and renamed into place;
* rebuilding or appending to an existing database writes new, uniquely named files beside
  the old ones, then replaces ``manifest.json`` atomically (:mod:`lc2_core.io`), then deletes
  the files the new manifest no longer references.

So a crash at any point leaves either the old or the new database, never half of one; a
killed writer at worst leaves unreferenced files, which :func:`verify_database` reports and
the next write removes. Loading verifies every file's size, sha256, dtype and shape against
the manifest, and refuses a database made by another encoder before reading any array.
Nothing is unpickled: arrays are plain ``.npy`` parsed without pickle support.
"""

from __future__ import annotations

import datetime as _dt
import fcntl
import hashlib
import io
import json
import logging
import math
import os
import re
import secrets
import shutil
import tempfile
from collections.abc import Iterator, Mapping
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lc2_core.database.errors import (
    CameraMismatchError,
    DatabaseError,
    EncoderMismatchError,
    IntegrityError,
)
from lc2_core.geometry import rotation_angle
from lc2_core.io import atomic_open, atomic_write_json, clean_stale_staging, staging_prefix

__all__ = [
    "FORMAT",
    "GEOTAG_COLUMNS",
    "INDEX_CHECK_SAMPLES",
    "UNIT_TOL",
    "VERSION",
    "Database",
    "EncoderInfo",
    "PartData",
    "VerifyReport",
    "append_database",
    "append_part",
    "camera_record",
    "check_camera",
    "create_database",
    "load_database",
    "nearest_within",
    "read_manifest",
    "store_index",
    "verify_database",
    "write_index",
]

FORMAT = "lc2-database"
VERSION = 1
#: Columns of every ``geotags`` array.
GEOTAG_COLUMNS = ("stamp", "lat", "lon", "alt", "x", "y", "z", "yaw")
_OWNED = re.compile(r"^(p\d{4}-[0-9a-f]{8}-(descriptors|geotags|names|structure)\.npy"
                    r"|index-(ivf|hnsw)-[0-9a-f]{8}\.faiss)$")
#: Largest deviation of a descriptor norm from 1 (stored parts and queries alike).
UNIT_TOL = 1e-3
_LOCK = ".lc2-writer.lock"

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EncoderInfo:
    """Identity of the encoder that made (or must match) a database's descriptors.

    Attributes:
        name: encoder name (architecture / variant).
        weights_sha256: sha256 of its weights; the key that decides compatibility.
        dim: descriptor dimension.
        modality: ``"disparity"`` or ``"range"``.
    """

    name: str
    weights_sha256: str
    dim: int
    modality: str

    @classmethod
    def of(cls, encoder: Any, modality: str = "disparity") -> EncoderInfo:
        """The identity of an :class:`~lc2_core.model.Encoder`, an ``LC2Model`` (its encoder
        of ``modality``) or an :class:`EncoderInfo` (returned as is)."""
        if isinstance(encoder, EncoderInfo):
            return encoder
        branch = f"{modality}_encoder"
        if hasattr(encoder, branch):
            encoder = getattr(encoder, branch)
        try:
            return cls(str(encoder.name), str(encoder.weights_sha256), int(encoder.dim),
                       str(encoder.modality))
        except AttributeError as exc:
            raise DatabaseError(f"{type(encoder).__name__} is not an encoder (needs name, "
                                f"weights_sha256, dim, modality): {exc}") from None

    def to_json(self) -> dict[str, Any]:
        """Plain-data form for the manifest."""
        return {"name": self.name, "weights_sha256": self.weights_sha256, "dim": self.dim,
                "modality": self.modality}


def _is_structure(st: np.ndarray, n: int) -> bool:
    """Whether ``st`` has the stored structure's layout: float16 (n, P, 2)."""
    return st.dtype == np.float16 and st.ndim == 3 and st.shape[0] == n and st.shape[2] == 2


@dataclass(frozen=True)
class PartData:
    """One image session to write: descriptors with their geotags and entry names.

    Attributes:
        name: session name (e.g. ``day2``); unique within a database.
        source: where it came from (free text, e.g. ``dataset:/data/town#day2``).
        descriptors: (n, D) float32, L2-normalised.
        geotags: (n, 8) float64 in :data:`GEOTAG_COLUMNS` order (NaN = unknown).
        names: n entry names (file names, ``session/index``, ``topic@stamp``).
        structure: optional (n, P, 2) float16 bird's-eye structure points per image (NaN
            rows are padding; :func:`lc2_core.registration.image_structure`).
        structure_params: how ``structure`` was made (recorded in the manifest; the
            registration settings and the camera intrinsics).
        camera: the input geometry its descriptors were made for (recorded in the
            manifest, checked against the range queries' camera by :func:`check_camera`):
            ``{"width", "height", "K", "R_lidar_camera", "lidar", "lidar_fov_deg"}``: the
            camera whose images the disparity encoder saw and the LiDAR whose coverage
            they were cut to (:func:`camera_record`).
    """

    name: str
    source: str
    descriptors: np.ndarray
    geotags: np.ndarray
    names: list[str]
    structure: np.ndarray | None = None
    structure_params: dict[str, Any] | None = None
    camera: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        d, g = self.descriptors, self.geotags
        if d.ndim != 2 or d.shape[0] == 0 or d.dtype != np.float32:
            raise DatabaseError(f"part {self.name!r}: descriptors must be a non-empty (n, D) "
                                f"float32 array, got {d.dtype} {d.shape}")
        if g.shape != (d.shape[0], len(GEOTAG_COLUMNS)) or g.dtype != np.float64:
            raise DatabaseError(f"part {self.name!r}: geotags must be float64 "
                                f"({d.shape[0]}, {len(GEOTAG_COLUMNS)}), got {g.dtype} {g.shape}")
        if len(self.names) != d.shape[0]:
            raise DatabaseError(f"part {self.name!r}: {len(self.names)} names for "
                                f"{d.shape[0]} descriptors")
        if not np.isfinite(d).all():
            raise DatabaseError(f"part {self.name!r}: descriptors contain NaN or inf")
        norms = np.linalg.norm(d, axis=1)
        if np.abs(norms - 1).max() > UNIT_TOL:
            raise DatabaseError(f"part {self.name!r}: descriptors are not L2-normalised "
                                f"(norms {norms.min():.4f}..{norms.max():.4f})")
        if not np.isfinite(g[:, 4:6]).all():
            raise DatabaseError(f"part {self.name!r}: every entry needs a finite local x, y")
        st = self.structure
        if st is not None and not _is_structure(st, d.shape[0]):
            raise DatabaseError(f"part {self.name!r}: structure must be float16 "
                                f"({d.shape[0]}, P, 2), got {st.dtype} {st.shape}")


@dataclass(frozen=True)
class VerifyReport:
    """Outcome of :func:`verify_database`: ``problems`` make it invalid, ``warnings`` not."""

    path: Path
    count: int
    problems: list[str]
    warnings: list[str]

    @property
    def ok(self) -> bool:
        """True when no problem was found."""
        return not self.problems


# --------------------------------------------------------------------------- file level


class _HashingWriter:
    """File-like wrapper that hashes and counts what ``np.save`` writes through it."""

    def __init__(self, fh: Any) -> None:
        self.fh = fh
        self.sha = hashlib.sha256()
        self.size = 0

    def write(self, data: bytes) -> int:
        self.sha.update(data)
        self.size += len(data)
        return self.fh.write(data)


def _write_npy(directory: Path, fname: str, array: np.ndarray) -> dict[str, Any]:
    """Write one array atomically; return its manifest entry (sha256, bytes, dtype, shape)."""
    arr = np.ascontiguousarray(array)
    with atomic_open(directory / fname, "wb") as fh:
        writer = _HashingWriter(fh)
        np.lib.format.write_array(writer, arr, allow_pickle=False)
    return {"sha256": writer.sha.hexdigest(), "bytes": writer.size, "dtype": arr.dtype.str,
            "shape": list(arr.shape)}


def _write_blob(directory: Path, fname: str, data: bytes) -> dict[str, Any]:
    with atomic_open(directory / fname, "wb") as fh:
        fh.write(data)
    return {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}


def _check_size(path: Path, entry: Mapping[str, Any]) -> int:
    """The file's size, which must be the manifest's; raises IntegrityError otherwise."""
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise IntegrityError(f"{path}: missing ({exc.strerror})") from None
    if size != entry["bytes"]:
        raise IntegrityError(f"{path}: {size} bytes, manifest says {entry['bytes']}")
    return size


def _read_checked(path: Path, entry: Mapping[str, Any], verify: bool) -> bytearray:
    """Read a whole file into a writable buffer, checking its size and (optionally) sha256."""
    size = _check_size(path, entry)
    buf = bytearray(size)
    with open(path, "rb") as fh:
        if fh.readinto(buf) != size:
            raise IntegrityError(f"{path}: short read")
    if verify:
        digest = hashlib.sha256(buf).hexdigest()
        if digest != entry["sha256"]:
            raise IntegrityError(f"{path}: sha256 {digest[:12]}... does not match the "
                                 f"manifest's {entry['sha256'][:12]}... (file changed or "
                                 f"corrupted)")
    return buf


def _check_file(path: Path, entry: Mapping[str, Any], verify: bool) -> None:
    """Check a file's size and (optionally) sha256 by streaming it."""
    _check_size(path, entry)
    if verify:
        sha = hashlib.sha256()
        with open(path, "rb") as fh:
            while chunk := fh.read(1 << 23):
                sha.update(chunk)
        if sha.hexdigest() != entry["sha256"]:
            raise IntegrityError(f"{path}: sha256 {sha.hexdigest()[:12]}... does not match "
                                 f"the manifest's {entry['sha256'][:12]}... (file changed or "
                                 f"corrupted)")


def _read_npy(path: Path, entry: Mapping[str, Any], verify: bool) -> np.ndarray:
    """Parse a checked ``.npy`` buffer without pickle support; check dtype and shape."""
    buf = _read_checked(path, entry, verify)
    head = io.BytesIO(bytes(buf[:65536]))
    try:
        version = np.lib.format.read_magic(head)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(head)
        elif version == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(head)
        else:
            raise ValueError(f"unsupported .npy version {version}")
    except ValueError as exc:
        raise IntegrityError(f"{path}: not a readable .npy file: {exc}") from None
    if dtype.hasobject or fortran:
        raise IntegrityError(f"{path}: object or Fortran-ordered arrays are not accepted")
    if dtype.str != entry["dtype"] or list(shape) != list(entry["shape"]):
        raise IntegrityError(f"{path}: holds {dtype.str} {list(shape)}, manifest says "
                             f"{entry['dtype']} {entry['shape']}")
    count = int(np.prod(shape)) if shape else 1
    if head.tell() + count * dtype.itemsize != len(buf):
        raise IntegrityError(f"{path}: payload size does not match its header")
    return np.frombuffer(buf, dtype=dtype, count=count, offset=head.tell()).reshape(shape)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# ------------------------------------------------------------------------------ manifest


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def read_manifest(path: str | Path) -> dict[str, Any]:
    """Read and validate ``DB/manifest.json`` (structure only, not the array files).

    Raises:
        DatabaseError: no database at ``path``, bad JSON, another format, a newer version,
            or missing / mistyped keys.
    """
    path = Path(path)
    mpath = path / "manifest.json"
    if not mpath.is_file():
        raise DatabaseError(f"{path}: not an lc2 database (no manifest.json)")
    try:
        man = json.loads(mpath.read_text())
    except (OSError, ValueError) as exc:
        raise DatabaseError(f"{mpath}: unreadable manifest: {exc}") from None
    if not isinstance(man, dict) or man.get("format") != FORMAT:
        raise DatabaseError(f"{mpath}: not an {FORMAT} manifest")
    if not isinstance(man.get("version"), int) or man["version"] > VERSION:
        raise DatabaseError(f"{mpath}: format version {man.get('version')!r} is newer than "
                            f"this lc2 reads ({VERSION}); upgrade lc2")
    required = {"dim": int, "modality": str, "count": int, "encoder": dict, "parts": list,
                "files": dict, "geotag_columns": list}
    for key, typ in required.items():
        if not isinstance(man.get(key), typ):
            raise DatabaseError(f"{mpath}: key {key!r} missing or not a {typ.__name__}")
    if man["geotag_columns"] != list(GEOTAG_COLUMNS):
        raise DatabaseError(f"{mpath}: geotag columns {man['geotag_columns']} are not "
                            f"{list(GEOTAG_COLUMNS)}")
    _check_nested(man, mpath)
    return man


_NUMBER = (int, float)
_ENCODER_KEYS = {"name": str, "weights_sha256": str, "dim": int, "modality": str}
_FILE_KEYS = {"sha256": str, "bytes": int}
_NPY_KEYS = {**_FILE_KEYS, "dtype": str, "shape": list}
_PART_KEYS = {"name": str, "source": str, "count": int, "files": dict}
_INDEX_KEYS = {"kind": str, "file": str, "params": dict}
_CAMERA_KEYS = {"width": int, "height": int, "K": list, "R_lidar_camera": list,
                "lidar": str, "lidar_fov_deg": list}
#: index kind -> the search parameter :func:`~lc2_core.database.search.read_index_file` sets.
_INDEX_PARAM = {"ivf": "nprobe", "hnsw": "ef_search"}


def _fields(mpath: Path, where: str, obj: Any, keys: Mapping[str, type | tuple[type, ...]]
            ) -> None:
    """``obj`` must be a mapping holding every key of ``keys`` with a value of its type
    (``bool`` is not a number here, and numbers must be finite and counts >= 0)."""
    if not isinstance(obj, dict):
        raise DatabaseError(f"{mpath}: {where} must be a mapping, got {obj!r}")
    for key, typ in keys.items():
        value = obj.get(key)
        names = typ.__name__ if isinstance(typ, type) else "number"
        if not isinstance(value, typ) or isinstance(value, bool):
            raise DatabaseError(f"{mpath}: {where}: key {key!r} missing or not a {names} "
                                f"(got {value!r})")
        if isinstance(value, int | float) and not (math.isfinite(value) and
                                                   (typ is not int or value >= 0)):
            raise DatabaseError(f"{mpath}: {where}: key {key!r} = {value!r} is out of range")


def _check_nested(man: Mapping[str, Any], mpath: Path) -> None:
    """Validate the manifest below the top level: encoder, files, parts, index, origin.

    Every key a reader looks up is checked here, so a hand-edited or truncated manifest is
    one :class:`DatabaseError` naming the key, never a ``KeyError`` later; file names must
    be lc2's own (no path can point outside the database directory).
    """
    _fields(mpath, "encoder", man["encoder"], _ENCODER_KEYS)
    for key in ("dim", "modality"):
        if man["encoder"][key] != man[key]:
            raise DatabaseError(f"{mpath}: encoder {key} {man['encoder'][key]!r} is not the "
                                f"database's {key} {man[key]!r}")
    for fname, entry in man["files"].items():
        if not _OWNED.match(fname):
            raise DatabaseError(f"{mpath}: files: {fname!r} is not an lc2 database file name")
        npy = fname.endswith(".npy")
        _fields(mpath, f"files[{fname!r}]", entry, _NPY_KEYS if npy else _FILE_KEYS)
        if npy and not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0
                           for v in entry["shape"]):
            raise DatabaseError(f"{mpath}: files[{fname!r}]: shape {entry['shape']!r} is not "
                                f"a list of sizes")
    for k, part in enumerate(man["parts"]):
        _fields(mpath, f"parts[{k}]", part, _PART_KEYS)
        if part.get("camera") is not None:
            _check_camera_record(mpath, f"parts[{k}].camera", part["camera"])
        for kind, fname in part["files"].items():
            if fname not in man["files"]:
                raise DatabaseError(f"{mpath}: parts[{k}] ({part['name']!r}): {kind} file "
                                    f"{fname!r} has no entry in files")
    index = man.get("index")
    if index is not None:
        _fields(mpath, "index", index, _INDEX_KEYS)
        param = _INDEX_PARAM.get(index["kind"])
        if param is None:
            raise DatabaseError(f"{mpath}: index: kind {index['kind']!r} is not one of "
                                f"{', '.join(_INDEX_PARAM)}")
        if index["file"] not in man["files"]:
            raise DatabaseError(f"{mpath}: index: file {index['file']!r} has no entry in files")
        _fields(mpath, "index.params", index["params"], {param: int})
    origin = man.get("geodetic_origin")
    if origin is not None:
        _fields(mpath, "geodetic_origin", origin, dict.fromkeys(("lat", "lon", "alt"), _NUMBER))


def _check_camera_record(mpath: Path, where: str, rec: Any) -> None:
    _fields(mpath, where, rec, _CAMERA_KEYS)
    for key in ("K", "R_lidar_camera"):
        try:
            arr = np.asarray(rec[key], dtype=np.float64)
        except (TypeError, ValueError):
            arr = np.zeros(0)
        if arr.shape != (3, 3) or not np.isfinite(arr).all():
            raise DatabaseError(f"{mpath}: {where}: {key} must be a 3 x 3 matrix of numbers")
    fov = rec["lidar_fov_deg"]
    if (len(fov) != 2 or not all(isinstance(v, int | float) and not isinstance(v, bool)
                                 and math.isfinite(v) for v in fov)):
        raise DatabaseError(f"{mpath}: {where}: lidar_fov_deg must be [top, bottom] degrees")
    if rec["width"] <= 0 or rec["height"] <= 0:
        raise DatabaseError(f"{mpath}: {where}: width and height must be positive")


def camera_record(camera: Any, lidar: Any) -> dict[str, Any]:
    """The manifest's record of the input geometry: the camera's image size, intrinsics and
    rotation in the LiDAR frame (a :class:`~lc2_core.dataset.CameraModel`), and the vertical
    FoV of the LiDAR (a :class:`~lc2_core.sensors.LidarModel`) whose coverage the disparity
    inputs were cut to."""
    return {"width": int(camera.width), "height": int(camera.height),
            "K": np.asarray(camera.K, dtype=np.float64).tolist(),
            "R_lidar_camera": np.asarray(camera.T_lidar_camera,
                                         dtype=np.float64)[:3, :3].tolist(),
            "lidar": str(lidar.name),
            "lidar_fov_deg": [float(lidar.fov_up_deg), float(lidar.fov_down_deg)]}


def check_camera(db: Database, camera: Any, lidar: Any, *, rel_tol: float = 0.02,
                 angle_tol_deg: float = 1.0) -> None:
    """Refuse a database whose parts were made for another input geometry than the range
    queries' (``camera``, rendered from scans of ``lidar``): intrinsics relative to the
    image size within ``rel_tol``, mounting rotation within ``angle_tol_deg``, the LiDAR's
    vertical FoV (the coverage the images were cut to) within ``angle_tol_deg``. Parts
    without a record (older databases) are not checked.

    Raises:
        CameraMismatchError: naming the part and what differs.
    """
    want = camera_record(camera, lidar)
    wk = np.asarray(want["K"]) / [[want["width"]], [want["height"]], [1.0]]
    wr = np.asarray(want["R_lidar_camera"])
    for part in db.manifest["parts"]:
        rec = part.get("camera")
        if rec is None:
            continue
        hk = np.asarray(rec["K"], dtype=np.float64) / [[rec["width"]], [rec["height"]], [1.0]]
        scale = np.abs(wk[:2, :3]).max()
        if np.abs(hk[:2, :3] - wk[:2, :3]).max() > rel_tol * scale:
            raise CameraMismatchError(
                f"{db.path}: part {part['name']!r} was built from a camera with "
                f"intrinsics {np.round(hk[:2, :3], 3).tolist()} per image size, but the range "
                f"queries are rendered for {np.round(wk[:2, :3], 3).tolist()} (camera.width, "
                f"height, hfov_deg): set camera.* to the database's camera")
        rel = np.asarray(rec["R_lidar_camera"], dtype=np.float64).T @ wr
        angle = math.degrees(rotation_angle(rel))
        if angle > angle_tol_deg:
            raise CameraMismatchError(
                f"{db.path}: part {part['name']!r} was built from a camera mounted "
                f"{angle:.1f} deg away from the configured one (camera.yaw_deg, pitch_deg, "
                f"roll_deg): set camera.* to the database's camera")
        fov = np.asarray(rec["lidar_fov_deg"], dtype=np.float64)
        if np.abs(fov - want["lidar_fov_deg"]).max() > angle_tol_deg:
            raise CameraMismatchError(
                f"{db.path}: part {part['name']!r} was built for a LiDAR seeing "
                f"{fov[0]:+.1f} / {fov[1]:+.1f} deg ({rec['lidar']}), but the configured "
                f"sensor {want['lidar']} sees {want['lidar_fov_deg'][0]:+.1f} / "
                f"{want['lidar_fov_deg'][1]:+.1f} deg: its images were cut to what that LiDAR "
                f"covers; rebuild the database for this sensor (lc2 db build with this "
                f"sensor.* config)")


def _check_encoder(man: Mapping[str, Any], path: Path, expected: EncoderInfo) -> None:
    have = man["encoder"]
    if expected.modality != man["modality"]:
        raise EncoderMismatchError(
            f"{path} holds {man['modality']} descriptors; the given encoder is the "
            f"{expected.modality} encoder")
    if expected.dim != man["dim"]:
        raise EncoderMismatchError(
            f"{path} holds {man['dim']}-dimensional descriptors but encoder "
            f"{expected.name!r} produces {expected.dim}: rebuild the database with this "
            f"model (lc2 db build) or load the model it was built with")
    if expected.weights_sha256 != have.get("weights_sha256"):
        raise EncoderMismatchError(
            f"{path} was built with encoder {have.get('name')!r} (weights sha256 "
            f"{str(have.get('weights_sha256'))[:12]}...) but the loaded encoder is "
            f"{expected.name!r} (weights sha256 {expected.weights_sha256[:12]}...): "
            f"descriptors of different weights are not comparable; rebuild the database "
            f"with this model (lc2 db build) or load the model it was built with")


# ------------------------------------------------------------------------------ database


class Database:
    """A loaded database: all parts concatenated, read-only by convention.

    Attributes:
        path: the directory.
        manifest: the validated manifest.
        descriptors: (N, D) float32, L2-normalised.
        geotags: (N, 8) float64 in :data:`GEOTAG_COLUMNS` order.
        names_raw: (N,) UTF-8 bytes per entry (see :meth:`name`).
        ann: the deserialised faiss index when the database has one, else ``None``.
        structure: (N, P, 2) float16 structure points for registration (NaN = padding)
            when every part has them, else ``None``.
        index_problem: why the stored ANN index was not used (it failed the check against
            the descriptors on load; search is then exact), else ``None``.
    """

    def __init__(self, path: Path, manifest: dict[str, Any], descriptors: np.ndarray,
                 geotags: np.ndarray, names_raw: np.ndarray, ann: Any | None,
                 structure: np.ndarray | None = None, index_problem: str | None = None
                 ) -> None:
        self.path = path
        self.manifest = manifest
        self.descriptors = descriptors
        self.geotags = geotags
        self.names_raw = names_raw
        self.ann = ann
        self.structure = structure
        self.index_problem = index_problem
        self._tree: Any = None

    def __len__(self) -> int:
        return int(self.descriptors.shape[0])

    def __repr__(self) -> str:
        return (f"Database({str(self.path)!r}, {len(self)} x {self.dim} {self.modality}, "
                f"encoder {self.encoder.name!r}, index {self.index_kind})")

    @property
    def dim(self) -> int:
        """Descriptor dimension."""
        return int(self.manifest["dim"])

    @property
    def modality(self) -> str:
        """Modality of the stored descriptors (``disparity`` for camera databases)."""
        return str(self.manifest["modality"])

    @property
    def encoder(self) -> EncoderInfo:
        """Identity of the encoder that built the descriptors."""
        e = self.manifest["encoder"]
        return EncoderInfo(e["name"], e["weights_sha256"], int(e["dim"]), e["modality"])

    @property
    def origin(self) -> tuple[float, float, float] | None:
        """Geodetic origin (lat, lon, alt) of the local ENU frame, or ``None``."""
        o = self.manifest.get("geodetic_origin")
        return None if o is None else (float(o["lat"]), float(o["lon"]), float(o["alt"]))

    @property
    def index_kind(self) -> str:
        """``flat`` (exact only) or the stored ANN index kind."""
        idx = self.manifest.get("index")
        return "flat" if not idx else str(idx["kind"])

    @property
    def stamps(self) -> np.ndarray:
        """(N,) image stamps (NaN when unknown)."""
        return self.geotags[:, 0]

    @property
    def latlonalt(self) -> np.ndarray:
        """(N, 3) geodetic geotags (NaN when the database has no origin)."""
        return self.geotags[:, 1:4]

    @property
    def xyz(self) -> np.ndarray:
        """(N, 3) local ENU geotags in the map frame, metres."""
        return self.geotags[:, 4:7]

    @property
    def yaw(self) -> np.ndarray:
        """(N,) camera heading, radians CCW from east (NaN when unknown)."""
        return self.geotags[:, 7]

    def structure_points(self, i: int) -> np.ndarray | None:
        """(M, 2) float32 structure points of entry ``i`` (image level frame, x forward,
        y left), or ``None`` when the database has none."""
        if self.structure is None:
            return None
        pts = np.asarray(self.structure[i], dtype=np.float32)
        return pts[np.isfinite(pts[:, 0])]

    def name(self, i: int) -> str:
        """Name of entry ``i`` (file name, ``session/index`` or ``topic@stamp``)."""
        return bytes(self.names_raw[i]).decode("utf-8")

    def part_of(self, i: int) -> str:
        """Name of the part (session) that entry ``i`` belongs to."""
        start = 0
        for part in self.manifest["parts"]:
            if i < start + part["count"]:
                return str(part["name"])
            start += part["count"]
        raise IndexError(i)

    def within_radius(self, xy: np.ndarray, radius_m: float) -> np.ndarray:
        """Sorted indices of entries whose horizontal geotag lies within ``radius_m`` of
        ``xy`` (map frame). Horizontal only: geotag altitude is the noisiest coordinate."""
        return np.sort(np.asarray(self._kdtree().query_ball_point(
            np.asarray(xy, dtype=np.float64)[:2], radius_m), dtype=np.int64))

    def nearest_within(self, points: np.ndarray, radius_m: float, k: int) -> np.ndarray:
        """(P, k) indices of the ``k`` entries nearest each of (P, 2) map points within
        ``radius_m`` (horizontal), nearest first, -1 where there are fewer
        (:func:`nearest_within`)."""
        return nearest_within(self._kdtree(), points, radius_m, k)

    def _kdtree(self) -> Any:
        """The KD-tree of the horizontal geotags, built on first use."""
        if self._tree is None:
            from scipy.spatial import cKDTree

            self._tree = cKDTree(self.xyz[:, :2])
        return self._tree


def nearest_within(tree: Any, points: np.ndarray, radius_m: float, k: int) -> np.ndarray:
    """(P, k) indices of the ``k`` points of a ``scipy.spatial.cKDTree`` nearest each of
    (P, 2) ``points`` within ``radius_m``, nearest first, -1 where there are fewer.

    One vectorised query (a ball query per point returns Python lists, ten times slower for
    the thousands of points of a sequence trail)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    dist, idx = tree.query(pts, k=int(k), distance_upper_bound=float(radius_m))
    idx = np.asarray(idx, dtype=np.int64).reshape(len(pts), int(k))
    idx[~np.isfinite(np.asarray(dist).reshape(len(pts), int(k)))] = -1
    return idx


def _load_part(path: Path, man: Mapping[str, Any], part: Mapping[str, Any], verify: bool
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """One part's descriptors, geotags, names and structure (None when it has none), their
    sizes, dtypes and shapes checked (and sha256 with ``verify``)."""
    arrays = {kind: _read_npy(path / fname, man["files"][fname], verify)
              for kind, fname in part["files"].items()}
    d, g, n = arrays.get("descriptors"), arrays.get("geotags"), arrays.get("names")
    if d is None or g is None or n is None:
        raise IntegrityError(f"{path}: part {part.get('name')!r} lacks an array")
    if not (d.shape[0] == g.shape[0] == n.shape[0] == part["count"]):
        raise IntegrityError(f"{path}: part {part.get('name')!r} arrays disagree on the "
                             f"entry count ({d.shape[0]}, {g.shape[0]}, {n.shape[0]}; "
                             f"manifest {part['count']})")
    if d.ndim != 2 or d.shape[1] != man["dim"] or d.dtype != np.float32:
        raise IntegrityError(f"{path}: part {part.get('name')!r} descriptors are "
                             f"{d.dtype} {d.shape}, expected float32 (n, {man['dim']})")
    if g.shape[1:] != (len(GEOTAG_COLUMNS),) or g.dtype != np.float64:
        raise IntegrityError(f"{path}: part {part.get('name')!r} geotags are "
                             f"{g.dtype} {g.shape}")
    if n.dtype.kind != "S":
        raise IntegrityError(f"{path}: part {part.get('name')!r} names are {n.dtype}")
    st = arrays.get("structure")
    if st is not None and not _is_structure(st, part["count"]):
        raise IntegrityError(f"{path}: part {part.get('name')!r} structure is "
                             f"{st.dtype} {st.shape}, expected float16 (n, P, 2)")
    return d, g, n, st


def _check_parts(path: Path, man: Mapping[str, Any]) -> None:
    """Verify every part as :func:`load_database` does (sha256, dtypes, shapes, counts),
    one part in memory at a time."""
    _check_total(path, man, sum(_load_part(path, man, part, True)[0].shape[0]
                                for part in man["parts"]))


def _check_total(path: Path, man: Mapping[str, Any], total: int) -> None:
    """The parts' entries must add up to the manifest's count, and there must be a part."""
    if total != man["count"]:
        raise IntegrityError(f"{path}: parts hold {total} entries, manifest count is "
                             f"{man['count']}")
    if not man["parts"]:
        raise IntegrityError(f"{path}: the database has no parts")


def _load_parts(path: Path, man: Mapping[str, Any], verify: bool
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    desc, geo, names, structure = [], [], [], []
    for part in man["parts"]:
        d, g, n, st = _load_part(path, man, part, verify)
        structure.append(st)
        desc.append(d)
        geo.append(g)
        names.append(n)
    _check_total(path, man, sum(d.shape[0] for d in desc))
    width = max(n.dtype.itemsize for n in names)
    cat = (lambda xs: xs[0]) if len(desc) == 1 else np.concatenate
    st_all = None
    present = [st for st in structure if st is not None]
    if len(present) == len(structure):
        p = max(st.shape[1] for st in present)
        st_all = cat([np.pad(st, ((0, 0), (0, p - st.shape[1]), (0, 0)),
                             constant_values=np.nan) for st in present])
    return (cat(desc), cat(geo),
            names[0] if len(names) == 1 else np.concatenate([n.astype(f"S{width}")
                                                             for n in names]), st_all)


def load_database(path: str | Path, *, encoder: Any | None = None,
                  verify: bool = True) -> Database:
    """Load a database, verifying it and (optionally) the encoder that will query it.

    Args:
        path: database directory.
        encoder: an ``Encoder``, an ``LC2Model`` or an :class:`EncoderInfo`; when given, a
            database made by other weights, another dimension or modality is refused
            before any array is read. For an ``LC2Model`` the encoder of the database's
            modality is compared (the queries' encoder is its trained partner).
        verify: check every file's sha256 (sizes, dtypes and shapes are always checked).

    Raises:
        DatabaseError: no / malformed database. IntegrityError: a file does not match the
            manifest. EncoderMismatchError: built by another encoder.
    """
    path = Path(path)
    man = read_manifest(path)
    if encoder is not None:
        _check_encoder(man, path, EncoderInfo.of(encoder, man["modality"]))
    desc, geo, names, structure = _load_parts(path, man, verify)
    ann, index_problem = None, None
    if man.get("index"):
        from lc2_core.database.search import read_index_file

        fname = man["index"]["file"]
        _check_file(path / fname, man["files"][fname], verify)
        ann = read_index_file(path / fname, man["index"]["params"])
        if ann.ntotal != man["count"] or ann.d != man["dim"]:
            raise IntegrityError(f"{path}: index holds {ann.ntotal} x {ann.d}, database is "
                                 f"{man['count']} x {man['dim']}")
        index_problem = _index_mismatch(ann, desc)
        if index_problem is not None:
            log.warning("%s: the stored %s index does not match the descriptors (%s); "
                        "searching exactly instead. Rebuild it: lc2 db index %s --kind %s",
                        path, man["index"]["kind"], index_problem, path, man["index"]["kind"])
            ann = None
    return Database(path, man, desc, geo, names, ann, structure, index_problem)


#: stored descriptors queried against a loaded ANN index to check it (evenly spaced).
INDEX_CHECK_SAMPLES = 64
_INDEX_CHECK_K = 8
_SCORE_TOL = 1e-3


def _index_mismatch(ann: Any, descriptors: np.ndarray) -> str | None:
    """Why the ANN index does not index ``descriptors``, or ``None`` when it does.

    The sha256 in the manifest only proves the file is the one the manifest names, not
    that it was built from these descriptors (a crafted or mixed-up index has a correct
    checksum when the manifest is rewritten with it). So a deterministic sample of stored
    descriptors is searched: every id returned must score (its stored descriptor . query)
    what the index says, and nearly every query must find itself (score 1).
    """
    n = descriptors.shape[0]
    rows = np.unique(np.linspace(0, n - 1, min(n, INDEX_CHECK_SAMPLES)).astype(np.int64))
    queries = np.ascontiguousarray(descriptors[rows])
    scores, ids = ann.search(queries, min(_INDEX_CHECK_K, n))
    scores, ids = np.asarray(scores, dtype=np.float64), np.asarray(ids, dtype=np.int64)
    valid = (ids >= 0) & (ids < n)
    if not valid[:, 0].all():
        return "it returns no entry for stored descriptors"
    true = np.einsum("qd,qkd->qk", queries.astype(np.float64),
                     descriptors[np.where(valid, ids, 0)].astype(np.float64))
    wrong = valid & (np.abs(true - scores) > _SCORE_TOL)
    if wrong.any():
        q, k = np.argwhere(wrong)[0]
        return (f"entry {int(ids[q, k])} scores {scores[q, k]:.4f} in the index but "
                f"{true[q, k]:.4f} by its stored descriptor")
    found = (scores[:, 0] >= 1.0 - _SCORE_TOL).mean()
    if found < 0.9:
        return f"only {found:.0%} of {rows.size} stored descriptors retrieve themselves"
    return None


# ------------------------------------------------------------------------------- writing


@contextmanager
def _staging(path: Path, fresh: bool) -> Iterator[tuple[Path, list[str]]]:
    """Where new files go, and the list of them written so far.

    Fresh: a temporary sibling directory, renamed to ``path`` when the body succeeds.
    Existing: ``path`` itself (new files have unique names); on failure the files written
    are removed, so the old manifest and its files stay untouched either way.
    """
    written: list[str] = []
    if fresh:
        path.parent.mkdir(parents=True, exist_ok=True)
        clean_stale_staging(path.parent)  # what a killed build left
        stage = Path(tempfile.mkdtemp(prefix=staging_prefix(path.name), suffix=".tmp",
                                      dir=path.parent))
        try:
            yield stage, written
            _fsync_dir(stage)
            os.rename(stage, path)
            _fsync_dir(path.parent)
        except BaseException:
            shutil.rmtree(stage, ignore_errors=True)
            raise
    else:
        try:
            yield path, written
        except BaseException:
            for fname in written:
                (path / fname).unlink(missing_ok=True)
            raise


@contextmanager
def _writer_lock(path: Path) -> Iterator[None]:
    """Hold the database's writer lock (``flock`` on ``DB/.lc2-writer.lock``) so two writers
    cannot both read the same manifest and lose one's commit; readers never block.

    Raises:
        DatabaseError: another process is writing this database.
    """
    fd = os.open(path / _LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise DatabaseError(f"{path} is being written by another process; try again "
                                f"when it has finished") from None
        yield
    finally:
        os.close(fd)


def _write_part(stage: Path, written: list[str], seq: int, part: PartData
                ) -> tuple[dict[str, Any], dict[str, Any]]:
    tag = f"p{seq:04d}-{secrets.token_hex(4)}"
    encoded = [n.encode("utf-8") for n in part.names]
    width = max(1, max(len(n) for n in encoded))
    arrays = {"descriptors": part.descriptors, "geotags": part.geotags,
              "names": np.array(encoded, dtype=f"S{width}")}
    if part.structure is not None:
        arrays["structure"] = part.structure
    files, entries = {}, {}
    for kind, arr in arrays.items():
        fname = f"{tag}-{kind}.npy"
        written.append(fname)
        entries[fname] = _write_npy(stage, fname, arr)
        files[kind] = fname
    meta = {"name": part.name, "source": part.source, "count": int(part.descriptors.shape[0]),
            "created": _now(), "files": files}
    if part.structure is not None:
        meta["structure"] = dict(part.structure_params or {})
    if part.camera is not None:
        meta["camera"] = dict(part.camera)
    return meta, entries


def _write_ann(stage: Path, written: list[str], descriptors: np.ndarray | None,
               spec: Mapping[str, Any], base: Any | None = None
               ) -> tuple[dict[str, Any], dict[str, Any], Any]:
    """Build (or extend ``base`` with new rows; ``descriptors`` None: write ``base`` as it
    is) and write the ANN index."""
    from lc2_core.database.search import build_index, stream_index

    if base is None:
        assert descriptors is not None  # an index is built from descriptors
        index, params = build_index(descriptors, spec)
    else:
        index, params = base, dict(spec)
        if descriptors is not None:
            index.add(np.ascontiguousarray(descriptors, dtype=np.float32))
    fname = f"index-{params['kind']}-{secrets.token_hex(4)}.faiss"
    written.append(fname)
    sha, size = hashlib.sha256(), 0
    with atomic_open(stage / fname, "wb") as fh:
        def write(chunk: bytes) -> None:
            nonlocal size
            fh.write(chunk)
            sha.update(chunk)
            size += len(chunk)

        stream_index(index, write)
    entry = {"sha256": sha.hexdigest(), "bytes": size}
    return {"kind": params["kind"], "file": fname, "params": params,
            "count": int(index.ntotal)}, {fname: entry}, index


def _commit(path: Path, stage: Path, man: dict[str, Any], fresh: bool) -> None:
    atomic_write_json(stage / "manifest.json", man)
    if not fresh:
        _fsync_dir(path)
        keep = set(man["files"])
        for f in path.iterdir():
            if f.name not in keep and (_OWNED.match(f.name) or f.name.endswith(".tmp")):
                f.unlink(missing_ok=True)


def create_database(path: str | Path, part: PartData, encoder: EncoderInfo,
                    origin: tuple[float, float, float] | None, *, overwrite: bool = False,
                    index: Mapping[str, Any] | None = None) -> Database:
    """Write a new database holding one part (atomically; see the module docstring).

    Args:
        path: database directory to create.
        part: the first image session.
        encoder: identity of the encoder that made ``part.descriptors``.
        origin: geodetic origin (lat, lon, alt) of the local ENU frame, or ``None`` when the
            geotags are local only.
        overwrite: replace an existing database at ``path`` (old one stays loadable until
            the new one is complete).
        index: ANN index spec (``{"kind": "ivf" | "hnsw", ...}``, see
            :func:`lc2_core.database.search.build_index`); ``None`` = exact search only.

    Raises:
        DatabaseError: ``path`` exists and is not a database, or exists without
            ``overwrite``, or the part does not match the encoder's dimension.
    """
    path = Path(path)
    if part.descriptors.shape[1] != encoder.dim:
        raise DatabaseError(f"descriptors have dimension {part.descriptors.shape[1]}, "
                            f"encoder {encoder.name!r} says {encoder.dim}")
    fresh = not path.exists()
    if not fresh:
        read_manifest(path)  # only ever replace a database, never arbitrary directories
        if not overwrite:
            raise DatabaseError(f"{path} already exists (use overwrite / --force to replace "
                                f"it, or append to it)")
    with (nullcontext() if fresh else _writer_lock(path),
          _staging(path, fresh) as (stage, written)):
        meta, files = _write_part(stage, written, 0, part)
        man: dict[str, Any] = {
            "format": FORMAT, "version": VERSION, "created": _now(), "modified": _now(),
            "modality": encoder.modality, "dim": encoder.dim, "dtype": "float32",
            "metric": "inner_product (unit vectors; distance = sqrt(2 - 2 ip))",
            "encoder": encoder.to_json(),
            "geodetic_origin": None if origin is None else
            {"lat": float(origin[0]), "lon": float(origin[1]), "alt": float(origin[2])},
            "count": meta["count"], "geotag_columns": list(GEOTAG_COLUMNS),
            "parts": [meta], "files": files, "index": None}
        if index is not None and index.get("kind", "flat") != "flat":
            man["index"], entry, _ = _write_ann(stage, written, part.descriptors, index)
            man["files"].update(entry)
        _commit(path, stage, man, fresh)
    return load_database(path, verify=False)


def append_database(path: str | Path, part: PartData, encoder: EncoderInfo) -> Database:
    """Append one image session to an existing database without re-encoding the others,
    and load the result (:func:`append_part`, then :func:`load_database`).

    Raises:
        As :func:`append_part`.
    """
    append_part(path, part, encoder)
    return load_database(path, verify=False)


def append_part(path: str | Path, part: PartData, encoder: EncoderInfo) -> dict[str, Any]:
    """Append one image session to an existing database; returns the new manifest.

    Existing array files are not rewritten; the new part's files are written beside them
    and the manifest (count, parts, checksums) is replaced atomically. The existing parts
    are verified first, one at a time, so a database streamed part by part (then indexed
    once by :func:`store_index`) is built in the memory of its largest part. A stored ANN
    index is extended with the new vectors (same trained quantiser) and rewritten; it is
    held in memory for that, with the descriptors it is checked against.

    Raises:
        DatabaseError: no database, a part of that name already exists.
        EncoderMismatchError: the new descriptors come from another encoder.
        IntegrityError: the existing database fails verification.
    """
    path = Path(path)
    read_manifest(path)
    with _writer_lock(path):
        return _append_locked(path, part, encoder)


def _append_locked(path: Path, part: PartData, encoder: EncoderInfo) -> dict[str, Any]:
    man = json.loads(json.dumps(read_manifest(path)))
    _check_encoder(man, path, EncoderInfo.of(encoder, man["modality"]))
    db = load_database(path) if man.get("index") else None
    if db is None:
        _check_parts(path, man)
    if any(p["name"] == part.name for p in man["parts"]):
        raise DatabaseError(f"{path} already has a part named {part.name!r}")
    if part.descriptors.shape[1] != man["dim"]:
        raise EncoderMismatchError(f"new descriptors have dimension "
                                   f"{part.descriptors.shape[1]}, {path} holds {man['dim']}")
    with _staging(path, False) as (stage, written):
        meta, files = _write_part(stage, written, len(man["parts"]), part)
        man["parts"].append(meta)
        man["files"].update(files)
        man["count"] += meta["count"]
        man["modified"] = _now()
        if db is not None:
            old = man["index"]
            del man["files"][old["file"]]
            if db.ann is not None:  # extend it with the new vectors
                man["index"], entry, _ = _write_ann(stage, written, part.descriptors,
                                                    old["params"], base=db.ann)
            else:  # it failed the check on load: rebuild it from every descriptor
                man["index"], entry, _ = _write_ann(
                    stage, written, np.concatenate([db.descriptors, part.descriptors]),
                    {**old["params"], "kind": old["kind"]})
            man["files"].update(entry)
        _commit(path, stage, man, False)
    return man


def write_index(path: str | Path, spec: Mapping[str, Any] | None) -> Database:
    """Build (or, with ``spec`` None / kind ``flat``, drop) the ANN index of a database, and
    load the result (:func:`store_index`, then :func:`load_database`)."""
    store_index(path, spec)
    return load_database(path, verify=False)


def store_index(path: str | Path, spec: Mapping[str, Any] | None) -> dict[str, Any]:
    """Build (or, with ``spec`` None / kind ``flat``, drop) the ANN index of a database;
    returns the new manifest. The parts are verified, then read one at a time into the
    index (:func:`lc2_core.database.search.build_index_from_chunks`), so memory holds the
    index and one part, not every descriptor."""
    from lc2_core.database.search import build_index_from_chunks

    path = Path(path)
    read_manifest(path)
    with _writer_lock(path):
        man = json.loads(json.dumps(read_manifest(path)))
        _check_parts(path, man)
        if man.get("index"):
            del man["files"][man["index"]["file"]]
            man["index"] = None
        with _staging(path, False) as (stage, written):
            if spec is not None and spec.get("kind", "flat") != "flat":
                def chunks() -> Iterator[np.ndarray]:
                    for part in man["parts"]:
                        yield _load_part(path, man, part, False)[0]

                index, params = build_index_from_chunks(chunks, man["count"], man["dim"], spec)
                man["index"], entry, _ = _write_ann(stage, written, None, params, base=index)
                man["files"].update(entry)
            man["modified"] = _now()
            _commit(path, stage, man, False)
    return man


# ------------------------------------------------------------------------------ checking


def verify_database(path: str | Path) -> VerifyReport:
    """Check everything: manifest, every checksum, shapes, counts, unit-norm finite
    descriptors, finite local geotags, the index; list unreferenced files as warnings.

    Never raises for a bad database; the problems are in the report.
    """
    path = Path(path)
    problems: list[str] = []
    warnings: list[str] = []
    try:
        man = read_manifest(path)
    except DatabaseError as exc:
        return VerifyReport(path, 0, [str(exc)], [])
    try:
        db = load_database(path, verify=True)
    except DatabaseError as exc:
        return VerifyReport(path, 0, [str(exc)], [])
    norms = np.linalg.norm(db.descriptors, axis=1)
    bad = ~np.isfinite(norms) | (np.abs(norms - 1) > UNIT_TOL)
    if bad.any():
        problems.append(f"{int(bad.sum())} descriptors are not finite unit vectors "
                        f"(first: entry {int(np.flatnonzero(bad)[0])})")
    if not np.isfinite(db.xyz[:, :2]).all():
        problems.append("some entries have a non-finite local x, y geotag")
    if db.origin is not None and not np.isfinite(db.latlonalt[:, :2]).all():
        problems.append("some entries have a non-finite lat, lon although the database "
                        "has a geodetic origin")
    if db.index_problem is not None:
        problems.append(f"the {db.index_kind} index does not match the descriptors "
                        f"({db.index_problem}); rebuild it with lc2 db index")
    names = [p["name"] for p in man["parts"]]
    if len(set(names)) != len(names):
        problems.append(f"duplicate part names: {names}")
    referenced = set(man["files"]) | {"manifest.json", _LOCK}
    for f in sorted(path.iterdir()):
        if f.name not in referenced:
            warnings.append(f"unreferenced file {f.name} (left by an interrupted write; the "
                            f"next write removes lc2's own)")
    return VerifyReport(path, len(db), problems, warnings)
