"""Builds the vision pipeline objects from `Settings`, once per process.

The API, the worker and the evaluation tool all get their backbone, pooling and configs
from here, so a panorama indexed by the worker and a query described by the API are always
made by the same model. The `fingerprint` records everything that changes the descriptors;
stored descriptors carry it and the index refuses to mix fingerprints. The local features
(for geometric verification) are not in it: their own config is stored with them
(`app.storage.DescriptorStore`), so a change there never makes descriptors unsearchable.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from typing import Any, TypeVar

import numpy as np
import torch

from app.core.config import Settings
from app.vision.backbones import Backbone, create_backbone
from app.vision.learned_whitening import LearnedWhitening
from app.vision.local.detection import (
    extract_panorama_local,
    extract_query_local,
    query_detect_size_px,
)
from app.vision.local.features import LocalFeatureConfig, PanoramaLocalFeatures, QueryLocalFeatures
from app.vision.local.verify_config import VerifyConfig
from app.vision.panorama import (
    ASPECT_TOLERANCE,
    PanoramaConfig,
    PanoramaFeatures,
    extract_panorama,
    extract_panoramas,
)
from app.vision.pooling import Pooling, create_pooling
from app.vision.query import QueryFeatures, describe_query, query_size_px
from app.vision.ranking.candidates import Candidate, RankedCandidate, RankOptions
from app.vision.ranking.confidence import Calibration
from app.vision.ranking.localize import rank_candidates
from app.vision.windows import WindowConfig

logger = logging.getLogger(__name__)

T = TypeVar("T")


def _weights_identity(settings: Settings) -> str:
    """A cheap identity of the weights file (name, size, mtime); 'bundled' when none is set."""
    path = settings.backbone_weights
    if path is None:
        return "bundled"
    try:
        stat = path.stat()
    except OSError:
        return str(path)  # the backbone raises the clear ConfigurationError on load
    return f"{path.name}:{stat.st_size}:{int(stat.st_mtime)}"


def backbone_conf_from_settings(settings: Settings) -> dict[str, Any]:
    conf: dict[str, Any] = {}
    if settings.backbone_weights:
        conf["weights_path"] = str(settings.backbone_weights)
    if settings.backbone_layer:
        conf["layer"] = settings.backbone_layer
    return conf


def pooling_conf_from_settings(
    settings: Settings, backbone: Backbone | None = None
) -> dict[str, Any]:
    """GeM's exponent: PANOLOC_GEM_P when it is set, else the one the backbone's checkpoint
    learned with its weights (cnnimageretrieval-pytorch trains p; its descriptors are made
    with it), else the default."""
    if settings.pooling != "gem":
        return {}
    learned_p = backbone.learned_gem_p if backbone is not None else None
    if learned_p is not None and "gem_p" not in settings.model_fields_set:
        return {"p": learned_p}
    return {"p": settings.gem_p}


def rank_options_from_settings(settings: Settings) -> RankOptions:
    return RankOptions(
        spatial_rescoring=settings.spatial_rescoring,
        heading_verify=settings.heading_verify,
        heading_verify_results=settings.heading_verify_results,
        rerank_k=settings.rerank_k,
        rerank_blend=settings.rerank_blend,
        geometric_verification=settings.geometric_verification,
        verify_k=settings.verify_k,
        verify_config=VerifyConfig(min_inliers=settings.verify_min_inliers,
                                   z_min=settings.verify_z_min),
        neighbour_fusion=settings.neighbour_fusion,
        fusion_correlation=settings.fusion_correlation,
        learned_weight=settings.learned_weight,
        calibration=Calibration(prior_present=settings.confidence_prior_present),
        # Panoramas the service merges into one position are not evidence for each other.
        fusion_min_m=settings.position_merge_m,
    )


@dataclass
class VisionModel:
    """Everything needed to turn panoramas and queries into comparable descriptors."""

    backbone: Backbone
    pooling: Pooling
    pano_config: PanoramaConfig
    window_config: WindowConfig
    rank_options: RankOptions
    fingerprint: dict[str, Any]
    #: The 2:1 tolerance the upload checked (PANOLOC_ASPECT_TOLERANCE); not in the
    #: fingerprint: it decides which panoramas are accepted, not their descriptors.
    aspect_tolerance: float = ASPECT_TOLERANCE
    #: How local features (geometric verification) are detected, panoramas and queries.
    local_config: LocalFeatureConfig = field(default_factory=LocalFeatureConfig)
    #: Every torch call of the process runs on this ONE thread. Each thread that runs torch
    #: gets its own OpenMP team whose idle threads spin; with the API's request threads and an
    #: in-process worker, several teams fight for 2 cores (measured: a Lite0 query pass took
    #: 71-81 ms from request threads against 33 ms from one thread).
    _executor: ThreadPoolExecutor = field(
        default_factory=lambda: ThreadPoolExecutor(1, thread_name_prefix="panoloc-torch"),
        repr=False,
    )

    @classmethod
    def from_settings(cls, settings: Settings) -> VisionModel:
        executor = ThreadPoolExecutor(1, thread_name_prefix="panoloc-torch")
        backbone = executor.submit(
            create_backbone, settings.backbone, backbone_conf_from_settings(settings),
            device=settings.device, dtype=settings.cnn_dtype,
        ).result()
        pooling_conf = pooling_conf_from_settings(settings, backbone)
        pooling = create_pooling(settings.pooling, pooling_conf)
        pano_config = PanoramaConfig(
            height_px=settings.pano_height_px, band_lat_deg=settings.band_lat_deg
        )
        window_config = WindowConfig(
            fovs_deg=tuple(settings.window_fovs_deg),
            stride_cells=settings.window_stride_cells,
            wrap=settings.window_wrap,
        )
        fingerprint = {
            "backbone": settings.backbone,
            "backbone_conf": {k: v for k, v in backbone.conf.items() if k != "weights_path"},
            "weights": _weights_identity(settings),
            "pooling": settings.pooling,
            "pooling_conf": pooling_conf,
            "pano_config": asdict(pano_config),
            "window_config": asdict(window_config),
        }
        # The CNN's precision is not in it, as the device is not (float32 on two CPUs or a GPU
        # differs in the last bits): bfloat16's windows have a cosine of 0.9995 with float32's
        # (median; 1%: 0.991; the stored int8 rounding: 0.99998), its band cells 0.997 (1%:
        # 0.955; the stored 4-bit rounding: 0.994, 0.987), and databases and queries of either
        # precision are searched together: R@1 the same within 1-3 queries of 108 on the
        # cross-capture sets, every pair (bench/cnn_dtype.py, README "Speed").
        logger.info("vision model %s on %s (%s)", settings.backbone, settings.device,
                    str(backbone.dtype).removeprefix("torch."))
        return cls(
            backbone=backbone,
            pooling=pooling,
            pano_config=pano_config,
            window_config=window_config,
            rank_options=rank_options_from_settings(settings),
            fingerprint=fingerprint,
            aspect_tolerance=settings.aspect_tolerance,
            _executor=executor,
        )

    @property
    def name(self) -> str:
        return self.fingerprint["backbone"]

    @property
    def fingerprint_hash(self) -> str:
        blob = json.dumps(self.fingerprint, sort_keys=True, default=str).encode()
        return hashlib.sha256(blob).hexdigest()[:16]

    @property
    def pano_width_px(self) -> int:
        return 2 * self.pano_config.height_px

    def run(self, fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
        """Run ``fn`` on the model's torch thread (one call at a time: torch already uses
        every core for one) and return its result; exceptions propagate."""
        return self.submit(fn, *args, **kwargs).result()

    def submit(self, fn: Callable[..., T], *args: Any, **kwargs: Any) -> Future[T]:
        """`run` without waiting: the future of ``fn``'s result on the model's thread."""
        def call() -> T:
            with torch.inference_mode():
                return fn(*args, **kwargs)

        return self._executor.submit(call)

    def extract_panorama(self, image: np.ndarray) -> PanoramaFeatures:
        """Equirectangular RGB -> feature band + sliding-window descriptors (one CNN pass)."""
        return self.run(
            extract_panorama, image, self.backbone, self.pooling, self.pano_config,
            self.window_config, aspect_tolerance=self.aspect_tolerance,
        )

    def extract_panoramas(
        self, images: Sequence[np.ndarray], timings_ms: dict[str, float] | None = None,
        cpu_timings_ms: dict[str, float] | None = None,
    ) -> list[PanoramaFeatures]:
        """`extract_panorama` of several panoramas with ONE backbone call on the batch (on the
        model's device); the timings accumulate its stages (`extract_panoramas`)."""
        return self.run(
            extract_panoramas, images, self.backbone, self.pooling, self.pano_config,
            self.window_config, aspect_tolerance=self.aspect_tolerance, timings_ms=timings_ms,
            cpu_timings_ms=cpu_timings_ms,
        )

    def panorama_decode_size_px(self, with_local: bool) -> tuple[int, int]:
        """The smallest ``(width, height)`` a panorama needs to be decoded at for its
        extraction: the CNN's panorama size, or the local features' detection size when
        ``with_local`` and that is larger. Both resize down from any larger size (INTER_AREA),
        so a JPEG may be decoded directly at a reduced size of at least this."""
        width = self.pano_width_px
        if with_local:
            width = max(width, self.local_config.detect_width_px)
        return width, width // 2

    def extract_panorama_local(self, image: np.ndarray) -> PanoramaLocalFeatures:
        """Equirectangular RGB (any size) -> local features of its band, on the model's
        thread (OpenCV's SIFT is multi-threaded too: one heavy call at a time)."""
        return self.run(extract_panorama_local, image, self.local_config)

    def describe_query_local(self, image: np.ndarray, fov_deg: float) -> QueryLocalFeatures:
        """Perspective RGB photo -> its local features (bearings), on the model's thread."""
        return self.submit_query_local(image, fov_deg).result()[0]

    def submit_query_local(
        self, image: np.ndarray, fov_deg: float
    ) -> Future[tuple[QueryLocalFeatures, float]]:
        """`describe_query_local` without waiting (the service searches the index meanwhile:
        FAISS scans one query on one core, SIFT gets the other): a future of ``(features,
        milliseconds the extraction took)``."""
        def timed() -> tuple[QueryLocalFeatures, float]:
            t0 = time.perf_counter()
            local = extract_query_local(image, fov_deg, self.local_config)
            return local, 1e3 * (time.perf_counter() - t0)

        return self.submit(timed)

    def query_decode_size_px(self, fov_deg: float, width_px: int, height_px: int) -> tuple[int, int]:
        """The least ``(width, height)`` a ``width_px x height_px`` photo of ``fov_deg`` must
        be decoded at for `describe_query`: the CNN's size at the panoramas' scale and,
        with geometric verification, the local features' detection size (both only ever
        shrink the photo, so a decode at least this large gives them the same input size)."""
        width, height = query_size_px(fov_deg, width_px, height_px, self.pano_width_px,
                                      self.backbone.output_stride)
        if self.rank_options.geometric_verification and 0 < fov_deg < 180:
            local_w, local_h = query_detect_size_px(width_px, height_px, fov_deg, self.local_config)
            width, height = max(width, local_w), max(height, local_h)
        return width, height

    def describe_query(
        self, image: np.ndarray, fov_deg: float, fov_source: str = "request",
        with_local: bool | None = None,
    ) -> QueryFeatures:
        """Perspective RGB photo -> its descriptor at the panoramas' pixels per degree and,
        with ``with_local`` (default: when the rank options verify geometrically), its local
        features (``QueryFeatures.local``)."""
        query = self.run(
            describe_query, image, self.backbone, self.pooling, fov_deg, self.pano_width_px,
            fov_source=fov_source,
        )
        if self.rank_options.geometric_verification if with_local is None else with_local:
            query.local = self.describe_query_local(image, fov_deg)
        return query

    def rank(
        self,
        query: QueryFeatures,
        candidates: Sequence[Candidate],
        options: RankOptions | None = None,
        timings_ms: dict[str, float] | None = None,
        learned_whitening: LearnedWhitening | None = None,
    ) -> list[RankedCandidate]:
        """`app.vision.ranking.localize.rank_candidates` with this model's backbone, pooling and
        panorama width, and its rank options unless ``options`` are given, on the torch
        thread (the rendering stages run the CNN)."""
        return self.run(
            rank_candidates, query, candidates, self.rank_options if options is None else options,
            self.backbone, self.pooling, self.pano_width_px, timings_ms=timings_ms,
            learned_whitening=learned_whitening,
        )
