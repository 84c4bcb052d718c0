"""The command-line net: every flag of every ``python -m experiments`` command, and every file a
command writes, tried systematically, so that a new flag or output cannot escape the checks.

1. Every flag that takes a value is tried with the values its type must refuse (each type of
   ``experiments._cli`` lists them in ``refuses``; a flag with choices, with a name not among
   them): argparse's error naming the flag, exit code 2. A flag whose type carries no such list
   fails the test: a new flag must come with a checked type.
2. Every command that writes files declares them (``outputs(args)``, placed by ``OUTPUT_FLAG``):
   with a folder in place of its first or its last file, or a file in place of its output folder,
   it ends before any work with an error naming the flag and nothing written.
3. Missing input: a bench command asked for bands its data sets lack ends before any work,
   naming ``--bands`` and the bands the data sets have.
4. Stale temporary files of a killed writer are cleaned on the next write into every store.
"""
from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import os
import subprocess
import sys
from pathlib import Path

import pytest

from experiments.__main__ import COMMANDS, main


def _run(argv) -> tuple:
    """``main(argv)`` in this process: (exit code, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as exc:
            code = exc.code
    return code, out.getvalue(), err.getvalue()


def _parser(command) -> argparse.ArgumentParser:
    return importlib.import_module(COMMANDS[command][0]).parser()


def _value_flags(command):
    """(flag, values it must refuse) for every flag of ``command`` that takes a value."""
    for action in _parser(command)._actions:
        if not action.option_strings or action.nargs == 0:  # positional, help, store_true / store_false
            continue
        flag = max(action.option_strings, key=len)
        refuses = getattr(action.type, "refuses", None)
        if refuses is None and action.choices is not None:
            refuses = ["no-such-choice"]
        yield flag, refuses


FLAGS = [(c, f, r) for c in sorted(COMMANDS) for f, r in _value_flags(c)]


def test_every_flag_has_a_checked_type():
    unchecked = [f"{c} {f}" for c, f, refuses in FLAGS if refuses is None]
    assert not unchecked, f"flags whose values nothing checks (give them a type of experiments._cli): {unchecked}"


CASES = [(c, f, v) for c, f, refuses in FLAGS for v in (refuses or [])]


@pytest.mark.parametrize("command,flag,value", CASES, ids=[f"{c} {f}={v!r}" for c, f, v in CASES])
def test_every_flag_refuses_what_its_type_refuses(command, flag, value):
    err = io.StringIO()
    with contextlib.redirect_stderr(err), pytest.raises(SystemExit) as exc:
        _parser(command).parse_args([f"{flag}={value}"])  # (the = form: a value like -1 is not a flag)
    assert exc.value.code == 2
    assert f"argument {flag}" in err.getvalue() and "Traceback" not in err.getvalue(), err.getvalue()


WRITERS = sorted(c for c in COMMANDS if hasattr(importlib.import_module(COMMANDS[c][0]), "outputs"))


def test_the_commands_that_write_files_declare_them():
    assert WRITERS == ["bench-adapt", "dataset-stats", "learn-weights", "replan", "reproduce", "sweep"]


def _outputs(command, place: Path) -> tuple:
    module = importlib.import_module(COMMANDS[command][0])
    argv = [command, module.OUTPUT_FLAG, str(place)] + (["--quick"] if command == "reproduce" else [])
    args = module.parser().parse_args(argv[1:])
    if command == "reproduce":
        args = module.parse(argv[1:])
    return module.OUTPUT_FLAG, argv, [Path(p) for p in module.outputs(args)]


@pytest.mark.parametrize("which", ["first", "last"])
@pytest.mark.parametrize("command", WRITERS)
def test_a_folder_in_place_of_an_output_file_ends_the_command_before_the_work(tmp_path, command, which):
    place = tmp_path / ("figure.png" if command == "learn-weights" else "out")
    flag, argv, files = _outputs(command, place)
    assert files and all(str(f).startswith(str(tmp_path)) for f in files)
    blocked = files[0 if which == "first" else -1]
    if command == "dataset-stats":
        (place / "data").mkdir(parents=True)
        (place / "data" / "via-point.npz").write_bytes(b"")  # (a data set to read: the check comes first)
    blocked.mkdir(parents=True)
    before = sorted(tmp_path.rglob("*"))
    code, out, err = _run(argv)
    assert code == 2, err
    assert f"{flag}: {blocked} is a folder where the command writes a file" in err and "Traceback" not in err
    assert out == "" or "->" not in out
    assert sorted(tmp_path.rglob("*")) == before  # nothing written


@pytest.mark.parametrize("command", WRITERS)
def test_a_file_in_place_of_the_output_folder_ends_the_command(tmp_path, command):
    module = importlib.import_module(COMMANDS[command][0])
    (tmp_path / "file.txt").write_text("a file")
    place = tmp_path / "file.txt" / ("figure.png" if command == "learn-weights" else "")
    code, _, err = _run([command, module.OUTPUT_FLAG, str(place).rstrip("/")])
    assert code == 2 and f"{module.OUTPUT_FLAG}: " in err and "is not a folder" in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file.txt"]


@pytest.fixture(scope="module")
def small_band_only(tmp_path_factory):
    """A data folder whose data sets (one per benchmark) hold the small band only (arrays of the right shapes:
    the check reads the files' bands, no solve runs)."""
    import numpy as np

    from experiments import datasets

    folder = tmp_path_factory.mktemp("small-only")
    T, d = 8, 7
    for bench, m in zip(datasets.BENCHMARKS, (2 * d, 3, 3, 6), strict=True):
        band = {"prior": np.zeros(2, dtype=np.int64), "p_target": np.zeros((2, m)), "displacement": np.zeros(2)}
        ds = datasets.Dataset(bench, 0, T, "paper", np.zeros((1, T, d)), np.zeros((1, m)), np.zeros((1, d)),
                              np.zeros((1, d)), {}, {"small": band})
        datasets.save(ds, folder / f"{bench}.npz")
    return folder


@pytest.mark.parametrize("argv", [["bench-solve", "--bands", "small", "--bands", "medium", "--cold", "0"],
                                  ["bench-adapt", "--bands", "small,medium"]])
def test_a_bench_asked_for_bands_its_data_lacks_ends_before_the_work(small_band_only, tmp_path, argv):
    extra = ["--figures", str(tmp_path / "figures")] if argv[0] == "bench-adapt" else []
    code, out, err = _run([*argv, "--data", str(small_band_only), *extra])
    assert code == 2, err
    assert "--bands: " in err and "has the bands ['small'], not ['medium']" in err and "Traceback" not in err
    assert out == ""  # no band's work done (it used to run the first band, then stop with a KeyError)


def _dead_pid() -> int:
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    return dead.pid


def test_every_store_drops_a_killed_writers_temporary_files_on_its_next_write(tmp_path):
    from experiments import _files

    stale = tmp_path / "store" / f"replan.json.{_dead_pid()}.abc123.tmp"
    stale.parent.mkdir()
    stale.write_bytes(b"partial")
    _files.atomic_write(tmp_path / "store" / "replan.txt", lambda fh: fh.write(b"text"))
    assert sorted(p.name for p in stale.parent.iterdir()) == ["replan.txt"]


def test_a_sweep_cleans_every_cell_of_its_store(tmp_path):
    from experiments import sweep

    cell = tmp_path / "cells" / "some-cell"
    cell.mkdir(parents=True)
    stale = [cell / f"run.npz.{_dead_pid()}.x1.tmp", tmp_path / f"sweep.md.{_dead_pid()}.x2.tmp"]
    for p in stale:
        p.write_bytes(b"partial")
    mine = cell / f"run.npz.{os.getpid()}.x3.tmp"  # a live writer's (this process): kept
    mine.write_bytes(b"busy")
    sweep.run([], tmp_path)
    assert not any(p.exists() for p in stale) and mine.exists()


@pytest.mark.parametrize("command", ["reproduce", "sweep", "bench-adapt", "replan"])
def test_one_spelling_of_the_benchmark_flag_a_comma_list_also_repeated(command):
    """Every command that takes benchmarks spells the flag ``--benchmark``; a comma list and the flag
    repeated are the same; an item given twice, either way, is refused."""
    import importlib

    ap = importlib.import_module(COMMANDS[command][0]).parser()
    choices = ["via-point", "final-position"]
    a = ap.parse_args(["--benchmark", ",".join(choices)])
    b = ap.parse_args(["--benchmark", choices[0], "--benchmark", choices[1]])
    assert a.benchmark == b.benchmark == choices
    with pytest.raises(SystemExit):
        ap.parse_args(["--benchmark", choices[0], "--benchmark", choices[0]])
