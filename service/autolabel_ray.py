"""``roadtrace serve autolabel --ray ADDRESS``: large AutolabelBatch calls labelled on Ray.

A call with at least ``ray_min_frames`` frames is not labelled inside its gRPC worker thread:
its frames go, in order, to one ``labeler.fleet.LabelWorker`` actor (a pool, round robin),
which builds one pipeline for the call (the camera memory is carried across the call's frames
and never between calls, as in-process) on its cached backbone (weights loaded once per
actor).  The servicer then builds the response exactly as for a local call.  Ray is imported
only when the server is started with ``--ray``.
"""
from __future__ import annotations

import itertools
import threading


from .codec import InputError


class _Replay:
    """A label session (as ``service.worker``'s) that hands back labels made on Ray, frame
    by frame in order: ``label(frame, field) -> (mask, soft)``.  ``frame_of(i)``: message i as
    decoded before the work went to Ray (its InputError raised), so it is decoded once."""

    def __init__(self, results: list, decoded: list):
        self._results = iter(results)
        self._decoded = decoded

    def frame_of(self, i: int):
        f = self._decoded[i]
        if isinstance(f, InputError):
            raise f
        return f

    def label(self, frame, field: str = "frame"):
        from roadtrace.core.errors import FrameError

        from .worker import PipelineFailed

        r = next(self._results)
        if isinstance(r, FrameError):
            raise r
        if isinstance(r, BaseException):
            raise PipelineFailed(f"{type(r).__name__}: {r}")
        return r


class RayBackend:
    """A pool of ``workers`` label actors on the Ray at ``address`` (``local``: start one)."""

    def __init__(self, address: str, components: tuple[str, ...], crf: bool = True, workers: int = 2,
                 retries: int = 2):
        from roadtrace.labeler.fleet import LabelWorker, connect

        connect(address)
        import ray

        cls = ray.remote(LabelWorker).options(num_cpus=1, max_restarts=retries, max_task_retries=retries)
        self.actors = [cls.remote(1) for _ in range(max(1, int(workers)))]
        self.components, self.crf = tuple(components), bool(crf)
        self._next = itertools.cycle(range(len(self.actors)))
        self._lock = threading.Lock()
        self.calls = 0

    def label(self, cfg, frames: list) -> list:
        """(mask, soft) or the exception of every frame, labelled in order by one actor."""
        import ray

        with self._lock:
            actor = self.actors[next(self._next)]
            self.calls += 1
        return ray.get(actor.label_frames.remote(cfg, frames, self.components, self.crf))

    def replay(self, servicer, call, messages) -> _Replay:
        """Decode the call's frames (the malformed ones are left to the servicer to report),
        label the rest on Ray; the servicer's usual loop then reads the labels in order."""
        decoded = []
        for i, msg in enumerate(messages):
            try:
                decoded.append(servicer._frame(call, msg, i))
            except InputError as e:
                decoded.append(e)
        frames = [f for f in decoded if not isinstance(f, InputError)]
        return _Replay(self.label(call.cfg, frames) if frames else [], decoded)

    def close(self) -> None:
        import ray

        for a in self.actors:
            try:
                ray.kill(a)
            except Exception:  # pragma: no cover - already gone
                pass
