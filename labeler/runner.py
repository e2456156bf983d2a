"""Autolabel whole sequences: workers, resume, atomic writes, a manifest.

Output directory (see docs/CONTRACTS.md):

```
DIR/manifest.json         source, params, components, crf, features, versions, frames done
DIR/labels/<frame>.png    binary 0/255
DIR/soft/<frame>.png      fused label 0..255
DIR/overlays/<frame>.png  image + trajectory + lidar points by label + fused heat map
```

A frame is complete when its three files exist; each is written atomically (labels last), so
an interrupted run leaves no half-written file and a rerun skips complete frames.

The camera prototype is carried from frame to frame (method step 11).  To keep results
independent of the number of workers and of resuming, every contiguous chunk of frames first
*warms up* its prototype memory on the frames just before it, exactly as a single sequential
run would have.
"""
from __future__ import annotations

import json
import math
import os
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence as _Seq

import numpy as np

from roadtrace.core import atomic
from roadtrace.core.components import COMPONENTS, parse_components  # noqa: F401  (parse_components: runner_cli)

from .config import LabelerConfig
from .layouts import open_sequence
from .trajectory import future_path_length, heading_check

SUBDIRS = ("labels", "soft", "overlays")


class RunnerError(ValueError):
    """The output directory or the request conflicts with what is already there."""


@dataclass(frozen=True)
class RunSpec:
    """Everything that determines the labels; a resumed run must match it exactly."""

    source: str
    seq: str | None
    overrides: Mapping
    components: tuple[str, ...] = COMPONENTS
    crf: bool = True

    def key(self, config: LabelerConfig) -> dict:
        return {
            "source": {"path": self.source, "seq": self.seq},
            "params": config.to_dict(),
            "components": list(self.components),
            "crf": bool(self.crf),
        }


def versions() -> dict:
    import cv2

    out = {"roadtrace": _roadtrace_version(), "python": platform.python_version(),
           "numpy": np.__version__, "opencv": cv2.__version__}
    for mod in ("torch", "torchvision", "scipy", "pydensecrf"):
        m = sys.modules.get(mod)
        if m is not None:
            out[mod] = getattr(m, "__version__", "present")
    return out


def _roadtrace_version() -> str:
    try:
        from roadtrace import __version__
        return __version__
    except ImportError:  # pragma: no cover
        return "unknown"


def frame_complete(out: Path, name: str) -> bool:
    return all((out / d / f"{name}.png").is_file() for d in SUBDIRS)


def write_frame(out: Path, frame, labels) -> None:
    from .overlays import render_overlay

    atomic.write_png(out / "overlays" / f"{frame.name}.png", render_overlay(frame, labels))
    soft = np.clip(np.nan_to_num(labels.soft, nan=0.0), 0, 1)
    atomic.write_png(out / "soft" / f"{frame.name}.png", np.round(soft * 255).astype(np.uint8), rgb=False)
    atomic.write_png(out / "labels" / f"{frame.name}.png", labels.mask.astype(np.uint8) * 255, rgb=False)


def _check_manifest(out: Path, key: dict, overwrite: bool) -> None:
    p = out / "manifest.json"
    if not p.is_file() or overwrite:
        return
    try:
        old = json.loads(p.read_text())
    except json.JSONDecodeError:
        raise RunnerError(f"{p}: unreadable manifest; use --overwrite to start again") from None
    for field in ("source", "params", "components", "crf"):
        if old.get(field) != key[field]:
            diff = field
            if field == "params":
                diff = ", ".join(k for k in key["params"] if old.get("params", {}).get(k) != key["params"][k])
            raise RunnerError(
                f"{out}: already holds labels made with other settings ({diff}); "
                "use another --out, or --overwrite to relabel every frame"
            )


