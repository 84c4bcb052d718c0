"""``python -m experiments bench-obstacles`` on a small case: the table, the ratio line and the
checks it prints, on the compiled engine, the obstacle cleared."""
from __future__ import annotations

import re

import pytest

from experiments import bench_obstacles

pytest.importorskip("numba")


def test_bench_obstacles_prints_its_table_and_checks(capsys):
    assert bench_obstacles.main(["--T", "12", "--tasks", "1", "--repeats", "1", "--no-ipopt"]) == 0
    out = capsys.readouterr().out
    row = next(line for line in out.splitlines() if line.startswith("| 0 "))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[-1] == "converged"
    assert float(cells[-3]) < 0 < float(cells[-2]) + 0.002  # the prior overlapped, the solution clears
    assert re.search(r"composed with the obstacle / ViaPoint preset: median \d+\.\d\dx", out)
    err = float(re.search(r"largest relative error (\S+) \(target", out).group(1))
    assert err <= 1e-4
    gap = float(re.search(r"re-solve cost = \S+ \(relative (\S+),", out).group(1))
    assert abs(gap) <= 1e-6
