"""Town and routes: a closed street loop, continuous session paths, U-turns, sampling."""

from __future__ import annotations

import numpy as np
import pytest

from lc2_core.config import SimConfig
from lc2_core.errors import SimError
from lc2_core.geometry import yaw_matrix
from lc2_core.sim.route import block_laps, loop_route, sample_session, session_path
from lc2_core.sim.town import CLASS_NAMES, build_town


@pytest.fixture(scope="module")
def town():
    return build_town(SimConfig(blocks_x=4, blocks_y=4), np.random.default_rng(5))


def test_town_content(town) -> None:
    counts = np.bincount(town.static.cls, minlength=len(CLASS_NAMES))
    named = dict(zip(CLASS_NAMES, counts, strict=True))
    assert named["sidewalk"] == 16
    assert named["building"] > 50 and named["pole"] > 30 and named["crown"] > 10
    assert len(town.cars) > 50
    assert (town.static.zmax > town.static.zmin).all()
    # buildings of varied height, some with set-backs / canopies off the ground
    b = town.static.cls == 1
    assert np.ptp(town.static.zmax[b]) > 10 and (town.static.zmin[b] > 0).any()
    again = build_town(SimConfig(blocks_x=4, blocks_y=4), np.random.default_rng(5))
    np.testing.assert_array_equal(again.static.centre, town.static.centre)


def test_loop_follows_streets(town) -> None:
    base = loop_route(town, 800.0, np.random.default_rng(1))
    assert base.closed and 700 < base.length < 1100
    xy = base.xy
    step = np.linalg.norm(np.diff(np.vstack([xy, xy[:1]]), axis=0), axis=1)
    assert step.max() < 0.2
    # every point is on a street (near a grid line), away from the blocks
    dx = np.abs(xy[:, 0:1] - town.xs[None]).min(axis=1)
    dy = np.abs(xy[:, 1:2] - town.ys[None]).min(axis=1)
    assert (np.minimum(dx, dy) < 3.0).all()


def test_session_path_with_u_turn(town) -> None:
    base = loop_route(town, 800.0, np.random.default_rng(1))
    path = session_path(base, 500.0, start=100.0, direction=-1, offset=-1.5,
                        reverse_fraction=0.4, rng=np.random.default_rng(2))
    cum = path.cum
    assert cum[-1] == pytest.approx(500 + np.pi * 1.5, abs=3)
    assert np.diff(path.xy, axis=0).__abs__().max() < 0.3  # continuous
    # after the U-turn the path comes back: it ends where it was at 20 % of its length
    at_20 = path.xy[np.searchsorted(cum, 0.2 * 500)]
    assert np.linalg.norm(path.xy[-1] - at_20) < 4.0
    # heading turned by ~180 deg during the U-turn (compare 5 m before and after it)
    k = np.searchsorted(cum, 0.6 * 500)
    before = path.yaw[k - 50]
    after = path.yaw[min(np.searchsorted(cum, 0.6 * 500 + np.pi * 1.5 + 5), len(cum) - 1)]
    assert np.cos(after - before) < -0.9


def test_sampling(town) -> None:
    base = loop_route(town, 800.0, np.random.default_rng(1))
    path = session_path(base, 300.0, start=0.0, direction=1, offset=-1.0,
                        reverse_fraction=0.0, rng=np.random.default_rng(0))
    s = sample_session(path, spacing_m=1.0, rate_hz=0.0, image_spacing_m=5.0, speed_mps=6.0,
                       height=1.8, t0=100.0, rng=np.random.default_rng(0))
    assert 300 <= len(s.stamps) <= 303 and s.stamps[0] == 100.0  # the lane wobble adds a bit
    assert np.all(np.diff(s.stamps) > 0)
    speed = 1.0 / np.diff(s.stamps)
    assert 3.0 < np.median(speed) < 9.0
    assert 60 <= len(s.image_index) <= 61 and (np.diff(s.distance[s.image_index]) > 4.9).all()
    np.testing.assert_allclose(s.gt.positions[:, 2], 1.8)
    with pytest.raises(SimError, match="too short"):
        sample_session(path, spacing_m=400.0, rate_hz=0.0, image_spacing_m=5.0,
                       speed_mps=6.0, height=1.8, t0=0.0, rng=np.random.default_rng(0))


def test_block_laps_drive_around_the_block() -> None:
    """Known keyframes of laps around a 60 x 40 m block: the corners, heading along each
    side, and the second lap starting where the first did (200 m on)."""
    gt = block_laps(401, 60.0, 40.0)
    assert gt.shape == (401, 4, 4)
    for k, (x, y, yaw) in {0: (0, 0, 0), 30: (30, 0, 0), 60: (60, 0, 90), 100: (60, 40, 180),
                           160: (0, 40, 270), 200: (0, 0, 0), 400: (0, 0, 0)}.items():
        np.testing.assert_allclose(gt[k, :2, 3], (x, y), atol=1e-9, err_msg=str(k))
        np.testing.assert_allclose(gt[k, :2, :2], yaw_matrix(np.radians(yaw))[:2, :2],
                                   atol=1e-9, err_msg=str(k))
