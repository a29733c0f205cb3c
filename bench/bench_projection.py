"""Projection speed: a 131k-point scan (64 x 2048 worth of points) to an OS1-64 image, and
the range image of each preset rendered into the camera-defined input frame (the encoder
node's preprocessing of one keyframe: ``retrieval.query_crops`` views)."""

from __future__ import annotations

from typing import Any

import numpy as np

from bench.run import timeit
from lc2_core.config import Config
from lc2_core.frame import InputFrame, camera_from_config, range_inputs
from lc2_core.model.encoder import crop_offsets_deg
from lc2_core.projection import project
from lc2_core.sensors import load_presets, preset

__all__ = ["run"]


def run() -> dict[str, Any]:
    """Median projection time of a 131072-point synthetic scan, with and without ring."""
    rng = np.random.default_rng(0)
    n = 131072
    az = rng.uniform(-np.pi, np.pi, n)
    el = np.radians(rng.uniform(-22.5, 22.5, n))
    r = rng.uniform(1, 80, n)
    pts = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az),
                    r * np.sin(el)], 1).astype(np.float32)
    ring = rng.integers(0, 64, n).astype(np.uint16)
    lidar = preset("os1-64")
    cfg = Config()
    camera = camera_from_config(cfg.camera)
    frame = InputFrame(cfg.model.input_height, cfg.model.input_width,
                       tuple(cfg.model.input_band_deg))  # type: ignore[arg-type]
    yaws = crop_offsets_deg(cfg.retrieval.query_crops, cfg.retrieval.query_jitter_deg)
    frames = {}
    for name in sorted(load_presets()):
        sensor = preset(name)
        image = project(pts, sensor).range
        frames[name] = {"image": list(image.shape), "views": int(yaws.size),
                        **timeit(lambda s=sensor, im=image: range_inputs(
                            im, s, camera, frame, yaws, cfg.depth), repeat=20)}
    return {"points": n, "image": [lidar.beams, lidar.columns],
            "eq1": timeit(lambda: project(pts, lidar), repeat=30),
            "ring": timeit(lambda: project(pts, lidar, ring=ring), repeat=30),
            "input_frame_per_keyframe": frames}
