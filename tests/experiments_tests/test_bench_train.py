"""``python -m experiments bench-train`` on a small case: a row per batch size and engine, the two
backward paths (the kernels' partials, autograd's) giving the same gradients."""
from __future__ import annotations

import re

import pytest

from experiments import bench_train

pytest.importorskip("numba")


def test_bench_train_prints_its_table_and_the_paths_agreement(capsys):
    assert bench_train.main(["--T", "8", "--batches", "1,3", "--repeats", "1"]) == 0
    out = capsys.readouterr().out
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in out.splitlines()
            if re.match(r"\| [13] ", line)]
    assert [(r[0], r[1]) for r in rows] == [("1", "compiled"), ("1", "torch"), ("3", "compiled"), ("3", "torch")]
    assert all(r[4] == "100" for r in rows)  # converged %
    assert all(float(r[5]) > 0 for r in rows)
    agree = float(re.search(r"agree to (\S+) \(largest", out).group(1))
    assert agree <= 1e-8
    assert re.search(r"backward with respect to p at B=1 \(compiled engine\): \d+\.\d+ ms", out)
