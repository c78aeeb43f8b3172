"""The ranking pipeline shared by the API and the evaluation tool: candidates in, ranked
positions with headings out. Neither caller re-implements any of it.

Stages (each a small function, switched by ``RankOptions``):

a. ``score_windows``: every candidate's score is its best window's cosine with the query
   (``heading.window_scores`` + ``heading.estimate_heading``: parabola-refined yaw, heading
   margin). Candidates are sorted by it. With ``match_query_fov`` and a known query FOV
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
   results, choose the heading among up to ``verify_candidates`` distinct window headings
   (``heading.candidate_yaws``, at least ``min_sep_deg`` apart) by rendered views, then refine
   it by rendering at ± half the window spacing around the winner, walking by half-strides
   while a side scores higher (``refine_max_steps``), and taking the vertex of the parabola
   through the last three rendered scores. The score is not changed by this stage; the
   heading is.

The score (one scale in every answer, non-increasing down it):
- unverified: ``0.5 * (window cosine + spatial cosine)`` in [-1, 1] (the window cosine alone
  with spatial re-scoring off; ``(1 - b) * that + b * rendered cosine`` for the top
  ``rerank_k`` with blending on), plus its fusion gain, capped at 1;
- decisively verified by geometry (``app.vision.geometry``'s gate): ``1 + inliers / (inliers
  + 50)`` in (1, 2): above every unverified one, most inliers first.
The final sort is over all candidates, so with blending on a candidate below the blended
block can pass a blended one whose rendered view scored low.

Every result also gets ``confidence``, the calibrated probability that it is the right place
(``app.vision.confidence``), and keeps its ``heading_margin``.

The window stage compares ``query.window_descriptor`` with the candidates' windows: the
caller hands both in the same space (raw, or both whitened by the index's transform). Rendered
views are compared with the RAW ``query.descriptor`` (they are raw pooled descriptors too).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from app.vision import confidence, geometry, heading, rerank
from app.vision.fusion import fusion_gains
from app.vision.geometry import VerifyConfig
from app.vision.heading import HeadingEstimate
from app.vision.local_features import PanoramaLocalFeatures
from app.vision.pooling import Pooling
from app.vision.query import QueryFeatures
from app.vision.verify import cosine_to, describe_views, render_views
from app.vision.windows import WindowSet, nearest_fov

if TYPE_CHECKING:  # a type only: the backbones load torch, and Settings import RankOptions
    from app.vision.backbones.base import Backbone

logger = logging.getLogger(__name__)


@dataclass
class Candidate:
    """One panorama to rank. ``band`` etc. are needed by the spatial stage only,
    ``local_features`` by the geometric verification, ``load_image`` (returning the panorama's
    ``H x W x 3`` RGB at any resolution) by the rendering stages, ``lat``/``lon`` (WGS84
    degrees) by the fusion stage; stages skip candidates that lack them."""

    key: Any
    windows: WindowSet
    band: np.ndarray | None = None
    band_top_cell: int = 0
    map_height_cells: int = 0
    pano_heading_deg: float | None = None
    load_image: Callable[[], np.ndarray] | None = None
    local_features: PanoramaLocalFeatures | None = None
    lat: float | None = None
    lon: float | None = None


@dataclass(frozen=True)
class RankOptions:
    """Which stages run (see the module docstring). The field defaults are this module's own
    (heading verification on, spatial re-scoring off, geometric verification on: it acts only
    where the query and candidates have local features); the SERVICE's defaults are the
    measured best and come from `Settings` (spatial re-scoring on, rendered heading
    verification off: `app.services.model.rank_options_from_settings`, docs/eval-sanity.md;
    geometric verification and its gate: the issue-10 measurements)."""

    spatial_rescoring: bool = False
    heading_verify: bool = True
    heading_verify_results: int = 1
    rerank_k: int = 10
    #: Spatial re-scoring also lays the query map this many cells above and below the
    #: horizon-centred rows (pitched photos; a lite0 cell is 7.5°). Off by default: on the
    #: research harness +-2 moved R@1 by -1..+3 queries (noise), and on a synthetic textured
    #: panorama (tests/api/test_query.py) an offset row matched a wrong column and took the
    #: heading 193° off, where 0 finds it; the max over offsets needs a fairer score first.
    spatial_row_offset_cells: int = 0
    #: 0 = window score only; 0.5 = mean with the rendered-view score; 1 = rendered only.
    rerank_blend: float = 0.0
    #: Distinct headings compared by the heading verification.
    verify_candidates: int = 3
    #: Headings closer than this (degrees) count as one, for candidates and confidence.
    min_sep_deg: float = heading.DEFAULT_MIN_SEP_DEG
    #: When the query's FOV is known (source "request" or "exif"), score only the windows of
    #: the FOV nearest to it; with the default FOV every window FOV competes (unknown scale).
    match_query_fov: bool = True
    #: Heading refinement may walk this many half-strides past the verified window yaw.
    refine_max_steps: int = 3
    #: Then one more parabola at a quarter stride (3 renders).
    refine_fine: bool = True
    #: Geometric verification of the top ``verify_k`` (stage b2); runs only when the query
    #: has local features (``QueryFeatures.local``).
    geometric_verification: bool = True
    verify_k: int = 10
    verify_config: VerifyConfig = VerifyConfig()
    #: Evidence from neighbouring panoramas (``fusion_stage``).
    neighbour_fusion: bool = False
    #: Candidates this close (metres) are neighbours: the caller's database spacing rule,
    #: ``neighbour_radius_m``; this default is that rule's maximum.
    fusion_radius_m: float = 40.0
    #: Candidates this close are one position (the service merges them): not evidence.
    fusion_min_m: float = 3.0
    #: rho: how much of a neighbour's evidence repeats the candidate's own (0 = independent
    #: captures, 1 = copies; measured 0.91-0.98 on cc0-series, see ``fusion_stage``).
    fusion_correlation: float = 0.9

    def scoring_fov_deg(self, query: QueryFeatures) -> float | None:
        """The FOV whose windows alone are scored for ``query`` (the search may look at those
        only): the query's own when it is known and ``match_query_fov`` is on; None when
        every window FOV competes."""
        return query.fov_deg if self.match_query_fov and query.fov_known else None

    def __post_init__(self) -> None:
        if not 0.0 <= self.rerank_blend <= 1.0:
            raise ValueError(f"rerank_blend must be in [0, 1], got {self.rerank_blend}")
        if self.spatial_row_offset_cells < 0 or self.fusion_radius_m < 0:
            raise ValueError(
                "spatial_row_offset_cells and fusion_radius_m must be >= 0, got "
                f"{self.spatial_row_offset_cells}, {self.fusion_radius_m}"
            )
        if not 0.0 <= self.fusion_correlation <= 1.0:
            raise ValueError(f"fusion_correlation must be in [0, 1], got {self.fusion_correlation}")
        if (self.rerank_k < 1 or self.heading_verify_results < 0 or self.verify_candidates < 1
                or self.verify_k < 1):
            raise ValueError(
                f"rerank_k >= 1, heading_verify_results >= 0, verify_candidates >= 1 and "
                f"verify_k >= 1 needed, got {self.rerank_k}, {self.heading_verify_results}, "
                f"{self.verify_candidates}, {self.verify_k}"
            )


@dataclass
class RankedCandidate:
    """One ranked panorama: ``score`` after every stage that ran (the module docstring's
    scale), ``window_score`` of stage a, the view's panorama-relative ``yaw_deg`` and
    ``fov_deg``, its compass ``heading_deg``, ``confidence`` (calibrated probability that it
    is the right place, ``app.vision.confidence``), ``heading_margin`` (the best heading's
    score margin over other headings, see ``heading_verify_stage``) and the per-stage
    scores."""

    key: Any
    score: float
    window_score: float
    yaw_deg: float
    fov_deg: float
    confidence: float
    heading_deg: float
    heading_margin: float = 0.0
    stages: dict[str, float] = field(default_factory=dict)


@dataclass
class _Work:
    """A candidate being ranked."""

    candidate: Candidate
    scores: np.ndarray  # (N,) window scores
    estimate: HeadingEstimate
    score: float
    yaw_deg: float
    fov_deg: float
    heading_margin: float
    stages: dict[str, float]
    #: The score on the CNN scale (window, spatial, rendered): not changed by verification or
    #: fusion; fusion compares these.
    cnn_score: float = 0.0
    _image: np.ndarray | None = None

    def image(self) -> np.ndarray | None:
        if self._image is None and self.candidate.load_image is not None:
            self._image = np.asarray(self.candidate.load_image())
        return self._image


@dataclass(frozen=True)
class _Renderer:
    """What the rendering stages need to describe a view like the query."""

    backbone: Backbone
    pooling: Pooling
    pano_width_px: int
    query: QueryFeatures

    def scores(self, items: Sequence[tuple[np.ndarray, float, float]]) -> np.ndarray:
        """Rendered-view cosines for ``[(pano_image, yaw_deg, fov_deg), ...]``, one CNN call."""
        if not items:
            return np.zeros(0, np.float32)
        views = np.concatenate(
            [
                render_views(img, [yaw], fov, self.pano_width_px, self.query.size_px)
                for img, yaw, fov in items
            ]
        )
        return cosine_to(self.query.descriptor, describe_views(views, self.backbone, self.pooling))


# --- stages ------------------------------------------------------------------------------------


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
) -> list[_Work]:
    """Stage a: best-window score, yaw and heading margin of every candidate, best first.

    With ``fov_deg`` only each candidate's windows of the FOV nearest to it are scored.
    """
    work = []
    for cand in candidates:
        if fov_deg is not None:
            cand = replace(cand, windows=nearest_fov_windows(cand.windows, fov_deg))
        if len(cand.windows) == 0:
            logger.warning("candidate %r has no windows; skipped", cand.key)
            continue
        scores = heading.window_scores(query_descriptor, cand.windows)
        est = heading.estimate_heading(scores, cand.windows, min_sep_deg)
        work.append(
            _Work(
                candidate=cand,
                scores=scores,
                estimate=est,
                score=est.score,
                yaw_deg=est.yaw_deg,
                fov_deg=est.fov_deg,
                heading_margin=est.confidence,
                stages={"window": est.score},
                cnn_score=est.score,
            )
        )
    work.sort(key=lambda w: -w.score)
    return work


def _resort_top(work: list[_Work], k: int) -> list[_Work]:
    top = sorted(work[:k], key=lambda w: -w.score)
    return top + work[k:]


def spatial_stage(work: list[_Work], query: QueryFeatures, options: RankOptions) -> list[_Work]:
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


def _verified(w: _Work) -> bool:
    """Decisively verified by geometry (its score is then on the verified scale, > 1)."""
    return w.stages.get("verified", 0.0) == 1.0


def verified_score(inliers: float) -> float:
    """The score of a decisively verified candidate: ``1 + inliers / (inliers + 50)``, in
    (1, 2), above every cosine, and more inliers score higher."""
    return 1.0 + float(inliers) / (float(inliers) + 50.0)


def geometric_verify_stage(work: list[_Work], query: QueryFeatures, options: RankOptions) -> list[_Work]:
    """Stage b2: verify the top ``verify_k`` geometrically and move the decisive ones first
    (see the module docstring)."""
    top = work[: options.verify_k]
    if query.local is None or not any(w.candidate.local_features is not None for w in top):
        return work
    config = options.verify_config
    verifications = geometry.verify_candidates(
        query.local, [w.candidate.local_features for w in top], [w.yaw_deg for w in top], config
    )
    order, decisive = geometry.gate(verifications, config)
    for w, v, d in zip(top, verifications, decisive):
        if v is None:  # no local features (e.g. stored before they existed)
            continue
        w.stages["inliers"] = float(v.inliers)
        w.stages["verified"] = 1.0 if d else 0.0
        if v.yaw_deg is not None:
            w.stages["verified_yaw_deg"] = float(v.yaw_deg)
        if d and v.yaw_deg is not None:
            w.yaw_deg = float(heading.wrap_deg(v.yaw_deg))
            w.score = verified_score(v.inliers)
    return [top[i] for i in order] + work[options.verify_k :]


def blend_stage(work: list[_Work], renderer: _Renderer, options: RankOptions) -> list[_Work]:
    """Stage c: blend the score with the rendered view's at the current yaw (top ``rerank_k``)."""
    b = options.rerank_blend
    chosen = [w for w in work[: options.rerank_k] if not _verified(w) and w.image() is not None]
    rendered = renderer.scores([(w.image(), w.yaw_deg, w.fov_deg) for w in chosen])
    for w, r in zip(chosen, rendered):
        w.stages["rendered"] = float(r)
        w.cnn_score = (1.0 - b) * w.cnn_score + b * float(r)
        if not _verified(w):
            w.score = w.cnn_score
    return _resort_top(work, options.rerank_k)


