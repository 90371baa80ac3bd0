"""A small image backbone and feature pyramid, written here because nothing pretrained can be downloaded."""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F


def _conv3x3(c_in: int, c_out: int, *, stride: int = 1, bias: bool, depthwise: bool) -> nn.Module:
    """A 3 x 3 convolution, or with ``depthwise`` (and more than 3 input channels) a depthwise 3 x 3 then a
    pointwise 1 x 1: 1 / c_out + 1 / 9 of the multiply-adds (the bias, if any, on the pointwise one)."""
    if not depthwise or c_in <= 3:
        return nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=bias)
    return nn.Sequential(nn.Conv2d(c_in, c_in, 3, stride=stride, padding=1, groups=c_in, bias=False),
                         nn.Conv2d(c_in, c_out, 1, bias=bias))


def _conv(c_in: int, c_out: int, *, stride: int, depthwise: bool) -> nn.Sequential:
    return nn.Sequential(
        _conv3x3(c_in, c_out, stride=stride, bias=False, depthwise=depthwise),
        nn.GroupNorm(min(8, c_out), c_out),
        nn.ReLU(inplace=True),
    )


class _Stage(nn.Module):
    """Downsample by 2, then one residual 3 x 3 block."""

    def __init__(self, c_in: int, c_out: int, *, depthwise: bool) -> None:
        super().__init__()
        self.down = _conv(c_in, c_out, stride=2, depthwise=depthwise)
        self.body = nn.Sequential(
            _conv(c_out, c_out, stride=1, depthwise=depthwise),
            _conv3x3(c_out, c_out, bias=False, depthwise=depthwise),
            nn.GroupNorm(min(8, c_out), c_out),
        )

    def forward(self, x: Tensor) -> Tensor:
        x = self.down(x)
        return F.relu(x + self.body(x))


class ImageBackbone(nn.Module):
    """CNN + FPN: images [B, 3, H, W] in [0, 1] -> features at strides (4, 8, 16), each [B, C, H/s, W/s]."""

    STRIDES = (4, 8, 16)

    def __init__(self, *, channels: tuple[int, int, int, int] = (16, 32, 64, 96), out_channels: int = 64,
                 depthwise: bool = False) -> None:
        """depthwise: every 3 x 3 convolution past the stem depthwise-separable (a smaller, faster model)."""
        super().__init__()
        c0, c1, c2, c3 = channels
        self.stem = _conv(3, c0, stride=2, depthwise=depthwise)  # stride 2 (3 input channels: a full convolution)
        self.stages = nn.ModuleList([_Stage(a, b, depthwise=depthwise) for a, b in ((c0, c1), (c1, c2), (c2, c3))])
        self.lateral = nn.ModuleList([nn.Conv2d(c, out_channels, 1) for c in (c1, c2, c3)])
        self.smooth = nn.ModuleList([_conv3x3(out_channels, out_channels, bias=True, depthwise=depthwise)
                                     for _ in range(3)])
        self.register_buffer("mean", torch.tensor([0.45, 0.45, 0.45]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.25, 0.25, 0.25]).view(1, 3, 1, 1), persistent=False)

    def normalize(self, images: Tensor) -> Tensor:
        """(images - mean) / std per channel. Channels-last images (an agent's frames: HWC pixels
        permuted) take the same arithmetic as rows of pixels against a repeated [W * 3] vector: broadcast
        over their 3-long innermost dimension, torch's elementwise loop did not vectorise (1.7 ms of the
        encoder's frame against 0.3, same values to the bit)."""
        if images.dim() != 4 or not images.is_contiguous(memory_format=torch.channels_last) or images.is_contiguous():
            return (images - self.mean) / self.std
        b, c, h, w = images.shape
        rows = images.permute(0, 2, 3, 1).reshape(b, h, w * c)  # a view
        mean, std = self.mean.reshape(c).repeat(w), self.std.reshape(c).repeat(w)
        return ((rows - mean) / std).view(b, h, w, c).permute(0, 3, 1, 2)

    def forward(self, images: Tensor) -> list[Tensor]:
        x = self.stem(self.normalize(images))  # [B, c0, H/2, W/2]
        levels = []
        for stage in self.stages:
            x = stage(x)
            levels.append(x)  # [B, c_l, H/s, W/s]
        top = self.lateral[2](levels[2])
        out = [top]
        for i in (1, 0):
            top = self.lateral[i](levels[i]) + F.interpolate(top, size=levels[i].shape[-2:], mode="nearest")
            out.insert(0, top)
        return [smooth(f) for smooth, f in zip(self.smooth, out)]  # strides 4, 8, 16, each [B, C, h, w]
