"""Tests of ``python -m experiments bench-generic`` (``experiments.bench_generic``): the command
runs on a tiny size, the two Hessians agree and every solve converges (the library's
generic-path tests, ``test_generic_hessian.py``, use a copy of its problem:
``_helpers.LeastSquares``).
"""
from __future__ import annotations

from experiments import bench_generic


def test_the_bench_command_runs(capsys):
    assert bench_generic.main(["--sizes", "8", "--batches", "1,3", "--repeats", "1"]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("| 8 ")]
    assert len(rows) == 2
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert float(cells[11]) <= 1e-10 and cells[8] == "100"  # the Hessians agree; every solve converged
