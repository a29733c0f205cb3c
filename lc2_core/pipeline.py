"""The per-stage cores of the online pipeline: one method call per incoming message.

The ROS nodes are thin: they decode a message, make exactly one call into
one of these objects and publish what it returns. The offline pipeline (``lc2 offline``)
feeds the same objects from a dataset or a bag in stamp order, so online and offline runs
give the same keyframes, range images, descriptors and candidates (the node integration
test checks this). The pose graph's result also depends on *when* each loop arrives
relative to the keyframes (the online graph re-tests loops every few keyframes); offline it
is identical to a live run when the calls come in the same order, e.g. candidates right
after the odometry sample of their query (what a fast pipeline does live).

Stages (all stamps are integer nanoseconds; poses are 4 x 4 float64):

* :class:`RangeImageStage` - ``on_odom(stamp, T_odom_base)`` and ``on_scan(stamp, points,
  ring, frame_id)``, each returning a list of :class:`RangeImageResult`: the range image of
  every *query* keyframe whose scan has been paired with it.
* :class:`EncoderStage` - ``encode_range(range_image)`` / ``encode_disparity(disparity)``
  -> (D,) float32 unit descriptor (the model's fastest checked inference path).
* :class:`RetrievalStage` - ``query(descriptor)`` -> geotagged database candidates, best
  first.
* :class:`PoseGraphStage` - ``on_odom(stamp, T_odom_base)`` -> :class:`OdomResult` (the
  corrected pose ``T_map_odom @ T_odom_base``) and ``on_candidates(stamp, candidates)`` ->
  :class:`LoopResult` (or ``None`` while the message waits for its odometry).

Offline use is the same calls in stamp order, e.g. for one session::

    ri, enc, ret, pg = (RangeImageStage(cfg), EncoderStage(cfg), RetrievalStage(cfg),
                        PoseGraphStage(cfg))
    for stamp, points, pose in scans_with_odometry:
        images = ri.on_scan(stamp, points) + ri.on_odom(stamp, pose)
        corrected = pg.on_odom(stamp, pose).corrected
        for img in images:
            table = candidate_table.encode(ret.query(enc.encode_range(img.image)))
            pg.on_candidates(img.scan_stamp_ns,
                             candidate_table.decode(table, img.scan_stamp_ns))

Pairing scans and odometry: they arrive on separate topics, in any order.
:class:`RangeImageStage` runs :class:`~lc2_core.keyframes.KeyframeSelector` on the
odometry (the pose-graph stage runs the same selector, so both agree on the keyframes) and
pairs each query keyframe with the held scan nearest to its stamp within
``keyframe.stamp_tolerance_s``, as soon as no closer scan can come (an exact match within
1 ms, or a held scan at or after the keyframe's stamp). Up to ``nodes.pending_scans`` scans
wait for their odometry; a query keyframe waits for its scan until a later scan shows that
none will come (counted in ``missed_keyframes``).

Clock changes: both stages gate odometry with the same
:class:`~lc2_core.keyframes.OdometryGate`, so a clock jump confirmed by
``keyframe.jump_confirm_samples`` samples re-anchors both at the same sample. Going forward
the keyframes simply continue; going back (a replay restarted, a clock set back, a graph
saved with a future stamp) both restart keyframe selection at that sample and the pose
graph keeps only its keyframes before it, since keyframe stamps must increase
(:attr:`OdomResult.notice` says what was dropped).

Errors: odometry out of order raises :class:`~lc2_core.errors.StampError` (with a
``reason``); unusable arrays raise :class:`~lc2_core.errors.ProjectionError` or
:class:`~lc2_core.model.errors.ModelError`. Queries are checked before they are scored: a
range image with too few valid pixels raises :class:`~lc2_core.errors.SparseQueryError`
(``retrieval.min_valid_fraction``), a descriptor that is not a finite unit vector
:class:`~lc2_core.database.DescriptorError`; both carry the ``reason`` the nodes count.
A stage's state is unchanged by a call that raised, so a caller may count the drop and go
on.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lc2_core.config import Config, RetrievalConfig
from lc2_core.errors import LoopLimitError, ProjectionError, SparseQueryError, StampError
from lc2_core.frame import camera_from_config
from lc2_core.geometry import se3_inverse
from lc2_core.keyframes import Keyframe, KeyframeSelector, OdometryGate, StampedPose
from lc2_core.projection import project, unproject
from lc2_core.sensors import lidar_from_config

if TYPE_CHECKING:
    from lc2_core.database import Candidate, Database, EncoderInfo
    from lc2_core.model import LC2Model
    from lc2_core.posegraph.candidates import LoopCandidate
    from lc2_core.posegraph.online import LoopRecord, OnlinePoseGraph, PriorDecision
    from lc2_core.registration import Registration

__all__ = ["EncoderStage", "LoopResult", "OdomResult", "PoseGraphStage", "PositionPrior",
           "RangeImageResult", "RangeImageStage", "RetrievalStage", "configured_model_path",
           "database_encoder_info", "prior_radius", "registration_yaw_priors",
           "ros_pose_covariance"]


@dataclass(frozen=True)
class RangeImageResult:
    """A query keyframe's range image.

    Attributes:
        keyframe: the keyframe (odometry stamp and pose).
        scan_stamp_ns: stamp of the scan it was projected from (the output's stamp).
        frame_id: the scan's frame.
        image: (H, W) float32 range in metres, 0 = no return.
        fill_fraction: fraction of pixels with a return.
    """

    keyframe: Keyframe
    scan_stamp_ns: int
    frame_id: str
    image: np.ndarray
    fill_fraction: float


@dataclass(frozen=True)
class _Scan:
    stamp_ns: int
    points: np.ndarray
    ring: np.ndarray | None
    frame_id: str


class RangeImageStage:
    """Keyframe selection + range-image projection (the range_image_node's core).

    Args:
        cfg: uses ``sensor``, ``projection``, ``keyframe`` and ``nodes.pending_scans``.

    Raises:
        ConfigError: an unusable sensor section.
    """

    def __init__(self, cfg: Config) -> None:
        self._cfg = cfg
        self.lidar = lidar_from_config(cfg.sensor)
        self.height = cfg.projection.height or self.lidar.beams
        self.width = cfg.projection.width or self.lidar.columns
        self.gate = OdometryGate(cfg.keyframe)
        self.selector = KeyframeSelector(cfg.keyframe)
        self._tol_ns = int(cfg.keyframe.stamp_tolerance_s * 1e9)
        self._scans: deque[_Scan] = deque(maxlen=cfg.nodes.pending_scans)
        self._waiting: deque[Keyframe] = deque(maxlen=cfg.nodes.pending_scans)
        self.missed_keyframes = 0

    def on_odom(self, stamp_ns: int, pose: np.ndarray) -> list[RangeImageResult]:
        """One odometry sample: may make a query keyframe whose scan is already here.

        Raises:
            StampError: out-of-order or jumping odometry (the sample is ignored).
        """
        sample = self.gate.accept(StampedPose(int(stamp_ns), np.asarray(pose, np.float64)))
        jump = self.gate.reanchored
        if jump is not None and jump.backwards:
            self._rewind(sample)
        kf = self.selector.update(sample)
        if kf is None or not kf.is_query:
            return []
        scan = self._match(kf)
        if scan is None:
            self._waiting.append(kf)
            return []
        return [self._pair(kf, scan)]

    def _rewind(self, sample: StampedPose) -> None:
        """The odometry clock went back (:class:`~lc2_core.keyframes.Reanchor`): keyframes
        restart at ``sample`` (as in the pose-graph stage); query keyframes still waiting
        are missed, and held scans stamped after it (the old clock's) are dropped."""
        self.selector = KeyframeSelector(self._cfg.keyframe)
        self.missed_keyframes += len(self._waiting)
        self._waiting.clear()
        late = [s for s in self._scans if s.stamp_ns > sample.stamp_ns + self._tol_ns]
        for scan in late:
            self._scans.remove(scan)

    def on_scan(self, stamp_ns: int, points: np.ndarray, ring: np.ndarray | None = None,
                frame_id: str = "") -> list[RangeImageResult]:
        """One scan: projected now if a waiting query keyframe is best served by it.

        Args:
            points: (N, 3) float32 finite points in the sensor frame.
            ring: optional (N,) beam index per point (used when ``projection.use_ring``).

        Raises:
            ProjectionError: not an N x 3 array, or a ring of the wrong length.
        """
        pts = np.asarray(points, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ProjectionError(f"points must be N x 3, got shape {pts.shape}")
        if ring is not None and np.asarray(ring).shape != (pts.shape[0],):
            raise ProjectionError(f"ring has shape {np.asarray(ring).shape} for "
                                  f"{pts.shape[0]} points")
        scan = _Scan(int(stamp_ns), pts, ring if self._cfg.projection.use_ring else None,
                     frame_id)
        self._scans.append(scan)
        out = []
        for kf in list(self._waiting):
            best = self._match(kf)
            if best is not None:
                out.append(self._pair(kf, best))
            elif scan.stamp_ns > kf.stamp_ns + self._tol_ns:
                # no later scan can lie within the tolerance of this keyframe any more
                self._waiting.remove(kf)
                self.missed_keyframes += 1
        return out

    def _match(self, kf: Keyframe) -> _Scan | None:
        """The held scan nearest to ``kf`` within the tolerance, once no closer one can come.

        Scans arrive in stamp order, so the nearest is final when it is exact (within 1 ms)
        or when a held scan is already at or after the keyframe's stamp.
        """
        near = [s for s in self._scans if abs(s.stamp_ns - kf.stamp_ns) <= self._tol_ns]
        if not near:
            return None
        best = min(near, key=lambda s: abs(s.stamp_ns - kf.stamp_ns))
        final = (abs(best.stamp_ns - kf.stamp_ns) <= 1_000_000
                 or any(s.stamp_ns >= kf.stamp_ns for s in self._scans))
        return best if final else None

    def _pair(self, kf: Keyframe, scan: _Scan) -> RangeImageResult:
        if kf in self._waiting:
            self._waiting.remove(kf)
        self._scans.remove(scan)
        return self._project(kf, scan)

    def project(self, points: np.ndarray, ring: np.ndarray | None = None) -> np.ndarray:
        """Project one scan with this stage's sensor and limits: (H, W) float32 range."""
        proj = self._cfg.projection
        max_range = proj.max_range_m or self.lidar.max_range_m
        img = project(points, self.lidar, height=self.height, width=self.width, ring=ring,
                      min_range=proj.min_range_m, max_range=max_range)
        return img.range

    def _project(self, kf: Keyframe, scan: _Scan) -> RangeImageResult:
        image = self.project(scan.points, scan.ring)
        return RangeImageResult(kf, scan.stamp_ns, scan.frame_id, image,
                                float(np.count_nonzero(image)) / image.size)


class EncoderStage:
    """Descriptors of range images (LiDAR queries) and disparity images (camera queries).

    Args:
        cfg: ``model`` (weights directory, inference path, device, threads), ``sensor`` (the
            LiDAR whose range images arrive) and ``camera`` (the database camera, whose view
            of the scan the range encoder sees: :mod:`lc2_core.frame`).
        model: an already loaded :class:`~lc2_core.model.LC2Model`; loaded from
            ``model.weights`` (by default the shipped model that fits ``sensor`` and
            ``camera``: :mod:`lc2_core.model.select`) when ``None``.

    Raises:
        ModelError: the model cannot be loaded (missing directory, bad checksum ...).
    """

    def __init__(self, cfg: Config, model: LC2Model | None = None) -> None:
        from lc2_core.model import load_model

        self._cfg = cfg
        self.lidar = lidar_from_config(cfg.sensor)
        self.camera = camera_from_config(cfg.camera)
        self.model = model if model is not None else load_model(configured_model_path(cfg),
                                                                cfg.model)

    def warmup(self) -> None:
        """Encode blank inputs of the batch shapes the stage uses (a range query's crops,
        one disparity), so inference-path selection (``auto``, per batch shape) and lazy
        initialisation happen at start, not on the first real message."""
        from lc2_core.model import crop_offsets_deg

        blank = np.zeros(self.model.input_shape, dtype=np.float32)
        r = self._cfg.retrieval
        self.model.range_encoder.encode(np.repeat(
            blank[None], crop_offsets_deg(r.query_crops, r.query_jitter_deg).size, axis=0))
        self.model.disparity_encoder.encode(blank[None])

    @property
    def dim(self) -> int:
        """Descriptor length."""
        return int(self.model.range_encoder.dim)

    def encode_range(self, range_image: np.ndarray) -> np.ndarray:
        """(H, W) range image in metres -> (C, D) descriptors of its C camera-FoV crops
        (``retrieval.query_crops`` and ``query_jitter_deg``, :func:`crop_offsets_deg`).

        Raises:
            SparseQueryError: fewer valid pixels (finite, range > 0) than
                ``retrieval.min_valid_fraction``: an empty image would still give unit
                descriptors, hence candidates.
        """
        r = self._cfg.retrieval
        img = np.asarray(range_image)
        valid = float(np.count_nonzero(np.isfinite(img) & (img > 0))) / max(img.size, 1)
        if valid < r.min_valid_fraction:
            raise SparseQueryError(f"range image has {valid:.1%} valid pixels, fewer than "
                                   f"retrieval.min_valid_fraction {r.min_valid_fraction:.1%}",
                                   valid)
        return self.model.range_encoder.encode(self.model.prepare_range_crops(
            range_image, self.lidar, self.camera, r.query_crops, r.query_jitter_deg))

    def encode_disparity(self, disparity: np.ndarray) -> np.ndarray:
        """(H, W) unscaled camera disparity -> (D,) descriptor."""
        x = self.model.prepare_disparity(disparity, self.camera, self.lidar)
        return self.model.disparity_encoder.encode(x[None])[0]


def registration_yaw_priors(cfg: Config) -> list[float]:
    """Where a matched image may look in the query scan's frame (radians): the yaws of the
    query's FoV crops (``retrieval.query_crops``, :func:`crop_offsets_deg`), one of which
    made the match; the registration searches +- ``registration.yaw_search_deg`` around each."""
    from lc2_core.model import crop_offsets_deg

    return [math.radians(a) for a in crop_offsets_deg(cfg.retrieval.query_crops)]


def configured_model_path(cfg: Config) -> Path:
    """The model directory of ``model.weights`` for the configured rig (``sensor`` and
    ``camera``; '' / ``auto``: :mod:`lc2_core.model.select`). The encoder stage loads it,
    and a database queried by this configuration must have been built by it."""
    from lc2_core.model import model_path

    return model_path(cfg.model.weights, lidar_from_config(cfg.sensor),
                      camera_from_config(cfg.camera))


def database_encoder_info(cfg: Config) -> EncoderInfo:
    """Identity of the disparity encoder of the configured model (``model.weights``, by
    default the shipped one that fits ``sensor`` and ``camera``), read from its
    ``config.json`` without loading the weights: the database must have been built by it,
    since the queries come from its paired range encoder.

    Raises:
        ModelError: the model directory or its config cannot be read.
    """
    from lc2_core.database import EncoderInfo
    from lc2_core.model import ModelError, read_model_config

    directory = configured_model_path(cfg)
    meta = read_model_config(directory)
    try:
        enc = meta["encoders"]["disparity"]
        return EncoderInfo(str(meta["name"]), str(enc["sha256"]), int(enc["dim"]), "disparity")
    except (KeyError, TypeError, ValueError) as exc:
        raise ModelError(f"{directory}/config.json has no disparity encoder entry: "
                         f"{exc}") from None


class RetrievalStage:
    """Top-N geotagged database matches of a query descriptor (the retrieval_node's core).

    Args:
        cfg: ``database.path`` and the ``retrieval`` section.
        database: an already loaded database; loaded from ``database.path`` (checked against
            the configured model's encoder) when ``None``.

    Raises:
        DatabaseError: no path set, no database there, corrupt files, or a database built
            by another encoder. ModelError: the model's config cannot be read.
    """

    def __init__(self, cfg: Config, database: Database | None = None) -> None:
        from lc2_core.database.sequence import PoseBuffer

        self.db = database if database is not None else self.load(cfg)
        self._lidar = lidar_from_config(cfg.sensor)
        self.prior: PositionPrior | None = None
        self.odometry = PoseBuffer()
        self._set_config(cfg)

    def _set_config(self, cfg: Config) -> None:
        """Keep ``cfg``; a new sequence window or crop layout starts the history again."""
        from lc2_core.database.sequence import SequenceHistory
        from lc2_core.frame import camera_yaw_deg
        from lc2_core.model import crop_offsets_deg

        r = cfg.retrieval
        old = getattr(self, "_cfg", None)
        self._cfg = cfg
        if old is not None and (old.retrieval.sequence_window_m, old.retrieval.query_crops,
                                old.retrieval.query_jitter_deg) == (
                r.sequence_window_m, r.query_crops, r.query_jitter_deg):
            return
        self.history = SequenceHistory(r.sequence_window_m) if r.sequence_window_m > 0 \
            else None
        self._view_yaws = np.radians(camera_yaw_deg(camera_from_config(cfg.camera))
                                     + crop_offsets_deg(r.query_crops, r.query_jitter_deg))

    def on_odom(self, stamp_ns: int, pose: np.ndarray) -> None:
        """One odometry sample (``T_odom_base``): the sequence finds a query's pose by its
        stamp among the last ones."""
        self.odometry.add(stamp_ns, pose)

    def set_position_prior(self, xy: np.ndarray | tuple[float, float], cov_xy: np.ndarray
                           ) -> PositionPrior:
        """Search only around ``xy`` (an initial pose) from now on: within
        :func:`prior_radius` of it, until :meth:`clear_position_prior`.

        Args:
            xy: map position, metres.
            cov_xy: its 2 x 2 covariance, m^2.

        Raises:
            DatabaseError: a non-finite position or covariance.
        """
        from lc2_core.database import DatabaseError

        if not (np.all(np.isfinite(xy)) and np.all(np.isfinite(cov_xy))):
            raise DatabaseError("position prior: non-finite position or covariance")
        self.prior = PositionPrior(float(xy[0]), float(xy[1]),
                                   prior_radius(cov_xy, self._cfg.retrieval))
        return self.prior

    def clear_position_prior(self) -> bool:
        """Search the whole database again; returns whether a prior was set."""
        had, self.prior = self.prior is not None, None
        return had

    @staticmethod
    def load(cfg: Config) -> Database:
        """Load and verify the database of ``cfg`` (see the class's Raises)."""
        from lc2_core.database import DatabaseError, load_database

        if not cfg.database.path:
            raise DatabaseError("database.path is not set: point it at a database directory "
                                "(lc2 db build)")
        from lc2_core.database import check_camera

        db = load_database(cfg.database.path, encoder=database_encoder_info(cfg))
        check_camera(db, camera_from_config(cfg.camera), lidar_from_config(cfg.sensor))
        return db

    def reconfigure(self, cfg: Config, database: Database | None = None) -> None:
        """Use new retrieval settings and optionally a new database (after a live change;
        a new database starts the sequence history again)."""
        self._set_config(cfg)
        if database is not None:
            self.db = database
            if self.history is not None:
                self.history.clear()

    @property
    def registers(self) -> bool:
        """Whether candidates are registered: ``registration.enabled`` and a database that
        stores its images' structure points (built from a source that knows its camera)."""
        return self._cfg.registration.enabled and self.db.structure is not None

    def register(self, candidates: list[Candidate], range_image: np.ndarray
                 ) -> tuple[list[Candidate], list[Registration | None]]:
        """Move each candidate's target by its scan-to-image registration.

        The query's range image is turned back into points (:func:`unproject`) and
        registered to each candidate's stored image structure (yaw priors: the query
        crops' yaws); a fit that passes its checks moves the candidate's ``xyz`` across the
        image's view (:func:`~lc2_core.registration.registered_target`). Candidates ranked
        at or beyond ``pose_graph.loop_top_k`` never become loops and are not registered.

        Args:
            candidates: the query's candidates (from :meth:`query`).
            range_image: (H, W) the query's range image (as the range-image stage made it).

        Returns:
            ``(candidates, one registration per candidate or None where none was tried)``.

        Raises:
            ProjectionError: not a 2-D range image.
        """
        import dataclasses

        from lc2_core.registration import register_scan, registered_target

        cfg = self._cfg
        out = list(candidates)
        regs: list[Registration | None] = [None] * len(out)
        todo = [i for i, c in enumerate(out) if c.rank < cfg.pose_graph.loop_top_k]
        if not self.registers or not todo:
            return out, regs
        pts = unproject(range_image, self._lidar)
        priors = registration_yaw_priors(cfg)
        for i in todo:
            c = out[i]
            image_pts = self.db.structure_points(c.db_index)
            assert image_pts is not None  # self.registers: the database stores structure
            reg = register_scan(image_pts, pts, priors, cfg.registration)
            xyz = registered_target(np.asarray(c.xyz), c.yaw, reg)
            out[i] = dataclasses.replace(c, xyz=(float(xyz[0]), float(xyz[1]), float(xyz[2])))
            regs[i] = reg
        return out, regs

    def check(self, descriptor: np.ndarray) -> np.ndarray:
        """A query descriptor ((D,) or (C, D)) as float32 rows, once it passes the checks
        every query meets (a caller that queues descriptors checks them on arrival).

        Raises:
            DatabaseError: wrong dimension. DescriptorError: NaN / inf, or a row that is
                not a unit vector (:func:`~lc2_core.database.check_queries`).
        """
        from lc2_core.database import check_queries

        return check_queries(descriptor, self.db.dim)

    def query(self, descriptor: np.ndarray, stamp_ns: int | None = None) -> list[Candidate]:
        """Candidates of one query, best first (``retrieval.top_k``,
        ``retrieval.max_distance``).

        A LiDAR query (one row per configured crop) with a stamp whose odometry
        :meth:`on_odom` holds (within ``keyframe.stamp_tolerance_s``) is ranked by sequence
        distance over ``retrieval.sequence_window_m`` (:mod:`lc2_core.database.sequence`):
        the ``sequence_candidates`` nearest by its own view are re-ranked and the first
        ``top_k`` returned, each with its own descriptor distance.

        Args:
            descriptor: (D,), or (C, D) for the C FoV crops of one LiDAR query: each
                database entry is then ranked by its distance to the nearest crop.
            stamp_ns: the query's stamp (a LiDAR query's scan stamp); None = no sequence.

        Raises:
            DatabaseError: wrong dimension. DescriptorError: as :meth:`check`.
        """
        from lc2_core.database import SearchResult, best_of_rows, candidates, search
        from lc2_core.database.sequence import Entries, rerank

        r = self._cfg.retrieval
        q = np.asarray(descriptor, dtype=np.float32)
        pose = None
        if stamp_ns is not None and self._by_sequence(q):
            pose = self.odometry.at(stamp_ns, int(self._cfg.keyframe.stamp_tolerance_s * 1e9))
        k = max(r.top_k, r.sequence_candidates) if pose is not None else r.top_k
        p = self.prior
        result = best_of_rows(search(self.db, q, k,
                                     prior_xy=None if p is None else np.array([p.x, p.y]),
                                     radius_m=0.0 if p is None else p.radius_m), k)
        if pose is not None and self.history is not None:
            result, _ = rerank(Entries.of(self.db), q, result, self._view_yaws, pose[0], pose[1],
                            self.history, r.sequence_radius_m, r.sequence_heading_deg)
            result = SearchResult(result.indices[:, :r.top_k], result.distances[:, :r.top_k])
            self.history.add(pose[0], pose[1], q)
        return candidates(self.db, result, 0, r)

    def awaits_odometry(self, descriptor: np.ndarray, stamp_ns: int) -> bool:
        """Whether :meth:`query` would rank this query by sequence but no odometry sample at
        or after its stamp has come yet: its nearest sample may still be on the way (a
        node that gets odometry and queries on separate topics holds such a query until
        one has)."""
        latest = self.odometry.latest_ns
        return self._by_sequence(np.asarray(descriptor)) and (latest is None
                                                              or latest < stamp_ns)

    def _by_sequence(self, q: np.ndarray) -> bool:
        """Whether a query is ranked by sequence when it has a pose: the ranking is on and
        it is a LiDAR query (one row per configured crop)."""
        return self.history is not None and q.ndim == 2 and q.shape[0] == self._view_yaws.size

    def describe(self) -> dict[str, Any]:
        """Size, dimension, modality and encoder of the loaded database (for logs)."""
        return {"path": str(self.db.path), "count": len(self.db), "dim": self.db.dim,
                "modality": self.db.modality, "encoder": self.db.encoder.name,
                "index": self.db.index_kind}


@dataclass(frozen=True)
class PositionPrior:
    """Where retrieval searches while an initial pose narrows it: geotags within
    ``radius_m`` of (``x``, ``y``) in the map frame."""

    x: float
    y: float
    radius_m: float


def prior_radius(cov_xy: np.ndarray, cfg: RetrievalConfig) -> float:
    """Search radius around an initial pose: ``initial_pose_sigmas`` times its largest
    position sigma, within ``[initial_pose_min_radius_m, initial_pose_max_radius_m]`` (the
    maximum wins when the two cross); a position with no usable variance gets the maximum."""
    cov = np.asarray(cov_xy, dtype=np.float64).reshape(2, 2)
    top = float(np.max(np.linalg.eigvalsh(0.5 * (cov + cov.T))))
    r = cfg.initial_pose_sigmas * math.sqrt(top) if top > 0 else math.inf
    return float(min(max(r, cfg.initial_pose_min_radius_m), cfg.initial_pose_max_radius_m))


def ros_pose_covariance(cov_gtsam: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """A GTSAM Pose3 marginal (rotation then translation, body frame) -> the 6 x 6 ROS pose
    covariance (x, y, z, roll, pitch, yaw about the parent frame's axes).

    Both blocks are rotated into the parent frame by the pose's rotation ``R``
    (``J = blockdiag(R, R)``), then reordered to translation first.
    """
    rot = np.asarray(pose, dtype=np.float64)[:3, :3]
    jac = np.zeros((6, 6))
    jac[:3, :3] = rot
    jac[3:, 3:] = rot
    cov = jac @ np.asarray(cov_gtsam, dtype=np.float64) @ jac.T
    order = [3, 4, 5, 0, 1, 2]
    out = cov[np.ix_(order, order)]
    return 0.5 * (out + out.T)


@dataclass(frozen=True)
class LoopResult:
    """What one loop-candidate message did to the graph.

    Attributes:
        stamp_ns: the query stamp.
        keyframe: graph index of the query keyframe (-1 for an empty message).
        records: the graph's record of each candidate (status, decision).
        map_to_odom: (4, 4) ``T_map_odom`` after the update.
    """

    stamp_ns: int
    keyframe: int
    records: list[LoopRecord]
    map_to_odom: np.ndarray


@dataclass(frozen=True)
class OdomResult:
    """One odometry sample, corrected.

    Attributes:
        stamp_ns: its stamp.
        corrected: (4, 4) ``T_map_base`` = ``T_map_odom @ T_odom_base``.
        map_to_odom: (4, 4) the correction in use.
        keyframe: graph index of the keyframe this sample became, or -1.
        loops: held loop-candidate messages this sample let through.
        failed: held messages that turned out to have no keyframe (reason ``no_keyframe``)
            or too many loops for theirs (``loops_per_keyframe``).
        notice: a warning for the log when this sample re-anchored the odometry clock
            (what the graph dropped with it), else empty.
        prior: the decision on an initial pose that waited for this first keyframe.
    """

    stamp_ns: int
    corrected: np.ndarray
    map_to_odom: np.ndarray
    keyframe: int
    loops: list[LoopResult]
    failed: list[StampError | LoopLimitError]
    notice: str = ""
    prior: PriorDecision | None = None


def _deferring(graph: OnlinePoseGraph) -> OnlinePoseGraph:
    """``graph``, its batch solves deferred to :meth:`PoseGraphStage.resolve`."""
    graph.defer_solves = True
    return graph


class PoseGraphStage:
    """Keyframes into the online GTSAM graph, loops from retrieval (the pose_graph_node's core).

    Runs the same :class:`~lc2_core.keyframes.KeyframeSelector` as :class:`RangeImageStage`
    on the odometry, adds each keyframe to an :class:`~lc2_core.posegraph.online.
    OnlinePoseGraph` and feeds it the loop candidates. A candidate message whose stamp is
    ahead of the odometry waits (up to ``nodes.pending_candidates`` messages) until the
    odometry passes it; a stamp that falls between keyframes but matches a recent odometry
    sample makes that sample a keyframe, so a slightly different odometry stream in the
    range-image node does not lose the loop.

    Args:
        cfg: ``keyframe``, ``pose_graph`` and ``nodes.pending_candidates``.
        graph: a graph to continue (e.g. :meth:`OnlinePoseGraph.load`); new when ``None``.
    """

    def __init__(self, cfg: Config, graph: OnlinePoseGraph | None = None) -> None:
        from lc2_core.posegraph.online import OnlinePoseGraph

        self._cfg = cfg
        self._tol_ns = int(cfg.keyframe.stamp_tolerance_s * 1e9)
        self.graph = _deferring(graph if graph is not None else OnlinePoseGraph(
            cfg.pose_graph, cfg.keyframe.stamp_tolerance_s))
        after = round(self.graph.stamps[-1] * 1e9) if len(self.graph) else None
        self.gate = OdometryGate(cfg.keyframe, after_ns=after)
        self.selector = KeyframeSelector(cfg.keyframe)
        self._recent: deque[tuple[StampedPose, float]] = deque(maxlen=200)
        self._pending: deque[tuple[int, list[LoopCandidate]]] = deque()
        self._map_to_odom = self.graph.map_to_odom() if len(self.graph) else np.eye(4)
        self.overflow = 0
        self._held_prior: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def map_to_odom(self) -> np.ndarray:
        """The current ``T_map_odom``."""
        return self._map_to_odom

    def on_odom(self, stamp_ns: int, pose: np.ndarray) -> OdomResult:
        """One odometry sample: maybe a keyframe; held loops it lets through.

        Raises:
            StampError: out-of-order or jumping odometry (the sample is ignored).
        """
        sample = self.gate.accept(StampedPose(int(stamp_ns), np.asarray(pose, np.float64)))
        failed: list[StampError | LoopLimitError] = []
        jump = self.gate.reanchored
        notice = "" if jump is None else jump.describe()
        if jump is not None and jump.backwards:
            notice += self._rewind(sample, failed)
        kf = self.selector.update(sample)
        self._recent.append((sample, self.selector.travelled_m))
        index = -1
        prior = None
        if kf is not None:
            index = self._add_keyframe(sample)
            if self._held_prior is not None:
                prior = self.graph.set_pose_prior(sample.stamp_ns * 1e-9, *self._held_prior)
                self._held_prior = None
                self._map_to_odom = self.graph.map_to_odom()
        loops: list[LoopResult] = []
        while self._pending and self._pending[0][0] <= sample.stamp_ns + self._tol_ns:
            stamp, cands = self._pending.popleft()
            try:
                loops.append(self._loops(stamp, cands))
            except (StampError, LoopLimitError) as exc:
                failed.append(exc)
        return OdomResult(sample.stamp_ns, self._map_to_odom @ sample.pose, self._map_to_odom,
                          index, loops, failed, notice, prior)

    def on_initial_pose(self, stamp_ns: int, pose: np.ndarray, cov_ros: np.ndarray
                        ) -> PriorDecision | None:
        """An initial pose (``/initialpose``): a prior on the keyframe at its stamp.

        The odometry sample at ``stamp_ns`` (the latest one for a stamp of 0 or one at or
        after it, as RViz's "now") becomes a keyframe when it is newer than the last
        keyframe; a stamp between older keyframes puts the prior on the next keyframe, moved
        there by the odometry. Before any odometry it waits for the first keyframe
        (:attr:`OdomResult.prior`). See :meth:`OnlinePoseGraph.set_pose_prior`.

        Args:
            stamp_ns: the message's stamp.
            pose: (4, 4) ``T_map_base`` at that stamp.
            cov_ros: (6, 6) its ROS covariance (x, y, z, roll, pitch, yaw).

        Returns:
            The graph's decision, or ``None`` while it waits for odometry.

        Raises:
            StampError: ``initial_pose_stamp`` - no odometry sample within the stamp
                tolerance of an older stamp (nothing changes).
            PoseGraphError: an unusable pose or covariance (nothing changes).
        """
        pose = np.asarray(pose, dtype=np.float64)
        cov = np.asarray(cov_ros, dtype=np.float64)
        last = self.gate.last
        if last is None:
            from lc2_core.posegraph.online import initial_pose_axes

            initial_pose_axes(pose, cov, self.graph.cfg)  # refused now, not at the keyframe
            self._held_prior = (pose.copy(), cov.copy())
            return None
        if stamp_ns == 0 or stamp_ns >= last.stamp_ns:
            sample, travelled = last, self.selector.travelled_m
        else:
            near = [(s, t) for s, t in self._recent if abs(s.stamp_ns - stamp_ns) <= self._tol_ns]
            if not near:
                raise StampError("initial_pose_stamp", f"initial pose at {stamp_ns * 1e-9:.6f} s:"
                                 " no odometry within keyframe.stamp_tolerance_s of it")
            sample, travelled = min(near, key=lambda st: abs(st[0].stamp_ns - stamp_ns))
        newest = self.graph.stamps[-1] if len(self.graph) else -np.inf
        if sample.stamp_ns * 1e-9 > newest + self._cfg.keyframe.stamp_tolerance_s:
            self.selector.force(sample, travelled)
            k = self._add_keyframe(sample)
        else:
            k = int(np.searchsorted(self.graph.stamps, sample.stamp_ns * 1e-9
                                    - self._cfg.keyframe.stamp_tolerance_s))
        pose_k = pose @ se3_inverse(sample.pose) @ self.graph.keyframe_odometry(k)
        decision = self.graph.set_pose_prior(self.graph.stamps[k], pose_k, cov)
        self._map_to_odom = self.graph.map_to_odom()
        return decision

    def reset(self) -> None:
        """Start over: an empty graph (no keyframes, loops or initial pose; state
        ``not_localized``), keyframe selection from the next odometry sample, held candidate
        messages dropped. The odometry clock is kept (odometry goes on as before)."""
        from lc2_core.posegraph.online import OnlinePoseGraph

        self.graph = _deferring(OnlinePoseGraph(self.graph.cfg, self.graph.stamp_tolerance_s))
        self.selector = KeyframeSelector(self._cfg.keyframe)
        self._recent.clear()
        self._pending.clear()
        self._held_prior = None
        self._map_to_odom = np.eye(4)

    def resolve(self, after: str) -> bool:
        """The graph's deferred work (:meth:`OnlinePoseGraph.resolve`: a batch solve, a
        re-check), run by every caller right after answering an input of kind ``after``
        (a :data:`lc2_core.solver_worker.KINDS` name) - except odometry: a query's candidate
        table follows its keyframe's odometry within tens of ms, and must not wait behind a
        re-check that keyframe scheduled (the table, or the next keyframe, runs it). The
        pose-graph worker, the in-process solver and ``lc2 offline`` all follow this rule,
        so they make the same decisions. Returns whether anything ran."""
        if after == "odom" or not self.graph.resolve():
            return False
        if len(self.graph):
            self._map_to_odom = self.graph.map_to_odom()
        return True

    def relocalize(self) -> None:
        """Forget the initial pose and re-decide the map frame from the loops
        (:meth:`OnlinePoseGraph.relocalize`)."""
        self._held_prior = None
        self.graph.relocalize()
        self._map_to_odom = self.graph.map_to_odom() if len(self.graph) else np.eye(4)

    def replace_graph(self, graph: OnlinePoseGraph) -> None:
        """Continue with ``graph`` (e.g. :meth:`OnlinePoseGraph.load` at run time): odometry
        older than its last keyframe is refused from now on (as after a resume at start)."""
        self.graph = _deferring(graph)
        after = round(graph.stamps[-1] * 1e9) if len(graph) else None
        self.gate = OdometryGate(self._cfg.keyframe, after_ns=after)
        self.selector = KeyframeSelector(self._cfg.keyframe)
        self._recent.clear()
        self._pending.clear()
        self._held_prior = None
        self._map_to_odom = graph.map_to_odom() if len(graph) else np.eye(4)

    def _rewind(self, sample: StampedPose, failed: list[StampError | LoopLimitError]) -> str:
        """The odometry clock went back to ``sample`` (a replay restarted, a clock set back,
        a resumed graph saved with a future stamp): keyframe stamps must increase, so the
        graph keeps only its keyframes before ``sample`` (and their loops; a new graph when
        none is), keyframes restart at ``sample`` and held candidates of the old clock fail.
        Returns what was dropped, for the log."""
        from lc2_core.posegraph.online import OnlinePoseGraph

        n = len(self.graph)
        keep = int(np.searchsorted(self.graph.stamps, sample.stamp_ns * 1e-9, side="left"))
        if keep == 0 and n:
            self.graph = _deferring(OnlinePoseGraph(self.graph.cfg,
                                                    self.graph.stamp_tolerance_s))
        elif keep < n:
            self.graph.truncate(keep)
        self._map_to_odom = self.graph.map_to_odom() if keep else np.eye(4)
        self.selector = KeyframeSelector(self._cfg.keyframe)
        self._recent.clear()
        for stamp, _ in self._pending:
            failed.append(StampError("no_keyframe", f"loop candidates at {stamp * 1e-9:.6f} s "
                                     "wait for odometry the clock went back before"))
        self._pending.clear()
        return f"; the pose graph dropped its last {n - keep} of {n} keyframes" if keep < n else ""

    def on_candidates(self, stamp_ns: int, candidates: list[LoopCandidate]
                      ) -> LoopResult | None:
        """One retrieval result (all candidates of one query).

        Returns:
            The result, or ``None`` when the message is held for odometry not yet seen.

        Raises:
            StampError: ``no_keyframe`` - its stamp matches no keyframe (nothing changes);
                ``candidates_overflow`` - too many held messages (the oldest is dropped).
            LoopLimitError: ``too_many_candidates`` - more rows than
                ``nodes.max_candidates_per_message`` (the message is dropped whole);
                ``loops_per_keyframe`` - its keyframe holds ``max_loops_per_keyframe``.
        """
        limit = max(self._cfg.nodes.max_candidates_per_message, self._cfg.retrieval.top_k)
        if len(candidates) > limit:
            raise LoopLimitError("too_many_candidates", f"a loop-candidate message of "
                                 f"{len(candidates)} rows (nodes.max_candidates_per_message "
                                 f"{limit}); dropped")
        last = self.gate.last
        if last is None or stamp_ns > last.stamp_ns + self._tol_ns:
            self._pending.append((int(stamp_ns), list(candidates)))
            if len(self._pending) > self._cfg.nodes.pending_candidates:
                old, _ = self._pending.popleft()
                self.overflow += 1
                raise StampError("candidates_overflow", f"more than "
                                 f"{self._cfg.nodes.pending_candidates} loop-candidate messages "
                                 f"wait for odometry; dropped the one at {old * 1e-9:.6f} s")
            return None
        return self._loops(int(stamp_ns), list(candidates))

    def _add_keyframe(self, sample: StampedPose) -> int:
        index = self.graph.add_keyframe(sample.stamp_ns * 1e-9, sample.pose)
        self._map_to_odom = self.graph.map_to_odom()
        return index

    def _keyframe_for(self, stamp_ns: int) -> int:
        from lc2_core.posegraph.errors import UnknownKeyframeError

        try:
            return self.graph.keyframe_of(stamp_ns * 1e-9)
        except UnknownKeyframeError as exc:
            newest = self.graph.stamps[-1] if len(self.graph) else -np.inf
            near = [(s, t) for s, t in self._recent
                    if abs(s.stamp_ns - stamp_ns) <= self._tol_ns and s.stamp_ns * 1e-9 > newest]
            if not near:
                raise StampError("no_keyframe", str(exc)) from None
            sample, travelled = min(near, key=lambda st: abs(st[0].stamp_ns - stamp_ns))
            self.selector.force(sample, travelled)
            return self._add_keyframe(sample)

    def _loops(self, stamp_ns: int, candidates: list[LoopCandidate]) -> LoopResult:
        if not candidates:
            return LoopResult(stamp_ns, -1, [], self._map_to_odom)
        k = self._keyframe_for(stamp_ns)
        records = [self.graph.add_loop(c) for c in candidates]
        self._map_to_odom = self.graph.map_to_odom()
        return LoopResult(stamp_ns, k, records, self._map_to_odom)

    def corrected_keyframes(self) -> np.ndarray:
        """(N, 4, 4) corrected keyframe poses ``T_map_base``."""
        return self.graph.poses() if len(self.graph) else np.zeros((0, 4, 4))

    def latest(self) -> tuple[int, np.ndarray, np.ndarray]:
        """Stamp (ns), corrected pose and ROS-order 6 x 6 covariance of the latest keyframe
        (the covariance is the graph's marginal)."""
        pose = self.graph.latest_pose()
        cov = ros_pose_covariance(self.graph.latest_covariance(), pose)
        return round(self.graph.stamps[-1] * 1e9), pose, cov
