"""pose_graph_node against a live graph: correction, covariance, bad input, save / resume."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String
from std_srvs.srv import Trigger
from tf2_msgs.msg import TFMessage
from visualization_msgs.msg import Marker, MarkerArray

from lc2_core import candidate_table, decision_table
from lc2_core.geometry import yaw_matrix
from lc2_core.posegraph.candidates import LoopCandidate
from lc2_core.posegraph.graph import LoopDecision
from lc2_core.posegraph.online import LoopRecord, LoopStatus
from lc2_ros.conversions import (
    array_to_cloud,
    cloud_to_array,
    make_header,
    matrix_to_odometry,
    odometry_to_matrix,
    stamp_to_ns,
    transform_to_matrix,
)
from lc2_ros.pose_graph_node import PoseGraphNode, loop_marker_id

STATE_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL)

S = 1_000_000_000
T0 = 100 * S
T1 = 200 * S


def _trajectories(n: int = 160) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Ground truth on a gentle curve; odometry with 2 % scale and 0.002 rad/step yaw drift."""
    gt, od = [], []
    yg = yo = 0.0
    pg, po = np.zeros(2), np.zeros(2)
    for i in range(n):
        w = 0.01 * np.sin(i / 40)
        yg, yo = yg + w, yo + w + 0.002
        pg = pg + 0.5 * np.array([np.cos(yg), np.sin(yg)])
        po = po + 0.51 * np.array([np.cos(yo), np.sin(yo)])
        gt.append(yaw_matrix(yg, (pg[0], pg[1], 0.0)))
        od.append(yaw_matrix(yo, (po[0], po[1], 0.0)))
    return gt, od


def _table(stamp: int, rows: list[tuple[float, float, int]]) -> PointCloud2:
    table = candidate_table.empty(len(rows))
    for r, (x, y, db) in enumerate(rows):
        table[r] = (x, y, 0.0, np.nan, 0.3, db, r, np.nan, candidate_table.VERSION)
    return array_to_cloud(table, make_header(stamp, "map"))


def _start(ros: Any, **over: Any) -> PoseGraphNode:
    # the drive is 80 m long: bootstrap on loops 30 m apart (default 100 m)
    # an 80 m gentle curve: the odometry-consistency gate would hold every loop back (it
    # needs a turn; tested in test_pg_consistency), here the node is tested
    params = {"nodes.log_throttle_s": 60.0, "nodes.path_period_s": 0.05,
              "nodes.pose_graph_solver": "inline",  # these tests read node.stage
              "pose_graph.online_min_span_m": 30.0, "pose_graph.consistency_gate": False,
              **over}
    return ros.add(PoseGraphNode(context=ros.context, namespace=ros.ns,
        parameter_overrides=[
        Parameter(k, value=v) for k, v in params.items()]))


def _drive(ros: Any, node: PoseGraphNode, od_pub: Any, cand_pub: Any, gt: list[np.ndarray],
           od: list[np.ndarray], loops_every: int = 10, start: int = 0) -> None:
    rng = np.random.default_rng(0)
    for i in range(start, len(od)):
        stamp = T0 + i * S // 10
        od_pub.publish(matrix_to_odometry(od[i], make_header(stamp, "odom"), "base_link"))
        want = i + 1 - start
        assert ros.spin_until(lambda w=want: node.diag.snapshot()["inputs"].get("odom", 0) >= w)
        if i % loops_every == 0:
            g = gt[i][:3, 3] + rng.normal(0, 1.0, 3) * [1, 1, 0]
            cand_pub.publish(_table(stamp, [(g[0], g[1], i)]))
            n = node.diag.snapshot()["inputs"].get("lc2/loop_candidates", 0)
            assert ros.spin_until(lambda n=n: node.diag.snapshot()["inputs"].get(
                "lc2/loop_candidates", 0) > n)


