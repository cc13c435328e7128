"""Cycled View Projection (CVP): an MLP over flattened spatial positions, and its way back."""

from __future__ import annotations

import torch
from torch import nn


class SpatialMLP(nn.Module):
    """Two fully connected layers with ReLU over the flattened h*w positions of each
    channel: every output position sees every input position (a learned view change)."""

    def __init__(self, in_size: tuple[int, int], out_size: tuple[int, int]):
        super().__init__()
        self.out_size = out_size
        n_in, n_out = in_size[0] * in_size[1], out_size[0] * out_size[1]
        self.fc = nn.Sequential(nn.Linear(n_in, n_out), nn.ReLU(inplace=True),
                                nn.Linear(n_out, n_out), nn.ReLU(inplace=True))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c = x.shape[:2]
        return self.fc(x.flatten(2)).view(b, c, *self.out_size)


class CycledViewProjection(nn.Module):
    """X' = MLP(X) (front -> top), X'' = MLP'(X') (top -> front)."""

    def __init__(self, size: tuple[int, int], cycle: bool):
        super().__init__()
        self.forward_mlp = SpatialMLP(size, size)
        self.backward_mlp = SpatialMLP(size, size) if cycle else None

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        top = self.forward_mlp(x)
        back = self.backward_mlp(top) if self.backward_mlp is not None else None
        return top, back


def cycle_loss(front: torch.Tensor, back: torch.Tensor) -> torch.Tensor:
    """L_cycle = ||X - X''||_1, as a mean over elements so that its weight does not
    depend on the feature size."""
    return (front - back).abs().mean()
