"""``roadtrace ablation SRC --out DIR``: the paper's Table 1 on a sequence with ground truth.

Every row is the autolabeler itself (``pipeline.Autolabeler``) run with a component set and
the CRF on or off, so a change to the pipeline changes Table 1 with it:

C, H, G (no threshold), G, H+G, C+H, C+G, C+H+G, C+H+G+CRF -- and H+G+CRF, the lidar-only
label with the same refinement, which the camera cue has to beat to earn its place.
Rows without CRF threshold the fused label at 0.5; unknown pixels count as background.
"G without threshold" is the gradient row with ``gradient_threshold: false`` (eps = 0).
The camera of each row learns only from the lidar cues of its own row, as the pipeline's
camera does (C alone from the trajectory and the top rows, C+H from H, C+G from G, C+H+G
from H+G), so no row sees a cue it does not name, and C+H+G (+CRF) is the autolabel's own
output.  One backbone pass per frame serves every row (``label_batch(features=...)``).

Rows are keyed by what they run (``camera``, ``height+gradient+crf``,
``gradient-no-threshold``); each carries the paper's ``label`` for the printed table.
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from roadtrace.core.components import COMPONENTS, format_components, parse_components
from roadtrace.core.metrics import Confusion, confusion

from .config import LabelerConfig

_LETTER = {"camera": "C", "height": "H", "gradient": "G"}


@dataclass(frozen=True)
class Row:
    """One Table-1 row: the pipeline with ``components``, the CRF on or off, and the
    adaptive gradient threshold on (the paper) or off."""

    components: tuple[str, ...]
    crf: bool = False
    gradient_threshold: bool = True
    accumulate_frames: int = 0  # beyond the paper: the next k frames' lidar labels
    second_segment: bool = False  # beyond the paper: road beyond a median barrier

    def __post_init__(self):
        object.__setattr__(self, "components", parse_components(self.components))

    @property
    def key(self) -> str:
        """What the row runs, in the CLI's words: ``camera+height+gradient+crf``."""
        k = "+".join(self.components)
        if not self.gradient_threshold:
            k += "-no-threshold"
        return k + ("+crf" if self.crf else "") + self._beyond("+accumulate{}", "+second-segment")

    def _beyond(self, acc: str, seg: str) -> str:
        return (acc.format(self.accumulate_frames) if self.accumulate_frames else "") + (
            seg if self.second_segment else "")

    @property
    def label(self) -> str:
        """The paper's name of the row: ``C+H+G+CRF``, ``G without threshold``."""
        k = "+".join(_LETTER[c] for c in self.components)
        if not self.gradient_threshold:
            k += " without threshold"
        return k + ("+CRF" if self.crf else "") + self._beyond(" +acc{}", " +2nd seg")

    @property
    def autolabel_args(self) -> str:
        """The ``roadtrace autolabel`` flags that give this row's labels."""
        a = f"--components {format_components(self.components)}"
        a += "" if self.crf else " --no-crf"
        params = ([] if self.gradient_threshold else ["gradient_threshold: false"]) + (
            [f"accumulate_frames: {self.accumulate_frames}"] if self.accumulate_frames else []) + (
            ["second_segment: true"] if self.second_segment else [])
        return a + (f" (params: {', '.join(params)})" if params else "")

    def config(self, cfg: LabelerConfig) -> LabelerConfig:
        changes = {}
        if not self.gradient_threshold:
            changes["gradient_threshold"] = False
        if self.accumulate_frames:
            changes["accumulate_frames"] = self.accumulate_frames
        if self.second_segment:
            changes["second_segment"] = True
        return cfg.replace(**changes) if changes else cfg


ROWS = (
    Row(("camera",)),
    Row(("height",)),
    Row(("gradient",), gradient_threshold=False),
    Row(("gradient",)),
    Row(("height", "gradient")),
    Row(("camera", "height")),
    Row(("camera", "gradient")),
    Row(COMPONENTS),
    Row(("height", "gradient"), crf=True),
    Row(COMPONENTS, crf=True),
)
#: ``roadtrace ablation --beyond``: the options past the paper, each on, beside their base rows.
BEYOND_ROWS = (
    Row(("height", "gradient"), crf=True, accumulate_frames=5),
    Row(COMPONENTS, crf=True, accumulate_frames=5),
    Row(("height", "gradient"), crf=True, second_segment=True),
    Row(COMPONENTS, crf=True, second_segment=True),
)


def row_labelers(rows, cfg: LabelerConfig, backbone=None) -> tuple[list, object]:
    """One ``Autolabeler`` per row, all on one camera backbone; returns (labelers, backbone)."""
    from .pipeline import Autolabeler

    labelers = []
    for row in rows:
        lab = Autolabeler(row.config(cfg), components=row.components, crf=row.crf, backbone=backbone)
        if lab.camera is not None:
            backbone = lab.camera.backbone  # one backbone for every camera row
        labelers.append(lab)
    return labelers, backbone


def frame_truth(frame, outlines=None, void_regions=()):
    """(ground truth, void or None) of ``frame``, or None where it has none: its own
    ``gt_mask``, or with ``outlines`` (``road_outlines.Outlines``, a real drive's hand-drawn
    ground truth) the outlines of the frame of that name."""
    if outlines is None:
        return None if frame.gt_mask is None else (frame.gt_mask, None)
    if frame.name not in outlines.frames:
        return None
    from .road_outlines import frame_masks

    return frame_masks(outlines, frame.name, frame.image.shape[:2], void_regions)


