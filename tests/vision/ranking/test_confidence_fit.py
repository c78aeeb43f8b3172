"""``app.vision.ranking.confidence_fit``: a database's own confidence (MAP refit toward the global fit,
its reliability table, its background) and the fusion correlation from its residuals."""

from __future__ import annotations

from dataclasses import asdict, replace

import numpy as np
import pytest

from app.vision.ranking.confidence import (
    DEFAULT_CALIBRATION,
    DEFAULT_MODEL,
    FEATURES,
    features,
    probability,
)
from app.vision.ranking.confidence_fit import (
    MIN_FUSION_SAMPLES,
    fusion_correlation_from_answers,
    predict,
    refit,
    reliability_table,
)


def _records(n_queries: int, truth, seed: int) -> list[dict]:
    """Answers of 10 results with realistic features; each result right with ``truth``'s P."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_queries):
        scores = np.sort(rng.uniform(0.45, 0.9, 10))[::-1]
        feats = features(scores, [False] * 10, [0.0] * 10)
        p = probability(feats, truth)
        right = rng.uniform(size=10) < p
        out += [{"features": {k: float(v[i]) for k, v in feats.items()}, "score": float(scores[i]),
                 "right": bool(right[i])} for i in range(10)]
    return out


def _mean_gap(records, calibration) -> float:
    """The bins' gap |mean predicted - observed|, averaged weighted by n, over the bins above
    10 % (below, nearly every result is wrong whatever the model: no test of it)."""
    table = [b for b in reliability_table(predict(records, calibration), [r["right"] for r in records])
             if b.lo >= 0.1]
    return sum(b.n * abs(b.mean_predicted - b.observed) for b in table) / sum(b.n for b in table)


def test_a_planted_miscalibration_is_corrected():
    # The database's truth: the global fit, but 1.5 logits less sure (e.g. a harder place).
    truth = replace(DEFAULT_MODEL, intercept=DEFAULT_MODEL.intercept - 1.5)
    records = _records(3000, truth, seed=0)
    fitted = refit(records)
    held_out = _records(1000, truth, seed=1)
    assert _mean_gap(held_out, DEFAULT_CALIBRATION) > 0.10  # the prior is off
    assert _mean_gap(held_out, fitted) < 0.04  # the refit is not
    assert fitted.model.intercept < DEFAULT_MODEL.intercept - 0.5
    assert fitted.background == DEFAULT_CALIBRATION.background  # no absent scores: the prior's
    assert "30000 records" in fitted.source


def test_few_records_stay_near_the_prior():
    truth = replace(DEFAULT_MODEL, intercept=DEFAULT_MODEL.intercept - 1.5)
    few = _records(3, truth, seed=2)  # 30 records
    fitted = refit(few)
    grid = _records(200, DEFAULT_MODEL, seed=3)
    moved = np.abs(predict(grid, fitted) - predict(grid, DEFAULT_CALIBRATION)).max()
    assert moved < 0.05
    # Without the prior the same 30 records move it far (the prior is what keeps it sane).
    loose = refit(few, prior_records=0.0)
    assert np.abs(predict(grid, loose) - predict(grid, DEFAULT_CALIBRATION)).max() > 0.2
    with pytest.raises(ValueError, match="prior_records and presence_prior_queries must be >= 0"):
        refit(few, prior_records=-1)


def test_no_records_keep_the_coefficients_and_absent_scores_move_the_background():
    prior = DEFAULT_CALIBRATION
    higher = prior.background.median + 3 * prior.background.spread
    spread = prior.background.spread
    fitted = refit([], absent_best_scores=higher + spread * np.linspace(-1, 1, 60))
    assert fitted.model == prior.model
    # 60 absent queries against the prior's 20: three quarters of the way to their median.
    assert fitted.background.median == pytest.approx(
        prior.background.median + 0.75 * (higher - prior.background.median), abs=1e-3)
    assert fitted.background.n == 60
    # A best match that stood above the built-in background does not on this database.
    assert prior.background.above(higher) and not fitted.background.above(higher)
    assert fitted.p_present(higher) < prior.p_present(higher)


def test_reliability_table_bins():
    table = reliability_table([0.05, 0.07, 0.55, 0.95, 1.0], [False, True, True, True, True], n_bins=10)
    assert [(b.lo, b.n) for b in table] == [(0.0, 2), (0.5, 1), (0.9, 2)]
    assert table[0].mean_predicted == pytest.approx(0.06) and table[0].observed == 0.5
    assert asdict(table[-1]) == {"lo": 0.9, "hi": 1.0, "n": 2, "mean_predicted": 0.975, "observed": 1.0}
    with pytest.raises(ValueError, match="differ in length"):
        reliability_table([0.1], [True, False])


def _answers(rho: float, n_queries: int, seed: int):
    """Queries of a place with two captures 10 m apart (panoramas 0, 1) among 8 others; the
    two captures' residuals correlated ``rho`` over queries."""
    rng = np.random.default_rng(seed)
    positions = {0: (47.0, 8.0), 1: (47.00009, 8.0)}
    positions.update({k: (47.0 + 0.01 * k, 8.0) for k in range(2, 10)})
    answers = []
    cov = 0.02 ** 2 * np.array([[1, rho], [rho, 1]])
    for _ in range(n_queries):
        place = 0.75 + rng.multivariate_normal([0, 0], cov)
        others = rng.normal(0.6, 0.01, 8)
        scores = np.r_[place, others]
        order = np.argsort(-scores)
        answers.append([{"panorama": int(k), "score": float(scores[k]), "right": bool(k < 2)}
                        for k in order])
    return answers, positions


