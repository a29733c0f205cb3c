"""The place-recognition benchmark of ``lc2 eval recall``: four scenarios on two sessions.

For a database session and a query session, every place (camera image + simultaneous scan)
gives a 2D view (camera disparity, positioned at the camera's ground truth) and a 3D view
(the range panorama cut into FoV crops, the first at the camera's yaw, positioned at the
LiDAR's ground truth; a LiDAR scan sees all around, so a 3D view meets another view
through its best-matching crop, as the relocalizer queries). Scenario ``Q-D`` retrieves
database views of modality D for query views of modality Q: 2D-2D, 3D-3D, 2D-3D and 3D-2D
(LiDAR queries against the camera database: the relocalization setting). A learning-free
Scan Context baseline on the full range panoramas gives 3D-3D without training.
``3D-2D sequence`` ranks each LiDAR query's first candidates by the queries behind it as
well, with the query session's odometry (:mod:`lc2_core.database.sequence`), as the
retrieval node does with ``retrieval.sequence_window_m``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lc2_core.config import RetrievalConfig
from lc2_core.dataset import Dataset
from lc2_core.evaluation.recall import RecallResult, plot_curves, recall_from_distances
from lc2_core.evaluation.scancontext import scan_context, scan_context_distances
from lc2_core.model.distances import crop_distances, l2_distances
from lc2_core.model.encoder import LC2Model
from lc2_core.model.errors import EvaluationError
from lc2_core.train.data import Places, load_places

__all__ = ["SCENARIOS", "SEQUENCE", "Benchmark", "SequenceRanking", "direction_masks",
           "run_benchmark", "scenario_distances", "sequence_scenario"]

log = logging.getLogger(__name__)
#: scenario -> (query modality, database modality)
SCENARIOS = {"2D-2D": ("2D", "2D"), "3D-3D": ("3D", "3D"), "2D-3D": ("2D", "3D"),
             "3D-2D": ("3D", "2D")}
SCANCONTEXT = "3D-3D Scan Context"
SEQUENCE = "3D-2D sequence"


@dataclass(frozen=True)
class SequenceRanking:
    """The sequence ranking's settings (``retrieval.sequence_*``)."""

    window_m: float = 100.0
    radius_m: float = 8.0
    candidates: int = 50
    heading_deg: float = 0.0

    @staticmethod
    def of(cfg: RetrievalConfig) -> SequenceRanking | None:
        """The configured settings; None when ``sequence_window_m`` is 0 (off)."""
        if cfg.sequence_window_m <= 0:
            return None
        return SequenceRanking(cfg.sequence_window_m, cfg.sequence_radius_m,
                               cfg.sequence_candidates, cfg.sequence_heading_deg)


@dataclass(frozen=True)
class Benchmark:
    """Results of one database / query session pair.

    Attributes:
        db_session, query_session: the sessions.
        results: threshold (m) -> scenario -> :class:`RecallResult` (the four scenarios
            plus ``"3D-3D Scan Context"`` when the baseline ran).
        model_name, model_sha256: which encoders made the descriptors.
        by_direction: threshold -> ``"same"`` / ``"opposite"`` -> scenario -> result, the
            four scenarios over the queries driven the database's way and against it
            (:func:`direction_masks`); a subset without queries is left out.
    """

    db_session: str
    query_session: str
    results: dict[float, dict[str, RecallResult]]
    model_name: str
    model_sha256: dict[str, str]
    by_direction: dict[float, dict[str, dict[str, RecallResult]]]

    def to_json(self, threshold_m: float) -> dict[str, Any]:
        """The ``--json`` document: ``{"db_session", "query_session", "threshold_m",
        "scenarios": {name: {"top1", "top5", "top1pct", "n_queries", ...}}}`` at
        ``threshold_m``, plus ``baselines`` and ``by_threshold`` (every threshold)."""

        def block(th: float) -> dict[str, Any]:
            res = self.results[th]
            return {"scenarios": {k: res[k].summary() for k in SCENARIOS},
                    "baselines": {k: v.summary() for k, v in res.items()
                                  if k not in SCENARIOS},
                    "by_direction": {d: {k: v.summary() for k, v in r.items()}
                                     for d, r in self.by_direction.get(th, {}).items()}}

        if threshold_m not in self.results:
            raise EvaluationError(f"no results at {threshold_m} m; have "
                                  f"{sorted(self.results)}")
        main = block(threshold_m)
        return {"db_session": self.db_session, "query_session": self.query_session,
                "threshold_m": threshold_m, "scenarios": main["scenarios"],
                "baselines": main["baselines"], "by_direction": main["by_direction"],
                "model": {"name": self.model_name, "sha256": self.model_sha256},
                "by_threshold": {f"{th:g}": block(th) for th in sorted(self.results)}}


