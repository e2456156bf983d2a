"""bench/predictor_report.py: autolabel and predictor scored on the same held-out frames, the
figures it prints recomputed from the masks it saved."""
from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

try:
    from tests.fixtures_predictor import make_autolabel_dir, make_native_sequence
except ImportError:  # tests/ on sys.path instead of the repo root
    from fixtures_predictor import make_autolabel_dir, make_native_sequence

from bench import predictor_report as pr
from roadtrace.core import atomic
from roadtrace.core.metrics import Confusion, confusion
from roadtrace.labeler.layouts import open_sequence


def _prepared(out):
    """A training and a held-out sequence with their (fake, far rows missing) autolabels where
    the report looks for them, so it reuses them instead of synthesizing and labelling."""
    for name, seed, n in (("countryside-1", 1, 8), ("heldout-suburb-2", 2, 4)):
        seq = make_native_sequence(out / "data" / name, name, n, seed=seed)
        d = make_autolabel_dir(out / "labels" / name, seq, far_rows_missing=3)
        m = json.loads((d / "manifest.json").read_text())
        m["status"] = "complete"
        if name.startswith("heldout"):  # a held-out frame without autolabel is not compared
            m["frames"].remove("000001")
            (d / "labels" / "000001.png").unlink()
        (d / "manifest.json").write_text(json.dumps(m))
    return out


def test_report_scores_both_on_the_same_frames_and_matches_the_masks(tmp_path, capsys):
    out = _prepared(tmp_path)
    rc = pr.main([str(out), "--train", "countryside:1", "--heldout", "suburb:2", "--epochs", "1",
                  "--height", "64", "--width", "160", "--batch-size", "4", "--precise-bn", "0",
                  "--train-workers", "0", "--run", "r"])
    assert rc == 0
    printed = capsys.readouterr().out
    rep = json.loads((out / "runs" / "r" / "report.json").read_text())
    assert rep["train"] == ["countryside-1"] and rep["heldout"] == ["heldout-suburb-2"]
    per = rep["per_frame"]["heldout-suburb-2"]
    assert sorted(per) == ["000000", "000002", "000003"]  # 000001 has no autolabel
    assert all(set(v) == {"autolabel", "predictor"} for v in per.values())
    # recompute from the saved masks and the sequence's ground truth
    seq = open_sequence(out / "data" / "heldout-suburb-2")
    tot = {"autolabel": Confusion(0, 0, 0), "predictor": Confusion(0, 0, 0)}
    dirs = {"autolabel": out / "labels" / "heldout-suburb-2", "predictor": out / "runs" / "r" / "pred-e1" / "heldout-suburb-2"}
    for i, f in enumerate(seq.frame_names):
        if f not in per:
            continue
        gt = seq.image_and_gt(i)[1]
        for k, d in dirs.items():
            c = confusion(atomic.read_mask(d / "labels" / f"{f}.png"), gt)
            assert per[f][k] == [c.tp, c.fp, c.fn]
            tot[k] = tot[k] + c
    for group in ("suburb", "all"):
        s = rep["summary"][group]
        assert s["frames"] == 3
        for k in tot:
            assert s[k]["iou"] == pytest.approx(tot[k].scores()["iou"])
        assert s["gap"] == pytest.approx(tot["predictor"].scores()["iou"] - tot["autolabel"].scores()["iou"])
    auto, pred = 100 * tot["autolabel"].scores()["iou"], 100 * tot["predictor"].scores()["iou"]
    assert 50 < auto < 100  # the fake autolabel misses the far rows
    row = next(line for line in printed.splitlines() if line.startswith("all "))
    assert row.split()[1:5] == ["3", f"{auto:.1f}", f"{pred:.1f}", f"{pred - auto:+.1f}"]
    # only the training sequence's autolabels were trained on; the held-out one validated
    from roadtrace.predictor.checkpoint import load_checkpoint

    ck = load_checkpoint(out / "runs" / "r" / "last.pt")
    assert [t["seq"] or t["dir"].split("/")[-1] for t in ck["trained_on"]] == ["countryside-1"]
    # stages: the same run is re-scored at 1 epoch (not retrained), then continued to 2
    args = [str(out), "--train", "countryside:1", "--heldout", "suburb:2", "--height", "64", "--width", "160",
            "--batch-size", "4", "--precise-bn", "0", "--train-workers", "0", "--run", "r"]
    assert pr.main(args + ["--epochs", "1,2"]) == 0
    assert "reuse" in capsys.readouterr().out
    assert json.loads((out / "runs" / "r" / "report-e1.json").read_text())["per_frame"] == rep["per_frame"]
    e2 = json.loads((out / "runs" / "r" / "report.json").read_text())
    assert e2["epochs"] == 2 and len(e2["epoch_val_iou_gt"]) == 2
    assert e2["epoch_val_iou_gt"][0] == rep["epoch_val_iou_gt"][0]  # continued, not restarted
    assert sorted(e2["per_frame"]["heldout-suburb-2"]) == sorted(per)
    with pytest.raises(SystemExit, match="other settings"):
        pr.main(args + ["--epochs", "3", "--lr", "0.01"])


