"""The predictor against its own autolabels (issue 12): train on the autolabels of some
sequences, score autolabel and predictor on the *same* held-out frames of others.

    python -m bench.predictor_report OUT [--train countryside:501,suburb:502]
        [--heldout countryside:601,suburb:602] [--frames 16] [--heldout-frames 8]
        [--epochs 12[,30]] [--height 272 --width 816] [--run NAME] [training options...]

1. Synthesizes every sequence that is not there yet (``roadtrace synth --family F --seed S``,
   the demo's ``synthesize_scenes``) under OUT/data; the defaults are the demo's seeds, so a
   sequence of the demo is the same bytes here.  Training and held-out seeds must differ.
2. Autolabels all of them with the default configuration (``roadtrace autolabel``, the demo's
   ``autolabel_sequences``) under OUT/labels; a complete autolabel directory is reused.
   ``--params FILE`` lays a labeler params file over the defaults: its labels go under
   OUT/labels-STEM (STEM: the file's name without suffix) and its run is named ...-STEM, so
   the same OUT compares configurations on the same synthesized sequences.
3. Trains the embedded arch (the demo's: LR-ASPP on EfficientNet-Lite0 from its packaged
   ImageNet weights; batch 8, precise BN on 4 batches) on the *training* sequences' autolabels only (``predictor.train.train``) into
   OUT/runs/RUN.  The held-out autolabel dirs are its validation set, a monitor only: the
   report scores ``last.pt`` (``best.pt`` is picked on held-out ground truth, so it is not
   used).
4. Predicts the held-out frames at their own resolution (``predictor.predict.predict_sequence``,
   what ``roadtrace predict`` does) and prints, on the frames that have an autolabel, a
   prediction and ground truth, the autolabel IoU and the predictor IoU against the ground
   truth and the gap, TP/FP/FN summed per scene family and over all (``core.metrics``).
   ``--epochs 12,30`` scores the run after 12 epochs, then continues it (``resume``: the same
   as one 30-epoch run, the learning rate is constant) and scores it again.

Everything, per-frame counts included, is in OUT/runs/RUN/report-eN.json (report.json: the
last stage); the table in report-eN.txt.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from roadtrace import demo
from roadtrace.core import atomic
from roadtrace.core.metrics import Confusion, confusion

DEFAULT_TRAIN = ",".join(f"{f}:{s}" for n, (f, s) in demo.SCENES.items() if not n.startswith("heldout"))
DEFAULT_HELDOUT = ",".join(f"{f}:{s}" for n, (f, s) in demo.SCENES.items() if n.startswith("heldout"))


def parse_specs(text: str, what: str) -> list[tuple[str, int]]:
    """"family:seed,family:seed" -> [(family, seed)]; errors name ``what``."""
    from roadtrace.datasets.synthetic.world import FAMILIES

    out = []
    for item in (x for x in text.split(",") if x):
        fam, _, seed = item.partition(":")
        if fam not in FAMILIES:
            raise SystemExit(f"{what}: unknown family {fam!r} (known: {', '.join(FAMILIES)})")
        try:
            out.append((fam, int(seed)))
        except ValueError:
            raise SystemExit(f"{what}: {item!r} is not FAMILY:SEED") from None
    if not out:
        raise SystemExit(f"{what}: no sequences")
    return out


def sequence_name(family: str, seed: int, heldout: bool) -> str:
    """The demo's name for its (family, seed), so the demo's sequences are reused; else
    FAMILY-SEED (held out: heldout-FAMILY-SEED)."""
    for name, (f, s) in demo.SCENES.items():
        if (f, s) == (family, seed) and name.startswith("heldout") == heldout:
            return name
    return ("heldout-" if heldout else "") + f"{family}-{seed}"


def autolabel_complete(d: Path) -> bool:
    p = d / "manifest.json"
    try:
        return p.is_file() and json.loads(p.read_text()).get("status") == "complete"
    except json.JSONDecodeError:
        return False


def score_frames(gt: dict[str, object], masks: dict[str, dict[str, object]]) -> dict[str, dict[str, list[int]]]:
    """Per frame, the [TP, FP, FN] of each named mask set against ``gt`` (frame -> mask) on the
    frames every set has: {frame: {name: [tp, fp, fn]}}."""
    frames = [f for f in gt if all(f in m for m in masks.values())]
    out = {}
    for f in frames:
        out[f] = {}
        for name, m in masks.items():
            c = confusion(m[f], gt[f], name=f"{name} {f}")
            out[f][name] = [c.tp, c.fp, c.fn]
    return out


def summed(counts: list[list[int]]) -> dict[str, float | int]:
    c = Confusion(sum(x[0] for x in counts), sum(x[1] for x in counts), sum(x[2] for x in counts))
    return {"tp": c.tp, "fp": c.fp, "fn": c.fn, **c.scores()}


def summarize(per_seq: dict[str, dict], family_of: dict[str, str]) -> dict[str, dict]:
    """Per family and "all": frames, and the summed scores of "autolabel" and "predictor"."""
    groups: dict[str, list[str]] = {}
    for seq in per_seq:
        groups.setdefault(family_of[seq], []).append(seq)
    groups["all"] = list(per_seq)
    out = {}
    for g, seqs in groups.items():
        rows = [c for s in seqs for c in per_seq[s].values()]
        out[g] = {"frames": len(rows), **{k: summed([r[k] for r in rows]) for k in ("autolabel", "predictor")}}
        out[g]["gap"] = out[g]["predictor"]["iou"] - out[g]["autolabel"]["iou"]
    return out


def format_table(summary: dict[str, dict]) -> str:
    lines = [f"{'family':<14}{'frames':>7}{'autolabel':>11}{'predictor':>11}{'gap':>7}"
             f"{'pred PRE':>10}{'pred REC':>10}"]
    for g, v in summary.items():
        lines.append(f"{g:<14}{v['frames']:>7}{100 * v['autolabel']['iou']:>11.1f}"
                     f"{100 * v['predictor']['iou']:>11.1f}{100 * v['gap']:>+7.1f}"
                     f"{100 * v['predictor']['precision']:>10.1f}{100 * v['predictor']['recall']:>10.1f}")
    return "\n".join(lines)


def read_masks(d: Path, frames) -> dict[str, object]:
    return {f: atomic.read_mask(d / "labels" / f"{f}.png", what=f"mask {f}") for f in frames
            if (d / "labels" / f"{f}.png").is_file()}


def ground_truth(seq_dir: Path) -> dict[str, object]:
    from roadtrace.labeler.layouts import open_sequence

    seq = open_sequence(seq_dir)
    out = {}
    for i, name in enumerate(seq.frame_names):
        _, gt = seq.image_and_gt(i)
        if gt is not None:
            out[name] = gt
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    a = p.add_argument
    a("out", metavar="OUT", help="data, labels and runs go here (reused when present)")
    a("--train", default=DEFAULT_TRAIN, help=f"training sequences FAMILY:SEED,... (default {DEFAULT_TRAIN})")
    a("--heldout", default=DEFAULT_HELDOUT, help=f"held-out sequences (default {DEFAULT_HELDOUT})")
    a("--frames", type=int, default=16, help="frames per training sequence (default 16, the demo's)")
    a("--heldout-frames", type=int, default=8, help="frames per held-out sequence (default 8)")
    a("--every", type=float, default=6.0, help="metres between frames (default 6, the demo's)")
    a("--size", default="1224x400", help="synthetic image WIDTHxHEIGHT (default 1224x400, the demo's)")
    a("--workers", type=int, default=1, help="autolabel worker processes")
    a("--params", default=None, metavar="FILE",
      help="labeler params file over the defaults (labels in OUT/labels-STEM, run named ...-STEM)")
    a("--run", default=None, help="run name under OUT/runs (default: from the training options)")
    a("--arch", default=demo.EMBEDDED_ARCH, help=f"segmenter (default {demo.EMBEDDED_ARCH}, the demo's embedded arch)")
    a("--epochs", default="12", help="epochs (default 12, the demo's); N,M,...: train to N, score, "
                                     "continue the same run to M, score again")
    a("--height", type=int, default=demo.EMBEDDED_SIZE[1],
      help=f"training height (default {demo.EMBEDDED_SIZE[1]}, the demo's)")
    a("--width", type=int, default=demo.EMBEDDED_SIZE[0],
      help=f"training width (default {demo.EMBEDDED_SIZE[0]}, the demo's)")
    a("--batch-size", type=int, default=demo.TRAIN_SETTINGS["batch_size"])
    a("--precise-bn", type=int, default=demo.TRAIN_SETTINGS["precise_bn"])
    a("--lr", type=float, default=None, help="Adam learning rate (default TrainConfig's)")
    a("--lr-schedule", choices=("constant", "cosine"), default="constant",
      help="constant (default) or cosine (a staged --epochs N,M re-plans it over each stage's total)")
    a("--label-target", choices=("hard", "soft"), default="hard")
    a("--ema-decay", type=float, default=None, help="score a moving average of the weights (TrainConfig)")
    a("--ignore-soft", type=float, nargs=2, metavar=("LO", "HI"), default=None)
    a("--confidence-weight", action="store_true")
    a("--no-augment", action="store_true")
    a("--backbone-weights", default="auto", metavar="FILE|auto|packaged|none",
      help="initial backbone weights (default auto: the packaged ImageNet weights when the arch has them)")
    a("--device", default="auto", help="auto | cpu | cuda | cuda:N (default auto)")
    a("--train-workers", type=int, default=2, help="data-loader processes (default 2)")
    a("--seed", type=int, default=0)
    a("--threads", type=int, default=2, help="torch threads (default 2)")


def run_name(a) -> str:
    parts = [f"e{parse_epochs(a.epochs)[0]}", f"{a.width}x{a.height}"]
    if a.arch != "lraspp_mobilenet_v3_large":
        parts.insert(0, a.arch)
    if a.lr_schedule != "constant":
        parts.append(a.lr_schedule)
    if a.label_target != "hard":
        parts.append(a.label_target)
    if a.ema_decay is not None:
        parts.append(f"ema{a.ema_decay:g}")
    if a.ignore_soft:
        parts.append(f"ign{a.ignore_soft[0]:g}-{a.ignore_soft[1]:g}")
    if a.confidence_weight:
        parts.append("conf")
    if a.no_augment:
        parts.append("noaug")
    if a.lr is not None:
        parts.append(f"lr{a.lr:g}")
    if a.seed:
        parts.append(f"s{a.seed}")
    if a.params:
        parts.append(Path(a.params).stem)
    return "-".join(parts)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.predictor_report", description=__doc__.split("\n")[0])
    add_arguments(p)
    a = p.parse_args(argv)
    import torch

    from roadtrace.predictor.config import TrainConfig
    from roadtrace.predictor.predict import predict_sequence
    from roadtrace.predictor.train import train

    torch.set_num_threads(a.threads)
    t0 = time.time()
    out = Path(a.out).resolve()
    params = None
    if a.params:
        from roadtrace.labeler.config import ConfigError, read_params

        params = Path(a.params).resolve()
        try:
            read_params(params)  # a bad key or value is named before anything is made
        except ConfigError as e:
            raise SystemExit(f"--params: {e}") from None
    data, labels = out / "data", out / ("labels" if params is None else f"labels-{params.stem}")
    train_specs, held_specs = parse_specs(a.train, "--train"), parse_specs(a.heldout, "--heldout")
    if {s for _, s in train_specs} & {s for _, s in held_specs}:
        raise SystemExit("--train and --heldout must use different seeds")
    w, _, h = a.size.partition("x")
    size = ["--width", w, "--height", h]
    train_names = [sequence_name(f, s, False) for f, s in train_specs]
    held_names = [sequence_name(f, s, True) for f, s in held_specs]
    family_of = {sequence_name(f, s, ho): f for ho, specs in ((False, train_specs), (True, held_specs))
                 for f, s in specs}

    print("== synthesize", flush=True)
    demo.synthesize_scenes(data, {n: (family_of[n], s, a.frames) for n, (_, s) in zip(train_names, train_specs)}
                           | {n: (family_of[n], s, a.heldout_frames) for n, (_, s) in zip(held_names, held_specs)},
                           a.every, size)
    print(f"== autolabel ({'default configuration' if params is None else f'defaults with {params}'})", flush=True)
    todo = [n for n in train_names + held_names if not autolabel_complete(labels / n)]
    demo.autolabel_sequences(data, labels, todo, a.workers, params)

    stages = parse_epochs(a.epochs)
    name = a.run or run_name(a)
    run_dir = out / "runs" / name
    overrides = dict(data=tuple(str(labels / n) for n in train_names),
                     val_data=tuple(str(labels / n) for n in held_names), out=str(run_dir),
                     arch=a.arch, epochs=stages[0], height=a.height, width=a.width, batch_size=a.batch_size,
                     precise_bn=a.precise_bn, label_target=a.label_target, lr_schedule=a.lr_schedule,
                     ignore_soft=tuple(a.ignore_soft) if a.ignore_soft else None,
                     confidence_weight=a.confidence_weight, augment=not a.no_augment,
                     workers=a.train_workers, seed=a.seed, device=a.device,
                     backbone_weights=demo.backbone_weights_for(a.arch, a.backbone_weights),
                     ema_decay=a.ema_decay)
    if a.lr is not None:
        overrides["lr"] = a.lr
    config = TrainConfig(**overrides)
    ckpt = run_dir / "last.pt"
    if ckpt.is_file() and not _same_run(_stored_config(run_dir), config.to_dict()):
        raise SystemExit(f"{run_dir} already holds a run with other settings; remove it or pass another --run")
    train_auto = {}
    for n in train_names:  # what the predictor was taught with: its labels against the truth
        rows = score_frames(ground_truth(data / n), {"autolabel": read_masks(labels / n, _labelled(labels / n))})
        train_auto[n] = summed([r["autolabel"] for r in rows.values()])["iou"]
    for epochs in stages:  # each stage continues the last one (resume: as one longer run)
        done = _epochs_done(run_dir) if ckpt.is_file() else 0
        stage_json = run_dir / f"report-e{epochs}.json"
        if done > epochs:
            if not stage_json.is_file():
                raise SystemExit(f"{run_dir} is trained to {done} epochs, past {epochs}; pass another --run")
            print((run_dir / f"report-e{epochs}.txt").read_text(), end="", flush=True)
            continue
        t_train = time.time()
        if done == epochs:
            print(f"== reuse {ckpt} ({done} epochs)", flush=True)
            history = json.loads((run_dir / "history.json").read_text())["epochs"]
        else:
            print(f"== train {a.arch} on {', '.join(train_names)} (epochs {done + 1}-{epochs} at "
                  f"{a.width}x{a.height})", flush=True)
            history = train(config.replace(epochs=epochs, resume=done > 0), progress=False)["history"]
        train_min = (time.time() - t_train) / 60

        print("== predict the held-out frames and score them", flush=True)
        per_seq = {}
        for n in held_names:
            pred_dir = run_dir / f"pred-e{epochs}" / n
            predict_sequence(data / n, ckpt, pred_dir, device=a.device, progress=False)
            gt = ground_truth(data / n)
            per_seq[n] = score_frames(gt, {"autolabel": read_masks(labels / n, _labelled(labels / n)),
                                           "predictor": read_masks(pred_dir, gt)})
        summary = summarize(per_seq, family_of)
        title = (f"predictor ({a.arch}, {epochs} epochs at {a.width}x{a.height}, run {name}) trained on the "
                 f"autolabels of {', '.join(train_names)}; scored with its autolabels on the same held-out "
                 f"frames of {', '.join(held_names)} against ground truth (IoU x 100, TP/FP/FN summed)")
        text = "\n".join([
            title, format_table(summary),
            "autolabel IoU of the training sequences: " + ", ".join(f"{n} {100 * v:.1f}" for n, v in train_auto.items()),
            "held-out IoU per epoch at the training size (monitor only, last.pt is scored): "
            + " ".join(f"{100 * e['val_iou_gt']:.1f}" for e in history if e.get("val_iou_gt") is not None),
            f"this stage trained {train_min:.1f} min; {(time.time() - t0) / 60:.1f} min since the start"])
        print(text, flush=True)
        report = {
            "train": train_names, "heldout": held_names, "families": family_of,
            "config": config.replace(epochs=epochs).to_dict(), "epochs": epochs,
            "checkpoint": str(ckpt), "summary": summary, "per_frame": per_seq,
            "train_autolabel_iou": train_auto, "epoch_val_iou_gt": [e.get("val_iou_gt") for e in history],
            "epoch_seconds": [e.get("time_s") for e in history],
            "stage_train_minutes": round(train_min, 2), "minutes": round((time.time() - t0) / 60, 2)}
        for stem in (f"report-e{epochs}", "report"):  # report.json: the last stage
            atomic.write_json(run_dir / f"{stem}.json", report)
            atomic.write_text(run_dir / f"{stem}.txt", text + "\n")
    return 0


def parse_epochs(text: str) -> list[int]:
    """"12" or "12,30" (stages of one run, each scored) -> increasing positive ints."""
    try:
        stages = [int(x) for x in str(text).split(",") if x]
    except ValueError:
        raise SystemExit(f"--epochs: {text!r} is not N or N,M,...") from None
    if not stages or any(e <= 0 for e in stages) or stages != sorted(set(stages)):
        raise SystemExit(f"--epochs: {text!r} must be increasing positive numbers")
    return stages


def _labelled(d: Path) -> list[str]:
    return json.loads((d / "manifest.json").read_text())["frames"]


def _same_run(stored: dict | None, config: dict) -> bool:
    """Same settings apart from how far it was trained (epochs, resume)."""
    if stored is None:
        return False
    skip = ("epochs", "resume")
    return {k: v for k, v in stored.items() if k not in skip} == {k: v for k, v in config.items() if k not in skip}


def _stored_config(run_dir: Path) -> dict | None:
    try:
        return json.loads((run_dir / "config.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _epochs_done(run_dir: Path) -> int:
    try:
        return len(json.loads((run_dir / "history.json").read_text())["epochs"])
    except (OSError, json.JSONDecodeError, KeyError):
        return 0


if __name__ == "__main__":
    sys.exit(main())
