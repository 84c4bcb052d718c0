"""The command line: every ``python -m experiments`` command checks its flags before any work.

1. Bad values (a number out of range, an empty or unknown list, an unusable ``--out``) end the
   command with an argparse error naming the flag and what it accepts, exit code 2, no traceback
   and nothing written. The cases run in this process (``experiments.__main__.main``, the
   command's own entry point); a few run as the real command (a subprocess: the start-up of a
   command, torch and the URDF loader, takes about two seconds) to show the same there.
2. ``reproduce --quick``: sizes given explicitly win over the quick defaults.
3. Every flag of every command has a help text, and help texts name no document outside the
   repository.
"""
from __future__ import annotations

import argparse
import importlib
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from experiments import reproduce
from experiments.__main__ import COMMANDS

REPO = Path(__file__).resolve().parents[2]
SEED_RANGE = r"\[0, 4294967295\]"

# (id, command line, the message expected on stderr). {out} is a fresh folder that does not exist
# yet, {file} an existing regular file, {empty} an existing empty folder.
BAD = [
    ("priors-0", ["reproduce", "--priors", "0"], r"argument --priors: expected an integer >= 1, got '0'"),
    ("priors-word", ["reproduce", "--priors", "two"], r"argument --priors: expected an integer >= 1, got 'two'"),
    ("per-band-negative", ["reproduce", "--per-band", "-1"], r"argument --per-band: expected an integer >= 1"),
    ("T-3", ["reproduce", "--T", "3"], r"argument --T: expected an integer >= 4, got '3'"),
    ("slsqp-sample-negative", ["reproduce", "--slsqp-sample", "-1"],
     r"argument --slsqp-sample: expected an integer >= 0, got '-1'"),
    ("latency-samples-negative", ["reproduce", "--latency-samples", "-2"],
     r"argument --latency-samples: expected an integer >= 0"),
    ("seed-negative", ["reproduce", "--seed", "-1"], rf"argument --seed: expected an integer in {SEED_RANGE}"),
    ("seed-too-large", ["reproduce", "--seed", str(2 ** 32)], rf"argument --seed: expected an integer in {SEED_RANGE}"),
    ("bands-empty", ["reproduce", "--bands", ""], r"argument --bands: expected a comma-separated list of bands .* "
                                                  r"\(an empty list\)"),
    ("benchmark-comma", ["reproduce", "--benchmark", ","], r"argument --benchmark: expected a comma-separated list "
                                                           r"of benchmarks .*\(an empty list\)"),
    ("bands-unknown", ["reproduce", "--bands", "small,huge"], r"argument --bands: expected a band from .*'huge'"),
    ("bands-twice", ["reproduce", "--bands", "small,small"], r"argument --bands: expected each band at most once"),
    ("slsqp-bands-empty", ["reproduce", "--slsqp-bands", ","], r"argument --slsqp-bands: .*\(an empty list\)"),
    ("slsqp-bands-not-run", ["reproduce", "--bands", "small", "--slsqp-bands", "medium"],
     r"--slsqp-bands: expected bands among --bands \['small'\], got 'medium'"),
    ("out-empty", ["reproduce", "--out", ""], r"argument --out: expected a path, got ''"),
    ("out-is-a-file", ["reproduce", "--out", "{file}"], r"--out: .*file.txt exists and is not a folder"),
    ("out-under-a-file", ["reproduce", "--out", "{file}/sub"], r"--out: .*file.txt is not a folder, so .* cannot be "
                                                               r"created"),
    ("learn-T", ["learn", "--T", "3"], r"argument --T: expected an integer >= 4"),
    ("learn-batch", ["learn", "--batch", "0"], r"argument --batch: expected an integer >= 1"),
    ("learn-mid", ["learn", "--T", "8", "--mid", "8"], r"--mid: expected a way-point index in \[0, 8\)"),
    ("learn-probe", ["learn", "--probe", "-1"], r"argument --probe: expected an integer >= 0"),
    ("demo-batch", ["demo", "--batch", "0"], r"argument --batch: expected an integer >= 1, got '0'"),
    ("fk-sizes-empty", ["bench-fk", "--sizes", ""], r"argument --sizes: expected a comma-separated list of integers "
                                                    r">= 1, got '' \(an empty list\)"),
    ("fk-sizes-zero", ["bench-fk", "--sizes", "50,0"], r"argument --sizes: expected an integer >= 1, got '0'"),
    ("fk-repeats", ["bench-fk", "--repeats", "0"], r"argument --repeats: expected an integer >= 1"),
    ("hessian-batch", ["bench-hessian", "--batch", "0"], r"argument --batch: expected an integer >= 1"),
    ("hessian-chunk", ["bench-hessian", "--dense-chunk", "0"], r"argument --dense-chunk: expected an integer >= 1"),
    ("solve-slsqp", ["bench-solve", "--slsqp", "-1"], r"argument --slsqp: expected an integer >= 0"),
    ("solve-limit", ["bench-solve", "--limit", "0"], r"argument --limit: expected an integer >= 1"),
    ("solve-no-data", ["bench-solve", "--data", "{empty}"], r"--data: .* lacks \['final-configuration.npz'"),
    ("adapt-sample", ["bench-adapt", "--sample", "0"], r"argument --sample: expected an integer >= 1"),
    ("adapt-bands", ["bench-adapt", "--bands", ","], r"argument --bands: expected a comma-separated list"),
    ("adapt-benchmark", ["bench-adapt", "--benchmark", "nope"], r"argument --benchmark: expected a benchmark"),
    ("adapt-no-data", ["bench-adapt", "--data", "{empty}"], r"--data: .* lacks \['final-configuration.npz'"),
    ("stats-out-file", ["dataset-stats", "--out", "{file}"], r"--out: .*file.txt exists and is not a folder"),
    ("stats-no-data", ["dataset-stats", "--out", "{empty}"], r"--out: no data sets in"),
    ("generic-sizes", ["bench-generic", "--sizes", "50,0"], r"argument --sizes: expected an integer >= 1, got '0'"),
    ("replan-steps", ["replan", "--steps", "0"], r"argument --steps: expected an integer >= 1, got '0'"),
    ("replan-batch", ["replan", "--batch", "-3"], r"argument --batch: expected an integer >= 1"),
    ("replan-step-mm", ["replan", "--step-mm", "-5"], r"argument --step-mm: expected a finite number > 0, got '-5'"),
    ("replan-radius", ["replan", "--radius", "inf"], r"argument --radius: expected a finite number > 0"),
    ("replan-benchmarks", ["replan", "--benchmark", "final-configuration"],
     r"argument --benchmark: expected a benchmark from \['via-point', 'final-position', 'moving-obstacle'\]"),
    ("replan-out-file", ["replan", "--out", "{file}"], r"--out: .*file.txt exists and is not a folder"),
]
BAD_IDS = [case[0] for case in BAD]


