"""Loop-rejection evaluation on a dataset session (the library behind ``lc2 eval loops``).

For a query session (its odometry and ground truth) and loop candidates against a database
session's geotags, :func:`evaluate_loops` solves lc2's graph once per rejection method and
reports raw loop precision, precision / recall of the accepted loops, and ATE RMSE (after
SE(3) alignment) and height RMSE of the odometry and of each corrected trajectory.

A candidate is *true* when the ground-truth horizontal distance between the query keyframe
and the database camera is within ``true_radius_m``.

With ``registration.enabled`` (:func:`register_candidates`) each candidate's query scan is
registered to its database image's disparity (:mod:`lc2_core.registration`) and the loop
target moves by the measured across-view offset.

Candidates come from a file, from the encoder and database (:func:`model_candidates`:
every image of the query session is a query; its scan's range crops are matched against
the database session's disparity images, 3D-2D, best crop, top-k), or from ground truth
with injected false loops (:func:`gt_candidates`, see
:func:`~lc2_core.posegraph.candidates.candidates_from_ground_truth`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lc2_core.config import PoseGraphConfig, RegistrationConfig
from lc2_core.evaluation.trajectory_metrics import align_se3, ate_rmse
from lc2_core.posegraph.adversarial import adversarial_candidates
from lc2_core.posegraph.candidates import LoopCandidate, candidates_from_ground_truth
from lc2_core.posegraph.errors import PoseGraphError
from lc2_core.posegraph.graph import (
    LoopDecision,
    SolveResult,
    build_geotag_graph,
    candidates_to_loops,
    gate_candidates,
    solve,
)
from lc2_core.registration import Registration, register_loop, registered_target
from lc2_core.trajectory import Trajectory, write_tum

__all__ = ["LoopEvaluation", "adversarial_session_candidates", "evaluate_loops",
           "gt_candidates", "height_rmse", "model_candidates", "plot_loops",
           "register_candidates", "registration_summary", "write_registrations",
           "write_report"]

log = logging.getLogger(__name__)


@dataclass
class LoopEvaluation:
    """Result of :func:`evaluate_loops`.

    Attributes:
        stamps: (N,) keyframe stamps.
        odom, gt: (N, 4, 4) keyframe odometry and ground truth.
        candidates: every candidate; truth: (L,) bool, true loops.
        gate: per candidate the pre-graph rejection reason or None.
        results: method -> solve result (its decisions cover the gated-in candidates).
        decisions: method -> one decision per candidate (gate rejections included).
        source: where the candidates came from.
    """

    stamps: np.ndarray
    odom: np.ndarray
    gt: np.ndarray
    candidates: list[LoopCandidate]
    truth: np.ndarray
    gate: list[str | None]
    results: dict[str, SolveResult] = field(default_factory=dict)
    decisions: dict[str, list[LoopDecision]] = field(default_factory=dict)
    source: str = "file"

    def summary(self) -> dict[str, Any]:
        """The ``--json`` document (see ``lc2 eval loops``)."""
        n = len(self.candidates)
        n_true = int(self.truth.sum())
        methods: dict[str, Any] = {}
        for name, dec in self.decisions.items():
            acc = np.array([d.accepted for d in dec], dtype=bool)
            stiffness = self.results[name].stiffness
            tp = int((acc & self.truth).sum())
            methods[name] = {
                "n_accepted": int(acc.sum()),
                "n_true_accepted": tp,
                # accepted across a straight street only; their truth is still the whole
                # distance, so one that confuses two places of its street counts as false
                "n_cross_track": sum(d.accepted and d.cross_track for d in dec),
                "precision": tp / int(acc.sum()) if acc.any() else None,
                "recall": tp / n_true if n_true else None,
                "ate_rmse": ate_rmse(self.results[name].poses, self.gt),
                # unaligned: a solution that moved the whole map frame onto wrong loops has
                # the odometry's aligned ATE but not its map-frame error
                "ate_map_rmse": ate_rmse(self.results[name].poses, self.gt, align=False),
                "height_rmse": height_rmse(self.results[name].poses, self.gt),
                "seconds": self.results[name].seconds,
                "rounds": self.results[name].rounds,
                "reasons": dict(Counter(d.reason for d in dec)),
                "odom_rot_sigma": self.results[name].odom_rot_sigma,
                "stiffness": None if stiffness is None else stiffness.to_dict(),
            }
        return {"raw": {"n": n, "n_true": n_true, "precision": n_true / n if n else None},
                "methods": methods, "ate_rmse_odom": ate_rmse(self.odom, self.gt),
                "ate_map_rmse_odom": ate_rmse(self.odom, self.gt, align=False),
                "height_rmse_odom": height_rmse(self.odom, self.gt),
                "n_keyframes": len(self.stamps), "candidates": self.source}


def height_rmse(est: np.ndarray, gt: np.ndarray) -> float:
    """RMS of the vertical error (m) after the ATE's SE(3) alignment of (N, 4, 4) poses.

    The alignment is the one :func:`ate_rmse` uses, so a constant height offset (the map's
    altitude datum) does not count, a height that wanders along the drive does."""
    e, g = np.asarray(est)[:, :3, 3], np.asarray(gt)[:, :3, 3]
    t = align_se3(e, g)
    dz = (e @ t[:3, :3].T + t[:3, 3])[:, 2] - g[:, 2]
    return float(np.sqrt(np.mean(dz ** 2)))


def candidate_truth(candidates: list[LoopCandidate], query_gt_xy: np.ndarray,
                    db_gt_xy: np.ndarray, true_radius_m: float) -> np.ndarray:
    """(L,) whether each candidate's database image lies within ``true_radius_m`` of its
    query (ground truth, horizontal); ``query_gt_xy`` is per candidate."""
    if not candidates:
        return np.zeros(0, dtype=bool)
    db = np.asarray(db_gt_xy)[[c.db_index for c in candidates]]
    return np.linalg.norm(np.asarray(query_gt_xy) - db, axis=1) <= true_radius_m


def evaluate_loops(stamps: np.ndarray, odom: np.ndarray, gt: np.ndarray,
                   candidates: list[LoopCandidate], db_gt_xy: np.ndarray,
                   cfg: PoseGraphConfig, *, methods: tuple[str, ...] = ("information", "gnc",
                                                                         "pcm"),
                   true_radius_m: float = 15.0, stamp_tolerance_s: float = 0.05,
                   source: str = "file") -> LoopEvaluation:
    """Solve the graph with each method and collect the per-loop decisions.

    Args:
        stamps, odom, gt: keyframe stamps (N,), odometry and ground-truth poses (N, 4, 4).
        candidates: loop candidates (keyframes looked up by stamp / index).
        db_gt_xy: (M, 2) ground-truth positions of the database images (for the truth).
        cfg: the ``pose_graph`` section.
        methods: rejection methods to compare.

    Raises:
        UnknownKeyframeError: a candidate for no keyframe; PoseGraphError: bad shapes.
    """
    stamps = np.asarray(stamps, dtype=np.float64)
    if odom.shape != gt.shape or odom.shape != (len(stamps), 4, 4):
        raise PoseGraphError(f"odometry {odom.shape}, ground truth {gt.shape} and "
                             f"{len(stamps)} stamps disagree")
    loops_all = candidates_to_loops(candidates, stamps, stamp_tolerance_s)
    truth = candidate_truth(candidates, gt[[lp.keyframe for lp in loops_all], :2, 3],
                            db_gt_xy, true_radius_m)
    gate = gate_candidates(candidates, cfg)
    used = [i for i, g in enumerate(gate) if g is None]
    ev = LoopEvaluation(stamps, odom, gt, candidates, truth, gate, source=source)
    for method in methods:
        lg = build_geotag_graph(odom, [loops_all[i] for i in used], cfg)
        res = solve(lg, cfg, method)
        dec: list[LoopDecision] = [LoopDecision(False, g or "") for g in gate]
        for i, d in zip(used, res.decisions, strict=True):
            dec[i] = d
        ev.results[method] = res
        ev.decisions[method] = dec
        log.info("%s: %d of %d loops accepted in %.2f s", method, int(res.accepted.sum()),
                 len(used), res.seconds)
    return ev


def _session_queries(ds: Any, session: str, db_session: str) -> dict[str, Any]:
    """The ground-truth generators' inputs for every image of ``session`` (its scan is the
    query) against ``db_session``'s images, as keyword arguments."""
    s, db = ds.session(session), ds.session(db_session)
    scans = np.asarray(s.image_scan_index)
    return {"query_stamps": np.asarray(s.scan_stamps)[scans],
            "query_gt_positions": s.gt.positions[scans],
            "db_gt_positions": db.camera_gt.positions, "db_geotags": db.geotags.xyz,
            "db_yaw": db.geotags.yaw, "query_indices": scans.tolist()}


