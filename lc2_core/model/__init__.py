"""Place encoders of lc2: backbones, pooling, the two-branch model and its files.

Public API::

    model = build_model(cfg.model)           # untrained, seeded
    enc = model.range_encoder                # or model.disparity_encoder
    enc.encode(inputs)                       # (N, h, w) -> (N, dim) float32, L2-normalised
    x = model.prepare_range(rng, lidar, cam, yaw)  # range image -> the camera's view
    x = model.prepare_disparity(disp, cam)   # unscaled disparity -> network input
    save_model(model, dir); load_model(dir)  # safetensors + config.json (sha256-checked)
"""

from __future__ import annotations

from lc2_core.model.encoder import (
    MODALITIES,
    Encoder,
    LC2Model,
    build_model,
    crop_offsets_deg,
    pick_device,
)
from lc2_core.model.errors import EvaluationError, ModelError, TrainError
from lc2_core.model.io import (
    default_model_path,
    load_model,
    model_path,
    read_model_config,
    save_model,
)

__all__ = [
    "MODALITIES",
    "Encoder",
    "EvaluationError",
    "LC2Model",
    "ModelError",
    "TrainError",
    "build_model",
    "crop_offsets_deg",
    "default_model_path",
    "load_model",
    "model_path",
    "pick_device",
    "read_model_config",
    "save_model",
]
