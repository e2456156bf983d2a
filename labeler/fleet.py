"""Fleet scale: autolabel many sequences on Ray, the same labels as one machine.

    roadtrace fleet SRC [SRC ...] --out DIR [--ray [ADDRESS]] [--workers N]

Built on the local runner (``labeler.runner``): each sequence goes to ``DIR/<name>/`` exactly
as ``roadtrace autolabel SRC --out DIR/<name>`` writes it (atomic files, the same manifest,
mixed settings refused), so a fleet run and a local run resume each other.

Placement respects the method: the camera cue carries memory from frame to frame, so the unit
of parallel work is a *contiguous chunk* of one sequence that first warms its memory up on the
frames before it (``runner._chunks`` / ``runner._label_indices``, as ``--workers`` does).
Chunks go to a pool of ``LabelWorker`` actors; each loads its backbone weights once and keeps
them for every chunk and sequence it labels.  With ``backbone_actors`` the backbone lives in
``BackboneServer`` actors instead (``num_gpus`` on them): the label workers stay on CPUs and
send images to it; it batches the frames of concurrent workers into one forward pass.

A chunk always relabels only the frames still missing on disk, so a worker that dies mid-frame
(Ray restarts it and retries its chunk) costs that frame's retry and the chunk's warm-up,
nothing else; a killed driver resumes the same way on the next run.

``ray`` is imported only when a fleet runs (``connect``); importing this module does not.
"""
from __future__ import annotations

import json
import math
import os
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence as _Seq

import numpy as np

from roadtrace.core import atomic

from .layouts import open_sequence
from .runner import (
    RunnerError,
    RunSpec,
    _check_manifest,
    _chunks,
    _label_indices,
    _make_labeler,
    finish_run,
    frame_complete,
    start_run,
)

LOCAL = "local"  # the embedded default: start a Ray instance on this machine
SEP = "::"  # PATH::SEQ names one sequence under a root, for any layout
MAX_AUTO_CHUNK = 100  # warm-up costs about one frame per chunk: <= 1 % beyond this size
SUMMARY_FILE = "fleet.json"

# (spec, config, backbone | None) -> an object with reset / warm_up / label (an Autolabeler)
LabelerFactory = Callable[[RunSpec, object, object], object]


# ------------------------------------------------------------------------------ sources
def expand_sources(paths: _Seq[str], seqs: _Seq[str] | None = None) -> list[tuple[str, str | None]]:
    """(path, seq) of every sequence the arguments name.

    ``PATH::SEQ`` names one sequence under a root of any layout; a winter ROOT stands for the
    sequences ``seqs`` names (default: all of them); any other path is what
    ``open_sequence(path)`` opens (a native directory, and every layout it learns).
    """
    from .layouts import winter

    out: list[tuple[str, str | None]] = []
    for raw in paths:
        path, sep, seq = str(raw).partition(SEP)
        p = Path(path).resolve()
        if sep:
            if not seq:
                raise RunnerError(f"{raw}: empty sequence name after {SEP}")
            out.append((str(p), seq))
        elif winter.is_winter_root(p):
            names = list(seqs) if seqs else winter.list_sequences(p)
            if not names:
                raise RunnerError(f"{p}: a winter-layout ROOT without sequences")
            out.extend((str(p), n) for n in names)
        else:
            if seqs:
                raise RunnerError(f"{p}: --seq applies to winter ROOTs; use {p}{SEP}NAME for other layouts")
            out.append((str(p), None))
    if not out:
        raise RunnerError("sources: none given")
    return out


def read_source_list(path: str) -> list[str]:
    """One SRC per line (``#`` comments, blank lines ignored): thousands of drives."""
    try:
        lines = Path(path).read_text().splitlines()
    except OSError as e:
        raise RunnerError(f"--list: cannot read {path} ({e.strerror})") from None
    return [ln.strip() for ln in lines if ln.strip() and not ln.lstrip().startswith("#")]


