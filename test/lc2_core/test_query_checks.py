"""Queries are checked before they are scored: a range image with too few valid pixels
gives no descriptor; what the pipeline (lc2 offline) counts instead (no ROS needed)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lc2_core.config import Config, ModelConfig
from lc2_core.errors import SparseQueryError
from lc2_core.model import build_model
from lc2_core.pipeline import EncoderStage


@pytest.fixture(scope="module")
def stage() -> EncoderStage:
    model = build_model(ModelConfig(variant="light", pooling="netvlad", clusters=8, pca_dim=64,
                                    inference="eager", seed=3))
    return EncoderStage(Config(), model)


def _scan(fill: float, seed: int = 0) -> np.ndarray:
    """A 64 x 1024 range image whose first ``fill`` fraction of pixels hold returns."""
    rng = np.random.default_rng(seed)
    img = rng.uniform(2.0, 40.0, (64, 1024)).astype(np.float32)
    img.reshape(-1)[round(fill * img.size):] = 0.0
    return img


def test_encoder_stage_refuses_sparse_range_images(stage: EncoderStage) -> None:
    """An all-zero or empty range image used to yield a unit descriptor (and candidates)."""
    assert Config().retrieval.min_valid_fraction == 0.05
    for img in (np.zeros((64, 1024), np.float32), _scan(0.049),
                np.full((64, 1024), np.nan, np.float32), -_scan(1.0)):
        with pytest.raises(SparseQueryError, match="valid pixels") as info:
            stage.encode_range(img)
        assert info.value.reason == "sparse_range_image"
        assert info.value.valid_fraction < 0.05
    desc = stage.encode_range(_scan(0.051))
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-5)
    # 0 turns the check off
    cfg = Config()
    off = EncoderStage(dataclasses.replace(
        cfg, retrieval=dataclasses.replace(cfg.retrieval, min_valid_fraction=0.0)), stage.model)
    assert off.encode_range(np.zeros((64, 1024), np.float32)).shape == (2, 64)
