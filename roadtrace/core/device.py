"""Which torch device a setting names: ``auto``, ``cpu``, ``cuda`` or ``cuda:N``, resolved once.

One rule for the camera backbone (``features_device``), training and prediction (``device``).
``mps`` (and any other backend) is refused: roadtrace is tested on CPU and CUDA only, and a
setting that works for one stage must work for all.  No torch here: the caller passes the
number of CUDA devices it sees (``torch.cuda.device_count()`` when CUDA is available, else 0)
and builds ``torch.device(name)`` from the answer.
"""
from __future__ import annotations

import re

from .errors import ConfigError

DEVICE_CHOICES = "auto, cpu, cuda or cuda:N"
_DEVICE = re.compile(r"^(auto|cpu|cuda(:\d+)?)$")


def check_device(value, field: str = "device", error: type[ConfigError] = ConfigError) -> str:
    """The setting's syntax only (a config validator: no device is probed)."""
    if not isinstance(value, str) or not _DEVICE.match(value):
        raise error(field, f"expected {DEVICE_CHOICES}, got {value!r}")
    return value


def resolve_device(value, cuda_count: int, field: str = "device",
                   error: type[ConfigError] = ConfigError) -> str:
    """``auto`` -> ``"cuda"`` when a CUDA device exists, else ``"cpu"``; an explicit ``cuda``
    or ``cuda:N`` must exist.  Returns the name to hand to ``torch.device``."""
    name = check_device("auto" if value is None else value, field, error)
    if name == "auto":
        return "cuda" if cuda_count > 0 else "cpu"
    if name.startswith("cuda"):
        if cuda_count <= 0:
            raise error(field, f"{name!r} requested but CUDA is not available")
        index = int(name.partition(":")[2] or 0)
        if index >= cuda_count:
            raise error(field, f"{name!r} requested but only {cuda_count} CUDA device(s) exist")
    return name


def cuda_count(torch) -> int:
    """CUDA devices the given torch module sees (0 when CUDA is not available)."""
    return torch.cuda.device_count() if torch.cuda.is_available() else 0
