"""Ray caster: against a brute-force ray marcher, known distances, the LiDAR noise model."""

from __future__ import annotations

import numpy as np
import pytest

from lc2_core.config import SimConfig
from lc2_core.dataset import beam_directions
from lc2_core.sensors import preset
from lc2_core.sim.raycast import BOX, CYLINDER, GROUND, SKY, Prims, cast
from lc2_core.sim.sensors import render_scan


def _prims(rows: list[tuple[float, ...]]) -> Prims:
    a = np.asarray(rows, dtype=np.float64)
    return Prims(a[:, 0].astype(np.int8), a[:, 1:3].copy(), a[:, 3:5].copy(), a[:, 5].copy(),
                 a[:, 6].copy(), a[:, 7].copy(), np.full(len(a), 0.5, np.float32),
                 np.zeros(len(a), np.int16))


def _random_world(rng: np.random.Generator, n: int = 40) -> Prims:
    rows = []
    for _ in range(n):
        cx, cy = rng.uniform(-40, 40, 2)
        if np.hypot(cx, cy) < 6:
            continue
        zmin = 0.0 if rng.random() < 0.6 else rng.uniform(0.2, 4.0)
        zmax = zmin + rng.uniform(0.3, 12.0)
        if rng.random() < 0.6:
            rows.append((BOX, cx, cy, rng.uniform(0.2, 6), rng.uniform(0.2, 6),
                         rng.uniform(-np.pi, np.pi), zmin, zmax))
        else:
            r = rng.uniform(0.1, 3)
            rows.append((CYLINDER, cx, cy, r, r, 0.0, zmin, zmax))
    return _prims(rows)


def _march(prims: Prims, origin: np.ndarray, z0: float, az: float, slope: float,
           max_t: float, step: float = 0.008) -> tuple[float, int]:
    """First sample along the ray inside any prism (or below ground): distance and prim."""
    t = np.arange(step, max_t, step)
    x = origin[0] + t * np.cos(az)
    y = origin[1] + t * np.sin(az)
    z = z0 + slope * t
    first, who = np.inf, SKY
    for i in range(len(prims)):
        rel = np.stack([x - prims.centre[i, 0], y - prims.centre[i, 1]])
        if prims.shape[i] == BOX:
            ca, sa = np.cos(prims.angle[i]), np.sin(prims.angle[i])
            lx = ca * rel[0] + sa * rel[1]
            ly = -sa * rel[0] + ca * rel[1]
            inside = (np.abs(lx) <= prims.half[i, 0]) & (np.abs(ly) <= prims.half[i, 1])
        else:
            inside = np.hypot(rel[0], rel[1]) <= prims.half[i, 0]
        inside &= (z >= prims.zmin[i]) & (z <= prims.zmax[i])
        hit = np.flatnonzero(inside)
        if hit.size and t[hit[0]] < first:
            first, who = float(t[hit[0]]), i
    below = np.flatnonzero(z <= 0)
    if below.size and t[below[0]] < first:
        first, who = float(t[below[0]]), GROUND
    return first, who


def test_matches_brute_force_marcher() -> None:
    rng = np.random.default_rng(3)
    prims = _random_world(rng)
    origin = np.array([0.5, -0.3])
    z0 = 1.8
    az = np.linspace(np.pi, -np.pi, 36, endpoint=False) - 0.01
    slopes = np.tan(np.radians(np.linspace(20, -20, 8)))[:, None].astype(np.float32)
    res = cast(prims, origin, z0, az, slopes, 60.0, band_rows=3)
    checked = 0
    for r in range(slopes.shape[0]):
        for c in range(az.size):
            t_ref, who = _march(prims, origin, z0, az[c], float(slopes[r, 0]), 60.0)
            if not np.isfinite(t_ref):
                assert res.prim[r, c] == SKY
                continue
            assert res.t[r, c] == pytest.approx(t_ref, abs=0.017), (r, c)
            if abs(res.t[r, c] - t_ref) < 0.007:  # not at a tie between two surfaces
                assert res.prim[r, c] == who, (r, c)
            checked += 1
    assert checked > 150
    assert (res.prim == GROUND).any() and (res.prim >= 0).sum() > 60


def test_box_at_known_distance() -> None:
    # a wall 10 m ahead (x = 10 .. 11), 40 m wide and 30 m tall, facing the sensor
    prims = _prims([(BOX, 10.5, 0.0, 0.5, 20.0, 0.0, 0.0, 30.0)])
    lidar = preset("os1-64")
    pose = np.eye(4)
    pose[2, 3] = 1.8
    exact, _ = render_scan(prims, pose, lidar, SimConfig(), None)
    az, el = beam_directions(lidar)
    mid = lidar.columns // 2
    expect = 10.0 / np.cos(az[mid]) / np.cos(el)
    hits_wall = 1.8 + 10.0 * np.tan(el) > 0  # beams that meet the wall before the ground
    np.testing.assert_allclose(exact[hits_wall, mid], expect[hits_wall], rtol=1e-5)
    ground = ~hits_wall
    np.testing.assert_allclose(exact[ground, mid], 1.8 / np.sin(-el[ground]), rtol=1e-5)
    behind = exact[:, 0]  # straight behind: only ground within range, sky above
    in_range = (el < 0) & (1.8 / np.sin(np.maximum(-el, 1e-9)) <= lidar.max_range_m)
    assert (behind[~in_range] == 0).all() and (behind[in_range] > 0).all()
    noisy, inten = render_scan(prims, pose, lidar, SimConfig(lidar_range_noise_m=0.02,
                                                             lidar_dropout=0.0),
                               np.random.default_rng(0))
    cols = slice(mid - 100, mid + 100)
    ok = (noisy[hits_wall, cols] > 0) & (exact[hits_wall, cols] > 0)
    err = (noisy[hits_wall, cols] - exact[hits_wall, cols])[ok]
    assert abs(err.mean()) < 0.003 and 0.017 < err.std() < 0.023
    assert inten[noisy > 0].min() >= 1 and (inten[noisy == 0] == 0).all()


def test_grazing_and_far_dropout() -> None:
    # a long wall parallel to the path: seen head-on nearby, at grazing angles far away
    prims = _prims([(BOX, 0.0, 6.0, 80.0, 0.2, 0.0, 0.0, 10.0)])
    lidar = preset("os1-64")
    pose = np.eye(4)
    pose[2, 3] = 1.8
    cfg = SimConfig(lidar_dropout=0.0)
    exact, _ = render_scan(prims, pose, lidar, cfg, None)
    noisy, _ = render_scan(prims, pose, lidar, cfg, np.random.default_rng(1))
    az, _ = beam_directions(lidar)
    wall = exact > 0
    left = (az > 0) & (az < np.pi)
    head_on = wall & (np.abs(az - np.pi / 2) < 0.3)[None, :] & left[None, :]
    grazing = wall & (np.abs(az) < 0.08)[None, :] & (exact > 20)
    kept_head_on = (noisy[head_on] > 0).mean()
    kept_grazing = (noisy[grazing] > 0).mean()
    assert kept_head_on > 0.98
    assert kept_grazing < 0.5 * kept_head_on
