"""What each pixel teaches: the soft-label target, the ignore band and the confidence weight
(TrainConfig.label_target / ignore_soft / confidence_weight), from the loss to the data."""
from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest
import torch

try:
    from tests.fixtures_predictor import TINY, make_dataset
except ImportError:  # tests/ on sys.path instead of the repo root
    from fixtures_predictor import TINY, make_dataset

from roadtrace.labeler.config import ConfigError
from roadtrace.predictor.config import TrainConfig
from roadtrace.predictor.data import DataError, RoadDataset, read_autolabel_dir
from roadtrace.predictor.train import loss_inputs, pixel_weights, segmentation_loss, train

torch.set_num_threads(2)


def _batch(seed=0, shape=(2, 12, 20)):
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(shape, generator=g) * 2
    soft = torch.rand(shape, generator=g)
    label = (soft > 0.5).float()
    return logits, soft, label


@pytest.mark.parametrize("dice", [0.0, 0.5])
def test_ignored_pixels_do_not_count_in_the_loss(dice):
    logits, soft, label = _batch()
    w = pixel_weights(soft, (0.3, 0.7), False)
    inside = (soft > 0.3) & (soft < 0.7)
    assert inside.any() and (~inside).any()
    assert torch.equal(w, (~inside).float())
    flipped = torch.where(inside, 1 - label, label)  # every ignored pixel changes its label
    base = segmentation_loss(logits, label, dice, w)
    torch.testing.assert_close(segmentation_loss(logits, flipped, dice, w), base)
    # a kept pixel does change it, and the loss is the mean over the kept pixels only
    one = (~inside).nonzero()[0]
    moved = label.clone()
    moved[tuple(one)] = 1 - moved[tuple(one)]
    assert not torch.allclose(segmentation_loss(logits, moved, dice, w), base)
    if dice == 0:
        kept = torch.nn.functional.binary_cross_entropy_with_logits(logits[~inside], label[~inside])
        torch.testing.assert_close(base, kept)


def test_confidence_weight_is_two_soft_minus_one():
    logits, soft, label = _batch(1)
    soft[0, 0, :3] = torch.tensor([0.5, 0.0, 1.0])
    w = pixel_weights(soft, None, True)
    assert w[0, 0, :3].tolist() == [0.0, 1.0, 1.0]
    torch.testing.assert_close(w, (2 * soft - 1).abs())
    bce = torch.nn.functional.binary_cross_entropy_with_logits(logits, label, reduction="none")
    torch.testing.assert_close(segmentation_loss(logits, label, 0.0, w), (bce * w).sum() / w.sum())
    both = pixel_weights(soft, (0.4, 0.6), True)
    assert torch.all(both[(soft > 0.4) & (soft < 0.6)] == 0)
    assert pixel_weights(soft, None, False) is None  # the default: the plain mean, as before


def test_loss_inputs_pick_the_target(tmp_path):
    _, soft, label = _batch(2)
    batch = {"label": label, "soft": soft}
    base = TrainConfig(data=("x",), **{k: v for k, v in TINY.items()})
    t, w = loss_inputs({"label": label}, base, torch.device("cpu"))
    assert t is label and w is None and not base.uses_soft
    t, w = loss_inputs(batch, base.replace(label_target="soft"), torch.device("cpu"))
    assert torch.equal(t, soft) and w is None
    t, w = loss_inputs(batch, base.replace(ignore_soft=[0.3, 0.7]), torch.device("cpu"))
    assert torch.equal(t, label) and torch.equal(w, pixel_weights(soft, (0.3, 0.7), False))


@pytest.mark.parametrize("key,value", [("ignore_soft", (0.7, 0.3)), ("ignore_soft", (0.2,)),
                                       ("ignore_soft", (-0.1, 0.5)), ("label_target", "fuzzy"),
                                       ("confidence_weight", 1)])
def test_bad_label_options_rejected_by_name(key, value):
    with pytest.raises(ConfigError, match=key):
        TrainConfig(data=("x",), **{key: value})


def _write_soft(d, band_rows=slice(0, 10)):
    """soft/ = the label (0/255) with rows ``band_rows`` set to 128 (uncertain)."""
    (d / "soft").mkdir(exist_ok=True)
    for f in sorted((d / "labels").glob("*.png")):
        lab = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        lab[band_rows] = 128
        cv2.imwrite(str(d / "soft" / f.name), lab)


def test_dataset_soft_label_follows_the_geometry(tmp_path):
    dirs = make_dataset(tmp_path, n_seqs=1, n_frames=2)
    _write_soft(dirs[0])
    d = read_autolabel_dir(dirs[0])
    item = RoadDataset([(d, d.frames)], 40, 100, soft=True)[0]  # 80x200 -> 40x100
    soft, label = item["soft"].numpy(), item["label"].numpy()
    assert soft.shape == label.shape == (40, 100)
    assert np.allclose(soft[:5], 128 / 255)  # the uncertain band, halved
    pure = (soft[6:] == 0) | (soft[6:] == 1)  # elsewhere the label (area averaging at its edges)
    assert pure.mean() > 0.95
    np.testing.assert_array_equal(soft[6:][pure], label[6:][pure])
    assert "soft" not in RoadDataset([(d, d.frames)], 40, 100)[0]
    shutil.rmtree(dirs[0] / "soft")
    with pytest.raises(DataError, match="soft/000000.png missing"):
        RoadDataset([(d, d.frames)], 40, 100, soft=True)[0]


