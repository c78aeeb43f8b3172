"""Learned discriminative whitening (app/vision/learned_whitening.py): a planted nuisance is
suppressed, a held-out query ranks its place first with it and not without, the learned
cosines and the pairs."""

from __future__ import annotations

import numpy as np
import pytest

from app.vision.learned_whitening import (
    LearnedWhitening,
    matching_window_pairs,
    mutual_nearest_pairs,
)
from app.vision.pooling import l2_normalize
from app.vision.windows import WindowSet

D_LW, NUISANCE = 16, 15  # the last dimension carries the capture's light, not its place


def _captures(places: np.ndarray, nuisance: np.ndarray, rng) -> np.ndarray:
    """Place vectors (first 15 dims) + a small noise + a LARGE nuisance on the last axis."""
    x = np.zeros((len(places), D_LW))
    x[:, :NUISANCE] = places + 0.05 * rng.normal(size=places.shape)
    x[:, NUISANCE] = nuisance
    return l2_normalize(x + 0.0, axis=1)


def _planted(seed=0):
    rng = np.random.default_rng(seed)
    places = rng.normal(size=(30, NUISANCE)) * 0.3
    first = _captures(places, rng.normal(size=30) * 2, rng)   # capture 1 of every place
    second = _captures(places, rng.normal(size=30) * 2, rng)  # capture 2, another light
    return places, first, second, rng


def test_learned_whitening_suppresses_a_planted_nuisance_direction():
    _, first, second, _ = _planted()
    X = np.concatenate([first, second])
    lw = LearnedWhitening.fit(X, first, second, shrinkage=0.1)
    assert lw.dim == D_LW and lw.provenance["n_pairs"] == 30
    # The nuisance axis is damped far below the place axes: a step along it moves a
    # descriptor much less after the learned map than a step along a place axis.
    step = np.zeros(D_LW)
    step[NUISANCE] = 1.0
    place_step = np.zeros(D_LW)
    place_step[0] = 1.0
    gain_nuisance = np.linalg.norm(lw.projection @ step)
    gain_place = np.linalg.norm(lw.projection @ place_step)
    assert gain_nuisance < 0.2 * gain_place


def test_a_held_out_query_ranks_its_place_first_with_lw_and_not_without():
    places, first, second, rng = _planted()
    lw = LearnedWhitening.fit(np.concatenate([first, second]), first, second, shrinkage=0.1)
    # The database holds capture 1 of every place; the query, a third capture of place 0, has
    # the light of place 7's capture: raw cosine follows the light, Lw the place.
    db = first.copy()
    db[0] = _captures(places[:1], np.array([-4.0]), rng)[0]
    db[7] = _captures(places[7:8], np.array([4.0]), rng)[0]
    query = _captures(places[:1], np.array([4.0]), rng)[0]
    raw_best = int(np.argmax(db @ query))
    lw_best = int(np.argmax(lw.apply(db) @ lw.apply(query)))
    assert raw_best == 7
    assert lw_best == 0


def test_shrinkage_one_is_centring_only():
    _, first, second, _ = _planted()
    X = np.concatenate([first, second])
    lw = LearnedWhitening.fit(X, first, second, shrinkage=1.0)
    centred = l2_normalize(X - X.mean(axis=0), axis=1)
    a, b = lw.apply(X), centred
    np.testing.assert_allclose(a @ a.T, b @ b.T, atol=1e-5)  # the same cosines


def test_learned_whitening_arrays_round_trip_and_bad_input():
    _, first, second, _ = _planted()
    lw = LearnedWhitening.fit(np.concatenate([first, second]), first, second, 0.1, dim=8,
                              provenance={"fitted_at": "2026-12-24"})
    back = LearnedWhitening.from_arrays(lw.to_arrays())
    np.testing.assert_allclose(back.apply(first), lw.apply(first), atol=1e-6)
    assert back.provenance == lw.provenance and back.dim == 8
    with pytest.raises(ValueError, match="shrinkage"):
        LearnedWhitening.fit(first, first, second, shrinkage=1.5)
    with pytest.raises(ValueError, match="pairs"):
        LearnedWhitening.fit(first, first[:3], second[:4])
    with pytest.raises(ValueError, match="lack"):
        LearnedWhitening.from_arrays({"mean": lw.mean})


def test_mutual_nearest_pairs_keeps_only_mutual_matches():
    a = l2_normalize(np.array([[1.0, 0, 0], [0, 1.0, 0], [0.9, 0.1, 0]]), axis=1)
    b = l2_normalize(np.array([[1.0, 0.05, 0], [0, 0, 1.0]]), axis=1)
    i, j = mutual_nearest_pairs(a, b)
    # a0 <-> b0 mutual; a2's nearest is b0 but b0's is a0; b1's nearest is a1 (cos 0)... whose
    # nearest is b0, not b1: not mutual.
    assert list(zip(i.tolist(), j.tolist())) == [(0, 0)]
    i, j = mutual_nearest_pairs(a, b, min_cosine=0.9999)
    assert len(i) == 0


def test_matching_window_pairs_pairs_within_each_fov_only():
    rng = np.random.default_rng(3)
    base = l2_normalize(rng.normal(size=(4, 8)), axis=1)
    fov = np.array([60.0, 60.0, 90.0, 90.0])
    ws_a = WindowSet(base, np.zeros(4), fov, np.ones(4), np.arange(4))
    # b: a's windows in another order, its 60° windows given 90° and back.
    ws_b = WindowSet(base[[2, 3, 0, 1]], np.zeros(4), fov, np.ones(4), np.arange(4))
    xa, xb = matching_window_pairs(ws_a, ws_b)
    # No pair crosses FOVs: the identical descriptors sit under the other FOV in b.
    assert not any(np.allclose(p, q) for p, q in zip(xa, xb))
    same = WindowSet(base, np.zeros(4), fov, np.ones(4), np.arange(4))
    xa, xb = matching_window_pairs(ws_a, same)
    assert len(xa) == 4 and np.allclose(xa, xb)


def test_window_scores_are_the_learned_cosines_and_remembered_norms_match():
    _, first, second, _ = _planted()
    lw = LearnedWhitening.fit(np.concatenate([first, second]), first, second, 0.1, dim=10)
    query = second[3]
    expected = lw.apply(first) @ lw.apply(query)
    np.testing.assert_allclose(lw.window_scores(query, first), expected, atol=1e-5)
    np.testing.assert_allclose(lw.window_scores(query, first, key=7), expected, atol=1e-5)
    np.testing.assert_allclose(lw.window_scores(query, first, key=7), expected, atol=1e-5)
    # Other windows under the same key: their own norms, not the remembered ones.
    np.testing.assert_allclose(lw.window_scores(query, second, key=7),
                               lw.apply(second) @ lw.apply(query), atol=1e-5)
    assert lw.window_scores(query, first[:0]).shape == (0,)
    with pytest.raises(ValueError, match="learned scores"):
        lw.window_scores(query[:5], first)
