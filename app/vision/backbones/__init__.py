"""CNN backbones, registered by name: ``create_backbone("efficientnet-lite0")``.

Importing this package registers the built-in ones: ``efficientnet-lite0`` (bundled ImageNet
weights, the default), ``vgg16`` and ``resnet50`` (weights file required) and ``tiny-test``
(random weights, for tests only); `create_backbone` lives here, above them, so that asking for
one by name always finds them registered.
"""

from __future__ import annotations

from typing import Any

from app.vision.backbones import efficientnet_lite, resnet, tiny, vgg  # noqa: F401  (register)
from app.vision.backbones.base import BACKBONES, DTYPES, Backbone, register_backbone, resolve_dtype

__all__ = ["BACKBONES", "Backbone", "create_backbone", "register_backbone"]


def create_backbone(name: str, conf: dict[str, Any] | None = None, device: str = "cpu",
                    dtype: str = "float32") -> Backbone:
    """Instantiate the backbone registered as ``name`` (eval mode, on ``device``, its
    weights and computation in ``dtype``: a `DTYPES` name or ``auto``, `resolve_dtype`).
    bfloat16 keeps float32's range with an 8-bit mantissa: on a CPU with AVX512-BF16 or AMX,
    oneDNN runs the convolutions ~1.7x faster (the bundled Lite0 on a panorama band: 261 vs
    437 ms), its windows with a cosine of 0.9995 with float32's (median; bench/cnn_dtype.py);
    elsewhere oneDNN emulates it (not timed here)."""
    dtype = resolve_dtype(dtype, device)
    try:
        cls = BACKBONES[name]
    except KeyError:
        raise ValueError(
            f"unknown backbone {name!r}; valid names: {', '.join(sorted(BACKBONES))}"
        ) from None
    return cls(conf).to(device=device, dtype=DTYPES[dtype]).eval()
