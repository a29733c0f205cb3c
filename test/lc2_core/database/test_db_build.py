"""Database builders end to end with a real (untrained, seeded) encoder: dataset session,
image folders + geotag CSV, rosbag2, the depth plug-in (TorchScript and ONNX files built
here), SGBM stereo, and append."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from lc2_core.config import CameraConfig, Config, ModelConfig
from lc2_core.database import (
    CameraMismatchError,
    EncoderMismatchError,
    check_camera,
    load_database,
    search,
    verify_database,
)
from lc2_core.database.build import append_source, build_database, to_disparity
from lc2_core.database.depth_plugin import DepthPlugin
from lc2_core.database.errors import DepthPluginError, SourceError
from lc2_core.database.sources import (
    BagSource,
    DatasetSource,
    FolderSource,
    Sample,
    heading_to_yaw,
    read_geotag_csv,
)
from lc2_core.database.stereo import sgbm_disparity
from lc2_core.frame import camera_from_config
from lc2_core.geodesy import geodetic_to_enu
from lc2_core.sensors import preset

ORIGIN = (36.37, 127.36, 60.0)
CFG = Config()


# the camera of the test datasets (conftest: 64 x 48, 90 deg, looking along the LiDAR's x)
DS_CAM = camera_from_config(CameraConfig(width=64, height=48, hfov_deg=90.0))


def _query(model, disparity: np.ndarray) -> np.ndarray:
    return model.disparity_encoder.encode(model.prepare_disparity(disparity, DS_CAM)[None])


def test_db_build_from_dataset_session_and_append(tmp_path: Path, model, make_dataset) -> None:
    disp = make_dataset(tmp_path / "ds", {"day2": 12, "day3": 5})
    db, stats = build_database(tmp_path / "db", DatasetSource(tmp_path / "ds", "day2"), model,
                               CFG, progress=False)
    assert stats.count == 12 and stats.images_per_s > 0
    assert len(db) == 12 and db.origin == ORIGIN and db.dim == model.disparity_encoder.dim
    assert db.encoder.weights_sha256 == model.disparity_encoder.weights_sha256
    np.testing.assert_allclose(db.xyz[:, 0], 3.0 * np.arange(12), atol=1e-3)
    np.testing.assert_allclose(db.yaw, 0.1 * np.arange(12))
    for i in (0, 5, 11):  # a stored image retrieves itself at rank 1
        res = search(db, _query(model, disp["day2"][i].astype(np.float16)), 3)
        assert res.indices[0, 0] == i and res.distances[0, 0] < 1e-3
    # the dataset knows its camera: each image's registration structure is stored, as
    # stored_structure makes it from the (float16-stored) disparity
    from lc2_core.dataset import open_dataset
    from lc2_core.registration import stored_structure

    cam = open_dataset(tmp_path / "ds").camera
    assert db.structure.shape == (12, CFG.registration.max_points, 2)
    want = stored_structure(disp["day2"][4].astype(np.float16).astype(np.float32), cam.K,
                            CFG.registration, cam.T_lidar_camera[:3, :3])
    np.testing.assert_array_equal(db.structure[4], want)
    part = json.loads((tmp_path / "db" / "manifest.json").read_text())["parts"][0]
    assert part["structure"]["camera_height_m"] == CFG.registration.camera_height_m
    np.testing.assert_allclose(part["structure"]["K"], cam.K)
    # the input geometry is recorded, and range queries for another camera are refused
    np.testing.assert_allclose(part["camera"]["K"], cam.K)
    assert (part["camera"]["width"], part["camera"]["height"]) == (64, 48)
    assert part["camera"]["lidar"] == "os1-64"  # CFG's sensor: the queries' LiDAR
    os1 = preset("os1-64")
    check_camera(db, DS_CAM, os1)
    check_camera(db, camera_from_config(CameraConfig(width=640, height=480)), os1)  # 10x
    with pytest.raises(CameraMismatchError, match="intrinsics"):
        check_camera(db, camera_from_config(CameraConfig(width=64, height=48, hfov_deg=60.0)),
                     os1)
    with pytest.raises(CameraMismatchError, match=r"mounted 90\.0 deg away"):
        check_camera(db, camera_from_config(CameraConfig(width=64, height=48, yaw_deg=90.0)),
                     os1)
    with pytest.raises(CameraMismatchError, match="rebuild the database for this sensor"):
        check_camera(db, DS_CAM, preset("hdl-64e"))
    db = load_database(tmp_path / "db", encoder=model)
    db, _ = append_source(tmp_path / "db", DatasetSource(tmp_path / "ds", "day3"), model, CFG,
                          progress=False)
    assert db.structure.shape == (17, CFG.registration.max_points, 2)
    assert len(db) == 17 and db.part_of(12) == "day3" and db.name(12) == "day3/000000"
    np.testing.assert_allclose(db.xyz[12:, 0], 100 + 3.0 * np.arange(5), atol=1e-3)
    res = search(db, _query(model, disp["day3"][2].astype(np.float16)), 1)
    assert res.indices[0, 0] == 14
    assert verify_database(tmp_path / "db").ok
    from lc2_core.model import build_model

    other = build_model(ModelConfig(seed=CFG.model.seed + 1))
    with pytest.raises(EncoderMismatchError, match="weights sha256"):
        load_database(tmp_path / "db", encoder=other)
    with pytest.raises(EncoderMismatchError):
        append_source(tmp_path / "db", DatasetSource(tmp_path / "ds", "day3"), other, CFG,
                      progress=False)


def test_db_geotag_csv_geodetic_and_local(tmp_path: Path) -> None:
    origin = (48.0, 11.0, 500.0)
    lat, lon = 48.0 + np.array([0.0, 0.01, 0.09]), 11.0 + np.array([0.0, 0.01, 0.0])
    rows = "\n".join(f"{a},{o},{510 + i},{h}" for i, (a, o, h) in
                     enumerate(zip(lat, lon, [90, 0, 270], strict=True)))
    (tmp_path / "geo.csv").write_text("lat,lon,alt,heading\n" + rows + "\n")
    t = read_geotag_csv(tmp_path / "geo.csv", origin)
    want = geodetic_to_enu(lat, lon, 510 + np.arange(3), origin)
    np.testing.assert_allclose(t.geotags[:, 4:7], want, atol=1e-6)
    assert want[2, 1] == pytest.approx(10_000, rel=0.01)  # the third row is ~10 km north
    np.testing.assert_allclose(t.geotags[:, 7], [0.0, np.pi / 2, -np.pi], atol=1e-12)
    assert t.names is None and t.origin == origin
    (tmp_path / "loc.csv").write_text("name,x,y,z,yaw\nb.npy,1,2,3,0.5\na.npy,-4,5,0,nan\n")
    t = read_geotag_csv(tmp_path / "loc.csv", origin)
    assert t.names == ["b.npy", "a.npy"] and np.isnan(t.geotags[1, 7])
    back = geodetic_to_enu(t.geotags[:, 1], t.geotags[:, 2], t.geotags[:, 3], origin)
    np.testing.assert_allclose(back, [[1, 2, 3], [-4, 5, 0]], atol=1e-3)  # mm round trip
    assert heading_to_yaw(np.array([180.0]))[0] == pytest.approx(-np.pi / 2)
    (tmp_path / "bad.csv").write_text("lat,lon\n1,2\n3,x\n")
    with pytest.raises(SourceError, match=r"bad.csv:3: column 'lon': 'x' is not a number"):
        read_geotag_csv(tmp_path / "bad.csv")
    (tmp_path / "nohead.csv").write_text("a,b\n1,2\n")
    with pytest.raises(SourceError, match="header needs"):
        read_geotag_csv(tmp_path / "nohead.csv")


def test_db_build_from_folder_npy_png_tiff(tmp_path: Path, model, make_disparities) -> None:
    disp = make_disparities(3, seed=3)
    img = tmp_path / "img"
    img.mkdir()
    np.save(img / "a.npy", disp[0])
    cv2.imwrite(str(img / "b.png"), (disp[1] * 1000).astype(np.uint16))  # 16-bit PNG
    cv2.imwrite(str(img / "c.tiff"), disp[2])  # float TIFF
    assert cv2.imread(str(img / "c.tiff"), cv2.IMREAD_UNCHANGED).dtype == np.float32
    (tmp_path / "geo.csv").write_text("name,x,y,z,yaw\nc.tiff,20,0,0,0\na.npy,0,0,0,0\n"
                                      "b.png,10,0,0,0\n")
    src = FolderSource(img, tmp_path / "geo.csv", name="walk")
    assert src.kind == "disparity" and len(src) == 3 and src.origin is None
    db, _ = build_database(tmp_path / "db", src, model, CFG, progress=False)
    assert db.structure is None  # a folder of images has no known camera
    assert db.origin is None and [db.name(i) for i in range(3)] == ["a.npy", "b.png", "c.tiff"]
    np.testing.assert_allclose(db.xyz[:, 0], [0, 10, 20])
    for i in range(3):  # PNG integers are disparity x 1000: scale-free, same descriptor
        res = search(db, _query(model, disp[i]), 1)
        assert res.indices[0, 0] == i and res.distances[0, 0] < 0.05
    (tmp_path / "short.csv").write_text("x,y\n0,0\n")
    with pytest.raises(SourceError, match=r"1 rows but .* 3 images"):
        FolderSource(img, tmp_path / "short.csv")


def _write_bag(path: Path, disp: np.ndarray, pose: bool, colour: bool = False) -> None:
    """Images (32FC1 disparity, or with ``colour`` rgb8 frames) plus fixes or poses."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    t = ts.types
    hdr = lambda s: t["std_msgs/msg/Header"](  # noqa: E731
        stamp=t["builtin_interfaces/msg/Time"](sec=int(s), nanosec=round(s % 1 * 1e9)),
        frame_id="cam")
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        ci = w.add_connection("/camera/disparity", "sensor_msgs/msg/Image", typestore=ts)
        if pose:
            cg = w.add_connection("/pose", "geometry_msgs/msg/PoseStamped", typestore=ts)
        else:
            cg = w.add_connection("/gnss/fix", "sensor_msgs/msg/NavSatFix", typestore=ts)
        msgs = []
        for k in range(11):  # geotags at 1 Hz from t = 10 s, moving 10 m/s east
            s = 10.0 + k
            if pose:
                p = t["geometry_msgs/msg/Pose"](
                    position=t["geometry_msgs/msg/Point"](x=10.0 * k, y=0.0, z=0.0),
                    orientation=t["geometry_msgs/msg/Quaternion"](
                        x=0.0, y=0.0, z=np.sin(0.25), w=np.cos(0.25)))
                m, ty = t["geometry_msgs/msg/PoseStamped"](header=hdr(s), pose=p), \
                    "geometry_msgs/msg/PoseStamped"
            else:
                lla = (ORIGIN[0], ORIGIN[1] + 1e-4 * k, ORIGIN[2])
                m = t["sensor_msgs/msg/NavSatFix"](
                    header=hdr(s), status=t["sensor_msgs/msg/NavSatStatus"](
                        status=0 if k != 3 else -1, service=1),
                    latitude=lla[0], longitude=lla[1], altitude=lla[2],
                    position_covariance=np.zeros(9), position_covariance_type=0)
                ty = "sensor_msgs/msg/NavSatFix"
            msgs.append((s, cg, m, ty))
        for i, d in enumerate(disp):  # images at 10.5, 11.5, ... and one at 30 s (no tag)
            s = 10.5 + i if i < len(disp) - 1 else 30.0
            if colour:  # an RGB frame whose brightness is the disparity
                px = np.clip(np.repeat(d[..., None], 3, axis=2) * 80, 0, 255).astype(np.uint8)
                enc, step = "rgb8", d.shape[1] * 3
            else:
                px, enc, step = d.astype("<f4"), "32FC1", d.shape[1] * 4
            m = t["sensor_msgs/msg/Image"](header=hdr(s), height=d.shape[0], width=d.shape[1],
                                           encoding=enc, is_bigendian=0, step=step,
                                           data=np.frombuffer(px.tobytes(), np.uint8))
            msgs.append((s, ci, m, "sensor_msgs/msg/Image"))
        for s, c, m, ty in sorted(msgs, key=lambda x: x[0]):
            w.write(c, int(s * 1e9), ts.serialize_cdr(m, ty))


