"""Local features (SIFT) of a panorama's equatorial band and of a query photo, for the
geometric verification of ranked candidates (``app.vision.geometry``).

Panorama (at ingestion)
-----------------------
1. Resize the equirectangular image to ``detect_width_px x detect_width_px / 2``.
2. Resample the rows within ±``band_lat_deg`` into the MERCATOR projection (columns unchanged,
   ``y = ln tan(45° + lat / 2)`` at the columns' pixels per radian). Mercator is conformal:
   near every point it is the sphere scaled by ``1 / cos(lat)`` in both directions, which
   SIFT's scale invariance absorbs; the equirectangular image stretches only horizontally
   (by the same factor), which SIFT's descriptors do not absorb.
3. Pad the band circularly by ``seam_pad_px`` left and right (the seam is detected like any
   other column), detect SIFT keypoints, keep one per location and at most ``max_keypoints``:
   the strongest (detector response) of each of ``n_sectors`` yaw sectors first, so that every
   heading keeps keypoints next to a busy one.
4. Store each keypoint's ``(lon_deg, lat_deg)`` as float16 (steps of 0.125° at worst, under
   half a detection pixel) and its SIFT descriptor as uint8 (OpenCV's SIFT values are integers
   in [0, 255]: lossless). 480 keypoints = 63,360 bytes of arrays.

Query (at query time)
---------------------
The photo is resized so that its centre has ``query_scale`` times the panorama detection's
pixels per degree (never enlarged, never over ``max_side_px``): detail finer than the panorama
stores cannot match, and SIFT's cost grows with the pixels. Keypoints become bearing vectors of
a pinhole camera of the query's horizontal FOV (square pixels, principal point at the centre).

Descriptors are compared as RootSIFT (``sqrt`` of the L1-normalised SIFT vector; Arandjelović
& Zisserman 2012): unit L2 norm, so a dot product is the Hellinger kernel.

Angles follow ``app/vision/__init__.py``: lon = yaw (0 = panorama centre column, positive
right), lat = pitch (positive up); camera frame x right, y up, z forward.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from app.exceptions import InvalidInputError

logger = logging.getLogger(__name__)

#: Keys of :meth:`PanoramaLocalFeatures.to_arrays` (the storage layer adds them to the .npz).
ARRAY_KEYS = ("local_lonlat_deg", "local_sift")


@dataclass(frozen=True)
class LocalFeatureConfig:
    """How local features are detected (see the module docstring)."""

    #: Panoramas are resized to this width (x half of it) for detection: 3.2 px/deg, about the
    #: native resolution of 1k panoramas. SIFT on the band costs about half of what it costs at
    #: the CNN's 1536 px (one core), and 1024 px lost inliers on 250 px queries.
    detect_width_px: int = 1152
    #: Rows within ±this latitude (degrees) are searched: queries with pitch ±10° and a 4:3
    #: frame of horizontal FOV up to 100° see up to ±52°.
    band_lat_deg: float = 55.0
    #: Keypoints kept per panorama: 480 x (128 + 4) bytes = 63,360 bytes (< 64 KB) stored.
    max_keypoints: int = 480
    #: The keypoint budget is split evenly over this many yaw sectors.
    n_sectors: int = 16
    seam_pad_px: int = 24
    #: Query keypoints kept (strongest first).
    max_query_keypoints: int = 500
    #: The query is resized to this many times the panorama detection's pixels per degree
    #: (1.5 found the same candidates at twice the detection time).
    query_scale: float = 1.0
    #: ... and to at most this many pixels on its long side.
    max_side_px: int = 640
    #: OpenCV SIFT's contrast threshold (its default 0.04).
    contrast_threshold: float = 0.04
    #: Upright descriptors (angle 0: photos and panoramas are level) need a second pyramid
    #: pass (detect, then describe), 1.4-1.6x the time; otherwise SIFT's own orientations (one
    #: detectAndCompute pass). Upright gave ~15% more inliers on right candidates of
    #: same-capture 250 px queries (median 38 vs 32) and the same verdicts on every set.
    upright: bool = False

    def __post_init__(self) -> None:
        if self.detect_width_px < 64 or self.detect_width_px % 2:
            raise ValueError(f"detect_width_px must be an even number >= 64, got {self.detect_width_px}")
        if not 0 < self.band_lat_deg < 90:
            raise ValueError(f"band_lat_deg must be in (0, 90), got {self.band_lat_deg}")
        if self.max_keypoints < 1 or self.max_query_keypoints < 1 or self.n_sectors < 1:
            raise ValueError(
                f"max_keypoints, max_query_keypoints and n_sectors must be >= 1, got "
                f"{self.max_keypoints}, {self.max_query_keypoints}, {self.n_sectors}"
            )
        if self.query_scale <= 0 or self.max_side_px < 16:
            raise ValueError(f"query_scale > 0 and max_side_px >= 16 needed, got {self.query_scale}, "
                             f"{self.max_side_px}")

    @property
    def detect_px_per_deg(self) -> float:
        return self.detect_width_px / 360.0


@dataclass
class PanoramaLocalFeatures:
    """A panorama's keypoints: ``lonlat_deg (N, 2)`` and SIFT ``descriptors (N, 128) uint8``."""

    lonlat_deg: np.ndarray
    descriptors: np.ndarray

    def __post_init__(self) -> None:
        self.lonlat_deg = np.asarray(self.lonlat_deg, dtype=np.float32).reshape(-1, 2)
        self.descriptors = np.asarray(self.descriptors, dtype=np.uint8).reshape(-1, 128)
        if len(self.lonlat_deg) != len(self.descriptors):
            raise ValueError(
                f"{len(self.lonlat_deg)} keypoints but {len(self.descriptors)} descriptors"
            )

    def __len__(self) -> int:
        return len(self.lonlat_deg)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays to store (``ARRAY_KEYS``): float16 ``(N, 2)`` and uint8 ``(N, 128)``."""
        return {
            ARRAY_KEYS[0]: self.lonlat_deg.astype(np.float16),
            ARRAY_KEYS[1]: np.ascontiguousarray(self.descriptors, dtype=np.uint8),
        }

    @classmethod
    def from_arrays(cls, arrays) -> "PanoramaLocalFeatures":
        """Inverse of :meth:`to_arrays` (any mapping holding ``ARRAY_KEYS``, e.g. an NpzFile)."""
        missing = [k for k in ARRAY_KEYS if k not in arrays]
        if missing:
            raise KeyError(f"local feature arrays {missing} missing")
        lonlat, sift = (np.asarray(arrays[k]) for k in ARRAY_KEYS)
        return cls(lonlat.astype(np.float32), sift)

    @property
    def nbytes(self) -> int:
        """Bytes of the stored arrays."""
        return sum(a.nbytes for a in self.to_arrays().values())

    def bearings(self) -> np.ndarray:
        """Unit bearing vectors ``(N, 3)`` in the panorama frame."""
        return lonlat_to_bearing(self.lonlat_deg)


@dataclass
class QueryLocalFeatures:
    """A query's keypoints: unit ``bearings (N, 3)`` in the camera frame and RootSIFT
    ``descriptors (N, 128) float32``; ``size_px`` is the (width, height) detected at."""

    bearings: np.ndarray
    descriptors: np.ndarray
    size_px: tuple[int, int]
    fov_deg: float

    def __len__(self) -> int:
        return len(self.bearings)


def rootsift(sift: np.ndarray) -> np.ndarray:
    """SIFT ``(N, 128)`` -> RootSIFT float32: sqrt of the L1-normalised vector (unit L2 norm;
    an all-zero descriptor stays zero)."""
    x = np.asarray(sift, dtype=np.float32)
    return np.sqrt(x / np.maximum(x.sum(axis=1, keepdims=True), 1e-12))


def lonlat_to_bearing(lonlat_deg: np.ndarray) -> np.ndarray:
    """``(N, 2)`` (lon, lat) degrees -> unit vectors ``(N, 3)``: x right, y up, z at lon 0."""
    lon, lat = np.radians(np.asarray(lonlat_deg, dtype=np.float64)).T
    return np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)], axis=1)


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
    px, desc = detect_and_describe(band, config, 4 * config.max_keypoints, select)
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


def pixel_bearings(px: np.ndarray, width_px: int, height_px: int, fov_deg: float) -> np.ndarray:
    """OpenCV pixel coordinates ``(N, 2)`` (pixel centres at integers) of a pinhole image ->
    unit bearing vectors ``(N, 3)`` (x right, y up, z forward)."""
    focal_px = (width_px / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    u = (px[:, 0] + 0.5 - width_px / 2.0) / focal_px
    v = (height_px / 2.0 - (px[:, 1] + 0.5)) / focal_px
    rays = np.stack([u, v, np.ones_like(u)], axis=1)
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)
