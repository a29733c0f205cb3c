"""The GTSAM Pose3 graph of lc2 and its loop-rejection methods (paper section III-D).

A :class:`LoopGraph` is a problem: the *fixed* factors (odometry between-factors, the weak
anchor prior on the first keyframe, the priors tying geotag variables to their geotags), the
initial values, and the loop edges to be judged. Two builders make one:

* :func:`build_geotag_graph` - lc2's graph: keyframe variables ``x<i>`` (Pose3) chained by
  odometry (sigma ``odom_sigma``, variance 1e-2), one geotag variable ``g<j>`` per matched
  database image tied to its geotag (``geotag_sigma``), and a loop factor ``x<i> - g<j>``
  with the large ``loop_sigma`` (variance 1e4). A position-only loop (geotags have no
  reliable heading) has a Point3 geotag and the world-frame residual ``t_i - g_j`` (a
  Pose3 between-factor with a free rotation would couple the unknown rotation into the
  translation residual through the Pose3 logmap); a full-pose loop (geotag yaw known and
  ``loop_position_only`` false) has a Pose3 geotag and a between-factor with
  ``loop_rot_sigma``.
* :func:`lc2_core.posegraph.g2o.read_g2o` - any relative-pose graph (loops between poses).

:func:`solve` runs one rejection method and returns the corrected poses and one
:class:`LoopDecision` per loop:

* ``information`` (the paper's): optimise with robust loops (Levenberg-Marquardt), then per
  loop the marginal covariance of its two variables gives the covariance of its residual
  with the loop left out; the studentised squared residual ``d2`` sets the loop's robust
  weight ``w = 1 / (1 + d2 / c2)`` and so its information ``w * Sigma_loop^-1``; loops whose
  information-diagonal L2 norm is below tau are rejected (automatic tau: half the loop's
  nominal norm, i.e. ``d2 > c2``). Re-optimise with the accepted ones; repeat until the set
  is stable. ``c2`` is ``(loop_inlier_radius_m / loop_sigma)^2`` for geotag loops and the
  chi-square quantile for relative-pose loops.
* ``gnc``: GTSAM's graduated non-convexity with the truncated-least-squares loss, odometry
  and priors as known inliers, the same inlier threshold ``c2``. GTSAM's GNC must clone
  factors, which Python factors cannot, so it runs on the equivalent graph with each
  position-only loop's geotag folded into a translation prior on its keyframe (sigma
  ``sqrt(loop_sigma^2 + geotag_sigma^2)`` per axis); the accepted loops are then solved in
  the graph proper.
* ``pcm``: pairwise consistency maximisation - two loops are consistent when the odometry
  between their keyframes agrees with their targets within the inlier scale plus a drift
  allowance; the largest consistent set (greedy maximum clique) is kept.
* ``none``: every loop accepted.

A descriptor-distance gate and a rank gate run before any method.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import gtsam
import numpy as np
import scipy.linalg
from scipy.stats import chi2

from lc2_core.config import PoseGraphConfig
from lc2_core.geometry import path_length, se3_inverse, yaw_matrix, yaw_of
from lc2_core.posegraph.candidates import LoopCandidate
from lc2_core.posegraph.consistency import CROSS_TRACK, odometry_consistency
from lc2_core.posegraph.errors import PoseGraphError, UnknownKeyframeError
from lc2_core.posegraph.stiffness import StiffnessEstimate, estimate_odom_rot_sigma

__all__ = [
    "FREE_ROT_SIGMA",
    "FREE_Z_SCALE",
    "METHODS",
    "PLANAR_TILT_SIGMA",
    "PLANAR_Z_SIGMA",
    "GeotagLoop",
    "LoopDecision",
    "LoopEdge",
    "LoopGraph",
    "SolveResult",
    "align_4dof",
    "anchor_noise",
    "build_geotag_graph",
    "candidates_to_loops",
    "chi2_threshold",
    "cross_track_edge",
    "gate_applies",
    "gate_candidates",
    "geotag_key",
    "keyframe_key",
    "loop_factor",
    "odometry_factors",
    "odometry_noise",
    "optimize",
    "solve",
    "studentized_d2",
    "with_odom_rot_sigma",
]

log = logging.getLogger(__name__)

#: Rotation sigma (rad) of an unconstrained rotation (a geotag prior without heading).
FREE_ROT_SIGMA = 100.0

#: Without ``loop_use_altitude`` a loop's height sigma is this times ``loop_sigma`` (weak,
#: not free: a height left free makes iSAM2's online solution drift, measured in
#: ``test_pg_online``; the anchor's tilt sigma keeps the altitude noise from pitching the
#: graph, see :func:`anchor_noise`).
FREE_Z_SCALE = 10.0

METHODS = ("information", "gnc", "pcm", "none")


def anchor_noise(cfg: PoseGraphConfig) -> gtsam.noiseModel.Base:
    """The weak prior on the first keyframe that fixes the gauge: loose in yaw and position
    (the loops place the graph), tight in roll / pitch (gravity: the odom frame's z is up).
    With a loose tilt, tight loops (``loop_sigma`` 3) let the geotags' 3 m altitude noise
    pitch the whole graph (heights off by up to 11 m in the demo)."""
    return gtsam.noiseModel.Diagonal.Sigmas(np.array(
        [cfg.anchor_tilt_sigma, cfg.anchor_tilt_sigma, cfg.anchor_rot_sigma]
        + [cfg.anchor_sigma_m] * 3))


def keyframe_key(i: int) -> int:
    """GTSAM key of keyframe ``i``."""
    return gtsam.symbol("x", int(i))


#: ``mode: planar``: roll / pitch sigma (rad) and vertical sigma (m) of an odometry step. The
#: loops observe the horizontal position only, so the odometry carries the height; with the
#: paper's isotropic 0.1 the chain bent in pitch between loops and the corrected height
#: wandered by metres (a flat town: -3.4 .. 12.3 m for a true height of 1.8 m).
PLANAR_TILT_SIGMA = 1e-3
PLANAR_Z_SIGMA = 0.01


def odometry_noise(cfg: PoseGraphConfig) -> gtsam.noiseModel.Base:
    """Noise of an odometry between-factor, GTSAM's Pose3 tangent order (rotation first, body
    frame): ``odom_sigma`` on translation (m) and ``odom_rot_sigma`` (or ``odom_sigma`` when
    it is 0) on rotation (rad); with ``mode: planar`` the step's roll, pitch and vertical
    part are held to :data:`PLANAR_TILT_SIGMA` / :data:`PLANAR_Z_SIGMA` (the odometry's
    height is kept, the loops correct yaw and the horizontal position)."""
    rot = cfg.odom_rot_sigma or cfg.odom_sigma
    if cfg.mode == "planar":
        return gtsam.noiseModel.Diagonal.Sigmas(np.array(
            [PLANAR_TILT_SIGMA] * 2 + [rot] + [cfg.odom_sigma] * 2 + [PLANAR_Z_SIGMA]))
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([rot] * 3 + [cfg.odom_sigma] * 3))


def odometry_factors(keys: list[int], odom: np.ndarray, noise: gtsam.noiseModel.Base
                     ) -> gtsam.NonlinearFactorGraph:
    """The odometry chain: one between-factor per step of ``odom`` ((N, 4, 4) poses of the
    keyframes ``keys``, in order), each the relative motion ``odom[i]^-1 odom[i + 1]``."""
    chain = gtsam.NonlinearFactorGraph()
    rel = se3_inverse(odom[:-1]) @ odom[1:]
    for i in range(len(keys) - 1):
        chain.add(gtsam.BetweenFactorPose3(keys[i], keys[i + 1], gtsam.Pose3(rel[i]), noise))
    return chain


def geotag_key(j: int) -> int:
    """GTSAM key of the geotag variable of database image ``j``."""
    return gtsam.symbol("g", int(j))


def chi2_threshold(probability: float, dof: int) -> float:
    """Chi-square quantile: the inlier threshold of relative-pose loops."""
    return float(chi2.ppf(probability, dof))


def _gaussian(cov: np.ndarray) -> gtsam.noiseModel.Base:
    """A diagonal noise model when ``cov`` is diagonal, a full Gaussian otherwise."""
    if np.count_nonzero(cov - np.diag(np.diag(cov))) == 0:
        return gtsam.noiseModel.Diagonal.Sigmas(np.sqrt(np.diag(cov)))
    return gtsam.noiseModel.Gaussian.Covariance(cov)


@dataclass(frozen=True)
class LoopEdge:
    """One loop constraint of a :class:`LoopGraph`.

    Attributes:
        kind: ``point`` (keyframe to a Point3 geotag, world-frame position residual) or
            ``pose`` (Pose3 between-factor to a Pose3 geotag or another keyframe).
        key_a: GTSAM key of the query keyframe.
        key_b: GTSAM key of the target.
        measurement: (4, 4) ``T_a_b`` measured (``pose`` only; identity for ``point``).
        covariance: measurement covariance, (3, 3) for ``point``, (6, 6) in GTSAM tangent
            order (rotation, translation) for ``pose``.
        threshold_d2: inlier threshold ``c2`` on the studentised squared residual.
        index_a: keyframe index of ``key_a``.
        index_b: keyframe index of ``key_b`` for loops between keyframes, -1 otherwise.
        target_xyz: (3,) geotag position for geotag loops, None otherwise.
        target_sigma: sigma of the geotag prior (0 for loops between keyframes).
    """

    kind: str
    key_a: int
    key_b: int
    measurement: np.ndarray
    covariance: np.ndarray
    threshold_d2: float
    index_a: int
    index_b: int = -1
    target_xyz: np.ndarray | None = None
    target_sigma: float = 0.0

    def noise(self) -> gtsam.noiseModel.Base:
        """The Gaussian noise model of the measurement."""
        return _gaussian(self.covariance)

    @property
    def nominal_information(self) -> np.ndarray:
        """Diagonal of the measurement information."""
        return np.diag(np.linalg.inv(self.covariance))

    @property
    def inlier_scale(self) -> float:
        """Translation residual (metres) at the inlier threshold, for PCM tolerances."""
        var = self.covariance[0, 0] if self.kind == "point" else float(
            np.min(np.diag(self.covariance)[3:]))
        dof = 3 if self.kind == "point" else 6
        return math.sqrt(self.threshold_d2 * var * 3.0 / dof)


def _robust(base: gtsam.noiseModel.Base, kernel: str, width: float) -> gtsam.noiseModel.Base:
    if kernel == "huber":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(width),
                                              base)
    if kernel == "cauchy":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(width),
                                              base)
    if kernel == "none":
        return base
    raise PoseGraphError(f"unknown loop kernel {kernel!r} (huber, cauchy or none)")


def cross_track_edge(edge: LoopEdge, street_yaw: float) -> LoopEdge | None:
    """``edge`` (a position-only geotag loop) as a constraint across a street of map heading
    ``street_yaw`` only: its horizontal covariance keeps its sigma across the street and
    takes :data:`FREE_Z_SCALE` times it along the street, as the free altitude does. None
    for other edges (a full-pose loop's heading cannot be split so)."""
    if edge.kind != "point" or edge.target_xyz is None:
        return None
    rot = yaw_matrix(street_yaw)[:3, :3]
    var = np.diag(edge.covariance).copy()
    var[0] = FREE_Z_SCALE ** 2 * var[1]
    cov = rot @ np.diag(var) @ rot.T
    return dataclasses.replace(edge, covariance=0.5 * (cov + cov.T))


def loop_factor(edge: LoopEdge, kernel: str = "none", width: float = 1.0
                ) -> gtsam.NonlinearFactor:
    """The factor of a loop, optionally with a robust kernel of ``width`` (whitened units).

    Raises:
        PoseGraphError: unknown kernel name.
    """
    if edge.kind == "point":
        # The geotag is folded into a translation prior on the keyframe (covariance plus the
        # geotag prior's): a native factor, 5x (1k keyframes) to 59x (10k) faster to solve
        # than a Python CustomFactor between keyframe and geotag variable (same poses to
        # < 1e-4 m with the default sigmas, docs/posegraph.md), and one that GNC can clone.
        if edge.target_xyz is None:
            raise PoseGraphError("a position-only loop needs its geotag position")
        base = _gaussian(edge.covariance + edge.target_sigma ** 2 * np.eye(3))
        return gtsam.PoseTranslationPrior3D(edge.key_a, edge.target_xyz,
                                            _robust(base, kernel, width))
    return gtsam.BetweenFactorPose3(edge.key_a, edge.key_b, gtsam.Pose3(edge.measurement),
                                    _robust(edge.noise(), kernel, width))


@dataclass
class LoopGraph:
    """A pose-graph problem: fixed factors, initial values and the loops to judge.

    Attributes:
        odometry: the anchor prior and the odometry between-factors.
        priors: the priors tying geotag variables to their geotags (empty for g2o graphs).
        initial: initial values of every variable.
        keyframe_keys: keys of the keyframe chain, in order.
        odom_poses: (N, 4, 4) odometry poses of the chain (its own frame), for PCM.
        loops: the loop edges.
    """

    odometry: gtsam.NonlinearFactorGraph
    priors: gtsam.NonlinearFactorGraph
    initial: gtsam.Values
    keyframe_keys: list[int]
    odom_poses: np.ndarray
    loops: list[LoopEdge] = field(default_factory=list)

    @property
    def fixed(self) -> gtsam.NonlinearFactorGraph:
        """Every factor that is never rejected."""
        graph = gtsam.NonlinearFactorGraph(self.odometry)
        graph.push_back(self.priors)
        return graph

    @property
    def path_length(self) -> np.ndarray:
        """(N,) travelled distance along the odometry at each keyframe."""
        return path_length(self.odom_poses[:, :3, 3])

    def graph_with(self, active: np.ndarray, kernel: str = "none",
                   width: float = 1.0) -> gtsam.NonlinearFactorGraph:
        """Fixed factors plus the loops where ``active`` is true."""
        graph = self.fixed
        for edge, on in zip(self.loops, active, strict=True):
            if on:
                graph.add(loop_factor(edge, kernel, width))
        return graph

    def poses(self, values: gtsam.Values) -> np.ndarray:
        """(N, 4, 4) keyframe poses from values."""
        return np.stack([values.atPose3(k).matrix() for k in self.keyframe_keys])


@dataclass(frozen=True)
class LoopDecision:
    """The verdict on one loop.

    Attributes:
        accepted: kept in the final graph.
        reason: ``accepted``, ``rank`` (not among the top matches used), ``descriptor_gate``,
            ``low_information`` (information test), ``gnc_outlier``, ``pcm_inconsistent``.
        residual: norm of the loop's residual at the final solution, unwhitened (metres
            for position-only loops).
        chi2: whitened squared residual at the final solution.
        d2: studentised squared residual (information method; NaN otherwise).
        info_norm: L2 norm of the diagonal of the loop's information after the test
            (information method; NaN otherwise).
        tau: the threshold ``info_norm`` was compared with (NaN when not tested).
        weight: the method's weight (information ``w``, GNC weight, PCM 1/0).
        street_yaw: for a loop the consistency gate passed across a straight street only
            (a *cross-track* loop, :func:`cross_track_edge`), the street's map heading
            (rad); NaN for a loop that constrains the whole position.
    """

    accepted: bool
    reason: str
    residual: float = math.nan
    chi2: float = math.nan
    d2: float = math.nan
    info_norm: float = math.nan
    tau: float = math.nan
    weight: float = math.nan
    street_yaw: float = math.nan

    @property
    def cross_track(self) -> bool:
        """The loop constrains the position across its street only."""
        return not math.isnan(self.street_yaw)

    def to_dict(self) -> dict[str, object]:
        """JSON-ready dict (NaN as None; ``street_yaw`` only for a cross-track loop)."""
        out: dict[str, object] = {"accepted": self.accepted, "reason": self.reason}
        for k in ("residual", "chi2", "d2", "info_norm", "tau", "weight"):
            v = getattr(self, k)
            out[k] = None if math.isnan(v) else float(v)
        if self.cross_track:
            out["street_yaw"] = float(self.street_yaw)
        return out


@dataclass(frozen=True)
class SolveResult:
    """Output of :func:`solve`.

    Attributes:
        method: the rejection method used.
        poses: (N, 4, 4) corrected keyframe poses (map frame).
        values: the final GTSAM values (every variable).
        decisions: one per loop of the graph, in order.
        rounds: optimise / test rounds run.
        seconds: wall time of the solve.
        odom_rot_sigma: the odometry rotation sigma of the final solve (rad per keyframe).
        stiffness: with ``adapt_odom_rot_sigma``, the estimate that chose it (None when the
            setting is off or the graph is not a geotag graph).
    """

    method: str
    poses: np.ndarray
    values: gtsam.Values
    decisions: list[LoopDecision]
    rounds: int
    seconds: float
    odom_rot_sigma: float = math.nan
    stiffness: StiffnessEstimate | None = None

    @property
    def accepted(self) -> np.ndarray:
        """(L,) bool mask of accepted loops."""
        return np.array([d.accepted for d in self.decisions], dtype=bool)


# --------------------------------------------------------------------------- building


@dataclass(frozen=True)
class GeotagLoop:
    """A loop of lc2's graph: keyframe ``keyframe`` matched to database image ``db_index``."""

    keyframe: int
    db_index: int
    xyz: np.ndarray
    yaw: float = math.nan


def gate_candidates(candidates: list[LoopCandidate], cfg: PoseGraphConfig
                    ) -> list[str | None]:
    """The pre-graph gates: rank (``rank >= loop_top_k``) and descriptor distance.

    Returns:
        Per candidate the rejection reason, or None when it passes.
    """
    out: list[str | None] = []
    for c in candidates:
        if c.rank >= cfg.loop_top_k:
            out.append("rank")
        elif (cfg.max_descriptor_distance > 0 and not math.isnan(c.distance)
              and c.distance > cfg.max_descriptor_distance):
            out.append("descriptor_gate")
        else:
            out.append(None)
    return out


def candidates_to_loops(candidates: list[LoopCandidate], keyframe_stamps: np.ndarray,
                        tolerance_s: float = 0.05) -> list[GeotagLoop]:
    """Resolve each candidate's keyframe (by index when given, else by nearest stamp).

    Raises:
        UnknownKeyframeError: a stamp farther than ``tolerance_s`` from every keyframe, or an
            index out of range (or whose stamp disagrees with the candidate's).
    """
    stamps = np.asarray(keyframe_stamps, dtype=np.float64)
    out = []
    for c in candidates:
        if len(stamps) == 0:
            raise UnknownKeyframeError(f"loop at t={c.query_stamp:.6f}: graph has no keyframes",
                                       c.query_stamp)
        if c.query_index >= 0:
            if (c.query_index >= len(stamps)
                    or abs(stamps[c.query_index] - c.query_stamp) > tolerance_s):
                raise UnknownKeyframeError(
                    f"loop names keyframe {c.query_index} at t={c.query_stamp:.6f}, which the "
                    f"graph ({len(stamps)} keyframes) does not have", c.query_stamp)
            i = c.query_index
        else:
            i = int(np.argmin(np.abs(stamps - c.query_stamp)))
            if abs(stamps[i] - c.query_stamp) > tolerance_s:
                raise UnknownKeyframeError(
                    f"no keyframe within {tolerance_s} s of loop stamp {c.query_stamp:.6f} "
                    f"(nearest {stamps[i]:.6f})", c.query_stamp)
        out.append(GeotagLoop(i, c.db_index, c.xyz, c.yaw))
    return out


#: RANSAC hypotheses of :func:`align_4dof` scored at once (bounds its memory on big graphs).
_RANSAC_CHUNK = 50


def align_4dof(src: np.ndarray, dst: np.ndarray, inlier_m: float, iterations: int = 200,
               seed: int = 0) -> np.ndarray:
    """Robust yaw + translation transform ``T`` with ``dst ~ T @ src`` (RANSAC, then LS).

    Initialises a geotag graph: the odometry frame's pose in the map from the loop
    correspondences (keyframe odometry position -> geotag). Fewer than two usable points
    give the identity.

    Args:
        src, dst: (K, 3) corresponding points.
        inlier_m: horizontal distance for a correspondence to count as an inlier.

    Returns:
        (4, 4) transform.
    """
    src = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    dst = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    if len(src) < 2:
        return np.eye(4)
    rng = np.random.default_rng(seed)

    def fit(idx: np.ndarray) -> np.ndarray:
        a, b = src[idx, :2], dst[idx, :2]
        ca, cb = a.mean(0), b.mean(0)
        h = (a - ca).T @ (b - cb)
        yaw = math.atan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1])
        c, s = math.cos(yaw), math.sin(yaw)
        rot = np.array([[c, -s], [s, c]])
        t = np.eye(4)
        t[:2, :2] = rot
        t[:2, 3] = cb - rot @ ca
        t[2, 3] = float(np.median(dst[idx, 2] - src[idx, 2]))
        return t

    def inliers(t: np.ndarray) -> np.ndarray:
        pred = src[:, :2] @ t[:2, :2].T + t[:2, 3]
        return np.linalg.norm(pred - dst[:, :2], axis=1) <= inlier_m

    # every hypothesis is a pair's exact fit; they are scored together, a chunk at a time
    # (the pairs drawn and the first best one kept are those of one pair at a time)
    pairs = np.array([rng.choice(len(src), size=2, replace=False) for _ in range(iterations)])
    best, most = np.zeros(len(src), dtype=bool), 0
    for lo in range(0, len(pairs), _RANSAC_CHUNK):
        a, b = src[pairs[lo:lo + _RANSAC_CHUNK], :2], dst[pairs[lo:lo + _RANSAC_CHUNK], :2]
        ca, cb = a.mean(1), b.mean(1)
        h = np.einsum("pki,pkj->pij", a - ca[:, None], b - cb[:, None])
        yaw = np.arctan2(h[:, 0, 1] - h[:, 1, 0], h[:, 0, 0] + h[:, 1, 1])
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], 1)  # (P, 2, 2)
        t = cb - np.einsum("pij,pj->pi", rot, ca)
        pred = np.einsum("kj,pij->pki", src[:, :2], rot) + t[:, None]
        masks = np.linalg.norm(pred - dst[None, :, :2], axis=2) <= inlier_m
        counts = masks.sum(1)
        counts[np.linalg.norm(a[:, 0] - a[:, 1], axis=1) < 1e-6] = 0  # coincident: no fit
        k = int(np.argmax(counts))
        if counts[k] > most:
            best, most = masks[k], int(counts[k])
    if most < 2:
        return np.eye(4)
    t = fit(np.flatnonzero(best))
    refined = inliers(t)
    return fit(np.flatnonzero(refined)) if refined.sum() >= 2 else t


