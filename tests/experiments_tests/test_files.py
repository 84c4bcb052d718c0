"""The files of a reproduction: damaged files, repeated rows, added bands, modes, kills.

1. A run file (``runs/<bench>-<band>.npz``) or a benchmark's data cache that cannot be read is
   only a cache: it is recomputed, with a warning naming it. A data set of a reproduction that
   cannot be read raises an error naming the file and saying to delete it.
2. SLSQP samples repeated in ``runs/*-slsqp.jsonl`` (a rerun, two runs into one folder) count once,
   the last one written winning.
3. A band added to an output folder leaves the finished bands' results valid: not recomputed.
4. Written files have the mode of a new file (umask honoured), are fsynced, and the temporary
   files of a killed writer are cleaned up.
5. Ctrl-C (SIGINT) ends ``reproduce`` with exit code 130 and a one-line message, no traceback.
6. (slow) A reproduction killed (SIGKILL) at several points, then rerun, ends with the results of
   an uninterrupted run, nothing counted twice.

Runs are tiny (one prior, two perturbations, T = 8, one band); the in-process ones share one
base run that tests copy and never change.
"""
from __future__ import annotations

import csv
import json
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from experiments import _files, _runs, datasets, reproduce
from experiments._files import FileError, FileWarning

from ._reproduction import without_timing

REPO = Path(__file__).resolve().parents[2]
BENCH = "final-position"
TINY = ["--benchmark", BENCH, "--priors", "1", "--per-band", "2", "--slsqp-sample", "1",
        "--latency-samples", "0", "--T", "8", "--no-figures"]
# columns of per_perturbation.csv that are wall times (the summary's: _reproduction.TIMING_KEYS)
TIMING_COLUMNS = {"batch_seconds_per_item"}
DAMAGE = ("truncated", "empty", "corrupted", "text", "npy", "foreign-npz")


def _tiny(out, *extra, bands="small"):
    return [*TINY, "--bands", bands, "--out", str(out), *extra]


def _cli(*args, env=None, timeout=300):
    """``python -m experiments ARGS`` from the repository, its output captured."""
    full_env = {**os.environ, **(env or {})}
    return subprocess.run([sys.executable, "-m", "experiments", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout, env=full_env)


@pytest.fixture(scope="module")
def base_run(one_thread, tmp_path_factory):
    """One finished tiny run (band small, one SLSQP sample) under umask 022; tests copy it."""
    out = tmp_path_factory.mktemp("base") / "out"
    old = os.umask(0o022)
    try:
        assert reproduce.main(_tiny(out)) == 0
    finally:
        os.umask(old)
    return out


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


def _damage(path: Path, kind: str) -> None:
    """Spoil ``path`` the way a cut copy, a full disk or a stray file would."""
    data = path.read_bytes()
    if kind == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "corrupted":  # one bit of the largest array's numbers flipped
        with zipfile.ZipFile(path) as zf:
            member = max(zf.infolist(), key=lambda i: i.file_size)
        at = member.header_offset  # a local header: 30 bytes, then the name and the extra field
        name_len, extra_len = (int.from_bytes(data[i:i + 2], "little") for i in (at + 26, at + 28))
        start = at + 30 + name_len + extra_len
        spoilt = bytearray(data)
        spoilt[start + member.file_size - 1] ^= 0x01
        path.write_bytes(bytes(spoilt))
    elif kind == "text":
        path.write_text("this is not numpy data\n")
    elif kind == "npy":
        with open(path, "wb") as fh:
            np.save(fh, np.arange(3.0))
    elif kind == "foreign-npz":
        with open(path, "wb") as fh:
            np.savez(fh, weights=np.arange(3.0))
    else:
        raise ValueError(f"kind: expected one of {DAMAGE}, got {kind!r}")


_without_timing = without_timing


def _summary(out):
    return _without_timing(json.loads((out / "summary.json").read_text()))


def _csv_rows(out):
    with open(out / "per_perturbation.csv", newline="") as fh:
        return [{k: v for k, v in row.items() if k not in TIMING_COLUMNS} for row in csv.DictReader(fh)]


def _jsonl_indexes(path: Path) -> list:
    """The index of every whole row in an SLSQP file, repeats included."""
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line)["index"])
        except (json.JSONDecodeError, KeyError, TypeError):
            continue
    return out


def _run_arrays(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files if not k.endswith(("/seconds", "/latency", "/seconds_each"))}


def _assert_same_arrays(a: dict, b: dict) -> None:
    assert sorted(a) == sorted(b)
    for k in a:
        assert np.array_equal(a[k], b[k]), k