@pytest.mark.parametrize("pose", [False, True])
def test_db_build_from_bag(tmp_path: Path, model, make_disparities, pose: bool) -> None:
    disp = make_disparities(5, seed=4)
    _write_bag(tmp_path / "bag", disp, pose)
    src = BagSource(tmp_path / "bag", "camera/disparity",
                    fix_topic=None if pose else "gnss/fix", pose_topic="/pose" if pose else None,
                    name="drive", max_gap_s=1.5)
    db, stats = build_database(tmp_path / "db", src, model, CFG, progress=False)
    assert len(db) == 4 and stats.skipped == 1  # the image at 30 s has no geotag
    np.testing.assert_allclose(db.stamps, [10.5, 11.5, 12.5, 13.5])
    if pose:
        assert db.origin is None
        np.testing.assert_allclose(db.xyz[:, 0], [5, 15, 25, 35], atol=1e-9)
        np.testing.assert_allclose(db.yaw, 0.5, atol=1e-9)
    else:  # fix 3 (13 s) has no fix, so 12 s -> 14 s spans 2 s > max_gap: nearest fix
        assert db.origin == ORIGIN  # first fix
        east_per_1e4 = geodetic_to_enu(ORIGIN[0], ORIGIN[1] + 1e-4, ORIGIN[2], ORIGIN)[0]
        # 12.5 s: nearest fix 12 s is within 0.75 s; 13.5: 14 s; 10.5/11.5 interpolate
        np.testing.assert_allclose(db.xyz[:, 0] / east_per_1e4, [0.5, 1.5, 2.0, 4.0], atol=1e-6)
        assert np.isnan(db.yaw).all()
    assert db.name(0) == "/camera/disparity@10.500000"
    res = search(db, _query(model, disp[2]), 1)
    assert res.indices[0, 0] == 2


