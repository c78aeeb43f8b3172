"""PCA-whitening of descriptors, learned without labels from database window descriptors.

``apply(x) = normalize(diag(1 / sqrt(eigenvalues + eps)) @ V.T @ (x - mean))`` with ``V`` the
top ``dim`` principal directions of the training descriptors (plain PCA when ``whiten`` is
off). The same transform is applied to the database windows and to queries, so cosine
scores stay comparable; the index snapshot stores it as an ``.npz``
(`app.index.whitening_file`: the file I/O stays out of the vision core).
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from app.vision.pooling import l2_normalize

logger = logging.getLogger(__name__)

_KEYS = ("mean", "components", "eigenvalues", "whiten", "eps")
#: Dimensions kept by default (``Settings.whitening_dim`` too).
DEFAULT_DIM = 256


class CentredProjection:
    """A descriptor map ``x -> (x - mean) @ _matrix`` (``mean (D,)``, ``_matrix (D, dim)``),
    what `PCAWhitening` and `app.vision.learned_whitening.LearnedWhitening` both are."""

    mean: np.ndarray
    _matrix: np.ndarray

    @property
    def input_dim(self) -> int:
        return len(self.mean)

    def project(self, X: np.ndarray) -> np.ndarray:
        """Centred and projected (whitened, where the map whitens), NOT normalised: ``(N, dim)``."""
        X = np.asarray(X, dtype=np.float64)
        if X.shape[-1] != self.input_dim:
            raise ValueError(f"descriptors have {X.shape[-1]} dims, whitening expects {self.input_dim}")
        return (X - self.mean) @ self._matrix

    def apply(self, X: np.ndarray) -> np.ndarray:
        """``(N, D)`` or ``(D,)`` -> L2-normalised ``(N, dim)`` or ``(dim,)`` float32."""
        return l2_normalize(self.project(X), axis=-1).astype(np.float32)


class PCAWhitening(CentredProjection):
    """A fitted PCA(-whitening): ``mean (D,)``, ``components (dim, D)`` with orthonormal
    rows (largest variance first), ``eigenvalues (dim,)`` (their variances)."""

    def __init__(
        self,
        mean: np.ndarray,
        components: np.ndarray,
        eigenvalues: np.ndarray,
        whiten: bool = True,
        eps: float = 1e-9,
    ):
        self.mean = np.asarray(mean, dtype=np.float64).reshape(-1)
        self.components = np.asarray(components, dtype=np.float64)
        self.eigenvalues = np.asarray(eigenvalues, dtype=np.float64).reshape(-1)
        self.whiten = bool(whiten)
        self.eps = float(eps)
        dim = len(self.eigenvalues)
        if self.components.shape != (dim, len(self.mean)) or dim < 1:
            raise ValueError(
                f"whitening arrays disagree: mean {self.mean.shape}, components "
                f"{self.components.shape}, eigenvalues {self.eigenvalues.shape}"
            )
        if not self.eps >= 0:
            raise ValueError(f"eps must be >= 0, got {eps!r}")
        scale = 1.0 / np.sqrt(np.maximum(self.eigenvalues, 0.0) + self.eps) if self.whiten else np.ones(dim)
        self._matrix = (self.components * scale[:, None]).T  # D x dim

    @property
    def dim(self) -> int:
        return len(self.eigenvalues)

    def __repr__(self) -> str:
        return f"PCAWhitening({self.input_dim} -> {self.dim}, whiten={self.whiten})"

    @classmethod
    def fit(
        cls, X: np.ndarray, dim: int | None = DEFAULT_DIM, whiten: bool = True, eps: float = 1e-9
    ) -> PCAWhitening:
        """Learn from descriptors ``X (N, D)``; ``dim`` is clipped to ``min(N - 1, D)`` (the
        rank of centred data), None = that maximum."""
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[0] < 2 or X.shape[1] < 1:
            raise ValueError(f"whitening needs (N >= 2, D >= 1) descriptors, got shape {X.shape}")
        if not np.isfinite(X).all():
            raise ValueError("whitening training descriptors contain NaN or inf")
        n, d = X.shape
        max_dim = min(n - 1, d)
        if dim is not None and dim < 1:
            raise ValueError(f"whitening dim must be >= 1, got {dim}")
        out_dim = max_dim if dim is None else min(int(dim), max_dim)
        if dim is not None and out_dim < dim:
            logger.info("whitening dim %d clipped to %d (N=%d, D=%d)", dim, out_dim, n, d)
        mean = X.mean(axis=0)
        Xc = X - mean
        if n > d:
            cov = Xc.T @ Xc / (n - 1)  # D x D
            eigval, eigvec = np.linalg.eigh((cov + cov.T) / 2)  # ascending
            order = np.argsort(eigval)[::-1][:out_dim]
            eigval, components = eigval[order], eigvec[:, order].T
        else:
            _, sing, vt = np.linalg.svd(Xc, full_matrices=False)
            eigval, components = sing[:out_dim] ** 2 / (n - 1), vt[:out_dim]
        # Deterministic signs: each direction's largest component is positive.
        rows = np.arange(out_dim)
        signs = np.sign(components[rows, np.argmax(np.abs(components), axis=1)])
        components = components * np.where(signs == 0, 1.0, signs)[:, None]
        return cls(mean, components, np.maximum(eigval, 0.0), whiten=whiten, eps=eps)

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {
            "mean": self.mean,
            "components": self.components,
            "eigenvalues": self.eigenvalues,
            "whiten": np.array(self.whiten),
            "eps": np.array(self.eps),
        }

    @classmethod
    def from_arrays(cls, arrays: Any) -> PCAWhitening:
        """Inverse of :meth:`to_arrays` (a dict or an open ``np.load`` result)."""
        missing = [k for k in _KEYS if k not in arrays]
        if missing:
            raise ValueError(f"whitening arrays lack {missing}")
        return cls(
            arrays["mean"],
            arrays["components"],
            arrays["eigenvalues"],
            whiten=bool(np.asarray(arrays["whiten"])),
            eps=float(np.asarray(arrays["eps"])),
        )
