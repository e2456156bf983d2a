"""Per-model inference statistics as Triton reports them (KServe ``ModelStatistics``).

One :class:`ModelStats` per served model, fed by every path that runs it (roadtrace.v1
Segment / SegmentStream and KServe ModelInfer / ModelStreamInfer).  Durations are
nanoseconds, cumulative, with their counts, as Triton's ``InferStatistics``:

* ``success`` / ``fail``: whole requests, from the handler's start to the answer built;
* ``queue``: from the handler's start to the start of input processing (this server has no
  scheduler queue: validation and waiting for the deadline check only);
* ``compute_input``: decoding the inputs (frombuffer / shared memory / image decode, resize);
* ``compute_infer``: ``session.run``; ``compute_output``: masks, probabilities, the answer.

``inference_count`` counts images (a batch of N counts N), ``execution_count`` model runs.
"""
from __future__ import annotations

import threading
import time
from collections import defaultdict

_PHASES = ("success", "fail", "queue", "compute_input", "compute_infer", "compute_output")


class ModelStats:
    def __init__(self):
        self._lock = threading.Lock()
        self.totals = {p: [0, 0] for p in _PHASES}  # phase -> [count, ns]
        self.batches: dict[int, dict[str, list[int]]] = defaultdict(
            lambda: {p: [0, 0] for p in ("compute_input", "compute_infer", "compute_output")})
        self.inference_count = 0
        self.execution_count = 0
        self.last_inference_ms = 0
        self.on_run = None  # optional (images, model seconds) -> None: the Prometheus histogram

    def success(self, batch: int, t_start: int, t_input: int, t_infer: int, t_output: int, t_end: int) -> None:
        """Record a served request from its perf_counter_ns() marks: handler start, input
        start, model start, output start, end."""
        with self._lock:
            for name, a, b in (("queue", t_start, t_input), ("compute_input", t_input, t_infer),
                               ("compute_infer", t_infer, t_output), ("compute_output", t_output, t_end),
                               ("success", t_start, t_end)):
                self.totals[name][0] += 1
                self.totals[name][1] += max(0, b - a)
            bs = self.batches[batch]
            for name, a, b in (("compute_input", t_input, t_infer), ("compute_infer", t_infer, t_output),
                               ("compute_output", t_output, t_end)):
                bs[name][0] += 1
                bs[name][1] += max(0, b - a)
            self.inference_count += batch
            self.execution_count += 1
            self.last_inference_ms = int(time.time() * 1000)
        if self.on_run is not None:
            self.on_run(batch, max(0, t_output - t_infer) / 1e9)

    def fail(self, t_start: int, t_end: int) -> None:
        with self._lock:
            self.totals["fail"][0] += 1
            self.totals["fail"][1] += max(0, t_end - t_start)

    def snapshot(self) -> dict:
        with self._lock:
            return {"totals": {k: tuple(v) for k, v in self.totals.items()},
                    "batches": {b: {k: tuple(v) for k, v in d.items()} for b, d in self.batches.items()},
                    "inference_count": self.inference_count, "execution_count": self.execution_count,
                    "last_inference": self.last_inference_ms}


class Timer:
    """perf_counter_ns() marks of one request, recorded into a ModelStats at the end."""

    __slots__ = ("stats", "start", "input", "infer", "output", "batch")

    def __init__(self, stats: ModelStats | None):
        self.stats = stats
        self.start = self.input = self.infer = self.output = time.perf_counter_ns()
        self.batch = 1

    def mark(self, phase: str) -> None:
        setattr(self, phase, time.perf_counter_ns())

    def done(self, ok: bool) -> None:
        if self.stats is None:
            return
        end = time.perf_counter_ns()
        if ok:
            self.stats.success(self.batch, self.start, self.input, self.infer, self.output, end)
        else:
            self.stats.fail(self.start, end)
