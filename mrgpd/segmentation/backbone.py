"""ResNet-50 from pre-activation bottleneck blocks, with an FPN, for torchvision's Mask R-CNN.

Pre-activation (He et al. 2016, "Identity Mappings in Deep Residual Networks"): every
step of a block is norm -> ReLU -> conv, so the residual stream between blocks is a
clean sum and never passes through a non-linearity. Where a block changes shape, its
projection shortcut reads the *pre-activated* input (the output of the block's first
norm + ReLU), as in the paper's v2 networks. Because the residual stream is never
normalised, each stage output gets its own norm + ReLU before it feeds the FPN.

The norm is GroupNorm by default (we train from scratch with batches of 2, where batch
statistics are useless; Wu & He 2018) or BatchNorm. With `weight_std`, every convolution of
the body and the FPN standardises its weights (Qiao et al. 2019; with GroupNorm, what BiT
trains small batches with), and each block's residual branch is scaled by a learnt gain
that starts at 0 (SkipInit, De & Smith 2020) instead of a zeroed last convolution, whose
standardisation would divide by zero. `in_channels` is the input's channel count
(3 for colour; see mrgpd.segmentation.inputs).
"""
from __future__ import annotations

from collections import OrderedDict
from typing import Callable

import torch
from torch import nn
from torch.nn import functional as F
from torchvision.ops import FeaturePyramidNetwork
from torchvision.ops.feature_pyramid_network import LastLevelMaxPool

NormFactory = Callable[[int], nn.Module]

#: blocks per stage of ResNet-50, and the bottleneck width of each stage
RESNET50_LAYERS = (3, 4, 6, 3)
RESNET50_WIDTHS = (64, 128, 256, 512)
EXPANSION = 4
#: bottleneck blocks per stage of the depths `segmentation.backbone_depth` takes (3 convs a block,
#: plus the stem and the classifier a classification net would have: 50 = 3 * 16 + 2)
DEPTH_LAYERS = {50: RESNET50_LAYERS, 26: (2, 2, 2, 2), 14: (1, 1, 1, 1)}


