"""Render-and-verify: score headings of a panorama by rendering the perspective view there and
describing it exactly like a query.

A window cut from the panorama's feature map only approximates the feature map of a real
perspective crop; a rendered view does not. That makes it a good judge between a few distinct
headings of one panorama (forward/backward confusions along a street), at a few CNN passes.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import cv2
import numpy as np

from app.vision.backbones.base import Backbone
from app.vision.pooling import Pooling
from app.vision.projection import render_perspective
from app.vision.query import query_size_px

logger = logging.getLogger(__name__)


def render_views(
    pano_image: np.ndarray,
    yaws_deg: Sequence[float],
    fov_deg: float,
    pano_width_px: int,
    size_px: tuple[int, int],
    pitch_deg: float = 0.0,
) -> np.ndarray:
    """``len(yaws) x h x w x 3`` views of ``pano_image`` as seen at ``pano_width_px`` resolution.

    The panorama is first resized to ``pano_width_px`` wide (INTER_AREA), the resolution its
    feature band was computed at, so a rendered view has the detail a query resized to the same
    scale has.
    """
    pano = np.asarray(pano_image)
    if pano.shape[1] != pano_width_px:
        pano = cv2.resize(pano, (pano_width_px, pano_width_px // 2), interpolation=cv2.INTER_AREA)
    width, height = size_px
    return np.stack(
        [render_perspective(pano, float(y), pitch_deg, fov_deg, width, height) for y in yaws_deg]
    )


def describe_views(views: np.ndarray, backbone: Backbone, pooling: Pooling) -> np.ndarray:
    """``B x h x w x 3`` views -> ``(B, K)`` descriptors, pooled like a query, ONE backbone call."""
    fmaps = backbone.feature_maps(views)  # B x K x h x w
    return np.stack([pooling.pool_map(f) for f in fmaps]).astype(np.float32)


def cosine_to(query_descriptor: np.ndarray, descriptors: np.ndarray) -> np.ndarray:
    """Cosine of each row of ``descriptors`` (L2-normalised) with ``query_descriptor``."""
    q = np.asarray(query_descriptor, dtype=np.float32).reshape(-1)
    q = q / max(float(np.linalg.norm(q)), 1e-12)
    return (np.asarray(descriptors, dtype=np.float32) @ q).astype(np.float32)


def verify_by_rendering(
    query_descriptor: np.ndarray,
    pano_image: np.ndarray,
    yaws_deg: Sequence[float],
    fov_deg: float,
    backbone: Backbone,
    pooling: Pooling,
    pano_width_px: int,
    pitch_deg: float = 0.0,
    aspect: float = 4 / 3,
    size_px: tuple[int, int] | None = None,
) -> np.ndarray:
    """Cosine score ``(len(yaws),)`` of ``query_descriptor`` with the view rendered at each yaw.

    Views are rendered at the size a query of ``fov_deg`` and ``aspect`` (width / height) is
    resized to (``query_size_px``), or at ``size_px`` ``(width, height)`` when given (the
    query's own size), and described in ONE batched backbone call. ``query_descriptor`` must
    be the raw pooled descriptor (not whitened), like the rendered ones.
    """
    yaws = [float(y) for y in yaws_deg]
    if not yaws:
        return np.zeros(0, dtype=np.float32)
    if size_px is None:
        size_px = query_size_px(fov_deg, aspect * 1000.0, 1000.0, pano_width_px, backbone.output_stride)
    views = render_views(pano_image, yaws, fov_deg, pano_width_px, size_px, pitch_deg)
    return cosine_to(query_descriptor, describe_views(views, backbone, pooling))
