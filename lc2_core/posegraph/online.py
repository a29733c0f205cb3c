"""The online pose graph: iSAM2 per keyframe, loops tested as they arrive.

:class:`OnlinePoseGraph` is what the pose-graph node runs. Per keyframe it adds one variable
and one odometry factor to an iSAM2 instance (bounded cost). Loop candidates go through the
rank and descriptor gates, then:

* before the graph has any accepted loop, they are held until ``online_min_loops`` have
  arrived and their keyframes span ``online_min_span_m`` of odometry (loops a few metres
  apart cannot fix the heading) - or, in an area smaller than that, until
  :data:`SPAN_WAIVER` times ``online_min_loops`` are held; then a *bootstrap* runs the batch solver
  (:func:`~lc2_core.posegraph.graph.solve` with ``pose_graph.rejection``) over everything
  so far and restarts iSAM2 from its result with the accepted loops (a single loop cannot
  be told true or false, a few can);
  with ``rejection: none`` every loop is accepted, otherwise the tests below are the
  information test's, whatever method the bootstrap used;
* afterwards each new loop is tested on arrival against the current estimate: the
  studentised squared residual ``d2`` of its innovation, with the keyframe's marginal
  covariance from iSAM2, against the same threshold as the batch information test; a loop
  that passes is added to iSAM2.
* every ``online_check_every`` keyframes up to ``online_max_checks`` accepted loops
  (round robin) are re-tested with the loop left out; a loop that fails is removed from
  iSAM2 (its factor index), so a loop that slipped in is undone once evidence against it
  accumulates, and a rejected one whose ``d2`` is now below half the threshold is
  re-admitted (the hysteresis keeps loops near the threshold from flapping);
* when ``2 * online_min_loops`` loops in a row are rejected on arrival, the graph itself is
  suspect (a bootstrap misled by false loops): everything is re-solved in batch as in the
  bootstrap.

Batch solves - the bootstrap, those re-solves and the one that re-estimates the odometry
stiffness each time the accepted loops have doubled - cost the whole graph, and a scheduled
re-check tens of ms. With :attr:`OnlinePoseGraph.defer_solves`
(:class:`~lc2_core.pipeline.PoseGraphStage` sets it) they are *deferred*: the loop or
keyframe that calls for one returns at once (its loops decided incrementally, or still
held), :meth:`OnlinePoseGraph.resolve` runs the work, and every other change of the graph
(a keyframe, an initial pose, a check, a save ...) runs due work first; loops added
meanwhile wait with it, held or tested on arrival, and a solve decides them again.
:meth:`~lc2_core.pipeline.PoseGraphStage.resolve` says when its callers run it.

An *initial pose* (:meth:`OnlinePoseGraph.set_pose_prior`, ``/initialpose`` in the node) is
a prior factor on one keyframe (pose and covariance; ``mode: planar`` uses x, y and yaw).
While no accepted loop holds the graph it fixes the map frame: the estimate moves rigidly so
that the keyframe sits on the prior. A tight one (position sigma <=
``initial_pose_max_sigma_m``, yaw sigma <= ``initial_pose_max_yaw_sigma``) localizes the
graph by itself (state ``localized``; new loops are tested against it on arrival); a looser
one only seeds the bootstrap. Once loops hold the graph, an initial pose is tested like a
loop (its squared Mahalanobis distance to the estimate against the chi-square threshold of
``loop_chi2_probability``) and refused when it disagrees; a bootstrap or batch re-solve
re-tests it the same way. :meth:`OnlinePoseGraph.relocalize` forgets it and re-decides every
loop (:meth:`lc2_core.pipeline.PoseGraphStage.reset` starts a new, empty graph).

Long drives: once bootstrapped, when more than ``full_resolution_keyframes`` (plus a
quarter) keyframes are in iSAM2, the oldest are *merged*: their factors are eliminated onto
the first kept keyframe (the linear marginal at the current estimate) as a Gaussian prior,
their poses are frozen as they are, and iSAM2 is rebuilt from the kept ones - so the cost
per keyframe and iSAM2's memory stay bounded. Merged keyframes' loops keep their verdicts
(a new loop on one is refused as ``merged``); the odometry-consistency gate, which needs
only the odometry and the geotags, still sees all of them. Once merged, a scheduled re-check
runs the gate on at most :data:`_GATE_RUNS` loops whose window changed (the others are cached,
and warmed one per keyframe in between). Smaller graphs are not affected.

Outputs: corrected keyframe poses, the ``map -> odom`` correction, and the 6 x 6 pose
covariance of the latest keyframe (GTSAM tangent order: rotation, then translation, in the
body frame).

State is saved to one ``.npz`` of plain arrays plus a JSON string (atomic, loaded with
``allow_pickle=False``): keyframe stamps, odometry, the current estimate, the anchor and
every loop with its status, so a restarted node resumes with its accepted loops; an initial
pose in the graph is saved in the JSON (``pose_prior``; files without it load as before), and
so is a merge (``merged``: how many keyframes and their boundary prior). A reload reports the
saved estimate until its next update (the rebuilt iSAM2's first step would move it by mm).
"""

from __future__ import annotations

import bisect
import contextlib
import dataclasses
import json
import logging
import math
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from enum import IntEnum, StrEnum
from pathlib import Path
from typing import Any

import gtsam
import numpy as np

from lc2_core.config import PoseGraphConfig
from lc2_core.geometry import path_length, se3_inverse, yaw_of
from lc2_core.io import atomic_open
from lc2_core.posegraph.candidates import LoopCandidate
from lc2_core.posegraph.consistency import CROSS_TRACK, odometry_consistency
from lc2_core.posegraph.errors import (
    GraphStateError,
    LoopLimitError,
    PoseGraphError,
    UnknownKeyframeError,
)
from lc2_core.posegraph.graph import (
    GeotagLoop,
    LoopDecision,
    LoopEdge,
    anchor_noise,
    build_geotag_graph,
    chi2_threshold,
    cross_track_edge,
    gate_applies,
    gate_candidates,
    geotag_key,
    keyframe_key,
    loop_factor,
    odometry_factors,
    odometry_noise,
    solve,
    studentized_d2,
)
from lc2_core.posegraph.state_file import (
    SCHEDULE_FIELDS,
    check_state,
    read_state,
    saved_config,
    saved_merge,
    saved_schedule,
)
from lc2_core.posegraph.stiffness import MIN_LOOPS

__all__ = ["SPAN_WAIVER", "STATE_FORMAT", "LocalizationState", "LoopCounts", "LoopRecord",
           "LoopStatus", "OnlinePoseGraph", "PriorDecision", "count_loops",
           "gtsam_pose_covariance", "initial_pose_axes"]

log = logging.getLogger(__name__)

#: Held loops, in multiples of ``online_min_loops``, that bootstrap whatever their span
#: (a robot that stays in an area smaller than ``online_min_span_m``).
SPAN_WAIVER = 4

STATE_FORMAT = "lc2-pose-graph"
_STATE_VERSION = 1
#: A rejected loop is re-admitted only well inside the threshold (hysteresis: no flapping).
_READMIT = 0.5
#: Once keyframes are merged: most consistency-gate runs (loops whose window changed since
#: their last verdict, ~5-15 ms each on 2 vCPUs) per scheduled re-check.
_GATE_RUNS = 2


class LoopStatus(IntEnum):
    """Where a loop record stands; the integers are the ``loop_status`` of a saved state
    (``graph.npz``), so files written before the enum load unchanged."""

    PENDING = 0  #: held back: the graph has not decided yet (before the bootstrap)
    ACCEPTED = 1  #: its factor is in the graph
    REJECTED = 2  #: refused (a gate or the information test); may be re-tested


#: Saved status integers -> LoopStatus (check_state admits only these).
_STATUS = {int(s): s for s in LoopStatus}


@dataclass(frozen=True)
class LoopCounts:
    """How many loop records stand at each :class:`LoopStatus` (:func:`count_loops`)."""

    accepted: int
    rejected: int
    pending: int


def count_loops(records: Iterable[LoopRecord]) -> LoopCounts:
    """Count loop records by status (what ``lc2 offline``, the live-run report and the
    pose-graph node report)."""
    n = Counter(r.status for r in records)
    return LoopCounts(accepted=n[LoopStatus.ACCEPTED], rejected=n[LoopStatus.REJECTED],
                      pending=n[LoopStatus.PENDING])


class LocalizationState(StrEnum):
    """How far the robot is localized in the map (see :attr:`OnlinePoseGraph.state`)."""

    NOT_LOCALIZED = "not_localized"  #: no loop candidate has reached the graph
    LOCALIZING = "localizing"  #: candidates arrive, none accepted yet (the map is unknown)
    LOCALIZED = "localized"  #: accepted loops hold the graph, and new loops agree with it
    LOST = "lost"  #: localized before, but the latest loops all disagree with the solution