def build_geotag_graph(odom_poses: np.ndarray, loops: list[GeotagLoop], cfg: PoseGraphConfig,
                       *, initial_map_odom: np.ndarray | None = None) -> LoopGraph:
    """lc2's graph from keyframe odometry and geotag loops.

    Args:
        odom_poses: (N, 4, 4) ``T_odom_base`` of the keyframes, in order.
        loops: loops (keyframe index, database image, geotag).
        cfg: the ``pose_graph`` section.
        initial_map_odom: initial ``T_map_odom``; default: a robust 4-DoF fit of the loops'
            keyframes onto their geotags (identity with fewer than two loops).

    Raises:
        PoseGraphError: bad pose array.
        UnknownKeyframeError: a loop's keyframe is out of range.
    """
    odom = np.asarray(odom_poses, dtype=np.float64)
    if odom.ndim != 3 or odom.shape[1:] != (4, 4) or len(odom) == 0:
        raise PoseGraphError(f"odometry must be N x 4 x 4 with N >= 1, got {odom.shape}")
    if not np.all(np.isfinite(odom)):
        raise PoseGraphError("odometry poses are not finite")
    n = len(odom)
    for lp in loops:
        if not 0 <= lp.keyframe < n:
            raise UnknownKeyframeError(f"loop names keyframe {lp.keyframe}; graph has {n}")
    if initial_map_odom is None:
        initial_map_odom = align_4dof(np.array([odom[lp.keyframe, :3, 3] for lp in loops]),
                                      np.array([lp.xyz for lp in loops]),
                                      inlier_m=4.0 * cfg.loop_inlier_radius_m)
    init_poses = np.asarray(initial_map_odom) @ odom
    odometry = gtsam.NonlinearFactorGraph()
    priors = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    keys = [keyframe_key(i) for i in range(n)]
    for k, p in zip(keys, init_poses, strict=True):
        values.insert(k, gtsam.Pose3(p))
    odometry.add(gtsam.PriorFactorPose3(keys[0], gtsam.Pose3(init_poses[0]), anchor_noise(cfg)))
    odometry.push_back(odometry_factors(keys, odom, odometry_noise(cfg)))
    c2 = (cfg.loop_inlier_radius_m / cfg.loop_sigma) ** 2
    edges = []
    seen: set[int] = set()
    for lp in loops:
        full = not cfg.loop_position_only and math.isfinite(lp.yaw)
        g = geotag_key(lp.db_index)
        xyz = np.asarray(lp.xyz, dtype=np.float64)
        if lp.db_index not in seen:
            seen.add(lp.db_index)
            if full:
                prior = gtsam.Pose3(gtsam.Rot3.Yaw(lp.yaw), xyz)
                sig = np.array([cfg.loop_rot_sigma] * 3 + [cfg.geotag_sigma] * 3)
                priors.add(gtsam.PriorFactorPose3(g, prior,
                                                  gtsam.noiseModel.Diagonal.Sigmas(sig)))
                values.insert(g, prior)
            else:
                priors.add(gtsam.PriorFactorPoint3(
                    g, xyz, gtsam.noiseModel.Isotropic.Sigma(3, cfg.geotag_sigma)))
                values.insert(g, xyz)
        z_var = cfg.loop_sigma ** 2 if cfg.loop_use_altitude and cfg.mode == "3d" else (
            FREE_Z_SCALE * cfg.loop_sigma) ** 2
        if full:
            cov = np.diag([cfg.loop_rot_sigma ** 2] * 3 + [cfg.loop_sigma ** 2] * 2 + [z_var])
            edges.append(LoopEdge("pose", keyframe_key(lp.keyframe), g, np.eye(4), cov,
                                  c2 * 2.0, lp.keyframe, -1, xyz, cfg.geotag_sigma))
        else:
            edges.append(LoopEdge("point", keyframe_key(lp.keyframe), g, np.eye(4),
                                  np.diag([cfg.loop_sigma ** 2] * 2 + [z_var]), c2,
                                  lp.keyframe, -1, xyz, cfg.geotag_sigma))
    return LoopGraph(odometry, priors, values, keys, odom, edges)


