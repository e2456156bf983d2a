"""Dataset layouts: the authors' winter layout, roadtrace's native layout, KITTI frames."""
from __future__ import annotations

from pathlib import Path
from typing import Mapping

from ..frame import Sequence
from . import native, winter
from .native import LayoutError


def open_sequence(path: str | Path, seq: str | None = None, overrides: Mapping | None = None) -> Sequence:
    """Open a sequence, detecting its layout.

    ``path`` is a native sequence directory (it holds ``sequence.json``) or a winter-layout ROOT
    (``calib.yaml`` + ``processed/``), in which case ``seq`` names the sequence.  ``overrides``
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
    raise LayoutError(
        f"{p}: not a sequence (neither a native directory with sequence.json nor a winter ROOT "
        "with calib.yaml and processed/)"
    )


__all__ = ["open_sequence", "LayoutError", "native", "winter"]
