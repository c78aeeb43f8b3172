"""The rows of the evaluation table: the paper's baselines, the paper's method, and our
pipeline with each improvement switched on in turn — all on the same backbone and pooling;
and the feature passes they share. One row's ranking is `app.eval.ranker.Ranker`.

Nothing here re-implements the vision core: windows come from ``app.vision.windows`` /
``app.vision.pooling``, views from ``app.vision.projection``, queries from
``app.vision.query``, whitening from ``app.vision.whitening`` and every ranking stage after
the brute-force candidate retrieval from ``app.vision.ranking.localize``.

Costs are shared where the methods share work: ONE CNN pass per panorama and feature-pass
kind (the paper's plain full pass; our seamless band pass) serves every sliding row of that
kind (its time is measured once and reported for each of them); the query features are
computed once per query (all rows use the same pixels per degree). Likewise the local
features (geometric verification) are extracted once per panorama, from the original image
as the worker does, and once per query; their time counts only in the rows that verify.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from app.eval.method_keys import METHOD_KEYS
from app.vision.local.features import PanoramaLocalFeatures
from app.vision.panorama import PanoramaConfig, PanoramaFeatures, extract_panorama, resize_panorama
from app.vision.pooling import l2_normalize
from app.vision.projection import gnomonic_views
from app.vision.query import query_size_px
from app.vision.ranking.candidates import RankOptions
from app.vision.windows import WindowConfig, WindowSet, compute_windows, width_cells_for_fov

if TYPE_CHECKING:  # torch is imported only where a model is built: `panoloc --help` starts fast
    from app.services.model import VisionModel

logger = logging.getLogger(__name__)


#: The paper's window is 14-16 cells of VGG16's 62-column map: about 90° of the panorama.
PAPER_WINDOW_FOV_DEG = 90.0
VIEW_FOV_DEG = 90.0


@dataclass(frozen=True)
class MethodSpec:
    """One table row."""

    key: str
    name: str
    #: "views" (gnomonic views described like queries) or "sliding" (windows on a CNN pass).
    kind: str
    #: "paper" (full map, no seam padding) or "ours" (the model's seamless band pass).
    feature_pass: str = "ours"
    n_views: int = 0
    window_config: WindowConfig | None = None
    whitening: bool = False
    #: The database's learned whitening (`app.services.learned`) blended into the window
    #: stage, fitted without each query's left-out panoramas.
    learned: bool = False
    rank_options: RankOptions = field(default_factory=RankOptions)
    notes: str = ""


def _stages_off(options: RankOptions) -> RankOptions:
    """The model's rank options with every optional stage switched off."""
    return replace(options, spatial_rescoring=False, heading_verify=False, rerank_blend=0.0,
                   geometric_verification=False, neighbour_fusion=False)


def method_specs(model: VisionModel, whitening_default: bool,
                 keys: tuple[str, ...] | None = None) -> list[MethodSpec]:
    """The rows for ``model`` (a ``VisionModel``); ``keys`` selects some (table order kept)."""
    wc = model.window_config
    base = _stages_off(model.rank_options)
    single = WindowConfig(fovs_deg=(PAPER_WINDOW_FOV_DEG,), stride_cells=wc.stride_cells,
                          wrap=True, aspect=wc.aspect)
    multi = replace(wc, wrap=True)
    fovs = "/".join(f"{f:g}" for f in wc.fovs_deg)
    specs = [
        MethodSpec("views4", "4 views (cubemap)", "views", n_views=4, rank_options=base,
                   notes="4 gnomonic 90° views at yaws -180/-90/0/90, described like queries"),
        MethodSpec("views8", "8 views", "views", n_views=8, rank_options=base,
                   notes="8 gnomonic 90° views every 45°, described like queries"),
        MethodSpec("paper-s2", "paper sliding window, no wrap, stride 2", "sliding", "paper",
                   window_config=WindowConfig((PAPER_WINDOW_FOV_DEG,), 2, False, wc.aspect),
                   rank_options=base,
                   notes="one 90° window width (the paper's 14-16 of 62 VGG cells), full map, "
                   "no seam padding"),
        MethodSpec("paper-s3", "paper sliding window, no wrap, stride 3", "sliding", "paper",
                   window_config=WindowConfig((PAPER_WINDOW_FOV_DEG,), 3, False, wc.aspect),
                   rank_options=base),
        MethodSpec("wrap", "+ wrap-around (seamless)", "sliding", window_config=single,
                   rank_options=base,
                   notes=f"seamless CNN pass on the ±{model.pano_config.band_lat_deg:g}° band, "
                   f"90° windows across the seam, stride {wc.stride_cells}"),
        MethodSpec("multi-fov", "+ multi-FOV windows", "sliding", window_config=multi,
                   rank_options=base, notes=f"window FOVs {fovs}°"),
        # Each improvement below is switched on ALONE on top of the multi-FOV row (not
        # cumulatively), so a stage that hurts (whitening did) does not colour later rows.
        MethodSpec("whitening", "multi-FOV + whitening", "sliding", window_config=multi,
                   whitening=True, rank_options=base,
                   notes="PCA-whitening learned from the database windows"),
        MethodSpec("spatial", "multi-FOV + spatial re-scoring", "sliding", window_config=multi,
                   rank_options=replace(base, spatial_rescoring=True)),
        MethodSpec("heading-verify", "multi-FOV + heading verification & refinement by rendered views",
                   "sliding", window_config=multi,
                   rank_options=replace(base, heading_verify=True)),
        MethodSpec("spatial-verify", "multi-FOV + spatial re-scoring + heading verification",
                   "sliding", window_config=multi,
                   rank_options=replace(base, spatial_rescoring=True, heading_verify=True)),
        MethodSpec("geometric", "multi-FOV + geometric verification", "sliding",
                   window_config=multi,
                   rank_options=replace(base, geometric_verification=True),
                   notes=f"local features (SIFT) of the top {base.verify_k} matched and fitted; "
                   "decisively verified candidates first, with the fitted heading"),
        MethodSpec("default", "default pipeline", "sliding", window_config=wc,
                   whitening=whitening_default, rank_options=model.rank_options,
                   notes="the settings' window config, whitening and rank options"),
        MethodSpec("default-no-geometric", "default pipeline without geometric verification",
                   "sliding", window_config=wc, whitening=whitening_default,
                   rank_options=replace(model.rank_options, geometric_verification=False),
                   notes="the default with geometric verification off: its heading is the "
                   "ranking's, not the fitted one"),
        MethodSpec("default-no-fusion", "default pipeline without neighbour fusion", "sliding",
                   window_config=wc, whitening=whitening_default,
                   rank_options=replace(model.rank_options, neighbour_fusion=False),
                   notes="the default with the fusion stage off (its effect on this set)"),
        MethodSpec("rerank", "default pipeline + re-ranking by rendered views (blend 0.5)",
                   "sliding", window_config=wc, whitening=whitening_default,
                   rank_options=replace(model.rank_options, rerank_blend=0.5),
                   notes="the optional re-ranking switched on: score = mean of window and "
                   "rendered-view scores for the top rerank_k"),
        MethodSpec("learned", "default pipeline + learned whitening (forced on)", "sliding",
                   window_config=wc, whitening=whitening_default, learned=True,
                   rank_options=model.rank_options,
                   notes="the database's learned whitening (pairs of neighbouring panoramas, "
                   "PANOLOC_LEARNED_*) blended into every window score, fitted WITHOUT the "
                   "query's left-out panoramas; the service uses it only where its "
                   "self-evaluation shows it wins"),
    ]
    if keys is None:
        return specs
    unknown = set(keys) - set(METHOD_KEYS)
    if unknown:
        raise ValueError(f"unknown method(s) {sorted(unknown)}; valid: {', '.join(METHOD_KEYS)}")
    return [s for s in specs if s.key in keys]