def _window_spacing_deg(windows: WindowSet, fov_deg: float) -> float:
    """Yaw spacing (degrees) of the windows of ``fov_deg``: the stride, in degrees."""
    yaws = np.sort(windows.yaw_deg[windows.fov_deg == fov_deg])
    if len(yaws) < 2:
        return 0.0
    return float(np.median(np.diff(yaws)))


def heading_candidates(w: _Work, options: RankOptions) -> list[float]:
    """Current yaw first, then other distinct window headings, at most ``verify_candidates``."""
    yaws = [w.yaw_deg]
    others = heading.candidate_yaws(
        w.scores, w.candidate.windows, n=options.verify_candidates + 1, min_sep_deg=options.min_sep_deg
    )
    for est in others:
        if len(yaws) >= options.verify_candidates:
            break
        if np.all(heading.angular_distance_deg(est.yaw_deg, yaws) >= options.min_sep_deg):
            yaws.append(est.yaw_deg)
    return yaws


def refine_by_rendering(
    image: np.ndarray,
    yaw_deg: float,
    score: float,
    half_deg: float,
    fov_deg: float,
    renderer: _Renderer,
    options: RankOptions,
) -> tuple[float, float]:
    """Refine a verified heading: render at ``yaw ± half_deg``; while a side scores higher,
    step that way by ``half_deg`` (at most ``refine_max_steps`` times, one render each, since a
    window's yaw can be off by more than half a stride); then put the heading at the vertex of
    the parabola through the last three scores; with ``refine_fine`` once more at a quarter
    stride. Returns ``(yaw_deg, offset from yaw_deg)``."""
    s_left, s_right = (float(v) for v in renderer.scores(
        [(image, yaw_deg - half_deg, fov_deg), (image, yaw_deg + half_deg, fov_deg)]
    ))
    centre, s_centre = yaw_deg, score
    for _ in range(options.refine_max_steps):
        if s_right > s_centre and s_right >= s_left:
            centre, s_left, s_centre = centre + half_deg, s_centre, s_right
            s_right = float(renderer.scores([(image, centre + half_deg, fov_deg)])[0])
        elif s_left > s_centre:
            centre, s_right, s_centre = centre - half_deg, s_centre, s_left
            s_left = float(renderer.scores([(image, centre - half_deg, fov_deg)])[0])
        else:
            break
    vertex = heading.parabola_vertex(half_deg, s_left, s_centre, half_deg, s_right)
    offset = float(np.clip(vertex, -half_deg, half_deg)) if vertex is not None else 0.0
    yaw = centre + offset
    if options.refine_fine:
        # A CNN of stride s is not shift-invariant below a cell: the score curve ripples, so
        # a parabola over ± half a stride is only approximate; one more at a quarter stride.
        quarter = half_deg / 2
        s_left, s_centre, s_right = (float(v) for v in renderer.scores(
            [(image, yaw - quarter, fov_deg), (image, yaw, fov_deg), (image, yaw + quarter, fov_deg)]
        ))
        vertex = heading.parabola_vertex(quarter, s_left, s_centre, quarter, s_right)
        if vertex is not None:
            yaw += float(np.clip(vertex, -quarter, quarter))
    return float(heading.wrap_deg(yaw)), float(heading.wrap_deg(yaw - yaw_deg))


