"""Tests of ``python -m experiments bench-generic`` (``experiments.bench_generic``): the command
runs on a tiny size, the two Hessians agree, every solve converges (dense and matrix-free) at
the same cost, and above ``--dense-limit`` only the matrix-free columns are filled (the
library's generic-path tests, ``test_generic_hessian.py``, use a copy of its problem:
``_helpers.LeastSquares``).
"""
from __future__ import annotations

from experiments import bench_generic


def _rows(out, n):
    return [[c.strip() for c in line.strip("|").split("|")] for line in out.splitlines() if line.startswith(f"| {n} ")]


def test_the_bench_command_runs(capsys):
    assert bench_generic.main(["--sizes", "8", "--batches", "1,3", "--repeats", "1"]) == 0
    rows = _rows(capsys.readouterr().out, 8)
    assert len(rows) == 2
    col = {h: i for i, h in enumerate(bench_generic.HEADERS)}
    for cells in rows:
        assert float(cells[col["Hessians differ by"]]) <= 1e-10 and cells[col["converged %"]] == "100"
        assert cells[col["Newton-CG converged %"]] == "100" and float(cells[col["cost gap"]]) <= 1e-10
        assert int(cells[col["Hessian-vector products"]]) > 0


def test_above_the_dense_limit_only_the_matrix_free_path_runs(capsys):
    assert bench_generic.main(["--sizes", "12", "--batches", "2", "--repeats", "1", "--dense-limit", "100"]) == 0
    (cells,) = _rows(capsys.readouterr().out, 12)
    col = {h: i for i, h in enumerate(bench_generic.HEADERS)}
    assert cells[col["solve ms, vjp"]] == "-" and cells[col["Newton-CG converged %"]] == "100"
