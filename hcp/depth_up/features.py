"""Propagation on semantics (PSS): a ResNet-18-like encoder of the (d̂, σ̂) maps, and fusion."""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional

__all__ = ["DepthFeatureEncoder", "fuse_depth_features", "parameter_count"]

_STAGE_STRIDES = (1, 2, 2, 2)  # after the stride-4 stem: output strides 4, 8, 16, 32


def parameter_count(module: nn.Module, trainable_only: bool = False) -> int:
    """Number of scalar parameters of a module (all, or only those with ``requires_grad``).

    Examples
    --------
    >>> from torch import nn
    >>> parameter_count(nn.Linear(3, 2))
    8
    """
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


class _BasicBlock(nn.Module):
    """ResNet basic block: two 3x3 conv-BN, identity (or 1x1 conv-BN) shortcut, ReLU."""

    def __init__(self, in_channels: int, out_channels: int, stride: int, dilation: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(
            in_channels, out_channels, 3, stride, padding=dilation, dilation=dilation, bias=False
        )
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.conv2 = nn.Conv2d(
            out_channels, out_channels, 3, 1, padding=dilation, dilation=dilation, bias=False
        )
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.shortcut = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride, bias=False),
                nn.BatchNorm2d(out_channels),
            )

    def forward(self, x: Tensor) -> Tensor:
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + self.shortcut(x))


class DepthFeatureEncoder(nn.Module):
    """ResNet-18-like 2D backbone that turns the stacked ``(d̂, σ̂)`` maps into features F_D.

    Stem (7x7 conv stride 2, BN, ReLU, 3x3 max-pool stride 2), four stages of two basic blocks
    with ``base_channels x (1, 2, 4, 8)`` channels, then an optional 1x1 projection to
    ``out_channels``. ``output_stride`` 32 is the plain ResNet; 16, 8 and 4 replace the
    strides of the last stages by dilation (same parameters, finer output), so F_D can match
    the stride of an image backbone's feature map F_I.

    Parameters
    ----------
    in_channels : int
        Input channels: 2 for ``torch.stack([mean, sigma], 1)``.
    base_channels : int
        Width of the first stage (64 in ResNet-18).
    out_channels : int or None
        Channels of F_D after the 1x1 projection; None keeps ``8 * base_channels``.
    output_stride : int
        One of 4, 8, 16, 32.

    Notes
    -----
    Invalid depth pixels (0, NaN) should be replaced (e.g. by 0) before encoding. Scale
    the maps to order-one values (e.g. depth / 10 m) for faster training; the first BN layer
    then sees well-conditioned inputs.

    Examples
    --------
    >>> import torch
    >>> encoder = DepthFeatureEncoder(out_channels=32, output_stride=8)
    >>> maps = torch.rand(1, 2, 64, 96)
    >>> tuple(encoder(maps).shape)
    (1, 32, 8, 12)
    """

    def __init__(
        self,
        in_channels: int = 2,
        base_channels: int = 64,
        out_channels: int | None = 128,
        output_stride: int = 16,
    ) -> None:
        super().__init__()
        for name, value in (("in_channels", in_channels), ("base_channels", base_channels)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected a positive integer, got {value!r}")
        if out_channels is not None and (
            isinstance(out_channels, bool) or not isinstance(out_channels, int) or out_channels < 1
        ):
            raise ValueError(
                f"out_channels: expected a positive integer or None, got {out_channels!r}"
            )
        if output_stride not in (4, 8, 16, 32):
            raise ValueError(f"output_stride: expected 4, 8, 16 or 32, got {output_stride!r}")
        self.output_stride = output_stride
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, base_channels, 7, 2, padding=3, bias=False),
            nn.BatchNorm2d(base_channels),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2, padding=1),
        )
        stages = []
        channels, stride_so_far, dilation = base_channels, 4, 1
        for index, stage_stride in enumerate(_STAGE_STRIDES):
            width = base_channels * 2**index
            previous_dilation = dilation
            if stride_so_far * stage_stride > output_stride:
                dilation *= stage_stride  # keep the resolution, widen the receptive field
                stage_stride = 1
            else:
                stride_so_far *= stage_stride
            stages.append(
                nn.Sequential(
                    _BasicBlock(channels, width, stage_stride, previous_dilation),
                    _BasicBlock(width, width, 1, dilation),
                )
            )
            channels = width
        self.stages = nn.Sequential(*stages)
        self.feature_channels = channels
        self.projection: nn.Module = (
            nn.Identity() if out_channels is None else nn.Conv2d(channels, out_channels, 1)
        )
        self.out_channels = channels if out_channels is None else out_channels
        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, maps: Tensor) -> Tensor:
        """Encode ``(B, in_channels, H, W)`` maps to ``(B, out_channels, ⌈H/s⌉, ⌈W/s⌉)``."""
        if maps.ndim != 4:
            raise ValueError(f"maps: expected shape (B, C, H, W), got {tuple(maps.shape)}")
        return self.projection(self.stages(self.stem(maps)))


def fuse_depth_features(image_features: Tensor, depth_features: Tensor) -> Tensor:
    """Concatenate image features F_I and depth features F_D along channels (PSS).

    F_D is resized bilinearly to F_I's spatial size when they differ.

    Examples
    --------
    >>> import torch
    >>> fused = fuse_depth_features(torch.zeros(2, 8, 12, 20), torch.ones(2, 4, 6, 10))
    >>> tuple(fused.shape), float(fused[:, 8:].mean())
    ((2, 12, 12, 20), 1.0)
    """
    for name, value in (("image_features", image_features), ("depth_features", depth_features)):
        if not isinstance(value, Tensor):
            raise TypeError(f"{name}: expected a torch.Tensor, got {type(value).__name__}")
        if value.ndim != 4:
            raise ValueError(f"{name}: expected shape (B, C, H, W), got {tuple(value.shape)}")
    if depth_features.shape[0] != image_features.shape[0]:
        raise ValueError(
            f"depth_features: batch size {depth_features.shape[0]} does not match "
            f"image_features batch size {image_features.shape[0]}"
        )
    if depth_features.shape[-2:] != image_features.shape[-2:]:
        depth_features = functional.interpolate(
            depth_features, size=image_features.shape[-2:], mode="bilinear", align_corners=False
        )
    return torch.cat([image_features, depth_features.to(image_features.dtype)], 1)
