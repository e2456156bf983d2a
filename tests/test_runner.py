"""`roadtrace autolabel`: outputs, manifest, resume, workers, interruption, bad requests."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from roadtrace.core import atomic
from roadtrace.labeler.layouts import open_sequence
from roadtrace.core.components import parse_components
from roadtrace.core.errors import ConfigError
from roadtrace.labeler.runner import RunnerError, RunSpec, autolabel_sequence

REPO = Path(__file__).resolve().parents[1]


def _labels(out: Path) -> dict[str, np.ndarray]:
    return {p.stem: atomic.read_png(p, rgb=False) for p in sorted((out / "labels").glob("*.png"))}


@pytest.fixture(scope="module")
def first_run(small_suburb, tmp_path_factory):
    out = tmp_path_factory.mktemp("al") / "run"
    spec = RunSpec(source=str(small_suburb), seq=None, overrides={})
    summary = autolabel_sequence(spec, out, progress=False)
    return spec, out, summary


def test_outputs_and_manifest(first_run, small_suburb):
    spec, out, summary = first_run
    seq = open_sequence(small_suburb)
    assert summary["labelled"] == len(seq) == 5 and summary["skipped"] == 0
    for name in seq.frame_names:
        lab = atomic.read_png(out / "labels" / f"{name}.png", rgb=False)
        assert lab.shape == (136, 408) and set(np.unique(lab)) <= {0, 255}
        soft = atomic.read_png(out / "soft" / f"{name}.png", rgb=False)
        assert soft.shape == (136, 408) and soft.max() > 200  # the road is labelled somewhere
        ov = atomic.read_png(out / "overlays" / f"{name}.png")
        assert ov.shape == (272, 408, 3)
    m = json.loads((out / "manifest.json").read_text())
    assert m["status"] == "complete" and m["frames"] == seq.frame_names
    assert m["params"]["height_label_std"] == 0.1 and m["components"] == ["camera", "height", "gradient"]
    assert m["source"]["path"] == str(small_suburb) and "numpy" in m["versions"]
    # the azimuth checked against the course over ground: the synthetic INS is aligned
    assert abs(m["heading"]["median_deg"]) < 0.5 and m["heading"]["hint"] is None
    # the labels are road labels: compare with ground truth
    from roadtrace.labeler.metrics import total_confusion

    c = total_confusion((_labels(out)[f.name] > 0, f.gt_mask) for f in seq)
    assert c.scores()["iou"] > 0.6


def test_manifest_hints_at_a_heading_offset_that_the_drive_does_not_show(small_suburb, tmp_path):
    """A gnss_heading_offset the recording contradicts (3 degrees set, about 0 measured) is
    named in the manifest with the value to set."""
    from roadtrace.labeler.runner import start_run

    spec = RunSpec(source=str(small_suburb), seq=None, overrides={"gnss_heading_offset": 3.0})
    seq, manifest, todo = start_run(spec, tmp_path / "run")
    h = json.loads((tmp_path / "run" / "manifest.json").read_text())["heading"]
    assert h == manifest["heading"] and h["configured_deg"] == 3.0
    assert h["residual_deg"] == pytest.approx(h["median_deg"] - 3.0, abs=1e-3) and h["residual_deg"] < -2.5
    assert f"set gnss_heading_offset: {h['median_deg']:.2f}" in h["hint"]
    assert len(todo) == len(seq)


def test_resume_relabels_only_missing_frames_identically(first_run, tmp_path):
    spec, out, _ = first_run
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    before = _labels(copy)
    (copy / "labels" / "000003.png").unlink()  # as if interrupted while writing frame 3
    summary = autolabel_sequence(spec, copy, progress=False)
    assert summary["labelled"] == 1 and summary["skipped"] == 4
    after = _labels(copy)
    # frame 3 got the prototype a sequential run had carried to it (warm-up on frame 2)
    np.testing.assert_array_equal(after["000003"], before["000003"])


def test_workers_give_the_same_labels(first_run, tmp_path):
    spec, out, _ = first_run
    summary = autolabel_sequence(spec, tmp_path / "w2", workers=2, progress=False)
    assert summary["labelled"] == 5
    one, two = _labels(out), _labels(tmp_path / "w2")
    assert one.keys() == two.keys()
    for k in one:
        np.testing.assert_array_equal(one[k], two[k])


def test_other_settings_refuse_to_mix_into_a_run(first_run, tmp_path):
    spec, out, _ = first_run
    other = RunSpec(source=spec.source, seq=None, overrides={"height_label_std": 0.2})
    with pytest.raises(RunnerError, match="height_label_std"):
        autolabel_sequence(other, out, progress=False)
    nocrf = RunSpec(source=spec.source, seq=None, overrides={}, crf=False)
    with pytest.raises(RunnerError, match="crf"):
        autolabel_sequence(nocrf, out, progress=False)


def test_interrupted_run_leaves_no_partial_file(small_suburb, tmp_path, monkeypatch):
    import roadtrace.labeler.overlays as overlays

    calls = {"n": 0}
    real = overlays.render_overlay

    def failing(frame, labels):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt  # the user pressed Ctrl-C while frame 3 was being written
        return real(frame, labels)

    monkeypatch.setattr(overlays, "render_overlay", failing)
    spec = RunSpec(source=str(small_suburb), seq=None, overrides={}, components=("height", "gradient"))
    with pytest.raises(KeyboardInterrupt):
        autolabel_sequence(spec, tmp_path / "r", progress=False)
    out = tmp_path / "r"
    assert sorted(p.stem for p in (out / "labels").glob("*.png")) == ["000000", "000001"]
    assert not list(out.rglob("*.tmp")) and not list(out.rglob(".*"))
    m = json.loads((out / "manifest.json").read_text())
    assert m["status"] == "partial" and m["frames"] == ["000000", "000001"]
    monkeypatch.setattr(overlays, "render_overlay", real)
    summary = autolabel_sequence(spec, out, progress=False)
    assert summary["labelled"] == 3 and summary["skipped"] == 2


def test_bad_requests():
    with pytest.raises(ConfigError, match="components: unknown component 'colour'") as ei:
        parse_components("camera,colour")
    assert ei.value.field == "components"
    assert parse_components("gradient,height") == ("height", "gradient")


def test_cli_errors_name_the_problem(small_suburb, tmp_path):
    exe = [sys.executable, "-m", "roadtrace.cli", "autolabel"]
    r = subprocess.run(exe + [str(small_suburb), "--out", str(tmp_path / "o"), "--workers", "0"],
                       capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 2 and "--workers" in r.stderr
    p = tmp_path / "p.yaml"
    p.write_text("sigma_h: 0.1\n")
    r = subprocess.run(exe + [str(small_suburb), "--out", str(tmp_path / "o"), "--params", str(p)],
                       capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 2 and "sigma_h: unknown parameter" in r.stderr
    assert not (tmp_path / "o").exists()  # nothing written for a rejected request
