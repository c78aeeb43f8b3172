"""``confidence``: the calibrated probability that a ranked result is the right place.

A logistic over features every result of an answer has, whatever stages ran (``features``):

- ``margin``: its score minus the median score of the best ``TOP_K - 1`` OTHER results of
  the answer (for a result in the top ``TOP_K``: the others of the top ``TOP_K``): a result
  that stands out of the query's own background is likelier right; the median, not the
  runner-up, since the runner-up is often another capture of the same place. (Always
  ``TOP_K - 1`` others, so the margin falls with the rank, past the top ``TOP_K`` too.) It gets one slope for the first result (``margin_top1``) and one for the others
  (``margin_other``): being first is itself evidence (``top1``), and the first result's
  margin is measured against a background it is not part of;
- ``lead``: its score minus the best OTHER result's: for the first result the top-1/top-2
  margin, for the others how far below the first they are;
- ``verified``: 1 when geometric verification found it decisive, else 0;
- ``fusion``: the gain the neighbour-fusion stage gave it (0 without one).

    P(right) = 1 / (1 + exp(-(intercept + sum_k coefficient_k * feature_k)))

The coefficients below were fitted by ``bench/calibrate_confidence.py`` (which prints the
reliability table; ``bench/calibrate.sh`` builds the data and runs it) on the per-result
features of the evaluation (``results.json`` of ``panoloc eval run``, default pipeline) of
eight datasets: the cross-capture benchmark without the distractors that copy series members
and the same-capture sanity set, each at 640 and 250 px, each as the benchmark (seed 0: 108
and 98 queries) and as a larger CALIBRATION set of other queries of the same protocol (seed 1:
432 and 294 queries) — 1,864 queries, their top 10 results each; ranking of 2026-12-23.
"Right" is the dataset's correct radius (the same series for cross-capture, the same panorama
for the sanity sets). The README (*Is `confidence` calibrated?*) has the reliability tables.
Refit after a change of backbone, scoring or stages.

An answer's confidences never rise down its list (``confidences`` takes the running minimum):
a result ranked below another is not reported as likelier right than it. (The logistic alone
can rank them the other way: the first result's margin has its own, smaller slope, fitted
on first results, and two results far above the background are often two captures of the
right place.)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np

#: The margin is taken against the best this many results but the result itself.
TOP_K = 10

#: The model's features, in ``ConfidenceModel``'s order (after the intercept).
FEATURES = ("top1", "margin_top1", "margin_other", "lead", "verified", "fusion")


@dataclass(frozen=True)
class ConfidenceModel:
    """Logistic coefficients (see the module docstring), one per name of ``FEATURES``."""

    intercept: float
    top1: float
    margin_top1: float
    margin_other: float
    lead: float
    verified: float
    fusion: float

    def logit(self, feats: dict[str, np.ndarray]) -> np.ndarray:
        z = np.full(len(feats[FEATURES[0]]), self.intercept, dtype=np.float64)
        for name in FEATURES:
            z += getattr(self, name) * np.asarray(feats[name], dtype=np.float64)
        return z


assert tuple(f.name for f in fields(ConfidenceModel))[1:] == FEATURES

#: Fitted by ``bench/calibrate_confidence.py`` (see there for the data and the table).
DEFAULT_MODEL = ConfidenceModel(
    intercept=-2.538, top1=0.888, margin_top1=27.988, margin_other=29.063, lead=8.251, verified=0.0, fusion=67.123,
)


def features(
    scores: Sequence[float], verified: Sequence[bool], fusion: Sequence[float], top_k: int = TOP_K
) -> dict[str, np.ndarray]:
    """The model's features of every result of one answer (all in answer order, best first).
    With one result alone, margin and lead are 0."""
    s = np.asarray(scores, dtype=np.float64)
    n = len(s)
    margin, lead = np.zeros(n), np.zeros(n)
    m = min(n, top_k)
    if m >= 2:
        # Row i: the best top_k - 1 results but i (for i < m: the top m without i).
        others = np.array([[j for j in range(m) if j != i][: m - 1] for i in range(m)])
        others = np.vstack([others, np.tile(np.arange(m - 1), (n - m, 1))])
        margin = s - np.median(s[others], axis=1)
        best, second = np.argmax(s), np.sort(s)[-2]
        lead = s - np.where(np.arange(n) == best, second, s[best])
    top1 = (np.arange(n) == 0).astype(np.float64)
    return {
        "top1": top1,
        "margin_top1": margin * top1,
        "margin_other": margin * (1.0 - top1),
        "lead": lead,
        "verified": np.asarray(verified, dtype=np.float64).reshape(n),
        "fusion": np.asarray(fusion, dtype=np.float64).reshape(n),
    }


def probability(feats: dict[str, np.ndarray], model: ConfidenceModel = DEFAULT_MODEL) -> np.ndarray:
    """P(right place) from the features (``features``' dict, or arrays of the same names)."""
    return 1.0 / (1.0 + np.exp(-np.clip(model.logit(feats), -50.0, 50.0)))


def confidences(
    scores: Sequence[float],
    verified: Sequence[bool],
    fusion: Sequence[float],
    model: ConfidenceModel = DEFAULT_MODEL,
) -> np.ndarray:
    """P(right place) of every result of one answer (all three in answer order), never rising
    down the answer."""
    if len(scores) == 0:
        return np.zeros(0)
    return np.minimum.accumulate(probability(features(scores, verified, fusion), model))