def run_ablation(seq, cfg: LabelerConfig | None = None, backbone=None, rows=ROWS,
                 progress: bool = True, batch: int = 4, outlines=None, void_regions=()) -> dict:
    """Confusion counts summed over frames with ground truth, and the scores, per row; each
    row's ``frames`` lists the [tp, fp, fn] of every frame with ground truth, in order.
    ``outlines``: score against these hand-drawn outlines instead (``frame_truth``)."""
    cfg = cfg or seq.config
    rows = tuple(rows)
    keys = [r.key for r in rows]
    if len(set(keys)) != len(keys):
        raise ValueError(f"rows: a row is listed twice in {keys}")
    labelers, backbone = row_labelers(rows, cfg, backbone)
    counts = {r.key: Confusion(0, 0, 0) for r in rows}
    per_frame = {r.key: [] for r in rows}  # [tp, fp, fn] of each frame with ground truth
    n = 0
    bar = _bar(len(seq), progress)
    t0 = time.perf_counter()
    for start in range(0, len(seq), batch):
        idx = range(start, min(start + batch, len(seq)))
        frames = [seq[i] for i in idx]
        feats = backbone.features(np.stack([f.image for f in frames])) if backbone is not None else None
        outs = [lab.label_batch(frames, futures=[lab.future_frames(seq, i) for i in idx] if lab.accumulating
                                else None, features=feats if lab.camera is not None else None)
                for lab in labelers]
        for k, frame in enumerate(frames):
            bar.update(1)
            truth = frame_truth(frame, outlines, void_regions)
            if truth is None:
                continue
            n += 1
            for row, out in zip(rows, outs):
                c = confusion(out[k].mask, truth[0], name=f"frame {frame.name}", void=truth[1])
                counts[row.key] = counts[row.key] + c
                per_frame[row.key].append([c.tp, c.fp, c.fn])
    bar.close()
    table = {r.key: dict(counts[r.key].scores(), tp=counts[r.key].tp, fp=counts[r.key].fp,
                         fn=counts[r.key].fn, label=r.label, autolabel=r.autolabel_args,
                         frames=per_frame[r.key])
             for r in rows}
    return {"sequence": seq.name, "frames": n, "seconds": time.perf_counter() - t0, "rows": table}


def format_table(result: dict) -> str:
    lines = [f"{'configuration':<22} {'IoU':>6} {'PRE':>6} {'REC':>6} {'F1':>6}"]
    for key, s in result["rows"].items():
        lines.append(f"{s.get('label', key):<22} " + " ".join(f"{100 * s[k]:6.1f}" for k in ("iou", "precision", "recall", "f1")))
    return "\n".join(lines)


def _bar(total: int, enabled: bool):
    from .runner import _progress

    return _progress(total, 0, enabled)


# ------------------------------------------------------------------------------- CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("src", help="native sequence directory, or winter-layout ROOT with --seq")
    p.add_argument("--seq", help="sequence name under a winter ROOT")
    p.add_argument("--out", required=True, help="directory for ablation.json and ablation.txt")
    p.add_argument("--params", help="params file (authors' parameter names)")
    p.add_argument("--features", help="camera backbone name")
    p.add_argument("--beyond", action="store_true",
                   help="also the rows past the paper: accumulated labels (k=5) and the second road segment")
    p.add_argument("--gt-outlines", metavar="FILE",
                   help="score against hand-drawn road outlines (labeler.road_outlines), for a drive without ground truth")
    p.add_argument("--void-region", metavar="NAME", action="append", default=[],
                   help="with --gt-outlines: leave the outlines' region NAME unscored (repeatable)")
    p.add_argument("--quiet", action="store_true")


def run(args) -> int:
    from .config import ConfigError, from_mapping, read_params
    from roadtrace.core import atomic
    from .layouts import LayoutError, open_sequence
    from .road_outlines import OutlineError, read_outlines

    try:
        overrides = read_params(args.params) if args.params else {}
        if args.features:
            overrides["features"] = args.features
        from_mapping(overrides)
        outlines = None
        if args.gt_outlines:
            outlines = read_outlines(args.gt_outlines)
            outlines.check_regions(args.void_region, "--void-region")
        elif args.void_region:
            raise OutlineError("--void-region: needs --gt-outlines")
        seq = open_sequence(args.src, args.seq, overrides)
        if not any(seq.frame_names):
            raise LayoutError(f"{args.src}: no frames")
        if outlines is not None and not set(outlines.frames) & set(seq.frame_names):
            raise OutlineError(f"--gt-outlines {args.gt_outlines}: names none of {seq.name}'s frames")
        result = run_ablation(seq, rows=ROWS + (BEYOND_ROWS if args.beyond else ()), progress=not args.quiet,
                              outlines=outlines, void_regions=tuple(args.void_region))
    except (ConfigError, LayoutError, OutlineError, FileNotFoundError) as e:
        print(f"roadtrace ablation: {e}", file=sys.stderr)
        return 2
    if result["frames"] == 0:
        print(f"roadtrace ablation: {args.src}: no frame has ground truth", file=sys.stderr)
        return 2
    text = format_table(result)
    out = Path(args.out)
    atomic.write_json(out / "ablation.json", dict(result, params=seq.config.to_dict()))
    atomic.write_text(out / "ablation.txt", text + "\n")
    print(f"{seq.name}: {result['frames']} frames")
    print(text)
    return 0
