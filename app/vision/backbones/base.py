"""The base class every backbone shares (hloc style: ``default_conf`` merged under the
caller's conf) and the registry that resolves a backbone by name."""

from __future__ import annotations

import logging
import pickle
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from app.exceptions import ConfigurationError

logger = logging.getLogger(__name__)

#: The environment variable that sets a backbone's weights file (``Settings.backbone_weights``).
WEIGHTS_SETTING = "PANOLOC_BACKBONE_WEIGHTS"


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
    #: The GeM exponent learned with the weights (``pool.p`` of a cnnimageretrieval-pytorch
    #: checkpoint; else None): the service pools with it unless PANOLOC_GEM_P is set
    #: (`app.services.model.pooling_conf_from_settings`).
    learned_gem_p: float | None = None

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
    def dtype(self) -> torch.dtype:
        """The precision the network computes in (`create_backbone`'s ``dtype``)."""
        for p in self.parameters():
            return p.dtype
        for b in self.buffers():
            if b.is_floating_point():
                return b.dtype
        return torch.float32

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
        # uint8 to the device (a quarter of the bytes), float there.
        x = torch.from_numpy(np.ascontiguousarray(arr)).to(self.device).to(torch.float32)
        x = x.permute(0, 3, 1, 2)  # BxHxWx3 -> Bx3xHxW (a channels-last view)
        mean = torch.tensor(self.input_mean, device=x.device).view(1, 3, 1, 1)
        std = torch.tensor(self.input_std, device=x.device).view(1, 3, 1, 1)
        return (x - mean) / std

    @torch.inference_mode()
    def feature_maps(self, images: np.ndarray) -> np.ndarray:
        """``[B x] H x W x 3`` uint8 RGB -> ``B x K x H' x W'`` float32 numpy (computed in
        `dtype`)."""
        return self.forward(self.preprocess(images).to(self.dtype)).float().cpu().numpy()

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


#: Precisions a backbone may compute in (``Settings.cnn_dtype``): name -> torch dtype.
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}


def native_bfloat16(device: str = "cpu") -> bool:
    """Whether ``device`` computes bfloat16 natively: a CPU with AVX512-BF16 or AMX (PyTorch's
    own CPU probes). GPUs: False (their path is float32 until timed on one)."""
    if torch.device(device).type != "cpu":
        return False
    probes = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    return any(bool(getattr(torch.cpu, probe, lambda: False)()) for probe in probes)


def resolve_dtype(dtype: str, device: str = "cpu") -> str:
    """A `DTYPES` name for ``dtype`` (``auto``: bfloat16 where `native_bfloat16`, else float32)."""
    if dtype == "auto":
        return "bfloat16" if native_bfloat16(device) else "float32"
    if dtype not in DTYPES:
        raise ValueError(f"unknown dtype {dtype!r}; valid: auto, {', '.join(DTYPES)}")
    return dtype


# --- weights files ---------------------------------------------------------------------------


def require_weights_path(conf: dict[str, Any], backbone_name: str) -> Path:
    """``conf["weights_path"]`` as a Path; a ConfigurationError when it is not set."""
    path = conf.get("weights_path")
    if path is None or str(path) == "":
        raise ConfigurationError(
            f"backbone {backbone_name!r} has no bundled weights: set {WEIGHTS_SETTING} to a "
            "checkpoint file (torchvision or cnnimageretrieval-pytorch layout)"
        )
    return Path(path)


