"""Geodesy: ECEF against published values, ENU axes, and millimetre round trips."""

from __future__ import annotations

import numpy as np
import pytest

from lc2_core.errors import ConfigError
from lc2_core.geodesy import (
    ecef_to_geodetic,
    enu_to_geodetic,
    geodetic_to_ecef,
    geodetic_to_enu,
)

ORIGIN = (36.3725, 127.3622, 60.0)  # KAIST, Daejeon (ViViD++ campus)


def test_ecef_known_points() -> None:
    # Equator / prime meridian is (a, 0, 0); the pole is (0, 0, b).
    np.testing.assert_allclose(geodetic_to_ecef(0.0, 0.0, 0.0), [6378137.0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(geodetic_to_ecef(90.0, 0.0, 0.0), [0, 0, 6356752.314245],
                               atol=1e-5)
    # 45 N 45 E at 1000 m, computed by hand from the WGS84 formulas.
    n = 6378137.0 / np.sqrt(1 - 0.00669437999014 * 0.5)
    expect = [(n + 1000) * 0.5, (n + 1000) * 0.5, (n * (1 - 0.00669437999014) + 1000)
              * np.sqrt(0.5)]
    np.testing.assert_allclose(geodetic_to_ecef(45.0, 45.0, 1000.0), expect, atol=1e-3)


def test_ecef_inverse_everywhere() -> None:
    rng = np.random.default_rng(0)
    lat = rng.uniform(-90, 90, 1000)
    lon = rng.uniform(-180, 180, 1000)
    alt = rng.uniform(-500, 9000, 1000)
    back = ecef_to_geodetic(geodetic_to_ecef(lat, lon, alt))
    np.testing.assert_allclose(back[:, 0], lat, atol=1e-10)
    np.testing.assert_allclose(back[:, 2], alt, atol=1e-6)
    keep = np.abs(lat) < 89.9  # longitude is undefined at the pole
    dlon = (back[keep, 1] - lon[keep] + 180) % 360 - 180
    assert np.abs(dlon).max() < 1e-10


def test_enu_axes_and_scale() -> None:
    lat0, lon0, alt0 = ORIGIN
    assert np.allclose(geodetic_to_enu(lat0, lon0, alt0, ORIGIN), 0, atol=1e-9)
    # one arc-second north is ~30.8 m at this latitude (meridian radius of curvature M)
    e2 = 0.00669437999014
    m = 6378137.0 * (1 - e2) / (1 - e2 * np.sin(np.radians(lat0)) ** 2) ** 1.5
    north = geodetic_to_enu(lat0 + 1 / 3600, lon0, alt0, ORIGIN)
    assert north[0] == pytest.approx(0, abs=1e-6)
    assert north[1] == pytest.approx((m + alt0) * np.radians(1 / 3600), abs=1e-4)
    east = geodetic_to_enu(lat0, lon0 + 1 / 3600, alt0, ORIGIN)
    assert east[0] > 24.0 and abs(east[1]) < 1e-4
    up = geodetic_to_enu(lat0, lon0, alt0 + 10, ORIGIN)
    np.testing.assert_allclose(up, [0, 0, 10], atol=1e-6)


def test_enu_round_trip_sub_millimetre_over_10km() -> None:
    rng = np.random.default_rng(1)
    x, y = rng.uniform(-10000, 10000, (2, 2000))
    z = rng.uniform(-50, 200, 2000)
    lla = enu_to_geodetic(x, y, z, ORIGIN)
    assert lla.shape == (2000, 3)
    back = geodetic_to_enu(lla[:, 0], lla[:, 1], lla[:, 2], ORIGIN)
    err = np.linalg.norm(back - np.c_[x, y, z], axis=1)
    assert err.max() < 1e-3
    # far points drop below the tangent plane (earth curvature ~ d^2 / 2R): 10 km -> ~7.8 m
    far = geodetic_to_enu(*enu_to_geodetic(10000.0, 0.0, 0.0, ORIGIN), ORIGIN)
    assert far[0] == pytest.approx(10000.0, abs=1e-3)
    lla_far = enu_to_geodetic(10000.0, 0.0, 0.0, ORIGIN)
    assert lla_far[2] - ORIGIN[2] == pytest.approx(10000.0 ** 2 / 2 / 6.37e6, rel=0.01)


def test_bad_origin() -> None:
    with pytest.raises(ConfigError, match="origin"):
        geodetic_to_enu(0.0, 0.0, 0.0, (95.0, 0.0, 0.0))
    with pytest.raises(ConfigError, match="origin"):
        enu_to_geodetic(0.0, 0.0, 0.0, (1.0, 2.0))
