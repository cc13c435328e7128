"""Top-view decoder: five blocks, each upsampling x2, with skip inputs and side heads."""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from torch import nn


def conv_bn_relu(in_channels: int, out_channels: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(in_channels, out_channels, 3, padding=1, bias=False),
                         nn.BatchNorm2d(out_channels), nn.ReLU(inplace=True))


class UpBlock(nn.Module):
    """conv3x3 -> upsample x2 -> conv3x3, as in MonoLayout/PYVA's decoder."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.before = conv_bn_relu(in_channels, out_channels)
        self.after = conv_bn_relu(out_channels, out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.after(F.interpolate(self.before(x), scale_factor=2.0, mode="nearest"))


class TopViewDecoder(nn.Module):
    """Decodes the bottleneck into class logits at 32x its side.

    Args:
        in_channels: channels of the bottleneck.
        skip_channels: channels of the skip features concatenated after blocks 1 and 2
            (the top-view features of the shallower FTVP modules), or () for none.
        channels: output channels of the five blocks.
        num_classes: output layers.
        side_heads: add a 1x1 logit head on the bottleneck and after each skip
            (deep supervision).
    """

    def __init__(self, in_channels: int, skip_channels: tuple[int, ...], channels: tuple[int, ...],
                 num_classes: int, side_heads: bool):
        super().__init__()
        self.blocks = nn.ModuleList()
        self.side_heads = nn.ModuleList() if side_heads else None
        if side_heads:
            self.side_heads.append(nn.Conv2d(in_channels, num_classes, 1))
        c = in_channels
        for i, out_channels in enumerate(channels):
            self.blocks.append(UpBlock(c, out_channels))
            c = out_channels + (skip_channels[i] if i < len(skip_channels) else 0)
            if side_heads and i < len(skip_channels):
                self.side_heads.append(nn.Conv2d(c, num_classes, 1))
        self.head = nn.Conv2d(c, num_classes, 3, padding=1)
        self.n_skips = len(skip_channels)

    def forward(self, bottleneck: torch.Tensor, skips: list[torch.Tensor]) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """-> (logits at full size, side logits at their own sizes)."""
        side = []
        if self.side_heads is not None:
            side.append(self.side_heads[0](bottleneck))
        x = bottleneck
        for i, block in enumerate(self.blocks):
            x = block(x)
            if i < self.n_skips:
                x = torch.cat([x, skips[i]], dim=1)
                if self.side_heads is not None:
                    side.append(self.side_heads[i + 1](x))
        return self.head(x), side
