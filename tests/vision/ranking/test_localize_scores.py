"""The ranking's score scale, final order and neighbour fusion (``app.vision.ranking.localize``)."""

from __future__ import annotations

from dataclasses import fields, replace

import numpy as np
import pytest

from app.common.geo import EARTH_RADIUS_M
from app.vision.backbones import create_backbone
from app.vision.panorama import PanoramaConfig, extract_panorama
from app.vision.pooling import create_pooling
from app.vision.projection import render_perspective
from app.vision.query import describe_query
from app.vision.ranking.candidates import Candidate, RankOptions
from app.vision.ranking.fusion import fusion_gains, fusion_radius_from_positions, neighbour_radius_m
from app.vision.ranking.localize import final_order, fusion_stage, rank_candidates, score_windows
from app.vision.windows import WindowConfig
from tests.support.images import synthetic_panorama

WIDTH = 512
LAT0, LON0 = 47.0, 8.0
OPTS = RankOptions(neighbour_fusion=True, fusion_radius_m=40.0, fusion_min_m=3.0)


def _east(metres: float) -> float:
    """Longitude ``metres`` east of (LAT0, LON0)."""
    return LON0 + np.degrees(metres / (EARTH_RADIUS_M * np.cos(np.radians(LAT0))))


def _background(n: int, start: float = 0.60, step: float = 0.01) -> list[float]:
    """Scores of n unrelated wrong places, each 1 km from the next."""
    return [start - step * i for i in range(n)]


def _gains(scores, east_m, verified=None, options=OPTS):
    scores = np.asarray(scores, float)
    lat = np.full(len(scores), LAT0)
    lon = np.array([np.nan if e is None else _east(e) for e in east_m])
    ver = np.zeros(len(scores), bool) if verified is None else np.asarray(verified)
    return fusion_gains(scores, ver, lat, lon, options)


def _order(scores, gains):
    fused = np.minimum(1.0, np.asarray(scores) + np.nan_to_num(gains))
    return list(np.argsort(-fused, kind="stable"))


# --- fusion ------------------------------------------------------------------------------------


def test_a_dense_cluster_of_similar_wrong_panoramas_against_one_isolated_right_one():
    """What happens (documented): four similar wrong panoramas 5 m apart (a studio's rooms)
    all score high; the right panorama is alone (its other captures are not in the database).

    - Right one clearly first (outside the query's score noise): nothing can pass it.
    - Right one first but tied with the cluster: the cluster's evidence is counted as the
      correlated evidence it is (rho = 0.9, measured): the right one stays first. Counted as
      independent (rho = 0, i.e. lambda = 1), the cluster passes it: that is the naive
      rule's failure on cc0-series.
    """
    far = [1000.0 * (k + 1) for k in range(6)]
    cluster_m = [5000.0, 5005.0, 5010.0, 5015.0]
    # index 0: the right one; 1-4: the cluster; 5-10: unrelated background.
    clear = [0.80, 0.70, 0.69, 0.69, 0.68] + _background(6)
    gains = _gains(clear, [0.0] + cluster_m + far)
    assert np.isnan(gains[1:]).all()  # not tied with the best: not even considered
    assert _order(clear, gains)[0] == 0

    tied = [0.700, 0.690, 0.688, 0.687, 0.686] + _background(6)
    east = [0.0] + cluster_m + far
    gains = _gains(tied, east)
    assert gains[0] == 0.0  # tied, but no neighbour
    assert _order(tied, gains)[0] == 0
    independent = _gains(tied, east, options=replace(OPTS, fusion_correlation=0.0))
    assert _order(tied, independent)[0] in (1, 2, 3, 4)


def test_a_place_with_two_matching_captures_wins_a_tie_against_a_lone_match():
    # index 0: a lone wrong panorama; 1, 2: two captures 20 m apart of the right place.
    scores = [0.702, 0.700, 0.699] + _background(8)
    east = [0.0, 3000.0, 3020.0] + [1000.0 * (k + 5) for k in range(8)]
    gains = _gains(scores, east)
    assert gains[0] == 0.0 and gains[1] > 0 and gains[2] > 0
    assert _order(scores, gains)[0] == 1
    # ... but only as a tie-breaker: a lone match clearly ahead stays ahead.
    ahead = [0.80] + scores[1:]
    assert _order(ahead, _gains(ahead, east))[0] == 0


def test_captures_within_the_merge_radius_are_one_measurement():
    scores = [0.702, 0.700, 0.699] + _background(8)
    east = [0.0, 3000.0, 3002.0] + [1000.0 * (k + 5) for k in range(8)]  # 2 m: merged
    gains = _gains(scores, east)
    assert gains[1] == 0.0 and gains[2] == 0.0
    assert _order(scores, gains)[0] == 0
    # Beyond the radius: not neighbours either.
    far = [0.0, 3000.0, 3041.0] + east[3:]
    assert (_gains(scores, far)[1:3] == 0.0).all()