def _chunks(todo: list[int], n_chunks: int) -> list[list[int]]:
    """Split frame indices into runs of consecutive indices, about n_chunks of them."""
    if not todo:
        return []
    runs, cur = [], [todo[0]]
    for i in todo[1:]:
        if i == cur[-1] + 1:
            cur.append(i)
        else:
            runs.append(cur)
            cur = [i]
    runs.append(cur)
    size = max(1, math.ceil(len(todo) / max(1, n_chunks)))
    return [r[k:k + size] for r in runs for k in range(0, len(r), size)]


# Per-process state for workers: one Autolabeler (and backbone) per process.
_WORKER: dict = {}


def _make_labeler(spec: RunSpec, config: LabelerConfig, backbone=None):
    from .pipeline import Autolabeler

    return Autolabeler(config, components=spec.components, crf=spec.crf, backbone=backbone)


def _label_indices(labeler, seq, out: Path, indices: list[int], bar=None) -> list[dict]:
    """Label frames ``indices`` in order; warm the prototype memory up at every gap."""
    stats: list[dict] = []
    prev = None
    for i in indices:
        if prev is None or i != prev + 1:
            labeler.reset()
            labeler.warm_up(seq, i)
        t0 = time.perf_counter()
        frame = labeler.frame_at(seq, i)  # cached when accumulating: label_at reuses it
        cfg = labeler.config
        length = future_path_length(frame.poses.lat, frame.poses.lon, cfg.trajectory_length)
        if length < cfg.min_trajectory_length:  # a real drive ends: say so, never extrapolate
            stats.append({"frame": frame.name, "trajectory_m": round(length, 2), "skipped": (
                f"future path {length:.1f} m < min_trajectory_length {cfg.min_trajectory_length:g} m")})
        else:
            labels = labeler.label_at(seq, i, frame)  # reads frames past i when accumulating
            write_frame(out, frame, labels)
            stats.append({"frame": frame.name, "seconds": time.perf_counter() - t0,
                          "trajectory_m": round(length, 2),
                          "trajectory_rings": labels.n_trajectory_rings,
                          "camera_prototype": labels.prototype_source})
        if bar is not None:
            bar.update(1)
        prev = i
    return stats


def _run_chunk(spec: RunSpec, out: str, indices: list[int], threads: int | None) -> list[dict]:
    """Worker entry point: one Autolabeler (and backbone) per process, reused across chunks."""
    if threads:
        try:
            import torch
            torch.set_num_threads(threads)
        except ImportError:  # pragma: no cover
            pass
    seq = open_sequence(spec.source, spec.seq, spec.overrides)
    if _WORKER.get("key") != (spec, out):
        _WORKER.clear()
        _WORKER.update(key=(spec, out), labeler=_make_labeler(spec, seq.config))
    return _label_indices(_WORKER["labeler"], seq, Path(out), indices)


def _heading(seq, config) -> dict | None:
    """``heading_check`` of frame 0's poses (the drive from there on); None when there is no
    frame or frame 0 does not load (its own error is reported when it is labelled)."""
    if not len(seq):
        return None
    try:
        poses = seq[0].poses
    except Exception:  # noqa: BLE001 - a check, never a reason to refuse the run
        return None
    return heading_check(poses, config.gnss_heading_offset)


def start_run(spec: RunSpec, out: Path, overwrite: bool = False, seq=None):
    """Open the sequence (unless ``seq`` is it, already open), check and write the manifest;
    returns (seq, manifest, todo indices).

    The start of every run (local, ``--workers`` or the Ray fleet): a manifest with other
    settings is refused, ``overwrite`` removes the frames already there.
    """
    seq = seq if seq is not None else open_sequence(spec.source, spec.seq, spec.overrides)
    config = seq.config
    key = spec.key(config)
    _check_manifest(out, key, overwrite)
    out.mkdir(parents=True, exist_ok=True)
    if overwrite:
        for d in SUBDIRS:
            for f in (out / d).glob("*.png") if (out / d).is_dir() else []:
                f.unlink()
    manifest = dict(key, features=config.features, versions=versions(), status="running",
                    frames=[n for n in seq.frame_names if frame_complete(out, n)],
                    started=time.strftime("%Y-%m-%dT%H:%M:%S%z"), source_checks=seq.checks,
                    frame_info=_old_frame_info(out, overwrite), skipped={},
                    heading=_heading(seq, config))
    atomic.write_json(out / "manifest.json", manifest)
    todo = [i for i, n in enumerate(seq.frame_names) if not frame_complete(out, n)]
    return seq, manifest, todo