# --------------------------------------------------------------------------- solving


def optimize(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values,
             max_iterations: int = 100) -> gtsam.Values:
    """Levenberg-Marquardt from ``initial``."""
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(1e-6)
    params.setAbsoluteErrorTol(1e-9)
    return gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()


def _kernel_width(lg: LoopGraph) -> float:
    return math.sqrt(float(np.median([e.threshold_d2 for e in lg.loops]))) if lg.loops else 1.0


def _loop_error(edge: LoopEdge, values: gtsam.Values) -> np.ndarray:
    """Unwhitened residual vector of a loop at ``values``."""
    if edge.kind == "point":
        return values.atPose3(edge.key_a).translation() - values.atPoint3(edge.key_b)
    rel = values.atPose3(edge.key_a).between(values.atPose3(edge.key_b))
    return gtsam.Pose3.Logmap(gtsam.Pose3(edge.measurement).between(rel))


def _residuals(lg: LoopGraph, values: gtsam.Values) -> tuple[np.ndarray, np.ndarray]:
    """Residual norm (translation part for pose loops) and whitened chi2 of every loop."""
    res = np.zeros(len(lg.loops))
    c2 = np.zeros(len(lg.loops))
    for n, e in enumerate(lg.loops):
        err = _loop_error(e, values)
        res[n] = float(np.linalg.norm(err if e.kind == "point" else err[3:]))
        c2[n] = float(err @ np.linalg.solve(e.covariance, err))
    return res, c2


