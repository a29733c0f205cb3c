"""Monocular error model: realism against published accuracy, scale, structure, night."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from lc2_core.config import CameraConfig, Config, SimConfig, SimMonoConfig
from lc2_core.sim import build_world
from lc2_core.sim.mono import depth_metrics, monocular_disparity
from lc2_core.sim.raycast import Prims
from lc2_core.sim.route import sample_session, session_path
from lc2_core.sim.sensors import camera_model, camera_rig, render_depth

OFF = SimMonoConfig(scale_log_range=0.0, day_noise=0.0, night_noise=0.0, day_distortion=0.0,
                    night_distortion=0.0, day_gamma=0.0, night_gamma=0.0, day_blur=0.0,
                    night_blur=0.0, edge_shift=0.0, thin_structure=0.0, night_dropout=0.0,
                    night_far_noise=0.0)


@pytest.fixture(scope="module")
def depths() -> list[np.ndarray]:
    """Ground-truth depth images along a street loop of a small town."""
    cfg = Config(sim=SimConfig(blocks_x=3, blocks_y=3, route_length_m=300.0))
    world = build_world(cfg)
    prims = Prims.concat([world.town.static, world.town.cars.prims(
        np.ones(len(world.town.cars), bool), np.zeros(len(world.town.cars)))])
    path = session_path(world.base, 300.0, start=0.0, direction=1, offset=-1.0,
                        reverse_fraction=0.0, rng=np.random.default_rng(0))
    samples = sample_session(path, spacing_m=12.0, rate_hz=0.0, image_spacing_m=12.0,
                             speed_mps=6.0, height=1.8, t0=0.0, rng=np.random.default_rng(0))
    rig = camera_rig(camera_model(CameraConfig(), 0.5))
    return [render_depth(prims, p, rig, 150.0) for p in samples.gt.poses]


def _metrics(depths: list[np.ndarray], night: bool, cfg: SimMonoConfig):
    out = []
    for i, d in enumerate(depths):
        disp, scale = monocular_disparity(d, night, cfg, np.random.default_rng(i))
        out.append((depth_metrics(disp, d), scale, disp))
    return out


def test_day_matches_published_accuracy_and_night_is_worse(depths: list[np.ndarray]) -> None:
    assert len(depths) >= 20
    day = _metrics(depths, False, SimMonoConfig())
    night = _metrics(depths, True, SimMonoConfig())
    abs_day = np.mean([m.abs_rel for m, _, _ in day])
    d1_day = np.mean([m.delta1 for m, _, _ in day])
    abs_night = np.mean([m.abs_rel for m, _, _ in night])
    d1_night = np.mean([m.delta1 for m, _, _ in night])
    # ManyDepth 0.098 / Monodepth2 0.115 AbsRel on KITTI; delta < 1.25 ~0.88-0.90
    assert 0.08 <= abs_day <= 0.13, abs_day
    assert 0.86 <= d1_day <= 0.95, d1_day
    assert abs_night >= 0.2 and d1_night < d1_day - 0.15, (abs_night, d1_night)
    # night loses whole regions (dark blobs)
    lost_day = np.mean([((disp == 0) & (d > 0)).mean() for (_, _, disp), d in zip(day, depths,
                                                                                 strict=True)])
    lost_night = np.mean([((disp == 0) & (d > 0)).mean()
                          for (_, _, disp), d in zip(night, depths, strict=True)])
    assert lost_day < 0.01 and 0.04 < lost_night < 0.15


def test_unknown_scale_is_as_configured(depths: list[np.ndarray]) -> None:
    res = _metrics(depths, False, SimMonoConfig())
    applied = np.log([s for _, s, _ in res])
    measured = np.log([m.scale for m, _, _ in res])  # median scaling undoes the scale
    assert np.abs(applied).max() <= 0.3 + 1e-9
    assert np.abs(measured).max() > np.log(1.2)  # off by 20 % or more before scaling
    assert np.corrcoef(applied, -measured)[0, 1] > 0.9
    draws = [monocular_disparity(depths[0], False, SimMonoConfig(scale_log_range=0.5),
                                 np.random.default_rng(k))[1] for k in range(200)]
    logs = np.log(draws)
    assert logs.min() > -0.5 and logs.max() < 0.5 and np.ptp(logs) > 0.9
    assert np.std(logs) == pytest.approx(0.5 / np.sqrt(3), rel=0.15)  # uniform in log


def test_all_errors_off_is_exact_and_each_error_adds_error(depths: list[np.ndarray]) -> None:
    d = depths[3]
    disp, scale = monocular_disparity(d, False, OFF, np.random.default_rng(0))
    assert scale == 1.0
    ok = d > 0
    np.testing.assert_allclose(1.0 / disp[ok], d[ok], rtol=1e-4)
    assert (disp[~ok] == 0).all()  # sky is invalid
    base = np.mean([depth_metrics(monocular_disparity(x, False, OFF,
                                                      np.random.default_rng(0))[0], x).abs_rel
                    for x in depths[:6]])
    assert base < 1e-3
    for field, value in (("day_noise", 0.06), ("day_distortion", 0.1), ("day_blur", 0.006),
                         ("edge_shift", 0.006), ("day_gamma", 0.1)):
        cfg = replace(OFF, **{field: value})
        err = np.mean([depth_metrics(monocular_disparity(x, False, cfg,
                                                         np.random.default_rng(1))[0],
                                     x).abs_rel for x in depths[:6]])
        assert err > 0.005, field


def test_thin_structures_vanish() -> None:
    depth = np.full((64, 160), 30.0, np.float32)
    depth[10:60, 80:82] = 5.0  # a 2-px pole
    depth[10:60, 20:40] = 5.0  # a 20-px wide box
    cfg = replace(OFF, thin_structure=0.02)  # 3 px at this width
    disp, _ = monocular_disparity(depth, False, cfg, np.random.default_rng(0))
    est = 1.0 / disp
    np.testing.assert_allclose(est[10:60, 80:82], 30.0, rtol=1e-4)
    np.testing.assert_allclose(est[12:58, 22:38], 5.0, rtol=1e-4)