def test_db_build_from_bag_rgb_with_depth_plugin(tmp_path: Path, model,
                                                 make_disparities) -> None:
    disp = make_disparities(4, seed=8)
    _write_bag(tmp_path / "bag", disp, pose=True, colour=True)
    _tiny_onnx(tmp_path / "tiny.onnx")
    plugin = DepthPlugin(tmp_path / "tiny.onnx", output="depth")
    src = BagSource(tmp_path / "bag", "/camera/disparity", pose_topic="pose", max_gap_s=1.5)
    with pytest.raises(SourceError, match="colour image"):
        build_database(tmp_path / "x", src, model, CFG, progress=False)
    db, stats = build_database(tmp_path / "db", src, model, CFG, plugin=plugin,
                               progress=False)
    assert src.kind == "rgb" and len(db) == 3 and stats.skipped == 1
    frame = np.clip(np.repeat(disp[1][..., None], 3, axis=2) * 80, 0, 255).astype(np.uint8)
    assert search(db, _query(model, plugin(frame)), 1).indices[0, 0] == 1


def _tiny_torch(path: Path) -> None:
    """A conv + softplus depth net, saved as torch.export (.pt2) or TorchScript."""
    import torch

    class Tiny(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.conv = torch.nn.Conv2d(3, 1, 3, padding=1)
            with torch.no_grad():
                self.conv.weight.fill_(1.0 / 27)
                self.conv.bias.fill_(0.05)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return torch.nn.functional.softplus(self.conv(x))

    x = torch.rand(1, 3, 16, 16)
    if path.suffix == ".pt2":
        dims = {2: torch.export.Dim("h", min=8, max=4096),
                3: torch.export.Dim("w", min=8, max=4096)}
        torch.export.save(torch.export.export(Tiny().eval(), (x,), dynamic_shapes={"x": dims}),
                          str(path))
    else:
        torch.jit.save(torch.jit.trace(Tiny().eval(), x), str(path))


def _tiny_onnx(path: Path) -> None:
    """ONNX graph: depth = mean over RGB + 0.5 (so disparity = 1 / that), dynamic size."""
    import onnx
    from onnx import TensorProto, helper

    graph = helper.make_graph(
        [helper.make_node("ReduceMean", ["rgb", "axes"], ["m"], keepdims=1),
         helper.make_node("Add", ["m", "half"], ["depth"])],
        "tiny_depth",
        [helper.make_tensor_value_info("rgb", TensorProto.FLOAT, [1, 3, "h", "w"])],
        [helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1, 1, "h", "w"])],
        [helper.make_tensor("axes", TensorProto.INT64, [1], [1]),
         helper.make_tensor("half", TensorProto.FLOAT, [], [0.5])])
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    m.ir_version = 9
    onnx.checker.check_model(m)
    path.write_bytes(m.SerializeToString())


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # torch.jit.trace / save
def test_db_depth_plugin_end_to_end(tmp_path: Path, model, make_disparities) -> None:
    img = tmp_path / "rgb"
    img.mkdir()
    grey = make_disparities(4, seed=6, h=40, w=56)  # distinct scenes as brightness
    tint = np.array([0.6, 0.8, 1.0], np.float32)
    frames = [np.clip(g[..., None] * tint * 80, 0, 255).astype(np.uint8) for g in grey]
    for i, f in enumerate(frames):
        cv2.imwrite(str(img / f"{i:02d}.png"), f)
    (tmp_path / "geo.csv").write_text("lat,lon,alt,heading\n" + "\n".join(
        f"{ORIGIN[0] + 1e-4 * i},{ORIGIN[1]},{ORIGIN[2]},0" for i in range(4)) + "\n")
    _tiny_onnx(tmp_path / "tiny.onnx")
    _tiny_torch(tmp_path / "tiny.pt2")
    _tiny_torch(tmp_path / "tiny.pt")
    onnx_plugin = DepthPlugin(tmp_path / "tiny.onnx", output="depth")
    d = onnx_plugin(frames[0])
    want = 1.0 / (frames[0][..., ::-1].astype(np.float32).mean(axis=2) / 255 + 0.5)
    np.testing.assert_allclose(d, want, rtol=1e-5)
    ts_plugin = DepthPlugin(tmp_path / "tiny.pt", width=32, height=24)
    assert ts_plugin(frames[0]).shape == (24, 32) and (ts_plugin(frames[0]) > 0).all()
    ex_plugin = DepthPlugin(tmp_path / "tiny.pt2", width=32, height=24)
    np.testing.assert_allclose(ex_plugin(frames[1]) > 0, True)
    assert ex_plugin.runtime == "torch.export" and ts_plugin.runtime == "torchscript"
    src = FolderSource(img, tmp_path / "geo.csv")
    assert src.kind == "rgb"
    with pytest.raises(SourceError, match="give a depth model"):
        build_database(tmp_path / "x", src, model, CFG, progress=False)
    for name, plugin in (("onnx", onnx_plugin), ("ts", ts_plugin), ("ex", ex_plugin)):
        db, stats = build_database(tmp_path / name, src, model, CFG, plugin=plugin,
                                   progress=False)
        assert len(db) == 4 and stats.count == 4
        np.testing.assert_allclose(db.xyz[:, 1], geodetic_to_enu(
            ORIGIN[0] + 1e-4 * np.arange(4), ORIGIN[1], ORIGIN[2], ORIGIN)[:, 1], atol=1e-6)
        q = _query(model, plugin(frames[3]))
        assert search(db, q, 1).indices[0, 0] == 3
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(DepthPluginError, match="cannot load"):
        DepthPlugin(tmp_path / "junk.onnx")


