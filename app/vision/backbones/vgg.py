"""VGG16 up to conv5_3 + ReLU (no last max pool): output stride 16, 512 channels, the
paper's backbone. No bundled weights: conf ``weights_path`` is required.

Loads a torchvision-layout state dict (``features.0.weight`` ... ``features.28.bias``;
``classifier.*`` is ignored) or a cnnimageretrieval-pytorch checkpoint (``{"state_dict":
{"features.*", "whiten.*"?, "pool.p"?}, "meta": {...}}``), whose learned GeM p and input
normalisation are kept (see ``base.take_retrieval_extras``).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from app.vision.backbones.base import (
    IMAGENET_MEAN_255,
    IMAGENET_STD_255,
    Backbone,
    load_checkpoint,
    load_state_dict_checked,
    register_backbone,
    require_weights_path,
    split_checkpoint,
    take_retrieval_extras,
)

# torchvision's cfg "D": channels per conv, "M" = 2x2 max pool. The final "M" is dropped.
_VGG16_CFG = (64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512)


def vgg16_features() -> nn.Sequential:
    """``features[0:30]`` of torchvision's VGG16, with its indices (conv5_3 = 28, ReLU = 29)."""
    layers: list[nn.Module] = []
    c_in = 3
    for v in _VGG16_CFG:
        if v == "M":
            layers.append(nn.MaxPool2d(2, 2))
        else:
            layers += [nn.Conv2d(c_in, v, 3, padding=1), nn.ReLU(inplace=True)]
            c_in = v
    return nn.Sequential(*layers)


@register_backbone
class VGG16Backbone(Backbone):
    """``vgg16``: conv5_3 + ReLU, stride 16, 512 channels; ImageNet mean/std on 0..255 RGB
    unless the checkpoint's ``meta`` carries its own ``mean``/``std``."""

    name = "vgg16"
    default_conf: dict[str, Any] = {"weights_path": None}
    output_stride = 16
    out_channels = 512
    input_mean = IMAGENET_MEAN_255
    input_std = IMAGENET_STD_255
    channel_order = "rgb"

    def _build(self, conf: dict[str, Any]) -> None:
        path = require_weights_path(conf, self.name)
        self.features = vgg16_features()
        state, meta = split_checkpoint(load_checkpoint(path), path)
        state = take_retrieval_extras(self, state, meta)
        # torchvision classifier (and anything outside the kept features) is not ours.
        state = {k: v for k, v in state.items() if not k.startswith("classifier.")}
        # torchvision's features[30] (the last max pool) has no parameters: nothing to drop.
        load_state_dict_checked(self, state, path)

    def _forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.features(x)  # Bx3xHxW -> Bx512xH/16xW/16
