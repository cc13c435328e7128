"""Training loss: per-class binary cross-entropy on every head + lambda * cycle loss.

Classes are independent binary layers (a car stands on the road, so layers overlap).
Each class's positive cells are weighted by sqrt(1/f) and negative cells by
sqrt(1/(1 - f)), f its frequency on valid training cells (the paper's square root of
the inverse class frequency); only the ratio matters, so `pos_weight = sqrt((1-f)/f)`.

Thin structures (painted lane lines, two cells wide) are a few per mille of the cells: a
per-cell loss is dominated by the easy background and rewards lines that are blurred or
shifted by a cell. The classes named in `ModelConfig.thin_classes` therefore add a soft
Dice loss (1 - 2|P.T| / (|P| + |T|) over the batch's valid cells, per class), which
scores each class's overlap as a whole, whatever its size. Configs without thin classes
(the shipped cpu_default) train exactly as before.

The BCE is a mean over classes, so each class's share of the gradient falls as classes are
added: `TrainConfig.class_weights` multiplies chosen classes' terms (a vehicle weight of
2.5 in the 5-class hdmap set gives vehicles the half share they had among 2 classes).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812

from hdmap.errors import ConfigError
from hdmap.model.ftvp import FTVPOutput


def positive_weights(frequencies: torch.Tensor) -> torch.Tensor:
    f = frequencies.clamp(1e-6, 1 - 1e-6)
    return torch.sqrt((1 - f) / f)


def segmentation_loss(logits: torch.Tensor, masks: torch.Tensor, valid: torch.Tensor,
                      pos_weight: torch.Tensor, class_weights: torch.Tensor | None = None) -> torch.Tensor:
    """Mean weighted BCE over valid cells. logits (B, C, h, w) are upsampled bilinearly
    to the masks' size (B, C, H, W); valid is (B, H, W); `class_weights` (C,) multiplies
    each class's term (`bce_class_weights`; None: all 1)."""
    if logits.shape[-2:] != masks.shape[-2:]:
        logits = F.interpolate(logits, size=masks.shape[-2:], mode="bilinear", align_corners=False)
    per_cell = F.binary_cross_entropy_with_logits(logits, masks, pos_weight=pos_weight.view(1, -1, 1, 1),
                                                  reduction="none")
    if class_weights is not None:
        per_cell = per_cell * class_weights.view(1, -1, 1, 1)
    weight = valid.unsqueeze(1).to(per_cell.dtype)
    return (per_cell * weight).sum() / (weight.sum() * masks.shape[1]).clamp_min(1.0)


def soft_dice_loss(logits: torch.Tensor, masks: torch.Tensor, valid: torch.Tensor,
                   class_weights: torch.Tensor, smooth: float = 1.0) -> torch.Tensor:
    """Weighted mean over classes of 1 - soft Dice on valid cells (batch pooled).

    Args:
        logits: (B, C, h, w), upsampled bilinearly to the masks' size.
        masks: (B, C, H, W) targets in {0, 1}.
        valid: (B, H, W).
        class_weights: (C,) weight of each class's Dice term (0 leaves a class out).
        smooth: added to both sides so that a class absent from the batch and predicted
            absent scores no loss.
    """
    if logits.shape[-2:] != masks.shape[-2:]:
        logits = F.interpolate(logits, size=masks.shape[-2:], mode="bilinear", align_corners=False)
    weight = valid.unsqueeze(1).to(logits.dtype)
    p = torch.sigmoid(logits) * weight
    t = masks * weight
    inter = (p * t).sum(dim=(0, 2, 3))
    dice = (2 * inter + smooth) / (p.sum(dim=(0, 2, 3)) + t.sum(dim=(0, 2, 3)) + smooth)
    return ((1 - dice) * class_weights).sum()


def dice_weights(classes: tuple[str, ...], thin_classes: tuple[str, ...], weight: float) -> torch.Tensor | None:
    """(C,) Dice weights: `weight` for the thin classes among `classes`, else 0; None when
    there are none (the loss is then the plain weighted BCE)."""
    w = torch.tensor([weight if c in thin_classes else 0.0 for c in classes], dtype=torch.float32)
    return w if bool((w > 0).any()) else None


def bce_class_weights(classes: tuple[str, ...], weights: dict[str, float]) -> torch.Tensor | None:
    """(C,) BCE weights of `classes`: `weights[c]` where given, else 1; None when `weights`
    is empty (the loss is then exactly the unweighted one).

    Raises:
        ConfigError: a class not in `classes`, or a weight that is not positive.
    """
    if not weights:
        return None
    unknown = sorted(set(weights) - set(classes))
    if unknown:
        raise ConfigError(f"class_weights for {unknown}: not classes of this model; expected some of {list(classes)}")
    bad = {c: w for c, w in weights.items() if not (isinstance(w, int | float) and w > 0)}
    if bad:
        raise ConfigError(f"class_weights {bad}: expected positive numbers")
    return torch.tensor([float(weights.get(c, 1.0)) for c in classes], dtype=torch.float32)


def ftvp_loss(output: FTVPOutput, masks: torch.Tensor, valid: torch.Tensor, pos_weight: torch.Tensor,
              cycle_weight: float, dice: torch.Tensor | None = None,
              class_weights: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """-> (total, parts): the sum of the main and side heads' losses + cycle_weight * cycle;
    with `dice` (per-class weights, `dice_weights`), each head adds its soft Dice loss;
    `class_weights` weighs each class's BCE (`bce_class_weights`). The parts are detached
    float64 scalars on the loss's device: reading them (`float`) would wait for the GPU, so
    the caller reads them when it must."""

    def head(logits: torch.Tensor) -> torch.Tensor:
        loss = segmentation_loss(logits, masks, valid, pos_weight, class_weights)
        return loss if dice is None else loss + soft_dice_loss(logits, masks, valid, dice)

    main = head(output.logits)
    side = [head(s) for s in output.side_logits]
    total = main + sum(side, torch.zeros(()))
    def part(x: torch.Tensor) -> torch.Tensor:
        return x.detach().double()

    # Summed in float64 from 0, in this order: the floats of Python's sum of their items.
    parts = {"main": part(main), "side": sum((part(s) for s in side), part(main).new_zeros(()))}
    if output.cycle_loss is not None:
        total = total + cycle_weight * output.cycle_loss
        parts["cycle"] = part(output.cycle_loss)
    parts["total"] = part(total)
    return total, parts
