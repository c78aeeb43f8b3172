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

**Is the place in the database at all?** The features above are relative (one answer
against itself): every answer has a first result that stands out of its own list, so they
cannot tell a photo of a place the database does not hold (noise, a black frame, another
city) from one it does. The confidence is therefore a product of two calibrated factors:

    confidence = P(present | s1) x P(right | present, features)

the second the logistic above (fitted on queries whose place the database holds), the first
the probability that the database holds the query's place at all given the answer's BEST
score ``s1`` (the same for every result of the answer). It comes from two score distributions:
the database's BACKGROUND (``Background``: the best score of queries whose place it does NOT
hold; median and spread) and the best scores of queries whose place it holds. With ``z`` the
best score's standing against the background, ``(s1 - median) / spread`` (clipped to
``+-STANDING_CAP``), the log-likelihood ratio of the two is a hinge (``PresenceModel``):

    log LR(z) = intercept + standing * z + below_background * min(z, 0)

(a score far BELOW the background, noise or a blank frame, is never a present place, while
above it the score tells the two apart little: an absent place's best match often scores as
high as a present one's), fitted on the two sets with equal weight, and

    P(present | s1) = 1 / (1 + exp(-(log LR(z) + logit(prior_present))))

with ``prior_present`` the share of queries whose place the database holds (a setting:
``PANOLOC_CONFIDENCE_PRIOR_PRESENT``). ``Background.above`` says whether ``s1`` stands above
the background (beyond its ``ABOVE_BACKGROUND_Z`` one-sided Gaussian quantile): the answer's
``best_match_above_background``.

Where the background comes from: a built-in prior (``DEFAULT_BACKGROUND``, ``DEFAULT_PRESENCE``:
measured by ``bench/calibrate.sh`` on the shared sets' absent-place variant of the
cross-capture protocol, every member of the query's series left out, ``panoloc eval
make-cross-capture --leave-out series``, and images of no place, ``bench/blank_queries.py``),
or a database's own (``app.vision.ranking.confidence_fit.refit``: the best scores of its held-out
panoramas without a neighbour, shrunk toward the prior, and the coefficients refit toward
these). ``Calibration`` bundles what the ranking uses (``RankOptions.calibration``).

An answer's confidences never rise down its list (``confidences`` takes the running minimum):
a result ranked below another is not reported as likelier right than it. (The logistic alone
can rank them the other way: the first result's margin has its own, smaller slope, fitted
on first results, and two results far above the background are often two captures of the
right place.)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields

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

#: The best score's standing is clipped to +-this many background spreads (a verified score,
#: in (1, 2), stands far above any cosine background).
STANDING_CAP = 6.0
#: A best score is above the background beyond this many spreads: the one-sided 95 % quantile
#: of a Gaussian background (an absent place's best match passes it one time in 20).
ABOVE_BACKGROUND_Z = 1.645
#: A database's own background is shrunk toward the prior as if the prior were this many
#: absent-place queries (``Background.from_scores``).
BACKGROUND_PRIOR_QUERIES = 20


@dataclass(frozen=True)
class Background:
    """The distribution of the BEST score of queries whose place the database does not hold:
    its ``median`` and ``spread`` (1.4826 x MAD: a Gaussian's sigma), from ``n`` queries."""

    median: float
    spread: float
    n: int
    source: str

    def __post_init__(self) -> None:
        if not (np.isfinite(self.median) and np.isfinite(self.spread) and self.spread > 0):
            raise ValueError(f"a background needs a finite median and a spread > 0, got "
                             f"{self.median}, {self.spread}")

    def standing(self, scores: Sequence[float] | np.ndarray) -> np.ndarray:
        """Scores in background spreads above its median, clipped to +-``STANDING_CAP``."""
        z = (np.asarray(scores, dtype=np.float64) - self.median) / self.spread
        return np.clip(z, -STANDING_CAP, STANDING_CAP)

    def above(self, best_score: float) -> bool:
        """Whether a best score stands above the background (``ABOVE_BACKGROUND_Z``)."""
        return bool(self.standing([best_score])[0] > ABOVE_BACKGROUND_Z)

    @classmethod
    def from_scores(cls, best_scores: Sequence[float], source: str,
                    prior: Background | None = None,
                    prior_queries: int = BACKGROUND_PRIOR_QUERIES) -> Background:
        """The background of these absent-place best scores; with ``prior``, their median and
        spread shrunk toward the prior's as if it were ``prior_queries`` more queries (weight
        n / (n + prior_queries)); without one, at least 2 scores are needed."""
        s = np.asarray(best_scores, dtype=np.float64)
        s = s[np.isfinite(s)]
        if prior is None and len(s) < 2:
            raise ValueError(f"a background needs at least 2 scores without a prior, got {len(s)}")
        if len(s) == 0:
            return prior
        median = float(np.median(s))
        spread = 1.4826 * float(np.median(np.abs(s - median))) if len(s) >= 2 else 0.0
        if prior is None:
            return cls(median, spread, len(s), source)
        w = len(s) / (len(s) + prior_queries)
        spread = w * spread + (1 - w) * prior.spread if spread > 0 else prior.spread
        return cls((1 - w) * prior.median + w * median, spread, len(s), source)


