"""Output folders that hdmap owns: refuse what it did not write, lock, stage, replace by renames.

Every command that writes a folder (`build sequence`, `export`, `merge`, `demo`) goes through
`OutputFolder`, which guarantees:

- Only an earlier hdmap output is ever replaced. hdmap recognises its own outputs by their
  `summary.json`, which carries the tag `"output_format": "hdmap-output/1"` (outputs written
  before the tag existed by a `summary.json` with `outputs` and `map` beside
  `map_state/map.json`). A non-empty folder without it, a file, an input of
  the run, a folder that contains an input, or a folder inside an input (`LOG/maps`) is
  refused before any work starts.
- One run at a time per output: a lock file `.NAME.lock` beside the output (flock, released
  by the kernel when the process dies) makes a second run fail at once.
- Work is staged in `.NAME.partial` beside the output and published by renames: the earlier
  output is moved aside to `.NAME.old`, the staging folder renamed to NAME, then the old
  output deleted. A run that dies between the two renames leaves `.NAME.old` and no NAME;
  the next run puts it back before it does anything else, and says so. A staging folder left
  by a killed run is removed by the next run (which holds the lock, so it is stale), and it
  says so too.
- A run killed after publishing leaves its lock file (and may leave `.NAME.old`): the next
  run that writes NAME, or that reuses it as it is (`tidy`: a city's finished logs), takes
  the lock, removes them and releases it.
- Errors of the file system (disk full, read-only, not a folder, permission denied) become
  one `OutputError` naming the path.
"""

from __future__ import annotations

import errno
import fcntl
import json
import logging
import os
import shutil
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from hdmap.errors import OutputError

log = logging.getLogger(__name__)

SUMMARY = "summary.json"
OUTPUT_FORMAT = "hdmap-output/1"

# errno values that mean "the output cannot be written here" rather than a bug.
_OUTPUT_ERRNOS = {errno.ENOSPC: "no space left on the device", errno.EROFS: "read-only file system",
                  errno.ENOTDIR: "a path component is not a folder", errno.EACCES: "permission denied",
                  errno.EPERM: "operation not permitted", errno.EDQUOT: "disk quota exceeded",
                  errno.EISDIR: "is a folder", errno.ENAMETOOLONG: "name too long"}


def as_output_error(err: OSError, path: Path | str, any_errno: bool = False) -> OutputError | None:
    """The one-line `OutputError` for a file-system error while writing under `path`, or
    None if `err` is not one of those (a bug, to be raised as it is). With `any_errno`,
    every OSError is one (where only the output folder is being touched)."""
    why = _OUTPUT_ERRNOS.get(err.errno or -1)
    if why is None and "No space left" in str(err):  # GDAL (rasterio) reports ENOSPC in its message only
        why = _OUTPUT_ERRNOS[errno.ENOSPC]
    if why is None:
        if not any_errno:
            return None
        why = (err.strerror or type(err).__name__).lower()
    where = err.filename or path
    return OutputError(f"{where}: cannot write the output ({why})")


def is_hdmap_output(folder: Path) -> bool:
    """Whether `folder` was written by hdmap (and may be replaced by a later run)."""
    try:
        data = json.loads((folder / SUMMARY).read_text())
    except (OSError, ValueError):
        return False
    if not isinstance(data, dict):
        return False
    if str(data.get("output_format", "")).startswith("hdmap-output/"):
        return True
    # Outputs of hdmap from before the format tag: a build/export summary beside a map state.
    return "outputs" in data and "map" in data and (folder / "map_state" / "map.json").is_file()


def _contains(folder: Path, path: Path) -> bool:
    return folder == path or folder in path.parents


def free_bytes(folder: Path) -> int:
    """Free bytes on the file system that holds `folder` (or its nearest existing parent)."""
    while not folder.exists():
        folder = folder.parent
    return shutil.disk_usage(folder).free