def verify_heading(w: _Work, renderer: _Renderer, options: RankOptions) -> None:
    """Choose ``w``'s heading among its distinct candidates by rendered views, then refine it
    by rendering at ± half the window spacing (parabola through the three scores).

    The heading margin becomes the margin of the winner's rendered score over the best other
    candidate heading's (0 when there was only one candidate).
    """
    image = w.image()
    if image is None:
        return
    yaws = heading_candidates(w, options)
    scores = renderer.scores([(image, y, w.fov_deg) for y in yaws])
    best = int(np.argmax(scores))
    winner, s0 = yaws[best], float(scores[best])
    others = np.delete(scores, best)
    w.stages["verify"] = s0
    w.stages["verify_margin"] = s0 - float(others.max()) if len(others) else 0.0
    w.stages["verify_choice"] = float(best)
    half = 0.5 * _window_spacing_deg(w.candidate.windows, w.fov_deg)
    yaw = winner
    if half > 0:
        yaw, _ = refine_by_rendering(image, winner, s0, half, w.fov_deg, renderer, options)
    w.stages["refine_offset_deg"] = float(heading.wrap_deg(yaw - winner))
    w.yaw_deg = yaw
    w.heading_margin = w.stages["verify_margin"]


def heading_verify_stage(work: list[_Work], renderer: _Renderer, options: RankOptions) -> list[_Work]:
    """Stage f: verify and refine the heading of the top ``heading_verify_results``."""
    for w in work[: options.heading_verify_results]:
        if not _verified(w):  # the fitted geometry's heading is finer than rendered views'
            verify_heading(w, renderer, options)
    return work


