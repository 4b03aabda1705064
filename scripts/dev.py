#!/usr/bin/env python3
"""Developer entry point: keeps ``.venv`` up to date and runs the project's commands in it.

    python3 scripts/dev.py demo [args...]         swarmd demo, in .venv with .[fast,plot]
    python3 scripts/dev.py test [pytest args...]  pytest -q, in .venv with .[dev]
    python3 scripts/dev.py check                  ruff check + mypy (strict), in .venv with .[dev]
    python3 scripts/dev.py bench [args...]        every bench/bench_*.py, in .venv with .[dev]
    python3 scripts/dev.py clean                  remove .venv, build output and caches

Needs only Python 3.11+ and its standard library. ``.venv`` is (re)installed when it is missing
or broken, when ``pyproject.toml`` is newer than the stamp written after the last install, or
when a command needs extras the last install did not include.
"""

from __future__ import annotations

import sys

# checked before anything newer is used, so older Pythons get this message, not a traceback
if sys.version_info < (3, 11):  # noqa: UP036 -- dev.py may be started by any python3
    sys.exit(f"dev.py: swarmd needs Python 3.11 or newer; this is {sys.version.split()[0]}")

import contextlib
import fcntl
import hashlib
import json
import os
import re
import shlex
import shutil
import subprocess
import tempfile
import tomllib
from collections.abc import Iterator, Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PYPROJECT = ROOT / "pyproject.toml"
VENV = ROOT / ".venv"
BIN = VENV / "bin"
PY = BIN / "python"
STAMP = VENV / ".swarmd-dev-stamp"  # JSON: the extras installed; its mtime is the install time

RUNTIME_EXTRAS = frozenset({"fast", "plot"})
DEV_EXTRAS = frozenset({"dev"})
APT_HINT = "sudo apt-get install python3-venv"


def log(msg: str) -> None:
    print(f"dev.py: {msg}", flush=True)


def venv_env() -> dict[str, str]:
    """The environment with .venv activated, so tests that spawn ``swarmd`` get this one."""
    env = dict(os.environ)
    env["VIRTUAL_ENV"] = str(VENV)
    env["PATH"] = f"{BIN}{os.pathsep}{env.get('PATH', '')}"
    env.pop("PYTHONHOME", None)
    return env


def run(cmd: Sequence[str | Path], *, quiet: bool = False) -> int:
    """Run ``cmd`` in the repo root, echoing it first; return its exit status."""
    argv = [str(c) for c in cmd]
    if not quiet:
        log("$ " + shlex.join(argv))
    out = subprocess.DEVNULL if quiet else None
    return subprocess.run(argv, cwd=ROOT, env=venv_env(), stdout=out, stderr=out).returncode


def ok(cmd: Sequence[str | Path]) -> bool:
    return run(cmd, quiet=True) == 0


# --- the virtual environment ----------------------------------------------------------------


