"""The library's error hierarchy.

One root, `HdmapError`; each subclass also derives from the builtin a caller would
catch without knowing hdmap (the rasterio pattern). Only `hdmap.cli` turns these into
exit codes.
"""

from __future__ import annotations


class HdmapError(Exception):
    """Root of every error hdmap raises on purpose."""


class MissingFileError(HdmapError, FileNotFoundError):
    """A file or folder the input format requires is absent."""


class CorruptFileError(HdmapError, ValueError):
    """A file exists but cannot be parsed as the format it should have."""


class FormatError(HdmapError, ValueError):
    """Input parsed but violates the format's contract (columns, sortedness, NaN)."""


class PoseError(HdmapError, ValueError):
    """No pose can be given for a requested timestamp."""


class ConfigError(HdmapError, ValueError):
    """A configuration value or file is invalid."""


class OutputError(HdmapError, OSError):
    """An output cannot be written where asked (not hdmap's folder, locked, full, read-only)."""
