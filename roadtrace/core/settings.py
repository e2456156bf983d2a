"""What every stage's config does with a flat mapping of overrides: unknown keys fail by name."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path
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


def read_mapping_file(path: str | Path, what: str) -> dict[str, Any]:
    """A flat settings file as a dict: JSON by its ``.json`` suffix, else YAML; empty -> {}.

    ``what`` starts every error (``"params file x.yaml"``, ``"config"``), so a user learns
    which file was unreadable, not valid, or not a mapping."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ConfigError(f"{what}: cannot read {path} ({e.strerror})") from None
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            import yaml

            data = yaml.safe_load(text)
    except Exception as e:  # yaml.YAMLError / json.JSONDecodeError
        kind = path.suffix.lstrip(".").upper() if path.suffix.lower() == ".json" else "YAML"
        raise ConfigError(f"{what}: {path} is not valid {kind}: {e}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{what}: {path}: expected a mapping of settings, got {type(data).__name__}")
    return data
