"""pose_graph_node: odometry + loop candidates -> globally corrected pose (GTSAM, iSAM2).

Subscribes ``odom`` (nav_msgs/Odometry, ``T_odom_base``) and ``lc2/loop_candidates`` (the
retrieval node's PointCloud2 table). Publishes, all in ``nodes.map_frame``:

* ``lc2/odom_corrected`` nav_msgs/Odometry, one per odometry message: ``T_map_odom @
  T_odom_base``, the input's twist, the pose covariance of the latest keyframe;
* ``lc2/global_pose`` geometry_msgs/PoseWithCovarianceStamped after every keyframe and loop
  update: the latest keyframe's corrected pose with its marginal covariance from the graph
  (ROS order x y z roll pitch yaw, parent-frame axes);
* ``lc2/map_to_odom`` geometry_msgs/TransformStamped (``map -> odom``) with every odometry
  message (its stamp) once the robot is localized (state ``localized`` or ``lost``: the
  last correction holds); before that no ``map -> odom`` is claimed. With
  ``nodes.publish_tf`` the same transform goes on ``/tf`` as tf2_msgs/TFMessage (built at
  install time where the ROS wheels lack it: :mod:`lc2_ros.build_interfaces`), stamped
  ``nodes.transform_tolerance_s`` after the odometry as AMCL does, so Nav2's lookups at
  "now" do not go stale between odometry messages;
* ``lc2/localization_state`` std_msgs/String (transient local: a late subscriber gets the
  current one), on every change: ``not_localized``, ``localizing``, ``localized``, ``lost``
  (:class:`lc2_core.posegraph.online.LocalizationState`); also in ``/diagnostics`` as
  ``localization_state``. ``lc2/odom_corrected`` is published in every state, with the
  graph's covariance (before localization that of the weak anchor, 1000 m);
* ``lc2/path`` nav_msgs/Path of the corrected keyframes: every ``nodes.path_period_s``
  while keyframes or loops were added, and at once after an initial pose, reset, relocalize
  or load (a path of thousands of poses is neither sent by the worker nor rebuilt per
  keyframe or loop: at 100k keyframes that is 13 MB per loop);
* ``lc2/loops`` visualization_msgs/MarkerArray: a segment per loop from its corrected
  keyframe to its geotag, one LINE_LIST marker per status (green accepted, red rejected,
  yellow pending); with the path, when loops were added since the last one;
* ``lc2/loop_decisions`` sensor_msgs/PointCloud2 used as a typed table
  (:mod:`lc2_core.decision_table`), stamped like the query, once per candidate table when
  its loops are integrated: each of the query's candidates with its status then (pending,
  accepted, rejected). A candidate table held for its keyframe's odometry is integrated,
  and announced, when that odometry arrives.

Persistence: with ``nodes.graph_path`` set, the graph is reloaded at start when the file
exists (a corrupt file is a fatal error naming it), saved by the ``lc2/save_graph`` service
(std_srvs/Trigger) and at shutdown, so a restarted node resumes with its accepted loops.
``nodes.graph_path`` is live: ``ros2 param set`` to an existing file loads that graph in
place of the current one (a bad file is refused with the loader's reason and the current
graph stays); a path that does not exist yet becomes the save target only.
The core is :class:`lc2_core.pipeline.PoseGraphStage`. With ``nodes.pose_graph_solver:
process`` (the default) it runs in a worker process (:class:`lc2_core.solver_worker.
SolverProcess`), so a long GTSAM solve, which holds the GIL, stalls neither this node nor the
others of its process: each odometry message is answered at once from the latest solution
received (the node runs the core's odometry gate itself, so it answers exactly the samples
the core accepts), every input goes to the worker in arrival order, and its replies are
published as they come (loops, state, path, drops ...). The services and the live
``nodes.graph_path`` go through the worker too, after the inputs queued before them, waiting
at most ``nodes.solver_timeout_s``. ``inline`` serves the same code in the callbacks. A
solution that moves the corrected pose by more than ``nodes.correction_event_m`` /
``correction_event_deg`` while localized is announced as ``correction`` on
``lc2/localization_event``.

Localization API (as AMCL's): ``/initialpose`` (geometry_msgs/PoseWithCovarianceStamped in
``nodes.map_frame``, RViz's *2D Pose Estimate*; an absolute name, remappable) is a prior on
the keyframe at its stamp (:meth:`~lc2_core.pipeline.PoseGraphStage.on_initial_pose`);
services ``lc2/reset`` (empty graph, state ``not_localized``) and ``lc2/relocalize`` (forget
the initial pose, re-decide the map frame from the loops), both std_srvs/Trigger. Each
publishes the new state at once and one word on ``lc2/localization_event`` (std_msgs/String:
``initial_pose``, ``initial_pose_refused``, ``reset``, ``relocalize``, ``load``), which the
retrieval node follows to drop its search prior.

Dropped inputs: ``bad_odometry``, the odometry-order reasons (``stamp_backwards``,
``stamp_jump``, ``odom_jump``), ``malformed_candidates`` (not a candidate table),
``unknown_table_version`` (a candidate table of a layout version this build does not read),
``bad_candidate`` (non-finite geotag ...), ``no_keyframe`` (candidates for a stamp with no
keyframe), ``candidates_overflow``, ``too_many_candidates`` (a table of more than
``nodes.max_candidates_per_message`` rows), ``loops_per_keyframe`` (beyond
``pose_graph.max_loops_per_keyframe``), ``odom_frame_mismatch`` (odometry not in
``nodes.odom_frame -> nodes.base_frame``, unless ``nodes.adopt_odom_frames``),
``initial_pose_frame`` (an initial pose not in ``nodes.map_frame``), ``bad_initial_pose``
(non-finite, or a covariance that gives no usable axis), ``initial_pose_stamp`` (an old
stamp with no odometry near it), ``internal_error`` (a failure in the core, with its
traceback), ``solver_died`` (the worker process died: logged once) and ``solver_down`` (an
input the dead worker could not take), ``save_failed`` / ``reset_failed`` /
``relocalize_failed`` (a service that failed or got no answer in time).
"""

