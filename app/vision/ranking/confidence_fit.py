"""A database's own confidence: the coefficients of ``app.vision.ranking.confidence`` refit on its
outcomes, their reliability table, and the neighbour-fusion correlation from its residuals.
Plain lists of dicts in, numbers out (the self-evaluation makes the records; nothing here
reads a database).

A RECORD is one ranked result of one query whose place the database HOLDS and whose truth is
known, as ``app.eval.ranker.result_records`` writes it plus a label: ``{"features": {name:
value}, "score": float, "right": bool}`` (``features`` holds the model's ``FEATURES``;
``score`` the result's score: the first results' scores are the present class of the
presence refit). Queries whose place the database does not hold (held-out panoramas without
a neighbour) come in apart, as ``absent_best_scores``: their FIRST results' scores, which make
the database's background and the absent class of the presence refit.

``refit``: the logistic P(right | present) by MAP logistic regression with a Gaussian prior
centred on the current coefficients (``DEFAULT_MODEL``): it minimises

    sum_r NLL(record r) + 1/2 (w - w0)' (prior_records * F0) (w - w0)

where ``F0`` is the Fisher information of ONE record at the prior's coefficients, averaged
over the given records: the prior weighs as much as ``prior_records`` records like these
would, in every direction the data can move (a direction none of them informs, e.g.
``verified`` on a database without a verified result, stays at the prior). A database of a
few dozen records thus keeps the global fit; one of thousands gets its own. The presence
factor (``refit_presence``) the same way: its hinge refit on present against absent first
results (the classes weighted equally), the prior worth ``presence_prior_queries`` queries.

``reliability_table``: bins of the predicted probability with n, mean predicted and observed
rate (the table ``bench/calibrate_confidence.py`` prints, as data).

``fusion_correlation_from_answers``: ``fusion_correlation`` (rho of ``app.vision.ranking.fusion``) as
the correlation, over queries, of the residuals (score minus the answer's top-``FUSION_TOP_K``
median) of two RIGHT neighbouring panoramas of the query's place, each pair centred on its own
mean: how much of one capture's evidence the other repeats, on this database.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np

from app.common.geo import haversine_m
from app.vision.ranking.confidence import (
    DEFAULT_CALIBRATION,
    FEATURES,
    PRESENCE_FEATURES,
    Background,
    Calibration,
    ConfidenceModel,
    PresenceModel,
    presence_features,
    probability,
)

#: ``refit``'s default prior strength: the global fit weighs as much as this many records.
DEFAULT_PRIOR_RECORDS = 2000.0
#: ``refit``'s presence prior: the global presence fit weighs as much as this many queries.
DEFAULT_PRESENCE_PRIOR_QUERIES = 200.0
#: The presence factor is refit only with at least this many present and absent queries.
MIN_PRESENCE_QUERIES = 5
#: ``fusion_correlation_from_answers`` needs at least this many (query, pair) samples.
MIN_FUSION_SAMPLES = 20
#: The fusion background: the median of the top this many scores (``app.vision.ranking.fusion``).
FUSION_TOP_K = 10


def _design(records: Sequence[Mapping]) -> tuple[np.ndarray, np.ndarray]:
    """(X with an intercept column, y) of the records."""
    X = np.ones((len(records), 1 + len(FEATURES)))
    y = np.zeros(len(records))
    for i, r in enumerate(records):
        X[i, 1:] = [float(r["features"][name]) for name in FEATURES]
        y[i] = float(bool(r["right"]))
    return X, y


def _vector(model: ConfidenceModel) -> np.ndarray:
    return np.array([model.intercept, *(getattr(model, k) for k in FEATURES)], dtype=np.float64)


def map_fit(X: np.ndarray, y: np.ndarray, w0: np.ndarray, prior_records: float,
            iters: int = 100, weights: np.ndarray | None = None) -> np.ndarray:
    """MAP logistic coefficients (Newton with step halving) under the prior of the module
    docstring; ``X`` with its intercept column, ``w0`` the prior's coefficients, rows weighted
    by ``weights`` (default 1; the prior then weighs ``prior_records`` of their mean weight)."""
    c = np.ones(len(y)) if weights is None else np.asarray(weights, dtype=np.float64)
    p0 = 1.0 / (1.0 + np.exp(-np.clip(X @ w0, -50, 50)))
    fisher = (X * (c * p0 * (1 - p0))[:, None]).T @ X / max(float(c.sum()), 1e-12)
    precision = prior_records * fisher + 1e-6 * np.eye(len(w0))

    def objective(w: np.ndarray) -> float:
        d = w - w0
        z = np.clip(X @ w, -50, 50)
        return float(np.sum(c * (np.logaddexp(0.0, z) - y * z))) + 0.5 * float(d @ precision @ d)

    w, f = w0.copy(), objective(w0)
    for _ in range(iters):
        p = 1.0 / (1.0 + np.exp(-np.clip(X @ w, -50, 50)))
        grad = X.T @ (c * (p - y)) + precision @ (w - w0)
        hess = (X * (c * p * (1 - p))[:, None]).T @ X + precision
        step = np.linalg.solve(hess, grad)
        t = 1.0
        while t > 1e-4:
            f_new = objective(w - t * step)
            if f_new <= f:
                break
            t /= 2
        else:
            break
        w, f = w - t * step, f_new
        if np.abs(t * step).max() < 1e-9:
            break
    return w


def refit_presence(present_best: np.ndarray, absent_best: np.ndarray, background: Background,
                   prior: PresenceModel, prior_queries: float) -> PresenceModel:
    """The presence factor's hinge refit on the database's best scores (present: label 1,
    absent: 0, the classes weighted equally as in ``bench/calibrate_confidence.py``) toward
    ``prior`` (worth ``prior_queries`` queries)."""
    z = background.standing(np.r_[present_best, absent_best])
    f = presence_features(z)
    X = np.column_stack([np.ones(len(z))] + [f[k] for k in PRESENCE_FEATURES])
    y = np.r_[np.ones(len(present_best)), np.zeros(len(absent_best))]
    weights = np.where(y == 1, len(y) / (2 * len(present_best)), len(y) / (2 * len(absent_best)))
    w0 = np.array([prior.intercept, *(getattr(prior, k) for k in PRESENCE_FEATURES)])
    w = map_fit(X, y, w0, prior_queries, weights=weights)
    return PresenceModel(*(round(float(v), 4) for v in w))


def refit(
    records: Sequence[Mapping],
    absent_best_scores: Sequence[float] = (),
    prior: Calibration = DEFAULT_CALIBRATION,
    prior_records: float = DEFAULT_PRIOR_RECORDS,
    source: str = "refit on the database's outcomes",
    presence_prior_queries: float = DEFAULT_PRESENCE_PRIOR_QUERIES,
) -> Calibration:
    """The database's own calibration: its background from ``absent_best_scores`` (shrunk
    toward the prior's, ``Background.from_scores``; none: the prior's); the coefficients
    refit on ``records`` (of queries whose place the database holds) toward ``prior.model``
    (module docstring); and, with at least ``MIN_PRESENCE_QUERIES`` first results and absent
    scores, the presence factor refit on the first results' scores against the absent ones
    (``refit_presence``). No records: the prior's coefficients with the new background."""
    if prior_records < 0 or presence_prior_queries < 0:
        raise ValueError(f"prior_records and presence_prior_queries must be >= 0, got "
                         f"{prior_records}, {presence_prior_queries}")
    background = prior.background
    if len(absent_best_scores):
        background = Background.from_scores(
            absent_best_scores, f"{len(absent_best_scores)} absent-place queries of the database",
            prior=prior.background)
    if not records:
        return replace(prior, background=background, source=source)
    X, y = _design(records)
    w = map_fit(X, y, _vector(prior.model), prior_records)
    model = ConfidenceModel(*(round(float(v), 4) for v in w))
    presence = prior.presence
    present_best = np.array([float(r["score"]) for r in records
                             if "score" in r and float(r["features"]["top1"]) == 1.0])
    absent_best = np.asarray(absent_best_scores, dtype=np.float64)
    if min(len(present_best), len(absent_best)) >= MIN_PRESENCE_QUERIES:
        presence = refit_presence(present_best, absent_best, background, prior.presence,
                                  presence_prior_queries)
    return replace(prior, model=model, background=background, presence=presence,
                   source=f"{source} ({len(records)} records, {int(y.sum())} right, prior "
                   f"worth {prior_records:g})")


