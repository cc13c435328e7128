"""Training loss: per-class binary cross-entropy on every head + lambda * cycle loss.

Classes are independent binary layers (a car stands on the road, so layers overlap).
Each class's positive cells are weighted by sqrt(1/f) and negative cells by
sqrt(1/(1 - f)), f its frequency on valid training cells (the paper's square root of
the inverse class frequency); only the ratio matters, so `pos_weight = sqrt((1-f)/f)`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812

from hdmap.model.ftvp import FTVPOutput


def positive_weights(frequencies: torch.Tensor) -> torch.Tensor:
    f = frequencies.clamp(1e-6, 1 - 1e-6)
    return torch.sqrt((1 - f) / f)


def segmentation_loss(logits: torch.Tensor, masks: torch.Tensor, valid: torch.Tensor,
                      pos_weight: torch.Tensor) -> torch.Tensor:
    """Mean weighted BCE over valid cells. logits (B, C, h, w) are upsampled bilinearly
    to the masks' size (B, C, H, W); valid is (B, H, W)."""
    if logits.shape[-2:] != masks.shape[-2:]:
        logits = F.interpolate(logits, size=masks.shape[-2:], mode="bilinear", align_corners=False)
    per_cell = F.binary_cross_entropy_with_logits(logits, masks, pos_weight=pos_weight.view(1, -1, 1, 1),
                                                  reduction="none")
    weight = valid.unsqueeze(1).to(per_cell.dtype)
    return (per_cell * weight).sum() / (weight.sum() * masks.shape[1]).clamp_min(1.0)


def ftvp_loss(output: FTVPOutput, masks: torch.Tensor, valid: torch.Tensor, pos_weight: torch.Tensor,
              cycle_weight: float) -> tuple[torch.Tensor, dict[str, float]]:
    """-> (total, parts): the sum of the main and side heads' losses + cycle_weight * cycle."""
    main = segmentation_loss(output.logits, masks, valid, pos_weight)
    side = [segmentation_loss(s, masks, valid, pos_weight) for s in output.side_logits]
    total = main + sum(side, torch.zeros(()))
    parts = {"main": main.item(), "side": sum(s.item() for s in side)}
    if output.cycle_loss is not None:
        total = total + cycle_weight * output.cycle_loss
        parts["cycle"] = output.cycle_loss.item()
    parts["total"] = total.item()
    return total, parts
