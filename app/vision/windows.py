"""Sliding windows along the equator of a panorama's feature band, one width per FOV.

Geometry (cells of the feature map, ``W'`` columns for 360°, ``map_height_cells`` rows for
180°): cell column ``j`` spans yaw ``[j / W' * 360 - 180, (j + 1) / W' * 360 - 180)``. A window
starting at column ``s`` with ``w`` columns covers ``[s, s + w)`` (mod ``W'`` when it wraps
across the ±180° seam); its yaw is that of its centre, ``(s + w / 2) / W' * 360 - 180``,
brought into ``[-180, 180)``. Its height in rows comes from the vertical FOV of a photo of the
given horizontal FOV and aspect, ``2 * atan(tan(hfov / 2) / aspect)``, centred on the horizon
(full-map row boundary ``map_height_cells / 2``) and clipped to the rows the band holds.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from app.vision.pooling import Pooling
from app.vision.sliding import window_starts

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class WindowConfig:
    """Which windows a panorama gets: one width per FOV, every ``stride_cells`` columns."""

    fovs_deg: tuple[float, ...] = (60.0, 90.0, 120.0)
    stride_cells: int = 1
    wrap: bool = True
    #: Query aspect (width / height) that sets each window's height from its FOV.
    aspect: float = 4 / 3

    def __post_init__(self) -> None:
        object.__setattr__(self, "fovs_deg", tuple(float(f) for f in self.fovs_deg))
        if not self.fovs_deg:
            raise ValueError("WindowConfig needs at least one FOV")
        for fov in self.fovs_deg:
            _check_fov(fov)
        if int(self.stride_cells) != self.stride_cells or self.stride_cells < 1:
            raise ValueError(f"stride_cells must be an integer >= 1, got {self.stride_cells!r}")
        if not self.aspect > 0:
            raise ValueError(f"aspect must be > 0, got {self.aspect!r}")


def _check_fov(fov_deg: float) -> None:
    if not 0 < fov_deg <= 360:
        raise ValueError(f"a horizontal FOV must be in (0, 360] degrees, got {fov_deg!r}")


def _round_half_up(x: float) -> int:
    return int(math.floor(x + 0.5))


def width_cells_for_fov(fov_deg: float, map_width_cells: int) -> int:
    """Window width in cells for a horizontal FOV: ``round(fov / 360 * W')`` in ``[1, W']``."""
    _check_fov(fov_deg)
    if map_width_cells < 1:
        raise ValueError(f"map_width_cells must be >= 1, got {map_width_cells}")
    return min(max(_round_half_up(fov_deg / 360.0 * map_width_cells), 1), map_width_cells)


def vertical_fov_deg(fov_deg: float, aspect: float) -> float:
    """Vertical FOV of a pinhole photo with horizontal FOV ``fov_deg`` and ``aspect`` = w/h."""
    _check_fov(fov_deg)
    if fov_deg >= 180:
        return 180.0
    return math.degrees(2 * math.atan(math.tan(math.radians(fov_deg) / 2) / aspect))


def height_cells_for_fov(fov_deg: float, map_height_cells: int, aspect: float = 4 / 3) -> int:
    """Window height in cells: ``round(vfov / 180 * map_height_cells)`` in ``[1, map height]``."""
    if map_height_cells < 1:
        raise ValueError(f"map_height_cells must be >= 1, got {map_height_cells}")
    vfov = vertical_fov_deg(fov_deg, aspect)
    return min(max(_round_half_up(vfov / 180.0 * map_height_cells), 1), map_height_cells)


def horizon_rows(
    height_cells: int, band_top_cell: int, band_height_cells: int, map_height_cells: int
) -> tuple[int, int, int]:
    """Rows of ``height_cells`` centred on the horizon, clipped to the band.

    The rows are full-map rows ``[top, top + height)`` with ``top = (map_h - height) // 2``
    (when the centring is off by half a cell, the window sits half a cell higher).
    Returns ``(band_row0, band_row1, skipped)``: band rows ``[band_row0, band_row1)`` and how
    many of the window's top rows lie above the band. ``ValueError`` when none overlap.
    """
    if height_cells < 1:
        raise ValueError(f"height_cells must be >= 1, got {height_cells}")
    top = (map_height_cells - height_cells) // 2
    row0 = max(top, band_top_cell)
    row1 = min(top + height_cells, band_top_cell + band_height_cells)
    if row1 <= row0:
        raise ValueError(
            f"window rows [{top}, {top + height_cells}) of a {map_height_cells}-row map miss the "
            f"band rows [{band_top_cell}, {band_top_cell + band_height_cells})"
        )
    return row0 - band_top_cell, row1 - band_top_cell, row0 - top


def window_yaw_deg(start_cell: np.ndarray, width_cells: int | np.ndarray, map_width_cells: int) -> np.ndarray:
    """Yaw of window centres, ``(s + w / 2) / W' * 360 - 180``, in ``[-180, 180)``."""
    centre = (np.asarray(start_cell, dtype=np.float64) + np.asarray(width_cells) / 2.0)
    yaw = np.mod(centre / map_width_cells * 360.0, 360.0) - 180.0
    # mod of a hair below 360 can round up to 360.0 itself.
    return np.where(yaw >= 180.0, yaw - 360.0, yaw)


