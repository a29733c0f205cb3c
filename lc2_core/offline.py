"""``lc2 offline``: the node pipeline on a recording, without a ROS graph.

A bag (read with :mod:`lc2_core.bagio`, messages decoded by :mod:`lc2_core.msgs`) or a
dataset session is turned into a stream of input events in log-time order and fed,
one event at a time, through the *same* stage objects the nodes call
(:mod:`lc2_core.pipeline`): :class:`~lc2_core.pipeline.RangeImageStage` ->
:class:`~lc2_core.pipeline.EncoderStage` -> :class:`~lc2_core.pipeline.RetrievalStage` ->
:class:`~lc2_core.pipeline.PoseGraphStage`. Every stage output is handed on at once, in
the data-flow order of the nodes, so a run is deterministic and equals a live run
(``lc2 launch`` + ``lc2 replay``) up to the live run's message timing.

Per odometry sample the pose-graph stage sees the sample first and the range-image stage
second (the live pose-graph node gets the candidates of a keyframe after its odometry).
An initial pose (``lc2 offline --initial-pose``, :meth:`OfflinePipeline.initial_pose`)
reaches both stages as ``/initialpose`` reaches both nodes.
Bad inputs are dropped and counted by the nodes' reasons (``malformed_cloud``,
``stamp_backwards`` ...), never fatal.

Output folder (see :func:`write_run`)::

    summary.json              counts, drops, per-stage latency, input and config
    config.yaml               the configuration used
    odom.tum                  the input odometry (T_odom_base), every accepted sample
    corrected.tum             T_map_base per odometry sample, as lc2/odom_corrected
    keyframes.tum             odometry poses of the graph's keyframes
    keyframes_corrected.tum   final corrected keyframe poses (the last lc2/path)
    queries.csv               retrieval queries: keyframe stamp, scan stamp, fill fraction
    candidates.csv            every retrieval candidate (lc2.posegraph.candidates CSV)
    loops.csv                 every loop the graph saw: status and the decision's numbers
    graph.npz                 the pose graph (OnlinePoseGraph.save; lc2 launch can resume it)
    gt.tum                    ground truth T_map_base at the odometry stamps, when known
"""

from __future__ import annotations

import csv
import io
import logging
import math
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lc2_core import candidate_table
from lc2_core.config import Config, render_yaml
from lc2_core.errors import Lc2Error, OfflineError
from lc2_core.io import atomic_write_json, atomic_write_text
from lc2_core.msgs import (
    IMAGE,
    ODOMETRY,
    POINTCLOUD2,
    cloud_to_points,
    image_to_array,
    pose_to_matrix,
    stamp_to_ns,
)
from lc2_core.trajectory import Trajectory, write_tum

if TYPE_CHECKING:
    from lc2_core.database import Database
    from lc2_core.model import LC2Model
    from lc2_core.pipeline import RangeImageResult
    from lc2_core.posegraph.candidates import LoopCandidate
    from lc2_core.posegraph.online import LoopRecord

__all__ = [
    "LOOP_FIELDS",
    "BagInput",
    "DisparityEvent",
    "OdomEvent",
    "OfflinePipeline",
    "OfflineRun",
    "ScanEvent",
    "SessionInput",
    "TruthEvent",
    "open_input",
    "run_offline",
    "write_loops",
    "write_run",
]

log = logging.getLogger(__name__)

#: Columns of ``loops.csv``.
LOOP_FIELDS = ("query_stamp", "keyframe", "db_index", "rank", "distance", "x", "y", "z", "yaw",
               "status", "reason", "d2", "info_norm", "tau", "weight", "street_yaw")


# ------------------------------------------------------------------------------ events


@dataclass(frozen=True)
class ScanEvent:
    """A LiDAR scan: (N, 3) float32 points in the sensor frame, optional ring per point."""

    stamp_ns: int
    points: np.ndarray
    ring: np.ndarray | None
    frame_id: str


@dataclass(frozen=True)
class OdomEvent:
    """An odometry sample ``T_odom_base``."""

    stamp_ns: int
    pose: np.ndarray


