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


def test_the_library_tests_copy_of_the_problem_is_the_same():
    # tests/_helpers.LeastSquares copies this command's problem (the library's tests import nothing
    # from experiments): the two must not drift apart
    import torch

    from _helpers import LeastSquares

    for n in (3, 17):
        ours, copy = bench_generic.LeastSquares(n), LeastSquares(n)
        assert torch.equal(ours.A, copy.A) and torch.equal(ours.lam, copy.lam)
        assert (ours.lower, ours.upper) == (copy.lower, copy.upper)
        xi = torch.rand(4, n, dtype=torch.float64, generator=torch.Generator().manual_seed(n)) - 0.5
        p = torch.rand(4, n, dtype=torch.float64, generator=torch.Generator().manual_seed(n + 1))
        assert torch.equal(ours.cost(xi, p), copy.cost(xi, p))
        assert torch.equal(ours.initial_guess(p), copy.initial_guess(p))