def output_names(sources: _Seq[tuple[str, str | None]]) -> list[str]:
    """The output folder of each sequence under the fleet's --out: its name (seq or folder)."""
    names = [seq if seq is not None else Path(path).name for path, seq in sources]
    seen: dict[str, tuple] = {}
    for name, src in zip(names, sources):
        if name in seen:
            raise RunnerError(f"sources: {seen[name][0]} and {src[0]} both write {name}/; "
                              "label them into separate --out directories")
        seen[name] = src
    return names


# ------------------------------------------------------------------------------ planning
@dataclass
class SeqJob:
    """One sequence of the fleet: its output, manifest and the frames still to label."""

    name: str
    spec: RunSpec
    out: Path
    seq: object
    manifest: dict
    todo: list[int]

    @property
    def frames(self) -> int:
        return len(self.seq)


@dataclass(frozen=True)
class Chunk:
    job: int  # index into the jobs
    indices: tuple[int, ...]  # consecutive frame indices of that sequence


def plan_jobs(specs: _Seq[RunSpec], names: _Seq[str], out_root: Path, overwrite: bool) -> list[SeqJob]:
    """Check every manifest first (a refused fleet writes nothing), then start each run."""
    seqs = [open_sequence(spec.source, spec.seq, spec.overrides) for spec in specs]  # each read once
    for spec, name, seq in zip(specs, names, seqs):
        _check_manifest(out_root / name, spec.key(seq.config), overwrite)
    jobs = []
    for spec, name, seq in zip(specs, names, seqs):
        seq, manifest, todo = start_run(spec, out_root / name, overwrite, seq=seq)
        jobs.append(SeqJob(name, spec, out_root / name, seq, manifest, todo))
    return jobs


def auto_chunk_frames(total: int, workers: int) -> int:
    """About four chunks per worker (as ``--workers``), at most MAX_AUTO_CHUNK frames each."""
    return max(1, min(MAX_AUTO_CHUNK, math.ceil(total / max(1, 4 * workers))))


def plan_chunks(jobs: _Seq[SeqJob], chunk_frames: int) -> list[Chunk]:
    """Contiguous chunks of at most ``chunk_frames`` missing frames, sequence by sequence."""
    out = []
    for j, job in enumerate(jobs):
        if job.todo:
            n = math.ceil(len(job.todo) / chunk_frames)
            out.extend(Chunk(j, tuple(c)) for c in _chunks(job.todo, n))
    return out


# ------------------------------------------------------------------------------ workers
class _Timed:
    """Wraps a labeler for ``runner._label_indices`` and is its progress bar as well: records
    each frame's stage times (read, the pipeline's stages, write) and the warm-ups, and tells
    the fleet's progress actor about every frame written."""

    def __init__(self, labeler, progress=None, job: int = 0):
        self.inner, self.progress, self.job = labeler, progress, job
        self.records: list[dict] = []
        self.warm_up_s = 0.0
        self.warm_ups = 0
        self._mark = time.perf_counter()
        self._pending: dict | None = None
        self._label_end = 0.0
        self.keep_memory_once = False  # after a failed frame: go on as if it had been skipped

    def reset(self) -> None:
        if not self.keep_memory_once:
            self.inner.reset()

    def warm_up(self, seq, index: int) -> bool:
        if self.keep_memory_once:  # the memory is that of the frames before the failed one
            self.keep_memory_once = False
            return True
        t0 = time.perf_counter()
        ok = self.inner.warm_up(seq, index)
        self._mark = time.perf_counter()
        self.warm_up_s += self._mark - t0
        self.warm_ups += 1
        return ok

    @property
    def config(self):
        return self.inner.config

    def frame_at(self, seq, i: int):
        return self.inner.frame_at(seq, i)

    def label_at(self, seq, i: int, frame=None):
        return self._timed(frame, lambda: self.inner.label_at(seq, i, frame))

    def label(self, frame):
        return self._timed(frame, lambda: self.inner.label(frame))

    def _timed(self, frame, call):
        t0 = time.perf_counter()
        labels = call()
        self._label_end = time.perf_counter()
        timings = {"read": t0 - self._mark, **{k: float(v) for k, v in labels.timings.items()}}
        self._pending = {"frame": frame.name, "timings": timings,
                         "trajectory_rings": labels.n_trajectory_rings,
                         "camera_prototype": labels.prototype_source}
        return labels

    # the progress bar of _label_indices: called once a frame's files are written
    def update(self, n: int = 1) -> None:
        now = time.perf_counter()
        rec, self._pending = self._pending, None
        if rec is not None:
            rec["timings"]["write"] = now - self._label_end
            self.records.append(rec)
        self._mark = now
        if self.progress is not None:
            self.progress.update.remote(self.job, n)

    def close(self) -> None:
        pass