def finish_run(out: Path, seq, manifest: dict, stats=()) -> None:
    """The end of every run, also an interrupted one: the frames complete, each labelled
    frame's future path (``stats``, as ``_label_indices`` returns them) or why it was
    skipped, complete/partial."""
    manifest["frames"] = [n for n in seq.frame_names if frame_complete(out, n)]
    for st in stats:  # per frame: the future path it was labelled with, or why not
        manifest["frame_info"][st["frame"]] = {k: st[k] for k in ("trajectory_m", "trajectory_rings") if k in st}
        if "skipped" in st:
            manifest["skipped"][st["frame"]] = st["skipped"]
    done = len(manifest["frames"]) + len(manifest["skipped"])
    manifest["status"] = "complete" if done == len(seq) else "partial"
    manifest["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    atomic.write_json(out / "manifest.json", manifest)


def autolabel_sequence(
    spec: RunSpec,
    out_dir: str | Path,
    workers: int = 1,
    overwrite: bool = False,
    progress: bool = True,
) -> dict:
    """Label every frame of ``spec.source`` into ``out_dir``; returns a summary."""
    out = Path(out_dir)
    seq, manifest, todo = start_run(spec, out, overwrite)
    hint = (manifest.get("heading") or {}).get("hint")
    if hint and progress:
        print(f"roadtrace autolabel: warning: {hint}", file=sys.stderr)
    skipped = len(seq) - len(todo)
    stats: list[dict] = []
    bar = _progress(len(seq), skipped, progress)
    try:
        if workers <= 1 or len(todo) <= 1:
            # One labeler; the prototype memory is carried naturally from frame to frame.
            stats = _sequential(spec, out, todo, bar)
        else:
            threads = max(1, (os.cpu_count() or 1) // workers)
            chunks = _chunks(todo, workers * 4)
            import multiprocessing as mp

            with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as ex:
                futs = [ex.submit(_run_chunk, spec, str(out), c, threads) for c in chunks]
                for fut in as_completed(futs):
                    part = fut.result()
                    stats.extend(part)
                    bar.update(len(part))
    finally:
        bar.close()
        finish_run(out, seq, manifest, stats)
    secs = [s["seconds"] for s in stats if "seconds" in s]
    return {"frames": len(seq), "labelled": len(secs), "skipped": skipped,
            "too_short": sum(1 for s in stats if "skipped" in s),
            "seconds_per_frame": float(np.mean(secs)) if secs else 0.0,
            "no_trajectory": sum(1 for s in stats if s.get("trajectory_rings") == 0)}


def _old_frame_info(out: Path, overwrite: bool) -> dict:
    """A resumed run keeps what the manifest says about frames labelled before."""
    p = out / "manifest.json"
    if overwrite or not p.is_file():
        return {}
    try:
        info = json.loads(p.read_text()).get("frame_info", {})
    except json.JSONDecodeError:  # pragma: no cover - _check_manifest refused it already
        return {}
    return info if isinstance(info, dict) else {}


def _sequential(spec: RunSpec, out: Path, todo: list[int], bar) -> list[dict]:
    if not todo:
        return []
    seq = open_sequence(spec.source, spec.seq, spec.overrides)
    return _label_indices(_make_labeler(spec, seq.config), seq, out, todo, bar)


class _NoBar:
    def update(self, n=1):
        pass

    def close(self):
        pass


def _progress(total: int, done: int, enabled: bool):
    if not enabled:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, initial=done, unit="frame", desc="autolabel", file=sys.stderr)
