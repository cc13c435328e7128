"""Widening a network to a larger class set: new output channels on trained weights.

A class set that adds classes to the one a network was trained on (e.g. "hdmap_dash" over
"hdmap") changes only the output heads, whose first dimension is the class. The widened
network keeps every weight of the old one, each old class's channels where the new set
puts that class, and starts each new class as a copy of a named old class's channels
(`like`): a dashed-line layer learns faster from the lane-line channel than from scratch.
Fine-tuning (`hdmap train --init`) then trains it.
"""

from __future__ import annotations

from dataclasses import replace

import torch

from hdmap.config import to_dict
from hdmap.data.groundtruth import class_set
from hdmap.errors import ConfigError
from hdmap.model.config import ModelConfig
from hdmap.model.ftvp import FTVP

# What may differ between a network and its widened form: the classes and their losses.
_CLASS_SETTINGS = ("classes", "thin_classes")


def widened(model: FTVP, config: ModelConfig, like: dict[str, str]) -> FTVP:
    """`model` as a network of `config`, whose class set holds all of `model`'s classes.

    Args:
        model: the trained network.
        config: its config with a larger class set (and thin classes): nothing else of the
            network may differ.
        like: {new class: old class whose channels it starts from}, one per new class.

    Raises:
        ConfigError: the configs differ beyond the classes, a class of the old set is
            missing from the new one, or a new class has no (valid) `like`.
    """
    if model.config.thin_branch_blocks or config.thin_branch_blocks:
        raise ConfigError("a network with a thin-class branch cannot be widened: widen it first, then add the "
                          "branch (hdmap model add-branch)")
    old = tuple(c.name for c in class_set(model.config.classes))
    new = tuple(c.name for c in class_set(config.classes))
    rest_old = to_dict(replace(model.config, **{k: getattr(config, k) for k in _CLASS_SETTINGS}))
    diff = sorted(k for k, v in to_dict(config).items() if rest_old[k] != v)
    if diff:
        raise ConfigError(f"config {config.name!r} differs from the network's {model.config.name!r} in {diff}; "
                          f"widening may change only {list(_CLASS_SETTINGS)}")
    missing = [c for c in old if c not in new]
    if missing:
        raise ConfigError(f"class set {config.classes!r} lacks {missing} of the network's {model.config.classes!r}; "
                          "widening keeps every class")
    added = [c for c in new if c not in old]
    if not added:  # a reordered set alone would keep the heads' shapes and scramble them
        raise ConfigError(f"class set {config.classes!r} adds no class to the network's {model.config.classes!r}; "
                          "nothing to widen")
    unknown = sorted(set(like) - set(added))
    if unknown:
        raise ConfigError(f"--like for {unknown}: not classes that {config.classes!r} adds ({added})")
    for c in added:
        if like.get(c) not in old:
            raise ConfigError(f"new class {c!r} needs a class of {model.config.classes!r} to start from "
                              f"(--like {c}=CLASS, one of {list(old)}); got {like.get(c)!r}")
    source = torch.tensor([old.index(c) if c in old else old.index(like[c]) for c in new])
    out = FTVP(config)
    state, target = model.state_dict(), out.state_dict()
    for key, value in target.items():
        have = state[key]
        if have.shape == value.shape:
            target[key] = have.clone()
        elif have.shape[0] == len(old) and value.shape[0] == len(new) and have.shape[1:] == value.shape[1:]:
            target[key] = have[source].clone()
        else:  # cannot happen while only the heads depend on the classes
            raise ConfigError(f"{key}: shape {tuple(have.shape)} does not widen to {tuple(value.shape)}")
    out.load_state_dict(target, strict=True)
    return out.eval()
