"""The deployment itself: the wheel a clean checkout builds, installed with ``[serve]`` into a
fresh venv, serving from outside the source tree out of a read-only install.

The module fixture builds the wheel from a copy of the files git tracks (so code generated in
the working tree cannot leak into it), installs it with ``[serve]`` into a fresh venv (pip
reaches the package registry, or the local wheel folders, as configured), and makes the
installed package read-only: ``chmod -R a-w``, and when the tests run as root (who writes
anyway) the server and the read-only probe run without CAP_DAC_OVERRIDE, so the modes hold.  The same venv is the
``[serve]``-only install in which the commands that need other extras must say so in one line.
Nothing is cached outside the fixture's temporary folder (pip runs with --no-cache-dir and
TMPDIR inside it).  Without the registry the fixture fails and says so; it never skips.
"""
from __future__ import annotations

import ctypes
import json
import os
import queue
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
import zipfile
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from test_service_support import H, REPO, W, direct, image, make_contract_model, png

import roadtrace
from roadtrace import cli, extras

VERSION = roadtrace.__version__
AS_ROOT = hasattr(os, "geteuid") and os.geteuid() == 0
# A root run drops these from the child's capability bounding set before exec, so file modes
# bind it: CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH, CAP_FOWNER (linux/capability.h); PR_CAPBSET_DROP.
DAC_CAPS, PR_CAPBSET_READ, PR_CAPBSET_DROP = (1, 2, 3), 23, 24
CAPS_NOT_DROPPED = 121  # the child's exit status when it could not drop them (no CAP_SETPCAP)
SEG, KSERVE = "roadtrace.v1.RoadSegmentation", "inference.GRPCInferenceService"
#: checkout folder -> where its modules land in the wheel (pyproject.toml's package-dir)
PACKAGE_DIRS = {"roadtrace": "roadtrace", "labeler": "roadtrace/labeler", "predictor": "roadtrace/predictor",
                "export": "roadtrace/export", "service": "roadtrace/service"}
GENERATED = [f"roadtrace/v1/{n}{s}" for n in ("segmentation", "autolabel") for s in ("_pb2.py", "_pb2_grpc.py", ".proto")] + [
    "roadtrace/kserve/kserve.binpb", "roadtrace/kserve/grpc_service.proto", "roadtrace/kserve/model_config.proto"]


def _tail(text: str, n: int = 2000) -> str:
    return text[-n:].strip()


def _run(cmd, timeout: float, what: str, **kw) -> subprocess.CompletedProcess:
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, **kw)
    except subprocess.TimeoutExpired:
        pytest.fail(f"{what}: no result after {timeout:g} s: {' '.join(map(str, cmd))}")
    if proc.returncode != 0:
        pytest.fail(f"{what} failed (exit {proc.returncode}): {' '.join(map(str, cmd))}\n"
                    f"{_tail(proc.stdout + proc.stderr)}", pytrace=False)
    return proc


def _tracked_files() -> list[str]:
    proc = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True, text=True)
    if proc.returncode != 0:
        pytest.fail(f"the deployment check builds from the files git tracks; `git ls-files` in {REPO} "
                    f"failed: {proc.stderr.strip()}", pytrace=False)
    return [f for f in proc.stdout.split("\0") if f and (REPO / f).is_file()]


def _snapshot(root: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(root.rglob("*"))}


def _set_writable(root: Path, writable: bool) -> None:
    w = stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH
    for p in [root, *root.rglob("*")]:
        mode = p.stat().st_mode
        os.chmod(p, (mode | stat.S_IWUSR) if writable else (mode & ~w))