def label_chunk(make, spec: RunSpec, out: Path, indices: _Seq[int], progress=None, job: int = 0) -> dict:
    """Label the frames of ``indices`` still missing on disk, in order, warming up at every
    gap.  A frame that raises is reported failed (with the reason) and the chunk goes on after
    it with the memory it had, as a sequential run that skipped the frame would (a warm-up
    would walk back into the bad frame).  ``make(config)`` builds the labeler."""
    t_start = time.time()
    seq = open_sequence(spec.source, spec.seq, spec.overrides)
    names = seq.frame_names
    todo = [i for i in indices if not frame_complete(out, names[i])]
    timed = _Timed(make(seq.config), progress, job)
    failed, stats = [], []
    remaining = todo
    while remaining:
        try:
            stats += _label_indices(timed, seq, out, remaining, timed)
            break
        except Exception as e:  # a bad frame: report it, go on after it
            bad = next((i for i in remaining if not frame_complete(out, names[i])), remaining[-1])
            failed.append({"frame": names[bad], "reason": f"{type(e).__name__}: {e}"})
            remaining = [i for i in remaining if i > bad]
            timed.keep_memory_once = bool(remaining) and remaining[0] == bad + 1
    return {"job": job, "requested": len(indices), "already_complete": len(indices) - len(todo),
            "records": timed.records, "failed": failed, "stats": stats, "warm_ups": timed.warm_ups,
            "warm_up_seconds": timed.warm_up_s, "pid": os.getpid(), "t_start": t_start, "t_end": time.time()}


def backbone_key(config) -> str:
    """What makes two configs share a backbone (its name, weights, device and options)."""
    from .camera.label import backbone_options

    return json.dumps([config.features, config.features_checkpoint, config.features_device,
                       config.features_batch_size, backbone_options(config)], sort_keys=True, default=str)


class LabelWorker:
    """One Ray actor: labels chunks; its backbone is loaded once and reused for every chunk
    and every sequence with the same backbone settings.  ``backbone``: a shared
    ``BackboneServer`` handle (else the worker holds its own)."""

    def __init__(self, threads: int | None = None, factory: LabelerFactory | None = None, backbone=None):
        if threads:
            try:
                import torch

                torch.set_num_threads(int(threads))
            except ImportError:  # pragma: no cover
                pass
        self.factory = factory or _make_labeler
        self.remote_backbone = backbone
        self.backbones: dict[str, object] = {}

    def _make(self, spec: RunSpec):
        def make(config):
            key = backbone_key(config)
            bb = self.backbones.get(key)
            if bb is None and self.remote_backbone is not None:
                bb = RemoteBackbone(self.remote_backbone)
            labeler = self.factory(spec, config, bb)
            cam = getattr(labeler, "camera", None)
            if cam is not None and key not in self.backbones:
                self.backbones[key] = cam.backbone  # built now, once per actor
            return labeler

        return make

    def label_chunk(self, spec: RunSpec, out: str, indices: list[int], progress=None, job: int = 0) -> dict:
        return label_chunk(self._make(spec), spec, Path(out), indices, progress, job)

    def label_frames(self, config, frames: list, components: tuple[str, ...], crf: bool = True) -> list:
        """The autolabel service's path: one pipeline for these frames, in order (the memory
        carried within the call, never between calls); per frame (mask, soft) or its error."""
        spec = RunSpec(source="", seq=None, overrides={}, components=tuple(components), crf=crf)
        labeler = self._make(spec)(config)
        k = config.accumulate_frames
        out = []
        for i, f in enumerate(frames):
            try:
                r = labeler.label(f, future=frames[i + 1:i + 1 + k]) if k else labeler.label(f)
                out.append((np.asarray(r.mask), np.asarray(r.soft)))
            except Exception as e:  # the servicer reports it as that frame's failure
                out.append(e)
        return out

    def pid(self) -> int:
        return os.getpid()


