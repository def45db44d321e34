"""The namespaced layout imports from an editable install and from a built wheel.

``kernels/`` and ``server/`` are top-level folders of the repository but install as
``puzzles_warp.kernels`` and ``puzzles_warp.server`` (setuptools package-dir mapping); a plain
``kernels`` or ``server`` top-level package would collide with other projects.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PROBE = (
    "import importlib.util, puzzles_warp, puzzles_warp.kernels as k, puzzles_warp.server as s, puzzles_warp.server.routes;"
    "from puzzles_warp import Augmentor, ClipParams, Frame, Clip;"
    "assert importlib.util.find_spec('kernels') is None or 'puzzles_warp' not in str(importlib.util.find_spec('kernels').origin);"
    "print(k.__file__); print(s.__file__)"
)


def test_editable_install_imports_outside_the_checkout(tmp_path):
    out = subprocess.run([sys.executable, "-c", PROBE], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    kernels_file, server_file = out.stdout.split()[-2:]
    # The editable install maps the namespaced packages onto the checkout's top-level folders.
    assert Path(kernels_file).parent == REPO / "kernels"
    assert Path(server_file).parent == REPO / "server"


def test_built_wheel_imports_the_namespaced_packages(tmp_path):
    # Build from a copy of the sources: setuptools writes build/ and *.egg-info next to them.
    src = tmp_path / "src"
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(
        ".git", ".venv*", "build", "dist", "*.egg-info", "out", ".w1", ".w2", ".w3", ".whl", "__pycache__", ".pytest_cache"))
    wheels = tmp_path / "wheels"
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(wheels), str(src)],
        capture_output=True, text=True, timeout=600,
    )
    if build.returncode != 0 and "Could not find a version that satisfies" in build.stderr:
        pytest.skip("no package index reachable for the isolated build (setuptools)")
    assert build.returncode == 0, build.stderr
    [wheel] = list(wheels.glob("puzzles_warp-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    assert "puzzles_warp/kernels/splat.py" in names and "puzzles_warp/server/app.py" in names
    assert not any(n.startswith(("kernels/", "server/", "tests/")) for n in names)
    target = tmp_path / "site"
    inst = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(wheel)],
        capture_output=True, text=True, timeout=300,
    )
    assert inst.returncode == 0, inst.stderr
    # Run from a folder with nothing importable, the wheel's folder first on the path, and the
    # editable install's finder disabled (-S skips site-packages; dependencies come from PYTHONPATH).
    site_packages = [p for p in sys.path if p.endswith("site-packages")]
    env = {"PYTHONPATH": ":".join([str(target)] + site_packages), "PATH": "/usr/bin:/bin"}
    out = subprocess.run([sys.executable, "-S", "-c", PROBE], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    kernels_file, server_file = out.stdout.split()[-2:]
    assert Path(kernels_file).is_relative_to(target) and Path(server_file).is_relative_to(target)
