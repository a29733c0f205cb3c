"""Encoders: descriptor shapes and norms, determinism, preprocessing, files, fast paths."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from lc2_core.config import CameraConfig, ModelConfig
from lc2_core.frame import camera_from_config
from lc2_core.model import (
    ModelError,
    build_model,
    crop_offsets_deg,
    default_model_path,
    load_model,
    read_model_config,
    save_model,
)
from lc2_core.model.backbone import conv_flops
from lc2_core.model.inference import descriptor_error, run_path, select_path
from lc2_core.model.pooling import GeM, NetVLAD
from lc2_core.sensors import LidarModel, preset

SMALL = ModelConfig(input_height=16, input_width=32, clusters=4, pca_dim=16, seed=3)


def _inputs(n: int = 3, h: int = 16, w: int = 32, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).random((n, h, w), dtype=np.float32)


@pytest.mark.parametrize("pooling,pca,dim", [("netvlad", 16, 16), ("netvlad", 0, 4 * 64),
                                             ("gem", 0, 64)])
def test_descriptor_shape_and_unit_norm(pooling: str, pca: int, dim: int) -> None:
    cfg = dataclasses.replace(SMALL, pooling=pooling, pca_dim=pca)
    model = build_model(cfg)
    for enc in (model.range_encoder, model.disparity_encoder):
        d = enc.encode(_inputs())
        assert d.shape == (3, dim) and d.dtype == np.float32 and enc.dim == dim
        np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-5)


def test_identical_inputs_identical_descriptors_and_seeded_weights() -> None:
    model = build_model(SMALL)
    x = _inputs(1)
    batch = np.concatenate([x, x])
    d = model.range_encoder.encode(batch)
    assert np.array_equal(d[0], d[1])
    assert np.array_equal(d[0], model.range_encoder.encode(x)[0])
    again = build_model(SMALL)
    assert again.range_encoder.weights_sha256 == model.range_encoder.weights_sha256
    other = build_model(dataclasses.replace(SMALL, seed=4))
    assert other.range_encoder.weights_sha256 != model.range_encoder.weights_sha256


def test_branches_do_not_share_weights() -> None:
    model = build_model(SMALL)
    r = dict(model.range_encoder.named_parameters())
    d = dict(model.disparity_encoder.named_parameters())
    assert all(r[k].data_ptr() != d[k].data_ptr() for k in r)
    assert model.range_encoder.weights_sha256 != model.disparity_encoder.weights_sha256
    assert model.range_encoder.modality == "range"
    assert model.disparity_encoder.modality == "disparity"
    assert model.range_encoder.name == "lc2-light"


def test_gem_matches_hand_computed() -> None:
    x = torch.tensor([[[[1.0, 2.0]], [[3.0, 3.0]]]])  # (1, 2, 1, 2)
    out = GeM(p=3.0)(x)
    raw = np.array([((1 + 8) / 2) ** (1 / 3), 3.0])
    np.testing.assert_allclose(out.detach().numpy()[0], raw / np.linalg.norm(raw), rtol=1e-5)


def test_netvlad_hard_assignment_matches_hand_computed() -> None:
    vlad = NetVLAD(clusters=2, dim=2)
    centroids = np.array([[1.0, 0.0], [0.0, 1.0]], dtype=np.float32)
    vlad.init_from_kmeans(centroids, np.array([[1.0, 0.0], [0.0, 1.0]], dtype=np.float32))
    vlad.assign.weight.data *= 100.0  # make the soft assignment hard
    vlad.assign.bias.data *= 100.0
    # two features: (1, 0.2) -> cluster 0, (0.2, 1) -> cluster 1 (after L2 normalisation)
    x = torch.tensor([[[[1.0, 0.2]], [[0.2, 1.0]]]])
    out = vlad(x).detach().numpy()[0]
    f0 = np.array([1.0, 0.2]) / np.hypot(1.0, 0.2)
    f1 = np.array([0.2, 1.0]) / np.hypot(1.0, 0.2)
    r0, r1 = f0 - centroids[0], f1 - centroids[1]
    expect = np.concatenate([r0 / np.linalg.norm(r0), r1 / np.linalg.norm(r1)]) / np.sqrt(2)
    np.testing.assert_allclose(out, expect, atol=1e-5)


CAM = camera_from_config(CameraConfig(width=64, height=48, extrinsic_xyz_m=[0.0, 0.0, 0.0]))
LIDAR = LidarModel.from_table("test", np.linspace(22.0, -22.0, 16), 256, 100.0)


def test_prepare_range_crops_camera_view() -> None:
    """Crops turn the camera's view: a near patch straight ahead is seen ahead, not behind."""
    model = build_model(ModelConfig(input_height=8, input_width=16))
    pano = np.full((16, 256), 10.0, dtype=np.float32)
    pano[:, 120:136] = 5.0  # around the centre column (straight ahead) is nearer
    ahead = model.prepare_range(pano, LIDAR, CAM, 0.0)
    behind = model.prepare_range(pano, LIDAR, CAM, 180.0)
    assert ahead.shape == (8, 16) and ahead.dtype == np.float32
    assert ahead[:, 7:9].mean() > 1.5 * behind[:, 7:9].mean()
    np.testing.assert_allclose(behind[:, 7:9], behind[:, 7:9].mean(), rtol=0.05)
    assert not model.prepare_range(np.zeros_like(pano), LIDAR, CAM, 0.0).any()


