"""The ranking pipeline's stages and switches, with the tiny test backbone."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from app.vision.backbones import create_backbone
from app.vision.local.detection import extract_panorama_local, extract_query_local
from app.vision.panorama import PanoramaConfig, extract_panorama
from app.vision.pooling import create_pooling
from app.vision.projection import render_perspective
from app.vision.query import QueryFeatures, describe_query
from app.vision.ranking.candidates import Candidate, RankOptions
from app.vision.ranking.localize import nearest_fov_windows, rank_candidates
from app.vision.rendered_views import cosine_to, describe_views, render_views
from app.vision.whitening import PCAWhitening
from app.vision.windows import WindowConfig, WindowSet
from tests.support.images import SPOILS, spoiled, synthetic_panorama

WIDTH = 512


@pytest.fixture(scope="module")
def db():
    backbone, pooling = create_backbone("tiny-test"), create_pooling("gem")
    images = [synthetic_panorama(seed, height_px=256) for seed in range(3)]
    cands = []
    for key, image in enumerate(images):
        f = extract_panorama(image, backbone, pooling, PanoramaConfig(height_px=256), WindowConfig())
        cands.append(Candidate(key, f.windows, f.band, f.band_top_cell, f.map_height_cells,
                               pano_heading_deg=10.0 * key, load_image=lambda image=image: image))
    return backbone, pooling, images, cands


def _query(db, key, yaw_deg, fov_deg=90.0, source="request"):
    backbone, pooling, images, _ = db
    photo = render_perspective(images[key], yaw_deg, 0.0, fov_deg, 320, 240)
    return describe_query(photo, backbone, pooling, fov_deg, WIDTH, fov_source=source)


def test_window_stage_only(db):
    backbone, pooling, _, cands = db
    q = _query(db, 1, 37.0)
    ranked = rank_candidates(q, cands, RankOptions(heading_verify=False), backbone, pooling, WIDTH)
    assert [r.key for r in ranked] == sorted([r.key for r in ranked], key=lambda k: -next(
        x.score for x in ranked if x.key == k))
    assert all(set(r.stages) == {"window"} and r.score == r.window_score for r in ranked)
    assert all(r.fov_deg == 90.0 for r in ranked)  # known FOV: its own windows only
    scores = [r.score for r in ranked]
    assert scores == sorted(scores, reverse=True)


def test_heading_verification_refines_the_heading(db):
    backbone, pooling, images, cands = db
    q = _query(db, 1, 37.0)
    ranked = rank_candidates(q, cands[1:2], RankOptions(), backbone, pooling, WIDTH)
    top = ranked[0]
    assert {"heading_verify", "heading_verify_margin", "refine_offset_deg"} <= set(top.stages)
    # (Accuracy is the acceptance test's, with the real backbone.) The refinement climbs:
    # the rendered score at the final yaw is at least the verified window heading's.
    view = render_views(images[1], [top.yaw_deg], top.fov_deg, WIDTH, q.size_px)
    final = cosine_to(q.descriptor, describe_views(view, backbone, pooling))[0]
    assert final >= top.stages["heading_verify"] - 1e-4
    half_stride_deg = 360.0 / 16 / 2
    assert abs(top.stages["refine_offset_deg"]) <= 4.5 * half_stride_deg
    assert top.heading_deg == pytest.approx((10.0 + top.yaw_deg) % 360.0)
    assert top.heading_margin == top.stages["heading_verify_margin"]


def test_only_the_top_results_are_verified(db):
    backbone, pooling, _, cands = db
    q = _query(db, 0, -100.0)
    ranked = rank_candidates(q, cands, RankOptions(heading_verify_results=2), backbone, pooling, WIDTH)
    assert ["heading_verify" in r.stages for r in ranked] == [True, True, False]
    no_image = [Candidate(c.key, c.windows) for c in cands]
    ranked = rank_candidates(q, no_image, RankOptions(), backbone, pooling, WIDTH)
    assert all("heading_verify" not in r.stages for r in ranked)


def test_spatial_stage_rescores_every_candidate_blend_the_top_k(db):
    backbone, pooling, _, cands = db
    q = _query(db, 2, 150.0)
    opts = RankOptions(spatial_rescoring=True, heading_verify=False, rerank_k=2)
    ranked = rank_candidates(q, cands, opts, backbone, pooling, WIDTH)
    # Every candidate, not only the top rerank_k: all scores on one scale.
    assert all("spatial" in r.stages for r in ranked)
    for r in ranked:
        assert r.score == pytest.approx(0.5 * (r.window_score + r.stages["spatial"]), abs=1e-6)
        assert r.yaw_deg == r.stages["spatial_yaw_deg"]
        assert abs(r.stages["spatial_row_offset_cells"]) <= opts.spatial_row_offset_cells
    assert [r.score for r in ranked] == sorted((r.score for r in ranked), reverse=True)
    opts = RankOptions(rerank_blend=1.0, heading_verify=False, rerank_k=2)
    ranked = rank_candidates(q, cands, opts, backbone, pooling, WIDTH)
    assert sorted("rendered" in r.stages for r in ranked) == [False, True, True]
    assert all(r.score == pytest.approx(r.stages["rendered"]) for r in ranked if "rendered" in r.stages)
    assert [r.score for r in ranked] == sorted((r.score for r in ranked), reverse=True)


def test_unknown_fov_searches_every_window_fov(db):
    backbone, pooling, _, cands = db
    q = _query(db, 0, 0.0, fov_deg=90.0, source="default")
    ranked = rank_candidates(q, cands, RankOptions(heading_verify=False), backbone, pooling, WIDTH)
    best_fovs = {r.fov_deg for r in ranked}
    assert best_fovs <= {60.0, 90.0, 120.0}
    w = nearest_fov_windows(cands[0].windows, 100.0)
    assert set(w.fov_deg) == {90.0} and len(w) == 16


def test_the_window_stage_compares_the_query_in_the_windows_space(db):
    backbone, pooling, _, cands = db
    white = PCAWhitening.fit(np.concatenate([c.windows.descriptors for c in cands]), dim=32)
    whitened = [Candidate(c.key, replace(c.windows, descriptors=white.apply(c.windows.descriptors)))
                for c in cands]
    q = _query(db, 1, 37.0)
    assert q.window_descriptor is q.descriptor  # raw until someone puts it in another space
    qw = replace(q, search_descriptor=white.apply(q.descriptor[None])[0])
    ranked = rank_candidates(qw, whitened, RankOptions(heading_verify=False), backbone, pooling, WIDTH)
    assert len(ranked) == 3 and all(-1.0 <= r.score <= 1.0 for r in ranked)
    for r in ranked:  # known FOV: the best whitened 90° window, scored against the whitened query
        windows = whitened[r.key].windows
        best = (windows.descriptors[windows.fov_deg == 90.0] @ qw.search_descriptor).max()
        assert r.window_score == pytest.approx(float(best), abs=1e-5)
    with pytest.raises(ValueError):  # the raw query against whitened windows
        rank_candidates(q, whitened, RankOptions(heading_verify=False), backbone, pooling, WIDTH)


def test_the_known_fov_rule(db):
    q = _query(db, 1, 37.0, fov_deg=75.0)
    assert q.fov_known and RankOptions().scoring_fov_deg(q) == 75.0
    assert RankOptions(match_query_fov=False).scoring_fov_deg(q) is None
    guessed = replace(q, fov_source="default")
    assert not guessed.fov_known and RankOptions().scoring_fov_deg(guessed) is None
    assert replace(q, fov_source="exif").fov_known


def test_bad_options():
    with pytest.raises(ValueError, match="rerank_blend"):
        RankOptions(rerank_blend=1.5)


# --- geometric verification (stage b2) ---------------------------------------------------------

#: The view is taken at -52°; the CNN windows (15° apart) put it at -60°.
TRUE_YAW_DEG, WINDOW_YAW_DEG, QUERY_FOV_DEG = -52.0, -60.0, 75.0


@pytest.fixture(scope="module")
def textured():
    """Four panoramas with SIFT texture, their local features, and a view of the first."""
    from tests.vision.local.test_geometry import textured_panorama

    images = [textured_panorama(seed) for seed in (1, 2, 3, 4)]
    view = render_perspective(images[0], TRUE_YAW_DEG, -4.0, QUERY_FOV_DEG, 640, 480)
    return images, [extract_panorama_local(im) for im in images], view


def _peaked_windows(peak_cos: float, axis: np.ndarray, n: int = 24) -> WindowSet:
    """Windows every 15° of one FOV whose best match with the query descriptor ``axis`` is
    ``peak_cos`` at ``WINDOW_YAW_DEG`` (the ranking's heading); the others score a third."""
    yaws = -180.0 + 15.0 * np.arange(n)
    cos = np.where(np.isclose(yaws, WINDOW_YAW_DEG), peak_cos, peak_cos / 3)
    rng = np.random.default_rng(int(peak_cos * 100))
    # an orthonormal basis whose first vector is the query's
    basis, _ = np.linalg.qr(np.column_stack([axis, rng.normal(size=(len(axis), n))]))
    basis *= np.sign(basis[:, 0] @ axis)  # first column = +axis
    others = basis[:, 1 : n + 1].T
    desc = cos[:, None] * axis[None] + np.sqrt(1 - cos**2)[:, None] * others
    return WindowSet(descriptors=desc.astype(np.float32), yaw_deg=yaws,
                     fov_deg=np.full(n, QUERY_FOV_DEG), width_cells=np.full(n, 4),
                     start_cell=np.arange(n))


def _verify_case(textured, query_image, with_local=(True, True, True, True), descriptor=None):
    """The CNN ranks panorama 1 first, the right one (0) second: cosines 0.8 / 0.9 / 0.7 / 0.6
    with the query's ``descriptor`` (default: a unit vector of 32 dims)."""
    images, feats, _ = textured
    axis = np.eye(32)[0] if descriptor is None else np.asarray(descriptor, np.float64)
    axis = axis / np.linalg.norm(axis)
    peaks = {0: 0.8, 1: 0.9, 2: 0.7, 3: 0.6}
    cands = [Candidate(k, _peaked_windows(peaks[k], axis), pano_heading_deg=100.0,
                       load_image=lambda im=images[k]: im,
                       local_features=feats[k] if with_local[k] else None) for k in range(4)]
    query = QueryFeatures(axis.astype(np.float32), np.zeros((len(axis), 1, 1), np.float32),
                          QUERY_FOV_DEG, "request", (640, 480),
                          local=extract_query_local(query_image, QUERY_FOV_DEG))
    return query, cands


def _rank(db, query, cands, **options):
    backbone, pooling, _, _ = db
    opts = RankOptions(heading_verify=False, **options)
    return rank_candidates(query, cands, opts, backbone, pooling, WIDTH)


def test_geometric_verification_flips_a_wrong_top1_with_the_verified_heading(db, textured):
    query, cands = _verify_case(textured, textured[2])
    assert [r.key for r in _rank(db, query, cands, geometric_verification=False)] == [1, 0, 2, 3]
    timings: dict[str, float] = {}
    backbone, pooling, _, _ = db
    ranked = rank_candidates(query, cands, RankOptions(heading_verify=False), backbone, pooling,
                             WIDTH, timings_ms=timings)
    assert [r.key for r in ranked] == [0, 1, 2, 3] and timings["verify"] > 0
    top = ranked[0]
    assert {"window", "inliers", "verified", "verified_yaw_deg"} <= set(top.stages)
    assert top.stages["verified"] == 1.0 and top.stages["inliers"] >= 15
    # The fitted heading (the view's -52°), not the window's -60°.
    assert top.yaw_deg == pytest.approx(top.stages["verified_yaw_deg"])
    assert top.yaw_deg == pytest.approx(TRUE_YAW_DEG, abs=0.5)
    assert top.heading_deg == pytest.approx((100.0 + top.yaw_deg) % 360.0)
    inliers = top.stages["inliers"]
    assert top.score == pytest.approx(1 + inliers / (inliers + 50)) and top.window_score == pytest.approx(0.8)
    for r in ranked[1:]:  # the others: measured, not verified, unchanged
        assert r.stages["verified"] == 0.0 and r.stages["inliers"] < 15
        assert r.score == r.window_score and r.yaw_deg == pytest.approx(WINDOW_YAW_DEG)
    assert [r.score for r in ranked] == sorted((r.score for r in ranked), reverse=True)


@pytest.mark.parametrize("spoil", SPOILS)
def test_geometric_verification_changes_nothing_without_signal(db, textured, spoil):
    view = textured[2]
    view = spoiled(view, spoil)
    query, cands = _verify_case(textured, view)
    off = _rank(db, query, cands, geometric_verification=False)
    on = _rank(db, query, cands)
    assert [r.key for r in on] == [r.key for r in off] == [1, 0, 2, 3]
    for a, b in zip(on, off):
        assert (a.score, a.yaw_deg) == (b.score, b.yaw_deg)
        assert a.stages["verified"] == 0.0 and "verified" not in b.stages


def test_geometric_verification_skips_what_it_cannot_verify(db, textured):
    # A candidate without local features (stored before they existed) keeps its place and
    # gets no verification keys; the right one is still verified among the rest.
    query, cands = _verify_case(textured, textured[2], with_local=(True, False, True, True))
    ranked = _rank(db, query, cands)
    assert [r.key for r in ranked] == [0, 1, 2, 3]
    assert "inliers" not in ranked[1].stages and ranked[0].stages["verified"] == 1.0
    # Only the top verify_k are verified: the right one (second) is out of reach with k=1.
    query, cands = _verify_case(textured, textured[2])
    assert [r.key for r in _rank(db, query, cands, verify_k=1)] == [1, 0, 2, 3]
    # A query without local features (verification off in the service): nothing happens.
    assert [r.key for r in _rank(db, replace(query, local=None), cands)] == [1, 0, 2, 3]


def test_rendering_stages_leave_a_decisive_candidate_alone(db, textured):
    backbone, pooling, _, _ = db
    real = describe_query(textured[2], backbone, pooling, QUERY_FOV_DEG, WIDTH)  # renders compare
    query, cands = _verify_case(textured, textured[2], descriptor=real.descriptor)
    query = replace(query, size_px=real.size_px)
    opts = RankOptions(heading_verify=True, rerank_blend=0.5)
    ranked = rank_candidates(query, cands, opts, backbone, pooling, WIDTH)
    top = ranked[0]
    assert top.key == 0 and "heading_verify" not in top.stages and "rendered" not in top.stages
    assert top.yaw_deg == pytest.approx(top.stages["verified_yaw_deg"])
    assert all("rendered" in r.stages for r in ranked[1:])
