"""Argument checks shared by the ``python -m experiments`` commands.

The ``type=`` helpers raise :class:`argparse.ArgumentTypeError`, so that a bad value ends the
command at parse time with ``error: argument --flag: expected ..., got ...`` and exit code 2.
Each carries ``refuses``: values it must refuse (the command-line tests try every flag with them).
A command that writes files has ``outputs(args)`` (every file it will write, checked by
:func:`check_output_files` before the work) and ``OUTPUT_FLAG``, the flag that places them.
"""
from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

SEED_MAX = 2 ** 32 - 1


def int_range(lo: int, hi: int | None = None):
    """An argparse type: an integer in ``[lo, hi]`` (no upper limit when ``hi`` is None)."""
    expected = f"an integer >= {lo}" if hi is None else f"an integer in [{lo}, {hi}]"

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
        if value < lo or (hi is not None and value > hi):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
        return value

    parse.refuses = [str(lo - 1), "one", "1.5", ""] + ([] if hi is None else [str(hi + 1)])
    return parse


def positive_float(text: str) -> float:
    """An argparse type: a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}") from None
    if not (value > 0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return value


positive_float.refuses = ["0", "-1", "inf", "nan", "x", ""]
positive_int = int_range(1)
nonnegative_int = int_range(0)
seed = int_range(0, SEED_MAX)


def path(text: str) -> Path:
    """An argparse type: a non-empty path (``--out ""`` would otherwise mean the current folder)."""
    if not text.strip():
        raise argparse.ArgumentTypeError(f"expected a path, got {text!r}")
    return Path(text)


path.refuses = ["", " "]



def ray_address(text: str) -> str:
    """An argparse type: a Ray cluster's address, ``auto``, ``host:port`` or ``ray://host:port``."""
    body = text.strip().removeprefix("ray://")
    host, _, port = body.rpartition(":")
    if text.strip() == "auto" or (host and " " not in body and port.isdigit() and 0 < int(port) < 65536):
        return text.strip()
    raise argparse.ArgumentTypeError(f"expected a Ray address (auto, host:port or ray://host:port), got {text!r}")


ray_address.refuses = ["", "localhost", "host:port", "host:70000", "a b:1"]

def _items(text: str, what: str) -> list:
    """The non-empty items of a comma-separated list; an empty list is an error."""
    items = [s.strip() for s in text.split(",") if s.strip()]
    if not items:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list of {what}, got {text!r} (an empty list)")
    return items


def names(choices, what: str = "name"):
    """An argparse type: a non-empty comma-separated list of some of ``choices``, each at most once
    (empty items, as in ``small,``, are skipped)."""
    choices = list(choices)

    def parse(text: str) -> list:
        items = _items(text, f"{what}s from {choices}")
        unknown = [s for s in items if s not in choices]
        if unknown:
            raise argparse.ArgumentTypeError(f"expected a {what} from {choices}, got {unknown[0]!r}")
        twice = sorted({s for s in items if items.count(s) > 1})
        if twice:
            raise argparse.ArgumentTypeError(f"expected each {what} at most once, got {twice[0]!r} twice")
        return items

    parse.refuses = ["", ",", "no-such-" + what, f"{choices[0]},{choices[0]}"]
    return parse


class Extend(argparse.Action):
    """A list flag (its type parses a comma-separated list) that may also be repeated: ``--benchmark
    via-point,final-position`` and ``--benchmark via-point --benchmark final-position`` are the
    same. The first use replaces the default, the next ones extend the list, each item at most once."""

    def __call__(self, parser, namespace, values, option_string=None):
        current = getattr(namespace, self.dest, None)
        items = list(values) if current is self.default else list(current) + list(values)
        twice = sorted({str(v) for v in items if items.count(v) > 1})
        if twice:
            parser.error(f"argument {option_string}: expected each item at most once, got {twice[0]!r} twice")
        setattr(namespace, self.dest, items)


def int_list(lo: int = 1):
    """An argparse type: a non-empty comma-separated list of integers >= ``lo``."""
    one = int_range(lo)

    def parse(text: str) -> list:
        return [one(s) for s in _items(text, f"integers >= {lo}")]

    parse.refuses = ["", ",", str(lo - 1), f"{lo},x"]
    return parse


def folder_problem(path: Path) -> str | None:
    """Why files cannot be written in the folder ``path``, or None when they can.

    The folder, or the nearest folder above it that exists (it is created when files are
    written), must be a folder in which a file can be created: this is tried, not guessed from
    permission bits (which do not bind root, nor show a read-only file system).
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        return f"{path} exists and is not a folder"
    probe = path
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        return f"{probe} is not a folder, so {path} cannot be created"
    try:
        fd, tmp = tempfile.mkstemp(dir=probe, prefix=".write-check.", suffix=".tmp")
    except OSError as err:
        return f"files cannot be created in {probe} ({err.strerror or err})"
    os.close(fd)
    os.unlink(tmp)
    return None


def check_output_folder(ap: argparse.ArgumentParser, path: Path, flag: str = "--out") -> None:
    """End the command with an argparse error naming ``flag`` when ``path`` cannot take its output."""
    problem = folder_problem(path)
    if problem:
        ap.error(f"{flag}: {problem}; expected a folder that can be written (or a path where one can be made)")


def check_output_files(ap: argparse.ArgumentParser, flag: str, paths) -> None:
    """End the command with an argparse error naming ``flag`` when one of the files it will write
    (``paths``, every one, listed before the work) cannot be written: a folder in its place, or a
    folder above it that cannot take it. Run before any work, so that nothing is computed in vain."""
    paths = [Path(p) for p in paths]
    for path in paths:
        if path.is_dir():
            ap.error(f"{flag}: {path} is a folder where the command writes a file; expected a path it can write "
                     "(move the folder away or choose another output)")
    for folder in dict.fromkeys(p.parent for p in paths):
        check_output_folder(ap, folder, flag)


def data_sets(ap: argparse.ArgumentParser, folder: Path, benchmarks, bands, flag: str = "--data") -> dict:
    """The data sets ``folder/<benchmark>.npz`` a bench command reads, loaded before any work;
    a missing file, or a band a data set lacks, ends the command naming ``flag`` (and ``--bands``)."""
    from . import datasets

    missing = [f"{b}.npz" for b in benchmarks if not (folder / f"{b}.npz").is_file()]
    if missing:
        ap.error(f"{flag}: {folder} lacks {missing}; expected a folder with the data sets of a reproduction "
                 "(`python -m experiments reproduce --out DIR` writes them to DIR/data)")
    found = {b: datasets.load(folder / f"{b}.npz") for b in benchmarks}
    for bench, ds in found.items():
        lacking = [b for b in bands if b not in ds.bands]
        if lacking:
            ap.error(f"--bands: {folder / (bench + '.npz')} has the bands {sorted(ds.bands)}, not {lacking}; "
                     "choose among them, or write the data sets with those bands (`python -m experiments "
                     "reproduce --bands ...`)")
    return found