class BackboneServer:
    """One backbone in one actor (``num_gpus`` on it on a GPU node), shared by label workers:
    concurrent ``features`` calls are batched into one forward pass of up to ``max_batch``
    images (same size), waiting at most ``wait_s`` for more to arrive."""

    def __init__(self, overrides: dict | None = None, max_batch: int = 16, wait_s: float = 0.005,
                 threads: int | None = 1):
        if threads:
            import torch

            torch.set_num_threads(int(threads))
        from .camera.label import backbone_options
        from .camera.registry import create_backbone
        from .config import from_mapping

        c = from_mapping(dict(overrides or {}))
        self.backbone = create_backbone(c.features, checkpoint=c.features_checkpoint, device=c.features_device,
                                        batch_size=max(c.features_batch_size, max_batch), **backbone_options(c))
        self.max_batch, self.wait_s = int(max_batch), float(wait_s)
        self._queue: deque = deque()
        self._cv = threading.Condition()
        self.batches: list[int] = []
        threading.Thread(target=self._loop, daemon=True).start()

    def grid_shape(self, height: int, width: int) -> tuple[int, int]:
        return self.backbone.grid_shape(height, width)

    def features(self, images: np.ndarray) -> np.ndarray:
        slot = {"images": np.asarray(images), "done": threading.Event()}
        with self._cv:
            self._queue.append(slot)
            self._cv.notify()
        slot["done"].wait()
        if "error" in slot:
            raise slot["error"]
        return slot["out"]

    def batch_sizes(self) -> list[int]:
        return list(self.batches)

    def _loop(self) -> None:
        while True:
            with self._cv:
                while not self._queue:
                    self._cv.wait()
            time.sleep(self.wait_s)  # let concurrent requests arrive
            with self._cv:
                first = self._queue.popleft()
                take, n = [first], len(first["images"])
                shape = first["images"].shape[1:]
                rest = deque()
                while self._queue:
                    s = self._queue.popleft()
                    if s["images"].shape[1:] == shape and n + len(s["images"]) <= self.max_batch:
                        take.append(s)
                        n += len(s["images"])
                    else:
                        rest.append(s)
                self._queue.extendleft(reversed(rest))
            try:
                feats = self.backbone.features(np.concatenate([s["images"] for s in take]))
                k = 0
                for s in take:
                    s["out"] = feats[k:k + len(s["images"])]
                    k += len(s["images"])
            except Exception as e:  # handed to every caller of this batch
                for s in take:
                    s["error"] = e
            self.batches.append(n)
            for s in take:
                s["done"].set()


class RemoteBackbone:
    """A label worker's view of a ``BackboneServer``: the two calls the labeler makes."""

    def __init__(self, handle):
        self.handle = handle
        self._grids: dict = {}

    def grid_shape(self, height: int, width: int) -> tuple[int, int]:
        import ray

        key = (int(height), int(width))
        if key not in self._grids:
            self._grids[key] = tuple(ray.get(self.handle.grid_shape.remote(*key)))
        return self._grids[key]

    def features(self, images) -> np.ndarray:
        import ray

        return ray.get(self.handle.features.remote(np.asarray(images)))


