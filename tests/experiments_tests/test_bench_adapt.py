"""Tests of ``python -m experiments bench-adapt`` (``experiments.bench_adapt``): its tables and
figure on the data of the tiny reproduction run (the ``reference_run`` fixture), and the time
axis's limits.
"""
from __future__ import annotations

import pytest

from ._reproduction import BENCH, METHODS, PER_BAND, PNG_MAGIC


def test_figure_limits_end_on_labelled_ticks():
    # the time axis of the time-vs-gap figure ends on 1, 2, 5 x 10^k (its labelled ticks)
    from experiments.bench_adapt import _nice_limits

    assert _nice_limits(2.3, 61.0) == (2.0, 100.0)
    assert _nice_limits(1.0, 5.0) == (1.0, 5.0)
    assert _nice_limits(0.37, 0.9) == pytest.approx((0.2, 1.0))
    assert _nice_limits(11.0, 19.0) == (10.0, 20.0)


def test_bench_adapt_table_and_figure(reference_run, tmp_path, capsys):
    # The bench on the tiny run's data: every method of the registry beside IPOPT and Newton,
    # the targets table, the variants table and a figure.
    from experiments import bench_adapt

    assert bench_adapt.main(["--data", str(reference_run / "data"), "--benchmark", BENCH, "--bands", "medium",
                             "--sample", "1", "--figures", str(tmp_path), "--no-jit"]) == 0
    out = capsys.readouterr().out
    for name in ("IPOPT re-solve", "Newton re-solve", *METHODS):
        assert f"| {BENCH} | medium | {name} " in out, name
        if name != "IPOPT re-solve":  # every method on the torch engine too
            assert f"| {BENCH} | medium | {name}{bench_adapt.TORCH_TAG} " in out, name
    assert "IPOPT-JIT" not in out
    assert "faithful B=1 ms" in out and "exact gap <= 1e-6 %" in out and "| passes" in out
    # IPOPT's median over the B=1 sample (the B=1 ratios' reference) beside its band median: the
    # B=1 ratios are against the former, as printed in the main table's IPOPT row
    lines = out.splitlines()
    target = [line for line in lines if line.startswith(f"| {BENCH} | medium | ") and " / " in line][0]
    cells = [c.strip() for c in target.split("|")]
    sample_ms, band_ms = (float(v) for v in cells[3].split("/"))
    ipopt_row = [c.strip() for c in [line for line in lines if line.startswith(f"| {BENCH} | medium | IPOPT re-solve ")][0].split("|")]
    assert float(ipopt_row[4]) == sample_ms and float(ipopt_row[6]) == pytest.approx(band_ms, abs=0.06)
    faithful_ms, ratio = cells[4].split()
    assert float(ratio.strip("()")) == pytest.approx(float(faithful_ms) / sample_ms * 3, abs=0.01 + 0.01 * float(ratio.strip("()")))
    fig = tmp_path / f"time-vs-gap-{BENCH}.png"
    assert fig.read_bytes()[:8] == PNG_MAGIC
    # the exact adaptation reaches the best re-solve on these two problems
    row = [line for line in out.splitlines() if line.startswith(f"| {BENCH} | medium | alg1-exact ")][0]
    assert row.split("|")[8].strip() == "100.0"
    # candidates scored: 20 per step for the faithful line search, "-" for the re-solves
    faithful = [line for line in out.splitlines() if line.startswith(f"| {BENCH} | medium | alg1-paper ")][0]
    k = float(faithful.split("|")[12])
    assert k >= 20 and round(k * PER_BAND) % 20 == 0, faithful
    ipopt = [line for line in out.splitlines() if line.startswith(f"| {BENCH} | medium | IPOPT re-solve ")][0]
    assert ipopt.split("|")[12].strip() == "-"
