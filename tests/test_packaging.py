"""The wheel and the sdist a user installs (`pip install .`, `pip wheel .`, the sdist): every
file the packages ship beside their modules (policy/checkpoints/ with its subfolders,
worldsim/data/) is in both, the C kernels are built into the wheel where a C compiler is, and
the sdist still builds a wheel without one (the kernels then run on numba)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tarfile
import zipfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("swarm", "worldsim", "policy", "deploy")
BUILD = ("from setuptools import build_meta as b; import sys; "
         "print(b.build_wheel(sys.argv[1]) if sys.argv[2] == 'wheel' else b.build_sdist(sys.argv[1]))")


def _build(src: Path, kind: str, out: Path, env: dict[str, str] | None = None) -> Path:
    """Build ``kind`` (wheel or sdist) of the project in ``src`` with its own build backend."""
    done = subprocess.run([sys.executable, "-c", BUILD, str(out), kind], cwd=src, env=env,
                          capture_output=True, text=True, timeout=100)
    assert done.returncode == 0, done.stderr[-3000:]
    return out / done.stdout.split()[-1]


def _skipped(path: str) -> bool:
    return "__pycache__" in path.split("/") or path.endswith((".pyc", ".so"))


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> tuple[set[str], set[str], set[str], Path]:
    """(data files in the source packages, the wheel's files and entry points, the sdist's files,
    the unpacked sdist)."""
    setuptools = pytest.importorskip("setuptools")
    if int(setuptools.__version__.split(".")[0]) < 68:
        pytest.skip(f"setuptools {setuptools.__version__} is older than the build needs (>=68)")
    tmp = tmp_path_factory.mktemp("pkg")
    src = tmp / "src"
    src.mkdir()
    for name in ("pyproject.toml", "setup.py", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, src / pkg, ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "*.so"))
    shipped = {p.relative_to(src).as_posix() for pkg in PACKAGES for p in (src / pkg).rglob("*")
               if p.is_file() and not p.name.endswith(".py")}
    wheel = _build(src, "wheel", tmp)
    sdist = _build(src, "sdist", tmp)
    with zipfile.ZipFile(wheel) as z:
        in_wheel = {n for n in z.namelist() if not n.endswith("/")}
        entry_points = "".join(z.read(n).decode() for n in in_wheel if n.endswith(".dist-info/entry_points.txt"))
    with tarfile.open(sdist) as t:
        top = sdist.name.removesuffix(".tar.gz") + "/"
        in_sdist = {m.name.removeprefix(top) for m in t.getmembers() if m.isfile()}
        # the "data" filter where this Python has it (3.11.4 on), which 3.14 makes the default
        t.extractall(tmp / "sdist", **({"filter": "data"} if hasattr(tarfile, "data_filter") else {}))
    return shipped, in_wheel | {f"entry point: {line.strip()}" for line in entry_points.splitlines()}, \
        in_sdist, tmp / "sdist" / top


def test_every_shipped_data_file_is_in_the_wheel_and_the_sdist(built) -> None:
    shipped, in_wheel, in_sdist, _ = built
    assert "policy/checkpoints/default.onnx" in shipped and "worldsim/data/floorplan.yaml" in shipped
    assert any(p.startswith("policy/checkpoints/experiments/") for p in shipped)
    assert sorted(shipped - in_wheel) == []
    assert sorted(shipped - in_sdist) == []
    # and the modules, the subpackages' too
    modules = {p.relative_to(ROOT).as_posix() for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")
               if not _skipped(p.relative_to(ROOT).as_posix())}
    assert sorted(modules - in_wheel) == []
    assert "entry point: swarm = swarm.cli:main" in in_wheel


def test_the_c_kernels_are_in_the_wheel_and_the_sdist_builds_without_a_compiler(built, tmp_path) -> None:
    _, in_wheel, _, sdist_tree = built
    compiler = shutil.which(os.environ.get("CC", "cc"))
    if compiler is not None:
        assert [n for n in in_wheel if n.startswith("worldsim/_ckernels") and n.endswith(".so")]
    env = {**os.environ, "CC": "/bin/false"}  # no compiler: the optional extension is left out
    wheel = _build(sdist_tree, "wheel", tmp_path, env=env)
    names = zipfile.ZipFile(wheel).namelist()
    assert "worldsim/_numba_kernels.py" in names and "policy/checkpoints/default.onnx" in names
    assert not [n for n in names if n.endswith(".so")]
