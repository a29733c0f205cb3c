"""``model.weights: auto``: the shipped model whose input fits the rig."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lc2_core.config import CameraConfig, Config, SensorConfig
from lc2_core.frame import camera_from_config
from lc2_core.model import default_model_path, model_path, read_model_config
from lc2_core.model.select import (
    ANY_LIDAR_MODEL,
    FIT_TOLERANCE_DEG,
    LIDAR_ROWS_MODEL,
    auto_model,
    is_auto,
    lidar_rows_mismatch_deg,
)
from lc2_core.sensors import LidarModel, preset

ROWS = tuple(read_model_config(default_model_path())["disparity_rows"])
CAMERA = camera_from_config(CameraConfig())


def _camera(**kw: object) -> object:
    return camera_from_config(dataclasses.replace(CameraConfig(), **kw))


def test_the_lidar_row_model_fits_its_own_rig_exactly() -> None:
    # its camera cut is the +-22.5 deg of the default camera: the OS1-64's FoV
    assert lidar_rows_mismatch_deg(ROWS, preset("os1-64"), CAMERA) == pytest.approx(0.0, abs=0.01)
    assert auto_model(preset("os1-64"), CAMERA, ROWS) == LIDAR_ROWS_MODEL
    assert auto_model(preset("os1-128"), CAMERA, ROWS) == LIDAR_ROWS_MODEL


@pytest.mark.parametrize(("lidar", "mismatch"), [("vlp-16", 7.5), ("hdl-64e", 20.5)])
def test_other_lidars_take_the_any_lidar_model(lidar: str, mismatch: float) -> None:
    # VLP-16: +-15 against +-22.5; HDL-64E: the top edge +2 against +22.5
    assert lidar_rows_mismatch_deg(ROWS, preset(lidar), CAMERA) == pytest.approx(mismatch,
                                                                                 abs=0.05)
    assert auto_model(preset(lidar), CAMERA, ROWS) == ANY_LIDAR_MODEL


def test_a_custom_table_is_judged_by_its_edges() -> None:
    near = LidarModel.from_table("near", np.linspace(22.0, -22.0, 32), 1024, 100.0)
    far = LidarModel.from_table("far", np.linspace(10.0, -20.0, 32), 1024, 100.0)
    assert lidar_rows_mismatch_deg(ROWS, near, CAMERA) < FIT_TOLERANCE_DEG
    assert auto_model(near, CAMERA, ROWS) == LIDAR_ROWS_MODEL
    assert auto_model(far, CAMERA, ROWS) == ANY_LIDAR_MODEL


@pytest.mark.parametrize(("camera", "mismatch"), [
    ({"hfov_deg": 60.0}, 9.05),  # the same rows are +-13.4 deg of a 60 deg camera
    ({"pitch_deg": 3.0}, 3.0), ({"roll_deg": -3.0}, 3.0),  # ignored by the row input
    ({"yaw_deg": 90.0}, 0.0), ({"width": 320, "height": 256}, 0.0),  # the same band
])
def test_the_camera_decides_too(camera: dict[str, float], mismatch: float) -> None:
    cam = _camera(**camera)
    assert lidar_rows_mismatch_deg(ROWS, preset("os1-64"), cam) == pytest.approx(mismatch,
                                                                                 abs=0.05)
    expected = LIDAR_ROWS_MODEL if mismatch <= FIT_TOLERANCE_DEG else ANY_LIDAR_MODEL
    assert auto_model(preset("os1-64"), cam, ROWS) == expected


def test_model_path_resolves_auto_with_a_rig_only() -> None:
    assert is_auto("") and is_auto("auto") and not is_auto("lc2-light")
    packaged = default_model_path().parent
    assert model_path("", preset("vlp-16"), CAMERA) == packaged / ANY_LIDAR_MODEL
    assert model_path("auto", preset("os1-64"), CAMERA) == packaged / LIDAR_ROWS_MODEL
    # no rig known: the default file; a named model is never replaced
    assert model_path("auto") == default_model_path()
    assert model_path("lc2-light", preset("vlp-16"), CAMERA) == packaged / LIDAR_ROWS_MODEL


def test_the_pipeline_loads_the_model_of_its_sensor() -> None:
    from lc2_core.pipeline import EncoderStage, database_encoder_info

    for sensor, name in (("os1-64", LIDAR_ROWS_MODEL), ("vlp-16", ANY_LIDAR_MODEL)):
        cfg = Config(sensor=SensorConfig(preset=sensor))
        stage = EncoderStage(cfg)
        assert stage.model.name == name
        # the database check expects the same model's disparity encoder
        assert (database_encoder_info(cfg).weights_sha256
                == stage.model.disparity_encoder.weights_sha256)
