"""Extract a serial kinematic chain (root link -> end link) from a URDF with yourdfpy.

Everything here is float64 numpy, read straight from the URDF text (no float32 round trip).

A chain read once is kept in a small JSON file (:func:`cached_chain`), so that a fresh process
needs no URDF parser: importing yourdfpy (with trimesh and scipy.spatial) takes ~1.3 s here, reading
the file a millisecond. The file is keyed by the URDF's path, size and modification time, the two
links and :data:`CACHE_VERSION`; it lives in ``$TORCH_ARGMIN_CACHE`` (default
``~/.cache/torch_argmin``). A cache that cannot be read or written is skipped (the chain is then
parsed as without it); the values round-trip exactly (JSON writes a float64's shortest repr).
"""
from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

CACHE_VERSION = 1  # of the cached chain's format and of serial_chain's reading of a URDF
CACHE_ENV = "TORCH_ARGMIN_CACHE"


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


def cache_folder() -> Path:
    """Where chains are cached: ``$TORCH_ARGMIN_CACHE``, else ``~/.cache/torch_argmin``."""
    return Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "torch_argmin") / "chains"


def _cache_file(path: Path, root_link: str, ee_link: str) -> Path:
    st = path.stat()
    key = json.dumps([str(path.resolve()), st.st_size, st.st_mtime_ns, root_link, ee_link, CACHE_VERSION])
    return cache_folder() / f"{hashlib.sha256(key.encode()).hexdigest()[:24]}.json"


def _to_json(chain: SerialChainData) -> str:
    return json.dumps({"root_link": chain.root_link, "ee_link": chain.ee_link, "tail": chain.tail.tolist(),
                       "joints": [{"name": j.name, "kind": j.kind, "offset": j.offset.tolist(), "axis": j.axis.tolist(),
                                   "lower": j.lower, "upper": j.upper} for j in chain.joints]})


def _from_json(text: str) -> SerialChainData:
    d = json.loads(text)
    joints = tuple(ChainJoint(j["name"], j["kind"], np.array(j["offset"], dtype=np.float64).reshape(4, 4),
                              np.array(j["axis"], dtype=np.float64).reshape(3), float(j["lower"]), float(j["upper"]))
                   for j in d["joints"])
    if not joints or any(j.kind not in ("revolute", "prismatic") for j in joints):
        raise ValueError("not a chain")
    return SerialChainData(str(d["root_link"]), str(d["ee_link"]), joints,
                           np.array(d["tail"], dtype=np.float64).reshape(4, 4))


def cached_chain(path: Path, root_link: str, ee_link: str) -> SerialChainData:
    """:func:`serial_chain` of the URDF at ``path``, from the cache where it holds it (else parsed
    and cached)."""
    file = None
    try:
        file = _cache_file(path, root_link, ee_link)
        chain = _from_json(file.read_text())
        if (chain.root_link, chain.ee_link) == (root_link, ee_link):
            return chain
    except (OSError, ValueError, KeyError, TypeError):  # no cache yet, or one that cannot be used
        pass
    chain = serial_chain(load_urdf(path), root_link, ee_link)
    if file is None:
        return chain
    with contextlib.suppress(OSError):  # a cache that cannot be written: the next load parses again
        file.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=file.parent, prefix=".chain.", suffix=".tmp")
        try:
            with os.fdopen(fd, "w") as fh:
                fh.write(_to_json(chain))
            os.replace(tmp, file)
        finally:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
    return chain
