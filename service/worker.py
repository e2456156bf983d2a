"""Where the autolabel service runs the pipeline: worker processes it can end, or the calling thread.

The per-frame work (backbone features, the dense CRF in pydensecrf, which holds the GIL)
runs in a worker process (multiprocessing, spawn).  Each worker calls ``factory.load()`` once
when it starts (the camera backbone: weights read once, not per call) and reports ready; the
server reports SERVING only after every worker is ready.  A call takes one idle worker for its
duration (``factory.build(cfg, state)`` makes the call's pipeline there, so the prototype
memory is carried across its frames and dropped after it).  The server thread only waits on a
pipe, so health and other calls keep answering; at the call's deadline, on cancel or on
shutdown the worker is killed (SIGKILL: a C loop holding the GIL cannot be interrupted) and a
fresh one is started in the background.

A plain callable factory (``factory(cfg) -> pipeline``, the tests' fakes) runs in the calling
thread instead (:class:`LocalPool`): no isolation, same interface.
"""
from __future__ import annotations

import contextlib
import logging
import os
import queue
import threading
import traceback
from typing import Any

import grpc
import numpy as np

from roadtrace.core.errors import ConfigError, FrameError

log = logging.getLogger(__name__)
START_TIMEOUT_S = 600.0  # a worker loading a large backbone (DINOv2 ViT-g) may take minutes
_TICK = 0.05


class PipelineRejected(ValueError):
    """The pipeline refused the call's config (INVALID_ARGUMENT)."""


class PipelineFailed(RuntimeError):
    """The pipeline failed on a frame or could not be built; the message says why."""


class RealFactory:
    """labeler.pipeline.Autolabeler with the backbone loaded once per worker (picklable)."""

    def __init__(self, base, components: tuple[str, ...], crf: bool = True):
        self.base, self.components, self.crf = base, tuple(components), bool(crf)

    def load(self):
        from roadtrace.labeler.pipeline import Autolabeler

        pipe = Autolabeler(self.base, components=self.components, crf=self.crf)
        return pipe.camera.backbone if pipe.camera is not None else None  # reads the weights now

    def build(self, cfg, state):
        from roadtrace.labeler.pipeline import Autolabeler

        return Autolabeler(cfg, components=self.components, crf=self.crf, backbone=state)


# ---------------------------------------------------------------------------- in the worker
def _worker_main(conn, factory) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        state = factory.load()
    except BaseException as e:  # reported to the server, which refuses to start
        conn.send(("load_failed", f"{type(e).__name__}: {e}"))
        return
    conn.send(("ready", os.getpid()))
    pipeline = None
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        kind = msg[0]
        try:
            if kind == "begin":
                pipeline = None
                pipeline = factory.build(msg[1], state)
                conn.send(("ok",))
            elif kind == "label":
                _, frame, future = msg
                labels = pipeline.label(frame) if future is None else pipeline.label(frame, future=future)
                conn.send(("ok", np.asarray(labels.mask), np.asarray(labels.soft)))
            elif kind == "end":
                pipeline = None
        except FrameError as e:
            conn.send(("frame_error", str(e)))
        except (ConfigError, ValueError) as e:
            conn.send(("invalid" if kind == "begin" else "failed",
                       str(e) if kind == "begin" else f"{type(e).__name__}: {e}", ""))
        except Exception as e:
            conn.send(("failed", f"{type(e).__name__}: {e}", traceback.format_exc()))


# ---------------------------------------------------------------------------- in the server
class _Worker:
    """One worker process and the server's end of its pipe.

    The pipe belongs to one thread at a time (the call it is lent to, the thread starting it,
    or the pool while it is idle), and only that thread closes it: closing a descriptor another
    thread is reading frees its number for the next pipe, and that thread would then read the
    wrong worker's messages.  Any thread may end the process (:meth:`end`).
    """

    def __init__(self, ctx, factory):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child, factory), name="roadtrace-label-worker",
                                daemon=True)
        self.proc.start()
        child.close()

    def wait_ready(self, timeout: float) -> None:
        """Wait for the worker's load; on failure the worker is ended and its pipe closed."""
        if not self.conn.poll(timeout):
            self.kill()
            raise PipelineFailed(f"the label worker did not start within {timeout:g} s")
        try:
            msg = self.conn.recv()
        except (EOFError, OSError):
            self.kill()  # reaps it: the exit code says how it ended (-9: killed)
            raise PipelineFailed(f"the label worker exited at start (exit code {self.proc.exitcode})") from None
        if msg[0] != "ready":
            self.kill()
            raise PipelineFailed(f"the label worker could not load the pipeline: {msg[1]}")
        if msg[1] != self.proc.pid:
            self.kill()
            raise PipelineFailed(f"the label worker's pipe answered for process {msg[1]}, not {self.proc.pid}")

    @property
    def alive(self) -> bool:
        return self.proc.is_alive()

    def end(self) -> None:
        """End the process (SIGKILL) and reap it; the pipe stays open for its owner to read EOF."""
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(5)

    def kill(self) -> None:
        """End the process and close the pipe: only from the thread the pipe belongs to."""
        self.end()
        self.conn.close()