#: Largest tangent dimension for which the joint marginals may come from one dense inverse
#: of the information matrix (12000: 1.1 GB per dense matrix).
DENSE_MAX_DIM = 12000


def _root_dim(lin: gtsam.GaussianFactorGraph) -> int:
    """Frontal dimension of the largest root clique of ``lin``'s Bayes tree."""
    return max(root.conditional().R().shape[0] for root in lin.eliminateMultifrontal().roots())


def _dense_marginals(lin: gtsam.GaussianFactorGraph
                     ) -> Callable[[list[int]], np.ndarray] | None:
    """``keys -> joint marginal covariance`` from the inverse of the dense information.

    A joint marginal from the Bayes tree costs about the cube of the root clique's dimension
    ``r``; one dense inverse costs about ``n^3 / 3`` for tangent dimension ``n``. A graph
    with many long-range loops (random false loops in a g2o graph) fills in so far that
    ``L * r^3`` for ``L`` queries exceeds ``n^3``: on the garage graph with 30 % false loops
    (n = 9966, r = 3396) one Bayes-tree joint marginal took 16 s, the whole inverse 13 s.
    None where the information is not positive definite (the caller falls back to GTSAM).
    """
    grad = lin.gradientAtZero()
    keys = sorted(lin.keyVector())
    dims = [grad.at(k).size for k in keys]
    ordering = gtsam.Ordering()
    for k in keys:
        ordering.push_back(k)
    hessian, _ = lin.hessian(ordering)
    try:
        factor, _ = scipy.linalg.cho_factor(hessian, lower=True, overwrite_a=True,
                                            check_finite=False)
    except np.linalg.LinAlgError:
        return None
    cov, info = scipy.linalg.lapack.dpotri(factor, lower=True, overwrite_c=True)
    if info != 0:
        return None
    offsets = dict(zip(keys, np.cumsum([0, *dims[:-1]]).tolist(), strict=True))
    size = dict(zip(keys, dims, strict=True))

    def from_dense(query: list[int]) -> np.ndarray:
        idx = np.concatenate([np.arange(offsets[k], offsets[k] + size[k]) for k in query])
        # dpotri fills the lower triangle only.
        return cov[np.maximum.outer(idx, idx), np.minimum.outer(idx, idx)]
    return from_dense


