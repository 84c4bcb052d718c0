"""The run store of a reproduction: one ``.npz`` per (benchmark, band) with every method's
results, and the SLSQP samples, one JSON line each; what the runner writes and the report reads.

:func:`load_run` reads a run file (None: it is to be computed again), :func:`read_samples` and
:func:`append_sample` read and add a band's SLSQP samples. Both are keyed by the band's data
(:meth:`~experiments.datasets.Dataset.band_key`), so a run file or a sample made on other data,
by an older version or before a method was added, is recomputed.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

from ._files import UnreadableFile, read_npz, warn
from .registry import METHODS

# The version of the run files' contents: a run file of another version is recomputed. Version 6:
# the reference is the Newton solve with box-QP steps that takes Gauss-Newton steps where the exact
# Hessian needs damping (anchored problems), the IPOPT re-solves beside it, and every method of
# registry.METHODS (alg1-exact with one predictor step). The versions before: CHANGELOG.md, "Run
# file versions".
RUN_VERSION = 6


def read_samples(path: Path, key: str) -> list:
    """The SLSQP samples in ``path`` computed on the band whose :meth:`~datasets.Dataset.band_key`
    is ``key``, by index, one per index: rows are keyed by (band key, index) and the last one
    written wins, so a sample repeated (by a rerun, or by two runs into one folder) counts once."""
    if not path.exists():
        return []
    rows = {}
    for line in path.read_text(errors="replace").splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:  # a line cut by a kill: ignore it, it is redone
            continue
        if isinstance(row, dict) and row.get("band_key") == key and isinstance(row.get("index"), int):
            rows[row["index"]] = row
    return [rows[i] for i in sorted(rows)]


def append_sample(path: Path, row: dict) -> None:
    """Append one SLSQP sample ``row`` (a dict with its ``band_key`` and ``index``) to ``path`` as
    a JSON line, fsynced: :func:`read_samples` reads it back."""
    path.parent.mkdir(parents=True, exist_ok=True)
    cut = path.exists() and path.stat().st_size > 0 and not path.read_bytes().endswith(b"\n")
    with open(path, "a") as fh:
        # a kill may have cut the last line: end it, so that this row stands on a line of its own
        fh.write(("\n" if cut else "") + json.dumps(row) + "\n")
        fh.flush()
        os.fsync(fh.fileno())


_RUN_FIELDS = ("xi", "seconds", "iterations", "stop", "cost", "latency")  # per method, see reproduce.run_band
_REQUIRED = ("n", *(f"newton/{f}" for f in ("xi", "seconds", "iterations", "status", "cost")))


def load_run(path: Path, key: str):
    """The arrays of the run file ``path`` if it holds this RUN_VERSION's results of every method
    on the band whose :meth:`~datasets.Dataset.band_key` is ``key``; else None, and it is
    recomputed. A run file is only a cache: one that cannot be read (truncated, foreign) is
    recomputed too, with a warning naming it."""
    if not path.exists():
        return None
    try:
        z = read_npz(path, ("run_version",))
    except UnreadableFile as err:
        warn(f"{err.path}: {err.reason}; it is only a cache: recomputing it")
        return None
    if int(z["run_version"]) != RUN_VERSION or str(z.get("band_key")) != key:
        return None  # an older version, or other data: recomputed
    if any(k not in z for k in _REQUIRED) or any(f"{m}/{f}" not in z for m in METHODS for f in _RUN_FIELDS):
        return None  # made before a method was added: recomputed
    return z


