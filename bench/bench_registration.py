"""Registration benchmark: scan-to-image registration of loops on a small simulated town.

A two-session town (``day2`` database, ``night`` queries; simulator defaults but a 2 x 2
block grid and a 300 m route) is generated in a temporary folder. Every night image's scan
is paired with the nearest day2 camera within 10 m (ground truth), and each pair is
registered with the defaults of the ``registration`` section (2 yaw priors: ahead and
behind). Reports the latency per loop (median over the loops; 2 CPU threads or whatever
the machine has, OpenCV's default) split into its steps, how many fits pass the checks,
and the across-view error of the loop target against the truth, before (the camera's
position) and after the registration.
"""

from __future__ import annotations

import math
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from lc2_core.config import RegistrationConfig, config_from_dict, unflatten
from lc2_core.dataset import open_dataset
from lc2_core.registration import (
    calibrate_disparity,
    image_structure,
    register_loop,
    register_structure,
    scan_structure,
)

__all__ = ["run"]

TOWN = {"sim.blocks_x": 2, "sim.blocks_y": 2, "sim.route_length_m": 300.0,
        "sim.examples": 0, "sim.sessions": ["day2", "night"], "sim.write_bags": False,
        "sim.write_png": False}


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


def run() -> dict[str, Any]:
    """Latency and accuracy of :func:`lc2_core.registration.register_loop`."""
    from lc2_core.sim import simulate

    cfg = RegistrationConfig()
    priors = [0.0, math.pi]
    with tempfile.TemporaryDirectory() as tmp:
        simulate(config_from_dict(unflatten(TOWN)), Path(tmp) / "ds", progress=False)
        ds = open_dataset(Path(tmp) / "ds")
        q, db = ds.session("night"), ds.session("day2")
        K, rot = ds.camera.K, ds.camera.T_lidar_camera[:3, :3]
        cams = db.camera_gt.poses
        steps: dict[str, list[float]] = {k: [] for k in ("calibrate", "image_structure",
                                                         "scan_structure", "search", "total")}
        err_before, err_after, ok = [], [], 0
        scans = np.asarray(q.image_scan_index)
        for scan in scans:
            pos = q.gt.positions[scan, :2]
            j = int(np.argmin(np.linalg.norm(cams[:, :2, 3] - pos, axis=1)))
            if np.linalg.norm(cams[j, :2, 3] - pos) > 10.0:
                continue
            disp = np.asarray(db.disparity[j], dtype=np.float32)
            pts = np.asarray(q.scan_points(int(scan))[0])
            t0 = time.perf_counter()
            cal = calibrate_disparity(disp, K, cfg.camera_height_m)
            steps["calibrate"].append(_ms(t0))
            if cal is None:
                continue
            t0 = time.perf_counter()
            img = image_structure(disp, K, cal, cfg, rot)
            steps["image_structure"].append(_ms(t0))
            t0 = time.perf_counter()
            sc = scan_structure(pts, cfg)
            steps["scan_structure"].append(_ms(t0))
            if len(img) >= cfg.min_image_points and len(sc) >= cfg.min_scan_points:
                t0 = time.perf_counter()
                register_structure(img, sc, priors, cfg)
                steps["search"].append(_ms(t0))
            t0 = time.perf_counter()
            reg = register_loop(disp, K, pts, priors, cfg, rot)
            steps["total"].append(_ms(t0))
            fwd = cams[j, :2, 2] / np.linalg.norm(cams[j, :2, 2])
            true = float((pos - cams[j, :2, 3]) @ np.array([-fwd[1], fwd[0]]))
            err_before.append(abs(true))
            err_after.append(abs(true - reg.across_m) if reg.ok else abs(true))
            ok += int(reg.ok)
    return {"loops": len(err_before), "used": ok,
            **{f"{k}_median_ms": float(np.median(v)) for k, v in steps.items() if v},
            "across_error_before_median_m": float(np.median(err_before)),
            "across_error_after_median_m": float(np.median(err_after)),
            "across_error_before_rms_m": float(np.sqrt(np.mean(np.square(err_before)))),
            "across_error_after_rms_m": float(np.sqrt(np.mean(np.square(err_after))))}