def direction_masks(query: Places, database: Places) -> dict[str, np.ndarray]:
    """Which queries were driven the database session's way.

    A query is ``"same"`` when its LiDAR heading is within 90 deg of the heading of the
    nearest database place (ground truth), else ``"opposite"``: a place seen from the
    other direction (and the other lane) looks different to both sensors, so the two are
    reported apart.
    """
    d = np.linalg.norm(query.lidar_xy[:, None, :] - database.lidar_xy[None, :, :], axis=-1)
    diff = np.angle(np.exp(1j * (query.lidar_yaw - database.lidar_yaw[d.argmin(1)])))
    same = np.abs(diff) < np.pi / 2
    return {"same": same, "opposite": ~same}


def _views(model: LC2Model, places: Places, batch: int) -> dict[str, tuple[np.ndarray,
                                                                          np.ndarray]]:
    """modality -> (descriptors, positions); 3D descriptors are (P, C, D), one per crop."""
    p, c, h, w = places.ranges.shape
    r = model.range_encoder.encode(places.ranges.reshape(p * c, h, w).astype(np.float32),
                                   batch_size=batch).reshape(p, c, -1)
    d = model.disparity_encoder.encode(places.disparity.astype(np.float32), batch_size=batch)
    return {"3D": (r, places.lidar_xy), "2D": (d, places.cam_xy)}


def scenario_distances(query: np.ndarray, database: np.ndarray, q_mod: str,
                       db_mod: str) -> np.ndarray:
    """(Q, N) distances of one scenario; a 3D side meets the other through its best crop.

    3D descriptors are (P, C, D) (crop 0 at the camera yaw), 2D ones (P, D). In 3D-3D the
    query's crops meet the database panorama's crop 0, which covers every relative heading
    in steps of 360 / C degrees.
    """
    if q_mod == "2D" and db_mod == "2D":
        return l2_distances(query, database)
    if q_mod == "3D" and db_mod == "2D":
        return crop_distances(query, database)[0]
    if q_mod == "2D" and db_mod == "3D":
        return crop_distances(database, query)[0].T
    return crop_distances(query, database[:, 0])[0]


def sequence_scenario(query: np.ndarray, database: np.ndarray, db_xy: np.ndarray,
                      db_yaw: np.ndarray, odom: np.ndarray, view_yaws: np.ndarray,
                      seq: SequenceRanking) -> np.ndarray:
    """(Q, N) distances of ``3D-2D sequence``: each query's ``seq.candidates`` nearest
    entries by its own view, re-ranked by sequence distance (the other entries after them).

    Args:
        query: (Q, C, D) crop descriptors of the queries, in time order.
        database: (N, D) camera descriptors; db_xy (N, 2) positions, db_yaw (N,) headings.
        odom: (Q, 4, 4) the queries' odometry poses.
        view_yaws: (C,) the crops' viewing yaws in the LiDAR frame, rad.
        seq: the settings.
    """
    from scipy.spatial import cKDTree

    from lc2_core.database.search import SearchResult
    from lc2_core.database.sequence import NEAREST, Entries, SequenceHistory, rerank
    from lc2_core.database.store import nearest_within
    from lc2_core.geometry import yaw_of

    tree = cKDTree(np.asarray(db_xy, dtype=np.float64))

    def near(points: np.ndarray, radius_m: float) -> np.ndarray:
        return nearest_within(tree, points, radius_m, NEAREST)

    entries = Entries(np.asarray(database, np.float32), np.asarray(db_xy, np.float64),
                      np.asarray(db_yaw, np.float64), near)
    dist = crop_distances(query, database)[0]
    out = dist + 4.0  # unit descriptors are at most 2 apart: the pool ranks first
    history = SequenceHistory(seq.window_m)
    k = min(seq.candidates, dist.shape[1])
    yaws = yaw_of(np.asarray(odom))
    for i in range(dist.shape[0]):
        pool = np.argsort(dist[i], kind="stable")[:k]
        found, score = rerank(entries, query[i], SearchResult(
            pool[None], dist[i, pool][None].astype(np.float32)), view_yaws,
            odom[i, :2, 3], float(yaws[i]), history, seq.radius_m, seq.heading_deg)
        out[i, found.indices[0]] = score
        history.add(odom[i, :2, 3], float(yaws[i]), query[i])
    return out


