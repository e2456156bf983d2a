"""Small helpers every servicer shares: deadlines, turning input errors into statuses, counters."""
from __future__ import annotations

import contextlib
import threading

import grpc

from .codec import InputError


class Stats:
    """Thread-safe counters a servicer keeps (tests and logs read them)."""

    def __init__(self, *names: str):
        self._lock = threading.Lock()
        self._v = {n: 0 for n in names}

    def add(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._v[name] = self._v.get(name, 0) + n

    def __getitem__(self, name: str) -> int:
        with self._lock:
            return self._v.get(name, 0)

    @contextlib.contextmanager
    def active(self, name: str):
        self.add(name)
        try:
            yield
        finally:
            self.add(name, -1)

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._v)


def time_left(context) -> float | None:
    """Seconds to the call's deadline; None when it has none."""
    t = context.time_remaining()
    return None if t is None or t > 1e9 else t


def check_deadline(context, what: str) -> None:
    """Abort with DEADLINE_EXCEEDED (or CANCELLED) rather than start work nobody will read."""
    if not context.is_active():
        context.abort(grpc.StatusCode.CANCELLED, f"call ended before {what}")
    t = time_left(context)
    if t is not None and t <= 0:
        context.abort(grpc.StatusCode.DEADLINE_EXCEEDED, f"deadline exceeded before {what}")


def status_code(err: InputError) -> grpc.StatusCode:
    """The gRPC status of an input error (``err.status`` names it)."""
    return grpc.StatusCode[err.status]


def abort_input(context, err: InputError, prefix: str = "") -> None:
    context.abort(status_code(err), f"{prefix}{err}")


def enum_value(value: int, allowed: tuple[int, ...], field: str) -> int:
    if value not in allowed:
        raise InputError(field, f"unknown value {value}")
    return value
