"""The four nodes in one process (multi-threaded executor) fed a synthetic drive.

Until the simulator's dataset and a trained model exist, the scene is a small synthetic
street (random buildings and poles along a 150 m road) scanned by projecting its points.
The model is real but untrained, and its disparity branch carries the range branch's
weights; the geotagged database holds the descriptors of the query drive's own scans with
GNSS-like geotags (ground truth + 1 m noise). So retrieval is ideal by construction and
this test checks the suite, not the encoder's place recognition (that is the model's own
evaluation): keyframe selection, projection, encoding, retrieval, iSAM2 with loop
rejection, over real rclpy topics, must turn those loops into a corrected trajectory, and
the nodes must give exactly what the lc2_core stages give offline.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import numpy as np
import pytest
from nav_msgs.msg import Odometry
from sensor_msgs.msg import Image, PointCloud2

from lc2_core.config import Config, ModelConfig, render_yaml
from lc2_core.geometry import yaw_matrix
from lc2_core.posegraph.online import LoopStatus
from lc2_core.sim.street import street_points
from lc2_ros.conversions import (
    array_to_cloud,
    make_header,
    matrix_to_odometry,
    odometry_to_matrix,
    stamp_to_ns,
)

S = 1_000_000_000
T0 = 1_000 * S
XYZ = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4")])


def _gt_pose(x: float, lateral: float) -> np.ndarray:
    return yaw_matrix(0.0, (x, lateral + 0.5 * np.sin(x / 30.0), 1.8))


def _scan(world: np.ndarray, pose: np.ndarray, radius: float = 50.0) -> np.ndarray:
    rel = world - pose[:3, 3].astype(np.float32)
    local = rel[np.einsum("ij,ij->i", rel, rel) < radius * radius] @ pose[:3, :3].astype(
        np.float32)
    out = np.zeros(len(local), XYZ)
    out["x"], out["y"], out["z"] = local[:, 0], local[:, 1], local[:, 2]
    return out


N_SCANS = 150
LATERAL = 1.2


@pytest.fixture(scope="module")
def street_setup(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """World, model (range weights in both branches), and a database of the drive's scans
    geotagged with ground truth + 1 m noise."""
    from lc2_core.database import EncoderInfo, PartData, create_database
    from lc2_core.model import build_model, save_model
    from lc2_core.pipeline import EncoderStage, RangeImageStage

    world = street_points(170.0, poles=True)
    cfg = Config()
    model = build_model(ModelConfig(clusters=16, pca_dim=128, inference="eager", seed=1,
                                    threads=1))
    model.disparity_encoder.load_state_dict(model.range_encoder.state_dict())
    root = tmp_path_factory.mktemp("street")
    model_dir = save_model(model, root / "model")
    ri, enc = RangeImageStage(cfg), EncoderStage(cfg, model)
    rng = np.random.default_rng(7)
    desc, geo = [], np.full((N_SCANS, 8), np.nan)
    for i in range(N_SCANS):
        pose = _gt_pose(float(i), LATERAL)
        pts = _scan(world, pose)
        # the database holds the crop at the camera yaw (row 0 of a query)
        desc.append(enc.encode_range(ri.project(np.stack([pts[c] for c in "xyz"], 1)))[0])
        geo[i, 4:7] = pose[:3, 3] + rng.normal(0.0, 1.0, 3) * [1.0, 1.0, 0.0]
        geo[i, 7] = 0.0
    part = PartData("map", "test street", np.stack(desc).astype(np.float32), geo,
                    [f"m{i}" for i in range(N_SCANS)])
    create_database(root / "db", part, EncoderInfo.of(model, "disparity"), None)
    cfg = dataclasses.replace(
        cfg, model=dataclasses.replace(cfg.model, weights=str(model_dir), inference="eager",
                                       threads=1),
        database=dataclasses.replace(cfg.database, path=str(root / "db")),
        retrieval=dataclasses.replace(cfg.retrieval, top_k=1),
        # one straight street: the odometry-consistency gate would hold every loop back (it
        # needs a turn; tested in test_pg_consistency), here the plumbing is tested
        pose_graph=dataclasses.replace(cfg.pose_graph, consistency_gate=False),
        # the pose graph in-process: the tests read its stage and compare it exactly
        nodes=dataclasses.replace(cfg.nodes, points_sensor_qos=False, qos_depth=50,
                                  pose_graph_solver="inline"))
    params = root / "params.yaml"
    params.write_text(render_yaml(cfg))
    return {"world": world, "params": params}


def test_four_nodes_in_one_process_correct_the_drift(street_setup: dict[str, Any],
                                                     ros_harness: Any) -> None:
    import rclpy
    from rclpy.context import Context

    from lc2_ros.launcher import create_nodes, ros_arguments

    ctx = Context()
    ns = f"/lc2test_integration_{os.getpid()}"
    rclpy.init(args=["test", *ros_arguments(street_setup["params"], (), ["-r", f"__ns:={ns}"])],
               context=ctx)
    ros = ros_harness(ctx, threads=4, namespace=ns)
    try:
        nodes = {n.get_name(): ros.add(n) for n in create_nodes(ctx)}
        images = ros.collect(Image, "lc2/range_image", 50)
        descs = ros.collect(Image, "lc2/descriptor", 50)
        cands = ros.collect(PointCloud2, "lc2/loop_candidates", 50)
        corrected = ros.collect(Odometry, "lc2/odom_corrected", 500)
        pc = ros.publisher(PointCloud2, "points", 50)
        od = ros.publisher(Odometry, "odom", 50, subscribers=2)
        world = street_setup["world"]
        ri = nodes["range_image_node"].diag
        n = N_SCANS
        gt, odo, scans = [], [], []
        yaw, pos = 0.0, np.zeros(3)
        for i in range(n):
            g = _gt_pose(float(i), LATERAL)
            if i:
                step = np.linalg.inv(gt[-1]) @ g
                yaw += 0.003
                rot = yaw_matrix(yaw)
                pos = pos + rot[:3, :3] @ (step[:3, 3] * 1.02)
            gt.append(g)
            o = yaw_matrix(yaw, tuple(pos + gt[0][:3, 3]))
            odo.append(o)
            stamp = T0 + i * S // 10
            scans.append(_scan(world, g))
            pc.publish(array_to_cloud(scans[-1], make_header(stamp, "os_lidar")))
            od.publish(matrix_to_odometry(o, make_header(stamp, "odom"), "base_link"))
            assert ros.spin_until(lambda i=i: ri.snapshot()["inputs"].get("odom", 0) > i
                                  and ri.snapshot()["inputs"].get("points", 0) > i)
        selector = nodes["range_image_node"].stage.selector
        # the last handlers may still run: wait for every keyframe, then for the pipeline
        assert ros.spin_until(lambda: selector.count == n and len(corrected) == n, 30.0)
        assert ros.spin_until(lambda: len(cands) == len(images) == 30, timeout=30.0), \
            {k: v.diag.snapshot() for k, v in nodes.items()}
        assert len(descs) == 30  # keyframes every 1 m = every scan, queries every 5 m
        for name, node in nodes.items():
            assert node.diag.snapshot()["drops"] == {}, name
        pg = nodes["pose_graph_node"].stage.graph
        accepted = sum(r.status == LoopStatus.ACCEPTED for r in pg.loops)
        by_stamp = {stamp_to_ns(m.header.stamp): odometry_to_matrix(m)[:3, 3] for m in corrected}
        c = np.stack([by_stamp[T0 + i * S // 10] for i in range(n)])
        g = np.stack([p[:3, 3] for p in gt])
        o = np.stack([p[:3, 3] for p in odo])
        ate_odom = float(np.sqrt(np.mean(np.sum((o - g) ** 2, 1))))
        ate_corr = float(np.sqrt(np.mean(np.sum((c - g) ** 2, 1))))
        print(f"ATE odometry {ate_odom:.2f} m, corrected {ate_corr:.2f} m, "
              f"{accepted}/{len(pg.loops)} loops accepted")
        assert accepted >= 10
        assert ate_corr < ate_odom
        _same_as_offline(street_setup, scans, odo, images, descs, cands)
    finally:
        ros.close()
        ctx.try_shutdown()


def _same_as_offline(setup: dict[str, Any], scans: list[np.ndarray], odo: list[np.ndarray],
                     images: list[Any], descs: list[Any], cands: list[Any]) -> None:
    """The lc2_core stages fed the same data in stamp order give the nodes' outputs."""
    from lc2_core.config import load_config
    from lc2_core.msgs import cloud_to_array, image_to_array
    from lc2_core.pipeline import EncoderStage, RangeImageStage, RetrievalStage

    cfg = load_config(setup["params"])
    ri, enc, ret = RangeImageStage(cfg), EncoderStage(cfg), RetrievalStage(cfg)
    offline = []
    for i, (scan, pose) in enumerate(zip(scans, odo, strict=True)):
        stamp = T0 + i * S // 10
        xyz = np.stack([scan[c] for c in "xyz"], 1)
        offline += ri.on_scan(stamp, xyz, None, "os_lidar") + ri.on_odom(stamp, pose)
        ret.on_odom(stamp, pose)  # the retrieval node takes the odometry too (sequence)
    online = sorted(images, key=lambda m: stamp_to_ns(m.header.stamp))
    assert [r.scan_stamp_ns for r in offline] == [stamp_to_ns(m.header.stamp) for m in online]
    for res, img in zip(offline, online, strict=True):
        np.testing.assert_array_equal(res.image, image_to_array(img))
    by_stamp = {stamp_to_ns(m.header.stamp): image_to_array(m) for m in descs}
    table = {stamp_to_ns(m.header.stamp): cloud_to_array(m) for m in cands}
    for res in offline:
        d = enc.encode_range(res.image)
        np.testing.assert_allclose(by_stamp[res.scan_stamp_ns], d, atol=1e-6)
        assert [c.db_index for c in ret.query(d, res.scan_stamp_ns)] == list(
            table[res.scan_stamp_ns]["db_index"])
