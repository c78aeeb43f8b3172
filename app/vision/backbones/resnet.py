"""ResNet-50 (torchvision's v1.5: stride on the 3x3 conv) cut after ``layer3`` (1024 channels,
stride 16) or ``layer4`` (2048 channels, stride 32, the default). No bundled weights: conf
``weights_path`` is required.

Loads a torchvision-layout state dict (``conv1``, ``bn1``, ``layer1..4``; ``fc.*`` is ignored)
or a cnnimageretrieval-pytorch checkpoint, whose ``features`` is
``Sequential(conv1, bn1, relu, maxpool, layer1, layer2, layer3, layer4)``: ``features.0`` =
conv1, ``features.1`` = bn1, ``features.4..7`` = layer1..4.
"""

from __future__ import annotations

import re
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

_BLOCKS_PER_LAYER = (3, 4, 6, 3)
_WIDTHS = (64, 128, 256, 512)
_EXPANSION = 4
# cnnimageretrieval ``features.N`` -> torchvision name.
_CIRTORCH_NAMES = {"0": "conv1", "1": "bn1", "4": "layer1", "5": "layer2", "6": "layer3", "7": "layer4"}


class Bottleneck(nn.Module):
    """1x1 reduce -> 3x3 (stride here, v1.5) -> 1x1 expand x4, plus the (projected) shortcut."""

    def __init__(self, in_channels: int, width: int, stride: int = 1):
        super().__init__()
        out_channels = width * _EXPANSION
        self.conv1 = nn.Conv2d(in_channels, width, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, width, 3, stride=stride, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = nn.Conv2d(width, out_channels, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_channels != out_channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False),
                nn.BatchNorm2d(out_channels),
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        return self.relu(y + identity)


def _make_layer(in_channels: int, width: int, blocks: int, stride: int) -> nn.Sequential:
    layers = [Bottleneck(in_channels, width, stride)]
    layers += [Bottleneck(width * _EXPANSION, width) for _ in range(blocks - 1)]
    return nn.Sequential(*layers)


def to_torchvision_keys(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Rename cnnimageretrieval ``features.N.*`` keys to torchvision's; others unchanged.

    Only a state dict that has that layout's first bottleneck (``features.4.0.conv1.weight``)
    is renamed, so that e.g. a VGG file is reported with its own key names.
    """
    if "features.4.0.conv1.weight" not in state:
        return dict(state)
    out = {}
    for key, value in state.items():
        m = re.match(r"features\.(\d+)\.(.*)", key)
        if m and m.group(1) in _CIRTORCH_NAMES:
            key = f"{_CIRTORCH_NAMES[m.group(1)]}.{m.group(2)}"
        out[key] = value
    return out


@register_backbone
class ResNet50Backbone(Backbone):
    """``resnet50``: conf ``layer`` "layer4" (2048 ch, stride 32) or "layer3" (1024 ch,
    stride 16); ImageNet mean/std on 0..255 RGB unless the checkpoint's meta says otherwise."""

    name = "resnet50"
    default_conf: dict[str, Any] = {"weights_path": None, "layer": "layer4"}
    output_stride = 32
    out_channels = 2048
    input_mean = IMAGENET_MEAN_255
    input_std = IMAGENET_STD_255
    channel_order = "rgb"
    #: (out_channels, output_stride) of each ``layer`` choice.
    LAYERS = {"layer3": (1024, 16), "layer4": (2048, 32)}

    def _build(self, conf: dict[str, Any]) -> None:
        if conf["layer"] not in self.LAYERS:
            raise ValueError(
                f"unknown layer {conf['layer']!r} for {self.name}; valid: {sorted(self.LAYERS)}"
            )
        self.layer = conf["layer"]
        self.out_channels, self.output_stride = self.LAYERS[self.layer]
        path = require_weights_path(conf, self.name)

        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        n_layers = 4 if self.layer == "layer4" else 3
        c_in = 64
        for i in range(n_layers):
            stride = 1 if i == 0 else 2
            setattr(self, f"layer{i + 1}", _make_layer(c_in, _WIDTHS[i], _BLOCKS_PER_LAYER[i], stride))
            c_in = _WIDTHS[i] * _EXPANSION
        self.n_layers = n_layers

        state, meta = split_checkpoint(load_checkpoint(path), path)
        state = to_torchvision_keys(take_retrieval_extras(self, state, meta))
        # Not part of this cut: the classifier, and layer4 when stopping at layer3.
        dropped = ("fc.",) + (("layer4.",) if n_layers == 3 else ())
        state = {k: v for k, v in state.items() if not k.startswith(dropped)}
        load_state_dict_checked(self, state, path)

    def _forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))  # Bx3xHxW -> Bx64xH/4xW/4
        for i in range(self.n_layers):
            x = getattr(self, f"layer{i + 1}")(x)
        return x  # Bx1024xH/16xW/16 (layer3) or Bx2048xH/32xW/32 (layer4)
