"""Let a virtual environment import Debian's ROS 1 (rospy) without the rest of dist-packages.

Debian 12 ships ROS 1 (rospy 1.15) for its own ``/usr/bin/python3`` (3.11). A venv of the same
minor version can import it, but a plain ``.pth`` line for ``/usr/lib/python3/dist-packages``
would also expose every other Debian ``python3-*`` package to the venv. Instead this writes a
folder of symlinks to only the modules rospy, genpy and rosservice import, and one ``.pth`` file
(``swarmd-ros.pth``) naming that folder, into the running interpreter's site-packages. The venv's
own packages still come first on ``sys.path``.

    .venv/bin/python -m swarmd.transports.ros_env install     # after apt-get install python3-rospy
    .venv/bin/python -m swarmd.transports.ros_env remove

``install --if-available`` does nothing (exit 0) when Debian's rospy is not installed.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import sysconfig
from pathlib import Path

DIST_PACKAGES = Path("/usr/lib/python3/dist-packages")
PTH_NAME = "swarmd-ros.pth"
LINK_DIR_NAME = "swarmd-ros-dist"

# What `import rospy, genpy.dynamic, rosservice` pulls from dist-packages (python -X importtime),
# minus what a venv has anyway. yaml is Debian's python3-yaml (its C part is for CPython 3.11;
# PyYAML falls back to pure Python without it).
MODULES: tuple[str, ...] = (
    "rospy",
    "rosgraph",
    "rosgraph_msgs",
    "roslib",
    "rospkg",
    "roscpp",
    "rosmsg",
    "rosservice",
    "genpy",
    "genmsg",
    "std_msgs",
    "catkin",
    "catkin_pkg",
    "yaml",
    "_yaml",
)


def site_packages() -> Path:
    return Path(sysconfig.get_paths()["purelib"])


def available(dist: Path = DIST_PACKAGES) -> bool:
    """True when Debian's rospy is installed."""
    return (dist / "rospy" / "__init__.py").is_file()


def _entries(dist: Path, name: str) -> list[Path]:
    """The files or folders of module ``name`` in ``dist`` (a package, or ``name*.so``)."""
    found = [p for p in (dist / name, dist / f"{name}.py") if p.exists()]
    found += sorted(dist.glob(f"{name}.cpython-{sys.version_info[0]}{sys.version_info[1]}*.so"))
    return found


def install(dist: Path = DIST_PACKAGES, site: Path | None = None) -> Path:
    """Write the symlink folder and the .pth file; returns the .pth path. Idempotent."""
    if sys.version_info[:2] != (3, 11):
        raise SystemExit(
            f"ros_env: Debian's rospy is built for Python 3.11; this is "
            f"{sys.version_info[0]}.{sys.version_info[1]}"
        )
    if not available(dist):
        raise SystemExit(
            f"ros_env: no rospy in {dist}: apt-get install --no-install-recommends "
            "python3-rospy python3-rosmaster python3-genpy python3-rosservice"
        )
    site = site or site_packages()
    links = site / LINK_DIR_NAME
    shutil.rmtree(links, ignore_errors=True)
    links.mkdir(parents=True)
    for name in MODULES:
        for entry in _entries(dist, name):
            (links / entry.name).symlink_to(entry, target_is_directory=entry.is_dir())
    pth = site / PTH_NAME
    pth.write_text(f"{links}\n")
    return pth


def remove(site: Path | None = None) -> None:
    site = site or site_packages()
    (site / PTH_NAME).unlink(missing_ok=True)
    shutil.rmtree(site / LINK_DIR_NAME, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m swarmd.transports.ros_env",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("action", choices=("install", "remove"))
    parser.add_argument("--if-available", action="store_true",
                        help="install only if Debian's rospy is installed; else do nothing")
    args = parser.parse_args(argv)
    if args.action == "remove":
        remove()
        return 0
    if args.if_available and (not available() or sys.version_info[:2] != (3, 11)):
        return 0
    print(f"ros_env: wrote {install()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
