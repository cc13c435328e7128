"""A branch of its own for the thin classes, added to trained weights.

`branched(model, config)` turns a network that decodes all its classes together into one of
`config` (the same but for `thin_branch_blocks`, and which classes are thin) whose thin
classes (lane lines, or some of them) are decoded by copies of the decoder's last blocks:
the branch blocks start as copies of those blocks, its head as the thin classes' rows of
the head, and the main head keeps the other rows. The new network computes the same
logits as the old one; fine-tuning the branch alone (`hdmap train --init OUT` with
`train_only = ["decoder.branch"]`) then changes only the thin classes' outputs.
"""

from __future__ import annotations

from dataclasses import replace

from hdmap.config import to_dict
from hdmap.errors import ConfigError
from hdmap.model.config import ModelConfig
from hdmap.model.ftvp import FTVP


def branched(model: FTVP, config: ModelConfig) -> FTVP:
    """`model` as a network of `config`, its thin classes decoded by a branch of copies.

    Raises:
        ConfigError: `model` already has a branch, `config` has none, or the configs
            differ in anything but `thin_branch_blocks` and `thin_classes` (which pick the
            classes the branch decodes; the class set itself stays).
    """
    if model.config.thin_branch_blocks:
        raise ConfigError(f"the network of config {model.config.name!r} already has a thin-class branch")
    if not config.thin_branch_blocks:
        raise ConfigError(f"config {config.name!r} has no thin-class branch (thin_branch_blocks = 0)")
    same = to_dict(replace(model.config, thin_branch_blocks=config.thin_branch_blocks,
                           thin_classes=config.thin_classes, name=config.name))
    diff = sorted(k for k, v in to_dict(config).items() if same[k] != v)
    if diff:
        raise ConfigError(f"config {config.name!r} differs from the network's {model.config.name!r} in {diff}; "
                          "adding a branch may change only thin_branch_blocks and thin_classes")
    out = FTVP(config)
    decoder = out.decoder
    state = model.state_dict()
    target = {k: v.clone() for k, v in state.items() if not k.startswith("decoder.head.")}
    for head, _, classes in decoder.heads():     # each new head takes its classes' rows of the old one
        for name in ("weight", "bias"):
            target[f"decoder.{head}.{name}"] = state[f"decoder.head.{name}"][classes].clone()
    for j in range(len(decoder.branch)):
        prefix = f"decoder.blocks.{decoder.fork + j}."
        for key, value in state.items():
            if key.startswith(prefix):
                target[f"decoder.branch.{j}.{key[len(prefix):]}"] = value.clone()
    out.load_state_dict(target, strict=True)
    return out.eval()