@dataclass(frozen=True)
class DisparityEvent:
    """A camera disparity image (a camera query when ``nodes.camera_queries``)."""

    stamp_ns: int
    image: np.ndarray


@dataclass(frozen=True)
class TruthEvent:
    """A ground-truth pose ``T_map_base`` (evaluation only; the pipeline never sees it)."""

    stamp_ns: int
    pose: np.ndarray


Event = ScanEvent | OdomEvent | DisparityEvent | TruthEvent


@dataclass
class _Dropped:
    """An input the pipeline could not use (reason as the nodes count it)."""

    reason: str
    detail: str


# ------------------------------------------------------------------------------ inputs


class BagInput:
    """A rosbag2 as pipeline events (``/points``, ``/odom``, optional disparity and truth).

    Args:
        path: bag directory or bare ``.mcap`` / ``.db3`` file.
        points_topic, odom_topic: the inputs of the range-image and pose-graph nodes.
        disparity_topic: camera disparity (read only when camera queries are on).
        truth_topic: ground-truth odometry (``map`` frame) for evaluation; skipped when the
            bag lacks it.
        start_offset_s, duration_s: the window of bag time to run on.

    Raises:
        BagError: (on iteration) the bag or a requested input topic cannot be read.
    """

    def __init__(self, path: str | Path, *, points_topic: str = "/points",
                 odom_topic: str = "/odom", disparity_topic: str = "/camera/disparity",
                 truth_topic: str = "/odom_gt", start_offset_s: float = 0.0,
                 duration_s: float | None = None) -> None:
        self.path = Path(path)
        self.points_topic = points_topic
        self.odom_topic = odom_topic
        self.disparity_topic = disparity_topic
        self.truth_topic = truth_topic
        self.start_offset_s = start_offset_s
        self.duration_s = duration_s

    def describe(self) -> dict[str, Any]:
        """What is read (for the summary)."""
        return {"kind": "bag", "path": str(self.path), "points": self.points_topic,
                "odom": self.odom_topic, "truth": self.truth_topic,
                "start_offset_s": self.start_offset_s, "duration_s": self.duration_s}

    def events(self, camera_queries: bool = False) -> Iterator[Event | _Dropped]:
        """Events in the bag's log-time order (a decode failure yields a drop)."""
        from lc2_core.bagio import Bag, normalize_topic

        with Bag(self.path) as bag:
            pts = bag.typed(self.points_topic, (POINTCLOUD2,), "points topic (--points-topic)")
            odom = bag.typed(self.odom_topic, (ODOMETRY,), "odometry topic (--odom-topic)")
            disp, truth = normalize_topic(self.disparity_topic), normalize_topic(self.truth_topic)
            topics = [pts, odom]
            if camera_queries:
                topics.append(bag.typed(disp, (IMAGE,), "disparity topic (--disparity-topic)"))
            if truth in bag.topics:
                topics.append(bag.typed(truth, (ODOMETRY,), "ground-truth topic (--gt-topic)"))
            for topic, _msgtype, _t, msg in bag.messages(topics,
                                                         start_offset_s=self.start_offset_s,
                                                         duration_s=self.duration_s):
                yield _decode(topic, msg, pts, odom, disp)


def _decode(topic: str, msg: Any, pts: str, odom: str, disp: str) -> Event | _Dropped:
    """One bag message -> an event, with the node's checks and drop reasons."""
    from lc2_core.errors import MessageError

    stamp = stamp_to_ns(msg.header.stamp)
    if topic == pts:
        n = int(msg.width) * int(msg.height)
        if n == 0:
            return _Dropped("empty_cloud", "PointCloud2 has no points")
        try:
            points, extras = cloud_to_points(msg, extra=("ring",))
        except MessageError as exc:
            return _Dropped("malformed_cloud", str(exc))
        if points.shape[0] == 0:
            return _Dropped("no_finite_points", f"none of the {n} points is finite")
        return ScanEvent(stamp, points, extras.get("ring"), str(msg.header.frame_id))
    try:
        if topic == disp:
            return DisparityEvent(stamp, image_to_array(msg))
        pose = pose_to_matrix(msg.pose.pose)
    except MessageError as exc:
        return _Dropped("bad_image" if topic == disp else "bad_odometry", str(exc))
    return OdomEvent(stamp, pose) if topic == odom else TruthEvent(stamp, pose)


