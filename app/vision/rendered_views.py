"""Render-and-verify: score headings of a panorama by rendering the perspective view there and
describing it exactly like a query.

A window cut from the panorama's feature map only approximates the feature map of a real
perspective crop; a rendered view does not. That makes it a good judge between a few distinct
headings of one panorama (forward/backward confusions along a street), at a few CNN passes.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import TYPE_CHECKING

import cv2
import numpy as np

from app.vision.pooling import Pooling
from app.vision.projection import render_perspective

if TYPE_CHECKING:  # a type only: the backbones load torch
    from app.vision.backbones.base import Backbone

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
