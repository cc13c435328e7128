"""Checked reading and atomic writing of Arrow feather tables."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather

from hdmap.errors import CorruptFileError, FormatError, MissingFileError


def read_table(path: Path, columns: dict[str, str]) -> dict[str, np.ndarray]:
    """Read the named columns of a feather file as numpy arrays.

    Args:
        path: the .feather file.
        columns: column name -> kind, one of "int", "float", "str".

    Raises:
        MissingFileError: no such file.
        CorruptFileError: not a readable feather file (e.g. truncated).
        FormatError: a column is missing or holds nulls.
    """
    if not path.is_file():
        raise MissingFileError(f"{path}: file not found")
    try:
        table = feather.read_table(path)
    except (pa.ArrowException, OSError) as err:
        raise CorruptFileError(f"{path}: not a readable feather file ({err})") from err
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise FormatError(f"{path}: missing columns {missing}; expected {list(columns)}")
    out: dict[str, np.ndarray] = {}
    for name, kind in columns.items():
        col = table.column(name)
        if col.null_count:
            raise FormatError(f"{path}: column {name!r} has {col.null_count} missing values")
        values = col.to_numpy(zero_copy_only=False)
        try:
            if kind == "int":
                values = values.astype(np.int64)
            elif kind == "float":
                values = values.astype(np.float64)
            else:
                values = values.astype(str).astype(object)
        except (TypeError, ValueError) as err:
            raise FormatError(f"{path}: column {name!r} is not {kind}: {err}") from err
        out[name] = values
    return out


def write_table(path: Path, columns: dict[str, np.ndarray]) -> None:
    """Write columns as a feather file via a temporary file and rename."""
    table = pa.table({k: pa.array(v) for k, v in columns.items()})
    tmp = path.with_name(path.name + ".tmp")
    feather.write_feather(table, tmp, compression="uncompressed")
    os.replace(tmp, path)
