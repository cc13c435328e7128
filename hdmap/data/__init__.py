"""Logs on disk -> `Sequence` of `CameraFrame`s, plus maps, cuboids and ground truth."""

from __future__ import annotations

from pathlib import Path

from hdmap.data import argoverse1, argoverse2
from hdmap.data.records import CameraFrame, Cuboids, SequenceInfo, VectorMap
from hdmap.data.rig import Rig, open_rig
from hdmap.data.sequence import SKIP_KINDS, Sequence, SkippedFrame
from hdmap.errors import MissingFileError

__all__ = ["SKIP_KINDS", "CameraFrame", "Cuboids", "Rig", "Sequence", "SequenceInfo", "SkippedFrame", "VectorMap",
           "expand_logs", "is_log", "open_rig", "open_sequence"]


def open_sequence(path: str | Path, camera: str | None = None, *, require_images: bool = True) -> Sequence:
    """Open a log folder, detecting its format (Argoverse 2 sensor or Argoverse 1 tracking).

    Args:
        path: the log folder.
        camera: camera name; each format's default (ring_front_center) when None.
        require_images: when False, a log without images for the camera (e.g. a real AV2
            log before `hdmap simulate --from-log` renders them) opens with no frames.

    Raises:
        MissingFileError: the folder does not exist or is neither format, or (with
            `require_images`) the camera has no images.
        CorruptFileError, FormatError: a file of the log is unreadable or malformed.
    """
    root = Path(path)
    if not root.is_dir():
        raise MissingFileError(f"{root}: no such log folder")
    if argoverse2.is_argoverse2_log(root):
        return argoverse2.load(root, camera or argoverse2.DEFAULT_CAMERA, require_images=require_images)
    if argoverse1.is_argoverse1_log(root):
        return argoverse1.load(root, camera or argoverse1.DEFAULT_CAMERA, require_images=require_images)
    raise MissingFileError(
        f"{root}: not a log folder; expected an Argoverse 2 sensor log "
        f"({argoverse2.POSES_FILE}, {argoverse2.INTRINSICS_FILE}, {argoverse2.CAMERAS_DIR}/<camera>/) "
        f"or an Argoverse 1 tracking log ({argoverse1.CALIBRATION_FILE}, poses/, <camera>/)")


def is_log(path: Path) -> bool:
    return path.is_dir() and (argoverse2.is_argoverse2_log(path) or argoverse1.is_argoverse1_log(path))


def expand_logs(paths: list[str | Path]) -> list[Path]:
    """Log folders from paths that are logs or folders of logs (sorted children)."""
    out: list[Path] = []
    for p in map(Path, paths):
        if is_log(p):
            out.append(p)
            continue
        children = sorted(c for c in p.iterdir() if is_log(c)) if p.is_dir() else []
        if not children:
            raise MissingFileError(f"{p}: neither a log folder nor a folder of logs")
        out.extend(children)
    return out