class Progress:
    """Frames written per sequence, told by the workers frame by frame (an actor)."""

    def __init__(self, n_jobs: int):
        self.done = [0] * n_jobs
        self.first: float | None = None

    def update(self, job: int, n: int = 1) -> None:
        if self.first is None:
            self.first = time.time()
        self.done[job] += n

    def snapshot(self) -> tuple[list[int], float | None]:
        return list(self.done), self.first


# ------------------------------------------------------------------------------ Ray
def connect(address: str | None = None, num_cpus: int | None = None, object_store_mb: int = 200,
            log_to_driver: bool = False) -> bool:
    """Join the cluster at ``address`` (``ray://host:10001``, ``auto``, ``host:6379``) or, for
    None / ``local``, start a small local instance.  Returns whether this call started Ray
    (False: it was running already in this process)."""
    try:
        import ray
    except ImportError:
        raise RunnerError("--ray: Ray is not installed (pip install 'roadtrace[fleet]')") from None
    if ray.is_initialized():
        return False
    if address in (None, "", LOCAL):
        ray.init(address="local", num_cpus=num_cpus or os.cpu_count() or 1, include_dashboard=False,
                 object_store_memory=max(75, int(object_store_mb)) * 1024 * 1024,
                 log_to_driver=log_to_driver, logging_level="ERROR", configure_logging=True)
    else:
        ray.init(address=address, log_to_driver=log_to_driver, logging_level="ERROR")
    return True


@dataclass
class FleetOptions:
    address: str | None = None  # None / "local": a local Ray instance; else join a cluster
    workers: int | None = None  # label actors (default: the cluster's CPUs / cpus_per_worker)
    cpus_per_worker: float = 1.0
    gpus_per_worker: float = 0.0  # each worker's own backbone on a GPU share
    backbone_actors: int = 0  # > 0: the backbone in shared BackboneServer actors instead
    gpus_per_backbone: float = 0.0
    chunk_frames: int | None = None  # None: auto_chunk_frames
    retries: int = 3  # restarts of a dead worker and retries of its chunk
    inflight: int = 2  # chunks queued per worker (hides the scheduling round trip)
    overwrite: bool = False
    progress: bool = True
    report_s: float = 5.0
    num_cpus: int | None = None  # local instance only
    object_store_mb: int = 200  # local instance only
    factory: LabelerFactory | None = field(default=None, repr=False)  # tests: crash injection