#: ``PresenceModel``'s features of a best score's standing ``z``, in its order.
PRESENCE_FEATURES = ("standing", "below_background")


def presence_features(z: np.ndarray) -> dict[str, np.ndarray]:
    """``z`` (standings) -> ``PRESENCE_FEATURES``: ``z`` and ``min(z, 0)``."""
    z = np.asarray(z, dtype=np.float64)
    return {"standing": z, "below_background": np.minimum(z, 0.0)}


@dataclass(frozen=True)
class PresenceModel:
    """log LR(present : absent) of a best score's standing (the module docstring's hinge)."""

    intercept: float
    standing: float
    below_background: float

    def log_lr(self, z: np.ndarray) -> np.ndarray:
        f = presence_features(z)
        return self.intercept + sum(getattr(self, k) * f[k] for k in PRESENCE_FEATURES)

    def probability(self, z: np.ndarray, prior_present: float) -> np.ndarray:
        """P(present | standing ``z``) for a share ``prior_present`` of present places."""
        if not 0.0 < prior_present < 1.0:
            raise ValueError(f"prior_present must be in (0, 1), got {prior_present}")
        logit = self.log_lr(z) + np.log(prior_present / (1.0 - prior_present))
        return 1.0 / (1.0 + np.exp(-np.clip(logit, -50.0, 50.0)))


assert tuple(f.name for f in fields(PresenceModel))[1:] == PRESENCE_FEATURES

#: Fitted by ``bench/calibrate_confidence.py`` (see there for the data and the table).
DEFAULT_MODEL = ConfidenceModel(
    intercept=-2.538, top1=0.888, margin_top1=27.988, margin_other=29.063, lead=8.251, verified=0.0, fusion=67.123,
)


#: Measured by ``bench/calibrate_confidence.py --absent ... --blank ...`` (``bench/calibrate.sh``).
DEFAULT_BACKGROUND = Background(median=0.6108, spread=0.0977, n=228,
    source='the best scores of 228 absent-place queries (cc0-absent-640, cc0-absent-250), bench/calibrate.sh')
DEFAULT_PRESENCE = PresenceModel(intercept=-0.457, standing=0.702, below_background=0.391)
#: The default share of queries whose place the database holds (``PANOLOC_CONFIDENCE_PRIOR_PRESENT``).
DEFAULT_PRIOR_PRESENT = 0.5


@dataclass(frozen=True)
class Calibration:
    """What the ranking's confidence uses: the coefficients, the background and presence model
    they go with, the prior share of present places, and where they come from."""

    model: ConfidenceModel = DEFAULT_MODEL
    background: Background = DEFAULT_BACKGROUND
    presence: PresenceModel = DEFAULT_PRESENCE
    prior_present: float = DEFAULT_PRIOR_PRESENT
    source: str = "built in (bench/calibrate.sh on the shared sets)"

    def __post_init__(self) -> None:
        if not 0.0 < self.prior_present < 1.0:
            raise ValueError(f"prior_present must be in (0, 1), got {self.prior_present}")

    def p_present(self, best_score: float) -> float:
        """P(the database holds the query's place | its answer's best score)."""
        z = self.background.standing([best_score])
        return float(self.presence.probability(z, self.prior_present)[0])


DEFAULT_CALIBRATION = Calibration()


def calibration_to_dict(calibration: Calibration) -> dict:
    """A `Calibration` as plain JSON values (a database's own, stored with its state)."""
    return asdict(calibration)


def calibration_from_dict(data: dict) -> Calibration:
    """Inverse of `calibration_to_dict`; ``ValueError`` when it is not one."""
    try:
        return Calibration(model=ConfidenceModel(**data["model"]),
                           background=Background(**data["background"]),
                           presence=PresenceModel(**data["presence"]),
                           prior_present=float(data["prior_present"]), source=str(data["source"]))
    except (KeyError, TypeError) as exc:
        raise ValueError(f"not a confidence calibration: {exc}") from exc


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
    model: ConfidenceModel | None = None,
    calibration: Calibration = DEFAULT_CALIBRATION,
) -> np.ndarray:
    """P(right place) of every result of one answer (all three in answer order), never rising
    down the answer: P(present | best score) x P(right | present) (``model``, if given, in the
    place of ``calibration.model``)."""
    if len(scores) == 0:
        return np.zeros(0)
    p_right = probability(features(scores, verified, fusion), model or calibration.model)
    return np.minimum.accumulate(calibration.p_present(float(np.max(scores))) * p_right)
