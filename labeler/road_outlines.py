"""Hand-drawn road outlines: ground truth for recordings that come without any.

A real drive (KITTI raw, a fleet upload) has no road masks.  An annotator can still draw the
road's outline on a few frames; this module reads such outlines and turns them into the masks
``core.metrics.confusion`` scores (``roadtrace evaluate PRED_DIR OUTLINES.json``,
``roadtrace ablation SRC --gt-outlines OUTLINES.json``).  The file (JSON):

    {"format": "roadtrace-road-outlines", "version": 1,
     "image_size": [W, H],
     "void_band_px": 1,
     "definition": "what the annotator called road (free text)",
     "frames": {
       "0000000000": {
         "road":    [[[x, y], ...], ...],   # polygons of road (pixel coordinates, x right, y down)
         "holes":   [[[x, y], ...], ...],   # cut out of the road (a car standing on it)
         "void":    [[[x, y], ...], ...],   # not scored: what the annotator could not call
         "regions": {"NAME": [[[x, y], ...], ...]}   # named parts of the road, drawn loosely
       }, ...}}

Every polygon edge of ``road`` and ``holes`` that lies inside the image is widened into a band
of ``void_band_px`` pixels either side that is not scored either: a hand-drawn edge is good to
a pixel or two, and a label should not win or lose on where exactly the annotator clicked.
``regions`` name parts of the road whose status a reader may want to leave open (a parking
lane, say: ``void_regions=("parking-lane",)`` scores the frames without it); only their
overlap with the road is made void, so a region may be drawn as a loose half-plane.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from roadtrace.core.errors import RoadtraceError

FORMAT = "roadtrace-road-outlines"
VERSION = 1


class OutlineError(RoadtraceError, ValueError):
    """An outlines file that cannot be used; the message names the file, frame and field."""


@dataclass(frozen=True)
class Outlines:
    path: str
    width: int
    height: int
    void_band_px: int
    definition: str
    frames: dict  # frame name -> {"road", "holes", "void", "regions"}

    @property
    def regions(self) -> list[str]:
        """Every region name any frame uses."""
        return sorted({n for e in self.frames.values() for n in e["regions"]})

    def check_regions(self, names, option: str = "void_regions") -> None:
        """Refuse a region name no frame uses, naming ``option`` and the known ones."""
        unknown = sorted(set(names) - set(self.regions))
        if unknown:
            raise OutlineError(f"{option} {unknown[0]!r}: no such region in {self.path} "
                               f"(regions: {', '.join(self.regions) or 'none'})")


def _polygons(value, where: str) -> list[np.ndarray]:
    if not isinstance(value, list):
        raise OutlineError(f"{where}: must be a list of polygons, got {type(value).__name__}")
    out = []
    for k, poly in enumerate(value):
        try:
            a = np.asarray(poly, dtype=np.float64)
        except (TypeError, ValueError):
            a = np.zeros((0,))
        if a.ndim != 2 or a.shape[1] != 2 or len(a) < 3 or not np.all(np.isfinite(a)):
            raise OutlineError(f"{where}[{k}]: must be 3 or more [x, y] points")
        out.append(a)
    return out


def parse_outlines(doc, path: str = "<outlines>") -> Outlines:
    """Check an outlines document (the module doc's format) and return it with numpy polygons."""
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise OutlineError(f"{path}: format: must be {FORMAT!r}")
    if doc.get("version") != VERSION:
        raise OutlineError(f"{path}: version: must be {VERSION}, got {doc.get('version')!r}")
    size = doc.get("image_size")
    if (not isinstance(size, list) or len(size) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)):
        raise OutlineError(f"{path}: image_size: must be [width, height] in pixels, got {size!r}")
    band = doc.get("void_band_px", 1)
    if not isinstance(band, int) or isinstance(band, bool) or band < 0:
        raise OutlineError(f"{path}: void_band_px: must be an integer >= 0, got {band!r}")
    frames = doc.get("frames")
    if not isinstance(frames, dict) or not frames:
        raise OutlineError(f"{path}: frames: must name at least one frame")
    parsed = {}
    for name, entry in frames.items():
        where = f"{path}: frames.{name}"
        if not isinstance(entry, dict):
            raise OutlineError(f"{where}: must be an object")
        unknown = sorted(set(entry) - {"road", "holes", "void", "regions"})
        if unknown:
            raise OutlineError(f"{where}: unknown field {unknown[0]!r} (road, holes, void, regions)")
        if not entry.get("road"):
            raise OutlineError(f"{where}.road: must hold at least one polygon")
        regions = entry.get("regions", {})
        if not isinstance(regions, dict):
            raise OutlineError(f"{where}.regions: must map names to polygons")
        parsed[str(name)] = {
            "road": _polygons(entry["road"], f"{where}.road"),
            "holes": _polygons(entry.get("holes", []), f"{where}.holes"),
            "void": _polygons(entry.get("void", []), f"{where}.void"),
            "regions": {str(n): _polygons(p, f"{where}.regions.{n}") for n, p in regions.items()},
        }
    return Outlines(path, size[0], size[1], band, str(doc.get("definition", "")), parsed)