def test_training_with_every_pixel_ignored_learns_nothing(tmp_path):
    """The ignore band reaches the training loop: every soft label at 128 lies in (0.3, 0.7),
    so the loss is 0 and no weight moves (Adam on zero gradients)."""
    dirs = make_dataset(tmp_path, n_seqs=2, n_frames=4)
    for d in dirs:
        _write_soft(d, band_rows=slice(None))
    cfg = TrainConfig(data=tuple(str(d) for d in dirs), out=str(tmp_path / "run"), epochs=1,
                      ignore_soft=(0.3, 0.7), augment=False, **dict(TINY, precise_bn=0))
    from roadtrace.predictor.checkpoint import load_checkpoint
    from roadtrace.predictor.models import build_segmenter

    torch.manual_seed(cfg.seed)
    init = build_segmenter(cfg.arch).net.state_dict()
    summary = train(cfg, progress=False, log=lambda m: None)
    assert summary["history"][0]["step_loss"] and all(x == 0 for x in summary["history"][0]["step_loss"])
    after = load_checkpoint(tmp_path / "run" / "last.pt")["state_dict"]
    weights = [k for k, v in init.items() if v.dtype.is_floating_point and "running" not in k]
    assert weights and all(torch.equal(init[k], after[k]) for k in weights)
    # the same run without the band does learn
    summary = train(cfg.replace(ignore_soft=None, out=str(tmp_path / "run2")), progress=False, log=lambda m: None)
    assert all(x > 0 for x in summary["history"][0]["step_loss"])


def test_train_cli_passes_the_label_options(monkeypatch, capsys):
    import argparse

    import roadtrace.predictor.train as train_mod
    from roadtrace.predictor import train_cli

    seen = {}

    def fake_train(config, progress=True):
        seen["config"] = config
        return {"best_val_iou": 0.5, "history": []}

    monkeypatch.setattr(train_mod, "train", fake_train)
    p = argparse.ArgumentParser()
    train_cli.add_arguments(p)
    args = p.parse_args(["--data", "a", "--out", "r", "--ignore-soft", "0.3", "0.7", "--label-target", "soft",
                         "--confidence-weight", "--lr-schedule", "cosine"])
    assert train_cli.run(args) == 0
    c = seen["config"]
    assert (c.ignore_soft, c.label_target, c.confidence_weight) == ((0.3, 0.7), "soft", True) and c.uses_soft
    assert c.lr_schedule == "cosine"
    args = p.parse_args(["--data", "a", "--out", "r", "--ignore-soft", "0.8", "0.2"])
    assert train_cli.run(args) == 2
    assert "ignore_soft" in capsys.readouterr().err


def test_cosine_schedule_falls_to_five_percent_and_a_run_follows_it(tmp_path):
    from roadtrace.predictor.checkpoint import load_checkpoint
    from roadtrace.predictor.train import scheduled_lr

    assert [scheduled_lr(1e-3, s, 10, "constant") for s in (0, 5, 9)] == [1e-3] * 3
    cos = [scheduled_lr(1e-3, s, 10, "cosine") for s in range(10)]
    assert cos[0] == pytest.approx(1e-3) and cos[-1] == pytest.approx(5e-5)
    assert all(a > b for a, b in zip(cos, cos[1:]))  # falls at every step
    assert cos[5] == pytest.approx(1e-3 * (0.05 + 0.95 * 0.5 * (1 + np.cos(np.pi * 5 / 9))))
    with pytest.raises(ConfigError, match="lr_schedule"):
        TrainConfig(data=("x",), lr_schedule="step")
    # a run: the optimiser's rate after the last step is the schedule's last value
    dirs = make_dataset(tmp_path, n_seqs=2, n_frames=4)
    cfg = TrainConfig(data=tuple(str(d) for d in dirs), out=str(tmp_path / "run"), epochs=2,
                      lr_schedule="cosine", augment=False, **dict(TINY, precise_bn=0))
    summary = train(cfg, progress=False, log=lambda m: None)
    steps = summary["global_step"] if "global_step" in summary else summary["history"][-1]["global_step"]
    lr_last = load_checkpoint(tmp_path / "run" / "last.pt")["optimizer"]["param_groups"][0]["lr"]
    assert steps >= 2 and lr_last == pytest.approx(scheduled_lr(cfg.lr, steps - 1, steps, "cosine"))
    assert lr_last < 0.5 * cfg.lr
