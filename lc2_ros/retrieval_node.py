"""retrieval_node: place descriptors -> top-N geotagged database matches.

Subscribes ``lc2/descriptor`` (Image ``32FC1``, C x D: one row per view of the query, e.g.
the FoV crops of a range image; every database entry meets the query through its nearest
row); publishes ``lc2/loop_candidates``,
a sensor_msgs/PointCloud2 used as a typed table (frame ``nodes.map_frame``, header stamp =
the query's stamp, one row per candidate, best first, possibly zero rows): the layout, its
version column and the decoding are :mod:`lc2_core.candidate_table`.

With ``registration.enabled`` and a database that stores its images' structure points
(built from a dataset folder), the node also subscribes ``lc2/range_image`` (the scans the
descriptors were made from, matched by stamp; the last ``nodes.pending_scans`` are kept)
and registers each loop-worthy candidate (``rank < pose_graph.loop_top_k``) to its image
(:meth:`~lc2_core.pipeline.RetrievalStage.register`): ``x, y, z`` are then the registered
target. A descriptor that arrives before its range image waits up to
``registration.wait_s`` for it (the two come from different nodes). Outcomes are counted in
``/diagnostics`` as ``event.registration.<reason>`` (``ok``, ``score``, ``scan_points``,
``image_points``, ``no_scan`` when the range image never came).

The database (``database.path``) loads and is verified at start, against the configured
model's encoder; a failure is one fatal error naming the directory. ``database.path``,
``retrieval.top_k`` and ``retrieval.max_distance`` can change at run time (``ros2 param
set``): a new database is loaded first and swapped in only when it loads, so a path that
does not exist is refused (counted as ``bad_parameter``) and the node keeps serving.

Initial pose: the node also subscribes ``/initialpose`` (geometry_msgs/PoseWithCovarianceStamped
in ``nodes.map_frame``, the topic the pose-graph node takes as a prior; remappable) and from
then on searches only geotags within :func:`~lc2_core.pipeline.prior_radius` of it
(``retrieval.initial_pose_sigmas`` times its position sigma, within
``retrieval.initial_pose_min_radius_m`` .. ``initial_pose_max_radius_m``). The search region
follows the robot: each ``lc2/global_pose`` of the pose graph (its latest keyframe, seeded
by the initial pose, with its marginal covariance) re-centres it, until the pose
graph says it is localized (``lc2/localization_state``), or a ``reset`` / ``relocalize``
comes on ``lc2/localization_event``. An initial pose while the pose graph is localized does
not narrow the search (the graph itself judges it).

Sequence: with ``retrieval.sequence_window_m`` > 0 the node also subscribes ``odom``
(nav_msgs/Odometry, the robot's odometry the other nodes take) and ranks each LiDAR query's
candidates by the queries behind it as well (:mod:`lc2_core.database.sequence`). A LiDAR
query waits until an odometry sample at or after its stamp has come (the odometry reaches
this node as the scan reaches the range-image node, two hops ahead of the descriptor, but
the executor may take the descriptor first), at most :data:`ODOM_WAIT_S`; then, or when no
sample lies within ``keyframe.stamp_tolerance_s`` of its stamp, it is ranked by what the
odometry holds (by its own view without a sample; counted as ``sequence.no_odometry``).
The ranking is then the one ``lc2 offline`` makes, which feeds the odometry first.

Dropped inputs: ``initial_pose_frame`` (an initial pose not in ``nodes.map_frame``),
``bad_initial_pose`` (non-finite), ``wrong_encoding``, ``wrong_descriptor_dim``,
``bad_descriptor`` (malformed, NaN / inf), ``descriptor_not_unit`` (a row that is not
L2-normalised: scaled, overflowing or all zero; it would score meaningless distances). A
descriptor is checked on arrival, before it waits for its range image.
"""

from __future__ import annotations

import sys
import time
from collections import OrderedDict, deque
from typing import Any

import numpy as np
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image, PointCloud2
from std_msgs.msg import String

from lc2_core import candidate_table
from lc2_core.config import Config
from lc2_core.errors import Lc2Error, MessageError
from lc2_core.msgs import stamp_to_ns
from lc2_core.pipeline import RetrievalStage
from lc2_ros.common import (
    InputDropped,
    Lc2Node,
    float_image,
    odom_qos,
    reliable_qos,
    run_node,
    stream_qos,
)
from lc2_ros.conversions import array_to_cloud, image_to_array, make_header, odometry_to_matrix

#: Longest wait of a LiDAR query for the odometry at its stamp, wall-clock seconds.
ODOM_WAIT_S = 0.25

__all__ = ["RetrievalNode", "main"]

OUT = "lc2/loop_candidates"

#: Most rows (views: FoV crops) of one descriptor message (``retrieval.query_crops`` <= 64).
MAX_VIEWS = 64

