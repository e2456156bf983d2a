"""`roadtrace fleet` on a local Ray: the same bytes as a sequential run, a killed worker, an
interrupted driver, the shared backbone actor, bad requests, and ray imported only when used.

Two short synthetic sequences at 204x68.  ``min_refrence_feats: 300`` makes some frames too
poor in trajectory patches, so they label with the camera memory of the frames before them:
a chunk started without its warm-up gives other labels there (checked), which is what makes
placement matter.  One local Ray instance (2 CPUs) is shared by the module.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import synthesize
from roadtrace.labeler.runner import RunnerError, RunSpec, SUBDIRS, autolabel_sequence

ray = pytest.importorskip("ray")
pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
# The paper's reference rule with a high floor: frames 2-4 of the suburb then take the camera
# model from the frames before them, so where a chunk starts (and its warm-up) matters.  The
# backbone sees the 204x68 images at their own size: these tests are about where the work runs,
# and at the default's 384 rows each frame's backbone pass costs about 30x.
OVERRIDES = {"min_refrence_feats": 300, "camera_reference_rule": "paper", "features_min_height": 0}
W, H = 204, 68


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=100 * 1024 ** 2,
             log_to_driver=False, logging_level="ERROR")
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def seqs(tmp_path_factory):
    root = tmp_path_factory.mktemp("fleet-src")
    return [synthesize(root / "suburb", "suburb", 6, seed=7, width=W, height=H),
            synthesize(root / "countryside", "countryside", 6, seed=11, width=W, height=H)]


def _specs(seqs, overrides=OVERRIDES):
    return [RunSpec(source=str(s), seq=None, overrides=dict(overrides)) for s in seqs]


def _one_thread(fn):
    """The workers run torch on cpus_per_worker = 1 thread; float sums depend on the thread
    count, so the sequential reference runs on one thread too."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return fn()
    finally:
        torch.set_num_threads(n)


@pytest.fixture(scope="module")
def sequential(seqs, tmp_path_factory):
    """What `roadtrace autolabel SRC --out DIR` writes for each sequence, one after the other."""
    root = tmp_path_factory.mktemp("fleet-seq")

    def run():
        for spec in _specs(seqs):
            autolabel_sequence(spec, root / Path(spec.source).name, progress=False)

    _one_thread(run)
    return root


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes()
            for d in SUBDIRS for p in sorted(root.glob(f"*/{d}/*.png"))}


def _assert_identical(got: Path, want: Path) -> None:
    a, b = _files(got), _files(want)
    assert a.keys() == b.keys() and len(a) == 2 * 6 * 3
    different = [k for k in a if a[k] != b[k]]
    assert not different, f"differ from the sequential run: {different[:5]}"


def test_placement_matters_here(seqs, sequential):
    """The negative control: the suburb's frame 2 labelled without the memory of frames 0-1
    differs from the sequential run, so an identity below is a property of the warm-up."""
    from roadtrace.labeler.layouts import open_sequence
    from roadtrace.labeler.pipeline import Autolabeler
    from roadtrace.core import atomic

    seq = open_sequence(seqs[0], overrides=OVERRIDES)

    def cold():
        return Autolabeler(seq.config).label(seq[2])

    labels = _one_thread(cold)
    assert labels.prototype_source == "none"
    want = atomic.read_png(sequential / "suburb" / "soft" / "000002.png", rgb=False)
    got = np.round(np.clip(np.nan_to_num(labels.soft), 0, 1) * 255).astype(np.uint8)
    assert not np.array_equal(got, want)


def test_fleet_writes_the_bytes_of_a_sequential_run(local_ray, seqs, sequential, tmp_path):
    from roadtrace.labeler.fleet import FleetOptions, run_fleet

    out = tmp_path / "fleet"
    summary = run_fleet(_specs(seqs), out, options=FleetOptions(workers=2, chunk_frames=2, progress=False))
    _assert_identical(out, sequential)
    assert summary["labelled"] == 12 and summary["failed"] == [] and summary["skipped"] == {}
    assert summary["chunks"] == 6 and summary["warm_ups"] == 6  # every chunk warmed up
    assert set(summary["per_sequence"]) == {"suburb", "countryside"}
    stages = summary["seconds_per_frame"]
    assert {"read", "trajectory", "backbone", "lidar", "camera", "crf", "write"} <= set(stages)
    assert all(v >= 0 for v in stages.values())
    for name in ("suburb", "countryside"):
        m = json.loads((out / name / "manifest.json").read_text())
        ref = json.loads((sequential / name / "manifest.json").read_text())
        assert m["status"] == "complete" and m["frames"] == ref["frames"]
        for k in ("source", "params", "components", "crf"):
            assert m[k] == ref[k]
    assert json.loads((out / "fleet.json").read_text())["labelled"] == 12
    # a second run finds everything done and labels nothing
    again = run_fleet(_specs(seqs), out, options=FleetOptions(workers=2, progress=False))
    assert again["labelled"] == 0 and again["skipped"] == {"already complete": 12} and again["chunks"] == 0


