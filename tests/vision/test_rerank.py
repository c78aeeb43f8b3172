from __future__ import annotations

import numpy as np
import pytest

from app.vision.heading import angular_distance_deg
from app.vision.rerank import offset_yaw_deg, spatial_rescore, spatial_scores
from app.vision.windows import horizon_rows, window_yaw_deg

K, BAND_TOP, BAND_H, MAP_H, MAP_W = 8, 5, 6, 16, 32


def _band(seed=0) -> np.ndarray:
    return np.abs(np.random.default_rng(seed).normal(size=(K, BAND_H, MAP_W))).astype(np.float32)


def _cut(band: np.ndarray, offset: int, h: int = 4, w: int = 8) -> np.ndarray:
    r0, r1, skipped = horizon_rows(h, BAND_TOP, BAND_H, MAP_H)
    assert skipped == 0 and r1 - r0 == h
    return band[:, r0:r1][:, :, (offset + np.arange(w)) % MAP_W]


def _naive(query: np.ndarray, band: np.ndarray) -> np.ndarray:
    h, w = query.shape[1:]
    r0, r1, skipped = horizon_rows(h, BAND_TOP, BAND_H, MAP_H)
    out = np.zeros(MAP_W)
    for o in range(MAP_W):
        total, count = 0.0, 0
        for r in range(r1 - r0):
            for c in range(w):
                a, b = query[:, skipped + r, c], band[:, r0 + r, (o + c) % MAP_W]
                total += a @ b / (np.linalg.norm(a) * np.linalg.norm(b))
                count += 1
        out[o] = total / count
    return out


@pytest.mark.parametrize("offset", [0, 7, 25, 28, 31])  # 25+: the query crosses the seam
def test_cut_query_recovered_exactly(offset):
    band = _band()
    query = _cut(band, offset)
    scores = spatial_scores(query, band, BAND_TOP, MAP_H)
    assert scores.shape == (MAP_W,) and int(np.argmax(scores)) == offset
    assert scores[offset] == pytest.approx(1.0, abs=1e-6)
    score, yaw = spatial_rescore(query, band, BAND_TOP, MAP_H)
    assert score == pytest.approx(1.0, abs=1e-6)
    assert angular_distance_deg(yaw, window_yaw_deg(np.array([offset]), 8, MAP_W)[0]) <= 360 / MAP_W / 2 + 1e-9


def test_matches_naive_loop_and_ignores_cell_scale():
    rng = np.random.default_rng(1)
    band = _band(1)
    query = rng.normal(size=(K, 3, 5)).astype(np.float32)
    np.testing.assert_allclose(spatial_scores(query, band, BAND_TOP, MAP_H), _naive(query, band), atol=1e-5)
    scaled = query * rng.uniform(0.1, 10, size=(1, 3, 5)).astype(np.float32)
    np.testing.assert_allclose(
        spatial_scores(scaled, band, BAND_TOP, MAP_H), spatial_scores(query, band, BAND_TOP, MAP_H), atol=1e-5
    )


def test_query_taller_than_band_uses_overlapping_rows():
    band = _band(2)
    rng = np.random.default_rng(2)
    query = rng.normal(size=(K, 10, 6)).astype(np.float32)  # rows 3..12 of 16; band has 5..10
    r0, r1, skipped = horizon_rows(10, BAND_TOP, BAND_H, MAP_H)
    assert (r0, r1, skipped) == (0, 6, 2)
    query[:, skipped : skipped + 6] = band[:, :, (20 + np.arange(6)) % MAP_W]
    scores = spatial_scores(query, band, BAND_TOP, MAP_H)
    assert int(np.argmax(scores)) == 20 and scores[20] == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(scores, _naive(query, band), atol=1e-5)


def test_sub_cell_yaw_refined_on_smooth_band():
    """A band smooth along the width, queried half-way between two columns."""
    rng = np.random.default_rng(3)
    cols = np.arange(MAP_W) / MAP_W * 2 * np.pi
    band = np.stack(
        [
            np.broadcast_to(
                np.cos(cols * f + phase) + 1.2, (BAND_H, MAP_W)
            )
            for f, phase in zip(rng.integers(1, 3, K), rng.uniform(0, 2 * np.pi, K))
        ]
    ).astype(np.float32)
    true_offset = 11.4
    shifted = np.stack(
        [np.interp((true_offset + np.arange(8)) % MAP_W, np.arange(MAP_W + 1), np.append(ch[0], ch[0, 0])) for ch in band]
    )
    query = np.repeat(shifted[:, None], 4, axis=1).astype(np.float32)
    _, yaw = spatial_rescore(query, band, BAND_TOP, MAP_H)
    want = offset_yaw_deg(true_offset, 8, MAP_W)
    assert angular_distance_deg(yaw, want) < 0.1 * 360 / MAP_W


def test_errors():
    band = _band()
    with pytest.raises(ValueError, match="channels"):
        spatial_scores(np.ones((3, 2, 2)), band, BAND_TOP, MAP_H)
    with pytest.raises(ValueError, match="wide"):
        spatial_scores(np.ones((K, 2, 40)), band, BAND_TOP, MAP_H)
    with pytest.raises(ValueError, match="expected"):
        spatial_scores(np.ones((K, 2)), band, BAND_TOP, MAP_H)
