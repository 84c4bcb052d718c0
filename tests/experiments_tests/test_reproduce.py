"""Tests of ``python -m experiments reproduce`` (``experiments.reproduce``) end to end, on the tiny
run of ``_reproduction.RUN_ARGS`` (one benchmark, two bands, T = 8; the ``reference_run``
fixture): it writes every file (summary, CSV, data set, run files, SLSQP samples, figures), and
resuming after a kill, an added band, a cut SLSQP line or a deleted run file ends with the results
of the uninterrupted run; another seed in the same folder is refused before anything is written.
"""
from __future__ import annotations

import csv
import math
import shutil

import pytest
import torch

from experiments import datasets, metrics, registry, reproduce

from ._reproduction import (BENCH, METHODS, PNG_MAGIC, T_SMALL, assert_same_results, run_args, run_arrays,
                            slsqp_rows, summary)


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


# -- the files of a run -------------------------------------------------------------------------

def test_reproduce_writes_every_file(reference_run):
    out = reference_run
    for name in ("summary.md", "summary.json", "per_perturbation.csv", "data/final-position.npz",
                 "runs/final-position-small.npz", "runs/final-position-medium.npz",
                 "runs/final-position-small-slsqp.jsonl"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert not (out / "runs" / "final-position-medium-slsqp.jsonl").exists()  # --slsqp-bands small
    assert not list(out.rglob("*.tmp"))

    md = (out / "summary.md").read_text()
    assert "Table I analog" in md and "| final-position |" in md

    s = summary(out)
    assert set(s) >= {"table1", "bands", "vs_slsqp", "newton", "settings"}
    t1 = s["table1"][BENCH]
    assert list(s["table1"]) == [BENCH]
    assert set(t1["methods"]) == set(METHODS)
    assert t1["n"] == 4 and t1["slsqp_n"] == 1 and t1["slsqp_s"] > 0
    assert t1["paper"] == registry.PAPER[BENCH]
    for m in METHODS:
        row = t1["methods"][m]
        for k in metrics.THRESHOLDS:
            assert 0.0 <= row[k] <= 100.0
        assert row["latency_s"] > 0 and row["batched_s_per_adaptation"] > 0
    assert set(s["bands"][BENCH]) == {"small", "medium"}
    assert all(s["bands"][BENCH][b][m]["n"] == 2 for b in ("small", "medium") for m in METHODS)
    assert set(s["vs_slsqp"][BENCH]) == {*METHODS, "newton"}
    assert all(v["n"] == 1 for v in s["vs_slsqp"][BENCH].values())
    settings = dict(s["settings"][BENCH])
    assert set(settings.pop("priors_rejected")) == {"goal dexterity", "not converged", "orientation", "at bound"}
    assert settings == {"priors": 1, "T": T_SMALL, "seed": 0, "per_band": 2, "bands": ["small", "medium"],
                        "direction": "random"}

    ds = datasets.load(out / "data" / "final-position.npz")
    assert ds.benchmark == BENCH and ds.seed == 0 and ds.T == T_SMALL and sorted(ds.bands) == ["medium", "small"]
    run = run_arrays(out, "small")
    assert str(run["key"]) == ds.key() and int(run["n"]) == 2
    for m in ("newton", *METHODS):
        assert run[f"{m}/xi"].shape == (2, T_SMALL, 7)
    rows = slsqp_rows(out)
    assert [r["index"] for r in rows] == [0] and rows[0]["key"] == ds.key()
    assert len(rows[0]["xi"]) == T_SMALL * 7


def test_reproduce_csv_rows(reference_run, panda):
    with open(reference_run / "per_perturbation.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    against_newton = [r for r in rows if r["reference"] == "newton"]
    against_slsqp = [r for r in rows if r["reference"] == "slsqp"]
    got = sorted((r["method"], r["band"], int(r["index"])) for r in against_newton)
    assert got == sorted((m, b, i) for m in METHODS for b in ("small", "medium") for i in range(2))
    assert sorted(r["method"] for r in against_slsqp) == sorted((*METHODS, "newton"))
    assert {(r["band"], r["index"]) for r in against_slsqp} == {("small", "0")}
    # the CSV's numbers are the metrics of the saved trajectories
    ds = datasets.load(reference_run / "data" / "final-position.npz")
    run = run_arrays(reference_run, "medium")
    m = metrics.compare(ds.problem(panda), torch.as_tensor(run["alg1-paper/xi"]), torch.as_tensor(run["newton/xi"]),
                        torch.as_tensor(ds.bands["medium"]["p_target"]))
    for r in against_newton:
        if r["method"] == "alg1-paper" and r["band"] == "medium":
            i = int(r["index"])
            for k in ("orientation_gap", "residual", "residual_ref", "residual_ratio", "smoothness_gap"):
                assert math.isclose(float(r[k]), m[k][i], rel_tol=1e-5, abs_tol=1e-12), k
            assert math.isclose(float(r["displacement_m"]), ds.bands["medium"]["displacement"][i], abs_tol=1e-6)


def test_reproduce_draws_three_figures(reference_run):
    import matplotlib.image as mpimg

    figs = sorted(p.name for p in (reference_run / "figures").iterdir())
    assert figs == ["final-position-histograms-medium.png", "final-position-paths.png",
                    "final-position-quartiles.png"]
    for name in figs:
        data = (reference_run / "figures" / name).read_bytes()
        assert len(data) > 1000 and data[:8] == PNG_MAGIC, name
    img = mpimg.imread(reference_run / "figures" / "final-position-quartiles.png")
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100


def test_reproduce_no_figures(reference_run, tmp_path):
    out = _copy(reference_run, tmp_path / "out")
    shutil.rmtree(out / "figures")
    (out / "summary.md").unlink()
    assert reproduce.main(run_args(out, "--no-figures")) == 0
    assert (out / "summary.md").is_file()
    assert not (out / "figures").exists()
    assert_same_results(out, reference_run)


# -- resuming ----------------------------------------------------------------------------------

def test_resume_after_a_kill_between_bands(reference_run, tmp_path, monkeypatch):
    """Ctrl-C while the medium band runs: main returns 130; the same command then finishes with the
    results of the uninterrupted run."""
    out = tmp_path / "out"
    real = reproduce.run_band

    def killed_on_medium(ds, band, *a, **k):
        if band == "medium":
            raise KeyboardInterrupt
        return real(ds, band, *a, **k)

    monkeypatch.setattr(reproduce, "run_band", killed_on_medium)
    assert reproduce.main(run_args(out, "--no-figures")) == 130
    assert (out / "runs" / "final-position-small.npz").exists()
    assert not (out / "runs" / "final-position-medium.npz").exists()
    assert not list(out.rglob("*.tmp"))
    small_before = (out / "runs" / "final-position-small.npz").read_bytes()
    monkeypatch.setattr(reproduce, "run_band", real)

    calls = []
    monkeypatch.setattr(reproduce, "run_band", lambda ds, band, *a, **k: calls.append(band) or real(ds, band, *a, **k))
    assert reproduce.main(run_args(out, "--no-figures")) == 0
    assert calls == ["medium"]  # the finished band is not redone
    assert (out / "runs" / "final-position-small.npz").read_bytes() == small_before
    assert_same_results(out, reference_run)


def test_resume_adding_a_band(reference_run, tmp_path):
    """``--bands small`` first, then ``--bands small,medium`` into the same folder."""
    out = tmp_path / "out"
    assert reproduce.main(run_args(out, "--no-figures", bands="small")) == 0
    assert summary(out)["settings"][BENCH]["bands"] == ["small"]
    assert reproduce.main(run_args(out, "--no-figures")) == 0
    assert_same_results(out, reference_run)


def test_resume_ignores_a_cut_slsqp_line(reference_run, tmp_path):
    """A line cut by a kill after the finished samples: ignored, nothing redone, same results."""
    out = _copy(reference_run, tmp_path / "out")
    jl = out / "runs" / "final-position-small-slsqp.jsonl"
    whole = jl.read_text()
    with open(jl, "a") as fh:
        fh.write(whole[: len(whole) // 3])  # half a row, no newline: the writer died mid-line
    assert reproduce.main(run_args(out, "--no-figures")) == 0
    assert jl.read_text().startswith(whole)
    assert_same_results(out, reference_run)


def test_resume_redoes_an_slsqp_sample_cut_mid_line(reference_run, tmp_path):
    """The kill hit while the only SLSQP row was written: the rerun redoes it and counts it."""
    out = _copy(reference_run, tmp_path / "out")
    jl = out / "runs" / "final-position-small-slsqp.jsonl"
    whole = jl.read_text()
    jl.write_text(whole[: len(whole) // 2])
    assert reproduce.main(run_args(out, "--no-figures")) == 0
    assert [r["index"] for r in slsqp_rows(out)] == [0]
    assert summary(out)["table1"][BENCH]["slsqp_n"] == 1
    assert_same_results(out, reference_run)


@pytest.mark.parametrize("band", ["small", "medium"])
def test_resume_recreates_a_deleted_run_file(reference_run, tmp_path, band):
    out = _copy(reference_run, tmp_path / "out")
    jl = out / "runs" / "final-position-small-slsqp.jsonl"
    slsqp_before = jl.read_bytes()
    other = "medium" if band == "small" else "small"
    other_before = (out / "runs" / f"{BENCH}-{other}.npz").read_bytes()
    (out / "runs" / f"{BENCH}-{band}.npz").unlink()
    assert reproduce.main(run_args(out, "--no-figures")) == 0
    assert (out / "runs" / f"{BENCH}-{band}.npz").is_file()
    assert (out / "runs" / f"{BENCH}-{other}.npz").read_bytes() == other_before  # untouched
    assert jl.read_bytes() == slsqp_before  # the SLSQP sample is still valid: not redone
    assert_same_results(out, reference_run)


def test_rerun_with_another_seed_refuses_to_mix(reference_run, tmp_path):
    out = _copy(reference_run, tmp_path / "out")
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    with pytest.raises(ValueError, match=r"'seed': \(0, 1\).*another --out folder"):
        reproduce.main(run_args(out, "--no-figures", "--seed", "1"))
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before  # nothing written, nothing mixed