# ================================================================================================
# 1. damaged files
# ================================================================================================
@pytest.mark.parametrize("kind", DAMAGE)
def test_an_unreadable_run_file_is_a_cache_miss_with_a_warning(base_run, tmp_path, kind):
    path = tmp_path / f"{BENCH}-small.npz"
    shutil.copy(base_run / "runs" / path.name, path)
    key = datasets.load(base_run / "data" / f"{BENCH}.npz").band_key("small")
    assert _runs.load_run(path, key) is not None
    _damage(path, kind)
    with pytest.warns(FileWarning, match=re.escape(str(path)) + ".*only a cache: recomputing it"):
        assert _runs.load_run(path, key) is None


def test_a_truncated_run_file_is_recomputed(base_run, tmp_path):
    out = _copy(base_run, tmp_path / "out")
    path = out / "runs" / f"{BENCH}-small.npz"
    jl = out / "runs" / f"{BENCH}-small-slsqp.jsonl"
    slsqp_before = jl.read_bytes()
    _damage(path, "truncated")
    with pytest.warns(FileWarning, match=re.escape(str(path))):
        assert reproduce.main(_tiny(out)) == 0
    _assert_same_arrays(_run_arrays(path), _run_arrays(base_run / "runs" / path.name))
    assert jl.read_bytes() == slsqp_before  # the SLSQP sample is of the same band: still valid
    assert _summary(out) == _summary(base_run)


@pytest.mark.parametrize("kind", DAMAGE)
def test_an_unreadable_data_set_names_the_file(base_run, tmp_path, kind):
    path = tmp_path / f"{BENCH}.npz"
    shutil.copy(base_run / "data" / path.name, path)
    _damage(path, kind)
    with pytest.raises(FileError, match=re.escape(str(path)) + ".*delete it to regenerate it"):
        datasets.load(path)


def test_load_or_generate_refuses_an_unreadable_data_set(base_run, tmp_path, panda, monkeypatch):
    path = tmp_path / f"{BENCH}.npz"
    shutil.copy(base_run / "data" / path.name, path)
    _damage(path, "truncated")
    before = path.read_bytes()
    monkeypatch.setattr(datasets, "generate", lambda *a, **k: pytest.fail("drew a data set over a file"))
    with pytest.raises(FileError, match=re.escape(str(path)) + ".*delete it"):
        datasets.load_or_generate(path, BENCH, panda, 0, 1, 2, ("small",), 8, "paper")
    assert path.read_bytes() == before  # left for the user to look at


def test_a_benchmark_data_cache_that_cannot_be_read_is_drawn_again(base_run, tmp_path, panda, monkeypatch):
    path = tmp_path / "cache.npz"
    shutil.copy(base_run / "data" / f"{BENCH}.npz", path)
    saved = datasets.load(path)
    _damage(path, "corrupted")
    drawn = []
    monkeypatch.setattr(datasets, "generate", lambda *a, **k: drawn.append(a) or saved)
    with pytest.warns(FileWarning, match=re.escape(str(path)) + ".*only a cache: drawing it again"):
        ds = datasets.load_or_generate(path, BENCH, panda, 0, 1, 2, ("small",), 8, "paper", cache=True)
    assert len(drawn) == 1 and ds.key() == saved.key()
    assert datasets.load(path).band_key("small") == saved.band_key("small")  # the cache was rewritten


def test_the_command_reports_an_unreadable_data_set_without_a_traceback(base_run, tmp_path):
    out = _copy(base_run, tmp_path / "out")
    path = out / "data" / f"{BENCH}.npz"
    _damage(path, "truncated")
    r = _cli("reproduce", *_tiny(out))
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("python -m experiments reproduce: error: ") and str(path) in last
    assert "delete it to regenerate it" in last


# ================================================================================================
# 2. SLSQP samples count once
# ================================================================================================
def test_repeated_slsqp_rows_count_once_the_last_one_winning(base_run, tmp_path):
    out = _copy(base_run, tmp_path / "out")
    jl = out / "runs" / f"{BENCH}-small-slsqp.jsonl"
    (row,) = [json.loads(line) for line in jl.read_text().splitlines()]
    again = {**row, "seconds": 123.0}  # a second run into the same folder wrote the sample again
    with open(jl, "a") as fh:
        fh.write(json.dumps(row) + "\n" + "3\n" + "{}\n" + "[1, 2]\n" + json.dumps(again) + "\n")
        fh.write(json.dumps(row)[:20])  # and a line cut by a kill
    rows = _runs.read_samples(jl, row["band_key"])
    assert rows == [again]  # one row for index 0: the last one written (it carries the marker 123.0)
    before = jl.read_bytes()
    assert reproduce.main(_tiny(out)) == 0
    assert jl.read_bytes() == before  # nothing redone: the sample is there
    s = json.loads((out / "summary.json").read_text())
    assert s["table1"][BENCH]["slsqp_n"] == 1 and s["table1"][BENCH]["slsqp_s"] == 123.0
    assert all(v["n"] == 1 for v in s["vs_slsqp"][BENCH].values())
    slsqp_rows = [r for r in _csv_rows(out) if r["reference"] == "slsqp"]
    assert len(slsqp_rows) == len(reproduce.METHODS) + 1  # one per method and Newton, for index 0
    assert _csv_rows(out) == _csv_rows(base_run)


