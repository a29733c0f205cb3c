"""Other LiDARs from one dense scan: the sensor augmentation of training.

A training town is simulated once with a dense sensor (e.g. OS1-128, 0.35 deg between beams).
Any sparser LiDAR is then a subset of its rows (the beams nearest to the target's
elevations) and, for fewer columns, a subset of its columns: :func:`subsample` returns that
range image with the :class:`~lc2_core.sensors.LidarModel` of the rows kept, so the encoder
input of :mod:`lc2_core.frame` is rendered exactly as a real sensor of that table would be.

:func:`random_table` draws targets across the field: the presets robots carry (VLP-16,
HDL-64E, OS1-64 / 128, OS0 / OS2-like, Hesai-like asymmetric tables) and random custom tables
(16-128 beams, asymmetric vertical FoVs, non-uniform spacing).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lc2_core.projection import row_elevations
from lc2_core.sensors import LidarModel, load_presets, preset

__all__ = ["SensorDraw", "random_table", "subsample"]


@dataclass(frozen=True)
class SensorDraw:
    """One drawn sensor: a beam-elevation table (degrees, any order) and a column step."""

    name: str
    elevations_deg: np.ndarray
    column_step: int


def random_table(rng: np.random.Generator) -> SensorDraw:
    """A random target sensor: a preset half of the time, else a random custom table."""
    step = int(rng.choice([1, 1, 2]))
    if rng.random() < 0.5:
        names = sorted(load_presets())
        name = str(rng.choice([*names, "os0-like", "os2-like", "hesai-like"]))
        if name == "os0-like":
            return SensorDraw(name, np.linspace(45.0, -45.0, int(rng.choice([32, 64]))), step)
        if name == "os2-like":
            return SensorDraw(name, np.linspace(11.25, -11.25, int(rng.choice([32, 64]))), step)
        if name == "hesai-like":
            return SensorDraw(name, np.linspace(15.0, -25.0, 40), step)
        return SensorDraw(name, preset(name).elevations_deg, step)
    beams = int(rng.integers(16, 129))
    top = float(rng.uniform(2.0, 25.0))
    bottom = float(rng.uniform(-25.0, -7.0))
    # gamma != 1 packs beams towards the top or the bottom (non-uniform spacing)
    u = np.linspace(0.0, 1.0, beams) ** float(rng.uniform(0.6, 1.6))
    return SensorDraw("custom", top + (bottom - top) * u, step)


def subsample(range_image: np.ndarray, lidar: LidarModel, draw: SensorDraw
              ) -> tuple[np.ndarray, LidarModel]:
    """The rows (and columns) of a dense scan that a sparser sensor would have measured.

    Each target beam takes the source row nearest in elevation (within half a source row;
    targets outside the source's FoV are lost, as they would be unseen); duplicates collapse.

    Returns:
        ``(range image (H', W'), its LidarModel)``; the model's table is the kept rows' own
        elevations, so rows and elevations stay exact.
    """
    img = np.asarray(range_image)
    src = np.degrees(row_elevations(lidar, img.shape[0]))
    pitch = float(np.abs(np.diff(src)).max()) if src.size > 1 else 1.0
    target = np.asarray(draw.elevations_deg, dtype=np.float64).ravel()
    nearest = np.abs(src[None, :] - target[:, None]).argmin(axis=1)
    close = np.abs(src[nearest] - target) <= pitch / 2 + 1e-9
    rows = np.unique(nearest[close])
    if rows.size < 2:  # nothing of the target inside the source: keep two central rows
        mid = img.shape[0] // 2
        rows = np.array([mid - 1, mid])
    cols = np.arange(0, img.shape[1], max(1, draw.column_step))
    sub = np.ascontiguousarray(img[np.ix_(rows, cols)])
    model = LidarModel.from_table(draw.name, src[rows], cols.size, lidar.max_range_m)
    return sub, model
