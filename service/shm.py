"""System shared memory for same-host clients, as Triton's shared-memory extension has it.

A client creates a POSIX shared-memory object (``shm_open(key)``, i.e. ``/dev/shm/<key>``;
``tritonclient.utils.shared_memory.create_shared_memory_region`` does so), registers it under
a name with an offset and size, then sends tensors / images by (region, offset, byte_size)
instead of inside the message, and asks for outputs to be written there.  One registry per
server, shared by roadtrace.v1 and KServe.  Inputs are read in place (``np.frombuffer`` on the
mapping: no copy); outputs are written straight into it.

Only callers on the server's own host may register (peer on loopback or a unix socket): a
remote caller could otherwise make the server read or overwrite another process's memory.
"""
from __future__ import annotations

import mmap
import os
import re
import threading
from dataclasses import dataclass


from .codec import InputError

SHM_DIR = "/dev/shm"
MAX_REGIONS = 256
_KEY = re.compile(r"^/?[A-Za-z0-9._-]{1,200}$")
_LOCAL_PEERS = ("ipv4:127.", "ipv6:[::1]", "ipv6:[::ffff:127.", "unix:")


class NotFound(InputError):
    status = "NOT_FOUND"


class AlreadyExists(InputError):
    status = "ALREADY_EXISTS"


class NotLocal(InputError):
    status = "PERMISSION_DENIED"


@dataclass
class Region:
    name: str
    key: str
    offset: int
    byte_size: int
    mapping: mmap.mmap
    view: memoryview  # [offset, offset + byte_size) of the object


def check_local(context) -> None:
    peer = context.peer() if context is not None else "unix:"
    if not peer.startswith(_LOCAL_PEERS):
        raise NotLocal("shared memory", f"only callers on the server's host may use it (peer {peer})")


class Registry:
    def __init__(self, max_regions: int = MAX_REGIONS):
        self._lock = threading.Lock()
        self._regions: dict[str, Region] = {}
        self.max_regions = max_regions

    def register(self, name: str, key: str, offset: int, byte_size: int) -> Region:
        if not name:
            raise InputError("name", "empty")
        if not _KEY.match(key or ""):
            raise InputError("key", f"{key!r} is not a shared-memory object name (letters, digits, . _ -)")
        if byte_size <= 0:
            raise InputError("byte_size", "must be > 0")
        with self._lock:
            if name in self._regions:
                raise AlreadyExists("name", f"a region named {name!r} is already registered")
            if len(self._regions) >= self.max_regions:
                raise InputError("name", f"{self.max_regions} regions already registered")
        path = os.path.join(SHM_DIR, key.lstrip("/"))
        try:
            fd = os.open(path, os.O_RDWR)
        except OSError as e:
            raise InputError("key", f"cannot open shared memory {key!r} ({e.strerror})") from None
        try:
            size = os.fstat(fd).st_size
            if offset + byte_size > size:
                raise InputError("byte_size", f"offset {offset} + byte_size {byte_size} exceeds the "
                                              f"{size} bytes of {key!r}")
            mapping = mmap.mmap(fd, offset + byte_size)
        finally:
            os.close(fd)
        region = Region(name, key, offset, byte_size, mapping, memoryview(mapping)[offset:offset + byte_size])
        with self._lock:
            if name in self._regions:
                raise AlreadyExists("name", f"a region named {name!r} is already registered")
            self._regions[name] = region
        return region

    def unregister(self, name: str = "") -> None:
        """Forget a region (every region for ""): a mapping in use by a call stays until it ends."""
        with self._lock:
            if name:
                if self._regions.pop(name, None) is None:
                    raise NotFound("name", f"no region named {name!r}")
            else:
                self._regions.clear()

    def status(self, name: str = "") -> list[Region]:
        with self._lock:
            if name:
                if name not in self._regions:
                    raise NotFound("name", f"no region named {name!r}")
                return [self._regions[name]]
            return list(self._regions.values())

    def view(self, name: str, offset: int, byte_size: int, field: str) -> memoryview:
        """``byte_size`` bytes at ``offset`` inside the region, checked."""
        with self._lock:
            region = self._regions.get(name)
        if region is None:
            raise NotFound(field, f"no shared-memory region named {name!r} (register it first)")
        if offset < 0 or byte_size < 0 or offset + byte_size > region.byte_size:
            raise InputError(field, f"offset {offset} + byte_size {byte_size} exceeds region {name!r} "
                                    f"of {region.byte_size} bytes")
        return region.view[offset:offset + byte_size]

    def close(self) -> None:
        self.unregister("")


def serve_register(registry: Registry, request, context) -> None:
    """A Register RPC (roadtrace.v1 or KServe: same fields): same-host callers only."""
    from .rpc import abort_input

    try:
        check_local(context)
        registry.register(request.name, request.key, int(request.offset), int(request.byte_size))
    except InputError as e:
        abort_input(context, e)


def serve_unregister(registry: Registry, request, context) -> None:
    from .rpc import abort_input

    try:
        check_local(context)
        registry.unregister(request.name)
    except InputError as e:
        abort_input(context, e)


def serve_status(registry: Registry, request, context) -> list[Region]:
    from .rpc import abort_input

    try:
        return registry.status(request.name)
    except InputError as e:
        abort_input(context, e)
