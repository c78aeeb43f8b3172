from __future__ import annotations

import numpy as np
import pytest

from app.vision.heading import (
    HeadingEstimate,
    angular_distance_deg,
    candidate_yaws,
    compass_heading,
    estimate_heading,
    parabola_vertex,
    window_scores,
)
from app.vision.sliding import window_starts
from app.vision.windows import WindowSet, window_yaw_deg

W = 32
CELL_DEG = 360 / W


def _windows(width=8, stride=1, wrap=True, fov=90.0, dim=4) -> WindowSet:
    starts = window_starts(W, width, stride, wrap)
    n = len(starts)
    return WindowSet(
        descriptors=np.zeros((n, dim), np.float32),
        yaw_deg=window_yaw_deg(starts, width, W),
        fov_deg=np.full(n, fov),
        width_cells=np.full(n, width),
        start_cell=starts,
    )


def _bump(yaw_deg: np.ndarray, peak_deg: float, sigma_cells: float = 3.0) -> np.ndarray:
    d = angular_distance_deg(yaw_deg, peak_deg) / CELL_DEG
    return 0.3 + 0.6 * np.exp(-0.5 * (d / sigma_cells) ** 2)


@pytest.mark.parametrize("stride", [1, 2])
def test_sub_cell_peak_recovered(stride):
    ws = _windows(stride=stride)
    rng = np.random.default_rng(0)
    for peak in rng.uniform(-170, 170, size=25):
        est = estimate_heading(_bump(ws.yaw_deg, peak), ws)
        err_cells = angular_distance_deg(est.yaw_deg, peak) / CELL_DEG
        assert err_cells < 0.1, (peak, est)
        assert est.fov_deg == 90.0 and 0 < est.margin <= 1


@pytest.mark.parametrize("peak", [179.3, -179.6, 180 - CELL_DEG / 4])
def test_peak_across_the_seam(peak):
    ws = _windows()
    est = estimate_heading(_bump(ws.yaw_deg, peak), ws)
    assert angular_distance_deg(est.yaw_deg, peak) / CELL_DEG < 0.1
    assert -180 <= est.yaw_deg < 180


def test_no_refinement_at_the_end_without_wrap():
    ws = _windows(wrap=False)
    last = int(np.argmax(ws.start_cell))
    scores = np.linspace(0.1, 0.9, len(ws))  # increasing: the last window wins
    est = estimate_heading(scores, ws)
    assert est.window_index == last and est.yaw_deg == ws.yaw_deg[last]
    # An interior peak of the same set is refined.
    scores = _bump(ws.yaw_deg, 10.3)
    assert angular_distance_deg(estimate_heading(scores, ws).yaw_deg, 10.3) / CELL_DEG < 0.1


def test_offset_clipped_to_half_a_stride():
    ws = _windows(stride=2)
    scores = np.zeros(len(ws))
    best = 5
    scores[best] = 1.0
    scores[best + 1] = 0.999  # nearly flat towards the right: the peak is near the midpoint
    est = estimate_heading(scores, ws)
    assert est.window_index == best
    offset_deg = est.yaw_deg - ws.yaw_deg[best]
    assert 0.99 * CELL_DEG < offset_deg <= CELL_DEG + 1e-9  # half of a 2-cell stride


def test_refines_within_the_winning_fov_only():
    a, b = _windows(width=8, fov=90), _windows(width=11, fov=120)
    ws = WindowSet.concat([a, b])
    scores = np.concatenate([_bump(a.yaw_deg, 40.7), _bump(b.yaw_deg, -100) * 0.9])
    est = estimate_heading(scores, ws)
    assert est.fov_deg == 90 and angular_distance_deg(est.yaw_deg, 40.7) / CELL_DEG < 0.1


def test_confidence_is_margin_over_far_windows():
    ws = _windows()
    scores = _bump(ws.yaw_deg, 0.0, sigma_cells=1.0)
    far = angular_distance_deg(ws.yaw_deg, 90.0) < 5
    scores[far] = 0.7  # a second peak 90° away
    est = estimate_heading(scores, ws)
    assert est.margin == pytest.approx(scores.max() - 0.7)


def test_candidate_yaws_distinct_best_first():
    ws = _windows()
    scores = (
        _bump(ws.yaw_deg, 20.0, 1.0)
        + 0.8 * _bump(ws.yaw_deg, -160.0, 1.0)
        + 0.6 * _bump(ws.yaw_deg, 100.0, 1.0)
    )
    cands = candidate_yaws(scores, ws, n=3, min_sep_deg=30)
    assert len(cands) == 3 and all(isinstance(c, HeadingEstimate) for c in cands)
    assert [c.score for c in cands] == sorted((c.score for c in cands), reverse=True)
    for got, want in zip(cands, (20.0, -160.0, 100.0)):
        assert angular_distance_deg(got.yaw_deg, want) < 0.2 * CELL_DEG
    for i in range(3):
        for j in range(i):
            assert angular_distance_deg(ws.yaw_deg[cands[i].window_index], ws.yaw_deg[cands[j].window_index]) >= 30
    assert cands[0] == estimate_heading(scores, ws)
    assert cands[1].margin < 0  # the best heading is far from it and higher
    # Fewer distinct headings than asked for.
    assert len(candidate_yaws(scores, ws, n=50, min_sep_deg=100)) <= 4


def test_window_scores_cosine():
    rng = np.random.default_rng(3)
    desc = rng.normal(size=(5, 6)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    ws = WindowSet(desc, np.zeros(5), np.full(5, 90.0), np.ones(5), np.arange(5))
    q = desc[2] * 3.0  # not normalised
    s = window_scores(q, ws)
    assert s.shape == (5,) and s[2] == pytest.approx(1.0, abs=1e-6) and np.argmax(s) == 2
    with pytest.raises(ValueError, match="dims"):
        window_scores(np.ones(4), ws)
    with pytest.raises(ValueError, match="scores for"):
        estimate_heading(np.ones(3), ws)


def test_compass_heading_conventions():
    assert compass_heading(None, 0.0) == 0.0
    assert compass_heading(None, -90.0) == 270.0
    assert compass_heading(90.0, 45.0) == 135.0
    assert compass_heading(350.0, 20.0) == 10.0
    assert compass_heading(0.0, -1e-17) == 0.0
    for pano, yaw in ((123.0, -179.9), (-30.0, 10.0), (720.5, 0.0)):
        h = compass_heading(pano, yaw)
        assert 0 <= h < 360


def test_parabola_vertex():
    # y = -(x - 0.3)^2 sampled at -1, 0, 2.
    f = lambda x: -((x - 0.3) ** 2)  # noqa: E731
    assert parabola_vertex(1.0, f(-1.0), f(0.0), 2.0, f(2.0)) == pytest.approx(0.3)
    assert parabola_vertex(1.0, 1.0, 0.0, 1.0, 1.0) is None


def test_uneven_gap_at_the_seam_still_refines():
    """32 cells, stride 3, wrap: windows start at 0..30, so the seam gap is 2 cells."""
    ws = _windows(stride=3)
    first = int(np.argmin(ws.start_cell))
    for peak_offset_cells in (-0.6, -0.3, 0.4):
        peak = float(ws.yaw_deg[first] + peak_offset_cells * CELL_DEG)
        est = estimate_heading(_bump(ws.yaw_deg, peak, sigma_cells=4.0), ws)
        assert est.window_index == first
        assert est.yaw_deg != ws.yaw_deg[first]
        assert angular_distance_deg(est.yaw_deg, peak) / CELL_DEG < 0.1