def test_crop_offsets_with_jitter() -> None:
    np.testing.assert_allclose(crop_offsets_deg(2), [0.0, 180.0])
    np.testing.assert_allclose(crop_offsets_deg(2, 5.0), [0.0, 5.0, -5.0, 180.0, 185.0, 175.0])
    model = build_model(ModelConfig(input_height=8, input_width=16))
    pano = np.random.default_rng(0).uniform(2.0, 30.0, (16, 256)).astype(np.float32)
    crops = model.prepare_range_crops(pano, LIDAR, CAM, 2, 5.0)
    assert crops.shape == (6, 8, 16)
    # each crop is the single crop at its yaw; crop 0 stays at the camera yaw
    for k, yaw in enumerate([0.0, 5.0, -5.0, 180.0, 185.0, 175.0]):
        np.testing.assert_array_equal(crops[k], model.prepare_range(pano, LIDAR, CAM, yaw))
    assert not np.array_equal(crops[1], crops[0])


def test_prepare_disparity_is_scale_free_and_resizes() -> None:
    model = build_model(ModelConfig(input_height=8, input_width=16))
    disp = np.random.default_rng(1).random((40, 50)).astype(np.float32) + 0.1
    a = model.prepare_disparity(disp, CAM)
    b = model.prepare_disparity(disp * 7.5, CAM)
    assert a.shape == (8, 16)
    np.testing.assert_allclose(a, b, atol=1e-6)
    assert a.min() >= 0.0 and a.max() <= 1.0
    with pytest.raises(ModelError, match="prepare_disparity expects"):
        model.prepare_disparity(disp[None], CAM)


def test_encode_rejects_bad_input() -> None:
    enc = build_model(SMALL).range_encoder
    with pytest.raises(ModelError, match="NaN"):
        enc.encode(np.full((1, 16, 32), np.nan, dtype=np.float32))
    with pytest.raises(ModelError, match="shape"):
        enc.encode(np.zeros((1, 1, 16, 32), dtype=np.float32))


def test_save_load_round_trip_bit_exact(tmp_path) -> None:
    model = build_model(SMALL)
    save_model(model, tmp_path / "m", training={"command": "test"})
    loaded = load_model(tmp_path / "m")
    for a, b in ((model.range_encoder, loaded.range_encoder),
                 (model.disparity_encoder, loaded.disparity_encoder)):
        assert a.weights_sha256 == b.weights_sha256
        for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items(),
                                      strict=True):
            assert ka == kb and torch.equal(va, vb)
        x = _inputs(2)
        assert np.array_equal(a.encode(x), b.encode(x))
    meta = read_model_config(tmp_path / "m")
    assert meta["encoders"]["range"]["sha256"] == model.range_encoder.weights_sha256
    assert meta["training"] == {"command": "test"}


def test_load_refuses_tampered_or_foreign_files(tmp_path) -> None:
    model = build_model(SMALL)
    d = save_model(model, tmp_path / "m")
    weights = d / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 1
    weights.write_bytes(bytes(data))
    with pytest.raises(ModelError, match="sha256"):
        load_model(d)
    meta = json.loads((d / "config.json").read_text())
    meta["weights_file"] = "model.pt"
    (d / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ModelError, match="safetensors"):
        load_model(d)
    with pytest.raises(ModelError, match="is a file"):
        load_model(weights)
    (tmp_path / "x").mkdir()
    with pytest.raises(ModelError, match="cannot be read"):
        load_model(tmp_path / "x")


