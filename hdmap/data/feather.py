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
        # The IPC reader checks the metadata only; damaged offsets inside the buffers
        # would otherwise surface later as garbage values or out-of-bounds reads.
        table.validate(full=True)
    except (pa.ArrowException, OSError, ValueError, TypeError, IndexError, KeyError) as err:
        raise CorruptFileError(f"{path}: not a readable feather file ({_one_line(err)})") from err
    names = table.column_names
    missing = [c for c in columns if c not in names]
    if missing:
        raise FormatError(f"{path}: missing columns {missing}; expected {list(columns)}")
    repeated = sorted({c for c in columns if names.count(c) > 1})
    if repeated:
        raise FormatError(f"{path}: columns {repeated} appear more than once")
    out: dict[str, np.ndarray] = {}
    for name, kind in columns.items():
        col = table.column(name)
        if col.null_count:
            raise FormatError(f"{path}: column {name!r} has {col.null_count} missing values")
        try:
            out[name] = _as_kind(col.to_numpy(zero_copy_only=False), kind)
        except (pa.ArrowException, TypeError, ValueError, OverflowError) as err:
            raise FormatError(f"{path}: column {name!r} ({col.type}) is not {kind}: {_one_line(err)}") from err
    return out


def _as_kind(values: np.ndarray, kind: str) -> np.ndarray:
    if kind == "str":
        if values.dtype != object or not all(isinstance(v, str) for v in values):
            raise TypeError("expected text values")
        return values.astype(object)
    if values.dtype.kind not in "iuf" or values.ndim != 1:
        # astype would accept numeric strings, booleans and datetimes silently.
        raise TypeError(f"expected numbers, got {values.dtype}")
    if kind == "int":
        if values.dtype.kind == "f":
            raise TypeError("expected integers, got floating-point values")
        if values.dtype == np.uint64 and len(values) and values.max() > np.iinfo(np.int64).max:
            raise OverflowError("values exceed int64")
        return values.astype(np.int64)
    return values.astype(np.float64)


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split()) or type(err).__name__


def write_table(path: Path, columns: dict[str, np.ndarray]) -> None:
    """Write columns as a feather file via a temporary file and rename."""
    table = pa.table({k: pa.array(v) for k, v in columns.items()})
    tmp = path.with_name(path.name + ".tmp")
    feather.write_feather(table, tmp, compression="uncompressed")
    os.replace(tmp, path)
