"""Model files: safetensors weights plus a JSON config, verified by sha256 on load.

A model directory holds exactly::

    config.json        {"format": "lc2-model", "version": 2 (1), "name", "model": {...},
                        "depth": {...}, ("disparity_rows": [top, bottom] in version 1),
                        "weights_file": "model.safetensors", "weights_sha256",
                        "encoders": {"range": {"dim", "sha256"}, "disparity": {...}},
                        "training": {...free-form provenance}}
    model.safetensors  tensors named ``range.<param>`` and ``disparity.<param>``

Nothing is ever unpickled: anything but safetensors is refused. Version 2 models see the
camera-defined input frame (``model.input_band_deg``, :mod:`lc2_core.frame`); version 1
models see the paper's input (the LiDAR's own rows, the camera cut to ``disparity_rows``)
and are loaded with that frame.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any

import safetensors.torch
import torch

from lc2_core.config import DepthConfig, ModelConfig
from lc2_core.dataset import CameraModel
from lc2_core.io import atomic_open, atomic_write_json
from lc2_core.model.encoder import LC2Model, build_model, pick_device
from lc2_core.model.errors import ModelError
from lc2_core.model.select import LIDAR_ROWS_MODEL, auto_model, is_auto
from lc2_core.sensors import LidarModel

__all__ = ["ARCH_KEYS", "FORMAT", "PACKAGED", "VERSION", "WEIGHTS_FILE", "default_model_path",
           "load_model", "model_path", "model_state", "read_model_config", "save_model"]

FORMAT = "lc2-model"
WEIGHTS_FILE = "model.safetensors"
# ModelConfig fields that define the architecture and preprocessing (saved with the weights);
# the rest (weights path, inference path, device, threads) are run-time choices.
ARCH_KEYS = ("variant", "pooling", "clusters", "pca_dim", "input_height", "input_width",
              "input_band_deg", "tolerance", "seed")
VERSION = 2


PACKAGED = Path(__file__).resolve().parent.parent / "models"


def default_model_path() -> Path:
    """The shipped light model, ``lc2_core/models/lc2-light/`` (package data)."""
    return PACKAGED / "lc2-light"


def model_path(weights: str | Path | None, lidar: LidarModel | None = None,
               camera: CameraModel | None = None) -> Path:
    """Where ``model.weights`` points.

    * '' / ``auto``: the shipped model that fits the rig (``lidar`` and ``camera``,
      :func:`lc2_core.model.select.auto_model`); without a rig, :func:`default_model_path`.
    * ``None``: :func:`default_model_path`.
    * The name of a shipped model (``lc2-light``, ``lc2-light-any``): its package
      directory, unless a directory of that name exists here.
    * Anything else: that directory.
    """
    if weights is None:
        return default_model_path()
    if is_auto(str(weights)):
        if lidar is None or camera is None:
            return default_model_path()
        rows = read_model_config(PACKAGED / LIDAR_ROWS_MODEL).get("disparity_rows", (0.0, 1.0))
        weights = auto_model(lidar, camera, (float(rows[0]), float(rows[1])))
    path = Path(weights)
    if not path.exists() and len(path.parts) == 1 and (PACKAGED / path.name).is_dir():
        return PACKAGED / path.name
    return path


def model_state(model: LC2Model) -> dict[str, torch.Tensor]:
    """Both branches' weights as one flat, CPU, contiguous tensor dict."""
    out: dict[str, torch.Tensor] = {}
    for modality in ("range", "disparity"):
        for key, value in model.encoder(modality).state_dict().items():
            out[f"{modality}.{key}"] = value.detach().cpu().contiguous()
    return out