def nearest_fov(fovs_deg: Sequence[float] | np.ndarray, fov_deg: float) -> float:
    """The FOV among ``fovs_deg`` nearest to ``fov_deg`` (the smaller one on a tie). The one
    rule for "the query's FOV" shared by the ranking (`localize`) and the index's per-FOV
    search (`app.index.faiss.exact`)."""
    fovs = np.unique(np.asarray(fovs_deg))
    if fovs.size == 0:
        raise ValueError("nearest_fov needs at least one FOV")
    return fovs[int(np.argmin(np.abs(fovs - fov_deg)))]


@dataclass
class WindowSet:
    """The windows of one panorama (or any selection of them), one row per window."""

    #: (N, D) float32, L2-normalised.
    descriptors: np.ndarray
    #: (N,) yaw of each window's centre, degrees in [-180, 180), 0 = panorama centre column.
    yaw_deg: np.ndarray
    #: (N,) horizontal FOV the window was cut for, degrees.
    fov_deg: np.ndarray
    #: (N,) window width in cells.
    width_cells: np.ndarray
    #: (N,) first column of the window.
    start_cell: np.ndarray

    def __post_init__(self) -> None:
        self.descriptors = np.asarray(self.descriptors, dtype=np.float32)
        if self.descriptors.ndim != 2:
            raise ValueError(f"descriptors must be (N, D), got shape {self.descriptors.shape}")
        n = len(self.descriptors)
        self.yaw_deg = np.asarray(self.yaw_deg, dtype=np.float64).reshape(-1)
        self.fov_deg = np.asarray(self.fov_deg, dtype=np.float64).reshape(-1)
        self.width_cells = np.asarray(self.width_cells, dtype=np.int64).reshape(-1)
        self.start_cell = np.asarray(self.start_cell, dtype=np.int64).reshape(-1)
        for name in ("yaw_deg", "fov_deg", "width_cells", "start_cell"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"{name} has {len(getattr(self, name))} entries for {n} windows")

    def __len__(self) -> int:
        return len(self.descriptors)

    @property
    def dim(self) -> int:
        return self.descriptors.shape[1]

    def subset(self, mask: np.ndarray) -> WindowSet:
        """The windows selected by a boolean mask or an index array."""
        mask = np.asarray(mask)
        return WindowSet(
            descriptors=self.descriptors[mask],
            yaw_deg=self.yaw_deg[mask],
            fov_deg=self.fov_deg[mask],
            width_cells=self.width_cells[mask],
            start_cell=self.start_cell[mask],
        )

    @staticmethod
    def concat(sets: Sequence[WindowSet]) -> WindowSet:
        """All windows of ``sets`` in order; ``ValueError`` when empty or dims differ."""
        if not sets:
            raise ValueError("WindowSet.concat needs at least one WindowSet")
        dims = {s.dim for s in sets}
        if len(dims) != 1:
            raise ValueError(f"cannot concatenate windows of different dimensions {sorted(dims)}")
        return WindowSet(
            descriptors=np.concatenate([s.descriptors for s in sets]),
            yaw_deg=np.concatenate([s.yaw_deg for s in sets]),
            fov_deg=np.concatenate([s.fov_deg for s in sets]),
            width_cells=np.concatenate([s.width_cells for s in sets]),
            start_cell=np.concatenate([s.start_cell for s in sets]),
        )


def compute_windows(
    band: np.ndarray,
    band_top_cell: int,
    map_height_cells: int,
    pooling: Pooling,
    config: WindowConfig,
) -> WindowSet:
    """Pool every window of every FOV of ``config`` on ``band``.

    ``band`` is ``K x Hb x W'`` and holds full-map rows ``[band_top_cell, band_top_cell + Hb)``
    of a map ``map_height_cells`` tall and ``W'`` wide (360°). Windows come FOV by FOV in the
    order of ``config.fovs_deg``, each FOV's by increasing start column. A FOV whose windows
    do not fit (no wrap, wider than the band) contributes none.
    """
    band = np.asarray(band)
    if band.ndim != 3:
        raise ValueError(f"expected a K x Hb x W' band, got shape {band.shape}")
    K, band_h, map_w = band.shape
    sets = []
    for fov in config.fovs_deg:
        width = width_cells_for_fov(fov, map_w)
        height = height_cells_for_fov(fov, map_height_cells, config.aspect)
        row0, row1, _ = horizon_rows(height, band_top_cell, band_h, map_height_cells)
        starts = window_starts(map_w, width, config.stride_cells, config.wrap)
        if len(starts) == 0:
            logger.warning("FOV %.1f° (%d cells) does not fit the %d-cell band without wrap", fov, width, map_w)
            continue
        desc = pooling.pool_windows(band[:, row0:row1], width, config.stride_cells, config.wrap)
        sets.append(
            WindowSet(
                descriptors=desc,
                yaw_deg=window_yaw_deg(starts, width, map_w),
                fov_deg=np.full(len(starts), fov),
                width_cells=np.full(len(starts), width),
                start_cell=starts,
            )
        )
    if not sets:
        return WindowSet(np.zeros((0, K), np.float32), [], [], [], [])
    return WindowSet.concat(sets)
