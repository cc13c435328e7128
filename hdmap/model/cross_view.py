"""Cross-View Transformer (CVT), as the paper defines it.

Q = X' (top view), K = X (front view), V = X'' (front view, cycled back), each after a
1x1 convolution. r_ij = cosine(q_i, k_j); W = max_j r_ij is the attention map and
H = argmax_j r_ij the most relevant front position of each top-view position. Feature
selection gathers T = V at H, and X_out = X' + Conv3x3(Concat(X, T)) * W.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812 - the usual name
from torch import nn


def relevance(query: torch.Tensor, key: torch.Tensor) -> torch.Tensor:
    """(B, C, Nq), (B, C, Nk) -> (B, Nq, Nk) cosine similarities."""
    q = F.normalize(query, dim=1, eps=1e-6)
    k = F.normalize(key, dim=1, eps=1e-6)
    return torch.bmm(q.transpose(1, 2), k)


def select_features(value: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """T: t_i = value[:, :, index_i]. (B, C, N), (B, Nq) -> (B, C, Nq)."""
    return torch.gather(value, 2, index.unsqueeze(1).expand(-1, value.shape[1], -1))


class CrossViewTransformer(nn.Module):
    """Args:
        channels: channels of X, X' and X'' (the same, as in the paper).
        feature_selection: gather T from V at the argmax (True), or use V unchanged.
    """

    def __init__(self, channels: int, feature_selection: bool = True):
        super().__init__()
        self.query_conv = nn.Conv2d(channels, channels, 1)
        self.key_conv = nn.Conv2d(channels, channels, 1)
        self.value_conv = nn.Conv2d(channels, channels, 1)
        self.fuse_conv = nn.Conv2d(2 * channels, channels, 3, padding=1)
        self.feature_selection = feature_selection

    def forward(self, front: torch.Tensor, top: torch.Tensor, cycled: torch.Tensor) -> torch.Tensor:
        """front X, top X', cycled X'' (all (B, C, h, w)) -> X_out (B, C, h, w)."""
        b, c, h, w = top.shape
        q = self.query_conv(top).flatten(2)
        k = self.key_conv(front).flatten(2)
        v = self.value_conv(cycled).flatten(2)
        attention, index = relevance(q, k).max(dim=2)  # W, H: (B, h*w)
        t = select_features(v, index) if self.feature_selection else v
        fused = self.fuse_conv(torch.cat([front, t.view(b, c, h, w)], dim=1))
        return top + fused * attention.view(b, 1, h, w)
