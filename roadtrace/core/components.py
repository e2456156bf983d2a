"""The cues the autolabeler fuses (paper Table 1): defined once, parsed by one parser.

``COMPONENTS`` is the canonical order (camera, height, gradient); ``LIDAR_COMPONENTS`` the
two lidar cues.  ``parse_components`` is the only parser: a comma list of those words
(``"camera,height,gradient"``, spaces around words allowed), or an iterable of words (each
item may itself be a comma list, so ``["camera,height"]`` and ``["camera", "height"]`` agree).
Used by ``roadtrace autolabel --components``, ``roadtrace serve autolabel --components``
(through ``ServiceConfig``), the runner, the pipeline and the ablation.
"""
from __future__ import annotations

from typing import Iterable

from .errors import ConfigError

CAMERA, HEIGHT, GRADIENT = "camera", "height", "gradient"
COMPONENTS: tuple[str, ...] = (CAMERA, HEIGHT, GRADIENT)
LIDAR_COMPONENTS: tuple[str, ...] = (HEIGHT, GRADIENT)


def parse_components(spec: str | Iterable[str], allowed: tuple[str, ...] = COMPONENTS,
                     field: str = "components") -> tuple[str, ...]:
    """``"gradient,camera"`` -> ``("camera", "gradient")``: the named cues in canonical order.

    Raises ``ConfigError`` (``.field`` = ``field``) for an empty list, a word not in
    ``allowed`` or a word named twice.
    """
    items = [spec] if isinstance(spec, str) else list(spec)
    words = []
    for item in items:
        if not isinstance(item, str):
            raise ConfigError(field, f"expected component names, got {item!r}")
        words.extend(w.strip() for w in item.split(","))
    words = [w for w in words if w]
    if not words:
        raise ConfigError(field, f"empty; expected a comma list of {','.join(allowed)}")
    bad = [w for w in words if w not in allowed]
    if bad:
        raise ConfigError(field, f"unknown component {bad[0]!r} (known: {','.join(allowed)})")
    dup = sorted({w for w in words if words.count(w) > 1})
    if dup:
        raise ConfigError(field, f"{dup[0]!r} named twice")
    return tuple(c for c in allowed if c in words)


def format_components(components: Iterable[str]) -> str:
    """The inverse of ``parse_components``: ``("camera", "height")`` -> ``"camera,height"``."""
    return ",".join(parse_components(tuple(components)))
