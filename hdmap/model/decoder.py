"""Top-view decoder: five blocks, each upsampling x2, with skip inputs and side heads.

Optionally the thin classes (lane lines) get a branch of their own: copies of the last
blocks and a head that decode only them, from the features where the branch forks. On the
CPU models the last block has 8 channels for all the classes at 256 x 256; a branch gives
the thin lines those channels to themselves, and, trained alone on a frozen network
(`TrainConfig.train_only`), changes no other class's output.
"""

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
        thin: indices of the classes the branch decodes (with `branch_blocks`).
        branch_blocks: blocks of the thin classes' branch, copies of the last ones (0: no
            branch; at most the blocks after the last skip). With a branch, `head` decodes
            the other classes and `branch_head` the thin ones.
    """

    def __init__(self, in_channels: int, skip_channels: tuple[int, ...], channels: tuple[int, ...],
                 num_classes: int, side_heads: bool, thin: tuple[int, ...] = (), branch_blocks: int = 0):
        super().__init__()
        self.blocks = nn.ModuleList()
        self.side_heads = nn.ModuleList() if side_heads else None
        if side_heads:
            self.side_heads.append(nn.Conv2d(in_channels, num_classes, 1))
        c, widths = in_channels, []
        for i, out_channels in enumerate(channels):
            widths.append(c)
            self.blocks.append(UpBlock(c, out_channels))
            c = out_channels + (skip_channels[i] if i < len(skip_channels) else 0)
            if side_heads and i < len(skip_channels):
                self.side_heads.append(nn.Conv2d(c, num_classes, 1))
        self.n_skips = len(skip_channels)
        self.fork = len(channels) - branch_blocks   # the block whose input the branch reads
        if not 0 <= branch_blocks <= len(channels) - self.n_skips:
            raise ValueError(f"branch_blocks {branch_blocks}: expected 0..{len(channels) - self.n_skips}")
        if branch_blocks and not thin:
            raise ValueError("a branch needs thin classes to decode")
        self.thin = tuple(thin) if branch_blocks else ()
        # The class indices of each head's output channels, in order.
        self.head_classes = [k for k in range(num_classes) if k not in self.thin]
        self.head = nn.Conv2d(c, len(self.head_classes), 3, padding=1)
        self.branch = self.branch_head = None
        if branch_blocks:
            self.branch = nn.ModuleList(UpBlock(widths[i], channels[i]) for i in range(self.fork, len(channels)))
            self.branch_head = nn.Conv2d(c, len(self.thin), 3, padding=1)
            # Class k's channel in cat([head's classes, branch's classes]).
            order = [*self.head_classes, *self.thin]
            self.register_buffer("order", torch.tensor([order.index(k) for k in range(num_classes)]),
                                 persistent=False)

    def heads(self) -> list[tuple[str, nn.Conv2d, list[int]]]:
        """(name, head, the class indices of its output channels, in order) of each output head."""
        named = [("head", self.head, self.head_classes)]
        if self.branch_head is not None:
            named.append(("branch_head", self.branch_head, list(self.thin)))
        return named

    def forward(self, bottleneck: torch.Tensor, skips: list[torch.Tensor]) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """-> (logits at full size, side logits at their own sizes)."""
        side = []
        if self.side_heads is not None:
            side.append(self.side_heads[0](bottleneck))
        x = fork = bottleneck
        for i, block in enumerate(self.blocks):
            if i == self.fork:
                fork = x
            x = block(x)
            if i < self.n_skips:
                x = torch.cat([x, skips[i]], dim=1)
                if self.side_heads is not None:
                    side.append(self.side_heads[i + 1](x))
        if self.branch is None:
            return self.head(x), side
        for block in self.branch:
            fork = block(fork)
        return torch.cat([self.head(x), self.branch_head(fork)], dim=1).index_select(1, self.order), side
