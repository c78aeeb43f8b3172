"""Local features (SIFT) of a panorama's equatorial band and of a query photo, for the
geometric verification of ranked candidates (``app.vision.local.geometry``): how they are detected
(`LocalFeatureConfig`; the detection itself is `app.vision.local.detection`), what is kept
(`PanoramaLocalFeatures`, stored in the descriptor file; `QueryLocalFeatures`) and their
bearing vectors.

A panorama keeps each keypoint's ``(lon_deg, lat_deg)`` as float16 (steps of 0.125° at
worst, under half a detection pixel) and its SIFT descriptor as uint8 (OpenCV's SIFT values
are integers in [0, 255]: lossless): 480 keypoints = 63,360 bytes of arrays. A query keeps
bearing vectors of a pinhole camera of its horizontal FOV (square pixels, principal point at
the centre) and RootSIFT descriptors.

Descriptors are compared as RootSIFT (``sqrt`` of the L1-normalised SIFT vector; Arandjelović
& Zisserman 2012): unit L2 norm, so a dot product is the Hellinger kernel.

Angles follow ``app/vision/__init__.py``: lon = yaw (0 = panorama centre column, positive
right), lat = pitch (positive up); camera frame x right, y up, z forward.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Keys of :meth:`PanoramaLocalFeatures.to_arrays` (the storage layer adds them to the .npz).
ARRAY_KEYS = ("local_lonlat_deg", "local_sift")


@dataclass(frozen=True)
class LocalFeatureConfig:
    """How local features are detected (see `app.vision.local.detection`)."""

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
    #: SIFT's finest octave on PANORAMAS: OpenCV's SIFT doubles its input first (an octave
    #: below the image's own pixels), about 3/4 of its pyramid's cost. Off: the band is halved
    #: before detection, so SIFT's doubled image is the detection grid itself and keypoints
    #: start at its pixel scale (positions mapped back to it). Measured on the shared sets
    #: (2026-12-23): panorama SIFT 3.5x cheaper (0.20 -> 0.06 s per panorama, one core), R@1/5/10
    #: unchanged on cross-capture 640/250 and sanity 640, +1 query on sanity 250; queries with
    #: a decisive verification 79 -> 77 (sanity 640) and 66 -> 69 (sanity 250), the right
    #: top-1's median inliers 42 -> 31 and 28 -> 27. Queries keep their finest octave (cheap).
    panorama_finest_octave: bool = False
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
    def from_arrays(cls, arrays) -> PanoramaLocalFeatures:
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


def pixel_bearings(px: np.ndarray, width_px: int, height_px: int, fov_deg: float) -> np.ndarray:
    """OpenCV pixel coordinates ``(N, 2)`` (pixel centres at integers) of a pinhole image ->
    unit bearing vectors ``(N, 3)`` (x right, y up, z forward)."""
    focal_px = (width_px / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    u = (px[:, 0] + 0.5 - width_px / 2.0) / focal_px
    v = (height_px / 2.0 - (px[:, 1] + 0.5)) / focal_px
    rays = np.stack([u, v, np.ones_like(u)], axis=1)
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)
