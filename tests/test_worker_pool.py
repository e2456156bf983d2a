"""The label worker pool under shutdown and death, driven without a gRPC server.

A call thread waits on its worker's pipe while another thread shuts the pool down: the call
must end UNAVAILABLE (the client may retry elsewhere), never with an exception from a pipe
another thread closed under it (gRPC UNKNOWN), and the pipe's descriptor must not be closed
while the call thread may still read it (a reused descriptor would be read by the wrong
worker's caller).
"""
from __future__ import annotations

import os
import signal
import threading
import time

import grpc
import pytest

from test_service_autolabel import make_frames

from roadtrace.service.worker import PipelineFailed, WorkerPool


class _Aborted(Exception):
    def __init__(self, code, details):
        super().__init__(f"{code}: {details}")
        self.code, self.details = code, details


class _Context:
    """The part of grpc.ServicerContext the pool uses: a call with no deadline, never cancelled."""

    def is_active(self):
        return True

    def time_remaining(self):
        return None

    def abort(self, code, details):
        raise _Aborted(code, details)


def _factory(tmp_path, hog="gil"):
    from autolabel_fakes import CountingFactory

    return CountingFactory(str(tmp_path / "loads.txt"), hog=hog)


def _call_in_thread(pool, frame):
    out: dict = {}

    def call():
        try:
            with pool.session(_Context(), cfg=None) as s:
                out["result"] = s.label(frame, "frames[0]")
        except BaseException as e:  # noqa: BLE001 - the test inspects whatever ended the call
            out["error"] = e

    t = threading.Thread(target=call, daemon=True)
    t.start()
    return t, out


@pytest.mark.parametrize("hog", ["gil", "sleep"])
def test_shutdown_during_a_frame_ends_the_call_unavailable(tmp_path, hog):
    for _ in range(2):  # the race is between two threads: try it more than once
        pool = WorkerPool(_factory(tmp_path, hog), n=1)
        pool.start(timeout=60)
        frame = make_frames(1)[0]
        object.__setattr__(frame, "name", "hog")
        worker = next(iter(pool._all))
        t, out = _call_in_thread(pool, frame)
        time.sleep(0.6)  # inside the hog
        pool.close()
        t.join(10)
        assert not t.is_alive()
        err = out.get("error")
        assert isinstance(err, _Aborted), f"the call ended with {err!r}, not a gRPC abort"
        assert err.code == grpc.StatusCode.UNAVAILABLE, err.details
        assert not worker.alive
        assert worker.conn.closed  # closed by the call's own thread once it let go of the pipe
        assert not pool._all and pool._idle.empty()


def test_shutdown_leaves_a_lent_workers_pipe_to_its_call(tmp_path):
    """close() from another thread ends the worker but leaves its pipe open until the call lets go."""
    pool = WorkerPool(_factory(tmp_path), n=1)
    pool.start(timeout=60)
    with pytest.raises(_Aborted) as e:
        with pool.session(_Context(), cfg=None) as s:
            closer = threading.Thread(target=pool.close)
            closer.start()
            closer.join(10)
            assert not s.worker.alive  # the process is ended at once ...
            assert not s.worker.conn.closed  # ... but the pipe is the call's until it lets go
            s.label(make_frames(1)[0], "frames[0]")
    assert e.value.code == grpc.StatusCode.UNAVAILABLE
    assert s.worker.conn.closed


def test_shutdown_closes_idle_workers_and_a_late_call_is_unavailable(tmp_path):
    pool = WorkerPool(_factory(tmp_path), n=2)
    pool.start(timeout=60)
    workers = list(pool._all)
    pool.close()
    assert all(not w.alive and w.conn.closed for w in workers)
    with pytest.raises(_Aborted) as e:
        with pool.session(_Context(), cfg=None):
            pass
    assert e.value.code == grpc.StatusCode.UNAVAILABLE


def test_a_worker_killed_at_start_reports_its_signal(tmp_path):
    from autolabel_fakes import CountingFactory

    pool = WorkerPool(CountingFactory(str(tmp_path / "loads.txt"), load_s=30), n=1)
    w = pool._spawn()
    deadline = time.monotonic() + 30
    while w.proc.pid is None and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.5)
    os.kill(w.proc.pid, signal.SIGKILL)
    with pytest.raises(PipelineFailed, match=r"exited at start \(exit code -9\)"):
        w.wait_ready(20)
    assert w.conn.closed and not w.alive
    pool.close()


def test_a_worker_killed_mid_frame_is_replaced(tmp_path):
    pool = WorkerPool(_factory(tmp_path, "sleep"), n=1)
    pool.start(timeout=60)
    frame = make_frames(1)[0]
    object.__setattr__(frame, "name", "hog")
    worker = next(iter(pool._all))
    t, out = _call_in_thread(pool, frame)
    time.sleep(0.6)
    os.kill(worker.proc.pid, signal.SIGKILL)
    t.join(10)
    err = out.get("error")
    assert isinstance(err, _Aborted) and err.code == grpc.StatusCode.UNAVAILABLE, repr(err)
    assert "exit code -9" in err.details
    assert worker.conn.closed
    # a fresh worker (loaded once more) serves the next call
    t, out = _call_in_thread(pool, make_frames(1)[0])
    t.join(60)
    assert "result" in out, repr(out.get("error"))
    assert len((tmp_path / "loads.txt").read_text().splitlines()) == 2
    pool.close()
