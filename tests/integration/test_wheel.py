"""The built wheel, installed alone in a fresh venv, holds and imports every built-in module.

Nothing here touches the network: the wheel is built with this venv's setuptools
(``--no-build-isolation``), installed with ``--no-deps``, and the fresh venv sees this venv's
site-packages through a ``.pth`` file, so only swarmd itself comes from the wheel.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from collections.abc import Iterable, Iterator
from importlib import metadata
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[2]

# Imports that may be missing: they come from Debian/ROS, never from PyPI. A module may skip
# only when its ImportError names one of these; everything `.[dev]` installs must import.
# fmt: off
OPTIONAL_DEPENDENCIES = frozenset({
    "rospy", "rospkg", "roslib", "rosgraph", "rosbag", "genpy", "rclpy", "builtin_interfaces",
    "std_msgs", "geometry_msgs", "sensor_msgs", "nav_msgs", "mavros_msgs",
})
# fmt: on

# Not copied into the build tree: VCS data, venvs, build output and run artefacts.
_COPY_SKIP_TOP = {".git", ".venv", "venv", "build", "dist", "out", "runs", "node_modules"}
_COPY_SKIP_ANY = {"__pycache__", ".mypy_cache", ".ruff_cache", ".pytest_cache", ".hypothesis"}

# Run by the fresh venv's python: import each module named on the command line, write a JSON
# report to argv[1]. Its output goes to a file because imported modules may print.
_IMPORT_ALL = r"""
import importlib, json, sys, traceback
out, names = sys.argv[1], sys.argv[2:]
report = {"modules": {}}
for name in names:
    try:
        importlib.import_module(name)
    except ImportError as exc:
        report["modules"][name] = {"status": "import-error", "missing": exc.name,
                                   "summary": repr(exc), "error": traceback.format_exc()}
    except BaseException as exc:
        report["modules"][name] = {"status": "error", "summary": repr(exc),
                                   "error": traceback.format_exc()}
    else:
        report["modules"][name] = {"status": "ok"}
import swarmd
report["swarmd_file"] = swarmd.__file__
with open(out, "w") as fh:
    json.dump(report, fh)
"""


def module_name(parts: Iterable[str]) -> str | None:
    """``("swarmd", "core", "law.py")`` -> ``"swarmd.core.law"``; None for a non-module path."""
    *pkgs, leaf = parts
    if not leaf.endswith(".py"):
        return None
    stem = leaf.removesuffix(".py")
    names = pkgs if stem == "__init__" else [*pkgs, stem]
    return ".".join(names) if all(n.isidentifier() for n in names) else None


def source_modules() -> set[str]:
    """Every module the source tree maps into the package, per [tool.setuptools] package-dir."""
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    package_dir: dict[str, str] = pyproject["tool"]["setuptools"]["package-dir"]
    found: set[str] = set()
    for package, directory in package_dir.items():
        root = REPO / directory
        for path in root.rglob("*.py"):
            rel = path.relative_to(root).parts
            if "__pycache__" in rel:
                continue
            name = module_name([*package.split("."), *rel])
            if name is not None:
                found.add(name)
    return found


def wheel_modules(wheel: Path) -> set[str]:
    """Every module the wheel's file list holds."""
    with zipfile.ZipFile(wheel) as zf:
        names = (module_name(n.split("/")) for n in zf.namelist())
        return {n for n in names if n is not None}


def importable(modules: Iterable[str]) -> list[str]:
    """The modules to import: all but ``__main__``, which would run the command line."""
    return sorted(m for m in modules if m.rsplit(".", 1)[-1] != "__main__")


SOURCE_MODULES = sorted(source_modules())
PIP: list[str | Path] = [sys.executable, "-m", "pip", "--disable-pip-version-check"]


def clean_env() -> dict[str, str]:
    """This environment without anything that would leak the source tree or this venv in."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    env.pop("VIRTUAL_ENV", None)
    return env


def run(cmd: list[str | Path], cwd: Path) -> subprocess.CompletedProcess[str]:
    """Run ``cmd`` and fail the test with its output if it exits non-zero."""
    proc = subprocess.run(
        [str(c) for c in cmd],
        cwd=cwd,
        env=clean_env(),
        capture_output=True,
        text=True,
        timeout=180,
        check=False,
    )
    if proc.returncode != 0:
        pytest.fail(f"{cmd} exited {proc.returncode}:\n{proc.stdout}\n{proc.stderr}")
    return proc


def can_build_offline() -> bool:
    """Whether this venv's setuptools can build a wheel without fetching anything."""
    try:
        major, minor = (int(x) for x in metadata.version("setuptools").split(".")[:2])
    except (metadata.PackageNotFoundError, ValueError):
        return False
    if (major, minor) >= (70, 1):  # bdist_wheel moved into setuptools in 70.1
        return True
    try:
        metadata.version("wheel")
    except metadata.PackageNotFoundError:
        return False
    return True


