"""bench.ablation_report: the README's ablation table, with a params file laid over it."""
from __future__ import annotations

import json

import pytest

from bench.ablation_report import main


def test_a_bad_params_file_is_named_and_nothing_is_written(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("camera_trajectory_check: 3\n")
    out = tmp_path / "out"
    assert main([str(out), str(tmp_path), "--params", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "camera_trajectory_check" in err and "bad.yaml" in err
    assert not out.exists()
    with pytest.raises(SystemExit):  # no sequence at all: argparse's usage error
        main([str(out)])


def test_params_reach_every_row_they_touch(small_suburb, tmp_path, capsys):
    """``--params`` with the camera's trajectory check: the rows whose camera learns from a lidar
    cue move, the camera alone (no lidar teacher: nothing to check) and the lidar rows do not."""
    check = tmp_path / "check.yaml"
    check.write_text("camera_trajectory_check: true\n")
    assert main([str(tmp_path / "plain"), str(small_suburb)]) == 0
    assert main([str(tmp_path / "check"), str(small_suburb), "--params", str(check)]) == 0
    printed = capsys.readouterr().out
    assert "C+H+G+CRF" in printed
    plain = json.loads((tmp_path / "plain" / "summary.json").read_text())["all"]
    checked = json.loads((tmp_path / "check" / "summary.json").read_text())["all"]
    for row in ("camera", "height", "gradient", "height+gradient", "height+gradient+crf"):
        assert checked[row] == plain[row], row
    assert checked["camera+height+gradient"] != plain["camera+height+gradient"]
    assert checked["camera+height+gradient+crf"]["iou"] < plain["camera+height+gradient+crf"]["iou"]