def _joint_marginals(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                     n_queries: int = 1) -> Callable[[list[int]], np.ndarray]:
    """``keys -> joint marginal covariance`` (blocks in ``keys`` order) at ``values``.

    For ``n_queries`` loops on a graph so filled-in that the Bayes tree's joint marginals
    cost more than a dense inverse, the dense inverse (:func:`_dense_marginals`); else
    GTSAM's Marginals (Cholesky). A graph with a very wide range of uncertainty (long
    stretches without loops) makes Cholesky report an indeterminate system, and then the
    marginals come from iSAM2 with QR factorisation, which copes.
    """
    lin = graph.linearize(values)
    n = values.dim()
    try:
        # Both the Bayes tree (for its root clique) and Marginals eliminate by Cholesky.
        if n <= DENSE_MAX_DIM and n_queries * _root_dim(lin) ** 3 > n ** 3:
            dense = _dense_marginals(lin)
            if dense is not None:
                return dense
        marginals = gtsam.Marginals(lin, values)
    except RuntimeError:
        params = gtsam.ISAM2Params()
        params.setFactorization("QR")
        isam = gtsam.ISAM2(params)
        isam.update(graph, values)

        def from_isam(keys: list[int]) -> np.ndarray:
            jm = isam.jointMarginalCovariance(keys)
            return np.block([[jm.at(k1, k2) for k2 in keys] for k1 in keys])
        return from_isam

    def from_marginals(keys: list[int]) -> np.ndarray:
        jm = marginals.jointMarginalCovariance(gtsam.KeyVector(keys))
        return np.block([[jm.at(k1, k2) for k2 in keys] for k1 in keys])
    return from_marginals


def _studentized(lg: LoopGraph, values: gtsam.Values, graph: gtsam.NonlinearFactorGraph,
                 active: np.ndarray, kernel: str, width: float) -> np.ndarray:
    """Studentised squared residual of every loop (the loop left out), from the marginals.

    With ``M = A P A^T`` (whitened Jacobian ``A`` of the loop, joint marginal ``P`` of its
    two variables in the graph where the loop has weight ``w``) the prediction covariance
    without the loop is ``M0 = M (I - w M)^-1``; the residual ``e`` at the solution relates
    to the innovation by ``nu = (I + w M0) e``, and ``d2 = nu^T (I + M0)^-1 nu``.
    """
    joint = _joint_marginals(graph, values, len(lg.loops))
    est: gtsam.noiseModel.mEstimator.Huber | gtsam.noiseModel.mEstimator.Cauchy | None = None
    if kernel == "huber":
        est = gtsam.noiseModel.mEstimator.Huber.Create(width)
    elif kernel == "cauchy":
        est = gtsam.noiseModel.mEstimator.Cauchy.Create(width)
    out = np.zeros(len(lg.loops))
    for n, e in enumerate(lg.loops):
        jf = loop_factor(e).linearize(values)
        a, b = jf.jacobian()
        keys = list(jf.keys())
        p = joint(keys)
        w = 0.0
        if active[n]:
            w = 1.0 if est is None else float(est.weight(float(np.linalg.norm(b))))
        out[n] = studentized_d2(a @ p @ a.T, -b, w)
    return out


