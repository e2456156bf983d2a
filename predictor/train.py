"""Train a road segmenter on autolabels (the paper's recipe by default).

Loss: binary cross-entropy on the autolabel (+ ``dice_weight`` x soft dice).  Adam.  After every
epoch the model is scored on the held-out sequences: IoU against the ground truth of the
frames that have it, and against the autolabels of all frames; ``val_iou`` (the ground-truth
IoU when any validation frame has ground truth, else the autolabel IoU) picks ``best.pt``.
IoU sums TP/FP/FN over all frames (method.md section 14), at the training resolution.

RUN_DIR/last.pt (with the optimiser state, for ``resume``), RUN_DIR/best.pt,
RUN_DIR/history.json (per-epoch metrics and per-step losses), RUN_DIR/config.json.
"""
from __future__ import annotations

import copy
import math
import random
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

from roadtrace.core.errors import ConfigError
from roadtrace.core import atomic
from roadtrace.core import device as core_device
from roadtrace.core.metrics import Confusion, confusion

from .augment import Augmenter
from .checkpoint import CheckpointError, load_checkpoint, make_checkpoint, save_checkpoint
from .config import TrainConfig, from_mapping
from .data import RoadDataset, read_autolabel_dir, split_train_val
from .models import RoadSegmenter, build_segmenter, load_weights_file


def resolve_device(name: str) -> torch.device:
    """``device`` (auto | cpu | cuda | cuda:N) as a torch device (``core.device``)."""
    return torch.device(core_device.resolve_device(name, core_device.cuda_count(torch), "device"))


def scheduled_lr(base: float, step: int, total: int, schedule: str, floor: float = 0.05) -> float:
    """The learning rate at optimiser step ``step`` of ``total``: ``base`` throughout
    (constant), or a half cosine from ``base`` down to ``floor * base`` at the last step."""
    if schedule == "constant" or total <= 1:
        return base
    t = min(max(step / (total - 1), 0.0), 1.0)
    return base * (floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * t)))


def dice_loss(logits: torch.Tensor, target: torch.Tensor, eps: float = 1.0,
              weight: torch.Tensor | None = None) -> torch.Tensor:
    p = torch.sigmoid(logits).flatten(1)
    t = target.flatten(1)
    if weight is not None:  # a pixel of weight 0 counts on neither side
        w = weight.flatten(1)
        p, t = p * w, t * w
    inter = (p * t).sum(1)
    return (1 - (2 * inter + eps) / (p.sum(1) + t.sum(1) + eps)).mean()


def segmentation_loss(logits: torch.Tensor, target: torch.Tensor, dice_weight: float,
                      weight: torch.Tensor | None = None) -> torch.Tensor:
    """BCE (+ ``dice_weight`` x soft dice); with ``weight`` (same shape, >= 0) the BCE is the
    weighted mean sum(w * bce) / sum(w), so pixels of weight 0 do not count at all."""
    if weight is None:
        loss = F.binary_cross_entropy_with_logits(logits, target)
    else:
        bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
        loss = (bce * weight).sum() / weight.sum().clamp_min(1e-6)
    if dice_weight > 0:
        loss = loss + dice_weight * dice_loss(logits, target, weight=weight)
    return loss


def pixel_weights(soft: torch.Tensor, ignore_soft: tuple[float, float] | None,
                  confidence_weight: bool) -> torch.Tensor | None:
    """Per-pixel loss weights from the fused soft label ``soft`` in [0, 1]: 0 where
    ``ignore_soft[0] < soft < ignore_soft[1]``; times |2 soft - 1| with ``confidence_weight``
    (a pixel the fusion is sure of weighs 1, one at 0.5 weighs 0).  None: no weighting."""
    if ignore_soft is None and not confidence_weight:
        return None
    w = torch.ones_like(soft)
    if ignore_soft is not None:
        lo, hi = ignore_soft
        w = torch.where((soft > lo) & (soft < hi), torch.zeros_like(w), w)
    if confidence_weight:
        w = w * (2 * soft - 1).abs()
    return w


