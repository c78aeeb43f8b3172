from __future__ import annotations

import numpy as np
import pytest

from app.vision.whitening import PCAWhitening


def _data(n=400, d=24, seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    # Correlated, anisotropic data with a non-zero mean.
    mixing = rng.normal(size=(d, d)) * np.linspace(3, 0.1, d)[None, :]
    return rng.normal(size=(n, d)) @ mixing.T + rng.normal(size=d) * 2


def test_shapes_orthogonality_and_order():
    X = _data()
    pca = PCAWhitening.fit(X, dim=10)
    assert pca.dim == 10 and pca.input_dim == 24
    np.testing.assert_allclose(pca.components @ pca.components.T, np.eye(10), atol=1e-10)
    assert np.all(np.diff(pca.eigenvalues) <= 0)
    out = pca.apply(X)
    assert out.shape == (400, 10) and out.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-5)
    assert pca.apply(X[0]).shape == (10,)
    np.testing.assert_allclose(pca.apply(X[0]), out[0], atol=1e-6)


def test_whitened_covariance_is_identity():
    X = _data()
    for dim in (5, 24):
        Y = PCAWhitening.fit(X, dim=dim, eps=0.0).project(X)
        np.testing.assert_allclose(Y.mean(axis=0), 0, atol=1e-9)
        np.testing.assert_allclose(np.cov(Y, rowvar=False), np.eye(dim), atol=1e-6)
    # The default eps only regularises the tiniest variance (2e-5 here) a little.
    Y = PCAWhitening.fit(X, dim=24).project(X)
    np.testing.assert_allclose(np.cov(Y, rowvar=False), np.eye(24), atol=1e-3)
    # Without whitening: the variances are the eigenvalues, uncorrelated.
    pca = PCAWhitening.fit(X, dim=6, whiten=False)
    np.testing.assert_allclose(np.cov(pca.project(X), rowvar=False), np.diag(pca.eigenvalues), atol=1e-8)


def test_few_samples_clip_dim_and_svd_path():
    X = _data(n=8, d=24)
    pca = PCAWhitening.fit(X, dim=256)
    assert pca.dim == 7  # N - 1
    np.testing.assert_allclose(np.cov(pca.project(X), rowvar=False), np.eye(7), atol=1e-6)
    assert PCAWhitening.fit(_data(n=100, d=6), dim=None).dim == 6


def test_fit_is_deterministic_in_sign():
    X = _data()
    a, b = PCAWhitening.fit(X, dim=8), PCAWhitening.fit(X[::-1].copy(), dim=8)
    np.testing.assert_allclose(a.apply(X), b.apply(X), atol=1e-5)


def test_round_trip_arrays():
    X = _data()
    pca = PCAWhitening.fit(X, dim=12, whiten=True, eps=1e-7)
    again = PCAWhitening.from_arrays(pca.to_arrays())
    np.testing.assert_array_equal(again.apply(X), pca.apply(X))
    assert again.whiten and again.eps == 1e-7 and again.dim == 12


def test_errors():
    with pytest.raises(ValueError, match="N >= 2"):
        PCAWhitening.fit(np.ones((1, 4)), dim=2)
    with pytest.raises(ValueError, match="NaN"):
        PCAWhitening.fit(np.full((5, 4), np.nan), dim=2)
    pca = PCAWhitening.fit(_data(), dim=4)
    with pytest.raises(ValueError, match="dims"):
        pca.apply(np.ones((2, 5)))
    with pytest.raises(ValueError, match="lack"):
        PCAWhitening.from_arrays({"mean": np.zeros(3)})
