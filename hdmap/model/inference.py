"""Inference-time form of the FTVP network: the same maths, computed faster (eval only).

`fuse_for_inference(model)` returns a new module, built from a snapshot of an FTVP's
weights, whose forward maps images to the final logits of the plain eval network (within
float rounding). The FTVP itself, its training, its state_dict and the checkpoint format
are untouched: the fused module is a prediction-time copy, never saved or trained.

What it changes, and why (benchmarks/paper_speed.py measures each):

- Batch norm folded into the preceding convolution (eval statistics), so a conv-BN-ReLU
  is one convolution.
- channels_last (NHWC) activations from the first convolution on: oneDNN runs NHWC
  natively, where NCHW costs a reorder into its blocked layout and back around every
  convolution, and the stem's max-pool is vectorised over channels (~5x faster at
  512 x 512 x 64 than NCHW's `max_pool2d_with_indices`).
- oneDNN fused post-ops (`torch.ops.mkldnn._convolution_pointwise`, the op behind
  torch.compile's CPU convolutions, called here eagerly): conv+ReLU, and the residual
  block's conv+add+ReLU, in one pass over the output. Calling oneDNN directly also skips
  aten's heuristic that sends small inputs (batch 1, < 20480 elements: the 8 x 8 and
  16 x 16 maps of the CPU default) to the `_slow_conv2d` im2col fallback.
- The CVP's MLPs and the CVT work on the (positions, channels) matrix that an NHWC map
  already is: the MLP over positions is W @ X (addmm, no transpose copies), the CVT's 1x1
  convolutions are linear layers over channels, the cosine similarity is one matmul of
  row-normalised matrices, the gather of T at H is a row `index_select`, and
  X' + conv * W is one `addcmul`.
- Only what prediction needs: the deep-supervision heads and the cycle loss are skipped.

`fused_ops=False` gives the same module with plain aten ops only (F.conv2d, relu, add):
what the ONNX exporter traces, and the fallback where oneDNN's fused ops are missing.
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F  # noqa: N812 - the usual name
from torch import nn

from hdmap.model.cross_view import CrossViewTransformer
from hdmap.model.decoder import TopViewDecoder, UpBlock
from hdmap.model.encoder import BasicBlock, ResNet18Encoder
from hdmap.model.ftvp import FTVP, FrontToTopProjection
from hdmap.model.projection import SpatialMLP

_CL = torch.channels_last


def fused_ops_available() -> bool:
    """Whether this torch build has oneDNN's fused convolution op and it runs here."""
    if not (torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_convolution_pointwise")):
        return False
    try:
        x = torch.ones(1, 2, 3, 3).contiguous(memory_format=_CL)
        w = torch.ones(2, 2, 1, 1)
        with torch.inference_mode():
            y = torch.ops.mkldnn._convolution_pointwise(x, w, None, [0, 0], [1, 1], [1, 1], 1, "relu", [], "")
        return bool(torch.allclose(y, torch.full_like(y, 2.0)))
    except Exception:  # noqa: BLE001 - any failure means: do not use it
        return False


def fold_batch_norm(conv: nn.Conv2d, bn: nn.BatchNorm2d | None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """(weight, bias) of `conv` followed by `bn` in eval mode, as one convolution:
    w' = w * g / sqrt(var + eps), b' = (b - mean) * g / sqrt(var + eps) + beta."""
    weight = conv.weight.detach()
    bias = conv.bias.detach() if conv.bias is not None else None
    if bn is None:
        return weight.clone(), None if bias is None else bias.clone()
    scale = bn.weight.detach() / torch.sqrt(bn.running_var.detach() + bn.eps)
    shift = bn.bias.detach() - bn.running_mean.detach() * scale
    if bias is not None:
        shift = shift + bias * scale
    return weight * scale.view(-1, 1, 1, 1), shift


class FusedConv(nn.Module):
    """A convolution (BN folded in), then optionally a residual add, then optionally ReLU.

    With fused ops the weight is also reordered once into oneDNN's preferred blocked
    layout for each input shape seen (kept for the last few shapes): eager oneDNN
    otherwise reorders it on every call, which costs most on small maps with large
    weights (the 8 x 8 and 16 x 16 maps).
    """

    _PACKED_SHAPES = 4

    def __init__(self, conv: nn.Conv2d, bn: nn.BatchNorm2d | None = None, relu: bool = False,
                 fused_ops: bool = True):
        super().__init__()
        if conv.padding_mode != "zeros" or isinstance(conv.padding, str):
            raise ValueError(f"unsupported convolution {conv}")
        weight, bias = fold_batch_norm(conv, bn)
        self.register_buffer("weight", weight.contiguous(memory_format=_CL) if fused_ops else weight.contiguous())
        self.register_buffer("bias", bias)
        self.stride, self.padding = list(conv.stride), list(conv.padding)
        self.dilation, self.groups = list(conv.dilation), conv.groups
        self.relu, self.fused_ops = relu, fused_ops
        self._packed: dict[tuple[int, ...], torch.Tensor] = {}

    def _apply(self, fn, recurse=True):  # noqa: ANN001 - nn.Module's signature
        self._packed = {}                 # .to() / .float() etc.: pack again from the new weight
        return super()._apply(fn, recurse)

    def __getstate__(self) -> dict:       # copy.deepcopy / pickle: oneDNN's opaque tensors cannot be copied
        state = dict(self.__dict__)
        state["_packed"] = {}
        return state

    def packed_weight(self, shape: tuple[int, ...], padding: list[int]) -> torch.Tensor:
        key = (*shape, *padding)
        weight = self._packed.get(key)
        if weight is None:
            try:
                weight = torch._C._nn.mkldnn_reorder_conv2d_weight(
                    self.weight.to_mkldnn(), padding, self.stride, self.dilation, self.groups, list(shape))
            except (RuntimeError, AttributeError):   # a build without it: the dense weight
                weight = self.weight
            if len(self._packed) >= self._PACKED_SHAPES:
                self._packed.pop(next(iter(self._packed)))
            self._packed[key] = weight
        return weight

    def forward(self, x: torch.Tensor, residual: torch.Tensor | None = None) -> torch.Tensor:
        padding = self.padding
        if self.fused_ops:
            mkldnn = torch.ops.mkldnn
            weight = self.packed_weight(tuple(x.shape), padding)
            if residual is not None:
                return mkldnn._convolution_pointwise(x, residual, weight, self.bias, padding, self.stride,
                                                     self.dilation, self.groups, "add", 1.0,
                                                     "relu" if self.relu else None, [], None)
            return mkldnn._convolution_pointwise(x, weight, self.bias, padding, self.stride,
                                                 self.dilation, self.groups, "relu" if self.relu else "none", [], "")
        y = F.conv2d(x, self.weight, self.bias, self.stride, padding, self.dilation, self.groups)
        if residual is not None:
            y = y + residual
        return F.relu(y) if self.relu else y


class _Stem(nn.Module):
    """Input normalisation, the 7x7 stride-2 convolution (+BN+ReLU) and the 3x3 stride-2
    max-pool.

    With fused ops, the normalisation (x - mean) / std is folded into the convolution
    (w / std, b - sum(w * mean / std)); the image is copied once into a channels_last
    buffer whose border, the convolution's padding, holds the per-channel mean (which the
    folded convolution sees as the normalised image's zero padding). On a large input (the
    paper's 1024 x 1024: a 512 x 512 x 64 convolution output, 64 MB) the convolution and
    the pool then run in bands of output rows, so that the pool reads each band from cache
    instead of memory; the pool's windows never cross a band (each band computes the
    convolution rows its pooled rows need, one row of overlap), so the values are the same.
    """

    BAND_BYTES = 8 << 20        # convolution output per band (measured: 4 MB and 16 MB are slower)

    def __init__(self, stem: nn.Sequential, mean: torch.Tensor, std: torch.Tensor, fused_ops: bool):
        super().__init__()
        conv, bn, _, pool = stem
        self.conv = FusedConv(conv, bn, relu=True, fused_ops=fused_ops)
        self.pool = copy.deepcopy(pool)
        self.register_buffer("mean", mean.detach().clone(), persistent=False)
        self.register_buffer("std", std.detach().clone(), persistent=False)
        self.fused_ops = fused_ops
        self.banded = (tuple(conv.stride) == (2, 2) and tuple(conv.dilation) == (1, 1) and conv.groups == 1
                       and (pool.kernel_size, pool.stride, pool.padding, pool.dilation, pool.ceil_mode)
                       == (3, 2, 1, 1, False))
        if fused_ops:
            weight, bias = self.conv.weight.double(), self.conv.bias.double()
            scale = (1.0 / std.double()).view(1, -1, 1, 1)
            self.conv.bias = (bias - (weight * (mean.double().view(1, -1, 1, 1) * scale)).sum((1, 2, 3))).float()
            self.conv.weight = (weight * scale).float().contiguous(memory_format=_CL)
            self.pad = list(self.conv.padding)
            self.conv.padding = [0, 0]

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if not self.fused_ops:
            return self.pool(self.conv((images - self.mean) / self.std))
        b, c, h, w = images.shape
        (ph, pw), kh = self.pad, self.conv.weight.shape[2]
        buffer = images.new_empty(b, h + 2 * ph, w + 2 * pw, c).permute(0, 3, 1, 2)   # channels_last
        mean = self.mean.to(images.dtype)
        buffer[:, :, :ph].copy_(mean.expand(b, c, ph, w + 2 * pw))
        buffer[:, :, h + ph:].copy_(mean.expand(b, c, ph, w + 2 * pw))
        buffer[:, :, ph:h + ph, :pw].copy_(mean.expand(b, c, h, pw))
        buffer[:, :, ph:h + ph, w + pw:].copy_(mean.expand(b, c, h, pw))
        buffer[:, :, ph:h + ph, pw:w + pw].copy_(images)
        channels = self.conv.weight.shape[0]
        conv_h, conv_w = (h + 2 * ph - kh) // 2 + 1, (w + 2 * pw - self.conv.weight.shape[3]) // 2 + 1
        pooled_h, pooled_w = (conv_h - 1) // 2 + 1, (conv_w - 1) // 2 + 1
        band = max(1, self.BAND_BYTES // (2 * conv_w * channels * images.element_size()))  # pooled rows
        if not self.banded or conv_h % 2 or band >= pooled_h:
            return self.pool(self.conv(buffer))
        out = images.new_empty(b, pooled_h, pooled_w, channels).permute(0, 3, 1, 2)
        indices = torch.empty(0, dtype=torch.long, device=images.device)
        for r0 in range(0, pooled_h, band):
            r1 = min(pooled_h, r0 + band)
            s0, s1 = max(0, 2 * r0 - 1), 2 * r1                # the conv rows [s0, s1) they pool
            y = self.conv(buffer[:, :, 2 * s0:2 * (s1 - 1) + kh])
            indices.resize_(0)                                 # keeps its storage for the next band
            torch._C._nn.max_pool2d_with_indices(y, [3, 3], [2, 2], [1 if r0 == 0 else 0, 1], [1, 1], False,
                                                 out=(out[:, :, r0:r1], indices))
        return out


class _Block(nn.Module):
    def __init__(self, block: BasicBlock, fused_ops: bool):
        super().__init__()
        self.conv1 = FusedConv(block.conv1, block.bn1, relu=True, fused_ops=fused_ops)
        self.conv2 = FusedConv(block.conv2, block.bn2, relu=True, fused_ops=fused_ops)
        self.downsample = (None if block.downsample is None else
                           FusedConv(block.downsample[0], block.downsample[1], fused_ops=fused_ops))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        return self.conv2(self.conv1(x), residual=identity)


class _Encoder(nn.Module):
    def __init__(self, encoder: ResNet18Encoder, mean: torch.Tensor, std: torch.Tensor, fused_ops: bool):
        super().__init__()
        self.stem = _Stem(encoder.stem, mean, std, fused_ops)
        self.stages = nn.ModuleList(nn.Sequential(*(_Block(b, fused_ops) for b in stage))
                                    for stage in encoder.stages)

    def forward(self, images: torch.Tensor, keep: tuple[int, ...]) -> dict[int, torch.Tensor]:
        """Raw images in [0, 1] -> the features of the stages in `keep`."""
        x = self.stem(images)
        features = {}
        for i, stage in enumerate(self.stages[:max(keep) + 1]):
            x = stage(x)
            if i in keep:
                features[i] = x
        return features


def _rows(x: torch.Tensor) -> torch.Tensor:
    """(B, C, h, w) -> (B, h*w, C): a view where x is channels_last, else a copy."""
    return x.permute(0, 2, 3, 1).reshape(x.shape[0], -1, x.shape[1])


def _map(rows: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """(B, h*w, C) -> (B, C, h, w) channels_last view."""
    return rows.view(rows.shape[0], h, w, rows.shape[2]).permute(0, 3, 1, 2)


def _one_item(x: torch.Tensor) -> bool:
    """Batch of one, in eager mode (a trace for export takes the general path)."""
    return not torch.jit.is_tracing() and x.shape[0] == 1


def _left_linear(weight: torch.Tensor, bias: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """relu(W @ X + b[:, None]) for each batch item: (M, N), (M,), (B, N, C) -> (B, M, C)."""
    if _one_item(x):
        y = torch.addmm(bias.unsqueeze(1), weight, x[0]).unsqueeze(0)
    else:
        y = torch.matmul(weight, x).add_(bias.unsqueeze(1))
    return y.relu_()


class _SpatialMLP(nn.Module):
    """SpatialMLP on (B, positions, C) rows: fc(x.flatten(2)) = (W x^T)^T."""

    def __init__(self, mlp: SpatialMLP):
        super().__init__()
        fc1, _, fc2, _ = mlp.fc
        for i, fc in enumerate((fc1, fc2)):
            self.register_buffer(f"w{i}", fc.weight.detach().clone())
            self.register_buffer(f"b{i}", fc.bias.detach().clone())

    def forward(self, rows: torch.Tensor) -> torch.Tensor:
        return _left_linear(self.w1, self.b1, _left_linear(self.w0, self.b0, rows))


def _linear_1x1(conv: nn.Conv2d) -> tuple[torch.Tensor, torch.Tensor | None]:
    weight = conv.weight.detach().flatten(1).clone()
    return weight, None if conv.bias is None else conv.bias.detach().clone()


class _CrossView(nn.Module):
    """CrossViewTransformer on rows: the same r_ij, W, H, T and X_out."""

    def __init__(self, cvt: CrossViewTransformer, fused_ops: bool):
        super().__init__()
        for name in ("query", "key", "value"):
            w, b = _linear_1x1(getattr(cvt, f"{name}_conv"))
            self.register_buffer(f"{name}_w", w)
            self.register_buffer(f"{name}_b", b)
        self.fuse = FusedConv(cvt.fuse_conv, fused_ops=fused_ops)
        self.feature_selection = cvt.feature_selection

    def forward(self, front: torch.Tensor, top: torch.Tensor, cycled: torch.Tensor,
                front_rows: torch.Tensor, top_rows: torch.Tensor, cycled_rows: torch.Tensor) -> torch.Tensor:
        b, c, h, w = top.shape
        q = F.normalize(F.linear(top_rows, self.query_w, self.query_b), dim=2, eps=1e-6)
        k = F.normalize(F.linear(front_rows, self.key_w, self.key_b), dim=2, eps=1e-6)
        v = F.linear(cycled_rows, self.value_w, self.value_b)
        attention, index = torch.bmm(q, k.transpose(1, 2)).max(dim=2)        # W, H: (B, h*w)
        if self.feature_selection:       # t_i = v at H_i: rows of v
            if _one_item(v):
                v = v[0].index_select(0, index[0]).unsqueeze(0)
            else:
                v = torch.gather(v, 1, index.unsqueeze(2).expand(-1, -1, c))
        fused = self.fuse(torch.cat([front, _map(v, h, w)], dim=1))
        return _map(torch.addcmul(top_rows, _rows(fused), attention.unsqueeze(2)), h, w)


class _Projection(nn.Module):
    def __init__(self, projection: FrontToTopProjection, fused_ops: bool):
        super().__init__()
        self.size = projection.size
        cvp, cvt = projection.cvp, projection.cvt
        self.forward_mlp = _SpatialMLP(cvp.forward_mlp) if cvp is not None else None
        self.backward_mlp = (_SpatialMLP(cvp.backward_mlp)
                             if cvp is not None and cvp.backward_mlp is not None else None)
        self.cvt = _CrossView(cvt, fused_ops) if cvt is not None else None

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        front = F.adaptive_avg_pool2d(features, self.size)
        if self.forward_mlp is None:
            return front
        h, w = self.size
        front_rows = _rows(front)
        top_rows = self.forward_mlp(front_rows)
        top = _map(top_rows, h, w)
        if self.cvt is None:
            return top
        if self.backward_mlp is not None:
            cycled_rows = self.backward_mlp(top_rows)
            cycled = _map(cycled_rows, h, w)
        else:
            cycled_rows, cycled = front_rows, front
        return self.cvt(front, top, cycled, front_rows, top_rows, cycled_rows)


# Nearest x2 upsampling then a 3x3 convolution, as four 3x3 convolutions on the source
# grid: output row 2i + a sees upsampled rows 2i + a - 1 .. 2i + a + 1, i.e. source rows
# (i - 1, i, i) for a = 0 and (i, i, i + 1) for a = 1 (the zero padding maps to itself).
# _PHASE[a] maps the kernel's taps (columns) onto source offsets -1, 0, +1 (rows).
_PHASE = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 1.0, 1.0], [0.0, 0.0, 0.0]],
                       [[0.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 1.0]]], dtype=torch.float64)


class _UpBlock(nn.Module):
    """conv3x3 -> nearest x2 -> conv3x3. With fused ops the second convolution runs on the
    source grid as one convolution with 4x the output channels, one group per output
    phase (a, b), then a pixel shuffle: the same sums (taps that read the same source
    pixel added first), without the upsampled copy, and wider for oneDNN (the CPU
    default's 8- and 16-channel layers at 256 x 256 and 128 x 128)."""

    SUBPIXEL = True             # class switch, read when built (benchmarks/paper_speed.py turns it off)

    def __init__(self, block: UpBlock, fused_ops: bool):
        super().__init__()
        self.before = FusedConv(block.before[0], block.before[1], relu=True, fused_ops=fused_ops)
        self.after = FusedConv(block.after[0], block.after[1], relu=True, fused_ops=fused_ops)
        conv = block.after[0]
        shape = (tuple(conv.kernel_size), tuple(conv.stride), tuple(conv.padding), tuple(conv.dilation), conv.groups)
        self.subpixel = self.SUBPIXEL and fused_ops and shape == ((3, 3), (1, 1), (1, 1), (1, 1), 1)
        if self.subpixel:
            w = self.after.weight.double()
            phases = [torch.einsum("ij,ocjk,lk->ocil", _PHASE[a], w, _PHASE[b]) for a in (0, 1) for b in (0, 1)]
            self.after.weight = torch.cat(phases).float().contiguous(memory_format=_CL)
            self.after.bias = self.after.bias.repeat(4)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.before(x)
        if not self.subpixel:
            return self.after(F.interpolate(x, scale_factor=2.0, mode="nearest"))
        b, _, h, w = x.shape
        y = self.after(x)                                   # (B, 4C, h, w), channels (a, b, c)
        c = y.shape[1] // 4
        y = y.permute(0, 2, 3, 1).reshape(b, h, w, 2, 2, c).permute(0, 1, 3, 2, 4, 5)
        return y.reshape(b, 2 * h, 2 * w, c).permute(0, 3, 1, 2)


class _Decoder(nn.Module):
    def __init__(self, decoder: TopViewDecoder, fused_ops: bool):
        super().__init__()
        self.blocks = nn.ModuleList(_UpBlock(b, fused_ops) for b in decoder.blocks)
        self.head = FusedConv(decoder.head, fused_ops=fused_ops)
        self.n_skips, self.fork = decoder.n_skips, decoder.fork
        self.branch = self.branch_head = None
        if decoder.branch is not None:
            self.branch = nn.ModuleList(_UpBlock(b, fused_ops) for b in decoder.branch)
            self.branch_head = FusedConv(decoder.branch_head, fused_ops=fused_ops)
            self.register_buffer("order", decoder.order.clone(), persistent=False)

    def forward(self, bottleneck: torch.Tensor, skips: list[torch.Tensor]) -> torch.Tensor:
        x = fork = bottleneck
        for i, block in enumerate(self.blocks):
            if i == self.fork:
                fork = x
            x = block(x)
            if i < self.n_skips:
                x = torch.cat([x, skips[i]], dim=1)
        if self.branch is None:
            return self.head(x)
        for block in self.branch:
            fork = block(fork)
        return torch.cat([self.head(x), self.branch_head(fork)], dim=1).index_select(1, self.order)


class InferenceFTVP(nn.Module):
    """images (B, 3, H, W) in [0, 1] -> the FTVP's final logits (B, C, S, S), contiguous.

    Eval only (no side logits, no cycle loss, no gradients through the folded weights).
    Built by `fuse_for_inference`; holds copies of the weights, so later changes to the
    source FTVP do not reach it.
    """

    def __init__(self, model: FTVP, fused_ops: bool):
        super().__init__()
        self.config, self.classes = model.config, model.classes
        self.fused_ops = fused_ops
        self.stages = model.stages
        self.encoder = _Encoder(model.encoder, model.mean, model.std, fused_ops)
        self.projections = nn.ModuleList(_Projection(p, fused_ops) for p in model.projections)
        self.decoder = _Decoder(model.decoder, fused_ops)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        features = self.encoder(images, self.stages)
        tops = [projection(features[stage]) for stage, projection in zip(self.stages, self.projections, strict=True)]
        return self.decoder(tops[-1], tops[-2::-1]).contiguous()


def fuse_for_inference(model: FTVP, fused_ops: bool | None = None) -> InferenceFTVP:
    """An eval-only, faster copy of `model` with the same outputs (logits, within 1e-5).

    Args:
        model: the network (its mode and weights are not changed).
        fused_ops: use oneDNN's fused convolution ops on channels_last maps (None: where
            this torch build has them); False keeps plain aten ops (for ONNX export).
    """
    if fused_ops is None:
        fused_ops = fused_ops_available()
    with torch.no_grad():
        return InferenceFTVP(model, fused_ops).eval().requires_grad_(False)