#: The axes of a ROS pose covariance, in its order.
_ROS_AXES = ("x", "y", "z", "roll", "pitch", "yaw")


@dataclass(frozen=True)
class PriorDecision:
    """What :meth:`OnlinePoseGraph.set_pose_prior` did with an initial pose.

    Attributes:
        accepted: whether it is now a factor of the graph.
        reason: ``localized`` (a tight prior fixed the map frame), ``seed`` (a loose one
            moved the map frame; the loops still decide), ``consistent`` (agrees with the
            loops' solution, added), ``inconsistent`` (disagrees with it, refused).
        keyframe: the keyframe it applies to.
        d2: its squared Mahalanobis distance to the estimate (NaN when not tested).
        threshold: the chi-square threshold it was tested against (NaN when not tested).
    """

    accepted: bool
    reason: str
    keyframe: int
    d2: float = math.nan
    threshold: float = math.nan


@dataclass
class _PosePrior:
    """An initial pose in the graph on ``keyframe``: its mean, its ROS-order covariance with
    the axes not given filled in loosely, and the axes it gives."""

    keyframe: int
    pose: np.ndarray  # (4, 4) T_map_base of the keyframe
    cov_ros: np.ndarray  # (6, 6) x, y, z, roll, pitch, yaw about the map's axes
    given: np.ndarray  # (6,) bool: the axes it gives (the others hold the estimate loosely)
    tight: bool  # localizes the graph by itself
    at_loop: int  # len(loops) when it came: later loops judge the state it gave
    factor_index: int = -1

    def factor(self) -> gtsam.PriorFactorPose3:
        cov = gtsam_pose_covariance(self.cov_ros, self.pose)
        return gtsam.PriorFactorPose3(keyframe_key(self.keyframe), gtsam.Pose3(self.pose),
                                      gtsam.noiseModel.Gaussian.Covariance(cov))


def _ros_jacobian(pose: np.ndarray) -> np.ndarray:
    """``M`` with ``ros = M @ tangent``: a GTSAM Pose3 tangent vector (rotation then
    translation, body frame) at ``pose`` as x, y, z, roll, pitch, yaw about the parent's
    axes (orthogonal: both blocks rotated by the pose's rotation, then reordered)."""
    rot = np.asarray(pose, dtype=np.float64)[:3, :3]
    m = np.zeros((6, 6))
    m[:3, 3:] = rot
    m[3:, :3] = rot
    return m


