"""Config tree: the shipped YAML, validation errors naming the key, ROS flattening."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from lc2_core.config import (
    Config,
    config_from_dict,
    default_config_path,
    flatten,
    load_config,
    render_yaml,
    unflatten,
)
from lc2_core.errors import ConfigError


def test_shipped_yaml_loads_and_holds_every_key() -> None:
    path = default_config_path()
    cfg = load_config(path)
    assert isinstance(cfg, Config)
    raw = yaml.safe_load(path.read_text())
    params = raw["/**"]["ros__parameters"]
    shipped = {f"{s}.{k}" for s, sec in params.items() for k in sec}
    # every key is in the file (empty lists are comments: ROS cannot type them)
    expected = {k for k, v in flatten(Config()).items() if v != []}
    assert shipped == expected


def test_shipped_yaml_is_current_rendering() -> None:
    assert default_config_path().read_text() == render_yaml(Config())


def test_negative_fov_names_key_and_value() -> None:
    with pytest.raises(ConfigError, match=r"camera\.hfov_deg: -90\.0 is out of range"):
        config_from_dict({"camera": {"hfov_deg": -90.0}})


@pytest.mark.parametrize(("data", "pattern"), [
    ({"sensor": {"colums": 5}}, r"unknown key\(s\) sensor\.colums"),
    ({"sensorz": {}}, r"unknown section\(s\) sensorz"),
    ({"projection": {"height": 1.5}}, r"projection\.height: expected an integer, got 1\.5"),
    ({"projection": {"use_ring": "yes"}}, r"projection\.use_ring: expected true or false"),
    ({"model": {"variant": "resnet"}}, r"model\.variant: 'resnet' is not one of"),
    ({"depth": {"clip": float("nan")}}, r"depth\.clip: expected a finite number"),
    ({"camera": {"extrinsic_xyz_m": [0, "a", 0]}}, r"camera\.extrinsic_xyz_m\[1\]"),
    ({"projection": {"height": True}}, r"expected an integer, got True"),
    ({"eval": {"query_crops": 2}}, r"eval\.query_crops is now retrieval\.query_crops"),
])
def test_bad_values_raise_with_key(data: dict, pattern: str) -> None:
    with pytest.raises(ConfigError, match=pattern):
        config_from_dict(data)


def test_int_accepted_for_float_and_defaults_kept() -> None:
    cfg = config_from_dict({"camera": {"hfov_deg": 70}})
    assert cfg.camera.hfov_deg == 70.0 and isinstance(cfg.camera.hfov_deg, float)
    assert cfg.camera.width == 640


def test_flatten_unflatten_round_trip() -> None:
    cfg = Config()
    assert config_from_dict(unflatten(flatten(cfg))) == cfg


def test_load_plain_and_ros_forms_and_overrides(tmp_path: Path) -> None:
    plain = tmp_path / "plain.yaml"
    plain.write_text("sensor:\n  preset: vlp-16\n")
    assert load_config(plain).sensor.preset == "vlp-16"
    ros = tmp_path / "ros.yaml"
    ros.write_text("range_image_node:\n  ros__parameters:\n    sensor:\n      preset: hdl-64e\n")
    cfg = load_config(ros, overrides={"keyframe.distance_m": 2.5})
    assert cfg.sensor.preset == "hdl-64e" and cfg.keyframe.distance_m == 2.5


def test_bad_file_errors_name_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("camera:\n  hfov_deg: -1\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml: camera\.hfov_deg: -1\.0"):
        load_config(bad)
    with pytest.raises(ConfigError, match="cannot read config"):
        load_config(tmp_path / "missing.yaml")
    broken = tmp_path / "broken.yaml"
    broken.write_text("a: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(broken)


def test_registered_overlay_loads() -> None:
    from lc2_core.config import default_config_path, load_config

    cfg = load_config(default_config_path().parent / "registered.yaml")
    assert cfg.registration.enabled and cfg.pose_graph.loop_sigma == 3.0
    assert cfg.pose_graph.odom_sigma == 0.1  # the rest stays the defaults
