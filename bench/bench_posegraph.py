"""Pose-graph speed: online iSAM2 cost per keyframe and batch LM + rejection time.

A synthetic drive of laps around a 250 x 150 m block (1 m keyframes, yaw drift 0.02 deg per
keyframe), a geotag loop every 5th keyframe (the query spacing) of which 30 % are false
(40-120 m off). The online graph is fed keyframe by keyframe to 10k; the cost of
``add_keyframe`` (+ ``add_loop`` at query keyframes, + the scheduled re-check) is
reported around 1k, 5k and 10k keyframes (the 500 keyframes before each). The batch
information solve (LM, marginals, rejection rounds) runs on the first 1k and 5k keyframes
and, warm-started from the online estimate, on all 10k.

``garage``: the real ``parking-garage.g2o`` (under ``LC2_REAL_DATA``, :mod:`lc2_core.realdata`;
without it the entry is a note saying so) with
30 % random false loop edges injected, rejected by PCM (the pairwise-consistency method)
in ``run``. ``garage("information", kernel="cauchy")`` runs the information method on it
(minutes: the random edges make the graph nearly dense, so its marginals come from one
dense inverse per round).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import gtsam
import numpy as np

from lc2_core.config import PoseGraphConfig
from lc2_core.geometry import se3_inverse, yaw_matrix
from lc2_core.posegraph import (
    GeotagLoop,
    LoopCandidate,
    LoopStatus,
    OnlinePoseGraph,
    build_geotag_graph,
    inject_false_loops,
    read_g2o,
    solve,
)
from lc2_core.posegraph.graph import keyframe_key
from lc2_core.realdata import MISSING_REAL_DATA, real_data_dir
from lc2_core.sim.route import block_laps

__all__ = ["drive", "run"]

log = logging.getLogger(__name__)

#: the garage graph, relative to the real recordings' folder.
GARAGE = Path("pose_graphs") / "parking-garage.g2o"


def drive(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, list[LoopCandidate],
                                          np.ndarray]:
    """Ground truth, odometry, loop candidates and their truth for an ``n``-keyframe drive."""
    rng = np.random.default_rng(seed)
    gt = block_laps(n, 250.0, 150.0)
    rel = se3_inverse(gt[:-1]) @ gt[1:]
    odom = [gt[0]]
    for r in rel:
        odom.append(odom[-1] @ yaw_matrix(np.radians(0.02 + rng.normal(0, 0.05))) @ r)
    cands, truth = [], []
    for i in range(2, n, 5):
        p = gt[i, :3, 3] + np.r_[rng.normal(0, 2.0, 2), 0.0]
        false = rng.random() < 0.3
        if false:
            ang = rng.uniform(0, 2 * np.pi)
            p = p + rng.uniform(40, 120) * np.array([np.cos(ang), np.sin(ang), 0.0])
        cands.append(LoopCandidate(float(i), i, i, *p))
        truth.append(not false)
    return gt, np.stack(odom), cands, np.asarray(truth)


def _stats(ms: np.ndarray) -> dict[str, float]:
    return {"median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)),
            "max_ms": float(ms.max())}


def garage(method: str = "pcm", false_ratio: float = 0.3, kernel: str = "huber"
           ) -> dict[str, Any]:
    """Precision / recall of ``method`` on the full garage graph with injected false loops.

    ``kernel`` is ``pose_graph.loop_kernel``, the robust kernel of the information method's
    optimisation rounds.
    """
    real = real_data_dir()
    if real is None or not (real / GARAGE).is_file():
        return {"skipped": MISSING_REAL_DATA}
    cfg = PoseGraphConfig(loop_kernel=kernel)
    noisy, truth = inject_false_loops(read_g2o(real / GARAGE, cfg), false_ratio, seed=0)
    t0 = time.perf_counter()
    acc = solve(noisy, cfg, method).accepted
    return {"method": method, "kernel": kernel, "vertices": len(noisy.keyframe_keys),
            "loops": len(noisy.loops),
            "false": int((~truth).sum()), "accepted": int(acc.sum()),
            "precision": float((acc & truth).sum() / max(1, acc.sum())),
            "recall": float((acc & truth).sum() / truth.sum()),
            "seconds": time.perf_counter() - t0}


def run(sizes: tuple[int, ...] = (1000, 5000, 10000), batch: bool = True) -> dict[str, Any]:
    """Online per-keyframe cost, (``batch``) batch solve time at each size, and the garage
    graph's false-loop rejection."""
    cfg = PoseGraphConfig()
    n = max(sizes)
    gt, odom, cands, truth = drive(n)
    og = OnlinePoseGraph(cfg)
    per_kf = np.zeros(n)
    ci = 0
    for i in range(n):
        t0 = time.perf_counter()
        og.add_keyframe(float(i), odom[i])
        while ci < len(cands) and cands[ci].query_index == i:
            og.add_loop(cands[ci])
            ci += 1
        per_kf[i] = (time.perf_counter() - t0) * 1e3
        if (i + 1) % 1000 == 0:
            log.info("online: %d keyframes, median %.2f ms over the last 1000", i + 1,
                     float(np.median(per_kf[i - 999:i + 1])))
    out: dict[str, Any] = {"garage": garage(),
                           "keyframes": n, "loops": len(cands),
                           "false_fraction": float(1 - truth.mean())}
    status = np.array([r.status == LoopStatus.ACCEPTED for r in og.loops])
    out["online_precision"] = float((status & truth).sum() / max(1, status.sum()))
    out["online_recall"] = float((status & truth).sum() / truth.sum())
    for size in sizes:
        window = per_kf[max(0, size - 500):size]
        out[f"online_update_{size}"] = _stats(window)
    estimate = og.poses()
    out["online_ate_rmse_m"] = float(np.sqrt(np.mean(np.sum((estimate[:, :3, 3]
                                                             - gt[:, :3, 3]) ** 2, 1))))
    for size in sizes if batch else ():
        m = sum(1 for c in cands if c.query_index < size)
        loops = [GeotagLoop(c.query_index, c.db_index, c.xyz) for c in cands[:m]]
        lg = build_geotag_graph(odom[:size], loops, cfg)
        warm = size == max(sizes) and size > 5000
        if warm:  # warm start from the online estimate (LM from odometry is slow here)
            for k in range(size):
                lg.initial.update(keyframe_key(k), gtsam.Pose3(estimate[k]))
        t0 = time.perf_counter()
        res = solve(lg, cfg, "information")
        acc = res.accepted
        log.info("batch %d: %.1f s, %d rounds", size, res.seconds, res.rounds)
        out[f"batch_{size}"] = {
            "seconds": time.perf_counter() - t0, "rounds": res.rounds, "warm_start": warm,
            "precision": float((acc & truth[:m]).sum() / max(1, acc.sum())),
            "recall": float((acc & truth[:m]).sum() / truth[:m].sum()),
            "ate_rmse_m": float(np.sqrt(np.mean(np.sum(
                (res.poses[:, :3, 3] - gt[:size, :3, 3]) ** 2, 1)))),
        }
    return out
