import math

import numpy as np
import pytest

from app.common.geo import EARTH_RADIUS_M, haversine_m


def test_known_distances():
    # 0.001° of latitude is 111.19 m on the mean-radius sphere.
    assert haversine_m(47.0, 8.0, 47.001, 8.0) == pytest.approx(111.19, rel=1e-3)
    assert haversine_m(47.0, 8.0, 47.0, 8.0) == 0.0
    # A quarter of the equator, and antipodes (where rounding pushes the argument past 1).
    assert haversine_m(0.0, 0.0, 0.0, 90.0) == pytest.approx(math.pi / 2 * EARTH_RADIUS_M)
    assert haversine_m(10.0, 20.0, -10.0, -160.0) == pytest.approx(math.pi * EARTH_RADIUS_M)
    # Across the antimeridian: 1° of longitude at the equator, not 359°.
    assert haversine_m(0.0, 179.5, 0.0, -179.5) == pytest.approx(math.pi / 180 * EARTH_RADIUS_M)


def test_broadcasts_over_arrays():
    lats = np.array([47.0, 47.001, 47.002])
    d = haversine_m(47.0, 8.0, lats, np.full(3, 8.0))
    assert d.shape == (3,)
    np.testing.assert_allclose(d, [0.0, 111.19, 222.39], rtol=1e-3, atol=1e-9)
    assert d[2] == pytest.approx(haversine_m(47.0, 8.0, 47.002, 8.0))


def test_median_nearest_neighbour_spacing():
    from app.common.geo import median_nearest_neighbour_m

    step_deg = np.degrees(10.0 / EARTH_RADIUS_M)  # 10 m of latitude
    lat = 47.0 + step_deg * np.arange(7)  # a line, 10 m apart
    lon = np.full(7, 8.0)
    assert median_nearest_neighbour_m(lat, lon, cap_m=20) == pytest.approx(10.0, rel=1e-6)
    assert median_nearest_neighbour_m(lat, lon, cap_m=5) == 5.0  # capped
    assert median_nearest_neighbour_m(lat[:1], lon[:1], cap_m=20) is None
    # East-west pairs across the antimeridian and near a pole are found too.
    assert median_nearest_neighbour_m([0.0, 0.0], [179.99995, -179.99995], cap_m=20) == pytest.approx(
        haversine_m(0.0, 179.99995, 0.0, -179.99995))
    assert median_nearest_neighbour_m([89.9999, 89.9999], [0.0, 90.0], cap_m=40) < 40
    # A sample of a large database: each sampled point still against all of them.
    rng = np.random.default_rng(0)
    many_lat = np.repeat(lat, 300) + rng.normal(0, 1e-9, 2100)
    many_lon = np.repeat(lon, 300)
    assert median_nearest_neighbour_m(many_lat, many_lon, cap_m=20, max_points=100) < 0.01
