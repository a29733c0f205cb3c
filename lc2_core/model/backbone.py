"""Convolutional backbones: VGG16 to conv5_3 (the paper's) and a light CPU variant.

Both take one channel (the normalised disparity domain of :mod:`lc2_core.depth`, values in
[0, 1], 0 = invalid) and return a dense local-feature map for the pooling layer.

* ``vgg16``: the 13 convolutions of VGG16 up to and including ``conv5_3`` (+ ReLU), four
  2 x 2 max-pools, 512 channels, stride 16. About 40 GFLOP on a 64 x 1024 panorama.
* ``light``: six 3 x 3 convolutions (16-32-64-64-96-64 channels), each followed by
  BatchNorm and ReLU, three max-pools, 64 channels, stride 8. About 0.21 GFLOP on a
  64 x 256 camera-FoV crop (VGG16: 10 GFLOP on the same crop), for real-time CPU use; its
  64-channel output keeps NetVLAD at 64 x 64 = 4096 dimensions.
"""

from __future__ import annotations

from torch import nn

__all__ = ["VARIANTS", "backbone_channels", "build_backbone", "conv_flops"]

# "M" = 2 x 2 max-pool; an int = 3 x 3 convolution with that many output channels.
VARIANTS: dict[str, list[int | str]] = {
    "vgg16": [64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512],
    "light": [16, "M", 32, "M", 64, 64, "M", 96, 64],
}
_BATCHNORM = {"vgg16": False, "light": True}


def build_backbone(variant: str) -> nn.Sequential:
    """The backbone of ``variant`` (``vgg16`` or ``light``) for single-channel input.

    Raises:
        KeyError: an unknown variant.
    """
    layers: list[nn.Module] = []
    channels = 1
    for item in VARIANTS[variant]:
        if item == "M":
            layers.append(nn.MaxPool2d(2, 2))
            continue
        out = int(item)
        layers.append(nn.Conv2d(channels, out, 3, padding=1, bias=not _BATCHNORM[variant]))
        if _BATCHNORM[variant]:
            layers.append(nn.BatchNorm2d(out))
        layers.append(nn.ReLU(inplace=True))
        channels = out
    return nn.Sequential(*layers)


def backbone_channels(variant: str) -> int:
    """Channels of the local-feature map of ``variant``."""
    return int([c for c in VARIANTS[variant] if c != "M"][-1])


def conv_flops(variant: str, height: int, width: int) -> float:
    """Floating-point operations (2 per multiply-add) of the backbone's convolutions."""
    flops = 0.0
    channels, h, w = 1, height, width
    for item in VARIANTS[variant]:
        if item == "M":
            h, w = h // 2, w // 2
            continue
        flops += 2.0 * h * w * channels * int(item) * 9
        channels = int(item)
    return flops
