"""The layering (docs/architecture.md, pyproject's [tool.importlinter] contracts), checked.

import-linter (grimp) finds a package's modules by walking its folder, but the stage folders
install as roadtrace.<stage> through setuptools' package-dir, so the check runs on a copy of
the tree in the installed layout (``materialize``).  The second test injects one violation of
each contract into such a copy and requires import-linter to report every one broken: the
check can fail.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

pytest.importorskip("importlinter")

ROOT = Path(__file__).resolve().parents[1]
CONFIG = tomllib.loads((ROOT / "pyproject.toml").read_text())
CONTRACTS = [c["name"] for c in CONFIG["tool"]["importlinter"]["contracts"]]


def _folder(pkg: str) -> Path:
    dirs = CONFIG["tool"]["setuptools"]["package-dir"]
    parts = pkg.split(".")
    for i in range(len(parts), 0, -1):
        head = ".".join(parts[:i])
        if head in dirs:
            return ROOT / dirs[head] / Path(*parts[i:])
    return ROOT / Path(*parts)


def materialize(dest: Path) -> Path:
    """Copy the sources into the layout they install in: dest/roadtrace/labeler/... ."""
    for pkg in CONFIG["tool"]["setuptools"]["packages"]:
        out = dest / Path(*pkg.split("."))
        out.mkdir(parents=True, exist_ok=True)
        for f in _folder(pkg).glob("*.py"):
            shutil.copy2(f, out / f.name)
    shutil.copy2(ROOT / "pyproject.toml", dest / "pyproject.toml")
    return dest


def lint_imports(tree: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(tree))
    code = "import sys; from importlinter.cli import lint_imports_command; sys.exit(lint_imports_command())"
    return subprocess.run([sys.executable, "-c", code, "--no-cache"], cwd=tree, env=env,
                          capture_output=True, text=True, timeout=300)


def _status(output: str) -> dict[str, str]:
    out = {}
    for name in CONTRACTS:
        line = next((l for l in output.splitlines() if l.startswith(name + " ")), "")
        out[name] = "KEPT" if " KEPT" in line else ("BROKEN" if " BROKEN" in line else "?")
    return out


def test_every_package_is_in_the_checked_layout():
    """A sub-package missing from [tool.setuptools] packages would be neither installed nor
    checked: every folder with an __init__.py under a stage folder must be listed."""
    listed = set(CONFIG["tool"]["setuptools"]["packages"])
    for pkg, folder in CONFIG["tool"]["setuptools"]["package-dir"].items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder)
            name = ".".join([pkg, *rel.parts]) if rel.parts else pkg
            if "__pycache__" not in rel.parts:
                assert name in listed, f"{name} ({init.parent}) is not in [tool.setuptools] packages"


def test_layering_contracts_are_kept(tmp_path):
    res = lint_imports(materialize(tmp_path / "tree"))
    assert len(CONTRACTS) >= 5
    assert _status(res.stdout) == {n: "KEPT" for n in CONTRACTS}, res.stdout + res.stderr
    assert res.returncode == 0


def _inject(path: Path, line: str) -> None:
    text = path.read_text()
    head, sep, rest = text.partition("from __future__ import annotations\n")
    path.write_text(head + sep + line + "\n" + rest if sep else line + "\n" + text)


def test_the_check_fails_on_each_kind_of_violation(tmp_path):
    tree = materialize(tmp_path / "tree")
    rt = tree / "roadtrace"
    _inject(rt / "core" / "metrics.py", "import torch")  # core: nothing heavy
    _inject(rt / "service" / "segment.py", "from roadtrace.labeler import trajectory")  # serving path
    _inject(rt / "labeler" / "fusion.py", "from roadtrace.predictor import imageops")  # upward import
    _inject(rt / "datasets" / "synthetic" / "props.py", "from . import world")  # a cycle again
    res = lint_imports(tree)
    assert res.returncode != 0
    status = _status(res.stdout)
    assert set(status.values()) == {"BROKEN"}, res.stdout + res.stderr
    for bad in ("roadtrace.core.metrics -> torch", "roadtrace.service.segment -> roadtrace.labeler.trajectory",
                "roadtrace.labeler.fusion -> roadtrace.predictor.imageops"):
        assert bad in res.stdout, bad
    assert "No cycles are allowed in roadtrace.datasets.synthetic" in res.stdout
