"""Typed, validated configuration: one tree for the CLI and for the ROS parameters.

The tree is a :class:`Config` of sections (``sensor``, ``projection``, ...), each a frozen
dataclass whose fields carry their bounds in ``metadata``. :func:`load_config` reads
``config/lc2.yaml`` (or any YAML with a subset of the keys) over the defaults and rejects
unknown keys, wrong types and out-of-range values with a :class:`~lc2_core.errors.ConfigError`
that names the dotted key and the offending value.

The ROS nodes declare exactly the flattened keys of :func:`flatten` (``section.field``), so
the same YAML, nested under ``<node>: ros__parameters:``, serves ``--ros-args --params-file``.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from lc2_core.errors import ConfigError

__all__ = [
    "CameraConfig",
    "Config",
    "DatabaseConfig",
    "DepthConfig",
    "KeyframeConfig",
    "ModelConfig",
    "NodesConfig",
    "PoseGraphConfig",
    "ProjectionConfig",
    "RetrievalConfig",
    "SensorConfig",
    "config_from_dict",
    "config_to_dict",
    "default_config_path",
    "flatten",
    "flatten_mapping",
    "load_config",
    "render_yaml",
    "unflatten",
]


def _p(default: Any, doc: str, **bounds: Any) -> Any:
    """A dataclass field with a docstring and optional bounds (ge, gt, le, lt, choices)."""
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata={"doc": doc, **bounds})
    return field(default=default, metadata={"doc": doc, **bounds})


@dataclass(frozen=True)
class SensorConfig:
    """The LiDAR: a preset name, or a custom beam-elevation table."""

    preset: str = _p("os1-64", "Sensor preset (see lc2_core.sensors.PRESETS) or 'custom'.")
    beam_elevations_deg: list[float] = _p(
        [], "Custom beam elevations, top row first, degrees (only with preset 'custom')."
    )
    columns: int = _p(0, "Columns per revolution; 0 keeps the preset's.", ge=0, le=16384)
    max_range_m: float = _p(0.0, "Sensor maximum range; 0 keeps the preset's.", ge=0.0)


@dataclass(frozen=True)
class ProjectionConfig:
    """Range-image projection (paper eq. 1)."""

    height: int = _p(0, "Rows of the range image; 0 = the sensor's beam count.", ge=0, le=4096)
    width: int = _p(0, "Columns of the range image; 0 = the sensor's columns.", ge=0, le=16384)
    min_range_m: float = _p(0.5, "Returns closer than this are dropped (ego vehicle).", ge=0.0)
    max_range_m: float = _p(0.0, "Returns beyond this are dropped; 0 = no limit.", ge=0.0)
    use_ring: bool = _p(True, "Use the cloud's ring field for the row when it has one.")


@dataclass(frozen=True)
class CameraConfig:
    """The pinhole camera whose disparity images form the database."""

    width: int = _p(640, "Image width, pixels.", gt=0, le=8192)
    height: int = _p(512, "Image height, pixels.", gt=0, le=8192)
    hfov_deg: float = _p(90.0, "Horizontal field of view, degrees.", gt=0.0, lt=180.0)
    yaw_deg: float = _p(0.0, "Camera yaw relative to the LiDAR x axis (CCW), degrees.",
                        ge=-180.0, le=180.0)
    extrinsic_xyz_m: list[float] = _p(
        [0.1, 0.0, -0.1], "Camera optical centre in the LiDAR frame (x, y, z), metres."
    )


@dataclass(frozen=True)
class DepthConfig:
    """The shared depth domain: inverse depth, scale-normalised per image."""

    min_depth_m: float = _p(0.5, "Depths below this are invalid.", gt=0.0)
    max_depth_m: float = _p(80.0, "Depths beyond this are invalid.", gt=0.0)
    clip: float = _p(4.0, "Normalised disparity (disparity / median) is clipped here, then "
                     "divided by it, so images lie in [0, 1].", gt=0.0)


@dataclass(frozen=True)
class ModelConfig:
    """Encoders: backbone, pooling, projection and the inference path."""

    variant: str = _p("light", "Backbone: 'vgg16' (paper, to conv5_3) or 'light'.",
                      choices=("vgg16", "light"))
    pooling: str = _p("netvlad", "Pooling: 'gem' (phase 1) or 'netvlad' (phase 2).",
                      choices=("gem", "netvlad"))
    clusters: int = _p(64, "NetVLAD clusters.", ge=1, le=1024)
    pca_dim: int = _p(1024, "Output dimension of the PCA-whitening projection; 0 = none.",
                      ge=0, le=65536)
    input_height: int = _p(64, "Network input height (rows).", ge=8, le=2048)
    input_width: int = _p(256, "Network input width for a camera-FoV crop.", ge=8, le=8192)
    weights: str = _p("", "Model directory (safetensors + JSON); '' = the shipped model.")
    inference: str = _p("auto", "Inference path: auto, eager, bf16 or onnx.",
                        choices=("auto", "eager", "bf16", "onnx"))
    device: str = _p("auto", "auto (CUDA when present), cpu or cuda.",
                     choices=("auto", "cpu", "cuda"))
    threads: int = _p(0, "CPU threads for torch; 0 = torch's default.", ge=0, le=1024)


@dataclass(frozen=True)
class DatabaseConfig:
    """The geotagged disparity database."""

    path: str = _p("", "Database directory.")
    index: str = _p("flat", "Search index: flat (exact), ivf or hnsw.",
                    choices=("flat", "ivf", "hnsw"))
    batch_size: int = _p(16, "Images encoded per batch when building.", ge=1, le=4096)


@dataclass(frozen=True)
class RetrievalConfig:
    """Top-N search over the database."""

    top_k: int = _p(5, "Candidates returned per query.", ge=1, le=1000)
    max_distance: float = _p(0.0, "Candidates with descriptor distance above this are dropped; "
                             "0 = keep all.", ge=0.0)
    radius_m: float = _p(0.0, "Only geotags within this radius of a position prior; 0 = off.",
                         ge=0.0)


@dataclass(frozen=True)
class KeyframeConfig:
    """Which scans become keyframes."""

    distance_m: float = _p(1.0, "Travelled distance between keyframes.", ge=0.0)
    time_s: float = _p(0.0, "Also a keyframe after this much time; 0 = distance only.", ge=0.0)
    query_distance_m: float = _p(5.0, "Travelled distance between retrieval queries.", ge=0.0)


@dataclass(frozen=True)
class PoseGraphConfig:
    """GTSAM pose graph and loop rejection (paper section III-D)."""

    odom_sigma: float = _p(0.1, "Odometry between-factor sigma (variance 1e-2, the paper's).",
                           gt=0.0)
    loop_sigma: float = _p(100.0, "Loop-factor sigma (variance 1e4, the paper's).", gt=0.0)
    geotag_sigma: float = _p(0.1, "Prior sigma tying geotag variables to their geotags.",
                             gt=0.0)
    loop_position_only: bool = _p(True, "Loops constrain position only (no geotag heading).")
    rejection: str = _p("information", "Loop rejection: information, gnc, pcm or none.",
                        choices=("information", "gnc", "pcm", "none"))
    information_threshold: float = _p(0.0, "Reject loops whose information-diagonal L2 norm "
                                      "is below this; 0 = automatic.", ge=0.0)
    max_iterations: int = _p(100, "Levenberg-Marquardt iterations.", ge=1, le=100000)


@dataclass(frozen=True)
class NodesConfig:
    """ROS-only settings shared by the nodes: frames and QoS."""

    map_frame: str = _p("map", "Global frame (REP-105).")
    odom_frame: str = _p("odom", "Odometry frame (REP-105).")
    base_frame: str = _p("base_link", "Robot body frame (REP-105).")
    qos_depth: int = _p(10, "History depth of subscriptions and publishers.", ge=1, le=10000)
    reliable: bool = _p(True, "Publish reliably (a best-effort subscriber still matches).")
    publish_tf: bool = _p(True, "Also broadcast map -> odom on /tf when tf2_ros is present.")
    diagnostics_period_s: float = _p(1.0, "Period of /diagnostics status.", gt=0.0)


@dataclass(frozen=True)
class Config:
    """The whole configuration tree."""

    sensor: SensorConfig = field(default_factory=SensorConfig)
    projection: ProjectionConfig = field(default_factory=ProjectionConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    database: DatabaseConfig = field(default_factory=DatabaseConfig)
    retrieval: RetrievalConfig = field(default_factory=RetrievalConfig)
    keyframe: KeyframeConfig = field(default_factory=KeyframeConfig)
    pose_graph: PoseGraphConfig = field(default_factory=PoseGraphConfig)
    nodes: NodesConfig = field(default_factory=NodesConfig)


def default_config_path() -> Path:
    """The shipped ``config/lc2.yaml`` (source tree or ``share/lc2`` of an install)."""
    here = Path(__file__).resolve().parent
    for candidate in (here.parent / "config" / "lc2.yaml",
                      here.parent.parent.parent.parent / "share" / "lc2" / "config" / "lc2.yaml"):
        if candidate.is_file():
            return candidate
    raise ConfigError(f"shipped config/lc2.yaml not found next to {here}")


def _check_value(key: str, value: Any, hint: Any, meta: Mapping[str, Any]) -> Any:
    """Coerce and validate one value against its annotation and bounds."""
    origin = typing.get_origin(hint)
    if origin is list:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        (item_hint,) = typing.get_args(hint)
        return [_check_value(f"{key}[{i}]", v, item_hint, {}) for i, v in enumerate(value)]
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
    elif hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
    elif hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{key}: expected a finite number, got {value!r}")
    elif hint is str and not isinstance(value, str):
        raise ConfigError(f"{key}: expected a string, got {value!r}")
    checks = (("ge", lambda v, b: v >= b, ">="), ("gt", lambda v, b: v > b, ">"),
              ("le", lambda v, b: v <= b, "<="), ("lt", lambda v, b: v < b, "<"))
    for name, ok, sym in checks:
        if name in meta and not ok(value, meta[name]):
            raise ConfigError(f"{key}: {value!r} is out of range (must be {sym} {meta[name]})")
    if "choices" in meta and value not in meta["choices"]:
        raise ConfigError(f"{key}: {value!r} is not one of {', '.join(meta['choices'])}")
    return value


def _build_section(name: str, cls: type, values: Mapping[str, Any]) -> Any:
    if not isinstance(values, Mapping):
        raise ConfigError(f"{name}: expected a mapping of keys, got {values!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise ConfigError(f"{name}: unknown key(s) {', '.join(f'{name}.{k}' for k in unknown)}; "
                          f"known: {', '.join(fields)}")
    kwargs = {k: _check_value(f"{name}.{k}", v, hints[k], fields[k].metadata)
              for k, v in values.items()}
    return cls(**kwargs)


def config_from_dict(data: Mapping[str, Any] | None) -> Config:
    """Build a validated :class:`Config` from a nested mapping (missing keys keep defaults).

    Raises:
        ConfigError: unknown section or key, wrong type, or out-of-range value.
    """
    data = {} if data is None else data
    if not isinstance(data, Mapping):
        raise ConfigError(f"config: expected a mapping of sections, got {type(data).__name__}")
    sections = {f.name: f for f in dataclasses.fields(Config)}
    hints = typing.get_type_hints(Config)
    unknown = sorted(set(data) - set(sections))
    if unknown:
        raise ConfigError(f"config: unknown section(s) {', '.join(unknown)}; "
                          f"known: {', '.join(sections)}")
    return Config(**{k: _build_section(k, hints[k], v or {}) for k, v in data.items()})


def load_config(path: str | Path | None = None,
                overrides: Mapping[str, Any] | None = None) -> Config:
    """Load a YAML config over the defaults, then apply dotted ``overrides``.

    Args:
        path: YAML file; ``None`` loads the shipped ``config/lc2.yaml``. A file written for
            ROS (``<node>: {ros__parameters: {...}}``) is accepted too: its
            ``ros__parameters`` mappings are merged.
        overrides: flat ``{"section.field": value}`` applied last (e.g. from the CLI).

    Raises:
        ConfigError: unreadable YAML or any invalid key or value.
    """
    path = default_config_path() if path is None else Path(path)
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except OSError as exc:
        raise ConfigError(f"cannot read config {path}: {exc.strerror or exc}") from exc
    except yaml.YAMLError as exc:
        raise ConfigError(f"config {path} is not valid YAML: {exc}") from exc
    if isinstance(raw, Mapping) and raw and all(
        isinstance(v, Mapping) and "ros__parameters" in v for v in raw.values()
    ):
        merged: dict[str, Any] = {}
        for node in raw.values():
            merged.update(flatten_mapping(node["ros__parameters"]))
        raw = unflatten(merged)
    if overrides:
        base = flatten_mapping(raw) if isinstance(raw, Mapping) else {}
        base.update(overrides)
        raw = unflatten(base)
    try:
        return config_from_dict(raw)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def config_to_dict(cfg: Config) -> dict[str, dict[str, Any]]:
    """The nested plain-data form of a config (YAML / JSON serialisable)."""
    return dataclasses.asdict(cfg)


def flatten_mapping(data: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Flatten nested mappings to dotted keys (``{"a": {"b": 1}} -> {"a.b": 1}``)."""
    out: dict[str, Any] = {}
    for key, value in data.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten_mapping(value, f"{dotted}."))
        else:
            out[dotted] = value
    return out


