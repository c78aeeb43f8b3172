"""The checks a query photo passes before any pixel is decoded (`app.services.search.locate`):
its shape and size at the panoramas' scale (422), the memory its decode would take (413), and
the bytes it holds reserved from the memory budget (`app.services.admission`)."""

from __future__ import annotations

import math
from contextlib import AbstractContextManager, nullcontext

from app.core.config import Settings
from app.exceptions import InvalidInputError, PayloadTooLargeError
from app.services.admission import MIB, QueryGate
from app.vision.imageio import ImageInfo
from app.vision.query import query_size_px


def check_query_shape(settings: Settings, width: int, height: int, fov_deg: float | None = None,
                      pano_width_px: int = 0, stride: int = 1) -> None:
    """422 for a photo (``width x height`` as displayed) whose aspect passes
    ``max_query_aspect``, or, given its ``fov_deg``, whose size at the panoramas' scale
    (`app.vision.query.query_size_px`) passes ``max_query_resized_pixels``."""
    long_side, short_side = max(width, height), max(1, min(width, height))
    if long_side / short_side > settings.max_query_aspect:
        raise InvalidInputError(
            f"the photo is {width}x{height} pixels, an aspect ratio of "
            f"{long_side / short_side:.1f}:1; at most {settings.max_query_aspect:g}:1 is "
            "accepted (setting PANOLOC_MAX_QUERY_ASPECT): crop it to the part that matters",
            field="image",
        )
    if fov_deg is None:
        return
    resized_w, resized_h = query_size_px(fov_deg, width, height, pano_width_px, stride)
    if resized_w * resized_h > settings.max_query_resized_pixels:
        raise InvalidInputError(
            f"at the panoramas' scale this {width}x{height} photo with a {fov_deg:g}° FOV "
            f"would be {resized_w}x{resized_h} = {resized_w * resized_h} pixels, more than "
            f"{settings.max_query_resized_pixels} (setting PANOLOC_MAX_QUERY_RESIZED_PIXELS); "
            "crop it, or give a smaller fov_deg if the photo's is smaller",
            field="image",
        )


def check_decode_bytes(settings: Settings, info: ImageInfo, decode_bytes: int) -> None:
    """413 for a photo whose decode would hold more than ``max_query_decode_mb`` (only formats
    that cannot be decoded at reduced scale get near it: WebP, interlaced or 16-bit RGB PNG)."""
    limit_bytes = settings.max_query_decode_mb * MIB
    if decode_bytes > limit_bytes:
        raise PayloadTooLargeError(
            f"decoding this {info.width}x{info.height} {info.format} photo would take about "
            f"{math.ceil(decode_bytes / MIB)} MB, more than {settings.max_query_decode_mb} MB "
            "(setting PANOLOC_MAX_QUERY_DECODE_MB): a WebP (or an interlaced or 16-bit RGB "
            "PNG) is decoded at full size; send it as a JPEG or an 8-bit PNG, or smaller",
            limit=limit_bytes, actual=decode_bytes,
        )


#: Bytes per pixel of the decoded photo that a query holds beyond the decode: the RGB
#: resized for the CNN and the local features, their float tensors (4 bytes a channel).
QUERY_WORK_BYTES_PER_PX = 3 * (1 + 4) + 4


def query_work_bytes(decode_size: tuple[int, int]) -> int:
    return decode_size[0] * decode_size[1] * QUERY_WORK_BYTES_PER_PX


def reserve(gate: QueryGate | None, nbytes: int) -> AbstractContextManager[None]:
    return gate.reserve(nbytes) if gate is not None else nullcontext()