def _crashing_factory(frame_name: str, marker: Path, log: Path):
    """A labeler factory whose worker process dies (os._exit) in the middle of labelling
    ``frame_name`` the first time; every label call is logged (pid, frame)."""
    from roadtrace.labeler.runner import _make_labeler

    def factory(spec, config, backbone):
        inner = _make_labeler(spec, config, backbone)
        name = Path(spec.source).name

        class Crashing:
            def __init__(self):
                self.camera = inner.camera
                self.config = inner.config

            def frame_at(self, seq, i):
                return inner.frame_at(seq, i)

            def label_at(self, seq, i, frame=None):
                return self.label(inner.frame_at(seq, i) if frame is None else frame)

            def reset(self):
                inner.reset()

            def warm_up(self, seq, i):
                return inner.warm_up(seq, i)

            def label(self, frame):
                with open(log, "a") as fh:
                    fh.write(f"{os.getpid()} {name}/{frame.name}\n")
                if f"{name}/{frame.name}" == frame_name and not marker.exists():
                    marker.write_text("died here")
                    os._exit(1)
                return inner.label(frame)

        return Crashing()

    return factory


def test_a_worker_killed_mid_frame_costs_that_frame_only(local_ray, seqs, sequential, tmp_path):
    from roadtrace.labeler.fleet import FleetOptions, run_fleet

    marker, log = tmp_path / "died", tmp_path / "calls.log"
    factory = _crashing_factory("suburb/000004", marker, log)
    out = tmp_path / "fleet"
    summary = run_fleet(_specs(seqs), out, options=FleetOptions(
        workers=2, chunk_frames=3, retries=2, progress=False, factory=factory))
    assert marker.exists()  # the worker did die
    assert summary["failed"] == [] and summary["labelled"] == 12
    _assert_identical(out, sequential)
    calls = [ln.split() for ln in log.read_text().splitlines()]
    per_frame: dict[str, int] = {}
    for _, f in calls:
        per_frame[f] = per_frame.get(f, 0) + 1
    # the worker died in frame 4 of the chunk [3, 4, 5]: frame 4 was labelled twice, frame 3
    # (done before) and every other frame once
    assert per_frame.pop("suburb/000004") == 2
    assert set(per_frame.values()) == {1} and len(per_frame) == 11
    pids = {pid for pid, f in calls if f.startswith("suburb/00000") and f[-1] in "45"}
    assert len(pids) == 2  # the chunk ran in the dead process and in its restart


def test_a_bad_frame_fails_alone_with_its_reason(local_ray, seqs, sequential, tmp_path):
    """Frame 3's image is missing: it is reported failed (why), the other 11 are labelled, and
    frames 4-5 (which go on with the memory of frames before 3) match the sequential run."""
    import shutil

    from roadtrace.labeler.fleet import FleetOptions, run_fleet

    src = tmp_path / "src"
    for s in seqs:
        shutil.copytree(s, src / s.name)
    (src / "suburb" / "images" / "000003.png").unlink()
    out = tmp_path / "fleet"
    summary = run_fleet(_specs([src / "suburb", src / "countryside"]), out,
                        options=FleetOptions(workers=2, chunk_frames=3, progress=False))
    (f,) = summary["failed"]
    assert f["sequence"] == "suburb" and f["frame"] == "000003"
    assert "FileNotFoundError" in f["reason"] and "000003.png" in f["reason"]
    assert summary["labelled"] == 11 and summary["per_sequence"]["suburb"]["failed"] == 1
    assert json.loads((out / "suburb" / "manifest.json").read_text())["status"] == "partial"
    got, want = _files(out), _files(sequential)
    assert set(want) - set(got) == {f"suburb/{d}/000003.png" for d in SUBDIRS}
    assert all(got[k] == want[k] for k in got)