@pytest.fixture(scope="module")
def deployed():
    # A folder of our own, removed at the end (pytest would keep the ~200 MB venv of its last runs).
    base = Path(tempfile.mkdtemp(prefix="roadtrace-deploy-"))
    site = None
    try:
        (base / "tmp").mkdir()
        clean = {k: v for k, v in os.environ.items()
                 if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP", "VIRTUAL_ENV", "PIP_REQUIRE_VIRTUALENV")}
        clean.update(TMPDIR=str(base / "tmp"), PIP_NO_CACHE_DIR="1", OMP_NUM_THREADS="1")
        times = {}

        src = base / "src"
        tracked = _tracked_files()
        for rel in tracked:
            (src / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / rel, src / rel)

        t0 = time.perf_counter()
        _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-cache-dir", "-q", "-w", str(base / "dist"),
              str(src)], 300, "building the wheel (build isolation needs setuptools, wheel and grpcio-tools "
              "from the package registry)", env=clean, cwd=base)
        times["wheel_s"] = time.perf_counter() - t0
        wheels = sorted((base / "dist").glob("roadtrace-*.whl"))
        assert len(wheels) == 1, wheels

        venv = base / "venv"
        t0 = time.perf_counter()
        # without pip (ensurepip is the slow part): this pip installs into it with --python,
        # and the venv holds roadtrace and its [serve] dependencies only
        _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], 120, "python -m venv", env=clean, cwd=base)
        times["venv_s"] = time.perf_counter() - t0
        py = venv / "bin" / "python"
        t0 = time.perf_counter()
        _run([*_pip(py), "install", "--no-cache-dir", "-q", f"{wheels[0]}[serve]"], 300,
             "installing the wheel with [serve] into a fresh venv (it needs the package registry, or "
             "the wheels in pip's find-links)", env=clean, cwd=base)
        times["install_s"] = time.perf_counter() - t0
        site = Path(_run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                         60, "venv python", env=clean, cwd=base).stdout.strip())

        venv_env = dict(clean, PATH=f"{venv / 'bin'}{os.pathsep}{clean.get('PATH', '')}", HOME=str(base))
        _set_writable(site / "roadtrace", False)
        work = base / "work"  # the servers' and commands' cwd: outside the source tree
        work.mkdir()
        print(f"\ndeploy timings: {json.dumps({k: round(v, 1) for k, v in times.items()})}")
        yield SimpleNamespace(base=base, src=src, tracked=tracked, wheel=wheels[0], venv=venv, py=py,
                              bin=venv / "bin", site=site, env=venv_env, work=work, times=times)
    finally:
        if site is not None and (site / "roadtrace").exists():
            _set_writable(site / "roadtrace", True)
        shutil.rmtree(base, ignore_errors=True)


def _pip(py: Path) -> list[str]:
    """This environment's pip, acting on the venv of ``py``."""
    return [sys.executable, "-m", "pip", "--python", str(py)]


def _drop_dac_caps() -> None:  # runs in the child, before exec
    for cap in DAC_CAPS:
        if _prctl(PR_CAPBSET_READ, cap, 0, 0, 0) == 1 and _prctl(PR_CAPBSET_DROP, cap, 0, 0, 0) != 0:
            os._exit(CAPS_NOT_DROPPED)


_prctl = ctypes.CDLL(None, use_errno=True).prctl if AS_ROOT else None


def _unprivileged() -> dict:
    """Popen arguments under which file modes bind the child (root loses its DAC override)."""
    return dict(preexec_fn=_drop_dac_caps) if AS_ROOT else {}


