from __future__ import annotations

import numpy as np
import pytest

from app.vision.heading import angular_distance_deg
from app.vision.ranking.rerank import offset_yaw_deg, spatial_rescore, spatial_score_table, spatial_scores
from app.vision.windows import horizon_rows, window_yaw_deg

K, BAND_TOP, BAND_H, MAP_H, MAP_W = 8, 5, 6, 16, 32


def _band(seed=0) -> np.ndarray:
    return np.abs(np.random.default_rng(seed).normal(size=(K, BAND_H, MAP_W))).astype(np.float32)


def _cut(band: np.ndarray, offset: int, h: int = 4, w: int = 8) -> np.ndarray:
    r0, r1, skipped = horizon_rows(h, BAND_TOP, BAND_H, MAP_H)
    assert skipped == 0 and r1 - r0 == h
    return band[:, r0:r1][:, :, (offset + np.arange(w)) % MAP_W]


def _naive(query: np.ndarray, band: np.ndarray, row_offset: int = 0) -> np.ndarray:
    """The definition, cell by cell: query row r on full-map row top + row_offset + r."""
    h, w = query.shape[1:]
    top = (MAP_H - h) // 2 + row_offset
    out = np.full(MAP_W, -np.inf)
    for o in range(MAP_W):
        total, count = 0.0, 0
        for r in range(h):
            band_row = top + r - BAND_TOP
            if not 0 <= band_row < BAND_H:
                continue
            for c in range(w):
                a, b = query[:, r, c], band[:, band_row, (o + c) % MAP_W]
                total += a @ b / (np.linalg.norm(a) * np.linalg.norm(b))
                count += 1
        if count:
            out[o] = total / count
    return out


@pytest.mark.parametrize("offset", [0, 7, 25, 28, 31])  # 25+: the query crosses the seam
def test_cut_query_recovered_exactly(offset):
    band = _band()
    query = _cut(band, offset)
    scores = spatial_scores(query, band, BAND_TOP, MAP_H)
    assert scores.shape == (MAP_W,) and int(np.argmax(scores)) == offset
    assert scores[offset] == pytest.approx(1.0, abs=1e-6)
    score, yaw, row_offset = spatial_rescore(query, band, BAND_TOP, MAP_H)
    assert score == pytest.approx(1.0, abs=1e-6) and row_offset == 0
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
    yaw = spatial_rescore(query, band, BAND_TOP, MAP_H).yaw_deg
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


@pytest.mark.parametrize("row_offset", [-2, -1, 1, 2])
def test_pitched_query_found_at_its_row_offset(row_offset):
    """A query cut ``row_offset`` rows below the horizon-centred rows (camera pitched down
    for > 0): found there, with the exact score, only when the search reaches that offset."""
    band = _band(4)
    r0, _, _ = horizon_rows(3, BAND_TOP, BAND_H, MAP_H)
    rows = r0 + row_offset + np.arange(3)
    query = band[:, rows][:, :, (9 + np.arange(8)) % MAP_W]
    match = spatial_rescore(query, band, BAND_TOP, MAP_H, max_row_offset_cells=2)
    assert match.row_offset_cells == row_offset and match.score == pytest.approx(1.0, abs=1e-6)
    assert angular_distance_deg(match.yaw_deg, window_yaw_deg(np.array([9]), 8, MAP_W)[0]) <= 360 / MAP_W / 2
    centred = spatial_rescore(query, band, BAND_TOP, MAP_H)
    assert centred.row_offset_cells == 0 and centred.score < 0.99


def test_score_table_matches_naive_loop_at_every_row_offset():
    rng = np.random.default_rng(5)
    band = _band(5)
    # 5 rows centred on rows 5..9 of 16; the band holds 5..10: offsets < 0 lose rows off the
    # top of the band, offsets > 1 off the bottom (the mean is over the cells on the band).
    query = rng.normal(size=(K, 5, 6)).astype(np.float32) ** 2
    table = spatial_score_table(query, band, BAND_TOP, MAP_H, max_row_offset_cells=2)
    assert table.shape == (5, MAP_W)
    for i, d in enumerate(range(-2, 3)):
        np.testing.assert_allclose(table[i], _naive(query, band, d), atol=1e-5)
        np.testing.assert_allclose(spatial_scores(query, band, BAND_TOP, MAP_H, d), table[i], atol=1e-6)


def test_row_offsets_off_the_band_score_minus_inf():
    band = _band(6)
    query = np.abs(np.random.default_rng(6).normal(size=(K, 2, 4))).astype(np.float32)
    # 2 rows at full-map rows 7..8; the band is rows 5..10: offsets -3..3 overlap it, +-4 and
    # +-5 miss it.
    table = spatial_score_table(query, band, BAND_TOP, MAP_H, max_row_offset_cells=5)
    assert np.isneginf(table[:2]).all() and np.isneginf(table[-2:]).all()
    assert np.isfinite(table[2:-2]).all()
    with pytest.raises(ValueError, match="miss"):
        spatial_score_table(query, band, 12, MAP_H)
    with pytest.raises(ValueError, match="max_row_offset_cells"):
        spatial_score_table(query, band, BAND_TOP, MAP_H, -1)


def test_ties_keep_the_centred_row():
    """A band constant over rows: every row offset scores the same; the centred one is kept."""
    band = np.repeat(_band(7)[:, :1], BAND_H, axis=1)
    query = band[:, :3, (4 + np.arange(8)) % MAP_W]
    assert spatial_rescore(query, band, BAND_TOP, MAP_H, max_row_offset_cells=2).row_offset_cells == 0