def copy_ignore(directory: str, names: list[str]) -> set[str]:
    skip = set(_COPY_SKIP_ANY) | {n for n in names if n.endswith((".egg-info", ".pyc"))}
    if Path(directory) == REPO:
        skip |= _COPY_SKIP_TOP
    return skip & set(names)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The wheel, built from a copy of the tree so no stale build/ or egg-info gets in."""
    if not can_build_offline():
        msg = "needs setuptools>=70.1 or wheel in this venv (scripts/dev.py installs them)"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    shutil.copytree(REPO, src, ignore=copy_ignore, symlinks=True)
    out = tmp / "dist"
    offline = ["--no-deps", "--no-build-isolation", "--no-index"]
    run([*PIP, "wheel", *offline, "--wheel-dir", out, src], cwd=tmp)
    (built,) = out.glob("swarmd-*.whl")
    return built


def site_dirs() -> Iterator[str]:
    """This interpreter's site-packages directories, where swarmd's dependencies live."""
    for entry in sys.path:
        path = Path(entry)
        if path.name in ("site-packages", "dist-packages") and path.is_dir():
            yield str(path.resolve())


@pytest.fixture(scope="module")
def fresh_venv(wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A new venv holding only the wheel, with this venv's packages visible behind it."""
    tmp = tmp_path_factory.mktemp("venv")
    venv = tmp / "venv"
    run([sys.executable, "-m", "venv", "--without-pip", venv], cwd=tmp)
    python = venv / "bin" / "python"
    run([*PIP, "--python", python, "install", "--no-deps", "--no-index", wheel], cwd=tmp)
    purelib = run(
        [python, "-I", "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"], cwd=tmp
    ).stdout.strip()
    (Path(purelib) / "_swarmd_test_deps.pth").write_text("\n".join(site_dirs()) + "\n")
    return venv


@pytest.fixture(scope="module")
def import_report(wheel: Path, fresh_venv: Path) -> dict[str, Any]:
    """What importing every module listed in the wheel did, in the fresh venv."""
    out = fresh_venv.parent / "imports.json"
    names = importable(wheel_modules(wheel))
    run([fresh_venv / "bin" / "python", "-I", "-c", _IMPORT_ALL, out, *names], cwd=fresh_venv)
    report: dict[str, Any] = json.loads(out.read_text())
    return report


def test_wheel_has_only_the_swarmd_package(wheel: Path) -> None:
    """The wheel installs one top-level package, swarmd, with transports and plugins inside it."""
    with zipfile.ZipFile(wheel) as zf:
        names = zf.namelist()
        top_level = [zf.read(n).decode() for n in names if n.endswith(".dist-info/top_level.txt")]
    top = {n.split("/", 1)[0] for n in names}
    assert "transports" not in top
    assert "plugins" not in top
    extra = {t for t in top - {"swarmd"} if not t.endswith((".dist-info", ".data"))}
    assert not extra, f"unexpected top-level entries in the wheel: {sorted(extra)}"
    for required in (
        "swarmd/__init__.py",
        "swarmd/transports/__init__.py",
        "swarmd/plugins/__init__.py",
        "swarmd/py.typed",
    ):
        assert required in names
    assert all(text.split() == ["swarmd"] for text in top_level), top_level


def test_wheel_holds_every_source_module(wheel: Path) -> None:
    """The wheel's modules are exactly the source tree's, so no package is left out of the list."""
    in_wheel = wheel_modules(wheel)
    assert sorted(set(SOURCE_MODULES) - in_wheel) == [], "in the source tree, not in the wheel"
    assert sorted(in_wheel - set(SOURCE_MODULES)) == [], "in the wheel, not in the source tree"


def test_swarmd_comes_from_the_wheel(import_report: dict[str, Any], fresh_venv: Path) -> None:
    """The fresh venv imports swarmd from its own site-packages, not from the source tree."""
    assert Path(import_report["swarmd_file"]).resolve().is_relative_to(fresh_venv.resolve())


@pytest.mark.parametrize("module", importable(SOURCE_MODULES))
def test_module_imports_from_the_wheel(module: str, import_report: dict[str, Any]) -> None:
    """Each built-in module imports from the installed wheel, or skips for a missing ROS import."""
    result = import_report["modules"].get(module)
    assert result is not None, f"{module} is not in the wheel"
    missing = (result.get("missing") or "").split(".")[0]
    if result["status"] == "import-error" and missing in OPTIONAL_DEPENDENCIES:
        pytest.skip(f"optional dependency {missing} is not installed")
    assert result["status"] == "ok", f"{result['summary']}\n{result['error']}"


def test_console_script_runs_from_the_fresh_venv(fresh_venv: Path, tmp_path: Path) -> None:
    """The installed ``swarmd`` console script prints its help and exits 0."""
    proc = run([fresh_venv / "bin" / "swarmd", "--help"], cwd=tmp_path)
    assert proc.stdout.startswith("usage: swarmd")
