"""The columns of the synthetic world's parameter tables, shared by world and props.

Per-side cross-section columns and per-s centre columns.  The first _SIDE_LERP / _MID_LERP
columns shape the surface and are interpolated linearly in s; the others vary slowly and
are looked up at the nearest 0.1 m row.  A module of its own so that props (the static
objects) reads them without importing world, which imports props: no import cycle.
"""
from __future__ import annotations

_SIDE = ("edge", "hb", "rb", "tb", "fb", "drv", "hc", "wsw", "order", "D", "wd", "zfar",
         "etree", "htree", "q", "dirt", "swcol", "flush", "mat", "ddep")
_MID = ("zc", "cf", "m", "bare", "rd", "t1", "t2", "t3", "t4", "loose", "ridge", "grit", "mh", "mhb")
_SIDE_LERP, _MID_LERP = 6, 1
SI = {k: i for i, k in enumerate(_SIDE)}
MI = {k: i for i, k in enumerate(_MID)}
