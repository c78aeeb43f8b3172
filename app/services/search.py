"""A query photo -> ranked POSITIONS with headings.

Flow: from the photo's header, check its pixel count and shape (`check_query_shape`), choose
the FOV (request > EXIF > default) and check its size at the panoramas' scale -> reserve the
bytes the query will hold from the memory budget (`app.services.admission`; estimated from
the header: the upload, the decode's peak, the resized copies) -> decode at reduced scale,
at least the size the CNN and the local features need (`VisionModel.query_decode_size_px`:
a 6000 x 6000 photo at 90° is decoded at 750 x 750, not 6000 x 6000) -> describe the
query with the vision model -> FAISS search over all windows for enough distinct panoramas
(restricted to the GPS prior when given; meanwhile the model thread extracts the query's local
features for geometric verification) -> the vision core's ranking (`app.vision.ranking.localize`:
best window per panorama, optional spatial re-scoring, geometric verification, rendered
re-ranking, neighbour fusion with a radius from the database's spacing, heading refinement,
confidence) -> group panoramas closer than ``position_merge_m`` into one position, scored by
its best panorama.

The photo arrives as bytes and is never written anywhere: a query needs no disk.

Bounded work: the query is resized to the panoramas' pixels per degree keeping its aspect,
so its cost grows with the aspect ratio, not with the upload's size (a 10 x 1000 px strip
becomes 384 x 38400 px). A photo longer than ``max_query_aspect`` times its width (either
way), or larger than ``max_query_resized_pixels`` once resized, is refused with a 422 that
names the setting, before any pixel is decoded or resized. Refusing rather than cropping: a
crop would change what the photo shows, and so the answer, without the caller knowing.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.common.geo import haversine_m
from app.core.config import Settings
from app.exceptions import StorageError
from app.index import PanoramaIndex
from app.models import Panorama
from app.schemas import QueryResponsePublic, QueryResultPublic, QueryTimingsPublic
from app.services.admission import QueryGate
from app.services.model import VisionModel
from app.services.positions import GpsPrior, Position, group_positions, ids_within
from app.services.query_checks import (
    check_decode_bytes,
    check_query_shape,
    query_work_bytes,
    reserve,
)
from app.services.spacing import fusion_radius_m
from app.services.views import PanoramaCache, view_url
from app.vision.imageio import check_pixels, decode_image, probe_image
from app.vision.learned_whitening import LearnedWhitening
from app.vision.query import choose_fov
from app.vision.ranking.candidates import Candidate, candidate_from
from app.vision.ranking.confidence import Calibration

logger = logging.getLogger(__name__)

#: The answer's ``note`` when its best match is no better than the database's background.
BACKGROUND_NOTE = ("the best match scores no higher than photos of places this database does "
                   "not hold usually do: the place may not be in the database")

#: How many times the candidate list is widened when grouping merged too many of them.
MAX_WIDENINGS = 3


class StageTimes:
    """The timing ledger of one query: milliseconds per stage (``decode``, ``cnn``, ``search``,
    ``load``, ``verify``, ``rank``; a stage met twice, e.g. by a widening, adds up) and the
    ``total``. `lap` charges the time since the previous lap (or `restart`) to a stage."""

    def __init__(self) -> None:
        self.started = self._since = time.perf_counter()
        self.ms: dict[str, float] = {}

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.add(stage, (now - self._since) * 1000.0)
        self._since = now

    def restart(self) -> None:
        """Charge nothing for the time since the last lap."""
        self._since = time.perf_counter()

    def add(self, stage: str, ms: float) -> None:
        self.ms[stage] = self.ms.get(stage, 0.0) + ms

    def move(self, ms: float, from_stage: str, to_stage: str) -> None:
        """Re-book ``ms`` of ``from_stage`` as ``to_stage`` (a part timed inside another)."""
        self.ms[from_stage] -= ms
        self.add(to_stage, ms)

    def public(self) -> QueryTimingsPublic:
        self.ms.setdefault("search", 0.0)
        self.ms["total"] = (time.perf_counter() - self.started) * 1000.0
        return QueryTimingsPublic(**{k: round(v, 2) for k, v in self.ms.items()})


def locate(
    session: Session,
    settings: Settings,
    model: VisionModel,
    index: PanoramaIndex,
    cache: PanoramaCache,
    photo: bytes,
    *,
    top_n: int,
    fov_deg: float | None = None,
    prior: GpsPrior | None = None,
    gate: QueryGate | None = None,
    learned_whitening: LearnedWhitening | None = None,
    calibration: Calibration | None = None,
) -> QueryResponsePublic:
    """Answer ``POST /query`` for the ``photo`` (the uploaded file's bytes). With ``gate``,
    the bytes the query will hold are reserved from its memory budget first, estimated from
    the header (`OverloadedError`, a 503, when they do not fit). ``learned_whitening``: the
    database's fit in use (`app.services.learned`), if any; ``calibration``: the confidence
    calibrated on this database, if any (else the built-in)."""
    times = StageTimes()
    info = probe_image(photo)  # the header: size, mode, EXIF orientation and FOV
    check_pixels(info.width, info.height, settings.max_query_pixels, "PANOLOC_MAX_QUERY_PIXELS")
    width, height = info.upright_size
    check_query_shape(settings, width, height)
    fov, fov_source = choose_fov(fov_deg, info.exif_fov_deg, settings.default_query_fov_deg)
    check_query_shape(settings, width, height, fov, model.pano_width_px,
                      model.backbone.output_stride)
    decode_size = model.query_decode_size_px(fov, width, height)
    decode_bytes = info.decode_bytes(decode_size)
    check_decode_bytes(settings, info, decode_bytes)
    # The memory this query holds, reserved before any pixel is decoded (README, "Under load").
    nbytes = len(photo) + decode_bytes + query_work_bytes(decode_size)
    with reserve(gate, nbytes):
        # At reduced scale from the start: the CNN and the local features only shrink it further.
        decoded = decode_image(photo, settings.max_query_pixels, "PANOLOC_MAX_QUERY_PIXELS",
                               min_size_px=decode_size)
        times.lap("decode")
        return _rank_query(session, settings, model, index, cache, decoded.rgb, times,
                           top_n=top_n, fov=fov, fov_source=fov_source, prior=prior,
                           learned_whitening=learned_whitening, calibration=calibration)


def _rank_query(
    session: Session,
    settings: Settings,
    model: VisionModel,
    index: PanoramaIndex,
    cache: PanoramaCache,
    rgb: np.ndarray,
    times: StageTimes,
    *,
    top_n: int,
    fov: float,
    fov_source: str,
    prior: GpsPrior | None,
    learned_whitening: LearnedWhitening | None,
    calibration: Calibration | None,
) -> QueryResponsePublic:
    """The decoded photo -> the answer: CNN, search, the ranking, positions."""
    query = model.describe_query(rgb, fov, fov_source, with_local=False)
    # The ranking compares the query with windows in the index's space (whitened or not).
    query = replace(query, search_descriptor=index.to_search_space(query.descriptor[None])[0])
    times.lap("cnn")
    # The query's local features are extracted while the index is searched (another core).
    local_job = (model.submit_query_local(rgb, fov)
                 if model.rank_options.geometric_verification else None)

    allowed = ids_within(session, prior) if prior is not None else None
    positions: list[Position] = []
    if index.n_panoramas and (allowed is None or allowed):
        n_candidates = max(top_n * 3, model.rank_options.rerank_k)
        # The ranking scores only the windows of this FOV (when known): search only those.
        scoring_fov_deg = model.rank_options.scoring_fov_deg(query)
        options = model.rank_options
        if calibration is not None:
            options = replace(options, calibration=replace(
                calibration, prior_present=options.calibration.prior_present))
        if options.neighbour_fusion:  # the neighbour radius follows the database's spacing
            options = replace(options, fusion_radius_m=fusion_radius_m(session))
        for _ in range(MAX_WIDENINGS + 1):
            hits = index.search(query.descriptor, n_candidates, allowed_ids=allowed,
                                fov_deg=scoring_fov_deg)
            times.lap("search")
            rows = _rows(session, [pid for pid, _ in hits])
            candidates = _candidates(index, cache, [rows[pid] for pid, _ in hits if pid in rows],
                                     model.pano_width_px)
            times.lap("load")
            if local_job is not None and query.local is None:
                local, verify_ms = local_job.result()
                times.add("verify", verify_ms)
                query = replace(query, local=local)
                times.restart()  # its own time (overlapping the search) is "verify"
            stage_ms: dict[str, float] = {}
            ranked = model.rank(query, candidates, options, timings_ms=stage_ms,
                                learned_whitening=learned_whitening)
            times.lap("rank")
            if "verify" in stage_ms:  # reported under "verify"; "rank" is the other stages
                times.move(stage_ms["verify"], "rank", "verify")
            positions = group_positions(ranked, rows, settings.position_merge_m)
            # Enough positions, or nothing more to fetch: done.
            if len(positions) >= top_n or len(hits) < n_candidates:
                break
            n_candidates *= 4
    if local_job is not None:
        local_job.cancel()  # not needed after all (nothing to rank) and not started yet
    # Whether the best match beats an absent place's best (app.vision.ranking.confidence).
    background = (calibration or model.rank_options.calibration).background
    above = background.above(positions[0].best.score) if positions else None
    return QueryResponsePublic(
        results=[_result(p, prior, fov) for p in positions[:top_n]],
        timings_ms=times.public(),
        model=f"{model.name}+{settings.pooling}",
        fov_deg=fov,
        fov_source=fov_source,
        n_panoramas=index.n_panoramas,
        best_match_above_background=above,
        note=None if above is not False else BACKGROUND_NOTE,
    )


def _rows(session: Session, ids: list[int]) -> dict[int, Panorama]:
    if not ids:
        return {}
    return {p.id: p for p in session.scalars(select(Panorama).where(Panorama.id.in_(ids)))}


def _candidates(index: PanoramaIndex, cache: PanoramaCache, rows: list[Panorama],
                pano_width_px: int) -> list[Candidate]:
    """The candidates of the panoramas of ``rows`` (in order) whose descriptors can be read."""
    candidates = []
    for row in rows:
        try:
            stored = index.descriptor_cache.load(row.id)
        except StorageError as exc:  # deleted (or its file lost) between search and now
            logger.warning("panorama %s left out of this answer: %s", row.id, exc.message)
            continue
        candidates.append(candidate_from(
            # In the index's space, like the query's search_descriptor (see `locate`).
            row.id, stored.windows, index.to_search_space,
            band=stored, local_features=stored.local_features, position=(row.lat, row.lon),
            pano_heading_deg=row.heading_deg, load_image=_image_loader(cache, row, pano_width_px),
        ))
    return candidates


def _image_loader(cache: PanoramaCache, row: Panorama,
                  pano_width_px: int) -> Callable[[], np.ndarray] | None:
    """The panorama's image at the ranking's width, or None when its file is gone (the
    rendering stages then skip the candidate)."""
    image_path = row.image_path
    try:
        has_image = cache.image_store.path(image_path).is_file()
    except StorageError:
        has_image = False
    return (lambda: cache.get(image_path, pano_width_px)) if has_image else None


def _result(position: Position, prior: GpsPrior | None, query_fov_deg: float) -> QueryResultPublic:
    best, row = position.best, position.panorama
    heading = float(best.heading_deg)
    fov = float(best.fov_deg)
    return QueryResultPublic(
        panorama_id=row.id,
        lat=row.lat,
        lon=row.lon,
        score=round(float(best.score), 6),
        heading_deg=round(heading, 2),
        fov_deg=round(fov, 2),
        confidence=round(float(best.confidence), 4),
        heading_margin=round(float(best.heading_margin), 6),
        # The view a person compares with the photo: at the photo's own FOV.
        view_url=view_url(row.id, heading, query_fov_deg),
        yaw_deg=round(float(best.yaw_deg), 2),
        member_panorama_ids=position.members,
        distance_m=(round(float(haversine_m(prior.lat, prior.lon, row.lat, row.lon)), 2)
                    if prior is not None else None),
    )
