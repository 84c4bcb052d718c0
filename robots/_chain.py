"""Extract a serial kinematic chain (root link -> end link) from a URDF with yourdfpy.

Everything here is float64 numpy, read straight from the URDF text (no float32 round trip).
"""
from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class ChainJoint:
    """One movable joint, preceded by the constant transform from the previous movable joint."""

    name: str
    kind: str  # "revolute" or "prismatic"
    offset: np.ndarray  # (4, 4) fixed transforms since the previous movable joint, then the origin
    axis: np.ndarray  # (3,) unit axis in the joint frame
    lower: float
    upper: float


@dataclass(frozen=True)
class SerialChainData:
    root_link: str
    ee_link: str
    joints: tuple[ChainJoint, ...]
    tail: np.ndarray  # (4, 4) fixed transform from the last movable joint's frame to ee_link


def load_urdf(path: Path):
    import yourdfpy

    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        return yourdfpy.URDF.load(str(path), load_meshes=False, build_scene_graph=False,
                                  build_collision_scene_graph=False)


def serial_chain(urdf, root_link: str, ee_link: str) -> SerialChainData:
    """Walk from ``ee_link`` up to ``root_link`` and fold fixed joints into offsets."""
    links = tuple(urdf.link_map)
    for arg, link in (("root_link", root_link), ("ee_link", ee_link)):
        if link not in urdf.link_map:
            raise ValueError(f"{arg}: expected a link of the URDF, one of {sorted(links)}, got {link!r}")
    by_child = {j.child: j for j in urdf.robot.joints}
    path = []
    link = ee_link
    while link != root_link:
        if link not in by_child:
            raise ValueError(f"ee_link: {ee_link!r} is not below root link {root_link!r} in the URDF")
        j = by_child[link]
        path.append(j)
        link = j.parent
    path.reverse()

    joints: list[ChainJoint] = []
    pending = np.eye(4)
    for j in path:
        origin = np.eye(4) if j.origin is None else np.asarray(j.origin, dtype=np.float64)
        if j.type == "fixed":
            pending = pending @ origin
            continue
        if j.type not in ("revolute", "continuous", "prismatic"):
            raise ValueError(f"joint {j.name!r} has type {j.type!r}: only revolute, continuous, "
                             "prismatic and fixed joints are supported")
        axis = np.array([1.0, 0.0, 0.0]) if j.axis is None else np.asarray(j.axis, dtype=np.float64)
        axis = axis / np.linalg.norm(axis)
        lim = j.limit  # the URDF's limits where it gives a proper range, else a default one
        if lim is not None and lim.lower is not None and lim.upper is not None and lim.lower < lim.upper:
            lo, hi = float(lim.lower), float(lim.upper)
        else:
            lo, hi = (-1.0, 1.0) if j.type == "prismatic" else (-np.pi, np.pi)
        joints.append(ChainJoint(j.name, "prismatic" if j.type == "prismatic" else "revolute",
                                 pending @ origin, axis, lo, hi))
        pending = np.eye(4)
    if not joints:
        raise ValueError(f"the chain {root_link!r} -> {ee_link!r} has no movable joint")
    return SerialChainData(root_link, ee_link, tuple(joints), pending)
