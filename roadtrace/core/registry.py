"""One registry style for named builders (timm-like), used by the camera backbones
(``labeler.camera.registry``) and the predictor's architectures (``predictor.models``).

    BACKBONES = Registry("backbone", BackboneError)

    @BACKBONES.register("efficientnet-lite0")
    class EfficientNetLite0(Backbone): ...

    BACKBONES.names()                            # list_backbones()
    BACKBONES.create("efficientnet-lite0", ...)  # create_backbone(...)

``register(name, **info)`` stores the decorated builder (a class or a function) under
``name``, with ``info`` kept beside it (``entry(name).info``); registering another builder
under a taken name is an error, registering the same one again is a no-op (module reloads).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

from .errors import ConfigError


@dataclass(frozen=True)
class Entry:
    name: str
    builder: Callable[..., Any]
    info: dict = field(default_factory=dict)


class Registry:
    def __init__(self, kind: str, error: type[Exception] = ConfigError):
        self.kind = kind
        self.error = error
        self.entries: dict[str, Entry] = {}

    def register(self, name: str, **info):
        """Decorator: ``create(name, ...)`` calls the decorated builder."""
        if not isinstance(name, str) or not name:
            raise self.error(f"register {self.kind}: name must be a non-empty string, got {name!r}")

        def deco(builder):
            old = self.entries.get(name)
            if old is not None and old.builder is not builder:
                raise self.error(f"register {self.kind}: {name!r} is already registered to {old.builder!r}")
            self.entries[name] = Entry(name, builder, dict(info))
            return builder

        return deco

    def names(self) -> list[str]:
        return sorted(self.entries)

    def __contains__(self, name) -> bool:
        return name in self.entries

    def entry(self, name: str) -> Entry:
        try:
            return self.entries[name]
        except (KeyError, TypeError):
            raise self.error(f"{self.kind}: unknown {self.kind} {name!r} "
                             f"(known: {', '.join(self.names())})") from None

    def create(self, name: str, *args, **kw):
        return self.entry(name).builder(*args, **kw)
