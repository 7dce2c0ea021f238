"""A non-editable install works on its own: the built-in lens descriptors and sources ship as package data.

The repository's package files are copied to a temporary folder and installed from there into another one
(``pip install --no-deps --no-build-isolation --target``, no network; where the environment has no wheel
builder, setuptools' ``build_py`` writes the same package files and package data a wheel holds). The installed
copy then runs, from a folder outside the repository with HOME and HILENS_CACHE in temporary folders,
``python -m hilens_infer lens list`` and ``python -m hilens_infer demo --quick`` (with the test session's
compilation cache and grid store).
"""
import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from hilens_infer.settings import jax_cache_dir
from hilens_infer.simulate.gridstore import grid_store_dir

REPO = Path(__file__).resolve().parents[1]


def _has_wheel_builder() -> bool:
    """True when setuptools can build a wheel here (the ``wheel`` package, or setuptools >= 70.1's own)."""
    if importlib.util.find_spec("wheel") is not None:
        return True
    try:
        from setuptools.command import bdist_wheel  # noqa: F401
    except ImportError:
        return False
    return True


def _install(src: Path, target: Path, tmp: Path) -> str:
    if _has_wheel_builder():
        cmd = [sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--no-index",
               "--target", str(target), str(src)]
        how = "pip install --target"
    else:
        cmd = [sys.executable, "-c", "from setuptools import setup; setup()", "-q", "build", "--build-base",
               str(tmp / "build"), "build_py", "--build-lib", str(target)]
        how = "setuptools build_py"
    res = subprocess.run(cmd, cwd=src, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, f"{how} failed:\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    return how


@pytest.mark.slow
def test_non_editable_install_lists_the_lenses_and_runs_the_demo(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    shutil.copytree(REPO / "hilens_infer", src / "hilens_infer",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, src / name)
    site = tmp_path / "site"
    how = _install(src, site, tmp_path)
    assert sorted(p.name for p in (site / "hilens_infer" / "data" / "lenses").glob("*.toml")) == \
        sorted(p.name for p in (REPO / "hilens_infer" / "data" / "lenses").glob("*.toml")), how
    assert (site / "hilens_infer" / "data" / "sources" / "demo-source.toml").is_file(), how

    run_dir = tmp_path / "run"
    run_dir.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("HILENS_") and k != "PYTHONPATH"}
    env.update(PYTHONPATH=str(site), HOME=str(tmp_path / "home"), HILENS_CACHE=str(tmp_path / "cache"),
               MPLBACKEND="Agg")
    # the test session's compiled kernels and level grids (content-keyed: the installed copy's code is the
    # same), so the demo costs what a second run costs; what is checked here is the installed package's data
    env.update(HILENS_JAX_CACHE_DIR=str(jax_cache_dir()))
    if grid_store_dir() is not None:
        env.update(HILENS_GRID_CACHE_DIR=str(grid_store_dir()))

    def hilens(*args):
        res = subprocess.run([sys.executable, "-m", "hilens_infer", *args], cwd=run_dir, env=env,
                             capture_output=True, text=True, timeout=900)
        assert res.returncode == 0, f"hilens {' '.join(args)} ({how}):\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
        return res.stdout

    where = subprocess.run([sys.executable, "-c", "import hilens_infer; print(hilens_infer.__file__)"], cwd=run_dir,
                           env=env, capture_output=True, text=True, timeout=300)
    assert Path(where.stdout.strip()).is_relative_to(site), where.stdout + where.stderr
    out = hilens("lens", "list")
    assert "demo-cluster" in out and "abell370-cats-v4" in out
    hilens("demo", "--quick", "--out", str(tmp_path / "demo"))
    assert (tmp_path / "demo" / "summary.json").is_file()