def read_outlines(path: str | Path) -> Outlines:
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except OSError as e:
        raise OutlineError(f"{p}: cannot read ({e.strerror})") from None
    except ValueError as e:
        raise OutlineError(f"{p}: not JSON ({e})") from None
    return parse_outlines(doc, str(p))


def _fill(shape, polys) -> np.ndarray:
    """The union of the polygons: one fill each (``cv2.fillPoly`` given several at once fills
    them even-odd, dropping where two drawn polygons overlap)."""
    from .trajectory import fill_polygon

    m = np.zeros(shape, bool)
    for p in polys:
        m |= fill_polygon(p, shape)
    return m


def outline_masks(entry: dict, shape: tuple[int, int], void_band_px: int = 1,
                  void_regions=()) -> tuple[np.ndarray, np.ndarray]:
    """(road, void), both (H, W) bool, of one frame's parsed entry.

    road = the road polygons minus the holes; void = the void polygons, a band of
    ``void_band_px`` pixels either side of every road and hole edge, and the part of the road
    that the named ``void_regions`` cover.  Pixels in void are scored nowhere."""
    import cv2

    road = _fill(shape, entry["road"]) & ~_fill(shape, entry["holes"])
    void = _fill(shape, entry["void"])
    if void_band_px > 0:
        band = np.zeros(shape, np.uint8)
        h, w = shape
        for poly in entry["road"] + entry["holes"]:
            q = np.round(poly).astype(np.int32)
            for a, b in zip(q, np.roll(q, -1, axis=0)):
                # an edge along the image's border is the picture's end, not the road's
                if ((a[0] <= 0 and b[0] <= 0) or (a[0] >= w - 1 and b[0] >= w - 1)
                        or (a[1] <= 0 and b[1] <= 0) or (a[1] >= h - 1 and b[1] >= h - 1)):
                    continue
                cv2.line(band, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), 1, 1)
        # every pixel within void_band_px (chessboard distance) of a drawn edge
        k = 2 * void_band_px + 1
        void |= cv2.dilate(band, np.ones((k, k), np.uint8)).astype(bool)
    for name in void_regions:
        void |= road & _fill(shape, entry["regions"].get(name, []))
    return road, void


def frame_masks(outlines: Outlines, frame: str, shape: tuple[int, int],
                void_regions=()) -> tuple[np.ndarray, np.ndarray]:
    """``outline_masks`` of ``frame``; the image must have the size the outlines were drawn on."""
    if (shape[1], shape[0]) != (outlines.width, outlines.height):
        raise OutlineError(f"{outlines.path}: image_size {outlines.width}x{outlines.height} differs from "
                           f"frame {frame}'s {shape[1]}x{shape[0]}")
    outlines.check_regions(void_regions)
    return outline_masks(outlines.frames[frame], shape, outlines.void_band_px, void_regions)
