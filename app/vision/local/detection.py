"""Detection of local features (SIFT) on a panorama's equatorial band and on a query photo;
what they are and how they are stored: `app.vision.local.features`.

Panorama (at ingestion)
-----------------------
1. Resize the equirectangular image to ``detect_width_px x detect_width_px / 2``.
2. Resample the rows within ±``band_lat_deg`` into the MERCATOR projection (columns unchanged,
   ``y = ln tan(45° + lat / 2)`` at the columns' pixels per radian). Mercator is conformal:
   near every point it is the sphere scaled by ``1 / cos(lat)`` in both directions, which
   SIFT's scale invariance absorbs; the equirectangular image stretches only horizontally
   (by the same factor), which SIFT's descriptors do not absorb.
3. Pad the band circularly by ``seam_pad_px`` left and right (the seam is detected like any
   other column), detect SIFT keypoints (without SIFT's 2x-upsampled finest octave unless
   ``panorama_finest_octave``: `detect_halved`), keep one per location and at most ``max_keypoints``:
   the strongest (detector response) of each of ``n_sectors`` yaw sectors first, so that every
   heading keeps keypoints next to a busy one.
4. Keep each keypoint's ``(lon_deg, lat_deg)`` and SIFT descriptor (`PanoramaLocalFeatures`:
   how they are stored).

Query (at query time)
---------------------
The photo is resized so that its centre has ``query_scale`` times the panorama detection's
pixels per degree (never enlarged, never over ``max_side_px``): detail finer than the panorama
stores cannot match, and SIFT's cost grows with the pixels. Keypoints become bearing vectors
(`pixel_bearings`) and descriptors RootSIFT (`QueryLocalFeatures`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import cv2
import numpy as np

from app.exceptions import InvalidInputError
from app.vision.local.features import (
    LocalFeatureConfig,
    PanoramaLocalFeatures,
    QueryLocalFeatures,
    pixel_bearings,
    rootsift,
)


def _gray(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 2:
        return image
    if image.ndim != 3 or image.shape[2] != 3:
        raise InvalidInputError(
            f"expected an H x W x 3 RGB image, got shape {image.shape}", field="image"
        )
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


def _unique(keypoints) -> list[int]:
    """Indices of the first keypoint at each location: SIFT repeats a location once per
    strong orientation."""
    seen: set[tuple[float, float]] = set()
    keep = []
    for i, kp in enumerate(keypoints):
        key = (round(kp.pt[0], 1), round(kp.pt[1], 1))
        if key not in seen:
            seen.add(key)
            keep.append(i)
    return keep


def _points(keypoints) -> tuple[np.ndarray, np.ndarray]:
    pts = np.array([kp.pt for kp in keypoints], dtype=np.float64).reshape(-1, 2)
    return pts, np.array([kp.response for kp in keypoints], dtype=np.float64)


def detect_and_describe(
    gray: np.ndarray,
    config: LocalFeatureConfig,
    max_detected: int,
    select: Callable[[np.ndarray, np.ndarray], np.ndarray],
) -> tuple[np.ndarray, np.ndarray]:
    """SIFT on a grey image: the ``max_detected`` strongest keypoints (SIFT drops the rest
    before describing them: a busy panorama has 10,000), one per location, chosen by
    ``select(points_px (N, 2), responses (N,)) -> indices``.

    Returns OpenCV pixel coordinates ``(M, 2)`` (pixel centres at integers) and uint8
    descriptors ``(M, 128)``. Upright: detect, choose, then describe at angle 0 (two pyramid
    passes); otherwise one ``detectAndCompute`` pass with SIFT's own orientations.
    """
    sift = cv2.SIFT_create(nfeatures=max_detected, contrastThreshold=config.contrast_threshold)
    if config.upright:
        kps = sift.detect(gray, None)
        kps = [kps[i] for i in _unique(kps)]
        if not kps:
            return np.zeros((0, 2)), np.zeros((0, 128), np.uint8)
        chosen = select(*_points(kps))
        kps = [cv2.KeyPoint(kps[i].pt[0], kps[i].pt[1], kps[i].size, 0.0, kps[i].response, kps[i].octave)
               for i in chosen]
        kps, desc = sift.compute(gray, kps)
    else:
        kps, desc = sift.detectAndCompute(gray, None)
        if desc is not None and len(kps):
            keep = _unique(kps)
            kps, desc = [kps[i] for i in keep], desc[keep]
            chosen = select(*_points(kps))
            kps, desc = [kps[i] for i in chosen], desc[chosen]
    if desc is None or not len(kps):
        return np.zeros((0, 2)), np.zeros((0, 128), np.uint8)
    return _points(kps)[0], np.clip(np.rint(desc), 0, 255).astype(np.uint8)


def detect_halved(
    gray: np.ndarray,
    config: LocalFeatureConfig,
    max_detected: int,
    select: Callable[[np.ndarray, np.ndarray], np.ndarray],
) -> tuple[np.ndarray, np.ndarray]:
    """`detect_and_describe` on ``gray`` halved (``INTER_AREA``) -- SIFT's doubled first octave
    is then ``gray``'s own grid, not twice it -- with the keypoints in ``gray``'s pixel
    coordinates (for ``select`` too). See ``LocalFeatureConfig.panorama_finest_octave``."""
    h, w = gray.shape[:2]
    small = cv2.resize(gray, (max(1, w // 2), max(1, h // 2)), interpolation=cv2.INTER_AREA)
    sx, sy = w / small.shape[1], h / small.shape[0]

    def to_full(px: np.ndarray) -> np.ndarray:
        return (px + 0.5) * np.array([sx, sy]) - 0.5  # OpenCV pixel centres at integers

    px, desc = detect_and_describe(small, config, max_detected,
                                   lambda p, r: select(to_full(p), r))
    return to_full(px), desc


def mercator_band(gray_equirect: np.ndarray, band_lat_deg: float) -> tuple[np.ndarray, float]:
    """Rows within ±``band_lat_deg`` of an equirectangular image resampled to Mercator.

    Returns ``(band, y_top)``: row ``r`` of the band (centre ``r + 0.5``) is at Mercator
    ordinate ``y = y_top - (r + 0.5) / px_per_rad`` with ``px_per_rad = W / 2π``.
    """
    h, w = gray_equirect.shape[:2]
    px_per_rad = w / (2 * math.pi)
    y_top = math.log(math.tan(math.pi / 4 + math.radians(band_lat_deg) / 2))
    n_rows = int(math.ceil(2 * y_top * px_per_rad))
    y = y_top - (np.arange(n_rows) + 0.5) / px_per_rad
    lat = 2 * np.arctan(np.exp(y)) - math.pi / 2
    src_row = (0.5 - lat / math.pi) * h - 0.5  # equirectangular row of each latitude
    map_y = np.repeat(src_row.astype(np.float32)[:, None], w, axis=1)
    map_x = np.repeat(np.arange(w, dtype=np.float32)[None, :], n_rows, axis=0)
    band = cv2.remap(gray_equirect, map_x, map_y, interpolation=cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)
    return band, y_top


def sector_top(lon_deg: np.ndarray, response: np.ndarray, n_keep: int, n_sectors: int) -> np.ndarray:
    """Indices (ascending) of ``n_keep`` keypoints: the strongest ``ceil(n_keep / n_sectors)``
    of every yaw sector, then (when sectors run short) the strongest of the rest."""
    if len(lon_deg) <= n_keep:
        return np.arange(len(lon_deg))
    sector = np.clip(((np.asarray(lon_deg) + 180.0) / 360.0 * n_sectors).astype(int), 0, n_sectors - 1)
    order = np.lexsort((-response, sector))  # by sector, strongest first within it
    starts = np.searchsorted(sector[order], np.arange(n_sectors))
    rank = np.empty(len(order), dtype=int)
    rank[order] = np.arange(len(order)) - starts[sector[order]]
    by_response = np.argsort(-response, kind="stable")
    share = int(math.ceil(n_keep / n_sectors))
    first = by_response[rank[by_response] < share]
    rest = by_response[rank[by_response] >= share]
    return np.sort(np.concatenate([first, rest])[:n_keep])


def extract_panorama_local(
    image: np.ndarray, config: LocalFeatureConfig | None = None
) -> PanoramaLocalFeatures:
    """Local features of an equirectangular ``H x W x 3`` RGB (or grey) panorama's band."""
    config = config or LocalFeatureConfig()
    gray = _gray(image)
    w = config.detect_width_px
    if gray.shape[1] != w or gray.shape[0] != w // 2:
        interp = cv2.INTER_AREA if gray.shape[1] > w else cv2.INTER_LINEAR
        gray = cv2.resize(gray, (w, w // 2), interpolation=interp)
    band, y_top = mercator_band(gray, config.band_lat_deg)
    pad = min(config.seam_pad_px, w)
    if pad:
        band = np.ascontiguousarray(np.concatenate([band[:, -pad:], band, band[:, :pad]], axis=1))

    def lon_of(px: np.ndarray) -> np.ndarray:
        return (px[:, 0] - pad + 0.5) / w * 360.0 - 180.0

    def select(px: np.ndarray, response: np.ndarray) -> np.ndarray:
        inside = np.nonzero((px[:, 0] >= pad) & (px[:, 0] < pad + w))[0]  # each column once
        keep = sector_top(lon_of(px[inside]), response[inside], config.max_keypoints, config.n_sectors)
        return inside[keep]

    # 4x the budget reaches every sector of all but the most lopsided panoramas, and bounds
    # the descriptor time (a 9,500-keypoint forest: 150 ms instead of 330).
    if config.panorama_finest_octave:
        px, desc = detect_and_describe(band, config, 4 * config.max_keypoints, select)
    else:
        px, desc = detect_halved(band, config, 4 * config.max_keypoints, select)
    lat = np.degrees(2 * np.arctan(np.exp(y_top - (px[:, 1] + 0.5) / (w / (2 * math.pi)))) - math.pi / 2)
    lon = (lon_of(px) + 180.0) % 360.0 - 180.0
    return PanoramaLocalFeatures(np.stack([lon, lat], axis=1), desc)


def query_detect_size_px(
    width_px: int, height_px: int, fov_deg: float, config: LocalFeatureConfig
) -> tuple[int, int]:
    """``(width, height)`` the query is detected at: ``query_scale`` times the panorama
    detection's pixels per degree at the centre, at most ``max_side_px``, never enlarged."""
    focal_target = config.query_scale * config.detect_px_per_deg * 180.0 / math.pi  # px per radian
    width_target = 2.0 * focal_target * math.tan(math.radians(fov_deg) / 2.0)
    scale = min(1.0, width_target / width_px, config.max_side_px / max(width_px, height_px))
    return max(1, int(round(width_px * scale))), max(1, int(round(height_px * scale)))


def extract_query_local(
    image: np.ndarray, fov_deg: float, config: LocalFeatureConfig | None = None
) -> QueryLocalFeatures:
    """Local features of a perspective photo of horizontal FOV ``fov_deg``, as bearings."""
    config = config or LocalFeatureConfig()
    if not 0 < fov_deg < 180:
        raise ValueError(f"fov_deg must be in (0, 180), got {fov_deg}")
    gray = _gray(image)
    h0, w0 = gray.shape
    w, h = query_detect_size_px(w0, h0, fov_deg, config)
    if (w, h) != (w0, h0):
        gray = cv2.resize(gray, (w, h), interpolation=cv2.INTER_AREA)

    def select(px: np.ndarray, response: np.ndarray) -> np.ndarray:
        return np.sort(np.argsort(-response, kind="stable")[: config.max_query_keypoints])

    px, desc = detect_and_describe(gray, config, 2 * config.max_query_keypoints, select)
    return QueryLocalFeatures(pixel_bearings(px, w, h, fov_deg), rootsift(desc), (w, h), float(fov_deg))
