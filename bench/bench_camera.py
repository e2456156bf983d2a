"""Camera side timings: backbones, prototype + label, fusion, dense CRF full vs fast.

    python -m bench.bench_camera [--threads 1] [--repeat 3] [--no-dinov2] [--json FILE]

Scene: the real KITTI frame 000114 resized to the paper's 1224x400, its ego-lane trajectory
and a hand-drawn road polygon as ground truth.  The soft label is realistic: the real
efficientnet-lite0 camera label fused with a lidar-like label (the road polygon with
low-frequency boundary error, pixel noise and blur, unknown above the lidar's range) for two
noise seeds.  The CRF lines give ms per frame and the IoU against the road polygon; the fast
CRF's IoU difference to the full CRF is in IoU points (x100).  ``dinov2`` is timed with a
random ViT-S/14 with 4 registers (the real ViT-g needs its checkpoint and a GPU); the deeper
EfficientNet-Lite1 and -Lite2 (where their weight packages are installed) as ratios to Lite0.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

KITTI = Path(__file__).resolve().parents[1] / "tests" / "data" / "kitti-object-000114" / "000114_image.png"
SIZE = (1224, 400)  # (W, H), the paper's input
# Polygons in the original 1242x375 frame.
ROAD = np.array([(0, 375), (1242, 375), (1242, 282), (980, 262), (760, 242), (690, 228),
                 (560, 215), (540, 226), (440, 288), (50, 308), (0, 310)], np.float64)
TRAJ = np.array([(380, 375), (900, 375), (690, 250), (575, 250)], np.float64)


def scene():
    img = cv2.imread(str(KITTI))
    if img is None:
        raise SystemExit(f"bench_camera: cannot read {KITTI}")
    h0, w0 = img.shape[:2]
    img = cv2.cvtColor(cv2.resize(img, SIZE, interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB)
    scale = np.array([SIZE[0] / w0, SIZE[1] / h0])

    def mask(poly):
        m = np.zeros(img.shape[:2], np.uint8)
        cv2.fillPoly(m, [np.round(poly * scale).astype(np.int32)], 1)
        return m.astype(bool)

    return img, mask(TRAJ), mask(ROAD)


def lidar_like_label(gt: np.ndarray, seed: int) -> np.ndarray:
    """Road polygon with a wavy boundary (~8 px), noise, blur; unknown above lidar range."""
    rng = np.random.default_rng(seed)
    H, W = gt.shape
    sd = (cv2.distanceTransform(gt.astype(np.uint8), cv2.DIST_L2, 5)
          - cv2.distanceTransform((~gt).astype(np.uint8), cv2.DIST_L2, 5))
    off = cv2.resize(rng.normal(0, 8, (8, 24)).astype(np.float32), (W, H),
                     interpolation=cv2.INTER_CUBIC)
    l = 1 / (1 + np.exp(-(sd + off) / 4)) + rng.normal(0, 0.15, (H, W))
    l = np.clip(cv2.GaussianBlur(l.astype(np.float32), (0, 0), 2), 0, 1)
    l[: int(0.63 * H)] = np.nan  # beyond lidar range
    return l


def timed(fn, repeat, warmup=True):
    if warmup:
        fn()
    best, out = float("inf"), None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best * 1000.0, out


def iou(a, b):
    from roadtrace.labeler.metrics import confusion, scores

    c = confusion(a, b)
    return scores(c.tp, c.fp, c.fn)["iou"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_camera", description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=1, help="torch/OpenCV threads (default 1: one core)")
    ap.add_argument("--repeat", type=int, default=3, help="timed runs per stage (best is kept)")
    ap.add_argument("--no-dinov2", action="store_true", help="skip the random-ViT dinov2 timing")
    ap.add_argument("--json", dest="json_file", default=None, help="write the figures as JSON")
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    from roadtrace.labeler.camera import CameraLabeler, create_backbone
    from roadtrace.labeler.config import LabelerConfig
    from roadtrace.labeler.crf import FAST_SCALE, CRFParams, crf_marginal, threshold_label
    from roadtrace.labeler.fusion import fuse_lidar_camera

    cfg = LabelerConfig()
    img, traj, road = scene()
    res: dict = {"image": f"{SIZE[0]}x{SIZE[1]}", "threads": args.threads}
    print(f"camera bench on {KITTI.name} at {SIZE[0]}x{SIZE[1]}, {args.threads} thread(s), best of {args.repeat}")

    eff = create_backbone("efficientnet-lite0", device="cpu")
    ms, feats = timed(lambda: eff.features(img), args.repeat)
    res["backbone_efficientnet_lite0_ms"] = ms
    print(f"  backbone efficientnet-lite0 {eff.layers} stride {eff.stride}, grid {feats.shape[1:3]} x {feats.shape[3]}: {ms:8.1f} ms")
    from roadtrace.labeler.camera.registry import BackboneError

    for name in ("efficientnet-lite1", "efficientnet-lite2"):  # weights: [label] and [backbones]
        try:
            deeper = create_backbone(name, device="cpu")
        except BackboneError as e:
            print(f"  backbone {name}: skipped ({e})")
            continue
        ms_d, f = timed(lambda: deeper.features(img), args.repeat)
        res[f"backbone_{name.replace('-', '_')}_ms"] = ms_d
        print(f"  backbone {name}, grid {f.shape[1:3]} x {f.shape[3]}: {ms_d:8.1f} ms = {ms_d / ms:.2f} x lite0")

    if not args.no_dinov2:
        import timm

        vit = timm.create_model("vit_small_patch14_reg4_dinov2", pretrained=False, img_size=(392, 1218))
        with tempfile.TemporaryDirectory() as d:
            p = Path(d) / "vits14_reg4_random.pth"
            torch.save(vit.state_dict(), p)
            dino = create_backbone("dinov2", checkpoint=p, device="cpu")
        ms, f = timed(lambda: dino.features(img), 1)
        res["backbone_dinov2_vits14_random_ms"] = ms
        print(f"  backbone dinov2 (random ViT-S/14 reg4, depth 12), grid {f.shape[1:3]} x {f.shape[3]}: {ms:8.1f} ms")

    def camera():
        cam = CameraLabeler(eff, cfg)
        return cam.label_from_features(feats[0], traj, img.shape[:2])

    ms, cam = timed(camera, args.repeat)
    res["prototype_and_label_ms"] = ms
    print(f"  prototype + camera label (source {cam.source}, {cam.n_trajectory_patches} traj patches): {ms:8.1f} ms")
    print(f"    camera label alone, l > 0.5: IoU {iou(threshold_label(cam.label), road) * 100:.2f}")

    lidar = [lidar_like_label(road, s) for s in (0, 1)]
    ms, _ = timed(lambda: fuse_lidar_camera(lidar[0], cam.label), args.repeat)
    res["fusion_ms"] = ms
    print(f"  fusion: {ms:8.1f} ms")

    params = CRFParams.from_config(cfg)
    softs = [fuse_lidar_camera(l, cam.label) for l in lidar]
    res["crf_threshold_iou"] = float(np.mean([iou(threshold_label(s), road) for s in softs]))
    crf_reps = max(1, args.repeat - 1)
    full_ms, full_masks = [], []
    for soft in softs:
        ms, q = timed(lambda: crf_marginal(img, soft, params, "full"), crf_reps, warmup=False)
        full_ms.append(ms)
        full_masks.append(q > 0.5)
    full_ms = float(np.mean(full_ms))
    full_iou = float(np.mean([iou(m, road) for m in full_masks]))
    res["crf_full"] = {"ms": full_ms, "iou": full_iou}
    print(f"  CRF ({params.iterations} iterations; mean over {len(softs)} soft labels):")
    print(f"    {'no CRF (l > 0.5)':14s}             IoU {res['crf_threshold_iou'] * 100:6.2f}")
    print(f"    {'full':14s} {full_ms:8.1f} ms  IoU {full_iou * 100:6.2f}")
    for scale in sorted({FAST_SCALE, 0.5, 0.25}, reverse=True):
        ms_all, ious, agree = [], [], []
        for soft, fm in zip(softs, full_masks):
            ms, q = timed(lambda: crf_marginal(img, soft, params, "fast", scale), crf_reps, warmup=False)
            ms_all.append(ms)
            ious.append(iou(q > 0.5, road))
            agree.append(iou(q > 0.5, fm))
        ms, v, ag = float(np.mean(ms_all)), float(np.mean(ious)), float(np.mean(agree))
        name = f"fast@{scale:g}"
        print(f"    {name:14s} {ms:8.1f} ms  IoU {v * 100:6.2f}  (vs full {100 * (v - full_iou):+5.2f} pts, "
              f"masks agree {ag * 100:5.1f}% IoU, time x{ms / full_ms:.3f} of full)")
        res[f"crf_{name}"] = {"ms": ms, "iou": v, "iou_minus_full_points": 100 * (v - full_iou),
                              "agreement_with_full": ag, "time_ratio_to_full": ms / full_ms}
    fast = res[f"crf_fast@{FAST_SCALE:g}"]
    print(f"  default fast CRF (scale {FAST_SCALE}): {fast['ms']:.1f} ms vs full {full_ms:.1f} ms "
          f"(ratio {fast['time_ratio_to_full']:.3f}), IoU difference {fast['iou_minus_full_points']:+.2f} points")
    post = res["prototype_and_label_ms"] + res["fusion_ms"] + fast["ms"]
    print(f"  camera side after the backbone (prototype + label + fusion + fast CRF): {post:.1f} ms")
    res["after_backbone_ms"] = post
    if args.json_file:
        Path(args.json_file).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
