"""Rendered views described like a query (the rendering stages' judge), with the tiny test
backbone."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from app.vision.backbones import create_backbone
from app.vision.pooling import create_pooling
from app.vision.projection import render_perspective
from app.vision.query import describe_query
from app.vision.rendered_views import cosine_to, describe_views, render_views
from tests.support.images import synthetic_panorama


@pytest.fixture(scope="module")
def setup():
    return create_backbone("tiny-test"), create_pooling("gem"), synthetic_panorama(0, height_px=256)


def _scores(query, pano, yaws_deg, backbone, pooling, width_px=512):
    views = render_views(pano, yaws_deg, 90.0, width_px, query.size_px)
    return cosine_to(query.descriptor, describe_views(views, backbone, pooling))


def test_the_true_yaw_scores_one_and_best(setup):
    backbone, pooling, pano = setup  # 256 x 512: the panoramas' scale
    photo = render_perspective(pano, 37.0, 0.0, 90.0, 128, 96)
    query = describe_query(photo, backbone, pooling, 90.0, 512)
    assert query.size_px == (128, 96)  # no resize: the query IS the rendered view
    scores = _scores(query, pano, [37.0, -143.0, 100.0], backbone, pooling)
    assert scores.shape == (3,)
    assert scores[0] == pytest.approx(1.0, abs=1e-5)
    assert scores[0] > scores[1:].max()


def test_a_larger_panorama_is_rendered_at_the_feature_scale(setup):
    backbone, pooling, pano = setup
    photo = render_perspective(pano, -60.0, 0.0, 90.0, 128, 96)
    query = describe_query(photo, backbone, pooling, 90.0, 512)
    big = cv2.resize(pano, (1024, 512), interpolation=cv2.INTER_CUBIC)
    assert render_views(big, [0.0], 90.0, 512, (128, 96)).shape == (1, 96, 128, 3)
    scores = _scores(query, big, [-60.0, 30.0], backbone, pooling)
    assert scores[0] > 0.99 and scores[0] > scores[1]


def test_cosine_normalises_the_query_only():
    rows = np.array([[1.0, 0.0], [0.6, 0.8]], dtype=np.float32)
    np.testing.assert_allclose(cosine_to(np.array([3.0, 0.0]), rows), [1.0, 0.6])
    assert cosine_to(np.zeros(2), rows).tolist() == [0.0, 0.0]  # a zero query scores 0, no NaN