def gt_candidates(ds: Any, session: str, db_session: str, *, false_ratio: float,
                  seed: int = 0, positive_radius_m: float = 10.0,
                  negative_radius_m: float = 25.0) -> list[LoopCandidate]:
    """Ground-truth candidates for every image of ``session`` (its scan is the query)."""
    return candidates_from_ground_truth(
        **_session_queries(ds, session, db_session), false_ratio=false_ratio,
        positive_radius_m=positive_radius_m, negative_radius_m=negative_radius_m, seed=seed)


def adversarial_session_candidates(ds: Any, session: str, db_session: str, kind: str, *,
                                   false_ratio: float = 1.0, shift_m: float = 80.0,
                                   seed: int = 0) -> list[LoopCandidate]:
    """:func:`~lc2_core.posegraph.adversarial.adversarial_candidates` for every image of
    ``session`` (its scan is the query) against ``db_session``."""
    return adversarial_candidates(kind, **_session_queries(ds, session, db_session),
                                  false_ratio=false_ratio, shift_m=shift_m, seed=seed)


def model_candidates(ds: Any, model: Any, session: str, db_session: str, *, top_k: int = 1,
                     crops: int = 2, jitter_deg: float = 0.0, batch_size: int = 32
                     ) -> list[LoopCandidate]:
    """Candidates from the encoders: the 3D-2D retrieval of lc2's relocalizer.

    Each image of ``session`` is a query: its simultaneous scan's range crops are encoded and
    compared (best crop) with the disparity descriptors of ``db_session``'s images; the
    ``top_k`` nearest become candidates with their descriptor distance.
    """
    from lc2_core.evaluation.benchmark import scenario_distances
    from lc2_core.train.data import load_places

    qp = load_places(ds, [session], model, crops=crops, jitter_deg=jitter_deg)
    dp = load_places(ds, [db_session], model, crops=1)
    p, c, h, w = qp.ranges.shape
    qd = model.range_encoder.encode(qp.ranges.reshape(p * c, h, w).astype(np.float32),
                                    batch_size=batch_size).reshape(p, c, -1)
    dd = model.disparity_encoder.encode(dp.disparity.astype(np.float32), batch_size=batch_size)
    dist = scenario_distances(qd, dd, "3D", "2D")
    s, db = ds.session(session), ds.session(db_session)
    tags = db.geotags
    out = []
    for row, scan in enumerate(np.asarray(qp.scan)):
        order = np.argsort(dist[row])[:top_k]
        for rank, j in enumerate(order):
            img = int(dp.image[j])
            x, y, z = (float(v) for v in tags.xyz[img])
            out.append(LoopCandidate(float(s.scan_stamps[scan]), int(scan), img, x, y, z,
                                     yaw=float(tags.yaw[img]),
                                     distance=float(dist[row, j]), rank=rank))
    return out


