"""Which robots can be loaded by name, and where their URDFs live.

The URDFs come from the installed ``example-robot-data`` distribution. Its files are found
through the distribution's own file list (``importlib.metadata``), never through a
hard-coded path.
"""
from __future__ import annotations

import functools
import importlib.metadata as _md
from dataclasses import dataclass
from pathlib import Path

_DATA_PREFIX = "share/example-robot-data/robots/"


@dataclass(frozen=True)
class RobotSpec:
    """Where a robot's URDF is and which links bound its arm chain."""

    urdf: str  # path relative to example-robot-data's robots/ folder
    root_link: str
    ee_link: str


_SPECS: dict[str, RobotSpec] = {
    "panda": RobotSpec("panda_description/urdf/panda.urdf", "panda_link0", "panda_link8"),
    "ur3": RobotSpec("ur_description/urdf/ur3_robot.urdf", "base_link", "tool0"),
    "ur5": RobotSpec("ur_description/urdf/ur5_robot.urdf", "base_link", "tool0"),
    "ur10": RobotSpec("ur_description/urdf/ur10_robot.urdf", "base_link", "tool0"),
    "xarm7": RobotSpec("xarm_description/urdf/xarm7.urdf", "link_base", "link_eef"),
    "kinova": RobotSpec("kinova_description/robots/kinova.urdf", "j2s6s200_link_base",
                        "j2s6s200_end_effector"),
    "z1": RobotSpec("z1_description/urdf/z1.urdf", "link00", "gripperStator"),
}


def available() -> list[str]:
    """Names accepted by :func:`robots.load`, sorted."""
    return sorted(_SPECS)


def spec(name: str) -> RobotSpec:
    if not isinstance(name, str) or name not in _SPECS:
        raise ValueError(f"unknown robot {name!r}: expected one of {available()}")
    return _SPECS[name]


@functools.lru_cache(maxsize=1)
def _data_files() -> dict[str, Path]:
    try:
        dist = _md.distribution("example-robot-data")
    except _md.PackageNotFoundError as exc:  # pragma: no cover - install problem
        raise RuntimeError(
            "the example-robot-data package is not installed; `pip install example-robot-data`"
        ) from exc
    found: dict[str, Path] = {}
    for f in dist.files or ():
        s = str(f).replace("\\", "/")
        i = s.find(_DATA_PREFIX)
        if i >= 0 and s.endswith(".urdf"):
            found[s[i + len(_DATA_PREFIX):]] = Path(dist.locate_file(f))
    return found


def urdf_path(name: str) -> Path:
    """Absolute path of the installed URDF of robot ``name``."""
    rel = spec(name).urdf
    files = _data_files()
    if rel not in files:  # pragma: no cover - install problem
        raise RuntimeError(f"example-robot-data has no file {rel!r}; is the package complete?")
    return files[rel]
