"""Build or extend a database: read a source, turn each image into disparity, encode in
batches with the disparity encoder, write atomically.

Images become disparity by their source's kind: ``disparity`` as is, ``depth`` inverted,
``rgb`` through a :class:`~lc2_core.database.depth_plugin.DepthPlugin`, ``stereo`` pairs
through SGBM. The encoder's ``prepare_disparity`` then normalises (shared depth domain) and
resizes to the network input. Nothing is written until every image is encoded, so an
interrupted build leaves the disk as it was.

A source that knows its camera (a ``camera`` attribute with ``K`` and ``T_lidar_camera``:
dataset folders) also gets each image's bird's-eye structure points stored
(:func:`lc2_core.registration.stored_structure`), which the relocalizer needs for
scan-to-image registration (``registration.enabled``).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lc2_core.config import Config
from lc2_core.database.depth_plugin import DepthPlugin
from lc2_core.database.errors import SourceError
from lc2_core.database.search import index_spec
from lc2_core.database.sources import ImageSource, Sample, harmonise_geotags
from lc2_core.database.stereo import sgbm_disparity
from lc2_core.database.store import (
    Database,
    EncoderInfo,
    PartData,
    append_database,
    create_database,
    load_database,
)

__all__ = ["BuildStats", "append_source", "build_database", "encode_source",
           "source_camera", "structure_params", "to_disparity"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BuildStats:
    """What a build did: entries encoded, images skipped, wall time and throughput."""

    count: int
    skipped: int
    seconds: float

    @property
    def images_per_s(self) -> float:
        """Encoded images per second (reading, conversion and encoding together)."""
        return self.count / self.seconds if self.seconds > 0 else 0.0


def to_disparity(sample: Sample, kind: str, cfg: Config,
                 plugin: DepthPlugin | None = None) -> np.ndarray:
    """One source image -> unscaled float32 disparity (H, W), 0 = invalid.

    Raises:
        SourceError: an RGB image without a depth plug-in, a stereo sample without its right
            image, or an image that is not 2-D where disparity / depth is expected.
    """
    img = sample.image
    if kind == "stereo":
        if sample.right is None:
            raise SourceError(f"{sample.name}: stereo source without a right image")
        return sgbm_disparity(img, sample.right, num_disparities=cfg.database.sgbm_num_disparities,
                              block_size=cfg.database.sgbm_block_size)
    if kind == "rgb" or img.ndim == 3:
        if plugin is None:
            raise SourceError(f"{sample.name} is a colour image: give a depth model "
                              f"(--depth-model FILE.onnx|.pt) to turn it into disparity")
        return plugin(img)
    d = np.asarray(img, dtype=np.float32)
    valid = np.isfinite(d) & (d > 0)
    if kind == "depth":
        return np.where(valid, np.float32(1.0) / np.where(valid, d, 1), 0).astype(np.float32)
    if kind != "disparity":
        raise SourceError(f"unknown image kind {kind!r}")
    return np.where(valid, d, np.float32(0))


def structure_params(source: ImageSource, cfg: Config) -> dict[str, Any] | None:
    """What the manifest records about a part's structure points, or None when the source
    does not know its camera (then no structure is stored)."""
    cam = getattr(source, "camera", None)
    if cam is None:
        return None
    from lc2_core.registration import STRUCTURE_KEYS

    return {**{k: getattr(cfg.registration, k) for k in STRUCTURE_KEYS},
            "K": np.asarray(cam.K, dtype=np.float64).tolist(),
            "R_body_optical": np.asarray(cam.T_lidar_camera, dtype=np.float64)[:3, :3].tolist()}


def source_camera(source: ImageSource, cfg: Config) -> Any:
    """The camera of a source's images: its own (a dataset session knows it), else the
    configured ``camera.*``. The disparity input is cut for it and the manifest records it."""
    from lc2_core.frame import camera_from_config

    cam = getattr(source, "camera", None)
    return cam if cam is not None else camera_from_config(cfg.camera)


def _part(source: ImageSource, cfg: Config, desc: np.ndarray, geo: np.ndarray,
          names: list[str], structure: np.ndarray | None) -> PartData:
    from lc2_core.database.store import camera_record
    from lc2_core.sensors import lidar_from_config

    return PartData(source.name, source.description, desc, geo, names, structure,
                    structure_params(source, cfg) if structure is not None else None,
                    camera_record(source_camera(source, cfg), lidar_from_config(cfg.sensor)))


def encode_source(source: ImageSource, model: Any, cfg: Config, *,
                  plugin: DepthPlugin | None = None, progress: bool = True
                  ) -> tuple[np.ndarray, np.ndarray, list[str], BuildStats, np.ndarray | None]:
    """Encode every image of ``source`` with ``model.disparity_encoder`` in batches.

    Returns:
        descriptors (n, D) float32, geotags (n, 8) as the source gives them, names, stats,
        and the (n, P, 2) float16 structure points when the source knows its camera (else
        None).

    Raises:
        SourceError: the source yields no image.
    """
    from tqdm import tqdm

    from lc2_core.registration import stored_structure
    from lc2_core.sensors import lidar_from_config

    cam = getattr(source, "camera", None)
    view = source_camera(source, cfg)
    lidar = lidar_from_config(cfg.sensor)  # the LiDAR whose scans will query these images
    structure: list[np.ndarray] = []
    enc = model.disparity_encoder
    batch_size = cfg.database.batch_size
    descs: list[np.ndarray] = []
    geotags: list[np.ndarray] = []
    names: list[str] = []
    batch: list[np.ndarray] = []
    t0 = time.perf_counter()
    with tqdm(total=len(source), unit="img", desc=f"encoding {source.name}",
              disable=not progress, dynamic_ncols=True) as bar:
        for sample in source:
            disp = to_disparity(sample, source.kind, cfg, plugin)
            if cam is not None:
                structure.append(stored_structure(disp, cam.K, cfg.registration,
                                                  cam.T_lidar_camera[:3, :3]))
            batch.append(np.asarray(model.prepare_disparity(disp, view, lidar), dtype=np.float32))
            geotags.append(np.asarray(sample.geotag, dtype=np.float64))
            names.append(sample.name)
            if len(batch) == batch_size:
                descs.append(np.asarray(enc.encode(np.stack(batch)), dtype=np.float32))
                bar.update(len(batch))
                batch = []
        if batch:  # padded to the batch size: one input shape (inference paths are per shape)
            n = len(batch)
            batch += [batch[-1]] * (batch_size - n if len(names) > n else 0)
            descs.append(np.asarray(enc.encode(np.stack(batch)), dtype=np.float32)[:n])
            bar.update(n)
    seconds = time.perf_counter() - t0
    if not names:
        raise SourceError(f"{source.description}: no images to encode")
    skipped = int(getattr(source, "skipped", 0))
    stats = BuildStats(len(names), skipped, seconds)
    log.info("encoded %d images of %s in %.1f s (%.1f img/s)%s", stats.count, source.name,
             seconds, stats.images_per_s, f", {skipped} skipped" if skipped else "")
    return (np.concatenate(descs), np.stack(geotags), names, stats,
            np.stack(structure) if cam is not None else None)


def build_database(out: str | Path, source: ImageSource, model: Any, cfg: Config, *,
                   plugin: DepthPlugin | None = None, overwrite: bool = False,
                   index: str | None = None, progress: bool = True
                   ) -> tuple[Database, BuildStats]:
    """Build a new database at ``out`` from one source.

    Args:
        out: database directory (must not exist unless ``overwrite``).
        source: the images (its geodetic origin becomes the database's).
        model: an ``LC2Model`` (its disparity encoder is used and recorded).
        cfg: configuration (``database`` section: batch size, index, SGBM).
        plugin: depth model for RGB sources.
        overwrite: replace an existing database (atomically).
        index: ``flat``, ``ivf`` or ``hnsw``; default ``cfg.database.index``.
        progress: show a progress bar.

    Raises:
        DatabaseError / SourceError: see :func:`create_database` and the sources.
    """
    info = EncoderInfo.of(model, "disparity")
    desc, geo, names, stats, structure = encode_source(source, model, cfg, plugin=plugin,
                                                       progress=progress)
    geo = harmonise_geotags(geo, source.origin, source.origin)
    part = _part(source, cfg, desc, geo, names, structure)
    db = create_database(out, part, info, source.origin, overwrite=overwrite,
                         index=index_spec(cfg.database, index))
    return db, stats


def append_source(path: str | Path, source: ImageSource, model: Any, cfg: Config, *,
                  plugin: DepthPlugin | None = None, progress: bool = True
                  ) -> tuple[Database, BuildStats]:
    """Append one source to an existing database (same encoder), in the database's frame.

    Raises:
        EncoderMismatchError: ``model`` is not the database's encoder (checked first).
        DatabaseError / SourceError: see :func:`append_database` and the sources.
    """
    info = EncoderInfo.of(model, "disparity")
    current = load_database(path, encoder=info)
    desc, geo, names, stats, structure = encode_source(source, model, cfg, plugin=plugin,
                                                       progress=progress)
    geo = harmonise_geotags(geo, source.origin, current.origin)
    part = _part(source, cfg, desc, geo, names, structure)
    return append_database(path, part, info), stats
