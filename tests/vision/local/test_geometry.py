"""Geometric verification: matching, real verification on a synthetic panorama and views
rendered from it, and the gate (re-orders only on a decisive verification). The robust fits
on synthetic bearings: `test_robust_fit.py`."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from app.vision.local.detection import extract_panorama_local, extract_query_local
from app.vision.local.geometry import (
    Verification,
    decisive,
    gate,
    gated_order,
    ratio_matches,
    robust_z,
    verify_candidate,
    verify_candidates,
)
from app.vision.local.verify_config import MODELS, VerifyConfig
from app.vision.projection import render_perspective
from tests.support.images import SPOILS, spoiled, synthetic_panorama


def textured_panorama(seed: int, height: int = 576) -> np.ndarray:
    """``synthetic_panorama`` plus many small shapes (SIFT needs corners, not blobs), drawn on
    three copies side by side so the texture runs on across the seam."""
    rng = np.random.default_rng(seed)
    base = synthetic_panorama(seed, height)
    width = 2 * height
    canvas = np.concatenate([base] * 3, axis=1).copy()
    for _ in range(1500):
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        x, y = int(rng.integers(0, width)), int(rng.integers(height // 8, height * 7 // 8))
        size = int(rng.integers(2, height // 60 + 3))
        for shift in (0, width, 2 * width):
            if rng.random() < 0.5:
                cv2.circle(canvas, (x + shift, y), size, colour, -1)
            else:
                corners = (x + shift - size, y - size), (x + shift + size, y + size)
                cv2.rectangle(canvas, *corners, colour, -1)
    return np.ascontiguousarray(canvas[:, width : 2 * width])


def test_ratio_matches_need_a_distinct_and_mutual_nearest_neighbour():
    rng = np.random.default_rng(3)
    d = rng.random((5, 128)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    qi, pi = ratio_matches(d[:3], d, 0.8, mutual=True)
    assert qi.tolist() == [0, 1, 2] and pi.tolist() == [0, 1, 2]
    twins = np.concatenate([d[:1], d[:1], d[1:]])  # an ambiguous pair fails the ratio test
    qi, _ = ratio_matches(d[:1], twins, 0.8)
    assert len(qi) == 0


# --- on images ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def panoramas():
    images = [textured_panorama(seed) for seed in (1, 2, 3, 4)]
    return images, [extract_panorama_local(im) for im in images]


@pytest.mark.parametrize("model", MODELS)
def test_a_view_of_the_panorama_verifies_with_its_heading(panoramas, model):
    images, feats = panoramas
    yaw, pitch, fov = 50.0, 6.0, 80.0
    query = extract_query_local(render_perspective(images[0], yaw, pitch, fov, 640, 480), fov)
    # The ranking's heading is 9° off: the window (± fov/2 + margin) still holds the view.
    v = verify_candidate(query, feats[0], yaw + 9.0, VerifyConfig(model=model))
    assert v.fitted and v.inliers >= 15, v
    assert v.yaw_deg == pytest.approx(yaw, abs=0.5)
    assert v.yaw_correction_deg(yaw + 9.0) == pytest.approx(-9.0, abs=0.5)
    if model != "homography":
        assert v.pitch_deg == pytest.approx(pitch, abs=0.5)
    other = verify_candidate(query, feats[1], yaw + 9.0, VerifyConfig(model=model))
    assert other.inliers < 15 and other.yaw_deg is None


def test_heading_across_the_seam(panoramas):
    images, feats = panoramas
    query = extract_query_local(render_perspective(images[0], 175.0, 0.0, 90.0, 640, 480), 90.0)
    v = verify_candidate(query, feats[0], -178.0)
    assert v.inliers >= 15
    assert abs((v.yaw_deg - 175.0 + 180) % 360 - 180) < 0.5


def _cnn_order_with_the_right_one_second(panoramas, query_image, fov, yaw):
    _, feats = panoramas
    order = [1, 0, 2, 3]  # the CNN put a wrong panorama first
    query = extract_query_local(query_image, fov)
    return order, verify_candidates(query, [feats[i] for i in order], [yaw] * 4)


def test_gate_flips_a_wrong_top1_when_one_candidate_is_decisively_verified(panoramas):
    images, _ = panoramas
    view = render_perspective(images[0], -60.0, -4.0, 75.0, 640, 480)
    order, verifications = _cnn_order_with_the_right_one_second(panoramas, view, 75.0, -60.0)
    new, mask = gate(verifications)
    assert [order[i] for i in new][0] == 0
    assert mask.tolist() == [False, True, False, False]


@pytest.mark.parametrize("spoil", SPOILS)
def test_gate_keeps_the_order_when_verification_carries_no_signal(panoramas, spoil):
    images, _ = panoramas
    view = render_perspective(images[0], -60.0, -4.0, 75.0, 640, 480)
    view = spoiled(view, spoil)
    _, verifications = _cnn_order_with_the_right_one_second(panoramas, view, 75.0, -60.0)
    new, mask = gate(verifications)
    assert new == [0, 1, 2, 3] and not mask.any()


# --- the gate on counts ------------------------------------------------------------------------


def test_no_reorder_when_every_count_sits_at_chance_level():
    # The held-out failure: small cross-year queries, every candidate 12-26 inliers.
    counts = [14, 22, 12, 26, 18, 15, 20, 13, 17, 25]
    assert not decisive(counts, 15, 3.0).any()
    assert gated_order(counts, 15, 3.0) == list(range(10))


def test_a_count_far_above_the_others_is_decisive_and_moves_first():
    counts = [3, 5, 2, 48, 4, 6, 1, 3, 2, 5]
    assert decisive(counts, 15, 3.0).tolist() == [i == 3 for i in range(10)]
    assert gated_order(counts, 15, 3.0) == [3, 0, 1, 2, 4, 5, 6, 7, 8, 9]


def test_the_floor_holds_when_the_others_are_all_zero():
    counts = [0, 0, 9, 0, 0]
    assert robust_z(counts)[2] >= 3.0  # far above chance, but too few inliers to be sure
    assert gated_order(counts, 15, 3.0) == [0, 1, 2, 3, 4]


def test_two_verified_captures_of_one_place_both_move_up_most_inliers_first():
    counts = [2, 30, 1, 3, 45, 2, 0, 4]
    assert gated_order(counts, 15, 3.0) == [4, 1, 0, 2, 3, 5, 6, 7]


def test_candidates_without_local_features_stay_out_of_the_chance_level():
    counts = [None, 2, 1, 40, 0, None]
    assert np.isnan(robust_z(counts)[0])
    assert gated_order(counts, 15, 3.0) == [3, 0, 1, 2, 4, 5]
    assert gated_order([None, 40], 15, 3.0) == [0, 1]  # one count: no chance level


def test_unfitted_candidates_report_their_matches_as_an_upper_bound(panoramas):
    _, feats = panoramas
    rng = np.random.default_rng(5)
    query = extract_query_local(rng.integers(0, 256, (60, 80, 3), dtype=np.uint8), 70.0)
    v = verify_candidate(query, feats[0], 0.0)
    assert isinstance(v, Verification) and not v.fitted
    assert v.inliers == v.matches < VerifyConfig().min_inliers


def test_unknown_model_is_refused_with_the_valid_names():
    with pytest.raises(ValueError, match="essential"):
        VerifyConfig(model="fundamental")