def load_checkpoint(path: str | Path) -> Any:
    """``torch.load`` a weights file on the CPU; a ConfigurationError naming the file and
    ``PANOLOC_BACKBONE_WEIGHTS`` when it is missing or unreadable.

    Tensors-only files load with ``weights_only=True``. cnnimageretrieval-pytorch checkpoints
    may keep numpy arrays (learned whitening) in ``meta``, which that safe loader refuses; such
    a file is then loaded with the full unpickler: it is the operator's own configured file.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigurationError(
            f"backbone weights file {str(path)!r} does not exist; set {WEIGHTS_SETTING} to an "
            "existing checkpoint file"
        )
    try:
        try:
            return torch.load(path, map_location="cpu", weights_only=True)
        except pickle.UnpicklingError:
            logger.warning(
                "weights file %s holds non-tensor objects; loading it with the full unpickler",
                path,
            )
            return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # any failure to read or unpickle is a configuration problem
        raise ConfigurationError(
            f"backbone weights file {str(path)!r} is not a readable torch checkpoint "
            f"({type(exc).__name__}: {exc}); set {WEIGHTS_SETTING} to a valid file"
        ) from exc


def split_checkpoint(obj: Any, path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """A loaded checkpoint -> ``(state_dict, meta)``.

    Accepts a plain state dict (torchvision layout), a cnnimageretrieval-pytorch checkpoint
    (``{"state_dict": ..., "meta": {...}}``) or ``{"model": state_dict}``. A ``module.`` prefix
    (nn.DataParallel) is stripped.
    """
    meta: dict[str, Any] = {}
    if isinstance(obj, Mapping) and "state_dict" in obj and isinstance(obj["state_dict"], Mapping):
        meta = dict(obj.get("meta") or {})
        obj = obj["state_dict"]
    elif isinstance(obj, Mapping) and "model" in obj and isinstance(obj["model"], Mapping):
        obj = obj["model"]
    if not isinstance(obj, Mapping) or not all(torch.is_tensor(v) for v in obj.values()):
        raise ConfigurationError(
            f"backbone weights file {str(path)!r} does not hold a state dict of tensors; "
            f"set {WEIGHTS_SETTING} to a torchvision or cnnimageretrieval-pytorch checkpoint"
        )
    state = {k.removeprefix("module."): v for k, v in obj.items()}
    return state, meta


def load_state_dict_checked(
    module: nn.Module, state_dict: Mapping[str, torch.Tensor], path: str | Path | None
) -> None:
    """``module.load_state_dict(state_dict, strict=True)``; a mismatch (keys or shapes)
    becomes a ConfigurationError that lists the missing and unexpected keys."""
    source = "bundled weights" if path is None else f"weights file {str(path)!r}"
    own = module.state_dict()
    missing = sorted(set(own) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(own))
    wrong_shape = sorted(
        f"{k}: file {tuple(state_dict[k].shape)} vs model {tuple(own[k].shape)}"
        for k in set(own) & set(state_dict)
        if tuple(own[k].shape) != tuple(state_dict[k].shape)
    )
    if missing or unexpected or wrong_shape:
        def listing(keys: list[str]) -> str:
            head = ", ".join(keys[:12])
            return f"{len(keys)} [{head}{', ...' if len(keys) > 12 else ''}]"

        problems = [
            f"{label} {listing(keys)}"
            for label, keys in (("missing keys", missing), ("unexpected keys", unexpected),
                                ("shape mismatches", wrong_shape))
            if keys
        ]
        raise ConfigurationError(
            f"{source} does not fit {type(module).__name__}: {'; '.join(problems)}; "
            f"set {WEIGHTS_SETTING} to a checkpoint of this architecture"
        )
    module.load_state_dict(state_dict, strict=True)


IMAGENET_MEAN_255 = (0.485 * 255, 0.456 * 255, 0.406 * 255)
IMAGENET_STD_255 = (0.229 * 255, 0.224 * 255, 0.225 * 255)
# Parameter prefixes of cnnimageretrieval-pytorch's ImageRetrievalNet besides ``features``.
_RETRIEVAL_EXTRA_PREFIXES = ("whiten.", "lwhiten.", "pool.", "rpool.")


def take_retrieval_extras(
    backbone: Backbone, state: dict[str, torch.Tensor], meta: dict[str, Any]
) -> dict[str, torch.Tensor]:
    """Take the non-backbone parts of a cnnimageretrieval-pytorch checkpoint out of its state
    dict and return the rest.

    Sets ``learned_gem_p`` (``pool.p``, one value) and, when ``meta`` has ``mean``/``std`` (on
    0..1 in that code base), ``input_mean``/``input_std``. The checkpoint's learned whitening
    (``whiten.*``, ``meta["Lw"]``) is not used: the service learns its own from the database
    (``PANOLOC_WHITENING``), which its windows and queries are compared in.
    """
    extras = {k: v for k, v in state.items() if k.startswith(_RETRIEVAL_EXTRA_PREFIXES)}
    state = {k: v for k, v in state.items() if k not in extras}
    if meta:
        for attr, key in (("input_mean", "mean"), ("input_std", "std")):
            values = meta.get(key)
            if values is not None:
                vals = [float(v) for v in values]
                if len(vals) != 3:
                    raise ConfigurationError(
                        f"checkpoint meta {key!r} must have 3 values, got {vals}; "
                        f"set {WEIGHTS_SETTING} to a valid checkpoint"
                    )
                scale = 255.0 if max(vals) <= 1.0 else 1.0  # cirtorch stores them for 0..1
                setattr(backbone, attr, tuple(v * scale for v in vals))
    p = extras.get("pool.p")
    if p is not None and p.numel() == 1:
        backbone.learned_gem_p = float(p.item())
    if extras:
        logger.info("checkpoint extras of %s: %s (learned GeM p: %s)", backbone.name,
                    sorted(extras), backbone.learned_gem_p)
    return state