def _ns(seconds: float) -> int:
    """Seconds -> integer nanoseconds, rounded like the simulator's bag writer."""
    return int(np.round(np.float64(seconds) * 1e9))


class SessionInput:
    """A dataset session as pipeline events: per scan the scan, then its odometry (the
    order the simulator writes its bags), camera disparities at their scan instants and the
    ground truth.

    Args:
        dataset: dataset folder.
        session: session name.

    Raises:
        DatasetError: the folder or session cannot be read.
    """

    def __init__(self, dataset: str | Path, session: str) -> None:
        from lc2_core.dataset import open_dataset

        self.path = Path(dataset)
        self.dataset = open_dataset(dataset)
        self.session = self.dataset.session(session)

    def describe(self) -> dict[str, Any]:
        """What is read (for the summary)."""
        return {"kind": "session", "path": str(self.path), "session": self.session.name}

    def events(self, camera_queries: bool = False) -> Iterator[Event | _Dropped]:
        """Events in stamp order."""
        s = self.session
        stamps, odom, gt = s.scan_stamps, s.odom, s.gt
        image_of_scan = ({int(i): j for j, i in enumerate(s.image_scan_index)}
                         if camera_queries else {})
        for i in range(len(s)):
            ns = _ns(stamps[i])
            xyz, extra = s.scan_points(i)
            if len(xyz):
                yield ScanEvent(ns, xyz, extra.get("ring"), "base_link")
            else:
                yield _Dropped("empty_cloud", "PointCloud2 has no points")
            yield OdomEvent(ns, odom.poses[i])
            yield TruthEvent(ns, gt.poses[i])
            j = image_of_scan.get(i)
            if j is not None:
                yield DisparityEvent(ns, np.asarray(s.disparity[j], dtype=np.float32))


def open_input(path: str | Path, session: str | None = None, **bag_options: Any
               ) -> BagInput | SessionInput:
    """A dataset session when ``path`` is a dataset folder (``dataset.json``), else a bag.

    Args:
        session: the session of a dataset folder (required there; a bag refuses it).
        **bag_options: topics and window for :class:`BagInput`.

    Raises:
        OfflineError: a dataset without ``session``, or ``session`` given for a bag, or a
            path that does not exist.
    """
    path = Path(path)
    if not path.exists():
        raise OfflineError(f"{path} does not exist (give a bag or a dataset folder)")
    if (path / "dataset.json").is_file():
        if not session:
            raise OfflineError(f"{path} is a dataset folder: choose a session (--session)")
        return SessionInput(path, session)
    if session:
        raise OfflineError(f"--session {session!r} is for dataset folders; {path} is a bag")
    return BagInput(path, **bag_options)


# ------------------------------------------------------------------------------ pipeline


@dataclass
class _Timer:
    """Wall time per call of one stage (ms)."""

    samples: list[float] = field(default_factory=list)

    def add(self, t0: float) -> None:
        self.samples.append((time.perf_counter() - t0) * 1e3)

    def summary(self) -> dict[str, float | int]:
        if not self.samples:
            return {"n": 0}
        a = np.asarray(self.samples)
        return {"n": int(a.size), "p50": float(np.percentile(a, 50)),
                "p95": float(np.percentile(a, 95)), "max": float(a.max()),
                "mean": float(a.mean())}


