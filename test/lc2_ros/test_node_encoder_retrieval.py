"""encoder_node and retrieval_node against a live graph, with a real (tiny) model and DB."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rclpy.parameter import Parameter
from sensor_msgs.msg import Image, PointCloud2

from lc2_core import candidate_table
from lc2_core.config import Config, ModelConfig
from lc2_core.database import DatabaseError
from lc2_core.errors import Lc2Error
from lc2_core.msgs import cloud_to_array, image_to_array
from lc2_core.pipeline import EncoderStage, RetrievalStage
from lc2_ros.conversions import array_to_image, make_header
from lc2_ros.encoder_node import EncoderNode
from lc2_ros.retrieval_node import ODOM_WAIT_S, RetrievalNode

S = 1_000_000_000


def _range_image(seed: int = 0, shape: tuple[int, int] = (64, 1024)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = rng.uniform(2.0, 40.0, shape).astype(np.float32)
    img[rng.random(shape) < 0.2] = 0.0
    return img


def _params(model: Path, db: Path | None = None, **over: Any) -> list[Parameter]:
    vals = {"model.weights": str(model), "model.inference": "eager",
            "nodes.log_throttle_s": 60.0, **over}
    if db is not None:
        vals["database.path"] = str(db)
    return [Parameter(k, value=v) for k, v in vals.items()]


def _cfg(model: Path, db: Path | None = None) -> Config:
    cfg = Config()
    return dataclasses.replace(
        cfg, model=dataclasses.replace(cfg.model, weights=str(model), inference="eager"),
        database=dataclasses.replace(cfg.database, path=str(db or "")))


def test_encoder_node_descriptors_equal_the_core(ros: Any, tiny_model_dir: Path) -> None:
    ros.add(EncoderNode(context=ros.context, namespace=ros.ns,
        parameter_overrides=_params(tiny_model_dir, **{"retrieval.query_jitter_deg": 5.0})))
    out = ros.collect(Image, "lc2/descriptor")
    pub = ros.publisher(Image, "lc2/range_image")
    img = _range_image()
    pub.publish(array_to_image(img, make_header(7 * S + 5, "os_lidar"), "32FC1"))
    assert ros.spin_until(lambda: len(out) == 1)
    msg = out[0]
    # one row per FoV crop (query_crops 2: ahead and behind; query_jitter_deg 5: each +- 5 deg)
    assert (msg.encoding, msg.height, msg.width) == ("32FC1", 6, 64)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (7, 5)
    assert msg.header.frame_id == "os_lidar"
    cfg = _cfg(tiny_model_dir)
    stage = EncoderStage(dataclasses.replace(
        cfg, retrieval=dataclasses.replace(cfg.retrieval, query_jitter_deg=5.0)))
    ref = stage.encode_range(img)
    np.testing.assert_allclose(image_to_array(msg), ref, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(ref, axis=1), 1.0, atol=1e-5)
    # row k is the crop at the camera yaw + 0, 5, -5, 180, 185, 175 deg
    model = stage.model
    for k, off in enumerate((0.0, 5.0, -5.0, 180.0, 185.0, 175.0)):
        one = model.range_encoder.encode(model.prepare_range(img, stage.lidar, stage.camera,
                                                             off)[None])[0]
        np.testing.assert_allclose(ref[k], one, atol=1e-6)
    assert np.abs(ref[0] - ref[3]).max() > 1e-3


@pytest.mark.parametrize(("case", "reason"), [("mono8", "wrong_encoding"),
                                              ("size", "wrong_image_size"),
                                              ("short_data", "malformed_image")])
def test_encoder_node_drops_bad_images(ros: Any, tiny_model_dir: Path, case: str,
                                       reason: str) -> None:
    node = ros.add(EncoderNode(context=ros.context, namespace=ros.ns,
        parameter_overrides=_params(tiny_model_dir)))
    out = ros.collect(Image, "lc2/descriptor")
    pub = ros.publisher(Image, "lc2/range_image")
    header = make_header(S, "os_lidar")
    if case == "mono8":
        bad = array_to_image(np.zeros((64, 1024), np.uint8), header)
    elif case == "size":
        bad = array_to_image(_range_image(shape=(32, 512)), header, "32FC1")
    else:
        bad = array_to_image(_range_image(), header, "32FC1")
        bad.data = bytes(bad.data)[:-4]
    pub.publish(bad)
    pub.publish(bad)
    assert ros.spin_until(lambda: node.diag.snapshot()["drops"].get(reason) == 2)
    pub.publish(array_to_image(_range_image(), header, "32FC1"))
    assert ros.spin_until(lambda: len(out) == 1)


def test_encoder_node_camera_queries(ros: Any, tiny_model_dir: Path) -> None:
    ros.add(EncoderNode(context=ros.context, namespace=ros.ns,
        parameter_overrides=_params(
        tiny_model_dir, **{"nodes.camera_queries": True})))
    out = ros.collect(Image, "lc2/descriptor")
    pub = ros.publisher(Image, "camera/disparity")
    disp = np.random.default_rng(1).uniform(0.05, 1.0, (48, 64)).astype(np.float32)
    pub.publish(array_to_image(disp, make_header(S, "camera"), "32FC1"))
    assert ros.spin_until(lambda: len(out) == 1)
    ref = EncoderStage(_cfg(tiny_model_dir)).encode_disparity(disp)
    np.testing.assert_allclose(image_to_array(out[0])[0], ref, atol=1e-6)


def test_encoder_warmup_selects_paths_for_the_query_batch(tiny_model_dir: Path) -> None:
    """``auto`` times the paths per batch shape: the warm-up covers a query's crops, so the
    first real range image does not pay for the selection."""
    cfg = _cfg(tiny_model_dir)
    for crops, jitter, batch in ((3, 0.0, 3), (2, 5.0, 6)):
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, inference="auto"),
                                  retrieval=dataclasses.replace(
                                      cfg.retrieval, query_crops=crops, query_jitter_deg=jitter))
        stage = EncoderStage(cfg)
        stage.warmup()
        h, w = stage.model.input_shape
        assert set(stage.model.range_encoder._paths) == {(batch, h, w)}
        assert (1, h, w) in stage.model.disparity_encoder._paths
        assert stage.encode_range(np.full((16, 512), 8.0, np.float32)).shape[0] == batch


def test_encoder_node_missing_model_is_one_clear_error(rclpy_context: Any,
                                                       tmp_path: Path) -> None:
    with pytest.raises(Lc2Error, match=f"model directory {tmp_path / 'nope'} does not exist"):
        EncoderNode(context=rclpy_context, parameter_overrides=_params(tmp_path / "nope"))


def test_retrieval_node_candidates_table(ros: Any, tiny_model_dir: Path,
                                         tiny_database: Path) -> None:
    node = ros.add(RetrievalNode(context=ros.context, namespace=ros.ns,
        parameter_overrides=_params(
        tiny_model_dir, tiny_database, **{"retrieval.top_k": 3})))
    out = ros.collect(PointCloud2, "lc2/loop_candidates")
    pub = ros.publisher(Image, "lc2/descriptor")
    db = node.stage.db
    query = db.descriptors[17] + 0.01 * db.descriptors[3]
    query = (query / np.linalg.norm(query)).astype(np.float32)
    pub.publish(array_to_image(query.reshape(1, -1), make_header(9 * S, "os_lidar"), "32FC1"))
    assert ros.spin_until(lambda: len(out) == 1)
    msg = out[0]
    assert msg.header.frame_id == "map" and msg.header.stamp.sec == 9
    table = cloud_to_array(msg)
    assert [f.name for f in msg.fields] == ["x", "y", "z", "yaw", "distance", "db_index",
                                            "rank", "across", "version"]
    assert (table["version"] == candidate_table.VERSION).all()
    assert np.isnan(table["across"]).all()  # registration is off
    assert table.shape == (3,)
    assert table["db_index"][0] == 17 and list(table["rank"]) == [0, 1, 2]
    assert table["x"][0] == pytest.approx(34.0) and table["y"][0] == pytest.approx(1.0)
    ref = RetrievalStage(dataclasses.replace(
        _cfg(tiny_model_dir, tiny_database),
        retrieval=dataclasses.replace(Config().retrieval, top_k=3))).query(query)
    assert list(table["db_index"]) == [c.db_index for c in ref]
    np.testing.assert_allclose(table["distance"], [c.distance for c in ref], rtol=1e-6)


def test_retrieval_node_ranks_by_the_nearest_row(ros: Any, tiny_model_dir: Path,
                                                 tiny_database: Path) -> None:
    """A query of two crops: each database entry meets it through its nearer crop."""
    node = ros.add(RetrievalNode(context=ros.context, namespace=ros.ns,
        parameter_overrides=_params(
        tiny_model_dir, tiny_database, **{"retrieval.top_k": 4})))
    out = ros.collect(PointCloud2, "lc2/loop_candidates")
    pub = ros.publisher(Image, "lc2/descriptor")
    db = node.stage.db
    rows = np.stack([db.descriptors[30], db.descriptors[17]]).astype(np.float32)
    pub.publish(array_to_image(rows, make_header(3 * S, "os_lidar"), "32FC1"))
    assert ros.spin_until(lambda: len(out) == 1)
    table = cloud_to_array(out[0])
    # both exact matches first (distance 0), then the nearest others of either row
    assert sorted(table["db_index"][:2]) == [17, 30]
    np.testing.assert_allclose(table["distance"][:2], 0.0, atol=1e-3)
    d = np.linalg.norm(db.descriptors[:, None] - rows[None], axis=-1).min(1)
    d[[17, 30]] = np.inf
    assert list(table["db_index"][2:]) == list(np.argsort(d)[:2])
    assert list(table["rank"]) == [0, 1, 2, 3]


def test_retrieval_node_drops_wrong_descriptors_and_keeps_serving(
        ros: Any, tiny_model_dir: Path, tiny_database: Path) -> None:
    node = ros.add(RetrievalNode(context=ros.context, namespace=ros.ns,
        parameter_overrides=_params(
        tiny_model_dir, tiny_database)))
    out = ros.collect(PointCloud2, "lc2/loop_candidates")
    pub = ros.publisher(Image, "lc2/descriptor")
    header = make_header(S, "os_lidar")
    pub.publish(array_to_image(np.ones((1, 63), np.float32), header, "32FC1"))
    pub.publish(array_to_image(np.ones((65, 64), np.float32), header, "32FC1"))
    pub.publish(array_to_image(np.full((1, 64), np.nan, np.float32), header, "32FC1"))
    pub.publish(array_to_image(np.ones((1, 64), np.float64), header, "64FC1"))
    assert ros.spin_until(lambda: sum(node.diag.snapshot()["drops"].values()) == 4)
    assert node.diag.snapshot()["drops"] == {"wrong_descriptor_dim": 2, "bad_descriptor": 1,
                                             "wrong_encoding": 1}
    # a database path that does not exist, set at run time: refused, the old one stays
    res = node.set_parameters([Parameter("database.path", value="/nonexistent/db")])[0]
    assert not res.successful and "/nonexistent/db" in res.reason
    assert node.diag.snapshot()["drops"]["bad_parameter"] == 1
    res = node.set_parameters([Parameter("retrieval.top_k", value=2)])[0]
    assert res.successful
    good = node.stage.db.descriptors[5]
    pub.publish(array_to_image(good.reshape(1, -1), header, "32FC1"))
    assert ros.spin_until(lambda: len(out) == 1)
    assert list(cloud_to_array(out[0])["db_index"][:1]) == [5] and out[0].width == 2


def test_retrieval_node_missing_database_is_one_clear_error(
        rclpy_context: Any, tiny_model_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(DatabaseError, match=str(tmp_path / "missing")):
        RetrievalNode(context=rclpy_context,
                      parameter_overrides=_params(tiny_model_dir, tmp_path / "missing"))
    with pytest.raises(DatabaseError, match=r"database\.path is not set"):
        RetrievalNode(context=rclpy_context, parameter_overrides=_params(tiny_model_dir))


def test_retrieval_refuses_database_of_another_encoder(
        rclpy_context: Any, tiny_database: Path, tmp_path: Path) -> None:
    from lc2_core.model import build_model, save_model

    other = save_model(build_model(ModelConfig(clusters=8, pca_dim=64, seed=99)),
                       tmp_path / "other")
    with pytest.raises(DatabaseError, match="built with encoder"):
        RetrievalNode(context=rclpy_context, parameter_overrides=_params(other, tiny_database))


def _walls(across: float = 0.0) -> np.ndarray:
    """Bird's-eye points of a street (facades at y = +7 / -6 with gaps, two parked cars),
    shifted by ``across`` in y."""
    xs = np.arange(2.0, 38.0, 0.2)
    left = xs[(xs < 12) | (xs > 17)]
    right = xs[(xs < 22) | (xs > 26)]
    cars = [np.c_[np.arange(x0, x0 + 4.4, 0.2), np.full(22, y0)] for x0, y0 in ((6, 4.3),
                                                                                  (28, -4.4))]
    pts = np.concatenate([np.c_[left, np.full(len(left), 7.0)],
                          np.c_[right, np.full(len(right), -6.0)], *cars])
    return pts + np.array([0.0, across])


def _street_scan_image(across: float) -> np.ndarray:
    """The range image of a LiDAR 1.8 m above a road, ``across`` metres left of the
    street's camera line: the walls extruded 0.7-3.5 m above the road, plus the road."""
    from lc2_core.projection import project
    from lc2_core.sensors import preset

    walls = _walls(-across)
    z = np.arange(0.7, 3.6, 0.1) - 1.8
    pts = np.concatenate([np.c_[np.repeat(walls, len(z), 0), np.tile(z, len(walls))]])
    g = np.random.default_rng(0).uniform(-20, 20, (20000, 2))
    pts = np.concatenate([pts, np.c_[g, np.full(len(g), -1.8)]])
    return project(pts, preset("os1-64")).range