from __future__ import annotations

import contextlib
import math
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from geometry_msgs.msg import Point, PoseWithCovarianceStamped, TransformStamped
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker, MarkerArray

from lc2_core import candidate_table, decision_table
from lc2_core.config import Config
from lc2_core.errors import Lc2Error, MessageError, StampError
from lc2_core.geometry import rotation_angle
from lc2_core.keyframes import OdometryGate, StampedPose
from lc2_core.msgs import path_cdr, pose_to_matrix
from lc2_core.posegraph.candidates import LoopCandidate
from lc2_core.posegraph.online import (
    LocalizationState,
    LoopRecord,
    LoopStatus,
    PriorDecision,
)
from lc2_core.solver_worker import (
    ErrorInfo,
    GraphView,
    InlineSolver,
    Reply,
    Request,
    SolverError,
    SolverProcess,
)
from lc2_ros.common import (
    InputDropped,
    Lc2Node,
    odom_frames,
    odom_qos,
    reliable_qos,
    run_node,
    stream_qos,
)
from lc2_ros.conversions import (
    array_to_cloud,
    cloud_to_array,
    make_header,
    matrix_to_odometry,
    matrix_to_pose,
    matrix_to_transform,
    odometry_to_matrix,
    stamp_to_ns,
)

if TYPE_CHECKING:
    from lc2_core.pipeline import LoopResult

try:
    from tf2_msgs.msg import TFMessage
except ImportError:  # a PyPI install on which `python -m lc2_ros.build_interfaces` never ran
    TFMessage = None

__all__ = ["INITIAL_POSE", "PoseGraphNode", "candidates_from_table", "loop_marker_id", "main"]

#: RViz's *2D Pose Estimate* topic (absolute, as AMCL's; remap ``/initialpose:=...``).
INITIAL_POSE = "/initialpose"

#: Period of the housekeeping timer (drain backstop, service deadlines), seconds.
_HOUSEKEEPING_S = 0.25

#: Drop reason of an input whose error carries none (as the guarded subscriptions count).
_INPUT_REASONS = {"odom": "bad_odometry", "candidates": "malformed_candidates",
                  "initial_pose": "bad_initial_pose"}

#: ``lc2/loops`` marker id -> (what its segments are, colour): pending yellow, accepted green,
#: rejected red, accepted across a straight street only (a cross-track loop) cyan.
_MARKERS = ((LoopStatus.PENDING, (1.0, 0.85, 0.0)), (LoopStatus.ACCEPTED, (0.1, 0.9, 0.2)),
            (LoopStatus.REJECTED, (0.95, 0.1, 0.1)), ("cross_track", (0.0, 0.8, 0.9)))


def loop_marker_id(rec: LoopRecord) -> int:
    """The ``lc2/loops`` marker (index of :data:`_MARKERS`) a loop's segment goes to."""
    if rec.status == LoopStatus.ACCEPTED and rec.decision.cross_track:
        return 3
    return [kind for kind, _ in _MARKERS].index(rec.status)