def test_slsqp_rows_of_other_data_are_ignored(base_run, tmp_path):
    jl = tmp_path / "x-slsqp.jsonl"
    shutil.copy(base_run / "runs" / f"{BENCH}-small-slsqp.jsonl", jl)
    (row,) = [json.loads(line) for line in jl.read_text().splitlines()]
    assert _runs.read_samples(jl, "another band key") == []
    assert len(_runs.read_samples(jl, row["band_key"])) == 1


# ================================================================================================
# 3. adding a band
# ================================================================================================
def test_adding_a_band_reuses_the_finished_bands(base_run, tmp_path, monkeypatch):
    out = _copy(base_run, tmp_path / "out")
    small = out / "runs" / f"{BENCH}-small.npz"
    jl = out / "runs" / f"{BENCH}-small-slsqp.jsonl"
    before = {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in (small, jl)}
    real, calls = reproduce.run_band, []
    monkeypatch.setattr(reproduce, "run_band", lambda ds, band, *a, **k: calls.append(band) or real(ds, band, *a, **k))
    assert reproduce.main(_tiny(out, "--slsqp-bands", "small", bands="small,medium")) == 0
    assert calls == ["medium"]  # the small band's results are still valid
    assert {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in (small, jl)} == before
    ds = datasets.load(out / "data" / f"{BENCH}.npz")
    assert sorted(ds.bands) == ["medium", "small"]
    old = datasets.load(base_run / "data" / f"{BENCH}.npz")
    assert ds.key() == old.key() and ds.band_key("small") == old.band_key("small")
    s = json.loads((out / "summary.json").read_text())
    assert set(s["bands"][BENCH]) == {"small", "medium"} and s["table1"][BENCH]["slsqp_n"] == 1


def test_band_keys_are_independent_of_the_other_bands(base_run):
    ds = datasets.load(base_run / "data" / f"{BENCH}.npz")
    fewer = datasets.Dataset(**{**ds.__dict__, "bands": {}})
    assert fewer.key() == ds.key()
    moved = {"small": {**ds.bands["small"], "p_target": ds.bands["small"]["p_target"] + 1e-9}}
    assert datasets.Dataset(**{**ds.__dict__, "bands": moved}).band_key("small") != ds.band_key("small")


# ================================================================================================
# 4. modes, fsync, temporary files
# ================================================================================================
def test_result_files_have_the_mode_of_new_files(base_run):
    files = [p for p in base_run.rglob("*") if p.is_file()]
    names = {p.relative_to(base_run).as_posix() for p in files}
    assert {f"data/{BENCH}.npz", f"runs/{BENCH}-small.npz", "summary.json", "summary.md",
            "per_perturbation.csv"} <= names
    assert {p.relative_to(base_run).as_posix(): oct(p.stat().st_mode & 0o777) for p in files} == \
        {n: oct(0o644) for n in names}


@pytest.mark.parametrize("umask", [0o022, 0o027, 0o002])
def test_atomic_write_honours_the_umask(tmp_path, umask):
    old = os.umask(umask)
    try:
        _files.atomic_write(tmp_path / "f.bin", lambda fh: fh.write(b"x"))
    finally:
        os.umask(old)
    assert (tmp_path / "f.bin").stat().st_mode & 0o777 == 0o666 & ~umask


def test_data_set_writes_are_fsynced_before_the_rename(base_run, tmp_path, monkeypatch):
    ds = datasets.load(base_run / "data" / f"{BENCH}.npz")
    events = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(os, "fsync", lambda fd: events.append("fsync") or real_fsync(fd))
    monkeypatch.setattr(os, "replace", lambda a, b: events.append("replace") or real_replace(a, b))
    datasets.save(ds, tmp_path / "d.npz")
    assert events[:2] == ["fsync", "replace"]  # the data reach the disk before the name does
    assert datasets.load(tmp_path / "d.npz").band_key("small") == ds.band_key("small")
    assert not list(tmp_path.glob("*.tmp"))


