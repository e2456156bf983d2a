"""Shared fixtures: small synthetic winter sequences, made once per test session."""
from __future__ import annotations

import os

import pytest

os.environ.setdefault("OMP_NUM_THREADS", "2")


def synthesize(out, scene: str, frames: int, seed: int, width: int = 408, height: int = 136):
    from roadtrace.datasets.synthetic.scene import Synthesizer

    Synthesizer(scene, frames=frames, seed=seed, width=width, height=height).write(str(out))
    return out


@pytest.fixture(scope="session")
def small_suburb(tmp_path_factory):
    """A 5-frame suburb sequence at 408x136 (a third of the camera's size), with ground truth."""
    return synthesize(tmp_path_factory.mktemp("seq") / "suburb", "suburb", 5, seed=7)


@pytest.fixture(scope="session")
def small_countryside(tmp_path_factory):
    return synthesize(tmp_path_factory.mktemp("seq") / "countryside", "countryside", 4, seed=11)