def loss_inputs(batch: dict, config: TrainConfig, device: torch.device) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The training target (the binary autolabel, or the soft label with ``label_target``
    "soft") and the per-pixel weights (``pixel_weights``) of a batch."""
    labels = batch["label"].to(device, non_blocking=True)
    if not config.uses_soft:
        return labels, None
    soft = batch["soft"].to(device, non_blocking=True)
    target = soft if config.label_target == "soft" else labels
    return target, pixel_weights(soft, config.ignore_soft, config.confidence_weight)


@torch.no_grad()
def evaluate(seg: RoadSegmenter, loader: DataLoader, device: torch.device, threshold: float,
             dice_weight: float = 0.0, progress: bool = False) -> dict[str, Any]:
    """Validation metrics of ``seg`` on ``loader`` (see the module docstring)."""
    from tqdm import tqdm

    seg.eval()
    auto = gt = mixed = Confusion(0, 0, 0)
    losses, frames, with_gt = [], 0, 0
    logit_threshold = math.log(threshold / (1 - threshold))
    for batch in tqdm(loader, desc="validate", leave=False, disable=not progress, file=sys.stderr):
        images = batch["image"].to(device, non_blocking=True)
        labels = batch["label"].to(device, non_blocking=True)
        logits = seg(images).float()
        losses.append(float(segmentation_loss(logits, labels, dice_weight)) * len(images))
        pred = (logits > logit_threshold).cpu()
        labels = labels.cpu() > 0.5
        has = batch["has_gt"].bool()
        auto = auto + confusion(pred.numpy(), labels.numpy())
        if has.any():
            gt = gt + confusion(pred[has].numpy(), (batch["gt"][has] > 0).numpy())
        target = torch.where(has.view(-1, 1, 1), batch["gt"] > 0, labels)
        mixed = mixed + confusion(pred.numpy(), target.numpy())
        frames += len(images)
        with_gt += int(has.sum())
    on = "gt" if with_gt == frames else ("autolabel" if with_gt == 0 else "gt+autolabel")
    main = gt if with_gt == frames else (auto if with_gt == 0 else mixed)
    s = main.scores()
    return {
        "val_iou": s["iou"],
        "val_iou_on": on,
        "val_precision": s["precision"],
        "val_recall": s["recall"],
        "val_f1": s["f1"],
        "val_iou_gt": gt.scores()["iou"] if with_gt else None,
        "val_iou_autolabel": auto.scores()["iou"],
        "val_loss": sum(losses) / max(frames, 1),
        "val_frames": frames,
        "val_frames_with_gt": with_gt,
    }


@torch.no_grad()
def recalibrate_batchnorm(seg: RoadSegmenter, loader: DataLoader, device: torch.device, batches: int) -> int:
    """Re-estimate every BatchNorm's running mean/var as the plain average over ``batches``
    training batches ("precise BN").  MobileNetV3's BatchNorm momentum is 0.01, so after a
    short run its running statistics still sit near their initial values and the eval-mode
    model is poor; this fixes the statistics without touching a weight.  Returns batches used.
    Only the BatchNorms run in training mode: dropout and stochastic depth stay off, so the
    statistics are those of the network that predicts."""
    bns = [m for m in seg.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    if not bns or batches <= 0:
        return 0
    saved = [m.momentum for m in bns]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative moving average
    seg.eval()
    for m in bns:
        m.train()
    used = 0
    try:
        for batch in loader:
            if len(batch["image"]) < 2:
                continue
            seg(batch["image"].to(device, non_blocking=True))
            used += 1
            if used >= batches:
                break
    finally:
        for m, mom in zip(bns, saved):
            m.momentum = mom
    return used


# --- training ----------------------------------------------------------------------------


def resume_config(run_dir: str | Path) -> dict[str, Any]:
    """The config stored in RUN_DIR/last.pt (what ``--resume`` continues)."""
    ckpt = load_checkpoint(Path(run_dir) / "last.pt")
    return dict(ckpt["config"])


def ema_decay_at(decay: float, step: int) -> float:
    """The decay for the update after ``step`` earlier ones: min(decay, (1 + step) / (10 + step)),
    the usual warm-up (TensorFlow's ExponentialMovingAverage with num_updates), so a short run's
    average is not held at its initial weights (0.99 from the first step averages over ~100
    steps; the demo's recipe has 48)."""
    if step < 0:
        raise ValueError(f"step: must be >= 0, got {step}")
    return min(float(decay), (1.0 + step) / (10.0 + step))


@torch.no_grad()
def ema_update(ema: torch.nn.Module, model: torch.nn.Module, decay: float) -> None:
    """w_ema <- decay w_ema + (1 - decay) w for every parameter; buffers (BatchNorm
    statistics) are copied, to be re-estimated by precise BN when it is on."""
    for e, p in zip(ema.parameters(), model.parameters()):
        e.lerp_(p.detach(), 1.0 - decay)
    for e, b in zip(ema.buffers(), model.buffers()):
        e.copy_(b)


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)


def _write_history(run_dir: Path, config: TrainConfig, split: str, history: list[dict]) -> None:
    atomic.write_json(run_dir / "history.json", {"config": config.to_dict(), "split": split, "epochs": history})


def train(config: TrainConfig, *, progress: bool = True,
          log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Train per ``config``; returns a summary (paths, epochs run, best metric, history)."""
    from tqdm import tqdm

    log = log or (lambda msg: print(msg, file=sys.stderr))
    run_dir = Path(config.out)
    last_path, best_path = run_dir / "last.pt", run_dir / "best.pt"
    if last_path.exists() and not config.resume:
        raise ConfigError(f"out: {run_dir} already holds last.pt; pass --resume to continue it or choose another --out")
    device = resolve_device(config.device)
    _seed_everything(config.seed)

    data = [read_autolabel_dir(d) for d in config.data]
    val_data = [read_autolabel_dir(d) for d in config.val_data]
    split = split_train_val(data, val_data, config.val_fraction, config.val_gap)
    log(split.description)
    augmenter = Augmenter() if config.augment else None
    train_ds = RoadDataset(split.train, config.height, config.width, augmenter, seed=config.seed,
                           soft=config.uses_soft)
    val_ds = RoadDataset(split.val, config.height, config.width, None)
    if len(train_ds) < 2:
        raise ConfigError(f"data: {len(train_ds)} training frames; at least 2 are needed")
    trained_on = [d.trained_on(frames=len(f)) for d, f in split.train]
    validated_on = [d.trained_on(frames=len(f)) for d, f in split.val]

    seg = build_segmenter(config.arch)
    ema: RoadSegmenter | None = None
    optimizer = torch.optim.Adam(seg.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    start_epoch, global_step, best_metric, history = 0, 0, -math.inf, []
    if config.resume:
        if not last_path.is_file():
            raise ConfigError(f"resume: {last_path} does not exist")
        ckpt = load_checkpoint(last_path)
        size = ckpt["input_size"]
        if ckpt["arch"] != config.arch or (size["height"], size["width"]) != (config.height, config.width):
            raise ConfigError(
                f"resume: {last_path} is {ckpt['arch']} at {size['height']}x{size['width']}, "
                f"not {config.arch} at {config.height}x{config.width}"
            )
        seg.net.load_state_dict(ckpt.get("train_state_dict", ckpt["state_dict"]))
        if config.ema_decay is not None:
            ema = copy.deepcopy(seg)
            ema.net.load_state_dict(ckpt["state_dict"])  # the average, when the run kept one
        if "optimizer" not in ckpt:
            raise CheckpointError(f"resume: {last_path} has no optimizer state")
        optimizer.load_state_dict(ckpt["optimizer"])
        for group in optimizer.param_groups:  # a new --lr on resume wins
            group["lr"] = config.lr
        start_epoch = int(ckpt["epoch"]) + 1
        global_step = int(ckpt.get("global_step", 0))
        best_metric = float(ckpt.get("best_metric", -math.inf))
        history = list(ckpt.get("history", []))
        log(f"resumed {last_path}: epoch {start_epoch}, step {global_step}")
    elif config.backbone_weights:
        report = load_weights_file(seg, config.backbone_weights)
        log(f"loaded {report.kind} weights from {config.backbone_weights}: {report.loaded} tensors"
            + (f", {len(report.skipped)} head tensors of another shape left random" if report.skipped else ""))
    if config.ema_decay is not None and ema is None:
        ema = copy.deepcopy(seg)  # starts from the initial (or loaded) weights
    seg.to(device)
    if ema is not None:
        ema.to(device)
    for state in optimizer.state.values():  # optimiser moments follow the model's device
        for k, v in state.items():
            if isinstance(v, torch.Tensor) and k != "step":
                state[k] = v.to(device)

    run_dir.mkdir(parents=True, exist_ok=True)
    atomic.write_json(run_dir / "config.json", config.to_dict())
    pin = device.type == "cuda"
    val_loader = DataLoader(val_ds, batch_size=config.batch_size, shuffle=False,
                            num_workers=config.workers, pin_memory=pin)
    epochs_run = 0
    per_epoch = len(train_ds) // config.batch_size if len(train_ds) > config.batch_size else 1
    total_steps = config.epochs * max(per_epoch, 1)
    if config.max_steps is not None:
        total_steps = min(total_steps, config.max_steps)
    for epoch in range(start_epoch, config.epochs):
        if config.max_steps is not None and global_step >= config.max_steps:
            break
        t0 = time.time()
        loader = DataLoader(
            train_ds, batch_size=config.batch_size, shuffle=True, num_workers=config.workers,
            drop_last=len(train_ds) > config.batch_size, pin_memory=pin,
            generator=torch.Generator().manual_seed(config.seed * 1000 + epoch),
        )
        seg.train()
        step_losses: list[float] = []
        bar = tqdm(loader, desc=f"epoch {epoch + 1}/{config.epochs}", disable=not progress, file=sys.stderr)
        for batch in bar:
            if len(batch["image"]) < 2:
                continue  # BatchNorm cannot train on a single sample
            images = batch["image"].to(device, non_blocking=True)
            target, weight = loss_inputs(batch, config, device)
            logits = seg(images)
            loss = segmentation_loss(logits.float(), target, config.dice_weight, weight)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"training loss is {float(loss)} at step {global_step}; lower --lr")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            for group in optimizer.param_groups:  # from the step count: a resumed run goes on alike
                group["lr"] = scheduled_lr(config.lr, global_step, total_steps, config.lr_schedule)
            optimizer.step()
            if ema is not None:
                ema_update(ema, seg, ema_decay_at(config.ema_decay, global_step))
            global_step += 1
            step_losses.append(loss.item())
            bar.set_postfix(loss=f"{step_losses[-1]:.4f}")
            if config.max_steps is not None and global_step >= config.max_steps:
                break
        bar.close()
        model = seg if ema is None else ema  # what is validated and saved
        if config.precise_bn:
            recalibrate_batchnorm(model, loader, device, config.precise_bn)
        metrics = evaluate(model, val_loader, device, config.threshold, config.dice_weight, progress)
        metrics["train_loss"] = float(np.mean(step_losses)) if step_losses else None
        entry = {"epoch": epoch, "steps": len(step_losses), "global_step": global_step,
                 "lr": optimizer.param_groups[0]["lr"], "time_s": round(time.time() - t0, 3),
                 **metrics, "step_loss": step_losses}
        history.append(entry)
        improved = metrics["val_iou"] > best_metric
        if improved:
            best_metric = metrics["val_iou"]
        common = dict(config=config.to_dict(), epoch=epoch, metrics=metrics, trained_on=trained_on,
                      input_size=(config.height, config.width))
        if improved:
            save_checkpoint(best_path, make_checkpoint(model, **common, extra={"validated_on": validated_on}))
        raw = {} if ema is None else {"train_state_dict": {k: v.detach().cpu().clone()
                                                           for k, v in seg.net.state_dict().items()}}
        save_checkpoint(last_path, make_checkpoint(model, **common, extra={
            "validated_on": validated_on, "optimizer": optimizer.state_dict(), "history": history,
            "best_metric": best_metric, "global_step": global_step, **raw}))
        _write_history(run_dir, config, split.description, history)
        epochs_run += 1
        log(f"epoch {epoch + 1}/{config.epochs}: train loss {metrics['train_loss'] if metrics['train_loss'] is not None else float('nan'):.4f}, "
            f"val IoU {metrics['val_iou']:.4f} ({metrics['val_iou_on']}), val loss {metrics['val_loss']:.4f}"
            + (" [best]" if improved else ""))
    return {
        "run_dir": str(run_dir),
        "best": str(best_path),
        "last": str(last_path),
        "epochs_run": epochs_run,
        "global_step": global_step,
        "best_val_iou": best_metric,
        "split": split.description,
        "history": history,
    }


def config_for_resume(run_dir: str | Path, **overrides) -> TrainConfig:
    """RUN_DIR/last.pt's config with ``overrides`` on top and resume on."""
    stored = resume_config(run_dir)
    stored.pop("resume", None)
    return from_mapping({**stored, **overrides, "resume": True, "out": str(run_dir)})
