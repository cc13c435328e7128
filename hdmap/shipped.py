"""The weights shipped in hdmap/weights, by name. No torch import: the CLI resolves
`--weights NAME` while it parses its arguments."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from hdmap.errors import MissingFileError

DEFAULT_WEIGHTS = "cpu_default.pt"
# What a map is built with when no weights are named: the HD-map weights (lane lines,
# crossings, road edges, map.osm). cpu_default stays the faster map of drivable area and
# vehicles (`--weights cpu_default`); docs/training.md has the figures of both.
MAP_WEIGHTS = "cpu_hdmap"


def default_weights() -> Path:
    """The shipped weights of the CPU default (hdmap/weights/cpu_default.pt)."""
    return Path(str(resources.files("hdmap").joinpath("weights", DEFAULT_WEIGHTS)))


def shipped_weights() -> dict[str, Path]:
    """{name: path} of the weights shipped in hdmap/weights ("cpu_default", ...)."""
    return {p.stem: p for p in sorted(default_weights().parent.glob("*.pt"))}


def resolve_weights(weights: str | Path | None) -> Path:
    """A checkpoint path as given, or shipped weights by name (`shipped_weights`); None is
    the CPU default.

    Raises:
        MissingFileError: a bare name that is neither a file nor shipped weights (the
            message lists the shipped names).
    """
    if weights is None:
        return default_weights()
    path = Path(weights)
    if path.exists() or path.suffix or len(path.parts) > 1:
        return path
    shipped = shipped_weights()
    if path.name in shipped:
        return shipped[path.name]
    raise MissingFileError(f"{weights}: weights file not found, and not the name of shipped weights "
                           f"(expected a checkpoint path or one of {sorted(shipped)})")
