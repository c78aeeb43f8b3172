"""The base class every backbone shares (hloc style: ``default_conf`` merged under the
caller's conf) and the registry that resolves a backbone by name."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn


class Backbone(nn.Module):
    """A CNN that turns an RGB image into its last conv feature map.

    Subclasses set ``name``, ``default_conf``, ``output_stride`` and ``out_channels``; they
    implement ``_build(conf)`` (create modules, load weights) and ``_forward(x)``.
    Input height and width must be multiples of ``output_stride``; the map is then exactly
    ``H / stride x W / stride``.
    """

    name: ClassVar[str] = ""
    default_conf: ClassVar[dict[str, Any]] = {}
    output_stride: int = 32
    out_channels: int = 0
    #: Preprocessing, applied to float RGB in [0, 255]: (x - mean) / std per channel.
    input_mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    input_std: tuple[float, float, float] = (1.0, 1.0, 1.0)
    #: "rgb" or "bgr": channel order the weights expect.
    channel_order: str = "rgb"

    def __init__(self, conf: dict[str, Any] | None = None):
        super().__init__()
        unknown = set(conf or {}) - set(self.default_conf)
        if unknown:
            raise ValueError(
                f"unknown option(s) {sorted(unknown)} for backbone {self.name!r}; "
                f"valid: {sorted(self.default_conf)}"
            )
        self.conf = {**self.default_conf, **(conf or {})}
        self._build(self.conf)
        self.eval()

    def _build(self, conf: dict[str, Any]) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _forward(self, x: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``B x 3 x H x W`` preprocessed -> ``B x K x H/stride x W/stride``."""
        return self._forward(x)

    @property
    def device(self) -> torch.device:
        for p in self.parameters():
            return p.device
        return torch.device("cpu")

    def preprocess(self, images: np.ndarray) -> torch.Tensor:
        """``[B x] H x W x 3`` uint8 RGB -> ``B x 3 x H x W`` float tensor on the model's device."""
        arr = np.asarray(images)
        if arr.ndim == 3:
            arr = arr[None]
        if arr.ndim != 4 or arr.shape[-1] != 3:
            raise ValueError(f"expected [B x] H x W x 3 RGB images, got shape {arr.shape}")
        if self.channel_order == "bgr":
            arr = arr[..., ::-1]
        x = torch.from_numpy(np.ascontiguousarray(arr)).to(self.device, torch.float32)
        x = x.permute(0, 3, 1, 2)  # BxHxWx3 -> Bx3xHxW
        mean = torch.tensor(self.input_mean, device=x.device).view(1, 3, 1, 1)
        std = torch.tensor(self.input_std, device=x.device).view(1, 3, 1, 1)
        return (x - mean) / std

    @torch.inference_mode()
    def feature_maps(self, images: np.ndarray) -> np.ndarray:
        """``[B x] H x W x 3`` uint8 RGB -> ``B x K x H' x W'`` float32 numpy."""
        return self.forward(self.preprocess(images)).float().cpu().numpy()

    def feature_map(self, image: np.ndarray) -> np.ndarray:
        """``H x W x 3`` uint8 RGB -> ``K x H' x W'`` float32 numpy."""
        return self.feature_maps(image[None])[0]


BACKBONES: dict[str, type[Backbone]] = {}


def register_backbone(cls: type[Backbone]) -> type[Backbone]:
    """Class decorator: make ``cls`` available under ``cls.name``."""
    if not cls.name or cls.name in BACKBONES:
        raise ValueError(f"backbone name {cls.name!r} is empty or already registered")
    BACKBONES[cls.name] = cls
    return cls


def create_backbone(name: str, conf: dict[str, Any] | None = None, device: str = "cpu") -> Backbone:
    """Instantiate the backbone registered as ``name`` (eval mode, on ``device``)."""
    from app.vision import backbones as _  # noqa: F401  (registers the built-in backbones)

    try:
        cls = BACKBONES[name]
    except KeyError:
        raise ValueError(
            f"unknown backbone {name!r}; valid names: {', '.join(sorted(BACKBONES))}"
        ) from None
    return cls(conf).to(device).eval()