def paper_pano_config(model: VisionModel) -> PanoramaConfig:
    """The paper's CNN pass: the whole panorama at the same size, no seam padding."""
    return PanoramaConfig(height_px=model.pano_config.height_px, band_lat_deg=90.0,
                          seam_pad_cells=0)


@dataclass
class SlidingPass:
    """One CNN pass per panorama (the band), shared by every sliding row of that pass."""

    features: list[PanoramaFeatures]
    seconds_per_pano: float


def extract_sliding_pass(model: VisionModel, images: list[np.ndarray], pano_config: PanoramaConfig,
                         progress=None) -> SlidingPass:
    """The band of every panorama (windows of the model's config, recomputed per row)."""
    features = []
    t0 = time.perf_counter()
    for image in images:
        features.append(model.run(extract_panorama, image, model.backbone, model.pooling,
                                  pano_config, model.window_config))
        if progress is not None:
            progress.update(1)
    return SlidingPass(features, (time.perf_counter() - t0) / max(len(images), 1))


@dataclass
class LocalPass:
    """Every panorama's local features, extracted once, shared by the rows that verify."""

    features: list[PanoramaLocalFeatures]
    seconds_per_pano: float


def windows_for(sliding: SlidingPass, model: VisionModel,
                config: WindowConfig) -> tuple[list[WindowSet], float]:
    """Each panorama's windows for ``config`` from the shared band -> (sets, s per pano)."""
    t0 = time.perf_counter()
    sets = [compute_windows(f.band, f.band_top_cell, f.map_height_cells, model.pooling, config)
            for f in sliding.features]
    return sets, (time.perf_counter() - t0) / max(len(sets), 1)


def view_windows(model: VisionModel, image: np.ndarray, n_views: int) -> WindowSet:
    """The paper's baseline: ``n_views`` gnomonic 90° views, each described like a query
    (at the panoramas' pixels per degree), as a WindowSet whose yaws are the view yaws."""
    stride = int(model.backbone.output_stride)
    side = int(round(VIEW_FOV_DEG / 360.0 * model.pano_width_px))
    size_w, size_h = query_size_px(VIEW_FOV_DEG, side, side, model.pano_width_px, stride)
    pano = resize_panorama(image, model.pano_config.height_px)
    views = gnomonic_views(pano, n_views, VIEW_FOV_DEG, (size_w, size_h))
    yaws = np.array([y for y, _ in views])
    fmaps = model.run(model.backbone.feature_maps, np.stack([v for _, v in views]))  # n x K x h x w
    desc = np.stack([model.pooling.pool_map(f) for f in fmaps])
    map_w = model.pano_width_px // stride
    width = width_cells_for_fov(VIEW_FOV_DEG, map_w)
    start = np.mod(np.rint((yaws + 180.0) / 360.0 * map_w - width / 2.0), map_w).astype(int)
    return WindowSet(descriptors=l2_normalize(desc), yaw_deg=yaws,
                     fov_deg=np.full(n_views, VIEW_FOV_DEG), width_cells=np.full(n_views, width),
                     start_cell=start)
