"""The built wheel holds one ``crowdgp`` namespace (core + models + inference + analysis + data
files) and imports from an install that does not see the source tree.

Runs in the default suite (~15-25 s on a quiet 2-core machine: one wheel build, one ``pip install
--target``, one subprocess import). The build happens in a copy of the source tree, so the
checkout gets no ``build/`` or ``*.egg-info`` and parallel runs do not race.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import textwrap
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent

pytest.importorskip("build", reason="needs the dev extra (build)")
pytest.importorskip("setuptools", reason="needs setuptools>=69 and wheel in the environment")
pytest.importorskip("wheel", reason="needs setuptools>=69 and wheel in the environment")

pytestmark = pytest.mark.timeout(300)  # a guard for a busy machine; it takes well under 60 s

#: not part of a build: environments, VCS, caches, outputs, tests
IGNORE = shutil.ignore_patterns(
    ".venv", ".git", ".hypothesis", ".pytest_cache", ".ruff_cache", "__pycache__", "*.pyc",
    "*.egg-info", "build", "dist", "reports", "tests", ".whl", ".gl", "tmp",
)


def _run(cmd: list[str], cwd: Path, env: dict | None = None) -> subprocess.CompletedProcess:
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=280,
                          check=False)
    assert proc.returncode == 0, f"{' '.join(cmd)} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc


#: source folder -> package it installs as (``[tool.setuptools.package-dir]``)
PACKAGE_DIRS = {"crowdgp": "crowdgp", "models": "crowdgp.models", "inference": "crowdgp.inference",
                "analysis": "crowdgp.analysis"}


def source_modules() -> list[str]:
    """Every module of the source tree by its installed name (``models/igp/fit.py`` ->
    ``crowdgp.models.igp.fit``), so a subpackage missing from ``pyproject.toml``'s explicit
    package list fails the import from the wheel."""
    names = []
    for folder, package in PACKAGE_DIRS.items():
        for path in sorted((REPO / folder).rglob("*.py")):
            parts = path.relative_to(REPO / folder).with_suffix("").parts
            parts = parts[:-1] if parts[-1] == "__init__" else parts
            names.append(".".join((package, *parts)))
    return names


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("wheel")
    src = root / "src"
    shutil.copytree(REPO, src, ignore=IGNORE)
    dist = root / "dist"
    _run([sys.executable, "-m", "build", "--wheel", "--no-isolation", "--outdir", str(dist),
          str(src)], cwd=root)
    wheels = list(dist.glob("crowdgp-*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


def test_wheel_file_list(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    for required in ("crowdgp/__init__.py", "crowdgp/config.py", "crowdgp/models/gp.py",
                     "crowdgp/models/grids.py", "crowdgp/inference/rollout.py",
                     "crowdgp/inference/map_fit.py", "crowdgp/analysis/table.py",
                     "crowdgp/checksums/seq_eth.sha256"):
        assert required in names, f"{required} missing from {wheel.name}"
    top = {n.split("/", 1)[0] for n in names}
    assert {"models", "inference", "analysis", "tests"}.isdisjoint(top), sorted(top)
    assert top - {"crowdgp"} == {"crowdgp-0.1.0.dist-info"}, sorted(top)
    entry_points = zipfile.ZipFile(wheel).read("crowdgp-0.1.0.dist-info/entry_points.txt").decode()
    assert "crowdgp = crowdgp.cli:main" in entry_points


def test_installed_wheel_imports_without_the_source_tree(wheel, tmp_path):
    target = tmp_path / "target"
    _run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-compile", "--quiet",
          "--disable-pip-version-check", "--target", str(target), str(wheel)], cwd=tmp_path)
    assert (target / "crowdgp" / "models" / "gp.py").is_file()
    assert not (target / "models").exists()
    # dependencies from the venv's site-packages, crowdgp from the target only: ``-S`` skips the
    # site module, so the editable install's .pth finder (pointing at the checkout) is not loaded
    site_packages = sysconfig.get_paths()["purelib"]
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    env.update(PYTHONPATH=os.pathsep.join([str(target), site_packages]), JAX_PLATFORMS="cpu",
               PYTHONNOUSERSITE="1")
    code = textwrap.dedent(
        f"""
        import importlib.util, pathlib, sys
        import crowdgp, crowdgp.models.gp, crowdgp.inference.rollout, crowdgp.analysis.table
        from crowdgp.fetch import expected_hashes
        target = pathlib.Path({str(target)!r}).resolve()
        import importlib
        for name in {source_modules()!r}:
            mod = importlib.import_module(name)
            path = pathlib.Path(mod.__file__).resolve()
            assert target in path.parents, (mod.__name__, path)
        for name in ("models", "inference", "analysis"):
            assert importlib.util.find_spec(name) is None, name
        repo = pathlib.Path({str(REPO)!r}).resolve()
        assert all(pathlib.Path(p or ".").resolve() != repo for p in sys.path), sys.path
        assert len(expected_hashes("seq_eth")) == 3
        print("ok")
        """
    )
    proc = _run([sys.executable, "-S", "-c", code], cwd=tmp_path, env=env)
    assert proc.stdout.strip().endswith("ok")
