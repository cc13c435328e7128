"""FTVP: encoder -> front-to-top view projection modules on three scales -> decoder."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F  # noqa: N812
from torch import nn

from hdmap.data.groundtruth import class_set
from hdmap.model.config import ModelConfig
from hdmap.model.cross_view import CrossViewTransformer
from hdmap.model.decoder import TopViewDecoder
from hdmap.model.encoder import ResNet18Encoder
from hdmap.model.projection import CycledViewProjection, cycle_loss

# Normalisation of the random-init encoder's input (the usual ImageNet statistics).
_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


class FrontToTopProjection(nn.Module):
    """One FTVP module: front features (pooled to the top-view size) -> top-view features.

    With the switches off it degrades to the ablation rows: no mlp = the pooled front
    features themselves (the baseline); no correlation = X' alone; no cycle = the CVT's
    value is X instead of X''.
    """

    def __init__(self, channels: int, size: int, config: ModelConfig):
        super().__init__()
        self.size = (size, size)
        self.cvp = CycledViewProjection(self.size, cycle=config.cycle) if config.mlp else None
        self.cvt = CrossViewTransformer(channels, config.feature_selection) if config.correlation else None

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """-> (X_out, cycle loss or None)."""
        front = F.adaptive_avg_pool2d(features, self.size)
        if self.cvp is None:
            return front, None
        top, cycled = self.cvp(front)
        loss = cycle_loss(front, cycled) if cycled is not None else None
        if self.cvt is None:
            return top, loss
        return self.cvt(front, top, cycled if cycled is not None else front), loss


@dataclass
class FTVPOutput:
    """logits: (B, C, S, S) at the output size; side_logits: deep-supervision logits at
    the bottleneck and skip sizes; cycle_loss: mean of the modules' cycle losses."""

    logits: torch.Tensor
    side_logits: list[torch.Tensor]
    cycle_loss: torch.Tensor | None


class FTVP(nn.Module):
    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        self.classes = tuple(c.name for c in class_set(config.classes))
        self.encoder = ResNet18Encoder(config.encoder_width)
        s = config.bottleneck_size
        # Encoder stages at strides 8, 16, 32 -> top views of 4s, 2s, s cells (deepest last).
        stages = (1, 2, 3) if config.multi_scale else (3,)
        sizes = {1: 4 * s, 2: 2 * s, 3: s}
        self.stages = stages
        self.projections = nn.ModuleList(
            FrontToTopProjection(self.encoder.channels[i], sizes[i], config) for i in stages)
        skip_channels = tuple(self.encoder.channels[i] for i in reversed(stages[:-1]))
        self.decoder = TopViewDecoder(self.encoder.channels[3], skip_channels, config.decoder_channels,
                                      len(self.classes), side_heads=config.deep_supervision,
                                      thin=tuple(self.classes.index(c) for c in config.thin_classes
                                                 if c in self.classes),
                                      branch_blocks=config.thin_branch_blocks)
        self.register_buffer("mean", torch.tensor(_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> FTVPOutput:
        """images: (B, 3, H, W) RGB in [0, 1] at the config's input size."""
        features = self.encoder((images - self.mean) / self.std)
        tops, losses = [], []
        for stage, projection in zip(self.stages, self.projections, strict=True):
            top, loss = projection(features[stage])
            tops.append(top)
            if loss is not None:
                losses.append(loss)
        logits, side = self.decoder(tops[-1], tops[-2::-1])
        cycle = torch.stack(losses).mean() if losses else None
        return FTVPOutput(logits, side, cycle)
