"""Gnomonic (perspective) views of an equirectangular panorama.

Angles follow ``app/vision/__init__.py``: yaw 0 looks at the panorama's centre column and
positive yaw turns right; pitch positive looks up. The camera has square pixels, its principal
point at the image centre, and ``fov_deg`` is the HORIZONTAL field of view.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

#: Output pixels whose rays are computed at once: the ray arrays cost ~80 bytes a pixel, so a
#: 2048 x 1536 view computed in one go peaked at +241 MB; in bands of rows, at the output.
RAY_BAND_PX = 1 << 16


def _rays(yaw_deg: float, pitch_deg: float, fov_deg: float, width_px: int, height_px: int,
          rows: tuple[int, int] | None = None):
    """Longitude/latitude (radians) seen through the centre of every output pixel (of the
    output rows ``rows`` = ``(first, end)``, default all)."""
    first, end = rows if rows is not None else (0, height_px)
    focal_px = (width_px / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    u = (np.arange(width_px, dtype=np.float64) + 0.5 - width_px / 2.0) / focal_px
    v = (height_px / 2.0 - (np.arange(first, end, dtype=np.float64) + 0.5)) / focal_px
    x, y = np.meshgrid(u, v)  # camera frame: x right, y up, z forward (= 1)
    z = np.ones_like(x)
    pitch, yaw = math.radians(pitch_deg), math.radians(yaw_deg)
    # Tilt up by `pitch` (rotation about the x axis), then turn right by `yaw` (about y).
    y1 = y * math.cos(pitch) + z * math.sin(pitch)
    z1 = -y * math.sin(pitch) + z * math.cos(pitch)
    x2 = x * math.cos(yaw) + z1 * math.sin(yaw)
    z2 = -x * math.sin(yaw) + z1 * math.cos(yaw)
    lon = np.arctan2(x2, z2)
    lat = np.arctan2(y1, np.hypot(x2, z2))
    return lon, lat


def render_perspective(
    pano: np.ndarray,
    yaw_deg: float,
    pitch_deg: float,
    fov_deg: float,
    width_px: int,
    height_px: int,
    interpolation: int = cv2.INTER_LINEAR,
    antialias: bool = True,
) -> np.ndarray:
    """Render the ``height_px x width_px`` perspective view looking at (yaw, pitch).

    ``pano`` is ``H x W [x C]`` equirectangular; the view wraps across the ±180° seam. With
    ``antialias`` a panorama more than twice as dense (pixels per degree) as the view's
    centre is first shrunk with ``cv2.INTER_AREA`` so the sampling does not alias.
    """
    if not 0 < fov_deg < 180:
        raise ValueError(f"fov_deg must be in (0, 180), got {fov_deg}")
    if width_px < 1 or height_px < 1:
        raise ValueError(f"view size must be positive, got {width_px}x{height_px}")
    pano = np.asarray(pano)
    pano_h, pano_w = pano.shape[:2]
    view_px_per_deg = (width_px / 2.0) / math.tan(math.radians(fov_deg) / 2.0) * math.pi / 180
    pano_px_per_deg = pano_w / 360.0
    if antialias and pano_px_per_deg > 2.0 * view_px_per_deg:
        scale = 2.0 * view_px_per_deg / pano_px_per_deg
        new_w = max(8, int(round(pano_w * scale)))
        new_h = max(4, int(round(pano_h * new_w / pano_w)))
        pano = cv2.resize(pano, (new_w, new_h), interpolation=cv2.INTER_AREA)
        pano_h, pano_w = pano.shape[:2]
    out = None
    band_rows = max(1, RAY_BAND_PX // width_px)
    for first in range(0, height_px, band_rows):  # rows in bands: see RAY_BAND_PX
        end = min(height_px, first + band_rows)
        lon, lat = _rays(yaw_deg, pitch_deg, fov_deg, width_px, height_px, (first, end))
        # Inverse of the pixel-centre convention: x + 0.5 = (yaw/360 + 1/2) W.
        map_x = (lon / (2 * math.pi) + 0.5) * pano_w - 0.5
        map_y = (0.5 - lat / math.pi) * pano_h - 0.5
        map_x = np.mod(map_x, pano_w)  # BORDER_WRAP covers the half pixel past the last column
        # Rows do not wrap (that would mix the zenith with the nadir): clamp instead.
        map_y = np.clip(map_y, 0.0, pano_h - 1.0)
        band = cv2.remap(
            pano,
            map_x.astype(np.float32),
            map_y.astype(np.float32),
            interpolation=interpolation,
            borderMode=cv2.BORDER_WRAP,
        )
        if out is None:
            out = np.empty((height_px, *band.shape[1:]), band.dtype)
        out[first:end] = band
    return out


def gnomonic_views(
    pano: np.ndarray, n_views: int, fov_deg: float = 90.0, size_px: int | tuple[int, int] = 256
) -> list[tuple[float, np.ndarray]]:
    """The paper's baselines: ``n_views`` views at pitch 0, yaws evenly spaced from -180°.

    4 views at FOV 90 are the cubemap's side faces (yaws -180, -90, 0, 90); 8 views are every
    45° and overlap. ``size_px`` is an int (square) or ``(width, height)``.
    Returns ``[(yaw_deg, rgb), ...]``.
    """
    if n_views < 1:
        raise ValueError(f"n_views must be >= 1, got {n_views}")
    width_px, height_px = (size_px, size_px) if isinstance(size_px, int) else size_px
    views = []
    for i in range(n_views):
        yaw_deg = -180.0 + i * 360.0 / n_views
        views.append((yaw_deg, render_perspective(pano, yaw_deg, 0.0, fov_deg, width_px, height_px)))
    return views