DRIVER = """
import signal, sys, time
from pathlib import Path
# Ctrl-C as a shell gives it, whatever disposition the test process's parent left for SIGINT
signal.signal(signal.SIGINT, signal.default_int_handler)
from roadtrace.labeler.fleet import FleetOptions, run_fleet
from roadtrace.labeler.runner import RunSpec, _make_labeler

def slow(spec, config, backbone):  # half a second per frame: time to interrupt the driver
    lab = _make_labeler(spec, config, backbone)
    label = lab.label
    def label_slowly(frame):
        time.sleep(0.5)
        return label(frame)
    lab.label = label_slowly
    return lab

specs = [RunSpec(source=s, seq=None, overrides={"min_refrence_feats": 300, "camera_reference_rule": "paper",
                                                "features_min_height": 0}) for s in sys.argv[2:]]
try:
    run_fleet(specs, sys.argv[1], options=FleetOptions(workers=1, chunk_frames=2, num_cpus=1,
              object_store_mb=80, progress=False, factory=slow))
except KeyboardInterrupt:
    sys.exit(130)
"""


def test_interrupted_driver_resumes_without_relabelling(local_ray, seqs, sequential, tmp_path):
    from roadtrace.labeler.fleet import FleetOptions, run_fleet

    out = tmp_path / "fleet"
    proc = subprocess.Popen([sys.executable, "-c", DRIVER, str(out), *map(str, seqs)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.time() + 300  # Ray's start and the first chunk take minutes on a loaded box
    while time.time() < deadline and len(list(out.glob("*/labels/*.png"))) < 3:
        assert proc.poll() is None, proc.stdout.read()
        time.sleep(0.05)
    # interrupt only mid-run: a SIGINT during Ray's start-up is not the case under test
    assert len(list(out.glob("*/labels/*.png"))) >= 3, "the driver wrote no 3 labels in 300 s"
    n_at_interrupt = len(list(out.glob("*/labels/*.png")))
    proc.send_signal(signal.SIGINT)
    rc = proc.wait(timeout=60)
    assert rc == 130, (f"exit {rc}: {n_at_interrupt} labels at the interrupt, "
                       f"{len(list(out.glob('*/labels/*.png')))} at the end", proc.stdout.read())
    before = {p: (p.stat().st_ino, p.stat().st_mtime_ns) for p in out.glob("*/*/*.png")}
    n_done = len(list(out.glob("*/labels/*.png")))
    assert 3 <= n_done < 12
    assert len(before) == 3 * n_done  # a frame's three files, or none of them
    assert not list(out.rglob("*.tmp")) and not list(out.rglob(".*"))
    statuses = {json.loads((out / n / "manifest.json").read_text())["status"] for n in ("suburb", "countryside")
                if (out / n / "manifest.json").exists()}
    assert "partial" in statuses and "running" not in statuses
    summary = run_fleet(_specs(seqs), out, options=FleetOptions(workers=2, chunk_frames=2, progress=False))
    assert summary["labelled"] == 12 - n_done and summary["skipped"] == {"already complete": n_done}
    for p, stamp in before.items():  # nothing written twice
        assert (p.stat().st_ino, p.stat().st_mtime_ns) == stamp, p
    _assert_identical(out, sequential)  # nothing lost, and the resumed frames warmed up right


def test_shared_backbone_actor_gives_the_same_bytes(local_ray, seqs, sequential, tmp_path):
    from roadtrace.labeler.fleet import FleetOptions, run_fleet

    out = tmp_path / "fleet"
    summary = run_fleet(_specs(seqs), out, options=FleetOptions(
        workers=1, backbone_actors=1, chunk_frames=3, progress=False))
    assert summary["labelled"] == 12
    _assert_identical(out, sequential)


def test_backbone_server_batches_concurrent_frames():
    """Three workers asking at once get one forward pass of three images, the same features."""
    import threading

    from roadtrace.labeler.fleet import BackboneServer

    srv = BackboneServer({}, max_batch=8, wait_s=0.3, threads=None)
    rng = np.random.default_rng(0)
    imgs = rng.integers(0, 256, (3, H, W, 3), dtype=np.uint8)
    got = [None] * 3
    ths = [threading.Thread(target=lambda k=k: got.__setitem__(k, srv.features(imgs[k:k + 1]))) for k in range(3)]
    for t in ths:
        t.start()
    for t in ths:
        t.join(60)
    assert srv.batch_sizes() == [3]
    want = srv.backbone.features(imgs)
    for k in range(3):
        np.testing.assert_array_equal(got[k][0], want[k])
    assert srv.grid_shape(H, W) == srv.backbone.grid_shape(H, W)
    with pytest.raises(Exception, match="images"):  # a bad request fails that caller only
        srv.features(np.zeros((1, H, W), np.uint8))


def test_bad_requests_write_nothing(seqs, sequential, tmp_path):
    from roadtrace.labeler.fleet import FleetOptions, expand_sources, output_names, run_fleet

    with pytest.raises(RunnerError, match="empty sequence name"):
        expand_sources([f"{seqs[0]}::"])
    with pytest.raises(RunnerError, match="--seq applies to winter ROOTs"):
        expand_sources([str(seqs[0])], ["s1"])
    with pytest.raises(RunnerError, match="both write suburb/"):
        output_names([("/a/suburb", None), ("/b/suburb", None)])
    assert expand_sources([f"{seqs[0]}::x"]) == [(str(seqs[0]), "x")]
    with pytest.raises(RunnerError, match="--chunk-frames"):
        run_fleet(_specs(seqs), tmp_path / "o", options=FleetOptions(chunk_frames=0))
    # other settings than the labels already there: refused before anything is written
    import shutil

    out = tmp_path / "mixed"
    shutil.copytree(sequential / "countryside", out / "countryside")
    with pytest.raises(RunnerError, match="min_refrence_feats"):
        run_fleet(_specs(seqs, {**OVERRIDES, "min_refrence_feats": 200}), out, options=FleetOptions(progress=False))
    assert not (out / "suburb").exists()


def test_cli_end_to_end_and_ray_only_when_used(seqs, sequential, tmp_path):
    code = ("import sys, roadtrace.cli, roadtrace.labeler.fleet, roadtrace.labeler.fleet_cli, "
            "roadtrace.labeler.runner_cli; roadtrace.cli.build_parser('fleet'); "
            "assert 'ray' not in sys.modules, 'ray imported'")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stderr
    params = tmp_path / "p.yaml"
    params.write_text("min_refrence_feats: 300\ncamera_reference_rule: paper\nfeatures_min_height: 0\n")
    exe = [sys.executable, "-m", "roadtrace.cli", "fleet"]
    r = subprocess.run(exe + ["--out", str(tmp_path / "x"), "--chunk-frames", "0", str(seqs[0])],
                       capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 2 and "--chunk-frames: must be >= 1" in r.stderr
    lst = tmp_path / "drives.txt"
    lst.write_text(f"# the fleet's drives\n{seqs[0]}\n\n{seqs[1]}\n")
    r = subprocess.run(exe + ["--list", str(lst), "--out", str(tmp_path / "o"), "--params", str(params),
                              "--workers", "2", "--num-cpus", "2", "--object-store-mb", "80",
                              "--report-s", "0"],
                       capture_output=True, text=True, cwd=REPO, env=dict(os.environ))
    # (the workers inherit this process's OMP_NUM_THREADS, as the in-process runs above do: the
    # reference's numpy BLAS runs on that many threads, and on some CPUs OpenBLAS sums a ridge
    # fit's products in another order on 1 thread than on 2, one grey level in a few soft
    # pixels; forcing 1 here made the bytes differ under `make test`, OMP_NUM_THREADS=2)
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["labelled"] == 12 and summary["failed"] == []
    assert "fleet: 12/12 frames (100 %)" in r.stderr and "suburb 6/6" in r.stderr
    _assert_identical(tmp_path / "o", sequential)


def test_serve_autolabel_hands_large_batches_to_ray(local_ray, seqs):
    """`serve autolabel --ray`: a batch of >= ray_min_frames frames is labelled on Ray with the
    same results as in-process; a smaller one stays in-process; a malformed frame is still
    reported as that frame's error."""
    from roadtrace.labeler.layouts import open_sequence
    from roadtrace.service.client import AutolabelClient
    from roadtrace.service.config import ServiceConfig
    from roadtrace.service.server import serve_autolabel

    frames = list(open_sequence(seqs[0]))
    bad = frames[3].__class__(**{**frames[3].__dict__, "name": "not a name!"})
    batch = frames[:3] + [bad] + frames[4:]
    # a backbone setting is the server's, never a call's (service.config.SERVER_KEYS)
    params = {k: v for k, v in OVERRIDES.items() if k != "features_min_height"}
    with serve_autolabel(ServiceConfig(port=0, ray_address="local", ray_min_frames=4)) as on_ray, \
            serve_autolabel(ServiceConfig(port=0)) as local:
        backend = on_ray.servicers["roadtrace.v1.Autolabel"].ray
        assert backend is not None and local.servicers["roadtrace.v1.Autolabel"].ray is None
        a = AutolabelClient(on_ray.target, timeout=120).label_batch(batch, params=params, raw=True)
        assert backend.calls == 1
        b = _one_thread(lambda: AutolabelClient(local.target, timeout=120).label_batch(batch, params=params, raw=True))
        pb = AutolabelClient(local.target).pb
        assert [r.status for r in a] == [r.status for r in b]
        assert a[3].status == pb.FRAME_STATUS_INVALID_ARGUMENT and "frames[3].name" in a[3].message
        assert sum(r.status == pb.FRAME_STATUS_OK for r in a) == 5
        for x, y in zip(a, b):  # the call's memory carried over the same frames, the same labels
            # (the in-process path runs in the service's label worker process, whose torch thread
            # count differs from the Ray actor's one thread: float sums may differ in the last bits)
            assert x.mask == y.mask
            sx, sy = (np.frombuffer(r.soft.data, "<f4") for r in (x, y))
            np.testing.assert_allclose(sx, sy, atol=1e-4)
        small = AutolabelClient(on_ray.target, timeout=120).label_batch(frames[:2], params=params, raw=True)
        assert backend.calls == 1 and all(r.status == pb.FRAME_STATUS_OK for r in small)
        backend.close()


def test_serve_autolabel_ray_flags():
    from roadtrace.service import cli
    from roadtrace.service.config import ConfigError, ServiceConfig

    import argparse

    ap = argparse.ArgumentParser()
    cli.add_arguments(ap)
    cfg = cli.config_from_args(ap.parse_args(["autolabel", "--ray", "auto", "--ray-min-frames", "8"]))
    assert (cfg.ray_address, cfg.ray_min_frames, cfg.ray_workers) == ("auto", 8, 2)
    assert cli.config_from_args(ap.parse_args(["autolabel"])).ray_address is None
    with pytest.raises(ConfigError, match="ray_min_frames: must be >= 1"):
        ServiceConfig(ray_min_frames=0)
    with pytest.raises(ConfigError, match="ray_address"):
        ServiceConfig(ray_address="")


def test_progress_line_and_dispatch_times():
    from types import SimpleNamespace

    from roadtrace.labeler.fleet import dispatch_times, progress_line

    jobs = [SimpleNamespace(name="a", frames=5), SimpleNamespace(name="b", frames=5)]
    line = progress_line(jobs, before=[2, 0], done=[1, 3], first=100.0, total=10, now=102.0)
    assert line == "fleet: 6/10 frames (60 %), 2.00 frames/s, ETA 2 s | a 3/5, b 3/5"
    assert "ETA ?" in progress_line(jobs, [0, 0], [0, 0], None, 10, now=1.0)
    rs = [{"pid": 1, "t_start": 0.0, "t_end": 2.0}, {"pid": 2, "t_start": 0.0, "t_end": 1.0},
          {"pid": 1, "t_start": 2.5, "t_end": 4.0}, {"pid": 2, "t_start": 1.0, "t_end": 3.0}]
    assert dispatch_times(rs) == (6.5, 0.5)  # only the gap between worker 1's two chunks


def test_label_frames_hands_each_frame_the_frames_after_it_when_accumulating():
    """The service's Ray path (LabelWorker.label_frames): with accumulate_frames k, frame i is
    labelled with frames i+1..i+k of the call; without it, alone; a failing frame is its error."""
    from types import SimpleNamespace

    from roadtrace.labeler.config import LabelerConfig
    from roadtrace.labeler.fleet import LabelWorker

    seen = []

    class Rec:
        camera = None

        def label(self, frame, future=None):
            if frame == "bad":
                raise ValueError("bad frame")
            seen.append((frame, None if future is None else list(future)))
            return SimpleNamespace(mask=np.zeros((2, 2), bool), soft=np.zeros((2, 2), np.float32))

    w = LabelWorker(factory=lambda spec, config, bb: Rec())
    out = w.label_frames(LabelerConfig(accumulate_frames=2), ["a", "b", "bad", "d"], ("height",))
    assert isinstance(out[2], ValueError) and all(isinstance(o, tuple) for i, o in enumerate(out) if i != 2)
    assert seen == [("a", ["b", "bad"]), ("b", ["bad", "d"]), ("d", [])]
    seen.clear()
    w.label_frames(LabelerConfig(), ["a", "b"], ("height",))
    assert seen == [("a", None), ("b", None)]