def fusion_stage(work: list[_Work], options: RankOptions) -> list[_Work]:
    """Stage d: evidence from neighbouring panoramas, as a tie-breaker (the rule and why:
    `app.vision.fusion`). Candidates without ``lat``/``lon`` neither gain nor give evidence.
    Writes ``stages["fusion"]`` (the gain, 0 for a tied candidate without neighbours)."""
    lat = np.array([np.nan if w.candidate.lat is None else w.candidate.lat for w in work], dtype=float)
    lon = np.array([np.nan if w.candidate.lon is None else w.candidate.lon for w in work], dtype=float)
    gains = fusion_gains(np.array([w.cnn_score for w in work]), np.array([_verified(w) for w in work]),
                         lat, lon, options)
    for w, gain in zip(work, gains):
        if np.isfinite(gain):
            w.stages["fusion"] = float(gain)
            w.score = min(1.0, w.score + float(gain))
    return work


def final_order(work: list[_Work]) -> list[_Work]:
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
) -> list[RankedCandidate]:
    """Rank ``candidates`` for ``query`` through the stages ``options`` switch on; best first.

    ``pano_width_px`` is the width panoramas were resized to for their feature band (the
    rendering stages render at that resolution). The candidates' windows must be in the space
    of ``query.window_descriptor`` (see the module docstring). ``timings_ms``, when given,
    gets the milliseconds of the geometric verification stage (key ``"verify"``) when it ran.
    """
    q = np.asarray(query.window_descriptor, dtype=np.float32)
    work = score_windows(q, candidates, options.min_sep_deg, options.scoring_fov_deg(query))
    renderer = _Renderer(backbone, pooling, pano_width_px, query)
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
        [w.score for w in work], [_verified(w) for w in work],
        [w.stages.get("fusion", 0.0) for w in work],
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