def test_fast_paths_agree_with_eager_within_tolerance() -> None:
    cfg = dataclasses.replace(SMALL, tolerance=0.02)
    enc = build_model(cfg).range_encoder
    x = _inputs(4)
    ref = run_path(enc, x, "eager")
    assert descriptor_error(run_path(enc, x, "onnx"), ref) < 1e-4
    assert descriptor_error(run_path(enc, x, "bf16"), ref) < cfg.tolerance
    chosen = select_path(enc, x)
    assert descriptor_error(run_path(enc, x, chosen), ref) <= cfg.tolerance
    auto = build_model(dataclasses.replace(cfg, inference="auto")).range_encoder
    assert descriptor_error(auto.encode(x), ref) <= cfg.tolerance


def test_flops_of_variants() -> None:
    # light on 64 x 256: hand sum over the five convolutions
    light = 2 * 9 * (64 * 256 * 1 * 16 + 32 * 128 * 16 * 32 + 16 * 64 * (32 * 64 + 64 * 64)
                     + 8 * 32 * (64 * 96 + 96 * 64))
    assert conv_flops("light", 64, 256) == light
    assert conv_flops("vgg16", 64, 1024) == pytest.approx(40e9, rel=0.05)


def test_default_model_path_is_package_data() -> None:
    path = default_model_path()
    assert path.name == "lc2-light" and path.parent.name == "models"


def test_shipped_model_loads_and_encodes() -> None:
    model = load_model()
    meta = read_model_config(default_model_path())
    assert model.name == "lc2-light" and model.input_shape == (32, 128)
    assert model.range_encoder.weights_sha256 == meta["encoders"]["range"]["sha256"]
    pano = np.full((64, 1024), 12.0, dtype=np.float32)
    x = model.prepare_range(pano, preset("os1-64"), CAM)
    d = model.range_encoder.encode(x[None])
    assert d.shape == (1, meta["encoders"]["range"]["dim"])
    np.testing.assert_allclose(np.linalg.norm(d), 1.0, atol=1e-5)


def test_model_versions_keep_their_input_frame(tmp_path) -> None:
    """Version 2 (camera-defined frame) is what new models are; a version-1 model keeps the
    paper's LiDAR-row input and its disparity rows through save and load."""
    cfg = ModelConfig(input_height=8, input_width=16)
    new = build_model(cfg)
    save_model(new, tmp_path / "v2")
    assert read_model_config(tmp_path / "v2")["version"] == 2
    assert load_model(tmp_path / "v2").frame.kind == "camera"
    old = build_model(cfg, frame_kind="lidar", disparity_rows=(0.25, 0.75))
    save_model(old, tmp_path / "v1")
    meta = read_model_config(tmp_path / "v1")
    assert meta["version"] == 1 and meta["disparity_rows"] == [0.25, 0.75]
    back = load_model(tmp_path / "v1")
    assert back.frame.kind == "lidar" and back.frame.disparity_rows == (0.25, 0.75)
    # the LiDAR-row frame crops the panorama's columns in the camera's FoV, all rows
    pano = np.full((16, 256), 10.0, dtype=np.float32)
    pano[:, 120:136] = 5.0  # straight ahead is nearer
    ahead, behind = back.prepare_range_crops(pano, LIDAR, CAM, 2)
    assert ahead.shape == (8, 16) and ahead[:, 7:9].mean() > behind[:, 7:9].mean()
    disp = np.ones((40, 16), dtype=np.float32)
    disp[:10] = 2.0  # the top quarter is cut away by the rows (0.25, 0.75)
    np.testing.assert_allclose(back.prepare_disparity(disp, CAM), 1 / back.depth.clip)
    with pytest.raises(ModelError, match="disparity_rows"):
        build_model(cfg, frame_kind="lidar", disparity_rows=(0.8, 0.2))


def test_model_path_finds_shipped_models_by_name(tmp_path, monkeypatch) -> None:
    from lc2_core.model import model_path

    assert model_path("") == default_model_path()
    assert model_path("lc2-light-any") == default_model_path().parent / "lc2-light-any"
    assert model_path("lc2-light-any").is_dir()
    monkeypatch.chdir(tmp_path)
    (tmp_path / "lc2-light-any").mkdir()  # a directory of that name here wins
    assert model_path("lc2-light-any") == Path("lc2-light-any")
    assert model_path(tmp_path / "mine") == tmp_path / "mine"
