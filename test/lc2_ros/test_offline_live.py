"""Offline == live: ``lc2 offline`` and ``lc2 launch`` + ``lc2 replay`` (outputs collected
by ``lc2 record`` and the pose graph the node saves at shutdown) on the same short
synthetic bag give the same keyframes, candidates and accepted loops, and trajectories
equal within a small tolerance.

The database holds the range descriptors of the replayed session's own scans at its image
instants, so retrieval finds revisited places whatever the shipped model's training and
the run has accepted loops to compare.

Its retrieval finds true loops only, so the odometry-consistency gate has nothing to refuse;
:func:`test_gate_decisions_live_equal_offline` checks the gate's decisions on a stream with
false loops: the pose-graph node over ROS, the same core offline and the batch solve, on a
turning drive.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from lc2_core.config import config_from_dict
from lc2_core.errors import Lc2Error

TINY = {
    "sensor": {"preset": "vlp-16", "columns": 512},
    "sim": {"blocks_x": 2, "blocks_y": 2, "route_length_m": 150.0, "sessions": ["night"],
            "odom_heading_error_deg": 4.0, "image_spacing_m": 2.0, "write_png": False},
    "model": {"inference": "eager", "threads": 1},
    # with the default 3, the bootstrap took a GNSS-outlier geotag near the start together
    # with two true loops, and every later true loop failed the test (ATE 58 m)
    # a 150 m route: bootstrap on loops 30 m apart (default 100 m, which under load put the
    # live bootstrap after the last odometry sample)
    "pose_graph": {"online_min_loops": 5, "online_min_span_m": 30.0},
    # loops registered to their images (the retrieval node also takes lc2/range_image)
    "registration": {"enabled": True},
}


@pytest.mark.timeout(240)
def test_offline_equals_live(self_database, own_ros_domain: int, tmp_path: Path) -> None:
    from lc2_core.demo import live_run_folder
    from lc2_core.offline import BagInput, run_offline
    from lc2_core.sim import simulate
    from lc2_ros.demo import run_live

    cfg = config_from_dict(TINY)
    simulate(cfg, tmp_path / "ds", progress=False)
    db = self_database(tmp_path / "ds", "night", cfg, tmp_path / "db")
    cfg = config_from_dict({**TINY, "database": {"path": str(db)}})
    bag = tmp_path / "ds" / "night" / "bag"

    off = run_offline(BagInput(bag), cfg, tmp_path / "offline", progress=False)
    try:
        live_out = run_live(cfg, bag, db, tmp_path / "live", rate=4.0, start_timeout_s=90.0,
                            drain_timeout_s=60.0, expect_all=True)
    except Lc2Error as exc:  # show what the processes said
        logs = sorted((tmp_path / "live").rglob("*.log"))
        pytest.fail(f"{exc}\n" + "\n".join(f"--- {p.name}\n{p.read_text()[-1500:]}"
                                           for p in logs))
    live = live_run_folder(cfg, bag, live_out, tmp_path / "live_run")

    # every message went through: all delivered, no drops in any node
    c = live.counts
    assert c["sent_odom"] == c["received_odom_range_image"] == c["received_odom_pose_graph"] \
        == off.counts["odom"] == len(off.odom)
    assert c["sent_points"] == c["received_points"] == off.counts["scans"]
    assert live.drops == {}
    # same keyframes (the pose graph's), same queries, same candidates
    assert len(off.keyframes) > 50
    np.testing.assert_array_equal(live.keyframes.stamps, off.keyframes.stamps)
    assert [q[1] for q in live.queries] == [q[1] for q in off.queries]
    assert [(round(c.query_stamp, 6), c.db_index, c.rank) for c in live.candidates] == \
        [(round(c.query_stamp, 6), c.db_index, c.rank) for c in off.candidates]
    np.testing.assert_allclose([c.distance for c in live.candidates],
                               [c.distance for c in off.candidates], atol=1e-4)
    # the same registered targets (with this 16-beam LiDAR 7 of the 26 best matches pass
    # the fit's checks: sparse scans score worse)
    assert off.counts["registration.ok"] >= 3
    np.testing.assert_allclose([c.xyz for c in live.candidates],
                               [c.xyz for c in off.candidates], atol=1e-6)
    # same accepted loops, same verdicts
    assert len(off.accepted) >= 5
    assert [(r.keyframe, r.candidate.db_index, r.status) for r in live.loops] == \
        [(r.keyframe, r.candidate.db_index, r.status) for r in off.loops]
    # final corrected keyframes within 5 cm (iSAM2's update order follows the live message
    # timing)
    err = np.linalg.norm(live.keyframes_corrected.positions - off.keyframes_corrected.positions,
                         axis=1)
    assert err.max() < 0.05
    np.testing.assert_array_equal(live.corrected.stamps, off.corrected.stamps)
    # the corrected odometry stream follows the live timing: the node applies each loop
    # update when retrieval delivers it, a few odometry samples later than the offline run,
    # and iSAM2's intermediate estimates depend on that order (seen: 1-37 cm apart at the
    # last sample while the final graphs agree within 5 cm). So the last live sample must
    # carry most of the offline correction, which here moves the pose by metres.
    # a stock tf subscriber (the recorder, with the tf2_msgs that `make` built) got every
    # map -> odom on /tf from the launched nodes, future-dated by transform_tolerance_s
    from lc2_core.bagio import Bag

    with Bag(live_out.recording) as rec:
        plain = [m.payload for m in rec.messages(["/lc2/map_to_odom"])]
        on_tf = [m.payload.transforms for m in rec.messages(["/tf"])]
    assert len(plain) > 10 and len(on_tf) == len(plain)
    tol_ns = round(cfg.nodes.transform_tolerance_s * 1e9)
    for a, (b,) in zip(plain, on_tf, strict=True):
        assert (b.header.frame_id, b.child_frame_id) == ("map", "odom")
        assert (b.header.stamp.sec * 10**9 + b.header.stamp.nanosec
                == a.header.stamp.sec * 10**9 + a.header.stamp.nanosec + tol_ns)
        assert (b.transform.translation.x, b.transform.rotation.w) == \
            (a.transform.translation.x, a.transform.rotation.w)
    last_l, last_o = live.corrected.poses[-1], off.corrected.poses[-1]
    moved = np.linalg.norm(last_o[:3, 3] - off.odom.poses[-1][:3, 3])
    assert moved > 1.0
    assert np.linalg.norm(last_l[:3, 3] - last_o[:3, 3]) < 0.25 * moved
    cos = (np.trace(last_l[:3, :3].T @ last_o[:3, :3]) - 1.0) / 2.0
    assert np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) < 2.0


@pytest.mark.timeout(120)
def test_gate_decisions_live_equal_offline(ros, staircase) -> None:
    """With the odometry-consistency gate on, the pose-graph node (over ROS, its core in the
    worker process: ``nodes.pose_graph_solver: process``) and the same core fed the same
    messages offline make the same decision on every loop of a 50 % random-false stream on
    a turning drive, and both agree with the batch solve on the same candidates (the gate
    refuses the false loops in all three). The graphs are compared at the end (the node's
    view, after every queued input): the corrected odometry the node published at a message
    used the solution known then, one or more inputs behind with the worker."""
    from nav_msgs.msg import Odometry
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import PointCloud2

    from lc2_core import candidate_table
    from lc2_core.pipeline import PoseGraphStage
    from lc2_core.posegraph import GeotagLoop, build_geotag_graph, solve
    from lc2_core.posegraph.adversarial import adversarial_candidates
    from lc2_ros.conversions import array_to_cloud, make_header, matrix_to_odometry
    from lc2_ros.pose_graph_node import PoseGraphNode

    gt, odom = staircase(420)
    rng = np.random.default_rng(1)
    db_gt = gt[::5, :3, 3] + rng.normal(0, 1.5, (len(gt[::5]), 3)) * [1, 1, 0]
    tags = db_gt + rng.normal(0, 2.5, db_gt.shape)
    q = np.arange(3, len(gt), 5)
    t0_ns, step_ns = 100 * 10**9, 10**8
    cands = adversarial_candidates("random", (t0_ns + q * step_ns) * 1e-9, gt[q, :3, 3],
                                   db_gt, tags, false_ratio=0.5, seed=2)
    by_stamp = {round(c.query_stamp * 1e9): c for c in cands}

    node = ros.add(PoseGraphNode(context=ros.context, namespace=ros.ns, parameter_overrides=[
        Parameter("nodes.log_throttle_s", value=60.0),
        Parameter("nodes.pose_graph_solver", value="process")]))
    assert node.cfg.pose_graph.consistency_gate  # the shipped default
    od_pub = ros.publisher(Odometry, "odom")
    cand_pub = ros.publisher(PointCloud2, "lc2/loop_candidates")
    offline = PoseGraphStage(node.cfg)
    inputs = node.diag.snapshot
    for i, pose in enumerate(odom):
        stamp = t0_ns + i * step_ns
        od_pub.publish(matrix_to_odometry(pose, make_header(stamp, "odom"), "base_link"))
        assert ros.spin_until(lambda w=i + 1: inputs()["inputs"].get("odom", 0) >= w)
        offline.on_odom(stamp, pose)
        if (c := by_stamp.get(stamp)) is not None:
            table = candidate_table.empty(1)
            table[0] = (c.x, c.y, c.z, np.nan, 0.3, c.db_index, 0, np.nan, candidate_table.VERSION)
            n = inputs()["inputs"].get("lc2/loop_candidates", 0)
            cand_pub.publish(array_to_cloud(table, make_header(stamp, "map")))
            assert ros.spin_until(lambda n=n: inputs()["inputs"].get(
                "lc2/loop_candidates", 0) > n)
            offline.on_candidates(stamp, [dataclasses.replace(c, distance=0.3)])
    assert node.diag.snapshot()["drops"] == {}

    def decisions(graph) -> list[tuple[int, int, int, str]]:
        return [(r.keyframe, r.candidate.db_index, r.status, r.decision.reason)
                for r in graph.loops]

    view = node.view()  # the worker's graph once it has served every input
    live = decisions(view)
    assert len(live) == len(cands) and live == decisions(offline.graph)
    np.testing.assert_array_equal(view.stamps, offline.graph.stamps)
    np.testing.assert_allclose(view.poses[:, :3, 3], offline.corrected_keyframes()[:, :3, 3],
                               atol=1e-6)
    truth = np.array([np.linalg.norm(gt[i, :2, 3] - db_gt[c.db_index, :2]) <= 15.0
                      for i, c in zip(q, cands, strict=True)])
    accepted = np.array([s == 1 for _, _, s, _ in live])
    # measured: all 42 true loops accepted, all 42 false ones refused by the gate
    assert truth.sum() >= 40 and accepted[truth].mean() >= 0.9 and not accepted[~truth].any()
    assert {why for _, _, s, why in live if s == 2} <= {"odometry_inconsistent",
                                                       "odometry_ambiguous"}
    # the batch evaluation (lc2 eval loops' solve) of the same candidates: the same set
    kf = view.stamps
    loops = [GeotagLoop(int(np.argmin(np.abs(kf - c.query_stamp))), c.db_index, c.xyz)
             for c in cands]
    batch = solve(build_geotag_graph(odom[np.round((kf * 1e9 - t0_ns) / step_ns).astype(int)],
                                     loops, node.cfg.pose_graph), node.cfg.pose_graph)
    np.testing.assert_array_equal(batch.accepted, accepted)