class RetrievalNode(Lc2Node):
    """Holds the database in memory; one search per descriptor."""

    LIVE_KEYS = frozenset({"database.path", "retrieval.top_k", "retrieval.max_distance"})

    NAME = "retrieval_node"
    # model: the database is checked against its encoder; keyframe: stamp_tolerance_s, a
    # query's odometry; pose_graph: loop_top_k, which candidates are registered
    SECTIONS = ("model", "database", "sensor", "camera", "retrieval", "keyframe", "registration",
                "pose_graph", "nodes")

    def configure(self) -> None:
        """Load and verify the database, create the topics."""
        self.stage = RetrievalStage(self.cfg)
        qos = stream_qos(self.cfg.nodes)
        self.pub = self.create_publisher(PointCloud2, OUT, qos)
        self._ranges: OrderedDict[int, np.ndarray] = OrderedDict()
        self._waiting: OrderedDict[int, tuple[float, Any, np.ndarray]] = OrderedDict()
        if self.stage.registers:
            self.subscribe(Image, "lc2/range_image", self._on_range, qos, "bad_image")
            self.create_timer(0.05, self._on_wait_timer)
        elif self.cfg.registration.enabled:
            self.get_logger().warning("registration.enabled, but the database stores no image "
                                      "structure (build it from a dataset folder): loops are "
                                      "not registered")
        self.subscribe(Image, "lc2/descriptor", self._on_descriptor, qos, "bad_descriptor")
        # (arrival, stamp ns, stamp, descriptor, range image), in arrival order: queries
        # may share a stamp
        self._odom_waiting: deque[tuple[float, int, Any, np.ndarray, np.ndarray | None]] = \
            deque()
        if self.cfg.retrieval.sequence_window_m > 0:
            # the odometry places a query's past queries (retrieval.sequence_window_m)
            self.subscribe(Odometry, "odom", self._on_odom, odom_qos(self.cfg.nodes),
                           "bad_odometry", timed=False)
            self.create_timer(0.05, self._on_odom_timer)
        self._graph_state = ""
        # the control topics steer the search: they stay out of the latency figures
        self.subscribe(PoseWithCovarianceStamped, "/initialpose", self._on_initial_pose,
                       reliable_qos(self.cfg.nodes), "bad_initial_pose", timed=False)
        self.subscribe(String, "lc2/localization_state", self._on_state, QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL), "bad_state", timed=False)
        self.subscribe(String, "lc2/localization_event", self._on_event,
                       reliable_qos(self.cfg.nodes), "bad_state", timed=False)
        self.subscribe(PoseWithCovarianceStamped, "lc2/global_pose", self._on_global_pose,
                       qos, "bad_global_pose", timed=False)
        self.get_logger().info(f"database {self.stage.describe()}"
                               + (", registering loops" if self.stage.registers else ""))

    def apply_live(self, cfg: Config, keys: frozenset[str]) -> None:
        """Swap in a new database / retrieval settings (the database is loaded first)."""
        db = RetrievalStage.load(cfg) if "database.path" in keys else None
        self.stage.reconfigure(cfg, db)
        if db is not None:
            self.get_logger().info(f"database now {self.stage.describe()}")

    def _on_initial_pose(self, msg: PoseWithCovarianceStamped) -> None:
        frame = self.cfg.nodes.map_frame
        if msg.header.frame_id not in ("", frame):
            raise InputDropped("initial_pose_frame", f"initial pose in "
                               f"{msg.header.frame_id!r}, expected nodes.map_frame {frame!r}")
        if self._graph_state == "localized":
            self.get_logger().info("initial pose: the pose graph is localized, retrieval stays "
                                   "wide (the graph judges the pose)")
            return
        p = msg.pose.pose.position
        cov = np.asarray(msg.pose.covariance, dtype=np.float64).reshape(6, 6)[:2, :2]
        try:
            prior = self.stage.set_position_prior((p.x, p.y), cov)
        except Lc2Error as exc:
            raise InputDropped("bad_initial_pose", str(exc)) from None
        self.diag.set_value("search_radius_m", f"{prior.radius_m:.3f}")
        self.get_logger().info(f"initial pose: retrieval searches within {prior.radius_m:.1f} m "
                               f"of ({prior.x:.1f}, {prior.y:.1f})")

    def _on_global_pose(self, msg: PoseWithCovarianceStamped) -> None:
        """While an initial pose narrows the search, re-centre it on the pose graph's latest
        keyframe pose with that pose's position covariance (the region follows the robot).
        A pose as uncertain as the graph's weak anchor (a graph the initial pose has not
        seeded yet) says nothing about where the robot is and is ignored."""
        if self.stage.prior is None or msg.header.frame_id not in ("", self.cfg.nodes.map_frame):
            return
        p = msg.pose.pose.position
        cov = np.asarray(msg.pose.covariance, dtype=np.float64).reshape(6, 6)[:2, :2]
        if not np.all(np.isfinite(cov)) or np.sqrt(max(np.linalg.eigvalsh(cov).max(), 0.0)) \
                >= 0.5 * self.cfg.pose_graph.anchor_sigma_m:
            return
        try:
            prior = self.stage.set_position_prior((p.x, p.y), cov)
        except Lc2Error as exc:
            raise InputDropped("bad_global_pose", str(exc)) from None
        self.diag.set_value("search_radius_m", f"{prior.radius_m:.3f}")

    def _on_state(self, msg: String) -> None:
        self._graph_state = msg.data
        if msg.data == "localized":
            self._clear_prior("the pose graph is localized")

    def _on_event(self, msg: String) -> None:
        if msg.data in ("reset", "relocalize"):
            self._clear_prior(msg.data)

    def _clear_prior(self, why: str) -> None:
        if self.stage.clear_position_prior():
            self.diag.set_value("search_radius_m", "0")
            self.get_logger().info(f"{why}: retrieval searches the whole database again")

    def _on_odom(self, msg: Odometry) -> None:
        stamp = stamp_to_ns(msg.header.stamp)
        self.stage.on_odom(stamp, odometry_to_matrix(msg))
        while self._odom_waiting and self._odom_waiting[0][1] <= stamp:
            self._reply(*self._odom_waiting.popleft()[2:])

    def _on_odom_timer(self) -> None:
        """Answer the queries whose odometry did not come within :data:`ODOM_WAIT_S`."""
        limit = time.monotonic() - ODOM_WAIT_S
        with self._core_lock:
            while self._odom_waiting and self._odom_waiting[0][0] <= limit:
                _, _, stamp, desc, image = self._odom_waiting.popleft()
                if self.stage.odometry.at(stamp_to_ns(stamp), int(
                        self.cfg.keyframe.stamp_tolerance_s * 1e9)) is None:
                    self.diag.event("sequence.no_odometry")
                self._reply(stamp, desc, image)

    def _on_descriptor(self, msg: Image) -> None:
        if msg.encoding != "32FC1":
            raise InputDropped("wrong_encoding", f"descriptor must be 32FC1, got "
                               f"{msg.encoding!r}")
        dim = self.stage.db.dim
        if msg.width != dim or not 1 <= msg.height <= MAX_VIEWS:
            raise InputDropped("wrong_descriptor_dim", f"descriptor is {msg.height} x "
                               f"{msg.width}, the database holds {dim}-dimensional ones (1 to "
                               f"{MAX_VIEWS} rows of {dim})")
        try:
            desc = image_to_array(msg).reshape(msg.height, dim)
        except MessageError as exc:
            raise InputDropped("bad_descriptor", str(exc)) from None
        desc = self.stage.check(desc)
        stamp = stamp_to_ns(msg.header.stamp)
        if self.stage.registers and stamp not in self._ranges:
            self._waiting[stamp] = (time.monotonic(), msg.header.stamp, desc)
            while len(self._waiting) > self.cfg.nodes.pending_scans:
                self._answer(*self._waiting.popitem(last=False)[1][1:], None)
            return
        self._answer(msg.header.stamp, desc, self._ranges.pop(stamp, None))

    def _answer(self, stamp: Any, desc: np.ndarray, range_image: np.ndarray | None) -> None:
        """:meth:`_reply` now, or once the odometry at the query's stamp has come."""
        ns = stamp_to_ns(stamp)
        if self.stage.awaits_odometry(desc, ns):
            self._odom_waiting.append((time.monotonic(), ns, stamp, desc, range_image))
            while len(self._odom_waiting) > self.cfg.nodes.pending_scans:
                self._reply(*self._odom_waiting.popleft()[2:])
            return
        self._reply(stamp, desc, range_image)

    def _reply(self, stamp: Any, desc: np.ndarray, range_image: np.ndarray | None) -> None:
        """Query, register when the range image is at hand, publish the table."""
        found = self.stage.query(desc, stamp_to_ns(stamp))
        regs = None
        if self.stage.registers:
            if range_image is None:
                self.diag.event("registration.no_scan")
            else:
                found, regs = self.stage.register(found, range_image)
                for r in regs:
                    if r is not None:
                        self.diag.event(f"registration.{r.reason}")
        table = candidate_table.encode(found, regs)
        header = make_header(stamp, self.cfg.nodes.map_frame)
        self.pub.publish(array_to_cloud(table, header))
        self.diag.published(OUT)

    def _on_wait_timer(self) -> None:
        """Answer, unregistered, the descriptors whose range image did not come in time."""
        limit = time.monotonic() - self.cfg.registration.wait_s
        with self._core_lock:
            while self._waiting and next(iter(self._waiting.values()))[0] <= limit:
                _, stamp, desc = self._waiting.popitem(last=False)[1]
                self._answer(stamp, desc, None)

    def _on_range(self, msg: Image) -> None:
        img = float_image(msg)
        stamp = stamp_to_ns(msg.header.stamp)
        waiting = self._waiting.pop(stamp, None)
        if waiting is not None:
            self._answer(waiting[1], waiting[2], img)
            return
        self._ranges[stamp] = img
        while len(self._ranges) > self.cfg.nodes.pending_scans:
            self._ranges.popitem(last=False)


def main(args: list[str] | None = None) -> int:
    """Console entry point (``ros2 run lc2 retrieval_node`` / ``lc2-retrieval-node``)."""
    return run_node(RetrievalNode, args)


if __name__ == "__main__":
    sys.exit(main())