def candidates_from_table(msg: PointCloud2) -> list[LoopCandidate]:
    """The retrieval node's candidate table -> loop candidates (stamp = header stamp), by
    :func:`lc2_core.candidate_table.decode`.

    Raises:
        InputDropped: ``malformed_candidates`` (bad layout, missing fields),
            ``unknown_table_version`` (a table layout this build does not read) or
            ``bad_candidate`` (a row the graph refuses, e.g. a non-finite geotag).
    """
    try:
        return candidate_table.decode(cloud_to_array(msg), stamp_to_ns(msg.header.stamp))
    except MessageError as exc:
        raise InputDropped("malformed_candidates", str(exc)) from None
    except candidate_table.CandidateTableError as exc:
        raise InputDropped(exc.reason, str(exc)) from None


def _tf_publisher(node: Lc2Node) -> Any | None:
    """A ``/tf`` publisher with tf2_ros' broadcaster profile (reliable, volatile, depth 100),
    or None (logged) when tf2_msgs does not import."""
    if TFMessage is None:
        node.get_logger().error("tf2_msgs is not installed, so map -> odom is not published "
                                "on /tf (only on lc2/map_to_odom): run "
                                "`python -m lc2_ros.build_interfaces`")
        return None
    return node.create_publisher(TFMessage, "/tf", QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE))