@pytest.mark.parametrize("rho", [0.2, 0.6, 0.9])
def test_fusion_correlation_recovers_a_planted_one(rho):
    answers, positions = _answers(rho, 400, seed=int(rho * 10))
    estimate = fusion_correlation_from_answers(answers, positions)
    assert estimate == pytest.approx(rho, abs=0.1)


def test_fusion_correlation_needs_enough_pairs():
    answers, positions = _answers(0.5, MIN_FUSION_SAMPLES - 1, seed=0)
    assert fusion_correlation_from_answers(answers, positions) is None
    # Neighbours beyond the radius, or merged into one position, are no pair.
    answers, positions = _answers(0.5, 100, seed=0)
    assert fusion_correlation_from_answers(answers, positions, max_m=5.0) is None
    assert fusion_correlation_from_answers(answers, positions, min_m=20.0) is None


def test_records_features_are_the_models():
    rec = _records(1, DEFAULT_MODEL, seed=0)[0]
    assert set(rec["features"]) == set(FEATURES)


def test_presence_is_refit_on_the_databases_present_and_absent_best_scores():
    """A database whose absent places' best matches score as high as its present ones: its
    own background and presence no longer trust a high best score; too few absent queries
    keep the prior's presence."""
    prior = DEFAULT_CALIBRATION
    records = _records(300, DEFAULT_MODEL, seed=4)  # first results' scores ~0.8-0.9
    present_best = np.array([r["score"] for r in records if r["features"]["top1"] == 1.0])
    rng = np.random.default_rng(5)
    absent_best = rng.choice(present_best, 300)  # the same distribution: no evidence at all
    fitted = refit(records, absent_best_scores=absent_best)
    s = float(np.median(present_best))
    assert prior.p_present(s) > 0.7
    assert fitted.p_present(s) == pytest.approx(0.5, abs=0.1)  # LR ~ 1: the prior share
    assert not fitted.background.above(s)
    few = refit(records, absent_best_scores=absent_best[:4])
    assert few.presence == prior.presence
    with pytest.raises(ValueError, match="must be >= 0, got 2000.0, -1"):
        refit(records, presence_prior_queries=-1)