def register_candidates(ds: Any, session: str, db_session: str,
                        candidates: list[LoopCandidate], cfg: RegistrationConfig,
                        yaw_priors_rad: list[float], *, stamp_tolerance_s: float = 0.05,
                        progress: bool = True
                        ) -> tuple[list[LoopCandidate], list[Registration]]:
    """Register each candidate's query scan to its database image; move its target.

    The query scan is the session's scan of the candidate's keyframe (index, else nearest
    stamp), the image the database session's disparity ``db_index`` with the dataset's
    camera intrinsics and mounting rotation. The new target is that image's geotag (from
    the database session, not the candidate's own x, y, z, so a file of already registered
    candidates is not moved twice) plus the measured offset; candidates whose registration
    fails a check (or whose geotag has no heading) get the geotag itself.

    Args:
        ds: the dataset.
        session, db_session: query and database session names.
        candidates: the loop candidates.
        cfg: the ``registration`` section.
        yaw_priors_rad: where the image may look in the query scan's frame (the query crops'
            yaws: 0 and pi for the default ahead + behind).

    Returns:
        ``(candidates with the registered targets, one registration per candidate)``.

    Raises:
        UnknownKeyframeError: a candidate for no scan of the session.
        RegistrationError: the dataset's camera does not fit its disparity images.
    """
    from tqdm import tqdm

    s, db = ds.session(session), ds.session(db_session)
    loops = candidates_to_loops(candidates, np.asarray(s.scan_stamps), stamp_tolerance_s)
    K, rot = ds.camera.K, ds.camera.T_lidar_camera[:3, :3]
    tags = db.geotags
    out: list[LoopCandidate] = []
    regs: list[Registration] = []
    for c, lp in tqdm(list(zip(candidates, loops, strict=True)), desc="register loops",
                      unit="loop", disable=not progress):
        pts, _ = s.scan_points(lp.keyframe)
        reg = register_loop(np.asarray(db.disparity[c.db_index], dtype=np.float32), K,
                            np.asarray(pts), yaw_priors_rad, cfg, rot)
        x, y, z = registered_target(tags.xyz[c.db_index], float(tags.yaw[c.db_index]), reg)
        out.append(dataclasses.replace(c, x=float(x), y=float(y), z=float(z)))
        regs.append(reg)
    return out, regs


