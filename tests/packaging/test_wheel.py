"""Packaging: `posepipe --version`; a wheel that installs into a fresh venv and runs the demo
from outside the checkout (manifests, package data and the paper's numbers inside it)."""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest
from click.testing import CliRunner

import posepipe
from posepipe.cli.app import main

from helpers.paths import ROOT


def test_version_option_prints_the_package_version():
    result = CliRunner().invoke(main, ["--version"])
    assert result.exit_code == 0
    assert result.output.strip() == f"posepipe, version {posepipe.__version__}"


def _build_wheel(out: Path) -> Path:
    """`python -m build` where installed, else `pip wheel`; both offline, with this environment's
    setuptools. Built from a copy of the source tree in a temporary folder, so the build writes
    nothing into the checkout (setuptools leaves a `build/` folder there, which a later
    `import build` from the checkout would take for the `build` package)."""
    import importlib.util
    import shutil

    source = out.parent / "source"
    shutil.copytree(ROOT, source, ignore=shutil.ignore_patterns(
        ".git", ".venv*", "build", "dist", "*.egg-info", "__pycache__", ".pytest_cache", ".hypothesis",
        "posepipe-work", "bench-accuracy-work", ".gl", ".whl"))
    spec = importlib.util.find_spec("build")
    if spec is not None and spec.origin is not None:  # the real package, not a namespace folder
        cmd = [sys.executable, "-m", "build", "--wheel", "--no-isolation", "--outdir", str(out), str(source)]
    else:
        cmd = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q",
               "-w", str(out), str(source)]
    subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=600, cwd=out.parent)
    (wheel,) = out.glob("posepipe-*.whl")
    return wheel


@pytest.mark.slow
def test_wheel_installs_in_a_fresh_venv_and_runs_the_quick_demo(tmp_path):
    wheel = _build_wheel(tmp_path / "dist")
    assert wheel.name.startswith(f"posepipe-{posepipe.__version__}-")
    names = set(zipfile.ZipFile(wheel).namelist())
    for name in ("posepipe/manifests/demo.toml", "posepipe/manifests/models/mg+.toml",
                 "posepipe/data/paper_results.csv", "posepipe/data/published_results.csv",
                 "posepipe/data/pose_prior.json", "posepipe/stages/report.py",
                 "posepipe/datasets/__init__.py"):
        assert name in names, name
    venv = tmp_path / "fresh"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    python = venv / "bin" / "python"
    # the dependencies come from this test environment (no download, works offline); posepipe
    # itself only from the wheel: a .pth line adds the site-packages without its editable finder
    site = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          check=True, capture_output=True, text=True).stdout.strip()
    Path(site, "posepipe_test_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([str(python), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)], check=True,
                   capture_output=True, text=True, timeout=600)
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "POSEPIPE_WORKDIR")}
    where = subprocess.run([str(python), "-c", "import posepipe; print(posepipe.__file__)"], cwd=outside, env=env,
                           check=True, capture_output=True, text=True).stdout.strip()
    assert Path(where).is_relative_to(site), where  # the wheel's copy, not the checkout
    version = subprocess.run([str(venv / "bin" / "posepipe"), "--version"], cwd=outside, env=env, check=True,
                             capture_output=True, text=True)
    assert posepipe.__version__ in version.stdout
    demo = subprocess.run([str(venv / "bin" / "posepipe"), "demo", "--quick", "--workdir", str(outside / "work")],
                          cwd=outside, env=env, capture_output=True, text=True, timeout=1800)
    assert demo.returncode == 0, demo.stdout[-2000:] + demo.stderr[-2000:]
    assert (outside / "work" / "report" / "index.html").exists()
    assert "M_G+" in (outside / "work" / "report" / "report.md").read_text()  # the paper's numbers were found
