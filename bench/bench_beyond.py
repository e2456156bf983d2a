"""Measure the two beyond-the-paper options on sequences with ground truth.

    python -m bench.bench_beyond SEQ_DIR [SEQ_DIR ...] [--k 0,2,5,10] [--components C,H,G]
        [--crf] [--segment] [--accumulate-with-segment] [--frames N] [--pose-noise M]
        [--yaw-noise DEG] [--json FILE] [--table]
    python -m bench.bench_beyond --show FILE   # the tables of a result written by --json

Accumulation (``accumulate_frames`` = each k): per k, summed over frames with ground truth,
* ``beyond``: ground-truth road where today's lidar label (k = 0) is unknown, the region
  accumulation is for: recall and precision there, of the lidar label alone (l > 0.5) and of
  the final mask;
* ``frame``: the final mask's IoU / precision / recall over the whole frame;
* ``accumulate_ms``: the time per frame accumulation added (the Autolabeler's own timing),
  beside ``lidar_steps_ms``, the same frames' own steps 1-10 in the same run (the ratio is
  what survives a loaded machine; frames with fewer than k frames after them left out).
``--accumulate-with-segment`` runs this measure with ``second_segment`` on (both options).

Second segment (``--segment``: off and on): GT road components that the trajectory mask does
not touch are the *other segment* (an oncoming carriageway past a median); its recall, the
*median* (non-road pixels between the ego and the other segment, row by row) and the false
road there, plus the whole frame's scores; the other segment's recall also of the lidar pixel
label (l > 0.5) and of the fused label (> 0.5), to see where it is lost before the mask.  On
scenes without a median this shows only what the option costs (false road it adds).

``--pose-noise`` / ``--yaw-noise``: Gaussian noise (m per axis, degrees) added to every
GNSS/INS sample of a native sequence (seeded), to see what pose error does.
Every figure names the command that printed it in the README.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def noisy_sequence(seq, seq_dir: Path, sigma_m: float, sigma_deg: float, seed: int = 0):
    """``seq`` with its frames' poses taken from a noisy copy of the native poses.csv."""
    from roadtrace.labeler.frame import Frame
    from roadtrace.labeler.geometry import latlon_to_utm, utm_to_latlon
    from roadtrace.labeler.layouts.native import read_poses_csv

    index = json.loads((seq_dir / "sequence.json").read_text())
    pose_id = {f["name"]: int(f["pose_id"]) for f in index["frames"]}
    poses = read_poses_csv(seq_dir / "poses.csv", header=True)
    rng = np.random.default_rng(seed)
    e, n = latlon_to_utm(poses.lat, poses.lon)
    e = e + rng.normal(0, sigma_m, len(e))
    n = n + rng.normal(0, sigma_m, len(n))
    lat, lon = utm_to_latlon(e, n, float(poses.lat[0]), float(poses.lon[0]))
    from roadtrace.labeler.frame import PoseStream

    noisy = PoseStream(lat, lon, poses.azimuth + rng.normal(0, sigma_deg, len(e)))
    base = seq.loader

    def loader(i):
        f = base(i)
        return Frame(f.name, f.image, f.scan, noisy[pose_id[f.name]:], f.calib, f.origin, f.gt_mask)

    seq.loader = loader
    return seq


def _mask_scores(tp, fp, fn) -> dict:
    from roadtrace.labeler.metrics import scores

    return {k: round(v, 4) for k, v in scores(int(tp), int(fp), int(fn)).items()}


