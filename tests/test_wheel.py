"""The wheel: built from the checkout, installed into a fresh virtual environment in a folder with no
checkout, ``fgcloud segment`` finds its shipped weights (package data) and runs."""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

from tests.conftest import REPO, SAMPLE


def run(*args, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([str(a) for a in args], capture_output=True, text=True, timeout=900, **kw)


def test_wheel_installs_and_segments_without_the_checkout(tmp_path):
    # setuptools leaves build/lib/fgcloud in the checkout: a stale copy of the package that later runs picked up
    # (a Dask test's workers hung on it); a build/ this test made goes again
    made_build = not (REPO / "build").exists()
    try:
        res = run(sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", tmp_path / "dist", REPO)
    finally:
        if made_build:
            import shutil

            shutil.rmtree(REPO / "build", ignore_errors=True)
    if res.returncode != 0 and "Could not" in res.stderr:
        pytest.skip(f"cannot build a wheel here (no build backend from the registry): {res.stderr.splitlines()[-1]}")
    assert res.returncode == 0, res.stderr
    wheel = next((tmp_path / "dist").glob("fgcloud-*.whl"))
    import zipfile

    names = zipfile.ZipFile(wheel).namelist()
    for name in ("fgnet-v0-ign-dtm", "fgnet-v0-ign", "fgnet-v0-multi", "fgnet-v0-multi-rf"):  # every shipped model
        assert f"fgcloud/weights/{name}.pt" in names and f"fgcloud/weights/{name}.onnx" in names
    assert not any(n.startswith("tests/") for n in names)
    venv = tmp_path / "venv"
    assert run(sys.executable, "-m", "venv", venv).returncode == 0
    pip = venv / "bin" / "pip"
    res = run(pip, "install", "--no-deps", "-q", wheel)
    assert res.returncode == 0, res.stderr
    # the dependencies come from this interpreter's site-packages (PYTHONPATH ignores .pth files, so the
    # checkout's editable install is not visible); the work folder has no checkout
    env = {**os.environ, "PYTHONPATH": sysconfig.get_paths()["purelib"], "HOME": str(tmp_path)}
    work = tmp_path / "elsewhere"
    work.mkdir()
    probe = run(venv / "bin" / "python", "-c", "import fgcloud, sys; print(fgcloud.__file__)", cwd=work, env=env)
    assert probe.returncode == 0 and str(venv) in probe.stdout, probe.stdout + probe.stderr
    res = run(venv / "bin" / "fgcloud", "segment", "-q", SAMPLE, "-o", work / "labels.laz", cwd=work, env=env)
    assert res.returncode == 0, res.stderr
    assert (work / "labels.laz").stat().st_size > 100_000
    res = run(venv / "bin" / "fgcloud", "--version", cwd=work, env=env)
    assert res.returncode == 0 and "torch" in res.stdout and "laspy" in res.stdout
    assert not Path(work / "weights").exists()
