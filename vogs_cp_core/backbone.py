"""A small image backbone and feature pyramid, written here because nothing pretrained can be downloaded."""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F


def _conv(c_in: int, c_out: int, *, stride: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
        nn.GroupNorm(min(8, c_out), c_out),
        nn.ReLU(inplace=True),
    )


class _Stage(nn.Module):
    """Downsample by 2, then one residual 3 x 3 block."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.down = _conv(c_in, c_out, stride=2)
        self.body = nn.Sequential(
            _conv(c_out, c_out, stride=1),
            nn.Conv2d(c_out, c_out, 3, padding=1, bias=False),
            nn.GroupNorm(min(8, c_out), c_out),
        )

    def forward(self, x: Tensor) -> Tensor:
        x = self.down(x)
        return F.relu(x + self.body(x))


class ImageBackbone(nn.Module):
    """CNN + FPN: images [B, 3, H, W] in [0, 1] -> features at strides (4, 8, 16), each [B, C, H/s, W/s]."""

    STRIDES = (4, 8, 16)

    def __init__(self, *, channels: tuple[int, int, int, int] = (16, 32, 64, 96), out_channels: int = 64) -> None:
        super().__init__()
        c0, c1, c2, c3 = channels
        self.stem = _conv(3, c0, stride=2)  # stride 2
        self.stages = nn.ModuleList([_Stage(c0, c1), _Stage(c1, c2), _Stage(c2, c3)])  # strides 4, 8, 16
        self.lateral = nn.ModuleList([nn.Conv2d(c, out_channels, 1) for c in (c1, c2, c3)])
        self.smooth = nn.ModuleList([nn.Conv2d(out_channels, out_channels, 3, padding=1) for _ in range(3)])
        self.register_buffer("mean", torch.tensor([0.45, 0.45, 0.45]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.25, 0.25, 0.25]).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: Tensor) -> list[Tensor]:
        x = self.stem((images - self.mean) / self.std)  # [B, c0, H/2, W/2]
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
