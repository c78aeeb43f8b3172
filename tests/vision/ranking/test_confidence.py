"""``app.vision.ranking.confidence``: the features of an answer's results and the calibrated P."""

from __future__ import annotations

import numpy as np
import pytest

from app.vision.ranking.confidence import (
    DEFAULT_MODEL,
    FEATURES,
    ConfidenceModel,
    confidences,
    features,
    probability,
)


def test_features_of_an_answer():
    scores = [0.80, 0.70, 0.65, 0.60]
    f = features(scores, [False] * 4, [0.0, 0.01, 0.0, 0.0])
    assert set(f) == set(FEATURES)
    np.testing.assert_array_equal(f["top1"], [1, 0, 0, 0])
    # The margin: the score minus the median of the OTHER results' scores.
    assert f["margin_top1"][0] == pytest.approx(0.80 - 0.65)
    assert f["margin_other"][1] == pytest.approx(0.70 - 0.65)
    assert f["margin_other"][3] == pytest.approx(0.60 - 0.70)
    assert f["margin_top1"][1:].tolist() == [0, 0, 0] and f["margin_other"][0] == 0
    # The lead: over the best OTHER result (the runner-up for the first).
    np.testing.assert_allclose(f["lead"], [0.10, -0.10, -0.15, -0.20])
    np.testing.assert_array_equal(f["fusion"], [0.0, 0.01, 0.0, 0.0])


def test_only_the_top_k_make_the_background():
    scores = [0.9, 0.5] + [0.4] * 20
    f = features(scores, [False] * 22, [0.0] * 22, top_k=3)
    assert f["margin_top1"][0] == pytest.approx(0.9 - 0.45)  # median of 0.5, 0.4
    assert f["margin_other"][10] == pytest.approx(0.4 - 0.7)  # beyond the top 3: the best 2


def test_one_result_alone_has_no_margin():
    f = features([0.7], [False], [0.0])
    assert f["margin_top1"][0] == 0 and f["lead"][0] == 0
    assert confidences([], [], []).shape == (0,)


def test_probability_is_the_logistic_of_the_model():
    model = ConfidenceModel(intercept=-1.0, top1=0.5, margin_top1=10.0, margin_other=0.0,
                            lead=0.0, verified=2.0, fusion=0.0)
    feats = {k: np.zeros(2) for k in FEATURES}
    feats["top1"][:] = 1.0
    feats["margin_top1"][:] = [0.05, 0.05]
    feats["verified"][:] = [0.0, 1.0]
    p = probability(feats, model)
    np.testing.assert_allclose(p, 1 / (1 + np.exp(-np.array([0.0, 2.0]))))


def test_the_fitted_model_falls_down_an_unverified_answer():
    # Positive margin and lead slopes (what keeps P non-increasing with the rank), and a
    # standing-out first result is likelier right than a marginal one.
    assert DEFAULT_MODEL.margin_top1 > 0 and DEFAULT_MODEL.margin_other > 0 and DEFAULT_MODEL.lead >= 0
    rng = np.random.default_rng(0)
    for _ in range(50):
        scores = np.sort(rng.uniform(0.3, 0.9, size=rng.integers(2, 15)))[::-1]
        p = confidences(scores, [False] * len(scores), [0.0] * len(scores))
        assert np.all((0 <= p) & (p <= 1)) and np.all(np.diff(p) <= 1e-12), (scores, p)
    clear = confidences([0.85, 0.60, 0.58, 0.57, 0.55], [False] * 5, [0.0] * 5)[0]
    marginal = confidences([0.62, 0.61, 0.60, 0.59, 0.58], [False] * 5, [0.0] * 5)[0]
    assert clear > 0.9 and marginal < 0.6