def flatten(cfg: Config) -> dict[str, Any]:
    """``section.field -> value`` for every key: the ROS parameter names."""
    return flatten_mapping(config_to_dict(cfg))


def unflatten(flat: Mapping[str, Any]) -> dict[str, Any]:
    """Inverse of :func:`flatten` for ``section.field`` keys."""
    out: dict[str, Any] = {}
    for key, value in flat.items():
        section, sep, name = key.partition(".")
        if not sep or not name:
            raise ConfigError(f"{key}: expected a 'section.field' key")
        out.setdefault(section, {})[name] = value
    return out


def _yaml_scalar(value: Any) -> str:
    text = yaml.safe_dump(value, default_flow_style=True, width=1000).strip()
    return text.removesuffix("...").strip()


def render_yaml(cfg: Config | None = None, *, ros: bool = True) -> str:
    """The config as commented YAML: every key with its doc and bounds.

    With ``ros`` (the shipped form) the tree sits under ``/**: ros__parameters:`` so the one
    file is both the CLI config and a ROS 2 ``--params-file`` for every lc2 node. Empty lists
    are written as comments: ROS parameter files cannot type an empty sequence.
    """
    cfg = cfg or Config()
    pad = "    " if ros else ""
    lines = ["# lc2 configuration: one tree for the `lc2` CLI and the ROS 2 nodes.",
             "# Generated by `lc2 config show`; every key is optional (defaults apply).", ""]
    if ros:
        lines += ["/**:", "  ros__parameters:"]
    for sec in dataclasses.fields(Config):
        section = getattr(cfg, sec.name)
        doc = (type(section).__doc__ or "").strip().splitlines()[0]
        lines.append(f"{pad}{sec.name}:  # {doc}")
        for f in dataclasses.fields(section):
            value = getattr(section, f.name)
            meta = f.metadata
            bounds = [f"{sym} {meta[k]}" for k, sym in
                      (("ge", ">="), ("gt", ">"), ("le", "<="), ("lt", "<")) if k in meta]
            if "choices" in meta:
                bounds.append("one of " + "|".join(meta["choices"]))
            comment = meta.get("doc", "") + (f" [{', '.join(bounds)}]" if bounds else "")
            entry = f"{f.name}: {_yaml_scalar(value)}"
            if isinstance(value, list) and not value:
                entry = "# " + entry
            lines.append(f"{pad}  {entry}  # {comment}")
    return "\n".join(lines) + "\n"