def _stereo_pair(seed: int = 0) -> tuple[np.ndarray, np.ndarray, tuple[int, int, int, int]]:
    """A textured background plane at disparity 8 px and a textured box at 24 px."""
    rng = np.random.default_rng(seed)
    h, w = 120, 200
    bg = cv2.GaussianBlur((rng.random((h, w + 64)) * 255).astype(np.float32), (3, 3), 0)
    fg = cv2.GaussianBlur((rng.random((h, w + 64)) * 255).astype(np.float32), (3, 3), 0)
    left, right = bg[:, :w].copy(), bg[:, 8:8 + w].copy()  # right(x) = left(x + 8)
    box = (30, 90, 80, 150)
    y0, y1, x0, x1 = box
    left[y0:y1, x0:x1] = fg[y0:y1, x0:x1]
    right[y0:y1, x0 - 24:x1 - 24] = fg[y0:y1, x0:x1]
    return left.astype(np.uint8), right.astype(np.uint8), box


def test_db_sgbm_known_disparity(tmp_path: Path, model) -> None:
    left, right, (y0, y1, x0, x1) = _stereo_pair()
    d = sgbm_disparity(left, right, num_disparities=48, block_size=5)
    box = d[y0 + 5:y1 - 5, x0 + 5:x1 - 5]
    bg = d[5:y0 - 5, 60:190]  # background right of the left border's unmatched band
    assert (np.abs(box - 24) < 0.5).mean() > 0.98 and (np.abs(bg - 8) < 0.5).mean() > 0.98
    assert np.median(box) == pytest.approx(24, abs=0.1)
    assert np.median(bg) == pytest.approx(8, abs=0.1)
    ldir, rdir = tmp_path / "left", tmp_path / "right"
    ldir.mkdir()
    rdir.mkdir()
    for i in range(2):
        lft, rgt, _ = _stereo_pair(seed=i)
        cv2.imwrite(str(ldir / f"{i}.png"), lft)
        cv2.imwrite(str(rdir / f"{i}.png"), rgt)
    (tmp_path / "geo.csv").write_text("x,y\n0,0\n5,0\n")
    src = FolderSource(ldir, tmp_path / "geo.csv", right_folder=rdir)
    assert src.kind == "stereo"
    db, _ = build_database(tmp_path / "db", src, model, CFG, progress=False)
    sample = next(iter(src))
    q = _query(model, to_disparity(sample, "stereo", CFG))
    assert len(db) == 2 and search(db, q, 1).indices[0, 0] == 0
    with pytest.raises(SourceError, match="sizes differ"):
        sgbm_disparity(left, right[:, :100])