def test_bad_specs_are_named():
    with pytest.raises(SystemExit, match="different seeds"):
        pr.main(["/tmp/x", "--train", "countryside:1", "--heldout", "suburb:1"])
    with pytest.raises(SystemExit, match="--heldout: unknown family 'moon'"):
        pr.main(["/tmp/x", "--heldout", "moon:3"])
    assert pr.sequence_name("countryside", 501, False) == "countryside"  # the demo's sequence
    assert pr.sequence_name("countryside", 601, True) == "heldout-countryside"
    assert pr.sequence_name("divided", 7, True) == "heldout-divided-7"


def test_the_demos_synth_and_autolabel_steps(tmp_path, monkeypatch):
    """The demo's loops, now functions the report calls: the commands they run, and a sequence
    already there is not synthesized again."""
    from roadtrace import demo
    from roadtrace.datasets.synthetic.world import SceneConfig, family_config

    calls = []
    monkeypatch.setattr(demo, "_run", lambda cmd, log=None: calls.append(cmd) or "")
    (tmp_path / "data" / "a").mkdir(parents=True)
    (tmp_path / "data" / "a" / "sequence.json").write_text("{}")
    demo.synthesize_scenes(tmp_path / "data", {"a": ("suburb", 1, 4), "b": ("divided", 2, 3)}, 6.0,
                           ["--width", "408", "--height", "136"])
    assert calls == [["synth", str(tmp_path / "data" / "b"), "--family", "divided", "--frames", "3", "--seed", "2",
                      "--every", "6.0", "--name", "b", "--width", "408", "--height", "136"]]
    calls.clear()
    demo.autolabel_sequences(tmp_path / "data", tmp_path / "labels", ["a", "b"], 2)
    assert [c[:4] for c in calls] == [["autolabel", str(tmp_path / "data" / n), "--out", str(tmp_path / "labels" / n)]
                                      for n in ("a", "b")]
    calls.clear()
    demo.autolabel_sequences(tmp_path / "data", tmp_path / "labels-chk", ["b"], 1, tmp_path / "chk.yaml")
    assert calls == [["autolabel", str(tmp_path / "data" / "b"), "--out", str(tmp_path / "labels-chk" / "b"),
                      "--workers", "1", "--params", str(tmp_path / "chk.yaml")]]
    # the demo's scenes were `--scene NAME`; `--family NAME` is the same world for both
    for scene in ("countryside", "suburb"):
        assert family_config(scene) == SceneConfig.for_scene(scene)


def test_auto_backbone_weights_are_the_packaged_imagenet_file_only_where_one_ships():
    from roadtrace import demo

    assert demo.backbone_weights_for(demo.EMBEDDED_ARCH, "auto") == "packaged"
    assert demo.backbone_weights_for("lraspp_mobilenet_v3_large", "auto") is None  # no file ships: random
    assert demo.backbone_weights_for(demo.EMBEDDED_ARCH, "none") is None
    assert demo.backbone_weights_for("deeplabv3_resnet50", "/w/resnet50.pth") == "/w/resnet50.pth"
    p = argparse.ArgumentParser()
    pr.add_arguments(p)
    a = p.parse_args(["out"])
    assert (a.arch, a.backbone_weights) == (demo.EMBEDDED_ARCH, "auto")
    # the report trains at the demo's size (one definition): 816x272, not the 612x200 before it
    d = argparse.ArgumentParser()
    demo.add_arguments(d)
    da = d.parse_args([])
    assert (a.width, a.height) == (da.width, da.height) == demo.EMBEDDED_SIZE == (816, 272)


def test_a_params_file_labels_into_its_own_folder_and_names_the_run(tmp_path, monkeypatch):
    """--params FILE: the sequences are shared, the labels and the run are the file's own, so a
    configuration is never scored on another's reused labels; a bad file stops everything
    before a sequence is made."""
    from roadtrace import demo

    bad = tmp_path / "bad.yaml"
    bad.write_text("camera_trajectory_check: maybe\n")
    calls = []
    monkeypatch.setattr(demo, "_run", lambda cmd, log=None: calls.append(cmd) or "")
    with pytest.raises(SystemExit, match="--params: .*camera_trajectory_check: expected true/false"):
        pr.main([str(tmp_path / "out"), "--params", str(bad)])
    assert calls == [] and not (tmp_path / "out").exists()

    good = tmp_path / "chk.yaml"
    good.write_text("camera_trajectory_check: true\n")
    a = argparse.Namespace(epochs="12", width=612, height=200, arch="lraspp_efficientnet_lite0",
                           lr_schedule="constant", label_target="hard", ema_decay=None, ignore_soft=None,
                           confidence_weight=False, no_augment=False, lr=None, seed=0, params=str(good))
    assert pr.run_name(a) == "lraspp_efficientnet_lite0-e12-612x200-chk"
    out = _prepared(tmp_path / "out2")
    seen = []
    monkeypatch.setattr(demo, "autolabel_sequences", lambda data, labels, names, workers, params=None:
                        seen.append((labels, names, params)) or (_ for _ in ()).throw(SystemExit("stop")))
    with pytest.raises(SystemExit, match="stop"):
        pr.main([str(out), "--train", "countryside:1", "--heldout", "suburb:2", "--frames", "8",
                 "--heldout-frames", "4", "--params", str(good)])
    # the default labels under out/labels are there, but not reused for the params file's run
    assert seen == [(out / "labels-chk", ["countryside-1", "heldout-suburb-2"], good.resolve())]