def test_temporary_files_of_killed_writers_are_removed(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        stale = tmp_path / f"x.npz.{dead.pid}.abc123.tmp"
        busy = tmp_path / f"x.npz.{live.pid}.abc123.tmp"
        mine = tmp_path / f"x.npz.{os.getpid()}.abc123.tmp"
        other = tmp_path / "notes.tmp"  # not a file of atomic_write: left alone
        for p in (stale, busy, mine, other):
            p.write_bytes(b"partial")
        assert _files.remove_stale_temporaries(tmp_path) == [stale]
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in (busy, mine, other))
    finally:
        live.kill()
        live.wait()


# ================================================================================================
# 5. Ctrl-C
# ================================================================================================
@pytest.mark.parametrize("point, message", [
    ("band", "interrupted: every finished batch is saved; run the same command again to continue"),
    ("report", "interrupted while writing the report: every result is saved; run the same command again "
               "to write it"),
])
def test_sigint_exits_130_with_one_line(base_run, tmp_path, point, message):
    out = _copy(base_run, tmp_path / "out")
    if point == "band":
        (out / "runs" / f"{BENCH}-small.npz").unlink()  # so that the band is computed again
    r = _cli("reproduce", *_tiny(out), env={_files.FAULT_ENV: point, _files.FAULT_SIGNAL_ENV: "INT"})
    assert r.returncode == 130, r.stderr
    assert "Traceback" not in r.stderr and "KeyboardInterrupt" not in r.stderr
    assert r.stderr.strip().splitlines()[-1] == message
    assert not list(out.rglob("*.tmp"))


def test_sigint_in_the_report_leaves_the_summaries_whole(base_run, tmp_path):
    out = _copy(base_run, tmp_path / "out")
    (out / "summary.json").unlink()
    r = _cli("reproduce", *_tiny(out), env={_files.FAULT_ENV: "report", _files.FAULT_SIGNAL_ENV: "INT"})
    assert r.returncode == 130
    assert not (out / "summary.json").exists()  # not half written: not written
    assert reproduce.main(_tiny(out)) == 0
    assert _summary(out) == _summary(base_run)


# ================================================================================================
# 6. kills at several points, then a rerun
# ================================================================================================
FAULT_ARGS = ["--benchmark", BENCH, "--bands", "small,medium", "--priors", "1", "--per-band", "2",
              "--slsqp-sample", "2", "--slsqp-bands", "small", "--latency-samples", "1", "--T", "8",
              "--no-figures"]
# Where runs are killed (EXPERIMENTS_FAULT, one point per run; write:n is the n-th atomic write of
# that process) and whether the folder starts with the data set already drawn (the uninterrupted
# run's: the points after it are reached sooner). In a run that finds the data set, the atomic
# writes are: 1 the small band's run file, 2 the medium one's, 3-5 summary.md, .json, .csv.
FAULTS = {
    "drawn-not-saved": (False, ["dataset"]),
    "data-set-write": (False, ["write:1"]),
    "band-computed-not-saved": (True, ["band"]),
    "run-file-write": (True, ["write:1"]),
    "first-slsqp-sample": (True, ["slsqp"]),
    "second-slsqp-sample": (True, ["slsqp:2"]),
    "second-run-file-write": (True, ["write:2"]),
    "report": (True, ["report"]),
    "csv-write": (True, ["write:5"]),
    "five-kills-in-a-row": (False, ["dataset", "band", "slsqp", "write:1", "report"]),
}


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("uninterrupted") / "out"
    r = _cli("reproduce", *FAULT_ARGS, "--out", str(out))
    assert r.returncode == 0, r.stderr
    return out


def _assert_like_uninterrupted(out, ref):
    assert _summary(out) == _summary(ref)
    assert _csv_rows(out) == _csv_rows(ref)
    for band in ("small", "medium"):
        _assert_same_arrays(_run_arrays(out / "runs" / f"{BENCH}-{band}.npz"),
                            _run_arrays(ref / "runs" / f"{BENCH}-{band}.npz"))
    indexes = _jsonl_indexes(out / "runs" / f"{BENCH}-small-slsqp.jsonl")
    assert sorted(indexes) == [0, 1]  # each sample once: none redone, none counted twice
    assert not list(out.rglob("*.tmp"))


@pytest.mark.slow
@pytest.mark.parametrize("case", list(FAULTS))
def test_killed_runs_end_like_an_uninterrupted_one(uninterrupted, tmp_path, case):
    drawn, kills = FAULTS[case]
    out = tmp_path / "out"
    if drawn:
        shutil.copytree(uninterrupted / "data", out / "data")
    for point in kills:
        r = _cli("reproduce", *FAULT_ARGS, "--out", str(out), env={_files.FAULT_ENV: point})
        assert r.returncode == -9, (point, r.returncode, r.stderr[-2000:])
    r = _cli("reproduce", *FAULT_ARGS, "--out", str(out))
    assert r.returncode == 0, r.stderr
    _assert_like_uninterrupted(out, uninterrupted)

