"""The torch device of a run: `--device auto|cpu|cuda` for train, build and eval."""

from __future__ import annotations

import torch

from hdmap.errors import ConfigError

DEVICES = ("auto", "cpu", "cuda")


def select_device(name: str, local_rank: int = 0) -> torch.device:
    """The torch device for `name` ("auto": CUDA where available); under torchrun the GPU
    of the process's LOCAL_RANK.

    Raises:
        ConfigError: an unknown name, or "cuda" where torch sees no CUDA device.
    """
    if name not in DEVICES:
        raise ConfigError(f"device {name!r}: expected one of {DEVICES}")
    if name == "cpu" or not torch.cuda.is_available():
        if name == "cuda":
            raise ConfigError("device cuda: torch sees no CUDA device (torch.cuda.is_available() is False); "
                              "use --device cpu or auto")
        return torch.device("cpu")
    return torch.device("cuda", local_rank % torch.cuda.device_count())


__all__ = ["DEVICES", "select_device"]