class _Ended(Exception):
    def __init__(self, code, message):
        super().__init__(message)
        self.code = code


class _Session:
    """One call's use of one worker."""

    def __init__(self, pool: "WorkerPool", worker: _Worker, context):
        self.pool, self.worker, self.context = pool, worker, context

    def _ask(self, msg, what: str):
        w, ctx = self.worker, self.context
        try:
            w.conn.send(msg)
        except (OSError, ValueError):
            raise _Ended(grpc.StatusCode.UNAVAILABLE, f"{what}: the label worker is gone") from None
        while True:
            if w.conn.poll(_TICK):
                try:
                    return w.conn.recv()
                except (EOFError, OSError):
                    if self.pool.closing.is_set():
                        raise _Ended(grpc.StatusCode.UNAVAILABLE, f"{what}: the server is shutting down") from None
                    w.end()  # reaped: its exit code says how it ended
                    raise _Ended(grpc.StatusCode.UNAVAILABLE, f"{what}: the label worker stopped "
                                 f"(exit code {w.proc.exitcode})") from None
            if self.pool.closing.is_set():
                raise _Ended(grpc.StatusCode.UNAVAILABLE, f"{what}: the server is shutting down")
            if not ctx.is_active():
                t = ctx.time_remaining()
                if t is not None and t <= 0:
                    raise _Ended(grpc.StatusCode.DEADLINE_EXCEEDED, f"{what}: deadline exceeded; the work was ended")
                raise _Ended(grpc.StatusCode.CANCELLED, f"{what}: the call was cancelled")
            t = ctx.time_remaining()
            if t is not None and t <= 0:
                raise _Ended(grpc.StatusCode.DEADLINE_EXCEEDED, f"{what}: deadline exceeded; the work was ended")
            if not w.alive and not w.conn.poll(0):
                raise _Ended(grpc.StatusCode.UNAVAILABLE, f"{what}: the label worker stopped "
                             f"(exit code {w.proc.exitcode})")

    def begin(self, cfg) -> None:
        reply = self._ask(("begin", cfg), "params")
        if reply[0] == "invalid":
            raise PipelineRejected(reply[1])
        if reply[0] != "ok":
            raise PipelineFailed(reply[1])

    def label(self, frame, what: str, future=None):
        """(mask, soft) of a frame; FrameError / PipelineFailed for a failed frame.  ``future``:
        the frames after it (accumulated lidar labels, ``accumulate_frames``)."""
        reply = self._ask(("label", frame, future), what)
        if reply[0] == "ok":
            return reply[1], reply[2]
        if reply[0] == "frame_error":
            raise FrameError(reply[1])
        if len(reply) > 2 and reply[2]:
            log.error("%s failed in the label worker: %s", what, reply[2].rstrip().splitlines()[-1])
        raise PipelineFailed(reply[1])