def studentized_d2(m: np.ndarray, e: np.ndarray, w: float) -> float:
    """Studentised squared residual of a loop from its posterior prediction covariance.

    Args:
        m: whitened prediction covariance ``A P A^T`` of the loop in a graph where it has
            weight ``w`` (0: not in the graph).
        e: whitened residual at that graph's solution.
        w: the loop's weight there.
    """
    eye = np.eye(len(e))
    if w > 0:
        x = eye - w * m
        evals, evecs = np.linalg.eigh(0.5 * (x + x.T))
        m0 = m @ (evecs / np.maximum(evals, 1e-6)) @ evecs.T
        nu = (eye + w * m0) @ e
    else:
        m0, nu = m, e
    return float(nu @ np.linalg.solve(eye + 0.5 * (m0 + m0.T), nu))


def _information(lg: LoopGraph, cfg: PoseGraphConfig
                 ) -> tuple[gtsam.Values, list[LoopDecision], int]:
    width = _kernel_width(lg)
    kernel = cfg.loop_kernel
    thr = np.array([e.threshold_d2 for e in lg.loops])
    active = np.ones(len(lg.loops), dtype=bool)
    values = lg.initial
    d2 = np.zeros(len(lg.loops))
    rounds = 0
    while rounds < cfg.rejection_rounds:
        rounds += 1
        graph = lg.graph_with(active, kernel, width)
        values = optimize(graph, values, cfg.max_iterations)
        d2 = _studentized(lg, values, graph, active, kernel, width)
        new_active = d2 <= thr
        log.debug("information round %d: %d -> %d loops", rounds, active.sum(),
                  new_active.sum())
        if np.array_equal(new_active, active):
            break
        active = new_active
    values = optimize(lg.graph_with(active), values, cfg.max_iterations)
    res, c2 = _residuals(lg, values)
    decisions = []
    for n, e in enumerate(lg.loops):
        nominal = float(np.linalg.norm(e.nominal_information))
        w = 1.0 / (1.0 + d2[n] / e.threshold_d2)
        tau = cfg.information_threshold or 0.5 * nominal
        decisions.append(LoopDecision(bool(active[n]),
                                      "accepted" if active[n] else "low_information",
                                      res[n], c2[n], float(d2[n]), w * nominal, tau, w))
    return values, decisions, rounds


def _gnc(lg: LoopGraph, cfg: PoseGraphConfig) -> tuple[gtsam.Values, list[LoopDecision], int]:
    graph = gtsam.NonlinearFactorGraph(lg.odometry)
    n_fixed = graph.size()
    for e in lg.loops:
        graph.add(loop_factor(e))
    initial = gtsam.Values()
    for k in graph.keyVector():
        initial.insert(k, lg.initial.atPose3(k))
    lm = gtsam.LevenbergMarquardtParams()
    lm.setMaxIterations(cfg.max_iterations)
    params = gtsam.GncLMParams(lm)
    params.setLossType(gtsam.GncLossType.TLS)
    params.setKnownInliers(list(range(n_fixed)))
    opt = gtsam.GncLMOptimizer(graph, initial, params)
    opt.setInlierCostThresholds(0.5 * _kernel_width(lg) ** 2)
    gnc_values = opt.optimize()
    weights = np.asarray(opt.getWeights())[n_fixed:]
    active = weights > 0.5
    start = gtsam.Values(lg.initial)
    start.update(gnc_values)
    values = optimize(lg.graph_with(active), start, cfg.max_iterations)
    res, c2 = _residuals(lg, values)
    decisions = [LoopDecision(bool(a), "accepted" if a else "gnc_outlier", res[n], c2[n],
                              weight=float(weights[n]))
                 for n, a in enumerate(active)]
    return values, decisions, 1


def _pcm_adjacency(lg: LoopGraph, cfg: PoseGraphConfig) -> np.ndarray:
    """(L, L) pairwise consistency of the loops with the odometry."""
    n = len(lg.loops)
    s = lg.path_length
    ia = np.array([e.index_a for e in lg.loops])
    radius = np.array([e.inlier_scale for e in lg.loops])
    if all(e.target_xyz is not None for e in lg.loops):
        # Geotag loops: the horizontal distance between two loops' keyframes (odometry) must
        # match the one between their geotags (rotation-free, so no heading is needed).
        p = lg.odom_poses[ia, :2, 3]
        g = np.stack([np.asarray(e.target_xyz)[:2] for e in lg.loops])
        d_odom = np.linalg.norm(p[:, None] - p[None], axis=2)
        d_geo = np.linalg.norm(g[:, None] - g[None], axis=2)
        tol = radius[:, None] + radius[None] + cfg.pcm_drift * np.abs(s[ia][:, None]
                                                                       - s[ia][None])
        adj = np.abs(d_odom - d_geo) <= tol
    else:
        # Loops between keyframes: the cycle loop_i, odometry a_i -> a_k, loop_k^-1,
        # odometry b_k -> b_i must close (its translation within the tolerance).
        ib = np.array([e.index_b for e in lg.loops])
        odom = lg.odom_poses
        z = np.stack([e.measurement for e in lg.loops])
        zi = se3_inverse(z)
        adj = np.zeros((n, n), dtype=bool)
        for i in range(n):
            t_a = se3_inverse(odom[ia[i]])[None] @ odom[ia]
            t_b = se3_inverse(odom[ib]) @ odom[ib[i]][None]
            cyc = zi[i][None] @ t_a @ z @ t_b
            tol = radius[i] + radius + cfg.pcm_drift * (np.abs(s[ia[i]] - s[ia])
                                                        + np.abs(s[ib[i]] - s[ib]))
            adj[i] = np.linalg.norm(cyc[:, :3, 3], axis=1) <= tol
    adj = adj & adj.T
    np.fill_diagonal(adj, True)
    return adj


def _max_clique(adj: np.ndarray, starts: int = 64) -> np.ndarray:
    """Greedy maximum clique (PCM's heuristic): grow cliques from high-degree vertices.

    Each step adds the candidate with the most neighbours among the candidates; those
    counts are kept up to date as candidates drop out, so one start costs O(n^2), not
    O(n^3) (6.6k loops of the garage graph).
    """
    n = len(adj)
    best = np.zeros(n, dtype=bool)
    deg = adj.sum(1)
    cols = adj.astype(np.int32)
    for v in np.argsort(-deg, kind="stable")[:starts]:
        if deg[v] <= best.sum():
            break
        clique = np.zeros(n, dtype=bool)
        clique[v] = True
        cand = adj[v].copy()
        cand[v] = False
        within = cols[:, cand].sum(1)  # neighbours among the candidates, per vertex
        while cand.any():
            idx = np.flatnonzero(cand)
            u = idx[int(np.argmax(within[idx]))]
            clique[u] = True
            keep = cand & adj[u]
            keep[u] = False
            within -= cols[:, cand & ~keep].sum(1)
            cand = keep
        if clique.sum() > best.sum():
            best = clique
    return best