def _command(args, env=None, timeout=120):
    """``python -m experiments ARGS`` run from the repository, its output captured."""
    return subprocess.run([sys.executable, "-m", "experiments", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, **(env or {})})


def _places(root: Path) -> dict:
    (root / "file.txt").write_text("a file where a folder is expected\n")
    (root / "empty").mkdir()
    return {"out": root / "out", "file": root / "file.txt", "empty": root / "empty"}


def _argv(args, places) -> list:
    argv = [a.format(**places) for a in args]
    if args[0] == "reproduce" and "--out" not in args:
        argv += ["--out", str(places["out"])]
    return argv


def _in_process(argv) -> subprocess.CompletedProcess:
    """The command run by its entry point in this process: exit code, stdout, stderr."""
    import contextlib
    import io

    from experiments.__main__ import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse's exit
            code = exc.code
    return subprocess.CompletedProcess(argv, code, out.getvalue(), err.getvalue())


def _assert_refused(r, args, message, places) -> None:
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert re.search(message, r.stderr), r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith(f"python -m experiments {args[0]}: error: ")
    assert "Traceback" not in r.stderr
    assert r.stdout == ""  # nothing started: reproduce prints its output folder first thing
    assert not places["out"].exists()
    assert sorted(p.name for p in places["empty"].iterdir()) == []  # nothing written there either


@pytest.mark.parametrize("case", BAD_IDS)
def test_a_bad_flag_ends_the_command(tmp_path, case):
    _, args, message = BAD[BAD_IDS.index(case)]
    places = _places(tmp_path)
    _assert_refused(_in_process(_argv(args, places)), args, message, places)


@pytest.mark.parametrize("case", ["priors-0", "out-is-a-file", "replan-steps"])
def test_a_bad_flag_ends_the_real_command(tmp_path, case):
    _, args, message = BAD[BAD_IDS.index(case)]
    places = _places(tmp_path)
    _assert_refused(_command(_argv(args, places)), args, message, places)


