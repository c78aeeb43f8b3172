"""Render-and-verify scores, with the tiny test backbone."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from app.vision.backbones import create_backbone
from app.vision.pooling import create_pooling
from app.vision.projection import render_perspective
from app.vision.query import describe_query
from app.vision.verify import verify_by_rendering
from tests.vision.test_acceptance import synthetic_panorama


@pytest.fixture(scope="module")
def setup():
    return create_backbone("tiny-test"), create_pooling("gem"), synthetic_panorama(0, height=256)


def test_the_true_yaw_scores_one_and_best(setup):
    backbone, pooling, pano = setup  # 256 x 512: the panoramas' scale
    photo = render_perspective(pano, 37.0, 0.0, 90.0, 128, 96)
    query = describe_query(photo, backbone, pooling, 90.0, 512)
    assert query.size_px == (128, 96)  # no resize: the query IS the rendered view
    scores = verify_by_rendering(query.descriptor, pano, [37.0, -143.0, 100.0], 90.0, backbone, pooling, 512)
    assert scores.shape == (3,)
    assert scores[0] == pytest.approx(1.0, abs=1e-5)
    assert scores[0] > scores[1:].max()


def test_a_larger_panorama_is_rendered_at_the_feature_scale(setup):
    backbone, pooling, pano = setup
    photo = render_perspective(pano, -60.0, 0.0, 90.0, 128, 96)
    query = describe_query(photo, backbone, pooling, 90.0, 512)
    big = cv2.resize(pano, (1024, 512), interpolation=cv2.INTER_CUBIC)
    scores = verify_by_rendering(
        query.descriptor, big, [-60.0, 30.0], 90.0, backbone, pooling, 512, size_px=query.size_px
    )
    assert scores[0] > 0.99 and scores[0] > scores[1]


def test_no_yaws(setup):
    backbone, pooling, pano = setup
    assert verify_by_rendering(np.ones(64), pano, [], 90.0, backbone, pooling, 512).shape == (0,)