def test_verified_candidates_are_not_fused_but_count_as_evidence():
    scores = [0.702, 0.700, 0.699] + _background(8)
    east = [0.0, 3000.0, 3020.0] + [1000.0 * (k + 5) for k in range(8)]
    gains = _gains(scores, east, verified=[False, True, False] + [False] * 8)
    assert np.isnan(gains[1]) and gains[2] > 0  # the verified one's CNN score is evidence
    unknown = _gains(scores, [0.0, None, 3020.0] + east[3:])
    assert np.isnan(unknown[1]) and unknown[2] == 0.0  # no position: neither gains nor gives


def test_the_radius_follows_the_database_spacing():
    assert neighbour_radius_m(5.0) == 15.0
    assert neighbour_radius_m(12.0) == 24.0
    assert neighbour_radius_m(100.0) == 40.0
    assert neighbour_radius_m(None) == 40.0


def test_the_radius_from_positions_is_twice_their_median_spacing():
    # Five panoramas 10 m apart on one east-west line: the median nearest neighbour is 10 m.
    lons = [_east(10.0 * k) for k in range(5)]
    assert fusion_radius_from_positions([LAT0] * 5, lons) == pytest.approx(20.0, abs=0.01)
    assert fusion_radius_from_positions([LAT0], [LON0]) == 40.0  # one panorama: the maximum


# --- final order and the score scale, through the pipeline -------------------------------------


@pytest.fixture(scope="module")
def db():
    backbone, pooling = create_backbone("tiny-test"), create_pooling("gem")
    images = [synthetic_panorama(seed, height_px=256) for seed in range(5)]
    cands = []
    for key, image in enumerate(images):
        f = extract_panorama(image, backbone, pooling, PanoramaConfig(height_px=256), WindowConfig())
        # Panoramas 0-2 are three captures 10 m apart; 3 and 4 lie 1 and 2 km away.
        east_m = [0.0, 10.0, 20.0, 1000.0, 2000.0][key]
        cands.append(Candidate(key, f.windows, f.band, f.band_top_cell, f.map_height_cells,
                               pano_heading_deg=15.0 * key, load_image=lambda image=image: image,
                               lat=LAT0, lon=_east(east_m)))
    return backbone, pooling, images, cands


def _query(db, key, yaw_deg, pitch_deg=0.0):
    backbone, pooling, images, _ = db
    photo = render_perspective(images[key], yaw_deg, pitch_deg, 90.0, 320, 240)
    return describe_query(photo, backbone, pooling, 90.0, WIDTH, fov_source="request")


def _every_stage_on() -> RankOptions:
    switches = {f.name: True for f in fields(RankOptions) if f.type in ("bool", bool)}
    return replace(RankOptions(), **switches, rerank_blend=0.5, heading_verify_results=2, rerank_k=3)


@pytest.mark.parametrize("key,yaw,pitch", [(0, 37.0, 0.0), (3, -100.0, 8.0), (4, 150.0, -8.0)])
def test_score_never_rises_down_the_list_with_every_stage_on(db, key, yaw, pitch):
    backbone, pooling, _, cands = db
    options = _every_stage_on()
    assert options.spatial_rescoring and options.neighbour_fusion and options.heading_verify
    ranked = rank_candidates(_query(db, key, yaw, pitch), cands, options, backbone, pooling, WIDTH)
    scores = [r.score for r in ranked]
    assert len(ranked) == 5 and scores == sorted(scores, reverse=True)
    assert all(-1.0 <= s <= 2.0 for s in scores)
    assert all("spatial" in r.stages for r in ranked)  # every candidate: one scale
    assert all(0.0 <= r.confidence <= 1.0 for r in ranked)
    confidences = [r.confidence for r in ranked]
    # Unverified results: the confidence is monotone in the score margin, so it falls too.
    assert confidences == sorted(confidences, reverse=True)


def test_verified_results_sort_above_every_unverified_one(db):
    """The final order of the score rule: a decisively verified candidate (score
    1 + inliers / (inliers + 50), written by the verification stage) above all others, most
    inliers first; fusion leaves verified scores alone and caps fused ones at 1."""
    backbone, pooling, _, cands = db
    q = _query(db, 0, 37.0)
    work = score_windows(q.window_descriptor, cands)
    for w, inliers in zip(work[-2:], (40, 90)):  # verify the two worst
        w.stages["verified"], w.stages["inliers"] = 1.0, float(inliers)
        w.score = 1.0 + inliers / (inliers + 50.0)
    work = final_order(fusion_stage(work, OPTS))
    scores = [w.score for w in work]
    assert scores == sorted(scores, reverse=True)
    assert [w.stages.get("inliers") for w in work[:2]] == [90.0, 40.0]
    assert all(s <= 1.0 for s in scores[2:])