class PoseGraphNode(Lc2Node):
    """The online graph; publishes the correction on every odometry message."""

    NAME = "pose_graph_node"
    SECTIONS = ("keyframe", "pose_graph", "retrieval", "nodes")
    LIVE_KEYS = frozenset({"nodes.graph_path"})

    def configure(self) -> None:
        """Start the core (resuming the graph), create the topics."""
        nodes = self.cfg.nodes
        self._closing = False
        self._death_told = False
        self._waiters: dict[int, tuple[float, Any]] = {}  # seq -> (deadline, future)
        self._integrating: dict[int, float] = {}  # candidates seq -> reception (perf_counter)
        self._view_asked = False
        self._path_dirty = False
        self._loops_dirty = False  # loops were added since the last lc2/loops
        self._m2o = np.eye(4)
        self._cov = np.zeros((6, 6))
        self._pose = np.eye(4)  # the latest accepted odometry T_odom_base
        self._keyframes = 0
        self._graph_state = ""
        self._last_stamp_ns = 0
        self._wake: Any = None
        self.solver: InlineSolver | SolverProcess
        if nodes.pose_graph_solver == "inline":
            self.solver = InlineSolver(self.cfg, nodes.graph_path)
            self.stage = self.solver.stage
        else:
            self._wake = self.create_guard_condition(self._on_wake)
            self.solver = SolverProcess(self.cfg, nodes.graph_path, self._poke,
                                        nodes.solver_timeout_s)
        first = self.solver.first
        if self.solver.message:
            self.get_logger().info(self.solver.message)
        self._gate = OdometryGate(self.cfg.keyframe, after_ns=first.last_stamp_ns
                                  if first.last_stamp_ns >= 0 else None)
        qos = stream_qos(nodes)
        self.pub_odom = self.create_publisher(Odometry, "lc2/odom_corrected", qos)
        self.pub_pose = self.create_publisher(PoseWithCovarianceStamped, "lc2/global_pose", qos)
        self.pub_path = self.create_publisher(PathMsg, "lc2/path", qos)
        self.pub_tf = self.create_publisher(TransformStamped, "lc2/map_to_odom", qos)
        self.pub_loops = self.create_publisher(MarkerArray, "lc2/loops", qos)
        self.pub_decisions = self.create_publisher(PointCloud2, "lc2/loop_decisions", qos)
        self.pub_state = self.create_publisher(String, "lc2/localization_state", QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self._state = ""
        self.tf = _tf_publisher(self) if nodes.publish_tf else None
        self._tolerance_ns = round(nodes.transform_tolerance_s * 1e9)
        self.create_service(Trigger, "lc2/save_graph", self._on_save)
        self.create_service(Trigger, "lc2/reset", self._on_reset)
        self.create_service(Trigger, "lc2/relocalize", self._on_relocalize)
        self.pub_event = self.create_publisher(String, "lc2/localization_event",
                                               reliable_qos(nodes))
        self._take(first)
        self._publish_state()
        self._odom_frame = nodes.odom_frame
        self.subscribe(PoseWithCovarianceStamped, INITIAL_POSE, self._on_initial_pose,
                       reliable_qos(nodes), "bad_initial_pose", timed=False)
        self.subscribe(Odometry, "odom", self._on_odom, odom_qos(nodes), "bad_odometry")
        self.subscribe(PointCloud2, "lc2/loop_candidates", self._on_candidates, qos,
                       "malformed_candidates")
        self.create_timer(nodes.path_period_s, self._on_path_timer)
        # a backstop for the wake-ups, and the deadlines of service requests
        self.create_timer(_HOUSEKEEPING_S, self._on_housekeeping)
        self.get_logger().info(
            f"pose graph: {self._keyframes} keyframes resumed, rejection "
            f"{self.cfg.pose_graph.rejection}, /tf {'on' if self.tf else 'off'}, solver "
            f"{nodes.pose_graph_solver}"
            + (f" (pid {self.solver.pid})" if isinstance(self.solver, SolverProcess) else ""))

    def activated(self) -> None:
        """A managed node sends its localization state again once its publishers are on."""
        self._state = ""
        self._publish_state()

    @property
    def keyframes(self) -> int:
        """How many keyframes the graph holds, as the core last answered."""
        return self._keyframes

    def view(self) -> GraphView:
        """The corrected keyframes and loops, from the core after the inputs queued before
        (waits up to ``nodes.solver_timeout_s``).

        Raises:
            SolverError: no answer in time, or the worker is gone.
        """
        with self._core_lock:
            reply = self._call_now(Request("view"))
        if reply.view is None:
            raise SolverError(f"view: {reply.error.message if reply.error else 'no view'}")
        return reply.view

    # ------------------------------------------------------------------ the core

    def _poke(self) -> None:
        """A reply arrived (reader thread): wake the executor to publish it."""
        with contextlib.suppress(Exception):  # a guard destroyed while the node closes
            if self._wake is not None:
                self._wake.trigger()

    def _on_wake(self) -> None:
        with self._core_lock:
            if self.configured and not self._closing:
                self._drain()

    def _on_housekeeping(self) -> None:
        with self._core_lock:
            self._drain()
            now = time.monotonic()
            for seq, (deadline, future) in list(self._waiters.items()):
                if now >= deadline:
                    del self._waiters[seq]
                    self.solver.cancel(seq)
                    future.set_result(SolverError(self._late(seq)))

    def _late(self, seq: int) -> str:
        return (f"the pose-graph worker did not answer within {self.cfg.nodes.solver_timeout_s:g}"
                " s (nodes.solver_timeout_s; it may be busy with a long solve): the request is "
                "withdrawn if it had not started, else it is applied when done")

    def _submit(self, req: Request) -> int | None:
        """Queue ``req`` for the core; None (counted) when the worker is gone."""
        try:
            return self.solver.submit(req)
        except SolverError as exc:
            self._tell_death()
            self.diag.dropped("solver_down", str(exc))
            return None

    def _drain(self) -> None:
        """Publish what the core answered since the last time (never blocks). Of several
        replies carrying the whole path and loops, only the last one's are published (a
        catch-up after a long solve would build thousands of poses and markers per reply)."""
        replies = self.solver.replies()
        last = max((i for i, r in enumerate(replies) if r.view is not None), default=-1)
        for i, reply in enumerate(replies):
            self._take(reply, i == last or reply.kind != "view")
        if not self.solver.alive:
            self._tell_death()

    def _tell_death(self) -> None:
        if self._closing or self._death_told or self.solver.alive:
            return
        self._death_told = True
        why = getattr(self.solver, "death", "") or "the pose-graph worker is gone"
        self.get_logger().error(f"{why}: the graph no longer changes; map -> odom holds its last "
                                "value (restart the node)")
        self.diag.dropped("solver_died", why)
        for _, future in self._waiters.values():
            future.set_result(SolverError(why))
        self._waiters.clear()
        self._integrating.clear()

    async def _call(self, req: Request) -> Reply:
        """``req`` through the core, in order after the queued inputs; waits (not blocking
        the executor) up to ``nodes.solver_timeout_s``.

        Raises:
            SolverError: no reply in time, or the worker is gone.
        """
        future = Future()
        with self._core_lock:
            seq = self._submit(req)
            if seq is None:
                raise SolverError(getattr(self.solver, "death", "") or "no pose-graph worker")
            self._waiters[seq] = (time.monotonic() + self.cfg.nodes.solver_timeout_s, future)
            self._drain()
        result = await future
        if isinstance(result, SolverError):
            raise result
        assert isinstance(result, Reply)
        return result

    def _call_now(self, req: Request, publish: bool = True) -> Reply:
        """``req`` through the core, waiting here (the caller holds the node's lock); the
        replies before it are published (``publish``) or, at shutdown, dropped.

        Raises:
            SolverError: no reply within ``nodes.solver_timeout_s`` (withdrawn) or no worker.
        """
        seq = self.solver.submit(req)
        try:
            self.solver.wait(seq, self.cfg.nodes.solver_timeout_s)
        except SolverError:
            self.solver.cancel(seq)
            raise
        if not publish:
            return next(r for r in self.solver.replies() if r.seq == seq)
        box: list[Reply] = []
        self._waiters[seq] = (float("inf"), _Box(box))
        try:
            self._drain()
        finally:
            self._waiters.pop(seq, None)
        return box[0]

    def _take(self, reply: Reply, views: bool = True) -> None:
        """Publish what one reply of the core says (in the order the inputs came);
        ``views``: its path and loop markers too (else a later reply's follow)."""
        waiter = self._waiters.pop(reply.seq, None)
        received = self._integrating.pop(reply.seq, None)
        if received is not None and reply.kind == "candidates" and reply.error is None:
            self.diag.record("integrate", (time.perf_counter() - received) * 1e3)
        if reply.kind == "cancelled":
            if waiter is not None:
                waiter[1].set_result(SolverError("the request was withdrawn"))
            return
        err = reply.error
        if err is not None:
            if waiter is not None:
                waiter[1].set_result(reply)
            elif reply.kind in _INPUT_REASONS:
                self._count(err, _INPUT_REASONS[reply.kind])
            else:
                self.get_logger().error(f"{reply.kind}: {err.message}")
            return
        old = self._m2o
        self._m2o = reply.map_to_odom
        self._keyframes = reply.keyframes
        self._graph_state = reply.state
        if reply.kind == "load":  # as the core's: only odometry after the loaded graph
            self._gate = OdometryGate(self.cfg.keyframe, after_ns=reply.last_stamp_ns
                                      if reply.last_stamp_ns >= 0 else None)
        if reply.latest is not None:
            self._global_pose(reply.latest)
        kind = reply.kind
        if kind in ("reset", "relocalize", "load"):
            self._localization_changed(kind, reply)
        elif kind == "initial_pose":
            if reply.prior is None:
                self.get_logger().info("initial pose: waits for the first odometry")
            else:
                self._prior_decided(reply.prior, reply)
        elif kind == "view":
            self._view_asked = False
            if reply.view is not None and views:
                self._publish_path(reply.view)
                if self._loops_dirty:
                    self._publish_loops(reply.view)
        elif kind in ("odom", "candidates", "resolve"):
            if reply.loops or kind == "resolve":  # the path and markers follow on the timer
                self._path_dirty = self._loops_dirty = True
            for loop in reply.loops:
                self._publish_decisions(loop)
            if reply.prior is not None:  # an initial pose that waited for this keyframe
                self._prior_decided(reply.prior, reply, tf=False)  # map -> odom follows
            else:
                self._correction(old)
        self._publish_state()
        for exc in reply.failed:
            self._count(exc, "malformed_candidates")
        if reply.notice:
            self.diag.warn("odom_reanchored", reply.notice)
        if waiter is not None:
            waiter[1].set_result(reply)

    def _publish_decisions(self, loop: LoopResult) -> None:
        """``lc2/loop_decisions`` for one integrated query."""
        header = make_header(loop.stamp_ns, self.cfg.nodes.map_frame)
        self.pub_decisions.publish(array_to_cloud(decision_table.encode(loop), header))
        self.diag.published("lc2/loop_decisions")

    def _count(self, err: ErrorInfo, reason: str) -> None:
        """A failed input, counted as the guarded subscription counts it in-process."""
        if err.internal:
            self.diag.dropped("internal_error", f"{err.name}: {err.message}")
            self.diag.warn("internal_error_trace", err.trace or err.message)
        else:
            self.diag.dropped(err.reason or reason, err.message)

    def _correction(self, old: np.ndarray) -> None:
        """Say so when a new solution moves the corrected pose by more than
        ``nodes.correction_event_m`` / ``correction_event_deg`` (while localized)."""
        if self._graph_state not in (LocalizationState.LOCALIZED, LocalizationState.LOST):
            return
        before, after = old @ self._pose, self._m2o @ self._pose
        moved = float(np.linalg.norm(after[:3, 3] - before[:3, 3]))
        turned = math.degrees(rotation_angle(before[:3, :3].T @ after[:3, :3]))
        nodes = self.cfg.nodes
        if moved <= nodes.correction_event_m and turned <= nodes.correction_event_deg:
            return
        self.pub_event.publish(String(data="correction"))
        self.diag.event("localization.correction")
        self.diag.set_value("last_correction_m", f"{moved:.3f}")
        self.diag.set_value("last_correction_deg", f"{turned:.2f}")
        self.get_logger().info(f"map -> odom corrected: the pose moved {moved:.2f} m, turned "
                               f"{turned:.2f} deg (state {self._graph_state})")

    # ------------------------------------------------------------------ inputs

    def apply_live(self, cfg: Config, keys: frozenset[str]) -> None:
        """``nodes.graph_path``: load the graph there (if a file is there) in place of the
        current one, through the core after its queued inputs; a bad file (or no answer
        within ``nodes.solver_timeout_s``) raises, so the change is refused and nothing
        changes."""
        path = cfg.nodes.graph_path
        if not path or not Path(path).exists():
            self.get_logger().info(f"graph path now {path!r}: no file there yet, the current "
                                   "graph is kept and saved there" if path else
                                   "graph path cleared: the graph is no longer saved")
            return
        reply = self._call_now(Request("load", path=path))
        if reply.error is not None:
            raise reply.error.exception()
        self.get_logger().info(reply.message)

    def _on_odom(self, msg: Odometry) -> None:
        odom_frame, child = odom_frames(msg, self.cfg.nodes)
        self._odom_frame = odom_frame
        stamp_ns, pose = stamp_to_ns(msg.header.stamp), odometry_to_matrix(msg)
        try:  # the core's own gate decides the same (it counts the drop)
            self._gate.accept(StampedPose(stamp_ns, pose))
            accepted = True
        except StampError:
            accepted = False
        if self.solver.synchronous:  # in-process: answer with this sample's own result
            self._submit(Request("odom", stamp_ns, pose))
            self._drain()
        if accepted:
            self._answer(msg, child, stamp_ns, pose)
        if not self.solver.synchronous:  # answered first, from the latest solution
            self._submit(Request("odom", stamp_ns, pose))
            self._drain()

    def _answer(self, msg: Odometry, child: str, stamp_ns: int, pose: np.ndarray) -> None:
        """``lc2/odom_corrected`` and ``map -> odom`` for one accepted odometry message."""
        self._last_stamp_ns, self._pose = stamp_ns, pose
        out = matrix_to_odometry(self._m2o @ pose, make_header(msg.header.stamp,
                                                               self.cfg.nodes.map_frame),
                                 child, self._cov)
        out.twist = msg.twist
        self.pub_odom.publish(out)
        self.diag.published("lc2/odom_corrected")
        self._publish_map_to_odom(stamp_ns)

    def _publish_map_to_odom(self, stamp_ns: int) -> None:
        """``map -> odom`` at ``stamp_ns`` on lc2/map_to_odom (and /tf), once localized."""
        if self._state not in (LocalizationState.LOCALIZED, LocalizationState.LOST):
            return
        tf = matrix_to_transform(self._m2o, make_header(stamp_ns, self.cfg.nodes.map_frame),
                                 self._odom_frame)
        self.pub_tf.publish(tf)
        self.diag.published("lc2/map_to_odom")
        if self.tf is not None:
            self._publish_tf(tf, stamp_ns)

    def _publish_tf(self, tf: TransformStamped, stamp_ns: int) -> None:
        """``tf`` on ``/tf``, future-dated by ``nodes.transform_tolerance_s``."""
        assert self.tf is not None  # called only with the /tf publisher
        dated = TransformStamped(header=make_header(stamp_ns + self._tolerance_ns,
                                                    tf.header.frame_id),
                                 child_frame_id=tf.child_frame_id, transform=tf.transform)
        self.tf.publish(TFMessage(transforms=[dated]))
        self.diag.published("/tf")

    def _on_candidates(self, msg: PointCloud2) -> None:
        received = time.perf_counter()
        cands = candidates_from_table(msg)
        seq = self._submit(Request("candidates", stamp_to_ns(msg.header.stamp),
                                   candidates=cands))
        if seq is not None:
            self._integrating[seq] = received
        self._drain()

    # ------------------------------------------------------------------ localization API

    def _on_initial_pose(self, msg: PoseWithCovarianceStamped) -> None:
        frame = self.cfg.nodes.map_frame
        if msg.header.frame_id not in ("", frame):
            raise InputDropped("initial_pose_frame", f"initial pose in "
                               f"{msg.header.frame_id!r}, expected nodes.map_frame {frame!r}")
        try:
            pose = pose_to_matrix(msg.pose.pose)
        except MessageError as exc:
            raise InputDropped("bad_initial_pose", str(exc)) from None
        cov = np.asarray(msg.pose.covariance, dtype=np.float64).reshape(6, 6)
        self._submit(Request("initial_pose", stamp_to_ns(msg.header.stamp), pose, cov))
        self._drain()

    def _prior_decided(self, d: PriorDecision, reply: Reply, tf: bool = True) -> None:
        """Log, count and publish what the graph did with an initial pose."""
        self.diag.event(f"initial_pose.{d.reason}")
        if d.accepted:
            self.get_logger().info(f"initial pose on keyframe {d.keyframe}: {d.reason}")
            self._localization_changed("initial_pose", reply, tf)
        else:
            self.diag.warn("initial_pose_refused", f"initial pose refused: it disagrees with "
                           f"the loops' solution (d2 {d.d2:.1f} > {d.threshold:.1f})")
            self._localization_changed("initial_pose_refused", reply, tf)

    async def _on_reset(self, _request: Trigger.Request, response: Trigger.Response
                        ) -> Trigger.Response:
        return await self._trigger(Request("reset"), response)

    async def _on_relocalize(self, _request: Trigger.Request, response: Trigger.Response
                             ) -> Trigger.Response:
        return await self._trigger(Request("relocalize"), response)

    async def _trigger(self, req: Request, response: Trigger.Response) -> Trigger.Response:
        """A Trigger service through the core (in order after the queued inputs)."""
        try:
            reply = await self._call(req)
        except SolverError as exc:
            response.success, response.message = False, f"{req.kind}: {exc}"
            self.diag.dropped(f"{req.kind}_failed", str(exc))
            return response
        if reply.error is not None:
            response.success, response.message = False, f"{req.kind}: {reply.error.message}"
            self.diag.dropped(f"{req.kind}_failed", reply.error.message)
            return response
        response.success, response.message = True, reply.message
        return response

    def _localization_changed(self, event: str, reply: Reply, tf: bool = True) -> None:
        """After an initial pose, reset, relocalize or load: the event on
        lc2/localization_event, then the state, pose, path, loops and (``tf``) ``map ->
        odom`` at once."""
        self.pub_event.publish(String(data=event))
        self.diag.event(f"localization.{event}")
        self._publish_state()
        view = reply.view
        if view is not None and len(view.stamps):
            self._publish_path(view)
            self._publish_loops(view)
            if tf:
                self._publish_map_to_odom(self._last_stamp_ns)
            return
        self._publish_path(view)
        clear = Marker(header=make_header(self._last_stamp_ns, self.cfg.nodes.map_frame),
                       ns="lc2_loops", action=Marker.DELETEALL)
        self.pub_loops.publish(MarkerArray(markers=[clear]))

    def _publish_state(self) -> None:
        """Publish the localization state when it changed (and log the change)."""
        state = self._graph_state
        if state == self._state:
            return
        self.get_logger().info(f"localization state: {self._state or 'start'} -> {state}")
        self._state = state
        self.pub_state.publish(String(data=str(state)))
        self.diag.set_value("localization_state", str(state))
        self.diag.event(f"state.{state}")

    # ------------------------------------------------------------------ outputs

    def _global_pose(self, latest: tuple[int, np.ndarray, np.ndarray]) -> None:
        """Publish the latest keyframe's global pose; the path follows (timer or loops)."""
        stamp_ns, pose, self._cov = latest
        msg = PoseWithCovarianceStamped(header=make_header(stamp_ns, self.cfg.nodes.map_frame))
        msg.pose.pose = matrix_to_pose(pose)
        msg.pose.covariance = self._cov.reshape(36).tolist()
        self.pub_pose.publish(msg)
        self.diag.published("lc2/global_pose")
        self._path_dirty = True

    def _on_path_timer(self) -> None:
        """Keyframes were added since the last path: ask the core for them (one at a time)."""
        with self._core_lock:
            if (self._path_dirty or self._loops_dirty) and not self._view_asked and self._submit(
                    Request("view")) is not None:
                self._view_asked = True
                self._drain()

    def _publish_path(self, view: GraphView | None) -> None:
        self._path_dirty = False
        # serialized in bulk (lc2_core.msgs.path_cdr): rclpy message objects cost 40 us a
        # pose of this thread, 0.4 s for a path of 10 000
        stamps = np.zeros(0) if view is None else view.stamps
        poses = np.zeros((0, 4, 4)) if view is None else view.poses
        self.pub_path.publish(path_cdr(self._last_stamp_ns, self.cfg.nodes.map_frame,
                                       np.round(stamps * 1e9).astype(np.int64), poses))
        self.diag.published("lc2/path")

    def _publish_loops(self, view: GraphView) -> None:
        """All loops as segments keyframe -> geotag, one LINE_LIST marker per kind
        (:data:`_MARKERS`, ids 0-3: pending yellow, accepted green, rejected red, accepted
        across a street only cyan; DELETE when a kind has none): four markers however many
        loops. One arrow marker per loop cost ~42 us to build and as much to publish,
        holding every node's GIL (~45 ms per update in the demo)."""
        self._loops_dirty = False
        ends: list[list[Point]] = [[] for _ in _MARKERS]
        for rec, a in zip(view.loops, view.loop_xyz, strict=True):
            c = rec.candidate
            ends[loop_marker_id(rec)] += [Point(x=float(a[0]), y=float(a[1]), z=float(a[2])),
                                          Point(x=c.x, y=c.y, z=c.z)]
        header = make_header(self._last_stamp_ns, self.cfg.nodes.map_frame)
        out = MarkerArray()
        for i, ((_, color), points) in enumerate(zip(_MARKERS, ends, strict=True)):
            m = Marker(header=header, ns="lc2_loops", id=i, type=Marker.LINE_LIST,
                       action=Marker.ADD if points else Marker.DELETE, points=points)
            m.scale.x = 0.2
            m.color.r, m.color.g, m.color.b = color
            m.color.a = 0.9
            m.pose.orientation.w = 1.0
            out.markers.append(m)
        self.pub_loops.publish(out)
        self.diag.published("lc2/loops")

    # ------------------------------------------------------------------ persistence

    def save(self, publish: bool = True) -> str:
        """Save the graph to ``nodes.graph_path`` (through the core, after its queued inputs,
        waiting up to ``nodes.solver_timeout_s``); returns what was done. The caller holds
        the node's lock. ``publish``: publish the replies to the inputs before it (not at
        shutdown).

        Raises:
            Lc2Error: no path configured, the save failed, or no answer in time.
        """
        path = self.cfg.nodes.graph_path
        if not path:
            raise InputDropped("bad_request", "nodes.graph_path is not set")
        reply = self._call_now(Request("save", path=path), publish)
        if reply.error is not None:
            raise reply.error.exception()
        return reply.message

    async def _on_save(self, _request: Trigger.Request, response: Trigger.Response
                       ) -> Trigger.Response:
        path = self.cfg.nodes.graph_path
        try:
            if not path:
                raise InputDropped("bad_request", "nodes.graph_path is not set")
            reply = await self._call(Request("save", path=path))
            if reply.error is not None:
                raise reply.error.exception()
            response.success, response.message = True, reply.message
        except (Lc2Error, OSError) as exc:
            response.success, response.message = False, str(exc)
            self.diag.dropped("save_failed", str(exc))
        return response

    def close(self) -> None:
        """Save the graph at shutdown when ``nodes.graph_path`` is set, then stop the core."""
        solver = getattr(self, "solver", None)
        if solver is None or getattr(self, "_closing", True):
            return
        # keyframes known, or inputs the worker has not answered yet (they may add some)
        if self.cfg.nodes.graph_path and (self._keyframes or getattr(solver, "pending", 0)):
            try:
                self.get_logger().info(self.save(publish=False))
            except (Lc2Error, OSError) as exc:
                self.get_logger().error(f"could not save the graph: {exc}")
        self._stop_solver()

    def _stop_solver(self) -> None:
        """Stop the worker (after what it was given) and drop the wake-up guard."""
        solver = getattr(self, "solver", None)
        if solver is None or getattr(self, "_closing", True):
            return
        self._closing = True
        solver.close()
        for _, future in self._waiters.values():
            future.set_result(SolverError("the node is shutting down"))
        self._waiters.clear()
        if self._wake is not None:
            with contextlib.suppress(Exception):
                self.destroy_guard_condition(self._wake)
            self._wake = None

    def destroy_node(self) -> None:
        """Stop the worker process with the node (no orphan)."""
        self._stop_solver()
        super().destroy_node()


class _Box:
    """A future-like sink for :meth:`PoseGraphNode._call_now` (the reply is taken in-line)."""

    def __init__(self, box: list[Reply]) -> None:
        self._box = box

    def set_result(self, result: Reply) -> None:
        self._box.append(result)


def main(args: list[str] | None = None) -> int:
    """Console entry point (``ros2 run lc2 pose_graph_node`` / ``lc2-pose-graph-node``)."""
    return run_node(PoseGraphNode, args)


if __name__ == "__main__":
    sys.exit(main())