def test_db_to_disparity_inverts_depth() -> None:
    depth = np.array([[2.0, 0.0], [4.0, np.nan]], np.float32)
    out = to_disparity(Sample(depth, np.zeros(8), "d"), "depth", CFG)
    np.testing.assert_array_equal(out, [[0.5, 0.0], [0.25, 0.0]])
    assert json.dumps(out.tolist())  # plain floats, no NaN left


def test_db_query_files_range_and_disparity(tmp_path: Path, model) -> None:
    from lc2_core.database.query import describe_files, query_files

    rng = np.random.default_rng(7)
    pano = rng.uniform(2, 40, (16, 1800)).astype(np.float32)
    pano[:, :100] = 0  # no returns
    (tmp_path / "q").mkdir()
    np.save(tmp_path / "q" / "scan.npy", pano)
    (tmp_path / "q" / "notes.txt").write_text("ignored")
    files = query_files([tmp_path / "q"])
    assert [f.name for f in files] == ["scan.npy"]
    cfg = dataclasses.replace(CFG, sensor=dataclasses.replace(CFG.sensor, preset="vlp-16"))
    got = describe_files(model, files, cfg, kind="range", yaw_deg=30.0)
    want = model.range_encoder.encode(model.prepare_range(
        pano, preset("vlp-16"), camera_from_config(CFG.camera), 30.0)[None])
    np.testing.assert_allclose(got, want, atol=1e-6)
    assert got.shape == (1, model.range_encoder.dim)
    disp = describe_files(model, files, CFG, kind="disparity")
    np.testing.assert_allclose(disp, _query(model, pano), atol=1e-6)
    with pytest.raises(SourceError, match="does not exist"):
        query_files([tmp_path / "missing.png"])


