"""Tests of ``python -m experiments bench-solve`` (``experiments.bench_solve``): the warm table on
tiny data sets of every benchmark (IPOPT, Newton B=1 and batched, SLSQP on the same perturbation;
both engines) and the cold solves from the straight line.
"""
from __future__ import annotations

import pytest

from experiments import datasets

from ._reproduction import SMALL, T_SMALL


def test_bench_solve_warm_rows(panda, tmp_path):
    # the warm table on tiny data sets of every benchmark: IPOPT, Newton (B=1 and batched) and
    # SLSQP on the same perturbation, each row with its counts, the target row with both shares
    pytest.importorskip("casadi")
    from experiments import bench_solve

    for bench in datasets.BENCHMARKS:
        datasets.save(datasets.generate(bench, panda, **SMALL), tmp_path / f"{bench}.npz")
    rows, ratios, engines = bench_solve.run(tmp_path, ["small"], slsqp=1, limit=1, jit=False)
    assert [r[:3] for r in rows] == [[b, "small", 1] for b in datasets.BENCHMARKS]
    heads = bench_solve.ENGINE_HEADERS
    for row in engines:  # both engines, the same iterations; no JIT IPOPT asked for
        cell = dict(zip(heads, row))
        assert cell["same iterations"] == "1/1" and cell["IPOPT-JIT ms"] == "-", cell
        assert float(cell["compiled B=1 ms"]) > 0 and float(cell["torch ms/iter"]) > 0
        assert float(cell["max |xi diff| (converged)"]) <= 1e-7 and float(cell["compiled evaluation us"]) > 0
    for row in rows:
        assert row[5] == row[8] == row[12] == "1/1" and row[13] == 0, row  # IPOPT, Newton, batched at the best
        assert int(row[15]) >= 2, row  # SLSQP's iterations (it starts off the optimum)
        gap = float(row[17])
        assert gap >= -1e-8, row  # no lower than the best of Newton and IPOPT
        assert row[16] == ("1/1" if gap <= 1e-8 else "0/1"), row  # at the best: judged on its cost
    for row, r in zip(rows, ratios):
        assert r[4] == ("100.0 % (within 30)" if int(row[7]) <= 30 else "0.0 % (within 30)") and r[5] == "0.0 %", r
        # IPOPT's share on the same test, from its own iteration count
        assert r[6] == ("100.0 % (within 30)" if int(row[4]) <= 30 else "0.0 % (within 30)"), (row, r)


def test_bench_solve_cold_rows(panda):
    # cold solves from the straight line, every benchmark: Newton (B=1 and batched) and IPOPT
    # reach the same optimum on these small tasks, and the target row reports the share
    from experiments import bench_solve

    rows, ratios = bench_solve.run_cold(panda, 2, T=T_SMALL)
    assert [r[0] for r in rows] == list(datasets.BENCHMARKS)
    for row in rows:
        n = row[1]
        assert n == 2 and row[4] == "2/2" and row[8] == "2/2" and row[11] == "2/2" and row[12] == 0, row
        assert row[7] in range(1, 101)  # the largest iteration count, within the cap
    for r in ratios:
        assert r[1] == "cold" and r[4] == "100.0 % (within 100)" and r[5] == "0.0 %"
        assert r[6] == "100.0 % (within 100)"  # IPOPT's share on the same test