def stage_layout(depth: int, width: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """(blocks per stage, bottleneck width per stage) of a pre-activation ResNet of `depth` whose
    first stage is `width` wide (each later stage doubles it): (50, 64) is ResNet-50."""
    if depth not in DEPTH_LAYERS:
        raise ValueError(f"segmentation.backbone_depth must be one of {sorted(DEPTH_LAYERS)}, got {depth}")
    if width < 8 or width % 8:
        raise ValueError(f"segmentation.backbone_width must be a positive multiple of 8, got {width}")
    return DEPTH_LAYERS[depth], tuple(width * 2 ** i for i in range(4))


def norm_factory(kind: str, groups: int = 32) -> NormFactory:
    """A function channels -> norm module: 'group' (GroupNorm, `groups` groups) or 'batch'."""
    if kind == "group":
        return lambda channels: nn.GroupNorm(min(groups, channels), channels)
    if kind == "batch":
        return lambda channels: nn.BatchNorm2d(channels)
    raise ValueError(f"segmentation.norm must be 'group' or 'batch', got {kind!r}")


class WSConv2d(nn.Conv2d):
    """Conv2d whose weight is standardised (zero mean, unit variance per output channel) on
    every call; the stored parameter is the raw one."""

    eps = 1e-5

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        w = self.weight.float()
        var, mean = torch.var_mean(w, dim=(1, 2, 3), keepdim=True, unbiased=False)
        w = ((w - mean) * torch.rsqrt(var + self.eps)).to(self.weight.dtype)
        return F.conv2d(x, w, self.bias, self.stride, self.padding, self.dilation, self.groups)


def standardize_convs(module: nn.Module) -> nn.Module:
    """Replace every nn.Conv2d under `module` (in place) by a WSConv2d holding the same parameters."""
    for name, child in module.named_children():
        if type(child) is nn.Conv2d:
            ws = WSConv2d(child.in_channels, child.out_channels, child.kernel_size, child.stride, child.padding,
                          child.dilation, child.groups, child.bias is not None, child.padding_mode)
            ws.weight = child.weight
            if child.bias is not None:
                ws.bias = child.bias
            setattr(module, name, ws)
        else:
            standardize_convs(child)
    return module


class PreActBottleneck(nn.Module):
    """Pre-activation bottleneck: (norm, ReLU, 1x1) -> (norm, ReLU, 3x3/stride) -> (norm, ReLU, 1x1).

    Input (B, in_channels, H, W); output (B, 4*width, H/stride, W/stride). The identity
    shortcut is the raw input; a 1x1 projection (with the stride) on the pre-activated
    input replaces it only when the channel count or resolution changes.
    """

    def __init__(self, in_channels: int, width: int, stride: int, norm: NormFactory, skip_gain: bool = False) -> None:
        super().__init__()
        out_channels = width * EXPANSION
        # SkipInit's residual gain (weight standardisation only); None keeps the plain block.
        self.skip_gain = nn.Parameter(torch.zeros(())) if skip_gain else None
        self.norm1 = norm(in_channels)
        self.conv1 = nn.Conv2d(in_channels, width, 1, bias=False)
        self.norm2 = norm(width)
        self.conv2 = nn.Conv2d(width, width, 3, stride=stride, padding=1, bias=False)
        self.norm3 = norm(width)
        self.conv3 = nn.Conv2d(width, out_channels, 1, bias=False)
        self.relu = nn.ReLU(inplace=False)
        self.shortcut: nn.Module | None = None
        if stride != 1 or in_channels != out_channels:
            self.shortcut = nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pre = self.relu(self.norm1(x))
        identity = x if self.shortcut is None else self.shortcut(pre)
        out = self.conv1(pre)
        out = self.conv2(self.relu(self.norm2(out)))
        out = self.conv3(self.relu(self.norm3(out)))
        if self.skip_gain is not None:
            out = out * self.skip_gain
        return out + identity


class PreActResNetStage(nn.Module):
    """A run of bottleneck blocks; the first one carries the stride.

    `forward` returns the raw residual stream (for the next stage); `tap` gives the
    stage's norm + ReLU output for the FPN.
    """

    def __init__(self, in_channels: int, width: int, blocks: int, stride: int, norm: NormFactory,
                 skip_gain: bool = False) -> None:
        super().__init__()
        layers = [PreActBottleneck(in_channels, width, stride, norm, skip_gain)]
        layers += [PreActBottleneck(width * EXPANSION, width, 1, norm, skip_gain) for _ in range(blocks - 1)]
        self.blocks = nn.Sequential(*layers)
        self.out_norm = norm(width * EXPANSION)
        self.out_relu = nn.ReLU(inplace=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.blocks(x)

    def tap(self, x: torch.Tensor) -> torch.Tensor:
        return self.out_relu(self.out_norm(x))


class PreActResNet(nn.Module):
    """Pre-activation ResNet body (no classifier).

    Input (B,in_channels,H,W) normalised image; `forward` returns the four stage outputs C2..C5
    after each stage's final norm + ReLU, at strides 4, 8, 16, 32, with
    `stage_channels` = (256, 512, 1024, 2048) for ResNet-50.
    """

    def __init__(self, layers=RESNET50_LAYERS, widths=RESNET50_WIDTHS, norm: str = "group", in_channels: int = 3,
                 weight_std: bool = False) -> None:
        super().__init__()
        make_norm = norm_factory(norm)
        self.weight_std = weight_std
        # The stem is a plain conv -> norm -> ReLU -> max-pool, as in the v2 ImageNet networks.
        channels = widths[0]
        self.stem = nn.Sequential(OrderedDict(
            conv=nn.Conv2d(in_channels, channels, 7, stride=2, padding=3, bias=False),
            norm=make_norm(channels),
            relu=nn.ReLU(inplace=False),
            pool=nn.MaxPool2d(3, stride=2, padding=1),
        ))
        stages = []
        for i, (blocks, width) in enumerate(zip(layers, widths)):
            stages.append(PreActResNetStage(channels, width, blocks, 1 if i == 0 else 2, make_norm, weight_std))
            channels = width * EXPANSION
        self.stages = nn.ModuleList(stages)
        self.stage_channels = tuple(w * EXPANSION for w in widths)
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, (nn.GroupNorm, nn.BatchNorm2d)):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        # Start each residual branch near zero (its last norm's scale sits before conv3
        # here, so zero conv3 instead): each block begins as the identity, which is what
        # makes training a deep net from scratch stable (Goyal et al. 2017).
        # With weight standardisation the block's skip gain (0) does this instead.
        for m in self.modules():
            if isinstance(m, PreActBottleneck) and m.skip_gain is None:
                nn.init.zeros_(m.conv3.weight)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.stem(x)
        outs = []
        for stage in self.stages:
            x = stage(x)
            outs.append(stage.tap(x))
        return outs


class PreActResNetFPN(nn.Module):
    """Pre-activation ResNet (ResNet-50 by default; see stage_layout) + FPN (P2..P5 and a
    max-pooled P6), for torchvision detectors.

    Input (B,in_channels,H,W); output an OrderedDict '0','1','2','3','pool' of (B, out_channels, H/s, W/s)
    for s = 4, 8, 16, 32, 64. `out_channels` is what `torchvision.models.detection.MaskRCNN`
    reads from its backbone.
    """

    def __init__(self, norm: str = "group", out_channels: int = 256, fpn_norm: bool = True, in_channels: int = 3,
                 weight_std: bool = False, depth: int = 50, width: int = 64) -> None:
        super().__init__()
        layers, widths = stage_layout(depth, width)
        self.body = PreActResNet(layers, widths, norm=norm, in_channels=in_channels, weight_std=weight_std)
        # GroupNorm in the FPN as well when training from scratch (Wu & He 2018).
        fpn_norm_layer = norm_factory(norm) if fpn_norm else None
        self.fpn = FeaturePyramidNetwork(list(self.body.stage_channels), out_channels,
                                         extra_blocks=LastLevelMaxPool(), norm_layer=fpn_norm_layer)
        self.out_channels = out_channels
        if weight_std:
            standardize_convs(self)

    def forward(self, x: torch.Tensor) -> "OrderedDict[str, torch.Tensor]":
        feats = self.body(x)
        return self.fpn(OrderedDict((str(i), f) for i, f in enumerate(feats)))