def predict(records: Sequence[Mapping], calibration: Calibration = DEFAULT_CALIBRATION) -> np.ndarray:
    """P(right | present) of each record under ``calibration``: the logistic factor, what
    ``refit`` fits on records of held places (the reported confidence multiplies it by the
    answer's ``Calibration.p_present``, and takes the running minimum down the answer)."""
    if not records:
        return np.zeros(0)
    X, _ = _design(records)
    return probability({k: X[:, i] for i, k in enumerate(FEATURES, start=1)}, calibration.model)


@dataclass(frozen=True)
class ReliabilityBin:
    """One bin of the predicted probability, ``[lo, hi)`` (the last one closed)."""

    lo: float
    hi: float
    n: int
    mean_predicted: float
    observed: float


def reliability_table(predicted: Sequence[float], right: Sequence[bool],
                      n_bins: int = 10) -> list[ReliabilityBin]:
    """Predicted probabilities against observed rates, in ``n_bins`` equal bins of [0, 1];
    empty bins are left out."""
    if n_bins < 1:
        raise ValueError(f"n_bins must be >= 1, got {n_bins}")
    p = np.asarray(predicted, dtype=np.float64)
    y = np.asarray(right, dtype=np.float64)
    if p.shape != y.shape:
        raise ValueError(f"predicted and right differ in length: {p.shape} vs {y.shape}")
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    index = np.clip(np.searchsorted(edges, p, side="right") - 1, 0, n_bins - 1)
    table = []
    for b in range(n_bins):
        m = index == b
        if m.any():
            table.append(ReliabilityBin(float(edges[b]), float(edges[b + 1]), int(m.sum()),
                                        float(p[m].mean()), float(y[m].mean())))
    return table


