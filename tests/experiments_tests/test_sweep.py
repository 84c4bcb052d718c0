"""The sweep: a tiny grid with the local executor and with Ray in local mode, resumability, and a
failing cell that is retried and reported."""
from __future__ import annotations

import json

import numpy as np
import pytest

from experiments import sweep

TINY = dict(priors=1, per_band=2, T=8, latency_samples=0)


def _cells():
    return sweep.grid(["ur5"], ["via-point"], ["small"], [0, 1], **TINY)


@pytest.fixture(scope="module")
def local_store(tmp_path_factory):
    store = tmp_path_factory.mktemp("sweep") / "local"
    results, failed = sweep.run(_cells(), store, "local", workers=2, log=lambda m: None)
    assert not failed and len(results) == 2
    return store


def _arrays(store, cell, name="run.npz"):
    """A cell's arrays without the wall times."""
    with np.load(store / "cells" / cell.folder / name) as z:
        return {k: z[k] for k in z.files if not k.endswith(("seconds", "latency", "seconds_each"))}


@pytest.mark.slow
def test_local_sweep_writes_every_cell_and_resumes(local_store):
    cells = _cells()
    md = (local_store / "sweep.md").read_text()
    assert "2 of 2 cells done, 0 failed" in md and md.count("| ur5 ") == 4  # two methods per cell
    data = json.loads((local_store / "sweep.json").read_text())
    assert [c["cell"]["seed"] for c in data["cells"]] == [0, 1] and data["failed"] == []
    calls = []
    results, failed = sweep.run(cells, local_store, "local", log=calls.append)
    assert calls[0].startswith("2 cells: 2 stored, 0 to run") and len(results) == 2 and not failed


@pytest.mark.slow
def test_ray_sweep_gives_the_local_results(local_store, tmp_path):
    ray = pytest.importorskip("ray")
    cells = _cells()
    store = tmp_path / "ray"  # every cell computed again, data sets included, as Ray tasks
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        results, failed = sweep.run(cells, store, "ray", log=lambda m: None)
    finally:
        ray.shutdown()
    assert not failed and len(results) == 2
    for c in cells:
        for name in ("data.npz", "run.npz"):
            a, b = _arrays(local_store, c, name), _arrays(store, c, name)
            assert sorted(a) == sorted(b)
            for k in a:
                np.testing.assert_array_equal(a[k], b[k], err_msg=f"{c.name}/{name}: {k}")


def test_a_failing_cell_is_retried_and_reported(tmp_path):
    bad = sweep.Cell("nope", "via-point", "small", 0, priors=1, per_band=2, T=8)  # no such robot
    log = []
    results, failed = sweep.run([bad], tmp_path, "local", workers=1, retries=1, log=log.append)
    assert results == {} and list(failed) == [bad]
    assert "'nope'" in failed[bad]
    assert any(m.startswith("retry  nope-via-point-small-s0") for m in log)
    assert any(m.startswith("FAILED nope-via-point-small-s0") for m in log)
    md = (tmp_path / "sweep.md").read_text()
    assert "0 of 1 cells done, 1 failed" in md and "nope-via-point-small-s0" in md
    assert json.loads((tmp_path / "sweep.json").read_text())["failed"][0]["cell"]["robot"] == "nope"


def _die(cell, store):
    import os

    os._exit(3)  # a worker that dies (out of memory, a crash)


def test_a_dead_worker_is_retried_then_reported(tmp_path, monkeypatch):
    # the pool it broke is replaced; the sweep still writes its summary
    monkeypatch.setattr(sweep, "_attempt", _die)
    cell = sweep.Cell("panda", "via-point", "small", 0, **TINY)
    log = []
    results, failed = sweep.run([cell], tmp_path, "local", workers=1, retries=1, log=log.append)
    assert results == {} and list(failed) == [cell] and "BrokenProcessPool" in failed[cell]
    assert any(m.startswith("retry") for m in log) and (tmp_path / "sweep.md").is_file()


def test_other_sizes_are_another_cell():
    a = sweep.Cell("ur5", "via-point", "small", 0, **TINY)
    b = sweep.Cell("ur5", "via-point", "small", 0, **{**TINY, "per_band": 3})
    assert a.name == b.name and a.folder != b.folder and a.key() != b.key()


def test_a_new_generator_or_run_version_is_another_cell(monkeypatch):
    """A stored cell made by an older task generator or older methods is not reused."""
    cell = sweep.Cell("ur5", "via-point", "small", 0, **TINY)
    before = cell.key()
    monkeypatch.setattr(sweep.datasets, "FORMAT_VERSION", sweep.datasets.FORMAT_VERSION + 1)
    assert cell.key() != before
    monkeypatch.undo()
    monkeypatch.setattr(sweep, "RUN_VERSION", sweep.RUN_VERSION + 1)
    assert cell.key() != before