class WorkerPool:
    """``n`` warm worker processes; :meth:`session` lends one to a call."""

    def __init__(self, factory, n: int = 1):
        import multiprocessing as mp

        self.factory, self.n = factory, n
        self._ctx = mp.get_context("spawn")
        self._idle: queue.Queue = queue.Queue()
        self.closing = threading.Event()
        self._all: set = set()
        self._lock = threading.Lock()

    def start(self, timeout: float = START_TIMEOUT_S) -> None:
        """Start every worker and wait until each has loaded (before the server says SERVING)."""
        workers = [self._spawn() for _ in range(self.n)]
        try:
            for w in workers:
                w.wait_ready(timeout)
        except PipelineFailed:
            self.close()
            for w in workers:  # their pipes are this thread's
                w.kill()
            raise
        for w in workers:
            if not self._put_idle(w):
                self._replace(w)

    def _spawn(self) -> _Worker:
        w = _Worker(self._ctx, self.factory)
        with self._lock:
            self._all.add(w)
        return w

    def _replace(self, dead: _Worker) -> None:
        dead.kill()
        with self._lock:
            self._all.discard(dead)
        if self.closing.is_set():
            return

        def start_one():
            try:
                w = self._spawn()
                w.wait_ready(START_TIMEOUT_S)
            except PipelineFailed as e:
                log.error("cannot restart a label worker: %s", e)
                return
            if not self._put_idle(w):
                self._replace(w)

        threading.Thread(target=start_one, name="roadtrace-label-worker-start", daemon=True).start()

    @contextlib.contextmanager
    def session(self, context, cfg):
        """A worker for this call with the call's pipeline built; aborts the call if none comes."""
        worker = None
        while worker is None:
            try:
                worker = self._idle.get(timeout=_TICK)
            except queue.Empty:
                if self.closing.is_set():
                    context.abort(grpc.StatusCode.UNAVAILABLE, "the server is shutting down")
                if not context.is_active() or (context.time_remaining() or 1) <= 0:
                    context.abort(grpc.StatusCode.DEADLINE_EXCEEDED,
                                  "deadline exceeded waiting for a free label worker (label_workers)")
        s = _Session(self, worker, context)
        ended = None
        try:
            try:
                s.begin(cfg)
                yield s
            except _Ended as e:
                ended = e
        finally:
            if ended is not None or not worker.alive:
                self._replace(worker)  # killed mid-work: its state cannot be trusted
            else:
                try:
                    worker.conn.send(("end",))
                except (OSError, ValueError):
                    self._replace(worker)
                else:
                    if not self._put_idle(worker):
                        self._replace(worker)
        if ended is not None:
            if ended.code == grpc.StatusCode.CANCELLED:
                return
            context.abort(ended.code, str(ended))

    def _put_idle(self, w: _Worker) -> bool:
        """Lend ``w`` to the next call; False once the pool is closing (the caller ends it)."""
        with self._lock:
            if self.closing.is_set():
                return False
            self._idle.put(w)
            return True

    def close(self) -> None:
        """End every worker now.  Idle workers' pipes are closed here; a worker lent to a call
        or still starting keeps its pipe until that thread sees it end and closes it."""
        with self._lock:
            self.closing.set()
            workers = list(self._all)
            self._all.clear()
            idle = []
            while True:
                try:
                    idle.append(self._idle.get_nowait())
                except queue.Empty:
                    break
        for w in workers:
            w.end()
        for w in idle:
            w.kill()


class LocalPool:
    """The pipeline in the calling thread (a plain ``factory(cfg)``): tests and trusted use."""

    def __init__(self, factory):
        self.factory = factory
        self.closing = threading.Event()

    def start(self, timeout: float = 0) -> None:
        pass

    @contextlib.contextmanager
    def session(self, context, cfg):
        try:
            pipeline = self.factory(cfg)
        except (ConfigError, FrameError, ValueError) as e:
            raise PipelineRejected(str(e)) from None
        except Exception as e:  # a missing backbone, weights, device, ...
            log.exception("cannot build the pipeline")
            raise PipelineFailed(f"{type(e).__name__}: {e}") from None
        yield _LocalSession(pipeline)

    def close(self) -> None:
        self.closing.set()


class _LocalSession:
    def __init__(self, pipeline: Any):
        self.pipeline = pipeline

    def label(self, frame, what: str, future=None):
        try:
            labels = self.pipeline.label(frame) if future is None else self.pipeline.label(frame, future=future)
        except FrameError:
            raise
        except Exception as e:
            log.exception("%s failed", what)
            raise PipelineFailed(f"{type(e).__name__}: {e}") from None
        return np.asarray(labels.mask), np.asarray(labels.soft)


def make_pool(factory, n: int):
    """A WorkerPool for a factory with load/build, else a LocalPool."""
    if hasattr(factory, "load") and hasattr(factory, "build"):
        return WorkerPool(factory, n)
    return LocalPool(factory)