def fusion_correlation_from_answers(
    answers: Sequence[Sequence[Mapping]],
    positions: Mapping[int, tuple[float, float]],
    min_m: float = 3.0,
    max_m: float = 40.0,
) -> float | None:
    """rho from the database's residuals (module docstring), in [0, 1]; None when fewer than
    ``MIN_FUSION_SAMPLES`` (query, pair) samples of right neighbours exist (keep the default).

    ``answers``: per query its ranked result records, best first, each with ``panorama``,
    ``score`` and ``right``; ``positions``: panorama -> (lat, lon). Neighbours: two right
    results ``min_m < d <= max_m`` apart."""
    by_pair: dict[tuple[int, int], list[tuple[float, float]]] = {}
    for results in answers:
        if len(results) < 2:
            continue
        scores = np.array([float(r["score"]) for r in results])
        background = float(np.median(np.sort(scores)[::-1][:FUSION_TOP_K]))
        right = [(int(r["panorama"]), float(r["score"]) - background)
                 for r in results if r["right"] and int(r["panorama"]) in positions]
        for a in range(len(right)):
            for b in range(a + 1, len(right)):
                (pa, ea), (pb, eb) = sorted([right[a], right[b]])
                d_m = float(haversine_m(*positions[pa], *positions[pb]))
                if min_m < d_m <= max_m:
                    by_pair.setdefault((pa, pb), []).append((ea, eb))
    xs, ys = [], []
    for samples in by_pair.values():
        if len(samples) < 2:
            continue
        s = np.asarray(samples)
        s = s - s.mean(axis=0)  # each pair against its own mean: the correlation over queries
        xs += [*s[:, 0], *s[:, 1]]  # both orders: the correlation is symmetric in the pair
        ys += [*s[:, 1], *s[:, 0]]
    if len(xs) < 2 * MIN_FUSION_SAMPLES:
        return None
    x, y = np.asarray(xs), np.asarray(ys)
    denominator = float(np.sqrt((x @ x) * (y @ y)))
    if denominator == 0:
        return None
    return float(np.clip((x @ y) / denominator, 0.0, 1.0))