@dataclass(frozen=True)
class OfflineRun:
    """Everything one offline (or live) run produced.

    Attributes:
        odom: accepted odometry samples ``T_odom_base``.
        corrected: ``T_map_base`` per accepted sample (what lc2/odom_corrected publishes).
        keyframes: odometry poses of the graph's keyframes.
        keyframes_corrected: final corrected keyframe poses.
        queries: (stamp_ns of the keyframe, stamp_ns of its scan, fill fraction) per query.
        candidates: every retrieval candidate, in arrival order.
        loops: the graph's loop records (final status and decision).
        truth: ground truth ``T_map_base`` when the input has it.
        counts: messages and outputs by kind.
        drops: dropped inputs by reason.
        latency_ms: per-stage wall time (p50, p95, max, mean, n).
        seconds: wall time of the whole run.
    """

    odom: Trajectory
    corrected: Trajectory
    keyframes: Trajectory
    keyframes_corrected: Trajectory
    queries: list[tuple[int, int, float]]
    candidates: list[LoopCandidate]
    loops: list[LoopRecord]
    truth: Trajectory | None
    counts: dict[str, int]
    drops: dict[str, int]
    latency_ms: dict[str, dict[str, float | int]]
    seconds: float

    @property
    def accepted(self) -> list[LoopRecord]:
        """The accepted loops."""
        from lc2_core.posegraph.online import LoopStatus

        return [r for r in self.loops if r.status == LoopStatus.ACCEPTED]


def _traj(stamps_ns: Sequence[int], poses: Sequence[np.ndarray]) -> Trajectory:
    if not stamps_ns:
        return Trajectory(np.zeros(0), np.zeros((0, 4, 4)))
    return Trajectory(np.asarray(stamps_ns, dtype=np.int64) * 1e-9, np.stack(poses))


