"""The ranking pipeline shared by the API and the evaluation tool: candidates in, ranked
positions with headings out. Neither caller re-implements any of it.

Stages (each a small function, switched by ``RankOptions``; a, b, d and e are here, b2 in
`app.vision.ranking.geometric_stage`, c and f in `app.vision.ranking.rendered_stages`; the data they share,
`Candidate`, `RankOptions`, `RankedCandidate`, in `app.vision.ranking.candidates`):

a. ``score_windows``: every candidate's score is its best window's cosine with the query
   (``heading.window_scores`` + ``heading.estimate_heading``: parabola-refined yaw, heading
   margin). Candidates are sorted by it. With a learned whitening of the database
   (``learned_whitening``, switched on by the self-evaluation's evidence) every window score
   is ``(1 - w) * cosine + w * cosine in the learned space``, ``w = learned_weight``. With ``match_query_fov`` and a known query FOV
   (``QueryFeatures.fov_known``; the rule is ``RankOptions.scoring_fov_deg``), only the windows
   of the nearest FOV are scored: the scale is known, and wider windows otherwise win by
   pooling more generic content (measured on 6 real panoramas, Lite0: known-FOV 9/9 right
   scale, median heading error 6.4° against 6/9 and 13.7° with every FOV competing).
   Multi-FOV windows are for queries of unknown FOV.
b. ``spatial_stage`` (``spatial_rescoring``): for EVERY candidate with a stored band, score =
   mean(window score, ``rerank.spatial_rescore`` score, row offsets up to
   ``spatial_row_offset_cells``); the yaw becomes the spatial one. Every candidate, so that
   all scores of an answer are on one scale (0.46 ms per candidate, 1 thread).
b2. ``geometric_verify_stage`` (``geometric_verification``; needs ``QueryFeatures.local`` and
   the candidates' ``local_features``): the top ``verify_k`` candidates' local features are
   matched with the query's inside their current heading window and a robust model is
   fitted (``geometry.verify_candidates``); ``geometry.gate`` decides which are DECISIVELY
   verified (inliers above an absolute floor and far above the other candidates' chance
   level). Decisive candidates move first (most inliers first) with ``score = 1 + inliers /
   (inliers + 50)`` (in (1, 2): above every unverified score, which is a cosine) and the
   verified yaw; the others keep their order, score and yaw. Nothing decisive: nothing
   changes. Stages written per verified candidate: ``inliers``, ``verified`` (1.0 decisive,
   else 0.0) and, when the model gave a heading, ``verified_yaw_deg``. The later rendering
   stages leave decisive candidates alone (their score and heading are the geometry's).
c. ``blend_stage`` (``rerank_blend > 0``): for the top ``rerank_k`` candidates with an image,
   render the view at their current yaw and FOV (at the query's pixel size), describe it like
   a query, score = ``(1 - b) * score + b * rendered``.
d. ``fusion_stage`` (``neighbour_fusion``): evidence from neighbouring panoramas, as a
   tie-breaker: a candidate near-tied with the best unverified one gains what its best
   neighbour (another candidate ``(fusion_min_m, fusion_radius_m]`` away) adds to the
   evidence for its place, counted as a measurement correlated ``fusion_correlation`` with
   its own (see ``fusion_stage``).
e. The final order: every candidate by ``score``, highest first (the score rule below).
f. ``heading_verify_stage`` (``heading_verify``): for the top ``heading_verify_results``
   results, choose the heading among up to ``heading_verify_candidates`` distinct window headings
   (``heading.candidate_yaws``, at least ``min_sep_deg`` apart) by rendered views, then refine
   it by rendering at ± half the window spacing around the winner, walking by half-strides
   while a side scores higher (``refine_max_steps``), and taking the vertex of the parabola
   through the last three rendered scores. The score is not changed by this stage; the
   heading is.

The score (one scale in every answer, non-increasing down it):
- unverified: ``0.5 * (window cosine + spatial cosine)`` in [-1, 1] (the window cosine alone
  with spatial re-scoring off; ``(1 - b) * that + b * rendered cosine`` for the top
  ``rerank_k`` with blending on), plus its fusion gain, capped at 1;
- decisively verified by geometry (``app.vision.local.geometry``'s gate): ``1 + inliers / (inliers
  + 50)`` in (1, 2): above every unverified one, most inliers first.
The final sort is over all candidates, so with blending on a candidate below the blended
block can pass a blended one whose rendered view scored low.

Every result also gets ``confidence``, the calibrated probability that it is the right place
(``app.vision.ranking.confidence``), and keeps its ``heading_margin``.

The window stage compares ``query.window_descriptor`` with the candidates' windows: the
caller hands both in the same space (raw, or both whitened by the index's transform). Rendered
views are compared with the RAW ``query.descriptor`` (they are raw pooled descriptors too).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from app.vision import heading
from app.vision.learned_whitening import LearnedWhitening
from app.vision.pooling import Pooling
from app.vision.query import QueryFeatures
from app.vision.ranking import confidence, rerank
from app.vision.ranking.candidates import Candidate, RankedCandidate, RankOptions, WorkingCandidate
from app.vision.ranking.fusion import fusion_gains
from app.vision.ranking.geometric_stage import geometric_verify_stage
from app.vision.ranking.rendered_stages import Renderer, blend_stage, heading_verify_stage
from app.vision.windows import WindowSet, nearest_fov

if TYPE_CHECKING:  # a type only: the backbones load torch
    from app.vision.backbones.base import Backbone

logger = logging.getLogger(__name__)


# --- stages a, b, d, e (b2: `geometric_stage`; c, f: `rendered_stages`) ---------------------


def nearest_fov_windows(windows: WindowSet, fov_deg: float) -> WindowSet:
    """The windows whose FOV is the one nearest to ``fov_deg``."""
    if len(windows) == 0:
        return windows
    return windows.subset(windows.fov_deg == nearest_fov(windows.fov_deg, fov_deg))


def score_windows(
    query_descriptor: np.ndarray,
    candidates: Sequence[Candidate],
    min_sep_deg: float = heading.DEFAULT_MIN_SEP_DEG,
    fov_deg: float | None = None,
    learned: LearnedWhitening | None = None,
    learned_weight: float = 0.0,
) -> list[WorkingCandidate]:
    """Stage a: best-window score, yaw and heading margin of every candidate, best first.

    With ``fov_deg`` only each candidate's windows of the FOV nearest to it are scored. With a
    ``learned`` whitening and ``learned_weight`` w > 0, each window's score is ``(1 - w) *
    cosine + w * learned cosine`` (both of the query and window in ``learned``'s input space,
    that of ``query_descriptor``); its best window and heading follow that score.
    """
    use_learned = learned is not None and learned_weight > 0
    work = []
    for cand in candidates:
        if fov_deg is not None:
            cand = replace(cand, windows=nearest_fov_windows(cand.windows, fov_deg))
        if len(cand.windows) == 0:
            logger.warning("candidate %r has no windows; skipped", cand.key)
            continue
        scores = heading.window_scores(query_descriptor, cand.windows)
        if use_learned:
            learned_scores = learned.window_scores(query_descriptor, cand.windows.descriptors,
                                                   key=(cand.key, fov_deg))
            scores = ((1.0 - learned_weight) * scores + learned_weight * learned_scores
                      ).astype(np.float32)
        est = heading.estimate_heading(scores, cand.windows, min_sep_deg)
        work.append(
            WorkingCandidate(
                candidate=cand,
                scores=scores,
                estimate=est,
                score=est.score,
                yaw_deg=est.yaw_deg,
                fov_deg=est.fov_deg,
                heading_margin=est.margin,
                stages={"window": est.score},
                cnn_score=est.score,
            )
        )
    work.sort(key=lambda w: -w.score)
    return work


def spatial_stage(
    work: list[WorkingCandidate], query: QueryFeatures, options: RankOptions
) -> list[WorkingCandidate]:
    """Stage b: score = mean of window and spatial-correlation scores, for EVERY candidate
    (so that all scores of an answer are on one scale), then all are re-sorted."""
    for w in work:
        c = w.candidate
        if c.band is None:
            continue
        match = rerank.spatial_rescore(query.fmap, c.band, c.band_top_cell, c.map_height_cells,
                                       options.spatial_row_offset_cells)
        w.stages["spatial"] = match.score
        w.stages["spatial_yaw_deg"] = match.yaw_deg
        w.stages["spatial_row_offset_cells"] = float(match.row_offset_cells)
        w.score = w.cnn_score = 0.5 * (w.score + match.score)
        w.yaw_deg = match.yaw_deg
    return sorted(work, key=lambda w: -w.score)


def fusion_stage(work: list[WorkingCandidate], options: RankOptions) -> list[WorkingCandidate]:
    """Stage d: evidence from neighbouring panoramas, as a tie-breaker (the rule and why:
    `app.vision.ranking.fusion`). Candidates without ``lat``/``lon`` neither gain nor give evidence.
    Writes ``stages["fusion"]`` (the gain, 0 for a tied candidate without neighbours)."""
    lat = np.array([np.nan if w.candidate.lat is None else w.candidate.lat for w in work], dtype=float)
    lon = np.array([np.nan if w.candidate.lon is None else w.candidate.lon for w in work], dtype=float)
    gains = fusion_gains(np.array([w.cnn_score for w in work]), np.array([w.verified for w in work]),
                         lat, lon, options)
    for w, gain in zip(work, gains):
        if np.isfinite(gain):
            w.stages["fusion"] = float(gain)
            w.score = min(1.0, w.score + float(gain))
    return work


def final_order(work: list[WorkingCandidate]) -> list[WorkingCandidate]:
    """Stage e: every candidate by score, highest first (stable: ties keep their order)."""
    return sorted(work, key=lambda w: -w.score)


# --- the pipeline ------------------------------------------------------------------------------


def rank_candidates(
    query: QueryFeatures,
    candidates: Sequence[Candidate],
    options: RankOptions,
    backbone: Backbone,
    pooling: Pooling,
    pano_width_px: int,
    timings_ms: dict[str, float] | None = None,
    learned_whitening: LearnedWhitening | None = None,
) -> list[RankedCandidate]:
    """Rank ``candidates`` for ``query`` through the stages ``options`` switch on; best first.

    ``learned_whitening``: a fit of the database's neighbouring captures
    (`app.vision.whitening.LearnedWhitening`, in the windows' space), blended into every
    window score with ``options.learned_weight`` (stage a); None = the window cosine alone.

    ``pano_width_px`` is the width panoramas were resized to for their feature band (the
    rendering stages render at that resolution). The candidates' windows must be in the space
    of ``query.window_descriptor`` (see the module docstring). ``timings_ms``, when given,
    gets the milliseconds of the geometric verification stage (key ``"verify"``) when it ran.
    """
    q = np.asarray(query.window_descriptor, dtype=np.float32)
    work = score_windows(q, candidates, options.min_sep_deg, options.scoring_fov_deg(query),
                         learned_whitening, options.learned_weight)
    renderer = Renderer(backbone, pooling, pano_width_px, query)
    if options.spatial_rescoring:
        work = spatial_stage(work, query, options)
    if options.geometric_verification and query.local is not None:
        t0 = time.perf_counter()
        work = geometric_verify_stage(work, query, options)
        if timings_ms is not None:
            timings_ms["verify"] = timings_ms.get("verify", 0.0) + 1e3 * (time.perf_counter() - t0)
    if options.rerank_blend > 0:
        work = blend_stage(work, renderer, options)
    if options.neighbour_fusion:
        work = fusion_stage(work, options)
    work = final_order(work)
    if options.heading_verify and options.heading_verify_results > 0:
        work = heading_verify_stage(work, renderer, options)
    p_right = confidence.confidences(
        [w.score for w in work], [w.verified for w in work],
        [w.stages.get("fusion", 0.0) for w in work],
        calibration=options.calibration,
    )
    return [
        RankedCandidate(
            key=w.candidate.key,
            score=float(w.score),
            window_score=float(w.estimate.score),
            yaw_deg=float(w.yaw_deg),
            fov_deg=float(w.fov_deg),
            confidence=float(p),
            heading_deg=heading.compass_heading(w.candidate.pano_heading_deg, w.yaw_deg),
            heading_margin=float(w.heading_margin),
            stages=dict(w.stages),
        )
        for w, p in zip(work, p_right)
    ]
