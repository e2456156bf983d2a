"""What every stage's config does with a flat mapping of overrides: unknown keys fail by name."""
from __future__ import annotations

import dataclasses
from typing import Any, Mapping

from .errors import ConfigError


def check_overrides(params: Mapping[str, Any], cls, what: str) -> dict[str, Any]:
    """``params`` as a dict after checking it is a mapping of ``cls``'s field names;
    ``what`` names the config in errors (``"training parameter"``, ``"export parameter"``)."""
    if not isinstance(params, Mapping):
        raise ConfigError(f"{what}s: expected a mapping, got {type(params).__name__}")
    known = {f.name for f in dataclasses.fields(cls)}
    for key in params:
        if key not in known:
            raise ConfigError(key, f"unknown {what} (known: {', '.join(sorted(known))})")
    return dict(params)
