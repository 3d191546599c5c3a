"""The wheel holds every module, the models and the example scene, and `check` runs from it.

The README's first command is a non-editable install: what is not in the wheel is not there.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


# What the wheel is built from; a copy, because pip builds in the source tree (build/, egg-info).
SOURCES = ("pyproject.toml", "README.md", "transnet_infer", "models", "examples/synthetic_scene")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    src, out = tmp_path_factory.mktemp("src"), tmp_path_factory.mktemp("wheel")
    for name in SOURCES:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(ROOT / name, src / name)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out), str(src)],
                   check=True, capture_output=True, text=True)
    (found,) = out.glob("transnet_infer-*.whl")
    return found


def _files(folder: Path) -> set[str]:
    return {p.relative_to(folder).as_posix() for p in folder.rglob("*")
            if p.is_file() and "__pycache__" not in p.parts}


def test_the_wheel_holds_every_module_the_models_and_the_example(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    modules = {f"transnet_infer/{f}" for f in _files(ROOT / "transnet_infer") if f.endswith(".py")}
    assert modules - names == set()
    example = {f"transnet_infer/bundled_example/{f}" for f in _files(ROOT / "examples" / "synthetic_scene")}
    assert len(example) > 30 and example - names == set()
    models = {f"transnet_infer/bundled_models/{f}" for f in _files(ROOT / "models")
              if f.endswith((".onnx", ".json"))}
    assert models and models - names == set()


def test_check_passes_from_the_installed_wheel_outside_the_checkout(wheel, tmp_path):
    # Installed without dependencies into a folder of its own, ahead of the editable checkout on
    # sys.path; the dependencies come from this environment. Run from a folder without examples/.
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target), str(wheel)],
                   check=True, capture_output=True, text=True)
    env = {**os.environ, "PYTHONPATH": str(target)}
    run = subprocess.run([sys.executable, "-m", "transnet_infer.cli", "check"], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout + run.stderr
    assert f"checking on {target / 'transnet_infer' / 'bundled_example'}" in run.stdout
    assert "check passed" in run.stdout
