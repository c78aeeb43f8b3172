from __future__ import annotations

import math

import numpy as np
import pytest

from app.vision.pooling import create_pooling
from app.vision.windows import (
    WindowConfig,
    WindowSet,
    compute_windows,
    height_cells_for_fov,
    horizon_rows,
    vertical_fov_deg,
    width_cells_for_fov,
    window_yaw_deg,
)


def test_width_cells_for_fov():
    assert width_cells_for_fov(90, 32) == 8
    assert width_cells_for_fov(60, 32) == 5  # 5.33
    assert width_cells_for_fov(120, 32) == 11  # 10.67
    assert width_cells_for_fov(45, 36) == 5  # 4.5 rounds up
    assert width_cells_for_fov(1, 32) == 1
    assert width_cells_for_fov(360, 32) == 32
    with pytest.raises(ValueError, match="FOV"):
        width_cells_for_fov(0, 32)
    with pytest.raises(ValueError, match="FOV"):
        width_cells_for_fov(400, 32)


def test_height_cells_for_fov():
    # FOV 90 at 4:3: vfov = 2 atan(0.75) = 73.74°, of 180° -> 6.55 of 16 rows.
    assert math.isclose(vertical_fov_deg(90, 4 / 3), 73.7398, abs_tol=1e-3)
    assert height_cells_for_fov(90, 16, 4 / 3) == 7
    assert height_cells_for_fov(90, 16, 1.0) == 8  # vfov 90
    assert height_cells_for_fov(179.9, 16, 0.1) == 16
    assert height_cells_for_fov(200, 16) == 16
    assert height_cells_for_fov(1, 16) == 1  # at least one row


def test_horizon_rows_centred_and_clipped():
    # 16-row map, band holds rows 3..12 (10 rows).
    assert horizon_rows(6, 3, 10, 16) == (5 - 3, 11 - 3, 0)  # rows 5..10, centre 8
    assert horizon_rows(5, 3, 10, 16) == (2, 7, 0)  # rows 5..9, half a cell high
    assert horizon_rows(14, 3, 10, 16) == (0, 10, 2)  # rows 1..14 clipped to 3..12
    with pytest.raises(ValueError, match="miss the band"):
        horizon_rows(2, 10, 4, 16)


def test_window_yaw_convention():
    W = 32
    # A 1-cell window at column j sits at the centre of that column's yaw span.
    np.testing.assert_allclose(window_yaw_deg(np.arange(W), 1, W), (np.arange(W) + 0.5) / W * 360 - 180)
    # Window covering columns 12..19 of 32: centre at column boundary 16 -> yaw 0.
    assert window_yaw_deg(np.array([12]), 8, W)[0] == 0.0
    # Across the seam: start 28, width 8 -> centre 32 = 0 mod 32 -> -180.
    assert window_yaw_deg(np.array([28]), 8, W)[0] == -180.0
    yaw = window_yaw_deg(np.arange(W), 11, W)
    assert np.all(yaw >= -180) and np.all(yaw < 180)


def _band(K=4, h=10, W=32, seed=0):
    return np.abs(np.random.default_rng(seed).normal(size=(K, h, W))).astype(np.float32)


def test_compute_windows_layout_and_rows():
    band = _band()
    pool = create_pooling("gem")
    config = WindowConfig(fovs_deg=(60, 90, 120), stride_cells=2, wrap=True)
    ws = compute_windows(band, 3, 16, pool, config)
    assert len(ws) == 3 * 16 and ws.descriptors.shape == (48, 4)
    np.testing.assert_array_equal(np.unique(ws.fov_deg), [60, 90, 120])
    for fov, width in ((60, 5), (90, 8), (120, 11)):
        sel = ws.subset(ws.fov_deg == fov)
        assert np.all(sel.width_cells == width)
        np.testing.assert_array_equal(sel.start_cell, np.arange(0, 32, 2))
        np.testing.assert_allclose(sel.yaw_deg, window_yaw_deg(sel.start_cell, width, 32))
        # Rows: centred on the horizon (row 8 of 16), in band coordinates.
        height = height_cells_for_fov(fov, 16, 4 / 3)
        r0, r1, _ = horizon_rows(height, 3, 10, 16)
        want = pool.pool_windows(band[:, r0:r1], width, 2, True)
        np.testing.assert_allclose(sel.descriptors, want, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(ws.descriptors, axis=1), 1.0, atol=1e-5)


def test_compute_windows_no_wrap_counts():
    ws = compute_windows(_band(), 3, 16, create_pooling("mac"), WindowConfig(fovs_deg=(90,), wrap=False))
    assert len(ws) == 32 - 8 + 1 and ws.start_cell.max() == 24
    # No window crosses the seam.
    assert np.all(ws.start_cell + ws.width_cells <= 32)


def test_windowset_subset_concat_and_validation():
    ws = compute_windows(_band(), 3, 16, create_pooling("gem"), WindowConfig(fovs_deg=(60, 90)))
    a, b = ws.subset(ws.fov_deg == 60), ws.subset(np.flatnonzero(ws.fov_deg == 90))
    both = WindowSet.concat([a, b])
    np.testing.assert_array_equal(both.descriptors, ws.descriptors)
    np.testing.assert_array_equal(both.start_cell, ws.start_cell)
    assert len(a) + len(b) == len(ws) and both.dim == 4
    with pytest.raises(ValueError, match="entries"):
        WindowSet(np.zeros((3, 2)), [0, 1], [90] * 3, [1] * 3, [0] * 3)
    with pytest.raises(ValueError, match="dimensions"):
        WindowSet.concat([a, WindowSet(np.zeros((1, 5)), [0], [90], [1], [0])])
    with pytest.raises(ValueError):
        WindowSet.concat([])


def test_window_config_validation():
    assert WindowConfig().fovs_deg == (60.0, 90.0, 120.0)
    with pytest.raises(ValueError, match="stride"):
        WindowConfig(stride_cells=0)
    with pytest.raises(ValueError, match="FOV"):
        WindowConfig(fovs_deg=(0,))
    with pytest.raises(ValueError, match="aspect"):
        WindowConfig(aspect=0)