def test_db_bag_source_refuses_topics_of_the_wrong_type(typed_bag: Path) -> None:
    """``db build --bag B --topic /points`` / ``--fix-topic /odom``: a SourceError naming
    the topic and both types (they met an AttributeError while reading)."""
    assert len(BagSource(typed_bag, "/camera/disparity", pose_topic="/odom")) == 5
    assert len(BagSource(typed_bag, "camera/disparity", fix_topic="gnss/fix")) == 5
    for kwargs, message in [
        ({"image_topic": "/points", "fix_topic": "/gnss/fix"},
         "image topic (--topic) /points carries sensor_msgs/msg/PointCloud2, expected "
         "sensor_msgs/msg/Image or stereo_msgs/msg/DisparityImage"),
        ({"image_topic": "/camera/disparity", "fix_topic": "/odom"},
         "fix topic (--fix-topic) /odom carries nav_msgs/msg/Odometry, expected "
         "sensor_msgs/msg/NavSatFix"),
        ({"image_topic": "/camera/disparity", "pose_topic": "/gnss/fix"},
         "pose topic (--pose-topic) /gnss/fix carries sensor_msgs/msg/NavSatFix"),
    ]:
        with pytest.raises(SourceError, match=re.escape(message)):
            BagSource(typed_bag, **kwargs)
