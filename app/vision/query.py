"""The query photo's descriptor, at the panorama's scale.

A photo of horizontal FOV ``f`` is resized so that its pixels per degree equal the resized
panorama's: ``width = f / 360 * pano_width_px`` (its height keeps the aspect), both rounded to
multiples of the backbone stride. Its feature map is then as many cells wide as the window of
FOV ``f`` on the panorama's map, and pooled the same way (``pooling.pool_map``).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from app.exceptions import InvalidInputError
from app.vision.local.features import QueryLocalFeatures
from app.vision.pooling import Pooling

if TYPE_CHECKING:  # a type only: the backbones load torch (Settings import ranking, and so this)
    from app.vision.backbones.base import Backbone

logger = logging.getLogger(__name__)

#: EXIF FOVs outside this range (degrees) are treated as absent: a fisheye or a broken tag.
EXIF_FOV_RANGE_DEG = (10.0, 150.0)
#: The FOV assumed when neither the request nor EXIF gives one (``Settings`` default too).
DEFAULT_QUERY_FOV_DEG = 90.0


@dataclass
class QueryFeatures:
    """A described query: ``descriptor (K,)`` L2-normalised (NOT whitened), ``fmap (K x h x
    w)``, the ``fov_deg`` it was resized for and where that came from (``fov_source``:
    "request", "exif" or "default", see `choose_fov`), and its ``size_px`` ``(width,
    height)`` after the resize. ``local``: its local features (SIFT bearings) for the
    geometric verification stage, None when they were not extracted (verification off)."""

    descriptor: np.ndarray
    fmap: np.ndarray
    fov_deg: float
    fov_source: str
    size_px: tuple[int, int]
    #: The descriptor in the space of the windows it is ranked against, set by whoever put
    #: the windows there (a whitened index: ``PanoramaIndex.to_search_space``); None: the
    #: windows are raw and so is ``descriptor``. Rendered views are always compared raw.
    search_descriptor: np.ndarray | None = None
    local: QueryLocalFeatures | None = None

    @property
    def fov_known(self) -> bool:
        """True when the FOV came from the request or the photo's EXIF, not the default."""
        return self.fov_source != "default"

    @property
    def window_descriptor(self) -> np.ndarray:
        """What the candidates' windows are compared with (see ``search_descriptor``)."""
        return self.descriptor if self.search_descriptor is None else self.search_descriptor


def choose_fov(
    request_fov_deg: float | None,
    exif_fov_deg: float | None,
    default_fov_deg: float = DEFAULT_QUERY_FOV_DEG,
) -> tuple[float, str]:
    """The query's horizontal FOV and its source: the request's value, else EXIF, else default.

    A request FOV outside (0, 180) is an ``InvalidInputError`` on field ``fov_deg``; an EXIF
    FOV outside ``EXIF_FOV_RANGE_DEG`` is ignored (logged).
    """
    if request_fov_deg is not None:
        fov = float(request_fov_deg)
        if not (math.isfinite(fov) and 0 < fov < 180):
            raise InvalidInputError(
                f"fov_deg must be a horizontal field of view in (0, 180) degrees, got {request_fov_deg}",
                field="fov_deg",
            )
        return fov, "request"
    if exif_fov_deg is not None:
        lo, hi = EXIF_FOV_RANGE_DEG
        if lo <= exif_fov_deg <= hi:
            return float(exif_fov_deg), "exif"
        logger.info("ignoring EXIF FOV %.1f° outside [%g, %g]", exif_fov_deg, lo, hi)
    return float(default_fov_deg), "default"


def query_size_px(
    fov_deg: float, image_w: int, image_h: int, pano_width_px: int, stride: int
) -> tuple[int, int]:
    """``(width, height)`` at the panorama's pixels per degree, multiples of ``stride`` (>= 1 cell).

    The height follows from the exact (unrounded) width so the aspect is kept as well as the
    rounding allows.
    """
    if image_w < 1 or image_h < 1:
        raise InvalidInputError(f"query image of {image_w}x{image_h} pixels is empty", field="image")
    if not 0 < fov_deg < 360:
        raise ValueError(f"fov_deg must be in (0, 360), got {fov_deg}")
    width_exact = fov_deg / 360.0 * pano_width_px
    height_exact = width_exact * image_h / image_w
    width = max(1, int(round(width_exact / stride))) * stride
    height = max(1, int(round(height_exact / stride))) * stride
    return width, height


def resize_to(image: np.ndarray, size_px: tuple[int, int]) -> np.ndarray:
    """Resize to ``(width, height)``: INTER_AREA when shrinking, INTER_LINEAR when enlarging."""
    width, height = size_px
    if image.shape[1] == width and image.shape[0] == height:
        return image
    shrinking = width * height < image.shape[0] * image.shape[1]
    interp = cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR
    return cv2.resize(image, (width, height), interpolation=interp)


def describe_query(
    image: np.ndarray,
    backbone: Backbone,
    pooling: Pooling,
    fov_deg: float,
    pano_width_px: int,
    fov_source: str = "request",
) -> QueryFeatures:
    """Resize ``image`` (``H x W x 3`` uint8 RGB) to the panorama's scale, run the backbone, pool."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise InvalidInputError(f"expected an H x W x 3 RGB image, got shape {image.shape}", field="image")
    size = query_size_px(fov_deg, image.shape[1], image.shape[0], pano_width_px, backbone.output_stride)
    resized = resize_to(image, size)
    fmap = backbone.feature_map(np.ascontiguousarray(resized))  # K x h x w
    descriptor = pooling.pool_map(fmap)
    return QueryFeatures(
        descriptor=descriptor.astype(np.float32),
        fmap=fmap,
        fov_deg=float(fov_deg),
        fov_source=fov_source,
        size_px=size,
    )