class OfflinePipeline:
    """The four stages wired as the nodes are, fed one event at a time.

    Args:
        cfg: the configuration (the same tree the nodes take as parameters).
        model: an already loaded model; default ``model.weights`` or the shipped one.
        database: an already loaded database; default ``database.path`` (verified
            against the model's encoder).

    Raises:
        ModelError, DatabaseError, ConfigError: a stage cannot be built.
    """

    def __init__(self, cfg: Config, model: LC2Model | None = None,
                 database: Database | None = None) -> None:
        from lc2_core.pipeline import EncoderStage, PoseGraphStage, RangeImageStage, RetrievalStage

        self.cfg = cfg
        self.range = RangeImageStage(cfg)
        self.encoder = EncoderStage(cfg, model)
        self.retrieval = RetrievalStage(cfg, database)
        self.graph = PoseGraphStage(cfg)
        self.counts: Counter[str] = Counter()
        self.drops: Counter[str] = Counter()
        self._timers = {k: _Timer() for k in ("range_image", "encoder", "retrieval",
                                              "pose_graph", "pose_graph_batch")}
        self._odom: tuple[list[int], list[np.ndarray]] = ([], [])
        self._corrected: tuple[list[int], list[np.ndarray]] = ([], [])
        self._truth: tuple[list[int], list[np.ndarray]] = ([], [])
        self.queries: list[tuple[int, int, float]] = []
        self.candidates: list[LoopCandidate] = []
        self._t0 = time.perf_counter()

    def initial_pose(self, stamp_ns: int, pose: np.ndarray, cov_ros: np.ndarray) -> None:
        """An initial pose, as ``/initialpose`` reaches both nodes: a prior in the pose-graph
        stage (:meth:`~lc2_core.pipeline.PoseGraphStage.on_initial_pose`; stamp 0 = now)
        and, unless the graph is localized, a radius prior in the retrieval stage, dropped
        once the graph is localized (as the retrieval node does)."""
        from lc2_core.posegraph.online import LocalizationState

        localized = self.graph.graph.state == LocalizationState.LOCALIZED
        try:
            decision = self.graph.on_initial_pose(stamp_ns, pose, cov_ros)
        except Lc2Error as exc:
            self.drop(getattr(exc, "reason", None) or "bad_initial_pose", str(exc))
            return
        self._idle("initial_pose")
        self.counts[f"initial_pose.{decision.reason if decision else 'held'}"] += 1
        if not localized:
            self.retrieval.set_position_prior(np.asarray(pose)[:2, 3],
                                              np.asarray(cov_ros)[:2, :2])
        self._follow_state()

    def _idle(self, after: str) -> None:
        """What the pose-graph worker does after answering an input of kind ``after``: the
        graph's deferred work (:meth:`~lc2_core.pipeline.PoseGraphStage.resolve`, timed as
        ``pose_graph_batch``)."""
        t0 = time.perf_counter()
        if self.graph.resolve(after):
            self._timers["pose_graph_batch"].add(t0)

    def _follow_state(self) -> None:
        """Drop the retrieval prior once the pose graph is localized."""
        from lc2_core.posegraph.online import LocalizationState

        if self.retrieval.prior is not None and \
                self.graph.graph.state == LocalizationState.LOCALIZED:
            self.retrieval.clear_position_prior()

    def drop(self, reason: str, detail: str) -> None:
        """Count a dropped input (logged at debug level)."""
        self.drops[reason] += 1
        log.debug("dropped (%s): %s", reason, detail)

    def feed(self, event: Event | _Dropped) -> None:
        """Process one event (a drop is only counted)."""
        if isinstance(event, _Dropped):
            self.drop(event.reason, event.detail)
        elif isinstance(event, ScanEvent):
            self.on_scan(event)
        elif isinstance(event, OdomEvent):
            self.on_odom(event)
        elif isinstance(event, DisparityEvent):
            self.on_disparity(event)
        else:
            self._truth[0].append(event.stamp_ns)
            self._truth[1].append(event.pose)

    def on_scan(self, ev: ScanEvent) -> None:
        """A scan into the range-image stage (as range_image_node's points callback)."""
        self.counts["scans"] += 1
        if ev.points.shape[0] > self.cfg.nodes.max_points:
            self.drop("cloud_too_large", f"{ev.points.shape[0]} points")
            return
        missed = self.range.missed_keyframes
        t0 = time.perf_counter()
        try:
            results = self.range.on_scan(ev.stamp_ns, ev.points, ev.ring, ev.frame_id)
        except Lc2Error as exc:
            self.drop(getattr(exc, "reason", None) or "malformed_cloud", str(exc))
            return
        finally:
            self._timers["range_image"].add(t0)
        if self.range.missed_keyframes > missed:
            self.drop("keyframe_without_scan", "no scan within keyframe.stamp_tolerance_s")
        self._range_results(results)

    def on_odom(self, ev: OdomEvent) -> None:
        """A sample into the retrieval stage (for the sequence), the pose-graph stage, then
        the range-image stage."""
        self.counts["odom"] += 1
        self.retrieval.on_odom(ev.stamp_ns, ev.pose)
        t0 = time.perf_counter()
        try:
            res = self.graph.on_odom(ev.stamp_ns, ev.pose)
        except Lc2Error as exc:
            self.drop(getattr(exc, "reason", None) or "bad_odometry", str(exc))
            res = None
        finally:
            self._timers["pose_graph"].add(t0)
        if res is not None:
            self._odom[0].append(res.stamp_ns)
            self._odom[1].append(np.asarray(ev.pose, dtype=np.float64))
            self._corrected[0].append(res.stamp_ns)
            self._corrected[1].append(res.corrected)
            for err in res.failed:
                self.drop(err.reason, str(err))
            if res.prior is not None:
                self.counts[f"initial_pose.{res.prior.reason}"] += 1
                self._follow_state()
            if res.notice:
                self.counts["odom_reanchors"] += 1
                log.warning("%s", res.notice)
        t0 = time.perf_counter()
        try:
            results = self.range.on_odom(ev.stamp_ns, ev.pose)
        except Lc2Error as exc:
            # the pose-graph stage counted the same sample already
            log.debug("range-image stage refused odometry: %s", exc)
            results = []
        finally:
            self._timers["range_image"].add(t0)
        self._range_results(results)

    def on_disparity(self, ev: DisparityEvent) -> None:
        """A camera query (only fed when ``nodes.camera_queries``)."""
        self.counts["disparity"] += 1
        t0 = time.perf_counter()
        try:
            desc = self.encoder.encode_disparity(ev.image)
        except Lc2Error as exc:
            self.drop(getattr(exc, "reason", None) or "bad_image", str(exc))
            return
        finally:
            self._timers["encoder"].add(t0)
        self._retrieve(ev.stamp_ns, desc)

    def _range_results(self, results: list[RangeImageResult]) -> None:
        for res in results:
            self.counts["range_images"] += 1
            self.queries.append((res.keyframe.stamp_ns, res.scan_stamp_ns, res.fill_fraction))
            t0 = time.perf_counter()
            try:
                desc = self.encoder.encode_range(res.image)
            except Lc2Error as exc:
                self.drop(getattr(exc, "reason", None) or "bad_image", str(exc))
                continue
            finally:
                self._timers["encoder"].add(t0)
            self._retrieve(res.scan_stamp_ns, desc, res.image)

    def _retrieve(self, stamp_ns: int, desc: np.ndarray,
                  range_image: np.ndarray | None = None) -> None:
        """Retrieval (and, for a range-image query with ``registration.enabled``, the
        scan-to-image registration, as the retrieval node does), then the pose graph."""
        self.counts["descriptors"] += 1
        t0 = time.perf_counter()
        regs = None
        try:
            found = self.retrieval.query(desc, stamp_ns)
            if range_image is not None and self.retrieval.registers:
                found, regs = self.retrieval.register(found, range_image)
                for r in regs:
                    if r is not None:
                        self.counts[f"registration.{r.reason}"] += 1
        except Lc2Error as exc:
            self.drop(getattr(exc, "reason", None) or "bad_descriptor", str(exc))
            return
        finally:
            self._timers["retrieval"].add(t0)
        self.counts["candidate_messages"] += 1
        try:  # through the lc2/loop_candidates table, as the nodes see the candidates
            cands = candidate_table.decode(candidate_table.encode(found, regs), stamp_ns)
        except candidate_table.CandidateTableError as exc:
            self.drop(exc.reason, str(exc))
            return
        self.candidates.extend(cands)
        t0 = time.perf_counter()
        try:
            self.graph.on_candidates(stamp_ns, cands)
        except Lc2Error as exc:
            self.drop(getattr(exc, "reason", None) or "bad_candidate", str(exc))
        finally:
            self._timers["pose_graph"].add(t0)
        self._idle("candidates")
        self._follow_state()

    def finish(self) -> OfflineRun:
        """The run's outputs as they stand now."""
        from lc2_core.posegraph.online import count_loops

        g = self.graph.graph
        g.resolve()  # what the last inputs left due (the node runs it when it saves at the end)
        # graph stamps are float seconds (~0.2 us resolution at epoch times): take the
        # nearest accepted sample's exact integer stamp and pose
        ns = np.asarray(self._odom[0], dtype=np.int64)
        idx = [int(np.argmin(np.abs(ns * 1e-9 - s))) for s in g.stamps]
        kf_ns = [int(ns[i]) for i in idx]
        truth = _traj(*self._truth) if self._truth[0] else None
        counts = dict(self.counts, keyframes=len(g), queries=len(self.queries),
                      candidates=len(self.candidates), loops=len(g.loops),
                      **asdict(count_loops(g.loops)))
        return OfflineRun(
            odom=_traj(*self._odom), corrected=_traj(*self._corrected),
            keyframes=_traj(kf_ns, [self._odom[1][i] for i in idx]),
            keyframes_corrected=_traj(kf_ns, list(self.graph.corrected_keyframes())),
            queries=list(self.queries), candidates=list(self.candidates), loops=g.loops,
            truth=truth, counts=counts, drops=dict(self.drops),
            latency_ms={k: t.summary() for k, t in self._timers.items()},
            seconds=time.perf_counter() - self._t0)