def _venv_run(d, *args, cwd=None, timeout: float = 60, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([str(a) for a in args], cwd=cwd or d.work, env=d.env, capture_output=True,
                          text=True, timeout=timeout, **kw)


# ---------------------------------------------------------------------------- the wheel
@pytest.mark.slow
def test_wheel_carries_the_generated_code_and_only_roadtrace(deployed):
    with zipfile.ZipFile(deployed.wheel) as z:
        names = set(z.namelist())
        entry_points = z.read(f"roadtrace-{VERSION}.dist-info/entry_points.txt").decode()
    assert {n.split("/")[0] for n in names} == {"roadtrace", f"roadtrace-{VERSION}.dist-info"}
    assert [g for g in GENERATED if g not in names] == []
    # every module the checkout tracks is in the wheel (a sub-package left out of pyproject's
    # `packages` would be missing), and nothing the checkout does not track came along
    expected = {f"{PACKAGE_DIRS[rel.split('/')[0]]}/{rel.split('/', 1)[1]}" for rel in deployed.tracked
                if rel.endswith(".py") and "/" in rel and rel.split("/")[0] in PACKAGE_DIRS}
    shipped_py = {n for n in names if n.endswith(".py")}
    assert sorted(expected - shipped_py) == []
    assert sorted(shipped_py - expected - set(GENERATED)) == []
    assert "roadtrace = roadtrace.cli:main" in entry_points
    assert "export-onnx = roadtrace.cli:export_onnx_main" in entry_points


@pytest.mark.slow
def test_serve_install_has_no_torch_onnx_or_grpc_tools(deployed):
    code = ("import importlib.util as u, json, roadtrace\n"
            "mods = ['torch', 'torchvision', 'onnx', 'grpc_tools', 'scipy', 'onnxruntime', 'grpc', 'google.protobuf']\n"
            "print(json.dumps({'file': roadtrace.__file__, 'found': {m: u.find_spec(m) is not None for m in mods}}))")
    out = json.loads(_venv_run(deployed, deployed.py, "-c", code).stdout)
    assert Path(out["file"]).is_relative_to(deployed.site), out["file"]  # not the source tree
    assert out["found"] == {"torch": False, "torchvision": False, "onnx": False, "grpc_tools": False,
                            "scipy": False, "onnxruntime": True, "grpc": True, "google.protobuf": True}


@pytest.mark.slow
def test_pip_show_lists_only_roadtrace_files(deployed):
    proc = _venv_run(deployed, *_pip(deployed.py), "show", "-f", "roadtrace")
    assert proc.returncode == 0, proc.stderr
    files = proc.stdout.split("Files:", 1)[1].split()
    assert f"roadtrace-{VERSION}.dist-info/RECORD" in files and "roadtrace/v1/segmentation_pb2.py" in files
    others = [f for f in files if not f.startswith(("roadtrace/", f"roadtrace-{VERSION}.dist-info/"))]
    assert sorted(others) == ["../../../bin/export-onnx", "../../../bin/roadtrace"]


@pytest.mark.slow
def test_install_is_read_only_for_the_server(deployed):
    """The read-only case is real: the user the server runs as cannot write into the package."""
    code = f"open({str(deployed.site / 'roadtrace' / 'probe.txt')!r}, 'w')"
    proc = _venv_run(deployed, deployed.py, "-c", code, **_unprivileged())
    assert proc.returncode != CAPS_NOT_DROPPED, "root without CAP_SETPCAP: run the tests as a normal user"
    assert proc.returncode != 0 and "PermissionError" in proc.stderr, proc.stderr
    assert not (deployed.site / "roadtrace" / "probe.txt").exists()


# ---------------------------------------------------------------------------- serving
class _Lines:
    """The lines a child writes to stdout and stderr, read in threads (neither pipe fills up)."""

    def __init__(self, proc: subprocess.Popen):
        self.out: queue.Queue = queue.Queue()
        self.err: list[str] = []
        threading.Thread(target=self._read, args=(proc.stdout,), daemon=True).start()
        self._t = threading.Thread(target=lambda: self.err.extend(proc.stderr), daemon=True)
        self._t.start()

    def _read(self, stream) -> None:
        for line in stream:
            self.out.put(line)
        self.out.put("")  # EOF: the child is gone

    def first_line(self, timeout: float) -> str:
        try:
            return self.out.get(timeout=timeout)
        except queue.Empty:
            return ""

    def stderr(self) -> str:
        self._t.join(timeout=5)
        return "".join(self.err)


def _expected(model: Path, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The dev env's onnxruntime answer: probability, mask, and where a pixel is too close to
    the threshold for two onnxruntime builds to be sure to agree."""
    prob, mask = direct(model, rgb)
    return prob, mask, np.abs(prob - 0.5) < 1e-5


@pytest.mark.slow
def test_serves_from_outside_the_tree_out_of_a_read_only_install(deployed):
    import grpc
    import tritonclient.grpc as tc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    d = deployed
    run_dir = d.work / "serve"
    (run_dir / "in").mkdir(parents=True)
    make_contract_model(run_dir / "m.onnx")
    rgb = image(7)
    (run_dir / "in" / "frame.png").write_bytes(png(rgb))
    prob, mask, near = _expected(run_dir / "m.onnx", rgb)
    before = _snapshot(d.site)

    server = subprocess.Popen([str(d.bin / "roadtrace"), "serve", "segment", "--model", "m.onnx", "--port", "0",
                               "--threads", "1", "--grace", "5"],
                              cwd=run_dir, env=d.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              **_unprivileged())
    lines = _Lines(server)
    try:
        line = lines.first_line(timeout=60)
        assert "listening on 127.0.0.1:" in line, f"{line!r}\n{lines.stderr() if not line else ''}"
        target = line.split("listening on ")[1].split()[0]

        with grpc.insecure_channel(target) as ch:
            stub = health_pb2_grpc.HealthStub(ch)
            for name in ("", SEG, KSERVE):
                status = stub.Check(health_pb2.HealthCheckRequest(service=name), timeout=10).status
                assert status == health_pb2.HealthCheckResponse.SERVING, name

        # the venv's own client, from the same outside folder
        client = _venv_run(d, d.bin / "roadtrace", "client", "segment", "in/frame.png", "--target", target,
                           "--out", "masks", "--timeout", "30", cwd=run_dir)
        assert client.returncode == 0, client.stderr
        assert "1 masks written" in client.stdout
        got = cv2.imread(str(run_dir / "masks" / "frame.png"), cv2.IMREAD_UNCHANGED)
        assert got.shape == (H, W) and set(np.unique(got)) <= {0, 255}
        assert not ((got == 255) != mask)[~near].any()
        assert 0.05 < mask.mean() < 0.95  # both classes: the comparison means something

        # a Triton client, unchanged, on the same port
        triton = tc.InferenceServerClient(target)
        try:
            assert triton.is_server_live() and triton.is_model_ready("road_segmentation")
            inp = tc.InferInput("image", [1, H, W, 3], "UINT8")
            inp.set_data_from_numpy(rgb[None])
            res = triton.infer("road_segmentation", [inp], client_timeout=30)
            np.testing.assert_allclose(res.as_numpy("probability")[0], prob, atol=1e-5)
            assert not ((res.as_numpy("mask")[0] != 0) != mask)[~near].any()
        finally:
            triton.close()

        server.send_signal(signal.SIGTERM)
        assert server.wait(timeout=30) == 0
        err = lines.stderr()
        assert "stopped" in err and "Traceback" not in err, err
    finally:
        if server.poll() is None:
            server.kill()
            server.wait()
    assert _snapshot(d.site) == before  # serving wrote nothing into the install


# ---------------------------------------------------------------------------- CLI manners
@pytest.mark.slow
def test_version(deployed):
    proc = _venv_run(deployed, deployed.bin / "roadtrace", "--version")
    assert (proc.returncode, proc.stdout.strip()) == (0, f"roadtrace {VERSION}")
    meta = _venv_run(deployed, deployed.py, "-c", "import importlib.metadata as m; print(m.version('roadtrace'))")
    assert meta.stdout.strip() == VERSION


NEEDS = [  # command line in a [serve]-only install -> the extras it must name
    (["train", "--data", "d", "--out", "run"], ["label"]),
    (["ablation", "seq", "--out", "abl"], ["label"]),
    (["synth", "seq"], ["label"]),
    (["predict", "seq", "--model", "best.pt", "--out", "pred"], ["label"]),
    (["export-onnx", "best.pt", "--out", "m.onnx"], ["label", "export"]),
    (["demo", "--out", "demo"], ["label", "export"]),
]


def _one_line_needs(proc: subprocess.CompletedProcess, name: str, extras_: list[str]) -> None:
    assert proc.returncode == 1, (proc.returncode, proc.stdout, proc.stderr)
    assert proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    words = f"the '{extras_[0]}' extra" if len(extras_) == 1 else "the 'label' and 'export' extras"
    assert lines[0].startswith(f"roadtrace {name} needs {words} (no module named '"), lines[0]
    assert lines[0].endswith(f": pip install 'roadtrace[{','.join(extras_)}]'"), lines[0]


@pytest.mark.slow
@pytest.mark.parametrize("argv,needs", NEEDS, ids=[a[0] for a, _ in NEEDS])
def test_commands_name_their_extra_in_one_line(deployed, argv, needs):
    cwd = deployed.work / f"cli-{argv[0]}"
    cwd.mkdir()
    for tail in (argv[1:], ["--help"]):
        _one_line_needs(_venv_run(deployed, deployed.bin / "roadtrace", argv[0], *tail, cwd=cwd), argv[0], needs)
    if argv[0] == "export-onnx":  # the console script of its own
        for tail in (argv[1:], ["--help"]):
            _one_line_needs(_venv_run(deployed, deployed.bin / "export-onnx", *tail, cwd=cwd), "export-onnx", needs)
    assert list(cwd.iterdir()) == []  # nothing was started, nothing written


@pytest.mark.slow
def test_commands_that_need_no_other_extra_still_work(deployed):
    for argv in (["info", "--help"], ["evaluate", "--help"], ["serve", "segment", "--help"],
                 ["client", "segment", "--help"], ["serve", "autolabel", "--help"]):
        proc = _venv_run(deployed, deployed.bin / "roadtrace", *argv)
        assert proc.returncode == 0 and proc.stdout.startswith("usage: roadtrace"), (argv, proc.stderr)


@pytest.mark.slow
def test_serve_autolabel_refuses_to_start_without_the_label_extra(deployed):
    proc = _venv_run(deployed, deployed.bin / "roadtrace", "serve", "autolabel", "--port", "0", timeout=30)
    _one_line_needs(proc, "serve autolabel", ["label"])
    assert "listening" not in proc.stdout
    # the server itself refuses too (not only the CLI): no SERVING that fails every call
    code = ("from roadtrace.service.config import ServiceConfig, ConfigError\n"
            "from roadtrace.service.server import serve_autolabel\n"
            "try:\n"
            "    serve_autolabel(ServiceConfig(port=0, components=('height', 'gradient'), crf=False))\n"
            "except ConfigError as e:\n"
            "    print(e)\n")
    out = _venv_run(deployed, deployed.py, "-c", code).stdout
    assert out.startswith("components: the labeler pipeline cannot be imported") and "'label' extra" in out, out


@pytest.mark.slow
def test_client_out_directory_not_writable_is_one_line(deployed):
    out = deployed.work / "readonly-out"
    out.mkdir()
    (deployed.work / "img.png").write_bytes(png(image(1)))
    os.chmod(out, 0o555)
    try:
        proc = _venv_run(deployed, deployed.bin / "roadtrace", "client", "segment", "img.png", "--target",
                         "127.0.0.1:9", "--out", out, **_unprivileged())
    finally:
        os.chmod(out, 0o755)
    assert proc.returncode == 2 and proc.stderr.strip() == f"error: --out {out}: directory is not writable", proc.stderr
    assert list(out.iterdir()) == []


# ---------------------------------------------------------------------------- in the dev env (fast)
@pytest.mark.parametrize("case", ["file", "below-a-file"])
def test_client_out_is_checked_before_anything_is_sent(tmp_path, capsys, case):
    img = tmp_path / "a.png"
    img.write_bytes(png(image(0)))
    blocker = tmp_path / "taken"
    blocker.write_text("keep me")
    out = blocker if case == "file" else blocker / "masks"
    # port 9 (discard) has no server: the error must come before any connection is tried
    assert cli.main(["client", "segment", str(img), "--target", "127.0.0.1:9", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    why = "exists and is not a directory" if case == "file" else "cannot create the directory (Not a directory)"
    assert err == f"error: --out {out}: {why}"
    assert blocker.read_text() == "keep me"


def test_version_in_process(capsys):
    with pytest.raises(SystemExit) as ei:
        cli.main(["--version"])
    assert ei.value.code == 0 and capsys.readouterr().out.strip() == f"roadtrace {VERSION}"
    import importlib.metadata

    assert importlib.metadata.version("roadtrace") == VERSION


def test_missing_extra_is_found_before_the_command_is_imported(monkeypatch, capsys):
    monkeypatch.setattr(extras, "_installed", lambda m: m not in ("torch", "onnx"))
    monkeypatch.delitem(sys.modules, "roadtrace.export.cli", raising=False)
    assert cli.export_onnx_main(["--help"]) == 1
    assert capsys.readouterr().err.strip() == ("roadtrace export-onnx needs the 'label' and 'export' extras "
                                               "(no module named 'torch'): pip install 'roadtrace[label,export]'")
    assert "roadtrace.export.cli" not in sys.modules
    assert cli.main(["serve", "autolabel", "--port", "0"]) == 1
    assert "roadtrace serve autolabel needs the 'label' extra" in capsys.readouterr().err


def test_a_late_module_not_found_names_its_extra_and_others_propagate(capsys):
    def late(name):
        raise ModuleNotFoundError("No module named 'scipy'", name="scipy")

    assert cli._guarded("info", late) == 1
    assert capsys.readouterr().err.strip() == ("roadtrace info needs the 'label' extra (no module named "
                                               "'scipy'): pip install 'roadtrace[label]'")

    def broken(name):
        raise ModuleNotFoundError("No module named 'roadtrace.nosuch'", name="roadtrace.nosuch")

    with pytest.raises(ModuleNotFoundError):
        cli._guarded("info", broken)


def test_extra_modules_match_pyproject():
    """roadtrace.extras names an import of every distribution of every extra, and nothing else."""
    import importlib.metadata
    import re

    extras_ = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert set(extras.EXTRA_MODULES) == set(extras_) - {"dev", "all"}
    provides: dict[str, set[str]] = {}
    for module, dists in importlib.metadata.packages_distributions().items():
        for dist in dists:
            provides.setdefault(re.sub(r"[-_.]+", "-", dist).lower(), set()).add(module)
    for extra, modules in extras.EXTRA_MODULES.items():
        tops = {m.split(".")[0] for m in modules}
        dists = [re.sub(r"[-_.]+", "-", re.match(r"[A-Za-z0-9_.-]+", r).group()).lower() for r in extras_[extra]]
        for dist in dists:
            assert provides.get(dist, set()) & tops, f"[{extra}] {dist}: none of its modules is in EXTRA_MODULES"
        owned = set().union(*(provides.get(dist, set()) for dist in dists))
        assert tops <= owned, f"[{extra}] lists modules no distribution of it provides: {sorted(tops - owned)}"
    for command in extras.COMMAND_EXTRAS:
        assert command.split()[0] in cli.COMMANDS