@pytest.fixture(scope="module")
def street_database(tiny_model_dir: Path, tiny_database_builder: Any,
                    tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 10-entry database whose images all store the street's structure points."""
    st = np.full((10, 1500, 2), np.nan, np.float16)
    w = _walls()
    st[:, :len(w)] = w
    return tiny_database_builder(tiny_model_dir, tmp_path_factory.mktemp("street") / "db", 10,
                                 seed=1, spacing_m=5.0, y_m=0.0, structure=st)


def test_retrieval_node_registers_loops(ros: Any, tiny_model_dir: Path,
                                        street_database: Path) -> None:
    """With registration on, the best candidate's target moves across the image's view by
    the measured offset (equal to the core's), and the outcomes are counted."""
    node = ros.add(RetrievalNode(context=ros.context, namespace=ros.ns,
        parameter_overrides=_params(tiny_model_dir, street_database,
                                    **{"retrieval.top_k": 2, "registration.enabled": True,
                                       "registration.wait_s": 3.0})))
    assert node.stage.registers
    out = ros.collect(PointCloud2, "lc2/loop_candidates")
    ranges = ros.publisher(Image, "lc2/range_image")
    desc = ros.publisher(Image, "lc2/descriptor")
    rng_img = _street_scan_image(1.5)
    query = node.stage.db.descriptors[4].reshape(1, -1).astype(np.float32)
    ranges.publish(array_to_image(rng_img, make_header(7 * S, "os_lidar"), "32FC1"))
    assert ros.spin_until(lambda: node.diag.snapshot()["inputs"].get("lc2/range_image") == 1)
    desc.publish(array_to_image(query, make_header(7 * S, "os_lidar"), "32FC1"))
    # a descriptor whose range image never came: not registered, counted
    desc.publish(array_to_image(query, make_header(8 * S, "os_lidar"), "32FC1"))
    assert ros.spin_until(lambda: len(out) == 2)
    first, second = (cloud_to_array(m) for m in out)
    assert first["db_index"][0] == 4 and first["across"][0] == pytest.approx(1.5, abs=0.3)
    assert first["y"][0] == pytest.approx(first["across"][0], abs=1e-5)  # heading 0: +y
    assert first["x"][0] == pytest.approx(20.0)
    assert np.isnan(first["across"][1])  # rank 1 >= pose_graph.loop_top_k: never a loop
    assert np.isnan(second["across"]).all() and second["y"][0] == 0.0
    assert node.diag.snapshot()["events"] == {"registration.ok": 1,
                                              "registration.no_scan": 1}
    # the descriptor before its range image (they come from different nodes): it waits
    desc.publish(array_to_image(query, make_header(9 * S, "os_lidar"), "32FC1"))
    assert ros.spin_until(lambda: node.diag.snapshot()["inputs"].get("lc2/descriptor") == 3)
    ranges.publish(array_to_image(rng_img, make_header(9 * S, "os_lidar"), "32FC1"))
    assert ros.spin_until(lambda: len(out) == 3)
    third = cloud_to_array(out[2])
    assert out[2].header.stamp.sec == 9 and third["across"][0] == first["across"][0]
    cfg = _cfg(tiny_model_dir, street_database)
    cfg = dataclasses.replace(cfg, registration=dataclasses.replace(cfg.registration,
                                                                    enabled=True),
                              retrieval=dataclasses.replace(cfg.retrieval, top_k=2))
    stage = RetrievalStage(cfg)
    ref, regs = stage.register(stage.query(query), rng_img)
    assert first["y"][0] == pytest.approx(ref[0].xyz[1]) and regs[1] is None


def test_retrieval_node_without_structure_does_not_register(
        ros: Any, tiny_model_dir: Path, tiny_database: Path) -> None:
    node = ros.add(RetrievalNode(context=ros.context, namespace=ros.ns,
        parameter_overrides=_params(tiny_model_dir, tiny_database,
                                    **{"registration.enabled": True})))
    assert not node.stage.registers


def test_nodes_refuse_sparse_images_and_non_unit_descriptors(
        ros: Any, tiny_model_dir: Path, tiny_database: Path) -> None:
    """An all-zero range image sends no query (encoder: ``sparse_range_image``); a true
    descriptor x100 or all 3e38 is not scored (retrieval: ``descriptor_not_unit``) - before,
    both reached the search and x100 matched arbitrary entries at distance 0.0."""
    enc = ros.add(EncoderNode(context=ros.context, namespace=ros.ns,
                              parameter_overrides=_params(tiny_model_dir)))
    ret = ros.add(RetrievalNode(context=ros.context, namespace=ros.ns,
                                parameter_overrides=_params(tiny_model_dir, tiny_database)))
    descs = ros.collect(Image, "lc2/descriptor")
    out = ros.collect(PointCloud2, "lc2/loop_candidates")
    ranges = ros.publisher(Image, "lc2/range_image")
    header = make_header(S, "os_lidar")
    ranges.publish(array_to_image(np.zeros((64, 1024), np.float32), header, "32FC1"))
    sparse = _range_image()
    sparse[:, 40:] = 0.0  # 3% of the pixels hold a return
    ranges.publish(array_to_image(sparse, header, "32FC1"))
    assert ros.spin_until(lambda: enc.diag.snapshot()["drops"].get("sparse_range_image") == 2)
    ros.spin_for(0.3)
    assert descs == [] and out == []
    true = ret.stage.db.descriptors[5]
    pub = ros.publisher(Image, "lc2/descriptor")
    for bad in (true * 100, np.full(64, 3e38, np.float32)):
        pub.publish(array_to_image(bad.reshape(1, -1).astype(np.float32), header, "32FC1"))
    assert ros.spin_until(lambda: ret.diag.snapshot()["drops"].get("descriptor_not_unit") == 2)
    ros.spin_for(0.3)
    assert [m for m in out if m.width] == []  # nothing scored
    # a normal image still goes through both nodes
    ranges.publish(array_to_image(_range_image(), make_header(2 * S, "os_lidar"), "32FC1"))
    assert ros.spin_until(lambda: len(out) == 1)
    assert out[0].width == Config().retrieval.top_k


def test_retrieval_node_ranks_lidar_queries_by_sequence_as_the_stage(
        ros: Any, tmp_path: Path, tiny_model_dir: Path) -> None:
    """With odometry on ``odom`` the node ranks a LiDAR query by the queries behind it
    (lc2_core.database.sequence) and answers as the stage fed the same odometry; the last
    query's own view prefers a look-alike 46 m back, the sequence its own place."""
    from nav_msgs.msg import Odometry

    from lc2_core.database import EncoderInfo, PartData, create_database
    from lc2_core.geometry import yaw_matrix
    from lc2_core.model import load_model
    from lc2_ros.conversions import matrix_to_odometry

    rng = np.random.default_rng(2)

    def unit(v: np.ndarray) -> np.ndarray:
        return (v / np.linalg.norm(v, axis=-1, keepdims=True)).astype(np.float32)

    # 40 distinct places 2 m apart along x, cameras looking east (the untrained tiny model's
    # own descriptors are all alike)
    desc = unit(rng.normal(size=(40, 64)))
    geo = np.zeros((40, 8))
    geo[:, 0], geo[:, 4], geo[:, 5] = np.arange(40.0), 2.0 * np.arange(40.0), 1.0
    db_path = tmp_path / "db"
    create_database(db_path, PartData("day", "test", desc, geo, [f"img{i}" for i in range(40)]),
                    EncoderInfo.of(load_model(tiny_model_dir), "disparity"), None)
    # a radius off the 2 m lattice of places and trail points (no ties at its edge)
    over = {"retrieval.top_k": 3, "retrieval.sequence_radius_m": 7.0}
    node = ros.add(RetrievalNode(context=ros.context, namespace=ros.ns, parameter_overrides=_params(
        tiny_model_dir, db_path, **over)))
    out = ros.collect(PointCloud2, "lc2/loop_candidates")
    odom = ros.publisher(Odometry, "odom")
    pub = ros.publisher(Image, "lc2/descriptor")

    places = list(range(10, 29, 3))  # entries 2 m apart: the robot drives 6 m per query
    queries = [unit(np.stack([desc[i] + 0.02 * rng.normal(size=64), rng.normal(size=64)]))
               for i in places]
    queries[-1] = unit(np.stack([0.6 * desc[5] + 0.4 * desc[28], rng.normal(size=64)]))
    shift = yaw_matrix(0.7, (-30.0, 12.0, 0.0))  # the odometry started elsewhere
    cfg = dataclasses.replace(_cfg(tiny_model_dir, db_path), retrieval=dataclasses.replace(
        Config().retrieval, top_k=3, sequence_radius_m=7.0))
    ref, own = RetrievalStage(cfg), RetrievalStage(cfg)
    for k, (i, q) in enumerate(zip(places, queries, strict=True)):
        stamp = (20 + k) * S
        pose = shift @ yaw_matrix(0.0, (2.0 * i, 1.0, 0.0))
        odometry = matrix_to_odometry(pose, make_header(stamp, "odom"), "base_link")
        if k < len(places) - 1:
            odom.publish(odometry)
            assert ros.spin_until(lambda s=stamp: node.stage.odometry.at(s, 1) is not None)
        pub.publish(array_to_image(q, make_header(stamp, "os_lidar"), "32FC1"))
        if k == len(places) - 1:
            # its descriptor before its odometry: the query waits for the odometry
            assert not ros.spin_until(lambda k=k: len(out) == k + 1, 0.15)
            odom.publish(odometry)
        assert ros.spin_until(lambda k=k: len(out) == k + 1)
        ref.on_odom(stamp, pose)
        expected = [c.db_index for c in ref.query(q, stamp)]
        assert list(cloud_to_array(out[k])["db_index"]) == expected
    assert expected[0] == 28 and own.query(queries[-1])[0].db_index == 5
    # no odometry comes for a query: after ODOM_WAIT_S it is ranked by its own view, counted
    t0 = time.monotonic()
    pub.publish(array_to_image(queries[-1], make_header(90 * S, "os_lidar"), "32FC1"))
    assert ros.spin_until(lambda: len(out) == len(places) + 1, 5.0)
    assert time.monotonic() - t0 >= ODOM_WAIT_S
    assert cloud_to_array(out[-1])["db_index"][0] == 5
    assert node.diag.snapshot()["events"].get("sequence.no_odometry") == 1