def run_fleet(specs: _Seq[RunSpec], out_dir: str | Path, names: _Seq[str] | None = None,
              options: FleetOptions | None = None) -> dict:
    """Label every sequence of ``specs`` into ``out_dir/<name>/`` on Ray; returns the summary
    (also written to ``out_dir/fleet.json``)."""
    opt = options or FleetOptions()
    out_root = Path(out_dir)
    names = list(names) if names is not None else output_names([(s.source, s.seq) for s in specs])
    if opt.chunk_frames is not None and opt.chunk_frames < 1:
        raise RunnerError(f"--chunk-frames: must be >= 1, got {opt.chunk_frames}")
    if opt.workers is not None and opt.workers < 1:
        raise RunnerError(f"--workers: must be >= 1, got {opt.workers}")
    jobs = plan_jobs(specs, names, out_root, opt.overwrite)
    started = connect(opt.address, opt.num_cpus, opt.object_store_mb)
    import ray

    t_start = time.time()
    results, lost = [], []  # an interrupted run still records what came back
    try:
        workers = opt.workers or max(1, int(ray.cluster_resources().get("CPU", 1) // max(opt.cpus_per_worker, 1e-3)))
        todo_total = sum(len(j.todo) for j in jobs)
        chunk_frames = opt.chunk_frames or auto_chunk_frames(todo_total, workers)
        chunks = plan_chunks(jobs, chunk_frames)
        results, lost = _schedule(ray, jobs, chunks, workers, opt)
    finally:
        if started:  # also on Ctrl-C: no worker of ours writes after this
            ray.shutdown()
        for k, j in enumerate(jobs):
            finish_run(j.out, j.seq, j.manifest, [st for r in results if r.get("job") == k for st in r.get("stats", ())])
    summary = summarize(jobs, results, lost, time.time() - t_start, workers, chunk_frames)
    out_root.mkdir(parents=True, exist_ok=True)
    atomic.write_json(out_root / SUMMARY_FILE, summary)
    return summary


def _schedule(ray, jobs, chunks, workers, opt: FleetOptions):
    """Keep every worker ``opt.inflight`` chunks deep until all are done; returns the chunk
    results and the chunks lost with their reason (a worker dead beyond its retries)."""
    progress = ray.remote(num_cpus=0)(Progress).remote(len(jobs))
    servers = []
    if opt.backbone_actors > 0:
        srv_cls = ray.remote(num_cpus=0 if opt.gpus_per_backbone else 1, num_gpus=opt.gpus_per_backbone,
                             max_concurrency=max(2, 2 * workers * opt.inflight), max_restarts=opt.retries)
        overrides = dict(jobs[0].spec.overrides) if jobs else {}
        servers = [srv_cls(BackboneServer).remote(overrides, threads=1) for _ in range(opt.backbone_actors)]
    actor_cls = ray.remote(LabelWorker).options(
        num_cpus=opt.cpus_per_worker, num_gpus=opt.gpus_per_worker,
        max_restarts=opt.retries, max_task_retries=opt.retries)
    threads = max(1, int(opt.cpus_per_worker))

    def new_actor(k: int):
        srv = servers[k % len(servers)] if servers else None
        return actor_cls.remote(threads, opt.factory, srv)

    n_actors = max(1, min(workers, len(chunks)))
    actors = [new_actor(k) for k in range(n_actors)] if chunks else []
    queue = deque(chunks)
    pending: dict = {}
    results: list[dict] = []
    lost: list[tuple[Chunk, str]] = []
    replacements = 0
    reporter = _Reporter(jobs, opt.progress, opt.report_s)

    def submit(k: int) -> None:
        c = queue.popleft()
        j = jobs[c.job]
        ref = actors[k].label_chunk.remote(j.spec, str(j.out), list(c.indices), progress, c.job)
        pending[ref] = (k, c)

    try:
        for _ in range(opt.inflight):
            for k in range(len(actors)):
                if queue:
                    submit(k)
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
            reporter.maybe(ray, progress)
            for ref in ready:
                k, c = pending.pop(ref)
                try:
                    results.append(ray.get(ref))
                except ray.exceptions.RayActorError as e:  # dead beyond its restarts
                    lost.append((c, f"worker died {opt.retries + 1} times ({type(e).__name__})"))
                    if replacements < opt.retries * max(1, len(actors)):
                        replacements += 1
                        actors[k] = new_actor(k)
                    else:
                        continue  # no worker in this slot any more
                except ray.exceptions.RayTaskError as e:  # not a frame's error: the chunk's set-up
                    lost.append((c, f"{type(e.cause).__name__ if e.cause else 'error'}: {e.cause or e}"))
                if queue:
                    submit(k)
        lost.extend((c, "no worker left (every one died beyond its restarts)") for c in queue)
        reporter.maybe(ray, progress, force=True)
    finally:
        for a in [*actors, *servers, progress]:
            try:
                ray.kill(a)
            except Exception:  # pragma: no cover - already gone
                pass
    return results, lost


class _Reporter:
    """Progress across the fleet on stderr: frames done / total, per sequence, rate, ETA."""

    def __init__(self, jobs, enabled: bool, every_s: float):
        self.jobs, self.enabled, self.every_s = jobs, enabled, every_s
        self.total = sum(j.frames for j in jobs)
        self.before = [j.frames - len(j.todo) for j in jobs]
        self.last = 0.0

    def maybe(self, ray, progress, force: bool = False) -> None:
        if not self.enabled or (not force and time.time() - self.last < self.every_s):
            return
        self.last = time.time()
        done, first = ray.get(progress.snapshot.remote())
        print(progress_line(self.jobs, self.before, done, first, self.total), file=sys.stderr, flush=True)


def progress_line(jobs, before: list[int], done: list[int], first: float | None, total: int,
                  now: float | None = None, max_seqs: int = 8) -> str:
    now = time.time() if now is None else now
    n = sum(before) + sum(done)
    new = sum(done)
    rate = new / (now - first) if first and now > first else 0.0
    left = total - n
    eta = f"{left / rate:.0f} s" if rate > 0 else "?"
    parts = [f"{j.name} {b + d}/{j.frames}" for j, b, d in zip(jobs, before, done) if d or b < j.frames]
    more = f" (+{len(parts) - max_seqs} more)" if len(parts) > max_seqs else ""
    return (f"fleet: {n}/{total} frames ({100 * n / max(total, 1):.0f} %), {rate:.2f} frames/s, "
            f"ETA {eta} | " + ", ".join(parts[:max_seqs]) + more)


def summarize(jobs, results, lost, seconds: float, workers: int, chunk_frames: int) -> dict:
    """Frames labelled, skipped and failed (with reasons), seconds per frame per stage."""
    per_seq = {}
    failed = []
    for j in jobs:
        per_seq[j.name] = {"frames": j.frames, "already_complete": j.frames - len(j.todo),
                           "status": j.manifest.get("status"), "out": str(j.out)}
    for r in results:
        for f in r["failed"]:
            failed.append({"sequence": jobs[r["job"]].name, **f})
    for c, reason in lost:
        j = jobs[c.job]
        for i in c.indices:
            if not frame_complete(j.out, j.seq.frame_names[i]):
                failed.append({"sequence": j.name, "frame": j.seq.frame_names[i], "reason": reason})
    records = [rec for r in results for rec in r["records"]]
    labelled = 0
    for j in jobs:
        now_complete = len(j.manifest.get("frames", []))
        per_seq[j.name]["labelled"] = now_complete - per_seq[j.name]["already_complete"]
        per_seq[j.name]["failed"] = sum(1 for f in failed if f["sequence"] == j.name)
        labelled += per_seq[j.name]["labelled"]
    stages: dict[str, list[float]] = {}
    for rec in records:
        for k, v in rec["timings"].items():
            stages.setdefault(k, []).append(v)
    warm_s = sum(r["warm_up_seconds"] for r in results)
    per_stage = {k: float(np.mean(v)) for k, v in stages.items()}
    if records:
        per_stage["warm_up (per frame)"] = warm_s / len(records)
    skipped = sum(p["already_complete"] for p in per_seq.values())
    busy, idle = dispatch_times(results)
    return {
        "sequences": len(jobs), "frames": sum(j.frames for j in jobs), "labelled": labelled,
        "skipped": {"already complete": skipped} if skipped else {},
        "failed": failed, "no_trajectory": sum(1 for r in records if r["trajectory_rings"] == 0),
        "seconds": seconds, "frames_per_second": labelled / seconds if seconds > 0 else 0.0,
        "workers": workers, "chunk_frames": chunk_frames,
        "chunks": len(results) + len(lost), "warm_ups": sum(r["warm_ups"] for r in results),
        "seconds_per_frame": per_stage, "per_sequence": per_seq,
        "worker_busy_s": busy, "worker_idle_between_chunks_s": idle,
    }


def dispatch_times(results) -> tuple[float, float]:
    """(seconds the workers spent in chunks, seconds they waited between two chunks of theirs):
    the second is Ray's own cost (scheduling, argument and result transfer)."""
    by_pid: dict[int, list[dict]] = {}
    for r in results:
        by_pid.setdefault(r["pid"], []).append(r)
    busy = idle = 0.0
    for rs in by_pid.values():
        rs.sort(key=lambda r: r["t_start"])
        busy += sum(r["t_end"] - r["t_start"] for r in rs)
        idle += sum(max(0.0, b["t_start"] - a["t_end"]) for a, b in zip(rs, rs[1:]))
    return busy, idle