def other_segment(gt: np.ndarray, traj_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(other, median): GT road components the trajectory mask does not touch, and per row
    the non-road pixels between the ego road and the other segment."""
    from bench.error_report import reached_road

    ego = reached_road(gt, traj_mask)
    other = gt & ~ego
    median = np.zeros_like(gt)
    cols = np.arange(gt.shape[1])
    for r in np.flatnonzero(other.any(axis=1) & ego.any(axis=1)):  # rows (hundreds), not pixels
        e, o = cols[ego[r]], cols[other[r]]
        if o.mean() < e.mean():
            lo, hi = o.max(), e.min()
        else:
            lo, hi = e.max(), o.min()
        median[r, lo + 1:hi] = True
    return other, median & ~gt


def run_accumulation(seqs, ks, components, crf, frames, segment=False) -> dict:
    from roadtrace.labeler.pipeline import Autolabeler

    out = {}
    for name, seq in seqs:
        n = min(len(seq), frames) if frames else len(seq)
        base_unknown = {}
        res = {}
        for k in ks:
            cfg = seq.config.replace(accumulate_frames=k, second_segment=segment)
            lab = Autolabeler(cfg, components=components, crf=crf)
            c = dict(btp=0, bfp=0, bfn=0, ltp=0, lfp=0, lfn=0, tp=0, fp=0, fn=0)
            acc_s, lid_s, nf = [], [], 0
            t0 = time.perf_counter()
            for i in range(n):
                frame = lab.frame_at(seq, i)
                fl = lab.label_at(seq, i, frame)
                acc_s.append(fl.timings.get("accumulate", 0.0))
                lid_s.append(fl.timings.get("trajectory", 0.0) + fl.timings.get("lidar", 0.0))
                gt = frame.gt_mask
                if gt is None:
                    continue
                nf += 1
                lidar = fl.lidar if fl.lidar is not None else np.full(gt.shape, np.nan)
                if k == ks[0]:
                    base_unknown[i] = ~np.isfinite(lidar)
                region = base_unknown[i]
                lroad = np.nan_to_num(lidar, nan=0.0) > 0.5
                m = fl.mask
                c["btp"] += int((m & gt & region).sum()); c["bfp"] += int((m & ~gt & region).sum())
                c["bfn"] += int((~m & gt & region).sum())
                c["ltp"] += int((lroad & gt & region).sum()); c["lfp"] += int((lroad & ~gt & region).sum())
                c["lfn"] += int((~lroad & gt & region).sum())
                c["tp"] += int((m & gt).sum()); c["fp"] += int((m & ~gt).sum()); c["fn"] += int((~m & gt).sum())
            res[str(k)] = {
                "frames": nf,
                "beyond_mask": _mask_scores(c["btp"], c["bfp"], c["bfn"]),
                "beyond_lidar": _mask_scores(c["ltp"], c["lfp"], c["lfn"]),
                "frame": _mask_scores(c["tp"], c["fp"], c["fn"]),
                "accumulate_ms": round(1000 * float(np.mean(acc_s[: max(1, n - k)])), 2),
                # the same frames' own steps 1-10 in the same run: the ratio survives a loaded box
                "lidar_steps_ms": round(1000 * float(np.mean(lid_s[: max(1, n - k)])), 2),
                "seconds": round(time.perf_counter() - t0, 1),
            }
            print(f"{name} k={k}: {json.dumps(res[str(k)])}", file=sys.stderr, flush=True)
        if ks[0] != 0:
            print(f"{name}: note: 'beyond' is measured where the k={ks[0]} label is unknown", file=sys.stderr)
        out[name] = res
    return out


def run_segment(seqs, components, crf, frames) -> dict:
    from roadtrace.labeler.pipeline import Autolabeler

    out = {}
    for name, seq in seqs:
        n = min(len(seq), frames) if frames else len(seq)
        res = {}
        for on in (False, True):
            lab = Autolabeler(seq.config.replace(second_segment=on), components=components, crf=crf)
            c = dict(otp=0, ofn=0, olid=0, osoft=0, mfp=0, mpx=0, tp=0, fp=0, fn=0)
            for i in range(n):
                frame = lab.frame_at(seq, i)
                fl = lab.label_at(seq, i, frame)
                gt = frame.gt_mask
                if gt is None:
                    continue
                other, median = other_segment(gt, fl.trajectory.mask)
                m = fl.mask
                c["otp"] += int((m & other).sum()); c["ofn"] += int((~m & other).sum())
                if fl.lidar is not None:  # where the other segment is lost: lidar label, fusion or CRF
                    c["olid"] += int((np.nan_to_num(fl.lidar[other], nan=0.0) > 0.5).sum())
                c["osoft"] += int((fl.soft[other] > 0.5).sum())
                c["mfp"] += int((m & median).sum()); c["mpx"] += int(median.sum())
                c["tp"] += int((m & gt).sum()); c["fp"] += int((m & ~gt).sum()); c["fn"] += int((~m & gt).sum())
            res["on" if on else "off"] = {
                "other_segment_recall": round(c["otp"] / max(1, c["otp"] + c["ofn"]), 4),
                "other_segment_pixels": c["otp"] + c["ofn"],
                "other_segment_lidar_recall": round(c["olid"] / max(1, c["otp"] + c["ofn"]), 4),
                "other_segment_fused_recall": round(c["osoft"] / max(1, c["otp"] + c["ofn"]), 4),
                "median_false_road": round(c["mfp"] / max(1, c["mpx"]), 4),
                "median_pixels": c["mpx"],
                "false_road_pixels": c["fp"],
                "frame": _mask_scores(c["tp"], c["fp"], c["fn"]),
            }
            print(f"{name} second_segment={'on' if on else 'off'}: {json.dumps(res['on' if on else 'off'])}",
                  file=sys.stderr, flush=True)
        out[name] = res
    return out


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def tables(result: dict) -> str:
    """The README's tables of a result (x 100): per sequence, beyond reach (final mask and
    lidar label: recall / precision) and frame IoU per k, accumulation's ms beside the k = 0
    steps 1-10; second segment off -> on."""
    lines = []
    acc = result.get("accumulation") or {}
    if acc:
        ks = list(next(iter(acc.values())).keys())
        head = ["sequence".ljust(14)] + [f"mask k={k}".ljust(13) for k in ks] + [
            f"lidar k={k}".ljust(13) for k in ks[1:]] + [f"IoU k={k}".ljust(9) for k in ks] + [
            f"ms k={k}".ljust(8) for k in ks[1:]] + [f"steps k={ks[0]}"]
        lines += ["beyond reach: REC / PRE; frame IoU; accumulate ms (steps 1-10 ms at the first k)",
                  "  ".join(head)]
        for name, r in acc.items():
            row = [name.ljust(14)]
            row += [f"{_pct(r[k]['beyond_mask']['recall'])} / {_pct(r[k]['beyond_mask']['precision'])}".ljust(13)
                    for k in ks]
            row += [f"{_pct(r[k]['beyond_lidar']['recall'])} / {_pct(r[k]['beyond_lidar']['precision'])}".ljust(13)
                    for k in ks[1:]]
            row += [f"{100 * r[k]['frame']['iou']:.2f}".ljust(9) for k in ks]
            row += [f"{r[k]['accumulate_ms']:.1f}".ljust(8) for k in ks[1:]]
            row += [f"{r[ks[0]]['lidar_steps_ms']:.1f}"]
            lines.append("  ".join(row))
    seg = result.get("second_segment") or {}
    if seg:
        lines += ["second segment off -> on: other carriageway recall (its px) [with it on: of the lidar label, "
                  "of the fused label]; median false road (its px); false road px; frame IoU"]
        rows = []
        for name, r in seg.items():
            o, n = r["off"], r["on"]
            other = (f"{_pct(o['other_segment_recall'])} -> {_pct(n['other_segment_recall'])} "
                     f"({o['other_segment_pixels']})") if o["other_segment_pixels"] else "-"
            if "other_segment_lidar_recall" in n and o["other_segment_pixels"]:  # with the option on
                other += (f" [lidar {_pct(n['other_segment_lidar_recall'])}, "
                          f"fused {_pct(n['other_segment_fused_recall'])}]")
            med = (f"{_pct(o['median_false_road'])} -> {_pct(n['median_false_road'])} "
                   f"({o['median_pixels']})") if o["median_pixels"] else "-"
            rows.append([name, other, med, f"{o['false_road_pixels']} -> {n['false_road_pixels']}",
                         f"{100 * o['frame']['iou']:.2f} -> {100 * n['frame']['iou']:.2f}"])
        width = [max(len(r[c]) for r in rows) for c in range(4)]
        lines += ["  ".join([r[c].ljust(max(width[c], 14)) for c in range(4)] + [r[4]]) for r in rows]
    return "\n".join(lines)


def main(argv=None) -> int:
    from roadtrace.labeler.layouts import open_sequence

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("seqs", nargs="*", help="sequence directories (with ground truth)")
    p.add_argument("--k", default="0,2,5,10", help="accumulate_frames values, the first is the baseline")
    p.add_argument("--components", default="height,gradient")
    p.add_argument("--crf", action="store_true", help="refine with the CRF (default: l > 0.5)")
    p.add_argument("--segment", action="store_true", help="measure the second-segment option (off/on)")
    p.add_argument("--no-accumulate", action="store_true", help="skip the accumulation measure")
    p.add_argument("--accumulate-with-segment", action="store_true",
                   help="the accumulation measure with second_segment on (both options together)")
    p.add_argument("--frames", type=int, default=0, help="at most this many frames per sequence")
    p.add_argument("--pose-noise", type=float, default=0.0, help="m, per axis, native layout only")
    p.add_argument("--yaw-noise", type=float, default=0.0, help="degrees, native layout only")
    p.add_argument("--json", help="write the results here")
    p.add_argument("--table", action="store_true", help="print the README's tables, not the JSON")
    p.add_argument("--show", metavar="JSON", help="print the tables of a result written by --json; no run")
    a = p.parse_args(argv)
    if a.show:
        print(tables(json.loads(Path(a.show).read_text())))
        return 0
    if not a.seqs:
        p.error("seqs: at least one sequence directory (or --show JSON)")
    ks = [int(x) for x in a.k.split(",") if x.strip()]
    comps = tuple(x.strip() for x in a.components.split(",") if x.strip())
    seqs = []
    for d in a.seqs:
        seq = open_sequence(d, None, {})
        if a.pose_noise or a.yaw_noise:
            seq = noisy_sequence(seq, Path(d), a.pose_noise, a.yaw_noise)
        seqs.append((Path(d).name, seq))
    result = {"components": comps, "crf": a.crf, "pose_noise_m": a.pose_noise, "yaw_noise_deg": a.yaw_noise,
              "accumulate_with_segment": a.accumulate_with_segment}
    if not a.no_accumulate:
        result["accumulation"] = run_accumulation(seqs, ks, comps, a.crf, a.frames,
                                                    segment=a.accumulate_with_segment)
    if a.segment:
        result["second_segment"] = run_segment(seqs, comps, a.crf, a.frames)
    text = json.dumps(result, indent=1)
    if a.json:
        Path(a.json).write_text(text)
    print(tables(result) if a.table else text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