def _pcm(lg: LoopGraph, cfg: PoseGraphConfig) -> tuple[gtsam.Values, list[LoopDecision], int]:
    active = _max_clique(_pcm_adjacency(lg, cfg))
    values = optimize(lg.graph_with(active), lg.initial, cfg.max_iterations)
    res, c2 = _residuals(lg, values)
    decisions = [LoopDecision(bool(a), "accepted" if a else "pcm_inconsistent", res[n], c2[n],
                              weight=float(a)) for n, a in enumerate(active)]
    return values, decisions, 1


def solve(lg: LoopGraph, cfg: PoseGraphConfig,
          method: Literal["information", "gnc", "pcm", "none"] | str | None = None
          ) -> SolveResult:
    """Optimise the graph with one rejection method.

    Args:
        lg: the problem.
        cfg: the ``pose_graph`` section.
        method: information, gnc, pcm or none (default ``cfg.rejection``).

    With ``adapt_odom_rot_sigma`` and ``odom_rot_sigma`` 0 (geotag graphs of an unknown map
    frame; a rotation sigma that is set is used as it is) the solve is repeated with the
    odometry rotation sigma that the accepted loops support
    (:func:`~lc2_core.posegraph.stiffness.estimate_odom_rot_sigma`) until it settles; the
    result says which sigma it used and the estimate.

    Raises:
        PoseGraphError: unknown method.
    """
    method = method or cfg.rejection
    if method not in METHODS:
        raise PoseGraphError(f"unknown rejection method {method!r} ({', '.join(METHODS)})")
    t0 = time.perf_counter()
    res = _solve_fixed(lg, cfg, method)
    if not (cfg.adapt_odom_rot_sigma and cfg.odom_rot_sigma == 0 and _adaptable(lg, cfg)):
        return dataclasses.replace(res, seconds=time.perf_counter() - t0)
    # the accepted loops say how stiff the odometry is; re-solve (rejection included: it
    # depends on the stiffness) until the estimate settles
    configured = sigma = cfg.odom_sigma
    est: StiffnessEstimate | None = None
    for _ in range(ADAPT_ROUNDS):
        # loops held across a street only say nothing of the drift along it
        acc = [e for e, d in zip(lg.loops, res.decisions, strict=True)
               if d.accepted and not d.cross_track]
        est = estimate_odom_rot_sigma(
            lg.odom_poses, np.array([e.index_a for e in acc], dtype=np.int64),
            np.array([np.asarray(e.target_xyz)[:2] for e in acc]).reshape(-1, 2),
            cfg.loop_sigma, max_rot_sigma=configured)
        if abs(est.rot_sigma - sigma) <= ADAPT_TOLERANCE * sigma:
            break
        sigma = est.rot_sigma
        sub_cfg = dataclasses.replace(cfg, odom_rot_sigma=sigma)
        res = _solve_fixed(with_odom_rot_sigma(lg, sub_cfg), sub_cfg, method)
    return dataclasses.replace(res, seconds=time.perf_counter() - t0, stiffness=est)


#: Most re-solves of ``adapt_odom_rot_sigma`` (the estimate settled after one on every
#: docs/posegraph.md row).
ADAPT_ROUNDS = 3
#: The estimate has settled when it moves by at most this fraction.
ADAPT_TOLERANCE = 0.1


def _adaptable(lg: LoopGraph, cfg: PoseGraphConfig) -> bool:
    """A geotag graph whose odometry factors :func:`with_odom_rot_sigma` can rebuild (the
    anchor prior and one between-factor per step; g2o graphs carry their own odometry
    information and are left as they are) and whose map frame is unknown: the estimate
    fits the loops by a free rigid motion, which an anchor that fixes the frame (a known
    start, where even one loop corrects the drift) does not allow."""
    return (bool(lg.loops) and not _known_frame(cfg)
            and lg.odometry.size() == len(lg.keyframe_keys)
            and all(e.target_xyz is not None and e.index_b < 0 for e in lg.loops))


def with_odom_rot_sigma(lg: LoopGraph, cfg: PoseGraphConfig) -> LoopGraph:
    """``lg`` (a geotag graph of :func:`build_geotag_graph`) with its odometry factors
    rebuilt at ``cfg``'s odometry noise; the anchor prior and everything else kept."""
    odometry = gtsam.NonlinearFactorGraph()
    odometry.add(lg.odometry.at(0))
    odometry.push_back(odometry_factors(list(lg.keyframe_keys), lg.odom_poses,
                                        odometry_noise(cfg)))
    return dataclasses.replace(lg, odometry=odometry)


def _solve_fixed(lg: LoopGraph, cfg: PoseGraphConfig, method: str) -> SolveResult:
    """:func:`solve` at the graph's own odometry noise."""
    t0 = time.perf_counter()
    gated = method != "none" and gate_applies(lg.loops, cfg)
    street = np.full(len(lg.loops), np.nan)
    if gated:
        keep, street = _gate_verdicts(lg, np.ones(len(lg.loops), dtype=bool), cfg)
        lg = _with_street_edges(lg, street)
    else:
        keep = [None] * len(lg.loops)
    kept = [e for e, r in zip(lg.loops, keep, strict=True) if r is None]
    full = np.array([r is None for r in keep]) & np.isnan(street)
    sub = lg if len(kept) == len(lg.loops) and full.all() else dataclasses.replace(
        _reanchored(lg, full, cfg), loops=kept)
    values, sub_decisions, rounds = _run_method(sub, cfg, method)
    it = iter(sub_decisions)
    decisions = [dataclasses.replace(next(it), street_yaw=float(y)) if r is None
                 else LoopDecision(False, r) for r, y in zip(keep, street, strict=True)]
    if gated:
        values, decisions, lg = _post_gate(lg, cfg, values, decisions)
    if lg.loops and not any(d.accepted for d in decisions):
        # no loop: the odometry itself (a solve the refused loops bent may not have relaxed)
        start = _reanchored(lg, np.zeros(len(lg.loops), dtype=bool), cfg)
        values = optimize(start.fixed, start.initial, cfg.max_iterations)
    return SolveResult(method, lg.poses(values), values, decisions, rounds,
                       time.perf_counter() - t0, cfg.odom_rot_sigma or cfg.odom_sigma)


def _run_method(lg: LoopGraph, cfg: PoseGraphConfig, method: str
                ) -> tuple[gtsam.Values, list[LoopDecision], int]:
    """One rejection method on every loop of ``lg``."""
    if not lg.loops:
        return optimize(lg.fixed, lg.initial, cfg.max_iterations), [], 1
    if method == "information":
        return _information(lg, cfg)
    if method == "gnc":
        return _gnc(lg, cfg)
    if method == "pcm":
        return _pcm(lg, cfg)
    values = optimize(lg.graph_with(np.ones(len(lg.loops), dtype=bool)), lg.initial,
                      cfg.max_iterations)
    res, c2 = _residuals(lg, values)
    return values, [LoopDecision(True, "accepted", res[n], c2[n], weight=1.0)
                    for n in range(len(lg.loops))], 1