def registration_summary(regs: list[Registration], seconds: float) -> dict[str, Any]:
    """The ``registration`` entry of the ``--json`` document."""
    used = [r for r in regs if r.ok]
    across = np.abs([r.across_m for r in used]) if used else np.zeros(0)
    return {"n": len(regs), "n_used": len(used),
            "reasons": dict(Counter(r.reason for r in regs)),
            "median_abs_across_m": float(np.median(across)) if used else None,
            "seconds_per_loop": seconds / len(regs) if regs else None}


def write_registrations(path: str | Path, candidates: list[LoopCandidate],
                        regs: list[Registration]) -> None:
    """``registration.csv``: per candidate the registration's pose, score and verdict."""
    import csv
    import io

    from lc2_core.io import atomic_write_text

    buf = io.StringIO()
    wr = csv.writer(buf, lineterminator="\n")
    wr.writerow(["query_stamp", "query_index", "db_index", "used", "reason", "along_m",
                 "across_m", "yaw_rad", "score_m", "image_points", "scan_points"])

    def f(v: float) -> str:
        return "" if math.isnan(v) else f"{v:.4f}"

    for c, r in zip(candidates, regs, strict=True):
        wr.writerow([f"{c.query_stamp:.9f}", c.query_index, c.db_index, int(r.ok), r.reason,
                     f(r.along_m), f(r.across_m), f(r.yaw_rad), f(r.score_m),
                     r.n_image_points, r.n_scan_points])
    atomic_write_text(Path(path), buf.getvalue())


