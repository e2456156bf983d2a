"""Dataset layouts: the authors' winter layout, roadtrace's native layout, KITTI raw drives,
KITTI-360 sequences, single KITTI object frames (Python only)."""
from __future__ import annotations

from pathlib import Path
from typing import Mapping

from ..frame import Sequence
from . import kitti360, kitti_raw, native, winter
from .native import LayoutError


def open_sequence(path: str | Path, seq: str | None = None, overrides: Mapping | None = None) -> Sequence:
    """Open a sequence, detecting its layout.

    ``path`` is a native sequence directory (it holds ``sequence.json``), a winter-layout ROOT
    (``calib.yaml`` + ``processed/``), a KITTI raw date folder (``calib_cam_to_cam.txt`` + drive
    folders; a drive folder itself also works) or a KITTI-360 ROOT (``calibration/`` +
    ``data_3d_raw/``); for the last three ``seq`` names the sequence (the drive).  ``overrides``
    are a user's params (the authors' names); ``sequence.config`` is the effective config.
    """
    p = Path(path)
    if not p.exists():
        raise LayoutError(f"{p}: no such file or directory")
    if native.is_native(p):
        if seq is not None:
            raise LayoutError(f"{p}: a native sequence directory; --seq applies to winter ROOTs only")
        return native.read_sequence(p, overrides)
    if winter.is_winter_root(p):
        if seq is None:
            found = ", ".join(winter.list_sequences(p)) or "none"
            raise LayoutError(f"{p}: a winter-layout ROOT: name a sequence with --seq (found: {found})")
        return winter.read_sequence(p, seq, overrides)
    if kitti_raw.is_kitti_raw(p):
        return kitti_raw.read_drive(p, seq, overrides)
    if kitti360.is_kitti360_root(p):
        return kitti360.read_sequence(p, seq, overrides)
    raise LayoutError(
        f"{p}: not a sequence (none of: a native directory with sequence.json, a winter ROOT "
        "with calib.yaml and processed/, a KITTI raw date folder with calib_cam_to_cam.txt, "
        "a KITTI-360 ROOT with calibration/ and data_3d_raw/)"
    )


__all__ = ["open_sequence", "LayoutError", "native", "winter", "kitti_raw", "kitti360"]