# ------------------------------------------------------------------------------ files


def _f(v: float) -> str:
    return "" if v is None or (isinstance(v, float) and math.isnan(v)) else repr(float(v))


def write_loops(path: str | Path, loops: Sequence[LoopRecord]) -> None:
    """``loops.csv``: one row per loop record (:data:`LOOP_FIELDS`; the status by name:
    ``pending``, ``accepted``, ``rejected``), atomically."""
    from lc2_core.posegraph.online import LoopStatus

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(LOOP_FIELDS)
    for r in loops:
        c, d = r.candidate, r.decision
        w.writerow([repr(float(c.query_stamp)), r.keyframe, c.db_index, c.rank, _f(c.distance),
                    _f(c.x), _f(c.y), _f(c.z), _f(c.yaw), LoopStatus(r.status).name.lower(),
                    d.reason, _f(d.d2), _f(d.info_norm), _f(d.tau), _f(d.weight),
                    _f(d.street_yaw)])
    atomic_write_text(path, buf.getvalue())


def write_run(run: OfflineRun, out: str | Path, cfg: Config, *,
              source: dict[str, Any] | None = None, graph: Any = None,
              extra: dict[str, Any] | None = None) -> Path:
    """Write a run's files (see the module docstring) and ``summary.json`` into ``out``.

    Args:
        graph: the :class:`~lc2_core.posegraph.online.OnlinePoseGraph` to save as
            ``graph.npz`` (skipped when ``None``).
        extra: more entries for ``summary.json`` (e.g. the evaluation).

    Returns:
        The path of ``summary.json``.
    """
    from lc2_core.posegraph.candidates import write_candidates
    from lc2_core.posegraph.online import LoopStatus

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_tum(out / "odom.tum", run.odom)
    write_tum(out / "corrected.tum", run.corrected)
    write_tum(out / "keyframes.tum", run.keyframes)
    write_tum(out / "keyframes_corrected.tum", run.keyframes_corrected)
    if run.truth is not None:
        write_tum(out / "gt.tum", run.truth)
    atomic_write_text(out / "queries.csv", "keyframe_stamp,scan_stamp,fill_fraction\n" + "".join(
        f"{k * 1e-9:.9f},{s * 1e-9:.9f},{f:.6f}\n" for k, s, f in run.queries))
    write_candidates(out / "candidates.csv", run.candidates)
    write_loops(out / "loops.csv", run.loops)
    if graph is not None and len(graph):
        graph.save(out / "graph.npz")
    atomic_write_text(out / "config.yaml", render_yaml(cfg, ros=False))
    reasons = Counter(r.decision.reason for r in run.loops if r.status == LoopStatus.REJECTED)
    summary = {"format": "lc2-run", "version": 1, "source": source or {},
               "counts": run.counts, "rejected_by_reason": dict(sorted(reasons.items())),
               "drops": dict(sorted(run.drops.items())), "latency_ms": run.latency_ms,
               "seconds": round(run.seconds, 3), **(extra or {})}
    atomic_write_json(out / "summary.json", summary)
    return out / "summary.json"