#: The anchor fixes the map frame when its yaw sigma (rad) is at most this and its position
#: sigma at most ``loop_inlier_radius_m``.
KNOWN_FRAME_ROT_SIGMA = 0.1


def gate_applies(loops: list[LoopEdge], cfg: PoseGraphConfig) -> bool:
    """Whether the odometry-consistency gate judges ``loops``: geotag loops (not loops
    between keyframes) in a graph whose map frame is unknown. With an anchor that fixes the
    map frame (a known start) each loop is tested against it by the information test, and
    the gate's premise - a rigid motion the loops must agree on - does not hold."""
    return cfg.consistency_gate and not _known_frame(cfg) and bool(loops) and all(
        e.target_xyz is not None and e.index_b < 0 for e in loops)


def _known_frame(cfg: PoseGraphConfig) -> bool:
    """The anchor prior fixes the map frame (a known start)."""
    return (cfg.anchor_sigma_m <= cfg.loop_inlier_radius_m
            and cfg.anchor_rot_sigma <= KNOWN_FRAME_ROT_SIGMA)


def _gate_verdicts(lg: LoopGraph, tested: np.ndarray, cfg: PoseGraphConfig
                   ) -> tuple[list[str | None], np.ndarray]:
    """The odometry-consistency gate on the ``tested`` loops: per loop None when it passes
    (or is not tested), else the rejection reason (``odometry_inconsistent`` /
    ``odometry_ambiguous``), and per loop the heading of the street it constrains the
    position across (NaN for the others; see :func:`cross_track_edge`). Position-only loops
    without an observable fit are tested across a street once enough loops pass whole
    (``consistency_min_loops``) to fix the map frame: a rigid fit of those gives its
    heading."""
    ia = np.array([e.index_a for e in lg.loops])
    odom, path = lg.odom_poses[ia], lg.path_length[ia]
    targets = np.stack([np.asarray(e.target_xyz) for e in lg.loops])
    verdict = odometry_consistency(odom, path, targets[:, :2], tested, cfg)
    reason, street = list(verdict.reason), verdict.street_yaw
    held = np.array([why == "ambiguous" and e.kind == "point"
                     for why, e in zip(reason, lg.loops, strict=True)])
    if (cfg.consistency_cross_track and held.any()
            and int(verdict.ok.sum()) >= cfg.consistency_min_loops):
        t = align_4dof(odom[verdict.ok, :3, 3], targets[verdict.ok],
                       inlier_m=4.0 * cfg.loop_inlier_radius_m)
        frame = np.full(len(lg.loops), yaw_of(t))
        line = odometry_consistency(odom, path, targets[:, :2], tested, cfg, judge=held,
                                    frame_yaw=frame)
        reason = [line.reason[n] if held[n] else why for n, why in enumerate(reason)]
        street = np.where(held, line.street_yaw, np.nan)
    reasons = [None if ok or not t or why == CROSS_TRACK else f"odometry_{why}"
               for ok, t, why in zip(verdict.ok, tested, reason, strict=True)]
    return reasons, street


def _with_street_edges(lg: LoopGraph, street: np.ndarray) -> LoopGraph:
    """``lg`` with the loops of a finite ``street`` heading as cross-track edges."""
    if np.isnan(street).all():
        return lg
    loops = [e if math.isnan(y) else cross_track_edge(e, float(y)) or e
             for e, y in zip(lg.loops, street, strict=True)]
    return dataclasses.replace(lg, loops=loops)


def _reanchored(lg: LoopGraph, mask: np.ndarray, cfg: PoseGraphConfig) -> LoopGraph:
    """``lg`` started from a 4-DoF fit of the ``mask`` loops only (initial keyframe values
    and the anchor prior's mean).

    The graph's own start comes from a fit of every loop; once false ones are refused it
    can be far off, and the anchor prior left there bends the chain near the first keyframe
    (a 90 % false stream: 29 m ATE) or leaves Levenberg-Marquardt in a folded minimum."""
    idx = np.flatnonzero(mask)
    t = align_4dof(lg.odom_poses[[lg.loops[i].index_a for i in idx], :3, 3],
                   np.array([lg.loops[i].target_xyz for i in idx]).reshape(-1, 3),
                   inlier_m=4.0 * cfg.loop_inlier_radius_m)
    poses = t @ lg.odom_poses
    values = gtsam.Values(lg.initial)
    for k, pose in zip(lg.keyframe_keys, poses, strict=True):
        values.update(k, gtsam.Pose3(pose))
    odometry = gtsam.NonlinearFactorGraph(lg.odometry)
    odometry.replace(0, gtsam.PriorFactorPose3(lg.keyframe_keys[0], gtsam.Pose3(poses[0]),
                                               anchor_noise(cfg)))
    return dataclasses.replace(lg, odometry=odometry, initial=values)


def _post_gate(lg: LoopGraph, cfg: PoseGraphConfig, values: gtsam.Values,
               decisions: list[LoopDecision]
               ) -> tuple[gtsam.Values, list[LoopDecision], LoopGraph]:
    """The gate on the set the method accepted: refuse the loops it fails and hold to their
    street the ones it passes across a street only (dropping some can leave others without
    support, so repeat until the set is stable), re-solve, and give every decision its
    residual at the final solution. Returns the graph with the edges the decisions hold."""
    changed = False
    for _ in range(len(lg.loops)):
        accepted = np.array([d.accepted for d in decisions], dtype=bool)
        reasons, street = _gate_verdicts(lg, accepted, cfg)
        # a loop that passed whole and now passes across only is held across only (one that
        # passed across only is not made whole again: the loops fixing its frame may change)
        narrowed = accepted & ~np.isnan(street) & np.array([not d.cross_track
                                                             for d in decisions])
        if all(r is None for r in reasons) and not narrowed.any():
            break
        changed = True
        keep_street = np.array([d.street_yaw for d in decisions])
        keep_street[narrowed] = street[narrowed]
        lg = _with_street_edges(lg, np.where(narrowed, street, np.nan))
        decisions = [d if r is None else dataclasses.replace(d, accepted=False, reason=r)
                     for d, r in zip(decisions, reasons, strict=True)]
        decisions = [dataclasses.replace(d, street_yaw=float(y))
                     for d, y in zip(decisions, keep_street, strict=True)]
    if changed:
        accepted = np.array([d.accepted for d in decisions], dtype=bool)
        start = _reanchored(lg, accepted & np.array([not d.cross_track for d in decisions]),
                            cfg)
        values = optimize(start.graph_with(accepted), start.initial, cfg.max_iterations)
        res, c2 = _residuals(lg, values)
        decisions = [dataclasses.replace(d, residual=float(res[n]), chi2=float(c2[n]))
                     for n, d in enumerate(decisions)]
    return values, decisions, lg
