"""``tiny-test``: a tiny deterministic random-weight conv net, FOR TESTS ONLY.

Five 3x3 stride-2 convolutions with fixed random filters (seeded, He-scaled) and ReLU, no batch
norm and no weights file: output stride 32, 64 channels, a few milliseconds per image. Random
conv features are still somewhat discriminative, so API and pipeline tests can match images
without the real model. Never use it for real localisation.
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from app.exceptions import ConfigurationError
from app.vision.backbones.base import WEIGHTS_SETTING, Backbone, register_backbone

_CHANNELS = (3, 8, 16, 32, 64, 64)


@register_backbone
class TinyTestBackbone(Backbone):
    """Fixed random filters from ``torch.Generator().manual_seed(conf["seed"])``; the same seed
    gives the same weights on every machine. conf ``weights_path`` exists only so callers can
    pass it uniformly; it must be None."""

    name = "tiny-test"
    default_conf: dict[str, Any] = {"seed": 0, "weights_path": None}
    output_stride = 32
    out_channels = _CHANNELS[-1]
    input_mean = (127.5, 127.5, 127.5)
    input_std = (64.0, 64.0, 64.0)
    channel_order = "rgb"

    def _build(self, conf: dict[str, Any]) -> None:
        if conf["weights_path"] is not None:
            raise ConfigurationError(
                f"backbone 'tiny-test' (tests only) takes no weights file, got "
                f"{str(conf['weights_path'])!r}; unset {WEIGHTS_SETTING}"
            )
        gen = torch.Generator().manual_seed(int(conf["seed"]))
        self.convs = nn.ModuleList()
        for c_in, c_out in zip(_CHANNELS[:-1], _CHANNELS[1:]):
            conv = nn.Conv2d(c_in, c_out, 3, stride=2, padding=1, bias=False)
            weight = torch.randn(conv.weight.shape, generator=gen) * math.sqrt(2.0 / (c_in * 9))
            conv.weight = nn.Parameter(weight, requires_grad=False)
            self.convs.append(conv)

    def _forward(self, x: torch.Tensor) -> torch.Tensor:
        for conv in self.convs:
            x = F.relu(conv(x))  # each: H x W -> H/2 x W/2
        return x  # Bx64xH/32xW/32
