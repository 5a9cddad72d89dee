"""XMFnet's image encoder: a ResNet18 trunk through layer3 with torchvision's parameter names.

image (B, 3, H, W) in [0, 1] --ImageEncoder--> image tokens (B, (image_size / 16)^2, F);
``paper``: (B, 196, 256). A torchvision resnet18 state dict loads into the trunk as it is
(:func:`load_resnet18_weights`).
"""

from __future__ import annotations

import os

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import XMFnetConfig

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


class BasicBlock(nn.Module):
    """torchvision's ResNet BasicBlock, with the same attribute (= state dict) names."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.downsample = None
        if stride != 1 or in_channels != out_channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride, bias=False), nn.BatchNorm2d(out_channels)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNetTrunk(nn.Module):
    """ResNet18 through layer3 (output stride 16), torchvision parameter names.

    (B, 3, H, W) -> (B, widths[3], H/16, W/16). With the default widths the state dict
    keys and shapes equal torchvision ``resnet18()``'s minus ``layer4.*`` and ``fc.*``.
    """

    def __init__(self, widths: tuple[int, int, int, int] = (64, 64, 128, 256), blocks: tuple[int, int, int] = (2, 2, 2)):
        super().__init__()
        w0, w1, w2, w3 = widths
        self.conv1 = nn.Conv2d(3, w0, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(w0)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = self._layer(w0, w1, blocks[0], 1)
        self.layer2 = self._layer(w1, w2, blocks[1], 2)
        self.layer3 = self._layer(w2, w3, blocks[2], 2)
        for m in self.modules():  # torchvision's initialisation
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    @staticmethod
    def _layer(cin: int, cout: int, n: int, stride: int) -> nn.Sequential:
        return nn.Sequential(BasicBlock(cin, cout, stride), *(BasicBlock(cout, cout) for _ in range(n - 1)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer3(self.layer2(self.layer1(x)))


class ImageEncoder(nn.Module):
    """Image -> tokens: resize to ``image_size``, ResNet trunk, flatten the 16x-down grid.

    (B, 3, H, W) in [0, 1] -> (B, (image_size/16)^2, F); paper: 196 tokens of 256.
    """

    def __init__(self, config: XMFnetConfig):
        super().__init__()
        self.image_size = config.image_size
        self.normalize = config.image_normalize
        self.backbone = ResNetTrunk(config.image_widths, config.image_blocks)
        width = config.image_widths[-1]
        self.proj = nn.Identity() if width == config.token_dim else nn.Linear(width, config.token_dim)
        self.register_buffer("mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """
        Args:
            image: (B, 3, H, W) float in [0, 1].
        Returns:
            (B, T, F) float tokens, row-major over the feature grid.
        """
        if image.dim() != 4 or image.shape[1] != 3:
            raise ValueError(f"expected (B, 3, H, W) images, got {tuple(image.shape)}")
        if image.shape[-2:] != (self.image_size, self.image_size):
            image = F.interpolate(image, size=(self.image_size, self.image_size), mode="bilinear",
                                  align_corners=False, antialias=True)
        if self.normalize:
            image = (image - self.mean) / self.std
        feat = self.backbone(image)  # (B, C, h, w)
        return self.proj(feat.flatten(2).transpose(1, 2))


def load_resnet18_weights(module: nn.Module, path: str | os.PathLike) -> None:
    """Load a torchvision resnet18 state dict file into a :class:`ResNetTrunk`.

    The file is read with ``torch.load(weights_only=True)``; ``layer4.*`` and ``fc.*``
    entries are dropped and the rest must match the trunk exactly (strict keys and
    shapes), so a wrong or truncated file fails loudly. Files that wrap the state dict
    as ``{"state_dict": ...}`` are accepted too.

    Args:
        module: a :class:`ResNetTrunk` built with the default resnet18 widths and blocks,
            or a module holding one, such as a multimodal :class:`xmfnet.nn.XMFnet` (its
            image backbone is loaded).
        path: file written by ``torch.save(torchvision.models.resnet18(...).state_dict())``.
    Raises:
        TypeError: ``module`` is not a ``torch.nn.Module``.
        ValueError: it holds no ResNetTrunk (a unimodal XMFnet has no image encoder) or several.
    """
    if not isinstance(module, nn.Module):
        raise TypeError(f"expected a ResNetTrunk or XMFnet, got {type(module).__name__}")
    trunks = [m for m in module.modules() if isinstance(m, ResNetTrunk)]
    if len(trunks) != 1:
        raise ValueError(f"{type(module).__name__} holds {len(trunks)} ResNet trunks, not one, to load "
                         "weights into (a unimodal XMFnet has no image encoder)")
    state = torch.load(path, map_location="cpu", weights_only=True)
    if "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    kept = {k: v for k, v in state.items() if not (k.startswith("layer4.") or k.startswith("fc."))}
    trunks[0].load_state_dict(kept, strict=True)
