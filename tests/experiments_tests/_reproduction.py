"""The tiny reproduction that several test files run or read, and how two of its output folders
are compared (wall times aside).

``RUN_ARGS``: one benchmark (final position), bands small and medium, one prior, two perturbations
per band, one SLSQP sample, T = 8. The ``reference_run`` fixture (``conftest.py`` here) is one
uninterrupted run with these arguments.
"""
from __future__ import annotations

import json

import numpy as np

from experiments import datasets, registry

BENCH = "final-position"
T_SMALL = 8
RUN_ARGS = ["--benchmark", BENCH, "--bands", "small,medium", "--priors", "1", "--per-band", "2",
            "--slsqp-sample", "1", "--slsqp-bands", "small", "--latency-samples", "1", "--T", str(T_SMALL)]
PER_BAND = int(RUN_ARGS[RUN_ARGS.index("--per-band") + 1])
METHODS = tuple(registry.METHODS)  # the registry the runner, report and benches share
assert {"alg1-paper", "alg1-exact"} <= set(METHODS)
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# A tiny data set: datasets.generate(benchmark, robot, **SMALL)
SMALL = dict(seed=3, priors=1, per_band=2, bands=("small",), T=T_SMALL)

# Fields of summary.json and of the run files that are wall times: they differ from run to run.
TIMING_KEYS = {"seconds", "batched_s_per_adaptation", "latency_s", "speedup_latency", "speedup_batched",
               "slsqp_s", "newton_s_per_problem", "ipopt_ms_median", "ipopt_s_median"}


def without_timing(obj):
    """A summary (nested dicts and lists) without its wall-time fields, for comparing two runs."""
    if isinstance(obj, dict):
        return {k: without_timing(v) for k, v in obj.items() if k not in TIMING_KEYS}
    if isinstance(obj, list):
        return [without_timing(v) for v in obj]
    return obj


def run_args(out, *extra, bands="small,medium"):
    """``RUN_ARGS`` with ``bands``, writing into ``out``, then ``extra``."""
    args = list(RUN_ARGS)
    args[args.index("--bands") + 1] = bands
    return [*args, "--out", str(out), *extra]


def summary(out):
    return json.loads((out / "summary.json").read_text())


def run_arrays(out, band):
    with np.load(out / "runs" / f"{BENCH}-{band}.npz", allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def slsqp_rows(out, band="small"):
    """The SLSQP rows that count: readable, and of the data set now in the folder (rows of an
    earlier data set, e.g. before bands were added, are ignored by the pipeline too)."""
    path = out / "runs" / f"{BENCH}-{band}-slsqp.jsonl"
    key = datasets.load(out / "data" / f"{BENCH}.npz").key()
    rows = []
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if row.get("key") == key:
            rows.append(row)
    return rows


def assert_same_runs(out, ref, bands=("small", "medium")):
    """Run files hold the same arrays (timings aside), bit for bit."""
    for band in bands:
        a, r = run_arrays(out, band), run_arrays(ref, band)
        assert sorted(a) == sorted(r)
        for k in r:
            if k.endswith("/seconds") or k.endswith("/latency") or k.endswith("/seconds_each"):
                continue
            assert np.array_equal(a[k], r[k]), f"{band}: {k} differs"
        for k in ("newton/xi", "alg1-paper/xi"):  # the trajectories, named as the brief does
            np.testing.assert_allclose(a[k], r[k], rtol=0, atol=1e-12)


def assert_same_results(out, ref):
    """Same summary (timings aside), same run arrays and same SLSQP samples as ``ref``."""
    s, r = summary(out), summary(ref)
    assert without_timing(s["bands"]) == without_timing(r["bands"])
    assert without_timing(s["newton"]) == without_timing(r["newton"])
    assert without_timing(s["vs_slsqp"]) == without_timing(r["vs_slsqp"])
    assert without_timing(s["table1"]) == without_timing(r["table1"])
    assert s["settings"] == r["settings"]
    assert_same_runs(out, ref)
    rows, ref_rows = slsqp_rows(out), slsqp_rows(ref)
    strip = lambda rs: sorted(({k: v for k, v in x.items() if k != "seconds"} for x in rs),
                              key=lambda x: x["index"])
    assert strip(rows) == strip(ref_rows)