@contextlib.contextmanager
def venv_lock() -> Iterator[None]:
    """Serialise venv updates between dev.py runs on the same checkout."""
    key = hashlib.sha256(str(ROOT).encode()).hexdigest()[:16]
    path = Path(tempfile.gettempdir()) / f"swarmd-dev-{key}.lock"
    with path.open("w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def need_venv_package() -> None:
    shutil.rmtree(VENV, ignore_errors=True)
    minor = f"python3.{sys.version_info.minor}-venv"
    print(
        "dev.py: cannot create a virtual environment with pip in it: this Python has no\n"
        "  ensurepip, and there is no system pip to bootstrap one. Install the venv module:\n"
        f"\n    {APT_HINT}\n\n"
        f"  ({minor} if {sys.executable} is not the distribution's default python3),\n"
        "  then run this command again.",
        file=sys.stderr,
    )
    sys.exit(1)


def create_venv() -> None:
    if VENV.exists():
        log(f"{VENV} is broken or incomplete; recreating it")
        shutil.rmtree(VENV)
    log(f"creating {VENV} with {sys.executable}")
    if run([sys.executable, "-m", "venv", VENV]) == 0:
        return
    # Debian/Ubuntu ship ensurepip separately (python3-venv): make the venv without pip and
    # bootstrap pip into it with the system's pip, if there is one.
    log("python3 -m venv failed (no ensurepip?); retrying with --without-pip")
    if run([sys.executable, "-m", "venv", "--clear", "--without-pip", VENV]) != 0:
        need_venv_package()
    if not ok([sys.executable, "-m", "pip", "--version"]):
        log("no system pip to bootstrap pip into the venv")
        need_venv_package()
    log("bootstrapping pip into the venv with the system pip")
    bootstrap: list[str | Path] = [sys.executable, "-m", "pip", "--python", PY, "install", "pip"]
    if run(bootstrap) != 0 or not ok([PY, "-m", "pip", "--version"]):
        need_venv_package()


def venv_works() -> bool:
    return PY.exists() and ok([PY, "-m", "pip", "--version"])


def expand_extras(extras: frozenset[str]) -> frozenset[str]:
    """``extras`` plus the extras they pull in (``dev`` lists ``swarmd[test,fast,plot]``)."""
    project = tomllib.loads(PYPROJECT.read_text())["project"]
    table: dict[str, list[str]] = project.get("optional-dependencies", {})
    self_ref = re.compile(rf"^\s*{re.escape(project['name'])}\s*\[([^\]]*)\]")
    done: set[str] = set()
    todo = list(extras)
    while todo:
        name = todo.pop()
        if name in done:
            continue
        done.add(name)
        for req in table.get(name, []):
            m = self_ref.match(req)
            if m:
                todo.extend(e.strip() for e in m.group(1).split(",") if e.strip())
    return frozenset(done)


def last_install() -> tuple[frozenset[str], bool]:
    """The extras of the last complete install, and whether that install is still current."""
    try:
        extras = frozenset(json.loads(STAMP.read_text())["extras"])
        current = STAMP.stat().st_mtime >= PYPROJECT.stat().st_mtime
    except (OSError, ValueError, KeyError, TypeError):
        return frozenset(), False
    if not current:
        log("pyproject.toml changed since the last install")
    return extras, current


def link_ros() -> None:
    """Let .venv import Debian's ROS 1 (rospy) when it is installed; see transports/ros_env.py."""
    site = VENV / "lib" / f"python{sys.version_info[0]}.{sys.version_info[1]}" / "site-packages"
    debian_rospy = Path("/usr/lib/python3/dist-packages/rospy")
    if debian_rospy.is_dir() and not (site / "swarmd-ros.pth").exists():
        run([PY, ROOT / "transports" / "ros_env.py", "install", "--if-available"])


def ensure_venv(extras: frozenset[str]) -> None:
    """Make .venv exist, work and hold the package installed with at least ``extras``."""
    with venv_lock():
        if not venv_works():
            create_venv()
        link_ros()
        have, current = last_install()
        if current and expand_extras(extras) <= expand_extras(have):
            return
        want = sorted(extras | have)
        STAMP.unlink(missing_ok=True)
        pip: list[str | Path] = [PY, "-m", "pip", "--disable-pip-version-check", "install"]
        if not sys.stdout.isatty():
            pip.append("--progress-bar=off")
        log(f"installing swarmd (editable) with extras {','.join(want)} into {VENV}")
        # setuptools and wheel in the venv let tests build the wheel offline (--no-build-isolation)
        steps = [
            [*pip, "--upgrade", "pip", "setuptools>=70.1", "wheel"],
            [*pip, "-e", f".[{','.join(want)}]"],
        ]
        for step in steps:
            if run(step) != 0:
                sys.exit("dev.py: installing into .venv failed (see above)")
        STAMP.write_text(json.dumps({"extras": want}) + "\n")


# --- commands -------------------------------------------------------------------------------


def cmd_demo(args: list[str]) -> int:
    ensure_venv(RUNTIME_EXTRAS)
    swarmd = BIN / "swarmd"
    if ok([swarmd, "demo", "--help"]):
        return run([swarmd, "demo", *args])
    # FALLBACK until `swarmd demo` exists: the nominal simulated mission, printed as JSON.
    log("`swarmd demo` is not available yet; running the nominal simulation instead")
    return run([swarmd, "sim", "--scenario", "nominal", "--json", *args])


def cmd_test(args: list[str]) -> int:
    ensure_venv(DEV_EXTRAS)
    return run([PY, "-m", "pytest", "-q", *args])


def package_tree() -> tuple[Path, dict[str, str]] | None:
    """Lay the source out as installed (transports/ at swarmd/transports, ...) with symlinks.

    mypy cannot follow [tool.setuptools] package-dir, so run on the source dirs it would not find
    ``swarmd.transports`` or ``swarmd.plugins``. Returns the tree and {tree prefix: source
    prefix} for mapping mypy's paths back, or None when there is no mapping to lay out.
    """
    setuptools_cfg = tomllib.loads(PYPROJECT.read_text()).get("tool", {}).get("setuptools", {})
    package_dir: dict[str, str] = setuptools_cfg.get("package-dir", {})
    top = {p for p in package_dir if "." not in p}
    if not package_dir or any(p.count(".") > 1 or p.split(".")[0] not in top for p in package_dir):
        return None  # only "pkg" and "pkg.sub" mappings are laid out
    tree = ROOT / ".mypy_cache" / "package-tree"
    shutil.rmtree(tree, ignore_errors=True)
    prefixes: dict[str, str] = {}
    for pkg, src in sorted(package_dir.items()):  # "swarmd" sorts before "swarmd.x"
        dest = tree.joinpath(*pkg.split("."))
        if pkg in top:
            dest.mkdir(parents=True)
            for entry in (ROOT / src).iterdir():
                if entry.name != "__pycache__":
                    (dest / entry.name).symlink_to(entry)
        else:
            if dest.is_symlink():  # a same-named entry of the parent's source dir: the map wins
                dest.unlink()
            dest.symlink_to(ROOT / src, target_is_directory=True)
        prefixes[pkg.replace(".", "/") + "/"] = Path(src).as_posix().rstrip("/") + "/"
    return tree, prefixes


def run_mypy() -> bool:
    """mypy --strict (settings from [tool.mypy]) over every package, as it is installed."""
    laid_out = package_tree()
    if laid_out is None:
        return run([PY, "-m", "mypy"]) == 0
    tree, prefixes = laid_out
    cmd = [str(PY), "-m", "mypy", "--config-file", str(PYPROJECT)]
    cmd += ["--cache-dir", str(ROOT / ".mypy_cache")]
    for pkg in sorted(p for p in prefixes if p.count("/") == 1):
        cmd += ["-p", pkg.rstrip("/")]
    log(f"$ {shlex.join(cmd)}   (in {tree.relative_to(ROOT)}, paths shown as in the repo)")
    proc = subprocess.run(cmd, cwd=tree, env=venv_env(), stdout=subprocess.PIPE, text=True)
    ordered = sorted(prefixes.items(), key=lambda kv: -len(kv[0]))
    for line in proc.stdout.splitlines():
        for shown, real in ordered:
            if line.startswith(shown):
                line = real + line[len(shown) :]
                break
        print(line, flush=True)
    return proc.returncode == 0


def cmd_check(args: list[str]) -> int:
    if args:
        log(f"check takes no arguments (got {shlex.join(args)})")
        return 2
    ensure_venv(DEV_EXTRAS)
    ruff_ok = run([PY, "-m", "ruff", "check", "."]) == 0
    mypy_ok = run_mypy()
    failed = [name for name, good in (("ruff", ruff_ok), ("mypy", mypy_ok)) if not good]
    if failed:
        log(f"check failed: {', '.join(failed)}")
        return 1
    log("check passed")
    return 0


def cmd_bench(args: list[str]) -> int:
    ensure_venv(DEV_EXTRAS)
    benches = sorted((ROOT / "bench").glob("bench_*.py"))
    if not benches:
        log("no bench/bench_*.py yet")
        return 0
    failed = [b.name for b in benches if run([PY, b, *args]) != 0]
    if failed:
        log(f"benchmarks failed: {', '.join(failed)}")
        return 1
    return 0


def cmd_clean(args: list[str]) -> int:
    targets = [VENV, ROOT / "build", ROOT / "dist", *ROOT.glob("*.egg-info")]
    targets += [ROOT / d for d in (".mypy_cache", ".ruff_cache", ".pytest_cache", ".hypothesis")]
    for d in ("swarmd", "transports", "plugins", "tests", "scripts", "bench"):
        targets += (ROOT / d).rglob("__pycache__")
    for path in targets:
        if path.exists():
            log(f"removing {path.relative_to(ROOT)}")
            shutil.rmtree(path)
    return 0


COMMANDS = {
    "demo": cmd_demo,
    "test": cmd_test,
    "check": cmd_check,
    "bench": cmd_bench,
    "clean": cmd_clean,
}


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in COMMANDS:
        print(__doc__.strip(), file=sys.stderr)
        return 0 if argv[:1] in (["-h"], ["--help"]) else 2
    try:
        return COMMANDS[argv[0]](argv[1:])
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