def run_offline(source: BagInput | SessionInput, cfg: Config, out: str | Path | None = None, *,
                model: LC2Model | None = None, database: Database | None = None,
                progress: bool = True,
                initial_pose: tuple[np.ndarray, np.ndarray] | None = None) -> OfflineRun:
    """Run the pipeline over ``source`` and (with ``out``) write the output folder.

    Args:
        initial_pose: ``(T_map_base, 6 x 6 ROS covariance)`` of the robot at the start
            (:meth:`OfflinePipeline.initial_pose` before the first event).

    Raises:
        OfflineError: a dataset session recorded with another sensor than ``cfg.sensor``.
        BagError, DatasetError, ModelError, DatabaseError: unreadable inputs.
    """
    from tqdm import tqdm

    from lc2_core.sensors import lidar_from_config

    if isinstance(source, SessionInput):  # before the stages load a model for the sensor
        lidar, own = source.dataset.lidar, lidar_from_config(cfg.sensor)
        if (lidar.beams, lidar.columns) != (own.beams, own.columns):
            raise OfflineError(f"{source.path} was recorded with {lidar.name} ({lidar.beams} x "
                               f"{lidar.columns}); the config's sensor is {own.name}"
                               f" ({own.beams} x {own.columns})")
    pipe = OfflinePipeline(cfg, model, database)
    if initial_pose is not None:
        pipe.initial_pose(0, *initial_pose)
    for event in tqdm(source.events(cfg.nodes.camera_queries), desc="lc2 offline",
                      unit="msg", disable=not progress, leave=False):
        pipe.feed(event)
    run = pipe.finish()
    if out is not None:
        write_run(run, out, cfg, source=source.describe(), graph=pipe.graph.graph)
    log.info("offline: %d keyframes, %d candidates, %d of %d loops accepted in %.1f s",
             run.counts["keyframes"], run.counts["candidates"], run.counts["accepted"],
             run.counts["loops"], run.seconds)
    return run
