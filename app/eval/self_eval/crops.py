"""The self-evaluation's query crops: perspective views of a stored panorama, perturbed as
the sanity set's queries are.

Each crop is `app.eval.make_queries.render_queries_for_panorama`'s (random yaw, pitch within
±``MAX_PITCH_DEG``, horizontal FOV uniform in 60-100°, aspect 4:3, then its photometric
change: gamma, colour cast, blur, noise, JPEG), with every draw from
``numpy.random.default_rng([seed, panorama_id, crop])``: a panorama's crops do not depend on
the sample or the order, and the two widths (``WIDTHS_PX``) show the same views.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.eval.dataset import PanoramaRecord
from app.eval.make_queries import QueryRenderConfig, render_queries_for_panorama
from app.vision.imageio import decode_image

#: Crop widths (px): the phone-thumbnail and the photo sizes of the cross-capture benchmark.
WIDTHS_PX = (250, 640)
#: The self-evaluation's pitch range (degrees, either way): photos are held near level.
MAX_PITCH_DEG = 5.0
#: A decoded crop is at most 640 x 480: far below any limit.
_CROP_MAX_PIXELS = 1 << 24


@dataclass(frozen=True)
class Crop:
    """One query crop: ``index`` among its panorama's crops of this width, the view drawn
    (degrees, panorama-relative yaw) and the decoded RGB after the photometric change."""

    index: int
    width_px: int
    fov_deg: float
    yaw_deg: float
    pitch_deg: float
    rgb: np.ndarray  # H x W x 3 uint8


def render_crops(pano_rgb: np.ndarray, panorama_id: int, crops_per_size: int, seed: int,
                 widths_px: tuple[int, ...] = WIDTHS_PX) -> list[Crop]:
    """``crops_per_size`` crops of ``pano_rgb`` (the stored panorama, ``H x 2H x 3``) at each
    width of ``widths_px``, width by width."""
    record = PanoramaRecord(path=Path(f"panorama-{panorama_id}"), lat=0.0, lon=0.0)
    crops = []
    for width in widths_px:
        config = QueryRenderConfig(n_per_pano=crops_per_size, seed=seed, width_px=width,
                                   max_pitch_deg=MAX_PITCH_DEG)
        rendered = render_queries_for_panorama(pano_rgb, record, panorama_id, config)
        for j, (query, jpeg) in enumerate(rendered):
            crops.append(Crop(
                index=j, width_px=width, fov_deg=query.fov_deg, yaw_deg=query.yaw_deg,
                pitch_deg=query.pitch_deg, rgb=decode_image(jpeg, _CROP_MAX_PIXELS).rgb,
            ))
    return crops
