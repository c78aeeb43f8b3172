"""The PCA-whitening's file beside the index snapshot (app/index/whitening_file.py)."""

from __future__ import annotations

import numpy as np
import pytest

from app.exceptions import StorageError
from app.index.whitening_file import load_whitening, save_whitening
from app.vision.whitening import PCAWhitening


def _data(n=200, d=16, seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, d)) * np.linspace(3, 0.1, d)[None, :] + 1.0


def test_round_trip_file(tmp_path):
    X = _data()
    pca = PCAWhitening.fit(X, dim=12, whiten=True, eps=1e-7)
    path = save_whitening(pca, tmp_path / "sub" / "whitening.npz")
    assert path.exists() and not list(path.parent.glob("*.tmp"))
    loaded = load_whitening(path)
    assert loaded.whiten and loaded.eps == 1e-7 and loaded.dim == 12
    np.testing.assert_array_equal(loaded.apply(X), pca.apply(X))
    # Saving again replaces the file.
    save_whitening(PCAWhitening.fit(X, dim=3), path)
    assert load_whitening(path).dim == 3


def test_file_errors(tmp_path):
    pca = PCAWhitening.fit(_data(), dim=4)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="not a whitening file"):
        load_whitening(bad)
    with pytest.raises(FileNotFoundError):
        load_whitening(tmp_path / "missing.npz")
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(StorageError, match="cannot write"):
        save_whitening(pca, blocker / "w.npz")