def save_model(model: LC2Model, directory: str | Path,
               training: dict[str, Any] | None = None) -> Path:
    """Write ``model.safetensors`` and ``config.json`` into ``directory`` (atomically each).

    Args:
        model: the model.
        directory: target directory (created).
        training: free-form provenance stored under ``"training"`` (command, data, time).

    Returns:
        The directory.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    data = safetensors.torch.save(model_state(model))
    with atomic_open(directory / WEIGHTS_FILE, "wb") as fh:
        fh.write(data)
    arch = {k: getattr(model.cfg, k) for k in ARCH_KEYS}
    legacy = model.frame.kind == "lidar"
    meta = {
        "format": FORMAT, "version": 1 if legacy else VERSION, "name": model.name,
        "model": arch, "depth": dataclasses.asdict(model.depth),
        **({"disparity_rows": list(model.frame.disparity_rows)} if legacy else {}),
        "weights_file": WEIGHTS_FILE,
        "weights_sha256": hashlib.sha256(data).hexdigest(),
        "encoders": {m: {"dim": model.encoder(m).dim,
                         "sha256": model.encoder(m).weights_sha256}
                     for m in ("range", "disparity")},
        "training": training or {},
    }
    atomic_write_json(directory / "config.json", meta)
    return directory


def read_model_config(directory: str | Path) -> dict[str, Any]:
    """The parsed ``config.json`` of a model directory, checked for format and version.

    Raises:
        ModelError: missing, unreadable or foreign config.
    """
    path = Path(directory) / "config.json"
    try:
        meta = json.loads(path.read_text())
    except OSError as exc:
        raise ModelError(f"model config {path} cannot be read: {exc.strerror or exc}") from exc
    except json.JSONDecodeError as exc:
        raise ModelError(f"model config {path} is not valid JSON: {exc}") from exc
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ModelError(f"{path} is not an lc2 model config (format must be {FORMAT!r})")
    if meta.get("version") not in (1, VERSION):
        raise ModelError(f"{path}: unsupported model version {meta.get('version')!r}")
    return meta


def load_model(directory: str | Path | None = None, cfg: ModelConfig | None = None,
               lidar: LidarModel | None = None, camera: CameraModel | None = None) -> LC2Model:
    """Load a model directory written by :func:`save_model`.

    Args:
        directory: the model directory, a shipped model's name, or '' / ``auto``
            (:func:`model_path`); ``None`` = :func:`default_model_path`.
        cfg: run-time choices (``inference``, ``device``, ``threads``) are taken from it; the
            architecture always comes from the saved config.
        lidar, camera: the rig, for '' / ``auto``.

    Returns:
        The model in eval mode.

    Raises:
        ModelError: not a directory, missing/foreign config, a weight file that is not
            safetensors, a checksum mismatch, or weights that do not fit the architecture.
    """
    directory = model_path(directory, lidar, camera)
    if not directory.is_dir():
        if directory.is_file():
            raise ModelError(f"{directory} is a file; a model is a directory holding "
                             f"config.json and {WEIGHTS_FILE} (nothing else is loaded)")
        raise ModelError(f"model directory {directory} does not exist")
    meta = read_model_config(directory)
    weights = directory / str(meta.get("weights_file", ""))
    if weights.name != WEIGHTS_FILE or weights.suffix != ".safetensors":
        raise ModelError(f"{directory}: weights must be {WEIGHTS_FILE} (safetensors); "
                         f"refusing {meta.get('weights_file')!r}")
    try:
        data = weights.read_bytes()
    except OSError as exc:
        raise ModelError(f"cannot read {weights}: {exc.strerror or exc}") from exc
    digest = hashlib.sha256(data).hexdigest()
    if digest != meta.get("weights_sha256"):
        raise ModelError(f"{weights}: sha256 {digest[:12]}... does not match the config's "
                         f"{str(meta.get('weights_sha256'))[:12]}... (corrupt or replaced)")
    runtime = cfg or ModelConfig()
    try:
        arch = {k: v for k, v in meta["model"].items() if k in ARCH_KEYS}
        model_cfg = dataclasses.replace(runtime, **arch)
        depth = DepthConfig(**meta["depth"])
        legacy = meta["version"] == 1
        rows = tuple(float(r) for r in meta.get("disparity_rows", (0.0, 1.0)))
    except (KeyError, TypeError, ValueError) as exc:
        raise ModelError(f"{directory}/config.json: bad model section: {exc}") from exc
    try:
        tensors = safetensors.torch.load(data)
    except Exception as exc:  # safetensors raises its own error types
        raise ModelError(f"{weights} is not a valid safetensors file: {exc}") from exc
    model = build_model(dataclasses.replace(model_cfg, device="cpu"), depth,
                        name=meta.get("name") or None,
                        frame_kind="lidar" if legacy else "camera",
                        disparity_rows=rows)  # type: ignore[arg-type]
    for modality in ("range", "disparity"):
        prefix = f"{modality}."
        part = {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}
        enc = model.encoder(modality)
        try:
            enc.load_state_dict(part, strict=True)
        except RuntimeError as exc:
            raise ModelError(f"{weights}: {modality} weights do not fit the saved "
                             f"architecture: {exc}") from exc
    model.eval()
    return model.to(pick_device(runtime.device))
