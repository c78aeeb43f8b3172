"""CNN backbones, registered by name: ``create_backbone("efficientnet-lite0")``.

Importing this package registers the built-in ones: ``efficientnet-lite0`` (bundled ImageNet
weights, the default), ``vgg16`` and ``resnet50`` (weights file required) and ``tiny-test``
(random weights, for tests only).
"""

from app.vision.backbones.base import BACKBONES, Backbone, create_backbone, register_backbone
from app.vision.backbones import efficientnet_lite, resnet, tiny, vgg  # noqa: F401  (register)

__all__ = ["BACKBONES", "Backbone", "create_backbone", "register_backbone"]
