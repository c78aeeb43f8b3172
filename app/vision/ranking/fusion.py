"""Evidence from neighbouring panoramas (the ranking's fusion stage, `app.vision.ranking.localize`),
on plain arrays: a tie-breaker.

A place seen by two captures that both match is likelier than one match alone; but a
database also holds clusters of similar panoramas (rooms of one studio, one street's
facades) whose members all match a wrong query together (the naive ``score + lambda x
best neighbour's score`` lowered the twin-free cross-capture R@1 at 640 px from 62.0 to
48.1 with lambda = 0.1 and to 39.8 with lambda = 1). The rule:

- each candidate's evidence is its CNN score above the query's background, ``e = s - m``,
  ``m`` the median of the top ``FUSION_TOP_K`` CNN scores (nearly all wrong places);
- two captures of one place are two measurements whose scores are correlated ``rho``
  (``fusion_correlation``). For Gaussian scores with equal variances the log-likelihood
  ratio of the place is then ``(e_i + e_j) / (1 + rho)`` in units of one capture's:
  ``rho = 0`` (independent captures) adds the neighbour's evidence in full (lambda = 1),
  ``rho = 1`` (copies) adds nothing. The gain is the part above the candidate's own
  evidence: ``max(0, e_j - rho e_i) / (1 + rho)`` (fusion never lowers a score), for the
  BEST neighbour ``j`` only (ten captures of a spot are not ten times the evidence);
- rho is MEASURED, not tuned: the correlation over queries of the residuals ``e`` of
  candidate pairs 3-40 m apart, on the cross-capture benchmark (top 40 of each query):
  0.97-0.98 for pairs of wrong panoramas, 0.91-0.94 for pairs of right ones, at 640 and
  250 px; the default is 0.9. With rho = 0 (lambda = 1) this benchmark lost one query
  at each size (a studio cluster passing a lone right studio), with rho >= 0.25 none;
- only candidates within ``sigma`` (``1.4826 MAD`` of the same top scores, this query's
  score noise) of the best unverified CNN score gain: fusion re-orders inside a tie only
  and never lifts a candidate that the CNN clearly ranked lower;
- neighbours are other candidates ``fusion_min_m < d <= fusion_radius_m`` away: none
  within the service's position merge radius (those are merged into one position, the
  same viewpoint twice), the radius from the database's spacing
  (``fusion_radius_from_positions``);
- decisively verified candidates are not fused (their score is on the verified scale);
  a verified neighbour gives evidence with its CNN score; a fused score is capped at 1.

Candidates without a position neither gain nor give evidence.
"""

from __future__ import annotations

import numpy as np

from app.common.geo import haversine_m, median_nearest_neighbour_m
from app.vision.ranking.candidates import RankOptions

#: Fusion compares with the query's top this many candidates (by CNN score): their median is
#: the background score, their spread the score noise. Confidence uses the same number.
FUSION_TOP_K = 10
#: The neighbour radius: twice the database's median nearest-neighbour spacing (the next
#: capture on either side of a place), within these bounds (metres; the range over which the
#: issue's held-out street measurement found the gain).
FUSION_RADIUS_MIN_M = 15.0
FUSION_RADIUS_MAX_M = 40.0


def neighbour_radius_m(median_spacing_m: float | None) -> float:
    """Fusion radius for a database whose panoramas lie a median ``median_spacing_m`` from
    their nearest other panorama (None: fewer than two; then the maximum)."""
    if median_spacing_m is None or not np.isfinite(median_spacing_m):
        return FUSION_RADIUS_MAX_M
    return float(np.clip(2.0 * median_spacing_m, FUSION_RADIUS_MIN_M, FUSION_RADIUS_MAX_M))


def fusion_radius_from_positions(lat_deg, lon_deg) -> float:
    """The fusion radius (metres) of a database whose panoramas stand at ``lat_deg`` /
    ``lon_deg`` (WGS84 degrees, one entry per panorama): `neighbour_radius_m` of their median
    nearest-neighbour spacing. The one rule of the service (`app.services.spacing`, cached
    per database), `panoloc eval` (`app.eval.ranker`) and bench/."""
    # Distances above half the maximum radius all give the maximum: capped there (exact).
    return neighbour_radius_m(median_nearest_neighbour_m(lat_deg, lon_deg,
                                                         cap_m=FUSION_RADIUS_MAX_M / 2))


def fusion_gains(
    cnn_scores: np.ndarray, verified: np.ndarray, lat: np.ndarray, lon: np.ndarray, options: RankOptions
) -> np.ndarray:
    """The fusion stage's rule on arrays (one entry per candidate; ``lat``/``lon`` NaN where
    unknown): the gain of each tied candidate (0 when it has no neighbour), NaN for the
    others (not tied, verified or without a position)."""
    cnn = np.asarray(cnn_scores, dtype=float)
    verified = np.asarray(verified, dtype=bool)
    gains = np.full(len(cnn), np.nan)
    if len(cnn) < 2 or verified.all():
        return gains
    top = np.sort(cnn)[::-1][:FUSION_TOP_K]
    background = float(np.median(top))
    sigma = 1.4826 * float(np.median(np.abs(top - background)))
    located = np.isfinite(lat) & np.isfinite(lon)
    tied = located & ~verified & (cnn.max(initial=-np.inf, where=~verified) - cnn <= sigma)
    evidence = np.flatnonzero(located & (cnn > background))
    for i in np.flatnonzero(tied):
        d_m = haversine_m(lat[i], lon[i], lat[evidence], lon[evidence])
        near = (d_m > options.fusion_min_m) & (d_m <= options.fusion_radius_m) & (evidence != i)
        e_own = cnn[i] - background
        e_best = float(cnn[evidence[near]].max()) - background if near.any() else 0.0
        rho = options.fusion_correlation
        gains[i] = max(0.0, e_best - rho * e_own) / (1.0 + rho) if near.any() else 0.0
    return gains
