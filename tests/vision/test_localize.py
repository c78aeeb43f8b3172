"""The ranking pipeline's stages and switches, with the tiny test backbone."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from app.vision.backbones import create_backbone
from app.vision.localize import Candidate, RankOptions, nearest_fov_windows, rank_candidates
from app.vision.panorama import PanoramaConfig, extract_panorama
from app.vision.pooling import create_pooling
from app.vision.projection import render_perspective
from app.vision.query import describe_query
from app.vision.verify import cosine_to, describe_views, render_views
from app.vision.whitening import PCAWhitening
from app.vision.windows import WindowConfig
from tests.vision.test_acceptance import synthetic_panorama

WIDTH = 512


@pytest.fixture(scope="module")
def db():
    backbone, pooling = create_backbone("tiny-test"), create_pooling("gem")
    images = [synthetic_panorama(seed, height=256) for seed in range(3)]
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
    assert {"verify", "verify_margin", "refine_offset_deg"} <= set(top.stages)
    # (Accuracy is the acceptance test's, with the real backbone.) The refinement climbs:
    # the rendered score at the final yaw is at least the verified window heading's.
    view = render_views(images[1], [top.yaw_deg], top.fov_deg, WIDTH, q.size_px)
    final = cosine_to(q.descriptor, describe_views(view, backbone, pooling))[0]
    assert final >= top.stages["verify"] - 1e-4
    half_stride_deg = 360.0 / 16 / 2
    assert abs(top.stages["refine_offset_deg"]) <= 4.5 * half_stride_deg
    assert top.heading_deg == pytest.approx((10.0 + top.yaw_deg) % 360.0)
    assert top.heading_margin == top.stages["verify_margin"]


def test_only_the_top_results_are_verified(db):
    backbone, pooling, _, cands = db
    q = _query(db, 0, -100.0)
    ranked = rank_candidates(q, cands, RankOptions(heading_verify_results=2), backbone, pooling, WIDTH)
    assert ["verify" in r.stages for r in ranked] == [True, True, False]
    no_image = [Candidate(c.key, c.windows) for c in cands]
    ranked = rank_candidates(q, no_image, RankOptions(), backbone, pooling, WIDTH)
    assert all("verify" not in r.stages for r in ranked)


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