def test_a_bad_thread_count_ends_the_command():
    r = _command(["demo"], env={"TORCH_ARGMIN_THREADS": "none"})
    assert r.returncode == 2
    assert "TORCH_ARGMIN_THREADS: expected an integer >= 1, got 'none'" in r.stderr and "Traceback" not in r.stderr


def test_help_exits_0():
    r = _command(["reproduce", "--help"])
    assert r.returncode == 0 and r.stderr == ""
    for flag in ("--priors", "--per-band", "--quick", "--out", "--slsqp-bands"):
        assert flag in r.stdout


# ================================================================================================
# --out that cannot be written, found at parse time
# ================================================================================================
def test_out_in_a_folder_that_cannot_be_written(tmp_path, monkeypatch, capsys):
    from experiments import _cli

    def refused(*a, **k):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(_cli.tempfile, "mkstemp", refused)  # as on a read-only file system
    with pytest.raises(SystemExit) as exc:
        reproduce.parse(["--out", str(tmp_path / "out")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"--out: files cannot be created in {tmp_path} (Permission denied)" in err


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root writes in any folder")
def test_out_in_a_read_only_folder(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        with pytest.raises(SystemExit) as exc:
            reproduce.parse(["--out", str(locked / "out")])
    finally:
        locked.chmod(0o700)
    assert exc.value.code == 2 and "--out: files cannot be created in" in capsys.readouterr().err


# ================================================================================================
# --quick and explicit sizes
# ================================================================================================
def test_quick_sizes(tmp_path):
    a = reproduce.parse(["--quick", "--out", str(tmp_path)])
    assert (a.priors, a.per_band, a.slsqp_sample, a.latency_samples) == (2, 6, 1, 3)
    assert a.slsqp_bands == ["medium"] and a.out == tmp_path
    full = reproduce.parse(["--out", str(tmp_path)])
    assert (full.priors, full.per_band, full.slsqp_sample, full.latency_samples) == (6, 180, 2, 5)
    assert full.slsqp_bands == full.bands == ["small", "medium", "large", "xlarge"]


def test_explicit_sizes_win_over_quick(tmp_path):
    a = reproduce.parse(["--quick", "--priors", "3", "--per-band", "4", "--slsqp-sample", "0",
                         "--latency-samples", "7", "--slsqp-bands", "small", "--out", str(tmp_path)])
    assert (a.priors, a.per_band, a.slsqp_sample, a.latency_samples) == (3, 4, 0, 7)
    assert a.slsqp_bands == ["small"]
    partly = reproduce.parse(["--quick", "--per-band", "4", "--out", str(tmp_path)])
    assert (partly.priors, partly.per_band, partly.slsqp_sample, partly.latency_samples) == (2, 4, 1, 3)
    assert "win over" in reproduce.parser().format_help().replace("\n", " ")


def test_quick_without_the_medium_band_samples_the_first_band(tmp_path):
    a = reproduce.parse(["--quick", "--bands", "large,small", "--out", str(tmp_path)])
    assert a.bands == ["small", "large"]  # drawn in the canonical order, whatever the order given
    assert a.slsqp_bands == ["small"]


def test_quick_writes_to_results_quick_by_default(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert reproduce.parse(["--quick"]).out == Path("results/quick")
    assert reproduce.parse([]).out == Path("results/full")
    assert list(tmp_path.iterdir()) == []  # checked, not created


# ================================================================================================
# help texts
# ================================================================================================
def _parser(command):
    module = importlib.import_module(COMMANDS[command][0])
    if not hasattr(module, "parser"):
        pytest.fail(f"{command} has no parser()")
    return module.parser()


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_flag_has_a_help_text(command):
    ap = _parser(command)
    flags = [a for a in ap._actions if not isinstance(a, argparse._HelpAction)]
    assert flags
    for a in flags:
        assert a.help and a.help.strip(), f"{command} {a.option_strings}: no help text"


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_help_texts_name_only_documents_of_the_repository(command):
    ap = _parser(command)
    texts = [ap.description or ""] + [a.help or "" for a in ap._actions]
    for text in texts:
        assert "http://" not in text and "https://" not in text, text
        # documents named by a path (docs/design.md); OUT/..., DIR/... and results/... are outputs
        for name in re.findall(r"[\w.-]+(?:/[\w.-]+)+\.(?:md|rst|txt|pdf|html)\b", text):
            if name.split("/")[0].isupper() or name.startswith("results/"):
                continue
            assert (REPO / name).is_file(), f"{command}: help names {name}, not a file of the repository"
