"""Sum the ablation of several sequences per scene kind (IoU of summed TP/FP/FN) into one table.

    python -m bench.ablation_report OUT_DIR SEQ_DIR [SEQ_DIR ...]

Runs ``run_ablation`` on each native sequence (grouped by the scene kind in its name:
countryside / suburb), writes OUT_DIR/<seq>.json and prints the per-kind and combined tables.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) < 2:
        print(__doc__, file=sys.stderr)
        return 2
    import torch

    from roadtrace.labeler.ablation import run_ablation
    from roadtrace.labeler.layouts import open_sequence
    from roadtrace.labeler.metrics import scores

    torch.set_num_threads(2)
    out = Path(args[0])
    out.mkdir(parents=True, exist_ok=True)
    groups: dict[str, dict[str, list[int]]] = {}  # kind -> row key -> [tp, fp, fn]
    frames: dict[str, int] = {}
    labels: dict[str, str] = {}  # row key -> the paper's row label
    for d in args[1:]:
        seq = open_sequence(d)
        res = run_ablation(seq, progress=False)
        (out / f"{Path(d).name}.json").write_text(json.dumps(res, indent=2))
        kind = "countryside" if "countryside" in seq.name or Path(d).name.startswith("c") else "suburb"
        for k in (kind, "all"):
            frames[k] = frames.get(k, 0) + res["frames"]
            g = groups.setdefault(k, {})
            for row, v in res["rows"].items():
                labels[row] = v["label"]
                acc = g.setdefault(row, [0, 0, 0])
                acc[0] += v["tp"]; acc[1] += v["fp"]; acc[2] += v["fn"]
        print(f"{Path(d).name}: C+H+G+CRF {100 * res['rows']['camera+height+gradient+crf']['iou']:.1f}, "
              f"H+G+CRF {100 * res['rows']['height+gradient+crf']['iou']:.1f}", flush=True)
    kinds = [k for k in ("countryside", "suburb", "all") if k in groups]
    head = "configuration        " + "".join(f"{k} ({frames[k]} frames)".ljust(28) for k in kinds)
    print(head)
    print(" " * 21 + "".join("IoU   PRE   REC   F1      " for _ in kinds))
    for row in groups["all"]:
        line = f"{labels[row]:<21}"
        for k in kinds:
            s = scores(*groups[k][row])
            line += " ".join(f"{100 * s[m]:5.1f}" for m in ("iou", "precision", "recall", "f1")) + "    "
        print(line)
    (out / "summary.json").write_text(json.dumps({k: {r: scores(*c) for r, c in groups[k].items()} for k in kinds}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
