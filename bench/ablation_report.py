"""Sum the ablation of several sequences per scene kind (IoU of summed TP/FP/FN) into one table.

    python -m bench.ablation_report OUT_DIR SEQ_DIR [SEQ_DIR ...] [--params FILE]

Runs ``run_ablation`` on each native sequence (grouped by the scene kind in its name:
countryside / suburb), writes OUT_DIR/<seq>.json and prints the per-kind and combined tables.
``--params`` lays a params file (YAML/JSON, the authors' names) over each sequence's own, as
``roadtrace ablation --params`` does (e.g. ``camera_trajectory_check: true``).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.ablation_report", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", metavar="OUT_DIR")
    p.add_argument("seqs", metavar="SEQ_DIR", nargs="+")
    p.add_argument("--params", help="params file laid over every sequence's own")
    a = p.parse_args(sys.argv[1:] if argv is None else argv)
    from roadtrace.labeler.config import ConfigError, read_params

    try:
        overrides = read_params(a.params) if a.params else None
    except (ConfigError, FileNotFoundError) as e:
        print(f"--params: {e}", file=sys.stderr)
        return 2
    import torch

    from roadtrace.labeler.ablation import run_ablation
    from roadtrace.labeler.layouts import open_sequence
    from roadtrace.labeler.metrics import scores

    torch.set_num_threads(2)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    groups: dict[str, dict[str, list[int]]] = {}  # kind -> row key -> [tp, fp, fn]
    frames: dict[str, int] = {}
    labels: dict[str, str] = {}  # row key -> the paper's row label
    for d in a.seqs:
        seq = open_sequence(d, overrides=overrides)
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
