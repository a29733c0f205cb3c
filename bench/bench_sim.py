"""Simulator speed: one LiDAR scan, one camera image, and the whole default dataset.

The full run is ``lc2 sim`` with the shipped config (3 sessions of ~1 km, a scan per metre,
an image every 5 m, bags and PNGs) in a child process, so its wall time, CPU time and peak
memory (max RSS) are the command's own.
"""

from __future__ import annotations

import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.run import timeit
from lc2_core.config import Config
from lc2_core.sensors import lidar_from_config
from lc2_core.sim import build_world
from lc2_core.sim.mono import monocular_disparity
from lc2_core.sim.raycast import Prims
from lc2_core.sim.route import sample_session, session_path
from lc2_core.sim.sensors import camera_model, camera_rig, render_depth, render_scan

__all__ = ["run"]


def _full_run() -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="lc2-bench-sim-") as tmp:
        out = Path(tmp) / "ds"
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "lc2_core.cli", "sim", "--out", str(out),
                        "--quiet"], check=True, capture_output=True)
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
        bags = sum(f.stat().st_size for f in out.rglob("bag/*") if f.is_file())
    return {"wall_s": round(wall, 1),
            "cpu_s": round(after.ru_utime + after.ru_stime - before.ru_utime
                           - before.ru_stime, 1),
            "max_rss_mib": round(after.ru_maxrss / 1024, 1),
            "dataset_gib": round(size / 2**30, 2), "bags_gib": round(bags / 2**30, 2)}


def run() -> dict[str, Any]:
    """Per-scan and per-image render times on the default town, then the full dataset."""
    cfg = Config()
    world = build_world(cfg)
    town = world.town
    prims = Prims.concat([town.static, town.cars.prims(np.ones(len(town.cars), bool),
                                                       np.zeros(len(town.cars)))])
    path = session_path(world.base, 400.0, start=0.0, direction=1, offset=-1.0,
                        reverse_fraction=0.0, rng=np.random.default_rng(0))
    poses = sample_session(path, spacing_m=10.0, rate_hz=0.0, image_spacing_m=10.0,
                           speed_mps=6.0, height=1.8, t0=0.0,
                           rng=np.random.default_rng(0)).gt.poses
    lidar = lidar_from_config(cfg.sensor)
    rig = camera_rig(camera_model(cfg.camera, cfg.sim.camera_scale))
    rng = np.random.default_rng(0)
    it = iter(range(10**9))

    def scan() -> None:
        render_scan(prims, poses[next(it) % len(poses)], lidar, cfg.sim, rng)

    def image() -> None:
        d = render_depth(prims, poses[next(it) % len(poses)], rig, cfg.sim.camera_max_depth_m)
        monocular_disparity(d, False, cfg.sim_mono, rng)

    return {"town_prims": len(town.static), "lidar": [lidar.beams, lidar.columns],
            "camera": [rig.model.width, rig.model.height],
            "scan": timeit(scan, repeat=30), "image": timeit(image, repeat=20),
            "default_dataset": _full_run()}