class FileLock:
    """An exclusive, non-blocking lock on `path` (flock: the kernel releases it when the
    process dies, so a killed run never leaves a lock that blocks the next one).

    Args:
        path: the lock file (created; removed on release).
        what: what the lock protects, for the message when it is held.
    """

    def __init__(self, path: Path, what: str):
        self.path = Path(path)
        self.what = what
        self._fd: int | None = None

    def acquire(self) -> None:
        """Take the lock, or raise OutputError at once naming the holder's pid."""
        # The file is unlinked on release, so after locking check that the path still
        # names the file we hold (else a releasing run unlinked it between our open and
        # our lock: take the new one).
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "unknown"
                os.close(fd)
                raise OutputError(f"{self.what}: another hdmap run is writing it (pid {holder}); "
                                  f"wait for it or choose another folder") from None
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                os.ftruncate(fd, 0)
                os.pwrite(fd, str(os.getpid()).encode(), 0)
                self._fd = fd
                return
            os.close(fd)

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            os.unlink(self.path)
        except FileNotFoundError:
            pass
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> FileLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


class OutputFolder:
    """The output folder of one run: checked, locked and staged by `open`, published by
    `publish`, cleaned by `close` (a context manager does both).

    Args:
        out: the folder to write.
        inputs: files and folders the run reads; `out` may be none of them, contain none
            and lie inside none.
        kind: what writes it ("build", "export", "merge", ...), recorded in its summary.
        keep: subfolders of an earlier output that live on in the new one (a city's
            per-log states): moved into the staging folder just before the renames, and
            moved back by the next run if this one dies in between.
    """

    def __init__(self, out: Path, inputs: Iterable[Path] = (), kind: str = "build", keep: tuple[str, ...] = ()):
        self.out = Path(out).absolute()
        self.inputs = [Path(p).absolute() for p in inputs]
        self.kind = kind
        self.keep = keep
        name = self.out.name
        self.staging = self.out.with_name(f".{name}.partial")
        self.aside = self.out.with_name(f".{name}.old")
        self.lock_path = self.out.with_name(f".{name}.lock")
        self._lock: FileLock | None = None
        self._staged = False  # the staging folder is this run's (never touch another run's)
        self.published = False

    # -- before the work -----------------------------------------------------------------
    def check(self) -> None:
        """Refuse an `out` that hdmap may not write, with one line naming it."""
        out = self.out
        if not out.name or out == Path(out.anchor):
            raise OutputError(f"{out}: not a usable output folder")
        for path in self.inputs:
            resolved, target = path.resolve(), out.resolve()
            if _contains(target, resolved):
                what = "is" if resolved == target else "contains"
                raise OutputError(f"--out {out} {what} an input of this run ({path}); choose another folder")
            if _contains(resolved, target):
                # Written into a log, the maps would be met by a later glob over the dataset.
                raise OutputError(f"--out {out} is inside an input of this run ({path}): hdmap does not write "
                                  f"into its inputs; choose a folder outside it")
        if out.is_symlink():
            raise OutputError(f"--out {out} is a symbolic link; hdmap replaces only folders it wrote")
        if out.exists() and not out.is_dir():
            raise OutputError(f"--out {out} is a file, not a folder; hdmap writes a folder there")
        if out.is_dir() and any(out.iterdir()) and not is_hdmap_output(out):
            raise OutputError(f"--out {out} is a folder that hdmap did not write; it replaces only its own "
                              f"outputs (tagged in their {SUMMARY}): choose a new or empty folder")
        parent = out.parent
        for p in (parent, *parent.parents):
            if p.exists():
                if not p.is_dir():
                    raise OutputError(f"{p}: is a file, so --out {out} cannot be made under it")
                break

    def require_space(self, expected_bytes: int) -> None:
        """Refuse to start when the output's file system has less free space than expected."""
        free = free_bytes(self.out.parent)
        if free < expected_bytes:
            raise OutputError(f"{self.out.parent}: {free / 1e6:.1f} MB free, the output needs about "
                              f"{expected_bytes / 1e6:.1f} MB; free some space or choose another --out")

    def open(self) -> Path:
        """Check, lock, recover what a killed run left, and create the staging folder."""
        self.check()
        try:
            self.out.parent.mkdir(parents=True, exist_ok=True)
            self._lock = FileLock(self.lock_path, what=str(self.out))
            self._lock.acquire()
            self._recover()
            self.staging.mkdir()
            self._staged = True
        except OutputError:
            self.close()
            raise
        except OSError as err:
            self.close()
            converted = as_output_error(err, self.out, any_errno=True)
            if converted is None:
                raise
            raise converted from err
        return self.staging

    def tidy(self) -> None:
        """For an output kept as it is (a city's finished log, reused): take its lock,
        recover what a killed run left beside it (as `open` does), and release the lock,
        which also removes the lock file of a run killed after publishing.

        Raises:
            OutputError: another run holds the lock, or the file system refused.
        """
        try:
            with FileLock(self.lock_path, what=str(self.out)):
                self._recover()
        except OutputError:
            raise
        except OSError as err:
            raise as_output_error(err, self.out, any_errno=True) from err

    def _recover(self) -> None:
        carried = [name for name in self.keep if (self.staging / name).is_dir()]
        if self.aside.exists():
            if self.out.exists():
                # The new output was renamed in; only deleting the old one was left to do.
                shutil.rmtree(self.aside)
            else:
                os.replace(self.aside, self.out)
                log.warning("%s: restored the previous output, which a run that died while "
                            "replacing it had moved aside", self.out)
        for name in carried:
            # Moved into the staging folder by a run that died before its renames ended.
            self.out.mkdir(parents=True, exist_ok=True)
            if not (self.out / name).exists():
                os.replace(self.staging / name, self.out / name)
                log.warning("%s: moved %s/ back from a run killed while publishing", self.out, name)
        if self.staging.exists():
            shutil.rmtree(self.staging)
            log.warning("%s: removed the staging folder %s left by a run that was killed",
                        self.out, self.staging.name)

    # -- after the work ------------------------------------------------------------------
    def publish(self, summary: dict[str, Any]) -> None:
        """Write `summary.json` (tagged as hdmap's) and rename the staged output into place,
        replacing an earlier hdmap output (checked again now: it may have changed meanwhile)."""
        tag = {"output_format": OUTPUT_FORMAT, "output_kind": self.kind,
               "written_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        try:
            write_json(self.staging / SUMMARY, {**tag, **summary})
            if self.out.exists():
                if self.out.is_dir() and not any(self.out.iterdir()):
                    self.out.rmdir()
                elif self.out.is_dir() and is_hdmap_output(self.out):
                    for name in self.keep:
                        if (self.out / name).is_dir():
                            os.replace(self.out / name, self.staging / name)
                    os.replace(self.out, self.aside)
                else:
                    raise OutputError(f"--out {self.out} changed during the run and is no longer an hdmap "
                                      f"output; the new one is left in {self.staging}")
            os.replace(self.staging, self.out)
            self.published = True
            if self.aside.exists():
                shutil.rmtree(self.aside)
        except OSError as err:
            converted = as_output_error(err, self.out, any_errno=True)
            if converted is None:
                raise
            raise converted from err

    def close(self) -> None:
        """Remove the staging folder unless published, and release the lock."""
        if self._staged and not self.published:
            shutil.rmtree(self.staging, ignore_errors=True)
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    def __enter__(self) -> OutputFolder:
        self.open()
        return self

    def __exit__(self, exc_type: type | None, exc: BaseException | None, tb: object) -> None:
        """Close; a file-system error of the run (disk full, read-only...) leaves as one
        OutputError naming the path."""
        self.close()
        if isinstance(exc, OSError) and not isinstance(exc, OutputError):
            converted = as_output_error(exc, self.out)
            if converted is not None:
                raise converted from exc


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write JSON atomically (temporary file, then rename)."""
    tmp = path.with_name(f".{path.name}.partial")
    tmp.write_text(json.dumps(data, indent=2, default=str))
    os.replace(tmp, path)


__all__ = ["OUTPUT_FORMAT", "SUMMARY", "FileLock", "OutputFolder", "as_output_error", "free_bytes", "is_hdmap_output",
           "write_json"]
