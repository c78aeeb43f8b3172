"""Heading from window scores: the best window, refined below the stride, with its margin
over the other headings.

All yaws are panorama-relative (degrees in ``[-180, 180)``, 0 = the panorama's centre column,
positive = clockwise); :func:`compass_heading` adds the panorama's own heading.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from app.vision.windows import WindowSet

logger = logging.getLogger(__name__)

#: Two windows closer than this (degrees) count as the same heading for margins and candidates.
DEFAULT_MIN_SEP_DEG = 30.0


@dataclass(frozen=True)
class HeadingEstimate:
    """One heading hypothesis of one panorama."""

    #: Refined yaw of the view centre, degrees in [-180, 180), panorama-relative.
    yaw_deg: float
    #: FOV of the window that won, degrees.
    fov_deg: float
    #: Cosine score of that window (not the interpolated peak).
    score: float
    #: ``score`` minus the best score of the windows at least ``min_sep_deg`` away (yaw);
    #: about 0..1, negative for a candidate that is not the best heading.
    margin: float
    #: Index of the window in the WindowSet.
    window_index: int


def wrap_deg(angle_deg: np.ndarray | float) -> np.ndarray | float:
    """Angle(s) brought into ``[-180, 180)``."""
    out = np.mod(np.asarray(angle_deg, dtype=np.float64) + 180.0, 360.0) - 180.0
    out = np.where(out >= 180.0, out - 360.0, out)
    return float(out) if np.ndim(angle_deg) == 0 else out


def angular_distance_deg(a_deg: np.ndarray | float, b_deg: np.ndarray | float) -> np.ndarray:
    """Unsigned circular difference, degrees in ``[0, 180]``."""
    return np.abs(wrap_deg(np.asarray(a_deg, dtype=np.float64) - np.asarray(b_deg, dtype=np.float64)))


def compass_heading(pano_heading_deg: float | None, yaw_deg: float) -> float:
    """Compass heading in ``[0, 360)`` (0 = north, clockwise) of a view at panorama-relative
    ``yaw_deg``; an unknown panorama heading (None) counts as 0."""
    heading = ((pano_heading_deg or 0.0) + float(yaw_deg)) % 360.0
    return 0.0 if heading >= 360.0 else heading  # -1e-17 % 360 == 360.0


def window_scores(query_descriptor: np.ndarray, windows: WindowSet) -> np.ndarray:
    """Cosine similarity of the query descriptor with every window, ``(N,)`` float32."""
    q = np.asarray(query_descriptor, dtype=np.float32).reshape(-1)
    if len(q) != windows.dim:
        raise ValueError(f"query descriptor has {len(q)} dims, windows have {windows.dim}")
    norm = float(np.linalg.norm(q))
    if norm == 0.0:
        return np.zeros(len(windows), dtype=np.float32)
    desc = windows.descriptors
    win_norm = np.linalg.norm(desc, axis=1)
    scores = desc @ (q / norm)
    return np.where(win_norm > 0, scores / np.maximum(win_norm, 1e-12), 0.0).astype(np.float32)


def _check(scores: np.ndarray, windows: WindowSet) -> np.ndarray:
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(scores) != len(windows):
        raise ValueError(f"{len(scores)} scores for {len(windows)} windows")
    if len(scores) == 0:
        raise ValueError("no windows to estimate a heading from")
    return np.where(np.isfinite(scores), scores, -np.inf)


def parabola_vertex(x_left: float, y_left: float, y_centre: float, x_right: float, y_right: float) -> float | None:
    """Abscissa of the vertex of the parabola through ``(-x_left, y_left)``, ``(0, y_centre)``,
    ``(x_right, y_right)`` (``x_left, x_right > 0``); None when it does not open downwards."""
    a = ((y_left - y_centre) / x_left + (y_right - y_centre) / x_right) / (x_left + x_right)
    if not a < 0:
        return None
    b = (y_right - y_centre) / x_right - a * x_right
    return -b / (2 * a)


def _refine_yaw(index: int, scores: np.ndarray, windows: WindowSet) -> float:
    """Window ``index``'s yaw moved to the parabola peak through it and its two circular
    neighbours of the same FOV, by at most half the window spacing.

    Neighbours are the closest same-FOV windows on either side by yaw, accepted only when they
    are one spacing away (the median spacing of that FOV): at the ends of a non-wrapping
    window set the other side is far away and the yaw stays unrefined.
    """
    yaw0 = float(windows.yaw_deg[index])
    same = np.flatnonzero(
        (windows.fov_deg == windows.fov_deg[index]) & (windows.width_cells == windows.width_cells[index])
    )
    if len(same) < 3:
        return yaw0
    spacing = float(np.median(np.diff(np.sort(windows.yaw_deg[same]))))
    if not spacing > 0:
        return yaw0
    offsets = wrap_deg(windows.yaw_deg[same] - yaw0)
    left = same[offsets < 0]
    right = same[offsets > 0]
    if len(left) == 0 or len(right) == 0:
        return yaw0
    i_left = left[np.argmax(offsets[offsets < 0])]
    i_right = right[np.argmin(offsets[offsets > 0])]
    d_left = -float(wrap_deg(windows.yaw_deg[i_left] - yaw0))
    d_right = float(wrap_deg(windows.yaw_deg[i_right] - yaw0))
    tolerance = spacing * 1.01 + 1e-9
    if d_left > tolerance or d_right > tolerance:
        return yaw0
    y_left, y_centre, y_right = scores[i_left], scores[index], scores[i_right]
    if not np.isfinite([y_left, y_centre, y_right]).all():
        return yaw0
    vertex = parabola_vertex(d_left, y_left, y_centre, d_right, y_right)
    if vertex is None:
        return yaw0
    return float(wrap_deg(yaw0 + float(np.clip(vertex, -spacing / 2, spacing / 2))))


def _estimate_at(index: int, scores: np.ndarray, windows: WindowSet, min_sep_deg: float) -> HeadingEstimate:
    far = angular_distance_deg(windows.yaw_deg, windows.yaw_deg[index]) >= min_sep_deg
    score = float(scores[index])
    # With no window far enough away to compare with, the margin is over a score of 0.
    rival = float(scores[far].max()) if far.any() else 0.0
    return HeadingEstimate(
        yaw_deg=_refine_yaw(index, scores, windows),
        fov_deg=float(windows.fov_deg[index]),
        score=score,
        margin=score - rival,
        window_index=int(index),
    )


def estimate_heading(
    scores: np.ndarray, windows: WindowSet, min_sep_deg: float = DEFAULT_MIN_SEP_DEG
) -> HeadingEstimate:
    """The best window's heading, parabola-refined among its same-FOV neighbours, with the
    score margin over the best window at least ``min_sep_deg`` away (``margin``)."""
    scores = _check(scores, windows)
    return _estimate_at(int(np.argmax(scores)), scores, windows, min_sep_deg)


def candidate_yaws(
    scores: np.ndarray, windows: WindowSet, n: int = 3, min_sep_deg: float = DEFAULT_MIN_SEP_DEG
) -> list[HeadingEstimate]:
    """Up to ``n`` distinct headings, best first: greedily the best window, then the best one
    at least ``min_sep_deg`` (yaw) from every heading taken so far, each refined."""
    scores = _check(scores, windows)
    if n < 1:
        return []
    free = np.isfinite(scores)
    out: list[HeadingEstimate] = []
    while len(out) < n and free.any():
        index = int(np.argmax(np.where(free, scores, -np.inf)))
        out.append(_estimate_at(index, scores, windows, min_sep_deg))
        free &= angular_distance_deg(windows.yaw_deg, windows.yaw_deg[index]) >= min_sep_deg
    return out
