"""Learned discriminative whitening from matching pairs ("Lw", Radenović et al., TPAMI 2018),
learned from the database's own neighbouring captures (`app.services.learned` mines the pairs;
`app.vision.ranking.localize` blends its cosine into the window stage).

A direction along which two captures of one place differ much (a nuisance: light, season) is
damped; one along which they agree is kept. The transform is `LearnedWhitening`; what it is
learned from, as sums, `FitStatistics` (so a panorama's part can be taken out); the pairs,
`matching_window_pairs` (mutual nearest windows of two panoramas, per FOV).
"""

from __future__ import annotations

import json
import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.vision.whitening import CentredProjection
from app.vision.windows import WindowSet


def mutual_nearest_pairs(a: np.ndarray, b: np.ndarray, min_cosine: float = 0.0
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``i`` of ``a (N, D)`` and ``j`` of ``b (M, D)`` (L2-normalised) that are each
    other's nearest neighbour by cosine, at least ``min_cosine`` -> (i indices, j indices)."""
    a = np.asarray(a, dtype=np.float32)
    b = np.asarray(b, dtype=np.float32)
    if len(a) == 0 or len(b) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    sim = a @ b.T  # N x M
    best_j = np.argmax(sim, axis=1)
    best_i = np.argmax(sim, axis=0)
    i = np.flatnonzero(best_i[best_j] == np.arange(len(a)))
    j = best_j[i]
    keep = sim[i, j] >= min_cosine
    return i[keep].astype(np.int64), j[keep].astype(np.int64)


@dataclass(frozen=True)
class FitStatistics:
    """What a `LearnedWhitening` is learned from, as sums (so a panorama's part can be taken
    out without the rest: `minus`): the pair differences' outer products and count, the
    descriptors' sum, outer products and count (float64)."""

    diff_outer: np.ndarray  # D x D: sum of d d^T over the pairs' differences
    n_pairs: int
    window_sum: np.ndarray  # D
    window_outer: np.ndarray  # D x D: sum of x x^T
    n_windows: int

    @classmethod
    def of(cls, windows: np.ndarray, diffs: np.ndarray) -> FitStatistics:
        X = np.asarray(windows, dtype=np.float64)
        dd = np.asarray(diffs, dtype=np.float64)
        return cls(dd.T @ dd, len(dd), X.sum(axis=0), X.T @ X, len(X))

    def minus(self, other: FitStatistics) -> FitStatistics:
        return FitStatistics(self.diff_outer - other.diff_outer, self.n_pairs - other.n_pairs,
                             self.window_sum - other.window_sum,
                             self.window_outer - other.window_outer,
                             self.n_windows - other.n_windows)


#: Candidates' window norms a `LearnedWhitening` remembers (~0.6 KB each at 144 windows).
NORM_CACHE_ITEMS = 20_000


class LearnedWhitening(CentredProjection):
    """Learned discriminative whitening (Radenović et al., TPAMI 2018, "Lw"): the pair
    differences of MATCHING descriptors (two captures of one place) are whitened away, then
    the descriptors are rotated onto their principal directions in that space.

    ``apply(x) = normalize(projection @ (x - mean))`` with ``projection = V.T @ C_S'^-1/2``:
    ``C_S' = (1 - s) C_S + s (tr(C_S) / D) I`` the covariance of the pair differences shrunk
    toward a multiple of the identity by ``s`` (``shrinkage``, in [0, 1]: 1 = no learning,
    plain centring), ``V`` the top ``dim`` eigenvectors of the covariance of the descriptors
    in the ``C_S'^-1/2`` space. A direction along which matching pairs differ much (a
    nuisance: light, season) is damped; one along which they agree is kept. ``provenance``
    says what it was learned from (pairs, panoramas, date: stored with the fit).
    """

    def __init__(self, mean: np.ndarray, projection: np.ndarray,
                 provenance: dict[str, Any] | None = None):
        self.mean = np.asarray(mean, dtype=np.float64).reshape(-1)
        self.projection = np.asarray(projection, dtype=np.float64)
        if self.projection.ndim != 2 or self.projection.shape[1] != len(self.mean) \
                or self.projection.shape[0] < 1:
            raise ValueError(f"learned whitening arrays disagree: mean {self.mean.shape}, "
                             f"projection {self.projection.shape}")
        self.provenance = dict(provenance or {})
        self._matrix = self.projection.T  # D x dim
        # float32 copies for the ranking's window scores (`window_scores`).
        self._matrix32 = self._matrix.astype(np.float32)
        self._mean32 = self.mean.astype(np.float32)
        self._offset32 = (self.mean @ self._matrix).astype(np.float32)  # (dim,)
        self._norms: OrderedDict[tuple, np.ndarray] = OrderedDict()
        self._norms_lock = threading.Lock()

    @property
    def dim(self) -> int:
        return self.projection.shape[0]

    def __repr__(self) -> str:
        return f"LearnedWhitening({self.input_dim} -> {self.dim}, {self.provenance})"

    @classmethod
    def fit(cls, X: np.ndarray, pair_a: np.ndarray, pair_b: np.ndarray, shrinkage: float = 0.1,
            dim: int | None = None, provenance: dict[str, Any] | None = None
            ) -> LearnedWhitening:
        """Learn from descriptors ``X (N, D)`` (the mean and the rotation) and matching pairs
        ``pair_a[k] ~ pair_b[k]`` (``(P, D)`` each). ``dim`` None keeps every dimension."""
        X = np.asarray(X, dtype=np.float64)
        A = np.asarray(pair_a, dtype=np.float64)
        B = np.asarray(pair_b, dtype=np.float64)
        if X.ndim != 2 or X.shape[0] < 2:
            raise ValueError(f"learned whitening needs (N >= 2, D) descriptors, got {X.shape}")
        d = X.shape[1]
        if A.shape != B.shape or A.ndim != 2 or A.shape[1] != d or len(A) < 1:
            raise ValueError(f"learned whitening needs matching pairs of {d}-d descriptors, "
                             f"got {A.shape} and {B.shape}")
        if not (np.isfinite(X).all() and np.isfinite(A).all() and np.isfinite(B).all()):
            raise ValueError("learned whitening training descriptors contain NaN or inf")
        stats = FitStatistics.of(X, A - B)
        return cls.from_statistics(stats, shrinkage, dim, provenance)

    @classmethod
    def from_statistics(cls, stats: FitStatistics, shrinkage: float = 0.1,
                        dim: int | None = None, provenance: dict[str, Any] | None = None
                        ) -> LearnedWhitening:
        """The fit of `FitStatistics` (what `fit` computes from its arrays; a caller that
        leaves panoramas out subtracts theirs: `FitStatistics.minus`)."""
        if not 0.0 <= shrinkage <= 1.0:
            raise ValueError(f"shrinkage must be in [0, 1], got {shrinkage!r}")
        if dim is not None and not 1 <= dim:
            raise ValueError(f"dim must be >= 1, got {dim}")
        if stats.n_pairs < 1 or stats.n_windows < 2:
            raise ValueError(f"learned whitening needs a pair and 2 descriptors, got "
                             f"{stats.n_pairs} and {stats.n_windows}")
        d = len(stats.window_sum)
        c_s = stats.diff_outer / stats.n_pairs
        scale = max(float(np.trace(c_s)) / d, 1e-12)
        c_s = (1.0 - shrinkage) * c_s + shrinkage * scale * np.eye(d)
        val, vec = np.linalg.eigh((c_s + c_s.T) / 2)
        inv_sqrt = vec @ np.diag(1.0 / np.sqrt(np.maximum(val, 1e-12 * scale))) @ vec.T
        mean = stats.window_sum / stats.n_windows
        cov = (stats.window_outer - stats.n_windows * np.outer(mean, mean)) / (stats.n_windows - 1)
        c_d = inv_sqrt @ cov @ inv_sqrt  # the covariance of (x - mean) in the C_S'^-1/2 space
        val_d, vec_d = np.linalg.eigh((c_d + c_d.T) / 2)
        order = np.argsort(val_d)[::-1]
        out_dim = d if dim is None else min(int(dim), d)
        rot = vec_d[:, order[:out_dim]]  # D x dim
        # Deterministic signs: each direction's largest component is positive.
        signs = np.sign(rot[np.argmax(np.abs(rot), axis=0), np.arange(out_dim)])
        rot = rot * np.where(signs == 0, 1.0, signs)[None, :]
        prov = {"n_pairs": int(stats.n_pairs), "shrinkage": float(shrinkage), "dim": int(out_dim)}
        prov.update(provenance or {})
        return cls(mean, rot.T @ inv_sqrt, prov)

    def window_scores(self, query: np.ndarray, windows: np.ndarray, key: Any = None
                      ) -> np.ndarray:
        """Cosine of ``query (D,)`` with every row of ``windows (N, D)`` in the learned space,
        ``(N,)`` float32: ``apply(windows) @ apply(query)``, computed as ``(windows @ a - mean
        . a) / (|P(w - mean)| |P(q - mean)|)`` with ``a = P.T P (q - mean)``, so a query costs
        one product with the windows, as the plain cosine does. The windows' norms in the
        learned space are the only projection of the windows: with a ``key`` (e.g. the
        panorama and FOV) they are remembered (``NORM_CACHE_ITEMS``, least recently used out;
        keyed with the windows' shape and first and last rows, so other windows under the same
        key are never served another's norms)."""
        q = np.asarray(query, dtype=np.float32).reshape(-1)
        X = np.asarray(windows, dtype=np.float32)
        if X.ndim != 2 or X.shape[1] != self.input_dim or len(q) != self.input_dim:
            raise ValueError(f"learned scores need (N, {self.input_dim}) windows and a "
                             f"({self.input_dim},) query, got {X.shape} and {q.shape}")
        if len(X) == 0:
            return np.zeros(0, dtype=np.float32)
        q_proj = q @ self._matrix32 - self._offset32  # (dim,)
        q_norm = float(np.linalg.norm(q_proj))
        if q_norm == 0.0:
            return np.zeros(len(X), dtype=np.float32)
        a = self._matrix32 @ q_proj  # (D,)
        norms = self._window_norms(X, key)
        scores = (X @ a - float(self._mean32 @ a)) / (np.maximum(norms, 1e-12) * q_norm)
        return np.where(norms > 0, scores, 0.0).astype(np.float32)

    def _window_norms(self, X: np.ndarray, key: Any) -> np.ndarray:
        if key is None:
            return np.linalg.norm(X @ self._matrix32 - self._offset32, axis=1)
        full_key = (key, X.shape, X[0].tobytes(), X[-1].tobytes())
        with self._norms_lock:
            norms = self._norms.get(full_key)
            if norms is not None:
                self._norms.move_to_end(full_key)
                return norms
        norms = np.linalg.norm(X @ self._matrix32 - self._offset32, axis=1)
        with self._norms_lock:
            self._norms[full_key] = norms
            while len(self._norms) > NORM_CACHE_ITEMS:
                self._norms.popitem(last=False)
        return norms

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The arrays a file stores (provenance as JSON text)."""
        return {"mean": self.mean, "projection": self.projection,
                "provenance": np.array(json.dumps(self.provenance, sort_keys=True))}

    @classmethod
    def from_arrays(cls, arrays: Any) -> LearnedWhitening:
        """Inverse of :meth:`to_arrays`; ``ValueError`` when they are not a fit's."""
        missing = [k for k in ("mean", "projection", "provenance") if k not in arrays]
        if missing:
            raise ValueError(f"learned whitening arrays lack {missing}")
        try:
            provenance = json.loads(str(np.asarray(arrays["provenance"])))
        except json.JSONDecodeError as exc:
            raise ValueError(f"learned whitening provenance is not JSON: {exc}") from exc
        return cls(arrays["mean"], arrays["projection"], provenance)


def matching_window_pairs(a: WindowSet, b: WindowSet, min_cosine: float = 0.0
                          ) -> tuple[np.ndarray, np.ndarray]:
    """The windows of two panoramas of one place that match: per window FOV both have, the
    mutual nearest neighbours (`mutual_nearest_pairs`) -> (``(P, D)`` of ``a``, ``(P, D)`` of
    ``b``), row k of one matching row k of the other."""
    rows_a, rows_b = [], []
    for fov in np.intersect1d(np.unique(a.fov_deg), np.unique(b.fov_deg)):
        in_a = np.flatnonzero(a.fov_deg == fov)
        in_b = np.flatnonzero(b.fov_deg == fov)
        i, j = mutual_nearest_pairs(a.descriptors[in_a], b.descriptors[in_b], min_cosine)
        rows_a.append(in_a[i])
        rows_b.append(in_b[j])
    if not rows_a:
        d = a.descriptors.shape[1]
        return np.zeros((0, d), np.float32), np.zeros((0, d), np.float32)
    ia, ib = np.concatenate(rows_a), np.concatenate(rows_b)
    return a.descriptors[ia], b.descriptors[ib]