def gtsam_pose_covariance(cov_ros: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """A ROS pose covariance (x, y, z, roll, pitch, yaw about the parent frame's axes) ->
    the GTSAM Pose3 tangent covariance (rotation then translation, body frame) at ``pose``:
    the inverse of :func:`lc2_core.pipeline.ros_pose_covariance`."""
    m = _ros_jacobian(pose)
    out = m.T @ np.asarray(cov_ros, dtype=np.float64) @ m
    return 0.5 * (out + out.T)


def initial_pose_axes(pose: np.ndarray, cov_ros: np.ndarray, cfg: PoseGraphConfig
                      ) -> np.ndarray:
    """The axes (ROS order x, y, z, roll, pitch, yaw) an initial pose gives, once it is
    checked (see :meth:`OnlinePoseGraph.set_pose_prior`).

    Raises:
        PoseGraphError: a non-finite pose or covariance, none of the solved axes given, or a
            covariance not positive definite on the given axes.
    """
    pose = np.asarray(pose, dtype=np.float64)
    cov = np.asarray(cov_ros, dtype=np.float64)
    if pose.shape != (4, 4) or cov.shape != (6, 6) or not (
            np.all(np.isfinite(pose)) and np.all(np.isfinite(cov))):
        raise PoseGraphError("initial pose: a finite 4 x 4 pose and 6 x 6 covariance are needed")
    given = np.diag(cov) > 0
    if cfg.mode == "planar":
        given &= np.array([True, True, False, False, False, True])
    if not given.any():
        raise PoseGraphError("initial pose: its covariance gives none of the axes the graph "
                             f"solves ({cfg.mode} mode)")
    sub = cov[np.ix_(given, given)]
    if np.any(np.linalg.eigvalsh(0.5 * (sub + sub.T)) <= 0):
        names = ", ".join(a for a, g in zip(_ROS_AXES, given, strict=True) if g)
        raise PoseGraphError(f"initial pose: covariance not positive definite on {names}")
    return given


def _retestable(reason: str) -> bool:
    """A rejected loop whose verdict may change as the graph grows (not a pre-graph gate)."""
    return reason == "low_information" or reason.startswith("odometry_")


@dataclass
class LoopRecord:
    """A loop candidate the online graph has seen.

    Attributes:
        candidate: the candidate as received.
        keyframe: its keyframe index.
        status: pending, accepted (in the graph) or rejected.
        decision: the last verdict (reason and numbers).
        factor_index: iSAM2 index of its factor while accepted, else -1.
    """

    candidate: LoopCandidate
    keyframe: int
    status: LoopStatus
    decision: LoopDecision
    factor_index: int = -1


class OnlinePoseGraph:
    """Incremental lc2 pose graph (iSAM2) with online loop rejection.

    Args:
        cfg: the ``pose_graph`` section.
        stamp_tolerance_s: a loop belongs to the keyframe within this time of its stamp.
    """

    def __init__(self, cfg: PoseGraphConfig, stamp_tolerance_s: float = 0.05) -> None:
        self.cfg = cfg
        self.stamp_tolerance_s = stamp_tolerance_s
        self._stamps: list[float] = []
        self._odom: list[np.ndarray] = []
        self._path: list[float] = []  # odometry path length at each keyframe
        self._loops: list[LoopRecord] = []
        self._per_keyframe: dict[int, int] = {}  # loop candidates per keyframe (flood bound)
        self._geotags: set[int] = set()
        self._anchor = np.eye(4)
        self._bootstrapped = False
        self._recheck_cursor = 0
        self._edges: dict[int, tuple[float, LoopEdge]] = {}  # per record: street, edge
        self._reject_streak = 0
        self._prior: _PosePrior | None = None
        # the odometry factors' rotation sigma: the configured one until a batch solve
        # chooses it from the loops (pose_graph.adapt_odom_rot_sigma), then that one
        self._set_rot_sigma(cfg.odom_rot_sigma or cfg.odom_sigma)
        # accepted loops at the last batch solve, and accepted one by one since: the
        # rotation sigma is estimated again each time they have doubled
        self._solved_with, self._accepted_since = 0, 0
        #: batch solves wait for :meth:`resolve` (or the next change) instead of running in
        #: the call that asks for them (see the module)
        self.defer_solves = False
        self._due: str | None = None  # a due batch solve: why, for the log ('' says nothing)
        self._check_due = False  # a scheduled re-check is due (after the solve, if both)
        # merged keyframes (see the module): [0, _base) left iSAM2, their poses frozen
        self._base = 0
        self._base_prior: tuple[np.ndarray, np.ndarray] | None = None  # mean, tangent cov
        self._frozen: list[np.ndarray] = []  # (k, 4, 4) chunks of the merged poses
        self._loop_lo = 0  # self._loops[:_loop_lo] all lie on merged keyframes
        self._pend_lo = 0  # self._loops[:_pend_lo] are none of them pending
        self._shown: np.ndarray | None = None  # a loaded estimate, until the next update
        self._reset_index()
        self._estimate: gtsam.Values | None = None
        self._isam = self._new_isam()

    # ------------------------------------------------------------------ basics

    def _new_isam(self) -> gtsam.ISAM2:
        params = gtsam.ISAM2Params()
        params.relinearizeSkip = self.cfg.isam_relinearize_skip
        params.setRelinearizeThreshold(self.cfg.isam_relinearize_threshold)
        params.enablePartialRelinearizationCheck = True
        params.setFactorization("QR")
        return gtsam.ISAM2(params)

    def __len__(self) -> int:
        return len(self._stamps)

    @property
    def bootstrapped(self) -> bool:
        """True once the graph holds accepted loops (or was resumed with them)."""
        return self._bootstrapped

    @property
    def state(self) -> LocalizationState:
        """The localization state: ``not_localized`` before any loop candidate passes the
        pre-graph gates, ``localizing`` until a loop is accepted, then ``localized`` - or
        ``lost`` once the ``pose_graph.lost_after_loops`` latest judged loops (after the last
        accepted one) all disagree with the solution; an accepted loop recovers it. A tight
        initial pose (:meth:`set_pose_prior`) counts as an accepted loop at its arrival."""
        prior = self._prior if self._prior is not None and self._prior.tight else None
        judged = 0
        for i in range(len(self._loops) - 1, -1, -1):
            rec = self._loops[i]
            if prior is not None and i < prior.at_loop:
                break
            if rec.status == LoopStatus.ACCEPTED:
                return (LocalizationState.LOST if judged >= self.cfg.lost_after_loops
                        else LocalizationState.LOCALIZED)
            if rec.status == LoopStatus.REJECTED and _retestable(rec.decision.reason):
                judged += 1
        if prior is not None:
            return (LocalizationState.LOST if judged >= self.cfg.lost_after_loops
                    else LocalizationState.LOCALIZED)
        if any(r.status != LoopStatus.REJECTED or _retestable(r.decision.reason)
               for r in self._loops):
            return LocalizationState.LOCALIZING
        return LocalizationState.NOT_LOCALIZED

    @property
    def loops(self) -> list[LoopRecord]:
        """Every loop seen, in arrival order."""
        return list(self._loops)

    def _values(self) -> gtsam.Values:
        if self._estimate is None:
            self._estimate = self._isam.calculateEstimate()
        return self._estimate

    def _update(self, factors: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                remove: list[int] | None = None) -> list[int]:
        result = self._isam.update(factors, values, remove or [])
        self._estimate = None
        self._shown = None
        return list(result.getNewFactorsIndices())

    # ------------------------------------------------------------------ keyframes

    @property
    def resolve_due(self) -> bool:
        """Whether deferred work (a batch solve, a scheduled re-check) waits for
        :meth:`resolve` (see the module)."""
        return self._due is not None or self._check_due

    def resolve(self) -> bool:
        """Run the deferred work, in the order it would have run at once: the batch solve,
        then the re-check; returns whether anything ran."""
        if not self.resolve_due:
            return False
        if self._due is not None:
            why, self._due = self._due, None
            if why:
                log.info("online: %s", why)
            self._bootstrap()
        if self._check_due:
            self._check_due = False
            self._recheck()
        return True

    @contextlib.contextmanager
    def _solving_now(self) -> Iterator[None]:
        """Batch solves asked for inside run at once (an operator's localization request
        waits for its outcome), whatever :attr:`defer_solves` says."""
        defer, self.defer_solves = self.defer_solves, False
        try:
            yield
        finally:
            self.defer_solves = defer

    def _schedule(self, why: str = "") -> None:
        """A batch solve is needed: now, or with :attr:`defer_solves` at :meth:`resolve`."""
        self._due = why
        if not self.defer_solves:
            self.resolve()

    def add_keyframe(self, stamp: float, odom_pose: np.ndarray) -> int:
        """Add a keyframe (``T_odom_base`` at ``stamp``); returns its index.

        Raises:
            PoseGraphError: a non-finite pose or a stamp not after the previous keyframe.
        """
        self.resolve()
        pose = np.asarray(odom_pose, dtype=np.float64)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise PoseGraphError("keyframe pose must be a finite 4 x 4 matrix")
        if self._stamps and stamp <= self._stamps[-1]:
            raise PoseGraphError(f"keyframe stamp {stamp:.6f} is not after the previous "
                                 f"{self._stamps[-1]:.6f}")
        k = len(self._stamps)
        factors = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        if k == 0:
            self._anchor = pose.copy()
            factors.add(self._anchor_factor())
            values.insert(keyframe_key(0), gtsam.Pose3(pose))
        else:
            rel = se3_inverse(self._odom[-1]) @ pose
            prev = self._isam.calculateEstimatePose3(keyframe_key(k - 1)).matrix()
            factors.add(gtsam.BetweenFactorPose3(
                keyframe_key(k - 1), keyframe_key(k), gtsam.Pose3(rel),
                self._odom_noise))
            values.insert(keyframe_key(k), gtsam.Pose3(prev @ rel))
        self._stamps.append(float(stamp))
        # as LoopGraph.path_length, so the online gate judges the windows the batch one does
        self._path.append(self._path[-1] + float(np.linalg.norm(pose[:3, 3]
                                                                - self._odom[-1][:3, 3]))
                          if self._odom else 0.0)
        self._odom.append(pose)
        self._update(factors, values)
        if k > 0 and k % self.cfg.online_check_every == 0:
            self._process(recheck=True)
        elif self._base > 0:
            self._warm_gate()
        if not self.resolve_due:  # (else after the due work: the next keyframe runs both)
            self._maybe_merge()
        return k

    def truncate(self, n: int) -> None:
        """Keep the first ``n`` (>= 1) keyframes and their loops: the odometry clock was
        re-anchored before the others (:class:`lc2_core.pipeline.PoseGraphStage`)."""
        self.resolve()
        estimate = self.poses()[:n]
        if n <= self._base:  # back before the merged part: the whole graph again
            self._base, self._base_prior, self._frozen = 0, None, []
        estimate = estimate[self._base:]
        self._stamps, self._odom, self._path = self._stamps[:n], self._odom[:n], self._path[:n]
        if self._prior is not None:
            if self._prior.keyframe >= n:
                self._prior = None
            else:
                self._prior.at_loop = sum(r.keyframe < n
                                          for r in self._loops[:self._prior.at_loop])
        self._loops = [r for r in self._loops if r.keyframe < n]
        self._loop_lo, self._pend_lo = 0, 0
        self._advance_loop_lo()
        self._per_keyframe = {k: c for k, c in self._per_keyframe.items() if k < n}
        self._edges, self._recheck_cursor, self._reject_streak = {}, 0, 0
        self._reset_index()
        self._restart(estimate)

    def _reset_index(self) -> None:
        """Forget the loop index of :meth:`_index_loops` (rebuilt on the next use)."""
        self._gated: list[LoopRecord] = []  # loops past the pre-graph gates, arrival order
        self._indexed = 0  # self._loops[:n] are indexed
        self._window_path: list[float] = []  # sorted path length of the _gated loops
        self._window_at: list[int] = []  # their positions in _gated, in that order
        # the consistency gate's verdict per loop (id) with the window it was judged on and
        # whether a frame was known: the same key gives the same verdict, so it is reused
        self._gate_cache: dict[int, tuple[tuple[tuple[int, ...], bool], str | None,
                                          float]] = {}

    def _anchor_factor(self) -> gtsam.PriorFactorPose3:
        """The weak anchor on keyframe 0, or once keyframes are merged, the prior on the
        first keyframe left in iSAM2 (the merged part's marginal)."""
        if self._base_prior is not None:
            mean, cov = self._base_prior
            return gtsam.PriorFactorPose3(keyframe_key(self._base), gtsam.Pose3(mean),
                                          gtsam.noiseModel.Gaussian.Covariance(cov))
        return gtsam.PriorFactorPose3(keyframe_key(0), gtsam.Pose3(self._anchor),
                                      anchor_noise(self.cfg))

    def _window_loops(self) -> list[LoopRecord]:
        """The loops on keyframes still in iSAM2 (every loop while none is merged)."""
        if self._base == 0:
            return self._loops if self._loop_lo == 0 else self._loops[self._loop_lo:]
        return [r for r in self._loops[self._loop_lo:] if r.keyframe >= self._base]

    def _advance_loop_lo(self) -> None:
        while (self._loop_lo < len(self._loops)
               and self._loops[self._loop_lo].keyframe < self._base):
            self._loop_lo += 1

    # ------------------------------------------------------------------ merging

    @property
    def merged_keyframes(self) -> int:
        """How many of the oldest keyframes have been merged out of iSAM2 (their poses
        frozen; see ``pose_graph.full_resolution_keyframes``)."""
        return self._base

    def _maybe_merge(self) -> None:
        """Merge the oldest keyframes once more than ``full_resolution_keyframes`` (plus a
        quarter, so the rebuild is paid once per that many keyframes) are in iSAM2."""
        w = self.cfg.full_resolution_keyframes
        n = len(self._stamps)
        if w == 0 or not self._bootstrapped or n - self._base < w + max(1, w // 4):
            return
        self._merge(n - w)

    def _merge(self, nb: int) -> None:
        """Move keyframes ``[_base, nb)`` out of iSAM2: their poses are frozen at the
        current estimate, and their factors (the prior on ``_base``, odometry, accepted
        loops, an initial pose) are eliminated onto keyframe ``nb`` - the linear marginal
        at the current estimate (as ``ISAM2.marginalizeLeaves`` would) - which becomes a
        Gaussian prior on it; iSAM2 is rebuilt from ``nb`` on."""
        b = self._base
        values = self._values()
        seg = gtsam.NonlinearFactorGraph()
        seg_values = gtsam.Values()
        seg.add(self._anchor_factor())
        keys = [keyframe_key(k) for k in range(b, nb + 1)]
        for key in keys:
            seg_values.insert(key, values.atPose3(key))
        seg.push_back(odometry_factors(keys, np.stack(self._odom[b:nb + 1]), self._odom_noise))
        geotags: list[int] = []
        for rec in self._window_loops():
            if rec.keyframe >= nb or rec.status != LoopStatus.ACCEPTED:
                continue
            edge = self._edge(rec)
            if not seg_values.exists(edge.key_b):
                # a geotag also seen from the window keeps its own prior there too: the
                # double-counted geotag prior (geotag_sigma) is negligible next to the loop
                geotags.append(edge.key_b)
                seg.add(self._geotag_factor(rec, edge)[0])
                seg_values.insert(edge.key_b, values.atPoint3(edge.key_b) if edge.kind == "point"
                                  else values.atPose3(edge.key_b))
            seg.add(loop_factor(edge))
        if self._prior is not None and b <= self._prior.keyframe < nb:
            if self._prior.factor_index >= 0:
                seg.add(self._prior.factor())
            self._prior.factor_index = -1
        order = gtsam.Ordering()
        for key in geotags:
            order.push_back(key)
        for k in range(b, nb):
            order.push_back(keyframe_key(k))
        _, rest = seg.linearize(seg_values).eliminatePartialMultifrontal(order)
        a, r = rest.jacobian()
        info = a.T @ a
        cov = np.linalg.inv(info)
        delta = np.linalg.lstsq(a, r, rcond=None)[0]
        mean = values.atPose3(keyframe_key(nb)).retract(delta).matrix()
        poses = self.poses()
        frozen, window = poses[b:nb], poses[nb:]
        for rec in self._window_loops():
            if rec.keyframe < nb:
                rec.factor_index = -1
                self._gate_cache.pop(id(rec), None)  # never judged again
        self._frozen.append(frozen)
        self._base, self._base_prior = nb, (mean, 0.5 * (cov + cov.T))
        self._advance_loop_lo()
        self._restart(window)
        log.info("merged keyframes %d..%d out of iSAM2 (%d left)", b, nb - 1,
                 len(self._stamps) - nb)

    # ------------------------------------------------------------------ loops

    def keyframe_of(self, stamp: float) -> int:
        """Index of the keyframe at ``stamp``.

        Raises:
            UnknownKeyframeError: no keyframe within the stamp tolerance.
        """
        if not self._stamps:
            raise UnknownKeyframeError(f"loop at t={stamp:.6f}: the graph has no keyframes",
                                       stamp)
        stamps = self._stamps
        j = bisect.bisect_left(stamps, stamp)
        # the nearest stamp; on a tie the earlier keyframe (as argmin)
        i = j if j == 0 or (j < len(stamps) and stamps[j] - stamp < stamp - stamps[j - 1]) \
            else j - 1
        if abs(stamps[i] - stamp) > self.stamp_tolerance_s:
            raise UnknownKeyframeError(
                f"no keyframe within {self.stamp_tolerance_s} s of loop stamp {stamp:.6f} "
                f"(nearest {stamps[i]:.6f})", stamp)
        return i

    def add_loop(self, candidate: LoopCandidate) -> LoopRecord:
        """Take one loop candidate; it is gated, held or tested at once (see the module).

        Returns:
            Its record (status and decision as of now).

        Raises:
            UnknownKeyframeError: its stamp matches no keyframe (nothing is changed).
            LoopLimitError: its keyframe already holds ``max_loops_per_keyframe`` loops
                (a flood; nothing is changed).
        """
        k = self.keyframe_of(candidate.query_stamp)
        if self._per_keyframe.get(k, 0) >= self.cfg.max_loops_per_keyframe:
            raise LoopLimitError("loops_per_keyframe", f"keyframe {k} already has "
                                 f"{self.cfg.max_loops_per_keyframe} loop candidates "
                                 "(pose_graph.max_loops_per_keyframe); dropped")
        self._per_keyframe[k] = self._per_keyframe.get(k, 0) + 1
        reason = gate_candidates([candidate], self.cfg)[0]
        if reason is None and k < self._base:
            reason = "merged"  # its keyframe left iSAM2 (full_resolution_keyframes)
        if reason is not None:
            rec = LoopRecord(candidate, k, LoopStatus.REJECTED, LoopDecision(False, reason))
            self._loops.append(rec)
            return rec
        rec = LoopRecord(candidate, k, LoopStatus.PENDING, LoopDecision(False, "pending"))
        self._loops.append(rec)
        self._process()
        return rec

    def _edge(self, rec: LoopRecord, street: float | None = None) -> LoopEdge:
        """The loop's edge: across the street of map heading ``street`` only when that is
        finite (default: the street of its decision). Built once per record, configuration
        and street."""
        street = rec.decision.street_yaw if street is None else street
        cached = self._edges.get(id(rec))
        if cached is None or not (cached[0] == street or (math.isnan(cached[0])
                                                          and math.isnan(street))):
            cached = (street, self._make_edge(rec, street))
            self._edges[id(rec)] = cached
        return cached[1]

    def _make_edge(self, rec: LoopRecord, street: float) -> LoopEdge:
        c = rec.candidate
        lg = build_geotag_graph(np.eye(4)[None], [GeotagLoop(0, c.db_index, c.xyz, c.yaw)],
                                self.cfg, initial_map_odom=np.eye(4))
        e = dataclasses.replace(lg.loops[0], key_a=keyframe_key(rec.keyframe),
                                index_a=rec.keyframe)
        return e if math.isnan(street) else cross_track_edge(e, street) or e

    def _geotag_prior(self, rec: LoopRecord, edge: LoopEdge
                      ) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
        factors = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        c = rec.candidate
        if c.db_index in self._geotags:
            return factors, values
        self._geotags.add(c.db_index)
        factor, at = self._geotag_factor(rec, edge)
        factors.add(factor)
        values.insert(geotag_key(c.db_index), at)
        return factors, values

    def _geotag_factor(self, rec: LoopRecord, edge: LoopEdge
                       ) -> tuple[gtsam.NonlinearFactor, np.ndarray | gtsam.Pose3]:
        """The prior tying the loop's geotag variable to its geotag (a point, or a pose
        with the geotag's heading), and the geotag as that variable's value."""
        c = rec.candidate
        g = geotag_key(c.db_index)
        if edge.kind == "point":
            return (gtsam.PriorFactorPoint3(
                g, c.xyz, gtsam.noiseModel.Isotropic.Sigma(3, self.cfg.geotag_sigma)), c.xyz)
        prior = gtsam.Pose3(gtsam.Rot3.Yaw(c.yaw), c.xyz)
        sig = np.array([self.cfg.loop_rot_sigma] * 3 + [self.cfg.geotag_sigma] * 3)
        return gtsam.PriorFactorPose3(g, prior, gtsam.noiseModel.Diagonal.Sigmas(sig)), prior

    def _d2(self, rec: LoopRecord, edge: LoopEdge, in_graph: bool) -> float:
        """Studentised squared residual of a loop against the current estimate.

        The geotag variable's covariance (a strong prior) is neglected next to the
        keyframe's, so only the keyframe's iSAM2 marginal is needed (bounded cost).
        """
        isam = self._isam
        trial = gtsam.Values()
        trial.insert(edge.key_a, isam.calculateEstimatePose3(edge.key_a))
        if isam.valueExists(edge.key_b):
            if edge.kind == "point":
                trial.insert(edge.key_b, isam.calculateEstimatePoint3(edge.key_b))
            else:
                trial.insert(edge.key_b, isam.calculateEstimatePose3(edge.key_b))
        elif edge.kind == "point":
            trial.insert(edge.key_b, rec.candidate.xyz)
        else:
            trial.insert(edge.key_b, gtsam.Pose3(gtsam.Rot3.Yaw(rec.candidate.yaw),
                                                 rec.candidate.xyz))
        jf = loop_factor(edge).linearize(trial)
        a, b = jf.jacobian()
        ax = a[:, :6]
        m = ax @ self._isam.marginalCovariance(edge.key_a) @ ax.T
        return studentized_d2(m, -b, 1.0 if in_graph else 0.0)

    def _decide(self, edge: LoopEdge, d2: float, street: float = math.nan) -> LoopDecision:
        """The information test's verdict on a loop of ``edge`` (held across ``street``)."""
        nominal = float(np.linalg.norm(edge.nominal_information))
        w = 1.0 / (1.0 + d2 / edge.threshold_d2)
        tau = self.cfg.information_threshold or 0.5 * nominal
        ok = d2 <= edge.threshold_d2 or self.cfg.rejection == "none"
        return LoopDecision(ok, "accepted" if ok else "low_information", d2=d2,
                            info_norm=w * nominal, tau=tau, weight=w, street_yaw=street)

    def _process(self, recheck: bool = False) -> None:
        """Handle pending loops, then (``recheck``) the scheduled re-check."""
        pending = self._pending()
        if not self._bootstrapped:
            n = len(pending)
            if n >= self.cfg.online_min_loops and (
                    n >= SPAN_WAIVER * self.cfg.online_min_loops
                    or self._span(pending) >= self.cfg.online_min_span_m):
                self._schedule()
            return
        for rec in pending:
            why, street = self._gate_verdict(rec)
            if why is not None:
                # not counted in the streak: the gate refuses loops, it does not doubt the graph
                rec.status, rec.decision = LoopStatus.REJECTED, LoopDecision(False, why)
                continue
            edge = self._edge(rec, street)
            rec.decision = self._decide(edge, self._d2(rec, edge, in_graph=False), street)
            if rec.decision.accepted:
                factors, values = self._geotag_prior(rec, edge)
                factors.add(loop_factor(edge))
                rec.factor_index = self._update(factors, values)[-1]
                rec.status = LoopStatus.ACCEPTED
                self._reject_streak = 0
                self._accepted_since += 1
            else:
                rec.status = LoopStatus.REJECTED
                self._reject_streak += 1
        if (self.cfg.adapt_odom_rot_sigma and self.cfg.odom_rot_sigma == 0
                and self._accepted_since >= max(self._solved_with, MIN_LOOPS // 2)):
            # twice the loops of the last estimate: estimate the stiffness again (a
            # logarithmic number of batch solves; the first bootstrap often had too few)
            self._schedule(f"{self._accepted_since} loops accepted since the last batch "
                           "solve; re-solving to estimate the odometry stiffness")
        elif self._reject_streak >= 2 * self.cfg.online_min_loops:
            # Every recent loop disagrees with the graph: the graph, not the loops, is
            # likely wrong (e.g. a bootstrap on too few loops). Re-solve everything in batch.
            why = f"{self._reject_streak} loops in a row rejected; batch re-solve of all loops"
            self._reject_streak = 0  # a re-solve that fails is not retried on every loop
            self._schedule(why)
        if recheck:
            if self.defer_solves:
                self._check_due = True
            else:
                self._recheck()

    def _pending(self) -> list[LoopRecord]:
        """The pending loops in arrival order (the decided ones before the first pending
        one are skipped for good: a loop goes back to pending only in :meth:`relocalize`)."""
        lo, loops = self._pend_lo, self._loops
        while lo < len(loops) and loops[lo].status != LoopStatus.PENDING:
            lo += 1
        self._pend_lo = lo
        return [r for r in loops[lo:] if r.status == LoopStatus.PENDING]

    def _index_loops(self) -> None:
        """Index the loops added since the last call (by :meth:`add_loop`, or appended by
        :meth:`load`) that passed the pre-graph gates: their arrival order (the gate's
        RANSAC seed) and their keyframes' path length (sorted, for the window search)."""
        for rec in self._loops[self._indexed:]:
            if gate_candidates([rec.candidate], self.cfg)[0] is None:
                s = self._path[rec.keyframe]
                k = bisect.bisect_right(self._window_path, s)
                self._window_path.insert(k, s)
                self._window_at.insert(k, len(self._gated))
                self._gated.append(rec)
        self._indexed = len(self._loops)

    def _gate_window(self, rec: LoopRecord) -> list[int]:
        """Positions in ``_gated`` of the loops the consistency gate judges ``rec`` with."""
        self._index_loops()
        s = self._path[rec.keyframe]
        w = self.cfg.consistency_window_m + 1e-6  # a superset: the gate filters exactly
        lo = bisect.bisect_left(self._window_path, s - w)
        hi = bisect.bisect_right(self._window_path, s + w)
        return [i for i in sorted(self._window_at[lo:hi])
                if self._gated[i].status != LoopStatus.REJECTED
                or _retestable(self._gated[i].decision.reason)]

    def _gate_is_cached(self, rec: LoopRecord) -> bool:
        """Whether :meth:`_gate_verdict` on ``rec`` would reuse its last verdict (or not run
        the gate at all)."""
        if not self.cfg.consistency_gate:
            return True
        cached = self._gate_cache.get(id(rec))
        return cached is not None and cached[0] == self._gate_key(rec)

    def _gate_verdict(self, rec: LoopRecord) -> tuple[str | None, float]:
        """The odometry-consistency gate on ``rec`` against the loops past the pre-graph
        gates, as the batch solve's first gate (the information test against the estimate
        plays the part of its second): None when it passes (or the gate does not apply),
        else the rejection reason; and the map heading of the street it passes across only
        (a cross-track loop, possible once the graph is bootstrapped), NaN when it passes
        whole. Only the loops within ``consistency_window_m`` of path take part (the gate's
        verdict depends on no other), found in the sorted index: the work per loop is
        bounded by the window, not the whole set."""
        key = self._gate_key(rec)
        cached = self._gate_cache.get(id(rec))
        if cached is not None and cached[0] == key:
            return cached[1], cached[2]
        recs = [self._gated[i] for i in key[0]]
        why, street = None, math.nan
        if gate_applies([self._edge(r) for r in recs], self.cfg):
            judge = np.array([r is rec for r in recs])
            frame = np.full(len(recs), math.nan)
            if key[1]:
                # the map heading of the odometry frame at the loop, as the estimate has it
                est = self._isam.calculateEstimatePose3(keyframe_key(rec.keyframe)).matrix()
                frame[judge] = yaw_of(est) - yaw_of(self._odom[rec.keyframe])
            verdict = odometry_consistency(
                np.stack([self._odom[r.keyframe] for r in recs]),
                np.array([self._path[r.keyframe] for r in recs]),
                np.array([r.candidate.xyz[:2] for r in recs]),
                np.ones(len(recs), dtype=bool), self.cfg, judge=judge, seeds=np.array(key[0]),
                frame_yaw=frame)
            n = int(np.argmax(judge))
            if verdict.reason[n] == CROSS_TRACK:
                street = float(verdict.street_yaw[n])
            elif not verdict.ok[n]:
                why = f"odometry_{verdict.reason[n]}"
        self._gate_cache[id(rec)] = (key, why, street)
        return why, street

    def _gate_key(self, rec: LoopRecord) -> tuple[tuple[int, ...], bool]:
        """What the gate's verdict on ``rec`` depends on: its window, and whether the graph
        has a map frame to test it across a street in (bootstrapped, a position-only loop
        on a keyframe still in iSAM2)."""
        framed = (self.cfg.consistency_cross_track and self._bootstrapped
                  and rec.keyframe >= self._base and self._edge(rec).kind == "point")
        return tuple(self._gate_window(rec)), framed

    def _span(self, records: list[LoopRecord]) -> float:
        """Largest horizontal odometry distance between the keyframes of ``records``: the
        lever arm that makes the map heading observable from position-only loops."""
        xy = np.array([self._odom[r.keyframe][:2, 3] for r in records])
        return float(np.max(np.linalg.norm(xy[:, None] - xy[None], axis=-1))) if len(xy) else 0.0

    def _testable(self) -> list[LoopRecord]:
        """The loops a re-check tests, in arrival order: the accepted ones and those the
        information test (or the gate) rejected, on keyframes still in iSAM2."""
        return [r for r in self._window_loops() if r.status == LoopStatus.ACCEPTED or (
            r.status == LoopStatus.REJECTED and _retestable(r.decision.reason))]

    def _warm_gate(self) -> None:
        """Between the scheduled re-checks of a merged graph: run the consistency gate on
        the first loop of the next re-check whose window is complete (the drive has gone
        ``consistency_window_m`` past it) but changed since its last verdict, so that
        re-check finds it cached (the verdict is the one it would compute; the gate's cost
        is spread over the keyframes instead of piling up in one)."""
        if not self.cfg.consistency_gate or self.cfg.online_max_checks == 0:
            return
        testable = self._testable()
        if not testable:
            return
        start = self._recheck_cursor % len(testable)
        closed = self._path[-1] - self.cfg.consistency_window_m - 1e-6
        for i in range(min(self.cfg.online_max_checks, len(testable))):
            rec = testable[(start + i) % len(testable)]
            if self._path[rec.keyframe] < closed and not self._gate_is_cached(rec):
                self._gate_verdict(rec)
                return

    def _recheck(self) -> None:
        """Re-test up to ``online_max_checks`` loops (round robin over the accepted ones and
        those the information test rejected): remove failing ones, re-admit passing ones."""
        testable = self._testable()
        if not testable or self.cfg.online_max_checks == 0:
            return
        n = min(self.cfg.online_max_checks, len(testable))
        start = self._recheck_cursor % len(testable)
        batch = [testable[(start + i) % len(testable)] for i in range(n)]
        if self._base > 0:
            # a merged (long) graph bounds the run: at most _GATE_RUNS loops whose gate
            # window changed since their last verdict; the batch stops before the next one
            # (it is first in the next run)
            runs = 0
            for i, rec in enumerate(batch):
                if not self._gate_is_cached(rec):
                    runs += 1
                    if runs > _GATE_RUNS:
                        batch = batch[:i]
                        break
            n = len(batch)
        self._recheck_cursor = start + n
        remove = []
        readmit = gtsam.NonlinearFactorGraph()
        readmit_values = gtsam.Values()
        readmitted: list[tuple[LoopRecord, int]] = []
        for rec in batch:
            in_graph = rec.status == LoopStatus.ACCEPTED
            why, street = self._gate_verdict(rec)
            if why is not None:
                if in_graph:
                    remove.append(rec.factor_index)
                    rec.status, rec.factor_index = LoopStatus.REJECTED, -1
                if in_graph or rec.decision.reason.startswith("odometry_"):
                    rec.decision = LoopDecision(False, why)
                continue
            # a loop held across its street stays so (the loops fixing the frame change)
            street = rec.decision.street_yaw if in_graph and rec.decision.cross_track \
                else street
            # a whole loop now passed across its street only: swapped for the narrower one
            narrowed = in_graph and not rec.decision.cross_track and not math.isnan(street)
            if narrowed:
                remove.append(rec.factor_index)
                rec.status, rec.factor_index, in_graph = LoopStatus.REJECTED, -1, False
            edge = self._edge(rec, street)
            decision = self._decide(edge, self._d2(rec, edge, in_graph=in_graph), street)
            # a loop the gate held back was never doubted by the information test
            admit = decision.accepted if narrowed or rec.decision.reason.startswith(
                "odometry_") else decision.d2 <= _READMIT * edge.threshold_d2
            if in_graph or admit:
                rec.decision = decision
            if in_graph and not decision.accepted:
                remove.append(rec.factor_index)
                rec.status, rec.factor_index = LoopStatus.REJECTED, -1
            elif not in_graph and admit:
                f, v = self._geotag_prior(rec, edge)
                readmit.push_back(f)
                readmit_values.insert(v)
                readmitted.append((rec, readmit.size()))
                readmit.add(loop_factor(edge))
                if self._base > 0:
                    # a merged graph counts it in its neighbours' gate windows at once (not
                    # as rejected-with-reason-accepted until the update below), so their
                    # cached verdicts hold and the run stays within _GATE_RUNS
                    rec.status = LoopStatus.ACCEPTED
        if remove or readmitted:
            log.info("online re-check: %d loop(s) removed, %d re-admitted", len(remove),
                     len(readmitted))
            indices = self._update(readmit, readmit_values, remove)
            for rec, slot in readmitted:
                rec.status, rec.factor_index = LoopStatus.ACCEPTED, indices[slot]

    def _set_rot_sigma(self, sigma: float) -> None:
        """Use ``sigma`` (rad per keyframe) for the odometry factors built from now on."""
        self._rot_sigma = float(sigma)
        self._odom_noise = odometry_noise(dataclasses.replace(self.cfg,
                                                              odom_rot_sigma=self._rot_sigma))

    @property
    def odom_rot_sigma(self) -> float:
        """The odometry factors' rotation sigma (rad per keyframe): the configured one, or,
        with ``adapt_odom_rot_sigma``, the one the last batch solve (bootstrap, re-solve
        after a rejection streak, relocalize) estimated from the loops; a solve whose
        estimate fell back (too few loops) keeps the sigma in use."""
        return self._rot_sigma

    def _bootstrap(self) -> None:
        """Batch-solve everything so far and restart iSAM2 from the result (at the odometry
        rotation sigma the solve chose, see :func:`~lc2_core.posegraph.graph.solve`)."""
        b = self._base  # with merged keyframes: the window, held by the merged part's prior
        usable = [r for r in self._window_loops() if r.status != LoopStatus.REJECTED or (
            _retestable(r.decision.reason))]
        loops = [GeotagLoop(r.keyframe - b, r.candidate.db_index, r.candidate.xyz,
                            r.candidate.yaw) for r in usable]
        lg = build_geotag_graph(np.stack(self._odom[b:]), loops, self.cfg)
        if b:
            assert self._base_prior is not None  # merged keyframes leave their prior
            mean, cov = self._base_prior
            lg.priors.add(gtsam.PriorFactorPose3(keyframe_key(0), gtsam.Pose3(mean),
                                                 gtsam.noiseModel.Gaussian.Covariance(cov)))
        result = solve(lg, self.cfg)
        if result.stiffness is not None and not result.stiffness.fallback:
            # the loops measured it; a fallback (too few loops, as at an early bootstrap)
            # keeps the configured sigma for the incremental tests that follow
            self._set_rot_sigma(result.odom_rot_sigma)
        for rec, dec in zip(usable, result.decisions, strict=True):
            rec.decision = dec
            rec.status = LoopStatus.ACCEPTED if dec.accepted else LoopStatus.REJECTED
        if not b:
            # the solution's own first keyframe: where the accepted loops put it, or with none
            # the odometry's (the graph's start, a fit of every loop, would move the frame to
            # loops just refused: 10 m off while localizing)
            self._anchor = result.poses[0].copy()
        self._reject_streak = 0
        # every accepted loop, the merged keyframes' too: the next stiffness re-estimate
        # waits for as many again, a logarithmic number of batch solves however long the
        # drive (counting the window's alone re-solved it once per window: 19 solves of
        # about 1 s in 20k keyframes of bench_longdrive)
        self._solved_with = sum(r.status == LoopStatus.ACCEPTED for r in self._loops)
        self._accepted_since = 0
        prior, self._prior = self._prior, None
        self._restart(result.poses)
        log.info("bootstrap: %d of %d loops accepted", int(result.accepted.sum()), len(usable))
        if prior is not None:
            # the batch solve knows only the loops: the initial pose is judged against them
            # (a refusal is logged there)
            self._apply_prior(prior)

    def _restart(self, estimate: np.ndarray) -> None:
        """A fresh iSAM2 with the anchor (or the merged part's prior), the odometry and the
        accepted loops of the keyframes from ``_base`` on; ``estimate`` holds their poses."""
        self._isam = self._new_isam()
        self._geotags = set()
        factors = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        factors.add(self._anchor_factor())
        keys = [keyframe_key(i) for i in range(self._base, self._base + len(estimate))]
        for key, pose in zip(keys, estimate, strict=True):
            values.insert(key, gtsam.Pose3(pose))
        if keys:
            factors.push_back(odometry_factors(
                keys, np.stack(self._odom[self._base:self._base + len(keys)]),
                self._odom_noise))
        slots: list[tuple[LoopRecord, int]] = []
        for rec in self._window_loops():
            if rec.status != LoopStatus.ACCEPTED:
                rec.factor_index = -1
                continue
            edge = self._edge(rec)
            f, v = self._geotag_prior(rec, edge)
            factors.push_back(f)
            values.insert(v)
            slots.append((rec, factors.size()))
            factors.add(loop_factor(edge))
        prior_slot = -1
        prior = self._prior if self._prior is not None and (
            self._prior.keyframe >= self._base) else None
        if prior is not None:
            prior_slot = factors.size()
            factors.add(prior.factor())
        indices = self._update(factors, values)
        for rec, slot in slots:
            rec.factor_index = indices[slot]
        if prior is not None:
            prior.factor_index = indices[prior_slot]
        self._bootstrapped = bool(slots) or (self._prior is not None and self._prior.tight) \
            or self._base > 0

    # ------------------------------------------------------------------ initial pose

    def set_pose_prior(self, stamp: float, pose: np.ndarray, cov_ros: np.ndarray
                       ) -> PriorDecision:
        """Take an initial pose: ``T_map_base`` of the keyframe at ``stamp`` or the first one
        after it (callers with odometry between keyframes, as
        :class:`~lc2_core.pipeline.PoseGraphStage`, move the pose onto that keyframe first).

        Args:
            stamp: seconds.
            pose: (4, 4) ``T_map_base``.
            cov_ros: (6, 6) ROS pose covariance (x, y, z, roll, pitch, yaw about the map's
                axes). An axis with a variance <= 0 is not given (RViz's *2D Pose Estimate*
                gives x, y and yaw only); ``mode: planar`` uses x, y and yaw whatever it
                says. The axes not given keep the current estimate, held as loosely as the
                anchor holds keyframe 0.

        Returns:
            The decision (see the module): a refused pose changes nothing.

        Raises:
            UnknownKeyframeError: no keyframe at or after ``stamp``.
            PoseGraphError: a non-finite pose or covariance, a covariance that gives no
                usable axis or is not positive definite on the axes it gives.
        """
        self.resolve()
        k = self._keyframe_at_or_after(stamp)
        with self._solving_now():  # the decision may rest on a batch solve: made here
            return self._apply_prior(self._make_prior(k, pose, cov_ros))

    def _keyframe_at_or_after(self, stamp: float) -> int:
        k = bisect.bisect_left(self._stamps, stamp - self.stamp_tolerance_s)
        if k >= len(self._stamps):
            raise UnknownKeyframeError(f"initial pose at t={stamp:.6f}: no keyframe at or after "
                                       "it yet", stamp)
        if k < self._base:
            raise UnknownKeyframeError(f"initial pose at t={stamp:.6f}: its keyframe {k} is "
                                       "merged (pose_graph.full_resolution_keyframes)", stamp)
        return k

    def _make_prior(self, k: int, pose: np.ndarray, cov_ros: np.ndarray) -> _PosePrior:
        """The prior on keyframe ``k``: the given axes from the message, the others from the
        current estimate with the anchor's sigmas."""
        pose = np.asarray(pose, dtype=np.float64)
        cov = np.asarray(cov_ros, dtype=np.float64)
        given = initial_pose_axes(pose, cov, self.cfg)
        sub = cov[np.ix_(given, given)]
        est = gtsam.Pose3(self._isam.calculateEstimatePose3(keyframe_key(k)).matrix())
        msg = gtsam.Pose3(pose)
        xyz = np.where(given[:3], msg.translation(), est.translation())
        ypr_msg, ypr_est = msg.rotation().ypr(), est.rotation().ypr()
        ypr = np.where(given[[5, 4, 3]], ypr_msg, ypr_est)
        mean = gtsam.Pose3(gtsam.Rot3.Ypr(*ypr), xyz).matrix()
        c = self.cfg
        loose = np.array([c.anchor_sigma_m] * 3 + [c.anchor_tilt_sigma] * 2
                         + [c.anchor_rot_sigma]) ** 2
        full = np.diag(np.where(given, 0.0, loose))
        full[np.ix_(given, given)] = sub
        sigma_xy = math.sqrt(max(np.linalg.eigvalsh(full[:2, :2]))) if given[:2].all() \
            else math.inf
        tight = (sigma_xy <= c.initial_pose_max_sigma_m and bool(given[5])
                 and math.sqrt(full[5, 5]) <= c.initial_pose_max_yaw_sigma)
        return _PosePrior(k, mean, full, given, tight, len(self._loops))

    def _loop_localized(self) -> bool:
        """Whether accepted loops hold the graph (an initial pose is then judged by them)."""
        return any(r.status == LoopStatus.ACCEPTED for r in self._loops)

    def _prior_d2(self, prior: _PosePrior) -> float:
        """Squared Mahalanobis distance of ``prior`` to the estimate of its keyframe on the
        axes it gives (map axes: position difference, rotation vector), with the keyframe's
        marginal plus the prior's own covariance."""
        key = keyframe_key(prior.keyframe)
        est = self._isam.calculateEstimatePose3(key).matrix()
        r_prior = prior.pose[:3, :3]
        turn = gtsam.Rot3.Logmap(gtsam.Rot3(r_prior.T @ est[:3, :3]))
        r = np.concatenate([est[:3, 3] - prior.pose[:3, 3], r_prior @ turn])
        m = _ros_jacobian(est)
        s = m @ np.asarray(self._isam.marginalCovariance(key)) @ m.T + prior.cov_ros
        g = prior.given
        return float(r[g] @ np.linalg.solve(s[np.ix_(g, g)], r[g]))

    def _apply_prior(self, prior: _PosePrior) -> PriorDecision:
        """Add ``prior`` (see :meth:`set_pose_prior`), replacing an earlier one."""
        if self._loop_localized():
            thr = chi2_threshold(self.cfg.loop_chi2_probability, int(prior.given.sum()))
            d2 = self._prior_d2(prior)
            if d2 > thr:
                log.warning("initial pose on keyframe %d refused: it disagrees with the "
                            "loops' solution (d2 %.1f > %.1f)", prior.keyframe, d2, thr)
                return PriorDecision(False, "inconsistent", prior.keyframe, d2, thr)
            remove = [] if self._prior is None or self._prior.factor_index < 0 else [
                self._prior.factor_index]
            self._prior = prior
            prior.factor_index = self._update(
                _graph_of(prior.factor()), gtsam.Values(), remove)[-1]
            return PriorDecision(True, "consistent", prior.keyframe, d2, thr)
        # no loop holds the map frame: the prior fixes it (the estimate moves rigidly)
        poses = self.poses()
        move = prior.pose @ se3_inverse(poses[prior.keyframe])
        self._anchor = move @ self._anchor
        self._prior = prior
        self._restart((move @ poses)[self._base:])
        log.info("initial pose on keyframe %d: %s", prior.keyframe,
                 "localized" if prior.tight else "seeds the map frame")
        if prior.tight:
            self._process()  # loops held for the bootstrap are now tested against it
            if self._prior is not prior:  # they outvoted it (a batch re-solve dropped it)
                return PriorDecision(False, "inconsistent", prior.keyframe)
        return PriorDecision(True, "localized" if prior.tight else "seed", prior.keyframe)

    @property
    def has_pose_prior(self) -> bool:
        """Whether an initial pose is a factor of the graph."""
        return self._prior is not None

    def relocalize(self) -> None:
        """Forget the initial pose and re-decide the map frame: every loop the graph could
        still use goes back to pending and the graph is no longer bootstrapped (state
        ``localizing``, or ``not_localized`` without such loops), so the next
        :meth:`add_loop` or keyframe - at once, when enough loops are held - bootstraps
        again in batch from all of them. The current estimate stays as the start of that
        solve, held only by the weak anchor."""
        estimate = self.poses()[self._base:] if self._stamps else np.zeros((0, 4, 4))
        # (its bootstrap re-solves everything: nothing stays due)
        self._prior, self._due, self._check_due = None, None, False
        for rec in self._window_loops():  # merged keyframes keep their loops' verdicts
            if rec.status == LoopStatus.ACCEPTED or (
                    rec.status == LoopStatus.REJECTED and _retestable(rec.decision.reason)):
                rec.status, rec.decision = LoopStatus.PENDING, LoopDecision(False, "pending")
        self._edges, self._recheck_cursor, self._reject_streak = {}, 0, 0
        self._pend_lo = 0
        self._reset_index()
        if self._stamps:
            self._restart(estimate)
            self._bootstrapped = False  # (merged keyframes: the window is solved again)
            with self._solving_now():  # a request that asks for the bootstrap: done in it
                self._process()
        log.info("relocalize: %d loops to re-decide", sum(
            r.status == LoopStatus.PENDING for r in self._loops))

    def keyframe_odometry(self, k: int) -> np.ndarray:
        """``T_odom_base`` of keyframe ``k``."""
        return self._odom[k].copy()

    # ------------------------------------------------------------------ outputs

    def poses(self) -> np.ndarray:
        """(N, 4, 4) corrected keyframe poses ``T_map_base`` (merged keyframes: as they were
        when they left iSAM2)."""
        if self._shown is not None:
            return self._shown.copy()
        values = self._values()
        window = np.stack([values.atPose3(keyframe_key(i)).matrix()
                           for i in range(self._base, len(self._stamps))]).reshape(-1, 4, 4)
        if len(self._frozen) > 1:
            self._frozen = [np.concatenate(self._frozen)]
        return np.concatenate([*self._frozen, window]) if self._frozen else window

    @property
    def stamps(self) -> np.ndarray:
        """(N,) keyframe stamps."""
        return np.asarray(self._stamps, dtype=np.float64)

    def latest_pose(self) -> np.ndarray:
        """``T_map_base`` of the latest keyframe.

        Raises:
            PoseGraphError: no keyframe yet.
        """
        if not self._stamps:
            raise PoseGraphError("the graph has no keyframes")
        if self._shown is not None:
            return self._shown[-1].copy()
        return self._isam.calculateEstimatePose3(keyframe_key(len(self._stamps) - 1)).matrix()

    def latest_covariance(self) -> np.ndarray:
        """6 x 6 marginal covariance of the latest keyframe (rotation, translation)."""
        if not self._stamps:
            raise PoseGraphError("the graph has no keyframes")
        return np.asarray(self._isam.marginalCovariance(keyframe_key(len(self._stamps) - 1)))

    def map_to_odom(self) -> np.ndarray:
        """``T_map_odom`` = corrected latest pose times the inverse of its odometry pose."""
        return self.latest_pose() @ se3_inverse(self._odom[-1])

    def run_check(self) -> None:
        """Process pending loops, re-solve in batch when loops are held back (so the final
        decisions are the batch solve's), then re-test every loop once (outside the
        schedule)."""
        self.resolve()
        self._process()
        window = self._window_loops()
        if self._due is not None or any(
                r.status == LoopStatus.REJECTED and _retestable(r.decision.reason)
                for r in window):
            self._due = None  # (the solve below is the one due)
            self._bootstrap()
        if self._bootstrapped and self.cfg.online_max_checks:
            for _ in range(math.ceil(len(window) / self.cfg.online_max_checks)):
                self._recheck()

    # ------------------------------------------------------------------ state

    def save(self, path: str | Path) -> None:
        """Write the state to one ``.npz`` (atomic; plain arrays and a JSON string)."""
        self.resolve()
        cands = [r.candidate for r in self._loops]
        meta = {"format": STATE_FORMAT, "version": _STATE_VERSION,
                "config": dataclasses.asdict(self.cfg),
                "stamp_tolerance_s": self.stamp_tolerance_s,
                "odom_rot_sigma": self._rot_sigma,
                # where the online schedule stands, so a resumed graph decides as this one
                "schedule": dict(zip(SCHEDULE_FIELDS, (
                    self._recheck_cursor, self._reject_streak, self._solved_with,
                    self._accepted_since), strict=True)),
                "decisions": [r.decision.to_dict() for r in self._loops]}
        if self._prior is not None:
            p = self._prior
            meta["pose_prior"] = {"keyframe": p.keyframe, "pose": p.pose.ravel().tolist(),
                                  "cov": p.cov_ros.ravel().tolist(),
                                  "given": p.given.tolist(), "tight": p.tight,
                                  "at_loop": p.at_loop}
        if self._base_prior is not None:
            mean, cov = self._base_prior
            meta["merged"] = {"keyframes": self._base, "prior_pose": mean.ravel().tolist(),
                              "prior_cov": cov.ravel().tolist()}
        arrays: dict[str, Any] = {
            "meta": np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8),
            "stamps": self.stamps,
            "odom": np.stack(self._odom).reshape(-1, 4, 4) if self._odom else
            np.zeros((0, 4, 4)),
            "estimate": self.poses() if self._stamps else np.zeros((0, 4, 4)),
            "anchor": self._anchor,
            "loop_stamp": np.array([c.query_stamp for c in cands], dtype=np.float64),
            "loop_keyframe": np.array([r.keyframe for r in self._loops], dtype=np.int64),
            "loop_db": np.array([c.db_index for c in cands], dtype=np.int64),
            "loop_xyz": np.array([(c.x, c.y, c.z) for c in cands],
                                 dtype=np.float64).reshape(-1, 3),
            "loop_yaw": np.array([c.yaw for c in cands], dtype=np.float64),
            "loop_distance": np.array([c.distance for c in cands], dtype=np.float64),
            "loop_rank": np.array([c.rank for c in cands], dtype=np.int64),
            "loop_status": np.array([r.status for r in self._loops], dtype=np.int64),
        }
        with atomic_open(path, "wb") as fh:
            np.savez(fh, **arrays)

    @classmethod
    def load(cls, path: str | Path, cfg: PoseGraphConfig | None = None) -> OnlinePoseGraph:
        """Resume from :meth:`save`: the same keyframes, estimate and accepted loops.

        Args:
            cfg: configuration to continue with; default the one saved.

        Raises:
            GraphStateError: unreadable, corrupt, foreign or inconsistent file (see
                :mod:`lc2_core.posegraph.state_file`); the message names it and the problem.
        """
        meta, arrays = read_state(path)
        if meta.get("format") != STATE_FORMAT or meta.get("version") != _STATE_VERSION:
            raise GraphStateError(f"{path}: not an {STATE_FORMAT} v{_STATE_VERSION} file")
        data = check_state(path, meta, arrays, tuple(LoopStatus))
        self = cls(saved_config(path, meta) if cfg is None else cfg,
                   float(meta["stamp_tolerance_s"]))
        try:
            cols = {k: data[k].tolist() for k in (
                "loop_stamp", "loop_keyframe", "loop_db", "loop_xyz", "loop_yaw",
                "loop_distance", "loop_rank", "loop_status")}  # Python numbers, once
            self._loops = [_loop_record(cols, i, d) for i, d in enumerate(meta["decisions"])]
        except (TypeError, PoseGraphError) as exc:
            raise GraphStateError(f"{path}: corrupt loop record: {exc}") from exc
        self._stamps = data["stamps"].tolist()
        adapts = self.cfg.adapt_odom_rot_sigma and self.cfg.odom_rot_sigma == 0
        if adapts and "odom_rot_sigma" in meta:  # what the saved graph's last solve chose
            sigma = meta["odom_rot_sigma"]
            if not isinstance(sigma, int | float) or not 0 < sigma < math.inf:
                raise GraphStateError(f"{path}: odom_rot_sigma {sigma!r} is not a positive "
                                      "number")
            self._set_rot_sigma(float(sigma))
        if "schedule" in meta:  # (files from before it was saved start it afresh)
            self._recheck_cursor, self._reject_streak, self._solved_with, \
                self._accepted_since = saved_schedule(path, meta["schedule"])
        if "merged" in meta:
            self._base, mean, cov = saved_merge(path, meta["merged"], len(self._stamps))
            self._base_prior = (mean, cov)
            self._frozen = [data["estimate"][:self._base]]
        self._odom = list(data["odom"])
        self._path = path_length(data["odom"][:, :3, 3]).tolist() if self._odom else []
        for r in self._loops:
            self._per_keyframe[r.keyframe] = self._per_keyframe.get(r.keyframe, 0) + 1
        if "pose_prior" in meta:
            self._prior = _saved_prior(path, meta["pose_prior"], len(self._stamps),
                                       len(self._loops))
        if self._stamps:
            self._anchor = data["anchor"]
            self._advance_loop_lo()
            try:
                self._restart(data["estimate"][self._base:])
            except RuntimeError as exc:  # GTSAM's errors
                raise GraphStateError(f"{path}: the saved graph cannot be rebuilt: "
                                      f"{str(exc).splitlines()[0]}") from exc
            # iSAM2 rebuilt at the saved estimate moves it by its first step (lazy
            # relinearisation left it a little off the optimum): until the next update the
            # outputs are the estimate as saved, so a reload reports what was saved
            self._shown = data["estimate"].copy()
        return self


def _saved_prior(path: str | Path, saved: object, keyframes: int, loops: int) -> _PosePrior:
    """The ``pose_prior`` entry of a state file's metadata, checked.

    Raises:
        GraphStateError: not an object of the saved fields, a keyframe or loop count out of
            range, a pose that is not rigid or a covariance that is not positive definite.
    """
    bad = GraphStateError(f"{path}: pose_prior: not a saved initial pose")
    if not isinstance(saved, dict):
        raise bad
    try:
        k, at, given, tight = (saved["keyframe"], saved["at_loop"], saved["given"],
                               saved["tight"])
        pose = np.array(saved["pose"], dtype=np.float64).reshape(4, 4)
        cov = np.array(saved["cov"], dtype=np.float64).reshape(6, 6)
    except (KeyError, TypeError, ValueError):
        raise bad from None
    if not (type(k) is int and type(at) is int and type(tight) is bool
            and isinstance(given, list) and len(given) == 6
            and all(type(v) is bool for v in given) and any(given)):
        raise bad
    if not (0 <= k < keyframes and 0 <= at <= loops):
        raise GraphStateError(f"{path}: pose_prior: keyframe {k} or at_loop {at} out of range "
                              f"({keyframes} keyframes, {loops} loops)")
    rot = pose[:3, :3]
    if not (np.all(np.isfinite(pose)) and np.allclose(rot.T @ rot, np.eye(3), atol=1e-3)
            and np.allclose(pose[3], [0, 0, 0, 1]) and np.all(np.isfinite(cov))
            and np.allclose(cov, cov.T) and np.all(np.linalg.eigvalsh(cov) > 0)):
        raise GraphStateError(f"{path}: pose_prior: not a rigid pose with a positive definite "
                              "covariance")
    return _PosePrior(k, pose, cov, np.array(given), tight, at)


def _graph_of(factor: gtsam.NonlinearFactor) -> gtsam.NonlinearFactorGraph:
    graph = gtsam.NonlinearFactorGraph()
    graph.add(factor)
    return graph


def _loop_record(cols: dict[str, list[Any]], i: int, decision: dict[str, object]
                 ) -> LoopRecord:
    """Loop ``i`` of a checked state (:func:`~lc2_core.posegraph.state_file.check_state`),
    from its loop arrays as lists."""
    kf = cols["loop_keyframe"][i]
    x, y, z = cols["loop_xyz"][i]
    c = LoopCandidate(cols["loop_stamp"][i], kf, cols["loop_db"][i], x, y, z,
                      yaw=cols["loop_yaw"][i], distance=cols["loop_distance"][i],
                      rank=cols["loop_rank"][i])
    d: dict[str, Any] = {k: (math.nan if v is None else v) for k, v in decision.items()}
    return LoopRecord(c, kf, _STATUS[cols["loop_status"][i]], LoopDecision(**d))