def plot_loops(ev: LoopEvaluation, path: str | Path, title: str = "") -> None:
    """PNG of the trajectories per method, accepted loops green and rejected red (Fig. 6)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(ev.results)
    fig, axes = plt.subplots(1, len(names), figsize=(6 * len(names), 6), squeeze=False)
    odom_aligned = ev.odom[:, :3, 3] @ align_se3(ev.odom[:, :3, 3], ev.gt[:, :3, 3])[:3, :3].T \
        + align_se3(ev.odom[:, :3, 3], ev.gt[:, :3, 3])[:3, 3]
    summary = ev.summary()["methods"]
    kf = {i: lp for i, lp in enumerate(ev.candidates)}
    index = {float(s): n for n, s in enumerate(ev.stamps)}
    for ax, name in zip(axes[0], names, strict=True):
        est = ev.results[name].poses[:, :3, 3]
        for i, dec in enumerate(ev.decisions[name]):
            c = kf[i]
            k = c.query_index if c.query_index >= 0 else index.get(c.query_stamp, -1)
            if k < 0:
                continue
            ax.plot([est[k, 0], c.x], [est[k, 1], c.y], color="tab:green" if dec.accepted
                    else "tab:red", lw=0.6, alpha=0.7, zorder=1)
        ax.plot(ev.gt[:, 0, 3], ev.gt[:, 1, 3], color="0.6", lw=2.5, label="ground truth",
                zorder=2)
        ax.plot(odom_aligned[:, 0], odom_aligned[:, 1], "--", color="tab:blue", lw=1,
                label="odometry (aligned)", zorder=3)
        ax.plot(est[:, 0], est[:, 1], color="k", lw=1.2, label="corrected", zorder=4)
        m = summary[name]
        prec = "n/a" if m["precision"] is None else f"{m['precision']:.2f}"
        rec = "n/a" if m["recall"] is None else f"{m['recall']:.2f}"
        ax.set_title(f"{name}: precision {prec}, recall {rec}, ATE {m['ate_rmse']:.2f} m")
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.legend(loc="best", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout(rect=(0, 0, 1, 0.95) if title else None)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(ev: LoopEvaluation, out_dir: str | Path, title: str = "") -> list[Path]:
    """TUM files (odometry, ground truth, one per method), the candidates with their
    decisions (CSV) and the PNG; returns the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "odom.tum", out / "gt.tum"]
    write_tum(paths[0], Trajectory(ev.stamps, ev.odom))
    write_tum(paths[1], Trajectory(ev.stamps, ev.gt))
    for name, res in ev.results.items():
        p = out / f"corrected_{name}.tum"
        write_tum(p, Trajectory(ev.stamps, res.poses))
        paths.append(p)
    import csv
    import io

    from lc2_core.io import atomic_write_text

    buf = io.StringIO()
    wr = csv.writer(buf, lineterminator="\n")
    names = list(ev.decisions)
    wr.writerow(["query_stamp", "query_index", "db_index", "distance", "true",
                 *[f"{n}_{k}" for n in names
                   for k in ("accepted", "reason", "residual", "street_yaw")]])
    for i, c in enumerate(ev.candidates):
        row: list[Any] = [f"{c.query_stamp:.9f}", c.query_index, c.db_index,
                          "" if math.isnan(c.distance) else f"{c.distance:.6f}",
                          int(ev.truth[i])]
        for n in names:
            d = ev.decisions[n][i]
            row += [int(d.accepted), d.reason,
                    "" if math.isnan(d.residual) else f"{d.residual:.3f}",
                    "" if math.isnan(d.street_yaw) else f"{d.street_yaw:.6f}"]
        wr.writerow(row)
    atomic_write_text(out / "loops.csv", buf.getvalue())
    paths.append(out / "loops.csv")
    plot_loops(ev, out / "loops.png", title)
    paths.append(out / "loops.png")
    return paths
