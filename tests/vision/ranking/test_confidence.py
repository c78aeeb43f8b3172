"""``app.vision.ranking.confidence``: the features of an answer's results and the calibrated P."""

from __future__ import annotations

import numpy as np
import pytest

from app.vision.ranking.confidence import (
    ABOVE_BACKGROUND_Z,
    DEFAULT_CALIBRATION,
    DEFAULT_MODEL,
    FEATURES,
    STANDING_CAP,
    Background,
    Calibration,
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
    # The relative factor, P(right | the place is held):
    clear = probability(features([0.85, 0.60, 0.58, 0.57, 0.55], [False] * 5, [0.0] * 5))[0]
    marginal = probability(features([0.62, 0.61, 0.60, 0.59, 0.58], [False] * 5, [0.0] * 5))[0]
    assert clear > 0.9 and marginal < 0.6


def test_background_standing_above_and_shrinkage():
    bg = Background(median=0.6, spread=0.1, n=50, source="test")
    np.testing.assert_allclose(bg.standing([0.5, 0.6, 0.75, 5.0]), [-1.0, 0.0, 1.5, STANDING_CAP])
    assert bg.above(0.6 + 0.1 * (ABOVE_BACKGROUND_Z + 0.01)) and not bg.above(0.6 + 0.1 * 1.6)
    own = Background.from_scores([0.7, 0.8, 0.9], "db")  # no prior: its own median and MAD
    assert (own.median, own.n) == (0.8, 3) and own.spread == pytest.approx(1.4826 * 0.1)
    shrunk = Background.from_scores([0.7, 0.8, 0.9], "db", prior=bg, prior_queries=7)
    assert shrunk.median == pytest.approx(0.3 * 0.8 + 0.7 * 0.6)
    assert Background.from_scores([], "db", prior=bg) is bg
    with pytest.raises(ValueError, match="at least 2 scores"):
        Background.from_scores([0.7], "db")
    with pytest.raises(ValueError, match="spread > 0"):
        Background(median=0.6, spread=0.0, n=1, source="test")


def test_presence_falls_with_the_best_score_and_rises_with_the_prior():
    cal = DEFAULT_CALIBRATION
    bg = cal.background
    best = bg.median + bg.spread * np.linspace(-4, 4, 17)
    p = [cal.p_present(s) for s in best]
    assert np.all(np.diff(p) > 0)  # the fitted hinge: higher best score, likelier held
    likelier = Calibration(prior_present=0.9)
    assert all(likelier.p_present(s) > cal.p_present(s) for s in best)
    with pytest.raises(ValueError, match=r"prior_present must be in \(0, 1\)"):
        Calibration(prior_present=1.0)


def test_an_answer_far_below_the_background_gets_a_low_confidence():
    """The relative features alone cannot tell: the same answer shape, shifted below the
    database's background (a black frame, noise), keeps its high relative factor, but its
    confidence falls below 0.2 and never rises down the list."""
    bg = DEFAULT_CALIBRATION.background
    shape = np.array([0.0, -0.15, -0.17, -0.18, -0.2])  # the first far above the others
    held = confidences(bg.median + 3 * bg.spread + shape, [False] * 5, [0.0] * 5)
    below = confidences(bg.median - 2.5 * bg.spread + shape, [False] * 5, [0.0] * 5)
    relative = probability(features(bg.median - 2.5 * bg.spread + shape, [False] * 5, [0.0] * 5))
    assert relative[0] > 0.9 and held[0] > 0.5 and below[0] < 0.2
    assert np.all(np.diff(below) <= 1e-12)
    # A model handed in replaces the calibration's logistic, the presence factor stays.
    zero = ConfidenceModel(*([0.0] * (1 + len(FEATURES))))
    assert confidences([bg.median], [False], [0.0], model=zero)[0] == pytest.approx(
        0.5 * DEFAULT_CALIBRATION.p_present(bg.median))
