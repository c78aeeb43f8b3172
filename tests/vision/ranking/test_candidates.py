"""`candidate_from`: the one way stored windows and a position become a ranking `Candidate`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.vision.ranking.candidates import candidate_from
from app.vision.windows import WindowSet


@dataclass
class _Band:
    band: np.ndarray
    band_top_cell: int
    map_height_cells: int


def _windows(n: int = 4, dim: int = 3) -> WindowSet:
    x = np.random.default_rng(0).standard_normal((n, dim)).astype(np.float32)
    return WindowSet(x, np.linspace(-180, 90, n), np.full(n, 90.0), np.full(n, 8), np.arange(n))


def test_windows_are_mapped_once_and_the_rest_is_carried():
    windows = _windows()
    band = _Band(np.ones((3, 2, 16), np.float32), band_top_cell=5, map_height_cells=12)
    calls = []

    def to_space(x):
        calls.append(x.shape)
        return 2.0 * x

    c = candidate_from(7, windows, to_space, band=band, position=(np.float64(47.5), 8.25),
                       pano_heading_deg=30.0, load_image=lambda: np.zeros((4, 8, 3), np.uint8))
    assert calls == [(4, 3)]
    np.testing.assert_array_equal(c.windows.descriptors, 2.0 * windows.descriptors)
    np.testing.assert_array_equal(c.windows.yaw_deg, windows.yaw_deg)
    assert (c.key, c.band_top_cell, c.map_height_cells, c.pano_heading_deg) == (7, 5, 12, 30.0)
    assert c.band is band.band and c.load_image is not None
    assert (c.lat, c.lon) == (47.5, 8.25) and type(c.lat) is float


def test_without_mapping_band_or_position_the_stages_find_nothing_to_use():
    windows = _windows()
    c = candidate_from("a", windows, None)
    assert c.windows is windows
    assert c.band is None and (c.band_top_cell, c.map_height_cells) == (0, 0)
    assert c.lat is None and c.lon is None and c.local_features is None and c.load_image is None