def test_loops_correct_the_drift(ros: Any) -> None:
    node = _start(ros)
    corrected = ros.collect(Odometry, "lc2/odom_corrected", 200)
    poses = ros.collect(PoseWithCovarianceStamped, "lc2/global_pose", 200)
    tfs = ros.collect(TransformStamped, "lc2/map_to_odom", 200)
    on_tf = ros.collect(TFMessage, "/tf", 200)
    states = ros.collect(String, "lc2/localization_state", STATE_QOS)
    paths = ros.collect(PathMsg, "lc2/path", 200)
    markers = ros.collect(MarkerArray, "lc2/loops", 200)
    decisions = ros.collect(PointCloud2, "lc2/loop_decisions", 200)
    assert ros.spin_until(lambda: node.pub_decisions.get_subscription_count() > 0)
    od_pub = ros.publisher(Odometry, "odom")
    cand_pub = ros.publisher(PointCloud2, "lc2/loop_candidates")
    gt, od = _trajectories()
    _drive(ros, node, od_pub, cand_pub, gt, od)
    # one decision table per candidate table, stamped like it: its one candidate, on its
    # keyframe, held back before the graph's bootstrap and accepted after it
    queries = range(0, len(od), 10)
    assert ros.spin_until(lambda: len(decisions) == len(queries))
    assert [stamp_to_ns(m.header.stamp) for m in decisions] == [T0 + i * S // 10
                                                                for i in queries]
    rows = [cloud_to_array(m) for m in decisions]
    assert all(r.dtype == decision_table.DTYPE and len(r) == 1 for r in rows)
    assert [int(r["db_index"][0]) for r in rows] == list(queries)
    graph = node.stage.graph
    assert [int(r["keyframe"][0]) for r in rows] == [graph.keyframe_of(i / 10 + T0 / S)
                                                     for i in queries]
    status = [LoopStatus(int(r["status"][0])) for r in rows]
    assert status[0] == LoopStatus.PENDING and status[-1] == LoopStatus.ACCEPTED, status
    # map -> odom from the first odometry message after localization on
    assert ros.spin_until(lambda: len(corrected) == len(od) and len(tfs) > 0)
    assert ros.spin_until(lambda: len(tfs) == len(od) - (stamp_to_ns(tfs[0].header.stamp)
                                                         - T0) // (S // 10))
    # the states in order (a subscriber that matched late gets the latched current one)
    order = ["not_localized", "localizing", "localized"]
    seen = [m.data for m in states]
    assert seen and seen == order[len(order) - len(seen):], seen
    assert node.diag.snapshot()["drops"] == {}
    by_stamp = {stamp_to_ns(m.header.stamp): odometry_to_matrix(m) for m in corrected}
    assert {m.header.frame_id for m in corrected} == {"map"}
    idx = np.arange(len(od))
    c = np.stack([by_stamp[T0 + i * S // 10][:3, 3] for i in idx])
    g = np.stack([p[:3, 3] for p in gt])
    o = np.stack([p[:3, 3] for p in od])
    ate_odom = float(np.sqrt(np.mean(np.sum((o - g) ** 2, 1))))
    ate_corr = float(np.sqrt(np.mean(np.sum((c - g) ** 2, 1))))
    assert ate_odom > 4.0
    assert ate_corr < 0.5 * ate_odom, (ate_corr, ate_odom)
    # global pose covariance from the marginals: positive definite, not a constant
    covs = [np.asarray(p.pose.covariance).reshape(6, 6) for p in poses]
    assert all(np.all(np.linalg.eigvalsh(cv) > 0) for cv in covs[-5:])
    assert len({round(cv[0, 0], 9) for cv in covs}) > 3
    # map -> odom is no longer the identity, and the corrected odometry is T_map_odom @ odom
    tf = tfs[-1]
    assert (tf.header.frame_id, tf.child_frame_id) == ("map", "odom")
    assert np.linalg.norm([tf.transform.translation.x, tf.transform.translation.y]) > 1.0
    assert stamp_to_ns(tf.header.stamp) == T0 + (len(od) - 1) * S // 10
    np.testing.assert_allclose(transform_to_matrix(tf.transform) @ od[-1],
                               by_stamp[stamp_to_ns(tf.header.stamp)], atol=1e-6)
    # the same transforms on /tf, each future-dated by nodes.transform_tolerance_s (1 s)
    assert ros.spin_until(lambda: len(on_tf) == len(tfs))
    for plain, msg in zip(tfs, on_tf, strict=True):
        (dated,) = msg.transforms
        assert (dated.header.frame_id, dated.child_frame_id) == ("map", "odom")
        assert stamp_to_ns(dated.header.stamp) == stamp_to_ns(plain.header.stamp) + S
        np.testing.assert_allclose(transform_to_matrix(dated.transform),
                                   transform_to_matrix(plain.transform), atol=1e-12)
    assert node.diag.snapshot()["events"].get("odom_frame_mismatch", 0) == 0
    # every candidate table's integration was timed (received -> its loops in the graph)
    integrate = node.diag.snapshot()["series"]["integrate"]
    assert integrate["n"] == node.diag.snapshot()["inputs"]["lc2/loop_candidates"]
    assert 0.0 < integrate["p50"] <= integrate["max"]
    assert ros.spin_until(lambda: len(paths[-1].poses) == len(node.stage.graph), 5.0)
    status = {tuple(round(v, 2) for v in (m.color.r, m.color.g)) for m in markers[-1].markers}
    assert (0.1, 0.9) in status  # accepted loops are green
    # one segment per loop, in one LINE_LIST marker per status (the last loop's follow on the
    # next path timer)
    assert ros.spin_until(lambda: sum(len(m.points) for m in markers[-1].markers)
                          == 2 * len(node.stage.graph.loops), 5.0)
    assert {m.type for m in markers[-1].markers} == {Marker.LINE_LIST}


def test_candidates_without_keyframe_and_bad_tables_are_dropped(ros: Any) -> None:
    node = _start(ros, **{"keyframe.stamp_tolerance_s": 0.01})
    od_pub = ros.publisher(Odometry, "odom")
    cand_pub = ros.publisher(PointCloud2, "lc2/loop_candidates")
    for i in range(4):
        od_pub.publish(matrix_to_odometry(yaw_matrix(0.0, (0.6 * i, 0, 0)),
                                          make_header(T0 + i * S // 10, "odom"), "base_link"))
    assert ros.spin_until(lambda: node.diag.snapshot()["inputs"].get("odom", 0) == 4)
    assert len(node.stage.graph) == 2  # x = 0, 1.2
    # before the first odometry sample: no keyframe can match
    cand_pub.publish(_table(T0 - 5 * S, [(0.0, 0.0, 1)]))
    # an odometry sample between keyframes, older than the newest one: cannot be inserted
    cand_pub.publish(_table(T0 + S // 10, [(0.0, 0.0, 1)]))
    bad = np.zeros(1, np.dtype([("a", "<f4")]))
    cand_pub.publish(array_to_cloud(bad, make_header(T0, "map")))
    nan = _table(T0, [(np.nan, 0.0, 1)])
    cand_pub.publish(nan)
    assert ros.spin_until(lambda: sum(node.diag.snapshot()["drops"].values()) == 4)
    assert node.diag.snapshot()["drops"] == {"no_keyframe": 2, "malformed_candidates": 1,
                                             "bad_candidate": 1}
    # a stamp between keyframes but after the newest one becomes a keyframe itself
    cand_pub.publish(_table(T0 + 3 * S // 10, [(1.8, 0.0, 2)]))
    assert ros.spin_until(lambda: len(node.stage.graph.loops) == 1)
    assert len(node.stage.graph) == 3
    # a candidate ahead of the odometry waits for it
    decisions = ros.collect(PointCloud2, "lc2/loop_decisions", 10)
    assert ros.spin_until(lambda: node.pub_decisions.get_subscription_count() > 0)
    cand_pub.publish(_table(T0 + 5 * S // 10, [(3.0, 0.0, 3)]))
    assert ros.spin_until(lambda: node.diag.snapshot()["inputs"]["lc2/loop_candidates"] == 6)
    assert len(node.stage.graph.loops) == 1
    ros.spin_until(lambda: False, 0.3)
    assert decisions == []  # not integrated yet: nothing announced
    od_pub.publish(matrix_to_odometry(yaw_matrix(0.0, (3.0, 0, 0)),
                                      make_header(T0 + 5 * S // 10, "odom"), "base_link"))
    assert ros.spin_until(lambda: len(node.stage.graph.loops) == 2)
    assert ros.spin_until(lambda: len(decisions) == 1)
    assert stamp_to_ns(decisions[0].header.stamp) == T0 + 5 * S // 10
    (row,) = cloud_to_array(decisions[0])
    assert (int(row["db_index"]), int(row["keyframe"])) == (3, 3)


def test_odometry_in_other_frames_is_dropped_unless_adopted(ros: Any) -> None:
    # KISS-ICP-style frames against lc2's defaults: dropped and counted
    node = _start(ros, **{"nodes.publish_tf": False})
    assert node.tf is None
    od_pub = ros.publisher(Odometry, "odom")
    frames = [("odom_lidar", "base_link"), ("odom", "lidar"), ("odom", "base_link"), ("", "")]
    for i, (parent, child) in enumerate(frames):
        od_pub.publish(matrix_to_odometry(yaw_matrix(0.0, (0.6 * i, 0, 0)),
                                          make_header(T0 + i * S // 10, parent), child))
    assert ros.spin_until(lambda: node.diag.snapshot()["inputs"].get("odom", 0) == 4)
    assert node.diag.snapshot()["drops"] == {"odom_frame_mismatch": 2}
    assert len(node.stage.graph) == 1  # one keyframe from the two accepted messages
    # adopted: the odometry's own frames are used, and map -> odom names its parent frame
    adopt = _start(ros, **{"nodes.adopt_odom_frames": True})
    od_pub = ros.publisher(Odometry, "odom", subscribers=2)
    corrected = ros.collect(Odometry, "lc2/odom_corrected", 50)
    for i in range(4):
        od_pub.publish(matrix_to_odometry(yaw_matrix(0.0, (0.6 * i, 0, 0)),
                                          make_header(T1 + i * S // 10, "odom_lidar"), "lidar"))
    assert ros.spin_until(lambda: adopt.diag.snapshot()["inputs"].get("odom", 0) == 4)
    assert adopt.diag.snapshot()["drops"] == {}
    assert ros.spin_until(lambda: len(corrected) >= 4)
    assert {m.child_frame_id for m in corrected[-4:]} == {"lidar"}


def test_table_versions_and_layouts_through_the_node(ros: Any) -> None:
    """A table of an unknown layout version is a counted drop; a table recorded before the
    version column (no ``version`` field) is read as version 1 and reaches the graph."""
    node = _start(ros)
    od_pub = ros.publisher(Odometry, "odom")
    cand_pub = ros.publisher(PointCloud2, "lc2/loop_candidates")
    for i in range(2):
        od_pub.publish(matrix_to_odometry(yaw_matrix(0.0, (0.6 * i, 0, 0)),
                                          make_header(T0 + i * S // 10, "odom"), "base_link"))
    assert ros.spin_until(lambda: node.diag.snapshot()["inputs"].get("odom", 0) == 2)
    newer = candidate_table.empty(1)
    newer[0] = (0.0, 0.0, 0.0, np.nan, 0.3, 1, 0, np.nan, candidate_table.VERSION + 1)
    cand_pub.publish(array_to_cloud(newer, make_header(T0, "map")))
    assert ros.spin_until(lambda: sum(node.diag.snapshot()["drops"].values()) == 1)
    assert node.diag.snapshot()["drops"] == {"unknown_table_version": 1}
    assert node.stage.graph.loops == []
    legacy = np.ascontiguousarray(newer[[n for n in newer.dtype.names if n != "version"]])
    cand_pub.publish(array_to_cloud(legacy, make_header(T0, "map")))
    assert ros.spin_until(lambda: len(node.stage.graph.loops) == 1)
    rec = node.stage.graph.loops[0]
    assert (rec.candidate.db_index, rec.candidate.distance) == (1, float(np.float32(0.3)))
    assert node.diag.snapshot()["drops"] == {"unknown_table_version": 1}


def test_save_service_and_resume(ros: Any, tmp_path: Path) -> None:
    path = tmp_path / "graph.npz"
    # this drive has 8 loops: bootstrap after 3 so the saved graph holds accepted loops
    node = _start(ros, **{"nodes.graph_path": str(path), "pose_graph.online_min_loops": 3})
    od_pub = ros.publisher(Odometry, "odom")
    cand_pub = ros.publisher(PointCloud2, "lc2/loop_candidates")
    gt, od = _trajectories(80)
    _drive(ros, node, od_pub, cand_pub, gt, od)
    client = ros.tester.create_client(Trigger, "lc2/save_graph")
    assert client.wait_for_service(timeout_sec=5.0)
    future = client.call_async(Trigger.Request())
    assert ros.spin_until(future.done)
    assert future.result().success and path.is_file(), future.result().message
    accepted = sum(r.status == LoopStatus.ACCEPTED for r in node.stage.graph.loops)
    assert accepted >= 3
    before = node.stage.corrected_keyframes()
    m2o = node.stage.map_to_odom.copy()
    ros.executor.remove_node(node)
    ros.nodes.remove(node)
    node.destroy_node()
    # a restarted node resumes with the same keyframes and accepted loops
    again = _start(ros, **{"nodes.graph_path": str(path), "pose_graph.online_min_loops": 3})
    assert len(again.stage.graph) == len(before)
    assert sum(r.status == LoopStatus.ACCEPTED for r in again.stage.graph.loops) == accepted
    np.testing.assert_allclose(again.stage.corrected_keyframes()[:, :3, 3], before[:, :3, 3],
                               atol=0.5)
    np.testing.assert_allclose(again.stage.map_to_odom[:3, 3], m2o[:3, 3], atol=0.5)
    # odometry from before the saved graph's end is refused; later odometry continues it
    od_pub2 = ros.publisher(Odometry, "odom", subscribers=1)
    od_pub2.publish(matrix_to_odometry(od[10], make_header(T0 + S, "odom"), "base_link"))
    assert ros.spin_until(lambda: again.diag.snapshot()["drops"].get("stamp_backwards") == 1)
    later = yaw_matrix(0.0, (od[-1][0, 3] + 2.0, od[-1][1, 3], 0.0))
    od_pub2.publish(matrix_to_odometry(later, make_header(T0 + 9 * S, "odom"), "base_link"))
    assert ros.spin_until(lambda: len(again.stage.graph) == len(before) + 1)


def test_corrupt_graph_file_is_one_clear_error(rclpy_context: Any, tmp_path: Path) -> None:
    import pytest

    from lc2_core.posegraph.errors import GraphStateError

    path = tmp_path / "graph.npz"
    path.write_bytes(b"not a graph")
    with pytest.raises(GraphStateError, match=str(path)):
        PoseGraphNode(context=rclpy_context,
                      parameter_overrides=[Parameter("nodes.graph_path", value=str(path))])


def test_graph_file_with_reversed_stamps_is_refused(rclpy_context: Any,
                                                    tmp_path: Path) -> None:
    """A readable graph.npz whose content is wrong (here: keyframe stamps reversed, which
    loaded silently before) stops the node with one GraphStateError naming file and array."""
    from lc2_core.config import PoseGraphConfig
    from lc2_core.posegraph.errors import GraphStateError
    from lc2_core.posegraph.online import OnlinePoseGraph

    path = tmp_path / "graph.npz"
    graph = OnlinePoseGraph(PoseGraphConfig())
    for i in range(3):
        graph.add_keyframe(float(i), yaw_matrix(0.0, (float(i), 0.0, 0.0)))
    graph.save(path)
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["stamps"] = arrays["stamps"][::-1].copy()
    with path.open("wb") as fh:
        np.savez(fh, **arrays)
    with pytest.raises(GraphStateError, match=f"{path}: stamps: not increasing"):
        PoseGraphNode(context=rclpy_context,
                      parameter_overrides=[Parameter("nodes.graph_path", value=str(path))])


@pytest.mark.parametrize(("depth", "all_kept"), [(1000, True), (10, False)])
def test_odometry_burst_while_the_node_is_busy(ros: Any, depth: int, all_kept: bool) -> None:
    """200 odometry samples published while the node does not spin (as during a long
    solve): the default odom history keeps them all; a depth of 10 would lose most."""
    node = _start(ros, **{"nodes.odom_qos_depth": depth})
    od_pub = ros.publisher(Odometry, "odom", qos=QoSProfile(depth=500))
    _, od = _trajectories(200)
    for i, pose in enumerate(od):
        od_pub.publish(matrix_to_odometry(pose, make_header(T0 + i * S // 10, "odom"),
                                          "base_link"))
    time.sleep(0.5)  # delivered into the reader's history, nothing taken yet
    ros.spin_until(lambda: node.diag.snapshot()["inputs"].get("odom", 0) >= len(od), 5.0)
    ros.spin_for(0.3)
    got = node.diag.snapshot()["inputs"].get("odom", 0)
    assert got == len(od) if all_kept else got < len(od) // 2


def test_loops_held_across_a_street_get_their_own_marker() -> None:
    """``lc2/loops``: a loop accepted across a straight street only is drawn apart from the
    whole ones (its own LINE_LIST, cyan), every other loop by its status."""
    cand = LoopCandidate(1.0, 0, 3, 1.0, 2.0, 0.0)
    ids = [loop_marker_id(LoopRecord(cand, 0, status, LoopDecision(ok, why, street_yaw=y)))
           for status, ok, why, y in (
               (LoopStatus.PENDING, False, "pending", float("nan")),
               (LoopStatus.ACCEPTED, True, "accepted", float("nan")),
               (LoopStatus.REJECTED, False, "odometry_ambiguous", float("nan")),
               (LoopStatus.ACCEPTED, True, "accepted", 0.5))]
    assert ids == [0, 1, 2, 3]