def _scan_contexts(ds: Dataset, session: str, places: Places) -> np.ndarray:
    s = ds.session(session)
    return np.stack([scan_context(np.asarray(s.range_images[i], dtype=np.float32), ds.lidar)
                     for i in places.scan])


def run_benchmark(ds: Dataset, model: LC2Model, db_session: str, query_session: str, *,
                  thresholds_m: list[float], max_n: int = 25, batch_size: int = 32,
                  crops: int = 2, jitter_deg: float = 0.0, scancontext: bool = True,
                  sequence: SequenceRanking | None = None,
                  plot_dir: str | Path | None = None, progress: bool = True) -> Benchmark:
    """Encode both sessions and compute the metrics of every scenario and threshold.

    Args:
        ds: the dataset.
        model: the encoders (and their preprocessing).
        db_session, query_session: session names.
        thresholds_m: ground-truth thresholds (e.g. 10 and 25 m).
        max_n: length of the recall@N curves.
        batch_size: images per forward pass.
        crops: FoV crops per LiDAR panorama; a 3D view meets another through its best crop
            (1 = only the crop at the camera yaw); ``jitter_deg`` adds each at +- that yaw.
        scancontext: also run the Scan Context 3D-3D baseline.
        sequence: also rank 3D-2D by sequence (:data:`SEQUENCE`, with the query session's
            odometry); None = not.
        plot_dir: write ``recall_<db>_<query>_<th>m.png`` there (None = no plots).
        progress: progress bars while preparing inputs.

    Raises:
        EvaluationError: unknown sessions or no thresholds.
    """
    if not thresholds_m:
        raise EvaluationError("give at least one threshold")
    for name in (db_session, query_session):
        if name not in ds.sessions:
            raise EvaluationError(f"no session {name!r} in {ds.path}; sessions: "
                                  f"{', '.join(ds.sessions)}")
    db = load_places(ds, [db_session], model, crops=crops, jitter_deg=jitter_deg,
                     progress=progress)
    q = load_places(ds, [query_session], model, crops=crops, jitter_deg=jitter_deg,
                    progress=progress)
    dbv, qv = _views(model, db, batch_size), _views(model, q, batch_size)
    sc_dist = None
    if scancontext:
        sc_dist = scan_context_distances(_scan_contexts(ds, query_session, q),
                                         _scan_contexts(ds, db_session, db))
    dists = {name: scenario_distances(qv[qm][0], dbv[dm][0], qm, dm)
             for name, (qm, dm) in SCENARIOS.items()}
    seq_dist = None
    if sequence is not None:
        odom = ds.session(query_session).odom.poses[q.scan]
        seq_dist = sequence_scenario(qv["3D"][0], dbv["2D"][0], db.cam_xy, db.cam_yaw, odom,
                                     np.radians(q.camera_yaw_deg + q.crop_yaw_deg), sequence)
    masks = {k: m for k, m in direction_masks(q, db).items() if m.any()}
    results: dict[float, dict[str, RecallResult]] = {}
    by_direction: dict[float, dict[str, dict[str, RecallResult]]] = {}
    for th in thresholds_m:
        by_direction[float(th)] = {
            d: {name: recall_from_distances(dists[name][m], dbv[dm][1], qv[qm][1][m],
                                            float(th), max_n)
                for name, (qm, dm) in SCENARIOS.items()}
            for d, m in masks.items()}
        res = {}
        for name, (qm, dm) in SCENARIOS.items():
            res[name] = recall_from_distances(dists[name], dbv[dm][1], qv[qm][1], float(th),
                                              max_n)
        if seq_dist is not None:
            res[SEQUENCE] = recall_from_distances(seq_dist, db.cam_xy, q.lidar_xy, float(th),
                                                  max_n)
        if sc_dist is not None:
            res[SCANCONTEXT] = recall_from_distances(sc_dist, db.lidar_xy, q.lidar_xy,
                                                     float(th), max_n)
        results[float(th)] = res
        if plot_dir is not None:
            path = Path(plot_dir) / f"recall_{db_session}_{query_session}_{th:g}m.png"
            plot_curves(res, path, f"{model.name}: database {db_session}, queries "
                        f"{query_session}, {th:g} m")
    sha = {m: model.encoder(m).weights_sha256 for m in ("range", "disparity")}
    return Benchmark(db_session, query_session, results, model.name, sha, by_direction)
