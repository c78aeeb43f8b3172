"""The ranking's data (`app.vision.ranking.localize` runs the stages on it): what goes in
(`Candidate`, one panorama; `RankOptions`, which stages run), what comes out
(`RankedCandidate`), and `WorkingCandidate`, a candidate while the stages re-score it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from app.vision import heading
from app.vision.heading import HeadingEstimate
from app.vision.local.features import PanoramaLocalFeatures
from app.vision.local.verify_config import VerifyConfig
from app.vision.query import QueryFeatures
from app.vision.ranking.confidence import DEFAULT_CALIBRATION, Calibration
from app.vision.windows import WindowSet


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


class FeatureBand(Protocol):
    """A panorama's stored feature band (`app.storage.StoredDescriptors`,
    `app.vision.panorama.PanoramaFeatures`): what the spatial stage scores a query map on."""

    band: np.ndarray
    band_top_cell: int
    map_height_cells: int


def candidate_from(
    key: Any,
    windows: WindowSet,
    to_search_space: Callable[[np.ndarray], np.ndarray] | None,
    *,
    band: FeatureBand | None = None,
    local_features: PanoramaLocalFeatures | None = None,
    position: tuple[float, float] | None = None,
    pano_heading_deg: float | None = None,
    load_image: Callable[[], np.ndarray] | None = None,
) -> Candidate:
    """THE way a panorama's stored windows and position become a `Candidate` (the service's
    search, `panoloc eval`'s `Ranker`, bench/): ``windows`` mapped by ``to_search_space`` into
    the space the query's ``search_descriptor`` is in (the index's,
    `app.index.vectors.to_search_space`; None: they are in it already), the feature ``band``
    for the spatial stage, ``local_features`` for the geometric one, ``position`` ``(lat, lon)``
    (WGS84 degrees) for the fusion, ``load_image`` for the rendering stages; each stage skips
    a candidate without what it needs."""
    if to_search_space is not None:
        windows = replace(windows, descriptors=to_search_space(windows.descriptors))
    return Candidate(
        key=key,
        windows=windows,
        band=None if band is None else band.band,
        band_top_cell=0 if band is None else band.band_top_cell,
        map_height_cells=0 if band is None else band.map_height_cells,
        pano_heading_deg=pano_heading_deg,
        load_image=load_image,
        local_features=local_features,
        lat=None if position is None else float(position[0]),
        lon=None if position is None else float(position[1]),
    )


@dataclass(frozen=True)
class RankOptions:
    """Which stages run (see `app.vision.ranking.localize`'s docstring). The field defaults are the
    ranking's own (heading verification on, spatial re-scoring off, geometric verification on:
    it acts only where the query and candidates have local features); the SERVICE's defaults
    are the measured best and come from `Settings` (spatial re-scoring on, rendered heading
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
    heading_verify_candidates: int = 3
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
    #: Evidence from neighbouring panoramas (``localize.fusion_stage``).
    neighbour_fusion: bool = False
    #: Candidates this close (metres) are neighbours: the caller's database spacing rule,
    #: ``neighbour_radius_m``; this default is that rule's maximum.
    fusion_radius_m: float = 40.0
    #: Candidates this close are one position (the service merges them): not evidence.
    fusion_min_m: float = 3.0
    #: rho: how much of a neighbour's evidence repeats the candidate's own (0 = independent
    #: captures, 1 = copies; measured 0.91-0.98 on cc0-series, see ``app.vision.ranking.fusion``).
    fusion_correlation: float = 0.9
    #: Weight of the learned whitening's cosine in every window score (stage a): 0 = the
    #: window cosine alone; w = ``(1 - w) * cosine + w * learned cosine`` where the caller
    #: hands a fit (``rank_candidates(learned_whitening=...)``; none: the cosine alone).
    learned_weight: float = 0.5
    #: The confidence's coefficients and the database's background (``app.vision.ranking.confidence``;
    #: a database's own: ``app.vision.ranking.confidence_fit.refit``).
    calibration: Calibration = DEFAULT_CALIBRATION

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
        if not 0.0 <= self.learned_weight <= 1.0:
            raise ValueError(f"learned_weight must be in [0, 1], got {self.learned_weight}")
        if not 0.0 <= self.fusion_correlation <= 1.0:
            raise ValueError(f"fusion_correlation must be in [0, 1], got {self.fusion_correlation}")
        if (self.rerank_k < 1 or self.heading_verify_results < 0 or self.heading_verify_candidates < 1
                or self.verify_k < 1):
            raise ValueError(
                f"rerank_k >= 1, heading_verify_results >= 0, heading_verify_candidates >= 1 and "
                f"verify_k >= 1 needed, got {self.rerank_k}, {self.heading_verify_results}, "
                f"{self.heading_verify_candidates}, {self.verify_k}"
            )


@dataclass
class RankedCandidate:
    """One ranked panorama: ``score`` after every stage that ran (the scale in
    `app.vision.ranking.localize`'s docstring), ``window_score`` of stage a, the view's
    panorama-relative ``yaw_deg`` and ``fov_deg``, its compass ``heading_deg``, ``confidence``
    (calibrated probability that it is the right place, ``app.vision.ranking.confidence``),
    ``heading_margin`` (the best heading's score margin over other headings, see
    ``rendered_stages.heading_verify_stage``) and the per-stage scores."""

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
class WorkingCandidate:
    """A candidate being ranked: its state as the stages of `app.vision.ranking.localize` change it."""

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

    @property
    def verified(self) -> bool:
        """Decisively verified by geometry (its score is then on the verified scale, > 1)."""
        return self.stages.get("verified", 0.0) == 1.0
